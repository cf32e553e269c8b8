//! Checking: from the syntax trees of a model's files to a [`Model`].
//!
//! One pass resolves names, infers shapes and dimensions, evaluates
//! constants, expands schedules and validates stages, collecting every
//! error instead of stopping at the first. An erroneous sub-expression gets
//! no type, and anything built on it stays silent, so one mistake gives one
//! diagnostic.

mod decls;
mod expr;
mod recording;
mod schedule;
mod stage;
pub(crate) use crate::base::suggest;
pub mod types;

use crate::base::diagnostic::{Diagnostic, Kind, Sink};
use crate::base::source::{Sources, Span};
use crate::base::units::Dim;
use crate::lang::ir::{Builtin, Expr, FnDef, Val};
use crate::lang::model::*;
use crate::lang::syntax::ast;
use std::collections::HashMap;
use types::Ty;

/// Checks the parsed files of one model (the root file last or first: the
/// order only affects which of two duplicate declarations is "first").
pub fn check(sources: &Sources, files: &[ast::File]) -> Result<Model, Vec<Diagnostic>> {
    check_with(sources, files, &[])
}

/// Like [`check`], with names whose declarations failed to parse: references
/// to them are not reported again.
pub fn check_with(sources: &Sources, files: &[ast::File], poisoned: &[String]) -> Result<Model, Vec<Diagnostic>> {
    check_full(sources, files, poisoned, &[])
}

/// [`check_with`], with constants overridden (`--set NAME=VALUE`): each
/// override replaces the constant's defining expression.
pub fn check_full(
    sources: &Sources,
    files: &[ast::File],
    poisoned: &[String],
    overrides: &[(ast::Ident, ast::Expr)],
) -> Result<Model, Vec<Diagnostic>> {
    let mut c = Checker::new(sources);
    c.poisoned = poisoned.iter().cloned().collect();
    c.overrides = overrides.to_vec();
    c.run(files);
    if c.sink.has_errors() {
        Err(finish(c.sink.diags))
    } else {
        c.model.ok_or_else(|| vec![Diagnostic::bug("checking produced no model")])
    }
}

/// Orders diagnostics by position and drops exact repeats (the same body
/// checked for several calls reports its problems once).
fn finish(mut diags: Vec<Diagnostic>) -> Vec<Diagnostic> {
    let key = |d: &Diagnostic| d.primary.as_ref().map(|l| (l.span.file, l.span.start, l.span.end));
    diags.sort_by_key(|d| key(d));
    diags.dedup_by(|a, b| a.message == b.message && key(a) == key(b));
    diags
}

/// What a global name refers to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Entry {
    Const(usize),
    Param(usize),
    Control(usize),
    Channel(usize),
    Let(usize),
    Fn(usize),
    /// Declared by an item that failed to parse or check: references to it
    /// stay silent.
    Poisoned,
}

impl Entry {
    fn what(self) -> &'static str {
        match self {
            Entry::Const(_) => "a constant",
            Entry::Param(_) => "a parameter",
            Entry::Control(_) => "a control",
            Entry::Channel(_) => "a measured channel",
            Entry::Let(_) => "a binding",
            Entry::Fn(_) => "a function",
            Entry::Poisoned => "a broken declaration",
        }
    }
}

#[derive(Debug, Clone)]
enum Lazy<T> {
    Pending,
    Active,
    Done(Option<T>),
}

/// Which names an expression may read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ctx {
    /// Constants only: consts, initial values, units, dwell times.
    Const,
    /// Parameters and controls: `let`, `measure`, functions.
    Model,
    /// Everything, including measured data, the time variable and earlier
    /// stages' estimates.
    Stage,
}

/// Names local to one stage.
#[derive(Debug, Default)]
struct StageScope {
    names: HashMap<String, Local>,
    /// Stages declared before this one (usable as qualifiers).
    earlier: Vec<String>,
    /// The interval set the stage is on, for aggregates.
    intervals: Option<usize>,
    /// Whether the stage is on pairs of consecutive intervals (`prev`,
    /// `next` and `between` select samples).
    pairs: bool,
}

