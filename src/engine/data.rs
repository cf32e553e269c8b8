//! The rows a stage sees: one per schedule position (or per sample at a
//! position), or one per time sample, each with the control values the
//! model uses, the time, the measured channel values and their standard
//! deviations.
//!
//! Rows come from a [`RowSource`]: a materialised [`Table`] (schedule
//! stages, data files) or a [`SimulatedSeries`] that computes each time
//! sample on demand, so that a long time series never sits in memory.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::noise::{RowNormals, Stream};
use crate::engine::tape::jac::{Plan, Workspace};
use crate::engine::tape::{Node, Tape};
use crate::lang::ir::{Expr, Input, OwnedEnv, Substitution, Val, shared};
use crate::lang::model::{Model, Noise, Samples, Stage, StageSource};

/// One row.
#[derive(Debug, Default, PartialEq)]
pub struct Row {
    /// Control values the model uses, indexed by control (NaN where unset).
    pub controls: Vec<f64>,
    pub time: f64,
    /// Every channel's components, flattened in channel order
    /// ([`ChannelLayout`]); NaN for channels the stage does not read.
    pub data: Vec<f64>,
    /// Standard deviation of each entry of `data` (NaN when unknown).
    pub sigma: Vec<f64>,
}

/// Written out so that `clone_from` reuses the vectors (the derived one
/// allocates three per row read).
impl Clone for Row {
    fn clone(&self) -> Row {
        Row { controls: self.controls.clone(), time: self.time, data: self.data.clone(), sigma: self.sigma.clone() }
    }

    fn clone_from(&mut self, source: &Row) {
        self.controls.clone_from(&source.controls);
        self.time = source.time;
        self.data.clone_from(&source.data);
        self.sigma.clone_from(&source.sigma);
    }
}

/// A source of rows, read in order (possibly several times).
pub trait RowSource {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn label(&self, k: usize) -> String;
    /// Writes row `k` into `row` (whose vectors are reused).
    fn fill(&mut self, k: usize, row: &mut Row);
    /// A simulated series read whole and in order: what determines its
    /// samples, and their measured values (taken), for a later stage that
    /// reads the same samples ([`SimulatedSeries::with_kept`]); and, where
    /// it was asked to keep them too ([`SimulatedSeries::keeping_clean`]),
    /// its noise-free values under the noise-free series' key. Empty for
    /// any other source.
    fn kept_series(&mut self) -> Vec<(SeriesKey, Vec<f64>)> {
        Vec::new()
    }
    /// The vectors it kept samples in that [`RowSource::kept_series`] did
    /// not take, for a later series to fill
    /// ([`SimulatedSeries::with_buffers`]). Empty for any other source.
    fn buffers(&mut self) -> Vec<Vec<f64>> {
        Vec::new()
    }
}

/// Materialised rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Table {
    pub labels: Vec<String>,
    pub rows: Vec<Row>,
}

impl RowSource for Table {
    fn len(&self) -> usize {
        self.rows.len()
    }
    fn label(&self, k: usize) -> String {
        self.labels[k].clone()
    }
    fn fill(&mut self, k: usize, row: &mut Row) {
        row.clone_from(&self.rows[k]);
    }
}

/// Rows read where they are (a data file's, held by the run's options),
/// not copied.
impl RowSource for &Table {
    fn len(&self) -> usize {
        self.rows.len()
    }
    fn label(&self, k: usize) -> String {
        self.labels[k].clone()
    }
    fn fill(&mut self, k: usize, row: &mut Row) {
        row.clone_from(&self.rows[k]);
    }
}

/// Where each channel's components sit in a row's data vector.
#[derive(Debug, Clone)]
pub struct ChannelLayout {
    pub offsets: Vec<usize>,
    pub width: usize,
}

impl ChannelLayout {
    pub fn new(model: &Model) -> ChannelLayout {
        let mut offsets = Vec::new();
        let mut w = 0;
        for c in &model.channels {
            offsets.push(w);
            w += c.len();
        }
        ChannelLayout { offsets, width: w }
    }
}

/// The environment of a stage: its control definitions inlined into every
/// let and function body.
pub fn stage_env(model: &Model, stage: &Stage) -> OwnedEnv {
    let defs = stage.controls.clone();
    OwnedEnv::substituted(model.env(), &|i| control_def(&defs, i))
}

