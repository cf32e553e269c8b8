//! Layer 3: studies built on the engine: observability and Cramér-Rao bounds
//! ([`analysis`]), optimal schedules ([`design`]), Monte Carlo
//! ([`montecarlo`]), and the statistics of a finished run ([`stats`],
//! [`residuals`]).

pub mod allan;
pub mod analysis;
pub mod design;
pub mod mc_reduce;
pub mod montecarlo;
pub mod residuals;
pub mod stats;
