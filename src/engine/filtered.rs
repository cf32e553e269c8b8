//! A state-space stage in the pipeline: its samples (simulated in lockstep
//! with the filter, or a data file), the filter's start (the states'
//! initial values and `prior`s, the parameters' priors, declared or from
//! earlier stages), the filter and smoother, and what the run keeps: the
//! parameters' estimates and covariance, the states over time, the fit
//! test on the normalised innovations, and the rank of what the run
//! determines of the parameters.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::matrix::Matrix;
use crate::base::noise::Stream;
use crate::base::settings::SolverSpec;
use crate::engine::data::Table;
use crate::engine::problem::GroupSums;
use crate::engine::recording::Samples as RecordedSamples;
use crate::engine::solve::{SolveReport, Status, ekf};
use crate::engine::statespace::{Recorded, Samples, Simulator, StateSpace};
use crate::engine::verdict::{self, Verdict};
use crate::lang::ir::Slot;
use crate::lang::model::Model;
use nalgebra::DMatrix;
use std::sync::Arc;

/// The states of a state-space stage at every step: estimate and standard
/// deviation (smoothed, or filtered), and the truth where simulated.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The state slots, in the order of each step's values.
    pub slots: Vec<Slot>,
    pub times: Vec<f64>,
    /// `slots.len()` values per step.
    pub mean: Vec<f64>,
    pub sigma: Vec<f64>,
    pub truth: Option<Vec<f64>>,
    pub smoothed: bool,
    /// The covariance of the states and the estimated parameters (in that
    /// order) at the last step, row-major.
    pub last_covariance: Vec<f64>,
}

/// How the pipeline runs the stage.
pub struct Inputs<'a> {
    pub seed: u64,
    pub trial: u64,
    /// A data file's rows instead of simulation.
    pub data: Option<&'a Table>,
    /// A stage on a recording: its samples, and the noise-free ones where
    /// the recording is simulated (for the true states).
    pub recording: Option<(Arc<RecordedSamples>, Option<Arc<RecordedSamples>>)>,
    pub keep_rows: bool,
    pub noise_free: bool,
}

/// An earlier stage as the filter's start sees it: its index, estimated
/// slots, every slot's value and its covariance.
pub struct Earlier<'a> {
    pub stage: usize,
    pub free: &'a [Slot],
    pub values: &'a [f64],
    pub covariance: Option<&'a Matrix>,
}

/// What the run of a state-space stage gives the pipeline.
pub struct Filtered {
    pub status: Status,
    pub free: Vec<Slot>,
    pub values: Vec<f64>,
    pub covariance: Option<Matrix>,
    pub report: SolveReport,
    pub verdict: Verdict,
    pub rows: Option<Table>,
    pub truth: Option<Vec<Option<f64>>>,
    pub simulated: bool,
    pub n_rows: usize,
    pub trajectory: Trajectory,
}