fn control_def(defs: &[(usize, Expr)], i: Input) -> Option<Expr> {
    match i {
        Input::Control(c) => defs.iter().find(|(k, _)| *k == c).map(|(_, e)| e.clone()),
        _ => None,
    }
}

/// Inlines a stage's control definitions into an expression.
pub fn stage_expr(stage: &Stage, e: &Expr) -> Expr {
    e.substitute(&|i| control_def(&stage.controls, i))
}

/// Number of samples of a time-series stage and their times.
pub fn sample_count(stage: &Stage) -> u64 {
    match stage.source {
        StageSource::Time { start, end, step } => ((end - start) / step + 1e-9).floor() as u64 + 1,
        _ => 0,
    }
}

/// Prints a time for row labels: `t=6h`, `t=90s`.
pub fn fmt_time(t: f64) -> String {
    if t != 0.0 && (t / 3600.0).fract() == 0.0 { format!("t={}h", t / 3600.0) } else { format!("t={t}s") }
}

/// How one stage's data are simulated.
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// Parameter values of the simulated instrument.
    pub truth: Vec<f64>,
    pub stream: Stream,
    /// Physical control offsets (from `repeat ... adjust`), by control.
    pub offsets: Vec<f64>,
    /// Add noise (false: the noise-free model).
    pub noisy: bool,
}

/// Compiles the models of the channels a stage reads, with the parameters
/// at `truth` and the physical control offsets of controls the stage
/// defines applied (schedule columns are offset numerically, per row).
pub fn channel_tape(model: &Model, stage: &Stage, truth: &[f64], offsets: &[f64]) -> Result<Tape, Diagnostic> {
    let columns = schedule_columns(model, stage);
    let offsets: Vec<f64> =
        offsets.iter().enumerate().map(|(c, o)| if columns.contains(&c) { 0.0 } else { *o }).collect();
    let spec_offsets = offsets.clone();
    let shift = move |i: Input| match i {
        Input::Control(c) if offsets.get(c).is_some_and(|o| *o != 0.0) => Some(Expr::Binary(
            crate::lang::ir::BinOp::Add,
            Box::new(Expr::Input(i)),
            Box::new(Expr::Lit(Val::Scalar(offsets[c]))),
        )),
        _ => None,
    };
    // Stage-defined controls are inlined first, then shifted: a control
    // defined by the stage and adjusted moves by the same offset.
    // One substitution for all the definitions keeps what they share
    // shared, and each (offset) definition is one shared node, so that a
    // control read many times is evaluated once.
    let mut shifting = Substitution::new(&shift);
    let defs: Vec<(usize, Expr)> = stage
        .controls
        .iter()
        .map(|(c, e)| (*c, shared(add_offset(shifting.apply(e), spec_offsets.get(*c).copied().unwrap_or(0.0)))))
        .collect();
    let sub = |i: Input| match i {
        Input::Control(c) => match defs.iter().find(|(k, _)| *k == c) {
            Some((_, e)) => Some(e.clone()),
            None => shift(i),
        },
        _ => None,
    };
    let env = OwnedEnv::substituted(model.env(), &sub);
    let mut exprs: Vec<Expr> = Vec::new();
    for c in &stage.channels {
        let ch = &model.channels[*c];
        let Some(m) = &ch.model else {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("`{}` has no model, so stage `{}` cannot be simulated", ch.name, stage.name),
            )
            .with_help("give the stage data: `--data` with a data file, or put it `on` intervals of a recording"));
        };
        exprs.push(m.substitute(&sub));
    }
    let refs: Vec<&Expr> = exprs.iter().collect();
    let truth = truth.to_vec();
    let known = move |i: Input| match i {
        Input::Param(s) => truth.get(s).copied(),
        _ => None,
    };
    Tape::compile(env.env(), &refs, &known)
}

/// The offsets of `offsets` that a channel tape of this stage bakes in.
pub fn tape_offsets(model: &Model, stage: &Stage, offsets: &[f64]) -> Vec<f64> {
    let columns = schedule_columns(model, stage);
    offsets.iter().enumerate().map(|(c, o)| if columns.contains(&c) { 0.0 } else { *o }).collect()
}

fn schedule_columns(model: &Model, stage: &Stage) -> Vec<usize> {
    match &stage.source {
        StageSource::Schedule { schedule, .. } => model.schedules[*schedule].columns.clone(),
        _ => Vec::new(),
    }
}

