//! Diagnostics as Python exceptions: `calc.ModelError` for the model (its
//! text, `set=` overrides), `calc.DataError` for data, recordings and
//! requests such as an unknown stage. Both are defined in Python
//! (`calc/_errors.py`) and carry the rendered text as their message and the
//! structured diagnostics (`calc check --format json`) as `.diagnostics`.

use calc::Diagnostic;
use calc::base::diagnostic::{Kind, render_all};
use calc::base::source::Sources;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

/// Which Python exception a set of diagnostics raises.
#[derive(Clone, Copy)]
pub enum Class {
    Model,
    Data,
}

impl Class {
    /// Data when every diagnostic is about data or files, as the command
    /// line's exit code 2; the model otherwise.
    pub fn of(diags: &[Diagnostic]) -> Class {
        if !diags.is_empty() && diags.iter().all(|d| matches!(d.kind, Kind::Data | Kind::Io)) {
            Class::Data
        } else {
            Class::Model
        }
    }
}

/// An error that is yet to become a Python exception (it needs the GIL).
pub struct Failure {
    pub class: Class,
    pub rendered: String,
    pub json: String,
}

impl Failure {
    pub fn new(diags: &[Diagnostic], sources: &Sources) -> Failure {
        let json = serde_json::Value::Array(diags.iter().map(|d| d.to_json(sources)).collect()).to_string();
        Failure { class: Class::of(diags), rendered: render_all(diags, sources).trim_end().to_string(), json }
    }

    pub fn one(d: Diagnostic, sources: &Sources) -> Failure {
        Failure::new(&[d], sources)
    }

    /// A request that names nothing in a file (an unknown stage, a bad shard).
    pub fn data(message: impl Into<String>) -> Failure {
        Failure::one(Diagnostic::error(Kind::Data, message.into()), &Sources::default())
    }

    pub fn into_py(self, py: Python<'_>) -> PyErr {
        let name = match self.class {
            Class::Model => "ModelError",
            Class::Data => "DataError",
        };
        let made = py
            .import("calc._errors")
            .and_then(|m| m.getattr(name))
            .and_then(|cls| cls.call1((self.rendered.clone(), self.json)));
        match made {
            Ok(e) => PyErr::from_value(e),
            Err(_) => PyRuntimeError::new_err(self.rendered),
        }
    }
}

/// Turns a `Result<T, Failure>` into a Python result.
pub fn raise<T>(py: Python<'_>, r: Result<T, Failure>) -> PyResult<T> {
    r.map_err(|f| f.into_py(py))
}
