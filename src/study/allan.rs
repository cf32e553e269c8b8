//! Noise identification: the overlapping Allan deviation of an evenly
//! sampled series and the three noise terms fitted to it (`calc noise`).
//!
//! **The deviation.** For `N` samples `y` at rate `r` (interval `t0 = 1 /
//! r`) and a cluster of `m` samples (`tau = m t0`), the phase is `x_0 = 0`,
//! `x_k = t0 sum_{j<k} (y_j - mean(y))`, and
//!
//! ```text
//! ADEV^2(tau) = sum_{i=0}^{n-1} (x_{i+2m} - 2 x_{i+m} + x_i)^2 / (2 n tau^2),   n = N + 1 - 2m
//! ```
//!
//! (NIST SP 1065 eq. 11), computed the way allantools' `oadev(data_type =
//! "freq")` computes it: the mean taken out first, then the cumulative sum.
//! Each term is the difference of the averages of two adjacent clusters of
//! `m` samples.
//!
//! **The grid.** `m = 1, 2, 4, ...` up to `N / 4` (octave spacing, as
//! allantools' `"octave"`; the bound is the stop ratio 4 that Stable32 uses
//! for the overlapping deviation, so every tau has at least four
//! independent clusters).
//!
//! **Confidence.** The relative standard deviation of one ADEV value is
//! taken as `1 / sqrt(2 (K - 1))` with `K = floor(N / m)` independent
//! clusters (IEEE Std 952-1997, Annex C; El-Sheimy, Hou and Niu, IEEE
//! Trans. Instrum. Meas. 57(1), 2008, eq. 11). For the overlapping
//! estimator it is conservative.
//!
//! **The terms** (IEEE Std 952-1997, Annex C), each fitted on the part of
//! the curve where its slope dominates. The local slope of a point is that
//! of the log-log line through its neighbours (one-sided at the ends). A
//! slope within 1/4 of -1/2 is white noise (closer to it than to
//! quantisation's -1 or the flat 0), within 1/4 of 0 flat, within 1/4
//! of +1/2 a random walk.
//!
//! The flat part is the run of consecutive flat points that reaches
//! lowest (a flat run in the sparse tail, where few clusters make the curve
//! scatter, does not count when the curve was lower before).
//!
//! - white noise `N`: the line `ADEV = N / sqrt(tau)` fitted by least
//!   squares on log ADEV (slope fixed at -1/2, each point weighted by its
//!   confidence) to the white-noise points before the flat part; `N` is its
//!   value at `tau = 1 s`, in the series' unit times `sqrt(s)` (a density,
//!   unit/sqrt(Hz));
//! - bias instability `B`: the lowest point of the flat part divided by `sqrt(2 ln 2 /
//!   pi) = 0.6643` (without a flat point, where the curve only falls or
//!   only rises, it is not determined);
//! - random walk `K`: the line `ADEV = K sqrt(tau / 3)` fitted the same way
//!   to the random-walk points after the flat part; `K` is its value at
//!   `tau = 3 s`, in unit per `sqrt(s)`. (The fit uses the exact deviation
//!   of a sampled walk, [`walk_shape`], which differs from the line by
//!   22 % at one sample per cluster and by under 0.5 % from eight on.)
//!
//! The points of one segment overlap the same samples and are far from
//! independent, so a term's relative uncertainty is that of its
//! best-determined point, not that point's divided by the square root of
//! the number of points.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::units::Unit;
use crate::engine::recording::Samples;
use crate::lang::ir::Input;
use crate::lang::ir::interp::{F64, Interp};
use crate::lang::model::Model;
use std::ops::Range;

/// `sqrt(2 ln 2 / pi)`: the flat floor of the ADEV of a bias instability
/// (flicker) `B` is `B` times this (IEEE Std 952-1997, Table C.2).
pub const FLICKER_FLOOR: f64 = 0.664_282_466_242_403_3;

/// The fewest samples a series must have: four, for one cluster of one
/// sample with four independent clusters.
pub const MIN_SAMPLES: usize = 4;

/// A slope closer to a noise term's slope than this belongs to its segment.
pub const SLOPE_TOLERANCE: f64 = 0.25;

