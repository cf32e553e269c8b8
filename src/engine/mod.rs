//! Layer 2: a checked model made numerical. Expressions become [`tape`]s
//! with exact Jacobians, stages get their rows ([`data`], [`datafile`],
//! [`recording`]), become whitened least-squares [`problem`]s, are solved
//! ([`solve`]), their fits tested ([`verdict`]) and run in order
//! ([`pipeline`]), with the warnings of [`plausible`]; a simulated time
//! series is made again from the run's result when it is wanted whole
//! ([`replay`]).

pub mod aggregate;
pub mod attitude;
pub mod data;
pub mod datafile;
pub mod filtered;
pub mod jacobian;
pub mod motion;
pub mod pipeline;
pub mod plausible;
pub mod problem;
pub mod recording;
pub mod replay;
pub mod solve;
pub mod statespace;
pub mod tape;
pub mod verdict;
