//! Layer 1: the `.cal` language. Text is parsed ([`syntax`]), checked
//! ([`check`]) and becomes a [`model::Model`] of plain data whose expressions
//! are [`ir`]; [`loader`] reads files and imports; [`format`](mod@format) lays text
//! out canonically; [`symbols`] says what is declared where (for editors).

pub mod check;
pub mod format;
pub mod ir;
pub mod loader;
pub mod model;
pub mod symbols;
pub mod syntax;
