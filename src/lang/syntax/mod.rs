//! Syntax: the pest grammar (`grammar/cal.pest`) and the spanned AST.
//!
//! Parsing never panics: syntax errors become [`Diagnostic`]s and parsing
//! resumes at the next top-level declaration, so one run reports every
//! syntax error of a file.

pub mod ast;
mod parser;

pub use parser::{MAX_NESTING, parse, parse_expr, parse_unit};
