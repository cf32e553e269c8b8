//! `calc noise`: the Allan deviations and fitted noise terms of
//! [`crate::study::allan`] as JSON, as text tables, and as `noise SIGMA at
//! RATE` lines to paste into a model. Formatting only.

use crate::base::fmt::{g, table};
use crate::lang::model::Model;
use crate::study::allan::{RecordingNoise, SeriesNoise, Source, Term};
use serde::{Deserialize, Serialize};

/// The JSON document of `calc noise --format json` (docs/noise.md); `calc
/// export --noise` reads it back.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NoiseReport {
    pub format: String,
    pub model: String,
    pub recordings: Vec<RecordingReport>,
    /// `noise SIGMA at RATE` lines, one per channel or correction.
    pub noise_lines: Vec<String>,
}

/// Always `calc-noise`: what [`NoiseReport::parse`] accepts.
pub const FORMAT: &str = "calc-noise";

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RecordingReport {
    pub name: String,
    pub path: String,
    /// Samples `start..end`, 0-based, end exclusive.
    pub start: usize,
    pub end: usize,
    /// Times of the first and last sample used, from the recording's first sample, s.
    pub from_s: f64,
    pub to_s: f64,
    pub samples: usize,
    pub rate_hz: f64,
    pub series: Vec<SeriesReport>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SeriesReport {
    /// `acc[x]`.
    pub name: String,
    /// The channel or correction: `acc`.
    pub group: String,
    /// `channel` or `correct`.
    pub kind: String,
    /// The unit values are shown in, and its size in SI.
    pub unit: String,
    pub scale: f64,
    pub mean: f64,
    pub points: Vec<PointReport>,
    /// White noise N (unit/sqrt(Hz)), bias instability B (unit), random
    /// walk K (unit/s/sqrt(Hz)); null where not determined.
    pub white: Option<TermReport>,
    pub instability: Option<TermReport>,
    pub walk: Option<TermReport>,
    /// `N * sqrt(rate)`: the standard deviation of one sample at the rate
    /// (what `measure ... noise SIGMA at RATE` means), in `unit`.
    pub sample_sigma: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PointReport {
    pub tau: f64,
    pub m: usize,
    /// In `unit`.
    pub adev: f64,
    pub adev_si: f64,
    pub clusters: usize,
    pub rel_sigma: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TermReport {
    pub value: f64,
    pub sigma: f64,
    pub unit: String,
    pub value_si: f64,
    pub sigma_si: f64,
    /// The cluster times of the points fitted, s.
    pub tau_from: f64,
    pub tau_to: f64,
    pub points: usize,
}

fn term(t: &Option<Term>, scale: f64, unit: String) -> Option<TermReport> {
    t.as_ref().map(|t| TermReport {
        value: t.value / scale,
        sigma: t.sigma / scale,
        unit,
        value_si: t.value,
        sigma_si: t.sigma,
        tau_from: t.tau_from,
        tau_to: t.tau_to,
        points: t.points,
    })
}

/// The unit of a white-noise density of a series in `u`.
pub fn white_unit(u: &str) -> String {
    format!("{u}/sqrt(Hz)")
}

/// The unit of a random walk of a series in `u`.
pub fn walk_unit(u: &str) -> String {
    format!("{u}/s/sqrt(Hz)")
}

fn series(s: &SeriesNoise, rate: f64) -> SeriesReport {
    let u = &s.unit;
    let a = &s.analysis;
    SeriesReport {
        name: s.name.clone(),
        group: s.group.clone(),
        kind: match s.source {
            Source::Channel { .. } => "channel",
            Source::Correction { .. } => "correct",
        }
        .into(),
        unit: u.text.clone(),
        scale: u.scale,
        mean: a.mean / u.scale,
        points: a
            .points
            .iter()
            .map(|p| PointReport {
                tau: p.tau,
                m: p.m,
                adev: p.adev / u.scale,
                adev_si: p.adev,
                clusters: p.clusters,
                rel_sigma: p.rel_sigma,
            })
            .collect(),
        white: term(&a.fit.white, u.scale, white_unit(&u.text)),
        instability: term(&a.fit.instability, u.scale, u.text.clone()),
        walk: term(&a.fit.walk, u.scale, walk_unit(&u.text)),
        sample_sigma: a.fit.white.as_ref().map(|w| w.value * rate.sqrt() / u.scale),
    }
}

impl NoiseReport {
    pub fn new(model: &Model, results: &[(RecordingNoise, String)]) -> NoiseReport {
        let recordings: Vec<RecordingReport> = results
            .iter()
            .map(|(r, path)| RecordingReport {
                name: model.recordings[r.recording].name.clone(),
                path: path.clone(),
                start: r.start,
                end: r.end,
                from_s: r.t_from,
                to_s: r.t_to,
                samples: r.end - r.start,
                rate_hz: r.rate,
                series: r.series.iter().map(|s| series(s, r.rate)).collect(),
            })
            .collect();
        let noise_lines = recordings.iter().flat_map(noise_lines).collect();
        NoiseReport { format: FORMAT.into(), model: model.name.clone(), recordings, noise_lines }
    }

    /// Reads a report back (`calc export --noise`).
    pub fn parse(text: &str) -> Result<NoiseReport, String> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON ({e})"))?;
        if v.get("format").and_then(|f| f.as_str()) != Some(FORMAT) {
            return Err(format!("not a `calc noise --format json` document (no \"format\": \"{FORMAT}\")"));
        }
        serde_json::from_value(v).map_err(|e| format!("a `{FORMAT}` document with a wrong field: {e}"))
    }

    /// The text form: per recording, the fitted terms, the curve, and the
    /// lines to paste.
    pub fn render(&self) -> String {
        let mut out = String::new();
        for r in &self.recordings {
            out.push_str(&format!(
                "recording {}: samples {}..{} ({} s to {} s after its first), {} samples at {} Hz, {}\n",
                r.name,
                r.start,
                r.end,
                g(r.from_s, 6),
                g(r.to_s, 6),
                r.samples,
                g(r.rate_hz, 6),
                r.path
            ));
            let head: Vec<String> = [
                "series",
                "unit",
                "white N",
                "1-sigma",
                "tau (s)",
                "instability B",
                "1-sigma",
                "tau (s)",
                "random walk K",
                "1-sigma",
                "tau (s)",
                "sample sigma",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            let cells = |t: &Option<TermReport>| -> [String; 3] {
                match t {
                    Some(t) => [
                        g(t.value, 4),
                        g(t.sigma, 2),
                        if t.points == 1 {
                            g(t.tau_from, 3)
                        } else {
                            format!("{}-{}", g(t.tau_from, 3), g(t.tau_to, 3))
                        },
                    ],
                    None => ["-".into(), "-".into(), "-".into()],
                }
            };
            let rows: Vec<Vec<String>> = r
                .series
                .iter()
                .map(|s| {
                    let mut row = vec![s.name.clone(), s.unit.clone()];
                    row.extend(cells(&s.white));
                    row.extend(cells(&s.instability));
                    row.extend(cells(&s.walk));
                    row.push(s.sample_sigma.map_or("-".into(), |x| g(x, 4)));
                    row
                })
                .collect();
            out.push_str(&table(&head, &rows));
            out.push_str(
                "  N in unit/sqrt(Hz) (the -1/2 line at tau = 1 s), B in unit (the lowest flat point / 0.664), K in \
                 unit/s/sqrt(Hz) (the +1/2 line at tau = 3 s); sample sigma = N * sqrt(rate)\n\n",
            );
            // The curves, one column per series.
            let mut head = vec!["tau (s)".to_string(), "clusters".to_string()];
            head.extend(r.series.iter().map(|s| format!("{} ({})", s.name, s.unit)));
            let n = r.series.iter().map(|s| s.points.len()).max().unwrap_or(0);
            let rows: Vec<Vec<String>> = (0..n)
                .map(|k| {
                    let first = r.series.iter().find_map(|s| s.points.get(k));
                    let mut row = vec![
                        first.map_or("-".into(), |p| g(p.tau, 4)),
                        first.map_or("-".into(), |p| p.clusters.to_string()),
                    ];
                    row.extend(r.series.iter().map(|s| s.points.get(k).map_or("-".into(), |p| g(p.adev, 4))));
                    row
                })
                .collect();
            out.push_str("overlapping Allan deviation\n");
            out.push_str(&table(&head, &rows));
            out.push('\n');
        }
        if !self.noise_lines.is_empty() {
            out.push_str("to paste into the model (per-sample sigma at the rate, the largest component):\n");
            for l in &self.noise_lines {
                out.push_str(&format!("  {l}\n"));
            }
        }
        out
    }
}

/// One `noise SIGMA at RATE` line per channel or correction of a
/// recording: the largest component's sample sigma, the others in a
/// comment.
fn noise_lines(r: &RecordingReport) -> Vec<String> {
    let mut groups: Vec<&str> = Vec::new();
    for s in &r.series {
        if !groups.contains(&s.group.as_str()) {
            groups.push(&s.group);
        }
    }
    groups
        .into_iter()
        .filter_map(|grp| {
            let members: Vec<&SeriesReport> = r.series.iter().filter(|s| s.group == grp).collect();
            let sigmas: Vec<(String, f64)> =
                members.iter().filter_map(|s| s.sample_sigma.map(|x| (s.name.clone(), x))).collect();
            let largest = sigmas.iter().map(|(_, x)| *x).fold(f64::NAN, f64::max);
            if !largest.is_finite() {
                return None;
            }
            let unit = &members[0].unit;
            let sigma = if unit == "1" { g(largest, 3) } else { format!("{} {unit}", g(largest, 3)) };
            let each: Vec<String> = sigmas.iter().map(|(n, x)| format!("{n} {}", g(*x, 3))).collect();
            let kind = if members[0].kind == "correct" { " (correct)" } else { "" };
            Some(format!("noise {sigma} at {} Hz    # {grp}{kind}: {}", g(r.rate_hz, 5), each.join(", ")))
        })
        .collect()
}
