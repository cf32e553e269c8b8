//! `calc._native`: the calc library for Python. The Python package `calc`
//! (python/python/calc) wraps it in pandas frames and documented classes;
//! this module keeps to the library's own types, numbers as numpy arrays
//! and reports as the JSON text the command line prints.

mod errors;
mod frames;
mod model;

use pyo3::prelude::*;

#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<model::Model>()?;
    m.add_class::<model::Run>()?;
    m.add_function(wrap_pyfunction!(model::load, m)?)?;
    m.add_function(wrap_pyfunction!(model::loads, m)?)?;
    m.add_function(wrap_pyfunction!(model::mc_merge, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
