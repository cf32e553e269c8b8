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
//!    simulated or read;
//! 6. [`jacobian`]: a stage's residuals and their derived Jacobian.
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

pub mod check;
pub mod data;
pub mod diagnostic;
pub mod ir;
pub mod jacobian;
pub mod loader;
pub mod model;
pub mod settings;
pub mod source;
pub mod syntax;
pub mod tape;
pub mod units;

pub use diagnostic::Diagnostic;
pub use loader::{Loaded, load, load_str};
pub use model::Model;
