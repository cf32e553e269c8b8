//! Monte Carlo: repeated simulate-and-estimate, compared with the truth and
//! with the Cramer-Rao bound.
//!
//! Trial `k` runs the pipeline on noise stream `k` (see [`crate::base::noise`]);
//! trials run in parallel on rayon, each thread with its own compiled
//! [`Runner`], and the statistics are reduced in trial order, so the result
//! is the same for every thread count.
//!
//! The bound and the target come from one noise-free run of the same
//! pipeline (the ideal experiment): its estimates are what the estimators
//! aim at (they differ from the truth where a stage's model leaves an error
//! term out, as the coarse stage leaves out K2), its covariances are the
//! Cramer-Rao bounds of the stages as declared (priors included).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::pipeline::{Options, RunResult, Runner};
use crate::lang::ir::Slot;
use crate::lang::model::{Model, StageSource};
use rayon::prelude::*;
use serde::Serialize;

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

#[derive(Debug, Clone, Serialize)]
pub struct McParam {
    pub stage: String,
    pub name: String,
    pub unit: String,
    /// All SI.
    pub truth: Option<f64>,
    /// The noise-free estimate.
    pub target: f64,
    /// Cramer-Rao bound (1-sigma) of the stage as declared.
    pub crlb: Option<f64>,
    /// Mean error against the truth.
    pub bias: Option<f64>,
    /// RMS error against the truth.
    pub rms: Option<f64>,
    pub mean_sigma: f64,
    /// CRLB^2 / mean squared error against the truth.
    pub efficiency: Option<f64>,
    /// CRLB^2 / mean squared error about the target, the CRLB without what
    /// `consider` carried in (held at the target's values).
    pub efficiency_about_target: Option<f64>,
    /// What "about target" is about: `noise_free`, the noise-free run's
    /// estimate, or `given_earlier`, each trial's own (this stage run
    /// again without noise on the trial's earlier estimates), compared
    /// with the stage's covariance before `consider`.
    pub target_kind: TargetKind,
    /// Display-unit scale (SI per display unit).
    pub scale: f64,
}

/// The reference of "about target" (see [`McParam::target_kind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetKind {
    NoiseFree,
    GivenEarlier,
}

#[derive(Debug, Clone, Serialize)]
pub struct McReport {
    pub model: String,
    pub trials: usize,
    /// Trials in which some stage did not converge (left out of the
    /// statistics).
    pub failed: usize,
    /// Trials that stopped at a stage whose fit the noise model rejects
    /// (`poor_fit`; left out of the statistics, not counted in `failed`).
    /// With a right noise model, about `p_min` per stage and trial.
    pub poor_fit: usize,
    pub params: Vec<McParam>,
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
}

fn summarise(r: &RunResult, n_stages: usize) -> Trial {
    let ok = r.ok() && r.stages.len() == n_stages;
    let poor = r.stages.iter().any(|s| s.status == crate::engine::solve::Status::PoorFit);
    let stages = r
        .stages
        .iter()
        .map(|s| StageTrial {
            values: s.free.iter().map(|f| s.values[*f]).collect(),
            target: s.target.as_ref().map(|t| s.free.iter().map(|f| t[*f]).collect()),
            sigmas: s.free.iter().map(|f| s.sigma(*f).unwrap_or(f64::NAN)).collect(),
            truth: s.free.iter().map(|f| s.truth.as_ref().and_then(|t| t[*f])).collect(),
        })
        .collect();
    Trial { ok, poor, stages }
}

pub fn monte_carlo(model: &Model, opts: &McOptions) -> Result<McReport, Diagnostic> {
    if opts.trials == 0 {
        return Err(Diagnostic::error(Kind::Value, "at least one trial is needed"));
    }
    let last = opts.last.unwrap_or(model.stages.len().saturating_sub(1));
    // Every trial would see the same recorded samples: nothing to repeat.
    let recorded = |s: &&crate::lang::model::Stage| match s.source {
        StageSource::Intervals { set, .. } => model.recordings[model.intervals[set].recording].motion.is_none(),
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
    let base = Options { seed: opts.seed, last: Some(last), ..Options::default() };
    let ideal = Runner::new(model).run(&Options { noise_free: true, ..base.clone() })?;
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
        Some(t) => Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .map_err(|e| Diagnostic::error(Kind::Io, format!("cannot start {t} threads: {e}")))?,
        ),
        None => None,
    };
    // Per free unknown of each stage, what its statistics need.
    let mut sums: Vec<Vec<Sums>> = ideal
        .stages
        .iter()
        .map(|st| {
            st.free
                .iter()
                .map(|s| {
                    let truth = st.truth.as_ref().and_then(|t| t[*s]);
                    Sums::new(st.values[*s], truth)
                })
                .collect()
        })
        .collect();
    let mut poor_fit = 0;
    let mut good = 0;
    // Trials run in parallel a chunk at a time and are added to running
    // sums in trial order: memory does not grow with the number of trials,
    // and the sums are the same whatever the thread count.
    let mut next = 0;
    while next < opts.trials {
        let chunk = next..(next + CHUNK).min(opts.trials);
        next = chunk.end;
        let work = || -> Result<Vec<Trial>, Diagnostic> {
            chunk
                .clone()
                .into_par_iter()
                .map_init(
                    || Runner::new(model),
                    |runner, k| {
                        let r = runner.run(&Options { trial: k as u64 + 1, ..base.clone() });
                        if let Some(p) = opts.progress {
                            p();
                        }
                        r.map(|r| summarise(&r, n_stages))
                    },
                )
                .collect()
        };
        let trials = match &pool {
            Some(pool) => pool.install(work)?,
            None => work()?,
        };
        for t in &trials {
            if t.poor {
                poor_fit += 1;
            }
            if !t.ok {
                continue;
            }
            good += 1;
            for (k, per_stage) in sums.iter_mut().enumerate() {
                for (j, acc) in per_stage.iter_mut().enumerate() {
                    let st = &t.stages[k];
                    acc.add(st.values[j], st.sigmas[j], st.truth[j], st.target.as_ref().map(|t| t[j]));
                }
            }
        }
    }
    let failed = opts.trials - good - poor_fit;
    let mut params = Vec::new();
    for (k, st) in ideal.stages.iter().enumerate() {
        for (j, s) in st.free.iter().enumerate() {
            params.push(param(model, st, *s, &sums[k][j], good));
        }
    }
    Ok(McReport { model: model.name.clone(), trials: opts.trials, failed, poor_fit, params })
}

