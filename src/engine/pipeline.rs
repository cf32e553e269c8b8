//! The pipeline: a model's stages run in order.
//!
//! A stage starts from the initial values, or from the results of the
//! stages it names with `from`; fixes its declared values; gets its data
//! (a data file, or simulated from the model's sensor equations with the
//! model's truth and noise); solves; and, with `repeat ... until`, adjusts
//! controls and solves again on new data until the condition holds. The
//! first stage that does not converge stops the run.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::matrix::Matrix;
use crate::base::noise::Stream;
use crate::engine::aggregate::{AggregateValues, Aggregator};
use crate::engine::data::{
    RowSource, SeriesKey, SimSpec, SimTape, SimulatedSeries, Table, channel_tape, simulate_schedule_into, tape_offsets,
};
use crate::engine::jacobian::stage_point;
use crate::engine::problem::{Prior, Problem};
use crate::engine::recording::{Candidate, Interval, Samples};
use crate::engine::solve::{self, SolveInput, SolveReport, Status};
use crate::engine::verdict::{self, Fit, Unslipped, Verdict};
use crate::lang::ir::interp::{F64, Interp};
use crate::lang::ir::{Expr, Input, Slot};
use crate::lang::model::{IntervalRows, Model, StageSource};
use std::collections::HashMap;
use std::sync::Arc;

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Overrides the model's seed.
    pub seed: Option<u64>,
    /// Monte Carlo trial number (selects independent noise streams).
    pub trial: u64,
    /// Data files by stage index (rows per pass).
    pub data: HashMap<usize, Vec<Table>>,
    /// Start at this stage (the earlier ones are skipped: it starts from
    /// the initial values).
    pub first: Option<usize>,
    /// Stop after this stage.
    pub last: Option<usize>,
    /// Keep the rows each stage saw (for `calc simulate`).
    pub keep_rows: bool,
    /// Simulate without noise (the ideal experiment: its estimates are what
    /// the estimators aim at, its covariances the Cramer-Rao bounds).
    pub noise_free: bool,
    /// Recordings already read (see [`crate::engine::recording::load`]); the
    /// others are read from their declared paths when a stage needs them.
    pub recordings: crate::engine::recording::Loaded,
    /// Stages to run once more on noise-free data from the state the run
    /// reached before them (the earlier stages' estimates and control
    /// offsets): what they would estimate given what came before
    /// ([`StageResult::target`]; `calc mc` compares with it).
    pub targets: Vec<usize>,
    /// Told the index of each stage as it starts (a progress display).
    pub on_stage: OnStage,
    /// Simulate every pass over a time series again, never keeping its
    /// samples: by default a series of at most
    /// [`KEPT_BYTES`](crate::engine::data::KEPT_BYTES) keeps its first
    /// pass's samples for the later passes (the same values, without
    /// simulating them again); with this, the memory of a run does not
    /// depend on the series' length at all.
    pub stream_series: bool,
    /// Leave out the sums of the raw (unweighted) residuals where they
    /// cost a second factor of every row: a stage affine in its unknowns
    /// does not evaluate its estimate again, and keeps a factor of its raw
    /// rows for the residual RMS a report shows. Its RMS is then NaN.
    /// Monte Carlo trials, which report no residuals, set it.
    pub no_raw_sums: bool,
}

/// A callback told each stage as it starts; none by default.
#[derive(Clone, Default)]
pub struct OnStage(pub Option<Arc<dyn Fn(usize) + Send + Sync>>);

impl std::fmt::Debug for OnStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "OnStage(Some)" } else { "OnStage(None)" })
    }
}

/// Which intervals a stage on a detected interval set used: the threshold
/// whose fit was best, and what every threshold gave.
#[derive(Debug, Clone, PartialEq)]
pub struct IntervalChoice {
    pub threshold: Option<f64>,
    /// Intervals the stage used (after `take`'s length filter).
    pub count: usize,
    /// Every candidate: threshold, intervals used, final cost (`None` when
    /// it gave too few intervals or did not converge).
    pub tried: Vec<(Option<f64>, usize, Option<f64>)>,
}

/// One pass of a stage (more than one with `repeat`).
#[derive(Debug, Clone)]
pub struct Pass {
    pub report: SolveReport,
    /// Control adjustments made after this pass: (control, amount).
    pub adjust: Vec<(usize, f64)>,
    /// The rows of this pass, when kept.
    pub rows: Option<Table>,
    /// The values of the stage's aggregates in those rows, at the final
    /// estimates (stages on interval sets).
    pub aggregates: Option<crate::engine::aggregate::AggregateValues>,
    /// The fit test of this pass.
    pub verdict: Verdict,
}

#[derive(Debug, Clone)]
pub struct StageResult {
    pub stage: usize,
    pub status: Status,
    /// The estimated slots, in column order of `covariance`.
    pub free: Vec<Slot>,
    /// Every slot's value after the stage.
    pub values: Vec<f64>,
    /// Covariance of the estimated slots (in the order of `free`), when
    /// meaningful.
    pub covariance: Option<Matrix>,
    /// With `consider`: the part of `covariance` carried from the considered
    /// parameters (`S P S'`, same order).
    pub considered: Option<Matrix>,
    pub passes: Vec<Pass>,
    /// Truth the estimates are compared with, where simulated and known:
    /// the declared truth, moved by adjustments that cancel a parameter.
    pub truth: Option<Vec<Option<f64>>>,
    /// Accumulated control offsets after the stage.
    pub offsets: Vec<f64>,
    /// The data were simulated.
    pub simulated: bool,
    pub n_rows: usize,
    /// For a stage on an interval set: the intervals it used.
    pub intervals: Option<IntervalChoice>,
    /// Every slot's value after the stage run again without noise from the
    /// same state, earlier stages' estimates replaced by their own targets
    /// where they have one (for the stages in [`Options::targets`]).
    pub target: Option<Vec<f64>>,
    /// A state-space stage's states over time.
    pub trajectory: Option<Trajectory>,
}

pub use crate::engine::filtered::Trajectory;

impl StageResult {
    pub fn report(&self) -> &SolveReport {
        &self.passes.last().expect("a stage has at least one pass").report
    }

    /// The fit test of the last pass.
    pub fn verdict(&self) -> &Verdict {
        &self.passes.last().expect("a stage has at least one pass").verdict
    }

    /// Standard deviation of an estimated slot.
    pub fn sigma(&self, slot: Slot) -> Option<f64> {
        let k = self.free.iter().position(|s| *s == slot)?;
        self.covariance.as_ref().map(|c| c[(k, k)].sqrt())
    }
}

#[derive(Debug, Clone)]
pub struct RunResult {
    pub stages: Vec<StageResult>,
    /// What ran but looks implausible (`engine::plausible`): diagnostics of
    /// warning severity, in the order found.
    pub warnings: Vec<Diagnostic>,
}

impl RunResult {
    pub fn ok(&self) -> bool {
        self.stages.iter().all(|s| s.status.ok())
    }
}

/// Runs the stages of `model` in order.
pub fn run(model: &Model, opts: &Options) -> Result<RunResult, Diagnostic> {
    Runner::new(model).run(opts)
}

/// Runs a model repeatedly (Monte Carlo trials), compiling each stage's
/// problem and simulation once.
pub struct Runner<'m> {
    model: &'m Model,
    problems: HashMap<usize, Problem>,
    /// By stage, its problem with the considered parameters free too.
    considering: HashMap<usize, Problem>,
    /// Channel tapes by stage and the control offsets they bake in.
    tapes: Vec<(usize, Vec<u64>, SimTape)>,
    /// Recordings read by this runner (those `Options` did not supply).
    samples: crate::engine::recording::Loaded,
    /// Interval candidates by interval set.
    candidates: HashMap<usize, Vec<Candidate>>,
    /// What the simulated recordings among `samples` were simulated for:
    /// (seed, trial, noise-free).
    simulated: HashMap<usize, (u64, u64, bool)>,
    /// Noise-free simulated recordings, for the true states of stages on them.
    clean: HashMap<usize, Arc<Samples>>,
    /// The measured values of simulated series a later stage of the same
    /// run reads too (`simulate { stream ... }`), kept whole: that stage
    /// reads them instead of simulating the same samples again. Emptied at
    /// the start of every run; at most [`SHARED_SERIES`].
    shared_series: Vec<(SeriesKey, Vec<f64>)>,
    /// Tables of simulated positions a pass is done with, whose vectors
    /// the next simulated positions reuse.
    spare_tables: Vec<Table>,
    /// Vectors simulated series kept their samples in, for the next series
    /// to fill; at most [`SPARE_SERIES`].
    spare_series: Vec<Vec<f64>>,
}

