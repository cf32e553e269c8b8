//! Monte Carlo: repeated simulate-and-estimate, compared with the truth and
//! with the Cramer-Rao bound.
//!
//! Trial `k` runs the pipeline on noise stream `k` (see [`crate::base::noise`]);
//! trials run in parallel on rayon, each thread with its own compiled
//! [`Runner`], and the statistics are reduced in fixed blocks of trials in
//! trial order ([`crate::study::mc_reduce`]), so the result is the same for
//! every thread count, and for every number of shards a run is split into
//! ([`run_part`], [`merge`]).
//!
//! The bound and the target come from one noise-free run of the same
//! pipeline (the ideal experiment): its estimates are what the estimators
//! aim at (they differ from the truth where a stage's model leaves an error
//! term out, as the coarse stage leaves out K2), its covariances are the
//! Cramer-Rao bounds of the stages as declared (priors included).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::pipeline::{Options, RunResult, Runner, StageResult};
use crate::lang::ir::Slot;
use crate::lang::model::{Model, StageSource};
use crate::study::mc_reduce::{
    Block, McPart, NeesSums, PART_FORMAT, PART_VERSION, ParamPlan, Shard, Sums, block_len, block_trials, n_blocks,
};
use rayon::prelude::*;
use sha2::{Digest, Sha256};

pub use crate::study::mc_reduce::{McParam, McReport, StageNees, TargetKind, merge};

pub struct McOptions<'a> {
    pub trials: usize,
    pub seed: Option<u64>,
    /// Worker threads (`None`: rayon's default).
    pub threads: Option<usize>,
    /// Stop after this stage.
    pub last: Option<usize>,
    /// Called after each trial (from any thread).
    pub progress: Option<&'a (dyn Fn() + Sync)>,
}

/// One trial's outcome: per stage, the estimates, sigmas and truths of its
/// unknowns (the truth can differ between trials where `repeat ... adjust`
/// turned a control by an estimated amount).
struct Trial {
    ok: bool,
    poor: bool,
    stages: Vec<StageTrial>,
}

struct StageTrial {
    values: Vec<f64>,
    /// The trial's own target ([`Options::targets`]).
    target: Option<Vec<f64>>,
    sigmas: Vec<f64>,
    truth: Vec<Option<f64>>,
    /// `e' P^-1 e` against the truth, where every estimate has one and the
    /// stage a covariance.
    nees: Option<f64>,
}

/// The normalised estimation error squared of `values` against `truth`
/// under `cov` (Cholesky; `None` if it is not positive definite).
fn nees(values: &[f64], truth: &[Option<f64>], cov: Option<&crate::base::matrix::Matrix>) -> Option<f64> {
    let cov = cov?;
    let n = values.len();
    if n == 0 || cov.rows() != n {
        return None;
    }
    let e: Vec<f64> = values.iter().zip(truth).map(|(v, t)| t.map(|t| v - t)).collect::<Option<_>>()?;
    let p = nalgebra::DMatrix::from_row_slice(n, n, cov.as_slice());
    let ch = p.cholesky()?;
    let x = ch.solve(&nalgebra::DVector::from_vec(e.clone()));
    Some(e.iter().zip(x.iter()).map(|(a, b)| a * b).sum())
}

fn summarise(r: &RunResult, n_stages: usize) -> Trial {
    let ok = r.ok() && r.stages.len() == n_stages;
    let poor = r.stages.iter().any(|s| s.status == crate::engine::solve::Status::PoorFit);
    let stages = r
        .stages
        .iter()
        .map(|s| {
            let values: Vec<f64> = s.free.iter().map(|f| s.values[*f]).collect();
            let truth: Vec<Option<f64>> = s.free.iter().map(|f| s.truth.as_ref().and_then(|t| t[*f])).collect();
            StageTrial {
                nees: nees(&values, &truth, s.covariance.as_ref()),
                target: s.target.as_ref().map(|t| s.free.iter().map(|f| t[*f]).collect()),
                sigmas: s.free.iter().map(|f| s.sigma(*f).unwrap_or(f64::NAN)).collect(),
                values,
                truth,
            }
        })
        .collect();
    Trial { ok, poor, stages }
}

/// Runs the Monte Carlo study of `model` in one process.
pub fn monte_carlo(model: &Model, opts: &McOptions) -> Result<McReport, Diagnostic> {
    let part = run_part(model, opts, Shard::WHOLE)?;
    merge(&[("the run".to_string(), part)])
}

