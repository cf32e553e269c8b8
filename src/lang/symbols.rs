//! What is declared where: every name a model declares, and every place a
//! name is used, resolved to its declaration. Editors ask it (the language
//! server's hover, definition and completion); nothing in the pipeline does.
//!
//! It is built from the syntax trees, so it answers for a model that does
//! not check too, and follows the checker's scoping: a function's
//! arguments and lets, a generator's loop variables, a stage's lets,
//! parameters and time variable, then the model's names; `S.p` is stage
//! `S`'s estimate of `p`. Shapes and units come from the checked model,
//! when there is one.

use crate::base::source::{FileId, Span};
use crate::base::units::Dim;
use crate::lang::ir::Val;
use crate::lang::model::Model;
use crate::lang::syntax::ast::{self, Expr, ExprKind, Ident};
use std::collections::HashMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SymbolKind {
    Param,
    Const,
    Control,
    /// A measured channel (`measure`).
    Channel,
    Let,
    Fn,
    Stage,
    Schedule,
    Recording,
    Intervals,
    /// A `correct` output.
    Correction,
    /// A function's argument.
    Argument,
    /// A schedule generator's loop variable.
    LoopVar,
    /// The time variable of a time-series stage.
    Time,
    /// A state of a state-space stage.
    State,
}

impl SymbolKind {
    /// The word the language declares it with, or what it is.
    pub fn word(self) -> &'static str {
        match self {
            SymbolKind::Param => "param",
            SymbolKind::Const => "const",
            SymbolKind::Control => "control",
            SymbolKind::Channel => "channel",
            SymbolKind::Let => "let",
            SymbolKind::Fn => "fn",
            SymbolKind::Stage => "stage",
            SymbolKind::Schedule => "schedule",
            SymbolKind::Recording => "recording",
            SymbolKind::Intervals => "intervals",
            SymbolKind::Correction => "correct",
            SymbolKind::Argument => "argument",
            SymbolKind::LoopVar => "loop variable",
            SymbolKind::Time => "time variable",
            SymbolKind::State => "state",
        }
    }
}

/// One declared name.
#[derive(Debug, Clone)]
pub struct Symbol {
    pub name: String,
    pub kind: SymbolKind,
    /// The name where it is declared.
    pub span: Span,
    /// Where it can be used: the function, stage or generator declaring
    /// it; `None` for the whole model.
    pub scope: Option<Span>,
    /// Element labels (`b[x, y, z]`) or a function's arguments.
    pub labels: Vec<String>,
    /// Shape and unit as checking found them ("a 3-vector in m/s^2, shown
    /// in ug"); `None` when the model did not check or has none to say.
    pub detail: Option<String>,
}

/// The declarations of a model and the uses of their names.
#[derive(Debug, Default)]
pub struct Symbols {
    pub symbols: Vec<Symbol>,
    /// Every name written in the model that resolves, with its symbol
    /// (declarations included, each naming itself).
    refs: Vec<(Span, usize)>,
}

impl Symbols {
    /// The symbols of the parsed `files` of one model, with details from
    /// `model` if it checked.
    pub fn new(files: &[ast::File], model: Option<&Model>) -> Symbols {
        let mut b = Builder::default();
        let items: Vec<&ast::Item> = files.iter().flat_map(|f| &f.items).collect();
        b.declare(&items);
        b.resolve(&items);
        let mut s = Symbols { symbols: b.syms, refs: b.refs };
        if let Some(m) = model {
            s.add_details(m);
        }
        s
    }

    /// The name written at byte `offset` of `file` (the cursor touching
    /// it), if it resolves: where it is written and what it names.
    pub fn at(&self, file: FileId, offset: usize) -> Option<(Span, &Symbol)> {
        self.refs
            .iter()
            .filter(|(s, _)| s.file == file && (s.start as usize) <= offset && offset <= s.end as usize)
            .min_by_key(|(s, _)| s.end - s.start)
            .and_then(|(s, i)| Some((*s, self.symbols.get(*i)?)))
    }

