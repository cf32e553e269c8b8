//! The pipeline: a model's stages run in order.
//!
//! A stage starts from the initial values, or from the results of the
//! stages it names with `from`; fixes its declared values; gets its data
//! (a data file, or simulated from the model's sensor equations with the
//! model's truth and noise); solves; and, with `repeat ... until`, adjusts
//! controls and solves again on new data until the condition holds. The
//! first stage that does not converge stops the run.

use crate::data::{RowSource, SimSpec, SimulatedSeries, Table, channel_tape, simulate_schedule_with, tape_offsets};
use crate::diagnostic::{Diagnostic, Kind};
use crate::ir::interp::{F64, Interp};
use crate::ir::{Expr, Input, Slot};
use crate::jacobian::stage_point;
use crate::model::{Model, StageSource};
use crate::noise::Stream;
use crate::problem::{Prior, Problem};
use crate::solve::{self, SolveInput, SolveReport, Status};
use crate::tape::Tape;
use std::collections::HashMap;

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
}

/// One pass of a stage (more than one with `repeat`).
#[derive(Debug, Clone)]
pub struct Pass {
    pub report: SolveReport,
    /// Control adjustments made after this pass: (control, amount).
    pub adjust: Vec<(usize, f64)>,
    /// The rows of this pass, when kept.
    pub rows: Option<Table>,
}

#[derive(Debug, Clone)]
pub struct StageResult {
    pub stage: usize,
    pub status: Status,
    /// The estimated slots, in column order of `covariance`.
    pub free: Vec<Slot>,
    /// Every slot's value after the stage.
    pub values: Vec<f64>,
    /// Covariance of the estimated slots (row-major), when meaningful.
    pub covariance: Option<Vec<f64>>,
    pub passes: Vec<Pass>,
    /// Truth the estimates are compared with, where simulated and known:
    /// the declared truth, moved by adjustments that cancel a parameter.
    pub truth: Option<Vec<Option<f64>>>,
    /// Accumulated control offsets after the stage.
    pub offsets: Vec<f64>,
    /// The data were simulated.
    pub simulated: bool,
    pub n_rows: usize,
}

impl StageResult {
    pub fn report(&self) -> &SolveReport {
        &self.passes.last().expect("a stage has at least one pass").report
    }

    /// Standard deviation of an estimated slot.
    pub fn sigma(&self, slot: Slot) -> Option<f64> {
        let k = self.free.iter().position(|s| *s == slot)?;
        let n = self.free.len();
        self.covariance.as_ref().map(|c| c[k * n + k].sqrt())
    }
}

#[derive(Debug, Clone)]
pub struct RunResult {
    pub stages: Vec<StageResult>,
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
    /// Channel tapes by stage and the control offsets they bake in.
    tapes: Vec<(usize, Vec<u64>, Tape)>,
}

impl<'m> Runner<'m> {
    pub fn new(model: &'m Model) -> Runner<'m> {
        Runner { model, problems: HashMap::new(), tapes: Vec::new() }
    }

    pub fn run(&mut self, opts: &Options) -> Result<RunResult, Diagnostic> {
        let model = self.model;
        if model.stages.is_empty() {
            return Err(Diagnostic::error(Kind::Stage, "the model declares no stage to run"));
        }
        let mut results: Vec<StageResult> = Vec::new();
        let mut offsets = vec![0.0; model.controls.len()];
        let mut truth_shift = vec![0.0; model.slots.len()];
        let last = opts.last.unwrap_or(model.stages.len() - 1);
        for si in opts.first.unwrap_or(0)..=last.min(model.stages.len() - 1) {
            let r = self.run_stage(si, opts, &results, &mut offsets, &mut truth_shift)?;
            let ok = r.status.ok();
            results.push(r);
            if !ok {
                break;
            }
        }
        Ok(RunResult { stages: results })
    }

    fn tape(&mut self, si: usize, offsets: &[f64]) -> Result<Tape, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[si];
        let key: Vec<u64> = tape_offsets(model, stage, offsets).iter().map(|o| o.to_bits()).collect();
        if let Some((_, _, t)) = self.tapes.iter().find(|(s, k, _)| *s == si && *k == key) {
            return Ok(t.clone());
        }
        let t = channel_tape(model, stage, &model.simulate.truth, offsets)?;
        self.tapes.push((si, key, t.clone()));
        Ok(t)
    }

