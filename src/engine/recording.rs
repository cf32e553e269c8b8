//! Recorded samples: reading a `recording`'s file and cutting it into the
//! intervals of an interval set (format and rules in docs/recordings.md).
//!
//! Files are comma- or whitespace-separated text, optionally gzip-compressed
//! (`.gz`), with `skip` lines first, then either a header line naming the
//! columns or (with `columns`) none. Every error points at the offending
//! line and column of the data file. Both files are read by `base::table`
//! as streams (quoted fields, CRLF and a byte order mark are accepted).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::Sources;
use crate::base::table::{self, Format, Origin, Row, Sep};
use crate::lang::model::{IntervalSource, Model};
use std::collections::HashMap;
use std::io::BufRead;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Most samples a recording may hold.
pub(crate) const MAX_SAMPLES: usize = 50_000_000;

/// One recording's samples, in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct Samples {
    pub path: PathBuf,
    pub len: usize,
    /// Each sample's time in seconds (from the time column, or `k / rate`).
    pub time: Option<Vec<f64>>,
    /// The sample interval `1 / rate`, if the recording declares a rate.
    pub dt: Option<f64>,
    /// Each sample's label (the `label` column).
    pub labels: Option<Vec<String>>,
    /// Per channel fed: its components, each a column of values.
    pub channels: Vec<(usize, Vec<Vec<f64>>)>,
}

impl Samples {
    /// Component `k` of `channel` at sample `i`.
    pub fn value(&self, channel: usize, k: usize, i: usize) -> Option<f64> {
        let (_, cols) = self.channels.iter().find(|(c, _)| *c == channel)?;
        cols.get(k)?.get(i).copied()
    }

    /// The sample interval: `1 / rate`, else the mean step of the times.
    pub fn interval(&self) -> Option<f64> {
        match (self.dt, self.time.as_deref()) {
            (Some(dt), _) => Some(dt),
            (None, Some(t)) if t.len() > 1 => Some((t[t.len() - 1] - t[0]) / (t.len() - 1) as f64),
            _ => None,
        }
    }

    /// The standard deviation of one of these samples of white noise
    /// declared as `noise` (`SIGMA` for one sample at `RATE`); `SIGMA`
    /// itself when the recording has no times.
    pub fn sample_sigma(&self, noise: &crate::lang::model::Noise) -> f64 {
        match self.interval() {
            Some(dt) => sample_sigma(noise, 1.0 / dt),
            None => noise.sigma,
        }
    }

    pub fn feeds(&self, channel: usize) -> bool {
        self.channels.iter().any(|(c, _)| *c == channel)
    }
}

/// The standard deviation of one sample taken at `rate` of white noise
/// declared as `noise.sigma` for one sample at `noise.rate`.
pub fn sample_sigma(noise: &crate::lang::model::Noise, rate: f64) -> f64 {
    noise.sigma * (rate / noise.rate).sqrt()
}

/// Checks that every channel `correct` equation `c` reads is in `samples`.
pub fn correction_inputs(model: &Model, c: usize, samples: &Samples) -> Result<(), Diagnostic> {
    let corr = &model.corrections[c];
    let mut missing = None;
    corr.expr.visit_inputs(model.env(), &mut |i| {
        if let crate::lang::ir::Input::Channel(ch, _) = i
            && !samples.feeds(ch)
        {
            missing = Some(ch);
        }
    });
    match missing {
        Some(ch) => Err(Diagnostic::error(
            Kind::Data,
            format!(
                "`correct {}` reads `{}`, which {} does not provide",
                corr.name,
                model.channels[ch].name,
                samples.path.display()
            ),
        )
        .at(corr.span, "declared here")),
        None => Ok(()),
    }
}

/// The recordings of a model, loaded once and shared (Monte Carlo threads,
/// repeated stages).
pub type Loaded = HashMap<usize, Arc<Samples>>;

/// The file recording `index` declares, resolved, if it lies inside the
/// model's folder (as imports must): a model cannot make calc read, and a
/// diagnostic show lines of, a file elsewhere. A file outside is read only
/// when the command line names it (`--recording NAME=FILE`).
pub fn declared_path(model: &Model, index: usize) -> Result<PathBuf, Diagnostic> {
    let rec = &model.recordings[index];
    confined(model, &rec.path, rec.path_span, &format!("recording `{}`", rec.name)).map_err(|d| {
        d.with_help(format!("to read a file elsewhere, name it on the command line: --recording {}=FILE", rec.name))
    })
}

