//! State-space stages made numerical: the states' transition and the
//! observations compiled to tapes with exact Jacobians, the simulated
//! experiment (the true states propagated with process noise, the channels
//! sampled from their models), and the [`System`] the extended Kalman
//! filter of [`crate::engine::solve::ekf`] runs over.
//!
//! - `next x = f` is the transition itself; `d/dt x = f` is integrated over
//!   each step by the classical fourth-order Runge-Kutta scheme, whose
//!   Jacobian is chained through its four stages (forward-mode tangents of
//!   the scheme, not a linearisation of `f` alone). The data a step reads
//!   are held at the step's start; the time advances through the stages.
//! - Process noise adds `q^2 dt` per step for a density `q` (exact for a
//!   random walk, first order in `dt` for other dynamics), `s^2` for a
//!   standard deviation per step.
//! - A channel known only from data that a stage observes as `observe CH ~
//!   EXPR` is simulated as `EXPR` at the true states and parameters plus
//!   the channel's noise; channels with a model are simulated from it.
//! - The true initial state is the declared truth, else drawn from the
//!   state's initial value and `prior` (what the filter is told), so that
//!   the filter's error statistics can be checked over trials.
//! - Samples come one step at a time, in lockstep with the filter: a long
//!   run never sits in memory (the smoother stores what it must; see the
//!   solver).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::noise::{RowNormals, Stream};
use crate::engine::data::{ChannelLayout, Row, Table, fmt_time, row_sigmas, stage_env, stage_expr};
use crate::engine::recording::Samples as RecordedSamples;
use crate::engine::solve::ekf::System;
use crate::engine::tape::Tape;
use crate::engine::tape::jac::{Plan, Workspace};
use crate::lang::ir::{BinOp, Expr, Input, Slot};
use crate::lang::model::{DynamicsKind, Model, NoiseForm, Stage, StageSource};
use std::sync::Arc;

/// Component offsets of the noise streams, beside the channels' (which
/// use the layout's indices): process noise and the initial state.
const PROCESS_NOISE: u64 = 1 << 32;
const INITIAL_STATE: u64 = 1 << 33;

/// Where a tape input's value comes from at a step.
#[derive(Debug, Clone, Copy)]
enum Src {
    /// `z[k]`: a state or an estimated parameter.
    Z(usize),
    /// A parameter held at its value.
    Point(Slot),
    Time,
    /// A row's data, by layout index.
    Data(usize),
    /// An earlier stage's estimate.
    Value(f64),
    Nan,
}

/// A tape, its Jacobian plan and the buffers of one evaluation.
struct Compiled {
    tape: Tape,
    plan: Plan,
    src: Vec<Src>,
    inputs: Vec<f64>,
    out: Vec<f64>,
    jac: Vec<f64>,
    ws: Workspace,
    regs: Vec<f64>,
}

impl Compiled {
    fn new(tape: Tape, cols: &[Input], src: Vec<Src>) -> Compiled {
        let plan = Plan::new(&tape, cols);
        let (ni, no) = (tape.inputs.len(), tape.n_outputs());
        Compiled {
            plan,
            src,
            inputs: vec![0.0; ni],
            out: vec![0.0; no],
            jac: vec![0.0; no * cols.len()],
            ws: Workspace::default(),
            regs: Vec::new(),
            tape,
        }
    }

    fn fill(&mut self, z: &[f64], point: &[f64], t: f64, data: &[f64]) {
        for (v, s) in self.inputs.iter_mut().zip(&self.src) {
            *v = match *s {
                Src::Z(k) => z[k],
                Src::Point(s) => point[s],
                Src::Time => t,
                Src::Data(i) => data[i],
                Src::Value(x) => x,
                Src::Nan => f64::NAN,
            };
        }
    }

    /// Values and Jacobian.
    fn eval(&mut self, z: &[f64], point: &[f64], t: f64, data: &[f64]) {
        self.fill(z, point, t, data);
        self.plan.eval(&mut self.ws, &self.inputs, &mut self.out, &mut self.jac);
    }

    /// Values only.
    fn value(&mut self, z: &[f64], point: &[f64], t: f64, data: &[f64]) {
        self.fill(z, point, t, data);
        self.tape.eval_f64(&self.inputs, &mut self.regs, &mut self.out);
    }
}

/// An observation group's place among the residual tape's outputs.
#[derive(Debug, Clone)]
struct ObsGroup {
    name: String,
    start: usize,
    len: usize,
    /// Output offset and length of its declared sigma.
    sigma: Option<(usize, usize)>,
}

/// The samples of a state-space stage: simulated step by step, rows of a
/// data file, or a recording's samples.
pub enum Samples {
    Simulated(Box<Simulator>),
    Table(Table),
    Recording(Box<Recorded>),
}

