//! `calc run FILE` and `calc simulate FILE --stage NAME`.

use super::{Format, exit};
use calc::Model;
use calc::base::source::Sources;
use calc::engine::pipeline::{self, Options};
use calc::out::report::RunReport;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct RunArgs {
    pub file: PathBuf,
    pub format: Format,
    pub inputs: super::Inputs,
    pub stage: Option<String>,
    pub save: Option<PathBuf>,
}

/// `NAME=VALUE` pairs.
pub(super) fn parse_pairs(items: &[String], what: &str) -> Result<Vec<(String, String)>, String> {
    items
        .iter()
        .map(|s| match s.split_once('=') {
            Some((a, b)) if !a.trim().is_empty() && !b.trim().is_empty() => {
                Ok((a.trim().to_string(), b.trim().to_string()))
            }
            _ => Err(format!("`{s}`: expected {what}")),
        })
        .collect()
}

pub(super) fn load(file: &Path, set: &[String]) -> Result<(Sources, Model), i32> {
    load_from(file, set, None)
}

/// [`load`] with the overrides of calibration file `cal` when given (its
/// `model.overrides`, which its errors then name: exit code 2, a data
/// error, rather than 64 for a `--set` nobody gave), else of `--set`.
pub(super) fn load_from(file: &Path, set: &[String], cal: Option<&Path>) -> Result<(Sources, Model), i32> {
    let (origin, code) = match cal {
        None => ("--set".to_string(), exit::USAGE),
        Some(c) => (format!("{}: model.overrides", c.display()), exit::DATA),
    };
    let overrides = match parse_pairs(set, "NAME=VALUE") {
        Ok(o) => o,
        Err(e) => {
            let entry = if cal.is_some() { " entry" } else { "" };
            eprintln!("error: {origin}{entry} {e}");
            return Err(code);
        }
    };
    // Two values for one constant: which one the user meant is not ours to pick.
    for (k, (name, _)) in overrides.iter().enumerate() {
        if overrides[..k].iter().any(|(n, _)| n == name) {
            eprintln!("error: {origin} {name} is given twice");
            return Err(code);
        }
    }
    let loaded = calc::lang::loader::load_with_origin(file, &overrides, &origin, &[]);
    match loaded.result {
        Ok(m) => Ok((loaded.sources, m)),
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &loaded.sources));
            eprintln!("{}", super::summary(&diags));
            Err(exit::MODEL)
        }
    }
}

pub(super) fn stage_index(model: &Model, name: &str, file: &Path) -> Result<usize, i32> {
    model.stage(name).ok_or_else(|| {
        let names: Vec<&str> = model.stages.iter().map(|s| s.name.as_str()).collect();
        let mut msg = format!("error: no stage `{name}` in {} (stages: {})", file.display(), names.join(", "));
        if let Some(c) = calc::base::suggest::closest(name, names.iter().copied()) {
            msg.push_str(&format!("; did you mean `{c}`?"));
        }
        eprintln!("{msg}");
        exit::DATA
    })
}

/// The `--data STAGE=FILE.csv` files, by stage index, every one read and
/// checked (their diagnostics printed) before any stage runs.
pub(super) fn read_data(
    model: &Model,
    sources: &mut Sources,
    items: &[String],
    file: &Path,
    warnings: &mut Vec<calc::Diagnostic>,
) -> Result<HashMap<usize, Vec<calc::engine::data::Table>>, i32> {
    let data = match parse_pairs(items, "STAGE=FILE.csv") {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: --data {e}");
            return Err(exit::USAGE);
        }
    };
    let mut tables = HashMap::new();
    let mut bad = Vec::new();
    for (stage, path) in &data {
        let si = stage_index(model, stage, file)?;
        match calc::engine::datafile::read_csv(model, si, sources, Path::new(path), warnings) {
            Ok(t) => {
                tables.insert(si, t);
            }
            Err(d) => bad.extend(d),
        }
    }
    if !bad.is_empty() {
        // What was ignored may explain what is missing (`N[q]` for `N[x]`).
        eprint!("{}", calc::base::diagnostic::render_all(warnings, sources));
        eprint!("{}", calc::base::diagnostic::render_all(&bad, sources));
        eprintln!("{}", super::summary(&bad));
        return Err(exit::DATA);
    }
    Ok(tables)
}