/// Runs state-space stage `si` from `values` (every slot's value so far).
pub fn run_stage(
    model: &Model,
    si: usize,
    inputs: &Inputs,
    results: &[Earlier],
    mut values: Vec<f64>,
) -> Result<Filtered, Diagnostic> {
    let stage = &model.stages[si];
    let SolverSpec::Ekf(settings) = stage.solver else {
        return Err(Diagnostic::bug("a state-space stage without `solve ekf`"));
    };
    let free = stage.estimate.clone();
    for (s, v) in &stage.fixes {
        if let Some(v) = v {
            values[*s] = *v;
        }
    }
    let estimates: Vec<(usize, Slot, f64)> =
        results.iter().flat_map(|r| (0..model.slots.len()).map(move |s| (r.stage, s, r.values[s]))).collect();
    let stream = Stream { seed: inputs.seed, stage: stage.stream.unwrap_or(si) as u64, trial: inputs.trial, pass: 0 };
    let simulated = match &inputs.recording {
        Some((_, clean)) => clean.is_some(),
        None => inputs.data.is_none(),
    };
    let samples = match (inputs.data, &inputs.recording) {
        (_, Some((samples, clean))) => {
            Samples::Recording(Box::new(Recorded::new(model, si, samples.clone(), clean.clone())?))
        }
        (Some(t), None) => Samples::Table(t.clone()),
        (None, None) => {
            let sim = Simulator::new(model, si, &model.simulate.truth, stream, !inputs.noise_free)?;
            Samples::Simulated(Box::new(sim))
        }
    };
    let mut ss = StateSpace::new(model, si, &free, &values, &estimates, samples)?;
    let n_steps = ekf::System::n_steps(&ss);
    if inputs.keep_rows {
        ss.kept = Some(Table::default());
    }
    let (ns, np) = (ss.states.len(), free.len());
    let n = ns + np;
    let (z0, p0) = start(model, stage, results, &ss.states, &free, &values, settings.init_sigma)?;
    let n_groups = ss.n_groups();
    let out = ekf::run(&mut ss, &z0, &p0, n_groups, &settings)?;

    // What the run determines of the parameters: their information beyond
    // the prior, in the prior's whitened coordinates.
    let prior_pp = block(&p0, n, ns);
    let post_pp = block(&out.p, n, ns);
    let (rank, null_space) = determined(&prior_pp, &post_pp, np, settings.rank_tol);
    let mut status = Status::Converged;
    let mut message = None;
    let mut covariance = Some(post_pp.clone());
    if rank < np {
        status = Status::RankDeficient;
        message = Some("the run does not determine every parameter".to_string());
        covariance = None;
    }
    for (k, s) in ss.states.iter().enumerate() {
        values[*s] = out.z[k];
    }
    for (k, s) in free.iter().enumerate() {
        values[*s] = out.z[ns + k];
    }
    let mut groups: Vec<GroupSums> = out
        .nis
        .iter()
        .zip(ss.raw2())
        .map(|((chi2, count), raw2)| GroupSums { chi2: *chi2, raw2: *raw2, count: *count })
        .collect();
    groups.push(GroupSums::default());
    let report = SolveReport {
        status,
        x: out.z[ns..].to_vec(),
        covariance: covariance.clone(),
        iterations: 1,
        trace: Vec::new(),
        rank,
        null_space,
        gauge_used: false,
        groups,
        message,
        variance_factor: None,
        data_rank: None,
        carried: None,
    };
    let verdict = verdict::judge(stage, &report, rank);
    let mut report = report;
    if verdict.fit == verdict::Fit::Poor && report.status == Status::Converged {
        report.status = Status::PoorFit;
        status = Status::PoorFit;
    }
    let times = (0..n_steps).map(|k| ss.time(k)).collect();
    let trajectory = Trajectory {
        slots: ss.states.clone(),
        times,
        mean: out.states,
        sigma: out.sigmas,
        truth: ss.truth().map(<[f64]>::to_vec),
        smoothed: out.smoothed,
        last_covariance: out.p.clone(),
    };
    let truth = simulated.then(|| {
        (0..model.slots.len())
            .map(|s| {
                let state = model.groups[model.slots[s].group].state;
                (!state && (model.simulate.declared[s] || free.contains(&s))).then(|| model.simulate.truth[s])
            })
            .collect()
    });
    Ok(Filtered {
        status,
        free,
        values,
        covariance: covariance.and_then(Matrix::square),
        report,
        verdict,
        rows: ss.kept.take(),
        truth,
        simulated,
        n_rows: n_steps,
        trajectory,
    })
}

