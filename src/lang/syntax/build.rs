//! From pest pairs to AST nodes.
//!
//! The grammar fixes the shape of every pair, so a pair that is not what
//! the builder expects is a bug in calc, reported as an internal error.
//! Trees are bounded in depth here: [`MAX_CHAIN`] operands in a chain,
//! [`MAX_AFFIX`] prefix or postfix operators on an operand, and the
//! recursion of [`Builder::expr`] below a multiple of [`MAX_NESTING`].

use super::ast::*;
use super::grammar::{Rule, rule_name};
use super::{MAX_AFFIX, MAX_CHAIN, MAX_NESTING};
use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Span};
use pest::iterators::{Pair, Pairs};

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

/// Turns pest pairs into AST nodes. The grammar fixes the shape of every
/// pair, so a mismatch is a bug in calc, reported as an internal error.
pub(super) struct Builder {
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
    /// A builder for pairs parsed from the text of `file` starting at byte
    /// `offset`.
    pub(super) fn new(file: FileId, offset: usize) -> Builder {
        Builder { file, offset, depth: std::cell::Cell::new(0) }
    }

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

    pub(super) fn item(&self, p: Pair<Rule>) -> Res<Item> {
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
        let (path, on) = match path_pair.as_rule() {
            Rule::rec_on => (String::new(), Some(self.ident(next(&mut path_pair.into_inner(), "schedule")?))),
            _ => (self.string(path_pair)?, None),
        };
        let mut r = RecordingDecl {
            name,
            path,
            path_span,
            on,
            move_time: None,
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
                Rule::rec_move => r.move_time = Some(self.expr(next(&mut g, "move")?)?),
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
            // `b - a` can overflow i64 (a range over most of it): checked.
            if b < a || b.checked_sub(a).is_none_or(|d| d > 10_000) {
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
                    let mut pairs = None;
                    while let Some(x) = o.next() {
                        match x.as_rule() {
                            Rule::stage_pairs => pairs = Some(self.span(&x)),
                            Rule::stage_take => {
                                let xs = self.span(&x);
                                let n = next(&mut x.into_inner(), "count")?;
                                take = Some((self.integer(&n)?, xs));
                            }
                            _ => dwell = Some(self.expr(next(&mut o, "dwell")?)?),
                        }
                    }
                    s.source = Some(StageSource::Schedule { name, dwell, take, pairs });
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
                Rule::state_decl => {
                    let noise = match q.clone().into_inner().find(|r| r.as_rule() == Rule::process_noise) {
                        Some(n) => {
                            let mut ni = n.into_inner();
                            next(&mut ni, "keyword")?;
                            Some(self.expr(next(&mut ni, "noise")?)?)
                        }
                        None => None,
                    };
                    let decl = self.param_decl(qspan, q.into_inner())?;
                    s.items.push(StageItem::State(Box::new(decl), noise));
                }
                Rule::dynamics_stmt => {
                    let mut g = q.into_inner();
                    let kw = next(&mut g, "keyword")?;
                    let kind =
                        if kw.as_rule() == Rule::deriv_kw { DynamicsKind::Continuous } else { DynamicsKind::Discrete };
                    let target = self.ident(next(&mut g, "state")?);
                    let value = self.expr(next(&mut g, "value")?)?;
                    s.items.push(StageItem::Dynamics { kind, target, value, span: qspan });
                }
                Rule::consider_stmt => {
                    let mut items = Vec::new();
                    for it in q.into_inner().filter(|r| r.as_rule() == Rule::consider_item) {
                        let mut inner = it.into_inner();
                        let r = self.param_ref(next(&mut inner, "consider")?)?;
                        let prior = match inner.next() {
                            Some(p) => Some(self.expr(next(&mut p.into_inner(), "prior")?)?),
                            None => None,
                        };
                        items.push((r, prior));
                    }
                    s.items.push(StageItem::Consider(items, qspan));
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
                Rule::equivalent_stmt => {
                    let channel = self.ident(next(&mut g, "channel")?);
                    next(&mut g, "keyword")?;
                    let stage = self.ident(next(&mut g, "stage")?);
                    items.push(SimItem::Equivalent { channel, stage, span: qspan });
                }
                _ => {}
            }
        }
        Ok(SimulateDecl { items, span })
    }

    // -------------------------------------------------------- expressions

    pub(super) fn expr(&self, p: Pair<Rule>) -> Res<Expr> {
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

    pub(super) fn unit(&self, p: Pair<Rule>) -> Res<UnitExpr> {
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