/// One point of the curve.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Samples per cluster.
    pub m: usize,
    /// The cluster time `m / rate`, s.
    pub tau: f64,
    /// The overlapping Allan deviation, in the series' unit.
    pub adev: f64,
    /// Terms of the overlapping sum, `N + 1 - 2m`.
    pub terms: usize,
    /// Independent clusters, `floor(N / m)`.
    pub clusters: usize,
    /// Relative standard deviation of `adev`, `1 / sqrt(2 (clusters - 1))`.
    pub rel_sigma: f64,
}

/// The cluster sizes `1, 2, 4, ...` up to `n / 4`.
pub fn octave_grid(n: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut m = 1usize;
    while m <= n / 4 {
        out.push(m);
        m *= 2;
    }
    out
}

/// The overlapping Allan deviation of `y`, sampled at `rate` Hz, at the
/// cluster sizes `ms` (each at least 1 and with at least one term, `2m <=
/// N`).
pub fn oadev(y: &[f64], rate: f64, ms: &[usize]) -> Result<Vec<Point>, Diagnostic> {
    let n = y.len();
    if !(rate.is_finite() && rate > 0.0) {
        return Err(Diagnostic::error(Kind::Data, format!("the sample rate must be positive and finite, not {rate}")));
    }
    if let Some(bad) = y.iter().find(|v| !v.is_finite()) {
        return Err(Diagnostic::error(Kind::Data, format!("the series holds a value that is not finite ({bad})")));
    }
    if let Some(m) = ms.iter().find(|m| **m == 0 || 2 * **m > n) {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("a cluster of {m} samples does not fit twice into {n} samples"),
        ));
    }
    let dt = 1.0 / rate;
    let mean = y.iter().sum::<f64>() / n as f64;
    let mut x = Vec::with_capacity(n + 1);
    x.push(0.0);
    let mut acc = 0.0;
    for v in y {
        acc += v - mean;
        x.push(acc * dt);
    }
    Ok(ms
        .iter()
        .map(|&m| {
            let terms = n + 1 - 2 * m;
            let s: f64 = (0..terms)
                .map(|i| {
                    let v = x[i + 2 * m] - 2.0 * x[i + m] + x[i];
                    v * v
                })
                .sum();
            let tau = m as f64 * dt;
            let clusters = n / m;
            Point {
                m,
                tau,
                adev: (s / (2.0 * terms as f64)).sqrt() / tau,
                terms,
                clusters,
                rel_sigma: rel_sigma(clusters),
            }
        })
        .collect())
}

/// `1 / sqrt(2 (K - 1))`, infinite for a single cluster.
fn rel_sigma(clusters: usize) -> f64 {
    if clusters < 2 { f64::INFINITY } else { 1.0 / (2.0 * (clusters as f64 - 1.0)).sqrt() }
}

/// A fitted noise term.
#[derive(Debug, Clone, PartialEq)]
pub struct Term {
    /// In the series' unit times `s^(1/2)` (white noise), the unit
    /// (instability) or the unit per `s^(1/2)` (random walk).
    pub value: f64,
    /// Its standard deviation, same unit.
    pub sigma: f64,
    /// The cluster times of the points it was fitted on, s.
    pub tau_from: f64,
    pub tau_to: f64,
    /// How many points.
    pub points: usize,
}

/// The three terms; `None` where the curve has no part they dominate.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Fit {
    pub white: Option<Term>,
    pub instability: Option<Term>,
    pub walk: Option<Term>,
}

/// The local log-log slope of every point.
pub fn slopes(points: &[Point]) -> Vec<f64> {
    let l = |p: &Point| (p.tau.ln(), p.adev.ln());
    (0..points.len())
        .map(|i| {
            if points.len() < 2 {
                return f64::NAN;
            }
            let a = l(&points[i.saturating_sub(1)]);
            let b = l(&points[(i + 1).min(points.len() - 1)]);
            (b.1 - a.1) / (b.0 - a.0)
        })
        .collect()
}