/// The most series a runner keeps for later stages (each at most
/// [`crate::engine::data::KEPT_BYTES`]).
const SHARED_SERIES: usize = 2;

/// The most vectors of series samples a runner keeps for reuse: a stage's
/// noisy samples and those of its noise-free target.
const SPARE_SERIES: usize = 2;

impl<'m> Runner<'m> {
    /// A runner with this one's compiled problems and simulation tapes and
    /// nothing else: its runs are those of a new runner, without compiling
    /// again (Monte Carlo's workers start from the noise-free run's).
    pub fn fork(&self) -> Runner<'m> {
        Runner {
            problems: self.problems.clone(),
            considering: self.considering.clone(),
            tapes: self.tapes.clone(),
            ..Runner::new(self.model)
        }
    }

    pub fn new(model: &'m Model) -> Runner<'m> {
        Runner {
            model,
            problems: HashMap::new(),
            considering: HashMap::new(),
            tapes: Vec::new(),
            samples: HashMap::new(),
            candidates: HashMap::new(),
            simulated: HashMap::new(),
            clean: HashMap::new(),
            shared_series: Vec::new(),
            spare_tables: Vec::new(),
            spare_series: Vec::new(),
        }
    }

    /// Keeps `v` for a later series to fill, if there is room.
    fn recycle(&mut self, v: Vec<f64>) {
        if self.spare_series.len() < SPARE_SERIES {
            self.spare_series.push(v);
        }
    }

    /// The samples of recording `r`: from `opts`, else read once.
    fn samples(&mut self, r: usize, opts: &Options) -> Result<Arc<Samples>, Diagnostic> {
        if let Some(s) = opts.recordings.get(&r) {
            return Ok(s.clone());
        }
        let model = self.model;
        if model.recordings[r].motion.is_some() {
            return self.simulated_samples(r, opts);
        }
        if let Some(s) = self.samples.get(&r) {
            return Ok(s.clone());
        }
        let mut sources = crate::base::source::Sources::new();
        // Its span is in the model, which the caller's sources hold.
        let path = crate::engine::recording::declared_path(self.model, r)?;
        match crate::engine::recording::load(self.model, r, &path, &mut sources) {
            Ok(s) => {
                let s = Arc::new(s);
                self.samples.insert(r, s.clone());
                Ok(s)
            }
            // Without the caller's sources, carry the rendered location in
            // the message.
            Err(d) => Err(Diagnostic::error(
                d.kind,
                crate::base::diagnostic::render_all(&[d], &sources).trim_end().to_string(),
            )),
        }
    }

    /// A simulated recording's samples for this run's seed and trial: made
    /// once per trial, and the interval cuttings of its sets with them.
    fn simulated_samples(&mut self, r: usize, opts: &Options) -> Result<Arc<Samples>, Diagnostic> {
        let model = self.model;
        let seed = opts.seed.unwrap_or(model.simulate.seed);
        let key = (seed, opts.trial, opts.noise_free);
        if self.simulated.get(&r) == Some(&key)
            && let Some(s) = self.samples.get(&r)
        {
            return Ok(s.clone());
        }
        let stream = crate::engine::motion::stream(seed, r, opts.trial);
        let s = Arc::new(crate::engine::motion::simulate(
            model,
            r,
            &model.simulate.truth,
            (!opts.noise_free).then_some(stream),
        )?);
        self.samples.insert(r, s.clone());
        self.simulated.insert(r, key);
        for (k, iv) in model.intervals.iter().enumerate() {
            if iv.recording == r {
                self.candidates.remove(&k);
            }
        }
        Ok(s)
    }

    /// A simulated recording's noise-free samples at the truth (the same
    /// for every trial), made once.
    fn clean_samples(&mut self, r: usize) -> Result<Arc<Samples>, Diagnostic> {
        if let Some(s) = self.clean.get(&r) {
            return Ok(s.clone());
        }
        let s = Arc::new(crate::engine::motion::simulate(self.model, r, &self.model.simulate.truth, None)?);
        self.clean.insert(r, s.clone());
        Ok(s)
    }

    /// The samples of interval set `set`'s recording, with the channels its
    /// aggregates read from other recordings joined in: recordings sampled
    /// together (the same number of samples at the same times), as when
    /// two sensors of one instrument are written to two files.
    fn set_samples(&mut self, set: usize, opts: &Options) -> Result<Arc<Samples>, Diagnostic> {
        let model = self.model;
        let iv = &model.intervals[set];
        let base = self.samples(iv.recording, opts)?;
        let mut need = Vec::new();
        for a in model.aggregates.iter().filter(|a| a.set == set) {
            a.arg.visit_inputs(model.env(), &mut |i| {
                if let Input::Channel(c, _) = i
                    && !base.feeds(c)
                    && !need.contains(&c)
                {
                    need.push(c);
                }
            });
        }
        if need.is_empty() {
            return Ok(base);
        }
        let mut merged = (*base).clone();
        for c in need {
            // A channel no recording feeds: the aggregate says so.
            let Some(r) = model.recordings.iter().position(|r| r.data.iter().any(|(ch, _)| *ch == c)) else { continue };
            let other = self.samples(r, opts)?;
            let (a, b) = (&model.recordings[iv.recording], &model.recordings[r]);
            let apart = |what: String| {
                Diagnostic::error(
                    Kind::Data,
                    format!("recordings `{}` and `{}` are not sampled together: {what}", a.name, b.name),
                )
                .at(b.span, format!("`{}` is read from here", model.channels[c].name))
                .with_note(format!(
                    "the intervals of `{}` cut `{}`; a channel of another recording is read at the same sample indices",
                    iv.name, a.name
                ))
            };
            if other.len != base.len {
                return Err(apart(format!("{} and {} samples", base.len, other.len)));
            }
            if let (Some(ta), Some(tb)) = (&base.time, &other.time)
                && let Some(k) = ta.iter().zip(tb).position(|(x, y)| (x - y).abs() > 1e-6 * x.abs().max(1.0))
            {
                return Err(apart(format!("sample {k} is at {} s and at {} s", ta[k], tb[k])));
            }
            if let Some((_, cols)) = other.channels.iter().find(|(ch, _)| *ch == c) {
                merged.channels.push((c, cols.clone()));
            }
        }
        Ok(Arc::new(merged))
    }

    fn interval_candidates(&mut self, set: usize, samples: &Samples) -> Result<Vec<Candidate>, Diagnostic> {
        if let Some(c) = self.candidates.get(&set) {
            return Ok(c.clone());
        }
        let mut sources = crate::base::source::Sources::new();
        // An interval file is not among the caller's sources: its error
        // is rendered here, and the caller prints the text as the message
        // (without the `error[kind]: ` the caller adds again).
        let c = crate::engine::recording::candidates(self.model, set, samples, &mut sources).map_err(|d| {
            if sources.is_empty() {
                d
            } else {
                let text = crate::base::diagnostic::render_all(std::slice::from_ref(&d), &sources);
                let body = text.trim_end().split_once(": ").map_or(text.trim_end(), |(_, rest)| rest).to_string();
                Diagnostic::error(d.kind, body)
            }
        })?;
        self.candidates.insert(set, c.clone());
        Ok(c)
    }

    pub fn run(&mut self, opts: &Options) -> Result<RunResult, Diagnostic> {
        let model = self.model;
        if model.stages.is_empty() {
            return Err(Diagnostic::error(Kind::Stage, "the model declares no stage to run"));
        }
        let mut results: Vec<StageResult> = Vec::new();
        let mut warnings: Vec<Diagnostic> = Vec::new();
        for (_, v) in std::mem::take(&mut self.shared_series) {
            self.recycle(v);
        }
        let mut offsets = vec![0.0; model.controls.len()];
        let mut truth_shift = vec![0.0; model.slots.len()];
        let last = opts.last.unwrap_or(model.stages.len() - 1);
        warnings.extend(crate::engine::plausible::angles(model, opts.first.unwrap_or(0), last));
        for si in opts.first.unwrap_or(0)..=last.min(model.stages.len() - 1) {
            if let Some(f) = &opts.on_stage.0 {
                f(si);
            }
            let before = opts.targets.contains(&si).then(|| (offsets.clone(), truth_shift.clone()));
            let mut r = self.run_stage(si, opts, &results, &mut offsets, &mut truth_shift, &mut warnings)?;
            if let Some((mut off, mut shift)) = before
                && r.status.ok()
            {
                // Earlier stages with targets of their own enter with them:
                // a stage that reads their estimates sees them noise-free.
                let ideal = Options { noise_free: true, targets: Vec::new(), ..opts.clone() };
                let earlier: Vec<StageResult> = results
                    .iter()
                    .map(|e| match &e.target {
                        Some(t) => StageResult { values: t.clone(), ..e.clone() },
                        None => e.clone(),
                    })
                    .collect();
                let t = self.run_stage(si, &ideal, &earlier, &mut off, &mut shift, &mut Vec::new())?;
                r.target = t.status.ok().then_some(t.values);
            }
            let ok = r.status.ok();
            results.push(r);
            if !ok {
                break;
            }
        }
        Ok(RunResult { stages: results, warnings })
    }

    fn tape(&mut self, si: usize, offsets: &[f64]) -> Result<&mut SimTape, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[si];
        let key: Vec<u64> = tape_offsets(model, stage, offsets).iter().map(|o| o.to_bits()).collect();
        let k = match self.tapes.iter().position(|(s, k, _)| *s == si && *k == key) {
            Some(k) => k,
            None => {
                let t = channel_tape(model, stage, &model.simulate.truth, offsets)?;
                self.tapes.push((si, key, SimTape::new(t)));
                self.tapes.len() - 1
            }
        };
        Ok(&mut self.tapes[k].2)
    }

    fn run_stage(
        &mut self,
        si: usize,
        opts: &Options,
        results: &[StageResult],
        offsets: &mut [f64],
        truth_shift: &mut [f64],
        warnings: &mut Vec<Diagnostic>,
    ) -> Result<StageResult, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[si];
        let mut values = start_values(model, si, results);
        if !stage.sets.is_empty() {
            return self.closed_form(si, opts, results, values, offsets);
        }
        if stage.dynamics.is_some() {
            return self.filtered(si, opts, results, values, offsets);
        }
        let free = stage.estimate.clone();
        let seed = opts.seed.unwrap_or(model.simulate.seed);
        let estimates: Vec<(usize, Slot, f64)> =
            results.iter().flat_map(|r| (0..model.slots.len()).map(move |s| (r.stage, s, r.values[s]))).collect();
        let gauge: Vec<usize> =
            stage.gauges.iter().flat_map(|g| g.slots.iter().filter_map(|s| free.iter().position(|f| f == s))).collect();
        let scales: Vec<f64> = free.iter().map(|s| model.groups[model.slots[*s].group].show.scale).collect();
        let data_files = opts.data.get(&si);
        // A stage without data of its own is "simulated" when what it reads was.
        let simulated = match stage.source {
            StageSource::Estimates => results.iter().any(|r| r.simulated),
            StageSource::Intervals { set, .. } => {
                let r = model.intervals[set].recording;
                model.recordings[r].motion.is_some() && !opts.recordings.contains_key(&r)
            }
            _ => data_files.is_none(),
        };
        // Data read from a file at a unit factor from the model where the
        // stage starts (only its first pass starts there).
        if let Some(first) = data_files.and_then(|f| f.first())
            && matches!(stage.source, StageSource::Schedule { .. } | StageSource::Time { .. })
        {
            warnings.extend(crate::engine::plausible::scale(model, stage, first, &values, offsets));
        }
        let max_passes = stage.repeat.as_ref().map(|r| r.max as usize).unwrap_or(1);
        // A later time series on the same noise stream may read the same
        // samples: keep them for it.
        let stream_of = |j: usize| model.stages[j].stream.unwrap_or(j);
        let shared_later = matches!(stage.source, StageSource::Time { .. })
            && (si + 1..model.stages.len())
                .any(|j| stream_of(j) == stream_of(si) && matches!(model.stages[j].source, StageSource::Time { .. }));
        // A noise-free run of this stage (its target) follows this one.
        let target_follows = !opts.noise_free && opts.targets.contains(&si);
        let mut passes: Vec<Pass> = Vec::new();
        let mut status = Status::Converged;
        let mut covariance = None;
        let mut considered = None;
        let mut n_rows = 0;
        let mut intervals = None;
        for pass in 0..max_passes {
            let spec = SimSpec {
                truth: model.simulate.truth.clone(),
                stream: Stream { seed, stage: stage.stream.unwrap_or(si) as u64, trial: opts.trial, pass: pass as u64 },
                offsets: offsets.to_vec(),
                noisy: !opts.noise_free,
            };
            let ctx = SolveCtx {
                si,
                free: &free,
                gauge: &gauge,
                scales: &scales,
                estimates: &estimates,
                results,
                no_raw_sums: opts.no_raw_sums,
            };
            let mut choice_aggregates = None;
            // The positions simulated for this pass, in the vectors of an
            // earlier pass's (given back below).
            let mut positions: Option<Table> = None;
            let (mut report, mut verdict, mut rows, choice) = match (data_files, &stage.source) {
                (None, StageSource::Intervals { set, rows }) => {
                    let (report, verdict, rows, choice, aggs) = self.on_intervals(&ctx, *set, *rows, &values, opts)?;
                    choice_aggregates = Some(aggs);
                    (report, verdict, rows, Some(choice))
                }
                _ => {
                    let mut rows: Box<dyn RowSource + '_> = match (data_files, &stage.source) {
                        (Some(files), _) => match files.get(pass) {
                            // Read in place: a data file's rows are not copied.
                            Some(t) => Box::new(t),
                            None => {
                                // No data for another pass: the last pass stands.
                                let msg = format!("the data hold {} pass(es); `repeat` needed another", files.len());
                                if let Some(last) = passes.last_mut() {
                                    last.report.message = Some(msg);
                                }
                                status = Status::MaxIterations;
                                break;
                            }
                        },
                        (None, StageSource::Schedule { .. }) => {
                            let mut table = self.spare_tables.pop().unwrap_or_default();
                            let tape = self.tape(si, offsets)?;
                            simulate_schedule_into(model, stage, tape, &spec, &mut table)?;
                            Box::new(&*positions.insert(table))
                        }
                        (None, StageSource::Time { .. }) => {
                            let sim = self.tape(si, offsets)?.clone();
                            let mut series = SimulatedSeries::with_tape(model, stage, sim, &spec)?;
                            // The key (a copy of the channel tape) only where
                            // something was kept.
                            let at = match self.shared_series.is_empty() {
                                true => None,
                                false => {
                                    let key = series.key();
                                    self.shared_series.iter().position(|(k, _)| *k == key)
                                }
                            };
                            if let Some(at) = at {
                                // Taken, not copied: a stage that shares them
                                // later hands them back after its pass.
                                series = series.with_kept(self.shared_series.swap_remove(at).1);
                            }
                            // A stage that reads its rows once (one pass of an
                            // affine problem, nothing after it) gains nothing
                            // from keeping them: it would only copy them,
                            // unless a later stage reads the same samples.
                            use crate::base::settings::SolverKind;
                            let once = stage.consider.is_empty()
                                && !opts.keep_rows
                                && !shared_later
                                && matches!(stage.solver.kind(), SolverKind::Lsq | SolverKind::Kalman)
                                && self.problems.get(&si).is_some_and(|p| p.is_affine());
                            let series = if opts.stream_series || once { series.streaming() } else { series };
                            let series = series.with_buffers(&mut self.spare_series);
                            // The noise-free target that follows simulates the
                            // values the noise is added to: keep them for it.
                            let clean = target_follows && !opts.stream_series;
                            Box::new(if clean { series.keeping_clean() } else { series })
                        }
                        (None, StageSource::Estimates) => {
                            Box::new(crate::engine::data::noise_free_rows(model, stage, &values, None)?)
                        }
                        (None, StageSource::Intervals { .. }) => unreachable!("handled above"),
                        (None, StageSource::Recording { .. }) => {
                            return Err(Diagnostic::bug("a stage on a recording without states"));
                        }
                    };
                    if opts.keep_rows {
                        // Before the solve: the rows will be kept after it.
                        keepable(stage, rows.len())?;
                    }
                    let (report, verdict) = self.solve_rows(&ctx, rows.as_mut(), &values, None)?;
                    (report, verdict, rows, None)
                }
            };
            considered = None;
            if !stage.consider.is_empty() && report.covariance.is_some() {
                let x_values: Vec<f64> = {
                    let mut v = values.clone();
                    for (k, s) in free.iter().enumerate() {
                        v[*s] = report.x[k];
                    }
                    v
                };
                let (chi2, added) = self.consider(&ctx, rows.as_mut(), &x_values, opts, &mut report)?;
                verdict.reconsider(stage, chi2);
                considered = Matrix::square(added);
            }
            if verdict.fit == Fit::Poor && choice.is_none() {
                verdict.hint = self.slip_hint(&ctx, rows.as_mut(), &values, &verdict);
            }
            // A converged solve whose fit the noise model rejects.
            if verdict.fit == Fit::Poor && report.status == Status::Converged {
                report.status = Status::PoorFit;
            }
            n_rows = rows.len();
            intervals = choice;
            for (k, s) in free.iter().enumerate() {
                values[*s] = report.x[k];
            }
            status = report.status;
            covariance = report.covariance.clone().and_then(Matrix::square);
            let kept = if opts.keep_rows { Some(collect_rows(stage, rows.as_mut())?) } else { None };
            if shared_later || target_follows {
                for (key, kept) in rows.kept_series() {
                    // The noisy samples only for a later stage.
                    if !shared_later && key.is_noisy() {
                        self.recycle(kept);
                        continue;
                    }
                    if let Some(at) = self.shared_series.iter().position(|(k, _)| *k == key) {
                        let (_, v) = self.shared_series.remove(at);
                        self.recycle(v);
                    }
                    // At most two (a stage's noisy samples and those of its
                    // noise-free target, for the next stage's two runs):
                    // memory stays bounded whatever `repeat` makes of the
                    // passes.
                    if self.shared_series.len() == SHARED_SERIES {
                        let (_, v) = self.shared_series.remove(0);
                        self.recycle(v);
                    }
                    self.shared_series.push((key, kept));
                }
            }
            for v in rows.buffers() {
                self.recycle(v);
            }
            drop(rows);
            if let Some(t) = positions.take() {
                self.spare_tables.push(t);
            }
            let aggregates = match (opts.keep_rows, &choice_aggregates) {
                (true, Some(a)) => Some(a.clone()),
                _ => None,
            };
            let mut pass_rec = Pass { report, adjust: Vec::new(), rows: kept, aggregates, verdict };
            if !status.ok() {
                passes.push(pass_rec);
                break;
            }
            let Some(rep) = &stage.repeat else {
                passes.push(pass_rec);
                break;
            };
            let sig = |s: Slot| -> f64 {
                match (free.iter().position(|f| *f == s), &covariance) {
                    (Some(k), Some(c)) => c[(k, k)].sqrt(),
                    _ => 0.0,
                }
            };
            let eval = |e: &Expr| -> Result<f64, Diagnostic> {
                let env = model.env();
                let mut emit = F64 {
                    inputs: |i: Input| match i {
                        Input::Param(s) => Some(values[s]),
                        Input::Sigma(s) => Some(sig(s)),
                        Input::Estimate(st, s) => results.iter().find(|r| r.stage == st).map(|r| r.values[s]),
                        _ => None,
                    },
                };
                let mut it = Interp::new(&mut emit, env);
                match it.eval(e) {
                    Ok(v) => v.as_scalar().ok_or_else(|| Diagnostic::bug("a non-scalar repeat expression")),
                    Err(err) => Err(Diagnostic::bug(format!("repeat condition: {err:?}"))),
                }
            };
            let done = eval(&rep.until)? != 0.0;
            if done || pass + 1 == max_passes {
                if !done {
                    status = Status::MaxIterations;
                    pass_rec.report.message = Some(format!("`until` still false after {max_passes} passes"));
                }
                passes.push(pass_rec);
                break;
            }
            let amounts: Vec<f64> = rep.adjust.iter().map(|(_, e)| eval(e)).collect::<Result<_, _>>()?;
            for ((c, e), amount) in rep.adjust.iter().zip(amounts) {
                offsets[*c] += amount;
                pass_rec.adjust.push((*c, amount));
                // Turning a control by minus a parameter cancels that much of
                // it: the next pass estimates what is left.
                if let Some(s) = cancelled_param(e) {
                    truth_shift[s] += amount;
                    values[s] += amount;
                }
            }
            passes.push(pass_rec);
        }
        // A slot has a truth when it is declared or when the simulated
        // instrument uses it (then it is the initial value); parameters only
        // observations read (fitted coefficients) have none.
        let mut used = vec![false; model.slots.len()];
        for ch in &model.channels {
            let Some(m) = &ch.model else { continue };
            m.visit_inputs(model.env(), &mut |i| {
                if let Input::Param(s) = i {
                    used[s] = true;
                }
            });
        }
        let truth = simulated.then(|| {
            (0..model.slots.len())
                .map(|s| (model.simulate.declared[s] || used[s]).then(|| model.simulate.truth[s] + truth_shift[s]))
                .collect()
        });
        Ok(StageResult {
            stage: si,
            status,
            free,
            values,
            covariance,
            considered,
            passes,
            truth,
            offsets: offsets.to_vec(),
            simulated,
            n_rows,
            intervals,
            target: None,
            trajectory: None,
        })
    }

    /// A state-space stage: filtered and smoothed ([`crate::engine::filtered`]).
    fn filtered(
        &mut self,
        si: usize,
        opts: &Options,
        results: &[StageResult],
        values: Vec<f64>,
        offsets: &[f64],
    ) -> Result<StageResult, Diagnostic> {
        use crate::engine::filtered::{Earlier, Inputs, run_stage};
        let model = self.model;
        let stage = &model.stages[si];
        let data = opts.data.get(&si).and_then(|f| f.first());
        let recording = match stage.source {
            StageSource::Recording { recording: r } => {
                if data.is_some() {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!(
                            "stage `{}` reads recording `{}`; it takes no data file",
                            stage.name, model.recordings[r].name
                        ),
                    )
                    .with_help(format!("give the recording a file: `--recording {}=FILE`", model.recordings[r].name)));
                }
                let samples = self.samples(r, opts)?;
                let simulated = model.recordings[r].motion.is_some() && !opts.recordings.contains_key(&r);
                let clean = if !simulated {
                    None
                } else if opts.noise_free {
                    Some(samples.clone())
                } else {
                    Some(self.clean_samples(r)?)
                };
                Some((samples, clean))
            }
            _ => None,
        };
        if opts.keep_rows {
            let n = match (&recording, data) {
                (Some((s, _)), _) => s.len,
                (None, Some(t)) => t.rows.len(),
                (None, None) => crate::engine::data::sample_count(stage) as usize,
            };
            keepable(stage, n)?;
        }
        let inputs = Inputs {
            seed: opts.seed.unwrap_or(model.simulate.seed),
            trial: opts.trial,
            data,
            recording,
            keep_rows: opts.keep_rows,
            noise_free: opts.noise_free,
        };
        let earlier: Vec<Earlier> = results
            .iter()
            .map(|r| Earlier { stage: r.stage, free: &r.free, values: &r.values, covariance: r.covariance.as_ref() })
            .collect();
        let f = run_stage(model, si, &inputs, &earlier, values)?;
        Ok(StageResult {
            stage: si,
            status: f.status,
            free: f.free,
            values: f.values,
            covariance: f.covariance,
            considered: None,
            passes: vec![Pass {
                report: f.report,
                adjust: Vec::new(),
                rows: f.rows,
                aggregates: None,
                verdict: f.verdict,
            }],
            truth: f.truth,
            offsets: offsets.to_vec(),
            simulated: f.simulated,
            n_rows: f.n_rows,
            intervals: None,
            target: None,
            trajectory: Some(f.trajectory),
        })
    }

    /// Compiles (once) and prepares the stage's problem, then solves it on
    /// `rows` from the current `values`.
    fn solve_rows(
        &mut self,
        ctx: &SolveCtx,
        rows: &mut dyn RowSource,
        values: &[f64],
        aggregator: Option<Aggregator>,
    ) -> Result<(SolveReport, Verdict), Diagnostic> {
        let model = self.model;
        let stage = &model.stages[ctx.si];
        if let std::collections::hash_map::Entry::Vacant(e) = self.problems.entry(ctx.si) {
            // With `consider`, the rows carry the considered parameters'
            // columns: the solve's last pass gives what `consider` needs
            // (not through the aggregates of intervals, which it evaluates
            // apart).
            let carry = match stage.source {
                StageSource::Intervals { .. } => &[][..],
                _ => &stage.consider[..],
            };
            e.insert(Problem::carrying(model, ctx.si, ctx.free, carry, values)?);
        }
        let problem = self.problems.get_mut(&ctx.si).expect("just inserted");
        problem.set_point(values);
        problem.raw_sums = !ctx.no_raw_sums;
        problem.priors.clear();
        problem.estimates = ctx.estimates.to_vec();
        problem.aggregator = aggregator;
        // Earlier estimates an observation reads are uncertain
        // measurements, weighted by their covariance; except those of
        // stages the prior comes from, whose uncertainty the prior
        // already carries (they are the values compensated with).
        problem.estimate_cov = ctx
            .results
            .iter()
            .filter(|r| !stage.prior_from.contains(&r.stage))
            .filter_map(|r| r.covariance.as_ref().map(|c| (r.stage, r.free.clone(), c.as_slice().to_vec())))
            .collect();
        problem.add_declared_priors(model);
        add_stage_priors(model, stage, ctx.results, problem);
        let x0: Vec<f64> = ctx.free.iter().map(|s| values[*s]).collect();
        let mut report = solve::solve(SolveInput {
            problem,
            rows,
            x0,
            spec: &stage.solver,
            gauge: ctx.gauge.to_vec(),
            scales: ctx.scales.to_vec(),
        })?;
        if stage.sigma_auto {
            // An evaluation fits nothing: every value counts.
            let fitted = if stage.solver.kind() == crate::base::settings::SolverKind::None { 0 } else { report.rank };
            scale_by_residuals(&mut report, fitted);
        }
        // The rank the data alone give: the solver's, unless priors (or
        // the equality constraints of `qp`) take part in it. The filter's
        // sums are those of its linearisation point, before its last
        // update: the fit is tested at the estimate, so they are taken
        // again there.
        use crate::base::settings::SolverKind;
        let kind = stage.solver.kind();
        let data_rank = if problem.priors.is_empty() && kind != SolverKind::Qp && kind != SolverKind::Kalman {
            report.rank
        } else if let Some(rank) = report.data_rank {
            rank
        } else if report.x.iter().all(|x| x.is_finite()) {
            // A filter without priors keeps its own rank and needs only the
            // sums at the estimate: no factor.
            let (rank, sums) = if problem.priors.is_empty() && kind == SolverKind::Kalman {
                (report.rank, solve::data_sums(problem, rows, &report.x)?)
            } else {
                solve::data_alone(problem, rows, &report.x, stage.solver.rank_tol())?
            };
            if kind == SolverKind::Kalman && sums.len() == report.groups.len() {
                let k = sums.len() - 1;
                report.groups[..k].clone_from_slice(&sums[..k]);
            }
            rank
        } else {
            0
        };
        let verdict = verdict::judge(stage, &report, data_rank);
        Ok((report, verdict))
    }

    /// A poor fit's recognisable cause: the unit slip whose undoing (one
    /// channel's data or one angle control divided by a unit factor) makes
    /// the stage fit, or fit at least a thousand times better, solved again
    /// from the same start, without leaving residuals implausibly far below
    /// the noise (the lower tail of chi2 at `p_min`). The best such slip.
    fn slip_hint(
        &mut self,
        ctx: &SolveCtx,
        rows: &mut dyn RowSource,
        values: &[f64],
        poor: &Verdict,
    ) -> Option<String> {
        let model = self.model;
        let stage = &model.stages[ctx.si];
        let mut best: Option<(f64, verdict::Candidate)> = None;
        for cand in verdict::candidates(model, stage) {
            let mut fixed = Unslipped::new(model, rows, cand);
            // A slip whose undoing the model cannot even evaluate is not it.
            let Ok((report, v)) = self.solve_rows(ctx, &mut fixed, values, None) else { continue };
            if !report.status.ok() {
                continue;
            }
            // Shrinking the data shrinks chi2 whatever they are: a slip
            // undone leaves residuals the size of the noise, not far below.
            let plausible = v.dof > 0 && crate::base::special::chi2_cdf(v.chi2, v.dof) >= poor.p_min.max(1e-12);
            let fits = plausible && (v.p.is_some_and(|p| p >= poor.p_min) || v.chi2 * 1e3 <= poor.chi2);
            if fits && best.as_ref().is_none_or(|(c, _)| v.chi2 < *c) {
                best = Some((v.chi2, cand));
            }
        }
        best.map(|(_, c)| verdict::hint(model, &c))
    }

    /// `consider`: adds to the covariance of the estimates what the
    /// uncertainty of the considered slots (held at `values`) does to them,
    /// `S P S'` with `S = C J_x' J_c` the estimates' sensitivity to them
    /// (`C` the covariance, `J` the whitened Jacobian of the data at the
    /// estimate) and `P` their covariance: that of the latest earlier stage
    /// that estimated them (stages independent of each other), else their
    /// declared prior.
    fn consider(
        &mut self,
        ctx: &SolveCtx,
        rows: &mut dyn RowSource,
        values: &[f64],
        opts: &Options,
        report: &mut SolveReport,
    ) -> Result<(f64, Vec<f64>), Diagnostic> {
        let model = self.model;
        let stage = &model.stages[ctx.si];
        let (n, m) = (ctx.free.len(), stage.consider.len());
        // P: as declared, else by the stage that estimated each slot last.
        let mut p = vec![0.0; m * m];
        let carried = |s: &Slot| {
            let k = stage.consider.iter().position(|c| c == s).expect("a considered slot");
            if stage.consider_sigma[k].is_some() {
                return None;
            }
            ctx.results.iter().rev().find(|r| r.free.contains(s) && r.covariance.is_some())
        };
        for (a, sa) in stage.consider.iter().enumerate() {
            if let Some(sg) = stage.consider_sigma[a] {
                p[a * m + a] = sg * sg;
                continue;
            }
            match carried(sa) {
                Some(r) => {
                    let c = r.covariance.as_ref().expect("checked");
                    let ia = r.free.iter().position(|f| f == sa).expect("checked");
                    for (b, sb) in stage.consider.iter().enumerate() {
                        if carried(sb).is_some_and(|x| x.stage == r.stage)
                            && let Some(ib) = r.free.iter().position(|f| f == sb)
                        {
                            p[a * m + b] = c[(ia, ib)];
                        }
                    }
                }
                None => match model.slots[*sa].prior_sigma {
                    Some(sg) => p[a * m + a] = sg * sg,
                    None => {
                        return Err(Diagnostic::error(
                            Kind::Stage,
                            format!(
                                "stage `{}` considers `{}`, which no earlier stage estimated and which has no prior",
                                stage.name, model.slots[*sa].name
                            ),
                        )
                        .at(stage.span, "its uncertainty is not known")
                        .with_help("estimate it in an earlier stage, or give it a `prior`"));
                    }
                },
            }
        }
        // B = J_x' J_c, and for the fit test G0 = J_c' J_c, v = J_c' r, over
        // the data at the estimate: from the solve's last pass where it
        // gave them, else by a pass of their own.
        let sums = match report.carried.take().filter(|c| c.n == n && c.m == m).map(|c| c.sums()) {
            Some(s) if s.b_cols.iter().chain(&s.g).chain(&s.v).all(|v| v.is_finite()) => s,
            _ => self.considered_sums(ctx, rows, values, opts)?,
        };
        let Some(cov) = report.covariance.as_mut() else { return Err(Diagnostic::bug("consider without covariance")) };
        // With `sigma auto` C carries the variance factor, which the
        // unit-weight B does not.
        let unscale = report.variance_factor.map_or(1.0, |f| if f > 0.0 { 1.0 / f } else { 1.0 });
        // The products of a few small matrices (n by m, m by m), written
        // out: nalgebra's general ones cost ten times their arithmetic here.
        // Each sum runs over slices in index order (the order of the sums
        // as first written with index closures, so the same bits, without
        // a bounds check per term).
        let b_col = |k: usize| &sums.b_cols[k * n..(k + 1) * n];
        // S = -C B (n by m), the estimates' sensitivity to the considered
        // parameters.
        let mut sens = vec![0.0; n * m];
        for (ci, si) in cov.as_slice().chunks_exact(n).zip(sens.chunks_exact_mut(m)) {
            for (k, s) in si.iter_mut().enumerate() {
                *s = -unscale * ci.iter().zip(b_col(k)).map(|(c, b)| c * b).sum::<f64>();
            }
        }
        // G = G0 - B' C B = G0 + B' S.
        let mut g = sums.g;
        for (a, ga) in g.chunks_exact_mut(m).enumerate() {
            for (k, gk) in ga.iter_mut().enumerate() {
                *gk += b_col(a).iter().zip(sens[k..].iter().step_by(m)).map(|(b, s)| b * s).sum::<f64>();
            }
        }
        let chi2 = considered_chi2(&g, &sums.v, sums.rr, &p);
        // C += S P S'.
        let mut sp = vec![0.0; n * m];
        for (si, spi) in sens.chunks_exact(m).zip(sp.chunks_exact_mut(m)) {
            for (k, x) in spi.iter_mut().enumerate() {
                *x = si.iter().zip(p[k..].iter().step_by(m)).map(|(s, p)| s * p).sum::<f64>();
            }
        }
        let mut added = vec![0.0; n * n];
        for ((spi, ai), ci) in
            sp.chunks_exact(m).zip(added.chunks_exact_mut(n)).zip(cov.as_mut_slice().chunks_exact_mut(n))
        {
            for ((sj, a), c) in sens.chunks_exact(m).zip(ai.iter_mut()).zip(ci.iter_mut()) {
                *a = spi.iter().zip(sj).map(|(x, y)| x * y).sum::<f64>();
                *c += *a;
            }
        }
        Ok((chi2, added))
    }

    /// The sums `consider` needs ([`crate::engine::solve::Carried`]) by a
    /// pass of their own over `rows` at `values`, the stage's unknowns and
    /// its considered parameters free.
    fn considered_sums(
        &mut self,
        ctx: &SolveCtx,
        rows: &mut dyn RowSource,
        values: &[f64],
        opts: &Options,
    ) -> Result<crate::engine::solve::CarriedSums, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[ctx.si];
        let (n, m) = (ctx.free.len(), stage.consider.len());
        // J' J_c over the data at the estimate.
        let mut ext: Vec<Slot> = ctx.free.to_vec();
        ext.extend(&stage.consider);
        // Compiled once per stage, like the stage's own problem.
        let estimate_cov = self.problems.get(&ctx.si).map(|q| q.estimate_cov.clone()).unwrap_or_default();
        let mut problem = match self.considering.remove(&ctx.si) {
            Some(mut p) => {
                p.set_point(values);
                p
            }
            None => Problem::new(model, ctx.si, &ext, values)?,
        };
        problem.estimates = ctx.estimates.to_vec();
        problem.estimate_cov = estimate_cov;
        problem.aggregator = None;
        if let StageSource::Intervals { set, rows: kind } = stage.source {
            let samples = self.set_samples(set, opts)?;
            let cands = self.interval_candidates(set, &samples)?;
            let Some(cand) = cands.first() else { return Err(Diagnostic::bug("no interval candidate")) };
            problem.aggregator = Some(Aggregator::new(
                model,
                ctx.si,
                set,
                samples.clone(),
                &cand.intervals,
                kind == IntervalRows::Pairs,
                &ext,
                values,
                ctx.estimates,
            )?);
        }
        let x: Vec<f64> = ext.iter().map(|s| values[*s]).collect();
        let w = n + m;
        let mut sums = crate::engine::solve::Carried::new(n, m);
        problem.evaluate(rows, &x, &mut |wr| {
            for (row, r) in wr.j.chunks_exact(w).zip(wr.r) {
                let (jx, c) = row.split_at(n);
                sums.add_rows(jx, c, std::slice::from_ref(r));
            }
        })?;
        self.considering.insert(ctx.si, problem);
        Ok(sums.sums())
    }

    /// A stage on an interval set: one solve per candidate cutting of the
    /// recording (one, unless intervals are detected), keeping the fit with
    /// the lowest cost among those with enough intervals.
    fn on_intervals(
        &mut self,
        ctx: &SolveCtx,
        set: usize,
        rows: IntervalRows,
        values: &[f64],
        opts: &Options,
    ) -> Result<IntervalSolve, Diagnostic> {
        let model = self.model;
        let iv = &model.intervals[set];
        let samples = self.set_samples(set, opts)?;
        let take = match rows {
            IntervalRows::Take(n) => Some(n),
            _ => None,
        };
        let candidates = self.interval_candidates(set, &samples)?;
        let min = match &iv.source {
            crate::lang::model::IntervalSource::Detect { settings, .. } => settings.min_intervals,
            _ => 1,
        };
        // The best fit so far: cost, report, rows, threshold, interval
        // count, candidate, aggregates.
        struct Best {
            cost: f64,
            report: SolveReport,
            verdict: Verdict,
            table: Table,
            threshold: Option<f64>,
            count: usize,
            candidate: usize,
            aggs: AggregateValues,
        }
        let mut best: Option<Best> = None;
        let mut tried = Vec::new();
        for (ci, cand) in candidates.iter().enumerate() {
            let used: Vec<&Interval> = cand.intervals.iter().filter(|i| take.is_none_or(|n| i.len() >= n)).collect();
            if used.len() < min {
                tried.push((cand.threshold, used.len(), None));
                continue;
            }
            let pairs = rows == IntervalRows::Pairs;
            let mut table =
                if pairs { pair_rows(model, &used) } else { interval_rows(model, ctx.si, set, &samples, &used, take)? };
            let aggregator = Aggregator::new(
                model,
                ctx.si,
                set,
                samples.clone(),
                &cand.intervals,
                pairs,
                ctx.free,
                values,
                ctx.estimates,
            )?;
            let (report, verdict) = self.solve_rows(ctx, &mut table, values, Some(aggregator))?;
            // The aggregates at the estimates, for the residuals of the rows.
            let mut aggs = AggregateValues::default();
            if let Some(ag) = self.problems.get_mut(&ctx.si).and_then(|p| p.aggregator.as_mut())
                && report.x.iter().all(|x| x.is_finite())
            {
                ag.update(&report.x)?;
                aggs = ag.snapshot();
            }
            let cost: f64 = report.groups.iter().map(|g| g.chi2).sum();
            let ok = report.status.ok();
            tried.push((cand.threshold, used.len(), ok.then_some(cost)));
            let better = best.as_ref().is_none_or(|b| ok && (cost < b.cost || !b.report.status.ok()));
            if better {
                best = Some(Best {
                    cost,
                    report,
                    verdict,
                    table,
                    threshold: cand.threshold,
                    count: used.len(),
                    candidate: ci,
                    aggs,
                });
            }
        }
        let Some(Best { report, verdict, table, threshold, count, candidate: ci, aggs, .. }) = best else {
            let what: Vec<String> = tried
                .iter()
                .map(|(t, n, _)| match t {
                    Some(t) => format!("{} x: {n}", crate::base::fmt::g(*t, 3)),
                    None => format!("{n}"),
                })
                .collect();
            let need = if take.is_some() { " long enough for `take`" } else { "" };
            return Err(Diagnostic::error(
                Kind::Data,
                format!("interval set `{}` gives fewer than {min} intervals{need}", iv.name),
            )
            .with_note(format!("intervals found: {}", what.join(", ")))
            .at(iv.span, "declared here"));
        };
        // The set is cut once: later stages on it use the cutting this
        // stage chose.
        if candidates.len() > 1 {
            self.candidates.insert(set, vec![candidates[ci].clone()]);
        }
        Ok((report, verdict, Box::new(table), IntervalChoice { threshold, count, tried }, aggs))
    }

    /// The compiled problem of stage `si` on an interval set, at `values`,
    /// over the first cutting of its recording (or the one an earlier stage
    /// of this runner chose), with its rows: what a derivative check or a
    /// Jacobian table needs without solving.
    pub fn interval_problem(
        &mut self,
        si: usize,
        free: &[Slot],
        values: &[f64],
        opts: &Options,
    ) -> Result<(Problem, Table), Diagnostic> {
        let model = self.model;
        let StageSource::Intervals { set, rows } = model.stages[si].source else {
            return Err(Diagnostic::bug("not a stage on an interval set"));
        };
        let samples = self.set_samples(set, opts)?;
        let candidates = self.interval_candidates(set, &samples)?;
        let Some(cand) = candidates.first() else { return Err(Diagnostic::bug("no interval candidate")) };
        let take = match rows {
            IntervalRows::Take(n) => Some(n),
            _ => None,
        };
        let used: Vec<&Interval> = cand.intervals.iter().filter(|i| take.is_none_or(|n| i.len() >= n)).collect();
        let pairs = rows == IntervalRows::Pairs;
        let table = if pairs { pair_rows(model, &used) } else { interval_rows(model, si, set, &samples, &used, take)? };
        let mut problem = Problem::new(model, si, free, values)?;
        problem.aggregator = Some(Aggregator::new(model, si, set, samples, &cand.intervals, pairs, free, values, &[])?);
        Ok((problem, table))
    }

    /// A closed-form stage: its `set` lines evaluated in order, each seeing
    /// the values the earlier ones set.
    fn closed_form(
        &mut self,
        si: usize,
        opts: &Options,
        results: &[StageResult],
        mut values: Vec<f64>,
        offsets: &[f64],
    ) -> Result<StageResult, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[si];
        let StageSource::Intervals { set, .. } = &stage.source else {
            return Err(Diagnostic::bug("a closed-form stage without an interval set"));
        };
        let samples = self.set_samples(*set, opts)?;
        let candidates = self.interval_candidates(*set, &samples)?;
        let Some(cand) = candidates.first() else { return Err(Diagnostic::bug("no interval candidate")) };
        let mut free = Vec::new();
        // The parameters the aggregates read are "free" for the
        // aggregator: those aggregates are evaluated again before each
        // line, with the values set so far; the others once.
        let mut read = Vec::new();
        let used = crate::engine::aggregate::stage_aggregates(model, si);
        for a in used.iter().map(|a| &model.aggregates[*a]) {
            a.arg.visit_inputs(model.env(), &mut |i| {
                if let Input::Param(s) = i
                    && !read.contains(&s)
                {
                    read.push(s);
                }
            });
        }
        let estimates: Vec<(usize, Slot, f64)> =
            results.iter().flat_map(|r| (0..model.slots.len()).map(move |s| (r.stage, s, r.values[s]))).collect();
        let mut aggregator =
            Aggregator::new(model, si, *set, samples.clone(), &cand.intervals, false, &read, &values, &estimates)?;
        let mut aggs = vec![Vec::new(); model.aggregates.len()];
        for (slots, expr) in &stage.sets {
            let x: Vec<f64> = read.iter().map(|s| values[*s]).collect();
            aggregator.update(&x)?;
            for (a, v) in aggs.iter_mut().enumerate() {
                *v = (0..model.aggregates[a].len).map(|k| aggregator.value(a, 0, k)).collect();
            }
            let v = eval_with(model, expr, &values, results, &aggs)?;
            let elems = v.elems().to_vec();
            if elems.len() != slots.len() {
                return Err(Diagnostic::bug("`set` value of the wrong length"));
            }
            for (s, x) in slots.iter().zip(elems) {
                if !x.is_finite() {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!("stage `{}` sets `{}` to {x}", stage.name, model.slots[*s].name),
                    )
                    .with_note("the closed form divides by zero or takes a root of a negative number on these data"));
                }
                values[*s] = x;
                if !free.contains(s) {
                    free.push(*s);
                }
            }
        }
        let report = SolveReport {
            status: Status::Converged,
            x: free.iter().map(|s| values[*s]).collect(),
            covariance: None,
            iterations: 0,
            trace: Vec::new(),
            rank: free.len(),
            null_space: Vec::new(),
            gauge_used: false,
            groups: vec![crate::engine::problem::GroupSums::default()],
            message: None,
            variance_factor: None,
            data_rank: None,
            carried: None,
        };
        let n_rows = cand.intervals.len();
        Ok(StageResult {
            stage: si,
            status: Status::Converged,
            free,
            values,
            covariance: None,
            considered: None,
            passes: vec![Pass {
                report,
                adjust: Vec::new(),
                rows: None,
                aggregates: None,
                verdict: Verdict::untested("a closed form: nothing is fitted"),
            }],
            truth: None,
            offsets: offsets.to_vec(),
            simulated: false,
            n_rows,
            intervals: Some(IntervalChoice { threshold: cand.threshold, count: n_rows, tried: Vec::new() }),
            target: None,
            trajectory: None,
        })
    }
}