fn add_offset(e: Expr, o: f64) -> Expr {
    if o == 0.0 {
        e
    } else {
        Expr::Binary(crate::lang::ir::BinOp::Add, Box::new(e), Box::new(Expr::Lit(Val::Scalar(o))))
    }
}

/// The noise of channel `c` in `stage`: the stage's `simulate` override,
/// else the model's `simulate` block, else the channel's declaration.
pub fn effective_noise<'m>(model: &'m Model, stage: &'m Stage, c: usize) -> Option<&'m Noise> {
    let find = |list: &'m [(usize, Noise)]| list.iter().find(|(k, _)| *k == c).map(|(_, n)| n);
    find(&stage.noise).or_else(|| find(&model.simulate.noise)).or(model.channels[c].noise.as_ref())
}

/// Standard deviation of one row's value of every channel component, for
/// rows that average `n` samples; NaN where the channel declares no noise.
pub(crate) fn row_sigmas(model: &Model, stage: &Stage, n: f64) -> Vec<f64> {
    let layout = ChannelLayout::new(model);
    let mut s = vec![f64::NAN; layout.width];
    for (c, ch) in model.channels.iter().enumerate() {
        let noise = effective_noise(model, stage, c);
        if let Some(nz) = noise {
            let samples = (nz.rate * n).max(1.0);
            for k in 0..ch.len() {
                s[layout.offsets[c] + k] = nz.sigma / samples.sqrt();
            }
        }
    }
    s
}

/// The declared noise of every channel component, as (sigma, rate).
fn channel_noise(model: &Model, stage: &Stage) -> Vec<Option<(f64, f64)>> {
    let layout = ChannelLayout::new(model);
    let mut out = vec![None; layout.width];
    for (c, ch) in model.channels.iter().enumerate() {
        let noise = effective_noise(model, stage, c);
        if let Some(nz) = noise {
            for k in 0..ch.len() {
                out[layout.offsets[c] + k] = Some((nz.sigma, nz.rate));
            }
        }
    }
    out
}

fn samples_mode(model: &Model, stage: &Stage) -> Samples {
    stage.samples.unwrap_or(model.simulate.samples)
}

/// The most rows of one stage held in memory at once (language.md section
/// 19): the samples `samples kept` simulates for a schedule stage, and the
/// rows `calc simulate`, `calc plot` and `calc report` keep (a simulated
/// time series is streamed by all but `calc report`). A row holds its
/// controls, values, sigmas and label: 2,000,000 rows of a time series took
/// 727 MB in `calc plot` (issue 14), so this is about 400 MB.
pub const MAX_KEPT_ROWS: u64 = 1_000_000;

/// A channel tape ready to simulate with: the tape, and its batched plan
/// without free inputs (values only, equal to [`Tape::eval_f64`]'s bit for
/// bit) with the plan's workspace. Made once, used for every trial.
#[derive(Debug)]
pub struct SimTape {
    pub tape: Tape,
    plan: Plan,
    ws: Workspace,
}

impl SimTape {
    pub fn new(tape: Tape) -> SimTape {
        let plan = Plan::new(&tape, &[]);
        SimTape { tape, plan, ws: Workspace::default() }
    }

    /// The values of `rows` rows of inputs (row-major) into `out`.
    fn eval(&mut self, inputs: &[f64], rows: usize, out: &mut [f64]) {
        self.plan.eval_batch(&mut self.ws, inputs, rows, out, &mut []);
    }
}

/// A copy with a workspace of its own (the workspace is scratch).
impl Clone for SimTape {
    fn clone(&self) -> SimTape {
        SimTape { tape: self.tape.clone(), plan: self.plan.clone(), ws: Workspace::default() }
    }
}

/// Simulates the rows of a schedule stage (one per position, or one per
/// sample with `samples kept`), at most [`MAX_KEPT_ROWS`].
pub fn simulate_schedule(model: &Model, stage: &Stage, spec: &SimSpec) -> Result<Table, Diagnostic> {
    let mut sim = SimTape::new(channel_tape(model, stage, &spec.truth, &spec.offsets)?);
    simulate_schedule_with(model, stage, &mut sim, spec)
}

/// [`simulate_schedule`] with the channel tape compiled already (see
/// [`channel_tape`]).
pub fn simulate_schedule_with(
    model: &Model,
    stage: &Stage,
    sim: &mut SimTape,
    spec: &SimSpec,
) -> Result<Table, Diagnostic> {
    let mut table = Table::default();
    simulate_schedule_into(model, stage, sim, spec, &mut table)?;
    Ok(table)
}

