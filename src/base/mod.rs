//! Layer 0: what every other layer uses and that knows no `.cal` construct:
//! source files and spans, the one diagnostic type, physical units, solver
//! settings tables, counter-based noise, number formatting, atomic writes,
//! the special functions of fit tests.

pub mod diagnostic;
pub mod fmt;
pub mod matrix;
pub mod noise;
pub mod output;
pub mod paths;
pub mod settings;
pub mod source;
pub mod special;
pub mod suggest;
pub mod table;
pub mod trig;
pub mod units;
