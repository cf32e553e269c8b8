//! Plausibility warnings: what a run can use but that looks like a slip
//! of units. Each is a [`Diagnostic`] of warning severity; the command
//! line prints and counts them (`--deny-warnings` makes them errors).
//!
//! - An angle beyond a turn: a schedule cell of an angle control, or the
//!   initial value or truth of a parameter shown in an angle unit, whose
//!   magnitude exceeds 2 pi rad: degrees given as radians, most likely.
//!   Data-file columns are checked as they are read
//!   ([`crate::engine::datafile`]), as are columns a stage does not read.
//! - Data at a unit factor from the model: each channel a data file gives
//!   a stage is compared with the channel's model evaluated at the stage's
//!   starting point, at the file's rows. The least-squares scale `s = sum(d
//!   p) / sum(p p)` of the data `d` against the prediction `p` is a unit
//!   factor ([`crate::base::units::slip_of`]) and `s p` explains the data
//!   (the unexplained share `1 - (sum(d p))^2 / (sum(d d) sum(p p))` below
//!   1 %): a free scale factor may absorb such a slip and fit well, so the
//!   fit verdict cannot catch it.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::fmt::g;
use crate::base::units;
use crate::engine::data::{ChannelLayout, Table, channel_tape};
use crate::engine::datafile::{beyond_turn, is_angle};
use crate::lang::ir::Input;
use crate::lang::model::{Model, Stage, StageSource};
use std::f64::consts::TAU;

/// The share of the data the scaled prediction may leave unexplained.
const UNEXPLAINED: f64 = 0.01;

/// Angles beyond a turn in what the stages `first..=last` read: their
/// schedules' angle controls, and parameters shown in an angle unit
/// (model-level ones and those of these stages).
pub fn angles(model: &Model, first: usize, last: usize) -> Vec<Diagnostic> {
    let mut out = Vec::new();
    let mut seen: Vec<usize> = Vec::new();
    // Empty for a model without stages.
    let stages = first..last.saturating_add(1).min(model.stages.len());
    for si in stages.clone() {
        let StageSource::Schedule { schedule, .. } = model.stages[si].source else { continue };
        if seen.contains(&schedule) {
            continue;
        }
        seen.push(schedule);
        let s = &model.schedules[schedule];
        for (k, c) in s.columns.iter().enumerate() {
            let ctl = &model.controls[*c];
            if !is_angle(ctl) {
                continue;
            }
            if let Some(r) = s.rows.iter().find(|r| r.values[k].abs() > TAU) {
                let fix = "write the unit with the value, such as `90deg`";
                let d = beyond_turn(&ctl.name, r.values[k], (ctl.unit.scale == 1.0).then_some(fix), Some(s.span));
                out.push(d.with_note(format!("in row `{}` of schedule `{}`", r.label, s.name)));
            }
        }
    }
    // Constants declared in an angle unit and set without one.
    for c in &model.consts {
        let (Some(set), Some(v)) = (c.bare_angle_set, c.value.as_scalar()) else { continue };
        if v.abs() > TAU {
            let fix = format!("give the unit, such as `--set \"{}={} deg\"`", c.name, g(v, 6));
            out.push(beyond_turn(&c.name, v, Some(&fix), Some(set)).with_label(c.span, "declared in an angle unit"));
        }
    }
    for grp in &model.groups {
        if !units::is_angle(&grp.show.text) || grp.stage.is_some_and(|st| !stages.contains(&st)) {
            continue;
        }
        for slot in grp.first..grp.first + grp.len {
            let name = &model.slots[slot].name;
            let init = model.slots[slot].init;
            let truth = model.simulate.truth.get(slot).copied().filter(|_| model.simulate.declared[slot]);
            let (what, v) = match truth {
                _ if init.abs() > TAU => ("initial value", init),
                Some(t) if t.abs() > TAU => ("truth", t),
                _ => continue,
            };
            // A parameter's value is written in SI (radians) unless it
            // carries a unit.
            let d = beyond_turn(name, v, Some("write the unit with the value, such as `30deg`"), Some(grp.span));
            out.push(d.with_note(format!("the {what} of parameter `{name}`, shown in {}", grp.show.text)));
            break;
        }
    }
    out
}

/// Channels whose data in `table` are at a unit factor from their model at
/// `point` (see the module docs). A stage whose channels cannot be
/// evaluated (a channel without a model) gives none.
pub fn scale(model: &Model, stage: &Stage, table: &Table, point: &[f64], offsets: &[f64]) -> Vec<Diagnostic> {
    let Ok(tape) = channel_tape(model, stage, point, offsets) else { return Vec::new() };
    let layout = ChannelLayout::new(model);
    let n: usize = stage.channels.iter().map(|c| model.channels[*c].len()).sum();
    // Per channel: sum(d p), sum(p p), sum(d d).
    let mut sums = vec![[0.0f64; 3]; stage.channels.len()];
    let mut regs = Vec::new();
    let mut out = vec![0.0; tape.n_outputs()];
    for row in &table.rows {
        let inputs: Vec<f64> = tape
            .inputs
            .iter()
            .map(|i| match i {
                Input::Control(c) => row.controls[*c] + offsets.get(*c).copied().unwrap_or(0.0),
                Input::Time => row.time,
                _ => f64::NAN,
            })
            .collect();
        tape.eval_f64(&inputs, &mut regs, &mut out);
        let mut k = 0;
        for (j, c) in stage.channels.iter().enumerate() {
            for m in 0..model.channels[*c].len() {
                let (d, p) = (row.data[layout.offsets[*c] + m], out[k + m]);
                if d.is_finite() && p.is_finite() {
                    sums[j][0] += d * p;
                    sums[j][1] += p * p;
                    sums[j][2] += d * d;
                }
            }
            k += model.channels[*c].len();
        }
        debug_assert_eq!(k, n);
    }
    let mut warnings = Vec::new();
    for (j, c) in stage.channels.iter().enumerate() {
        let [dp, pp, dd] = sums[j];
        if pp <= 0.0 || dd <= 0.0 || !(dp.is_finite() && pp.is_finite() && dd.is_finite()) {
            continue;
        }
        let s = dp / pp;
        let unexplained = 1.0 - dp * dp / (dd * pp);
        let ch = &model.channels[*c];
        let Some(slip) = units::slip_of(ch.unit.dim, s).filter(|_| unexplained < UNEXPLAINED) else { continue };
        let by = if s < 1.0 { format!("divided by {}", g(1.0 / s, 4)) } else { format!("times {}", g(s, 4)) };
        warnings.push(
            Diagnostic::warning(
                Kind::Data,
                format!("the data of `{}` look like the model {by}: {}?", ch.name, slip.what),
            )
            .with_note(format!(
                "stage `{}`: the least-squares scale of the data against the model at the starting point is {}",
                stage.name,
                g(s, 4)
            ))
            .with_note("a free scale factor can absorb this slip and still fit")
            .with_help(format!("give the data's unit in the data-file header, e.g. `{} (UNIT)`", ch.component_name(0))),
        );
    }
    warnings
}