/// [`simulate_schedule_with`] into `table`, whose rows and labels are
/// overwritten in place (their vectors reused: a Monte Carlo trial does
/// not allocate the rows of its positions again).
pub fn simulate_schedule_into(
    model: &Model,
    stage: &Stage,
    sim: &mut SimTape,
    spec: &SimSpec,
    table: &mut Table,
) -> Result<(), Diagnostic> {
    let tape = &sim.tape;
    let StageSource::Schedule { schedule, dwell } = &stage.source else {
        return Err(Diagnostic::bug("simulate_schedule on a stage without a schedule"));
    };
    let sched = &model.schedules[*schedule];
    let layout = ChannelLayout::new(model);
    let noise = channel_noise(model, stage);
    // The noise of the channels this stage reads; the others are not
    // simulated here, so their rates and noise do not matter.
    let read: Vec<(f64, f64)> = stage
        .channels
        .iter()
        .flat_map(|c| {
            let o = layout.offsets[*c];
            (o..o + model.channels[*c].len()).filter_map(|idx| noise[idx])
        })
        .collect();
    let fastest = read.iter().map(|(_, r)| *r).fold(0.0, f64::max);
    let mode = samples_mode(model, stage);
    let nc = model.controls.len();
    let reps_of = |d: Option<f64>| match (mode, d) {
        (Samples::Kept, Some(d)) => ((fastest * d).round() as u64).max(1),
        _ => 1,
    };
    // The rows are counted before any is made.
    let total = sched.rows.iter().fold(0u64, |n, r| n.saturating_add(reps_of(dwell.or(r.dwell))));
    if total > MAX_KEPT_ROWS {
        return Err(Diagnostic::error(
            Kind::Value,
            format!(
                "stage `{}` would keep {total} samples, more than {MAX_KEPT_ROWS}: `samples kept` makes a row of every sample of every dwell",
                stage.name
            ),
        )
        .at(stage.span, "simulated here")
        .with_help("shorten the dwell times, lower the channels' rates, or simulate `samples averaged`"));
    }
    let mut row_index = 0u64;
    let total = total as usize;
    table.rows.truncate(total);
    table.labels.truncate(total);
    table.rows.reserve(total - table.rows.len());
    table.labels.reserve(total - table.labels.len());
    let controls = |r: &crate::lang::model::ScheduleRow, ctl: &mut Vec<f64>| {
        ctl.clear();
        ctl.resize(nc, f64::NAN);
        for (k, c) in sched.columns.iter().enumerate() {
            ctl[*c] = r.values[k];
        }
    };
    // The noise-free values of every position at once, in vector lanes.
    // The data are taken where the controls physically are: nominal plus
    // the offsets `repeat ... adjust` applied.
    let no = tape.n_outputs();
    let mut inputs = Vec::with_capacity(sched.rows.len() * tape.inputs.len());
    let mut ctl = Vec::with_capacity(nc);
    for r in &sched.rows {
        controls(r, &mut ctl);
        inputs.extend(tape.inputs.iter().map(|i| match i {
            Input::Control(c) => ctl[*c] + spec.offsets.get(*c).copied().unwrap_or(0.0),
            _ => f64::NAN,
        }));
    }
    let mut values = vec![0.0; sched.rows.len() * no];
    sim.eval(&inputs, sched.rows.len(), &mut values);
    let key = spec.stream.key();
    for (ri, r) in sched.rows.iter().enumerate() {
        let dwell = dwell.or(r.dwell);
        let out = &values[ri * no..(ri + 1) * no];
        let reps = reps_of(dwell);
        let per_row = match (mode, dwell) {
            (Samples::Averaged, Some(d)) => d,
            _ => 0.0,
        };
        if spec.noisy && dwell.is_none() && !read.is_empty() {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("stage `{}` needs a dwell time to simulate row `{}`", stage.name, r.label),
            )
            .with_help("give the stage `on SCHEDULE dwell T`, or the schedule or row a `dwell`"));
        }
        for rep in 0..reps {
            let at = row_index as usize;
            if at == table.rows.len() {
                table.rows.push(Row::default());
                table.labels.push(String::new());
            }
            let row = &mut table.rows[at];
            controls(r, &mut row.controls);
            row.time = 0.0;
            row.data.clear();
            row.data.resize(layout.width, f64::NAN);
            row.sigma.clear();
            row.sigma.resize(layout.width, f64::NAN);
            let mut k = 0;
            let mut normals = RowNormals::of(Stream::row_key_of(key, row_index));
            for c in &stage.channels {
                let n = model.channels[*c].len();
                for j in 0..n {
                    let idx = layout.offsets[*c] + j;
                    let mut v = out[k + j];
                    let sig = noise[idx].map(|(s, rate)| s / (rate * per_row).max(1.0).sqrt()).unwrap_or(f64::NAN);
                    if spec.noisy && sig.is_finite() {
                        v += sig * normals.get(idx as u64);
                    }
                    row.data[idx] = v;
                    row.sigma[idx] = sig;
                }
                k += n;
            }
            let label = &mut table.labels[at];
            label.clear();
            if reps == 1 {
                label.push_str(&r.label);
            } else {
                use std::fmt::Write;
                let _ = write!(label, "{}#{}", r.label, rep + 1);
            }
            row_index += 1;
        }
    }
    Ok(())
}

