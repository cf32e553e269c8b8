//! Tokens to lines: where lines break (where the user broke them), how far
//! each is indented, and the spaces between the tokens of a line.

use crate::lang::syntax::Rule;
use crate::lang::syntax::tokens::{Token, TokenKind};

/// One line of the output.
#[derive(Debug, Clone, Default)]
pub(super) struct Line {
    pub indent: usize,
    /// Spaces after the indentation (right-aligned schedule labels).
    pub lead: usize,
    /// A blank line was written before this one.
    pub blank_before: bool,
    /// The code tokens, by index, and the spaces before each (the first's
    /// is unused).
    pub toks: Vec<usize>,
    pub gaps: Vec<usize>,
    /// A comment ending the line, or alone on it.
    pub comment: Option<usize>,
    /// Where a trailing comment was, as a column relative to the line's
    /// indentation (what alignment keeps when there is room).
    pub comment_col: usize,
    /// The column a trailing comment is written at (set by alignment).
    pub comment_at: usize,
}

impl Line {
    /// Width of the code, indentation included.
    pub fn code_width(&self, text: &str, toks: &[Token]) -> usize {
        self.indent + self.lead + self.width_of(text, toks, 0, self.toks.len())
    }

    /// Width of the code tokens `from..to` with the spaces between them.
    pub fn width_of(&self, text: &str, toks: &[Token], from: usize, to: usize) -> usize {
        (from..to).map(|k| if k == from { 0 } else { self.gaps[k] } + chars(toks[self.toks[k]].text(text))).sum()
    }
}

pub(super) fn chars(s: &str) -> usize {
    s.chars().count()
}

/// An open bracket: the indentation of lines inside it and of a line that
/// starts with its closing bracket.
struct Open {
    brace: bool,
    inside: usize,
    close: usize,
}

/// Breaks the tokens into lines where the text has line breaks, and sets
/// indentation and spaces.
pub(super) fn lines(text: &str, toks: &[Token]) -> Vec<Line> {
    let mut out: Vec<Line> = Vec::new();
    let mut stack: Vec<Open> = Vec::new();
    for (i, t) in toks.iter().enumerate() {
        if i == 0 || t.newlines > 0 {
            let indent = if t.kind == TokenKind::Comment { comment_indent(toks, i, &stack) } else { indent(t, &stack) };
            out.push(Line { indent, blank_before: !out.is_empty() && t.newlines > 1, ..Line::default() });
        }
        let Some(line) = out.last_mut() else { continue };
        if t.kind == TokenKind::Comment {
            line.comment = Some(i);
            let (col, line_indent) = column(text, t.start);
            line.comment_col = (col - line_indent) + line.indent;
            continue;
        }
        if t.kind == TokenKind::Close {
            stack.pop();
        }
        let gap = match line.toks.last() {
            Some(&p) => space(text, &toks[p], t),
            None => 0,
        };
        line.toks.push(i);
        line.gaps.push(gap);
        if t.kind == TokenKind::Open {
            let col = line.code_width(text, toks);
            let hanging = toks.get(i + 1).is_none_or(|n| n.newlines > 0 || n.kind == TokenKind::Comment);
            let open = if t.text(text) == "{" {
                let depth = stack.iter().filter(|o| o.brace).count();
                Open { brace: true, inside: 2 * (depth + 1), close: 2 * depth }
            } else if hanging {
                Open { brace: false, inside: line.indent + 2, close: line.indent }
            } else {
                Open { brace: false, inside: col, close: col.saturating_sub(1) }
            };
            stack.push(open);
        }
    }
    // No blank line after an opening brace or before a closing one: the
    // lines say so themselves, so that alignment (whose runs a blank line
    // ends) and rendering agree, and a second formatting changes nothing.
    for k in 1..out.len() {
        let opens =
            out[k - 1].toks.last().is_some_and(|&t| toks[t].kind == TokenKind::Open && toks[t].text(text) == "{");
        let closes = out[k].toks.first().is_some_and(|&t| toks[t].text(text) == "}");
        if opens || closes {
            out[k].blank_before = false;
        }
    }
    out
}

/// The indentation of a line that starts with `t`.
fn indent(t: &Token, stack: &[Open]) -> usize {
    match (t.kind, stack.last()) {
        (TokenKind::Close, Some(o)) => o.close,
        (_, None) => {
            if t.stmt {
                0
            } else {
                2
            }
        }
        (_, Some(o)) if o.brace => {
            if t.stmt {
                o.inside
            } else {
                o.inside + 2
            }
        }
        (_, Some(o)) => o.inside,
    }
}

/// A comment alone on its line is indented as the code after it, or as
/// the inside of a block it ends.
fn comment_indent(toks: &[Token], i: usize, stack: &[Open]) -> usize {
    match toks[i..].iter().find(|t| t.kind != TokenKind::Comment) {
        None => 0,
        Some(t) if t.kind == TokenKind::Close => stack.last().map_or(0, |o| o.inside),
        Some(t) => indent(t, stack),
    }
}