/// The filter's start: the states at their initial values with their
/// `prior` (else `init_sigma`), the parameters at their values with the
/// covariance `prior from` carries, else their declared prior, else
/// `init_sigma`.
fn start(
    model: &Model,
    stage: &crate::lang::model::Stage,
    results: &[Earlier],
    states: &[Slot],
    free: &[Slot],
    values: &[f64],
    init_sigma: f64,
) -> Result<(Vec<f64>, Vec<f64>), Diagnostic> {
    let z_slots: Vec<Slot> = states.iter().chain(free).copied().collect();
    let n = z_slots.len();
    let mut z0: Vec<f64> = z_slots.iter().map(|s| values[*s]).collect();
    for (k, s) in states.iter().enumerate() {
        z0[k] = model.slots[*s].init;
    }
    let mut p0 = vec![0.0; n * n];
    let mut set = vec![false; n];
    for ps in &stage.prior_from {
        let Some(r) = results.iter().find(|r| r.stage == *ps) else { continue };
        let Some(cov) = r.covariance else { continue };
        let shared: Vec<(usize, usize)> = z_slots
            .iter()
            .enumerate()
            .skip(states.len())
            .filter(|(k, s)| !set[*k] && (stage.prior_slots.is_empty() || stage.prior_slots.contains(s)))
            .filter_map(|(k, s)| r.free.iter().position(|f| f == s).map(|j| (k, j)))
            .collect();
        for (a, ja) in &shared {
            z0[*a] = r.values[r.free[*ja]];
            for (b, jb) in &shared {
                p0[a * n + b] = cov[(*ja, *jb)];
            }
        }
        for (a, _) in &shared {
            set[*a] = true;
        }
    }
    for (k, s) in z_slots.iter().enumerate() {
        if set[k] {
            continue;
        }
        let sigma = match model.slots[*s].prior_sigma {
            Some(p) => p,
            None if init_sigma > 0.0 => init_sigma,
            None => {
                return Err(Diagnostic::error(
                    Kind::Solver,
                    format!("`{}` has no prior, and `init_sigma` is 0", model.slots[*s].name),
                )
                .with_help("give it `prior SIGMA`, or let `init_sigma` start it diffuse"));
            }
        };
        p0[k * n + k] = sigma * sigma;
    }
    Ok((z0, p0))
}

/// The parameter block of an augmented covariance.
fn block(p: &[f64], n: usize, ns: usize) -> Vec<f64> {
    let np = n - ns;
    let mut b = vec![0.0; np * np];
    for i in 0..np {
        for j in 0..np {
            b[i * np + j] = p[(ns + i) * n + ns + j];
        }
    }
    b
}

/// The rank of what the run added to the prior of the parameters, and
/// the directions it did not touch: with `L L'` the prior covariance,
/// `M = L^-1 P L^-T` has eigenvalue 1 where the data say nothing and
/// `1 / lambda - 1` is the data's information in the prior's whitened
/// coordinates. Directions below `rank_tol` of the largest are
/// unobserved; they are returned in parameter coordinates (SI), unit
/// length.
fn determined(prior: &[f64], post: &[f64], np: usize, rank_tol: f64) -> (usize, Vec<Vec<f64>>) {
    if np == 0 {
        return (0, Vec::new());
    }
    let p0 = DMatrix::from_row_slice(np, np, prior);
    let p1 = DMatrix::from_row_slice(np, np, post);
    let Some(ch) = p0.clone().cholesky() else { return (0, Vec::new()) };
    let l = ch.l();
    let Some(linv) = l.clone().try_inverse() else { return (0, Vec::new()) };
    let m = &linv * p1 * linv.transpose();
    let m = (&m + m.transpose()) * 0.5;
    let eig = m.symmetric_eigen();
    let info: Vec<f64> = eig.eigenvalues.iter().map(|l| (1.0 / l.max(f64::MIN_POSITIVE) - 1.0).max(0.0)).collect();
    let max = info.iter().cloned().fold(0.0, f64::max);
    let mut rank = 0;
    let mut null = Vec::new();
    for (k, i) in info.iter().enumerate() {
        if max > 0.0 && *i > rank_tol * max {
            rank += 1;
        } else {
            let v = &l * eig.eigenvectors.column(k);
            let norm = v.norm();
            null.push(v.iter().map(|x| x / norm).collect());
        }
    }
    (rank, null)
}

