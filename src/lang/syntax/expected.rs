//! Syntax errors as diagnostics: where a failed parse got farthest, what
//! it expected there (in words: "expected `=`", "an expression") and what
//! it found.

use super::grammar::{ITEM_KEYWORDS, RESERVED, Rule, STAGE_KEYWORDS, parse_rule, rule_name};
use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Span};

fn error_pos(e: &pest::error::Error<Rule>) -> usize {
    match e.location {
        pest::error::InputLocation::Pos(p) => p,
        pest::error::InputLocation::Span((s, _)) => s,
    }
}

/// Where a failed parse got farthest, relative to its input: the position,
/// the rules expected there and the printable tokens (pest's parse
/// attempts, or its error position and positives if it has none).
fn farthest(e: &pest::error::Error<Rule>) -> (usize, Vec<Rule>, Vec<String>) {
    let mut rules: Vec<Rule> = match &e.variant {
        pest::error::ErrorVariant::ParsingError { positives, .. } => positives.clone(),
        pest::error::ErrorVariant::CustomError { .. } => Vec::new(),
    };
    let mut at = error_pos(e);
    let mut tokens: Vec<String> = Vec::new();
    if let Some(att) = e.parse_attempts() {
        let far = att.max_position;
        if far >= at {
            if far > at {
                rules.clear();
            }
            at = far;
            for cs in att.call_stacks() {
                if let Some(r) = cs.deepest.get_rule() {
                    rules.push(*r);
                } else if let Some(p) = cs.parent {
                    rules.push(p);
                }
            }
            for t in att.expected_tokens() {
                let token = t.to_string();
                let printable = token.chars().all(|c| c.is_ascii_graphic()) && token != "#" && token != "BUILTIN_RULE";
                if printable && !token.contains("..") {
                    tokens.push(format!("`{token}`"));
                }
            }
        }
    }
    (at, rules, tokens)
}

fn is_word_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

/// The start of the word that `at` is strictly inside of (a word character
/// on either side), if any.
fn inside_word(text: &str, at: usize) -> Option<usize> {
    let (before, after) = (text.get(..at)?, text.get(at..)?);
    if !after.starts_with(is_word_char) || !before.ends_with(is_word_char) {
        return None;
    }
    let len: usize = before.chars().rev().take_while(|c| is_word_char(*c)).map(char::len_utf8).sum();
    Some(at - len)
}

