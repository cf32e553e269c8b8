//! Stages: data source, observations, which parameters are estimated or
//! fixed, solver and settings, iterate-until clauses.
//!
//! [`Checker::stage`] walks a stage once: its source ([`source`]), the
//! stages it starts from, then each item of its body, checked by the
//! module of its concern, then the checks of the whole stage. What the
//! items gather on the way is a [`Draft`].
//!
//! - [`source`]: `on SCHEDULE`, `on INTERVALS`, `over t in ...`, and which
//!   channels and controls the stage's rows need.
//! - [`controls`]: `control c = ...` and their order.
//! - [`observe`]: `observe` lines and their sigmas.
//! - [`params`]: `estimate`, `fix`, `gauge`, `prior from`.
//! - [`solve`]: the `solve` line, its settings, `subject to` constraints.
//! - [`repeat`]: `repeat ... until ... { adjust ... }`.
//! - [`sets`]: `set p = EXPR`, the closed-form stages.

mod controls;
mod observe;
mod params;
mod repeat;
mod sets;
mod solve;
mod source;
mod states;

use super::*;

/// What checking a stage has gathered so far, shared by the checks of its
/// items and of the whole stage.
struct Draft {
    /// The stage's position among the model's stages.
    index: usize,
    /// Diagnostics before the stage: any more and the stage failed.
    errors_before: usize,
    /// Names local to the stage, and the interval set it is on.
    sc: StageScope,
    /// The stage as checked so far.
    st: Stage,
    /// The first observation with `sigma auto` and the first without.
    first_auto: Option<Span>,
    first_plain: Option<Span>,
    /// Controls the stage's schedule sets.
    columns: Vec<usize>,
    /// The source has errors (of its own or of its schedule or set).
    source_failed: bool,
    /// The first `solve` line.
    solve_seen: Option<Span>,
    /// An observation had errors (reported where they are).
    obs_failed: bool,
    /// Slots named by `estimate` and by `fix`, each with where.
    estimated: Vec<(usize, Span)>,
    fixed: Vec<(usize, Span)>,
    /// Controls the stage sets with `control c = ...`.
    controls_set: Vec<usize>,
    /// Where each of them is defined (its value).
    control_spans: Vec<(usize, Span)>,
    /// The first `consider` line.
    consider_span: Option<Span>,
    /// `state` and equation lines, checked at the end of the stage.
    states: states::PendingStates,
}

impl<'a> Checker<'a> {
    pub(in crate::lang::check) fn stage(
        &mut self,
        index: usize,
        s: &'a ast::StageDecl,
        earlier: Vec<String>,
    ) -> Option<Stage> {
        let mut dr = Draft {
            index,
            errors_before: self.sink.diags.len(),
            sc: StageScope { names: HashMap::new(), earlier, intervals: None, pairs: false },
            st: placeholder_stage(&s.name),
            first_auto: None,
            first_plain: None,
            columns: Vec::new(),
            source_failed: false,
            solve_seen: None,
            obs_failed: false,
            estimated: Vec::new(),
            fixed: Vec::new(),
            controls_set: Vec::new(),
            control_spans: Vec::new(),
            consider_span: None,
            states: states::PendingStates::default(),
        };
        dr.st.span = s.span;

        // Data source.
        self.stage_source(&mut dr, s.source.as_ref());

        // Stages to start from.
        for f in &s.from {
            if let Some(i) = self.earlier_stage(&dr.sc, f) {
                dr.st.from.push(i);
            }
        }

        for item in &s.items {
            self.stage_item(&mut dr, item);
        }

        // Whole-stage checks.
        self.settle_estimates(&mut dr);
        self.settle_states(s, &mut dr);
        self.constraints_need_qp(&dr);
        if !dr.st.sets.is_empty() {
            self.closed_form_alone(s, &dr);
        } else if self.sink.diags.len() == dr.errors_before {
            self.observes_and_estimates(s, &dr);
        }
        self.gauges_estimated(s, &dr);
        self.expand_controls(s, &mut dr);
        if !dr.source_failed {
            self.data_needs(s, &mut dr.st, &dr.columns, &dr.controls_set);
        }
        if self.sink.diags.len() > dr.errors_before || dr.obs_failed {
            return None;
        }
        Some(dr.st)
    }

    /// One item of a stage's body, checked by the module of its concern.
    fn stage_item(&mut self, dr: &mut Draft, item: &ast::StageItem) {
        match item {
            ast::StageItem::Control(defs, _) => self.stage_controls(dr, defs),
            ast::StageItem::Let(l) => self.stage_let(dr, l),
            ast::StageItem::Param(p) => self.stage_param(dr, p),
            ast::StageItem::Observe { name, lhs, rhs, sigma, sigma_auto, span } => {
                self.stage_observe(dr, name, lhs, rhs, sigma, sigma_auto, span)
            }
            ast::StageItem::Estimate(refs, _) => self.stage_estimate(dr, refs),
            ast::StageItem::Consider(refs, span) => self.stage_consider(dr, refs, *span),
            ast::StageItem::Fix(items, _) => self.stage_fix(dr, items),
            ast::StageItem::Gauge { kind, params, .. } => self.stage_gauge(dr, kind, params),
            ast::StageItem::Solve { solver, settings, span } => self.stage_solve(dr, solver, settings, span),
            ast::StageItem::Repeat { max, max_span, until, adjust, span } => {
                self.stage_repeat(dr, max, max_span, until, adjust, span)
            }
            ast::StageItem::Constraint(e, span) => self.stage_constraint(dr, e, span),
            ast::StageItem::PriorFrom { stages, params, .. } => self.stage_prior_from(dr, stages, params),
            ast::StageItem::Set { target, value, span } => self.stage_set(dr, target, value, span),
            ast::StageItem::Simulate(sim) => self.stage_simulate(dr, sim),
            ast::StageItem::State(p, noise) => self.stage_state(dr, p, noise),
            ast::StageItem::Dynamics { kind, target, value, span } => {
                self.stage_dynamics(dr, *kind, target, value, *span)
            }
        }
    }

