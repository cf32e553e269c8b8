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
    let model_path = match model_arg {
        Some(m) => m.to_path_buf(),
        None => named_model(calibration, &cal.model.file)?,
    };
    let (sources, model) = super::run::load_from(&model_path, &cal.model.overrides, Some(calibration))?;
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

/// The model a calibration file names (`model.file`, relative to the
/// current folder as it was saved): read only if it is a `.cal` file inside
/// the current folder or the calibration file's folder (or the project
/// folder above it marked by [`calc::base::paths::DATA_ROOT_MARKER`]), so
/// that a calibration file from elsewhere cannot make calc read, and show
/// lines of, any other file. `--model` names any.
fn named_model(calibration: &Path, file: &str) -> Result<std::path::PathBuf, i32> {
    use calc::base::paths::{Refused, confine, data_root};
    let path = Path::new(file);
    let refuse = |why: &str| {
        eprintln!("error: the model of `{}` is `{file}`, {why}; pass --model FILE", calibration.display());
        exit::USAGE
    };
    if path.extension().is_none_or(|e| e != "cal") {
        return Err(refuse("which is not a `.cal` file"));
    }
    let folder = calibration.canonicalize().ok().and_then(|c| c.parent().map(Path::to_path_buf)).unwrap_or_default();
    let here = std::env::current_dir().and_then(|d| d.canonicalize()).unwrap_or_default();
    let found = match confine(&data_root(&folder), path) {
        Err(Refused::Outside) => confine(&here, path),
        r => r,
    };
    match found {
        Ok(p) if p.is_file() => Ok(path.to_path_buf()),
        Ok(_) => Err(refuse("which is not a regular file")),
        Err(Refused::Outside) => Err(refuse("which is outside the current folder and the calibration file's folder")),
        Err(Refused::Io(_)) => Err(refuse("which is not there from this folder")),
    }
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

pub struct ExportArgs {
    pub calibration: std::path::PathBuf,
    pub to: String,
    pub model: Option<std::path::PathBuf>,
    pub out: Option<std::path::PathBuf>,
    pub map: Vec<String>,
    pub noise: Vec<std::path::PathBuf>,
    pub value: Vec<String>,
}

pub fn export(a: ExportArgs) -> i32 {
    let (cal, sources, model, values) = match open(&a.calibration, a.model.as_deref()) {
        Ok(x) => x,
        Err(c) => return c,
    };
    if let Some(o) = &a.out {
        let reads = std::iter::once(a.calibration.as_path())
            .chain(model.sources.iter().map(|f| f.path.as_path()))
            .chain(a.noise.iter().map(|p| p.as_path()));
        if let Err(c) = super::refuse_overwrite(o, reads) {
            return c;
        }
    }
    let out = a.out.as_deref();
    // A format the model declares is the model's, even with a built-in name.
    if calc::out::export::formats(&model).contains(&a.to.as_str()) {
        if !a.map.is_empty() || !a.noise.is_empty() || !a.value.is_empty() {
            eprintln!("error: --map, --noise and --value are for the built-in formats; `{}` is the model's own", a.to);
            return exit::USAGE;
        }
        return match calc::out::export::export(&model, &a.to, &values) {
            Ok(v) => emit(&(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"), out),
            Err(d) => {
                eprint!("{}", d.render(&sources));
                exit::USAGE
            }
        };
    }
    let maps = match split_maps(&a.map) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: --map {e}");
            return exit::USAGE;
        }
    };
    if a.to == "imu_tk" {
        let root = a.model.clone().unwrap_or_else(|| cal.model.file.clone().into());
        return imu_tk(&a, &cal, &root, &maps, out);
    }
    if let Some(t) = calc::out::export::template(&a.to) {
        return template(&a, &cal, &model, t, &maps, out);
    }
    let mut have: Vec<&str> = calc::out::export::formats(&model);
    have.extend(calc::out::export::BUILTIN);
    eprintln!(
        "error: no export format `{}` (the model declares none of that name; formats: {})",
        a.to,
        have.join(", ")
    );
    exit::USAGE
}

/// `KEY=VALUE` items of `--map`, each flag holding one or several separated
/// by commas outside brackets (`--map "a=x,b=mat(v, 3)"`).
fn split_maps(items: &[String]) -> Result<Vec<(String, String)>, String> {
    let mut out = Vec::new();
    for it in items {
        let mut depth = 0i32;
        let mut start = 0;
        let mut parts = Vec::new();
        for (i, c) in it.char_indices() {
            match c {
                '(' | '[' => depth += 1,
                ')' | ']' => depth -= 1,
                ',' if depth == 0 => {
                    parts.push(&it[start..i]);
                    start = i + 1;
                }
                _ => {}
            }
        }
        parts.push(&it[start..]);
        for p in parts {
            match p.split_once('=') {
                Some((k, v)) if !k.trim().is_empty() && !v.trim().is_empty() => {
                    if out.iter().any(|(o, _): &(String, String)| o == k.trim()) {
                        return Err(format!("`{}` is mapped twice", k.trim()));
                    }
                    out.push((k.trim().to_string(), v.trim().to_string()));
                }
                _ => return Err(format!("`{p}`: expected KEY=VALUE")),
            }
        }
    }
    Ok(out)
}

/// The name the mapping of `--map` is checked under, as an `export`.
const MAPPING: &str = "calc_export_map";

fn imu_tk(a: &ExportArgs, cal: &CalFile, root: &Path, maps: &[(String, String)], out: Option<&Path>) -> i32 {
    use calc::out::export::TRIAD_KEYS;
    if !a.noise.is_empty() || !a.value.is_empty() {
        eprintln!(
            "error: imu_tk takes no --noise or --value, only --map {}",
            TRIAD_KEYS.map(|k| format!("{k}=EXPR")).join(",")
        );
        return exit::USAGE;
    }
    for (k, _) in maps {
        if !TRIAD_KEYS.contains(&k.as_str()) {
            eprintln!(
                "error: --map {k}=...: imu_tk's file holds {} (each an expression of the parameters)",
                TRIAD_KEYS.join(", ")
            );
            return exit::USAGE;
        }
    }
    let missing: Vec<&str> = TRIAD_KEYS.iter().copied().filter(|k| !maps.iter().any(|(m, _)| m == k)).collect();
    if !missing.is_empty() {
        eprintln!(
            "error: imu_tk needs --map {} (expressions of the model's parameters, e.g. --map \"scale=inv(diag(K)) in m/s^2\")",
            missing.iter().map(|k| format!("{k}=EXPR")).collect::<Vec<_>>().join(",")
        );
        return exit::USAGE;
    }
    // The mapping, checked with the model as one of its `export`s.
    let mut text = format!("export {MAPPING} {{\n");
    for k in TRIAD_KEYS {
        let v = &maps.iter().find(|(m, _)| m == k).expect("checked").1;
        if v.contains('\n') || v.contains('}') {
            eprintln!("error: --map {k}: an expression on one line, without braces");
            return exit::USAGE;
        }
        text.push_str(&format!("  \"{k}\" = {v}\n"));
    }
    text.push_str("}\n");
    let overrides = match super::run::parse_pairs(&cal.model.overrides, "NAME=VALUE") {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {}: model.overrides entry {e}", a.calibration.display());
            return exit::DATA;
        }
    };
    let origin = format!("{}: model.overrides", a.calibration.display());
    let loaded = calc::lang::loader::load_with_origin(root, &overrides, &origin, &[("--map".to_string(), text)]);
    let model = match loaded.result {
        Ok(m) => m,
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &loaded.sources));
            eprintln!("{} in --map", super::summary(&diags));
            return exit::USAGE;
        }
    };
    let values = match cal.values_for(&model) {
        Ok(v) => v,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::DATA;
        }
    };
    match calc::out::export::imu_tk(&model, MAPPING, &values) {
        Ok(t) => emit(&t, out),
        Err(d) => {
            eprint!("{}", d.render(&loaded.sources));
            // A mapped value of the wrong shape is a wrong --map.
            if d.kind == calc::base::diagnostic::Kind::Shape { exit::USAGE } else { super::error_code(&d) }
        }
    }
}