    /// The names that can be used at byte `offset` of `file`.
    pub fn visible(&self, file: FileId, offset: usize) -> Vec<&Symbol> {
        self.symbols
            .iter()
            .filter(|s| match s.scope {
                None => true,
                Some(sc) => sc.file == file && (sc.start as usize) <= offset && offset <= sc.end as usize,
            })
            .collect()
    }

    fn add_details(&mut self, m: &Model) {
        let mut stage_of_local = HashMap::new();
        let stages: Vec<&Symbol> = self.symbols.iter().filter(|s| s.kind == SymbolKind::Stage).collect();
        for s in &self.symbols {
            if let (SymbolKind::Param, Some(scope)) = (s.kind, s.scope) {
                let k = stages.iter().position(|st| {
                    st.span.file == scope.file && scope.start <= st.span.start && st.span.end <= scope.end
                });
                stage_of_local.insert(s.span, k);
            }
        }
        for s in &mut self.symbols {
            s.detail = match s.kind {
                SymbolKind::Param => {
                    let stage = stage_of_local.get(&s.span).copied().flatten();
                    m.groups.iter().find(|g| g.name == s.name && g.stage == stage).map(|g| {
                        let size = if g.labels.is_empty() { vec![] } else { vec![g.labels.len()] };
                        let fixed = if g.fixed { ", fixed" } else { "" };
                        format!("{}, shown in {}{fixed}", shape_in(&size, g.dim), g.show.text)
                    })
                }
                SymbolKind::Const => m.consts.iter().find(|c| c.name == s.name).map(|c| {
                    let size = match &c.value {
                        Val::Scalar(_) => vec![],
                        Val::Vector(v) => vec![v.len()],
                        Val::Matrix { rows, cols, .. } => vec![*rows, *cols],
                    };
                    shape_in(&size, c.dim)
                }),
                SymbolKind::Control => m
                    .controls
                    .iter()
                    .find(|c| c.name == s.name)
                    .map(|c| format!("{}, written in {}", shape_in(&[], c.dim), c.unit.text)),
                SymbolKind::Channel => m.channels.iter().find(|c| c.name == s.name).map(|c| {
                    let size = if c.labels.is_empty() { vec![] } else { vec![c.labels.len()] };
                    let recorded = if c.model.is_none() { "; recorded only" } else { "" };
                    format!(
                        "{} (data in {}), shown in {}{recorded}",
                        shape_in(&size, c.unit.dim),
                        c.unit.text,
                        c.show.text
                    )
                }),
                SymbolKind::Let => m.bindings.iter().find(|b| b.span == s.span).and_then(|b| match (&b.size, b.dim) {
                    (Some(size), Some(dim)) => Some(shape_in(size, dim)),
                    (Some(_), None) => Some("a condition".to_string()),
                    _ => None,
                }),
                SymbolKind::Schedule => m.schedules.iter().find(|x| x.name == s.name).map(|x| {
                    let cols: Vec<&str> =
                        x.columns.iter().filter_map(|c| m.controls.get(*c)).map(|c| c.name.as_str()).collect();
                    format!("{} rows over ({})", x.rows.len(), cols.join(", "))
                }),
                _ => None,
            };
        }
    }
}

/// "a 3-vector in m/s^2", "a scalar, dimensionless".
fn shape_in(size: &[usize], dim: Dim) -> String {
    let shape = match size {
        [] => "a scalar".to_string(),
        [n] => format!("a {n}-vector"),
        [r, c] => format!("a {r}x{c} matrix"),
        _ => "a value".to_string(),
    };
    if dim == Dim::NONE { format!("{shape}, dimensionless") } else { format!("{shape} in {dim}") }
}

#[derive(Default)]
struct Builder {
    syms: Vec<Symbol>,
    refs: Vec<(Span, usize)>,
    /// Consts, params, controls, channels, lets and functions of the model.
    globals: HashMap<String, usize>,
    schedules: HashMap<String, usize>,
    stages: HashMap<String, usize>,
    recordings: HashMap<String, usize>,
    intervals: HashMap<String, usize>,
    /// Each stage's own names, by stage name.
    stage_locals: HashMap<String, HashMap<String, usize>>,
    /// Names of the scopes around what is resolved now, innermost last.
    locals: Vec<HashMap<String, usize>>,
}

