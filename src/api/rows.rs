//! A stage's measurements built row by row with the column names of its
//! data file (`calc simulate` writes them): control names, channel
//! components such as `f[x]`, and `sigma f[x]`. Values are SI. Rows mean
//! what the same data file would mean: controls a row leaves out come from
//! the schedule position of its label, sigmas it leaves out from the
//! channel's declared noise averaged over the dwell.

use super::Error;
use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::suggest::closest;
use crate::engine::data::{ChannelLayout, Row, Table, effective_noise, fmt_time};
use crate::lang::model::{Model, StageSource};

/// What a named column fills.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Col {
    Control(usize),
    Value(usize),
    Sigma(usize),
}

/// One position of a stage's schedule: its label and control values.
#[derive(Debug, Clone, PartialEq)]
pub struct Position {
    /// The row's label, as `push` takes it.
    pub label: String,
    /// The control values (SI), in the order of [`Position::names`].
    pub values: Vec<f64>,
    /// The schedule's control names.
    pub names: Vec<String>,
    dwell: Option<f64>,
}

impl Position {
    /// The value (SI) of control `name` at this position.
    pub fn control(&self, name: &str) -> Option<f64> {
        self.names.iter().position(|n| n == name).map(|k| self.values[k])
    }
}

/// The measurements of one stage, by column name: the columns of its data
/// file (control names, channel components such as `f[x]`, `sigma f[x]`),
/// values in SI. A row means what the same data-file line means: controls
/// it leaves out come from the schedule row of its label, sigmas from the
/// channel's declared noise averaged over the dwell. See [`crate::api`]
/// for an example.
#[derive(Debug, Clone)]
pub struct Rows {
    stage: usize,
    stage_name: String,
    n_controls: usize,
    width: usize,
    columns: Vec<(String, Col)>,
    /// Names of the value columns every row must give.
    required: Vec<String>,
    /// Schedule positions and their columns (schedule stages).
    positions: Vec<Position>,
    schedule_columns: Vec<usize>,
    stage_dwell: Option<f64>,
    /// Time-series stages: the sample step, which is each row's dwell.
    step: Option<f64>,
    /// Declared noise of each component: (sigma of one sample, rate).
    noise: Vec<Option<(f64, f64)>>,
    unknowns: usize,
    passes: Vec<Table>,
}

impl Rows {
    /// Empty rows for stage `stage` of `model`, which must run on a
    /// schedule or a time series (the stages a data file can feed).
    pub fn new(model: &Model, stage: &str) -> Result<Rows, Error> {
        let si = model
            .stage(stage)
            .ok_or_else(|| Error::unknown("stage", stage, model.stages.iter().map(|s| s.name.as_str())))?;
        let st = &model.stages[si];
        let layout = ChannelLayout::new(model);
        let mut columns = Vec::new();
        let (mut positions, mut schedule_columns, mut stage_dwell, mut step) = (Vec::new(), Vec::new(), None, None);
        match &st.source {
            StageSource::Schedule { schedule, dwell } => {
                let s = &model.schedules[*schedule];
                schedule_columns = s.columns.clone();
                stage_dwell = *dwell;
                positions = s
                    .rows
                    .iter()
                    .map(|r| Position {
                        label: r.label.clone(),
                        values: r.values.clone(),
                        names: s.columns.iter().map(|c| model.controls[*c].name.clone()).collect(),
                        dwell: r.dwell,
                    })
                    .collect();
                for c in &s.columns {
                    columns.push((model.controls[*c].name.clone(), Col::Control(*c)));
                }
            }
            StageSource::Time { step: dt, .. } => step = Some(*dt),
            _ => {
                return Err(Error::unlocated(vec![Diagnostic::error(
                    Kind::Data,
                    format!("stage `{stage}` does not read rows of data (it runs on a recording or on estimates)"),
                )]));
            }
        }
        let mut required = Vec::new();
        for c in &st.channels {
            let ch = &model.channels[*c];
            for k in 0..ch.len() {
                let name = ch.component_name(k);
                columns.push((name.clone(), Col::Value(layout.offsets[*c] + k)));
                columns.push((format!("sigma {name}"), Col::Sigma(layout.offsets[*c] + k)));
                required.push(name);
            }
        }
        let mut noise = vec![None; layout.width];
        for (c, ch) in model.channels.iter().enumerate() {
            if let Some(n) = effective_noise(model, st, c) {
                for k in 0..ch.len() {
                    noise[layout.offsets[c] + k] = Some((n.sigma, n.rate));
                }
            }
        }
        Ok(Rows {
            stage: si,
            stage_name: st.name.clone(),
            n_controls: model.controls.len(),
            width: layout.width,
            columns,
            required,
            positions,
            schedule_columns,
            stage_dwell,
            step,
            noise,
            unknowns: st.estimate.len(),
            passes: vec![Table::default()],
        })
    }

    /// The column names a row may give.
    pub fn columns(&self) -> impl Iterator<Item = &str> {
        self.columns.iter().map(|(n, _)| n.as_str())
    }

    /// The positions of the stage's schedule (empty for a time series).
    pub fn positions(&self) -> &[Position] {
        &self.positions
    }

