//! Syntax: the pest grammar (`grammar/cal.pest`) and the spanned AST.
//!
//! Parsing never panics: syntax errors become [`Diagnostic`]s and parsing
//! resumes at the next top-level declaration, so one run reports every
//! syntax error of a file.
//!
//! - `parse.rs`: the entry points and error recovery;
//! - `expected.rs`: syntax errors in words (what was expected, what found);
//! - `build.rs`: pest pairs to [`ast`] nodes;
//! - `grammar.rs`: the parser pest generates, and the keywords;
//! - `tokens.rs`: a parsed file as tokens with the rules containing them
//!   (what the formatter reads).
//!
//! [`Diagnostic`]: crate::base::diagnostic::Diagnostic

pub mod ast;
mod build;
mod expected;
mod grammar;
mod parse;
pub(crate) mod tokens;

pub(crate) use grammar::Rule;

pub use parse::{parse, parse_expr, parse_unit};

/// Deepest bracket nesting accepted; deeper input is refused before parsing
/// so that no recursive phase can exhaust the stack.
pub const MAX_NESTING: usize = 32;

/// Most operands in one chain (`a + b + ...`) and most prefix or postfix
/// operators on one operand. With [`MAX_NESTING`] these bound the depth of
/// any syntax tree, so no recursive phase (or drop) can exhaust the stack.
const MAX_CHAIN: usize = 100;
const MAX_AFFIX: usize = 8;
