//! `calc export --to FORMAT`: a calibration file rewritten in another
//! tool's format, as the model's `export FORMAT { ... }` declares it, or in
//! one of the built-in formats ([`BUILTIN`]):
//!
//! - `imu_tk`: imu_tk's calibrated-triad text file (`CalibratedTriad_::save`
//!   in imu_tk's `include/imu_tk/calibration.h`): the misalignment matrix,
//!   a blank line, the scale matrix, a blank line, the bias vector, a blank
//!   line, each as Eigen's `operator<<` prints it (columns right-aligned to
//!   the widest entry, one space apart), at full precision. The three come
//!   from expressions of the parameters the user maps (`--map`), checked
//!   with the model as an `export` declaration.
//! - template formats (`kalibr`, `formats/kalibr.yaml` at the top of the repository: the external tool's key names stay out of `src/`):
//!   text with placeholders for noise terms of named *roles*, which the
//!   user maps to channels or corrections of the model. The template, not
//!   this code, knows what the roles are.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::source::FileId;
use crate::base::units::Dim;
use crate::lang::ir::interp::{F64, Interp};
use crate::lang::ir::{Input, Val};
use crate::lang::model::{Export, ExportValue, Model};
use serde_json::{Map, Value};

/// The built-in formats, beside those a model declares.
pub const BUILTIN: [&str; 2] = ["imu_tk", "kalibr"];

/// The template of each built-in template format.
pub fn template(format: &str) -> Option<&'static str> {
    match format {
        "kalibr" => Some(include_str!("../../formats/kalibr.yaml")),
        _ => None,
    }
}

/// The keys of `--map` for `imu_tk`, in the file's order.
pub const TRIAD_KEYS: [&str; 3] = ["misalignment", "scale", "bias"];

/// The formats the model declares.
pub fn formats(model: &Model) -> Vec<&str> {
    model.exports.iter().map(|e| e.format.as_str()).collect()
}

/// The JSON document of export `format`, keys in declaration order:
/// strings and nulls as written, expressions of the parameters as numbers,
/// arrays (vectors) or arrays of rows (matrices), in their `in` unit.
pub fn export(model: &Model, format: &str, values: &[f64]) -> Result<Value, Diagnostic> {
    let Some(ex) = model.exports.iter().find(|e| e.format == format) else {
        let have = formats(model);
        let mut d = Diagnostic::error(Kind::Data, format!("the model declares no `export {format}`"));
        d = if have.is_empty() {
            d.with_help("add `export FORMAT { \"key\" = value ... }` to the model")
        } else {
            d.with_note(format!("it declares: {}", have.join(", ")))
        };
        return Err(d);
    };
    let mut out = Map::new();
    for (key, v) in evaluate(model, ex, values)? {
        let json = match v {
            Item::Text(t) => Value::String(t),
            Item::Null => Value::Null,
            Item::Number(val) => {
                let num = |x: f64| {
                    serde_json::Number::from_f64(x).map(Value::Number).ok_or_else(|| {
                        Diagnostic::error(Kind::Data, format!("export `{key}` is not a finite number ({x})"))
                            .at(ex.span, "declared here")
                    })
                };
                match val {
                    Val::Scalar(x) => num(x)?,
                    Val::Vector(v) => Value::Array(v.into_iter().map(num).collect::<Result<_, _>>()?),
                    Val::Matrix { cols, data, .. } => Value::Array(
                        data.chunks(cols.max(1))
                            .map(|row| row.iter().map(|x| num(*x)).collect::<Result<Vec<_>, _>>().map(Value::Array))
                            .collect::<Result<_, _>>()?,
                    ),
                }
            }
        };
        out.insert(key, json);
    }
    Ok(Value::Object(out))
}

/// An evaluated export item.
enum Item {
    Text(String),
    Null,
    /// In the item's `in` unit.
    Number(Val<f64>),
}