/// A syntax error as a diagnostic, and the absolute position it is at.
pub(super) fn syntax_error(
    file: FileId,
    text: &str,
    offset: usize,
    e: &pest::error::Error<Rule>,
) -> (Diagnostic, usize) {
    let (far, mut rules, mut tokens) = farthest(e);
    let mut at = offset + far;
    // A lookahead that fails after a prefix of a word (the unit `m` tried on
    // `measure`, as in `2` then a newline and `measure`: `m ~ !ident_char`)
    // leaves the farthest attempt inside the word, where nothing is
    // expected. Report at the word's start what the parser expects there:
    // what it expects at the end of the text cut off before the word.
    if let Some(ws) = inside_word(text, at).filter(|ws| *ws >= offset) {
        rules = match &e.variant {
            pest::error::ErrorVariant::ParsingError { positives, .. } if offset + error_pos(e) == ws => {
                positives.clone()
            }
            _ => Vec::new(),
        };
        at = ws;
        tokens.clear();
        if let Err(cut) = parse_rule(Rule::item_entry, &text[offset..ws]) {
            let (far, r, t) = farthest(&cut);
            if offset + far == ws {
                (rules, tokens) = (r, t);
            }
        }
    }
    // Attempts inside the reserved-word check (`!keyword`) reach past a
    // keyword that stands where a name was wanted; report at the keyword.
    let word_start = text[..at.min(text.len())]
        .char_indices()
        .rev()
        .take_while(|(_, c)| c.is_ascii_alphanumeric() || *c == '_')
        .last()
        .map(|(i, _)| i);
    if let Some(ws) = word_start {
        let next_is_word = text[at.min(text.len())..].starts_with(|c: char| c.is_ascii_alphanumeric() || c == '_');
        if RESERVED.contains(&&text[ws..at.min(text.len())]) && !next_is_word && ws >= offset {
            at = ws;
            tokens.clear();
            rules = match &e.variant {
                pest::error::ErrorVariant::ParsingError { positives, .. } if offset + error_pos(e) == ws => {
                    positives.clone()
                }
                _ => vec![Rule::expr],
            };
        }
    }
    rules.retain(|r| !matches!(r, Rule::item_entry | Rule::EOI | Rule::WHITESPACE | Rule::COMMENT));
    let at = at.min(text.len());
    let rest = &text[at..];
    let word_len: usize = rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').map(char::len_utf8).sum();
    let end = if word_len > 0 {
        at + word_len
    } else {
        (at + rest.chars().next().map(char::len_utf8).unwrap_or(0)).min(text.len())
    };
    let span = Span::new(file, at, end);
    // An odd number of quotes before the error on its line: a string
    // that never closes.
    let line_start = text[..at].rfind('\n').map(|i| i + 1).unwrap_or(0);
    let before = &text[line_start..at];
    if before.matches('"').count() % 2 == 1 {
        let open = line_start + before.rfind('"').unwrap_or(0);
        let d = Diagnostic::error(Kind::Syntax, "unterminated string")
            .at(Span::new(file, open, open + 1), "this string has no closing `\"` on its line");
        return (d, open);
    }
    // Resume after the noise, not after the line the parser stopped on,
    // so that the next item is checked too.
    if let Some((d, end)) = missing_rate(file, text, offset, at, &tokens) {
        return (d, end);
    }
    if let Some(d) = spaced_units(file, text, offset, at, &tokens) {
        return (d, at);
    }
    let found = describe_found(text, at);
    let mut expected = describe_expected(&rules, &tokens);
    if expected.is_empty() {
        expected = "a declaration (const, param, let, fn, measure, schedule, stage, ...)".into();
    }
    let mut d = Diagnostic::error(Kind::Syntax, format!("expected {expected}, found {found}"))
        .at(span, format!("expected {expected}"));
    if let Some((open, c)) = unclosed_bracket(text, offset, at) {
        let close = match c {
            '(' => ")",
            '[' => "]",
            _ => "}",
        };
        if tokens.iter().any(|t| t.trim_matches('`') == close) {
            d = d.with_label(Span::new(file, open, open + 1), format!("unclosed `{c}`"));
        }
    }
    if word_len > 0 {
        let word = &rest[..word_len];
        let at_statement_start = before.trim().is_empty() || before.trim_end().ends_with('{');
        let is_keyword = ITEM_KEYWORDS.contains(&word) || STAGE_KEYWORDS.contains(&word);
        let kws: &[&str] = if rules.contains(&Rule::kw_observe) { STAGE_KEYWORDS } else { ITEM_KEYWORDS };
        let wants_unit = rules.iter().any(|r| matches!(r, Rule::unit | Rule::unit_name | Rule::unit_term))
            || tokens.iter().any(|t| t == "`m`");
        if at_statement_start && !is_keyword {
            if let Some(k) = crate::base::suggest::closest(word, kws.iter().copied()) {
                d = d.with_help(format!("did you mean `{k}`?"));
            }
        } else if wants_unit && !is_keyword && word.chars().all(|c| c.is_ascii_alphabetic()) {
            let names: Vec<&str> = crate::base::units::UNITS.iter().map(|u| u.0).collect();
            if let Some(u) = crate::base::suggest::closest(word, names.iter().copied()) {
                d = d.with_help(format!("did you mean the unit `{u}`?"));
            }
            d = d.with_note(format!("known units: {}", names.join(", ")));
        }
    }
    (d, at)
}

/// The end of the last code before `at` (from `from` on): trailing
/// whitespace and comments left out.
fn code_end_before(text: &str, from: usize, at: usize) -> usize {
    let mut end = at;
    loop {
        let trimmed = text[from..end].trim_end();
        end = from + trimmed.len();
        // A comment on the last line: cut at its `#` (outside strings).
        let line_start = text[..end].rfind('\n').map_or(0, |i| i + 1).max(from);
        let mut in_string = false;
        let hash = text[line_start..end].char_indices().find(|(_, c)| {
            if *c == '"' {
                in_string = !in_string;
            }
            *c == '#' && !in_string
        });
        match hash {
            Some((i, _)) => end = line_start + i,
            None => return end,
        }
    }
}

