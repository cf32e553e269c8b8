//! calc: inertial-sensor calibration declared in `.cal` model files.
//!
//! The crate is layered, one folder a layer, each depending only on the
//! ones before it (ARCHITECTURE.md; `tests/layers.rs` enforces it):
//!
//! 1. [`base`]: sources, diagnostics, units, settings, noise, formatting;
//! 2. [`lang`]: the `.cal` language, from text to a checked [`Model`];
//! 3. [`engine`]: tapes with exact Jacobians, a stage's data, whitened
//!    problems, solvers, and the pipeline that runs the stages in order;
//! 4. [`study`]: observability analysis, design, Monte Carlo, statistics;
//! 5. [`out`]: reports, plots, calibration files, apply and export.
//!
//! ```
//! let loaded = calc::lang::loader::load_str(
//!     "demo.cal",
//!     "param b = 0 m/s^2\n\
//!      measure y : m/s^2 = 2 * b + 1 m/s^2\n",
//!     std::path::Path::new("."),
//! );
//! let model = loaded.result.expect("the model checks");
//! assert_eq!(model.slots[0].name, "b");
//! ```

pub mod base;
pub mod engine;
pub mod lang;
pub mod out;
pub mod study;

pub use base::diagnostic::Diagnostic;
pub use lang::loader::{Loaded, load, load_str, load_with};
pub use lang::model::Model;