/// `sigma auto`: the observations had unit weight, so the covariance is
/// the inverse information times the variance of one residual, estimated
/// from the data residuals as chi2 / (values - rank). With no redundancy
/// there is nothing to estimate it from, and the covariance is dropped.
fn scale_by_residuals(report: &mut SolveReport, fitted: usize) {
    let data = &report.groups[..report.groups.len().saturating_sub(1)];
    let (chi2, count) = data.iter().fold((0.0, 0usize), |(c, n), g| (c + g.chi2, n + g.count));
    let dof = count.saturating_sub(fitted);
    if dof == 0 {
        report.covariance = None;
        report.message.get_or_insert_with(|| {
            "`sigma auto`: as many unknowns as values, so no scatter to estimate the uncertainties from".into()
        });
        return;
    }
    let factor = chi2 / dof as f64;
    if let Some(c) = &mut report.covariance {
        c.iter_mut().for_each(|v| *v *= factor);
    }
    report.variance_factor = Some(factor);
}

/// A stage solved on an interval set: the report and verdict of the chosen
/// cutting, its rows, the choice, and the aggregates at the estimates.
type IntervalSolve = (SolveReport, Verdict, Box<dyn RowSource>, IntervalChoice, AggregateValues);

/// What [`Runner::solve_rows`] needs besides the rows.
struct SolveCtx<'a> {
    si: usize,
    free: &'a [Slot],
    gauge: &'a [usize],
    scales: &'a [f64],
    estimates: &'a [(usize, Slot, f64)],
    results: &'a [StageResult],
    /// [`Options::no_raw_sums`].
    no_raw_sums: bool,
}