/// `noise SIGMA` with no `at RATE` after it: the parser only finds out
/// on the next line, at whatever comes there. Report at the noise itself.
fn missing_rate(file: FileId, text: &str, offset: usize, at: usize, tokens: &[String]) -> Option<(Diagnostic, usize)> {
    if !tokens.iter().any(|t| t == "`at`") {
        return None;
    }
    let end = code_end_before(text, offset, at);
    let before = &text[offset..end];
    // `repeat` wants `at most`; otherwise only a noise wants `at`, and the
    // last `noise` word before the error starts it.
    if before.ends_with("repeat") {
        let start = end - "repeat".len();
        let d = Diagnostic::error(Kind::Syntax, "expected `at most N` after `repeat`")
            .at(
                Span::new(file, at, (at + text[at..].chars().next().map_or(0, char::len_utf8)).min(text.len())),
                "expected `at most N`",
            )
            .with_label(Span::new(file, start, end), "a repeat says how often at most")
            .with_help("`repeat at most 3 until COND { ... }`");
        return Some((d, at));
    }
    let start = offset
        + before.rmatch_indices("noise").map(|(i, _)| i).find(|i| {
            let pre = before[..*i].chars().next_back();
            let post = before[i + 5..].chars().next();
            !pre.is_some_and(is_word_char) && post.is_some_and(|c| c.is_whitespace())
        })?;
    let clause = &text[start..end];
    let clause = clause.split_whitespace().collect::<Vec<_>>().join(" ");
    let d = Diagnostic::error(Kind::Syntax, format!("expected `at RATE` after `{clause}`"))
        .at(Span::new(file, end, end), "expected `at RATE` here")
        .with_label(Span::new(file, start, end), "a noise needs its sample rate")
        .with_help(format!("write the rate the noise is sampled at: `{clause} at 100 Hz`"));
    Some((d, end))
}

/// Two units side by side (`16384 LSB s^2/m`): a unit is one word, its
/// terms joined by `*` or `/`.
fn spaced_units(file: FileId, text: &str, offset: usize, at: usize, tokens: &[String]) -> Option<Diagnostic> {
    if !tokens.iter().any(|t| t == "`*`") {
        return None;
    }
    let is_unit = |w: &str| crate::base::units::lookup(w).is_some() || w == "sqrt";
    let rest = &text[at..];
    let word: String = rest.chars().take_while(|c| is_word_char(*c)).collect();
    if !is_unit(&word) {
        return None;
    }
    // The token before, on the same line, must end in a unit term
    // (`LSB`, `s^2`, `sqrt(Hz)`).
    let gap = &text[offset..at];
    let prev_end = offset + gap.trim_end_matches([' ', '\t']).len();
    if prev_end == at || prev_end == offset {
        return None;
    }
    let line_start = text[..prev_end].rfind('\n').map_or(0, |i| i + 1).max(offset);
    let prev_start = text[line_start..prev_end].rfind(char::is_whitespace).map_or(line_start, |i| line_start + i + 1);
    let prev = &text[prev_start..prev_end];
    let last_term = prev.rsplit(['*', '/']).next().unwrap_or(prev);
    let last_name = last_term.split('^').next().unwrap_or(last_term).trim_end_matches(')');
    let last_name = last_name.rsplit('(').next().unwrap_or(last_name);
    if !is_unit(last_name) {
        return None;
    }
    let next: String = rest.chars().take_while(|c| !c.is_whitespace() && *c != ',' && *c != ']' && *c != '#').collect();
    Some(
        Diagnostic::error(Kind::Syntax, format!("expected `*` or `/` between the units `{prev}` and `{next}`"))
            .at(Span::new(file, at, at + word.len()), "a unit after a unit, with a space between")
            .with_label(Span::new(file, prev_start, prev_end), "the unit before")
            .with_help(format!("a unit is one word, its terms joined by `*` or `/`: `{prev}*{next}`")),
    )
}

fn describe_found(text: &str, at: usize) -> String {
    let rest = &text[at.min(text.len())..];
    let Some(c) = rest.chars().next() else { return "end of file".into() };
    if c == '\n' || c == '\r' {
        return "end of line".into();
    }
    if c.is_ascii_alphanumeric() || c == '_' {
        let word: String = rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '.').collect();
        return format!("`{word}`");
    }
    format!("`{c}`")
}

