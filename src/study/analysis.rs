//! Observability from the model alone: for a stage, the Fisher information
//! of its whitened residuals (noise-free data at the truth or the initial
//! values), its singular values, rank and condition number, what it cannot
//! determine (named combinations), strongly correlated pairs, the
//! Cramer-Rao bound of every unknown, and which held or untouched
//! parameters the stage could or could not estimate.
//!
//! Scaling: singular values and the condition number are those of the
//! whitened Jacobian with every column scaled to unit norm (Jacobi
//! equilibration), so they do not depend on units. The rank, singular
//! values and bounds are those of the data alone (priors left out, since
//! the question is what the data see); the stage's declared priors (`param
//! ... prior SIGMA`) give a second rank and second bounds, `with priors`.
//! Priors `from` earlier stages need those stages' runs and are in
//! neither (`calc run` and `calc mc` include them).

use crate::base::diagnostic::Diagnostic;
use crate::base::noise::Stream;
use crate::engine::data::{RowSource, SimSpec, SimulatedSeries, noise_free_rows};
use crate::engine::jacobian::stage_point;
use crate::engine::problem::Problem;
use crate::engine::solve::linalg::{Accumulator, svd};
use crate::lang::ir::{Input, Slot};
use crate::lang::model::{Model, StageSource};
use serde::Serialize;

