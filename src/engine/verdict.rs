//! The fit verdict of a solved stage: does its noise model accept the
//! residuals it left?
//!
//! The test is the chi-square test of the data residuals (priors left
//! out): `chi2` over `dof = observations - the rank the data alone give`
//! degrees of freedom (nothing is fitted by `solve none`, so there every
//! observation counts), and `p = Q(dof / 2, chi2 / 2)` the probability of
//! a chi2 at least that large if the noise model is right. Below the
//! solver's `p_min` (default 1e-6) the fit is poor; a stage that sets a
//! smaller `p_min` than the default (0 for any misfit) has declared the
//! misfit it leaves, and a fit between the two is `accepted`. Stages with
//! `sigma auto` estimate their noise from these very residuals and are not
//! tested, nor are stages without redundancy or without observations, nor
//! solves that did not converge (their residuals are not a fit's).
//!
//! A poor fit gets a hint when a unit slip explains it: the stage solved
//! again with one channel's data, or one angle control, divided by a unit
//! factor ([`crate::base::units::slips`]) fits.

use crate::base::fmt::g;
use crate::base::settings::{SolverKind, SolverSpec};
use crate::base::special::chi2_sf;
use crate::base::units::{self, Slip};
use crate::engine::data::{ChannelLayout, Row, RowSource};
use crate::engine::solve::{SolveReport, Status};
use crate::lang::model::{Model, Stage, StageSource};
use serde::Serialize;

/// What the fit test said.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Fit {
    /// The noise model accepts the residuals (`p >= ` the default `p_min`).
    Good,
    /// `p` below the stage's `p_min`: the stage ends `poor_fit`.
    Poor,
    /// `p` below the default `p_min` but not below the stage's own: a
    /// misfit the model declares.
    Accepted,
    /// No test (`note` says why).
    NotTested,
}

impl Fit {
    pub fn name(self) -> &'static str {
        match self {
            Fit::Good => "good",
            Fit::Poor => "poor",
            Fit::Accepted => "accepted",
            Fit::NotTested => "not_tested",
        }
    }
}

/// The chi-square test of a stage's data residuals.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub fit: Fit,
    /// Sum of the squared whitened data residuals (priors left out).
    pub chi2: f64,
    /// With `consider`: what `chi2` falls to when the considered parameters
    /// may move within their uncertainty (the statistic the test uses).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chi2_considered: Option<f64>,
    /// Scalar data residuals.
    pub observations: usize,
    /// The rank the data alone give (priors left out).
    pub data_rank: usize,
    /// `observations - data_rank` (`observations` for `solve none`).
    pub dof: usize,
    /// `P(chi2_dof >= chi2)`; `None` when not tested.
    pub p: Option<f64>,
    /// The stage's threshold.
    pub p_min: f64,
    /// Why the fit is not tested, or that the misfit is accepted.
    pub note: Option<String>,
    /// A recognisable cause of a poor fit.
    pub hint: Option<String>,
}

impl Verdict {
    /// A stage without a fit to test (a closed form).
    pub fn untested(note: &str) -> Verdict {
        Verdict {
            fit: Fit::NotTested,
            chi2: 0.0,
            chi2_considered: None,
            observations: 0,
            data_rank: 0,
            dof: 0,
            p: None,
            p_min: 0.0,
            note: Some(note.to_string()),
            hint: None,
        }
    }
}

/// The sums of the data groups of a report (priors, the last group, left out).
pub fn data_chi2(report: &SolveReport) -> (f64, usize) {
    let data = &report.groups[..report.groups.len().saturating_sub(1)];
    data.iter().fold((0.0, 0), |(c, n), g| (c + g.chi2, n + g.count))
}

/// Tests the fit of `report`, whose data alone have rank `data_rank`.
pub fn judge(stage: &Stage, report: &SolveReport, data_rank: usize) -> Verdict {
    let (chi2, observations) = data_chi2(report);
    // An evaluation fits nothing; a filter's innovations are independent
    // of what it estimates, each with its own predicted variance.
    let fitted = if matches!(stage.solver.kind(), SolverKind::None | SolverKind::Ekf) { 0 } else { data_rank };
    let dof = observations.saturating_sub(fitted);
    let p_min = stage.solver.p_min();
    let mut v = Verdict {
        fit: Fit::NotTested,
        chi2,
        chi2_considered: None,
        observations,
        data_rank,
        dof,
        p: None,
        p_min,
        note: None,
        hint: None,
    };
    let stopped = format!("the solve ended {}, so its residuals are not those of a fit", report.status.name());
    let why = if report.status != Status::Converged {
        Some(stopped.as_str())
    } else if stage.sigma_auto {
        Some("`sigma auto` estimates the noise from these residuals, so they cannot test it")
    } else if observations == 0 {
        Some("no observations")
    } else if dof == 0 {
        Some("no redundancy: the data determine as many unknowns as they hold values")
    } else if !chi2.is_finite() {
        Some("the residuals are not finite")
    } else {
        None
    };
    if let Some(w) = why {
        v.note = Some(w.to_string());
        return v;
    }
    v.classify(stage, chi2);
    v
}