/// `path`, which the model writes at `span`, resolved if it lies inside the
/// model's folder.
fn confined(model: &Model, path: &Path, span: crate::base::source::Span, what: &str) -> Result<PathBuf, Diagnostic> {
    let root = crate::base::paths::data_root(&model.root_dir());
    match crate::base::paths::confine(&root, path) {
        Ok(p) => Ok(p),
        Err(crate::base::paths::Refused::Outside) => Err(Diagnostic::error(
            Kind::Io,
            format!("{what}: `{}` is outside the model's folder", path.display()),
        )
        .at(span, "outside the model's folder")
        .with_note(format!(
            "data files a model names must lie inside {} (the root model's folder, or the nearest folder above it holding a file `{}`)",
            root.display(),
            crate::base::paths::DATA_ROOT_MARKER
        ))),
        Err(crate::base::paths::Refused::Io(e)) => {
            Err(Diagnostic::error(Kind::Io, format!("{what}: cannot read {}: {e}", path.display()))
                .at(span, "named here"))
        }
    }
}

/// Reads recording `index` of the model from `path`, as a stream: only the
/// columns the recording feeds (and its time and labels) are kept, and the
/// file is added to `sources` only if there is a problem to show in it.
pub fn load(model: &Model, index: usize, path: &Path, sources: &mut Sources) -> Result<Samples, Diagnostic> {
    let rec = &model.recordings[index];
    let io = |e: std::io::Error| {
        Diagnostic::error(Kind::Io, format!("cannot read recording `{}` from {}: {e}", rec.name, path.display()))
            .at(rec.span, "declared here")
    };
    let input = table::open(path).map_err(io)?;
    let format = Format { sep: Sep::Auto, skip: rec.skip, comments: false };
    let mut reader = table::Reader::new(input, format).map_err(io)?;
    let mut origin = Origin::file(path);
    let mut row = Row::default();
    if !reader.next_row(&mut row).map_err(io)? {
        let end = reader.bytes_read();
        return Err(Diagnostic::error(Kind::Data, format!("recording `{}` has no samples", rec.name)).at(
            origin.span(sources, end.saturating_sub(1)..end.max(1)),
            format!("after skipping {} line(s)", rec.skip),
        ));
    }
    // Without `columns`, the first row is the header.
    let names: Vec<String> = match &rec.columns {
        Some(cols) => cols.clone(),
        None => row.fields().map(|(f, _)| f.to_string()).collect(),
    };
    // A header naming a column twice would feed a channel from whichever
    // came first: refuse it, at both.
    if rec.columns.is_none() {
        let fields: Vec<(String, std::ops::Range<usize>)> = row.fields().map(|(f, r)| (f.to_string(), r)).collect();
        for (k, (name, at)) in fields.iter().enumerate() {
            if let Some((_, first)) = fields[..k].iter().find(|(n, _)| n == name) {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!("recording `{}` names column `{name}` twice", rec.name),
                )
                .at(origin.span(sources, at.clone()), "again")
                .with_label(origin.span(sources, first.clone()), "first here"));
            }
        }
    }
    let mut more = rec.columns.is_some() || reader.next_row(&mut row).map_err(io)?;
    let col = |name: &str| names.iter().position(|n| n == name);
    let need = |name: &str, what: &str| -> Result<usize, Diagnostic> {
        col(name).ok_or_else(|| {
            Diagnostic::error(Kind::Data, format!("recording `{}` has no column `{name}` ({what})", rec.name))
                .at(rec.span, "declared here")
                .with_note(format!("columns of {}: {}", path.display(), names.join(", ")))
        })
    };
    let mut data_cols: Vec<(usize, Vec<usize>)> = Vec::new();
    for (c, cols) in &rec.data {
        let idx = cols
            .iter()
            .map(|n| need(n, &format!("data of `{}`", model.channels[*c].name)))
            .collect::<Result<_, _>>()?;
        data_cols.push((*c, idx));
    }
    let time_col = match &rec.time {
        Some((n, scale)) => Some((need(n, "time")?, *scale)),
        None => None,
    };
    let label_col = match &rec.label {
        Some(n) => Some(need(n, "labels")?),
        None => None,
    };
    let mut values: Vec<(usize, Vec<Vec<f64>>)> =
        data_cols.iter().map(|(c, idx)| (*c, vec![Vec::new(); idx.len()])).collect();
    let mut times = Vec::new();
    let mut labels = Vec::new();
    let mut len = 0;
    // A field's span: its bytes, at least one.
    let cell = |r: std::ops::Range<usize>| r.start..r.end.max(r.start + 1);
    while more {
        if row.len() != names.len() {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("{} fields, expected {} ({})", row.len(), names.len(), names.join(", ")),
            )
            .at(origin.span(sources, cell(row.range())), format!("line {}", row.line())));
        }
        // A value in SI units; one finite as written may overflow once
        // scaled (`1e306` in km/s^2).
        let mut number = |k: usize, scale: f64| -> Result<f64, Diagnostic> {
            let s = row.get(k);
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() && (v * scale).is_finite() => Ok(v * scale),
                Ok(v) if v.is_finite() => Err(Diagnostic::error(
                    Kind::Data,
                    format!("`{s}` overflows when converted to SI units (column `{}`)", names[k]),
                )
                .at(origin.span(sources, cell(row.at(k))), "past the largest double (about 1.8e308) in SI units")),
                _ => Err(Diagnostic::error(Kind::Data, format!("`{s}` is not a measurement (column `{}`)", names[k]))
                    .at(origin.span(sources, cell(row.at(k))), "expected a finite number")),
            }
        };
        for ((c, idx), (_, out)) in data_cols.iter().zip(values.iter_mut()) {
            let scale = model.channels[*c].unit.scale;
            for (k, i) in idx.iter().enumerate() {
                out[k].push(number(*i, scale)?);
            }
        }
        if let Some((i, scale)) = time_col {
            times.push(number(i, scale)?);
        }
        if let Some(i) = label_col {
            labels.push(row.get(i).to_string());
        }
        len += 1;
        if len > MAX_SAMPLES {
            return Err(Diagnostic::error(Kind::Data, format!("more than {MAX_SAMPLES} samples"))
                .at(origin.span(sources, cell(row.range())), "here"));
        }
        more = reader.next_row(&mut row).map_err(io)?;
    }
    let dt = rec.rate.map(|r| 1.0 / r);
    let time = match (time_col, dt) {
        (Some(_), _) => Some(times),
        (None, Some(dt)) => Some((0..len).map(|k| k as f64 * dt).collect()),
        (None, None) => None,
    };
    Ok(Samples { path: path.to_path_buf(), len, time, dt, labels: label_col.map(|_| labels), channels: values })
}

