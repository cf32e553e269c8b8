//! Stage data files: the CSV that `calc simulate` writes and `calc run
//! --data STAGE=FILE` reads (format in docs/data.md).
//!
//! A header row names the columns, each optionally with its unit in
//! parentheses (`N[x] (m/s^2)`, `t1 (deg)`); values are converted to SI.
//! Columns: `pass` (optional, for stages with `repeat`), `label` (schedule
//! stages) or `t` (time series), the schedule's control columns (optional:
//! the schedule's values are used when absent), one column per component of
//! each channel the stage reads, and optionally `sigma N[x]` with the
//! standard deviation of each value (otherwise derived from the declared
//! noise and the dwell time; `calc simulate` leaves it out for a channel
//! without noise). Units are written as declared, `1` for dimensionless.
//! Lines starting with `#` are comments.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Sources, Span};
use crate::base::units::Dim;
use crate::engine::data::{ChannelLayout, Row, Table};
use crate::lang::model::{Model, Stage, StageSource};
use std::path::Path;

/// Writes the rows of a stage, one table per pass.
pub fn write_csv(model: &Model, stage: &Stage, passes: &[Table]) -> String {
    let layout = ChannelLayout::new(model);
    let cols = columns(model, stage);
    let mut out = String::new();
    let mut header: Vec<String> = Vec::new();
    if passes.len() > 1 {
        header.push("pass".into());
    }
    match stage.source {
        StageSource::Time { .. } => header.push("t (s)".into()),
        _ => header.push("label".into()),
    }
    for c in &cols.controls {
        let ctl = &model.controls[*c];
        header.push(format!("{} ({})", ctl.name, ctl.unit.text));
    }
    for (c, k) in &cols.data {
        let ch = &model.channels[*c];
        header.push(format!("{} ({})", ch.component_name(*k), ch.unit.text));
    }
    // A component has a `sigma` column only if every row gives it a
    // standard deviation: a channel without noise has none to write (`NaN`
    // would not read back), and reading the file derives none either.
    let sigmas: Vec<(usize, usize)> = cols
        .data
        .iter()
        .copied()
        .filter(|(c, k)| {
            let idx = layout.offsets[*c] + k;
            passes.iter().flat_map(|t| &t.rows).all(|r| r.sigma[idx].is_finite())
        })
        .collect();
    for (c, k) in &sigmas {
        let ch = &model.channels[*c];
        header.push(format!("sigma {} ({})", ch.component_name(*k), ch.unit.text));
    }
    out.push_str(&header.join(","));
    out.push('\n');
    for (p, table) in passes.iter().enumerate() {
        for (r, row) in table.rows.iter().enumerate() {
            let mut f: Vec<String> = Vec::new();
            if passes.len() > 1 {
                f.push((p + 1).to_string());
            }
            match stage.source {
                StageSource::Time { .. } => f.push(num(row.time)),
                _ => f.push(table.labels[r].clone()),
            }
            for c in &cols.controls {
                f.push(num(row.controls[*c] / model.controls[*c].unit.scale));
            }
            for (c, k) in &cols.data {
                f.push(num(row.data[layout.offsets[*c] + k] / model.channels[*c].unit.scale));
            }
            for (c, k) in &sigmas {
                f.push(num(row.sigma[layout.offsets[*c] + k] / model.channels[*c].unit.scale));
            }
            out.push_str(&f.join(","));
            out.push('\n');
        }
    }
    out
}

/// Shortest text that reads back as the same number.
fn num(v: f64) -> String {
    format!("{v:?}")
}

struct Columns {
    /// Controls given per row: schedule columns.
    controls: Vec<usize>,
    /// (channel, component) of every value column.
    data: Vec<(usize, usize)>,
}

fn columns(model: &Model, stage: &Stage) -> Columns {
    let controls = match &stage.source {
        StageSource::Schedule { schedule, .. } => model.schedules[*schedule].columns.clone(),
        _ => Vec::new(),
    };
    let data = stage.channels.iter().flat_map(|c| (0..model.channels[*c].len()).map(move |k| (*c, k))).collect();
    Columns { controls, data }
}

