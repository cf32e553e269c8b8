//! Layer 4: results leave calc: reports (JSON schema and text tables),
//! plots, calibration files, corrected data and exports. Formatting only:
//! every number here was computed by a layer below.

pub mod apply;
pub mod calfile;
pub mod decimate;
pub mod export;
pub mod html;
pub mod noise;
#[cfg(feature = "plot")]
pub mod plot;
pub mod report;