fn labels_of(l: Option<&ast::Labels>) -> Vec<String> {
    match l {
        Some(ast::Labels::List(v)) => v.iter().map(|i| i.name.clone()).collect(),
        Some(ast::Labels::Range { start, end, .. }) => (*start..=*end).take(1000).map(|k| k.to_string()).collect(),
        None => Vec::new(),
    }
}

impl Builder {
    fn add(&mut self, name: &Ident, kind: SymbolKind, scope: Option<Span>, labels: Vec<String>) -> usize {
        let id = self.syms.len();
        self.syms.push(Symbol { name: name.name.clone(), kind, span: name.span, scope, labels, detail: None });
        self.refs.push((name.span, id));
        id
    }

    /// A model-level name, first declaration kept (a second one is the
    /// checker's error).
    fn global(&mut self, name: &Ident, kind: SymbolKind, labels: Vec<String>) {
        let id = self.add(name, kind, None, labels);
        let table = match kind {
            SymbolKind::Schedule => &mut self.schedules,
            SymbolKind::Stage => &mut self.stages,
            SymbolKind::Recording => &mut self.recordings,
            SymbolKind::Intervals => &mut self.intervals,
            _ => &mut self.globals,
        };
        table.entry(name.name.clone()).or_insert(id);
    }

    /// Pass 1: every declaration, so that uses before it resolve.
    fn declare(&mut self, items: &[&ast::Item]) {
        for item in items {
            match item {
                ast::Item::Const(c) => self.global(&c.name, SymbolKind::Const, vec![]),
                ast::Item::Let(l) => self.global(&l.name, SymbolKind::Let, vec![]),
                ast::Item::Param(p) => self.global(&p.name, SymbolKind::Param, labels_of(p.labels.as_ref())),
                ast::Item::Control(c) => {
                    for n in &c.names {
                        self.global(n, SymbolKind::Control, vec![]);
                    }
                }
                ast::Item::Measure(m) => self.global(&m.name, SymbolKind::Channel, labels_of(m.labels.as_ref())),
                ast::Item::Fn(f) => {
                    let args = f.params.iter().map(|p| p.name.clone()).collect();
                    self.global(&f.name, SymbolKind::Fn, args);
                }
                ast::Item::Schedule(s) => self.global(&s.name, SymbolKind::Schedule, vec![]),
                ast::Item::Stage(s) => {
                    self.global(&s.name, SymbolKind::Stage, vec![]);
                    let scope = Some(s.span);
                    let mut own = HashMap::new();
                    if let Some(ast::StageSource::Time { var, .. }) = &s.source {
                        own.insert(var.name.clone(), self.add(var, SymbolKind::Time, scope, vec![]));
                    }
                    for it in &s.items {
                        let (name, kind, labels) = match it {
                            ast::StageItem::Let(l) => (&l.name, SymbolKind::Let, vec![]),
                            ast::StageItem::Param(p) => (&p.name, SymbolKind::Param, labels_of(p.labels.as_ref())),
                            ast::StageItem::State(p, _) => (&p.name, SymbolKind::State, labels_of(p.labels.as_ref())),
                            _ => continue,
                        };
                        let id = self.add(name, kind, scope, labels);
                        own.entry(name.name.clone()).or_insert(id);
                    }
                    self.stage_locals.entry(s.name.name.clone()).or_insert(own);
                }
                ast::Item::Recording(r) => self.global(&r.name, SymbolKind::Recording, vec![]),
                ast::Item::Intervals(i) => self.global(&i.name, SymbolKind::Intervals, vec![]),
                ast::Item::Correct(c) => {
                    self.add(&c.name, SymbolKind::Correction, None, labels_of(c.labels.as_ref()));
                }
                ast::Item::Model { .. } | ast::Item::Import { .. } | ast::Item::Simulate(_) | ast::Item::Export(_) => {}
            }
        }
    }