/// Fits the three terms to a curve (see the module documentation).
pub fn fit(points: &[Point]) -> Fit {
    let usable: Vec<&Point> = points.iter().filter(|p| p.adev > 0.0 && p.rel_sigma.is_finite()).collect();
    if usable.len() < 2 {
        return Fit::default();
    }
    let pts: Vec<Point> = usable.into_iter().cloned().collect();
    let s = slopes(&pts);
    let n = pts.len();
    let is_white = |i: usize| (s[i] + 0.5).abs() <= SLOPE_TOLERANCE;
    let is_walk = |i: usize| (s[i] - 0.5).abs() <= SLOPE_TOLERANCE;
    // The flat part: of the runs of consecutive flat points, the one that
    // reaches lowest (a run in the sparse tail is only scatter).
    let mut runs: Vec<Vec<usize>> = Vec::new();
    for i in (0..n).filter(|i| s[*i].abs() <= SLOPE_TOLERANCE) {
        match runs.last_mut() {
            Some(r) if r.last() == Some(&(i - 1)) => r.push(i),
            _ => runs.push(vec![i]),
        }
    }
    let low = |r: &Vec<usize>| r.iter().map(|i| pts[*i].adev).fold(f64::INFINITY, f64::min);
    let flat: Vec<usize> = runs.into_iter().min_by(|a, b| low(a).total_cmp(&low(b))).unwrap_or_default();
    let (white, walk): (Vec<usize>, Vec<usize>) = match (flat.first(), flat.last()) {
        (Some(&a), Some(&b)) => {
            ((0..a).filter(|i| is_white(*i)).collect(), (b + 1..n).filter(|i| is_walk(*i)).collect())
        }
        _ => {
            let white: Vec<usize> = (0..n).filter(|i| is_white(*i)).collect();
            let after = white.last().map_or(0, |l| l + 1);
            (white, (after..n).filter(|i| is_walk(*i)).collect())
        }
    };
    // A fixed-slope line through points i: log value = weighted mean of
    // log(adev / shape(tau)).
    let line = |idx: &[usize], shape: &dyn Fn(&Point) -> f64| -> Option<Term> {
        if idx.is_empty() {
            return None;
        }
        let (mut sw, mut swl) = (0.0, 0.0);
        for &i in idx {
            let w = 1.0 / (pts[i].rel_sigma * pts[i].rel_sigma);
            sw += w;
            swl += w * (pts[i].adev / shape(&pts[i])).ln();
        }
        let value = (swl / sw).exp();
        let rel = idx.iter().map(|i| pts[*i].rel_sigma).fold(f64::INFINITY, f64::min);
        Some(Term {
            value,
            sigma: value * rel,
            tau_from: pts[idx[0]].tau,
            tau_to: pts[idx[idx.len() - 1]].tau,
            points: idx.len(),
        })
    };
    let instability = flat.iter().copied().min_by(|a, b| pts[*a].adev.total_cmp(&pts[*b].adev)).map(|i| {
        let value = pts[i].adev / FLICKER_FLOOR;
        Term {
            value,
            sigma: value * pts[i].rel_sigma,
            tau_from: pts[flat[0]].tau,
            tau_to: pts[flat[flat.len() - 1]].tau,
            points: flat.len(),
        }
    });
    Fit { white: line(&white, &|p| 1.0 / p.tau.sqrt()), instability, walk: line(&walk, &walk_shape) }
}

/// The Allan deviation of a random walk of unit `K` sampled every `t0 =
/// tau / m`: `sqrt(tau / 3 + t0^2 / (6 tau))`. (The difference of two
/// adjacent cluster means weighs the steps of the first cluster by `(i -
/// 1) / m` and of the second by `(m - i + 1) / m`, so `ADEV^2 = q^2 (2 m^2 +
/// 1) / (6 m)` for steps of standard deviation `q = K sqrt(t0)`.) It tends
/// to `sqrt(tau / 3)`; fitting with it keeps the short clusters, where a
/// sampled walk looks partly white, from biasing `K`.
pub fn walk_shape(p: &Point) -> f64 {
    let t0 = p.tau / p.m as f64;
    (p.tau / 3.0 + t0 * t0 / (6.0 * p.tau)).sqrt()
}

/// One series analysed.
#[derive(Debug, Clone, PartialEq)]
pub struct Analysis {
    pub samples: usize,
    pub rate: f64,
    pub mean: f64,
    pub points: Vec<Point>,
    pub fit: Fit,
}

/// The curve on the octave grid and its fit.
pub fn analyse(y: &[f64], rate: f64) -> Result<Analysis, Diagnostic> {
    if y.len() < MIN_SAMPLES {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("{} samples are too few for an Allan deviation (at least {MIN_SAMPLES})", y.len()),
        ));
    }
    let points = oadev(y, rate, &octave_grid(y.len()))?;
    let fit = fit(&points);
    Ok(Analysis { samples: y.len(), rate, mean: y.iter().sum::<f64>() / y.len() as f64, points, fit })
}