/// The rows of a stage on intervals: each interval's mean, or with `take`
/// its first `take` samples; control values from the set's schedule.
fn interval_rows(
    model: &Model,
    si: usize,
    set: usize,
    samples: &Samples,
    used: &[&Interval],
    take: Option<usize>,
) -> Result<Table, Diagnostic> {
    let stage = &model.stages[si];
    let iv = &model.intervals[set];
    let layout = crate::engine::data::ChannelLayout::new(model);
    for c in &stage.channels {
        if !samples.feeds(*c) {
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "stage `{}` reads `{}`, which recording `{}` does not feed",
                    stage.name, model.channels[*c].name, model.recordings[iv.recording].name
                ),
            )
            .at(model.recordings[iv.recording].span, "add a `data` line for it"));
        }
    }
    let schedule = iv.schedule.map(|s| &model.schedules[s]);
    if let Some(sc) = schedule {
        for r in &sc.rows {
            if !used.iter().any(|i| i.label == r.label) {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!("row `{}` of schedule `{}` has no interval in `{}`", r.label, sc.name, iv.name),
                )
                .with_note(format!(
                    "intervals: {}",
                    used.iter().map(|i| i.label.as_str()).collect::<Vec<_>>().join(", ")
                ))
                .at(iv.span, "interval set declared here"));
            }
        }
    }
    let mut table = Table::default();
    for i in used {
        let mut controls = vec![f64::NAN; model.controls.len()];
        if let Some(sc) = schedule {
            let Some(row) = sc.rows.iter().find(|r| r.label == i.label) else {
                let d = Diagnostic::error(
                    Kind::Data,
                    format!(
                        "interval `{}` (samples {}..{}) of `{}` matches no row of schedule `{}`",
                        i.label, i.start, i.end, iv.name, sc.name
                    ),
                )
                .with_note(format!("rows: {}", sc.rows.iter().map(|r| r.label.as_str()).collect::<Vec<_>>().join(", ")))
                .at(iv.span, "interval set declared here");
                return Err(d);
            };
            for (k, c) in sc.columns.iter().enumerate() {
                controls[*c] = row.values[k];
            }
        }
        let sample_row = |a: usize, b: usize| {
            let n = (b - a) as f64;
            let mut row = crate::engine::data::Row {
                controls: controls.clone(),
                time: samples.time.as_ref().map(|t| t[a..b].iter().sum::<f64>() / n).unwrap_or(f64::NAN),
                data: vec![f64::NAN; layout.width],
                sigma: vec![f64::NAN; layout.width],
            };
            for (c, cols) in &samples.channels {
                let noise = crate::engine::data::effective_noise(model, stage, *c);
                for (k, col) in cols.iter().enumerate() {
                    let idx = layout.offsets[*c] + k;
                    row.data[idx] = col[a..b].iter().sum::<f64>() / n;
                    if let Some(nz) = noise {
                        row.sigma[idx] = samples.sample_sigma(nz) / n.sqrt();
                    }
                }
            }
            row
        };
        match take {
            None => {
                table.labels.push(i.label.clone());
                table.rows.push(sample_row(i.start, i.end));
            }
            Some(n) => {
                for k in 0..n {
                    table.labels.push(format!("{}#{}", i.label, k + 1));
                    table.rows.push(sample_row(i.start + k, i.start + k + 1));
                }
            }
        }
    }
    Ok(table)
}

