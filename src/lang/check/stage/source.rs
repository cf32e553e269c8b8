//! A stage's source of rows, and what its rows need: the channels its
//! observations read and a value for every control they use.

use super::*;
use crate::lang::ir::Input;
use std::collections::BTreeSet;

impl Checker<'_> {
    pub(super) fn stage_source(&mut self, dr: &mut Draft, source: Option<&ast::StageSource>) {
        match source {
            Some(ast::StageSource::Schedule { name, dwell, take, pairs })
                if self.interval_names.contains_key(&name.name) =>
            {
                self.on_intervals(dr, name, dwell.as_ref(), take.as_ref(), *pairs)
            }
            Some(ast::StageSource::Schedule { name, dwell, take, pairs })
                if self.recording_names.contains_key(&name.name) =>
            {
                self.on_recording(dr, name, dwell.as_ref(), take.as_ref(), *pairs)
            }
            Some(ast::StageSource::Schedule { name, dwell, take, pairs }) => {
                if let Some(span) = pairs {
                    let d = Diagnostic::error(Kind::Stage, "`pairs` needs an interval set")
                        .at(*span, "not on a schedule")
                        .with_note("`on SET pairs` gives one row per pair of consecutive intervals of a recording");
                    self.err(d);
                }
                self.on_schedule(dr, name, dwell.as_ref(), take.as_ref())
            }
            Some(ast::StageSource::Time { var, start, end, step }) => self.over_time(dr, var, start, end, step),
            None => dr.st.source = StageSource::Estimates,
        }
    }

    /// `on SET`: an interval set.
    fn on_intervals(
        &mut self,
        dr: &mut Draft,
        name: &ast::Ident,
        dwell: Option<&ast::Expr>,
        take: Option<&(i64, Span)>,
        pairs: Option<Span>,
    ) {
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
        let rows = match (take, pairs) {
            (Some(n), _) => IntervalRows::Take(n),
            (None, Some(_)) => IntervalRows::Pairs,
            (None, None) => IntervalRows::Means,
        };
        dr.sc.pairs = pairs.is_some();
        match self.interval_sets.get(i) {
            Some(Some(set)) => {
                if let Some(sched) = set.schedule {
                    match self.schedules.get(sched) {
                        Some(Some(s)) => dr.columns = s.columns.clone(),
                        _ => dr.source_failed = true,
                    }
                }
                dr.sc.intervals = Some(i);
                dr.st.source = StageSource::Intervals { set: i, rows };
            }
            // The set has errors of its own: check the stage as if
            // it were fine, so its aggregates raise nothing more.
            _ => {
                dr.sc.intervals = Some(i);
                dr.source_failed = true;
            }
        }
    }

    /// `on RECORDING`: every sample of a recording, a time series for
    /// states to evolve over (checked with the states).
    fn on_recording(
        &mut self,
        dr: &mut Draft,
        name: &ast::Ident,
        dwell: Option<&ast::Expr>,
        take: Option<&(i64, Span)>,
        pairs: Option<Span>,
    ) {
        let (r, _) = self.recording_names[&name.name];
        let extra = dwell.map(|d| (d.span, "dwell")).or(take.map(|t| (t.1, "take"))).or(pairs.map(|p| (p, "pairs")));
        if let Some((span, what)) = extra {
            let d = Diagnostic::error(Kind::Stage, format!("`{what}` does not apply to a recording's samples"))
                .at(span, "not on a recording")
                .with_note("a stage on a recording reads every sample in order; `dwell`, `take` and `pairs` belong to schedules and interval sets");
            self.err(d);
        }
        dr.st.source = StageSource::Recording { recording: r };
    }

    /// `on SCHEDULE [dwell T]`.
    fn on_schedule(
        &mut self,
        dr: &mut Draft,
        name: &ast::Ident,
        dwell: Option<&ast::Expr>,
        take: Option<&(i64, Span)>,
    ) {
        match self.schedule_names.get(&name.name).copied() {
            Some((i, _)) => {
                if let Some((_, span)) = take {
                    let d = Diagnostic::error(Kind::Stage, "`take` needs an interval set")
                        .at(*span, "not on a schedule")
                        .with_note("each row of a schedule is one row of data");
                    self.err(d);
                }
                let dwell = match dwell {
                    Some(d) => self.positive_time(d, "a dwell time"),
                    None => None,
                };
                match self.schedules.get(i) {
                    Some(Some(sched)) => dr.columns = sched.columns.clone(),
                    // The schedule has errors of its own: say nothing more.
                    _ => dr.source_failed = true,
                }
                dr.st.source = StageSource::Schedule { schedule: i, dwell };
            }
            None => {
                dr.source_failed = true;
                let cands: Vec<&str> =
                    self.schedule_names.keys().chain(self.interval_names.keys()).map(|s| s.as_str()).collect();
                let mut d = Diagnostic::error(Kind::Stage, format!("unknown schedule or interval set `{}`", name.name))
                    .at(name.span, "not declared");
                if let Some(c) = suggest::closest(&name.name, cands) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                self.err(d);
            }
        }
    }

    /// `over t in START .. END step H`: a time series.
    fn over_time(&mut self, dr: &mut Draft, var: &ast::Ident, start: &ast::Expr, end: &ast::Expr, step: &ast::Expr) {
        let a = self.const_scalar(start, Dim::TIME, "the start time");
        let b = self.const_scalar(end, Dim::TIME, "the end time");
        let h = self.positive_time(step, "the time step");
        dr.source_failed = a.is_none() || b.is_none() || h.is_none();
        if let (Some(a), Some(b), Some(h)) = (a, b, h) {
            // A span that fails has no samples, which is not news:
            // `source_failed` keeps "no data" from following it.
            if b <= a {
                let d = Diagnostic::error(Kind::Value, "the time span must end after it starts")
                    .at(end.span, "not after the start");
                self.err(d);
                dr.source_failed = true;
            } else if (b - a) / h > 2e9 {
                let d = Diagnostic::error(Kind::Value, "more than 2e9 samples")
                    .at(step.span, "step too small for this span");
                self.err(d);
                dr.source_failed = true;
            } else {
                dr.st.source = StageSource::Time { start: a, end: b, step: h };
            }
        }
        self.local_name(&mut dr.sc, var, Local::Time);
    }

    /// Which channels the stage reads, and whether every control they (and
    /// the observations) need has a value.
    pub(super) fn data_needs(&mut self, s: &ast::StageDecl, st: &mut Stage, columns: &[usize], set: &[usize]) {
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
            // A state equation reads data as inputs (a strapdown
            // mechanization reads the triads it integrates).
            for d in st.dynamics.iter().flat_map(|d| &d.states) {
                d.equation.visit_inputs(env, &mut add);
            }
        }
        let mut channels: Vec<usize> =
            inputs.iter().filter_map(|i| if let Input::Channel(c, _) = i { Some(*c) } else { None }).collect();
        channels.dedup();
        // The data of a channel is produced by its model: its controls must
        // have values too (not on intervals: their data are recorded, or
        // simulated with the recording).
        let recorded = matches!(st.source, StageSource::Intervals { .. } | StageSource::Recording { .. });
        let fed: Option<(String, Vec<usize>)> = match st.source {
            StageSource::Recording { recording } => self
                .recordings
                .get(recording)
                .and_then(|r| r.as_ref())
                .map(|r| (r.name.clone(), r.data.iter().map(|(c, _)| *c).collect())),
            _ => None,
        };
        {
            let env = self.env();
            for c in channels.iter().filter(|_| !recorded) {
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
        let on_pairs = matches!(st.source, StageSource::Intervals { rows: IntervalRows::Pairs, .. });
        // A stage without data that reads a channel: say that once, not
        // also for every control the channel's model needs.
        let reads_data = estimates_only && inputs.iter().any(|i| matches!(i, Input::Channel(..)));
        // A control's rate is zero in a stage: the stage's controls hold
        // still, or (time series) are functions of time whose derivative
        // calc does not take.
        let mut rates = Vec::new();
        for i in &inputs {
            if let Input::Control(r) = i
                && let Some(c) = self.controls[*r].rate_of
            {
                if let Some((_, def)) = st.controls.iter().find(|(k, _)| *k == c) {
                    let mut timed = false;
                    def.visit_inputs(self.env(), &mut |i| timed |= i == Input::Time);
                    if timed {
                        let name = self.controls[c].name.clone();
                        let d = Diagnostic::error(
                            Kind::Stage,
                            format!("`der({name})` in stage `{}`, where `{name}` changes with time", s.name.name),
                        )
                        .at(s.name.span, format!("`{name}` is set to a function of the time here"))
                        .with_note("calc takes the rates of controls that hold still (zero) or move in a simulated recording (`recording NAME on SCHEDULE`), not derivatives of expressions")
                        .with_help(format!("declare the rate as a control of its own and set it in the stage: `control {name}_rate = ...`"));
                        self.err(d);
                    }
                }
                rates.push(*r);
            }
        }
        for r in rates {
            let zero = Expr::Lit(crate::lang::ir::Val::Scalar(0.0));
            st.controls.push((r, zero));
        }
        for i in &inputs {
            match i {
                Input::Control(c) if self.controls[*c].rate_of.is_some() => {}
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
                Input::Channel(c, _) if on_pairs => {
                    let name = self.channels[*c].name.clone();
                    let d = Diagnostic::error(
                        Kind::Stage,
                        format!("stage `{}` on pairs reads `{name}` outside an aggregate", s.name.name),
                    )
                    .at(s.name.span, "a row is a pair of intervals and the motion between them")
                    .with_help(format!("say which samples: `mean({name} in prev)`, `mean({name} in next)`"));
                    self.err(d);
                }
                Input::Channel(c, _) if fed.as_ref().is_some_and(|(_, f)| !f.contains(c)) => {
                    let name = self.channels[*c].name.clone();
                    let rec = fed.as_ref().map(|(r, _)| r.clone()).unwrap_or_default();
                    let d = Diagnostic::error(
                        Kind::Stage,
                        format!("stage `{}` reads `{name}`, which recording `{rec}` does not feed", s.name.name),
                    )
                    .at(s.name.span, format!("on `{rec}`"))
                    .with_help(format!("add `data {name} = COLUMNS` to recording `{rec}`"));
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
}
