//! A stage's residuals and their derived Jacobian, row by row.

use crate::base::diagnostic::Diagnostic;
use crate::engine::data::{ChannelLayout, Row, RowSource, Table, stage_env, stage_expr};
use crate::engine::tape::Tape;
use crate::engine::tape::jac::{Plan, Workspace};
use crate::lang::ir::{Expr, Input, Slot};
use crate::lang::model::{Model, Stage};
use serde::Serialize;

/// The compiled residual of one stage: every observation's components, for
/// one data row, as a function of the free parameters.
#[derive(Debug, Clone)]
pub struct StageResiduals {
    pub tape: Tape,
    pub plan: Plan,
    /// Column order of the Jacobian.
    pub free: Vec<Slot>,
    /// Name of each residual component of a row.
    pub components: Vec<String>,
    layout: ChannelLayout,
}

impl StageResiduals {
    /// Compiles the residuals of `stage` with `free` as the unknowns; every
    /// other parameter is held at its value in `point`.
    pub fn new(model: &Model, stage: &Stage, free: &[Slot], point: &[f64]) -> Result<StageResiduals, Diagnostic> {
        let env = stage_env(model, stage);
        let exprs: Vec<Expr> = stage.observations.iter().map(|o| stage_expr(stage, &o.residual)).collect();
        let refs: Vec<&Expr> = exprs.iter().collect();
        let known = |i: Input| match i {
            Input::Param(s) if !free.contains(&s) => point.get(s).copied(),
            _ => None,
        };
        let tape = Tape::compile(env.env(), &refs, &known)?;
        let cols: Vec<Input> = free.iter().map(|s| Input::Param(*s)).collect();
        let plan = Plan::new(&tape, &cols);
        let components = component_names(model, stage);
        Ok(StageResiduals { tape, plan, free: free.to_vec(), components, layout: ChannelLayout::new(model) })
    }

    /// Fills the tape's inputs for one row.
    pub fn inputs(&self, row: &Row, point: &[f64], estimates: &dyn Fn(usize, Slot) -> f64, buf: &mut Vec<f64>) {
        buf.clear();
        for i in &self.tape.inputs {
            buf.push(match *i {
                Input::Param(s) => point[s],
                Input::Control(c) => row.controls[c],
                Input::Channel(c, k) => row.data[self.layout.offsets[c] + k],
                Input::Time => row.time,
                Input::Estimate(st, s) => estimates(st, s),
                Input::Sigma(_) | Input::Aggregate(..) => f64::NAN,
            });
        }
    }
}

/// The name of each residual component of a stage's row, in order: the
/// channel's components for `observe N` (`N[x]`), else the observation's
/// name (`z`), indexed from 1 for a vector (`obs[2]`).
pub fn component_names(model: &Model, stage: &Stage) -> Vec<String> {
    let mut components = Vec::new();
    for o in &stage.observations {
        match o.channel {
            Some(c) => {
                let ch = &model.channels[c];
                components.extend((0..ch.len()).map(|k| ch.component_name(k)));
            }
            None if o.len == 1 => components.push(o.name.clone()),
            None => components.extend((1..=o.len).map(|k| format!("{}[{k}]", o.name))),
        }
    }
    components
}

/// A Jacobian with labelled rows and columns (what `calc jacobian` prints).
#[derive(Debug, Clone, Serialize)]
pub struct JacobianTable {
    pub stage: String,
    pub rows: Vec<String>,
    pub columns: Vec<String>,
    /// SI unit of each column's parameter.
    pub column_units: Vec<String>,
    /// SI unit of each row's residual.
    pub row_units: Vec<String>,
    pub residuals: Vec<f64>,
    /// Row-major, rows by columns, SI per SI.
    pub values: Vec<f64>,
}

impl JacobianTable {
    pub fn n_rows(&self) -> usize {
        self.rows.len()
    }

    pub fn n_cols(&self) -> usize {
        self.columns.len()
    }

    pub fn get(&self, r: usize, c: usize) -> f64 {
        self.values[r * self.columns.len() + c]
    }

    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
}

/// The parameter values a stage works at: `point` with the stage's
/// declared fixed values applied.
pub fn stage_point(stage: &Stage, point: &[f64]) -> Vec<f64> {
    let mut p = point.to_vec();
    for (s, v) in &stage.fixes {
        if let Some(v) = v {
            p[*s] = *v;
        }
    }
    p
}

/// The derived Jacobian of a stage's residuals over `rows`, with respect to
/// `free` (the stage's estimated parameters if `None`), at `point`.
pub fn stage_jacobian(
    model: &Model,
    stage_idx: usize,
    point: &[f64],
    free: Option<&[Slot]>,
    rows: &Table,
) -> Result<JacobianTable, Diagnostic> {
    let stage = &model.stages[stage_idx];
    let point = stage_point(stage, point);
    let free: Vec<Slot> = free.map(|f| f.to_vec()).unwrap_or_else(|| stage.estimate.clone());
    let sr = StageResiduals::new(model, stage, &free, &point)?;
    let n_out = sr.plan.n_outputs();
    let nf = free.len();
    let mut ws = Workspace::default();
    let mut inputs = Vec::new();
    let mut out = vec![0.0; n_out];
    let mut jac = vec![0.0; n_out * nf];
    let mut table = JacobianTable {
        stage: stage.name.clone(),
        rows: Vec::new(),
        columns: free.iter().map(|s| model.slots[*s].name.clone()).collect(),
        column_units: free.iter().map(|s| format!("{:#}", model.groups[model.slots[*s].group].dim)).collect(),
        row_units: Vec::new(),
        residuals: Vec::new(),
        values: Vec::new(),
    };
    let units: Vec<String> =
        stage.observations.iter().flat_map(|o| std::iter::repeat_n(format!("{:#}", o.dim), o.len)).collect();
    let estimates = |_: usize, s: Slot| point[s];
    for r in 0..rows.len() {
        sr.inputs(&rows.rows[r], &point, &estimates, &mut inputs);
        sr.plan.eval(&mut ws, &inputs, &mut out, &mut jac);
        for (k, c) in sr.components.iter().enumerate() {
            table.rows.push(format!("{} {c}", rows.label(r)));
            table.row_units.push(units.get(k).cloned().unwrap_or_default());
        }
        table.residuals.extend_from_slice(&out);
        table.values.extend_from_slice(&jac);
    }
    Ok(table)
}