/// A compiled state-space stage and its samples.
pub struct StateSpace {
    /// The state slots, then the estimated parameters: `z`.
    pub states: Vec<Slot>,
    pub free: Vec<Slot>,
    kind: DynamicsKind,
    start: f64,
    dt: f64,
    n_steps: usize,
    point: Vec<f64>,
    f: Compiled,
    h: Compiled,
    /// Layout index of each data column of `h`'s Jacobian (after `z`).
    h_data: Vec<usize>,
    groups: Vec<ObsGroup>,
    noise: Vec<(f64, f64)>,
    samples: Samples,
    row: Row,
    t: f64,
    /// The length of the step from the current row, and on a recording
    /// the data half-way through it and at its end.
    step_dt: f64,
    next: Option<(Vec<f64>, Vec<f64>)>,
    /// Kept rows (`calc simulate`), when asked for.
    pub kept: Option<Table>,
    /// Per observation group, the sum of squared raw residuals at the
    /// linearisation each step's last update used (the prediction).
    raw2: Vec<f64>,
    stage_name: String,
}

/// The value each input of a tape reads, for `z = (states, free)`.
fn sources(tape: &Tape, z_slots: &[Slot], layout: &ChannelLayout, estimates: &[(usize, Slot, f64)]) -> Vec<Src> {
    tape.inputs
        .iter()
        .map(|i| match *i {
            Input::Param(s) => match z_slots.iter().position(|x| *x == s) {
                Some(k) => Src::Z(k),
                None => Src::Point(s),
            },
            Input::Time => Src::Time,
            Input::Channel(c, k) => Src::Data(layout.offsets[c] + k),
            Input::Estimate(st, s) => estimates
                .iter()
                .find(|(a, b, _)| *a == st && *b == s)
                .map(|(_, _, v)| Src::Value(*v))
                .unwrap_or(Src::Nan),
            _ => Src::Nan,
        })
        .collect()
}

/// Parameters held fixed by declaration or by the stage, folded into tapes.
fn constants(model: &Model, stage: &Stage, free: &[Slot]) -> Vec<(Slot, f64)> {
    (0..model.slots.len())
        .filter(|s| !free.contains(s) && !model.groups[model.slots[*s].group].state)
        .filter_map(|s| {
            let declared = model.groups[model.slots[s].group].fixed.then_some(model.slots[s].init);
            let by_stage = stage.fixes.iter().find(|(f, _)| *f == s).and_then(|(_, v)| *v);
            by_stage.or(declared).map(|v| (s, v))
        })
        .collect()
}

/// The states' equations, in state order.
fn equations(stage: &Stage) -> Vec<Expr> {
    let d = stage.dynamics.as_ref().expect("a state-space stage");
    d.states.iter().map(|s| stage_expr(stage, &s.equation)).collect()
}

/// The process noise of every state: variance per second (a density) and
/// per step; a step of `dt` adds `dt * a + b`.
fn process_noise(stage: &Stage) -> Vec<(f64, f64)> {
    let d = stage.dynamics.as_ref().expect("a state-space stage");
    let mut q = Vec::new();
    for s in &d.states {
        for v in &s.noise {
            q.push(match s.noise_form {
                NoiseForm::Density => (v * v, 0.0),
                NoiseForm::PerStep => (0.0, v * v),
            });
        }
    }
    q
}

/// The process-noise variance of every state for a step of `dt`.
fn variances(noise: &[(f64, f64)], dt: f64, q: &mut [f64]) {
    for (q, (a, b)) in q.iter_mut().zip(noise) {
        *q = a * dt + b;
    }
}

/// The step of `d/dt` equations by the classical Runge-Kutta scheme, values
/// only: `f` reads the states (its only columns) and the data of each
/// stage (`data[0]` at the start, `data[1]` half-way, `data[2]` at the end).
fn rk4_value(f: &mut Compiled, x: &[f64], t: f64, dt: f64, data: [&[f64]; 3], next: &mut [f64]) {
    let ns = x.len();
    let mut acc = vec![0.0; ns];
    let mut xs = x.to_vec();
    for (c, (w, h)) in [(1.0, 0.0), (2.0, 0.5), (2.0, 0.5), (1.0, 1.0)].iter().enumerate() {
        f.value(&xs, &[], t + h * dt, data[[0, 1, 1, 2][c]]);
        for (a, k) in acc.iter_mut().zip(&f.out) {
            *a += w * k;
        }
        if c < 3 {
            let hn = if c == 2 { 1.0 } else { 0.5 };
            for i in 0..ns {
                xs[i] = x[i] + hn * dt * f.out[i];
            }
        }
    }
    for i in 0..ns {
        next[i] = x[i] + dt / 6.0 * acc[i];
    }
}