/// The recordings the stages up to `last` read, from `--recording
/// NAME=FILE` or their declared paths, read and checked before any stage
/// runs; with each file's hash for a calibration file. (A recording no
/// stage reads only describes a format, for `calc apply`.)
pub(super) fn read_recordings(
    model: &Model,
    sources: &mut Sources,
    items: &[String],
    last: Option<usize>,
) -> Result<(calc::engine::recording::Loaded, Vec<calc::out::calfile::DataInput>), i32> {
    let pairs = match parse_pairs(items, "NAME=FILE") {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: --recording {e}");
            return Err(exit::USAGE);
        }
    };
    let mut overrides = HashMap::new();
    for (name, path) in pairs {
        if !model.recordings.iter().any(|r| r.name == name) {
            let names: Vec<&str> = model.recordings.iter().map(|r| r.name.as_str()).collect();
            let have = if names.is_empty() { "none".to_string() } else { names.join(", ") };
            eprintln!("error: --recording {name}=...: the model has no recording `{name}` (recordings: {have})");
            return Err(exit::USAGE);
        }
        overrides.insert(name, PathBuf::from(path));
    }
    let end = last.map(|l| l + 1).unwrap_or(model.stages.len());
    let mut used: Vec<usize> = Vec::new();
    for st in &model.stages[..end] {
        let read = match st.source {
            calc::lang::model::StageSource::Intervals { set, .. } => Some(model.intervals[set].recording),
            calc::lang::model::StageSource::Recording { recording } => Some(recording),
            _ => None,
        };
        if let Some(r) = read
            && !used.contains(&r)
        {
            used.push(r);
        }
    }
    used.sort_unstable();
    let mut loaded = calc::engine::recording::Loaded::new();
    let mut inputs = Vec::new();
    for i in used {
        let r = &model.recordings[i];
        // A simulated recording is made by the run, unless a file is given.
        if r.motion.is_some() && !overrides.contains_key(&r.name) {
            continue;
        }
        let path = match overrides.get(&r.name) {
            Some(p) => p.clone(),
            None => match calc::engine::recording::declared_path(model, i) {
                Ok(p) => p,
                Err(d) => {
                    eprint!("{}", d.render(sources));
                    return Err(super::error_code(&d));
                }
            },
        };
        match calc::engine::recording::load(model, i, &path, sources) {
            Ok(s) => {
                loaded.insert(i, std::sync::Arc::new(s));
            }
            Err(d) => {
                eprint!("{}", d.render(sources));
                return Err(super::error_code(&d));
            }
        }
        inputs.push(calc::out::calfile::DataInput {
            kind: "recording".into(),
            name: r.name.clone(),
            path: path.display().to_string(),
            sha256: file_hash(&path),
        });
    }
    Ok((loaded, inputs))
}

/// The SHA-256 of an input file, streamed (of no bytes if it cannot be read
/// again).
fn file_hash(path: &Path) -> String {
    calc::out::calfile::sha256_file(path).unwrap_or_else(|_| calc::out::calfile::sha256_hex(&[]))
}

