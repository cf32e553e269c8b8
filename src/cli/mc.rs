//! `calc mc FILE --trials N`

use super::{Format, exit};
use calc::study::montecarlo::{McOptions, monte_carlo};
use std::io::IsTerminal;
use std::path::PathBuf;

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
}

pub fn run(args: &McArgs) -> i32 {
    let McArgs { ref file, trials, seed, threads, ref stage, ref set, format, deny_warnings } = *args;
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
    // A progress bar only for a person watching.
    let bar = (format == Format::Table && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(trials as u64);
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
    let opts = McOptions { trials, seed, threads, last, progress: Some(&tick) };
    let report = match monte_carlo(&model, &opts) {
        Ok(r) => r,
        Err(d) => {
            if let Some(b) = &bar {
                b.finish_and_clear();
            }
            eprint!("{}", d.render(&sources));
            return code(&d);
        }
    };
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    match format {
        Format::Json => super::out(&(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n")),
        Format::Table => super::out(&calc::out::report::render_mc(&report)),
    }
    exit::OK
}