/// One interval: samples `start..end` (end exclusive) and its label.
#[derive(Debug, Clone, PartialEq)]
pub struct Interval {
    pub label: String,
    pub start: usize,
    pub end: usize,
}

impl Interval {
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.end <= self.start
    }
}

/// The intervals one way of cutting the recording gives. A detector gives
/// one candidate per threshold; the stage keeps the best fit.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// The threshold multiplier, for detected intervals.
    pub threshold: Option<f64>,
    pub intervals: Vec<Interval>,
}

/// The candidates of interval set `set`.
pub fn candidates(
    model: &Model,
    set: usize,
    samples: &Samples,
    sources: &mut Sources,
) -> Result<Vec<Candidate>, Diagnostic> {
    let iv = &model.intervals[set];
    match &iv.source {
        IntervalSource::Labels { only } => {
            let Some(labels) = &samples.labels else {
                return Err(Diagnostic::bug("interval set by label on a recording without labels"));
            };
            let mut out: Vec<Interval> = Vec::new();
            for (i, l) in labels.iter().enumerate() {
                match out.last_mut() {
                    Some(last) if last.label == *l && last.end == i => last.end = i + 1,
                    _ => out.push(Interval { label: l.clone(), start: i, end: i + 1 }),
                }
            }
            // An empty label marks samples outside every interval (the
            // moves of a simulated recording).
            out.retain(|i| !i.label.is_empty());
            if let Some(only) = only {
                for l in only {
                    if !out.iter().any(|i| i.label == *l) {
                        let mut found: Vec<&str> = Vec::new();
                        for i in &out {
                            if !found.contains(&i.label.as_str()) {
                                found.push(&i.label);
                            }
                        }
                        return Err(Diagnostic::error(
                            Kind::Data,
                            format!("interval set `{}`: no sample is labelled `{l}`", iv.name),
                        )
                        .with_note(format!("the labels in the recording: {}", found.join(", ")))
                        .at(iv.span, "`only` lists it"));
                    }
                }
                out.retain(|i| only.contains(&i.label));
            }
            Ok(vec![Candidate { threshold: None, intervals: out }])
        }
        IntervalSource::File(path, span) => {
            let path = &confined(model, path, *span, &format!("the intervals of `{}`", iv.name))?;
            let io = |e: std::io::Error| {
                Diagnostic::error(
                    Kind::Io,
                    format!("cannot read the intervals of `{}` from {}: {e}", iv.name, path.display()),
                )
                .at(iv.span, "declared here")
            };
            let input = table::open(path).map_err(io)?;
            let intervals =
                interval_file(input, &mut Origin::file(path), sources, samples.len).map_err(|e| match e {
                    Failed::Io(e) => io(e),
                    Failed::Bad(d) => d,
                })?;
            Ok(vec![Candidate { threshold: None, intervals }])
        }
        IntervalSource::Detect { channel, settings } => {
            let Some((_, cols)) = samples.channels.iter().find(|(c, _)| c == channel) else {
                return Err(Diagnostic::bug("detector channel not in the recording"));
            };
            let t0 = samples.time.as_ref().and_then(|t| t.first().copied()).unwrap_or(0.0);
            let n_init = match &samples.time {
                Some(t) => t.iter().take_while(|x| **x - t0 < settings.init).count(),
                None => (settings.init as usize).min(samples.len),
            };
            if n_init < 2 {
                let d = Diagnostic::error(
                    Kind::Data,
                    format!("the initial still period of `{}` holds fewer than 2 samples", iv.name),
                )
                .at(iv.span, "detector declared here")
                .with_help("give the recording a rate or a time column, and `init` a length in seconds");
                return Err(d);
            }
            let reference = variance_norm(cols, 0, n_init);
            let var = sliding_variance_norm(cols, settings.window);
            let h = settings.window / 2;
            Ok(settings
                .thresholds
                .iter()
                .map(|k| Candidate { threshold: Some(*k), intervals: still_periods(&var, h, k * reference) })
                .collect())
        }
    }
}