/// Stage `si` on noise-free data simulated at `truth`, `free` estimated
/// from `point`: what `calc analyze` and `calc jacobian` look at.
fn noise_free(model: &Model, si: usize, free: &[Slot], point: &[f64], truth: &[f64]) -> Result<StateSpace, Diagnostic> {
    if let crate::lang::model::StageSource::Recording { recording } = model.stages[si].source {
        let rec = &model.recordings[recording];
        if rec.motion.is_none() {
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "stage `{}` runs on recording `{}`, which is read from a file: there is nothing to simulate noise-free",
                    model.stages[si].name, rec.name
                ),
            )
            .at(rec.span, "read from a file")
            .with_help("`calc run` reports the stage's sigmas and what it does not determine from the recorded data"));
        }
        let clean = Arc::new(crate::engine::motion::simulate(model, recording, truth, None)?);
        let rec = Recorded::new(model, si, clean.clone(), Some(clean))?;
        return StateSpace::new(model, si, free, point, &[], Samples::Recording(Box::new(rec)));
    }
    let stream = Stream { seed: 0, stage: 0, trial: 0, pass: 0 };
    let sim = Simulator::new(model, si, truth, stream, false)?;
    StateSpace::new(model, si, free, point, &[], Samples::Simulated(Box::new(sim)))
}

/// What a state-space stage's run tells about its estimated parameters.
pub struct Information {
    /// A square-root factor of the information: `R' R`, `R` np x np,
    /// row-major.
    pub r: Vec<f64>,
    pub steps: usize,
    /// Scalar observations.
    pub observations: usize,
    /// The run's length, in seconds.
    pub seconds: f64,
}

/// The filter run on noise-free data simulated at `truth`, the parameters
/// started at their values in `point`, diffuse, and the states at their
/// declared start; the information is the final inverse covariance minus
/// the diffuse start's. Diffuse is a thousand times each parameter's
/// declared prior (else `init_sigma`): on the parameter's own scale, so
/// that a start of 1e3 in SI does not swamp a bias of 1e-6 rad/s in the
/// rounding. The states' initial uncertainty is part of the model, so it
/// stays in.
pub fn information(model: &Model, si: usize, point: &[f64], truth: &[f64]) -> Result<Information, Diagnostic> {
    let stage = &model.stages[si];
    let SolverSpec::Ekf(mut settings) = stage.solver else {
        return Err(Diagnostic::bug("information of a stage without `solve ekf`"));
    };
    settings.smoother = 0;
    let free = stage.estimate.clone();
    let mut ss = noise_free(model, si, &free, point, truth)?;
    let (ns, np) = (ss.states.len(), free.len());
    let n = ns + np;
    let init = settings.init_sigma.max(1.0);
    let (z0, mut p0) = start(model, stage, &[], &ss.states, &free, point, init)?;
    let diffuse: Vec<f64> = free.iter().map(|s| model.slots[*s].prior_sigma.map_or(init, |p| 1e3 * p)).collect();
    for k in ns..n {
        for j in 0..n {
            p0[k * n + j] = 0.0;
            p0[j * n + k] = 0.0;
        }
        p0[k * n + k] = diffuse[k - ns].powi(2);
    }
    let steps = ekf::System::n_steps(&ss);
    let n_groups = ss.n_groups();
    let out = ekf::run(&mut ss, &z0, &p0, n_groups, &settings)?;
    let observations = out.nis.iter().map(|g| g.1).sum();
    // In the diffuse start's whitened coordinates the covariance `M = D^-1
    // P D^-1` has eigenvalue 1 where the data say nothing and `1 / l - 1`
    // is the data's information elsewhere: decided there, to the
    // precision of `M` (the information itself, as `P^-1 - D^-2`, would
    // leave only the square root of the rounding to tell a null direction
    // by).
    let mut m = DMatrix::from_row_slice(np, np, &block(&out.p, n, ns));
    for i in 0..np {
        for j in 0..np {
            m[(i, j)] /= diffuse[i] * diffuse[j];
        }
    }
    let eig = ((&m + m.transpose()) * 0.5).symmetric_eigen();
    let gain: Vec<f64> = eig.eigenvalues.iter().map(|l| (1.0 / l.max(f64::MIN_POSITIVE) - 1.0).max(0.0)).collect();
    let max = gain.iter().cloned().fold(0.0, f64::max);
    let mut r = vec![0.0; np * np];
    for k in 0..np {
        if !(max > 0.0 && gain[k] > settings.rank_tol * max) {
            continue;
        }
        let s = gain[k].sqrt();
        for j in 0..np {
            r[k * np + j] = s * eig.eigenvectors[(j, k)] / diffuse[j];
        }
    }
    let seconds = if steps > 1 { ss.time(steps - 1) - ss.time(0) } else { 0.0 };
    Ok(Information { r, steps, observations, seconds })
}

