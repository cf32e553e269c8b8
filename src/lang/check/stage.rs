//! Stages: data source, observations, which parameters are estimated or
//! fixed, solver and settings, iterate-until clauses.

use super::types::{Shape, Ty};
use super::*;
use crate::base::settings::{self, SolverKind, SolverSpec};
use crate::lang::ir::{BinOp as IBin, Input};
use std::collections::BTreeSet;

impl<'a> Checker<'a> {
    pub(super) fn stage(&mut self, index: usize, s: &'a ast::StageDecl, earlier: Vec<String>) -> Option<Stage> {
        let errors_before = self.sink.diags.len();
        let mut sc = StageScope { names: HashMap::new(), earlier, intervals: None };
        let mut st = placeholder_stage(&s.name);
        st.span = s.span;
        let closed_form = s.items.iter().any(|i| matches!(i, ast::StageItem::Set { .. }));
        let (mut first_auto, mut first_plain): (Option<Span>, Option<Span>) = (None, None);

        // Data source.
        let mut columns: Vec<usize> = Vec::new();
        let mut source_failed = false;
        match &s.source {
            Some(ast::StageSource::Schedule { name, dwell, take }) if self.interval_names.contains_key(&name.name) => {
                let (i, _) = self.interval_names[&name.name];
                if let Some(d) = dwell {
                    let d = Diagnostic::error(Kind::Stage, "an interval set has no dwell time")
                        .at(d.span, "the intervals' own lengths count")
                        .with_note("`dwell` belongs to stages on a schedule");
                    self.err(d);
                }
                let take = match take {
                    Some((n, span)) if *n < 1 || *n > 10_000_000 => {
                        let d = Diagnostic::error(Kind::Value, "`take` must be between 1 and 10000000 samples")
                            .at(*span, "out of range");
                        self.err(d);
                        None
                    }
                    Some((n, _)) => Some(*n as usize),
                    None => None,
                };
                match self.interval_sets.get(i) {
                    Some(Some(set)) => {
                        if let Some(sched) = set.schedule {
                            match self.schedules.get(sched) {
                                Some(Some(s)) => columns = s.columns.clone(),
                                _ => source_failed = true,
                            }
                        }
                        sc.intervals = Some(i);
                        st.source = StageSource::Intervals { set: i, take };
                    }
                    // The set has errors of its own: check the stage as if
                    // it were fine, so its aggregates raise nothing more.
                    _ => {
                        sc.intervals = Some(i);
                        source_failed = true;
                    }
                }
            }
            Some(ast::StageSource::Schedule { name, dwell, take }) => {
                match self.schedule_names.get(&name.name).copied() {
                    Some((i, _)) => {
                        if let Some((_, span)) = take {
                            let d = Diagnostic::error(Kind::Stage, "`take` needs an interval set")
                                .at(*span, "not on a schedule")
                                .with_note("a schedule's positions give one row each");
                            self.err(d);
                        }
                        let dwell = match dwell {
                            Some(d) => self.positive_time(d, "a dwell time"),
                            None => None,
                        };
                        match self.schedules.get(i) {
                            Some(Some(sched)) => columns = sched.columns.clone(),
                            // The schedule has errors of its own: say nothing more.
                            _ => source_failed = true,
                        }
                        st.source = StageSource::Schedule { schedule: i, dwell };
                    }
                    None => {
                        source_failed = true;
                        let cands: Vec<&str> =
                            self.schedule_names.keys().chain(self.interval_names.keys()).map(|s| s.as_str()).collect();
                        let mut d =
                            Diagnostic::error(Kind::Stage, format!("unknown schedule or interval set `{}`", name.name))
                                .at(name.span, "not declared");
                        if let Some(c) = suggest::closest(&name.name, cands) {
                            d = d.with_help(format!("did you mean `{c}`?"));
                        }
                        self.err(d);
                    }
                }
            }
            Some(ast::StageSource::Time { var, start, end, step }) => {
                let a = self.const_scalar(start, Dim::TIME, "the start time");
                let b = self.const_scalar(end, Dim::TIME, "the end time");
                let h = self.positive_time(step, "the time step");
                source_failed = a.is_none() || b.is_none() || h.is_none();
                if let (Some(a), Some(b), Some(h)) = (a, b, h) {
                    if b <= a {
                        let d = Diagnostic::error(Kind::Value, "the time span must end after it starts")
                            .at(end.span, "not after the start");
                        self.err(d);
                    } else if (b - a) / h > 2e9 {
                        let d = Diagnostic::error(Kind::Value, "more than 2e9 samples")
                            .at(step.span, "step too small for this span");
                        self.err(d);
                    } else {
                        st.source = StageSource::Time { start: a, end: b, step: h };
                    }
                }
                self.local_name(&mut sc, var, Local::Time);
            }
            None => st.source = StageSource::Estimates,
        }

        // Stages to start from.
        for f in &s.from {
            if let Some(i) = self.earlier_stage(&sc, f) {
                st.from.push(i);
            }
        }

        let mut solve_seen: Option<Span> = None;
        let mut obs_failed = false;
        let mut estimated: Vec<(usize, Span)> = Vec::new();
        let mut fixed: Vec<(usize, Span)> = Vec::new();
        let mut controls_set: Vec<usize> = Vec::new();
        for item in &s.items {
            match item {
                ast::StageItem::Control(defs, _) => {
                    for (name, value) in defs {
                        let Some(c) = self.control_named(name) else { continue };
                        if columns.contains(&c) {
                            let d = Diagnostic::error(
                                Kind::Stage,
                                format!("control `{}` is already set by the schedule", name.name),
                            )
                            .at(name.span, "set twice");
                            self.err(d);
                            continue;
                        }
                        if controls_set.contains(&c) {
                            let d = Diagnostic::error(Kind::Stage, format!("control `{}` is set twice", name.name))
                                .at(name.span, "set again");
                            self.err(d);
                            continue;
                        }
                        let scope = self.stage_scope(&sc, false, "a control value");
                        let Some((ir, ty)) = self.expr(value, &scope) else { continue };
                        if ty.shape != Shape::Scalar {
                            let d =
                                Diagnostic::error(Kind::Shape, format!("a control is a scalar, found {}", ty.shape))
                                    .at(value.span, "not a scalar");
                            self.err(d);
                            continue;
                        }
                        let dim = self.controls[c].dim;
                        if !self.expect_dim(value.span, &ty, dim, &format!("control `{}`", name.name)) {
                            continue;
                        }
                        controls_set.push(c);
                        st.controls.push((c, ir));
                    }
                }
                ast::StageItem::Let(l) => {
                    let mut scope = self.stage_scope(&sc, false, "a stage binding");
                    // In a closed-form stage lets are evaluated with the
                    // `set` lines, after the parameters they read are set.
                    if closed_form && scope.agg == AggMode::Data {
                        scope.agg = AggMode::DataAndParams;
                    }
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
                    self.local_name(&mut sc, &l.name, Local::Let(id, ty));
                }
                ast::StageItem::Param(p) => {
                    if self.names.contains_key(&p.name.name) || sc.names.contains_key(&p.name.name) {
                        self.local_name(&mut sc, &p.name, Local::Time);
                        continue;
                    }
                    if let Some(g) = self.declare_group(p, Some(index)) {
                        sc.names.insert(p.name.name.clone(), Local::Param(g));
                    }
                }
                ast::StageItem::Observe { name, lhs, rhs, sigma, sigma_auto, span } => {
                    let k = st.observations.len() + 1;
                    let oname = name.as_ref().map(|n| n.name.clone());
                    let other = if sigma_auto.is_some() { first_plain } else { first_auto };
                    if let Some(first) = other {
                        let (here, there) = if sigma_auto.is_some() {
                            ("auto here", "declared noise here")
                        } else {
                            ("declared noise here", "auto here")
                        };
                        let d = Diagnostic::error(
                            Kind::Stage,
                            "`sigma auto` applies to every observation of a stage or to none",
                        )
                        .at(*span, here)
                        .with_label(first, there)
                        .with_note(
                            "the residual scatter scales one covariance: a stage cannot mix it with declared noise",
                        );
                        self.err(d);
                    }
                    match sigma_auto {
                        Some(_) => first_auto = first_auto.or(Some(*span)),
                        None => first_plain = first_plain.or(Some(*span)),
                    }
                    st.sigma_auto |= sigma_auto.is_some();
                    match self.observation(&sc, oname, k, lhs, rhs.as_ref(), sigma.as_ref(), *span) {
                        Some(mut o) => {
                            if sigma_auto.is_some() {
                                o.sigma = Some(Expr::Lit(Val::Scalar(1.0)));
                            }
                            st.observations.push(o)
                        }
                        None => obs_failed = true,
                    }
                }
                ast::StageItem::Estimate(refs, _) => {
                    for r in refs {
                        let Some(slots) = self.param_ref_slots(r, Some(&sc)) else { continue };
                        let g = self.slots[slots[0]].group;
                        if self.groups[g].fixed {
                            let d = Diagnostic::error(
                                Kind::Stage,
                                format!("`{}` is declared `fixed` and cannot be estimated", self.groups[g].name),
                            )
                            .at(r.span, "fixed parameter")
                            .with_label(self.groups[g].span, "declared here");
                            self.err(d);
                            continue;
                        }
                        for sl in slots {
                            if let Some((_, first)) = estimated.iter().find(|(e, _)| *e == sl) {
                                let d = Diagnostic::error(
                                    Kind::Stage,
                                    format!("`{}` is estimated twice", self.slots[sl].name),
                                )
                                .at(r.span, "again")
                                .with_label(*first, "first here");
                                self.err(d);
                                continue;
                            }
                            estimated.push((sl, r.span));
                        }
                    }
                }
                ast::StageItem::Fix(items, _) => {
                    for (r, value) in items {
                        let Some(slots) = self.param_ref_slots(r, Some(&sc)) else { continue };
                        let vals = match value {
                            Some(v) => {
                                let g = self.slots[slots[0]].group;
                                let dim = self.groups[g].dim;
                                let Some((val, d, t)) = self.const_expr(v, &Scope::constant("a fixed value")) else {
                                    continue;
                                };
                                if !t.fits(dim) {
                                    self.err(super::decls::unit_mismatch(v.span, "the fixed value", dim, d));
                                    continue;
                                }
                                let Some(vs) =
                                    self.per_element(&val, slots.len(), v.span, "fixed value", slots.len() > 1)
                                else {
                                    continue;
                                };
                                vs.into_iter().map(Some).collect()
                            }
                            None => vec![None; slots.len()],
                        };
                        for (sl, v) in slots.into_iter().zip(vals) {
                            fixed.push((sl, r.span));
                            st.fixes.push((sl, v));
                        }
                    }
                }
                ast::StageItem::Gauge { kind, params, .. } => {
                    if kind.name != "min_norm" {
                        let d = Diagnostic::error(Kind::Stage, format!("unknown gauge `{}`", kind.name))
                            .at(kind.span, "expected `min_norm`")
                            .with_note("or hold a parameter with `fix` to choose the gauge yourself");
                        self.err(d);
                        continue;
                    }
                    let mut slots = Vec::new();
                    for r in params {
                        if let Some(sl) = self.param_ref_slots(r, Some(&sc)) {
                            slots.extend(sl);
                        }
                    }
                    st.gauges.push(Gauge { kind: GaugeKind::MinNorm, slots });
                }
                ast::StageItem::Solve { solver, settings, span } => {
                    if let Some(first) = solve_seen {
                        let d = Diagnostic::error(Kind::Stage, "a stage has one `solve` line")
                            .at(*span, "second")
                            .with_label(first, "first");
                        self.err(d);
                        continue;
                    }
                    solve_seen = Some(*span);
                    if let Some(spec) = self.solver(solver, settings) {
                        st.solver = spec;
                    }
                }
                ast::StageItem::Repeat { max, max_span, until, adjust, span } => {
                    if st.repeat.is_some() {
                        let d = Diagnostic::error(Kind::Stage, "a stage has at most one `repeat` clause")
                            .at(*span, "second");
                        self.err(d);
                        continue;
                    }
                    if *max < 1 || *max > 1000 {
                        let d = Diagnostic::error(Kind::Value, "a repeat count must be between 1 and 1000")
                            .at(*max_span, "out of range");
                        self.err(d);
                        continue;
                    }
                    let scope = self.stage_scope(&sc, true, "an iterate-until condition");
                    let cond = self.expr(until, &scope);
                    if let Some((ir, _)) = &cond
                        && !self.reads_only_estimates(ir, until.span, "an `until` condition")
                    {
                        continue;
                    }
                    if let Some((_, ty)) = &cond
                        && ty.shape != Shape::Bool
                    {
                        let d =
                            Diagnostic::error(Kind::Shape, format!("`until` needs a condition, found {}", ty.shape))
                                .at(until.span, "not a condition")
                                .with_help("compare, e.g. `abs(x) < 0.1 arcsec`");
                        self.err(d);
                        continue;
                    }
                    let mut adj: Vec<(usize, Expr)> = Vec::new();
                    for (c, amount) in adjust {
                        let Some(ci) = self.control_named(c) else { continue };
                        if source_failed {
                            continue;
                        }
                        if adj.iter().any(|(k, _)| *k == ci) {
                            let d = Diagnostic::error(Kind::Stage, format!("`{}` is adjusted twice", c.name))
                                .at(c.span, "again");
                            self.err(d);
                            continue;
                        }
                        if !columns.contains(&ci) {
                            let d = Diagnostic::error(
                                Kind::Stage,
                                format!("`adjust` needs a schedule column, and `{}` is not one here", c.name),
                            )
                            .at(c.span, "not a column of this stage's schedule");
                            self.err(d);
                            continue;
                        }
                        let scope = self.stage_scope(&sc, true, "an adjustment");
                        let Some((ir, ty)) = self.expr(amount, &scope) else { continue };
                        if !self.reads_only_estimates(&ir, amount.span, "an adjustment") {
                            continue;
                        }
                        if ty.shape != Shape::Scalar {
                            let d = Diagnostic::error(
                                Kind::Shape,
                                format!("an adjustment is a scalar, found {}", ty.shape),
                            )
                            .at(amount.span, "not a scalar");
                            self.err(d);
                            continue;
                        }
                        let dim = self.controls[ci].dim;
                        if self.expect_dim(amount.span, &ty, dim, &format!("an adjustment of `{}`", c.name)) {
                            adj.push((ci, ir));
                        }
                    }
                    if let Some((ir, _)) = cond {
                        st.repeat = Some(Repeat { max: *max, until: ir, adjust: adj });
                    }
                }
                ast::StageItem::Constraint(e, span) => {
                    if let Some(c) = self.constraint(&sc, e, *span) {
                        st.constraints.push(c);
                    }
                }
                ast::StageItem::PriorFrom { stages, params, .. } => {
                    for f in stages {
                        if let Some(i) = self.earlier_stage(&sc, f) {
                            st.prior_from.push(i);
                        }
                    }
                    for r in params {
                        if let Some(sl) = self.param_ref_slots(r, Some(&sc)) {
                            st.prior_slots.extend(sl);
                        }
                    }
                }
                ast::StageItem::Set { target, value, span } => {
                    let Some(slots) = self.param_ref_slots(target, Some(&sc)) else { continue };
                    if st.sets.iter().any(|(s, _)| s.iter().any(|x| slots.contains(x))) {
                        let d =
                            Diagnostic::error(Kind::Stage, "a parameter is set twice in this stage").at(*span, "again");
                        self.err(d);
                        continue;
                    }
                    let scope = Scope {
                        agg: if sc.intervals.is_some() { AggMode::DataAndParams } else { AggMode::No },
                        ..self.stage_scope(&sc, false, "a `set` value")
                    };
                    let Some((ir, ty)) = self.expr(value, &scope) else { continue };
                    let g = self.slots[slots[0]].group;
                    let whole = target.labels.is_empty() && !self.groups[g].labels.is_empty();
                    let want = if whole { Shape::Vector(slots.len()) } else { Shape::Scalar };
                    let want = if slots.len() > 1 && !whole { Shape::Vector(slots.len()) } else { want };
                    if ty.shape != want {
                        let d = Diagnostic::error(
                            Kind::Shape,
                            format!(
                                "`set {}` needs {want}, found {}",
                                self.slots[slots[0]].name.split('[').next().unwrap_or(""),
                                ty.shape
                            ),
                        )
                        .at(value.span, format!("{}", ty.shape))
                        .with_help("`vec(M)` lists a matrix's elements row by row");
                        self.err(d);
                        continue;
                    }
                    let dim = self.groups[g].dim;
                    if !self.expect_dim(value.span, &ty, dim, "the value") {
                        continue;
                    }
                    let mut bad = false;
                    ir.visit_inputs(self.env(), &mut |i| {
                        bad |= matches!(i, Input::Channel(..) | Input::Control(_) | Input::Time)
                    });
                    if bad {
                        let d =
                            Diagnostic::error(Kind::Stage, "a `set` value reads recorded data through aggregates only")
                                .at(value.span, "reads a sample, a control or the time")
                                .with_help("aggregate the data: `mean(acc in x_p)`");
                        self.err(d);
                        continue;
                    }
                    st.sets.push((slots, ir));
                }
                ast::StageItem::Simulate(sim) => {
                    let mut dummy = Simulate {
                        truth: vec![],
                        declared: vec![],
                        noise: vec![],
                        seed: 0,
                        samples: Samples::Averaged,
                    };
                    let (noise, samples, stream) = self.sim_items(sim, &mut dummy, false);
                    st.noise = noise;
                    st.samples = samples;
                    st.stream = stream;
                }
            }
        }

        // Whole-stage checks.
        for (sl, span) in &fixed {
            if let Some((_, es)) = estimated.iter().find(|(e, _)| e == sl) {
                let d =
                    Diagnostic::error(Kind::Stage, format!("`{}` is both estimated and fixed", self.slots[*sl].name))
                        .at(*span, "fixed here")
                        .with_label(*es, "estimated here");
                self.err(d);
            }
        }
        st.estimate = estimated.iter().map(|e| e.0).collect();
        if let (Some(c), false) = (st.constraints.first(), st.solver.kind() == SolverKind::Qp) {
            let d = Diagnostic::error(Kind::Stage, "`subject to` constraints need `solve qp`")
                .at(c.span, "a constraint")
                .with_note(format!(
                    "this stage solves with `{}`, which does not enforce constraints",
                    st.solver.kind().name()
                ));
            self.err(d);
        }
        if !st.sets.is_empty() {
            // A closed-form stage: its `set` lines are the whole method.
            let mixed = [
                (!st.observations.is_empty(), "`observe`"),
                (!st.estimate.is_empty(), "`estimate`"),
                (solve_seen.is_some(), "`solve`"),
                (st.repeat.is_some(), "`repeat`"),
            ];
            for (present, what) in mixed {
                if present {
                    let d = Diagnostic::error(Kind::Stage, format!("a stage with `set` lines cannot also have {what}"))
                        .at(s.name.span, "closed-form stage")
                        .with_note(
                            "`set` computes estimates in closed form; observations need a solver stage of their own",
                        );
                    self.err(d);
                }
            }
        } else if self.sink.diags.len() == errors_before {
            if st.observations.is_empty() && !obs_failed {
                let d = Diagnostic::error(Kind::Stage, format!("stage `{}` observes nothing", s.name.name))
                    .at(s.name.span, "no `observe` line")
                    .with_help("add `observe N` (a measured channel) or `observe expr ~ expr`");
                self.err(d);
            }
            if st.estimate.is_empty() {
                let d = Diagnostic::error(Kind::Stage, format!("stage `{}` estimates nothing", s.name.name))
                    .at(s.name.span, "no `estimate` line")
                    .with_help("add `estimate p, q` with the parameters to solve for");
                self.err(d);
            }
        }
        for g in &st.gauges {
            for sl in &g.slots {
                if !st.estimate.contains(sl) {
                    let d = Diagnostic::error(
                        Kind::Stage,
                        format!("the gauge names `{}`, which this stage does not estimate", self.slots[*sl].name),
                    )
                    .at(s.name.span, "in this stage");
                    self.err(d);
                }
            }
        }
        // Controls defined in terms of other stage controls: inline the
        // earlier definitions (a later one would be used before it is set).
        let mut expanded: Vec<(usize, Expr)> = Vec::new();
        for (c, e) in &st.controls {
            let mut later = None;
            e.visit_inputs(self.env(), &mut |i| {
                if let Input::Control(k) = i
                    && !expanded.iter().any(|(x, _)| *x == k)
                    && st.controls.iter().any(|(x, _)| *x == k)
                {
                    later = Some(k);
                }
            });
            if let Some(k) = later {
                let d = Diagnostic::error(
                    Kind::Stage,
                    format!("control `{}` is used before this stage sets it", self.controls[k].name),
                )
                .at(s.name.span, format!("in the definition of `{}`", self.controls[*c].name))
                .with_help("set controls in the order they depend on each other");
                self.err(d);
            }
            let e2 = e.substitute(&|i| match i {
                Input::Control(k) => expanded.iter().find(|(x, _)| *x == k).map(|(_, d)| d.clone()),
                _ => None,
            });
            expanded.push((*c, e2));
        }
        st.controls = expanded;
        if !source_failed {
            self.data_needs(s, &mut st, &columns, &controls_set);
        }
        if self.sink.diags.len() > errors_before || obs_failed {
            return None;
        }
        Some(st)
    }

