//! Calibration files: what `calc run --save` writes and `calc apply` and
//! `calc export` read. A versioned JSON document with the model and data
//! it came from (names, paths and SHA-256 hashes), every parameter's value,
//! sigma and unit, and each stage's covariance. Schema in docs/cli.md.

use crate::base::matrix::Matrix;
use crate::base::source::Sources;
use crate::engine::pipeline::RunResult;
use crate::lang::model::Model;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The `format` field: what this JSON document is.
pub const FORMAT: &str = "calc-calibration";
/// Bumped when a field changes meaning or goes away (additions do not).
pub const VERSION: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalFile {
    pub format: String,
    pub format_version: u32,
    pub calc_version: String,
    /// RFC 3339, UTC.
    pub created: String,
    pub model: ModelInfo,
    pub data: DataInfo,
    /// Every parameter of the model: its final estimate, or its initial
    /// value if no stage estimated it.
    pub params: Vec<CalParam>,
    pub stages: Vec<CalStage>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelInfo {
    pub name: String,
    /// The root model file as given on the command line.
    pub file: String,
    /// SHA-256 over every source file of the model (root and imports, in
    /// load order) and the `--set` overrides.
    pub sha256: String,
    #[serde(default)]
    pub overrides: Vec<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DataInfo {
    /// SHA-256 over the inputs' hashes, in order.
    pub sha256: String,
    pub inputs: Vec<DataInput>,
    /// Stages that ran on simulated data, and the seed (`None` when none did).
    #[serde(default)]
    pub simulated: Vec<String>,
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DataInput {
    /// `recording NAME` of the model, or `data` for a `--data STAGE=FILE`.
    pub kind: String,
    /// The recording's or the stage's name.
    pub name: String,
    pub path: String,
    pub sha256: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalParam {
    pub name: String,
    /// In `unit` (the parameter's display unit).
    pub value: f64,
    pub sigma: Option<f64>,
    pub unit: String,
    pub value_si: f64,
    pub sigma_si: Option<f64>,
    /// The stage whose estimate this is (`None`: never estimated).
    pub stage: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalStage {
    pub name: String,
    pub status: String,
    /// The parameters the stage estimated, in covariance order.
    pub params: Vec<String>,
    /// Row-major covariance in SI (`None` for closed-form stages, or when
    /// it would mean nothing).
    pub covariance_si: Option<Vec<Vec<f64>>>,
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// Lower-case hex SHA-256 of a file's bytes, read as a stream.
pub fn sha256_file(path: &std::path::Path) -> std::io::Result<String> {
    let mut h = Sha256::new();
    std::io::copy(&mut std::fs::File::open(path)?, &mut h)?;
    Ok(hex(&h.finalize()))
}

fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// The model's hash: every source file (name and text, in load order) and
/// the overrides, each length-prefixed so that no two inputs collide.
pub fn model_hash(sources: &Sources, overrides: &[String]) -> String {
    let mut h = Sha256::new();
    let mut put = |b: &[u8]| {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    };
    for f in sources.iter() {
        put(f.name.as_bytes());
        put(f.text.as_bytes());
    }
    for o in overrides {
        put(o.as_bytes());
    }
    hex(&h.finalize())
}

/// The data hash: the inputs' hashes in order.
pub fn data_hash(inputs: &[DataInput]) -> String {
    let joined: Vec<&str> = inputs.iter().map(|i| i.sha256.as_str()).collect();
    sha256_hex(joined.join("\n").as_bytes())
}

/// What a run provides besides its result.
pub struct Provenance {
    pub model_file: String,
    pub model_sha256: String,
    pub overrides: Vec<String>,
    pub inputs: Vec<DataInput>,
    pub seed: Option<u64>,
    pub created: String,
}

impl CalFile {
    pub fn new(model: &Model, result: &RunResult, p: Provenance) -> CalFile {
        // Each parameter's last estimate, in run order.
        let mut from: Vec<Option<usize>> = vec![None; model.slots.len()];
        for (k, r) in result.stages.iter().enumerate() {
            for s in &r.free {
                from[*s] = Some(k);
            }
        }
        let params = model
            .slots
            .iter()
            .enumerate()
            .map(|(s, slot)| {
                let show = &model.groups[slot.group].show;
                let (value_si, sigma_si, stage) = match from[s] {
                    Some(k) => {
                        let r = &result.stages[k];
                        (r.values[s], r.sigma(s), Some(model.stages[r.stage].name.clone()))
                    }
                    None => (slot.init, None, None),
                };
                CalParam {
                    name: slot.name.clone(),
                    value: value_si / show.scale,
                    sigma: sigma_si.map(|v| v / show.scale),
                    unit: show.text.clone(),
                    value_si,
                    sigma_si,
                    stage,
                }
            })
            .collect();
        let stages = result
            .stages
            .iter()
            .map(|r| CalStage {
                name: model.stages[r.stage].name.clone(),
                status: r.status.name().to_string(),
                params: r.free.iter().map(|s| model.slots[*s].name.clone()).collect(),
                covariance_si: r.covariance.as_ref().map(Matrix::to_rows),
            })
            .collect();
        let simulated: Vec<String> =
            result.stages.iter().filter(|r| r.simulated).map(|r| model.stages[r.stage].name.clone()).collect();
        let seed = if simulated.is_empty() { None } else { p.seed };
        CalFile {
            format: FORMAT.into(),
            format_version: VERSION,
            calc_version: env!("CARGO_PKG_VERSION").into(),
            created: p.created,
            model: ModelInfo {
                name: model.name.clone(),
                file: p.model_file,
                sha256: p.model_sha256,
                overrides: p.overrides,
            },
            data: DataInfo { sha256: data_hash(&p.inputs), inputs: p.inputs, simulated, seed },
            params,
            stages,
        }
    }

    /// Parses and validates a calibration file's text.
    pub fn parse(text: &str) -> Result<CalFile, String> {
        // A BOM (some editors write one) is not a reason to call JSON "not JSON".
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        if v.get("format").and_then(|f| f.as_str()) != Some(FORMAT) {
            return Err(format!("not a calc calibration file (its `format` is not \"{FORMAT}\")"));
        }
        match v.get("format_version").and_then(|f| f.as_u64()) {
            Some(n) if n == VERSION as u64 => {}
            Some(n) => {
                return Err(format!("format version {n}; this calc reads version {VERSION}"));
            }
            None => match v.get("format_version") {
                None => return Err("no `format_version`".into()),
                Some(other) => {
                    return Err(format!("`format_version` is {other}: it must be the whole number {VERSION}"));
                }
            },
        }
        let f: CalFile = serde_json::from_value(v).map_err(|e| format!("malformed: {e}"))?;
        let mut seen = std::collections::HashSet::new();
        for p in &f.params {
            if !p.value_si.is_finite() {
                return Err(format!("parameter `{}` is not a finite number", p.name));
            }
            // Which of two values was meant is not ours to pick.
            if !seen.insert(p.name.as_str()) {
                return Err(format!("parameter `{}` is listed twice in `params`", p.name));
            }
        }
        Ok(f)
    }

    /// The parameter values (SI) in `model`'s slot order, by name.
    pub fn values_for(&self, model: &Model) -> Result<Vec<f64>, String> {
        let mut missing = Vec::new();
        let values = model
            .slots
            .iter()
            .map(|slot| match self.params.iter().find(|p| p.name == slot.name) {
                Some(p) => p.value_si,
                None => {
                    missing.push(slot.name.clone());
                    f64::NAN
                }
            })
            .collect();
        if missing.is_empty() {
            Ok(values)
        } else {
            Err(format!("the calibration file has no value for {}", missing.join(", ")))
        }
    }
}

/// The last second RFC 3339 can write: 9999-12-31T23:59:59Z.
pub const LAST_RFC3339_SECOND: u64 = 253_402_300_799;

/// Now, as RFC 3339 UTC; `SOURCE_DATE_EPOCH` (seconds since 1970)
/// overrides the clock for reproducible files. A value that is not a whole
/// number of seconds up to [`LAST_RFC3339_SECOND`] is an error, not a
/// silent fallback to the clock.
pub fn now_rfc3339() -> Result<String, String> {
    let t = match std::env::var("SOURCE_DATE_EPOCH") {
        Ok(s) => match s.trim().parse::<u64>() {
            Ok(secs) if secs <= LAST_RFC3339_SECOND => std::time::UNIX_EPOCH + std::time::Duration::from_secs(secs),
            _ => {
                return Err(format!(
                    "SOURCE_DATE_EPOCH is `{s}`: it must be whole seconds since 1970, at most {LAST_RFC3339_SECOND} \
                     (9999-12-31T23:59:59Z)"
                ));
            }
        },
        Err(_) => std::time::SystemTime::now(),
    };
    Ok(humantime::format_rfc3339_seconds(t).to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_a_known_string() {
        // FIPS 180-2, appendix B.1: SHA-256("abc").
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn model_hash_separates_files() {
        let mut a = Sources::new();
        a.add("x", "x", "ab");
        a.add("y", "y", "c");
        let mut b = Sources::new();
        b.add("x", "x", "a");
        b.add("y", "y", "bc");
        assert_ne!(model_hash(&a, &[]), model_hash(&b, &[]));
        assert_ne!(model_hash(&a, &[]), model_hash(&a, &["k=1".into()]));
    }

    #[test]
    fn rejects_other_documents_and_versions() {
        assert!(CalFile::parse("{}").unwrap_err().contains("not a calc calibration file"));
        let e = CalFile::parse(r#"{"format": "calc-calibration", "format_version": 99}"#).unwrap_err();
        assert!(e.contains("version 99"), "{e}");
        assert!(CalFile::parse("[1,").unwrap_err().starts_with("not JSON"));
    }
}
