//! `calc mc FILE --trials N`, its shards (`--shard I/N --out PART.json`)
//! and `calc mc merge PART...`.

use super::{Format, exit};
use calc::study::mc_reduce::{McPart, McReport, Shard, block_trials, n_blocks};
use calc::study::montecarlo::{McOptions, merge as merge_parts, run_part};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// The exit code of a Monte Carlo error: a noise-free run that does not
/// converge is a stage that did not converge (3), one that fits poorly a
/// poor fit (4); the errors of the runs
/// themselves map as for `calc run`.
fn code(d: &calc::Diagnostic) -> i32 {
    // `monte_carlo` reports the noise-free run's failure with this message
    // (src/montecarlo.rs); tests/cli.rs checks the code.
    if d.kind == calc::base::diagnostic::Kind::Solver && d.message.starts_with("the noise-free run does not converge") {
        exit::NOT_CONVERGED
    } else if d.kind == calc::base::diagnostic::Kind::Solver && d.message.starts_with("the noise-free run fits poorly")
    {
        exit::POOR_FIT
    } else {
        super::error_code(d)
    }
}

/// The most worker threads `--threads` may ask for: far more than cores on
/// any machine calc runs on; each thread reserves a stack.
pub const MAX_THREADS: usize = 1024;

pub struct McArgs {
    pub file: PathBuf,
    pub trials: usize,
    pub seed: Option<u64>,
    pub threads: Option<usize>,
    pub stage: Option<String>,
    pub set: Vec<String>,
    pub format: Format,
    pub deny_warnings: bool,
    pub shard: Option<String>,
    pub out: Option<PathBuf>,
}

pub fn run(args: &McArgs) -> i32 {
    let McArgs { ref file, trials, seed, threads, ref stage, ref set, format, deny_warnings, ref shard, ref out } =
        *args;
    // A value no model could accept is a usage error, found before loading.
    if trials == 0 {
        eprintln!("error: --trials must be at least 1");
        return exit::USAGE;
    }
    // Checked before any thread is started: building a pool of 100,000
    // threads took 46 s before it failed (issue 14).
    if let Some(t) = threads
        && !(1..=MAX_THREADS).contains(&t)
    {
        eprintln!("error: --threads {t}: must be between 1 and {MAX_THREADS}");
        return exit::USAGE;
    }
    // A shard without a file to hold its part would be lost; `--out`
    // alone writes the whole run as the one part of one shard.
    let shard = match (shard, out) {
        (Some(_), None) => {
            eprintln!("error: --shard needs --out PART.json: the part is what `calc mc merge` reads");
            return exit::USAGE;
        }
        (Some(s), Some(_)) => match Shard::parse(s) {
            Ok(s) => Some(s),
            Err(e) => {
                eprintln!("error: --shard {e}");
                return exit::USAGE;
            }
        },
        (None, Some(_)) => Some(Shard::WHOLE),
        (None, None) => None,
    };
    let (sources, model) = match super::run::load(file, set) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let last = match stage.as_deref() {
        Some(s) => match model.stage(s) {
            Some(i) => Some(i),
            None => {
                eprintln!("error: no stage `{s}` in {}", file.display());
                return exit::DATA;
            }
        },
        None => None,
    };
    // The trials simulate their data: only the model's angles can look wrong.
    let warnings = calc::engine::plausible::angles(&model, 0, last.unwrap_or(model.stages.len().saturating_sub(1)));
    if let Err(c) = super::warnings(&warnings, &sources, deny_warnings) {
        return c;
    }
    // A progress bar only for a person watching, over the trials this
    // process runs.
    let mine = shard.unwrap_or(Shard::WHOLE).blocks(n_blocks(trials));
    let own_trials: usize = mine.map(|b| block_trials(trials, b).len()).sum();
    let bar = (format == Format::Table && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(own_trials as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} trials, {per_sec}, eta {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    let tick = || {
        if let Some(b) = &bar {
            b.inc(1);
        }
    };
    if let Some(out) = out
        && let Err(c) = super::refuse_overwrite(out, model.sources.iter().map(|f| f.path.as_path()))
    {
        return c;
    }
    let opts = McOptions { trials, seed, threads, last, progress: Some(&tick) };
    let finish_bar = || {
        if let Some(b) = &bar {
            b.finish_and_clear();
        }
    };
    let part = match run_part(&model, &opts, shard.unwrap_or(Shard::WHOLE)) {
        Ok(p) => p,
        Err(d) => {
            finish_bar();
            eprint!("{}", d.render(&sources));
            return code(&d);
        }
    };
    finish_bar();
    if let Some(path) = out {
        return write_part(&part, path);
    }
    // The single run is the merge of its one part: the same additions.
    match merge_parts(&[("the run".to_string(), part)]) {
        Ok(report) => {
            print_report(&report, format);
            exit::OK
        }
        Err(d) => {
            eprint!("{}", d.render(&sources));
            code(&d)
        }
    }
}

fn print_report(report: &McReport, format: Format) {
    match format {
        Format::Json => super::out(&(serde_json::to_string_pretty(report).unwrap_or_default() + "\n")),
        Format::Table => super::out(&calc::out::report::render_mc(report)),
    }
}

/// Writes a shard's part atomically and says what it holds.
fn write_part(part: &McPart, path: &Path) -> i32 {
    let json = serde_json::to_string(part).unwrap_or_default() + "\n";
    if let Err(e) = calc::base::output::write_atomic(path, json.as_bytes()) {
        eprintln!("error: cannot write `{}`: {e}", path.display());
        return exit::DATA;
    }
    let trials: usize = part.blocks.iter().map(|b| block_trials(part.trials, b.index).len()).sum();
    eprintln!(
        "{}: shard {} of the {} trials: {trials} trials in {} blocks",
        path.display(),
        part.shard,
        part.trials,
        part.blocks.len()
    );
    exit::OK
}

/// `calc mc merge PART...`: the report of the run the parts are the shards of.
pub fn merge(paths: &[PathBuf], format: Format) -> i32 {
    let mut parts = Vec::with_capacity(paths.len());
    for p in paths {
        let name = p.display().to_string();
        let text = match std::fs::read_to_string(p) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: cannot read `{name}` ({})", e.kind());
                return exit::DATA;
            }
        };
        match McPart::from_json(&text) {
            Ok(part) => parts.push((name, part)),
            Err(d) => {
                eprintln!("error: `{name}`: {}", d.message);
                return exit::DATA;
            }
        }
    }
    match merge_parts(&parts) {
        Ok(r) => {
            print_report(&r, format);
            exit::OK
        }
        Err(d) => {
            eprint!("{}", d.render(&calc::base::source::Sources::default()));
            exit::DATA
        }
    }
}