/// Whether an expression may aggregate recorded samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AggMode {
    No,
    /// In a stage on an interval set: aggregates of data and parameters.
    Samples,
}

#[derive(Debug, Clone, Copy)]
enum Local {
    Let(usize, Option<Ty>),
    Param(usize),
    Time,
}

/// Arguments and body-local lets of the function being checked.
#[derive(Debug, Default)]
struct FnFrame {
    args: Vec<(String, Option<Ty>)>,
    lets: Vec<(String, Option<Ty>)>,
}

#[derive(Clone, Copy)]
struct Scope<'s> {
    ctx: Ctx,
    stage: Option<&'s StageScope>,
    frame: Option<&'s FnFrame>,
    loop_vars: &'s [(String, i64)],
    /// `sigma(p)` is allowed (iterate-until conditions).
    sigma: bool,
    agg: AggMode,
    /// What the expression is, for messages ("a constant", ...).
    what: &'static str,
}

impl<'s> Scope<'s> {
    fn constant(what: &'static str) -> Scope<'static> {
        Scope { ctx: Ctx::Const, stage: None, frame: None, loop_vars: &[], sigma: false, agg: AggMode::No, what }
    }

    /// Inside a function body (its arguments and local lets in `frame`).
    fn in_function(ctx: Ctx, frame: &'s FnFrame, what: &'static str) -> Scope<'s> {
        Scope { ctx, stage: None, frame: Some(frame), loop_vars: &[], sigma: false, agg: AggMode::No, what }
    }

    fn model(what: &'static str) -> Scope<'static> {
        Scope { ctx: Ctx::Model, ..Scope::constant(what) }
    }
}

/// A function instantiation: function, argument types, constant context.
type FnKey = (usize, Vec<Option<Ty>>, bool);

struct LetSrc<'a> {
    decl: &'a ast::LetDecl,
}

struct Checker<'a> {
    sources: &'a Sources,
    sink: Sink,
    poisoned: std::collections::HashSet<String>,
    overrides: Vec<(ast::Ident, ast::Expr)>,
    /// Current expression nesting, to refuse input that would exhaust the stack.
    depth: usize,
    model_name: Option<(String, Span)>,
    names: HashMap<String, (Entry, Span)>,
    schedule_names: HashMap<String, (usize, Span)>,
    stage_names: HashMap<String, (usize, Span)>,
    /// Stages that had errors (their `Stage` is a placeholder): what
    /// refers to them reports nothing more.
    failed_stages: Vec<usize>,
    recording_names: HashMap<String, (usize, Span)>,
    interval_names: HashMap<String, (usize, Span)>,
    correction_names: HashMap<String, Span>,
    recording_decls: Vec<&'a ast::RecordingDecl>,
    recordings: Vec<Option<Recording>>,
    interval_decls: Vec<&'a ast::IntervalsDecl>,
    interval_sets: Vec<Option<IntervalSet>>,
    aggregates: Vec<Aggregate>,

    const_decls: Vec<&'a ast::ConstDecl>,
    consts: Vec<Lazy<(Val<f64>, Dim)>>,

    let_decls: Vec<LetSrc<'a>>,
    let_types: Vec<Lazy<Ty>>,
    /// The name of every model- and stage-level `let`, parallel to `let_types`.
    let_names: Vec<ast::Ident>,
    lets: Vec<Expr>,

    fn_decls: Vec<&'a ast::FnDecl>,
    fns: Vec<FnDef>,
    fn_memo: HashMap<FnKey, Option<Ty>>,
    fn_stack: Vec<usize>,

    param_decls: Vec<&'a ast::ParamDecl>,
    groups: Vec<ParamGroup>,
    slots: Vec<SlotInfo>,
    controls: Vec<Control>,
    measure_decls: Vec<&'a ast::MeasureDecl>,
    channels: Vec<Channel>,
    channel_types: Vec<Lazy<Ty>>,
    schedules: Vec<Option<Schedule>>,
    stages: Vec<Stage>,
    model: Option<Model>,
}