/// A time-series stage's samples, computed on demand.
///
/// Samples on the grid are computed `SIM_BATCH` (256) at a time in the tape's
/// vector lanes ([`Plan::eval_batch`] with no free inputs, whose values
/// equal [`Tape::eval_f64`]'s bit for bit), since rows are read in order.
pub struct SimulatedSeries {
    sim: SimTape,
    layout: ChannelLayout,
    channels: Vec<(usize, usize)>,
    noise: Vec<f64>,
    stream: Stream,
    /// The noise stream's [`Stream::key`].
    stream_key: u64,
    noisy: bool,
    start: f64,
    step: f64,
    n: u64,
    nc: usize,
    inputs: Vec<f64>,
    out: Vec<f64>,
    /// Channel values of the samples `cached.start..cached.end`, and their
    /// noise: `pairs` normal pairs per sample (`Stream::pair_of` of pair
    /// `p` at `p`; the pairs of noisy components in `noisy_pairs`).
    cached: std::ops::Range<usize>,
    cache: Vec<f64>,
    normals: Vec<[f64; 2]>,
    pairs: usize,
    noisy_pairs: Vec<u64>,
    /// The measured components of the samples the first pass made, in
    /// order, where the whole series fits in [`KEPT_BYTES`]: later passes
    /// read them instead of simulating again (the same values).
    kept: Vec<f64>,
    keeping: bool,
    /// The same components before the noise is added, where a noise-free
    /// run of the same series follows (its target): the values it would
    /// simulate, since the noise is added to them.
    clean: Vec<f64>,
    keeping_clean: bool,
    /// Measured components per sample (of the channels read).
    width: usize,
}

/// What determines a simulated series' samples: the channel tape (with the
/// truth and offsets it bakes in), the noise stream and whether it is
/// used, the time grid, the channels and their noise. Two stages whose keys
/// are equal read the same values (`simulate { stream ... }` with the same
/// sensor model and grid).
#[derive(Debug, Clone)]
pub struct SeriesKey {
    tape: Tape,
    stream: Stream,
    noisy: bool,
    grid: (u64, u64, u64),
    channels: Vec<(usize, usize)>,
    noise: Vec<u64>,
}

impl SeriesKey {
    /// Whether the samples carry simulated noise.
    pub fn is_noisy(&self) -> bool {
        self.noisy
    }
}

impl PartialEq for SeriesKey {
    fn eq(&self, o: &SeriesKey) -> bool {
        // Constants by their bits: a signed zero or a NaN is not another.
        let same_nodes = self.tape.nodes.len() == o.tape.nodes.len()
            && self.tape.nodes.iter().zip(&o.tape.nodes).all(|(a, b)| match (a, b) {
                (Node::Const(x), Node::Const(y)) => x.to_bits() == y.to_bits(),
                _ => a == b,
            });
        same_nodes
            && self.tape.inputs == o.tape.inputs
            && self.tape.outputs == o.tape.outputs
            && (self.stream, self.noisy, self.grid) == (o.stream, o.noisy, o.grid)
            && self.channels == o.channels
            && self.noise == o.noise
    }
}

/// Samples simulated together.
const SIM_BATCH: usize = 256;