enum Failed {
    Io(std::io::Error),
    Bad(Diagnostic),
}

/// `start` and `end` indices (end exclusive, 0-based, as Python slices):
/// two lines (starts, ends) or one `start, end` pair per line, the numbers
/// separated by commas, whitespace or both.
fn interval_file<R: BufRead>(
    input: R,
    origin: &mut Origin,
    sources: &mut Sources,
    n: usize,
) -> Result<Vec<Interval>, Failed> {
    let format = Format { sep: Sep::Comma, skip: 0, comments: false };
    let mut reader = table::Reader::new(input, format).map_err(Failed::Io)?;
    let mut rows: Vec<Vec<(f64, Range<usize>)>> = Vec::new();
    let mut line = Row::default();
    while reader.next_row(&mut line).map_err(Failed::Io)? {
        let mut row = Vec::new();
        for (field, at) in line.fields() {
            // A comma-separated field may hold several numbers apart by
            // whitespace; a quoted one starts a byte later.
            let first = at.start + usize::from(field.len() < at.len());
            let mut off = 0;
            for f in field.split(|c: char| c == ',' || c.is_whitespace()) {
                let r = first + off..first + off + f.len().max(1);
                off += f.len() + 1;
                if f.is_empty() {
                    continue;
                }
                match f.parse::<f64>() {
                    Ok(v) if v >= 0.0 && v == v.round() => row.push((v, r)),
                    _ => {
                        return Err(Failed::Bad(
                            Diagnostic::error(Kind::Data, format!("`{f}` is not a sample index"))
                                .at(origin.span(sources, r), "expected a whole number >= 0"),
                        ));
                    }
                }
            }
        }
        if !row.is_empty() {
            rows.push(row);
        }
    }
    type Pair = ((f64, Range<usize>), (f64, Range<usize>));
    let pairs: Vec<Pair> = if rows.len() == 2 && rows[0].len() == rows[1].len() && rows[0].len() != 2 {
        rows[0].iter().cloned().zip(rows[1].iter().cloned()).collect()
    } else if rows.iter().all(|r| r.len() == 2) {
        rows.iter().map(|r| (r[0].clone(), r[1].clone())).collect()
    } else {
        let s = origin.span(sources, 0..reader.bytes_read().clamp(1, 40));
        return Err(Failed::Bad(
            Diagnostic::error(
                Kind::Data,
                "an interval file holds two rows (starts, ends) or one `start, end` pair per line",
            )
            .at(s, "neither layout"),
        ));
    };
    let mut out = Vec::new();
    for (k, ((a, sa), (b, sb))) in pairs.into_iter().enumerate() {
        if b <= a {
            let (sb, sa) = (origin.span(sources, sb), origin.span(sources, sa));
            return Err(Failed::Bad(
                Diagnostic::error(Kind::Data, format!("interval {} ends before it starts", k + 1))
                    .at(sb, "end")
                    .with_label(sa, "start"),
            ));
        }
        if b as usize > n {
            return Err(Failed::Bad(
                Diagnostic::error(Kind::Data, format!("interval {} ends at sample {b}, after the last ({n})", k + 1))
                    .at(origin.span(sources, sb), "beyond the recording"),
            ));
        }
        out.push(Interval { label: (k + 1).to_string(), start: a as usize, end: b as usize });
    }
    Ok(out)
}

