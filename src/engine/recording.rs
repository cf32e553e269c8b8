//! Recorded samples: reading a `recording`'s file and cutting it into the
//! intervals of an interval set (format and rules in docs/recordings.md).
//!
//! Files are comma- or whitespace-separated text, optionally gzip-compressed
//! (`.gz`), with `skip` lines first, then either a header line naming the
//! columns or (with `columns`) none. Every error points at the offending
//! line and column of the data file.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::{FileId, Sources, Span};
use crate::lang::model::{IntervalSource, Model};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Most samples a recording may hold.
const MAX_SAMPLES: usize = 50_000_000;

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

    pub fn feeds(&self, channel: usize) -> bool {
        self.channels.iter().any(|(c, _)| *c == channel)
    }
}

/// The recordings of a model, loaded once and shared (Monte Carlo threads,
/// repeated stages).
pub type Loaded = HashMap<usize, Arc<Samples>>;

/// Reads recording `index` of the model from `path`.
pub fn load(model: &Model, index: usize, path: &Path, sources: &mut Sources) -> Result<Samples, Diagnostic> {
    let rec = &model.recordings[index];
    let text = read_text(path).map_err(|e| {
        Diagnostic::error(Kind::Io, format!("cannot read recording `{}` from {}: {e}", rec.name, path.display()))
            .at(rec.span, "declared here")
    })?;
    let shown = path.display().to_string();
    let id = sources.add(path, shown, text.clone());
    parse(model, index, path, id, &text)
}

fn read_text(path: &Path) -> std::io::Result<String> {
    let bytes = std::fs::read(path)?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut s = String::new();
        flate2::read::GzDecoder::new(&bytes[..]).read_to_string(&mut s)?;
        Ok(s)
    } else {
        String::from_utf8(bytes).map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
    }
}

/// A line of the file with its byte offset.
struct Line<'t> {
    text: &'t str,
    start: usize,
    number: usize,
}

fn fields<'t>(line: &Line<'t>, comma: bool) -> Vec<(&'t str, usize)> {
    let mut out = Vec::new();
    if comma {
        let mut at = 0;
        for f in line.text.split(',') {
            let lead = f.len() - f.trim_start().len();
            out.push((f.trim(), line.start + at + lead));
            at += f.len() + 1;
        }
    } else {
        let mut at = 0;
        for f in line.text.split_whitespace() {
            let off = line.text[at..].find(f).map(|p| p + at).unwrap_or(at);
            out.push((f, line.start + off));
            at = off + f.len();
        }
    }
    out
}

fn parse(model: &Model, index: usize, path: &Path, file: FileId, text: &str) -> Result<Samples, Diagnostic> {
    let rec = &model.recordings[index];
    let span = |start: usize, len: usize| Span::new(file, start, start + len.max(1));
    let mut lines = Vec::new();
    let mut start = 0;
    for (n, raw) in text.split('\n').enumerate() {
        let t = raw.strip_suffix('\r').unwrap_or(raw);
        lines.push(Line { text: t, start, number: n + 1 });
        start += raw.len() + 1;
    }
    let mut body = lines.into_iter().skip(rec.skip).filter(|l| !l.text.trim().is_empty());
    let first = body.next().ok_or_else(|| {
        Diagnostic::error(Kind::Data, format!("recording `{}` has no samples", rec.name))
            .at(span(text.len().saturating_sub(1), 1), format!("after skipping {} line(s)", rec.skip))
    })?;
    let comma = first.text.contains(',');
    let (names, first_data): (Vec<String>, Option<Line>) = match &rec.columns {
        Some(cols) => (cols.clone(), Some(first)),
        None => (fields(&first, comma).iter().map(|(f, _)| f.to_string()).collect(), None),
    };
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
    for line in first_data.into_iter().chain(body) {
        let f = fields(&line, comma);
        if f.len() != names.len() {
            let d = Diagnostic::error(
                Kind::Data,
                format!("{} fields, expected {} ({})", f.len(), names.len(), names.join(", ")),
            )
            .at(span(line.start, line.text.len()), format!("line {}", line.number));
            return Err(d);
        }
        let number = |k: usize| -> Result<f64, Diagnostic> {
            let (s, at) = f[k];
            match s.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(Diagnostic::error(Kind::Data, format!("`{s}` is not a measurement (column `{}`)", names[k]))
                    .at(span(at, s.len()), "expected a finite number")),
            }
        };
        for ((c, idx), (_, out)) in data_cols.iter().zip(values.iter_mut()) {
            let scale = model.channels[*c].unit.scale;
            for (k, i) in idx.iter().enumerate() {
                out[k].push(number(*i)? * scale);
            }
        }
        if let Some((i, scale)) = time_col {
            times.push(number(i)? * scale);
        }
        if let Some(i) = label_col {
            labels.push(f[i].0.to_string());
        }
        len += 1;
        if len > MAX_SAMPLES {
            return Err(Diagnostic::error(Kind::Data, format!("more than {MAX_SAMPLES} samples"))
                .at(span(line.start, line.text.len()), "here"));
        }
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
        IntervalSource::File(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| {
                Diagnostic::error(
                    Kind::Io,
                    format!("cannot read the intervals of `{}` from {}: {e}", iv.name, path.display()),
                )
                .at(iv.span, "declared here")
            })?;
            let id = sources.add(path, path.display().to_string(), text.clone());
            let intervals = interval_file(&text, id, samples.len)?;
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

/// `start` and `end` indices (end exclusive, 0-based, as Python slices):
/// two lines (starts, ends) or one `start, end` pair per line.
fn interval_file(text: &str, file: FileId, n: usize) -> Result<Vec<Interval>, Diagnostic> {
    let mut rows: Vec<Vec<(f64, Span)>> = Vec::new();
    let mut at = 0;
    for raw in text.split('\n') {
        let line = raw.strip_suffix('\r').unwrap_or(raw);
        let mut row = Vec::new();
        let mut off = 0;
        for f in line.split(|c: char| c == ',' || c.is_whitespace()) {
            let s = Span::new(file, at + off, at + off + f.len().max(1));
            off += f.len() + 1;
            if f.is_empty() {
                continue;
            }
            match f.parse::<f64>() {
                Ok(v) if v >= 0.0 && v == v.round() => row.push((v, s)),
                _ => {
                    return Err(Diagnostic::error(Kind::Data, format!("`{f}` is not a sample index"))
                        .at(s, "expected a whole number >= 0"));
                }
            }
        }
        if !row.is_empty() {
            rows.push(row);
        }
        at += raw.len() + 1;
    }
    let pairs: Vec<((f64, Span), (f64, Span))> =
        if rows.len() == 2 && rows[0].len() == rows[1].len() && rows[0].len() != 2 {
            rows[0].iter().copied().zip(rows[1].iter().copied()).collect()
        } else if rows.iter().all(|r| r.len() == 2) {
            rows.iter().map(|r| (r[0], r[1])).collect()
        } else {
            let s = Span::new(file, 0, text.len().clamp(1, 40));
            return Err(Diagnostic::error(
                Kind::Data,
                "an interval file holds two rows (starts, ends) or one `start, end` pair per line",
            )
            .at(s, "neither layout"));
        };
    let mut out = Vec::new();
    for (k, ((a, sa), (b, sb))) in pairs.into_iter().enumerate() {
        if b <= a {
            return Err(Diagnostic::error(Kind::Data, format!("interval {} ends before it starts", k + 1))
                .at(sb, "end")
                .with_label(sa, "start"));
        }
        if b as usize > n {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("interval {} ends at sample {b}, after the last ({n})", k + 1),
            )
            .at(sb, "beyond the recording"));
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
