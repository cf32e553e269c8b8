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
//! A column the stage does not read (another stage's channel, a control
//! outside the schedule, an unknown name) is ignored with a warning, and
//! so is an angle control whose values go beyond a turn (2 pi rad).
//! Lines starting with `#` are comments. Fields may be quoted (RFC 4180),
//! lines may end in CRLF, and a leading UTF-8 byte order mark is ignored
//! (the reader is `base::table`).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Sources};
use crate::base::table::{self, Format, Origin, Sep};
use crate::base::units::{self, Dim};
use crate::engine::data::{ChannelLayout, Row, RowSource, SimulatedSeries, Table};
use crate::lang::model::{Model, Stage, StageSource};
use std::io::BufRead;
use std::path::Path;

/// Writes the rows of a stage, one table per pass.
pub fn write_csv(model: &Model, stage: &Stage, passes: &[Table]) -> String {
    let layout = ChannelLayout::new(model);
    // A component has a `sigma` column only if every row gives it a
    // standard deviation: a channel without noise has none to write (`NaN`
    // would not read back), and reading the file derives none either.
    let known = |idx: usize| passes.iter().flat_map(|t| &t.rows).all(|r| r.sigma[idx].is_finite());
    let w = CsvWriter::new(model, stage, &layout, passes.len(), &known);
    let mut out = w.header();
    for (p, table) in passes.iter().enumerate() {
        for (r, row) in table.rows.iter().enumerate() {
            w.row(&mut out, p, &table.labels[r], row);
        }
    }
    out
}

/// Writes the samples of a simulated time series, pass after pass, to
/// `out` as they are made: what [`write_csv`] writes of the same rows
/// kept, without keeping them (a few tens of kilobytes at a time).
pub fn write_series(
    model: &Model,
    stage: &Stage,
    passes: &mut [SimulatedSeries],
    out: &mut dyn std::io::Write,
) -> std::io::Result<()> {
    let layout = ChannelLayout::new(model);
    // Every sample of a series has the same standard deviations (the
    // declared noise at the series' step): the first says which
    // components have one.
    let mut row = Row::default();
    let first = passes.iter_mut().find(|s| !s.is_empty()).map(|s| {
        s.fill(0, &mut row);
        row.sigma.clone()
    });
    let known = |idx: usize| first.as_ref().is_none_or(|s| s[idx].is_finite());
    let w = CsvWriter::new(model, stage, &layout, passes.len(), &known);
    let mut buf = w.header();
    for (p, series) in passes.iter_mut().enumerate() {
        for k in 0..series.len() {
            series.fill(k, &mut row);
            w.row(&mut buf, p, "", &row);
            if buf.len() >= 1 << 16 {
                out.write_all(buf.as_bytes())?;
                buf.clear();
            }
        }
    }
    out.write_all(buf.as_bytes())?;
    out.flush()
}

/// The columns of a stage's data file and how each row is written.
struct CsvWriter<'m> {
    model: &'m Model,
    layout: &'m ChannelLayout,
    time: bool,
    passes: usize,
    cols: Columns,
    sigmas: Vec<(usize, usize)>,
}

