//! A file as a flat sequence of tokens, each with the grammar rules that
//! contain it: the generic view of the parse tree that the formatter works
//! from.
//!
//! pest's tree has a pair for every rule, but none for the literals of the
//! grammar (`=`, `{`, `show`, `on`): those are read from the text between a
//! pair's children, so a new keyword or bracket in `grammar/cal.pest` needs
//! no change here. Rules written atomic in the grammar (`@{` or `${`: names,
//! numbers, strings, `-1` in a schedule) are one token each.

use super::grammar::{CalParser, Rule};
use pest::Parser as _;
use pest::iterators::Pair;
use std::collections::HashSet;
use std::sync::OnceLock;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TokenKind {
    /// A name, keyword, number, string, unit name or schedule value.
    Word,
    /// An operator or other punctuation (`=`, `+`, `..`, `:`, `'`).
    Punct,
    /// `(`, `[` or `{`.
    Open,
    /// `)`, `]` or `}`.
    Close,
    Comma,
    /// `# ...` up to the end of the line (without the line end).
    Comment,
}

/// One token, where it is and what contains it.
#[derive(Debug, Clone)]
pub(crate) struct Token {
    /// Byte range in the text.
    pub start: usize,
    pub end: usize,
    pub kind: TokenKind,
    /// The rules of the pairs that contain the token, outermost first (the
    /// token's own pair last if it is one), each with the pair's index in
    /// the order the pairs start, which tells two rows or cells apart.
    pub path: Vec<(Rule, u32)>,
    /// The token is a whole pair (the last of `path`), not a literal
    /// written between a pair's children.
    pub pair: bool,
    /// Line ends between the previous token and this one.
    pub newlines: usize,
    /// Whitespace between the previous token and this one.
    pub space: bool,
    /// The token starts a statement: a top-level item, or a child of a rule
    /// written between that rule's own `{` and `}` (a stage item, a row, a
    /// setting, the result of a function block).
    pub stmt: bool,
}

impl Token {
    /// The rule of the innermost pair containing the token.
    pub fn rule(&self) -> Option<Rule> {
        self.path.last().map(|p| p.0)
    }

    pub fn text<'t>(&self, text: &'t str) -> &'t str {
        text.get(self.start..self.end).unwrap_or("")
    }
}

/// The tokens of a file that parses with the grammar's `file` rule; `None`
/// if it does not.
pub(crate) fn tokens(text: &str) -> Option<Vec<Token>> {
    let mut pairs = CalParser::parse(Rule::file, text).ok()?;
    let file = pairs.next()?;
    let mut w = Walker { text, out: Vec::new(), newlines: 0, space: false, stmt_next: false, next_id: 0 };
    let mut path = Vec::new();
    w.pair(file, &mut path);
    // Comments after the last item are in no pair's span.
    let end = w.out.last().map_or(0, |t| t.end);
    w.gap(end, text.len(), &path, None);
    Some(w.out)
}

/// Rules written `@{ }` or `${ }` in the grammar: one token each.
fn atomic_rules() -> &'static HashSet<String> {
    static ATOMIC: OnceLock<HashSet<String>> = OnceLock::new();
    ATOMIC.get_or_init(|| {
        let grammar = include_str!("../../../grammar/cal.pest");
        grammar
            .lines()
            .filter_map(|l| {
                let (name, rest) = l.split_once('=')?;
                let name = name.trim();
                let rest = rest.trim_start();
                let atomic = rest.starts_with("@{") || rest.starts_with("${");
                let is_name = !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
                (atomic && is_name).then(|| name.to_string())
            })
            .collect()
    })
}

fn is_word_char(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

struct Walker<'t> {
    text: &'t str,
    out: Vec<Token>,
    newlines: usize,
    space: bool,
    stmt_next: bool,
    next_id: u32,
}

