//! calc: inertial-sensor calibration declared in `.cal` model files.
//!
//! The library API is at the crate root ([`api`]): [`load`] a model (or
//! parse one from text with `str::parse`), give stages their measurements
//! as [`Rows`] by column name, [`run`] it, and read each stage's
//! [`Estimate`]s and [`Covariance`] by parameter name. Every failure is an
//! [`Error`] holding the diagnostics `calc` prints.
//!
//! ```no_run
//! let model = calc::load("models/space_stable_18pos.cal")?;
//! let results = calc::run(&model, &calc::Options::default())?;
//! let b = results.stage("fine")?.estimate("b[x]")?;
//! println!("b[x] = {} +- {:?} {}", b.value, b.sigma, b.unit);
//! # Ok::<(), calc::Error>(())
//! ```
//!
//! Underneath, the crate is layered, one folder a layer, each depending
//! only on the ones before it (ARCHITECTURE.md; `tests/layers.rs` enforces
//! it). The layers are public so that the command line, tests and benches
//! can reach them; their items follow the code, not a stable interface:
//!
//! 1. [`base`]: sources, diagnostics, units, settings, noise, formatting;
//! 2. [`lang`]: the `.cal` language, from text to a checked [`Model`];
//! 3. [`engine`]: tapes with exact Jacobians, a stage's data, whitened
//!    problems, solvers, and the pipeline that runs the stages in order;
//! 4. [`study`]: observability analysis, design, Monte Carlo, statistics;
//! 5. [`out`]: reports, plots, calibration files, apply and export;
//! 6. [`api`]: the named facade above them all.

#[deny(missing_docs)]
pub mod api;
pub mod base;
pub mod engine;
pub mod lang;
pub mod out;
pub mod study;

pub use api::{Covariance, Error, Estimate, Options, Position, Results, Rows, StageResults, load, run};
pub use base::diagnostic::Diagnostic;
pub use lang::model::Model;
