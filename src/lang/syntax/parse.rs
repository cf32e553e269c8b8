//! From text to [`File`]: the pest entry points and error recovery.
//!
//! A file is parsed one top-level item at a time; after a syntax error
//! parsing resumes at the next line that starts with a declaration keyword.
//! Bracket nesting is bounded before pest runs.

use super::MAX_NESTING;
use super::ast::*;
use super::build::Builder;
use super::expected::syntax_error;
use super::grammar::{CalParser, ITEM_KEYWORDS, Rule, parse_rule};
use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Span};
use pest::Parser as _;

/// Parses a lone expression (a `--set` value).
pub fn parse_expr(file: FileId, text: &str) -> Result<Expr, Diagnostic> {
    if let Some(d) = check_nesting(file, text) {
        return Err(d);
    }
    match parse_rule(Rule::expr_entry, text) {
        Ok(mut pairs) => {
            let b = Builder::new(file, 0);
            let entry = pairs.next().ok_or_else(|| Diagnostic::bug("empty parse"))?;
            let e = entry.into_inner().next().ok_or_else(|| Diagnostic::bug("empty expression"))?;
            b.expr(e)
        }
        Err(e) => Err(syntax_error(file, text, 0, &e).0),
    }
}

/// Parses a unit written on its own (`m/s^2`, or `1` for dimensionless, as
/// in a declaration), as in a data file header.
pub fn parse_unit(file: FileId, text: &str) -> Result<UnitExpr, Diagnostic> {
    match CalParser::parse(Rule::unit_entry, text) {
        Ok(mut pairs) => {
            let b = Builder::new(file, 0);
            let entry = pairs.next().ok_or_else(|| Diagnostic::bug("empty parse"))?;
            let u = entry.into_inner().next().ok_or_else(|| Diagnostic::bug("empty unit"))?;
            b.unit(u)
        }
        Err(_) => {
            let names: Vec<&str> = crate::base::units::UNITS.iter().map(|u| u.0).collect();
            Err(Diagnostic::error(Kind::Unit, format!("`{text}` is not a unit"))
                .with_note(format!("units are built from {}", names.join(", "))))
        }
    }
}

/// Parses one file. Returns the items that parsed and every syntax error.
pub fn parse(file: FileId, text: &str) -> (File, Vec<Diagnostic>) {
    let mut items = Vec::new();
    let mut diags = Vec::new();
    if let Some(d) = check_nesting(file, text) {
        return (File { items }, vec![d]);
    }
    let mut pos = 0;
    loop {
        pos = skip_trivia(text, pos);
        if pos >= text.len() {
            break;
        }
        match parse_rule(Rule::item_entry, &text[pos..]) {
            Ok(mut pairs) => {
                let Some(entry) = pairs.next() else { break };
                let Some(item) = entry.into_inner().next() else { break };
                let end = pos + item.as_span().end();
                let b = Builder::new(file, pos);
                match b.item(item) {
                    Ok(it) => items.push(it),
                    Err(d) => diags.push(d),
                }
                if end <= pos {
                    break;
                }
                pos = end;
            }
            Err(e) => {
                let (d, err_at) = syntax_error(file, text, pos, &e);
                diags.push(d);
                match resync(text, pos, err_at) {
                    Some(next) => pos = next,
                    None => break,
                }
            }
        }
    }
    (File { items }, diags)
}

fn check_nesting(file: FileId, text: &str) -> Option<Diagnostic> {
    let mut depth = 0usize;
    let mut in_comment = false;
    let mut in_string = false;
    for (i, c) in text.char_indices() {
        match c {
            '\n' => {
                in_comment = false;
                in_string = false;
            }
            _ if in_comment => {}
            '"' => in_string = !in_string,
            _ if in_string => {}
            '#' => in_comment = true,
            '(' | '[' | '{' => {
                depth += 1;
                if depth > MAX_NESTING {
                    return Some(
                        Diagnostic::error(Kind::Syntax, format!("brackets nested more than {MAX_NESTING} deep"))
                            .at(Span::new(file, i, i + 1), "too deep")
                            .with_help("split the expression with `let` bindings"),
                    );
                }
            }
            ')' | ']' | '}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    None
}

/// Skips whitespace and comments.
fn skip_trivia(text: &str, mut pos: usize) -> usize {
    let bytes = text.as_bytes();
    while pos < bytes.len() {
        match bytes[pos] {
            b' ' | b'\t' | b'\r' | b'\n' => pos += 1,
            b'#' => {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
            }
            _ => {
                if text[pos..].starts_with('\u{FEFF}') {
                    pos += '\u{FEFF}'.len_utf8();
                } else {
                    break;
                }
            }
        }
    }
    pos
}

/// Where to parse again after an item starting at `item` failed at `from`:
/// the line of `from` itself when the failure is its first word and that
/// is an unindented top-level keyword (the item before ended early, as in
/// `param a = 0 show` followed by the next declaration, which has errors
/// of its own to report), else the start of the first line after `from`
/// that begins, unindented, with a top-level keyword.
fn resync(text: &str, item: usize, from: usize) -> Option<usize> {
    let from = from.min(text.len());
    let own = text[..from].rfind('\n').map_or(0, |i| i + 1);
    if own == from && own > item && starts_with_keyword(&text[own..]) {
        return Some(own);
    }
    let mut line_start = text[from..].find('\n').map(|i| from + i + 1)?;
    while line_start < text.len() {
        let line = &text[line_start..];
        if starts_with_keyword(line) {
            return Some(line_start);
        }
        line_start = match line.find('\n') {
            Some(i) => line_start + i + 1,
            None => return None,
        };
    }
    None
}

/// Whether `line` begins, unindented, with a top-level keyword.
fn starts_with_keyword(line: &str) -> bool {
    let word: String = line.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
    ITEM_KEYWORDS.contains(&word.as_str())
}