enum Col {
    Pass,
    Label,
    Time,
    Control(usize),
    Value(usize, usize),
    Sigma(usize, usize),
}

/// Reads a stage's data file. Every problem in the file is reported, each
/// at its line and column.
pub fn read_csv(
    model: &Model,
    stage_idx: usize,
    sources: &mut Sources,
    path: &Path,
) -> Result<Vec<Table>, Vec<Diagnostic>> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        vec![Diagnostic::error(Kind::Io, format!("cannot read data file `{}` ({})", path.display(), e.kind()))]
    })?;
    let file = sources.add(path.to_path_buf(), path.display().to_string(), text.clone());
    parse_csv(model, stage_idx, sources, file, &text)
}

fn cells(line: &str, start: usize) -> Vec<(String, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 0;
    for part in line.split(',') {
        let lead = part.len() - part.trim_start().len();
        let t = part.trim();
        out.push((t.to_string(), start + pos + lead, start + pos + lead + t.len().max(1)));
        pos += part.len() + 1;
    }
    out
}

pub fn parse_csv(
    model: &Model,
    stage_idx: usize,
    sources: &mut Sources,
    file: FileId,
    text: &str,
) -> Result<Vec<Table>, Vec<Diagnostic>> {
    let stage = &model.stages[stage_idx];
    let layout = ChannelLayout::new(model);
    let want = columns(model, stage);
    let mut diags = Vec::new();
    let sp = |a: usize, b: usize| Span::new(file, a, b);
    let mut lines = Vec::new();
    let mut off = 0;
    for l in text.split_inclusive('\n') {
        let body = l.trim_end_matches(['\n', '\r']);
        if !body.trim().is_empty() && !body.trim_start().starts_with('#') {
            lines.push((body, off));
        }
        off += l.len();
    }
    let Some(&(header, hoff)) = lines.first() else {
        return Err(vec![
            Diagnostic::error(Kind::Data, "the data file is empty").with_note("expected a header row and data rows"),
        ]);
    };
    // Header: names and units.
    let mut cols: Vec<(Col, f64)> = Vec::new();
    for (name, a, b) in cells(header, hoff) {
        let (base, unit) = match name.find('(') {
            Some(i) if name.ends_with(')') => {
                (name[..i].trim().to_string(), Some(name[i + 1..name.len() - 1].trim().to_string()))
            }
            _ => (name.clone(), None),
        };
        let col = if base == "pass" {
            Some((Col::Pass, Dim::NONE))
        } else if base == "label" {
            Some((Col::Label, Dim::NONE))
        } else if base == "t" {
            Some((Col::Time, Dim::TIME))
        } else if let Some(c) = want.controls.iter().find(|c| model.controls[**c].name == base) {
            Some((Col::Control(*c), model.controls[*c].dim))
        } else if let Some(rest) = base.strip_prefix("sigma ") {
            want.data
                .iter()
                .find(|(c, k)| model.channels[*c].component_name(*k) == rest.trim())
                .map(|(c, k)| (Col::Sigma(*c, *k), model.channels[*c].unit.dim))
        } else {
            want.data
                .iter()
                .find(|(c, k)| model.channels[*c].component_name(*k) == base)
                .map(|(c, k)| (Col::Value(*c, *k), model.channels[*c].unit.dim))
        };
        let Some((col, dim)) = col else {
            let mut names: Vec<String> = want.data.iter().map(|(c, k)| model.channels[*c].component_name(*k)).collect();
            names.extend(want.controls.iter().map(|c| model.controls[*c].name.clone()));
            let d = Diagnostic::error(Kind::Data, format!("unknown column `{base}` for stage `{}`", stage.name))
                .at(sp(a, b), "not a column of this stage")
                .with_note(format!("columns: pass, label or t, {}", names.join(", ")));
            diags.push(d);
            continue;
        };
        // Default unit: the model's declared unit for the column.
        let scale = match unit {
            Some(u) => {
                let uid =
                    sources.add(sources.get(file).map(|f| f.path.clone()).unwrap_or_default(), "header", u.clone());
                match crate::lang::syntax::parse_unit(uid, &u).map_err(|d| d.at(sp(a, b), "in this header")).and_then(
                    |ue| ue.resolve().map_err(|(_, m)| Diagnostic::error(Kind::Unit, m).at(sp(a, b), "in this header")),
                ) {
                    Ok(unit) if unit.dim == dim => unit.scale,
                    Ok(unit) => {
                        diags.push(
                            Diagnostic::error(
                                Kind::Data,
                                format!("column `{base}` is declared in {} but must be in {dim}", unit.text),
                            )
                            .at(sp(a, b), format!("{} is {}", unit.text, unit.dim)),
                        );
                        1.0
                    }
                    Err(d) => {
                        diags.push(Diagnostic { kind: Kind::Data, ..d });
                        1.0
                    }
                }
            }
            None => match &col {
                Col::Control(c) => model.controls[*c].unit.scale,
                Col::Value(c, _) | Col::Sigma(c, _) => model.channels[*c].unit.scale,
                _ => 1.0,
            },
        };
        cols.push((col, scale));
    }
    let header_span = sp(hoff, hoff + header.len().max(1));
    let is_time = stage.source.is_time();
    let has = |f: &dyn Fn(&Col) -> bool| cols.iter().any(|(c, _)| f(c));
    if is_time && !has(&|c| matches!(c, Col::Time)) {
        diags.push(Diagnostic::error(Kind::Data, "missing column `t` (time, s)").at(header_span, "header"));
    }
    if !is_time && !has(&|c| matches!(c, Col::Label)) {
        diags.push(
            Diagnostic::error(Kind::Data, "missing column `label` (schedule position)").at(header_span, "header"),
        );
    }
    for (c, k) in &want.data {
        if !has(&|x| matches!(x, Col::Value(a, b) if a == c && b == k)) {
            let name = model.channels[*c].component_name(*k);
            diags.push(
                Diagnostic::error(Kind::Data, format!("missing column `{name}`"))
                    .at(header_span, "header")
                    .with_note(format!("stage `{}` reads {name}", stage.name)),
            );
        }
    }
    if !diags.is_empty() {
        return Err(diags);
    }
    // Rows.
    let sched = match &stage.source {
        StageSource::Schedule { schedule, dwell } => Some((&model.schedules[*schedule], *dwell)),
        _ => None,
    };
    let mut passes: Vec<Table> = Vec::new();
    let nc = model.controls.len();
    for &(line, loff) in &lines[1..] {
        let fields = cells(line, loff);
        if fields.len() != cols.len() {
            diags.push(
                Diagnostic::error(Kind::Data, format!("{} values, expected {}", fields.len(), cols.len()))
                    .at(sp(loff, loff + line.len().max(1)), "this row"),
            );
            continue;
        }
        let mut row = Row {
            controls: vec![f64::NAN; nc],
            time: 0.0,
            data: vec![f64::NAN; layout.width],
            sigma: vec![f64::NAN; layout.width],
        };
        let mut pass = 1usize;
        let mut label = String::new();
        let mut bad = false;
        for ((col, scale), (t, a, b)) in cols.iter().zip(&fields) {
            if let Col::Label = col {
                label = t.clone();
                continue;
            }
            let v = match t.parse::<f64>() {
                Ok(v) if v.is_finite() => v * scale,
                Ok(_) => {
                    diags.push(
                        Diagnostic::error(Kind::Data, format!("`{t}` is not a measurement"))
                            .at(sp(*a, *b), "not finite"),
                    );
                    bad = true;
                    continue;
                }
                Err(_) => {
                    diags.push(
                        Diagnostic::error(Kind::Data, format!("`{t}` is not a number"))
                            .at(sp(*a, *b), "expected a number"),
                    );
                    bad = true;
                    continue;
                }
            };
            match col {
                Col::Pass => {
                    if v < 1.0 || v.fract() != 0.0 {
                        diags.push(
                            Diagnostic::error(Kind::Data, "a pass number counts from 1").at(sp(*a, *b), "not a pass"),
                        );
                        bad = true;
                    }
                    pass = v as usize;
                }
                Col::Time => row.time = v,
                Col::Control(c) => row.controls[*c] = v,
                Col::Value(c, k) => row.data[layout.offsets[*c] + k] = v,
                Col::Sigma(c, k) => {
                    if v <= 0.0 {
                        diags.push(
                            Diagnostic::error(Kind::Data, "a standard deviation must be positive")
                                .at(sp(*a, *b), "not positive"),
                        );
                        bad = true;
                    }
                    row.sigma[layout.offsets[*c] + k] = v;
                }
                Col::Label => {}
            }
        }
        if bad {
            continue;
        }
        // Controls and noise from the schedule where the file leaves them out.
        let mut dwell = None;
        if let Some((s, stage_dwell)) = sched {
            let base = label.split('#').next().unwrap_or("");
            match s.rows.iter().find(|r| r.label == base) {
                Some(sr) => {
                    for (k, c) in s.columns.iter().enumerate() {
                        if row.controls[*c].is_nan() {
                            row.controls[*c] = sr.values[k];
                        }
                    }
                    dwell = stage_dwell.or(sr.dwell);
                    if label.contains('#') {
                        dwell = None;
                    }
                }
                None => {
                    let (a, b) = fields
                        .iter()
                        .zip(&cols)
                        .find(|(_, c)| matches!(c.0, Col::Label))
                        .map(|(f, _)| (f.1, f.2))
                        .unwrap_or((loff, loff + 1));
                    let mut d =
                        Diagnostic::error(Kind::Data, format!("schedule `{}` has no position `{label}`", s.name))
                            .at(sp(a, b), "unknown position");
                    if let Some(c) = crate::base::suggest::closest(&label, s.rows.iter().map(|r| r.label.as_str())) {
                        d = d.with_help(format!("did you mean `{c}`?"));
                    }
                    diags.push(d);
                    continue;
                }
            }
        } else if is_time && let StageSource::Time { step, .. } = stage.source {
            dwell = Some(step);
        }
        for (c, ch) in model.channels.iter().enumerate() {
            let noise = crate::engine::data::effective_noise(model, stage, c);
            for k in 0..ch.len() {
                let idx = layout.offsets[c] + k;
                if row.sigma[idx].is_nan()
                    && let Some(n) = noise
                {
                    row.sigma[idx] = n.sigma / (n.rate * dwell.unwrap_or(0.0)).max(1.0).sqrt();
                }
            }
        }
        while passes.len() < pass {
            passes.push(Table::default());
        }
        passes[pass - 1].labels.push(if is_time { crate::engine::data::fmt_time(row.time) } else { label });
        passes[pass - 1].rows.push(row);
    }
    if !diags.is_empty() {
        return Err(diags);
    }
    let free = stage.estimate.len();
    for (p, t) in passes.iter().enumerate() {
        let n_values = t.rows.len() * want.data.len();
        if t.rows.is_empty() || n_values < free {
            let what = if passes.len() > 1 { format!("pass {} has", p + 1) } else { "the file has".to_string() };
            return Err(vec![
                Diagnostic::error(
                    Kind::Data,
                    format!("too few rows: {what} {} value(s) for {free} unknowns of stage `{}`", n_values, stage.name),
                )
                .at(header_span, "in this file"),
            ]);
        }
    }
    if passes.is_empty() {
        return Err(vec![
            Diagnostic::error(Kind::Data, "the data file has a header but no rows").at(header_span, "header"),
        ]);
    }
    Ok(passes)
}