    /// `let NAME = EXPR` in a stage.
    fn stage_let(&mut self, dr: &mut Draft, l: &ast::LetDecl) {
        let scope = self.stage_scope(&dr.sc, false, "a stage binding");
        let r = self.expr(&l.value, &scope);
        let id = self.lets.len();
        let ty = r.map(|(ir, ty)| {
            self.lets.push(ir);
            ty
        });
        if ty.is_none() {
            self.lets.push(Expr::Lit(Val::Scalar(0.0)));
        }
        self.let_types.push(Lazy::Done(ty));
        self.let_names.push(l.name.clone());
        self.local_name(&mut dr.sc, &l.name, Local::Let(id, ty));
    }

    /// `param` in a stage: a stage-local parameter group.
    fn stage_param(&mut self, dr: &mut Draft, p: &ast::ParamDecl) {
        if self.names.contains_key(&p.name.name) || dr.sc.names.contains_key(&p.name.name) {
            self.local_name(&mut dr.sc, &p.name, Local::Time);
            return;
        }
        if let Some(g) = self.declare_group(p, Some(dr.index)) {
            dr.sc.names.insert(p.name.name.clone(), Local::Param(g));
        }
    }

    /// A `simulate` block in a stage: its noise and samples.
    fn stage_simulate(&mut self, dr: &mut Draft, sim: &ast::SimulateDecl) {
        let mut dummy = Simulate {
            truth: vec![],
            declared: vec![],
            noise: vec![],
            seed: 0,
            samples: Samples::Averaged,
            equivalent: None,
        };
        let (noise, samples, stream) = self.sim_items(sim, &mut dummy, false);
        dr.st.noise = noise;
        dr.st.samples = samples;
        dr.st.stream = stream;
    }

    /// A solver stage without errors so far must observe and estimate
    /// something.
    fn observes_and_estimates(&mut self, s: &ast::StageDecl, dr: &Draft) {
        if dr.st.observations.is_empty() && !dr.obs_failed {
            let d = Diagnostic::error(Kind::Stage, format!("stage `{}` observes nothing", s.name.name))
                .at(s.name.span, "no `observe` line")
                .with_help("add `observe N` (a measured channel) or `observe expr ~ expr`");
            self.err(d);
        }
        // A state-space stage estimates its states; its parameters may all
        // be known.
        // An `estimate` of names only broken text declared is a consequence
        // of that text's error, not news.
        let poisoned = s.items.iter().any(|it| match it {
            ast::StageItem::Estimate(refs, _) => refs.iter().any(|r| self.poisoned.contains(&r.name.name)),
            _ => false,
        });
        if dr.st.estimate.is_empty() && dr.st.dynamics.is_none() && !poisoned {
            let d = Diagnostic::error(Kind::Stage, format!("stage `{}` estimates nothing", s.name.name))
                .at(s.name.span, "no `estimate` line")
                .with_help("add `estimate p, q` with the parameters to solve for");
            self.err(d);
        }
    }

    fn stage_scope<'s>(&self, sc: &'s StageScope, sigma: bool, what: &'static str) -> Scope<'s> {
        let agg = if sc.intervals.is_some() { AggMode::Samples } else { AggMode::No };
        Scope { ctx: Ctx::Stage, stage: Some(sc), frame: None, loop_vars: &[], sigma, agg, what }
    }

    fn local_name(&mut self, sc: &mut StageScope, name: &ast::Ident, local: Local) {
        if let Some((e, first)) = self.names.get(&name.name).copied() {
            let d = Diagnostic::error(Kind::Name, format!("`{}` is already {} of the model", name.name, e.what()))
                .at(name.span, "declared again in this stage")
                .with_label(first, "declared here")
                .with_help("stage-local names cannot hide model-level ones; rename it");
            self.err(d);
            return;
        }
        if Builtin::lookup(&name.name).is_some() || name.name == "pi" {
            let d = Diagnostic::error(Kind::Name, format!("`{}` is a built-in name", name.name))
                .at(name.span, "cannot be redeclared");
            self.err(d);
            return;
        }
        if sc.names.contains_key(&name.name) {
            let d = Diagnostic::error(Kind::Name, format!("`{}` is declared twice in this stage", name.name))
                .at(name.span, "declared again");
            self.err(d);
            return;
        }
        sc.names.insert(name.name.clone(), local);
    }

    fn earlier_stage(&mut self, sc: &StageScope, f: &ast::Ident) -> Option<usize> {
        match self.stage_names.get(&f.name).copied() {
            Some((i, _)) if sc.earlier.contains(&f.name) => Some(i),
            Some(_) => {
                let d = Diagnostic::error(Kind::Stage, format!("stage `{}` does not come before this one", f.name))
                    .at(f.span, "declared later (or this stage)")
                    .with_note("stages run in the order they are declared");
                self.err(d);
                None
            }
            None => {
                let mut d =
                    Diagnostic::error(Kind::Stage, format!("unknown stage `{}`", f.name)).at(f.span, "not declared");
                if let Some(c) = suggest::closest(&f.name, sc.earlier.iter().map(|s| s.as_str())) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                None
            }
        }
    }
}
