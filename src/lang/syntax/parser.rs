//! From text to [`ast::File`], with error recovery.

use super::ast::*;
use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Span};
use pest::Parser as _;
use pest::iterators::{Pair, Pairs};

#[derive(pest_derive::Parser)]
#[grammar = "../grammar/cal.pest"]
struct CalParser;

/// Deepest bracket nesting accepted; deeper input is refused before parsing
/// so that no recursive phase can exhaust the stack.
pub const MAX_NESTING: usize = 32;

/// Most operands in one chain (`a + b + ...`) and most prefix or postfix
/// operators on one operand. With [`MAX_NESTING`] these bound the depth of
/// any syntax tree, so no recursive phase (or drop) can exhaust the stack.
pub const MAX_CHAIN: usize = 100;
pub const MAX_AFFIX: usize = 8;

/// Words that start a top-level declaration: parsing resumes at a line that
/// starts with one of them after a syntax error.
const ITEM_KEYWORDS: &[&str] = &[
    "model",
    "import",
    "const",
    "param",
    "control",
    "measure",
    "fn",
    "let",
    "schedule",
    "stage",
    "simulate",
    "recording",
    "intervals",
    "correct",
    "export",
];

/// Parses a lone expression (a `--set` value).
pub fn parse_expr(file: FileId, text: &str) -> Result<Expr, Diagnostic> {
    if let Some(d) = check_nesting(file, text) {
        return Err(d);
    }
    pest::set_error_detail(true);
    match CalParser::parse(Rule::expr_entry, text) {
        Ok(mut pairs) => {
            let b = Builder { file, offset: 0, depth: std::cell::Cell::new(0) };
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
            let b = Builder { file, offset: 0, depth: std::cell::Cell::new(0) };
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
    // Track the tokens (not only the rules) that were expected at the
    // farthest failure, so that messages can say "expected `=`".
    pest::set_error_detail(true);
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
        match CalParser::parse(Rule::item_entry, &text[pos..]) {
            Ok(mut pairs) => {
                let Some(entry) = pairs.next() else { break };
                let Some(item) = entry.into_inner().next() else { break };
                let end = pos + item.as_span().end();
                let b = Builder { file, offset: pos, depth: std::cell::Cell::new(0) };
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
                match resync(text, err_at) {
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

/// Length of `text` without trailing whitespace and trailing comments.
fn trimmed_len(text: &str) -> usize {
    let mut t = text.trim_end();
    loop {
        let line_start = t.rfind('\n').map(|i| i + 1).unwrap_or(0);
        let line = &t[line_start..];
        // A `#` outside a string starts a comment.
        let mut in_string = false;
        let mut cut = None;
        for (i, c) in line.char_indices() {
            match c {
                '"' => in_string = !in_string,
                '#' if !in_string => {
                    cut = Some(line_start + i);
                    break;
                }
                _ => {}
            }
        }
        match cut {
            Some(c) if c > 0 => t = t[..c].trim_end(),
            _ => return t.len(),
        }
    }
}

fn too_long(span: Span, what: &str, max: usize) -> Diagnostic {
    Diagnostic::error(Kind::Syntax, format!("expression too long: more than {max} {what}"))
        .at(span, "too long")
        .with_help("split it with `let` bindings")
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

/// The start of the first line after `from` that begins, unindented, with a
/// top-level keyword.
fn resync(text: &str, from: usize) -> Option<usize> {
    let mut line_start = text[from.min(text.len())..].find('\n').map(|i| from + i + 1)?;
    while line_start < text.len() {
        let line = &text[line_start..];
        let word: String = line.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
        if ITEM_KEYWORDS.contains(&word.as_str()) {
            return Some(line_start);
        }
        line_start = match line.find('\n') {
            Some(i) => line_start + i + 1,
            None => return None,
        };
    }
    None
}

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
fn syntax_error(file: FileId, text: &str, offset: usize, e: &pest::error::Error<Rule>) -> (Diagnostic, usize) {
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
        if let Err(cut) = CalParser::parse(Rule::item_entry, &text[offset..ws]) {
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

/// The reserved words of `keyword` in the grammar.
const RESERVED: &[&str] = &[
    "model",
    "import",
    "const",
    "param",
    "control",
    "measure",
    "fn",
    "let",
    "schedule",
    "stage",
    "simulate",
    "observe",
    "estimate",
    "fix",
    "gauge",
    "solve",
    "repeat",
    "adjust",
    "subject",
    "truth",
    "noise",
    "seed",
    "for",
    "in",
    "and",
    "or",
    "not",
    "dwell",
    "recording",
    "intervals",
    "correct",
    "export",
    "set",
];

const STAGE_KEYWORDS: &[&str] = &[
    "control", "let", "param", "observe", "estimate", "fix", "gauge", "solve", "repeat", "subject", "prior",
    "simulate", "set",
];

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
        } else if bare.chars().all(|c| c.is_ascii_alphabetic() || c == '_') {
            // keywords: described by the rules below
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
            | Rule::kw_observe
    )
}

fn rule_name(r: Rule) -> &'static str {
    use Rule::*;
    match r {
        EOI => "end of file",
        expr | or_expr | and_expr | not_expr | cmp_expr | sum | product | unary | power | postfix => "an expression",
        quantity | number | signed_number | signed_int => "a number",
        integer => "an integer",
        ident | path | cell_ident => "a name",
        label | label_range => "a label",
        string | string_inner => "a string",
        unit | unit_term | unit_name | unit_sqrt | unit_one => "a unit",
        unit_exp => "an exponent",
        labels => "`[`",
        vector_lit => "`[`",
        index => "`[`",
        paren | paren_cell | call_args => "`(`",
        transpose => "`'`",
        cmp_op => "a comparison",
        add_op => "`+` or `-`",
        mul_op => "`*`, `/`, `.*` or `./`",
        neg_op => "`-`",
        pow_op => "`^`",
        cell | keep_mark => "a schedule value",
        row | row_label => "a row label",
        generator | kw_for => "`for`",
        setting => "a setting `name = value`",
        observe_rhs => "`~`",
        observe_sigma => "`sigma`",
        sigma_auto => "`auto`",
        param_ref => "a parameter",
        fix_item => "a parameter",
        control_def => "`name = value`",
        loop_var => "a loop variable",
        int_range | int_list => "a range `a..b` or a list `[a, b]`",
        show_opt => "`show`",
        prior_opt | prior_stmt => "`prior`",
        prior_for => "`for`",
        bounds_opt | kw_in => "`in`",
        fixed_opt => "`fixed`",
        noise_clause | kw_noise | noise_stmt => "`noise`",
        stage_on => "`on`",
        stage_over => "`over`",
        stage_from => "`from`",
        sched_unit => "`unit`",
        sched_dwell | row_dwell | kw_dwell => "`dwell`",
        fn_expr => "`=`",
        fn_block => "`{`",
        item_entry => "a declaration",
        truth_stmt | kw_truth => "`truth`",
        seed_stmt | kw_seed => "`seed`",
        samples_stmt => "`samples`",
        stream_stmt => "`stream`",
        kw_model | model_decl => "`model`",
        kw_import | import_decl => "`import`",
        kw_const | const_decl => "`const`",
        kw_param | param_decl => "`param`",
        kw_control | control_decl | control_set => "`control`",
        kw_measure | measure_decl => "`measure`",
        kw_fn | fn_decl => "`fn`",
        kw_let | let_decl => "`let`",
        kw_schedule | schedule_decl => "`schedule`",
        kw_stage | stage_decl => "`stage`",
        kw_simulate | simulate_decl => "`simulate`",
        kw_observe | observe_stmt => "`observe`",
        kw_estimate | estimate_stmt => "`estimate`",
        kw_fix | fix_stmt => "`fix`",
        kw_gauge | gauge_stmt => "`gauge`",
        kw_solve | solve_stmt => "`solve`",
        kw_repeat | repeat_stmt => "`repeat`",
        kw_adjust | adjust_stmt => "`adjust`",
        kw_subject | constraint_stmt => "`subject to`",
        kw_recording | recording_decl => "`recording`",
        kw_intervals | intervals_decl => "`intervals`",
        kw_correct | correct_decl => "`correct`",
        kw_export | export_decl => "`export`",
        kw_set | set_stmt => "`set`",
        rec_skip => "`skip`",
        rec_columns => "`columns`",
        rec_rate => "`rate`",
        rec_time => "`time`",
        rec_label => "`label`",
        rec_data => "`data`",
        col_name => "a column name",
        iv_label => "`by label`",
        iv_only => "`only LABEL, ...`",
        iv_file => "`from`",
        iv_detect => "`detect`",
        iv_for => "`for`",
        export_item => "`\"key\" = value`",
        export_expr => "an expression",
        null_lit => "`null`",
        stage_take => "`take`",
        agg_over => "`in`",
        kw_and => "`and`",
        kw_or => "`or`",
        kw_not => "`not`",
        _ => "a token",
    }
}

/// Turns pest pairs into AST nodes. The grammar fixes the shape of every
/// pair, so a mismatch is a bug in calc, reported as an internal error.
struct Builder {
    file: FileId,
    offset: usize,
    /// Current recursion depth of [`Builder::expr`].
    depth: std::cell::Cell<usize>,
}

type Res<T> = Result<T, Diagnostic>;

fn next<'i>(it: &mut Pairs<'i, Rule>, what: &str) -> Res<Pair<'i, Rule>> {
    it.next().ok_or_else(|| Diagnostic::bug(format!("parse tree is missing {what}")))
}

impl Builder {
    /// The pair's span without the whitespace and comments a rule that ends
    /// in an optional part swallows.
    fn span(&self, p: &Pair<Rule>) -> Span {
        let s = p.as_span();
        let len = trimmed_len(p.as_str());
        Span::new(self.file, self.offset + s.start(), self.offset + s.start() + len)
    }

    fn ident(&self, p: Pair<Rule>) -> Ident {
        Ident { name: p.as_str().to_string(), span: self.span(&p) }
    }

    fn string(&self, p: Pair<Rule>) -> Res<String> {
        let inner = next(&mut p.into_inner(), "string contents")?;
        Ok(inner.as_str().to_string())
    }

    fn integer(&self, p: &Pair<Rule>) -> Res<i64> {
        p.as_str()
            .parse::<i64>()
            .map_err(|_| Diagnostic::error(Kind::Syntax, "integer out of range").at(self.span(p), "too large"))
    }

    fn item(&self, p: Pair<Rule>) -> Res<Item> {
        let span = self.span(&p);
        let rule = p.as_rule();
        let mut it = p.into_inner();
        Ok(match rule {
            Rule::model_decl => {
                next(&mut it, "keyword")?;
                Item::Model { name: self.string(next(&mut it, "model name")?)?, span }
            }
            Rule::import_decl => {
                next(&mut it, "keyword")?;
                Item::Import { path: self.string(next(&mut it, "import path")?)?, span }
            }
            Rule::const_decl => {
                next(&mut it, "keyword")?;
                let name = self.ident(next(&mut it, "name")?);
                let value = self.expr(next(&mut it, "value")?)?;
                Item::Const(ConstDecl { name, value, span })
            }
            Rule::let_decl => Item::Let(self.let_decl(span, it)?),
            Rule::param_decl => Item::Param(self.param_decl(span, it)?),
            Rule::control_decl => {
                next(&mut it, "keyword")?;
                let mut names = Vec::new();
                let mut unit = None;
                for q in it {
                    match q.as_rule() {
                        Rule::ident => names.push(self.ident(q)),
                        Rule::unit | Rule::unit_one => unit = Some(self.unit(q)?),
                        _ => {}
                    }
                }
                let unit = unit.ok_or_else(|| Diagnostic::bug("control without unit"))?;
                Item::Control(ControlDecl { names, unit, span })
            }
            Rule::measure_decl => {
                next(&mut it, "keyword")?;
                let name = self.ident(next(&mut it, "name")?);
                let mut labels = None;
                let mut unit = None;
                let mut value = None;
                let mut noise = None;
                let mut show = None;
                for q in it {
                    match q.as_rule() {
                        Rule::show_opt => show = Some(self.unit(next(&mut q.into_inner(), "unit")?)?),
                        Rule::labels => labels = Some(self.labels(q)?),
                        Rule::unit | Rule::unit_one => unit = Some(self.unit(q)?),
                        Rule::expr => value = Some(self.expr(q)?),
                        Rule::noise_clause => {
                            let mut n = q.into_inner();
                            next(&mut n, "keyword")?;
                            let sigma = self.expr(next(&mut n, "sigma")?)?;
                            let rate = self.expr(next(&mut n, "rate")?)?;
                            noise = Some((sigma, rate));
                        }
                        _ => {}
                    }
                }
                Item::Measure(MeasureDecl {
                    name,
                    labels,
                    unit: unit.ok_or_else(|| Diagnostic::bug("measure without unit"))?,
                    show,
                    value,
                    noise,
                    span,
                })
            }
            Rule::fn_decl => {
                next(&mut it, "keyword")?;
                let name = self.ident(next(&mut it, "name")?);
                let mut params = Vec::new();
                let mut lets = Vec::new();
                let mut body = None;
                for q in it {
                    match q.as_rule() {
                        Rule::ident => params.push(self.ident(q)),
                        Rule::fn_expr => body = Some(self.expr(next(&mut q.into_inner(), "body")?)?),
                        Rule::fn_block => {
                            for r in q.into_inner() {
                                match r.as_rule() {
                                    Rule::let_decl => {
                                        let s = self.span(&r);
                                        lets.push(self.let_decl(s, r.into_inner())?);
                                    }
                                    Rule::expr => body = Some(self.expr(r)?),
                                    _ => {}
                                }
                            }
                        }
                        _ => {}
                    }
                }
                let body = body.ok_or_else(|| Diagnostic::bug("fn without body"))?;
                Item::Fn(FnDecl { name, params, lets, body, span })
            }
            Rule::schedule_decl => Item::Schedule(self.schedule(span, it)?),
            Rule::stage_decl => Item::Stage(self.stage(span, it)?),
            Rule::simulate_decl => Item::Simulate(self.simulate(span, it)?),
            Rule::recording_decl => Item::Recording(self.recording(span, it)?),
            Rule::intervals_decl => Item::Intervals(self.intervals(span, it)?),
            Rule::correct_decl => {
                next(&mut it, "keyword")?;
                let name = self.ident(next(&mut it, "name")?);
                let mut labels = None;
                let mut unit = None;
                let mut value = None;
                for q in it {
                    match q.as_rule() {
                        Rule::labels => labels = Some(self.labels(q)?),
                        Rule::unit | Rule::unit_one => unit = Some(self.unit(q)?),
                        Rule::expr => value = Some(self.expr(q)?),
                        _ => {}
                    }
                }
                Item::Correct(CorrectDecl {
                    name,
                    labels,
                    unit: unit.ok_or_else(|| Diagnostic::bug("correct without unit"))?,
                    value: value.ok_or_else(|| Diagnostic::bug("correct without value"))?,
                    span,
                })
            }
            Rule::export_decl => {
                next(&mut it, "keyword")?;
                let format = self.ident(next(&mut it, "format")?);
                let mut items = Vec::new();
                for q in it {
                    let qspan = self.span(&q);
                    let mut e = q.into_inner();
                    let key = self.string(next(&mut e, "key")?)?;
                    let v = next(&mut e, "value")?;
                    let value = match v.as_rule() {
                        Rule::string => ExportValue::Text(self.string(v)?),
                        Rule::null_lit => ExportValue::Null,
                        _ => {
                            let mut x = v.into_inner();
                            let expr = self.expr(next(&mut x, "expression")?)?;
                            let unit = match (x.next(), x.next()) {
                                (Some(_), Some(u)) => Some(self.unit(u)?),
                                _ => None,
                            };
                            ExportValue::Expr(expr, unit)
                        }
                    };
                    items.push(ExportItem { key, value, span: qspan });
                }
                Item::Export(ExportDecl { format, items, span })
            }
            r => return Err(Diagnostic::bug(format!("unexpected item rule {r:?}"))),
        })
    }

    fn col_name(&self, p: Pair<Rule>) -> Res<Ident> {
        let span = self.span(&p);
        let q = next(&mut p.into_inner(), "column")?;
        let name = match q.as_rule() {
            Rule::string => self.string(q)?,
            _ => q.as_str().to_string(),
        };
        Ok(Ident { name, span })
    }

    fn recording(&self, span: Span, mut it: Pairs<Rule>) -> Res<RecordingDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        let path_pair = next(&mut it, "path")?;
        let path_span = self.span(&path_pair);
        let path = self.string(path_pair)?;
        let mut r = RecordingDecl {
            name,
            path,
            path_span,
            skip: None,
            columns: None,
            rate: None,
            time: None,
            label: None,
            data: Vec::new(),
            span,
        };
        for q in it {
            let qspan = self.span(&q);
            let rule = q.as_rule();
            let mut g = q.into_inner();
            match rule {
                Rule::rec_skip => {
                    let n = next(&mut g, "count")?;
                    r.skip = Some((self.integer(&n)?, qspan));
                }
                Rule::rec_columns => r.columns = Some((g.map(|c| self.col_name(c)).collect::<Res<_>>()?, qspan)),
                Rule::rec_rate => r.rate = Some(self.expr(next(&mut g, "rate")?)?),
                Rule::rec_time => {
                    let col = self.col_name(next(&mut g, "column")?)?;
                    let unit = self.unit(next(&mut g, "unit")?)?;
                    r.time = Some((col, unit));
                }
                Rule::rec_label => r.label = Some(self.col_name(next(&mut g, "column")?)?),
                Rule::rec_data => {
                    let ch = self.ident(next(&mut g, "channel")?);
                    let cols = g.map(|c| self.col_name(c)).collect::<Res<_>>()?;
                    r.data.push((ch, cols, qspan));
                }
                _ => {}
            }
        }
        Ok(r)
    }

    /// The `row_label`s among `p`'s children, strings unquoted.
    fn row_labels(&self, p: Pair<Rule>) -> Res<Vec<Ident>> {
        let mut labels = Vec::new();
        for l in p.into_inner().filter(|l| l.as_rule() == Rule::row_label) {
            let ls = self.span(&l);
            let inner = next(&mut l.into_inner(), "label")?;
            let text = match inner.as_rule() {
                Rule::string => self.string(inner)?,
                _ => inner.as_str().to_string(),
            };
            labels.push(Ident { name: text, span: ls });
        }
        Ok(labels)
    }

    fn intervals(&self, span: Span, mut it: Pairs<Rule>) -> Res<IntervalsDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        next(&mut it, "keyword")?;
        let recording = self.ident(next(&mut it, "recording")?);
        let src = next(&mut it, "source")?;
        let src_span = self.span(&src);
        let source = match src.as_rule() {
            Rule::iv_label => {
                let only = match src.into_inner().next() {
                    Some(o) => self.row_labels(o)?,
                    None => Vec::new(),
                };
                IntervalSource::Labels(only, src_span)
            }
            Rule::iv_file => {
                let s = next(&mut src.into_inner(), "path")?;
                let path_span = self.span(&s);
                IntervalSource::File(self.string(s)?, path_span)
            }
            _ => {
                let mut g = src.into_inner();
                let channel = self.ident(next(&mut g, "channel")?);
                let mut settings = Vec::new();
                for r in g {
                    let mut si = r.into_inner();
                    let name = self.ident(next(&mut si, "setting")?);
                    let value = self.expr(next(&mut si, "value")?)?;
                    settings.push(Setting { name, value });
                }
                IntervalSource::Detect { channel, settings, span: src_span }
            }
        };
        let schedule = match it.next() {
            Some(f) => {
                let mut g = f.into_inner();
                next(&mut g, "keyword")?;
                Some(self.ident(next(&mut g, "schedule")?))
            }
            None => None,
        };
        Ok(IntervalsDecl { name, recording, source, schedule, span })
    }

    fn let_decl(&self, span: Span, mut it: Pairs<Rule>) -> Res<LetDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        let value = self.expr(next(&mut it, "value")?)?;
        Ok(LetDecl { name, value, span })
    }

    fn labels(&self, p: Pair<Rule>) -> Res<Labels> {
        let mut it = p.into_inner();
        let first = next(&mut it, "label")?;
        if first.as_rule() == Rule::label_range {
            let span = self.span(&first);
            let mut r = first.into_inner();
            let a = next(&mut r, "range start")?;
            let b = next(&mut r, "range end")?;
            return Ok(Labels::Range { start: self.integer(&a)?, end: self.integer(&b)?, span });
        }
        let mut out = vec![self.ident(first)];
        out.extend(it.map(|q| self.ident(q)));
        Ok(Labels::List(out))
    }

    fn param_decl(&self, span: Span, mut it: Pairs<Rule>) -> Res<ParamDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        let mut d = ParamDecl {
            name,
            labels: None,
            init: Expr { kind: ExprKind::Number { value: 0.0, unit: None }, span },
            show: None,
            prior: None,
            bounds: None,
            fixed: None,
            span,
        };
        let mut seen: Vec<Rule> = Vec::new();
        for q in it {
            let rule = q.as_rule();
            if matches!(rule, Rule::show_opt | Rule::prior_opt | Rule::bounds_opt | Rule::fixed_opt) {
                if seen.contains(&rule) {
                    return Err(Diagnostic::error(Kind::Syntax, format!("{} is given twice", rule_name(rule)))
                        .at(self.span(&q), "again"));
                }
                seen.push(rule);
            }
            match rule {
                Rule::labels => d.labels = Some(self.labels(q)?),
                Rule::expr => d.init = self.expr(q)?,
                Rule::show_opt => d.show = Some(self.unit(next(&mut q.into_inner(), "unit")?)?),
                Rule::prior_opt => d.prior = Some(self.expr(next(&mut q.into_inner(), "prior")?)?),
                Rule::bounds_opt => {
                    let s = self.span(&q);
                    let mut b = q.into_inner();
                    next(&mut b, "keyword")?;
                    let lo = self.expr(next(&mut b, "lower bound")?)?;
                    let hi = self.expr(next(&mut b, "upper bound")?)?;
                    d.bounds = Some((lo, hi, s));
                }
                Rule::fixed_opt => d.fixed = Some(self.span(&q)),
                _ => {}
            }
        }
        Ok(d)
    }

    fn schedule(&self, span: Span, mut it: Pairs<Rule>) -> Res<ScheduleDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        let mut s = ScheduleDecl { name, columns: Vec::new(), unit: None, dwell: None, items: Vec::new(), span };
        let mut seen: Vec<Rule> = Vec::new();
        for q in it {
            let rule = q.as_rule();
            if matches!(rule, Rule::sched_unit | Rule::sched_dwell) {
                if seen.contains(&rule) {
                    return Err(Diagnostic::error(Kind::Syntax, format!("{} is given twice", rule_name(rule)))
                        .at(self.span(&q), "again"));
                }
                seen.push(rule);
            }
            match rule {
                Rule::ident => s.columns.push(self.ident(q)),
                Rule::sched_unit => s.unit = Some(self.expr(next(&mut q.into_inner(), "unit")?)?),
                Rule::sched_dwell => {
                    let mut d = q.into_inner();
                    next(&mut d, "keyword")?;
                    s.dwell = Some(self.expr(next(&mut d, "dwell")?)?);
                }
                Rule::row | Rule::generator => s.items.push(self.sched_item(q)?),
                _ => {}
            }
        }
        Ok(s)
    }

    fn sched_item(&self, p: Pair<Rule>) -> Res<SchedItem> {
        let span = self.span(&p);
        match p.as_rule() {
            Rule::row => {
                let mut it = p.into_inner();
                let lp = next(&mut it, "row label")?;
                let label_span = self.span(&lp);
                let l = next(&mut lp.into_inner(), "row label")?;
                let label = match l.as_rule() {
                    Rule::integer => RowLabel::Int(self.integer(&l)?),
                    Rule::string => RowLabel::Text(self.string(l)?),
                    _ => RowLabel::Name(l.as_str().to_string()),
                };
                let mut cells = Vec::new();
                let mut dwell = None;
                for q in it {
                    match q.as_rule() {
                        Rule::cell => cells.push(self.cell(q)?),
                        Rule::row_dwell => {
                            let mut d = q.into_inner();
                            next(&mut d, "keyword")?;
                            dwell = Some(self.expr(next(&mut d, "dwell")?)?);
                        }
                        _ => {}
                    }
                }
                Ok(SchedItem::Row(Row { label, label_span, cells, dwell, span }))
            }
            Rule::generator => {
                let mut vars = Vec::new();
                let mut items = Vec::new();
                for q in p.into_inner() {
                    match q.as_rule() {
                        Rule::loop_var => {
                            let vspan = self.span(&q);
                            let mut v = q.into_inner();
                            let name = self.ident(next(&mut v, "loop variable")?);
                            next(&mut v, "keyword")?;
                            let range = next(&mut v, "range")?;
                            let values = self.int_values(range)?;
                            vars.push((name, values, vspan));
                        }
                        Rule::row | Rule::generator => items.push(self.sched_item(q)?),
                        _ => {}
                    }
                }
                Ok(SchedItem::For(Generator { vars, items, span }))
            }
            r => Err(Diagnostic::bug(format!("unexpected schedule rule {r:?}"))),
        }
    }

    fn int_values(&self, p: Pair<Rule>) -> Res<Vec<i64>> {
        let span = self.span(&p);
        let rule = p.as_rule();
        let ints: Vec<i64> = p.into_inner().map(|q| self.integer(&q)).collect::<Res<_>>()?;
        if rule == Rule::int_range {
            let (a, b) = (ints[0], ints[1]);
            if b < a || b - a > 10_000 {
                return Err(Diagnostic::error(
                    Kind::Schedule,
                    "a loop range must run upwards over at most 10001 values",
                )
                .at(span, format!("{a}..{b}")));
            }
            Ok((a..=b).collect())
        } else {
            Ok(ints)
        }
    }

    fn cell(&self, p: Pair<Rule>) -> Res<Cell> {
        let q = next(&mut p.into_inner(), "cell")?;
        let span = self.span(&q);
        Ok(match q.as_rule() {
            Rule::keep_mark => Cell::Keep(span),
            Rule::signed_number => {
                let text = q.as_str();
                let neg = text.starts_with('-');
                let num = next(&mut q.into_inner(), "number")?;
                let value = self.number_value(&num)?;
                let e = Expr { kind: ExprKind::Number { value, unit: None }, span: self.span(&num) };
                if neg {
                    Cell::Value(Expr { kind: ExprKind::Unary { op: UnOp::Neg, expr: Box::new(e) }, span })
                } else {
                    Cell::Value(Expr { span, ..e })
                }
            }
            Rule::paren_cell => {
                let e = self.expr(next(&mut q.into_inner(), "expression")?)?;
                Cell::Value(Expr { kind: ExprKind::Paren(Box::new(e)), span })
            }
            _ => {
                let id = self.ident(next(&mut q.into_inner(), "name")?);
                Cell::Value(Expr { kind: ExprKind::Name { qualifier: None, name: id }, span })
            }
        })
    }

    fn stage(&self, span: Span, mut it: Pairs<Rule>) -> Res<StageDecl> {
        next(&mut it, "keyword")?;
        let name = self.ident(next(&mut it, "name")?);
        let mut s = StageDecl { name, source: None, from: Vec::new(), items: Vec::new(), span };
        for q in it {
            let qspan = self.span(&q);
            match q.as_rule() {
                Rule::stage_on => {
                    let mut o = q.into_inner();
                    let name = self.ident(next(&mut o, "schedule")?);
                    let mut dwell = None;
                    let mut take = None;
                    while let Some(x) = o.next() {
                        match x.as_rule() {
                            Rule::stage_take => {
                                let xs = self.span(&x);
                                let n = next(&mut x.into_inner(), "count")?;
                                take = Some((self.integer(&n)?, xs));
                            }
                            _ => dwell = Some(self.expr(next(&mut o, "dwell")?)?),
                        }
                    }
                    s.source = Some(StageSource::Schedule { name, dwell, take });
                }
                Rule::stage_over => {
                    let mut o = q.into_inner();
                    let var = self.ident(next(&mut o, "time variable")?);
                    next(&mut o, "keyword")?;
                    let start = self.expr(next(&mut o, "start")?)?;
                    let end = self.expr(next(&mut o, "end")?)?;
                    let step = self.expr(next(&mut o, "step")?)?;
                    s.source = Some(StageSource::Time { var, start, end, step });
                }
                Rule::stage_from => s.from = q.into_inner().map(|i| self.ident(i)).collect(),
                Rule::control_set => {
                    let mut defs = Vec::new();
                    for d in q.into_inner().filter(|d| d.as_rule() == Rule::control_def) {
                        let mut di = d.into_inner();
                        let n = self.ident(next(&mut di, "control")?);
                        let v = self.expr(next(&mut di, "value")?)?;
                        defs.push((n, v));
                    }
                    s.items.push(StageItem::Control(defs, qspan));
                }
                Rule::let_decl => s.items.push(StageItem::Let(self.let_decl(qspan, q.into_inner())?)),
                Rule::param_decl => s.items.push(StageItem::Param(Box::new(self.param_decl(qspan, q.into_inner())?))),
                Rule::observe_stmt => {
                    let mut o = q.into_inner();
                    next(&mut o, "keyword")?;
                    let mut name = None;
                    let mut lhs = None;
                    let mut rhs = None;
                    let mut sigma = None;
                    let mut sigma_auto = None;
                    for r in o {
                        match r.as_rule() {
                            Rule::ident => name = Some(self.ident(r)),
                            Rule::expr => lhs = Some(self.expr(r)?),
                            Rule::observe_rhs => rhs = Some(self.expr(next(&mut r.into_inner(), "model")?)?),
                            Rule::observe_sigma => {
                                let v = next(&mut r.into_inner(), "sigma")?;
                                if v.as_rule() == Rule::sigma_auto {
                                    sigma_auto = Some(self.span(&v));
                                } else {
                                    sigma = Some(self.expr(v)?);
                                }
                            }
                            _ => {}
                        }
                    }
                    let lhs = lhs.ok_or_else(|| Diagnostic::bug("observe without expression"))?;
                    s.items.push(StageItem::Observe { name, lhs, rhs, sigma, sigma_auto, span: qspan });
                }
                Rule::estimate_stmt => {
                    let refs = q
                        .into_inner()
                        .filter(|r| r.as_rule() == Rule::param_ref)
                        .map(|r| self.param_ref(r))
                        .collect::<Res<_>>()?;
                    s.items.push(StageItem::Estimate(refs, qspan));
                }
                Rule::fix_stmt => {
                    let mut items = Vec::new();
                    for r in q.into_inner().filter(|r| r.as_rule() == Rule::fix_item) {
                        let mut fi = r.into_inner();
                        let pr = self.param_ref(next(&mut fi, "parameter")?)?;
                        let v = match fi.next() {
                            Some(e) => Some(self.expr(e)?),
                            None => None,
                        };
                        items.push((pr, v));
                    }
                    s.items.push(StageItem::Fix(items, qspan));
                }
                Rule::gauge_stmt => {
                    let mut g = q.into_inner();
                    next(&mut g, "keyword")?;
                    let kind = self.ident(next(&mut g, "gauge kind")?);
                    let params = g.map(|r| self.param_ref(r)).collect::<Res<_>>()?;
                    s.items.push(StageItem::Gauge { kind, params, span: qspan });
                }
                Rule::solve_stmt => {
                    let mut g = q.into_inner();
                    next(&mut g, "keyword")?;
                    let solver = self.ident(next(&mut g, "solver")?);
                    let mut settings = Vec::new();
                    for r in g {
                        let mut si = r.into_inner();
                        let name = self.ident(next(&mut si, "setting")?);
                        let value = self.expr(next(&mut si, "value")?)?;
                        settings.push(Setting { name, value });
                    }
                    s.items.push(StageItem::Solve { solver, settings, span: qspan });
                }
                Rule::repeat_stmt => {
                    let mut g = q.into_inner();
                    next(&mut g, "keyword")?;
                    let maxp = next(&mut g, "count")?;
                    let max_span = self.span(&maxp);
                    let max = maxp.as_str().parse::<u64>().map_err(|_| {
                        Diagnostic::error(Kind::Syntax, "repeat count out of range").at(max_span, "too large")
                    })?;
                    let until = self.expr(next(&mut g, "condition")?)?;
                    let mut adjust = Vec::new();
                    for a in g {
                        let mut ai = a.into_inner();
                        next(&mut ai, "keyword")?;
                        let c = self.ident(next(&mut ai, "control")?);
                        let v = self.expr(next(&mut ai, "amount")?)?;
                        adjust.push((c, v));
                    }
                    s.items.push(StageItem::Repeat { max, max_span, until, adjust, span: qspan });
                }
                Rule::constraint_stmt => {
                    let mut g = q.into_inner();
                    next(&mut g, "keyword")?;
                    s.items.push(StageItem::Constraint(self.expr(next(&mut g, "constraint")?)?, qspan));
                }
                Rule::prior_stmt => {
                    let mut stages = Vec::new();
                    let mut params = Vec::new();
                    for r in q.into_inner() {
                        match r.as_rule() {
                            Rule::ident => stages.push(self.ident(r)),
                            Rule::prior_for => {
                                for pr in r.into_inner().filter(|x| x.as_rule() == Rule::param_ref) {
                                    params.push(self.param_ref(pr)?);
                                }
                            }
                            _ => {}
                        }
                    }
                    s.items.push(StageItem::PriorFrom { stages, params, span: qspan });
                }
                Rule::simulate_decl => s.items.push(StageItem::Simulate(self.simulate(qspan, q.into_inner())?)),
                Rule::set_stmt => {
                    let mut g = q.into_inner();
                    next(&mut g, "keyword")?;
                    let target = self.param_ref(next(&mut g, "parameter")?)?;
                    let value = self.expr(next(&mut g, "value")?)?;
                    s.items.push(StageItem::Set { target, value, span: qspan });
                }
                _ => {}
            }
        }
        Ok(s)
    }

    fn param_ref(&self, p: Pair<Rule>) -> Res<ParamRef> {
        let span = self.span(&p);
        let mut it = p.into_inner();
        let name = self.ident(next(&mut it, "parameter")?);
        let labels = it.map(|l| self.ident(l)).collect();
        Ok(ParamRef { name, labels, span })
    }

    fn simulate(&self, span: Span, mut it: Pairs<Rule>) -> Res<SimulateDecl> {
        next(&mut it, "keyword")?;
        let mut items = Vec::new();
        for q in it {
            let qspan = self.span(&q);
            let rule = q.as_rule();
            let mut g = q.into_inner();
            match rule {
                Rule::truth_stmt => {
                    next(&mut g, "keyword")?;
                    let pr = self.param_ref(next(&mut g, "parameter")?)?;
                    let v = self.expr(next(&mut g, "value")?)?;
                    items.push(SimItem::Truth(pr, v));
                }
                Rule::noise_stmt => {
                    next(&mut g, "keyword")?;
                    let channel = self.ident(next(&mut g, "channel")?);
                    let sigma = self.expr(next(&mut g, "sigma")?)?;
                    let rate = self.expr(next(&mut g, "rate")?)?;
                    items.push(SimItem::Noise { channel, sigma, rate, span: qspan });
                }
                Rule::seed_stmt => {
                    next(&mut g, "keyword")?;
                    let n = next(&mut g, "seed")?;
                    let v = n.as_str().parse::<u64>().map_err(|_| {
                        Diagnostic::error(Kind::Syntax, "seed out of range").at(self.span(&n), "must fit in 64 bits")
                    })?;
                    items.push(SimItem::Seed(v, qspan));
                }
                Rule::samples_stmt => items.push(SimItem::Samples(self.ident(next(&mut g, "mode")?))),
                Rule::stream_stmt => items.push(SimItem::Stream(self.ident(next(&mut g, "stage")?))),
                _ => {}
            }
        }
        Ok(SimulateDecl { items, span })
    }

    // -------------------------------------------------------- expressions

    fn expr(&self, p: Pair<Rule>) -> Res<Expr> {
        let d = self.depth.get();
        if d > 4 * MAX_NESTING * 12 {
            return Err(too_long(self.span(&p), "levels of nesting", MAX_NESTING));
        }
        self.depth.set(d + 1);
        let r = self.expr_inner(p);
        self.depth.set(d);
        r
    }

    fn expr_inner(&self, p: Pair<Rule>) -> Res<Expr> {
        let span = self.span(&p);
        let rule = p.as_rule();
        match rule {
            Rule::expr => self.expr(next(&mut p.into_inner(), "expression")?),
            Rule::or_expr | Rule::and_expr | Rule::sum | Rule::product => self.left_chain(p),
            Rule::cmp_expr => {
                let mut it = p.into_inner();
                let lhs = self.expr(next(&mut it, "operand")?)?;
                match it.next() {
                    None => Ok(lhs),
                    Some(op) => {
                        let op_span = self.span(&op);
                        let bop = match op.as_str() {
                            "<" => BinOp::Lt,
                            "<=" => BinOp::Le,
                            ">" => BinOp::Gt,
                            ">=" => BinOp::Ge,
                            "==" => BinOp::Eq,
                            _ => BinOp::Ne,
                        };
                        let rhs = self.expr(next(&mut it, "operand")?)?;
                        Ok(Expr {
                            kind: ExprKind::Binary { op: bop, op_span, lhs: Box::new(lhs), rhs: Box::new(rhs) },
                            span,
                        })
                    }
                }
            }
            Rule::not_expr => {
                let mut it = p.into_inner();
                let first = next(&mut it, "operand")?;
                if first.as_rule() == Rule::kw_not {
                    let e = self.expr(next(&mut it, "operand")?)?;
                    Ok(Expr { kind: ExprKind::Unary { op: UnOp::Not, expr: Box::new(e) }, span })
                } else {
                    self.expr(first)
                }
            }
            Rule::unary => {
                let parts: Vec<Pair<Rule>> = p.into_inner().collect();
                if parts.len() > MAX_AFFIX + 1 {
                    return Err(too_long(span, "prefix operators", MAX_AFFIX));
                }
                let Some((last, ops)) = parts.split_last() else {
                    return Err(Diagnostic::bug("empty unary"));
                };
                let mut e = self.expr(last.clone())?;
                for op in ops.iter().rev() {
                    if op.as_str() == "-" {
                        let s = self.span(op).to(e.span);
                        e = Expr { kind: ExprKind::Unary { op: UnOp::Neg, expr: Box::new(e) }, span: s };
                    }
                }
                Ok(e)
            }
            Rule::power => {
                let mut it = p.into_inner();
                let base = self.expr(next(&mut it, "base")?)?;
                match it.next() {
                    None => Ok(base),
                    Some(op) => {
                        let op_span = self.span(&op);
                        let bop = if op.as_str() == ".^" { BinOp::ElemPow } else { BinOp::Pow };
                        let exp = self.expr(next(&mut it, "exponent")?)?;
                        Ok(Expr {
                            kind: ExprKind::Binary { op: bop, op_span, lhs: Box::new(base), rhs: Box::new(exp) },
                            span,
                        })
                    }
                }
            }
            Rule::postfix => {
                if p.clone().into_inner().count() > MAX_AFFIX + 1 {
                    return Err(too_long(span, "calls, indexes or transposes in a row", MAX_AFFIX));
                }
                let mut it = p.into_inner();
                let mut e = self.expr(next(&mut it, "operand")?)?;
                for q in it {
                    let s = e.span.to(self.span(&q));
                    e = match q.as_rule() {
                        Rule::call_args => {
                            let mut args = Vec::new();
                            let mut over = None;
                            for a in q.into_inner() {
                                if a.as_rule() == Rule::agg_over {
                                    over = Some(self.row_labels(a)?);
                                } else {
                                    args.push(self.expr(a)?);
                                }
                            }
                            match over {
                                None => Expr { kind: ExprKind::Call { func: Box::new(e), args }, span: s },
                                Some(over) => {
                                    Expr { kind: ExprKind::Aggregate { func: Box::new(e), args, over }, span: s }
                                }
                            }
                        }
                        Rule::index => {
                            let indices = q.into_inner().map(|a| self.expr(a)).collect::<Res<_>>()?;
                            Expr { kind: ExprKind::Index { base: Box::new(e), indices }, span: s }
                        }
                        _ => Expr { kind: ExprKind::Transpose(Box::new(e)), span: s },
                    };
                }
                Ok(e)
            }
            Rule::paren => {
                let e = self.expr(next(&mut p.into_inner(), "expression")?)?;
                Ok(Expr { kind: ExprKind::Paren(Box::new(e)), span })
            }
            Rule::quantity => {
                let mut it = p.into_inner();
                let num = next(&mut it, "number")?;
                let value = self.number_value(&num)?;
                let unit = match it.next() {
                    Some(u) => Some(self.unit(u)?),
                    None => None,
                };
                Ok(Expr { kind: ExprKind::Number { value, unit }, span })
            }
            Rule::vector_lit => {
                let mut elems = Vec::new();
                let mut unit = None;
                for q in p.into_inner() {
                    match q.as_rule() {
                        Rule::unit => unit = Some(self.unit(q)?),
                        _ => elems.push(self.expr(q)?),
                    }
                }
                Ok(Expr { kind: ExprKind::Vector { elems, unit }, span })
            }
            Rule::path => {
                let mut it = p.into_inner();
                let a = self.ident(next(&mut it, "name")?);
                Ok(match it.next() {
                    None => Expr { kind: ExprKind::Name { qualifier: None, name: a }, span },
                    Some(b) => Expr { kind: ExprKind::Name { qualifier: Some(a), name: self.ident(b) }, span },
                })
            }
            r => Err(Diagnostic::bug(format!("unexpected expression rule {r:?}"))),
        }
    }

    /// Left-associative chains: `a + b - c`, `a * b`, `a and b`, `a or b`.
    fn left_chain(&self, p: Pair<Rule>) -> Res<Expr> {
        let span = self.span(&p);
        if p.clone().into_inner().count() > 2 * MAX_CHAIN {
            return Err(too_long(span, "operands", MAX_CHAIN));
        }
        let mut it = p.into_inner();
        let mut lhs = self.expr(next(&mut it, "operand")?)?;
        while let Some(op) = it.next() {
            let op_span = self.span(&op);
            let bop = match (op.as_rule(), op.as_str()) {
                (Rule::kw_or, _) => BinOp::Or,
                (Rule::kw_and, _) => BinOp::And,
                (_, "+") => BinOp::Add,
                (_, "-") => BinOp::Sub,
                (_, "*") => BinOp::Mul,
                (_, "/") => BinOp::Div,
                (_, ".*") => BinOp::ElemMul,
                (_, "./") => BinOp::ElemDiv,
                (_, o) => return Err(Diagnostic::bug(format!("unknown operator {o}"))),
            };
            let rhs = self.expr(next(&mut it, "operand")?)?;
            let span = lhs.span.to(rhs.span);
            lhs = Expr { kind: ExprKind::Binary { op: bop, op_span, lhs: Box::new(lhs), rhs: Box::new(rhs) }, span };
        }
        Ok(lhs)
    }

    fn number_value(&self, p: &Pair<Rule>) -> Res<f64> {
        match p.as_str().parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(Diagnostic::error(Kind::Syntax, "number out of range").at(self.span(p), "not a finite number")),
        }
    }

    fn unit(&self, p: Pair<Rule>) -> Res<UnitExpr> {
        let span = self.span(&p);
        let mut terms = Vec::new();
        let mut divide = false;
        for q in p.into_inner() {
            match q.as_rule() {
                Rule::unit_mul => divide = q.as_str() == "/",
                Rule::unit_term => {
                    let tspan = self.span(&q);
                    let mut it = q.into_inner();
                    let b = next(&mut it, "unit")?;
                    let base = match b.as_rule() {
                        Rule::unit_sqrt => UnitBase::Sqrt(Box::new(self.unit(next(&mut b.into_inner(), "unit")?)?)),
                        _ => UnitBase::Name(b.as_str().to_string()),
                    };
                    let power = match it.next() {
                        Some(e) => e.as_str().parse::<f64>().map_err(|_| {
                            Diagnostic::error(Kind::Syntax, "bad unit exponent").at(self.span(&e), "not a number")
                        })?,
                        None => 1.0,
                    };
                    terms.push(UnitTerm { divide, base, power, span: tspan });
                    divide = false;
                }
                _ => {}
            }
        }
        Ok(UnitExpr { terms, span })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn reserved_words_match_the_grammar() {
        let grammar = include_str!("../../../grammar/cal.pest");
        let start = grammar.find("keyword    = @{").expect("keyword rule");
        let body = &grammar[start..start + grammar[start..].find('}').expect("end")];
        let mut words: Vec<&str> = body.split('"').skip(1).step_by(2).collect();
        let mut ours = super::RESERVED.to_vec();
        words.sort();
        ours.sort();
        assert_eq!(words, ours);
    }
}