impl Walker<'_> {
    fn push(&mut self, start: usize, end: usize, kind: TokenKind, path: &[(Rule, u32)], pair: bool) {
        let stmt = kind != TokenKind::Comment && std::mem::take(&mut self.stmt_next);
        self.out.push(Token {
            start,
            end,
            kind,
            path: path.to_vec(),
            pair,
            newlines: std::mem::take(&mut self.newlines),
            space: std::mem::take(&mut self.space),
            stmt,
        });
    }

    fn pair(&mut self, p: Pair<Rule>, path: &mut Vec<(Rule, u32)>) {
        let rule = p.as_rule();
        let id = self.next_id;
        self.next_id += 1;
        path.push((rule, id));
        let span = p.as_span();
        let (start, end) = (span.start(), span.end());
        let mut children = p.into_inner().peekable();
        let atomic = atomic_rules().contains(&format!("{rule:?}"));
        if children.peek().is_none() || atomic {
            if atomic {
                if start < end {
                    self.push(start, end, TokenKind::Word, path, true);
                }
            } else {
                // An operator: its text, read as literals of its own pair.
                let first = self.out.len();
                self.gap(start, end, path, None);
                if self.out.len() == first + 1 {
                    self.out[first].pair = true;
                }
            }
            path.pop();
            return;
        }
        let mut at = start;
        let mut braces = 0i32;
        for child in children {
            let cs = child.as_span();
            self.gap(at, cs.start(), path, Some(&mut braces));
            if rule == Rule::file || braces > 0 {
                self.stmt_next = true;
            }
            at = cs.end();
            self.pair(child, path);
            // A child that starts no token (an empty `EOI`) starts no statement.
            self.stmt_next = false;
        }
        self.gap(at, end, path, Some(&mut braces));
        path.pop();
    }

    /// The literals, comments and whitespace of `text[from..to]`, the part of
    /// the pair at the end of `path` between its children.
    fn gap(&mut self, from: usize, to: usize, path: &[(Rule, u32)], mut braces: Option<&mut i32>) {
        let Some(s) = self.text.get(from..to) else { return };
        let mut chars = s.char_indices().peekable();
        while let Some((i, c)) = chars.next() {
            let start = from + i;
            match c {
                '\n' => {
                    self.newlines += 1;
                    self.space = true;
                }
                c if c.is_whitespace() || c == '\u{FEFF}' => self.space = true,
                '#' => {
                    let mut end = s.len();
                    while let Some(&(j, d)) = chars.peek() {
                        if d == '\n' {
                            end = j;
                            break;
                        }
                        chars.next();
                    }
                    let comment = &s[i..end];
                    let end = from + i + comment.trim_end().len();
                    self.push(start, end, TokenKind::Comment, path, false);
                }
                '(' | '[' | '{' => {
                    if c == '{'
                        && let Some(b) = braces.as_deref_mut()
                    {
                        *b += 1;
                    }
                    self.push(start, start + 1, TokenKind::Open, path, false);
                }
                ')' | ']' | '}' => {
                    if c == '}'
                        && let Some(b) = braces.as_deref_mut()
                    {
                        *b -= 1;
                    }
                    self.push(start, start + 1, TokenKind::Close, path, false);
                }
                ',' => self.push(start, start + 1, TokenKind::Comma, path, false),
                c => {
                    let word = is_word_char(c);
                    let mut end = start + c.len_utf8();
                    while let Some(&(j, d)) = chars.peek() {
                        let same = if word {
                            is_word_char(d)
                        } else {
                            !(is_word_char(d) || d.is_whitespace() || "()[]{},#\"".contains(d))
                        };
                        if !same {
                            break;
                        }
                        end = from + j + d.len_utf8();
                        chars.next();
                    }
                    let kind = if word { TokenKind::Word } else { TokenKind::Punct };
                    self.push(start, end, kind, path, false);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn show(text: &str) -> Vec<String> {
        tokens(text)
            .expect("parses")
            .iter()
            .map(|t| format!("{}{}{:?}", if t.stmt { "^" } else { "" }, t.text(text), t.rule().expect("rule")))
            .collect()
    }

    #[test]
    fn literals_operators_and_atoms_are_tokens_with_their_rules() {
        let t = show("param b[x] = -2 m/s^2 show ug # c\nstage s on p { observe y }");
        let want = [
            "^paramkw_param",
            "bident",
            "[labels",
            "xlabel",
            "]labels",
            "=param_decl",
            "-neg_op",
            "2number",
            "munit_name",
            "/unit_mul",
            "sunit_name",
            "^unit_term",
            "2unit_exp",
            "showshow_opt",
            "ugunit_name",
            "# cunit_term",
            "^stagekw_stage",
            "sident",
            "onstage_on",
            "pident",
            "{stage_decl",
            "^observekw_observe",
            "ypath",
            "}stage_decl",
        ];
        assert_eq!(t, want);
    }

    #[test]
    fn atomic_rules_are_read_from_the_grammar() {
        let a = atomic_rules();
        for r in ["ident", "number", "string", "signed_number", "path", "keep_mark", "kw_param"] {
            assert!(a.contains(r), "{r}");
        }
        assert!(!a.contains("expr") && !a.contains("unit"));
    }
}