impl<'m> CsvWriter<'m> {
    fn new(
        model: &'m Model,
        stage: &Stage,
        layout: &'m ChannelLayout,
        passes: usize,
        sigma_known: &dyn Fn(usize) -> bool,
    ) -> CsvWriter<'m> {
        let cols = columns(model, stage);
        let sigmas = cols.data.iter().copied().filter(|(c, k)| sigma_known(layout.offsets[*c] + k)).collect();
        let time = matches!(stage.source, StageSource::Time { .. });
        CsvWriter { model, layout, time, passes, cols, sigmas }
    }

    fn header(&self) -> String {
        let model = self.model;
        let mut header: Vec<String> = Vec::new();
        if self.passes > 1 {
            header.push("pass".into());
        }
        header.push(if self.time { "t (s)" } else { "label" }.into());
        for c in &self.cols.controls {
            let ctl = &model.controls[*c];
            header.push(format!("{} ({})", ctl.name, ctl.unit.text));
        }
        for (c, k) in &self.cols.data {
            let ch = &model.channels[*c];
            header.push(format!("{} ({})", ch.component_name(*k), ch.unit.text));
        }
        for (c, k) in &self.sigmas {
            let ch = &model.channels[*c];
            header.push(format!("sigma {} ({})", ch.component_name(*k), ch.unit.text));
        }
        header.join(",") + "\n"
    }

    /// Row `row` of pass `pass` (from 0), labelled `label` (schedule rows).
    fn row(&self, out: &mut String, pass: usize, label: &str, row: &Row) {
        use std::fmt::Write;
        let (model, offsets) = (self.model, &self.layout.offsets);
        let mut first = true;
        let mut sep = |out: &mut String| {
            if !std::mem::take(&mut first) {
                out.push(',');
            }
        };
        if self.passes > 1 {
            sep(out);
            let _ = write!(out, "{}", pass + 1);
        }
        sep(out);
        if self.time {
            let _ = write!(out, "{:?}", row.time);
        } else {
            out.push_str(label);
        }
        for c in &self.cols.controls {
            sep(out);
            let _ = write!(out, "{:?}", row.controls[*c] / model.controls[*c].unit.scale);
        }
        for (c, k) in &self.cols.data {
            sep(out);
            let _ = write!(out, "{:?}", row.data[offsets[*c] + k] / model.channels[*c].unit.scale);
        }
        for (c, k) in &self.sigmas {
            sep(out);
            let _ = write!(out, "{:?}", row.sigma[offsets[*c] + k] / model.channels[*c].unit.scale);
        }
        out.push('\n');
    }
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

#[derive(PartialEq)]
enum Col {
    Pass,
    Label,
    Time,
    Control(usize),
    Value(usize, usize),
    Sigma(usize, usize),
    /// A column the stage does not read: warned about, its values skipped.
    Ignored,
}

/// Reads a stage's data file. Every problem in the file is reported, each
/// at its line and column; what is read but looks wrong (see the module
/// docs) goes to `warnings`. The file is read as a stream; it is added to
/// `sources` only if there is a problem to show in it.
pub fn read_csv(
    model: &Model,
    stage_idx: usize,
    sources: &mut Sources,
    path: &Path,
    warnings: &mut Vec<Diagnostic>,
) -> Result<Vec<Table>, Vec<Diagnostic>> {
    let input = table::open(path).map_err(|e| vec![io_error(path, &e)])?;
    read(model, stage_idx, sources, input, &mut Origin::file(path), warnings)
}

/// Reads a data file whose text is already in `sources` as `file`.
pub fn parse_csv(
    model: &Model,
    stage_idx: usize,
    sources: &mut Sources,
    file: FileId,
    text: &str,
    warnings: &mut Vec<Diagnostic>,
) -> Result<Vec<Table>, Vec<Diagnostic>> {
    let mut origin = Origin::loaded(sources, file);
    read(model, stage_idx, sources, text.as_bytes(), &mut origin, warnings)
}

/// A data file that cannot be read, or stops being a table (a line past
/// `base::table::MAX_LINE`, a run past `MAX_EMPTY_RUN`): the reader's
/// message says which line.
fn io_error(path: &Path, e: &std::io::Error) -> Diagnostic {
    Diagnostic::error(Kind::Io, format!("cannot read data file `{}`: {e}", path.display()))
}

/// Errors reported in the rows of one data file before reading stops: a
/// file that is wrong on every line says so in its first errors, and each
/// error of a large file reads it again to show its line.
pub const MAX_ROW_ERRORS: usize = 100;

/// Comma-separated, `#` comments.
const FORMAT: Format = Format { sep: Sep::Comma, skip: 0, comments: true };

/// A field's span: its bytes, at least one.
fn cell(r: std::ops::Range<usize>) -> std::ops::Range<usize> {
    r.start..r.end.max(r.start + 1)
}