/// SHA-256 of the texts of the model's files and overrides, in order:
/// parts of one model have the same whatever path it was loaded by.
fn fingerprint(model: &Model) -> String {
    let mut h = Sha256::new();
    for f in model.sources.iter() {
        h.update((f.text.len() as u64).to_le_bytes());
        h.update(f.text.as_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Runs the blocks of trials that `shard` owns and keeps their sums apart
/// ([`McPart`]); [`merge`] of all shards is [`monte_carlo`]'s report.
pub fn run_part(model: &Model, opts: &McOptions, shard: Shard) -> Result<McPart, Diagnostic> {
    if opts.trials == 0 {
        return Err(Diagnostic::error(Kind::Value, "at least one trial is needed"));
    }
    let last = opts.last.unwrap_or(model.stages.len().saturating_sub(1));
    // Every trial would see the same recorded samples: nothing to repeat.
    let recorded = |s: &&crate::lang::model::Stage| match s.source {
        StageSource::Intervals { set, .. } => model.recordings[model.intervals[set].recording].motion.is_none(),
        StageSource::Recording { recording } => model.recordings[recording].motion.is_none(),
        _ => false,
    };
    if let Some(st) = model.stages.iter().take(last + 1).find(recorded) {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("stage `{}` reads a recording: Monte Carlo needs stages on simulated data", st.name),
        )
        .with_help("`calc run` reports the sigmas and correlations of a stage on recorded data"));
    }
    let n_stages = last + 1;
    // Trials report no residuals: no second factor of the raw rows.
    let base = Options { seed: opts.seed, last: Some(last), no_raw_sums: true, ..Options::default() };
    let mut first = Runner::new(model);
    let ideal = first.run(&Options { noise_free: true, ..base.clone() })?;
    if let Some(s) = ideal.stages.iter().find(|s| s.status == crate::engine::solve::Status::PoorFit) {
        return Err(Diagnostic::error(
            Kind::Solver,
            format!(
                "the noise-free run fits poorly at stage `{}` (chi2 {} on {} degrees of freedom without any noise), so there is no bound to compare with",
                model.stages[s.stage].name,
                crate::base::fmt::g(s.verdict().chi2, 4),
                s.verdict().dof
            ),
        )
        .with_help("a stage that knowingly leaves part of the signal out says so with `solve ... { p_min = 0 }`"));
    }
    if !ideal.ok() {
        return Err(Diagnostic::error(
            Kind::Solver,
            "the noise-free run does not converge, so there is no bound to compare with",
        )
        .with_help("`calc run` shows which stage fails"));
    }
    // A stage after the first measures what the earlier stages left, which
    // changes from trial to trial: where it has no truth to compare with,
    // each trial gets its own target.
    let targets: Vec<usize> = ideal
        .stages
        .iter()
        .skip(1)
        .filter(|st| st.free.iter().any(|s| st.truth.as_ref().is_none_or(|t| t[*s].is_none())))
        .map(|st| st.stage)
        .collect();
    let base = Options { targets, ..base };
    let pool = match opts.threads {
        Some(t) => Some(pool(t)?),
        None => None,
    };
    // Per free unknown of each stage, in stage order, what its statistics need.
    let plans: Vec<ParamPlan> =
        ideal.stages.iter().flat_map(|st| st.free.iter().map(move |s| plan(model, st, *s))).collect();
    // Blocks run in parallel a batch at a time (about `BATCH` trials) and
    // are reduced each in trial order: memory does not grow with the
    // number of trials, and the sums are the same whatever the thread
    // count.
    // One runner per worker thread, kept across batches: a runner caches
    // the compiled problems and tapes, which rayon's `map_init` would
    // compile again for every piece it splits the trials into; each is a
    // copy of the noise-free run's, which compiled them already. (A trial
    // does not depend on which runner runs it.)
    let workers = pool.as_ref().map_or_else(rayon::current_num_threads, |p| p.current_num_threads());
    let runners: Vec<std::sync::Mutex<Runner>> = (0..workers).map(|_| std::sync::Mutex::new(first.fork())).collect();
    let mine = shard.blocks(n_blocks(opts.trials));
    let per_batch = (BATCH / block_len(opts.trials)).max(1);
    let mut blocks = Vec::with_capacity(mine.len());
    let mut next = mine.start;
    while next < mine.end {
        let batch = next..(next + per_batch).min(mine.end);
        next = batch.end;
        let trials = block_trials(opts.trials, batch.start).start..block_trials(opts.trials, batch.end - 1).end;
        let work = || -> Result<Vec<Trial>, Diagnostic> {
            trials
                .clone()
                .into_par_iter()
                .map(|k| {
                    let o = Options { trial: k as u64 + 1, ..base.clone() };
                    // The thread's own runner; a fresh one should it be
                    // busy (a thread that took up another trial while
                    // waiting inside one).
                    let mine =
                        rayon::current_thread_index().and_then(|i| runners.get(i)).and_then(|m| m.try_lock().ok());
                    let r = match mine {
                        Some(mut runner) => runner.run(&o),
                        None => Runner::new(model).run(&o),
                    };
                    if let Some(p) = opts.progress {
                        p();
                    }
                    r.map(|r| summarise(&r, n_stages))
                })
                .collect()
        };
        let done = match &pool {
            Some(pool) => pool.install(work)?,
            None => work()?,
        };
        for b in batch {
            let range = block_trials(opts.trials, b);
            blocks.push(reduce(b, &done[range.start - trials.start..range.end - trials.start], &plans, n_stages));
        }
    }
    Ok(McPart {
        format: PART_FORMAT.to_string(),
        version: PART_VERSION,
        model: model.name.clone(),
        fingerprint: fingerprint(model),
        seed: opts.seed.unwrap_or(model.simulate.seed),
        trials: opts.trials,
        stages: ideal.stages.iter().map(|s| model.stages[s.stage].name.clone()).collect(),
        block_trials: block_len(opts.trials),
        shard,
        params: plans,
        blocks,
    })
}

/// A pool of `threads` workers, started the first time a study asks for
/// that many and kept for the process (as rayon's global pool is): a study
/// called repeatedly, as from Python or a bench, does not start threads
/// every time (about 0.2-0.4 ms, as much as 3% of 200 device-level trials).
fn pool(threads: usize) -> Result<std::sync::Arc<rayon::ThreadPool>, Diagnostic> {
    use std::sync::{Arc, Mutex, OnceLock};
    type Pools = Vec<(usize, Arc<rayon::ThreadPool>)>;
    static POOLS: OnceLock<Mutex<Pools>> = OnceLock::new();
    let mut pools = POOLS.get_or_init(|| Mutex::new(Vec::new())).lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, p)) = pools.iter().find(|(t, _)| *t == threads) {
        return Ok(p.clone());
    }
    let p = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Diagnostic::error(Kind::Io, format!("cannot start {threads} threads: {e}")))?;
    let p = Arc::new(p);
    pools.push((threads, p.clone()));
    Ok(p)
}

