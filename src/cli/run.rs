//! `calc run FILE` and `calc simulate FILE --stage NAME`.

use super::{Format, exit};
use calc::Model;
use calc::pipeline::{self, Options};
use calc::report::RunReport;
use calc::source::Sources;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct RunArgs {
    pub file: PathBuf,
    pub format: Format,
    pub seed: Option<u64>,
    pub set: Vec<String>,
    pub data: Vec<String>,
    pub stage: Option<String>,
}

/// `NAME=VALUE` pairs.
fn parse_pairs(items: &[String], what: &str) -> Result<Vec<(String, String)>, String> {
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
    let overrides = match parse_pairs(set, "NAME=VALUE") {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: --set {e}");
            return Err(exit::USAGE);
        }
    };
    let loaded = calc::load_with(file, &overrides);
    match loaded.result {
        Ok(m) => Ok((loaded.sources, m)),
        Err(diags) => {
            eprint!("{}", calc::diagnostic::render_all(&diags, &loaded.sources));
            eprintln!("{}", super::summary(&diags));
            Err(exit::MODEL)
        }
    }
}

pub(super) fn stage_index(model: &Model, name: &str, file: &Path) -> Result<usize, i32> {
    model.stage(name).ok_or_else(|| {
        let names: Vec<&str> = model.stages.iter().map(|s| s.name.as_str()).collect();
        let mut msg = format!("error: no stage `{name}` in {} (stages: {})", file.display(), names.join(", "));
        if let Some(c) = calc::check::suggest::closest(name, names.iter().copied()) {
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
) -> Result<HashMap<usize, Vec<calc::data::Table>>, i32> {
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
        match calc::datafile::read_csv(model, si, sources, Path::new(path)) {
            Ok(t) => {
                tables.insert(si, t);
            }
            Err(d) => bad.extend(d),
        }
    }
    if !bad.is_empty() {
        eprint!("{}", calc::diagnostic::render_all(&bad, sources));
        eprintln!("{}", super::summary(&bad));
        return Err(exit::DATA);
    }
    Ok(tables)
}

pub fn run(args: RunArgs) -> i32 {
    let (mut sources, model) = match load(&args.file, &args.set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let mut opts = Options { seed: args.seed, ..Options::default() };
    if let Some(s) = &args.stage {
        match stage_index(&model, s, &args.file) {
            Ok(i) => opts.last = Some(i),
            Err(c) => return c,
        }
    }
    match read_data(&model, &mut sources, &args.data, &args.file) {
        Ok(d) => opts.data = d,
        Err(c) => return c,
    }
    let result = match pipeline::run(&model, &opts) {
        Ok(r) => r,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    let report = RunReport::new(&model, &result);
    let text = match args.format {
        Format::Table => report.render(),
        Format::Json => serde_json::to_string_pretty(&report).unwrap_or_default() + "\n",
    };
    super::out(&text);
    if result.ok() {
        exit::OK
    } else {
        for s in result.stages.iter().filter(|s| !s.status.ok()) {
            eprintln!(
                "error: stage `{}` did not converge: {}",
                model.stages[s.stage].name,
                s.status.name().replace('_', " ")
            );
        }
        exit::NOT_CONVERGED
    }
}

pub fn simulate(file: &Path, stage: &str, seed: Option<u64>, set: &[String]) -> i32 {
    let (sources, model) = match load(file, set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let si = match stage_index(&model, stage, file) {
        Ok(i) => i,
        Err(c) => return c,
    };
    if matches!(model.stages[si].source, calc::model::StageSource::Estimates) {
        eprintln!("error: stage `{stage}` reads no measurements, so there is nothing to simulate");
        return exit::DATA;
    }
    // Exactly the rows the run would see: the stages before it run too,
    // because a `repeat` pass depends on their estimates.
    let opts = Options { seed, last: Some(si), keep_rows: true, ..Options::default() };
    let result = match pipeline::run(&model, &opts) {
        Ok(r) => r,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    let Some(sr) = result.stages.iter().find(|s| s.stage == si) else {
        eprintln!("error: an earlier stage did not converge, so `{stage}` was not reached");
        return exit::NOT_CONVERGED;
    };
    let passes: Vec<calc::data::Table> = sr.passes.iter().filter_map(|p| p.rows.clone()).collect();
    super::out(&calc::datafile::write_csv(&model, &model.stages[si], &passes));
    exit::OK
}