fn read<R: BufRead>(
    model: &Model,
    stage_idx: usize,
    sources: &mut Sources,
    input: R,
    origin: &mut Origin,
    warnings: &mut Vec<Diagnostic>,
) -> Result<Vec<Table>, Vec<Diagnostic>> {
    let stage = &model.stages[stage_idx];
    let layout = ChannelLayout::new(model);
    let want = columns(model, stage);
    let mut diags = Vec::new();
    let io = |e: std::io::Error, origin: &Origin| vec![io_error(origin.path(), &e)];
    let mut reader = table::Reader::new(input, FORMAT).map_err(|e| io(e, origin))?;
    let mut header = table::Row::default();
    if !reader.next_row(&mut header).map_err(|e| io(e, origin))? {
        return Err(vec![
            Diagnostic::error(Kind::Data, format!("the data file `{}` is empty", origin.path().display()))
                .with_note("expected a header row and data rows"),
        ]);
    }
    // Header: names and units.
    let mut cols: Vec<(Col, f64)> = Vec::new();
    let mut header_ranges: Vec<std::ops::Range<usize>> = Vec::new();
    for (name, at) in header.fields() {
        let r = cell(at);
        let (base, unit) = match name.find('(') {
            Some(i) if name.ends_with(')') => {
                (name[..i].trim().to_string(), Some(name[i + 1..name.len() - 1].trim().to_string()))
            }
            _ => (name.to_string(), None),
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
            warnings.push(unused_column(model, stage, &want, &base).at(origin.span(sources, r.clone()), "ignored"));
            header_ranges.push(r.clone());
            cols.push((Col::Ignored, 1.0));
            continue;
        };
        // Default unit: the model's declared unit for the column.
        let scale = match unit {
            Some(u) => {
                let uid = sources.add(origin.path().to_path_buf(), "header", u.clone());
                let unit = crate::lang::syntax::parse_unit(uid, &u)
                    .and_then(|ue| ue.resolve().map_err(|(_, m)| Diagnostic::error(Kind::Unit, m)));
                match unit.map_err(|d| d.at(origin.span(sources, r.clone()), "in this header")) {
                    Ok(unit) if unit.dim == dim => unit.scale,
                    Ok(unit) => {
                        diags.push(
                            Diagnostic::error(
                                Kind::Data,
                                format!("column `{base}` is declared in {} but must be in {dim}", unit.text),
                            )
                            .at(origin.span(sources, r.clone()), format!("{} is {}", unit.text, unit.dim)),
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
        // A column given twice would be read twice, the later silently
        // winning: refuse it, pointing at both.
        if let Some(k) = cols.iter().position(|(c, _)| *c == col && col != Col::Ignored) {
            diags.push(
                Diagnostic::error(Kind::Data, format!("column `{base}` is given twice"))
                    .at(origin.span(sources, r.clone()), "again")
                    .with_label(origin.span(sources, header_ranges[k].clone()), "first here"),
            );
            continue;
        }
        header_ranges.push(r.clone());
        cols.push((col, scale));
    }
    let header_range = cell(header.range());
    let is_time = stage.source.is_time();
    let has = |f: &dyn Fn(&Col) -> bool| cols.iter().any(|(c, _)| f(c));
    if is_time && !has(&|c| matches!(c, Col::Time)) {
        diags.push(
            Diagnostic::error(Kind::Data, "missing column `t` (time, s)")
                .at(origin.span(sources, header_range.clone()), "header"),
        );
    }
    if !is_time && !has(&|c| matches!(c, Col::Label)) {
        diags.push(
            Diagnostic::error(Kind::Data, "missing column `label` (the schedule row)")
                .at(origin.span(sources, header_range.clone()), "header"),
        );
    }
    for (c, k) in &want.data {
        if !has(&|x| matches!(x, Col::Value(a, b) if a == c && b == k)) {
            let name = model.channels[*c].component_name(*k);
            diags.push(
                Diagnostic::error(Kind::Data, format!("missing column `{name}`"))
                    .at(origin.span(sources, header_range.clone()), "header")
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
    let max_passes = stage.repeat.as_ref().map_or(1, |r| r.max);
    let nc = model.controls.len();
    let mut line = table::Row::default();
    // The first value beyond a turn of each angle control column.
    let angle: Vec<bool> =
        cols.iter().map(|(col, _)| matches!(col, Col::Control(c) if is_angle(&model.controls[*c]))).collect();
    let mut turns: Vec<Option<(f64, crate::base::source::Span)>> = vec![None; cols.len()];
    let max_rows = crate::engine::data::MAX_KEPT_ROWS;
    let mut n_rows = 0u64;
    while reader.next_row(&mut line).map_err(|e| io(e, origin))? {
        if diags.len() >= MAX_ROW_ERRORS {
            if let Some(last) = diags.pop() {
                diags.push(last.with_note(format!("reading stopped after {MAX_ROW_ERRORS} errors")));
            }
            return Err(diags);
        }
        // Counted as they are read: the row beyond the limit is the error.
        n_rows += 1;
        if n_rows > max_rows {
            diags.push(
                Diagnostic::error(Kind::Data, format!("more than {max_rows} rows in one data file"))
                    .at(origin.span(sources, cell(line.range())), "one row too many")
                    .with_note("a data file is held in memory, a row per line")
                    .with_help("split the measurements over stages, or give a recording, which is streamed"),
            );
            return Err(diags);
        }
        if line.len() != cols.len() {
            diags.push(
                Diagnostic::error(Kind::Data, format!("{} values, expected {}", line.len(), cols.len()))
                    .at(origin.span(sources, cell(line.range())), "this row"),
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
        for (i, ((col, scale), (t, at))) in cols.iter().zip(line.fields()).enumerate() {
            let at = cell(at);
            match col {
                Col::Label => {
                    label = t.to_string();
                    continue;
                }
                Col::Ignored => continue,
                _ => {}
            }
            let v = match t.parse::<f64>() {
                Ok(v) if v.is_finite() && (v * scale).is_finite() => v * scale,
                Ok(v) if v.is_finite() => {
                    diags.push(
                        Diagnostic::error(Kind::Data, format!("`{t}` overflows when converted to SI units"))
                            .at(origin.span(sources, at.clone()), "past the largest double (about 1.8e308) in SI units")
                            .with_note(format!("the column's unit is {scale:e} times its SI unit")),
                    );
                    bad = true;
                    continue;
                }
                Ok(_) => {
                    diags.push(
                        Diagnostic::error(Kind::Data, format!("`{t}` is not a measurement"))
                            .at(origin.span(sources, at.clone()), "not finite"),
                    );
                    bad = true;
                    continue;
                }
                Err(_) => {
                    diags.push(
                        Diagnostic::error(Kind::Data, format!("`{t}` is not a number"))
                            .at(origin.span(sources, at.clone()), "expected a number"),
                    );
                    bad = true;
                    continue;
                }
            };
            match col {
                Col::Pass => {
                    if v < 1.0 || v.fract() != 0.0 {
                        diags.push(
                            Diagnostic::error(Kind::Data, "a pass number counts from 1")
                                .at(origin.span(sources, at.clone()), "not a pass"),
                        );
                        bad = true;
                    } else if v > max_passes as f64 {
                        // Checked before any table is made for it: a pass
                        // number is not an allocation size.
                        diags.push(
                            Diagnostic::error(
                                Kind::Data,
                                format!(
                                    "pass {} is beyond the {max_passes} pass(es) of stage `{}`",
                                    crate::base::fmt::g(v, 6),
                                    stage.name
                                ),
                            )
                            .at(origin.span(sources, at.clone()), "no such pass")
                            .with_note("a stage has one pass, or as many as its `repeat ... max N` allows"),
                        );
                        bad = true;
                    } else {
                        pass = v as usize;
                    }
                }
                Col::Time => row.time = v,
                Col::Control(c) => {
                    row.controls[*c] = v;
                    if angle[i] && v.abs() > std::f64::consts::TAU && turns[i].is_none() {
                        turns[i] = Some((v, origin.span(sources, at.clone())));
                    }
                }
                Col::Value(c, k) => row.data[layout.offsets[*c] + k] = v,
                Col::Sigma(c, k) => {
                    if v <= 0.0 {
                        diags.push(
                            Diagnostic::error(Kind::Data, "a standard deviation must be positive")
                                .at(origin.span(sources, at.clone()), "not positive"),
                        );
                        bad = true;
                    }
                    row.sigma[layout.offsets[*c] + k] = v;
                }
                Col::Label | Col::Ignored => {}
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
                    let at = cols
                        .iter()
                        .position(|c| matches!(c.0, Col::Label))
                        .map(|i| cell(line.at(i)))
                        .unwrap_or(cell(line.range().start..line.range().start));
                    let mut d = Diagnostic::error(Kind::Data, format!("schedule `{}` has no row `{label}`", s.name))
                        .at(origin.span(sources, at), "unknown row");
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
    for ((col, scale), turn) in cols.iter().zip(&turns) {
        if let (Col::Control(c), Some((v, span))) = (col, turn) {
            let ctl = &model.controls[*c];
            let fix = format!("give the unit in the header: `{} (deg)`", ctl.name);
            warnings.push(beyond_turn(&ctl.name, *v, (*scale == 1.0).then_some(fix.as_str()), Some(*span)));
        }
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
                .at(origin.span(sources, header_range.clone()), "in this file"),
            ]);
        }
    }
    if passes.is_empty() {
        return Err(vec![
            Diagnostic::error(Kind::Data, "the data file has a header but no rows")
                .at(origin.span(sources, header_range.clone()), "header"),
        ]);
    }
    Ok(passes)
}

/// The warning for a column the stage does not read, by what the name is.
fn unused_column(model: &Model, stage: &Stage, want: &Columns, base: &str) -> Diagnostic {
    let name = base.strip_prefix("sigma ").map_or(base, str::trim);
    let channel =
        model.channels.iter().find(|ch| (0..ch.len()).any(|k| ch.component_name(k) == name)).map(|ch| ch.name.clone());
    let known = channel.is_some() || model.controls.iter().any(|c| c.name == name);
    let msg = if let Some(ch) = channel {
        format!("column `{base}` is ignored: stage `{}` does not read channel `{ch}`", stage.name)
    } else if model.controls.iter().any(|c| c.name == name) {
        format!(
            "column `{base}` is ignored: control `{name}` is not a column of the schedule of stage `{}`",
            stage.name
        )
    } else {
        format!("column `{base}` is ignored: it is not a column of stage `{}`", stage.name)
    };
    let mut names: Vec<String> = want.data.iter().map(|(c, k)| model.channels[*c].component_name(*k)).collect();
    names.extend(want.controls.iter().map(|c| model.controls[*c].name.clone()));
    let mut d =
        Diagnostic::warning(Kind::Data, msg).with_note(format!("columns: pass, label or t, {}", names.join(", ")));
    if !known && let Some(c) = crate::base::suggest::closest(name, names.iter().map(String::as_str)) {
        d = d.with_help(format!("did you mean `{c}`?"));
    }
    d
}

/// The warning for an angle beyond a turn (`v` in rad); `fix`, when the
/// value was read in radians (where degrees are the likely slip), says how
/// to give the unit.
pub fn beyond_turn(name: &str, v: f64, fix: Option<&str>, span: Option<crate::base::source::Span>) -> Diagnostic {
    let d = Diagnostic::warning(
        Kind::Data,
        format!("angle `{name}` is {} rad, beyond a turn (2 pi)", crate::base::fmt::g(v, 6)),
    );
    let d = match span {
        Some(s) => d.at(s, "beyond 2 pi rad"),
        None => d,
    };
    match fix {
        Some(f) => d.with_help(format!("this looks like degrees given as radians? {f}")),
        None => d.with_note("an angle beyond a turn is unusual"),
    }
}

/// Whether a control is an angle: dimensionless, declared in an angle unit.
pub fn is_angle(c: &crate::lang::model::Control) -> bool {
    c.dim.is_none() && units::is_angle(&c.unit.text)
}