/// The most a simulated series keeps of its samples for the passes after
/// the first (8 MiB: 48 h of a triad at 1 Hz is 4.1 MB). Longer series are
/// simulated again on every pass, so that memory does not grow with them.
pub const KEPT_BYTES: usize = 8 << 20;

impl SimulatedSeries {
    pub fn new(model: &Model, stage: &Stage, spec: &SimSpec) -> Result<SimulatedSeries, Diagnostic> {
        let tape = channel_tape(model, stage, &spec.truth, &spec.offsets)?;
        SimulatedSeries::with_tape(model, stage, SimTape::new(tape), spec)
    }

    /// With the channel tape compiled already (see [`channel_tape`]).
    pub fn with_tape(
        model: &Model,
        stage: &Stage,
        sim: SimTape,
        spec: &SimSpec,
    ) -> Result<SimulatedSeries, Diagnostic> {
        let StageSource::Time { start, step, .. } = stage.source else {
            return Err(Diagnostic::bug("SimulatedSeries on a stage without a time span"));
        };
        let layout = ChannelLayout::new(model);
        let sig = row_sigmas(model, stage, step);
        let channels = stage.channels.iter().map(|c| (*c, model.channels[*c].len())).collect();
        let n_out = sim.tape.n_outputs();
        let n = sample_count(stage);
        let width: usize = stage.channels.iter().map(|c| model.channels[*c].len()).sum();
        let keeping = fits_kept(n, width);
        let mut noisy_pairs: Vec<u64> = stage
            .channels
            .iter()
            .flat_map(|c| (0..model.channels[*c].len()).map(|j| layout.offsets[*c] + j))
            .filter(|idx| sig[*idx].is_finite())
            .map(|idx| (idx / 2) as u64)
            .collect();
        noisy_pairs.sort_unstable();
        noisy_pairs.dedup();
        let pairs = layout.width.div_ceil(2);
        Ok(SimulatedSeries {
            sim,
            layout,
            channels,
            noise: sig,
            stream: spec.stream,
            stream_key: spec.stream.key(),
            noisy: spec.noisy,
            start,
            step,
            n,
            nc: model.controls.len(),
            inputs: Vec::new(),
            out: vec![0.0; n_out],
            cached: 0..0,
            cache: Vec::new(),
            normals: Vec::new(),
            pairs,
            noisy_pairs,
            kept: Vec::new(),
            keeping,
            clean: Vec::new(),
            keeping_clean: false,
            width,
        })
    }

    /// Never keeps its samples: every pass simulates them again.
    pub fn streaming(mut self) -> SimulatedSeries {
        self.keeping = false;
        self
    }

    /// Keeps the noise-free values too, where the series is noisy and fits
    /// in [`KEPT_BYTES`] (even if [`streaming`](Self::streaming)): a
    /// noise-free run of the same series reads them instead of simulating
    /// them.
    pub fn keeping_clean(mut self) -> SimulatedSeries {
        self.keeping_clean = self.noisy && fits_kept(self.n, self.width) && self.kept.is_empty();
        self
    }

    /// What determines this series' samples (see [`SeriesKey`]).
    pub fn key(&self) -> SeriesKey {
        self.key_as(self.noisy)
    }

    fn key_as(&self, noisy: bool) -> SeriesKey {
        SeriesKey {
            tape: self.sim.tape.clone(),
            stream: self.stream,
            noisy,
            grid: (self.start.to_bits(), self.step.to_bits(), self.n),
            channels: self.channels.clone(),
            noise: self.noise.iter().map(|v| v.to_bits()).collect(),
        }
    }

    /// Keeps its samples in vectors an earlier series kept its own in
    /// ([`RowSource::buffers`], cleared): a series of the same length fills
    /// them without allocating, and without the page faults of memory new
    /// to the process (each fault zeroes a page: a Monte Carlo trial of the
    /// whole reference took 8 MB of new memory for its two kept series).
    pub fn with_buffers(mut self, spare: &mut Vec<Vec<f64>>) -> SimulatedSeries {
        for v in [&mut self.kept, &mut self.clean] {
            if v.capacity() == 0
                && let Some(mut b) = spare.pop()
            {
                b.clear();
                *v = b;
            }
        }
        self
    }

    /// Reads the measured values another stage's series of the same
    /// [`SeriesKey`] kept ([`RowSource::kept_series`]) instead of simulating
    /// them: the same values.
    pub fn with_kept(mut self, kept: Vec<f64>) -> SimulatedSeries {
        if kept.len() == self.len() * self.width {
            self.kept = kept;
        }
        self
    }