/// Where to evaluate the Jacobian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum At {
    Initial,
    Truth,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageAnalysis {
    pub stage: String,
    /// The stage's unknowns, in column order.
    pub free: Vec<Slot>,
    pub rows: usize,
    /// Scalar residuals.
    pub observations: usize,
    /// Singular values of the column-scaled whitened Jacobian, decreasing.
    pub singular_values: Vec<f64>,
    pub rank: usize,
    /// Largest over smallest nonzero singular value.
    pub condition: f64,
    /// Cramer-Rao bound (1-sigma, SI) of each unknown; `None` where the
    /// data do not determine it.
    pub crlb: Vec<Option<f64>>,
    /// Unobservable directions over `free`, SI.
    pub unobservable: Vec<Vec<f64>>,
    /// Pairs of unknowns with |correlation| above 0.9: (i, j, rho).
    pub correlated: Vec<(usize, usize, f64)>,
    /// Parameters the stage holds fixed but whose value its residuals read.
    pub held: Vec<Held>,
    /// Parameters the measured data depend on but the residuals do not:
    /// the stage is blind to them.
    pub blind: Vec<Slot>,
    /// Total measuring time: dwell times summed, or the time span (s).
    pub total_time: f64,
    /// The stage has declared priors on its unknowns: `rank_with_priors`
    /// and `crlb_with_priors` include them (otherwise they equal the
    /// data-alone ones).
    pub has_priors: bool,
    pub rank_with_priors: usize,
    pub crlb_with_priors: Vec<Option<f64>>,
    /// Stages the stage takes a prior from (`prior from`), in no bound here.
    pub priors_from: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Held {
    pub slot: Slot,
    /// Freeing it keeps the stage full rank (it could be estimated).
    pub estimable: bool,
    /// Otherwise: the direction over `free` plus this slot (last) along
    /// which it trades against the unknowns, SI.
    pub trades_with: Option<Vec<f64>>,
}

const RANK_TOL: f64 = 1e-9;

/// The column-scaled information analysis of one Jacobian factor.
struct Info {
    s: Vec<f64>,
    v: Vec<f64>,
    d: Vec<f64>,
    rank: usize,
    n: usize,
}

impl Info {
    fn new(r: &[f64], n: usize) -> Option<Info> {
        let mut d = vec![0.0; n];
        for i in 0..n {
            for k in 0..n {
                d[k] += r[i * n + k] * r[i * n + k];
            }
        }
        let d: Vec<f64> = d.iter().map(|x| if *x > 0.0 { x.sqrt() } else { 1.0 }).collect();
        let scaled: Vec<f64> = (0..n * n).map(|i| r[i] / d[i % n]).collect();
        let (_, s, v) = svd(&scaled, n, n)?;
        let smax = s.first().copied().unwrap_or(0.0);
        let rank = s.iter().filter(|x| **x > RANK_TOL * smax && **x > 0.0).count();
        Some(Info { s, v, d, rank, n })
    }

    fn null(&self) -> Vec<Vec<f64>> {
        (self.rank..self.n).map(|j| (0..self.n).map(|k| self.v[k * self.n + j] / self.d[k]).collect()).collect()
    }

    /// Pseudo-inverse of the information, SI.
    fn covariance(&self) -> Vec<f64> {
        let n = self.n;
        let mut c = vec![0.0; n * n];
        for j in 0..self.rank {
            let w = 1.0 / (self.s[j] * self.s[j]);
            for a in 0..n {
                for b in 0..n {
                    c[a * n + b] += w * self.v[a * n + j] * self.v[b * n + j] / (self.d[a] * self.d[b]);
                }
            }
        }
        c
    }
}

/// The whitened information factor of `stage` with `free` unknowns, from
/// one pass over its rows.
fn factor(
    model: &Model,
    si: usize,
    free: &[Slot],
    point: &[f64],
    rows: &mut dyn RowSource,
) -> Result<(Vec<f64>, usize), Diagnostic> {
    let mut p = Problem::new(model, si, free, point)?;
    let n = free.len();
    let mut acc = Accumulator::new(n);
    let x: Vec<f64> = free.iter().map(|s| point[*s]).collect();
    p.evaluate(rows, &x, &mut |w| {
        for (i, r) in w.r.iter().enumerate() {
            acc.push(&w.j[i * n..(i + 1) * n], *r);
        }
    })?;
    let f = acc.finish();
    Ok((f.r, f.rows))
}

/// The factor of the information of the columns `cols` of a problem whose
/// whole information factor (`n x n`) is `r`, with `extra` rows (priors)
/// over those columns appended. The information of a subset of columns is
/// the same sub-block of `J'J = R'R` whichever other columns were free, so
/// one pass over the data serves every subset (a held parameter's column
/// does not depend on which others are held).
fn sub_factor(r: &[f64], n: usize, cols: &[usize], extra: &[Vec<f64>]) -> Vec<f64> {
    let k = cols.len();
    let mut acc = Accumulator::new(k);
    let mut row = vec![0.0; k];
    for i in 0..n {
        for (j, c) in cols.iter().enumerate() {
            row[j] = r[i * n + c];
        }
        acc.push(&row, 0.0);
    }
    for e in extra {
        acc.push(e, 0.0);
    }
    acc.finish().r
}

/// Analyses one stage.
pub fn analyze_stage(model: &Model, si: usize, at: At) -> Result<StageAnalysis, Diagnostic> {
    let stage = &model.stages[si];
    let truth = model.truth_values();
    let base = match at {
        At::Truth => truth.clone(),
        At::Initial => model.initial_values(),
    };
    let point = stage_point(stage, &base);
    if stage.dynamics.is_some() {
        return analyze_states(model, si, &point, &truth);
    }
    // Noise-free data at the truth; a time series is streamed, not stored.
    let mut rows: Box<dyn RowSource> = match &stage.source {
        StageSource::Time { .. } => {
            let spec = SimSpec {
                truth: truth.clone(),
                stream: Stream { seed: 0, stage: 0, trial: 0, pass: 0 },
                offsets: vec![0.0; model.controls.len()],
                noisy: false,
            };
            Box::new(SimulatedSeries::new(model, stage, &spec)?.streaming())
        }
        _ => Box::new(noise_free_rows(model, stage, &truth, None)?),
    };
    let free = stage.estimate.clone();
    let n = free.len();
    // Held parameters the residuals read: could the stage estimate them?
    // One pass over the data with them free as well gives the information
    // of every subset the analysis asks about.
    let probe = Problem::new(model, si, &(0..model.slots.len()).collect::<Vec<_>>(), &point)?;
    let read: Vec<Slot> = probe.reads_params();
    let held_read: Vec<Slot> = read.iter().copied().filter(|s| !free.contains(s)).collect();
    let all: Vec<Slot> = free.iter().chain(&held_read).copied().collect();
    let (r_all, m) = factor(model, si, &all, &point, rows.as_mut())?;
    let own: Vec<usize> = (0..n).collect();
    let r = sub_factor(&r_all, all.len(), &own, &[]);
    let info = Info::new(&r, n).ok_or_else(|| Diagnostic::bug("the SVD of the information failed"))?;
    let null = info.null();
    let cov = info.covariance();
    // An unknown is determined when no unobservable direction moves it.
    let bounds = |info: &Info, cov: &[f64]| bounds(info, cov, n);
    let crlb = bounds(&info, &cov);
    let has_priors = free.iter().any(|s| model.slots[*s].prior_sigma.is_some());
    let (rank_with_priors, crlb_with_priors) = if has_priors {
        // The declared priors (`param ... prior SIGMA`): one row `1/SIGMA`
        // on each unknown that has one.
        let priors: Vec<Vec<f64>> =
            crate::engine::problem::declared_prior_rows(model, &free).into_iter().map(|(_, row)| row).collect();
        let rp = sub_factor(&r_all, all.len(), &own, &priors);
        let ip = Info::new(&rp, n).ok_or_else(|| Diagnostic::bug("the SVD of the information failed"))?;
        let cp = ip.covariance();
        (ip.rank, bounds(&ip, &cp))
    } else {
        (info.rank, crlb.clone())
    };
    let priors_from = stage.prior_from.iter().map(|s| model.stages[*s].name.clone()).collect();
    let correlated = correlated(&crlb, &cov, n);
    let mut held = Vec::new();
    for (h, s) in held_read.iter().copied().enumerate() {
        let cols: Vec<usize> = (0..n).chain([n + h]).collect();
        let r2 = sub_factor(&r_all, all.len(), &cols, &[]);
        let Some(i2) = Info::new(&r2, n + 1) else { continue };
        let estimable = i2.rank == info.rank + 1;
        let trades_with = (!estimable).then(|| {
            // The new null direction: the one with a weight on the held slot.
            i2.null().into_iter().max_by(|a, b| a[n].abs().total_cmp(&b[n].abs())).unwrap_or_default()
        });
        held.push(Held { slot: s, estimable, trades_with });
    }
    // Parameters the data depend on but the residuals never read.
    let mut data_params: Vec<Slot> = Vec::new();
    for c in &stage.channels {
        let Some(m) = &model.channels[*c].model else { continue };
        m.visit_inputs(model.env(), &mut |i| {
            if let Input::Param(s) = i
                && !data_params.contains(&s)
            {
                data_params.push(s);
            }
        });
    }
    data_params.sort();
    let blind = data_params.into_iter().filter(|s| !read.contains(s)).collect();
    let smax = info.s.first().copied().unwrap_or(0.0);
    let smin = info.s.get(info.rank.saturating_sub(1)).copied().unwrap_or(0.0);
    let total_time = match &stage.source {
        StageSource::Schedule { schedule, dwell } => {
            model.schedules[*schedule].rows.iter().map(|r| dwell.or(r.dwell).unwrap_or(0.0)).sum()
        }
        StageSource::Time { start, end, .. } => end - start,
        StageSource::Estimates | StageSource::Intervals { .. } | StageSource::Recording { .. } => 0.0,
    };
    Ok(StageAnalysis {
        stage: stage.name.clone(),
        free,
        rows: rows.len(),
        observations: m,
        singular_values: info.s.clone(),
        rank: info.rank,
        condition: if smin > 0.0 { smax / smin } else { f64::INFINITY },
        crlb,
        unobservable: null,
        correlated,
        held,
        blind,
        total_time,
        has_priors,
        rank_with_priors,
        crlb_with_priors,
        priors_from,
    })
}

/// The bound of each unknown: none where an unobservable direction moves it.
fn bounds(info: &Info, cov: &[f64], n: usize) -> Vec<Option<f64>> {
    (0..n)
        .map(|k| {
            let moved = (info.rank..n).any(|j| info.v[k * n + j].abs() > 1e-2);
            (!moved).then(|| cov[k * n + k].max(0.0).sqrt())
        })
        .collect()
}

/// Pairs of bounded unknowns correlated beyond 0.9.
fn correlated(crlb: &[Option<f64>], cov: &[f64], n: usize) -> Vec<(usize, usize, f64)> {
    let mut out = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if let (Some(_), Some(_)) = (crlb[i], crlb[j]) {
                let rho = cov[i * n + j] / (cov[i * n + i] * cov[j * n + j]).sqrt();
                if rho.abs() > 0.9 {
                    out.push((i, j, rho));
                }
            }
        }
    }
    out
}