    fn refer(&mut self, name: &Ident, id: Option<usize>) {
        if let Some(id) = id {
            self.refs.push((name.span, id));
        }
    }

    fn lookup(&self, name: &str) -> Option<usize> {
        self.locals.iter().rev().find_map(|l| l.get(name).copied()).or_else(|| self.globals.get(name).copied())
    }

    fn name(&mut self, n: &Ident) {
        let id = self.lookup(&n.name);
        self.refer(n, id);
    }

    fn table(&mut self, n: &Ident, which: fn(&Builder) -> &HashMap<String, usize>) {
        let id = which(self).get(&n.name).copied();
        self.refer(n, id);
    }

    fn param_ref(&mut self, p: &ast::ParamRef) {
        self.name(&p.name);
    }

    /// Pass 2: every use of a name.
    fn resolve(&mut self, items: &[&ast::Item]) {
        for item in items {
            match item {
                ast::Item::Const(c) => self.expr(&c.value),
                ast::Item::Let(l) => self.expr(&l.value),
                ast::Item::Param(p) => self.param(p),
                ast::Item::Measure(m) => {
                    for e in m.value.iter().chain(m.noise.iter().flat_map(|(a, b)| [a, b])) {
                        self.expr(e);
                    }
                }
                ast::Item::Fn(f) => {
                    let mut frame = HashMap::new();
                    for p in &f.params {
                        frame.insert(p.name.clone(), self.add(p, SymbolKind::Argument, Some(f.span), vec![]));
                    }
                    self.locals.push(frame);
                    for l in &f.lets {
                        self.expr(&l.value);
                        let id = self.add(&l.name, SymbolKind::Let, Some(f.span), vec![]);
                        if let Some(frame) = self.locals.last_mut() {
                            frame.insert(l.name.name.clone(), id);
                        }
                    }
                    self.expr(&f.body);
                    self.locals.pop();
                }
                ast::Item::Schedule(s) => {
                    for c in &s.columns {
                        self.name(c);
                    }
                    for e in s.unit.iter().chain(&s.dwell) {
                        self.expr(e);
                    }
                    self.sched_items(&s.items);
                }
                ast::Item::Stage(s) => self.stage(s),
                ast::Item::Simulate(sim) => self.simulate(sim),
                ast::Item::Recording(r) => {
                    if let Some(e) = &r.rate {
                        self.expr(e);
                    }
                    for (ch, _, _) in &r.data {
                        self.name(ch);
                    }
                }
                ast::Item::Intervals(iv) => {
                    self.table(&iv.recording, |b| &b.recordings);
                    if let ast::IntervalSource::Detect { channel, settings, .. } = &iv.source {
                        self.name(channel);
                        for s in settings {
                            self.expr(&s.value);
                        }
                    }
                    if let Some(s) = &iv.schedule {
                        self.table(s, |b| &b.schedules);
                    }
                }
                ast::Item::Correct(c) => self.expr(&c.value),
                ast::Item::Export(e) => {
                    for it in &e.items {
                        if let ast::ExportValue::Expr(x, _) = &it.value {
                            self.expr(x);
                        }
                    }
                }
                ast::Item::Control(_) | ast::Item::Model { .. } | ast::Item::Import { .. } => {}
            }
        }
    }

    fn param(&mut self, p: &ast::ParamDecl) {
        self.expr(&p.init);
        for e in p.prior.iter().chain(p.bounds.iter().flat_map(|(a, b, _)| [a, b])) {
            self.expr(e);
        }
    }

    fn sched_items(&mut self, items: &[ast::SchedItem]) {
        for it in items {
            match it {
                ast::SchedItem::Row(r) => {
                    for c in &r.cells {
                        if let ast::Cell::Value(e) = c {
                            self.expr(e);
                        }
                    }
                    if let Some(e) = &r.dwell {
                        self.expr(e);
                    }
                }
                ast::SchedItem::For(g) => {
                    let mut vars = HashMap::new();
                    for (v, _, _) in &g.vars {
                        vars.insert(v.name.clone(), self.add(v, SymbolKind::LoopVar, Some(g.span), vec![]));
                    }
                    self.locals.push(vars);
                    self.sched_items(&g.items);
                    self.locals.pop();
                }
            }
        }
    }