impl<'a> Checker<'a> {
    fn new(sources: &'a Sources) -> Self {
        Checker {
            sources,
            sink: Sink::default(),
            depth: 0,
            poisoned: Default::default(),
            overrides: Vec::new(),
            model_name: None,
            names: HashMap::new(),
            schedule_names: HashMap::new(),
            stage_names: HashMap::new(),
            failed_stages: Vec::new(),
            recording_names: HashMap::new(),
            interval_names: HashMap::new(),
            correction_names: HashMap::new(),
            recording_decls: Vec::new(),
            recordings: Vec::new(),
            interval_decls: Vec::new(),
            interval_sets: Vec::new(),
            aggregates: Vec::new(),
            const_decls: Vec::new(),
            consts: Vec::new(),
            let_decls: Vec::new(),
            let_types: Vec::new(),
            let_names: Vec::new(),
            lets: Vec::new(),
            fn_decls: Vec::new(),
            fns: Vec::new(),
            fn_memo: HashMap::new(),
            fn_stack: Vec::new(),
            param_decls: Vec::new(),
            groups: Vec::new(),
            slots: Vec::new(),
            controls: Vec::new(),
            measure_decls: Vec::new(),
            channels: Vec::new(),
            channel_types: Vec::new(),
            schedules: Vec::new(),
            stages: Vec::new(),
            model: None,
        }
    }

    fn err(&mut self, d: Diagnostic) {
        // After a syntax error, a complaint about a name the broken text
        // declared is a consequence, not news.
        if (d.kind == Kind::Name || d.kind == Kind::Stage || d.kind == Kind::Schedule)
            && let Some(p) = &d.primary
        {
            let word = self.sources.snippet(p.span);
            if d.message.starts_with("unknown") && self.poisoned.contains(word) {
                return;
            }
        }
        self.sink.push(d);
    }