/// The rows of a stage on pairs: one per pair of consecutive intervals,
/// labelled `a..b`; what they read comes from the aggregates.
fn pair_rows(model: &Model, used: &[&Interval]) -> Table {
    let width = crate::engine::data::ChannelLayout::new(model).width;
    let mut table = Table::default();
    for w in used.windows(2) {
        table.labels.push(format!("{}..{}", w[0].label, w[1].label));
        table.rows.push(crate::engine::data::Row {
            controls: vec![f64::NAN; model.controls.len()],
            time: f64::NAN,
            data: vec![f64::NAN; width],
            sigma: vec![f64::NAN; width],
        });
    }
    table
}

/// Evaluates an expression of parameters, earlier estimates and aggregates.
fn eval_with(
    model: &Model,
    e: &Expr,
    values: &[f64],
    results: &[StageResult],
    aggs: &[Vec<f64>],
) -> Result<crate::lang::ir::Val<f64>, Diagnostic> {
    let inputs = |i: Input| match i {
        Input::Param(s) => values.get(s).copied(),
        Input::Aggregate(a, k) => aggs.get(a).and_then(|v| v.get(k)).copied(),
        Input::Estimate(st, s) => results.iter().find(|r| r.stage == st).map(|r| r.values[s]),
        _ => None,
    };
    let mut emit = F64 { inputs };
    let mut it = Interp::new(&mut emit, model.env());
    it.eval(e).map_err(|err| Diagnostic::bug(format!("closed form: {err:?}")))
}