/// The transition's tape at the true parameters, reading the states.
fn truth_transition(model: &Model, stage: &Stage, states: &[Slot], truth: &[f64]) -> Result<Compiled, Diagnostic> {
    let layout = ChannelLayout::new(model);
    let env = stage_env(model, stage);
    let tv = truth.to_vec();
    let st = states.to_vec();
    let known = move |i: Input| match i {
        Input::Param(s) if !st.contains(&s) => tv.get(s).copied(),
        _ => None,
    };
    let cols: Vec<Input> = states.iter().map(|s| Input::Param(*s)).collect();
    let eqs = equations(stage);
    let tape = Tape::compile(env.env(), &eqs.iter().collect::<Vec<_>>(), &known)?;
    let src = sources(&tape, states, &layout, &[]);
    Ok(Compiled::new(tape, &cols, src))
}

/// A recording's samples as a state-space stage reads them: one step per
/// sample, the data a step integrates at its two samples and, half-way,
/// the cubic through the four samples around (all of them are known), and,
/// for a simulated recording,
/// the true states: the equations integrated at the true parameters over
/// the noise-free samples from the states' declared start.
pub struct Recorded {
    samples: Arc<RecordedSamples>,
    /// (channel's position in the samples, component, layout index).
    map: Vec<(usize, usize, usize)>,
    sigma: Vec<f64>,
    width: usize,
    n_controls: usize,
    truth: Option<RecordedTruth>,
}

struct RecordedTruth {
    clean: Arc<RecordedSamples>,
    f: Compiled,
    kind: DynamicsKind,
    x: Vec<f64>,
    /// `ns` per step so far.
    states: Vec<f64>,
}