    fn stage(&mut self, s: &ast::StageDecl) {
        let own = self.stage_locals.get(&s.name.name).cloned().unwrap_or_default();
        match &s.source {
            Some(ast::StageSource::Schedule { name, dwell, .. }) => {
                let id = self.schedules.get(&name.name).or(self.intervals.get(&name.name)).copied();
                self.refer(name, id);
                if let Some(e) = dwell {
                    self.expr(e);
                }
            }
            Some(ast::StageSource::Time { start, end, step, .. }) => {
                for e in [start, end, step] {
                    self.expr(e);
                }
            }
            None => {}
        }
        for f in &s.from {
            self.table(f, |b| &b.stages);
        }
        self.locals.push(own);
        for it in &s.items {
            match it {
                ast::StageItem::Control(defs, _) => {
                    for (c, e) in defs {
                        self.name(c);
                        self.expr(e);
                    }
                }
                ast::StageItem::Let(l) => self.expr(&l.value),
                ast::StageItem::Param(p) => self.param(p),
                ast::StageItem::State(p, noise) => {
                    self.param(p);
                    if let Some(e) = noise {
                        self.expr(e);
                    }
                }
                ast::StageItem::Dynamics { target, value, .. } => {
                    self.name(target);
                    self.expr(value);
                }
                ast::StageItem::Observe { lhs, rhs, sigma, .. } => {
                    for e in std::iter::once(lhs).chain(rhs).chain(sigma) {
                        self.expr(e);
                    }
                }
                ast::StageItem::Estimate(refs, _) => refs.iter().for_each(|r| self.param_ref(r)),
                ast::StageItem::Fix(items, _) | ast::StageItem::Consider(items, _) => {
                    for (r, e) in items {
                        self.param_ref(r);
                        if let Some(e) = e {
                            self.expr(e);
                        }
                    }
                }
                ast::StageItem::Gauge { params, .. } => params.iter().for_each(|r| self.param_ref(r)),
                ast::StageItem::Solve { settings, .. } => settings.iter().for_each(|x| self.expr(&x.value)),
                ast::StageItem::Repeat { until, adjust, .. } => {
                    self.expr(until);
                    for (c, e) in adjust {
                        self.name(c);
                        self.expr(e);
                    }
                }
                ast::StageItem::Constraint(e, _) => self.expr(e),
                ast::StageItem::PriorFrom { stages, params, .. } => {
                    for st in stages {
                        self.table(st, |b| &b.stages);
                    }
                    params.iter().for_each(|r| self.param_ref(r));
                }
                ast::StageItem::Simulate(sim) => self.simulate(sim),
                ast::StageItem::Set { target, value, .. } => {
                    self.param_ref(target);
                    self.expr(value);
                }
            }
        }
        self.locals.pop();
    }

    fn simulate(&mut self, sim: &ast::SimulateDecl) {
        for it in &sim.items {
            match it {
                ast::SimItem::Truth(r, e) => {
                    self.param_ref(r);
                    self.expr(e);
                }
                ast::SimItem::Noise { channel, sigma, rate, .. } => {
                    self.name(channel);
                    self.expr(sigma);
                    self.expr(rate);
                }
                ast::SimItem::Stream(s) => self.table(s, |b| &b.stages),
                ast::SimItem::Equivalent { channel, stage, .. } => {
                    self.name(channel);
                    self.table(stage, |b| &b.stages);
                }
                ast::SimItem::Seed(..) | ast::SimItem::Samples(_) => {}
            }
        }
    }