/// Where a stage starts: the values the previous stage left (the initial
/// values for the first), or, with `from`, those of the named stages (the
/// first in full, the others for what they estimated).
fn start_values(model: &Model, si: usize, results: &[StageResult]) -> Vec<f64> {
    let stage = &model.stages[si];
    let mut v = match (stage.from.is_empty(), results.last()) {
        (true, Some(prev)) => prev.values.clone(),
        _ => model.initial_values(),
    };
    for (k, f) in stage.from.iter().enumerate() {
        if let Some(r) = results.iter().find(|r| r.stage == *f) {
            if k == 0 {
                v.clone_from(&r.values);
            } else {
                for s in &r.free {
                    v[*s] = r.values[*s];
                }
            }
        }
    }
    stage_point(stage, &v)
}

/// The parameter an `adjust c by -p` amount cancels. Turning the control by
/// minus the estimate leaves `p - p_hat` of the offset in the instrument.
pub(crate) fn cancelled_param(e: &Expr) -> Option<Slot> {
    let Expr::Neg(inner) = e else { return None };
    // A scalar parameter reads as a one-element group; an element as an input.
    match inner.as_ref() {
        Expr::Input(Input::Param(s)) => Some(*s),
        Expr::Params { first, len: 1, scalar: true } => Some(*first),
        _ => None,
    }
}

