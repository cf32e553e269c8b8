//! `calc apply CAL.json RAW` and `calc export CAL.json --to FORMAT`: a saved
//! calibration file put to use through the model it came from.

use super::exit;
use calc::Model;
use calc::base::source::Sources;
use calc::lang::ir::Input;
use calc::out::calfile::CalFile;
use std::path::Path;

/// The calibration file, its model (checked against the recorded hash)
/// and the parameter values in the model's slot order.
pub(super) fn open(calibration: &Path, model_arg: Option<&Path>) -> Result<(CalFile, Sources, Model, Vec<f64>), i32> {
    let text = std::fs::read_to_string(calibration).map_err(|e| {
        eprintln!("error: cannot read the calibration file `{}`: {e}", calibration.display());
        exit::DATA
    })?;
    let cal = CalFile::parse(&text).map_err(|e| {
        eprintln!("error: calibration file `{}`: {e}", calibration.display());
        exit::DATA
    })?;
    let model_path = model_arg.map(Path::to_path_buf).unwrap_or_else(|| cal.model.file.clone().into());
    if model_arg.is_none() && !model_path.exists() {
        eprintln!(
            "error: the model of `{}` was `{}`, which is not there from this folder; pass --model FILE",
            calibration.display(),
            cal.model.file
        );
        return Err(exit::USAGE);
    }
    let (sources, model) = super::run::load(&model_path, &cal.model.overrides)?;
    let hash = calc::out::calfile::model_hash(&sources, &cal.model.overrides);
    if hash != cal.model.sha256 {
        if model_arg.is_none() {
            eprintln!(
                "error: `{}` changed since `{}` was saved (model hash {} there, {} now); \
                 re-run the calibration, or pass --model to use this model anyway",
                model_path.display(),
                calibration.display(),
                short(&cal.model.sha256),
                short(&hash)
            );
            return Err(exit::DATA);
        }
        eprintln!(
            "warning: `{}` is not the model `{}` was saved with (hash {} against {})",
            model_path.display(),
            calibration.display(),
            short(&hash),
            short(&cal.model.sha256)
        );
    }
    let values = cal.values_for(&model).map_err(|e| {
        eprintln!("error: {e} (model `{}`)", model_path.display());
        exit::DATA
    })?;
    Ok((cal, sources, model, values))
}

/// The first 12 characters of a hash (a hostile file's need not be ASCII).
fn short(h: &str) -> &str {
    h.char_indices().nth(12).map_or(h, |(i, _)| &h[..i])
}

/// Writes `text` to `out` atomically, or to stdout.
fn emit(text: &str, out: Option<&Path>) -> i32 {
    match out {
        Some(p) => match calc::base::output::write_atomic(p, text.as_bytes()) {
            Ok(()) => exit::OK,
            Err(e) => {
                eprintln!("error: cannot write `{}`: {e}", p.display());
                exit::DATA
            }
        },
        None => {
            super::out(text);
            exit::OK
        }
    }
}

pub fn apply(calibration: &Path, raw: &Path, recording: Option<&str>, model: Option<&Path>, out: Option<&Path>) -> i32 {
    let (_, mut sources, model, values) = match open(calibration, model) {
        Ok(x) => x,
        Err(c) => return c,
    };
    if let Some(o) = out {
        let reads = [calibration, raw].into_iter().chain(model.sources.iter().map(|f| f.path.as_path()));
        if let Err(c) = super::refuse_overwrite(o, reads) {
            return c;
        }
    }
    let Some(rec) = pick_recording(&model, recording) else { return exit::USAGE };
    let samples = match calc::engine::recording::load(&model, rec, raw, &mut sources) {
        Ok(s) => s,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    match calc::out::apply::apply(&model, &values, &samples) {
        Ok(csv) => emit(&csv, out),
        Err(d) => {
            eprint!("{}", d.render(&sources));
            super::error_code(&d)
        }
    }
}

/// The recording whose format the raw file has: the named one, or the
/// first that feeds every channel the corrections read.
fn pick_recording(model: &Model, name: Option<&str>) -> Option<usize> {
    let names: Vec<&str> = model.recordings.iter().map(|r| r.name.as_str()).collect();
    if let Some(n) = name {
        let found = model.recordings.iter().position(|r| r.name == n);
        if found.is_none() {
            let have = if names.is_empty() { "none".to_string() } else { names.join(", ") };
            eprintln!("error: --recording {n}: the model has no such recording (recordings: {have})");
        }
        return found;
    }
    let mut read = Vec::new();
    for c in &model.corrections {
        c.expr.visit_inputs(model.env(), &mut |i| {
            if let Input::Channel(ch, _) = i
                && !read.contains(&ch)
            {
                read.push(ch);
            }
        });
    }
    let found = model.recordings.iter().position(|r| read.iter().all(|ch| r.data.iter().any(|(c, _)| c == ch)));
    if found.is_none() {
        if model.recordings.is_empty() {
            eprintln!("error: the model declares no recording, so the format of the raw file is unknown");
        } else {
            eprintln!(
                "error: no recording of the model feeds every channel the corrections read; name one with --recording ({})",
                names.join(", ")
            );
        }
    }
    found
}

pub fn export(calibration: &Path, to: &str, model: Option<&Path>, out: Option<&Path>) -> i32 {
    let (_, sources, model, values) = match open(calibration, model) {
        Ok(x) => x,
        Err(c) => return c,
    };
    if let Some(o) = out {
        let reads = std::iter::once(calibration).chain(model.sources.iter().map(|f| f.path.as_path()));
        if let Err(c) = super::refuse_overwrite(o, reads) {
            return c;
        }
    }
    match calc::out::export::export(&model, to, &values) {
        Ok(v) => emit(&(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"), out),
        Err(d) => {
            eprint!("{}", d.render(&sources));
            exit::USAGE
        }
    }
}