/// The items of `ex`, in declaration order, expressions evaluated at
/// `values` and scaled to their unit.
fn evaluate(model: &Model, ex: &Export, values: &[f64]) -> Result<Vec<(String, Item)>, Diagnostic> {
    let inputs = |i: Input| match i {
        Input::Param(s) => values.get(s).copied(),
        _ => None,
    };
    let mut emit = F64 { inputs };
    let mut it = Interp::new(&mut emit, model.env());
    let mut out = Vec::new();
    for (key, v) in &ex.items {
        let item = match v {
            ExportValue::Text(t) => Item::Text(t.clone()),
            ExportValue::Null => Item::Null,
            ExportValue::Number { expr, scale } => {
                it.reset_lets();
                let val = it.eval(expr).map_err(|e| Diagnostic::bug(format!("export {key}: {e:?}")))?;
                Item::Number(val.map(|x| x / scale))
            }
        };
        out.push((key.clone(), item));
    }
    Ok(out)
}

/// imu_tk's calibrated-triad file from the model's export `mapping`, whose
/// items are [`TRIAD_KEYS`]: the misalignment and scale a 3 x 3 matrix (or
/// a vector of 3, its diagonal), the bias a vector of 3.
pub fn imu_tk(model: &Model, mapping: &str, values: &[f64]) -> Result<String, Diagnostic> {
    let Some(ex) = model.exports.iter().find(|e| e.format == mapping) else {
        return Err(Diagnostic::bug(format!("no export `{mapping}` for imu_tk")));
    };
    let items = evaluate(model, ex, values)?;
    let get = |key: &str| -> Result<&Val<f64>, Diagnostic> {
        match items.iter().find(|(k, _)| k == key) {
            Some((_, Item::Number(v))) => Ok(v),
            _ => Err(Diagnostic::error(Kind::Data, format!("imu_tk needs `--map {key}=EXPR`"))
                .with_note(format!("imu_tk's file holds: {}", TRIAD_KEYS.join(", ")))),
        }
    };
    let matrix = |key: &str| -> Result<[[f64; 3]; 3], Diagnostic> {
        let v = get(key)?;
        let mut m = [[0.0; 3]; 3];
        match v {
            Val::Matrix { rows: 3, cols: 3, data } => {
                for (k, x) in data.iter().enumerate() {
                    m[k / 3][k % 3] = *x;
                }
            }
            Val::Vector(d) if d.len() == 3 => {
                for k in 0..3 {
                    m[k][k] = d[k];
                }
            }
            other => {
                return Err(Diagnostic::error(
                    Kind::Shape,
                    format!("imu_tk's {key} is a 3 x 3 matrix (or a vector of 3, its diagonal), not {}", shape(other)),
                )
                .at(ex.span, "mapped here"));
            }
        }
        Ok(m)
    };
    let t = matrix("misalignment")?;
    let k = matrix("scale")?;
    let b: [f64; 3] = match get("bias")? {
        Val::Vector(d) if d.len() == 3 => [d[0], d[1], d[2]],
        Val::Matrix { rows: 3, cols: 1, data } => [data[0], data[1], data[2]],
        other => {
            return Err(Diagnostic::error(
                Kind::Shape,
                format!("imu_tk's bias is a vector of 3, not {}", shape(other)),
            )
            .at(ex.span, "mapped here"));
        }
    };
    for (key, x) in [("misalignment", t.concat()), ("scale", k.concat()), ("bias", b.to_vec())] {
        if let Some(v) = x.iter().find(|v| !v.is_finite()) {
            return Err(Diagnostic::error(Kind::Data, format!("imu_tk's {key} holds {v}, not a finite number"))
                .at(ex.span, "mapped here"));
        }
    }
    let rows = |m: &[[f64; 3]]| m.iter().map(|r| r.to_vec()).collect::<Vec<_>>();
    let bias: Vec<Vec<f64>> = b.iter().map(|x| vec![*x]).collect();
    Ok(format!("{}\n\n{}\n\n{}\n\n", eigen(&rows(&t)), eigen(&rows(&k)), eigen(&bias)))
}

fn shape(v: &Val<f64>) -> String {
    match v {
        Val::Scalar(_) => "a scalar".into(),
        Val::Vector(d) => format!("a vector of {}", d.len()),
        Val::Matrix { rows, cols, .. } => format!("a {rows} x {cols} matrix"),
    }
}