/// `|var|` of the components over samples `a..b` (variance with `n - 1`).
fn variance_norm(cols: &[Vec<f64>], a: usize, b: usize) -> f64 {
    let n = (b - a) as f64;
    cols.iter()
        .map(|c| {
            let m = c[a..b].iter().sum::<f64>() / n;
            let v = c[a..b].iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
            v * v
        })
        .sum::<f64>()
        .sqrt()
}

/// `|var|` over a centred window of `w` samples at every sample (NaN where
/// the window does not fit), in O(n) with running sums about the first
/// sample (which keeps the sums small).
fn sliding_variance_norm(cols: &[Vec<f64>], w: usize) -> Vec<f64> {
    let n = cols.first().map(|c| c.len()).unwrap_or(0);
    let h = w / 2;
    let mut out = vec![f64::NAN; n];
    if w > n {
        return out;
    }
    let mut acc = vec![0.0; n];
    for c in cols {
        let r = c[0];
        let (mut s, mut s2) = (0.0, 0.0);
        for x in &c[..w] {
            s += x - r;
            s2 += (x - r) * (x - r);
        }
        let wf = w as f64;
        for i in h..n - h {
            if i > h {
                let (add, drop) = (c[i + h] - r, c[i - h - 1] - r);
                s += add - drop;
                s2 += add * add - drop * drop;
            }
            let v = ((s2 - s * s / wf) / (wf - 1.0)).max(0.0);
            acc[i] += v * v;
        }
    }
    for i in h..n - h {
        out[i] = acc[i].sqrt();
    }
    out
}

/// Runs of samples whose windowed variance is below `threshold` (as imu_tk's
/// `staticIntervalsDetector`: an interval ends at the first sample at or
/// above the threshold; one still at the end closes `h` samples early).
fn still_periods(var: &[f64], h: usize, threshold: f64) -> Vec<Interval> {
    let n = var.len();
    let mut out = Vec::new();
    let mut start = None;
    for (i, v) in var.iter().enumerate().take(n.saturating_sub(h)).skip(h) {
        match start {
            None if *v < threshold => start = Some(i),
            Some(s) if *v >= threshold => {
                out.push(Interval { label: (out.len() + 1).to_string(), start: s, end: i });
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push(Interval { label: (out.len() + 1).to_string(), start: s, end: n - h });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// First principles: the running-sum variance equals the two-pass
    /// variance of each window.
    #[test]
    fn sliding_variance_matches_two_pass() {
        let c: Vec<f64> = (0..50).map(|k| ((k * 37 % 11) as f64) * 0.5 + 32768.0).collect();
        let cols = vec![c.clone(), c.iter().map(|x| -x).collect()];
        let v = sliding_variance_norm(&cols, 7);
        for (i, got) in v.iter().enumerate().take(47).skip(3) {
            let want = variance_norm(&cols, i - 3, i + 4);
            assert!((got - want).abs() < 1e-9 * want.max(1.0), "{i}: {got} vs {want}");
        }
        assert!(v[2].is_nan() && v[47].is_nan());
    }

    #[test]
    fn still_periods_follow_the_threshold() {
        let var = [f64::NAN, 0.1, 0.1, 5.0, 0.1, 0.1, 0.1, f64::NAN];
        let iv = still_periods(&var, 1, 1.0);
        assert_eq!(
            iv,
            vec![Interval { label: "1".into(), start: 1, end: 3 }, Interval { label: "2".into(), start: 4, end: 7 },]
        );
    }
}