    /// Which channels the stage reads, and whether every control they (and
    /// the observations) need has a value.
    fn data_needs(&mut self, s: &ast::StageDecl, st: &mut Stage, columns: &[usize], set: &[usize]) {
        let mut inputs: BTreeSet<Input> = BTreeSet::new();
        {
            let env = self.env();
            let mut add = |i: Input| {
                inputs.insert(i);
            };
            for o in &st.observations {
                o.residual.visit_inputs(env, &mut add);
                if let Some(sg) = &o.sigma {
                    sg.visit_inputs(env, &mut add);
                }
            }
        }
        let mut channels: Vec<usize> =
            inputs.iter().filter_map(|i| if let Input::Channel(c, _) = i { Some(*c) } else { None }).collect();
        channels.dedup();
        // The data of a channel is produced by its model: its controls must
        // have values too.
        {
            let env = self.env();
            for c in &channels {
                if let Some(Some(m)) = self.channels.get(*c).map(|ch| &ch.model) {
                    m.visit_inputs(env, &mut |i| {
                        inputs.insert(i);
                    });
                }
            }
            for (_, e) in &st.controls {
                e.visit_inputs(env, &mut |i| {
                    inputs.insert(i);
                });
            }
        }
        let estimates_only = matches!(st.source, StageSource::Estimates);
        // A stage without data that reads a channel: say that once, not
        // also for every control the channel's model needs.
        let reads_data = estimates_only && inputs.iter().any(|i| matches!(i, Input::Channel(..)));
        for i in &inputs {
            match i {
                Input::Control(c) if !columns.contains(c) && !set.contains(c) && !reads_data => {
                    let name = self.controls[*c].name.clone();
                    let mut d = Diagnostic::error(
                        Kind::Stage,
                        format!("control `{name}` has no value in stage `{}`", s.name.name),
                    )
                    .at(s.name.span, format!("`{name}` is needed here"));
                    d = if estimates_only {
                        d.with_note("this stage has no schedule or time span; give it `on SCHEDULE` or `over t in ...`")
                    } else {
                        d.with_help(format!("set it in the stage: `control {name} = ...`"))
                    };
                    self.err(d);
                }
                Input::Channel(c, _) if estimates_only => {
                    let name = self.channels[*c].name.clone();
                    let d = Diagnostic::error(
                        Kind::Stage,
                        format!("stage `{}` reads measured `{name}` but has no data", s.name.name),
                    )
                    .at(s.name.span, "no schedule or time span")
                    .with_help("give it `on SCHEDULE` or `over t in ...`");
                    self.err(d);
                }
                _ => {}
            }
        }
        st.channels = channels;
    }