    fn run(&mut self, files: &'a [ast::File]) {
        let items: Vec<&'a ast::Item> = files.iter().flat_map(|f| f.items.iter()).collect();
        self.collect(&items);
        for (name, _) in self.overrides.clone() {
            if !matches!(self.names.get(&name.name), Some((Entry::Const(_), _))) {
                let consts: Vec<String> = self.const_decls.iter().map(|c| c.name.name.clone()).collect();
                let mut d = Diagnostic::error(
                    Kind::Name,
                    format!("`--set {}`: the model has no constant `{}`", name.name, name.name),
                );
                if let Some(s) = suggest::closest(&name.name, consts.iter().map(|s| s.as_str())) {
                    d = d.with_help(format!("did you mean `{s}`?"));
                }
                self.err(d);
            }
        }
        // Constants first (everything else may use them), then parameters
        // (slots in declaration order), then the rest.
        for i in 0..self.consts.len() {
            self.const_value(i);
        }
        for i in 0..self.param_decls.len() {
            self.param_group(i);
        }
        for i in 0..self.let_decls.len() {
            self.let_type(i);
        }
        for i in 0..self.measure_decls.len() {
            self.channel_type(i);
        }
        for i in 0..self.fn_decls.len() {
            self.check_fn_names(i);
        }
        let schedules: Vec<&ast::ScheduleDecl> =
            items.iter().filter_map(|i| if let ast::Item::Schedule(s) = i { Some(s) } else { None }).collect();
        for s in schedules {
            let sched = self.schedule(s);
            self.schedules.push(sched);
        }
        for r in self.recording_decls.clone() {
            let rec = self.recording(r);
            self.recordings.push(rec);
        }
        for iv in self.interval_decls.clone() {
            let set = self.interval_set(iv);
            self.interval_sets.push(set);
        }
        let sims: Vec<&ast::SimulateDecl> =
            items.iter().filter_map(|i| if let ast::Item::Simulate(s) = i { Some(s) } else { None }).collect();
        let stage_decls: Vec<&ast::StageDecl> =
            items.iter().filter_map(|i| if let ast::Item::Stage(s) = i { Some(s) } else { None }).collect();
        for (k, s) in stage_decls.iter().enumerate() {
            let earlier: Vec<String> = stage_decls[..k].iter().map(|d| d.name.name.clone()).collect();
            if let Some(st) = self.stage(k, s, earlier) {
                self.stages.push(st);
            } else {
                self.failed_stages.push(k);
                self.stages.push(placeholder_stage(&s.name));
            }
        }
        if stage_decls.is_empty() && !items.is_empty() {
            // A library file (an error model to import) may have no stages;
            // only the root of a run needs them, which the pipeline checks.
        }
        let simulate = self.simulate(&sims);
        let mut corrections = Vec::new();
        let mut exports: Vec<Export> = Vec::new();
        for item in &items {
            match item {
                ast::Item::Correct(c) => corrections.extend(self.correction(c)),
                ast::Item::Export(e) => {
                    if let Some(first) = exports.iter().find(|x| x.format == e.format.name) {
                        let d = Diagnostic::error(Kind::Name, format!("`export {}` is declared twice", e.format.name))
                            .at(e.format.span, "again")
                            .with_label(first.span, "first here");
                        self.err(d);
                        continue;
                    }
                    exports.extend(self.export(e));
                }
                _ => {}
            }
        }
        if self.sink.has_errors() {
            return;
        }
        let name = self.model_name.as_ref().map(|(n, _)| n.clone()).unwrap_or_default();
        self.model = Some(Model {
            name,
            sources: Sources::default(),
            consts: self
                .const_decls
                .iter()
                .zip(&self.consts)
                .filter_map(|(d, c)| match c {
                    Lazy::Done(Some((v, dim))) => Some(ConstDef {
                        name: d.name.name.clone(),
                        value: v.clone(),
                        dim: *dim,
                        span: d.span,
                        bare_angle_set: self
                            .overrides
                            .iter()
                            .find(|(n, _)| n.name == d.name.name)
                            .filter(|(_, e)| literal_unit(e).is_none())
                            .filter(|_| {
                                literal_unit(&d.value)
                                    .is_some_and(|u| crate::base::units::is_angle(self.sources.snippet(u.span)))
                            })
                            .map(|(_, e)| e.span),
                    }),
                    _ => None,
                })
                .collect(),
            groups: std::mem::take(&mut self.groups),
            slots: std::mem::take(&mut self.slots),
            controls: std::mem::take(&mut self.controls),
            channels: std::mem::take(&mut self.channels),
            lets: std::mem::take(&mut self.lets),
            bindings: self
                .let_names
                .iter()
                .zip(&self.let_types)
                .map(|(n, t)| {
                    let ty = match t {
                        Lazy::Done(Some(ty)) => Some(*ty),
                        _ => None,
                    };
                    Binding {
                        name: n.name.clone(),
                        span: n.span,
                        size: ty.map(|t| match t.shape {
                            types::Shape::Scalar | types::Shape::Bool => vec![],
                            types::Shape::Vector(n) => vec![n],
                            types::Shape::Matrix(r, c) => vec![r, c],
                        }),
                        dim: ty.filter(|t| t.shape.is_numeric()).map(|t| t.dim),
                    }
                })
                .collect(),
            fns: std::mem::take(&mut self.fns),
            schedules: std::mem::take(&mut self.schedules).into_iter().flatten().collect(),
            stages: std::mem::take(&mut self.stages),
            simulate,
            recordings: std::mem::take(&mut self.recordings).into_iter().flatten().collect(),
            intervals: std::mem::take(&mut self.interval_sets).into_iter().flatten().collect(),
            aggregates: std::mem::take(&mut self.aggregates),
            corrections,
            exports,
        });
    }