/// A matrix as Eigen's `operator<<` prints it with its default format:
/// every entry right-aligned to the width of the widest, entries one space
/// apart, rows on lines of their own (no newline after the last). Numbers
/// are written in full (the shortest text that reads back to the same
/// double) instead of in the stream's 6 digits.
pub fn eigen(rows: &[Vec<f64>]) -> String {
    let cells: Vec<Vec<String>> = rows.iter().map(|r| r.iter().map(|x| number(*x)).collect()).collect();
    let width = cells.iter().flatten().map(String::len).max().unwrap_or(0);
    cells
        .iter()
        .map(|r| r.iter().map(|c| format!("{c:>width$}")).collect::<Vec<_>>().join(" "))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The shortest text that reads back to `x` (C's `strtod`, C++'s `>>`),
/// with an exponent for very small or large magnitudes.
fn number(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-5..1e16).contains(&a) { format!("{x}") } else { format!("{x:e}") }
}

/// The noise of one role of a template format, in SI.
#[derive(Debug, Clone, PartialEq)]
pub struct RoleNoise {
    /// The role (as the template names it) and what it is mapped to (`acc_cal`).
    pub role: String,
    pub name: String,
    /// The dimension of the mapped channel or correction.
    pub dim: Dim,
    /// White-noise density (SI unit times `s^(1/2)`) and random walk (SI
    /// unit per `s^(1/2)`): the largest over the components; `None` where
    /// the source does not give it.
    pub white: Option<f64>,
    pub walk: Option<f64>,
    /// The sample rate the noise was found at, Hz.
    pub rate: f64,
    /// Where the numbers come from, for the messages.
    pub from: String,
}

/// One placeholder of a template: `{ROLE.white in UNIT}`, `{ROLE.walk in
/// UNIT}`, `{rate in UNIT}`, `{source}`, or `{NAME=DEFAULT}` (a text the
/// user may set with `--value NAME=TEXT`, written as a quoted string).
#[derive(Debug, Clone, PartialEq)]
enum Slot {
    Term { role: String, walk: bool, unit: String },
    Rate { unit: String },
    Source,
    Text { name: String, default: String },
}

fn slots(template: &str) -> Result<Vec<(std::ops::Range<usize>, Slot)>, Diagnostic> {
    let mut out = Vec::new();
    let mut from = 0;
    while let Some(a) = template[from..].find('{') {
        let a = from + a;
        let Some(b) = template[a..].find('}') else {
            return Err(Diagnostic::bug("an unclosed `{` in a built-in template"));
        };
        let b = a + b;
        let body = template[a + 1..b].trim();
        let slot = if body == "source" {
            Slot::Source
        } else if let Some((name, default)) = body.split_once('=') {
            Slot::Text { name: name.trim().into(), default: default.trim().into() }
        } else if let Some((what, unit)) = body.split_once(" in ") {
            let unit = unit.trim().to_string();
            match what.trim().split_once('.') {
                Some((role, "white")) => Slot::Term { role: role.into(), walk: false, unit },
                Some((role, "walk")) => Slot::Term { role: role.into(), walk: true, unit },
                None if what.trim() == "rate" => Slot::Rate { unit },
                _ => return Err(Diagnostic::bug(format!("template placeholder `{{{body}}}`"))),
            }
        } else {
            return Err(Diagnostic::bug(format!("template placeholder `{{{body}}}`")));
        };
        out.push((a..b + 1, slot));
        from = b + 1;
    }
    Ok(out)
}

/// The roles a template names, in order of first use.
pub fn roles(template: &str) -> Result<Vec<String>, Diagnostic> {
    let mut out: Vec<String> = Vec::new();
    for (_, s) in slots(template)? {
        if let Slot::Term { role, .. } = s
            && !out.contains(&role)
        {
            out.push(role);
        }
    }
    Ok(out)
}

/// The text values a template takes (`--value`), with their defaults.
pub fn text_values(template: &str) -> Result<Vec<(String, String)>, Diagnostic> {
    Ok(slots(template)?
        .into_iter()
        .filter_map(|(_, s)| match s {
            Slot::Text { name, default } => Some((name, default)),
            _ => None,
        })
        .collect())
}