impl Verdict {
    /// The test of a stage with `consider`, whose residuals hold what the
    /// considered parameters' errors put there: `chi2` falls to
    /// `considered` once they may move within their uncertainty (their
    /// covariance as a prior, so the degrees of freedom stay). A stage
    /// that was not tested stays so.
    pub fn reconsider(&mut self, stage: &Stage, considered: f64) {
        if self.p.is_some() {
            self.chi2_considered = Some(considered);
            self.note = None;
            self.classify(stage, considered);
        }
    }

    fn classify(&mut self, stage: &Stage, chi2: f64) {
        let p = chi2_sf(chi2, self.dof);
        let default = SolverSpec::defaults(stage.solver.kind()).p_min();
        self.p = Some(p);
        self.fit = if p < self.p_min {
            Fit::Poor
        } else if p < default {
            self.note = Some(format!("misfit accepted: the stage sets `p_min = {}`", g(self.p_min, 3)));
            Fit::Accepted
        } else {
            Fit::Good
        };
    }
}

/// What a unit slip may have scaled: a channel's data or a control's values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    Channel(usize),
    Control(usize),
}

/// One unit slip to try on one target.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    pub target: Target,
    pub slip: Slip,
}

/// The slips a stage's rows may carry: every channel it reads (by its
/// dimension), and the angle controls of its schedule (degrees and radians).
pub fn candidates(model: &Model, stage: &Stage) -> Vec<Candidate> {
    let mut v = Vec::new();
    for c in &stage.channels {
        for slip in units::slips(model.channels[*c].unit.dim) {
            v.push(Candidate { target: Target::Channel(*c), slip });
        }
    }
    if let StageSource::Schedule { schedule, .. } = stage.source {
        for c in &model.schedules[schedule].columns {
            if units::is_angle(&model.controls[*c].unit.text) {
                for slip in units::slips(units::Dim::NONE).into_iter().take(2) {
                    v.push(Candidate { target: Target::Control(*c), slip });
                }
            }
        }
    }
    v
}

/// The hint for a poor fit that dividing `cand`'s target by its factor
/// makes good.
pub fn hint(model: &Model, cand: &Candidate) -> String {
    let f = cand.slip.factor;
    let by = if f < 1.0 { format!("divided by {}", g(1.0 / f, 4)) } else { format!("times {}", g(f, 4)) };
    match cand.target {
        Target::Channel(c) => {
            format!("the data of `{}` look like the model {by}: {}?", model.channels[c].name, cand.slip.what)
        }
        Target::Control(c) => format!(
            "the values of control `{}` look like those that fit {by}: {}?",
            model.controls[c].name, cand.slip.what
        ),
    }
}

/// Rows with one slip undone: the target divided by the slip's factor.
pub struct Unslipped<'a> {
    inner: &'a mut dyn RowSource,
    cand: Candidate,
    /// Where the channel's components sit in a row's data.
    range: std::ops::Range<usize>,
}

impl<'a> Unslipped<'a> {
    pub fn new(model: &Model, inner: &'a mut dyn RowSource, cand: Candidate) -> Unslipped<'a> {
        let range = match cand.target {
            Target::Channel(c) => {
                let start = ChannelLayout::new(model).offsets[c];
                start..start + model.channels[c].len()
            }
            Target::Control(_) => 0..0,
        };
        Unslipped { inner, cand, range }
    }
}

impl RowSource for Unslipped<'_> {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn label(&self, k: usize) -> String {
        self.inner.label(k)
    }
    fn fill(&mut self, k: usize, row: &mut Row) {
        self.inner.fill(k, row);
        let f = self.cand.slip.factor;
        match self.cand.target {
            Target::Channel(_) => row.data[self.range.clone()].iter_mut().for_each(|x| *x /= f),
            Target::Control(c) => row.controls[c] /= f,
        }
    }
}
