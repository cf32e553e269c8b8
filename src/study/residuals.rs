//! A stage's residuals after a run, row by row: what `calc plot` draws.
//!
//! For the rows a stage saw in its last pass (kept with
//! [`Options::keep_rows`](crate::engine::pipeline::Options)), at the values the
//! stage ended with: every residual component raw (model minus data, or
//! `A - B`, in SI), its standard deviation, and, where the comparison has a
//! measured side, that side and the fitted one.
//!
//! The standard deviation is the one [`crate::engine::problem`] weights the
//! residual by: the declared `sigma`, or the data noise (and the
//! covariance of earlier estimates the observation reads) propagated
//! through the observation by its derived data-Jacobian. Only the diagonal
//! is kept: components that share data are correlated, which a plot of one
//! component at a time cannot show.
//!
//! The measured side of `observe N` is the channel's data and the fitted
//! side its model; of `observe A ~ B`, the side that reads data (or
//! earlier estimates) while the other does not. When both sides read data,
//! or the observation is not a difference, there is none.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::units::Unit;
use crate::engine::data::{ChannelLayout, Row, RowSource, stage_env, stage_expr};
use crate::engine::pipeline::RunResult;
use crate::engine::problem::{estimate_covariance, induced_covariance};
use crate::engine::tape::Tape;
use crate::engine::tape::jac::{Plan, Workspace};
use crate::lang::ir::{BinOp, Env, Expr, Input, Slot};
use crate::lang::model::Model;

/// One residual component of a row.
#[derive(Debug, Clone)]
pub struct Component {
    /// `N[x]`, `z`, `obs[2]` (as `calc jacobian` names rows).
    pub name: String,
    /// The observation it belongs to.
    pub observation: String,
    /// SI unit of the residual, the measured and the fitted value.
    pub unit: String,
    /// The unit to show it in: the channel's `show` unit for `observe N`,
    /// the SI unit otherwise.
    pub show: Unit,
    /// Which side of the difference is measured, when one is: the
    /// observation has a measured and a fitted side.
    pub sides: Option<Sides>,
}

/// How a residual is formed from its measured and fitted sides.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sides {
    /// `observe N`, or `observe MODEL ~ DATA`: fitted minus measured.
    ModelMinusData,
    /// `observe DATA ~ MODEL`: measured minus fitted.
    DataMinusModel,
}

impl Component {
    pub fn has_fit(&self) -> bool {
        self.sides.is_some()
    }
}

/// The residuals of one stage's rows, row-major (rows by components).
#[derive(Debug, Clone)]
pub struct ResidualTable {
    pub stage: usize,
    /// The pass the rows come from (0-based; the last one).
    pub pass: usize,
    /// The stage is a time series (else its rows are positions, or one row
    /// of earlier estimates).
    pub time_series: bool,
    pub components: Vec<Component>,
    /// Row labels (`3`, `t=6h`).
    pub labels: Vec<String>,
    /// Row times, s (0 for schedule rows).
    pub times: Vec<f64>,
    /// Model minus data, or `A - B`, SI.
    pub residuals: Vec<f64>,
    /// Standard deviation of each residual, SI; NaN where it has none.
    pub sigmas: Vec<f64>,
    /// The measured side, SI; NaN where the observation has none.
    pub measured: Vec<f64>,
    /// The fitted side, SI; NaN where the observation has none.
    pub fitted: Vec<f64>,
}

impl ResidualTable {
    pub fn n_rows(&self) -> usize {
        self.labels.len()
    }

    pub fn n_components(&self) -> usize {
        self.components.len()
    }

    fn at(&self, v: &[f64], row: usize, comp: usize) -> f64 {
        v[row * self.components.len() + comp]
    }

    pub fn residual(&self, row: usize, comp: usize) -> f64 {
        self.at(&self.residuals, row, comp)
    }

    pub fn sigma(&self, row: usize, comp: usize) -> f64 {
        self.at(&self.sigmas, row, comp)
    }

    pub fn measured(&self, row: usize, comp: usize) -> f64 {
        self.at(&self.measured, row, comp)
    }

    pub fn fitted(&self, row: usize, comp: usize) -> f64 {
        self.at(&self.fitted, row, comp)
    }
}

/// Rows evaluated together by the Jacobian plan.
const BATCH: usize = 32;

