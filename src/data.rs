//! The rows a stage sees: one per schedule position, or one per time
//! sample, with control values, the time and measured channel values.

use crate::diagnostic::Diagnostic;
use crate::ir::{Expr, Input, OwnedEnv};
use crate::model::{Model, Stage, StageSource};
use crate::tape::Tape;

/// Materialised rows of one stage.
#[derive(Debug, Clone, Default)]
pub struct Rows {
    /// Position label, or the time for time series.
    pub labels: Vec<String>,
    /// Control values per row, indexed by control (NaN where unset).
    pub controls: Vec<Vec<f64>>,
    pub time: Vec<f64>,
    /// Measured values per row: every channel's components, flattened in
    /// channel order (see [`ChannelLayout`]).
    pub data: Vec<Vec<f64>>,
    /// Dwell time of each row, seconds (NaN for time samples).
    pub dwell: Vec<f64>,
}

impl Rows {
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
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

/// Times of a time-series stage's samples, or `None` for other stages.
pub fn sample_times(stage: &Stage) -> Option<impl Iterator<Item = f64>> {
    match stage.source {
        StageSource::Time { start, end, step } => {
            let n = ((end - start) / step + 1e-9).floor() as u64 + 1;
            Some((0..n).map(move |k| start + k as f64 * step))
        }
        _ => None,
    }
}

/// Prints a time for row labels: `6h`, `90s`, `1.5s`.
pub fn fmt_time(t: f64) -> String {
    if t != 0.0 && (t / 3600.0).fract() == 0.0 { format!("t={}h", t / 3600.0) } else { format!("t={t}s") }
}

/// The rows of a stage with noise-free measurements simulated at `point`
/// (one value per parameter slot). For time series, `times` selects the
/// samples (all of them if `None`).
pub fn noise_free_rows(model: &Model, stage: &Stage, point: &[f64], times: Option<&[f64]>) -> Result<Rows, Diagnostic> {
    let nc = model.controls.len();
    let mut rows = Rows::default();
    match &stage.source {
        StageSource::Schedule { schedule, dwell } => {
            let sched = &model.schedules[*schedule];
            for r in &sched.rows {
                let mut ctl = vec![f64::NAN; nc];
                for (k, c) in sched.columns.iter().enumerate() {
                    ctl[*c] = r.values[k];
                }
                rows.labels.push(r.label.clone());
                rows.controls.push(ctl);
                rows.time.push(0.0);
                rows.dwell.push(dwell.or(r.dwell).unwrap_or(f64::NAN));
            }
        }
        StageSource::Time { .. } => {
            let ts: Vec<f64> = match times {
                Some(t) => t.to_vec(),
                None => sample_times(stage).map(|i| i.collect()).unwrap_or_default(),
            };
            for t in ts {
                rows.labels.push(fmt_time(t));
                rows.controls.push(vec![f64::NAN; nc]);
                rows.time.push(t);
                rows.dwell.push(f64::NAN);
            }
        }
        StageSource::Estimates => {
            rows.labels.push("estimates".into());
            rows.controls.push(vec![f64::NAN; nc]);
            rows.time.push(0.0);
            rows.dwell.push(f64::NAN);
        }
    }
    simulate_channels(model, stage, point, &mut rows)?;
    Ok(rows)
}

/// Fills `rows.data` with the channels' models evaluated at `point`.
pub fn simulate_channels(model: &Model, stage: &Stage, point: &[f64], rows: &mut Rows) -> Result<(), Diagnostic> {
    let layout = ChannelLayout::new(model);
    let env = stage_env(model, stage);
    let exprs: Vec<Expr> = stage.channels.iter().map(|c| stage_expr(stage, &model.channels[*c].model)).collect();
    let refs: Vec<&Expr> = exprs.iter().collect();
    let known = |i: Input| match i {
        Input::Param(s) => point.get(s).copied(),
        _ => None,
    };
    let tape = Tape::compile(env.env(), &refs, &known)?;
    let mut regs = Vec::new();
    let mut inputs = vec![0.0; tape.inputs.len()];
    let mut out = vec![0.0; tape.n_outputs()];
    rows.data.clear();
    for r in 0..rows.len() {
        for (k, i) in tape.inputs.iter().enumerate() {
            inputs[k] = match *i {
                Input::Control(c) => rows.controls[r][c],
                Input::Time => rows.time[r],
                _ => f64::NAN,
            };
        }
        tape.eval_f64(&inputs, &mut regs, &mut out);
        let mut d = vec![f64::NAN; layout.width];
        let mut k = 0;
        for c in &stage.channels {
            let n = model.channels[*c].len();
            d[layout.offsets[*c]..layout.offsets[*c] + n].copy_from_slice(&out[k..k + n]);
            k += n;
        }
        rows.data.push(d);
    }
    Ok(())
}