    /// The tape's inputs at time `t` (only the time is an input of a
    /// simulated series; the others do not occur).
    fn push_inputs(tape: &Tape, t: f64, inputs: &mut Vec<f64>) {
        inputs.extend(tape.inputs.iter().map(|i| match i {
            Input::Time => t,
            _ => f64::NAN,
        }));
    }
}

impl RowSource for SimulatedSeries {
    fn len(&self) -> usize {
        self.n as usize
    }

    fn kept_series(&mut self) -> Vec<(SeriesKey, Vec<f64>)> {
        // Taken: a later read simulates the same values again.
        let full = self.len() * self.width;
        let whole = |v: &Vec<f64>| v.len() == full && full > 0;
        let mut out = Vec::new();
        if whole(&self.kept) {
            out.push((self.key(), std::mem::take(&mut self.kept)));
        }
        if whole(&self.clean) {
            out.push((self.key_as(false), std::mem::take(&mut self.clean)));
        }
        out
    }

    fn buffers(&mut self) -> Vec<Vec<f64>> {
        [std::mem::take(&mut self.kept), std::mem::take(&mut self.clean)]
            .into_iter()
            .filter(|v| v.capacity() > 0)
            .collect()
    }

    fn label(&self, k: usize) -> String {
        fmt_time(self.start + k as f64 * self.step)
    }

    fn fill(&mut self, k: usize, row: &mut Row) {
        let width = self.width;
        if (k + 1) * width <= self.kept.len() {
            self.emit_kept(k, row);
            return;
        }
        if !self.cached.contains(&k) {
            let end = (k + SIM_BATCH).min(self.len()).max(k + 1);
            self.inputs.clear();
            for j in k..end {
                Self::push_inputs(&self.sim.tape, self.start + j as f64 * self.step, &mut self.inputs);
            }
            let no = self.out.len();
            self.cache.resize((end - k) * no, 0.0);
            self.sim.eval(&self.inputs, end - k, &mut self.cache);
            self.draw(k..end);
            self.cached = k..end;
        }
        let no = self.out.len();
        let o = (k - self.cached.start) * no;
        let t = self.start + k as f64 * self.step;
        let np = self.pairs;
        let z = &self.normals[(k - self.cached.start) * np..][..np];
        self.emit(t, &self.cache[o..o + no], z, row);
        let len = self.len();
        let measured = self.channels.iter().map(|(c, n)| &row.data[self.layout.offsets[*c]..][..*n]);
        keep_sample(&mut self.kept, &mut self.keeping, k, width, len, measured);
        // The values `emit` adds the noise to: the channels' in order.
        keep_sample(&mut self.clean, &mut self.keeping_clean, k, width, len, [&self.cache[o..o + width]]);
    }
}

/// Appends sample `k`'s `parts` (`width` values) to `into` of a series of
/// `len` samples, while the samples come in order from the first; else
/// stops keeping (`on`).
fn keep_sample<'a>(
    into: &mut Vec<f64>,
    on: &mut bool,
    k: usize,
    width: usize,
    len: usize,
    parts: impl IntoIterator<Item = &'a [f64]>,
) {
    if *on && into.len() == k * width {
        if k == 0 {
            into.reserve_exact(len * width);
        }
        for p in parts {
            into.extend_from_slice(p);
        }
    } else {
        *on = false;
    }
}

/// Whether `n` samples of `width` values fit in [`KEPT_BYTES`].
fn fits_kept(n: u64, width: usize) -> bool {
    (n as usize).saturating_mul(width).saturating_mul(8) <= KEPT_BYTES
}

impl SimulatedSeries {
    /// Sample `k`'s noise at time `t` (off the grid for noise-free
    /// evaluation at chosen times).
    pub fn fill_at(&mut self, k: usize, t: f64, row: &mut Row) {
        self.inputs.clear();
        Self::push_inputs(&self.sim.tape, t, &mut self.inputs);
        self.sim.eval(&self.inputs, 1, &mut self.out);
        let mut z = vec![[0.0; 2]; self.pairs];
        let key = Stream::row_key_of(self.stream_key, k as u64);
        for p in &self.noisy_pairs {
            z[*p as usize] = Stream::pair_of(key, *p);
        }
        self.emit(t, &self.out, &z, row);
    }