/// Fills `template` (format `format`) with the noise of its roles, every
/// value converted to the unit the template writes it in, whose dimension
/// must be the role's noise term's. Numbers are written so that YAML 1.1
/// readers (PyYAML) take them for floats: a decimal point, and an
/// exponent with its sign.
pub fn fill(
    format: &str,
    template: &str,
    noise: &[RoleNoise],
    texts: &[(String, String)],
    source: &str,
) -> Result<String, Diagnostic> {
    let half = Dim::TIME.pow(0.5).ok_or_else(|| Diagnostic::bug("s^(1/2)"))?;
    let unit = |text: &str| -> Result<crate::base::units::Unit, Diagnostic> {
        let u = crate::lang::syntax::parse_unit(FileId(0), text)
            .map_err(|_| Diagnostic::bug(format!("unit `{text}` of a built-in template")))?;
        u.resolve().map_err(|(_, m)| Diagnostic::bug(format!("unit `{text}` of a built-in template: {m}")))
    };
    let slots = slots(template)?;
    let mut out = String::new();
    let mut at = 0;
    for (range, slot) in slots {
        out.push_str(&template[at..range.start]);
        at = range.end;
        let text = match slot {
            Slot::Source => source.replace(['\n', '\r'], " "),
            Slot::Text { name, default } => {
                let v = texts.iter().rev().find(|(n, _)| *n == name).map_or(default, |(_, v)| v.clone());
                serde_json::to_string(&v).unwrap_or_default()
            }
            Slot::Rate { unit: u } => {
                let u = unit(&u)?;
                let first = noise.first().ok_or_else(|| Diagnostic::bug("a template with no roles"))?;
                if let Some(other) = noise.iter().find(|n| (n.rate / first.rate - 1.0).abs() > 0.01) {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!(
                            "{format} has one rate, but `{}` was sampled at {} Hz and `{}` at {} Hz",
                            first.name, first.rate, other.name, other.rate
                        ),
                    ));
                }
                yaml_float(first.rate / u.scale)
            }
            Slot::Term { role, walk, unit: u } => {
                let u = unit(&u)?;
                let Some(n) = noise.iter().find(|n| n.role == role) else {
                    return Err(Diagnostic::bug(format!("role `{role}` without noise")));
                };
                let (what, dim, value) = if walk {
                    ("random walk", n.dim.per(half), n.walk)
                } else {
                    ("white noise", n.dim.times(half), n.white)
                };
                if dim != u.dim {
                    return Err(Diagnostic::error(
                        Kind::Unit,
                        format!(
                            "{format} writes the {what} of `{role}` in {}, but the {what} of `{}` is in {dim:#}",
                            u.text, n.name
                        ),
                    )
                    .with_help(format!(
                        "map `{role}` to a channel or `correct` declaration in {} (for raw counts: a correction, through calc noise --calibration)",
                        u.dim.times(if walk { half } else { half.inv() })
                    )));
                }
                let Some(v) = value else {
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!("{format} needs the {what} of `{role}`, and {} gives none for `{}`", n.from, n.name),
                    )
                    .with_help(if walk {
                        "a random walk shows where the Allan deviation rises with slope +1/2, on a long still recording: \
                         give calc noise of one (--noise FILE.json); a `noise` declaration is white noise only"
                    } else {
                        "give a calc noise result (--noise FILE.json) whose curve has a part of slope -1/2"
                    }));
                };
                yaml_float(v / u.scale)
            }
        };
        out.push_str(&text);
    }
    out.push_str(&template[at..]);
    Ok(out)
}

/// `x` as a YAML 1.1 float: `0.00123`, `1.0e-07`, `100.0`.
pub fn yaml_float(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-4..1e15).contains(&a) {
        let s = format!("{x}");
        if s.contains('.') { s } else { format!("{s}.0") }
    } else {
        let s = format!("{x:e}");
        let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
        let m = if m.contains('.') { m.to_string() } else { format!("{m}.0") };
        let e = if e.starts_with('-') { e.to_string() } else { format!("+{e}") };
        format!("{m}e{e}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_floats_have_a_point_and_a_signed_exponent() {
        assert_eq!(yaml_float(100.0), "100.0");
        assert_eq!(yaml_float(0.00123), "0.00123");
        assert_eq!(yaml_float(1e-7), "1.0e-7");
        assert_eq!(yaml_float(2.5e-9), "2.5e-9");
        assert_eq!(yaml_float(3e20), "3.0e+20");
    }

    #[test]
    fn eigen_aligns_columns_to_the_widest_entry() {
        assert_eq!(eigen(&[vec![1.0, -0.5], vec![0.25, 10.0]]), "   1 -0.5\n0.25   10");
    }

    #[test]
    fn the_kalibr_template_names_two_roles() {
        let t = template("kalibr").unwrap();
        assert_eq!(roles(t).unwrap().len(), 2);
        assert_eq!(text_values(t).unwrap().len(), 1);
    }
}
