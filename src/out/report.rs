//! Reports: a run's results as plain data with a stable JSON schema
//! (docs/cli.md), and their text rendering. Nothing here prints.

use crate::base::fmt::{g, table};
use crate::engine::pipeline::{RunResult, StageResult};
use crate::lang::model::Model;
use crate::study::montecarlo::{McReport, TargetKind};
pub use crate::study::stats::{Correlation, NEAR_INITIAL, POOR_INFLATION, PoorlyDetermined, Term, Unobservable};
use crate::study::stats::{combination, determination, identifiable_basis, readable_basis, sensitivities};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub model: String,
    pub stages: Vec<StageReport>,
    /// With simulated data: every model parameter's error after each stage
    /// that estimates model parameters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub summary: Option<Summary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    /// The stages of the columns.
    pub stages: Vec<String>,
    pub params: Vec<SummaryRow>,
    /// The unit equivalent errors are in (the `show` unit of the channel
    /// the model's `equivalent CH in S` names); absent without one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub equivalent_unit: Option<String>,
    /// Largest equivalent error after each stage (empty without an
    /// `equivalent` declaration).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub worst: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SummaryRow {
    pub name: String,
    pub unit: String,
    pub truth: f64,
    /// Error (estimate - truth, display unit) after each summary stage
    /// (`None` before the parameter is first estimated).
    pub errors: Vec<Option<f64>>,
    /// The same errors as the largest change they cause in the channel of
    /// the model's `equivalent CH in S` over the rows of S (empty without
    /// one).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub equivalent: Vec<Option<f64>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub name: String,
    pub solver: String,
    pub status: String,
    pub iterations: usize,
    pub passes: usize,
    pub rank: usize,
    /// The rank the data alone give (priors left out): below `rank` when
    /// priors fill the rest.
    pub data_rank: usize,
    /// Number of estimated parameters.
    pub unknowns: usize,
    /// RMS of the whitened residuals (1 when the noise model is right).
    pub residual_rms: f64,
    pub rows: usize,
    pub params: Vec<ParamReport>,
    pub unobservable: Vec<Unobservable>,
    /// When some combination is unobservable: the combinations the data do
    /// determine (a basis, in display units).
    pub identifiable: Vec<Unobservable>,
    pub groups: Vec<GroupReport>,
    pub adjustments: Vec<Adjustment>,
    pub gauge: bool,
    /// Estimates outside their declared bounds (possible with `lsq` and
    /// `kalman`, which do not enforce bounds).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub outside_bounds: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// `sigma auto`: the standard deviation of one residual estimated from
    /// the scatter (SI of the observations), which scaled the covariance.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub residual_sigma: Option<f64>,
    /// Pairs of estimates with |correlation| above 0.9.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub correlated: Vec<Correlation>,
    /// Estimates the data determine poorly: their sigma is more than
    /// [`POOR_INFLATION`] times what it would be if the other estimates
    /// were known (the square root of the variance inflation factor).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub poorly_determined: Vec<PoorlyDetermined>,
    /// Estimates less than [`NEAR_INITIAL`] sigmas from the parameter's
    /// declared initial value: the data do not tell them from it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub near_initial: Vec<String>,
    /// For a stage on an interval set: which intervals it used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub intervals: Option<IntervalsReport>,
    /// The fit test of the last pass.
    pub fit: FitReport,
    /// Priors (declared, or `prior from` a stage) are in the covariance
    /// and so in every `sigma`.
    pub sigma_with_priors: bool,
}

/// The chi-square test of a stage's data residuals (docs/cli.md).
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    /// `good`, `poor`, `accepted` or `not_tested`.
    pub result: String,
    pub chi2: f64,
    /// With `consider`: the chi2 the test uses, once the considered
    /// parameters may move within their uncertainty.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub chi2_considered: Option<f64>,
    pub dof: usize,
    /// Null when not tested.
    pub p: Option<f64>,
    pub p_min: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hint: Option<String>,
}