/// Trials run together before their results are added up: bounds the
/// memory of `calc mc` whatever `--trials` is.
const BATCH: usize = 1024;

/// One block's trials added up in trial order.
fn reduce(index: usize, trials: &[Trial], plans: &[ParamPlan], n_stages: usize) -> Block {
    let mut sums = vec![Sums::default(); plans.len()];
    let mut stage_nees = vec![NeesSums::default(); n_stages];
    let (mut good, mut poor_fit) = (0, 0);
    for t in trials {
        if t.poor {
            poor_fit += 1;
        }
        if !t.ok {
            continue;
        }
        good += 1;
        let per_param = t.stages.iter().flat_map(|st| (0..st.values.len()).map(move |j| (st, j)));
        for ((acc, plan), (st, j)) in sums.iter_mut().zip(plans).zip(per_param) {
            acc.add(plan, st.values[j], st.sigmas[j], st.truth[j], st.target.as_ref().map(|t| t[j]));
        }
        for (acc, st) in stage_nees.iter_mut().zip(&t.stages) {
            if let Some(n) = st.nees {
                acc.add(n, st.values.len());
            }
        }
    }
    Block { index, good, poor_fit, sums, nees: stage_nees }
}

/// What the statistics of unknown `s` need from the noise-free run.
fn plan(model: &Model, ideal: &StageResult, s: Slot) -> ParamPlan {
    let crlb_own = match (&ideal.covariance, &ideal.considered, ideal.free.iter().position(|f| *f == s)) {
        (Some(c), Some(add), Some(j)) => Some((c[(j, j)] - add[(j, j)]).max(0.0).sqrt()),
        _ => None,
    };
    let g = &model.groups[model.slots[s].group];
    ParamPlan {
        stage: model.stages[ideal.stage].name.clone(),
        name: model.slots[s].name.clone(),
        unit: g.show.text.clone(),
        scale: g.show.scale,
        truth: ideal.truth.as_ref().and_then(|t| t[s]),
        target: ideal.values[s],
        crlb: ideal.sigma(s),
        crlb_own,
        declared: model.stages[ideal.stage].consider_sigma.iter().all(Option::is_some),
    }
}
