//! `calc report FILE --out REPORT.html`: the run of `calc run` as one
//! self-contained HTML page (`calc::out::html`), with each stage's residual
//! plots inline, written atomically.

use super::exit;
use super::run::{failure, load, parse_pairs, read_data, read_recordings, run_warned};
use calc::engine::pipeline::Options;
use calc::lang::model::StageSource;
use calc::out::calfile::{CalFile, DataInput, Provenance};
use calc::out::html::StagePlots;
use calc::out::report::RunReport;
use std::path::{Path, PathBuf};

pub struct ReportArgs {
    pub file: PathBuf,
    pub out: PathBuf,
    pub inputs: super::Inputs,
}

pub fn run(args: ReportArgs) -> i32 {
    let (mut sources, model) = match load(&args.file, &args.inputs.set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let model_sha256 = calc::out::calfile::model_hash(&sources, &args.inputs.set);
    let mut warnings = Vec::new();
    let data = match read_data(&model, &mut sources, &args.inputs.data, &args.file, &mut warnings) {
        Ok(d) => d,
        Err(c) => return c,
    };
    let (recordings, mut inputs) = match read_recordings(&model, &mut sources, &args.inputs.recording, None) {
        Ok(x) => x,
        Err(c) => return c,
    };
    if let Ok(pairs) = parse_pairs(&args.inputs.data, "STAGE=FILE.csv") {
        for (stage, path) in pairs {
            let sha256 = calc::out::calfile::sha256_file(Path::new(&path))
                .unwrap_or_else(|_| calc::out::calfile::sha256_hex(&[]));
            inputs.push(DataInput { kind: "data".into(), name: stage, path, sha256 });
        }
    }
    // Before any work: the report must not replace an input.
    let reads = model.sources.iter().map(|f| f.path.as_path()).chain(inputs.iter().map(|i| Path::new(&i.path)));
    if let Err(c) = super::refuse_overwrite(&args.out, reads) {
        return c;
    }
    let created = match calc::out::calfile::now_rfc3339() {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}; `{}` is left as it was", args.out.display());
            return exit::USAGE;
        }
    };
    let mut opts = Options { seed: args.inputs.seed, keep_rows: true, data, recordings, ..Options::default() };
    let result = match run_warned(&model, &sources, &mut opts, &mut warnings, args.inputs.deny_warnings) {
        Ok(r) => r,
        Err(c) => return c,
    };
    let report = RunReport::new(&model, &result);
    let mut plots = Vec::new();
    for sr in &result.stages {
        let st = &model.stages[sr.stage];
        let p = if !st.sets.is_empty() {
            StagePlots {
                note: Some("computed in closed form (`set` lines): no residuals to plot".into()),
                ..Default::default()
            }
        } else if matches!(st.source, StageSource::Estimates) {
            StagePlots {
                note: Some(
                    "reads no measurements (its observations compare earlier estimates): no rows to plot over".into(),
                ),
                ..Default::default()
            }
        } else {
            // A state-space stage shows its states over time (its residuals
            // are the filter's innovations, which the fit verdict tests).
            let drawn = match &sr.trajectory {
                Some(t) => calc::out::plot::states(&model, sr.stage, t).map(|s| vec![s]),
                None => calc::study::residuals::stage_residuals(&model, &result, sr.stage)
                    .and_then(|t| calc::out::plot::render(&model, &t)),
            };
            match drawn {
                Ok(svgs) => StagePlots {
                    svgs: svgs.into_iter().map(|s| s.text).collect(),
                    note: None,
                    states: sr.trajectory.is_some(),
                },
                Err(d) if d.is_error() && matches!(d.kind, calc::base::diagnostic::Kind::Data) => {
                    StagePlots { note: Some(d.message.clone()), ..Default::default() }
                }
                Err(d) => {
                    eprint!("{}", d.render(&sources));
                    return super::error_code(&d);
                }
            }
        };
        plots.push(p);
    }
    let stopped: Vec<String> = result
        .stages
        .iter()
        .filter(|s| !s.status.ok())
        .map(|s| failure(&model, s).trim_start_matches("error: ").to_string())
        .collect();
    let prov = Provenance {
        model_file: args.file.display().to_string(),
        model_sha256,
        overrides: args.inputs.set.clone(),
        inputs,
        seed: Some(args.inputs.seed.unwrap_or(model.simulate.seed)),
        created,
    };
    let cal = CalFile::new(&model, &result, prov);
    let page = calc::out::html::render(&cal, &report, &plots, &stopped);
    if let Err(e) = calc::base::output::write_atomic(&args.out, page.as_bytes()) {
        eprintln!("error: cannot write the report `{}`: {e}", args.out.display());
        return exit::DATA;
    }
    super::out(&format!("{}\n", args.out.display()));
    if result.ok() {
        return exit::OK;
    }
    for s in result.stages.iter().filter(|s| !s.status.ok()) {
        eprintln!("{}", failure(&model, s));
    }
    let poor = result.stages.iter().any(|s| s.status == calc::engine::solve::Status::PoorFit);
    if poor { exit::POOR_FIT } else { exit::NOT_CONVERGED }
}