impl FitReport {
    fn new(v: &crate::engine::verdict::Verdict) -> FitReport {
        FitReport {
            result: v.fit.name().to_string(),
            chi2: v.chi2,
            chi2_considered: v.chi2_considered,
            dof: v.dof,
            p: v.p,
            p_min: v.p_min,
            note: v.note.clone(),
            hint: v.hint.clone(),
        }
    }
}

/// The intervals a stage on an interval set used, and for a detector the
/// threshold multipliers it tried.
#[derive(Debug, Clone, Serialize)]
pub struct IntervalsReport {
    pub set: String,
    pub count: usize,
    /// The chosen threshold multiplier (detected intervals only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tried: Vec<ThresholdTried>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ThresholdTried {
    pub threshold: Option<f64>,
    pub intervals: usize,
    /// Final cost (sum of squared whitened residuals); absent when the
    /// candidate gave too few intervals or did not converge.
    pub cost: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ParamReport {
    pub name: String,
    /// In the display unit.
    pub value: f64,
    pub sigma: Option<f64>,
    pub unit: String,
    pub value_si: f64,
    pub sigma_si: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_si: Option<f64>,
    /// The truth in the display unit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct GroupReport {
    pub name: String,
    pub count: usize,
    pub chi2: f64,
    /// RMS of the raw residual, SI.
    pub rms: f64,
    pub unit: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Adjustment {
    pub pass: usize,
    pub control: String,
    /// SI.
    pub amount: f64,
    /// Display unit and its scale (SI per unit).
    pub unit: String,
    pub scale: f64,
}

impl RunReport {
    pub fn new(model: &Model, run: &RunResult) -> RunReport {
        RunReport {
            model: model.name.clone(),
            stages: run.stages.iter().map(|s| stage_report(model, s)).collect(),
            summary: summary(model, run),
        }
    }

    /// Text tables, one per stage.
    pub fn render(&self) -> String {
        let mut out = String::new();
        if !self.model.is_empty() {
            out.push_str(&format!("model: {}\n", self.model));
        }
        for s in &self.stages {
            out.push('\n');
            out.push_str(&render_stage(s));
        }
        if let Some(sm) = &self.summary {
            out.push('\n');
            out.push_str(&render_summary(sm));
        }
        out
    }
}

fn summary(model: &Model, run: &RunResult) -> Option<Summary> {
    // Stages that estimate model-level parameters, with simulated truth.
    let cols: Vec<&StageResult> = run
        .stages
        .iter()
        .filter(|r| r.truth.is_some())
        .filter(|r| r.free.iter().any(|s| model.groups[model.slots[*s].group].stage.is_none()))
        .collect();
    let truth = cols.iter().find_map(|r| r.truth.clone())?;
    let sensitivity = sensitivities(model);
    let mut params = Vec::new();
    let mut worst = vec![0.0f64; cols.len()];
    for s in 0..model.slots.len() {
        let g = &model.groups[model.slots[s].group];
        if g.stage.is_some() || !cols.iter().any(|r| r.free.contains(&s)) {
            continue;
        }
        let Some(_) = truth[s] else { continue };
        let mut seen = false;
        let mut errors = Vec::new();
        let mut equivalent = Vec::new();
        for (k, r) in cols.iter().enumerate() {
            seen |= r.free.contains(&s);
            let t = r.truth.as_ref().and_then(|t| t[s]);
            match (seen, t) {
                (true, Some(t)) => {
                    let e = r.values[s] - t;
                    errors.push(Some(e / g.show.scale));
                    if let Some((sens, unit)) = &sensitivity {
                        let eq = (e * sens[s]).abs() / unit.scale;
                        worst[k] = worst[k].max(eq);
                        equivalent.push(Some(eq));
                    }
                }
                _ => {
                    errors.push(None);
                    if sensitivity.is_some() {
                        equivalent.push(None);
                    }
                }
            }
        }
        params.push(SummaryRow {
            name: model.slots[s].name.clone(),
            unit: g.show.text.clone(),
            truth: truth[s].unwrap_or(0.0) / g.show.scale,
            errors,
            equivalent,
        });
    }
    Some(Summary {
        stages: cols.iter().map(|r| model.stages[r.stage].name.clone()).collect(),
        params,
        equivalent_unit: sensitivity.as_ref().map(|(_, unit)| unit.text.clone()),
        worst: if sensitivity.is_some() { worst } else { Vec::new() },
    })
}

fn render_summary(s: &Summary) -> String {
    let mut header = vec!["summary".to_string(), "unit".into(), "truth".into()];
    header.extend(s.stages.iter().map(|n| format!("error after {n}")));
    if let Some(u) = &s.equivalent_unit {
        header.push(format!("equivalent ({u})"));
    }
    let rows: Vec<Vec<String>> = s
        .params
        .iter()
        .map(|p| {
            let mut r = vec![p.name.clone(), p.unit.clone(), g(p.truth, 6)];
            r.extend(p.errors.iter().map(|e| e.map(|v| g(v, 3)).unwrap_or_else(|| "-".into())));
            if s.equivalent_unit.is_some() {
                r.push(p.equivalent.last().copied().flatten().map(|v| g(v, 3)).unwrap_or_else(|| "-".into()));
            }
            r
        })
        .collect();
    let mut out = table(&header, &rows);
    if let Some(u) = &s.equivalent_unit {
        let worst: Vec<String> = s.stages.iter().zip(&s.worst).map(|(n, w)| format!("{n} {} {u}", g(*w, 3))).collect();
        out.push_str(&format!("largest equivalent error after each stage: {}\n", worst.join(", ")));
    }
    out
}

fn stage_report(model: &Model, r: &StageResult) -> StageReport {
    let st = &model.stages[r.stage];
    let rep = r.report();
    let meaningful = r.covariance.is_some();
    let params = r
        .free
        .iter()
        .map(|s| {
            let g = &model.groups[model.slots[*s].group];
            let sigma_si = if meaningful { r.sigma(*s) } else { None };
            ParamReport {
                name: model.slots[*s].name.clone(),
                value: r.values[*s] / g.show.scale,
                sigma: sigma_si.map(|v| v / g.show.scale),
                unit: g.show.text.clone(),
                value_si: r.values[*s],
                sigma_si,
                truth_si: r.truth.as_ref().and_then(|t| t[*s]),
                truth: r.truth.as_ref().and_then(|t| t[*s]).map(|t| t / g.show.scale),
            }
        })
        .collect();
    let scales: Vec<f64> = r.free.iter().map(|s| model.groups[model.slots[*s].group].show.scale).collect();
    let names: Vec<String> = r.free.iter().map(|s| model.slots[*s].name.clone()).collect();
    // Only `qp` enforces bounds; say when another backend ended outside.
    let outside_bounds = r
        .free
        .iter()
        .filter(|s| model.slots[**s].bounds.is_some_and(|(lo, hi)| !(lo..=hi).contains(&r.values[**s])))
        .map(|s| model.slots[*s].name.clone())
        .collect();
    let null = readable_basis(&rep.null_space, &scales);
    // What a gauge resolved is unobservable, not poorly determined.
    let unobservable_params: Vec<bool> =
        (0..names.len()).map(|k| null.iter().any(|v| v.get(k).is_some_and(|w| w.abs() > 1e-9))).collect();
    let (correlated, poorly_determined) = match &r.covariance {
        Some(c) if meaningful => determination(c.as_slice(), &names, &unobservable_params),
        _ => (Vec::new(), Vec::new()),
    };
    // `solve none` evaluates its parameters where they are: nothing moved.
    let fitted = st.solver.kind() != crate::base::settings::SolverKind::None;
    let near_initial = r
        .free
        .iter()
        .filter(|_| fitted)
        .filter(|s| {
            let sigma = if meaningful { r.sigma(**s) } else { None };
            sigma.is_some_and(|sg| sg > 0.0 && (r.values[**s] - model.slots[**s].init).abs() < NEAR_INITIAL * sg)
        })
        .map(|s| model.slots[*s].name.clone())
        .collect();
    let unobservable = null.iter().map(|v| combination(v, &[], &names)).collect();
    let identifiable =
        identifiable_basis(&rep.null_space, &scales).iter().map(|v| combination(v, &[], &names)).collect();
    let data_groups = &rep.groups[..rep.groups.len().saturating_sub(1)];
    let (chi2, count) = data_groups.iter().fold((0.0, 0), |(c, n), g| (c + g.chi2, n + g.count));
    let groups = st
        .observations
        .iter()
        .zip(data_groups)
        .map(|(o, g)| GroupReport {
            name: o.name.clone(),
            count: g.count,
            chi2: g.chi2,
            rms: if g.count > 0 { (g.raw2 / g.count as f64).sqrt() } else { 0.0 },
            unit: format!("{:#}", o.dim),
        })
        .collect();
    let adjustments = r
        .passes
        .iter()
        .enumerate()
        .flat_map(|(p, pass)| {
            pass.adjust.iter().map(move |(c, a)| {
                // Shown in the unit of the parameter it cancels, if any.
                let cancelled = st.repeat.as_ref().and_then(|rep| {
                    rep.adjust
                        .iter()
                        .find(|(k, _)| k == c)
                        .and_then(|(_, e)| crate::engine::pipeline::cancelled_param(e))
                });
                let (unit, scale) = match cancelled {
                    Some(s) => {
                        let show = &model.groups[model.slots[s].group].show;
                        (show.text.clone(), show.scale)
                    }
                    None => (model.controls[*c].unit.text.clone(), model.controls[*c].unit.scale),
                };
                Adjustment { pass: p + 1, control: model.controls[*c].name.clone(), amount: *a, unit, scale }
            })
        })
        .collect();
    StageReport {
        name: st.name.clone(),
        solver: if st.sets.is_empty() { st.solver.kind().name().to_string() } else { "closed form".into() },
        status: r.status.name().to_string(),
        iterations: r.passes.iter().map(|p| p.report.iterations).sum(),
        passes: r.passes.len(),
        rank: rep.rank,
        data_rank: r.verdict().data_rank.min(rep.rank),
        unknowns: r.free.len(),
        residual_rms: if count > 0 { (chi2 / count as f64).sqrt() } else { 0.0 },
        rows: r.n_rows,
        params,
        unobservable,
        identifiable,
        groups,
        adjustments,
        gauge: rep.gauge_used,
        outside_bounds,
        message: rep.message.clone(),
        residual_sigma: rep.variance_factor.map(f64::sqrt),
        correlated,
        poorly_determined,
        near_initial,
        intervals: intervals_report(model, r),
        fit: FitReport::new(r.verdict()),
        sigma_with_priors: r.free.iter().any(|s| model.slots[*s].prior_sigma.is_some()) || !st.prior_from.is_empty(),
    }
}

fn intervals_report(model: &Model, r: &StageResult) -> Option<IntervalsReport> {
    let choice = r.intervals.as_ref()?;
    let crate::lang::model::StageSource::Intervals { set, .. } = &model.stages[r.stage].source else { return None };
    Some(IntervalsReport {
        set: model.intervals[*set].name.clone(),
        count: choice.count,
        threshold: choice.threshold,
        tried: choice
            .tried
            .iter()
            .map(|(threshold, intervals, cost)| ThresholdTried {
                threshold: *threshold,
                intervals: *intervals,
                cost: *cost,
            })
            .collect(),
    })
}

pub(crate) fn intervals_line(iv: &IntervalsReport) -> String {
    let mut out = match iv.threshold {
        Some(t) => format!(
            "intervals: {} of `{}`, detected at threshold {} x the initial variance\n",
            iv.count,
            iv.set,
            g(t, 4)
        ),
        None => format!("intervals: {} of `{}`\n", iv.count, iv.set),
    };
    if iv.tried.len() > 1 {
        let tried: Vec<String> = iv
            .tried
            .iter()
            .map(|t| {
                let th = t.threshold.map(|x| g(x, 4)).unwrap_or_else(|| "-".into());
                match t.cost {
                    Some(c) => format!("{th}: {} intervals, cost {}", t.intervals, g(c, 4)),
                    None => format!("{th}: {} intervals, not used", t.intervals),
                }
            })
            .collect();
        out.push_str(&format!("  thresholds tried: {}\n", tried.join("; ")));
    }
    out
}

/// The fit verdict in words: `fit: chi2 36.3 on 36 degrees of freedom,
/// p = 0.45`, the poor and accepted cases, or why there is no test.
pub(crate) fn fit_line(f: &FitReport) -> String {
    let Some(p) = f.p else {
        return format!("  fit not tested: {}\n", f.note.as_deref().unwrap_or(""));
    };
    let dof = if f.dof == 1 { "1 degree".to_string() } else { format!("{} degrees", f.dof) };
    let considered = f
        .chi2_considered
        .map(|c| format!(", {} with the considered parameters free within their uncertainty", g(c, 4)))
        .unwrap_or_default();
    let body = format!("chi2 {} on {dof} of freedom{considered}, p = {}", g(f.chi2, 4), g(p, 3));
    let mut out = match f.result.as_str() {
        "poor" => format!("  poor fit: {body}, below p_min = {}: the noise model rejects the fit\n", g(f.p_min, 3)),
        _ => format!("  fit: {body}{}\n", f.note.as_ref().map(|n| format!(" ({n})")).unwrap_or_default()),
    };
    if let Some(h) = &f.hint {
        out.push_str(&format!("  hint: {h}\n"));
    }
    out
}

fn render_stage(s: &StageReport) -> String {
    let mut out = format!("stage {} ({})\n", s.name, s.solver);
    let with_truth = s.params.iter().any(|p| p.truth_si.is_some());
    let sigma = if s.sigma_with_priors { "1-sigma with priors" } else { "1-sigma" };
    let mut header = vec!["parameter".to_string(), "estimate".into(), sigma.into(), "unit".into()];
    if with_truth {
        header.extend(["truth".to_string(), "error/sigma".into()]);
    }
    let rows: Vec<Vec<String>> = s
        .params
        .iter()
        .map(|p| {
            let mut r = vec![
                p.name.clone(),
                g(p.value, 7),
                p.sigma.map(|v| g(v, 3)).unwrap_or_else(|| "-".into()),
                p.unit.clone(),
            ];
            if with_truth {
                match (p.truth_si, p.truth) {
                    (Some(t), Some(t_disp)) => {
                        r.push(g(t_disp, 7));
                        r.push(match p.sigma_si {
                            Some(sg) if sg > 0.0 => format!("{:.2}", (p.value_si - t) / sg),
                            _ => "-".into(),
                        });
                    }
                    _ => r.extend(["-".to_string(), "-".into()]),
                }
            }
            r
        })
        .collect();
    out.push_str(&table(&header, &rows));
    if let Some(iv) = &s.intervals {
        out.push_str(&intervals_line(iv));
    }
    if s.solver == "closed form" {
        out.push_str(&format!("status {}, computed in closed form from {} intervals\n", s.status, s.rows));
        return out;
    }
    out.push_str(&format!(
        "status {}, {} iteration{}{}, rank {} of {}{}, residual RMS {} (whitened), {} rows\n",
        s.status,
        s.iterations,
        if s.iterations == 1 { "" } else { "s" },
        if s.passes > 1 { format!(" in {} passes", s.passes) } else { String::new() },
        s.rank,
        s.unknowns,
        if s.data_rank < s.rank {
            format!(" (the data alone determine {} of {}; priors fill the rest)", s.data_rank, s.unknowns)
        } else {
            String::new()
        },
        g(s.residual_rms, 4),
        s.rows
    ));
    out.push_str(&fit_line(&s.fit));
    if !s.poorly_determined.is_empty() {
        out.push_str(&format!(
            "  poorly determined (sigma over {}x what the data would give it alone):\n",
            g(POOR_INFLATION, 3)
        ));
        for p in &s.poorly_determined {
            let with = p
                .partner
                .as_ref()
                .map(|c| format!(", most correlated with {} ({:+.3})", c.b, c.rho))
                .unwrap_or_default();
            out.push_str(&format!("    {}: {}x{with}\n", p.name, g(p.inflation, 3)));
        }
    }
    if !s.near_initial.is_empty() {
        out.push_str(&format!(
            "  within {} sigma of their initial value (the data do not tell them from it): {}\n",
            g(NEAR_INITIAL, 3),
            s.near_initial.join(", ")
        ));
    }
    if !s.correlated.is_empty() {
        let pairs: Vec<String> = s.correlated.iter().map(|c| format!("{}~{} {:+.3}", c.a, c.b, c.rho)).collect();
        out.push_str(&format!("  correlations above 0.9: {}\n", pairs.join(", ")));
    }
    if let Some(s0) = s.residual_sigma {
        out.push_str(&format!(
            "  sigma auto: the 1-sigma column is scaled by the residual scatter, {} per value (SI)\n",
            g(s0, 4)
        ));
    }
    for grp in &s.groups {
        out.push_str(&format!(
            "  observation {}: RMS {} {} over {} values, chi2 {}\n",
            grp.name,
            g(grp.rms, 4),
            grp.unit,
            grp.count,
            g(grp.chi2, 4)
        ));
    }
    for a in &s.adjustments {
        out.push_str(&format!(
            "  after pass {}: adjusted {} by {} {}\n",
            a.pass,
            a.control,
            g(a.amount / a.scale, 6),
            a.unit
        ));
    }
    if !s.unobservable.is_empty() {
        let what = if s.gauge { "not observable (held by the gauge)" } else { "not observable" };
        out.push_str(&format!("  {what}:\n"));
        for u in &s.unobservable {
            out.push_str(&format!("    {}\n", u.text));
        }
        out.push_str("  what the data determine:\n");
        for u in &s.identifiable {
            out.push_str(&format!("    {}\n", u.text));
        }
    }
    if !s.outside_bounds.is_empty() {
        out.push_str(&format!(
            "  note: outside the declared bounds: {} (only `solve qp` enforces bounds)\n",
            s.outside_bounds.join(", ")
        ));
    }
    if let Some(m) = &s.message {
        out.push_str(&format!("  note: {m}\n"));
    }
    out
}

/// `calc analyze` output for one stage, with names and display units.
#[derive(Debug, Clone, Serialize)]
pub struct AnalysisReport {
    pub stage: String,
    pub rows: usize,
    pub observations: usize,
    pub rank: usize,
    pub unknowns: usize,
    /// Of the column-scaled whitened Jacobian.
    pub condition: f64,
    pub singular_values: Vec<f64>,
    pub total_time_s: f64,
    pub params: Vec<BoundReport>,
    pub unobservable: Vec<Unobservable>,
    pub correlated: Vec<Correlation>,
    /// Held parameters that could be freed.
    pub estimable_if_freed: Vec<String>,
    /// Held parameters that trade against the unknowns.
    pub held_unobservable: Vec<Unobservable>,
    /// Parameters the data depend on that the stage cannot see.
    pub blind: Vec<String>,
    /// The rank with the stage's declared priors (`rank` is the data's).
    pub rank_with_priors: usize,
    /// Stages whose `prior from` is in no bound here.
    pub priors_not_included: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BoundReport {
    pub name: String,
    /// Cramer-Rao bound in the display unit (`None`: not determined).
    pub crlb: Option<f64>,
    pub crlb_si: Option<f64>,
    pub unit: String,
    /// The bound with the stage's declared priors (equal to `crlb` for a
    /// stage without any).
    pub crlb_with_priors: Option<f64>,
    pub crlb_with_priors_si: Option<f64>,
}

impl AnalysisReport {
    pub fn new(model: &Model, a: &crate::study::analysis::StageAnalysis) -> AnalysisReport {
        let name = |s: usize| model.slots[s].name.clone();
        let show = |s: usize| &model.groups[model.slots[s].group].show;
        let names: Vec<String> = a.free.iter().map(|s| name(*s)).collect();
        let scales: Vec<f64> = a.free.iter().map(|s| show(*s).scale).collect();
        let held_unobservable = a
            .held
            .iter()
            .filter_map(|h| {
                let v = h.trades_with.as_ref()?;
                let mut n2 = names.clone();
                n2.push(name(h.slot));
                let mut s2 = scales.clone();
                s2.push(show(h.slot).scale);
                Some(combination(v, &s2, &n2))
            })
            .collect();
        AnalysisReport {
            stage: a.stage.clone(),
            rows: a.rows,
            observations: a.observations,
            rank: a.rank,
            unknowns: a.free.len(),
            condition: a.condition,
            singular_values: a.singular_values.clone(),
            total_time_s: a.total_time,
            params: a
                .free
                .iter()
                .zip(a.crlb.iter().zip(&a.crlb_with_priors))
                .map(|(s, (c, cp))| BoundReport {
                    name: name(*s),
                    crlb: c.map(|v| v / show(*s).scale),
                    crlb_si: *c,
                    unit: show(*s).text.clone(),
                    crlb_with_priors: cp.map(|v| v / show(*s).scale),
                    crlb_with_priors_si: *cp,
                })
                .collect(),
            unobservable: readable_basis(&a.unobservable, &scales)
                .iter()
                .map(|v| combination(v, &[], &names))
                .collect(),
            correlated: a
                .correlated
                .iter()
                .map(|(i, j, r)| Correlation { a: names[*i].clone(), b: names[*j].clone(), rho: *r })
                .collect(),
            estimable_if_freed: a.held.iter().filter(|h| h.estimable).map(|h| name(h.slot)).collect(),
            held_unobservable,
            blind: a.blind.iter().map(|s| name(*s)).collect(),
            rank_with_priors: a.rank_with_priors,
            priors_not_included: a.priors_from.clone(),
        }
    }

    /// Whether declared priors change anything: then both columns show.
    pub fn has_priors(&self) -> bool {
        self.rank_with_priors != self.rank || self.params.iter().any(|p| p.crlb != p.crlb_with_priors)
    }

    pub fn render(&self) -> String {
        let priors = self.has_priors();
        let with = if priors {
            format!(
                " from the data alone ({} of {} with priors: the data alone determine {} of {})",
                self.rank_with_priors, self.unknowns, self.rank, self.unknowns
            )
        } else {
            String::new()
        };
        let mut out = format!(
            "stage {}: rank {} of {}{with}, condition {} (column-scaled), {} observations in {} rows, {} s of data\n",
            self.stage,
            self.rank,
            self.unknowns,
            g(self.condition, 4),
            self.observations,
            self.rows,
            g(self.total_time_s, 6)
        );
        let bound = |c: Option<f64>| c.map(|v| g(v, 3)).unwrap_or_else(|| "unobservable".into());
        let mut header = vec!["parameter".to_string(), "CRLB".into()];
        if priors {
            header = vec!["parameter".to_string(), "CRLB data alone".into(), "with priors".into()];
        }
        header.push("unit".into());
        let rows: Vec<Vec<String>> = self
            .params
            .iter()
            .map(|p| {
                let mut r = vec![p.name.clone(), bound(p.crlb)];
                if priors {
                    r.push(bound(p.crlb_with_priors));
                }
                r.push(p.unit.clone());
                r
            })
            .collect();
        out.push_str(&table(&header, &rows));
        if !self.priors_not_included.is_empty() {
            out.push_str(&format!(
                "  the prior from {} is in no bound here (it needs that run: `calc run` and `calc mc` include it)\n",
                self.priors_not_included.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ")
            ));
        }
        let sv: Vec<String> = self.singular_values.iter().map(|s| g(*s, 3)).collect();
        out.push_str(&format!("  singular values: {}\n", sv.join(" ")));
        if !self.unobservable.is_empty() {
            out.push_str("  cannot determine:\n");
            for u in &self.unobservable {
                out.push_str(&format!("    {}\n", u.text));
            }
        }
        for c in &self.correlated {
            out.push_str(&format!("  {} and {} correlate at {:.3}\n", c.a, c.b, c.rho));
        }
        if !self.held_unobservable.is_empty() {
            out.push_str("  held fixed, and could not be estimated here (it trades along):\n");
            for u in &self.held_unobservable {
                out.push_str(&format!("    {}\n", u.text));
            }
        }
        if !self.estimable_if_freed.is_empty() {
            out.push_str(&format!("  held fixed, but estimable: {}\n", self.estimable_if_freed.join(", ")));
        }
        if !self.blind.is_empty() {
            out.push_str(&format!(
                "  blind to (the data depend on them, the observations do not): {}\n",
                self.blind.join(", ")
            ));
        }
        out
    }
}

/// `calc mc`'s text: one row per parameter (bias, scatter, mean sigma,
/// efficiency against the bound) and the trial count.
pub fn render_mc(mc: &McReport) -> String {
    let mut out = format!(
        "{} trials{}\n",
        mc.trials,
        if mc.failed > 0 { format!(", {} failed", mc.failed) } else { String::new() }
    );
    if mc.poor_fit > 0 {
        out = format!("{}, {} stopped at a poor fit (left out)\n", out.trim_end(), mc.poor_fit);
    }
    let header: Vec<String> =
        ["stage", "parameter", "unit", "bias", "RMS error", "mean sigma", "CRLB", "efficiency", "about target"]
            .iter()
            .map(|s| s.to_string())
            .collect();
    let d = |v: Option<f64>, s: f64| v.map(|x| g(x / s, 3)).unwrap_or_else(|| "-".into());
    let rows: Vec<Vec<String>> = mc
        .params
        .iter()
        .map(|p| {
            vec![
                p.stage.clone(),
                p.name.clone(),
                p.unit.clone(),
                d(p.bias, p.scale),
                d(p.rms, p.scale),
                g(p.mean_sigma / p.scale, 3),
                d(p.crlb, p.scale),
                p.efficiency.map(|e| format!("{e:.3}")).unwrap_or_else(|| "-".into()),
                p.efficiency_about_target
                    .map(|e| {
                        let mark = if p.target_kind == TargetKind::GivenEarlier { " *" } else { "" };
                        format!("{e:.3}{mark}")
                    })
                    .unwrap_or_else(|| "-".into()),
            ]
        })
        .collect();
    out.push_str(&table(&header, &rows));
    if mc.params.iter().any(|p| p.target_kind == TargetKind::GivenEarlier) {
        out.push_str(
            "* about each trial's own target: the stage run again without noise on that trial's earlier \
             estimates,\n  against the stage's covariance before `consider`\n",
        );
    }
    for c in &mc.consistency {
        out.push_str(&format!(
            "stage {}: NEES {} on average over {} trials of {} estimates (chi2 {} on {} dof, p = {}: {})\n",
            c.stage,
            g(c.mean, 4),
            c.trials,
            c.parameters,
            g(c.chi2, 5),
            c.dof,
            g(c.p, 2),
            if c.p >= 0.05 {
                "the covariance holds"
            } else if c.mean > c.parameters as f64 {
                "the errors exceed the covariance"
            } else {
                "the covariance is pessimistic"
            }
        ));
    }
    out
}