impl Recorded {
    /// `clean`: the noise-free samples of a simulated recording, for the
    /// true states.
    pub fn new(
        model: &Model,
        si: usize,
        samples: Arc<RecordedSamples>,
        clean: Option<Arc<RecordedSamples>>,
    ) -> Result<Recorded, Diagnostic> {
        let stage = &model.stages[si];
        let StageSource::Recording { recording } = stage.source else {
            return Err(Diagnostic::bug("recorded samples for a stage not on a recording"));
        };
        let rec = &model.recordings[recording];
        let layout = ChannelLayout::new(model);
        let mut map = Vec::new();
        let mut sigma = vec![f64::NAN; layout.width];
        for c in &stage.channels {
            let Some(pos) = samples.channels.iter().position(|(k, _)| k == c) else {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!(
                        "stage `{}` reads `{}`, which recording `{}` does not hold",
                        stage.name, model.channels[*c].name, rec.name
                    ),
                )
                .with_help(format!("add `data {} = COLUMNS` to the recording", model.channels[*c].name)));
            };
            let s = crate::engine::motion::recording_noise(model, *c).map_or(f64::NAN, |nz| samples.sample_sigma(nz));
            for k in 0..model.channels[*c].len() {
                map.push((pos, k, layout.offsets[*c] + k));
                sigma[layout.offsets[*c] + k] = s;
            }
        }
        if samples.len < 2 {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("recording `{}` has {} sample(s); states need at least two", rec.name, samples.len),
            ));
        }
        if samples.time.is_none() && samples.dt.is_none() {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("recording `{}` has no times: states evolve over time", rec.name),
            )
            .at(rec.span, "declared here")
            .with_help("give it a time column (`time COLUMN UNIT`) or a sample rate (`rate R`)"));
        }
        let mut out =
            Recorded { samples, map, sigma, width: layout.width, n_controls: model.controls.len(), truth: None };
        if let Some(clean) = clean {
            let dynamics = stage.dynamics.as_ref().ok_or_else(|| Diagnostic::bug("states without dynamics"))?;
            let states: Vec<Slot> = dynamics.slots(model).collect();
            let x = states.iter().map(|s| model.simulate.truth[*s]).collect();
            out.truth = Some(RecordedTruth {
                f: truth_transition(model, stage, &states, &model.simulate.truth)?,
                clean,
                kind: dynamics.kind,
                x,
                states: Vec::new(),
            });
        }
        Ok(out)
    }

    pub fn len(&self) -> usize {
        self.samples.len
    }

    pub fn is_empty(&self) -> bool {
        self.samples.len == 0
    }

    /// The time of sample `k`, in seconds.
    pub fn time(&self, k: usize) -> f64 {
        match (&self.samples.time, self.samples.dt) {
            (Some(t), _) => t[k],
            (None, Some(dt)) => k as f64 * dt,
            (None, None) => k as f64,
        }
    }

    /// Sample `k`'s data, by layout index (NaN where not read).
    fn data(samples: &RecordedSamples, map: &[(usize, usize, usize)], k: usize, data: &mut Vec<f64>, width: usize) {
        data.clear();
        data.resize(width, f64::NAN);
        for (pos, comp, i) in map {
            data[*i] = samples.channels[*pos].1[*comp][k];
        }
    }

    /// The data half-way through step `k` (from sample `k` to `k + 1`):
    /// the cubic through samples `k - 1` to `k + 2`, `(-a + 9 b + 9 c - d)
    /// / 16` (error of order `dt^4`: a vector turning by `w dt` a step
    /// keeps its length, where the chord of linear interpolation is short
    /// by `(w dt)^2 / 8`); linear at the first and last steps.
    fn midpoint(samples: &RecordedSamples, map: &[(usize, usize, usize)], k: usize, mid: &mut Vec<f64>, width: usize) {
        mid.clear();
        mid.resize(width, f64::NAN);
        let n = samples.len;
        for (pos, comp, i) in map {
            let col = &samples.channels[*pos].1[*comp];
            mid[*i] = if k >= 1 && k + 2 < n {
                (9.0 * (col[k] + col[k + 1]) - col[k - 1] - col[k + 2]) / 16.0
            } else {
                0.5 * (col[k] + col[k + 1])
            };
        }
    }

    /// Row `k`, and the data half-way through its step and at its end.
    fn fill(&mut self, k: usize, row: &mut Row, next: &mut (Vec<f64>, Vec<f64>)) -> Result<(), Diagnostic> {
        row.time = self.time(k);
        row.controls.clear();
        row.controls.resize(self.n_controls, f64::NAN);
        Self::data(&self.samples, &self.map, k, &mut row.data, self.width);
        row.sigma.clone_from(&self.sigma);
        if k + 1 < self.samples.len {
            Self::midpoint(&self.samples, &self.map, k, &mut next.0, self.width);
            Self::data(&self.samples, &self.map, k + 1, &mut next.1, self.width);
        }
        let (t0, t1) = (self.time(k), if k + 1 < self.samples.len { self.time(k + 1) } else { f64::NAN });
        if let Some(tr) = &mut self.truth {
            // The truth at step k; then on to k + 1 over the clean samples.
            tr.states.extend_from_slice(&tr.x);
            if k + 1 < self.samples.len {
                let (mut a, mut mid, mut b) = (Vec::new(), Vec::new(), Vec::new());
                Self::data(&tr.clean, &self.map, k, &mut a, self.width);
                Self::midpoint(&tr.clean, &self.map, k, &mut mid, self.width);
                Self::data(&tr.clean, &self.map, k + 1, &mut b, self.width);
                let mut next_x = vec![0.0; tr.x.len()];
                match tr.kind {
                    DynamicsKind::Discrete => {
                        tr.f.value(&tr.x, &[], t0, &a);
                        next_x.copy_from_slice(&tr.f.out);
                    }
                    DynamicsKind::Continuous => {
                        rk4_value(&mut tr.f, &tr.x, t0, t1 - t0, [&a, &mid, &b], &mut next_x);
                    }
                }
                if next_x.iter().any(|v| !v.is_finite()) {
                    return Err(Diagnostic::error(Kind::Data, format!("the true states are not finite at t = {t1} s")));
                }
                tr.x = next_x;
            }
        }
        Ok(())
    }
}