/// Readable names for what the parser wanted: punctuation first (it is
/// usually what is missing), then kinds of things, most specific first.
fn describe_expected(rules: &[Rule], tokens: &[String]) -> String {
    let item_kws = [
        Rule::kw_model,
        Rule::kw_import,
        Rule::kw_const,
        Rule::kw_param,
        Rule::kw_control,
        Rule::kw_measure,
        Rule::kw_fn,
        Rule::kw_let,
        Rule::kw_schedule,
        Rule::kw_stage,
        Rule::kw_simulate,
    ];
    let stage_kws = [Rule::kw_observe, Rule::kw_estimate, Rule::kw_fix, Rule::kw_gauge, Rule::kw_solve];
    let is_item = item_kws.iter().filter(|r| rules.contains(r)).count() >= 6;
    let is_stage = stage_kws.iter().all(|r| rules.contains(r));
    let unit_names: Vec<&str> = crate::base::units::UNITS.iter().map(|u| u.0).collect();
    let mut punct: Vec<String> = Vec::new();
    let mut operator = false;
    let mut unit = false;
    for t in tokens {
        let bare = t.trim_matches('`');
        if unit_names.contains(&bare) || bare == "sqrt" {
            unit = true;
        } else if bare.chars().all(|c| c.is_ascii_alphabetic() || c == '_') || (is_stage && bare == "d/dt") {
            // keywords (and `d/dt`, a stage statement): described by the
            // rules below
        } else if ["+", "-", "*", "/", ".*", "./", "^", ".^", "<", "<=", ">", ">=", "==", "!=", "'"].contains(&bare) {
            operator = true;
        } else if !punct.contains(t) {
            punct.push(t.clone());
        }
    }
    let mut kinds: Vec<String> = Vec::new();
    let push = |k: &str, kinds: &mut Vec<String>| {
        if !kinds.iter().any(|x| x == k) {
            kinds.push(k.to_string());
        }
    };
    if is_stage {
        push("a stage statement (observe, estimate, fix, gauge, solve, let, ...)", &mut kinds);
    } else if is_item {
        push("a declaration (const, param, let, fn, measure, schedule, stage, ...)", &mut kinds);
    }
    for r in rules {
        if (is_item && item_kws.contains(r)) || (is_stage && (stage_kws.contains(r) || is_stage_kw(*r))) {
            continue;
        }
        match r {
            Rule::cmp_op | Rule::add_op | Rule::mul_op | Rule::pow_op | Rule::neg_op | Rule::kw_and | Rule::kw_or => {
                operator = true
            }
            Rule::call_args | Rule::index | Rule::transpose => operator = true,
            Rule::unit | Rule::unit_term | Rule::unit_name | Rule::unit_sqrt => unit = true,
            _ => {
                let n = rule_name(*r);
                if n != "a token" {
                    push(n, &mut kinds);
                }
            }
        }
    }
    if unit {
        push("a unit", &mut kinds);
    }
    if operator {
        push("an operator", &mut kinds);
    }
    // Keywords only when nothing more specific is expected; `(` and `[`
    // are implied by "an expression" or "an operator".
    let specific = !punct.is_empty() || kinds.iter().any(|k| !k.starts_with('`'));
    if specific {
        kinds.retain(|k| !(k.starts_with('`') && k[1..].starts_with(|c: char| c.is_ascii_alphabetic())));
    }
    if operator || kinds.iter().any(|k| k == "an expression") {
        punct.retain(|p| p != "`(`" && p != "`[`");
    }
    let mut names = punct;
    for k in kinds {
        if !names.contains(&k) {
            names.push(k);
        }
    }
    match names.len() {
        0 => String::new(),
        1 => names[0].clone(),
        n => format!("{} or {}", names[..n - 1].join(", "), names[n - 1]),
    }
}

/// The innermost bracket opened in `text[from..to]` and not closed.
fn unclosed_bracket(text: &str, from: usize, to: usize) -> Option<(usize, char)> {
    let mut stack: Vec<(usize, char)> = Vec::new();
    let (mut in_comment, mut in_string) = (false, false);
    for (i, c) in text.get(from..to)?.char_indices() {
        match c {
            '\n' => {
                in_comment = false;
                in_string = false;
            }
            _ if in_comment => {}
            '"' => in_string = !in_string,
            _ if in_string => {}
            '#' => in_comment = true,
            '(' | '[' | '{' => stack.push((from + i, c)),
            ')' | ']' | '}' => {
                stack.pop();
            }
            _ => {}
        }
    }
    stack.pop()
}

fn is_stage_kw(r: Rule) -> bool {
    matches!(
        r,
        Rule::kw_control
            | Rule::kw_let
            | Rule::kw_param
            | Rule::kw_repeat
            | Rule::kw_subject
            | Rule::kw_simulate
            | Rule::prior_stmt
            | Rule::consider_stmt
            | Rule::kw_observe
    )
}