    fn run_stage(
        &mut self,
        si: usize,
        opts: &Options,
        results: &[StageResult],
        offsets: &mut [f64],
        truth_shift: &mut [f64],
    ) -> Result<StageResult, Diagnostic> {
        let model = self.model;
        let stage = &model.stages[si];
        let mut values = start_values(model, si, results);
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
            _ => data_files.is_none(),
        };
        let max_passes = stage.repeat.as_ref().map(|r| r.max as usize).unwrap_or(1);
        let mut passes: Vec<Pass> = Vec::new();
        let mut status = Status::Converged;
        let mut covariance = None;
        let mut n_rows = 0;
        for pass in 0..max_passes {
            let spec = SimSpec {
                truth: model.simulate.truth.clone(),
                stream: Stream { seed, stage: stage.stream.unwrap_or(si) as u64, trial: opts.trial, pass: pass as u64 },
                offsets: offsets.to_vec(),
                noisy: !opts.noise_free,
            };
            let mut rows: Box<dyn RowSource> = match (data_files, &stage.source) {
                (Some(files), _) => match files.get(pass) {
                    Some(t) => Box::new(t.clone()),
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
                    let tape = self.tape(si, offsets)?;
                    Box::new(simulate_schedule_with(model, stage, &tape, &spec)?)
                }
                (None, StageSource::Time { .. }) => {
                    let tape = self.tape(si, offsets)?;
                    Box::new(SimulatedSeries::with_tape(model, stage, tape, &spec)?)
                }
                (None, StageSource::Estimates) => Box::new(crate::data::noise_free_rows(model, stage, &values, None)?),
            };
            n_rows = rows.len();
            if let std::collections::hash_map::Entry::Vacant(e) = self.problems.entry(si) {
                e.insert(Problem::new(model, si, &free, &values)?);
            }
            let problem = self.problems.get_mut(&si).expect("just inserted");
            problem.set_point(&values);
            problem.priors.clear();
            problem.estimates = estimates.clone();
            // Earlier estimates an observation reads are uncertain
            // measurements, weighted by their covariance; except those of
            // stages the prior comes from, whose uncertainty the prior
            // already carries (they are the values compensated with).
            problem.estimate_cov = results
                .iter()
                .filter(|r| !stage.prior_from.contains(&r.stage))
                .filter_map(|r| r.covariance.as_ref().map(|c| (r.stage, r.free.clone(), c.clone())))
                .collect();
            problem.add_declared_priors(model);
            add_stage_priors(model, stage, results, problem);
            let x0: Vec<f64> = free.iter().map(|s| values[*s]).collect();
            let report = solve::solve(SolveInput {
                problem,
                rows: rows.as_mut(),
                x0,
                spec: &stage.solver,
                gauge: gauge.clone(),
                scales: scales.clone(),
            })?;
            for (k, s) in free.iter().enumerate() {
                values[*s] = report.x[k];
            }
            status = report.status;
            covariance = report.covariance.clone();
            let kept = if opts.keep_rows { Some(collect_rows(rows.as_mut())) } else { None };
            let mut pass_rec = Pass { report, adjust: Vec::new(), rows: kept };
            if !status.ok() {
                passes.push(pass_rec);
                break;
            }
            let Some(rep) = &stage.repeat else {
                passes.push(pass_rec);
                break;
            };
            let sig = |s: Slot| -> f64 {
                let n = free.len();
                match (free.iter().position(|f| *f == s), &covariance) {
                    (Some(k), Some(c)) => c[k * n + k].sqrt(),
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
            ch.model.visit_inputs(model.env(), &mut |i| {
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
            passes,
            truth,
            offsets: offsets.to_vec(),
            simulated,
            n_rows,
        })
    }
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

fn collect_rows(rows: &mut dyn RowSource) -> Table {
    let mut t = Table::default();
    for k in 0..rows.len() {
        let mut r = crate::data::Row::default();
        rows.fill(k, &mut r);
        t.labels.push(rows.label(k));
        t.rows.push(r);
    }
    t
}

/// `prior from S`: the earlier stage's estimate and covariance, for the
/// parameters both stages estimate, as square-root-information rows.
fn add_stage_priors(model: &Model, stage: &crate::model::Stage, results: &[StageResult], problem: &mut Problem) {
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
        let rn = r.free.len();
        let sub: Vec<f64> = (0..m * m).map(|i| cov[shared[i / m].1 * rn + shared[i % m].1]).collect();
        // Information = V S^-1 V' over the positive part: sqrt-info rows S^-1/2 V'.
        let Some((_, s, v)) = crate::solve::linalg::svd(&sub, m, m) else { continue };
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