impl StateSpace {
    /// Compiles `stage` (index `si`) with `free` estimated; other
    /// parameters at `point`. `samples` are the stage's data.
    pub fn new(
        model: &Model,
        si: usize,
        free: &[Slot],
        point: &[f64],
        estimates: &[(usize, Slot, f64)],
        samples: Samples,
    ) -> Result<StateSpace, Diagnostic> {
        let stage = &model.stages[si];
        let dynamics =
            stage.dynamics.as_ref().ok_or_else(|| Diagnostic::bug("StateSpace on a stage without states"))?;
        let (start, step) = match (&stage.source, &samples) {
            (StageSource::Time { start, step, .. }, _) => (*start, *step),
            (StageSource::Recording { .. }, Samples::Recording(r)) => (r.time(0), r.time(1) - r.time(0)),
            _ => return Err(Diagnostic::bug("a state-space stage without a time span")),
        };
        let states: Vec<Slot> = dynamics.slots(model).collect();
        let mut z_slots = states.clone();
        z_slots.extend_from_slice(free);
        let cols: Vec<Input> = z_slots.iter().map(|s| Input::Param(*s)).collect();
        let env = stage_env(model, stage);
        let fixed = constants(model, stage, free);
        let known = move |i: Input| match i {
            Input::Param(s) => fixed.iter().find(|(k, _)| *k == s).map(|(_, v)| *v),
            _ => None,
        };
        let layout = ChannelLayout::new(model);
        let eqs = equations(stage);
        let f_tape = Tape::compile(env.env(), &eqs.iter().collect::<Vec<_>>(), &known)?;
        if f_tape.n_outputs() != states.len() {
            return Err(Diagnostic::bug("state equations of the wrong length"));
        }
        let f_src = sources(&f_tape, &z_slots, &layout, estimates);
        let f = Compiled::new(f_tape, &cols, f_src);
        // Residuals, then the declared sigmas.
        let mut exprs: Vec<Expr> = stage.observations.iter().map(|o| stage_expr(stage, &o.residual)).collect();
        for o in &stage.observations {
            if let Some(s) = &o.sigma {
                exprs.push(stage_expr(stage, s));
            }
        }
        let h_tape = Tape::compile(env.env(), &exprs.iter().collect::<Vec<_>>(), &known)?;
        let data_inputs: Vec<Input> =
            h_tape.inputs.iter().copied().filter(|i| matches!(i, Input::Channel(..))).collect();
        let h_data = data_inputs
            .iter()
            .map(|i| match i {
                Input::Channel(c, k) => layout.offsets[*c] + k,
                _ => 0,
            })
            .collect();
        let mut h_cols = cols.clone();
        h_cols.extend(&data_inputs);
        let mut groups = Vec::new();
        let (mut at, mut sig_expr) = (0, stage.observations.len());
        for (k, o) in stage.observations.iter().enumerate() {
            let len = h_tape.output_lens[k];
            let sigma = o.sigma.as_ref().map(|_| {
                let off: usize = h_tape.output_lens[..sig_expr].iter().sum();
                let l = h_tape.output_lens[sig_expr];
                sig_expr += 1;
                (off, l)
            });
            groups.push(ObsGroup { name: o.name.clone(), start: at, len, sigma });
            at += len;
        }
        let n_groups = groups.len();
        let h_src = sources(&h_tape, &z_slots, &layout, estimates);
        let h = Compiled::new(h_tape, &h_cols, h_src);
        let n_steps = match &samples {
            Samples::Simulated(s) => s.n_steps,
            Samples::Table(t) => t.rows.len(),
            Samples::Recording(r) => r.len(),
        };
        let next = matches!(samples, Samples::Recording(_)).then(Default::default);
        Ok(StateSpace {
            states,
            free: free.to_vec(),
            kind: dynamics.kind,
            start,
            dt: step,
            n_steps,
            point: point.to_vec(),
            f,
            h,
            h_data,
            groups,
            noise: process_noise(stage),
            samples,
            row: Row::default(),
            t: start,
            step_dt: step,
            next,
            kept: None,
            raw2: vec![0.0; n_groups],
            stage_name: stage.name.clone(),
        })
    }

    pub fn n_groups(&self) -> usize {
        self.groups.len()
    }

    /// The observations' raw residuals at `z` (model minus measurement,
    /// SI) and their Jacobian with respect to `z` (rows by `z`,
    /// row-major), at the step last read.
    pub fn raw_observation(&mut self, z: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = z.len();
        let nc = n + self.h_data.len();
        let data = std::mem::take(&mut self.row.data);
        self.h.eval(z, &self.point, self.t, &data);
        self.row.data = data;
        let m: usize = self.groups.iter().map(|g| g.len).sum();
        let r = self.h.out[..m].to_vec();
        let j = (0..m).flat_map(|i| self.h.jac[i * nc..i * nc + n].to_vec()).collect();
        (r, j)
    }

    pub fn raw2(&self) -> &[f64] {
        &self.raw2
    }

    pub fn group_names(&self) -> Vec<String> {
        self.groups.iter().map(|g| g.name.clone()).collect()
    }

    /// The simulated true states, `ns` per step (simulated stages).
    pub fn truth(&self) -> Option<&[f64]> {
        match &self.samples {
            Samples::Simulated(s) => Some(&s.truth),
            Samples::Table(_) => None,
            Samples::Recording(r) => r.truth.as_ref().map(|t| t.states.as_slice()),
        }
    }

    /// The times of the steps.
    pub fn time(&self, k: usize) -> f64 {
        match &self.samples {
            Samples::Table(t) => t.rows[k].time,
            Samples::Simulated(_) => self.start + k as f64 * self.dt,
            Samples::Recording(r) => r.time(k),
        }
    }