/// The residuals of stage `stage` in `run` (which must have kept its
/// rows), at the values the stage ended with.
pub fn stage_residuals(model: &Model, run: &RunResult, stage: usize) -> Result<ResidualTable, Diagnostic> {
    let ev = Evaluator::new(model, run, stage)?;
    let st = &model.stages[stage];
    let rows = ev
        .sr
        .passes
        .last()
        .and_then(|p| p.rows.as_ref())
        .ok_or_else(|| Diagnostic::bug(format!("the rows of stage `{}` were not kept", st.name)))?;
    let mut t = ev.table();
    ev.extend(&mut t, &rows.rows, &rows.labels, 0);
    Ok(t)
}

/// Rows evaluated and handed over at a time by [`stream_residuals`].
pub const CHUNK: usize = 4096;

/// The residuals of stage `stage` in `run` over `rows` (the rows of its
/// last pass, made again: [`crate::engine::replay`]), [`CHUNK`] rows at a
/// time: `each` gets a table of the next rows, which is then emptied, so
/// that no more than a chunk is held whatever the number of rows.
pub fn stream_residuals(
    model: &Model,
    run: &RunResult,
    stage: usize,
    rows: &mut dyn RowSource,
    each: &mut dyn FnMut(&ResidualTable),
) -> Result<(), Diagnostic> {
    let ev = Evaluator::new(model, run, stage)?;
    let mut t = ev.table();
    let n = rows.len();
    let mut batch: Vec<Row> = Vec::new();
    let mut labels: Vec<String> = Vec::new();
    let mut first = 0;
    while first < n {
        let m = CHUNK.min(n - first);
        batch.resize_with(m, Row::default);
        labels.clear();
        for (k, row) in batch.iter_mut().enumerate() {
            rows.fill(first + k, row);
            labels.push(rows.label(first + k));
        }
        ev.extend(&mut t, &batch, &labels, first);
        each(&t);
        t.clear_rows();
        first += m;
    }
    Ok(())
}

impl ResidualTable {
    /// Drops the rows, keeping the components.
    fn clear_rows(&mut self) {
        self.labels.clear();
        self.times.clear();
        self.residuals.clear();
        self.sigmas.clear();
        self.measured.clear();
        self.fitted.clear();
    }
}

/// A stage's residual outputs compiled at its final values, ready to
/// evaluate rows.
struct Evaluator<'r> {
    sr: &'r crate::engine::pipeline::StageResult,
    earlier: &'r [crate::engine::pipeline::StageResult],
    stage: usize,
    pass: usize,
    time_series: bool,
    components: Vec<Component>,
    /// (observation, component within it) of each residual component.
    comp_obs: Vec<(usize, usize)>,
    tape: Tape,
    plan: Plan,
    start: Vec<usize>,
    sigma_at: Vec<Option<usize>>,
    sides_at: Vec<Option<usize>>,
    layout: ChannelLayout,
    data_idx: Vec<usize>,
    est_cov: Vec<f64>,
    ncols: usize,
    scale: f64,
}