    #[allow(clippy::too_many_arguments)]
    fn observation(
        &mut self,
        sc: &StageScope,
        name: Option<String>,
        k: usize,
        lhs: &ast::Expr,
        rhs: Option<&ast::Expr>,
        sigma: Option<&ast::Expr>,
        span: Span,
    ) -> Option<Observation> {
        let scope = self.stage_scope(sc, false, "an observation");
        // `observe N`: the channel's model minus its data.
        if rhs.is_none()
            && let ast::ExprKind::Name { qualifier: None, name: n } = &lhs.kind
            && let Some((Entry::Channel(c), _)) = self.names.get(&n.name).copied()
            && !sc.names.contains_key(&n.name)
        {
            let ty = self.channel_type(c)?;
            let ch = &self.channels[c];
            let Some(model) = ch.model.clone() else {
                let d = Diagnostic::error(Kind::Stage, format!("`observe {}` needs a model of `{}`", n.name, n.name))
                    .at(lhs.span, "a channel known only from data")
                    .with_label(ch.span, "declared without `= MODEL`")
                    .with_help(format!("observe an expression of the data: `observe f({}) ~ expected`", n.name));
                self.err(d);
                return None;
            };
            let data = Expr::Channel { id: c, len: ch.len(), scalar: ch.labels.is_empty() };
            let residual = Expr::Binary(IBin::Sub, Box::new(model), Box::new(data));
            let sig = self.obs_sigma(sc, sigma, &ty)?;
            return Some(Observation {
                name: name.unwrap_or_else(|| n.name.clone()),
                residual,
                len: ty.shape.n_elems(),
                dim: ty.dim,
                sigma: sig,
                channel: Some(c),
                span,
            });
        }
        let l = self.expr(lhs, &scope);
        let r = rhs.map(|r| self.expr(r, &scope));
        let (li, lt) = l?;
        let (residual, ty) = match r {
            None => (li, lt),
            Some(r) => {
                let (ri, rt) = r?;
                let rspan = rhs.map(|r| r.span).unwrap_or(span);
                if lt.shape != rt.shape {
                    let d = Diagnostic::error(
                        Kind::Shape,
                        format!("the two sides of `~` differ: {} and {}", lt.shape, rt.shape),
                    )
                    .at(rspan, format!("{}", rt.shape))
                    .with_label(lhs.span, format!("{}", lt.shape));
                    self.err(d);
                    return None;
                }
                if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
                    let d = Diagnostic::error(
                        Kind::Unit,
                        format!("the two sides of `~` differ in unit: {} and {}", lt.dim, rt.dim),
                    )
                    .at(rspan, format!("in {}", rt.dim))
                    .with_label(lhs.span, format!("in {}", lt.dim));
                    self.err(d);
                    return None;
                }
                let mut ty = if lt.zero { rt } else { lt };
                ty.constant = lt.constant && rt.constant;
                (Expr::Binary(IBin::Sub, Box::new(li), Box::new(ri)), ty)
            }
        };
        match ty.shape {
            Shape::Scalar | Shape::Vector(_) => {}
            s => {
                let d = Diagnostic::error(Kind::Shape, format!("an observation is a scalar or a vector, found {s}"))
                    .at(lhs.span, format!("{s}"));
                self.err(d);
                return None;
            }
        }
        if ty.constant {
            let d = Diagnostic::error(Kind::Stage, "this observation does not depend on anything")
                .at(lhs.span, "constant")
                .with_note("an observation must involve parameters and usually data");
            self.err(d);
            return None;
        }
        let mut reads_param = false;
        residual.visit_inputs(self.env(), &mut |i| reads_param |= matches!(i, Input::Param(_) | Input::Estimate(..)));
        if !reads_param {
            let d = Diagnostic::error(Kind::Stage, "this observation does not involve any parameter")
                .at(lhs.span, "no parameter")
                .with_help(
                    "`observe N` compares a channel's model with its data; `observe A ~ B` compares two expressions",
                );
            self.err(d);
            return None;
        }
        let sig = self.obs_sigma(sc, sigma, &ty)?;
        Some(Observation {
            name: name.unwrap_or_else(|| format!("obs{k}")),
            residual,
            len: ty.shape.n_elems(),
            dim: ty.dim,
            sigma: sig,
            channel: None,
            span,
        })
    }

    fn obs_sigma(&mut self, sc: &StageScope, sigma: Option<&ast::Expr>, ty: &Ty) -> Option<Option<Expr>> {
        let Some(e) = sigma else { return Some(None) };
        let scope = self.stage_scope(sc, false, "an observation's sigma");
        let (ir, st) = self.expr(e, &scope)?;
        if st.shape != Shape::Scalar && st.shape != ty.shape {
            let d =
                Diagnostic::error(Kind::Shape, format!("sigma must be a scalar or {}, found {}", ty.shape, st.shape))
                    .at(e.span, "wrong shape");
            self.err(d);
            return None;
        }
        if !self.expect_dim(e.span, &st, ty.dim, "the observation's sigma") {
            return None;
        }
        Some(Some(ir))
    }

    fn constraint(&mut self, sc: &StageScope, e: &ast::Expr, span: Span) -> Option<Constraint> {
        let ast::ExprKind::Binary { op, lhs, rhs, .. } = &e.kind else {
            let d = Diagnostic::error(Kind::Stage, "`subject to` needs a comparison: `a <= b`, `a >= b` or `a == b`")
                .at(e.span, "not a comparison");
            self.err(d);
            return None;
        };
        let kind = match op {
            ast::BinOp::Le | ast::BinOp::Lt => (ConstraintKind::Le, false),
            ast::BinOp::Ge | ast::BinOp::Gt => (ConstraintKind::Le, true),
            ast::BinOp::Eq => (ConstraintKind::Eq, false),
            _ => {
                let d = Diagnostic::error(Kind::Stage, "`subject to` needs `<=`, `>=` or `==`")
                    .at(e.span, "not a constraint");
                self.err(d);
                return None;
            }
        };
        let scope = self.stage_scope(sc, false, "a constraint");
        let l = self.expr(lhs, &scope);
        let r = self.expr(rhs, &scope);
        let ((li, lt), (ri, rt)) = (l?, r?);
        if lt.shape != Shape::Scalar || rt.shape != Shape::Scalar {
            let d = Diagnostic::error(Kind::Shape, "a constraint compares scalars").at(e.span, "not scalar");
            self.err(d);
            return None;
        }
        if !lt.fits(rt.dim) && !rt.fits(lt.dim) {
            let d = Diagnostic::error(
                Kind::Unit,
                format!("cannot compare a quantity in {} with one in {}", lt.dim, rt.dim),
            )
            .at(e.span, "units differ");
            self.err(d);
            return None;
        }
        let expr = if kind.1 {
            Expr::Binary(IBin::Sub, Box::new(ri), Box::new(li))
        } else {
            Expr::Binary(IBin::Sub, Box::new(li), Box::new(ri))
        };
        Some(Constraint { expr, kind: kind.0, span })
    }

    fn solver(&mut self, solver: &ast::Ident, settings: &[ast::Setting]) -> Option<SolverSpec> {
        let Some(kind) = SolverKind::lookup(&solver.name) else {
            let names = SolverKind::ALL.map(|(n, _)| n);
            let mut d = Diagnostic::error(Kind::Stage, format!("unknown solver `{}`", solver.name))
                .at(solver.span, "not a solver")
                .with_note(format!("solvers: {}", names.join(", ")));
            if let Some(s) = suggest::closest(&solver.name, names) {
                d = d.with_help(format!("did you mean `{s}`?"));
            }
            self.err(d);
            return None;
        };
        let specs = kind.settings();
        let mut values = settings::defaults(specs);
        let mut seen: Vec<&str> = Vec::new();
        for s in settings {
            let Some(i) = specs.iter().position(|x| x.name == s.name.name) else {
                let names: Vec<&str> = specs.iter().map(|x| x.name).collect();
                let mut d =
                    Diagnostic::error(Kind::Stage, format!("`{}` has no setting `{}`", kind.name(), s.name.name))
                        .at(s.name.span, "unknown setting")
                        .with_note(format!("settings of `{}`: {}", kind.name(), names.join(", ")));
                if let Some(c) = suggest::closest(&s.name.name, names) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                continue;
            };
            if seen.contains(&specs[i].name) {
                let d = Diagnostic::error(Kind::Stage, format!("setting `{}` is given twice", s.name.name))
                    .at(s.name.span, "again");
                self.err(d);
                continue;
            }
            seen.push(specs[i].name);
            let Some(v) = self.const_scalar(&s.value, Dim::NONE, "a solver setting") else { continue };
            if let Err(msg) = specs[i].validate(v) {
                let d = Diagnostic::error(Kind::Value, msg.clone())
                    .at(s.value.span, format!("{v}"))
                    .with_note(specs[i].doc.to_string());
                self.err(d);
                continue;
            }
            values[i] = v;
        }
        Some(SolverSpec::from_values(kind, &values))
    }

    /// `until` and `adjust` are evaluated once per pass, after the solve:
    /// they may read estimates and sigmas, not data, controls or the time.
    fn reads_only_estimates(&mut self, ir: &Expr, span: Span, what: &str) -> bool {
        let mut data = false;
        ir.visit_inputs(self.env(), &mut |i| data |= matches!(i, Input::Channel(..) | Input::Control(_) | Input::Time));
        if data {
            let d = Diagnostic::error(Kind::Stage, format!("{what} may only read estimates"))
                .at(span, "reads data, a control or the time")
                .with_note("it is evaluated once per pass, after the solve");
            self.err(d);
        }
        !data
    }

    fn stage_scope<'s>(&self, sc: &'s StageScope, sigma: bool, what: &'static str) -> Scope<'s> {
        let agg = if sc.intervals.is_some() { AggMode::Data } else { AggMode::No };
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

    fn control_named(&mut self, name: &ast::Ident) -> Option<usize> {
        match self.names.get(&name.name).copied() {
            Some((Entry::Control(c), _)) => Some(c),
            Some((Entry::Poisoned, _)) => None,
            Some((e, _)) => {
                let d = Diagnostic::error(Kind::Name, format!("`{}` is {}, not a control", name.name, e.what()))
                    .at(name.span, "not a control");
                self.err(d);
                None
            }
            None => {
                let cands: Vec<String> = self.controls.iter().map(|c| c.name.clone()).collect();
                let mut d = Diagnostic::error(Kind::Name, format!("unknown control `{}`", name.name))
                    .at(name.span, "not declared");
                if let Some(c) = suggest::closest(&name.name, cands.iter().map(|s| s.as_str())) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
                None
            }
        }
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
