//! Layer 1: the `.cal` language. Text is parsed ([`syntax`]), checked
//! ([`check`]) and becomes a [`model::Model`] of plain data whose expressions
//! are [`ir`]; [`loader`] reads files and imports.

pub mod check;
pub mod ir;
pub mod loader;
pub mod model;
pub mod syntax;