/// The sample rate of evenly spaced times: `(n - 1) / (t_last - t_first)`.
/// Refuses times that go backwards or a gap of more than twice the mean
/// interval (the deviation assumes evenly spaced samples), naming the
/// sample (0-based, counted from `offset`).
pub fn rate_of(times: &[f64], offset: usize) -> Result<f64, Diagnostic> {
    if times.len() < 2 {
        return Err(Diagnostic::error(Kind::Data, "fewer than 2 samples: no sample rate"));
    }
    let span = times[times.len() - 1] - times[0];
    let mean = span / (times.len() - 1) as f64;
    if !(mean.is_finite() && mean > 0.0 && span.is_finite()) {
        return Err(Diagnostic::error(Kind::Data, "the sample times do not increase"));
    }
    for (k, w) in times.windows(2).enumerate() {
        let d = w[1] - w[0];
        if d <= 0.0 || d > 2.0 * mean {
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "the samples are not evenly spaced: {d} s from sample {} to {} (the mean interval is {mean} s)",
                    offset + k,
                    offset + k + 1
                ),
            )
            .with_help(
                "an Allan deviation needs evenly spaced samples: choose a stretch without gaps (--from, --to)",
            ));
        }
    }
    Ok((times.len() - 1) as f64 / span)
}

/// What one series is: a component of a measured channel, or of a
/// `correct` declaration evaluated on every sample (with a calibration's
/// parameter values).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Channel { channel: usize, component: usize },
    Correction { correction: usize, component: usize },
}

/// One series of a recording, analysed.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesNoise {
    pub source: Source,
    /// The channel's or correction's name.
    pub group: String,
    /// `NAME[x]`, or `NAME` for a scalar.
    pub name: String,
    /// The unit of the channel (its data) or the correction (its output):
    /// what the report shows values in; the analysis itself is in SI.
    pub unit: Unit,
    pub analysis: Analysis,
}

/// The analysed stretch of one recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingNoise {
    pub recording: usize,
    /// Samples `start..end` (0-based, end exclusive).
    pub start: usize,
    pub end: usize,
    /// Their times from the recording's first sample, s.
    pub t_from: f64,
    pub t_to: f64,
    pub rate: f64,
    pub series: Vec<SeriesNoise>,
}

/// The samples of `samples` whose time since the first sample is in
/// `[from, to)` (all of them without bounds).
pub fn window(samples: &Samples, from: Option<f64>, to: Option<f64>) -> Result<Range<usize>, Diagnostic> {
    let Some(t) = &samples.time else {
        return Err(Diagnostic::error(
            Kind::Data,
            format!(
                "{} has no sample times: its recording declares neither a time column nor a rate",
                samples.path.display()
            ),
        ));
    };
    let t0 = t.first().copied().unwrap_or(0.0);
    let a = from.map_or(0, |f| t.iter().take_while(|x| **x - t0 < f).count());
    let b = to.map_or(t.len(), |e| t.iter().take_while(|x| **x - t0 < e).count());
    if b <= a {
        return Err(Diagnostic::error(
            Kind::Data,
            format!(
                "no samples of {} between {} s and {} s after its first sample ({} samples over {} s)",
                samples.path.display(),
                from.unwrap_or(0.0),
                to.map_or("the end".to_string(), |x| x.to_string()),
                t.len(),
                t.last().map_or(0.0, |l| l - t0)
            ),
        ));
    }
    Ok(a..b)
}