    /// The transition from `z` at time `t` with the current row's data: the
    /// next states and `[A B]`.
    fn step(&mut self, z: &[f64], x: &mut [f64], phi: &mut [f64]) {
        let ns = self.states.len();
        let n = z.len();
        let (t, dt) = (self.t, self.step_dt);
        let data = std::mem::take(&mut self.row.data);
        // The data at the stages' times: held, or (a recording) the
        // step's samples and the cubic half-way between them.
        let (mid, end): (&[f64], &[f64]) = match &self.next {
            Some((m, b)) if b.len() == data.len() => (m, b),
            _ => (&data, &data),
        };
        let at = [&data[..], mid, mid, end];
        match self.kind {
            DynamicsKind::Discrete => {
                self.f.eval(z, &self.point, t, &data);
                x.copy_from_slice(&self.f.out);
                phi.copy_from_slice(&self.f.jac);
            }
            DynamicsKind::Continuous => {
                // RK4 with tangents: each stage's state xs and its
                // derivative ds (ns x n) with respect to z.
                let mut d1 = vec![0.0; ns * n];
                for i in 0..ns {
                    d1[i * n + i] = 1.0;
                }
                let mut acc_x = vec![0.0; ns];
                let mut acc_d = vec![0.0; ns * n];
                let mut zs = z.to_vec();
                let mut ds = d1.clone();
                for (c, (w, h)) in [(1.0, 0.0), (2.0, 0.5), (2.0, 0.5), (1.0, 1.0)].iter().enumerate() {
                    self.f.eval(&zs, &self.point, t + h * dt, at[c]);
                    // dk = Jx ds + [0 | Jp].
                    let (k, jac) = (&self.f.out, &self.f.jac);
                    let mut dk = vec![0.0; ns * n];
                    for i in 0..ns {
                        for j in 0..ns {
                            let a = jac[i * n + j];
                            if a != 0.0 {
                                for col in 0..n {
                                    dk[i * n + col] += a * ds[j * n + col];
                                }
                            }
                        }
                        for col in ns..n {
                            dk[i * n + col] += jac[i * n + col];
                        }
                    }
                    for i in 0..ns {
                        acc_x[i] += w * k[i];
                    }
                    for (a, b) in acc_d.iter_mut().zip(&dk) {
                        *a += w * b;
                    }
                    if c < 3 {
                        let hn = if c == 2 { 1.0 } else { 0.5 };
                        for i in 0..ns {
                            zs[i] = z[i] + hn * dt * k[i];
                        }
                        for (e, (a, b)) in ds.iter_mut().zip(d1.iter().zip(&dk)) {
                            *e = a + hn * dt * b;
                        }
                    }
                }
                for i in 0..ns {
                    x[i] = z[i] + dt / 6.0 * acc_x[i];
                }
                for (e, (a, b)) in phi.iter_mut().zip(d1.iter().zip(&acc_d)) {
                    *e = a + dt / 6.0 * b;
                }
            }
        }
        self.row.data = data;
    }
}

impl System for StateSpace {
    fn n_states(&self) -> usize {
        self.states.len()
    }

    fn n_params(&self) -> usize {
        self.free.len()
    }

    fn n_steps(&self) -> usize {
        self.n_steps
    }

    fn begin(&mut self, k: usize) -> Result<(), Diagnostic> {
        match &mut self.samples {
            Samples::Simulated(s) => s.fill(k, &mut self.row)?,
            Samples::Table(t) => self.row.clone_from(&t.rows[k]),
            Samples::Recording(r) => {
                let next = self.next.get_or_insert_with(Default::default);
                r.fill(k, &mut self.row, next)?;
            }
        }
        self.t = self.row.time;
        self.step_dt = if k + 1 < self.n_steps { self.time(k + 1) - self.t } else { self.dt };
        if let Some(kept) = &mut self.kept {
            kept.labels.push(fmt_time(self.row.time));
            kept.rows.push(self.row.clone());
        }
        Ok(())
    }

