//! The formatter (`calc fmt`): one canonical layout of `.cal` text.
//!
//! It is conservative. It keeps every token in its order and every line
//! break the user chose, and decides only the whitespace between tokens:
//!
//! - indentation, two spaces per brace level, continuation lines two more
//!   (or under the first token after an open bracket that has one on its
//!   line);
//! - one space or none between tokens, by the rules that contain them
//!   (`layout.rs`), so `f(x)`, `b[x]`, `m/s^2`, `g^2`, `a + b`, `1: 0`;
//! - at most one blank line, none at the start or end of a block, no
//!   trailing whitespace, one line end at the end of the file;
//! - columns (`align.rs`): schedule rows' cells, the rows of a matrix written
//!   one row a line, the `=` of consecutive `param` and `const` lines (and
//!   of other statements of one kind that the user lined up), and trailing
//!   comments of consecutive lines.
//!
//! It reads the parse tree only through `syntax::tokens`, where the
//! literals of the grammar are text between pairs, so new keywords need no
//! change here. A file with a syntax error is refused with
//! its diagnostics. The result is parsed again and its syntax tree, spans
//! aside, must be the input's: formatting never changes what a file means,
//! and if it would, that is an internal error and nothing is written.

mod align;
mod layout;

use crate::base::diagnostic::Diagnostic;
use crate::base::source::FileId;
use crate::lang::loader::lone_cr_to_lf;
use crate::lang::syntax::{self, tokens};

/// Formats the text of one model file (`file` names it in diagnostics).
/// `Err` holds the syntax errors of a file that does not parse.
pub fn format(file: FileId, text: &str) -> Result<String, Vec<Diagnostic>> {
    let text = lone_cr_to_lf(text.to_string());
    let (before, diags) = syntax::parse(file, &text);
    if !diags.is_empty() {
        return Err(diags);
    }
    let toks = tokens::tokens(&text)
        .ok_or_else(|| vec![Diagnostic::bug("the file parses item by item but not as a whole")])?;
    let mut lines = layout::lines(&text, &toks);
    align::columns(&text, &toks, &mut lines);
    let crlf = text.find('\n').is_some_and(|i| text[..i].ends_with('\r'));
    let mut out = String::with_capacity(text.len());
    if text.starts_with('\u{FEFF}') {
        out.push('\u{FEFF}');
    }
    out.push_str(&layout::render(&text, &toks, &lines, if crlf { "\r\n" } else { "\n" }));
    let (after, diags) = syntax::parse(file, &out);
    if !diags.is_empty() || strip_spans(&format!("{before:?}")) != strip_spans(&format!("{after:?}")) {
        return Err(vec![Diagnostic::bug("formatting would change what the file means; it was left as it was")]);
    }
    Ok(out)
}

/// A `Debug` rendering with every [`Span`](crate::base::source::Span)
/// replaced by `Span`: two syntax trees (or checked models) that differ only
/// in where things are written compare equal.
pub fn strip_spans(debug: &str) -> String {
    const OPEN: &str = "Span { file: FileId(";
    let mut out = String::with_capacity(debug.len());
    let mut rest = debug;
    while let Some(i) = rest.find(OPEN) {
        out.push_str(&rest[..i]);
        out.push_str("Span");
        rest = &rest[i..];
        match rest.find('}') {
            Some(j) => rest = &rest[j + 1..],
            None => rest = "",
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fmt(text: &str) -> String {
        match format(FileId(0), text) {
            Ok(s) => s,
            Err(d) => panic!("{d:?}"),
        }
    }

    #[test]
    fn spacing_follows_the_rules_that_contain_the_tokens() {
        let got = fmt("const  a=f (1,2)*b [ 1 ]'+ -c ^ 2+[1,2] .^ 2\nparam b[ x,y ]=0 m / s ^ 2 show ug\n");
        assert_eq!(got, "const a = f(1, 2) * b[1]' + -c^2 + [1, 2] .^ 2\nparam b[x, y] = 0 m/s^2 show ug\n");
    }

    #[test]
    fn indentation_blank_lines_and_comments() {
        let got = fmt("\n\n# head\nstage s on p {\n\n      observe y   # why\n# inner\n\n\n estimate b\n\n}\n\n\n");
        assert_eq!(got, "# head\nstage s on p {\n  observe y   # why\n  # inner\n\n  estimate b\n}\n");
    }

    #[test]
    fn schedule_cells_and_param_equals_line_up() {
        let got = fmt(
            "schedule p (a, b) unit 45 deg {\n 1: 0 0\n 10: . -1 dwell 2 s # x\n}\nparam ab = 1\nparam c[x] = 2 # c\n",
        );
        let want = "schedule p (a, b) unit 45 deg {\n   1:  0  0\n  10:  . -1 dwell 2 s # x\n}\n\
                    param ab   = 1\nparam c[x] = 2 # c\n";
        assert_eq!(got, want);
    }

    #[test]
    fn matrix_rows_line_up_under_the_bracket() {
        let got = fmt("let m = [[0, a, -b],\n [-c, 0, d],\n   [e, -f, 0]]\n");
        let want = "let m = [[ 0,  a, -b],\n         [-c,  0,  d],\n         [ e, -f,  0]]\n";
        assert_eq!(got, want);
    }

    #[test]
    fn continuation_lines_are_indented() {
        let got = fmt("measure N : m = a +\nb\nnoise 1 m at 1 Hz\nconst x = f(1,\n2)\n");
        assert_eq!(got, "measure N : m = a +\n  b\n  noise 1 m at 1 Hz\nconst x = f(1,\n            2)\n");
    }

    #[test]
    fn a_syntax_error_is_refused_with_its_diagnostic() {
        let e = format(FileId(0), "const a = \nconst b = 1\n").unwrap_err();
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].kind, crate::base::diagnostic::Kind::Syntax);
    }

    #[test]
    fn crlf_and_bom_are_kept() {
        assert_eq!(fmt("\u{FEFF}const a=1\r\nconst b=2\r\n"), "\u{FEFF}const a = 1\r\nconst b = 2\r\n");
    }

    #[test]
    fn strip_spans_removes_positions_only() {
        let s = "Ident { name: \"a\", span: Span { file: FileId(0), start: 3, end: 4 } }";
        assert_eq!(strip_spans(s), "Ident { name: \"a\", span: Span }");
    }
}
