//! `calc apply`: the model's `correct` declarations evaluated on every
//! sample of a recording, with a calibration file's parameter values.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::recording::Samples;
use crate::lang::ir::Input;
use crate::lang::ir::interp::{F64, Interp};
use crate::lang::model::Model;

/// The corrected samples as CSV: `sample` (0-based), `time (s)` and
/// `label` when the recording has them, then one column per component of
/// each correction, `NAME[x] (UNIT)`, in its declared unit.
pub fn apply(model: &Model, values: &[f64], samples: &Samples) -> Result<String, Diagnostic> {
    if model.corrections.is_empty() {
        return Err(Diagnostic::error(Kind::Data, "the model declares no `correct` equation")
            .with_help("add `correct NAME : UNIT = EXPR` for what calc apply should write"));
    }
    // Every channel a correction reads must come from the recording.
    for c in 0..model.corrections.len() {
        crate::engine::recording::correction_inputs(model, c, samples)?;
    }
    let mut header = vec!["sample".to_string()];
    if samples.time.is_some() {
        header.push("time (s)".into());
    }
    if samples.labels.is_some() {
        header.push("label".into());
    }
    for c in &model.corrections {
        if c.labels.is_empty() {
            header.push(format!("{} ({})", c.name, c.unit.text));
        } else {
            header.extend(c.labels.iter().map(|l| format!("{}[{l}] ({})", c.name, c.unit.text)));
        }
    }
    let mut out = header.join(",");
    out.push('\n');
    let sample = std::cell::Cell::new(0usize);
    let inputs = |i: Input| match i {
        Input::Param(s) => values.get(s).copied(),
        Input::Channel(c, k) => samples.value(c, k, sample.get()),
        _ => None,
    };
    let mut emit = F64 { inputs };
    let mut it = Interp::new(&mut emit, model.env());
    let mut line = String::new();
    for i in 0..samples.len {
        sample.set(i);
        line.clear();
        line.push_str(&i.to_string());
        if let Some(t) = &samples.time {
            line.push_str(&format!(",{}", t[i]));
        }
        if let Some(l) = &samples.labels {
            line.push(',');
            line.push_str(&l[i]);
        }
        for c in &model.corrections {
            it.reset_lets();
            let v = it.eval(&c.expr).map_err(|e| Diagnostic::bug(format!("correct {}: {e:?}", c.name)))?;
            for x in v.elems() {
                let shown = x / c.unit.scale;
                if !shown.is_finite() {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!("`correct {}` is {shown} at sample {i} of {}", c.name, samples.path.display()),
                    )
                    .at(c.span, "declared here"));
                }
                line.push_str(&format!(",{shown}"));
            }
        }
        out.push_str(&line);
        out.push('\n');
    }
    Ok(out)
}