/// `calc jacobian` of a state-space stage: at the steps nearest `times`
/// (the first step if none), the transition's rows (the states one step
/// on, by the states and the estimated parameters: `[A B]`) and the
/// observations' raw residual rows (`H`), linearised at the noise-free true
/// states of that step and the parameters at `point`.
pub fn jacobian_table(
    model: &Model,
    si: usize,
    point: &[f64],
    truth: &[f64],
    times: &[f64],
) -> Result<crate::engine::jacobian::JacobianTable, Diagnostic> {
    use ekf::System;
    let stage = &model.stages[si];
    let free = stage.estimate.clone();
    let mut ss = noise_free(model, si, &free, point, truth)?;
    let (ns, n, steps) = (ss.n_states(), ss.n_states() + free.len(), ss.n_steps());
    let z_slots: Vec<Slot> = ss.states.iter().chain(&free).copied().collect();
    let unit = |s: &Slot| format!("{:#}", model.groups[model.slots[*s].group].dim);
    let mut table = crate::engine::jacobian::JacobianTable {
        stage: stage.name.clone(),
        rows: Vec::new(),
        columns: z_slots.iter().map(|s| model.slots[*s].name.clone()).collect(),
        column_units: z_slots.iter().map(unit).collect(),
        row_units: Vec::new(),
        residuals: Vec::new(),
        values: Vec::new(),
    };
    let t0 = ss.time(0);
    let dt = if steps > 1 { ss.time(1) - t0 } else { 1.0 };
    let mut wanted: Vec<usize> =
        times.iter().map(|t| (((t - t0) / dt).round().max(0.0) as usize).min(steps.saturating_sub(1))).collect();
    if wanted.is_empty() {
        wanted.push(0);
    }
    let last = wanted.iter().copied().max().unwrap_or(0);
    let obs: Vec<(String, String)> = stage
        .observations
        .iter()
        .flat_map(|o| (0..o.len).map(move |k| (format!("{}[{}]", o.name, k + 1), format!("{:#}", o.dim))))
        .collect();
    for k in 0..=last {
        ss.begin(k)?;
        if !wanted.contains(&k) {
            continue;
        }
        let truth_k = ss.truth().map(|t| t[k * ns..(k + 1) * ns].to_vec()).unwrap_or_default();
        let mut z: Vec<f64> = free.iter().map(|s| point[*s]).collect();
        z.splice(0..0, truth_k);
        let label = crate::engine::data::fmt_time(ss.time(k));
        let (mut x, mut phi, mut q) = (vec![0.0; ns], vec![0.0; ns * n], vec![0.0; ns]);
        ss.propagate(&z, &mut x, &mut phi, &mut q)?;
        for s in &ss.states {
            table.rows.push(format!("{label} next {}", model.slots[*s].name));
            table.row_units.push(unit(s));
        }
        table.residuals.extend_from_slice(&x);
        table.values.extend_from_slice(&phi);
        let (r, h) = ss.raw_observation(&z);
        for (name, u) in obs.iter().take(r.len()) {
            table.rows.push(format!("{label} {name}"));
            table.row_units.push(u.clone());
        }
        table.residuals.extend_from_slice(&r);
        table.values.extend_from_slice(&h);
    }
    Ok(table)
}