    fn observe(
        &mut self,
        z: &[f64],
        last: bool,
        r: &mut Vec<f64>,
        h: &mut Vec<f64>,
        groups: &mut Vec<usize>,
    ) -> Result<(), Diagnostic> {
        let n = z.len();
        let data = std::mem::take(&mut self.row.data);
        self.h.eval(z, &self.point, self.t, &data);
        self.row.data = data;
        r.clear();
        h.clear();
        groups.clear();
        let nc = n + self.h_data.len();
        let label = fmt_time(self.t);
        for (gi, g) in self.groups.iter().enumerate() {
            let res = &self.h.out[g.start..g.start + g.len];
            if last {
                self.raw2[gi] += res.iter().map(|v| v * v).sum::<f64>();
            }
            let jac = |i: usize| &self.h.jac[(g.start + i) * nc..(g.start + i + 1) * nc];
            // The group's covariance: declared sigmas, else the data's noise
            // through the residual's data Jacobian.
            let mut cov = vec![0.0; g.len * g.len];
            match g.sigma {
                Some((at, l)) => {
                    for i in 0..g.len {
                        let s = self.h.out[at + if l == 1 { 0 } else { i }];
                        cov[i * g.len + i] = s * s;
                    }
                }
                None => {
                    for i in 0..g.len {
                        for j in 0..g.len {
                            let (a, b) = (jac(i), jac(j));
                            cov[i * g.len + j] = self
                                .h_data
                                .iter()
                                .enumerate()
                                .filter(|(d, _)| a[n + d] != 0.0 && b[n + d] != 0.0)
                                .map(|(d, col)| a[n + d] * b[n + d] * self.row.sigma[*col].powi(2))
                                .sum();
                        }
                    }
                }
            }
            let mut l = Vec::new();
            if !crate::engine::problem::cholesky(&cov, g.len, &mut l) {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!("observation `{}` has no noise to weight it by (row `{label}`)", g.name),
                )
                .with_help(
                    "declare `noise SIGMA at RATE` on the measured channel, or `sigma EXPR` on the observation",
                ));
            }
            // Whiten: L^-1 r and L^-1 H (forward substitution).
            let base = r.len();
            for i in 0..g.len {
                let mut ri = res[i];
                let mut hi: Vec<f64> = jac(i)[..n].to_vec();
                for j in 0..i {
                    let lij = l[i * g.len + j];
                    ri -= lij * r[base + j];
                    for c in 0..n {
                        hi[c] -= lij * h[(base + j) * n + c];
                    }
                }
                let d = l[i * g.len + i];
                r.push(ri / d);
                h.extend(hi.iter().map(|v| v / d));
                groups.push(gi);
            }
        }
        if r.iter().chain(h.iter()).any(|v| !v.is_finite()) {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("stage `{}`: an observation is not finite at row `{label}`", self.stage_name),
            )
            .with_help("check the data of that row for NaN or missing values"));
        }
        Ok(())
    }

    fn propagate(&mut self, z: &[f64], x: &mut [f64], phi: &mut [f64], q: &mut [f64]) -> Result<(), Diagnostic> {
        self.step(z, x, phi);
        variances(&self.noise, self.step_dt, q);
        if x.iter().chain(phi.iter()).any(|v| !v.is_finite()) {
            return Err(Diagnostic::error(
                Kind::Solver,
                format!("stage `{}`: the state transition is not finite at t = {} s", self.stage_name, self.t),
            ));
        }
        Ok(())
    }
}

/// The simulated experiment of a state-space stage, one step at a time.
pub struct Simulator {
    n_steps: usize,
    start: f64,
    dt: f64,
    kind: DynamicsKind,
    /// Modelled channels at the truth: (layout index of each output).
    channels: Option<(Compiled, Vec<usize>)>,
    /// Data-only channels observed as `CH ~ EXPR`: `EXPR` at the truth.
    measured: Option<(Compiled, Vec<usize>)>,
    /// The transition at the truth (inputs: the states).
    f: Compiled,
    x: Vec<f64>,
    q: Vec<f64>,
    sigma: Vec<f64>,
    width: usize,
    n_controls: usize,
    stream: Stream,
    noisy: bool,
    /// The true states, `ns` per step so far.
    pub truth: Vec<f64>,
}

