//! `calc export --to FORMAT`: a calibration file rewritten in another
//! tool's format, as the model's `export FORMAT { ... }` declares it.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::lang::ir::interp::{F64, Interp};
use crate::lang::ir::{Input, Val};
use crate::lang::model::{ExportValue, Model};
use serde_json::{Map, Value};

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
    let inputs = |i: Input| match i {
        Input::Param(s) => values.get(s).copied(),
        _ => None,
    };
    let mut emit = F64 { inputs };
    let mut it = Interp::new(&mut emit, model.env());
    let mut out = Map::new();
    for (key, v) in &ex.items {
        let json = match v {
            ExportValue::Text(t) => Value::String(t.clone()),
            ExportValue::Null => Value::Null,
            ExportValue::Number { expr, scale } => {
                it.reset_lets();
                let val = it.eval(expr).map_err(|e| Diagnostic::bug(format!("export {key}: {e:?}")))?;
                let num = |x: f64| {
                    serde_json::Number::from_f64(x / scale).map(Value::Number).ok_or_else(|| {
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
        out.insert(key.clone(), json);
    }
    Ok(Value::Object(out))
}
