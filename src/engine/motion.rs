//! Simulated recordings (`recording NAME on SCHEDULE { rate R  move T }`):
//! the positions of a schedule visited in order, each held for its dwell
//! time, with a smooth move from one position to the next; every sample
//! of every channel the recording feeds is the channel's model at the
//! truth, at the controls of that instant, plus white noise.
//!
//! A move from control values `a` to `b` over `T` seconds follows
//! `c(t) = a + (b - a) s(t / T)` with `s(u) = u - sin(2 pi u) / (2 pi)`:
//! rate and acceleration start and end at zero, so a rate integrated from
//! the samples with rates linear between them (`rotation`) makes no error
//! of order one at the ends of a move. `der(c)` is `(b - a) s'(t / T) / T`
//! during a move and zero during a hold.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::noise::{RowNormals, Stream};
use crate::engine::data::ChannelLayout;
use crate::engine::recording::{MAX_SAMPLES, Samples, sample_sigma};
use crate::engine::tape::Tape;
use crate::lang::ir::Input;
use crate::lang::model::{MOTION_LABEL, MOTION_TIME, Model, Noise};
use std::f64::consts::TAU;

/// The noise of channel `c` in a simulated recording: the model's
/// `simulate` block, else the channel's declaration.
pub(crate) fn recording_noise(model: &Model, c: usize) -> Option<&Noise> {
    model.simulate.noise.iter().find(|(k, _)| *k == c).map(|(_, n)| n).or(model.channels[c].noise.as_ref())
}

/// Where the controls are at one instant.
struct Pose {
    /// The schedule row held, or `None` during a move.
    row: Option<usize>,
    /// Control values and rates, by control.
    values: Vec<f64>,
    rates: Vec<f64>,
}

/// The schedule's positions in time.
struct Profile<'m> {
    model: &'m Model,
    schedule: usize,
    move_time: f64,
    /// Start of each row's hold, and of the move after it.
    starts: Vec<f64>,
    total: f64,
}