/// The series `sources` of samples `range` of recording `recording`,
/// analysed. `values` (parameter values in slot order) are needed for
/// corrections.
pub fn analyse_recording(
    model: &Model,
    recording: usize,
    samples: &Samples,
    range: Range<usize>,
    sources: &[Source],
    values: Option<&[f64]>,
) -> Result<RecordingNoise, Diagnostic> {
    let t = samples.time.as_deref().unwrap_or_default();
    let times = &t[range.clone()];
    let rate = match samples.dt {
        Some(dt) => 1.0 / dt,
        None => rate_of(times, range.start)?,
    };
    let t0 = t.first().copied().unwrap_or(0.0);
    let mut series = Vec::new();
    for &src in sources {
        let (group, name, unit, y) = match src {
            Source::Channel { channel, component } => {
                let ch = &model.channels[channel];
                let Some((_, cols)) = samples.channels.iter().find(|(c, _)| *c == channel) else {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!("recording `{}` does not feed `{}`", model.recordings[recording].name, ch.name),
                    ));
                };
                let y = cols.get(component).map(|c| c[range.clone()].to_vec()).unwrap_or_default();
                (ch.name.clone(), ch.component_name(component), ch.unit.clone(), y)
            }
            Source::Correction { correction, component } => {
                let c = &model.corrections[correction];
                let Some(values) = values else {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!("`correct {}` needs parameter values: give a calibration file", c.name),
                    ));
                };
                let y = corrected(model, correction, component, values, samples, range.clone())?;
                let name =
                    if c.labels.is_empty() { c.name.clone() } else { format!("{}[{}]", c.name, c.labels[component]) };
                (c.name.clone(), name, c.unit.clone(), y)
            }
        };
        let analysis = analyse(&y, rate).map_err(|d| {
            let msg = format!("{name}: {}", d.message);
            Diagnostic { message: msg, ..d }
        })?;
        series.push(SeriesNoise { source: src, group, name, unit, analysis });
    }
    Ok(RecordingNoise {
        recording,
        start: range.start,
        end: range.end,
        t_from: times.first().map_or(0.0, |x| x - t0),
        t_to: times.last().map_or(0.0, |x| x - t0),
        rate,
        series,
    })
}

/// Component `k` of correction `c` at every sample of `range`, in SI.
fn corrected(
    model: &Model,
    c: usize,
    k: usize,
    values: &[f64],
    samples: &Samples,
    range: Range<usize>,
) -> Result<Vec<f64>, Diagnostic> {
    let corr = &model.corrections[c];
    crate::engine::recording::correction_inputs(model, c, samples)?;
    let sample = std::cell::Cell::new(0usize);
    let inputs = |i: Input| match i {
        Input::Param(s) => values.get(s).copied(),
        Input::Channel(ch, j) => samples.value(ch, j, sample.get()),
        _ => None,
    };
    let mut emit = F64 { inputs };
    let mut it = Interp::new(&mut emit, model.env());
    let mut out = Vec::with_capacity(range.len());
    for i in range {
        sample.set(i);
        it.reset_lets();
        let v = it.eval(&corr.expr).map_err(|e| Diagnostic::bug(format!("correct {}: {e:?}", corr.name)))?;
        match v.elems().get(k) {
            Some(x) if x.is_finite() => out.push(*x),
            Some(x) => {
                return Err(Diagnostic::error(Kind::Data, format!("`correct {}` is {x} at sample {i}", corr.name))
                    .at(corr.span, "declared here"));
            }
            None => return Err(Diagnostic::bug(format!("correct {} has no component {k}", corr.name))),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_stops_at_a_quarter() {
        assert_eq!(octave_grid(3), Vec::<usize>::new());
        assert_eq!(octave_grid(4), vec![1]);
        assert_eq!(octave_grid(100), vec![1, 2, 4, 8, 16]);
    }

    #[test]
    fn alternating_series_by_hand() {
        // y = +1, -1, +1, -1 at 1 Hz: every pair of adjacent single samples
        // differs by 2, so ADEV(1 s) = sqrt(4 / 2) = sqrt(2); two-sample
        // clusters both average 0, so ADEV(2 s) = 0.
        let p = oadev(&[1.0, -1.0, 1.0, -1.0], 1.0, &[1, 2]).unwrap();
        assert!((p[0].adev - 2f64.sqrt()).abs() < 1e-15);
        assert_eq!(p[0].terms, 3);
        assert!(p[1].adev.abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert!(oadev(&[1.0, 2.0], 1.0, &[2]).is_err());
        assert!(oadev(&[1.0, f64::NAN, 2.0], 1.0, &[1]).is_err());
        assert!(oadev(&[1.0, 2.0], 0.0, &[1]).is_err());
        assert!(analyse(&[1.0, 2.0, 3.0], 1.0).is_err());
        assert!(rate_of(&[0.0, 1.0, 1.0], 0).is_err());
        assert!(rate_of(&[0.0, 1.0, 2.0, 10.0], 0).is_err());
        assert_eq!(fit(&[]), Fit::default());
    }
}