fn template(
    a: &ExportArgs,
    cal: &CalFile,
    model: &Model,
    t: &str,
    maps: &[(String, String)],
    out: Option<&Path>,
) -> i32 {
    use calc::out::export::{RoleNoise, fill, roles, text_values};
    use calc::out::noise::NoiseReport;
    let (Ok(roles), Ok(texts)) = (roles(t), text_values(t)) else { return exit::MODEL };
    for (k, _) in maps {
        if !roles.contains(k) {
            eprintln!(
                "error: --map {k}=...: {} maps {}, each to a channel or `correct` declaration",
                a.to,
                roles.join(", ")
            );
            return exit::USAGE;
        }
    }
    let missing: Vec<&String> = roles.iter().filter(|r| !maps.iter().any(|(m, _)| m == *r)).collect();
    if !missing.is_empty() {
        eprintln!(
            "error: {} needs --map {} (each a channel or `correct` declaration of the model)",
            a.to,
            missing.iter().map(|r| format!("{r}=NAME")).collect::<Vec<_>>().join(",")
        );
        return exit::USAGE;
    }
    let given = match super::run::parse_pairs(&a.value, "NAME=TEXT") {
        Ok(v) => v,
        Err(e) => {
            eprintln!("error: --value {e}");
            return exit::USAGE;
        }
    };
    for (n, _) in &given {
        if !texts.iter().any(|(t, _)| t == n) {
            let names: Vec<&str> = texts.iter().map(|(t, _)| t.as_str()).collect();
            eprintln!(
                "error: --value {n}=...: {} takes {}",
                a.to,
                if names.is_empty() { "none".into() } else { names.join(", ") }
            );
            return exit::USAGE;
        }
    }
    let mut reports = Vec::new();
    for p in &a.noise {
        let parsed = std::fs::read_to_string(p).map_err(|e| e.to_string()).and_then(|s| NoiseReport::parse(&s));
        match parsed {
            Ok(r) => reports.push((p.display().to_string(), r)),
            Err(e) => {
                eprintln!("error: --noise `{}`: {e}", p.display());
                return exit::DATA;
            }
        }
    }
    let mut noise = Vec::new();
    let mut said = Vec::new();
    for role in &roles {
        let name = &maps.iter().find(|(m, _)| m == role).expect("checked").1;
        let dim =
            match (model.channels.iter().find(|c| c.name == *name), model.corrections.iter().find(|c| c.name == *name))
            {
                (Some(c), _) => c.unit.dim,
                (None, Some(c)) => c.unit.dim,
                (None, None) => {
                    eprintln!("error: --map {role}={name}: the model has no channel or `correct` declaration `{name}`");
                    return exit::USAGE;
                }
            };
        // A calc noise result for it, else the channel's `noise`.
        let found = reports.iter().find_map(|(p, r)| {
            r.recordings.iter().find_map(|rec| {
                let series: Vec<_> = rec.series.iter().filter(|s| s.group == *name).collect();
                (!series.is_empty()).then_some((p, rec, series))
            })
        });
        let rn = match found {
            Some((p, rec, series)) => {
                // The largest of the components that determine it, and
                // which do not.
                let mut gaps = Vec::new();
                let mut largest = |what: &str, f: &dyn Fn(&calc::out::noise::SeriesReport) -> Option<f64>| {
                    let got: Vec<f64> = series.iter().filter_map(|s| f(s)).collect();
                    let without: Vec<&str> =
                        series.iter().filter(|s| f(s).is_none()).map(|s| s.name.as_str()).collect();
                    if !got.is_empty() && !without.is_empty() {
                        gaps.push(format!("no {what} for {}", without.join(", ")));
                    }
                    (!got.is_empty()).then(|| got.into_iter().fold(0.0, f64::max))
                };
                let white = largest("white noise", &|s| s.white.as_ref().map(|w| w.value_si));
                let walk = largest("random walk", &|s| s.walk.as_ref().map(|w| w.value_si));
                let gaps = if gaps.is_empty() { String::new() } else { format!(", {}", gaps.join(", ")) };
                RoleNoise {
                    role: role.clone(),
                    name: name.clone(),
                    dim,
                    white,
                    walk,
                    rate: rec.rate_hz,
                    from: format!(
                        "{p} (calc noise of recording {}, samples {}..{}{gaps})",
                        rec.name, rec.start, rec.end
                    ),
                }
            }
            None => match model.channels.iter().find(|c| c.name == *name).and_then(|c| c.noise.as_ref()) {
                Some(n) => RoleNoise {
                    role: role.clone(),
                    name: name.clone(),
                    dim,
                    white: Some(n.sigma / n.rate.sqrt()),
                    walk: None,
                    rate: n.rate,
                    from: "the model's `noise` declaration".into(),
                },
                None => {
                    eprintln!(
                        "error: --map {role}={name}: no --noise file has a result for `{name}`, and the model declares no `noise` for it"
                    );
                    return exit::DATA;
                }
            },
        };
        said.push(format!("{role} = {name} from {}", rn.from));
        noise.push(rn);
    }
    let source = format!("from {} (model {}); {}", a.calibration.display(), cal.model.file, said.join("; "));
    match fill(&a.to, t, &noise, &given, &source) {
        Ok(text) => emit(&text, out),
        Err(d) => {
            eprint!("{}", d.render(&model.sources));
            if d.kind == calc::base::diagnostic::Kind::Unit { exit::USAGE } else { exit::DATA }
        }
    }
}