    /// Pass 1: every declared name, so that order of declaration does not
    /// matter and duplicates are found.
    fn collect(&mut self, items: &[&'a ast::Item]) {
        for item in items {
            match item {
                ast::Item::Model { name, span } => {
                    if let Some((_, first)) = &self.model_name {
                        let d = Diagnostic::error(Kind::Name, "the model is named twice")
                            .at(*span, "second `model` line")
                            .with_label(*first, "first named here");
                        self.err(d);
                    } else {
                        self.model_name = Some((name.clone(), *span));
                    }
                }
                ast::Item::Import { .. } => {}
                ast::Item::Const(c) => {
                    let id = self.consts.len();
                    self.const_decls.push(c);
                    self.consts.push(Lazy::Pending);
                    self.declare(&c.name, Entry::Const(id));
                }
                ast::Item::Let(l) => {
                    let id = self.let_decls.len();
                    self.let_decls.push(LetSrc { decl: l });
                    self.let_types.push(Lazy::Pending);
                    self.let_names.push(l.name.clone());
                    self.lets.push(Expr::Lit(Val::Scalar(0.0)));
                    self.declare(&l.name, Entry::Let(id));
                }
                ast::Item::Param(p) => {
                    let id = self.param_decls.len();
                    self.param_decls.push(p);
                    self.declare(&p.name, Entry::Param(id));
                }
                ast::Item::Control(c) => {
                    for n in &c.names {
                        let id = self.controls.len();
                        let unit = self.resolve_unit(&c.unit);
                        let unit = unit.unwrap_or_else(|| crate::base::units::Unit::si(Dim::NONE));
                        self.controls.push(Control {
                            name: n.name.clone(),
                            dim: unit.dim,
                            unit,
                            span: n.span,
                            rate_of: None,
                        });
                        self.declare(n, Entry::Control(id));
                    }
                }
                ast::Item::Measure(m) => {
                    let id = self.measure_decls.len();
                    self.measure_decls.push(m);
                    self.channel_types.push(Lazy::Pending);
                    self.declare(&m.name, Entry::Channel(id));
                }
                ast::Item::Fn(f) => {
                    let id = self.fn_decls.len();
                    self.fn_decls.push(f);
                    self.fns.push(FnDef {
                        name: f.name.name.clone(),
                        arity: f.params.len(),
                        lets: Vec::new(),
                        body: Expr::Lit(Val::Scalar(0.0)),
                    });
                    self.declare(&f.name, Entry::Fn(id));
                }
                ast::Item::Schedule(s) => {
                    let id = self.schedule_names.len();
                    if let Some((_, first)) = self.schedule_names.get(&s.name.name) {
                        let d = Diagnostic::error(Kind::Name, format!("schedule `{}` is declared twice", s.name.name))
                            .at(s.name.span, "declared again here")
                            .with_label(*first, "first declared here");
                        self.err(d);
                    } else {
                        self.schedule_names.insert(s.name.name.clone(), (id, s.name.span));
                    }
                }
                ast::Item::Stage(s) => {
                    let id = self.stage_names.len();
                    if let Some((_, first)) = self.stage_names.get(&s.name.name) {
                        let d = Diagnostic::error(Kind::Name, format!("stage `{}` is declared twice", s.name.name))
                            .at(s.name.span, "declared again here")
                            .with_label(*first, "first declared here");
                        self.err(d);
                    } else {
                        self.stage_names.insert(s.name.name.clone(), (id, s.name.span));
                    }
                }
                ast::Item::Simulate(_) | ast::Item::Export(_) => {}
                ast::Item::Recording(r) => {
                    let id = self.recording_decls.len();
                    self.recording_decls.push(r);
                    if let Some((_, first)) = self.recording_names.get(&r.name.name) {
                        let d = Diagnostic::error(Kind::Name, format!("recording `{}` is declared twice", r.name.name))
                            .at(r.name.span, "declared again here")
                            .with_label(*first, "first declared here");
                        self.err(d);
                    } else {
                        self.recording_names.insert(r.name.name.clone(), (id, r.name.span));
                    }
                }
                ast::Item::Intervals(iv) => {
                    let id = self.interval_decls.len();
                    self.interval_decls.push(iv);
                    let first = self.interval_names.get(&iv.name.name).or(self.schedule_names.get(&iv.name.name));
                    if let Some((_, first)) = first {
                        let d = Diagnostic::error(
                            Kind::Name,
                            format!("`{}` is already a schedule or an interval set", iv.name.name),
                        )
                        .at(iv.name.span, "declared again here")
                        .with_label(*first, "first declared here");
                        self.err(d);
                    } else {
                        self.interval_names.insert(iv.name.name.clone(), (id, iv.name.span));
                    }
                }
                ast::Item::Correct(c) => {
                    if let Some(first) = self.correction_names.get(&c.name.name) {
                        let d = Diagnostic::error(Kind::Name, format!("`correct {}` is declared twice", c.name.name))
                            .at(c.name.span, "declared again here")
                            .with_label(*first, "first declared here");
                        self.err(d);
                    } else {
                        self.correction_names.insert(c.name.name.clone(), c.name.span);
                    }
                }
            }
        }
    }

    fn declare(&mut self, name: &ast::Ident, entry: Entry) {
        if Builtin::lookup(&name.name).is_some() || name.name == "pi" {
            let d = Diagnostic::error(Kind::Name, format!("`{}` is a built-in name", name.name))
                .at(name.span, "cannot be redeclared")
                .with_help("choose another name");
            self.err(d);
            return;
        }
        if let Some((_, first)) = self.names.get(&name.name) {
            let d = Diagnostic::error(Kind::Name, format!("`{}` is declared twice", name.name))
                .at(name.span, "declared again here")
                .with_label(*first, "first declared here");
            self.err(d);
            return;
        }
        self.names.insert(name.name.clone(), (entry, name.span));
    }

    fn resolve_unit(&mut self, u: &ast::UnitExpr) -> Option<crate::base::units::Unit> {
        match u.resolve() {
            Ok(u) => Some(u),
            Err((span, msg)) => {
                self.err(Diagnostic::error(Kind::Unit, msg.clone()).at(span, msg));
                None
            }
        }
    }

    /// Every name an unresolved identifier could have meant.
    fn candidate_names(&self, scope: &Scope) -> Vec<String> {
        let mut v: Vec<String> = self.names.keys().cloned().collect();
        v.extend(Builtin::ALL.iter().map(|(n, _)| n.to_string()));
        v.push("pi".into());
        if let Some(s) = scope.stage {
            v.extend(s.names.keys().cloned());
        }
        if let Some(f) = scope.frame {
            v.extend(f.args.iter().map(|a| a.0.clone()));
            v.extend(f.lets.iter().map(|a| a.0.clone()));
        }
        v.extend(scope.loop_vars.iter().map(|l| l.0.clone()));
        v.sort();
        v
    }

    fn unknown_name(&mut self, name: &ast::Ident, scope: &Scope, kind: &str) {
        if self.poisoned.contains(&name.name) {
            return;
        }
        let mut d = Diagnostic::error(Kind::Name, format!("unknown {kind} `{}`", name.name))
            .at(name.span, format!("not declared{}", where_hint(scope)));
        // The candidate list costs as much as the search: built only while
        // hints are searched for (see `base::suggest`).
        if suggest::searching()
            && let Some(s) = suggest::closest(&name.name, self.candidate_names(scope).iter().map(|s| s.as_str()))
        {
            d = d.with_help(format!("did you mean `{s}`?"));
        }
        self.err(d);
    }
}

fn where_hint(scope: &Scope) -> &'static str {
    match scope.ctx {
        Ctx::Const => "",
        Ctx::Model => "",
        Ctx::Stage => " in this stage or the model",
    }
}

fn placeholder_stage(name: &ast::Ident) -> Stage {
    Stage {
        name: name.name.clone(),
        source: StageSource::Estimates,
        from: Vec::new(),
        prior_from: Vec::new(),
        prior_slots: Vec::new(),
        consider: Vec::new(),
        consider_sigma: Vec::new(),
        controls: Vec::new(),
        observations: Vec::new(),
        estimate: Vec::new(),
        fixes: Vec::new(),
        gauges: Vec::new(),
        solver: crate::base::settings::SolverSpec::defaults(crate::base::settings::SolverKind::Lsq),
        repeat: None,
        constraints: Vec::new(),
        noise: Vec::new(),
        samples: None,
        stream: None,
        channels: Vec::new(),
        sets: Vec::new(),
        sigma_auto: false,
        dynamics: None,
        span: name.span,
    }
}

/// The unit of a number or vector literal, negated or not.
pub(super) fn literal_unit(e: &ast::Expr) -> Option<&ast::UnitExpr> {
    match &e.kind {
        ast::ExprKind::Number { unit, .. } | ast::ExprKind::Vector { unit, .. } => unit.as_ref(),
        ast::ExprKind::Unary { expr, .. } => literal_unit(expr),
        _ => None,
    }
}