/// Trials run together before their results are added up: bounds the
/// memory of `calc mc` whatever `--trials` is.
const CHUNK: usize = 1024;

/// Running sums of one unknown over the good trials, in trial order.
/// Every statistic is a mean about a point known before the trials (zero,
/// the noise-free run's error, its estimate), so plain sums are exact
/// where Welford's update would be needed for a mean about the sample
/// mean. They start at -0.0, as `Iterator::sum` does.
struct Sums {
    target: f64,
    truth: Option<f64>,
    /// Every good trial had a truth for this unknown.
    all_truths: bool,
    /// Every good trial had a target of its own ([`Options::targets`]).
    all_targets: bool,
    /// Squared distance from each trial's own target.
    about_own2: f64,
    sigma: f64,
    error: f64,
    error2: f64,
    error2_about: f64,
    about_target2: f64,
}

impl Sums {
    fn new(target: f64, truth: Option<f64>) -> Sums {
        Sums {
            target,
            truth,
            all_truths: true,
            all_targets: true,
            about_own2: -0.0,
            sigma: -0.0,
            error: -0.0,
            error2: -0.0,
            error2_about: -0.0,
            about_target2: -0.0,
        }
    }

    fn add(&mut self, value: f64, sigma: f64, truth: Option<f64>, own: Option<f64>) {
        self.sigma += sigma;
        self.about_target2 += (value - self.target) * (value - self.target);
        match own {
            Some(t) => self.about_own2 += (value - t) * (value - t),
            None => self.all_targets = false,
        }
        match (truth, self.truth) {
            (Some(tr), Some(t)) => {
                let e = value - tr;
                let offset = self.target - t;
                self.error += e;
                self.error2 += e * e;
                self.error2_about += (e - offset) * (e - offset);
            }
            _ => self.all_truths = false,
        }
    }
}

fn param(model: &Model, ideal: &crate::engine::pipeline::StageResult, s: Slot, acc: &Sums, good: usize) -> McParam {
    let n = good.max(1) as f64;
    let truth = ideal.truth.as_ref().and_then(|t| t[s]);
    let target = ideal.values[s];
    let crlb = ideal.sigma(s);
    let given_earlier = acc.all_targets && good > 0;
    // About a target, the considered parameters hold the same values as in
    // the trial (its own target's rerun holds the trial's; every trial holds
    // a declared `prior`'s at the same value), so the spread is compared
    // with the stage's covariance without what `consider` carried in. Held
    // at each trial's earlier estimates, they move the spread about the
    // noise-free target, and the whole covariance stays.
    let declared = model.stages[ideal.stage].consider_sigma.iter().all(Option::is_some);
    let own = match (&ideal.covariance, &ideal.considered, ideal.free.iter().position(|f| *f == s)) {
        (Some(c), Some(add), Some(j)) if given_earlier || declared => Some((c[(j, j)] - add[(j, j)]).max(0.0).sqrt()),
        _ => crlb,
    };
    let (bias, rms, efficiency) = match truth {
        Some(_) if acc.all_truths && good > 0 => {
            let m = acc.error2 / n;
            (Some(acc.error / n), Some(m.sqrt()), crlb.map(|c| c * c / m))
        }
        _ => (None, None, None),
    };
    // About the noise-free estimate: against each trial's own truth with
    // the noise-free run's error taken off, where there is one.
    let mt = if given_earlier {
        acc.about_own2
    } else if truth.is_some() && acc.all_truths {
        acc.error2_about
    } else {
        acc.about_target2
    } / n;
    let about = own.map(|c| c * c / mt);
    let g = &model.groups[model.slots[s].group];
    McParam {
        stage: model.stages[ideal.stage].name.clone(),
        name: model.slots[s].name.clone(),
        unit: g.show.text.clone(),
        truth,
        target,
        crlb,
        bias,
        rms,
        mean_sigma: acc.sigma / n,
        efficiency,
        efficiency_about_target: about,
        target_kind: if given_earlier { TargetKind::GivenEarlier } else { TargetKind::NoiseFree },
        scale: g.show.scale,
    }
}