pub fn run(args: RunArgs) -> i32 {
    let (mut sources, model) = match load(&args.file, &args.inputs.set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let model_sha256 = calc::out::calfile::model_hash(&sources, &args.inputs.set);
    let mut opts = Options { seed: args.inputs.seed, ..Options::default() };
    if let Some(s) = &args.stage {
        match stage_index(&model, s, &args.file) {
            Ok(i) => opts.last = Some(i),
            Err(c) => return c,
        }
    }
    let mut warnings = Vec::new();
    match read_data(&model, &mut sources, &args.inputs.data, &args.file, &mut warnings) {
        Ok(d) => opts.data = d,
        Err(c) => return c,
    }
    let mut inputs = match read_recordings(&model, &mut sources, &args.inputs.recording, opts.last) {
        Ok((loaded, inputs)) => {
            opts.recordings = loaded;
            inputs
        }
        Err(c) => return c,
    };
    if let Ok(pairs) = parse_pairs(&args.inputs.data, "STAGE=FILE.csv") {
        for (stage, path) in pairs {
            inputs.push(calc::out::calfile::DataInput {
                kind: "data".into(),
                name: stage,
                sha256: file_hash(Path::new(&path)),
                path,
            });
        }
    }
    // Before any work: the calibration file must not replace an input.
    if let Some(path) = &args.save {
        let reads = model.sources.iter().map(|f| f.path.as_path()).chain(inputs.iter().map(|i| Path::new(&i.path)));
        if let Err(c) = super::refuse_overwrite(path, reads) {
            return c;
        }
    }
    let result = match run_warned(&model, &sources, &mut opts, &mut warnings, args.inputs.deny_warnings) {
        Ok(r) => r,
        Err(c) => return c,
    };
    let report = RunReport::new(&model, &result);
    let text = match args.format {
        Format::Table => report.render(),
        Format::Json => with_warnings(&report, &warnings, &sources),
    };
    if result.ok()
        && let Some(path) = &args.save
    {
        let created = match calc::out::calfile::now_rfc3339() {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: {e}; `{}` is left as it was", path.display());
                return exit::USAGE;
            }
        };
        let prov = calc::out::calfile::Provenance {
            model_file: args.file.display().to_string(),
            model_sha256,
            overrides: args.inputs.set.clone(),
            inputs,
            seed: Some(args.inputs.seed.unwrap_or(model.simulate.seed)),
            created,
        };
        let file = calc::out::calfile::CalFile::new(&model, &result, prov);
        let json = serde_json::to_string_pretty(&file).unwrap_or_default() + "\n";
        if let Err(e) = calc::base::output::write_atomic(path, json.as_bytes()) {
            // The run's results are not lost with the file: the report
            // first, then why the file is not there.
            super::out(&text);
            eprintln!("error: cannot write the calibration file `{}`: {e}", path.display());
            return exit::DATA;
        }
    }
    super::out(&text);
    if result.ok() {
        exit::OK
    } else {
        let poor = result.stages.iter().any(|s| s.status == calc::engine::solve::Status::PoorFit);
        if let Some(path) = &args.save {
            let why = if poor { "a stage fits poorly" } else { "a stage did not converge" };
            eprintln!("error: not saving `{}`: {why} (the file is left as it was)", path.display());
        }
        for s in result.stages.iter().filter(|s| !s.status.ok()) {
            eprintln!("{}", failure(&model, s));
        }
        if poor { exit::POOR_FIT } else { exit::NOT_CONVERGED }
    }
}

/// The JSON form of a run report with its `warnings` (diagnostics as
/// `calc check --format json` gives them) after the report's own fields.
fn with_warnings(report: &RunReport, warnings: &[calc::Diagnostic], sources: &Sources) -> String {
    let mut v = serde_json::to_value(report).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert("warnings".into(), warnings.iter().map(|w| w.to_json(sources)).collect());
    }
    serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"
}

/// Why a stage stopped the run, in one line (with the fit's hint).
pub(super) fn failure(model: &Model, s: &pipeline::StageResult) -> String {
    let name = &model.stages[s.stage].name;
    if s.status != calc::engine::solve::Status::PoorFit {
        return format!("error: stage `{name}` did not converge: {}", s.status.name().replace('_', " "));
    }
    let v = s.verdict();
    let mut msg = format!(
        "error: stage `{name}` fits poorly: chi2 {} on {} degrees of freedom has probability {} under its noise model (p_min {})",
        calc::base::fmt::g(v.chi2, 4),
        v.dof,
        calc::base::fmt::g(v.p.unwrap_or(0.0), 3),
        calc::base::fmt::g(v.p_min, 3)
    );
    match &v.hint {
        Some(h) => msg.push_str(&format!("\n  hint: {h}")),
        None => msg.push_str(
            "\n  help: a model that knowingly leaves part of the signal out says so with `solve ... { p_min = 0 }`",
        ),
    }
    msg
}

/// Runs the stages up to `si` (`opts.last`), printing what stops it:
/// the run, whose last stage result is `si`'s.
pub(super) fn run_to(
    model: &Model,
    sources: &Sources,
    opts: &mut Options,
    si: usize,
) -> Result<pipeline::RunResult, i32> {
    let result = super::Busy::start(&model.name).run(model, opts).map_err(|d| {
        eprint!("{}", d.render(sources));
        super::error_code(&d)
    })?;
    if result.stages.last().map(|s| s.stage) != Some(si) {
        let poor = result.stages.last().is_some_and(|s| s.status == calc::engine::solve::Status::PoorFit);
        if let Some(s) = result.stages.last().filter(|_| poor) {
            eprintln!("{}", failure(model, s));
        }
        let what = if poor { "fits poorly" } else { "did not converge" };
        eprintln!("error: an earlier stage {what}, so `{}` was not reached", model.stages[si].name);
        return Err(if poor { exit::POOR_FIT } else { exit::NOT_CONVERGED });
    }
    Ok(result)
}