    /// Adds a row of a schedule stage at position `label` (`label#2` for a
    /// second visit, which averages no dwell). `values` are (column, SI).
    pub fn push(&mut self, label: &str, values: &[(&str, f64)]) -> Result<(), Error> {
        if self.step.is_some() {
            return Err(data_error(format!(
                "stage `{}` is a time series: its rows are pushed with `push_at(time, values)`",
                self.stage_name
            )));
        }
        let base = label.split('#').next().unwrap_or("");
        let Some(pos) = self.positions.iter().find(|p| p.label == base) else {
            let mut d = Diagnostic::error(Kind::Data, format!("the schedule has no row `{label}`"));
            if let Some(c) = closest(base, self.positions.iter().map(|p| p.label.as_str())) {
                d = d.with_help(format!("did you mean `{c}`?"));
            }
            return Err(Error::unlocated(vec![d]));
        };
        let dwell = if label.contains('#') { None } else { self.stage_dwell.or(pos.dwell) };
        let mut row = self.row(values)?;
        for (k, c) in self.schedule_columns.iter().enumerate() {
            if row.controls[*c].is_nan() {
                row.controls[*c] = pos.values[k];
            }
        }
        self.finish(label.to_string(), row, dwell);
        Ok(())
    }

    /// Adds a row of a time-series stage at time `t` (s).
    pub fn push_at(&mut self, t: f64, values: &[(&str, f64)]) -> Result<(), Error> {
        let Some(step) = self.step else {
            return Err(data_error(format!(
                "stage `{}` runs on a schedule: its rows are pushed with `push(label, values)`",
                self.stage_name
            )));
        };
        if !t.is_finite() {
            return Err(data_error(format!("time {t} is not finite")));
        }
        let mut row = self.row(values)?;
        row.time = t;
        self.finish(fmt_time(t), row, Some(step));
        Ok(())
    }

    /// Starts the next pass of a stage with `repeat` (its rows after the
    /// first pass's).
    pub fn next_pass(&mut self) {
        self.passes.push(Table::default());
    }

    fn row(&self, values: &[(&str, f64)]) -> Result<Row, Error> {
        let mut row = Row {
            controls: vec![f64::NAN; self.n_controls],
            time: 0.0,
            data: vec![f64::NAN; self.width],
            sigma: vec![f64::NAN; self.width],
        };
        let mut errors = Vec::new();
        let mut seen: Vec<&str> = Vec::new();
        for (name, v) in values {
            let Some((_, col)) = self.columns.iter().find(|(n, _)| n == name) else {
                let mut d =
                    Diagnostic::error(Kind::Data, format!("stage `{}` has no column `{name}`", self.stage_name));
                if let Some(c) = closest(name, self.columns()) {
                    d = d.with_help(format!("did you mean `{c}`?"));
                }
                errors.push(d);
                continue;
            };
            if seen.contains(name) {
                errors.push(Diagnostic::error(Kind::Data, format!("column `{name}` is given twice")));
                continue;
            }
            seen.push(name);
            if !v.is_finite() {
                errors.push(Diagnostic::error(Kind::Data, format!("`{name}` is {v}, not a finite number")));
                continue;
            }
            match *col {
                Col::Control(c) => row.controls[c] = *v,
                Col::Value(i) => row.data[i] = *v,
                Col::Sigma(_) if *v <= 0.0 => errors.push(Diagnostic::error(
                    Kind::Data,
                    format!("`{name}` is {v}: a standard deviation must be positive"),
                )),
                Col::Sigma(i) => row.sigma[i] = *v,
            }
        }
        let missing: Vec<&str> =
            self.required.iter().filter(|r| !seen.contains(&r.as_str())).map(String::as_str).collect();
        if !missing.is_empty() {
            errors.push(Diagnostic::error(Kind::Data, format!("the row leaves out `{}`", missing.join("`, `"))));
        }
        if errors.is_empty() { Ok(row) } else { Err(Error::unlocated(errors)) }
    }

    /// Declared noise for the sigmas the row left out, then the row.
    fn finish(&mut self, label: String, mut row: Row, dwell: Option<f64>) {
        for (i, n) in self.noise.iter().enumerate() {
            if row.sigma[i].is_nan()
                && let Some((sigma, rate)) = n
            {
                row.sigma[i] = sigma / (rate * dwell.unwrap_or(0.0)).max(1.0).sqrt();
            }
        }
        let t = self.passes.last_mut().expect("rows hold at least one pass");
        t.labels.push(label);
        t.rows.push(row);
    }

    pub(super) fn stage_index(&self) -> usize {
        self.stage
    }

    pub(super) fn stage_name(&self) -> &str {
        &self.stage_name
    }

    pub(super) fn belongs_to(&self, model: &Model) -> bool {
        model.stages.get(self.stage).is_some_and(|s| s.name == self.stage_name)
            && ChannelLayout::new(model).width == self.width
            && model.controls.len() == self.n_controls
    }

    /// The passes, checked as a data file is: no empty pass, and at least
    /// as many values as the stage has unknowns.
    pub(super) fn tables(&self) -> Result<Vec<Table>, Error> {
        for (p, t) in self.passes.iter().enumerate() {
            let n = t.rows.len() * self.required.len();
            if t.rows.is_empty() || n < self.unknowns {
                let which = if self.passes.len() > 1 { format!("pass {} has", p + 1) } else { "the rows have".into() };
                return Err(data_error(format!(
                    "too few rows: {which} {n} value(s) for {} unknowns of stage `{}`",
                    self.unknowns, self.stage_name
                )));
            }
        }
        Ok(self.passes.clone())
    }
}

fn data_error(message: String) -> Error {
    Error::unlocated(vec![Diagnostic::error(Kind::Data, message)])
}