    /// The normals of samples `rows` into `normals`, four samples at a time.
    fn draw(&mut self, rows: std::ops::Range<usize>) {
        let np = self.pairs;
        self.normals.clear();
        self.normals.resize(rows.len() * np, [0.0; 2]);
        if !self.noisy {
            return;
        }
        let last = rows.end - 1;
        for j0 in rows.clone().step_by(4) {
            let keys: [u64; 4] =
                std::array::from_fn(|l| Stream::row_key_of(self.stream_key, (j0 + l).min(last) as u64));
            for p in &self.noisy_pairs {
                let z = Stream::pairs_of(&keys, *p);
                for (l, z) in z.iter().enumerate().take(rows.end - j0) {
                    self.normals[(j0 - rows.start + l) * np + *p as usize] = *z;
                }
            }
        }
    }

    /// The row of sample `k` from the components the first pass kept.
    fn emit_kept(&self, k: usize, row: &mut Row) {
        let width = self.width;
        row.controls.clear();
        row.controls.resize(self.nc, f64::NAN);
        row.time = self.start + k as f64 * self.step;
        row.data.clear();
        row.data.resize(self.layout.width, f64::NAN);
        row.sigma.clone_from(&self.noise);
        // The channels' components follow each other in a kept sample.
        let mut at = k * width;
        for (c, n) in &self.channels {
            let o = self.layout.offsets[*c];
            row.data[o..o + n].copy_from_slice(&self.kept[at..at + n]);
            at += n;
        }
    }

    /// The row at time `t` from its noise-free channel values and its
    /// normals (pair `p` at `z[p]`).
    fn emit(&self, t: f64, values: &[f64], z: &[[f64; 2]], row: &mut Row) {
        row.controls.clear();
        row.controls.resize(self.nc, f64::NAN);
        row.time = t;
        row.data.clear();
        row.data.resize(self.layout.width, f64::NAN);
        row.sigma.clone_from(&self.noise);
        let mut o = 0;
        // Components come in pairs from one Box-Muller transform.
        for (c, n) in &self.channels {
            for j in 0..*n {
                let idx = self.layout.offsets[*c] + j;
                let mut v = values[o + j];
                if self.noisy && self.noise[idx].is_finite() {
                    v += self.noise[idx] * z[idx / 2][idx % 2];
                }
                row.data[idx] = v;
            }
            o += n;
        }
    }
}

/// The rows of a stage with noise-free measurements simulated at `point`.
/// For time series, `times` selects the samples (all of them if `None`).
pub fn noise_free_rows(
    model: &Model,
    stage: &Stage,
    point: &[f64],
    times: Option<&[f64]>,
) -> Result<Table, Diagnostic> {
    let spec = SimSpec {
        truth: point.to_vec(),
        stream: Stream { seed: 0, stage: 0, trial: 0, pass: 0 },
        offsets: vec![0.0; model.controls.len()],
        noisy: false,
    };
    match &stage.source {
        StageSource::Intervals { .. } => Err(Diagnostic::error(
            Kind::Data,
            format!("stage `{}` takes its data from a recording; it has no simulated data", stage.name),
        )
        .with_help(
            "`calc run` reports such a stage's sigmas, strong correlations and poorly determined parameters \
             from the recorded data",
        )),
        StageSource::Schedule { .. } => simulate_schedule(model, stage, &spec),
        StageSource::Recording { .. } => {
            Err(Diagnostic::bug(format!("stage `{}` on a recording has states; it has no rows of its own", stage.name)))
        }
        StageSource::Time { start, step, .. } => {
            let mut series = SimulatedSeries::new(model, stage, &spec)?;
            let ts: Vec<f64> = match times {
                Some(ts) => ts.to_vec(),
                None => (0..series.len()).map(|k| start + k as f64 * step).collect(),
            };
            let mut table = Table::default();
            for (k, t) in ts.into_iter().enumerate() {
                let mut row = Row::default();
                series.fill_at(k, t, &mut row);
                table.labels.push(fmt_time(t));
                table.rows.push(row);
            }
            Ok(table)
        }
        StageSource::Estimates => {
            let layout = ChannelLayout::new(model);
            Ok(Table {
                labels: vec!["estimates".into()],
                rows: vec![Row {
                    controls: vec![f64::NAN; model.controls.len()],
                    time: 0.0,
                    data: vec![f64::NAN; layout.width],
                    sigma: vec![f64::NAN; layout.width],
                }],
            })
        }
    }
}