impl Simulator {
    pub fn new(model: &Model, si: usize, truth: &[f64], stream: Stream, noisy: bool) -> Result<Simulator, Diagnostic> {
        let stage = &model.stages[si];
        let dynamics = stage.dynamics.as_ref().ok_or_else(|| Diagnostic::bug("Simulator on a stage without states"))?;
        let StageSource::Time { start, step, .. } = stage.source else {
            return Err(Diagnostic::bug("a state-space stage without a time span"));
        };
        let n_steps = crate::engine::data::sample_count(stage) as usize;
        let states: Vec<Slot> = dynamics.slots(model).collect();
        let layout = ChannelLayout::new(model);
        let env = stage_env(model, stage);
        let tv = truth.to_vec();
        let st = states.clone();
        let known = move |i: Input| match i {
            Input::Param(s) if !st.contains(&s) => tv.get(s).copied(),
            _ => None,
        };
        let cols: Vec<Input> = states.iter().map(|s| Input::Param(*s)).collect();
        let no_estimates: &[(usize, Slot, f64)] = &[];
        let compile = |exprs: &[Expr]| -> Result<Compiled, Diagnostic> {
            let tape = Tape::compile(env.env(), &exprs.iter().collect::<Vec<_>>(), &known)?;
            let src = sources(&tape, &states, &layout, no_estimates);
            Ok(Compiled::new(tape, &cols, src))
        };
        // Channels with a model, and data-only channels observed `CH ~ EXPR`.
        let mut modelled = (Vec::new(), Vec::new());
        let mut measured = (Vec::new(), Vec::new());
        for c in &stage.channels {
            let ch = &model.channels[*c];
            if let Some(m) = &ch.model {
                modelled.0.push(stage_expr(stage, m));
                modelled.1.extend((0..ch.len()).map(|k| layout.offsets[*c] + k));
                continue;
            }
            let rhs = stage.observations.iter().find_map(|o| match &o.residual {
                Expr::Binary(BinOp::Sub, l, r) if matches!(**l, Expr::Channel { id, .. } if id == *c) => Some(r),
                _ => None,
            });
            let Some(rhs) = rhs else {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!("`{}` has no model, so stage `{}` cannot be simulated", ch.name, stage.name),
                )
                .with_help(format!(
                    "observe it as `observe {} ~ EXPR` (simulated as EXPR), or give the stage data with `--data`",
                    ch.name
                )));
            };
            measured.0.push(stage_expr(stage, rhs));
            measured.1.extend((0..ch.len()).map(|k| layout.offsets[*c] + k));
        }
        let channels = if modelled.0.is_empty() { None } else { Some((compile(&modelled.0)?, modelled.1)) };
        let measured = if measured.0.is_empty() { None } else { Some((compile(&measured.0)?, measured.1)) };
        let f = truth_transition(model, stage, &states, truth)?;
        // The true initial state: declared, else drawn from what the filter
        // is told about it.
        let x = states
            .iter()
            .enumerate()
            .map(|(j, s)| {
                let info = &model.slots[*s];
                if model.simulate.declared[*s] || !noisy {
                    truth[*s]
                } else {
                    info.init + info.prior_sigma.unwrap_or(0.0) * stream.normal(0, INITIAL_STATE + j as u64)
                }
            })
            .collect();
        Ok(Simulator {
            n_steps,
            start,
            dt: step,
            kind: dynamics.kind,
            channels,
            measured,
            f,
            x,
            q: {
                let mut q = vec![0.0; states.len()];
                variances(&process_noise(stage), step, &mut q);
                q
            },
            sigma: row_sigmas(model, stage, step),
            width: layout.width,
            n_controls: model.controls.len(),
            stream,
            noisy,
            truth: Vec::new(),
        })
    }

    /// Row `k` (rows come in order): the data of the true state at step
    /// `k`, which then moves on to step `k + 1`.
    fn fill(&mut self, k: usize, row: &mut Row) -> Result<(), Diagnostic> {
        let t = self.start + k as f64 * self.dt;
        row.time = t;
        row.controls.clear();
        row.controls.resize(self.n_controls, f64::NAN);
        row.data.clear();
        row.data.resize(self.width, f64::NAN);
        row.sigma.clone_from(&self.sigma);
        let x = self.x.clone();
        if let Some((c, idx)) = &mut self.channels {
            c.value(&x, &[], t, &row.data);
            for (v, i) in c.out.iter().zip(idx.iter()) {
                row.data[*i] = *v;
            }
        }
        if let Some((c, idx)) = &mut self.measured {
            c.value(&x, &[], t, &row.data);
            for (v, i) in c.out.iter().zip(idx.iter()) {
                row.data[*i] = *v;
            }
        }
        if self.noisy {
            let mut normals = RowNormals::of(self.stream.row_key(k as u64));
            for (i, v) in row.data.iter_mut().enumerate() {
                if v.is_finite() && self.sigma[i].is_finite() {
                    *v += self.sigma[i] * normals.get(i as u64);
                }
            }
        }
        self.truth.extend_from_slice(&x);
        // The truth moves on with the data it reads held over the step.
        let ns = x.len();
        let mut next = vec![0.0; ns];
        match self.kind {
            DynamicsKind::Discrete => {
                self.f.value(&x, &[], t, &row.data);
                next.copy_from_slice(&self.f.out);
            }
            DynamicsKind::Continuous => {
                let d = &row.data;
                rk4_value(&mut self.f, &x, t, self.dt, [d, d, d], &mut next);
            }
        }
        if self.noisy {
            for (j, v) in next.iter_mut().enumerate() {
                if self.q[j] > 0.0 {
                    *v += self.q[j].sqrt() * self.stream.normal(k as u64, PROCESS_NOISE + j as u64);
                }
            }
        }
        if next.iter().any(|v| !v.is_finite()) {
            return Err(Diagnostic::error(Kind::Data, format!("the simulated states are not finite at t = {t} s")));
        }
        self.x = next;
        Ok(())
    }
}