impl<'m> Profile<'m> {
    fn new(model: &'m Model, schedule: usize, move_time: f64) -> Result<Profile<'m>, Diagnostic> {
        let sc = &model.schedules[schedule];
        let mut starts = Vec::with_capacity(sc.rows.len());
        let mut t = 0.0;
        for (k, row) in sc.rows.iter().enumerate() {
            let Some(d) = row.dwell else {
                return Err(Diagnostic::bug(format!("row `{}` without a dwell time in a motion", row.label)));
            };
            if k > 0 {
                t += move_time;
            }
            starts.push(t);
            t += d;
        }
        Ok(Profile { model, schedule, move_time, starts, total: t })
    }

    fn pose(&self, t: f64, pose: &mut Pose) {
        let sc = &self.model.schedules[self.schedule];
        // The last row that started at or before t.
        let k = self.starts.partition_point(|s| *s <= t).saturating_sub(1);
        let row = &sc.rows[k];
        let dwell = row.dwell.unwrap_or(0.0);
        pose.values.iter_mut().for_each(|v| *v = f64::NAN);
        pose.rates.iter_mut().for_each(|v| *v = f64::NAN);
        let held = t < self.starts[k] + dwell || k + 1 == sc.rows.len();
        for (j, c) in sc.columns.iter().enumerate() {
            let a = row.values[j];
            if held {
                pose.values[*c] = a;
                pose.rates[*c] = 0.0;
            } else {
                let b = sc.rows[k + 1].values[j];
                let u = ((t - self.starts[k] - dwell) / self.move_time).clamp(0.0, 1.0);
                pose.values[*c] = a + (b - a) * (u - (TAU * u).sin() / TAU);
                pose.rates[*c] = (b - a) * (1.0 - (TAU * u).cos()) / self.move_time;
            }
        }
        pose.row = held.then_some(k);
    }
}

/// The noise stream of simulated recording `r` in Monte Carlo trial
/// `trial`: apart from the stages' streams (numbered up from 0).
pub fn stream(seed: u64, r: usize, trial: u64) -> Stream {
    Stream { seed, stage: u64::MAX - r as u64, trial, pass: 0 }
}

/// A simulated recording as CSV: a header `t,label,COLUMNS...`, the time
/// in seconds, the label (empty during a move) and each channel in its
/// declared unit; the format `--recording NAME=FILE` reads.
pub fn to_csv(model: &Model, r: usize, samples: &Samples) -> String {
    use std::fmt::Write;
    let rec = &model.recordings[r];
    let mut head = vec![MOTION_TIME.to_string(), MOTION_LABEL.to_string()];
    head.extend(rec.data.iter().flat_map(|(_, cols)| cols.iter().cloned()));
    let mut s = head.join(",");
    s.push('\n');
    let time = samples.time.as_deref().unwrap_or(&[]);
    let labels = samples.labels.as_deref().unwrap_or(&[]);
    for k in 0..samples.len {
        let _ = write!(s, "{},{}", time.get(k).copied().unwrap_or(f64::NAN), labels.get(k).map_or("", |l| l.as_str()));
        for (c, cols) in &samples.channels {
            let scale = model.channels[*c].unit.scale;
            for col in cols {
                let _ = write!(s, ",{}", col[k] / scale);
            }
        }
        s.push('\n');
    }
    s
}

/// The samples of simulated recording `r` at the parameter values `truth`,
/// with noise from `stream` (none: the noise-free recording).
pub fn simulate(model: &Model, r: usize, truth: &[f64], stream: Option<Stream>) -> Result<Samples, Diagnostic> {
    let rec = &model.recordings[r];
    let (Some(motion), Some(rate)) = (&rec.motion, rec.rate) else {
        return Err(Diagnostic::bug(format!("recording `{}` is not simulated", rec.name)));
    };
    let profile = Profile::new(model, motion.schedule, motion.move_time)?;
    let stream_key = stream.map(|s| s.key());
    let n = (profile.total * rate).round();
    if n > MAX_SAMPLES as f64 {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("simulated recording `{}` would hold {n} samples, more than {MAX_SAMPLES}", rec.name),
        )
        .at(rec.span, "declared here")
        .with_help("a lower `rate`, or shorter dwell and move times"));
    }
    let n = (n as usize).max(1);
    let sc = &model.schedules[motion.schedule];
    let exprs: Vec<&crate::lang::ir::Expr> = rec
        .data
        .iter()
        .map(|(c, _)| {
            model.channels[*c].model.as_ref().ok_or_else(|| Diagnostic::bug("a simulated channel without a model"))
        })
        .collect::<Result<_, _>>()?;
    let truth = truth.to_vec();
    let known = move |i: Input| match i {
        Input::Param(s) => truth.get(s).copied(),
        _ => None,
    };
    let tape = Tape::compile(model.env(), &exprs, &known)?;
    // What the tape reads: controls of the schedule and their rates.
    let mut reads = Vec::with_capacity(tape.inputs.len());
    for i in &tape.inputs {
        let Input::Control(c) = *i else {
            return Err(Diagnostic::bug(format!("a channel model reads {i:?}")));
        };
        let (base, is_rate) = match model.controls[c].rate_of {
            Some(b) => (b, true),
            None => (c, false),
        };
        if !sc.columns.contains(&base) {
            let ch = rec.data.iter().find(|(ch, _)| {
                let mut reads = false;
                if let Some(m) = &model.channels[*ch].model {
                    m.visit_inputs(model.env(), &mut |x| reads |= x == Input::Control(c));
                }
                reads
            });
            let who = ch.map(|(ch, _)| model.channels[*ch].name.as_str()).unwrap_or("a channel");
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "`{who}` reads control `{}`, which schedule `{}` does not set",
                    model.controls[c].name, sc.name
                ),
            )
            .at(rec.span, format!("simulated on `{}`", sc.name))
            .with_help("add the control as a column of the schedule"));
        }
        reads.push((c, is_rate));
    }
    let layout = ChannelLayout::new(model);
    let sigmas: Vec<Vec<f64>> = rec
        .data
        .iter()
        .map(|(c, _)| {
            let s = recording_noise(model, *c).map_or(0.0, |nz| sample_sigma(nz, rate));
            vec![s; model.channels[*c].len()]
        })
        .collect();
    let mut channels: Vec<(usize, Vec<Vec<f64>>)> =
        rec.data.iter().map(|(c, _)| (*c, vec![Vec::with_capacity(n); model.channels[*c].len()])).collect();
    let nc = model.controls.len();
    let mut pose = Pose { row: None, values: vec![f64::NAN; nc], rates: vec![f64::NAN; nc] };
    let mut inputs = vec![0.0; reads.len()];
    let mut regs = Vec::new();
    let mut out = vec![0.0; tape.n_outputs()];
    let mut time = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 / rate;
        profile.pose(t, &mut pose);
        for (x, (c, is_rate)) in inputs.iter_mut().zip(&reads) {
            *x = if *is_rate { pose.rates[model.controls[*c].rate_of.unwrap_or(*c)] } else { pose.values[*c] };
        }
        tape.eval_f64(&inputs, &mut regs, &mut out);
        let mut o = 0;
        let mut normals = stream_key.map(|key| RowNormals::of(Stream::row_key_of(key, k as u64)));
        for ((c, cols), sig) in channels.iter_mut().zip(&sigmas) {
            for (j, col) in cols.iter_mut().enumerate() {
                let mut v = out[o];
                if let Some(normals) = &mut normals
                    && sig[j] > 0.0
                {
                    v += sig[j] * normals.get((layout.offsets[*c] + j) as u64);
                }
                col.push(v);
                o += 1;
            }
        }
        time.push(t);
        labels.push(pose.row.map(|r| sc.rows[r].label.clone()).unwrap_or_default());
    }
    if let Some((c, _)) = channels.iter().find(|(_, cols)| cols.iter().flatten().any(|v| !v.is_finite())) {
        return Err(Diagnostic::error(
            Kind::Data,
            format!("the model of `{}` is not finite along the motion of `{}`", model.channels[*c].name, rec.name),
        )
        .at(model.channels[*c].span, "this model"));
    }
    Ok(Samples {
        path: std::path::PathBuf::from(format!("(simulated recording `{}`)", rec.name)),
        len: n,
        time: Some(time),
        dt: Some(1.0 / rate),
        labels: Some(labels),
        channels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// First principles: the smooth move goes from a to b, with zero rate
    /// at both ends and a mean rate of (b - a) / T.
    #[test]
    fn smooth_move_ends_at_rest() {
        let s = |u: f64| u - (TAU * u).sin() / TAU;
        let ds = |u: f64| 1.0 - (TAU * u).cos();
        assert_eq!(s(0.0), 0.0);
        assert!((s(1.0) - 1.0).abs() < 1e-15);
        assert_eq!(ds(0.0), 0.0);
        assert!(ds(1.0).abs() < 1e-15);
        // The rate integrates to the move: trapezoid over 1000 steps.
        let n = 1000;
        let integral: f64 =
            (0..n).map(|k| 0.5 * (ds(k as f64 / n as f64) + ds((k + 1) as f64 / n as f64))).sum::<f64>() / n as f64;
        assert!((integral - 1.0).abs() < 1e-12);
    }
}