/// 0-based (column, indentation of its line) of a byte offset, in characters.
pub(super) fn column(text: &str, at: usize) -> (usize, usize) {
    let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = &text[start..at];
    (chars(line), chars(line) - chars(line.trim_start()))
}

fn is(t: &Token, r: Rule) -> bool {
    t.rule() == Some(r)
}

/// The outermost unit containing a token (a unit may hold another in `sqrt(...)`).
fn unit_of(t: &Token) -> Option<u32> {
    t.path.iter().find(|p| p.0 == Rule::unit).map(|p| p.1)
}

/// Spaces between two tokens on one line: what the rules containing them
/// call for, and the user's choice (none or one) where no rule says.
pub(super) fn space(text: &str, a: &Token, b: &Token) -> usize {
    use TokenKind::*;
    let (at, bt) = (a.text(text), b.text(text));
    let keep = usize::from(b.space);
    if a.kind == Open && at != "{" {
        return 0;
    }
    if b.kind == Close && bt != "}" {
        return 0;
    }
    if at == "{" && bt == "}" {
        return 0;
    }
    if at == "{" || bt == "{" || bt == "}" {
        return 1;
    }
    if b.kind == Comma {
        return 0;
    }
    if a.kind == Comma {
        return 1;
    }
    // `m * s` after a number may be spaced to show that it is one unit.
    for t in [a, b] {
        if is(t, Rule::unit_mul) && t.text(text) == "*" {
            return usize::from(t.space || next_spaced(text, t));
        }
    }
    if unit_of(a).is_some() && unit_of(a) == unit_of(b) {
        return 0;
    }
    if b.kind == Open {
        return match b.rule() {
            Some(Rule::call_args | Rule::index | Rule::labels | Rule::param_ref | Rule::fn_decl) => 0,
            _ if is(a, Rule::neg_op) => 0,
            Some(
                Rule::paren
                | Rule::paren_cell
                | Rule::vector_lit
                | Rule::int_list
                | Rule::bounds_opt
                | Rule::schedule_decl,
            ) => 1,
            _ => keep,
        };
    }
    // A negated exponent keeps the user's space: in `1 s^- 1` the space is
    // what makes `^` a power of the quantity (`1 s^-1` is a unit).
    if is(a, Rule::neg_op) && a.path.iter().any(|p| p.0 == Rule::power) {
        return keep;
    }
    if is(b, Rule::transpose) || is(a, Rule::neg_op) {
        return 0;
    }
    for t in [a, b] {
        if is(t, Rule::pow_op) {
            return usize::from(t.text(text) != "^");
        }
    }
    if [a, b].iter().any(|t| is(t, Rule::add_op) || is(t, Rule::mul_op) || is(t, Rule::cmp_op)) {
        return 1;
    }
    if bt == ".." || at == ".." {
        let range = if bt == ".." { b } else { a };
        return match range.rule() {
            Some(Rule::label_range | Rule::int_range) => 0,
            Some(Rule::stage_over) => 1,
            _ => usize::from(range.space || next_spaced(text, range)),
        };
    }
    if bt == ":" && !b.pair {
        return match b.rule() {
            Some(Rule::row | Rule::observe_stmt) => 0,
            Some(Rule::control_decl | Rule::measure_decl | Rule::correct_decl) => 1,
            _ => keep,
        };
    }
    if at == ":" || ["=", "~"].contains(&at) || ["=", "~"].contains(&bt) {
        return 1;
    }
    if (a.kind == Word || a.kind == Close) && b.kind == Word {
        return 1;
    }
    keep
}

/// Whether whitespace follows the token in the text.
fn next_spaced(text: &str, t: &Token) -> bool {
    text[t.end..].chars().next().is_some_and(char::is_whitespace)
}

/// The lines as text, each ended by `eol`.
pub(super) fn render(text: &str, toks: &[Token], lines: &[Line], eol: &str) -> String {
    let mut out = String::new();
    for (k, l) in lines.iter().enumerate() {
        let prev_opens = k > 0
            && lines[k - 1].toks.last().is_some_and(|&t| toks[t].kind == TokenKind::Open && toks[t].text(text) == "{");
        let closes = l.toks.first().is_some_and(|&t| toks[t].text(text) == "}");
        if l.blank_before && !prev_opens && !closes {
            out.push_str(eol);
        }
        let mut s = String::new();
        s.extend(std::iter::repeat_n(' ', l.indent + l.lead));
        for (j, &t) in l.toks.iter().enumerate() {
            if j > 0 {
                s.extend(std::iter::repeat_n(' ', l.gaps[j]));
            }
            s.push_str(toks[t].text(text));
        }
        if let Some(c) = l.comment {
            if !l.toks.is_empty() {
                let w = chars(&s);
                s.extend(std::iter::repeat_n(' ', l.comment_at.max(w + 1) - w));
            }
            s.push_str(toks[c].text(text));
        }
        out.push_str(s.trim_end());
        out.push_str(eol);
    }
    out
}
