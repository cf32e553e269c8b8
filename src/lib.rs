//! calc: inertial-sensor calibration declared in `.cal` model files.
//!
//! The crate is layered, each layer depending only on the ones before it:
//!
//! 1. [`syntax`]: the pest grammar and a spanned AST;
//! 2. [`check`]: names, shapes, units and stages, all errors collected;
//! 3. [`model`]: the checked model as plain data ([`ir`] holds its expressions);
//! 4. [`tape`]: expressions compiled to flat tapes, evaluated over `f64`
//!    and num-dual scalars, with exact Jacobians;
//! 5. [`data`]: the rows a stage sees (schedule positions or time samples),
//!    simulated ([`noise`]) or read;
//! 6. [`problem`]: a stage's whitened residuals and Jacobian
//!    ([`jacobian`] prints them);
//! 7. [`solve`]: backends (lsq, kalman, qp) returning reports with a status;
//! 8. [`pipeline`]: the stages in order, with iterate-until clauses
//!    ([`residuals`] reads a stage's residuals back, [`plot`] draws them).
//!
//! ```
//! let loaded = calc::loader::load_str(
//!     "demo.cal",
//!     "param b = 0 m/s^2\n\
//!      measure y : m/s^2 = 2 * b + 1 m/s^2\n",
//!     std::path::Path::new("."),
//! );
//! let model = loaded.result.expect("the model checks");
//! assert_eq!(model.slots[0].name, "b");
//! ```

pub mod analysis;
pub mod apply;
pub mod calfile;
pub mod check;
pub mod data;
pub mod datafile;
pub mod design;
pub mod diagnostic;
pub mod export;
pub mod ir;
pub mod jacobian;
pub mod loader;
pub mod model;
pub mod montecarlo;
pub mod noise;
pub mod output;
pub mod pipeline;
pub mod plot;
pub mod problem;
pub mod recording;
pub mod report;
pub mod residuals;
pub mod settings;
pub mod solve;
pub mod source;
pub mod syntax;
pub mod tape;
pub mod units;

pub use diagnostic::Diagnostic;
pub use loader::{Loaded, load, load_str, load_with};
pub use model::Model;