pub fn simulate(
    file: &Path,
    stage: Option<&str>,
    recording: Option<&str>,
    seed: Option<u64>,
    set: &[String],
    deny_warnings: bool,
) -> i32 {
    let (sources, model) = match load(file, set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let stage = match (stage, recording) {
        (Some(s), None) => s,
        (None, Some(name)) => return simulate_recording(&model, &sources, name, seed),
        _ => {
            eprintln!("error: give one of `--stage STAGE` (its rows) and `--recording NAME` (a simulated recording)");
            return exit::USAGE;
        }
    };
    let si = match stage_index(&model, stage, file) {
        Ok(i) => i,
        Err(c) => return c,
    };
    if matches!(model.stages[si].source, calc::lang::model::StageSource::Estimates) {
        eprintln!("error: stage `{stage}` reads no measurements, so there is nothing to simulate");
        return exit::DATA;
    }
    // Exactly the rows the run would see: the stages before it run too,
    // because a `repeat` pass depends on their estimates. A time series is
    // not kept: its samples are made again and written as they come.
    let series =
        model.stages[si].source.is_time() && model.stages[si].sets.is_empty() && model.stages[si].dynamics.is_none();
    let mut opts = Options { seed, last: Some(si), keep_rows: !series, ..Options::default() };
    let result = match run_to(&model, &sources, &mut opts, si) {
        Ok(r) => r,
        Err(c) => return c,
    };
    if let Err(c) = super::warnings(&result.warnings, &sources, deny_warnings) {
        return c;
    }
    let stage = &model.stages[si];
    match calc::engine::replay::passes(&model, &result, si, &opts) {
        Ok(Some(mut passes)) => {
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            // A closed pipe (`| head`) ends the output; nothing to report.
            let _ = calc::engine::datafile::write_series(&model, stage, &mut passes, &mut out);
        }
        Ok(None) => {
            let sr = result.stages.last().expect("run_to ends at the stage");
            let passes: Vec<calc::engine::data::Table> = sr.passes.iter().filter_map(|p| p.rows.clone()).collect();
            super::out(&calc::engine::datafile::write_csv(&model, stage, &passes));
        }
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    }
    exit::OK
}

/// `calc simulate FILE --recording NAME`: a simulated recording's samples as
/// CSV, in the format `--recording NAME=FILE` reads back.
fn simulate_recording(model: &Model, sources: &Sources, name: &str, seed: Option<u64>) -> i32 {
    let Some(r) = model.recordings.iter().position(|r| r.name == name) else {
        let names: Vec<&str> = model.recordings.iter().map(|r| r.name.as_str()).collect();
        let have = if names.is_empty() { "none".to_string() } else { names.join(", ") };
        eprintln!("error: --recording {name}: the model has no recording `{name}` (recordings: {have})");
        return exit::USAGE;
    };
    if model.recordings[r].motion.is_none() {
        eprintln!("error: recording `{name}` is read from a file, not simulated (`recording {name} on SCHEDULE`)");
        return exit::USAGE;
    }
    let stream = calc::engine::motion::stream(seed.unwrap_or(model.simulate.seed), r, 0);
    match calc::engine::motion::simulate(model, r, &model.simulate.truth, Some(stream)) {
        Ok(s) => {
            super::out(&calc::engine::motion::to_csv(model, r, &s));
            exit::OK
        }
        Err(d) => {
            eprint!("{}", d.render(sources));
            super::error_code(&d)
        }
    }
}

/// Runs the stages, then prints the warnings of the data and the run
/// (`warnings` gets the run's), denying them with `deny`.
pub(super) fn run_warned(
    model: &Model,
    sources: &Sources,
    opts: &mut Options,
    warnings: &mut Vec<calc::Diagnostic>,
    deny: bool,
) -> Result<calc::engine::pipeline::RunResult, i32> {
    let result = match super::Busy::start(&model.name).run(model, opts) {
        Ok(r) => r,
        Err(d) => {
            eprint!("{}", d.render(sources));
            return Err(super::error_code(&d));
        }
    };
    warnings.extend(result.warnings.iter().cloned());
    super::warnings(warnings, sources, deny)?;
    Ok(result)
}