    /// Syntax trees are bounded in depth (`syntax::MAX_NESTING`), so this
    /// recursion is too.
    fn expr(&mut self, e: &Expr) {
        match &e.kind {
            ExprKind::Number { .. } => {}
            ExprKind::Name { qualifier: Some(q), name } => {
                let stage = self.stages.get(&q.name).copied();
                self.refer(q, stage);
                let own = self.stage_locals.get(&q.name).and_then(|l| l.get(&name.name)).copied();
                let id = own.or_else(|| self.globals.get(&name.name).copied());
                self.refer(name, id);
            }
            ExprKind::Name { qualifier: None, name } => self.name(name),
            ExprKind::Vector { elems, .. } => elems.iter().for_each(|x| self.expr(x)),
            ExprKind::Unary { expr, .. } | ExprKind::Transpose(expr) | ExprKind::Paren(expr) => self.expr(expr),
            ExprKind::Binary { lhs, rhs, .. } => {
                self.expr(lhs);
                self.expr(rhs);
            }
            ExprKind::Call { func, args } | ExprKind::Aggregate { func, args, .. } => {
                self.expr(func);
                args.iter().for_each(|x| self.expr(x));
            }
            ExprKind::Index { base, indices } => {
                self.expr(base);
                indices.iter().for_each(|x| self.expr(x));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn symbols(text: &str) -> Symbols {
        let (file, diags) = crate::lang::syntax::parse(FileId(0), text);
        assert!(diags.is_empty(), "{diags:?}");
        let mut sources = crate::base::source::Sources::new();
        sources.add("t.cal", "t.cal", text);
        let model = crate::lang::check::check(&sources, std::slice::from_ref(&file));
        let model = Some(model.unwrap_or_else(|d| panic!("{d:?}")));
        Symbols::new(&[file], model.as_ref())
    }

    fn at<'s>(s: &'s Symbols, text: &str, needle: &str) -> &'s Symbol {
        let i = text.find(needle).unwrap_or_else(|| panic!("{needle}"));
        s.at(FileId(0), i).unwrap_or_else(|| panic!("nothing at {needle}")).1
    }

    const TEXT: &str = "control u : rad\nparam b[x, y] = 0 m/s^2 show ug\nfn f(a) = a * b\n\
        measure y[x, y] : m/s^2 = f(u) noise 1 ug at 1 Hz\nschedule s (u) { 1: 0 \n 2: 1 }\n\
        stage one on s { param c = 0\n let k = c * [1, 1] m/s^2\n observe y ~ k\n estimate c }\n\
        stage two from one { observe z: one.c ~ 0\n estimate b }\n";

    #[test]
    fn uses_resolve_to_declarations_in_scope() {
        let s = symbols(TEXT);
        let b = at(&s, TEXT, "b\nmeasure");
        assert_eq!((b.kind, b.name.as_str()), (SymbolKind::Param, "b"));
        assert_eq!(b.detail.as_deref(), Some("a 2-vector in m/s^2, shown in ug"));
        assert_eq!(at(&s, TEXT, "a * b").kind, SymbolKind::Argument);
        assert_eq!(at(&s, TEXT, "f(u)").kind, SymbolKind::Fn);
        let k = at(&s, TEXT, "k\n estimate");
        assert_eq!((k.kind, k.detail.as_deref()), (SymbolKind::Let, Some("a 2-vector in m/s^2")));
        let c = at(&s, TEXT, "c ~ 0");
        assert_eq!((c.kind, c.scope.is_some()), (SymbolKind::Param, true));
        assert_eq!(at(&s, TEXT, "one.c").kind, SymbolKind::Stage);
        assert_eq!(at(&s, TEXT, "s {").detail.as_deref(), Some("2 rows over (u)"));
        assert_eq!(at(&s, TEXT, "u) {").kind, SymbolKind::Control);
    }

    #[test]
    fn visible_names_depend_on_the_position() {
        let s = symbols(TEXT);
        let names = |needle: &str| -> Vec<String> {
            let mut v: Vec<String> =
                s.visible(FileId(0), TEXT.find(needle).unwrap()).iter().map(|x| x.name.clone()).collect();
            v.sort();
            v
        };
        assert!(names("observe y ~ k").contains(&"k".to_string()));
        assert!(!names("observe z").contains(&"k".to_string()));
        assert!(names("a * b").contains(&"a".to_string()));
        assert!(!names("measure").contains(&"a".to_string()));
    }
}