/// Whether `n` rows of `stage` may be kept in memory.
fn keepable(stage: &crate::lang::model::Stage, n: usize) -> Result<(), Diagnostic> {
    let max = crate::engine::data::MAX_KEPT_ROWS;
    if n as u64 > max {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("stage `{}` has {n} rows, more than the {max} this command keeps in memory", stage.name),
        )
        .at(stage.span, "this stage")
        .with_help("`calc run` streams any number of rows; simulate or plot a shorter span"));
    }
    Ok(())
}

/// The rows of a pass, kept for `calc simulate`, `calc plot` and `calc
/// report`: at most [`MAX_KEPT_ROWS`](crate::engine::data::MAX_KEPT_ROWS),
/// counted before any is made (`calc run` streams them and has no limit).
fn collect_rows(stage: &crate::lang::model::Stage, rows: &mut dyn RowSource) -> Result<Table, Diagnostic> {
    keepable(stage, rows.len())?;
    let mut t = Table::default();
    for k in 0..rows.len() {
        let mut r = crate::engine::data::Row::default();
        rows.fill(k, &mut r);
        t.labels.push(rows.label(k));
        t.rows.push(r);
    }
    Ok(t)
}

/// `prior from S`: the earlier stage's estimate and covariance, for the
/// parameters both stages estimate, as square-root-information rows.
fn add_stage_priors(model: &Model, stage: &crate::lang::model::Stage, results: &[StageResult], problem: &mut Problem) {
    let n = problem.n_free();
    for ps in &stage.prior_from {
        let Some(r) = results.iter().find(|r| r.stage == *ps) else { continue };
        let Some(cov) = &r.covariance else { continue };
        let shared: Vec<(usize, usize)> = problem
            .free
            .iter()
            .enumerate()
            .filter(|(_, s)| stage.prior_slots.is_empty() || stage.prior_slots.contains(s))
            .filter_map(|(k, s)| r.free.iter().position(|f| f == s).map(|j| (k, j)))
            .collect();
        if shared.is_empty() {
            continue;
        }
        let m = shared.len();
        let sub: Vec<f64> = (0..m * m).map(|i| cov[(shared[i / m].1, shared[i % m].1)]).collect();
        // Information = V S^-1 V' over the positive part: sqrt-info rows S^-1/2 V'.
        let Some((_, s, v)) = crate::engine::solve::linalg::svd(&sub, m, m) else { continue };
        let smax = s.first().copied().unwrap_or(0.0);
        let mut rows = Vec::new();
        let mut count = 0;
        for j in 0..m {
            if s[j] <= 1e-12 * smax {
                continue;
            }
            let mut row = vec![0.0; n];
            for (a, (k, _)) in shared.iter().enumerate() {
                row[*k] = v[a * m + j] / s[j].sqrt();
            }
            rows.extend(row);
            count += 1;
        }
        let mut x0 = vec![0.0; n];
        for (k, j) in &shared {
            x0[*k] = r.values[r.free[*j]];
        }
        let _ = model;
        problem.priors.push(Prior { x0, sqrt_info: rows, rows: count });
    }
}

/// The data chi2 of a stage with `consider` once the considered parameters
/// may move within their covariance `P` (a prior on them, so the degrees of
/// freedom stay), to first order about the estimate: with `C` the stage's
/// covariance (unit-weight), `B = J_x' J_c`, `G = J_c' J_c - B' C B` (what
/// the data say about the considered parameters beyond the stage's
/// unknowns, m by m row-major) and `v = J_c' r`, the minimum falls by
/// `v' (I + P G)^-1 P v`, which needs no inverse of `P` (a zero variance
/// holds its parameter).
fn considered_chi2(g: &[f64], v: &[f64], rr: f64, p: &[f64]) -> f64 {
    use nalgebra::{DMatrix, DVector};
    let m = v.len();
    let p = DMatrix::from_row_slice(m, m, p);
    let lhs = DMatrix::identity(m, m) + &p * DMatrix::from_row_slice(m, m, g);
    let v = DVector::from_column_slice(v);
    match lhs.lu().solve(&(&p * &v)) {
        Some(y) => (rr - v.dot(&y)).max(0.0),
        None => rr,
    }
}