impl<'r> Evaluator<'r> {
    fn new(model: &Model, run: &'r RunResult, stage: usize) -> Result<Evaluator<'r>, Diagnostic> {
        let st = model.stages.get(stage).ok_or_else(|| Diagnostic::bug("stage_residuals: no such stage"))?;
        let pos = run
            .stages
            .iter()
            .position(|r| r.stage == stage)
            .ok_or_else(|| Diagnostic::error(Kind::Stage, format!("stage `{}` was not run", st.name)))?;
        let sr = &run.stages[pos];
        let earlier = &run.stages[..pos];
        let pass = sr.passes.len().saturating_sub(1);
        let values = &sr.values;
        // `sigma auto`: the unit weights scaled by the scatter the fit found.
        let scale = sr.passes.last().and_then(|p| p.report.variance_factor).map_or(1.0, f64::sqrt);
        let owned = stage_env(model, st);
        let env = owned.env();

        // Outputs: the residuals, then the declared sigmas, then the measured
        // and fitted sides.
        let residual: Vec<Expr> = st.observations.iter().map(|o| stage_expr(st, &o.residual)).collect();
        let mut exprs = residual.clone();
        let mut sigma_at = vec![None; residual.len()];
        for (k, o) in st.observations.iter().enumerate() {
            if let Some(s) = &o.sigma {
                sigma_at[k] = Some(exprs.len());
                exprs.push(stage_expr(st, s));
            }
        }
        let mut sides_at = vec![None; residual.len()];
        let mut form = vec![None; residual.len()];
        for (k, e) in residual.iter().enumerate() {
            if let Some((m, f, sides)) = measured_side(e, env) {
                sides_at[k] = Some(exprs.len());
                form[k] = Some(sides);
                exprs.push(m.clone());
                exprs.push(f.clone());
            }
        }
        let refs: Vec<&Expr> = exprs.iter().collect();
        let known = |i: Input| match i {
            Input::Param(s) => values.get(s).copied(),
            _ => None,
        };
        let tape = Tape::compile(env, &refs, &known)?;
        let start: Vec<usize> =
            tape.output_lens.iter().scan(0, |acc, l| Some(std::mem::replace(acc, *acc + l))).collect();
        // A side whose length differs from the residual's (a bare zero) is not
        // drawn.
        for (k, o) in st.observations.iter().enumerate() {
            if let Some(i) = sides_at[k]
                && (tape.output_lens[i] != o.len || tape.output_lens[i + 1] != o.len)
            {
                sides_at[k] = None;
            }
        }

        let names = crate::engine::jacobian::component_names(model, st);
        let mut components = Vec::new();
        let mut comp_obs = Vec::new();
        for (k, o) in st.observations.iter().enumerate() {
            let show = match o.channel {
                Some(c) if model.channels[c].show.dim == o.dim => model.channels[c].show.clone(),
                _ => Unit::si(o.dim),
            };
            for a in 0..o.len {
                components.push(Component {
                    name: names.get(comp_obs.len()).cloned().unwrap_or_else(|| o.name.clone()),
                    observation: o.name.clone(),
                    unit: format!("{:#}", o.dim),
                    show: show.clone(),
                    sides: if sides_at[k].is_some() { form[k] } else { None },
                });
                comp_obs.push((k, a));
            }
        }

        // Jacobian columns: the data, then the earlier estimates.
        let layout = ChannelLayout::new(model);
        let data_in: Vec<Input> = tape.inputs.iter().copied().filter(|i| matches!(i, Input::Channel(..))).collect();
        let data_idx: Vec<usize> = data_in
            .iter()
            .map(|i| match i {
                Input::Channel(c, k) => layout.offsets[*c] + k,
                _ => 0,
            })
            .collect();
        let est_in: Vec<(usize, Slot)> = tape
            .inputs
            .iter()
            .filter_map(|i| if let Input::Estimate(s, x) = i { Some((*s, *x)) } else { None })
            .collect();
        let mut cols = data_in.clone();
        cols.extend(est_in.iter().map(|(s, x)| Input::Estimate(*s, *x)));
        let plan = Plan::new(&tape, &cols);
        let ncols = data_in.len() + est_in.len();
        // Covariance among the estimate inputs (stages are independent), from
        // the stages the problem weights them by.
        let weighted: Vec<(usize, Vec<Slot>, Vec<f64>)> = earlier
            .iter()
            .filter(|r| !st.prior_from.contains(&r.stage))
            .filter_map(|r| r.covariance.as_ref().map(|c| (r.stage, r.free.clone(), c.as_slice().to_vec())))
            .collect();
        let est_cov = estimate_covariance(&est_in, &weighted);
        Ok(Evaluator {
            sr,
            earlier,
            stage,
            pass,
            time_series: st.source.is_time(),
            components,
            comp_obs,
            tape,
            plan,
            start,
            sigma_at,
            sides_at,
            layout,
            data_idx,
            est_cov,
            ncols,
            scale,
        })
    }

    /// A table of the stage's components and no rows.
    fn table(&self) -> ResidualTable {
        ResidualTable {
            stage: self.stage,
            pass: self.pass,
            time_series: self.time_series,
            components: self.components.clone(),
            labels: Vec::new(),
            times: Vec::new(),
            residuals: Vec::new(),
            sigmas: Vec::new(),
            measured: Vec::new(),
            fitted: Vec::new(),
        }
    }

    /// Appends the residuals of `rows` (rows `first..` of the pass) to `t`.
    fn extend(&self, t: &mut ResidualTable, rows: &[Row], labels: &[String], first: usize) {
        let (tape, ncols) = (&self.tape, self.ncols);
        let values = &self.sr.values;
        let earlier = self.earlier;
        let estimate = |s: usize, x: Slot| -> f64 {
            earlier.iter().find(|r| r.stage == s).map(|r| r.values[x]).unwrap_or(values[x])
        };
        let aggs = self.sr.passes.last().and_then(|p| p.aggregates.as_ref());
        let nc = self.components.len();
        let n = rows.len();
        t.labels.extend_from_slice(labels);
        t.times.extend(rows.iter().map(|r| r.time));
        t.residuals.reserve(n * nc);
        t.sigmas.reserve(n * nc);
        t.measured.reserve(n * nc);
        t.fitted.reserve(n * nc);
        let n_out = tape.n_outputs();
        let mut ws = Workspace::default();
        let mut inputs = Vec::new();
        let mut out = Vec::new();
        let mut jac = Vec::new();
        let mut at0 = 0;
        while at0 < n {
            let m = BATCH.min(n - at0);
            let batch = &rows[at0..at0 + m];
            inputs.clear();
            for (k, row) in batch.iter().enumerate() {
                let aggregate = |a: usize, j: usize| aggs.map_or(f64::NAN, |v| v.get(a, first + at0 + k, j));
                fill_inputs(tape, &self.layout, row, &estimate, &aggregate, &mut inputs);
            }
            out.resize(m * n_out, 0.0);
            jac.resize(m * n_out * ncols, 0.0);
            self.plan.eval_batch(&mut ws, &inputs, m, &mut out, &mut jac);
            for (k, row) in batch.iter().enumerate() {
                let out = &out[k * n_out..(k + 1) * n_out];
                let jac = &jac[k * n_out * ncols..(k + 1) * n_out * ncols];
                for (o, a) in self.comp_obs.iter().copied() {
                    let at = self.start[o] + a;
                    t.residuals.push(out[at]);
                    let sigma = match self.sigma_at[o] {
                        Some(i) => {
                            let one = tape.output_lens[i] == 1;
                            out[self.start[i] + if one { 0 } else { a }].abs()
                        }
                        None => {
                            let jr = &jac[at * ncols..(at + 1) * ncols];
                            induced_covariance(jr, jr, &self.data_idx, &row.sigma, &self.est_cov).sqrt()
                        }
                    };
                    t.sigmas.push(sigma * self.scale);
                    match self.sides_at[o] {
                        Some(i) => {
                            t.measured.push(out[self.start[i] + a]);
                            t.fitted.push(out[self.start[i + 1] + a]);
                        }
                        None => {
                            t.measured.push(f64::NAN);
                            t.fitted.push(f64::NAN);
                        }
                    }
                }
            }
            at0 += m;
        }
    }
}

/// The measured and the fitted side of a residual `A - B`: the side that
/// reads data (or earlier estimates) while the other does not.
fn measured_side<'e>(residual: &'e Expr, env: Env) -> Option<(&'e Expr, &'e Expr, Sides)> {
    let Expr::Binary(BinOp::Sub, a, b) = residual else { return None };
    let reads = |e: &Expr| {
        let mut r = false;
        e.visit_inputs(env, &mut |i| r |= matches!(i, Input::Channel(..) | Input::Estimate(..)));
        r
    };
    match (reads(a), reads(b)) {
        (true, false) => Some((a, b, Sides::DataMinusModel)),
        (false, true) => Some((b, a, Sides::ModelMinusData)),
        _ => None,
    }
}

fn fill_inputs(
    tape: &Tape,
    layout: &ChannelLayout,
    row: &Row,
    estimate: &dyn Fn(usize, Slot) -> f64,
    aggregate: &dyn Fn(usize, usize) -> f64,
    buf: &mut Vec<f64>,
) {
    for i in &tape.inputs {
        buf.push(match *i {
            Input::Param(_) | Input::Sigma(_) => f64::NAN,
            Input::Aggregate(a, k) => aggregate(a, k),
            Input::Control(c) => row.controls.get(c).copied().unwrap_or(f64::NAN),
            Input::Channel(c, k) => row.data.get(layout.offsets[c] + k).copied().unwrap_or(f64::NAN),
            Input::Time => row.time,
            Input::Estimate(s, x) => estimate(s, x),
        });
    }
}
