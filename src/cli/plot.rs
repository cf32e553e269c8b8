//! `calc plot FILE --stage NAME --out DIR`: SVG plots of a stage's
//! residuals, written atomically into DIR.

use super::exit;
use super::run::{load, read_data, stage_index};
use calc::engine::pipeline::Options;
use calc::lang::model::StageSource;
use std::io::Read;
use std::path::{Path, PathBuf};

pub struct PlotArgs {
    pub file: PathBuf,
    pub stage: String,
    pub out: PathBuf,
    pub inputs: super::Inputs,
}

pub fn run(args: PlotArgs) -> i32 {
    let (mut sources, model) = match load(&args.file, &args.inputs.set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let si = match stage_index(&model, &args.stage, &args.file) {
        Ok(i) => i,
        Err(c) => return c,
    };
    if !model.stages[si].sets.is_empty() {
        eprintln!(
            "error: stage `{}` is computed in closed form (`set` lines): it has no residuals to plot",
            args.stage
        );
        return exit::DATA;
    }
    if matches!(model.stages[si].source, StageSource::Estimates) {
        eprintln!(
            "error: stage `{}` reads no measurements (its observations compare earlier estimates), \
             so it has no rows or times to plot over",
            args.stage
        );
        return exit::DATA;
    }
    let mut warnings = Vec::new();
    let data = match read_data(&model, &mut sources, &args.inputs.data, &args.file, &mut warnings) {
        Ok(d) => d,
        Err(c) => return c,
    };
    let recordings = match super::run::read_recordings(&model, &mut sources, &args.inputs.recording, Some(si)) {
        Ok((r, _)) => r,
        Err(c) => return c,
    };
    // A simulated time series is not kept: its samples are made again
    // after the run and reduced for drawing as they come.
    let stage = &model.stages[si];
    let series = stage.source.is_time() && stage.sets.is_empty() && stage.dynamics.is_none() && !data.contains_key(&si);
    let mut opts =
        Options { seed: args.inputs.seed, last: Some(si), keep_rows: !series, data, recordings, ..Options::default() };
    let result = match super::run::run_to(&model, &sources, &mut opts, si) {
        Ok(r) => r,
        Err(c) => return c,
    };
    warnings.extend(result.warnings.iter().cloned());
    if let Err(c) = super::warnings(&warnings, &sources, args.inputs.deny_warnings) {
        return c;
    }
    let sr = result.stages.last().expect("run_to ends at the stage");
    // A state-space stage: its states over time (its residuals are
    // innovations, which the fit line of `calc run` reports).
    let drawn = if let Some(t) = &sr.trajectory {
        calc::out::plot::states(&model, si, t).map(|s| vec![s])
    } else if series {
        streamed(&model, &result, si, &opts)
    } else {
        calc::study::residuals::stage_residuals(&model, &result, si).and_then(|t| calc::out::plot::render(&model, &t))
    };
    let svgs = match drawn {
        Ok(s) => s,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    if let Err(e) = std::fs::create_dir_all(&args.out) {
        eprintln!("error: cannot create the folder `{}`: {e}", args.out.display());
        return exit::DATA;
    }
    // Refuse before writing anything if one of the names is taken by a
    // file calc plot did not write.
    for s in &svgs {
        if let Err(e) = may_replace(&args.out.join(&s.file)) {
            eprintln!("error: {e}");
            return exit::DATA;
        }
    }
    let mut written = String::new();
    for s in &svgs {
        let path = args.out.join(&s.file);
        if let Err(e) = calc::base::output::write_atomic(&path, s.text.as_bytes()) {
            eprintln!("error: cannot write `{}`: {e}", path.display());
            return exit::DATA;
        }
        written.push_str(&format!("{}\n", path.display()));
    }
    super::out(&written);
    if !sr.status.ok() {
        eprintln!(
            "warning: stage `{}` did not converge ({}): the plots show where it stopped",
            args.stage,
            sr.status.name().replace('_', " ")
        );
    }
    exit::OK
}

/// The plots of a simulated time series, its last pass made again
/// ([`calc::engine::replay`]) and its residuals reduced as they stream.
fn streamed(
    model: &calc::lang::model::Model,
    result: &calc::engine::pipeline::RunResult,
    si: usize,
    opts: &Options,
) -> Result<Vec<calc::out::plot::Svg>, calc::Diagnostic> {
    let mut passes = calc::engine::replay::passes(model, result, si, opts)?
        .ok_or_else(|| calc::Diagnostic::bug("a simulated time series has no passes to plot"))?;
    let mut last = passes.pop().ok_or_else(|| calc::Diagnostic::bug("a stage ran no pass"))?;
    let mut reduced: Option<calc::out::decimate::Series> = None;
    let n = calc::engine::data::RowSource::len(&last);
    calc::study::residuals::stream_residuals(model, result, si, &mut last, &mut |chunk| {
        reduced.get_or_insert_with(|| calc::out::decimate::Series::new(chunk, n)).push(chunk);
    })?;
    let mut reduced = reduced.ok_or_else(|| {
        calc::Diagnostic::error(
            calc::base::diagnostic::Kind::Data,
            format!("stage `{}` has no residuals to plot", model.stages[si].name),
        )
    })?;
    reduced.finish();
    calc::out::plot::render_series(model, &reduced)
}

/// A file calc plot may write: one that does not exist, or an SVG it wrote
/// before (it carries [`calc::out::plot::MARKER`] near its start).
pub(super) fn may_replace(path: &Path) -> Result<(), String> {
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(format!("cannot read `{}`: {e}", path.display())),
    };
    let mut head = Vec::new();
    let ours = meta.is_file()
        && std::fs::File::open(path).and_then(|f| f.take(4096).read_to_end(&mut head)).is_ok()
        && String::from_utf8_lossy(&head).contains(calc::out::plot::MARKER);
    if ours {
        Ok(())
    } else {
        Err(format!("`{}` exists and was not written by calc; not overwriting it", path.display()))
    }
}