/// A state-space stage: the information the filter's run gives about the
/// estimated parameters ([`crate::engine::filtered::information`]), with
/// and without their declared priors.
fn analyze_states(model: &Model, si: usize, point: &[f64], truth: &[f64]) -> Result<StageAnalysis, Diagnostic> {
    let stage = &model.stages[si];
    let free = stage.estimate.clone();
    let n = free.len();
    let crate::engine::filtered::Information { r, steps: rows, observations, seconds } =
        crate::engine::filtered::information(model, si, point, truth)?;
    let info = Info::new(&r, n).ok_or_else(|| Diagnostic::bug("the SVD of the information failed"))?;
    let cov = info.covariance();
    let bounds = |info: &Info, cov: &[f64]| bounds(info, cov, n);
    let crlb = bounds(&info, &cov);
    let has_priors = free.iter().any(|s| model.slots[*s].prior_sigma.is_some());
    let (rank_with_priors, crlb_with_priors) = if has_priors {
        let mut acc = Accumulator::new(n);
        for i in 0..n {
            acc.push(&r[i * n..(i + 1) * n], 0.0);
        }
        for (k, s) in free.iter().enumerate() {
            if let Some(p) = model.slots[*s].prior_sigma {
                let mut row = vec![0.0; n];
                row[k] = 1.0 / p;
                acc.push(&row, 0.0);
            }
        }
        let ip = Info::new(&acc.finish().r, n).ok_or_else(|| Diagnostic::bug("the SVD of the information failed"))?;
        let cp = ip.covariance();
        (ip.rank, bounds(&ip, &cp))
    } else {
        (info.rank, crlb.clone())
    };
    let correlated = correlated(&crlb, &cov, n);
    let smax = info.s.first().copied().unwrap_or(0.0);
    let smin = info.s.get(info.rank.saturating_sub(1)).copied().unwrap_or(0.0);
    let total_time = seconds;
    Ok(StageAnalysis {
        stage: stage.name.clone(),
        free,
        rows,
        observations,
        singular_values: info.s.clone(),
        rank: info.rank,
        condition: if smin > 0.0 { smax / smin } else { f64::INFINITY },
        crlb,
        unobservable: info.null(),
        correlated,
        held: Vec::new(),
        blind: Vec::new(),
        total_time,
        has_priors,
        rank_with_priors,
        crlb_with_priors,
        priors_from: stage.prior_from.iter().map(|s| model.stages[*s].name.clone()).collect(),
    })
}
