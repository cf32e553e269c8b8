//! Command-line parsing (clap) and dispatch.

mod analyze;
mod apply;
mod check;
mod design;
mod fmt;
mod jacobian;
mod lsp;
mod mc;
mod noise;
mod plot;
mod report;
mod run;

use clap::{Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};

/// Exit codes (docs/cli.md).
pub mod exit {
    pub const OK: i32 = 0;
    /// The model has errors.
    pub const MODEL: i32 = 1;
    /// The data (or a data-like request such as an unknown stage) is bad.
    pub const DATA: i32 = 2;
    /// A stage did not converge.
    pub const NOT_CONVERGED: i32 = 3;
    /// A stage converged, but its noise model rejects the fit (`poor_fit`).
    pub const POOR_FIT: i32 = 4;
    /// Plausibility warnings under `--deny-warnings`.
    pub const WARNINGS: i32 = 5;
    /// The command line itself is wrong.
    pub const USAGE: i32 = 64;
}

#[derive(Parser)]
#[command(name = "calc", version, about = "Declarative inertial-sensor calibration")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Table,
    Json,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DiagFormat {
    Text,
    Json,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Point {
    Initial,
    Truth,
}

/// What a run reads besides the model: the flags `run` and `plot` share.
#[derive(clap::Args)]
pub struct Inputs {
    /// Noise seed (overrides the model's `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override a constant: `--set lat=45deg`.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    pub set: Vec<String>,
    /// Use a data file for a stage instead of simulating it.
    #[arg(long = "data", value_name = "STAGE=FILE.csv")]
    pub data: Vec<String>,
    /// Read a recording of the model from another file.
    #[arg(long = "recording", value_name = "NAME=FILE")]
    pub recording: Vec<String>,
    /// Treat plausibility warnings as errors (exit code 5).
    #[arg(long)]
    pub deny_warnings: bool,
}

/// `calc mc merge`.
#[derive(Subcommand)]
enum McCommand {
    /// Merge the parts of a sharded run (`calc mc ... --shard I/N --out PART.json`) into its report.
    Merge {
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
    },
}

#[derive(Subcommand)]
enum Command {
    /// Run the model's stages in order and report the estimates.
    Run {
        file: PathBuf,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
        #[command(flatten)]
        inputs: Inputs,
        /// Run the stages up to and including this one.
        #[arg(long)]
        stage: Option<String>,
        /// Write a calibration file (atomically) after a successful run.
        #[arg(long, value_name = "FILE.json")]
        save: Option<PathBuf>,
    },
    /// Correct raw measurements with a calibration file (the model's `correct` equations).
    Apply {
        calibration: PathBuf,
        raw: PathBuf,
        /// The model's recording whose format RAW has (default: the first
        /// that feeds every channel the corrections read).
        #[arg(long)]
        recording: Option<String>,
        /// The model file (default: the one the calibration file names).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Write here (atomically) instead of to stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Rewrite a calibration file in another tool's format: the model's `export` declarations, or a built-in one (imu_tk, kalibr).
    Export {
        calibration: PathBuf,
        #[arg(long)]
        to: String,
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Built-in formats: what fills them, KEY=VALUE (imu_tk: expressions;
        /// kalibr: channels or corrections). Repeatable, or comma-separated.
        #[arg(long = "map", value_name = "KEY=VALUE")]
        map: Vec<String>,
        /// A `calc noise --format json` result to take noise terms from. Repeatable.
        #[arg(long = "noise", value_name = "NOISE.json")]
        noise: Vec<PathBuf>,
        /// A text field of a built-in format (kalibr: rostopic). Repeatable.
        #[arg(long = "value", value_name = "NAME=TEXT")]
        value: Vec<String>,
    },
    /// What each stage can and cannot determine, and how well (Cramer-Rao).
    Analyze {
        file: PathBuf,
        #[arg(long)]
        stage: Option<String>,
        #[arg(long, value_enum, default_value = "truth")]
        at: Point,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
    },
    /// Cramer-Rao bounds of the same stages under several models (schedules).
    Compare {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long, value_enum, default_value = "truth")]
        at: Point,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
    },
    /// Choose K positions from a candidate schedule (D-optimal) for a stage.
    Design {
        file: PathBuf,
        #[arg(long)]
        stage: String,
        /// A schedule of the model holding the candidate positions.
        #[arg(long)]
        candidates: String,
        #[arg(long)]
        choose: usize,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
    },
    /// Monte Carlo: repeated simulate-and-estimate against the truth and the bound.
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Mc {
        #[command(subcommand)]
        merge: Option<McCommand>,
        #[arg(required = true)]
        file: Option<PathBuf>,
        #[arg(long, required = true)]
        trials: Option<usize>,
        #[arg(long)]
        seed: Option<u64>,
        /// Worker threads (default: one per core). Results do not depend on it.
        #[arg(long)]
        threads: Option<usize>,
        /// Run the stages up to and including this one.
        #[arg(long)]
        stage: Option<String>,
        /// Override a constant: `--set "span=6 h"`.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        set: Vec<String>,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
        /// Treat plausibility warnings as errors (exit code 5).
        #[arg(long)]
        deny_warnings: bool,
        /// Run only shard I of N (from 0) and write its part with `--out`; `calc mc merge` adds the parts up.
        #[arg(long, value_name = "I/N")]
        shard: Option<String>,
        /// Write the run's part (atomically) instead of the report: the file `calc mc merge` reads.
        #[arg(long, value_name = "PART.json")]
        out: Option<PathBuf>,
    },
    /// Write the data a stage would see as CSV (the format `--data` reads),
    /// or a simulated recording (the format `--recording NAME=FILE` reads).
    Simulate {
        file: PathBuf,
        #[arg(long)]
        stage: Option<String>,
        /// A simulated recording (`recording NAME on SCHEDULE`) instead of a stage's rows.
        #[arg(long)]
        recording: Option<String>,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long = "set", value_name = "NAME=VALUE")]
        set: Vec<String>,
        /// Treat plausibility warnings as errors (exit code 5).
        #[arg(long)]
        deny_warnings: bool,
    },
    /// Draw a stage's residuals (and, for a time series, the fit) as SVG files.
    Plot {
        file: PathBuf,
        #[arg(long)]
        stage: String,
        /// The folder to write into (created if missing).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        inputs: Inputs,
    },
    /// Run the model and write one self-contained HTML page: estimates, fit verdicts, what the data cannot
    /// determine, correlations, residual plots, errors against the truth.
    Report {
        file: PathBuf,
        /// The HTML file to write (atomically).
        #[arg(long, value_name = "REPORT.html")]
        out: PathBuf,
        #[command(flatten)]
        inputs: Inputs,
    },
    /// Allan deviation of a still stretch of recordings, fitted noise terms and `noise` lines.
    Noise {
        file: PathBuf,
        /// A recording of the model, optionally read from another file
        /// (NAME or NAME=FILE; default: every recording). Repeatable.
        #[arg(long = "recording", value_name = "NAME[=FILE]")]
        recording: Vec<String>,
        /// A channel or `correct` declaration, or one component (`acc[x]`);
        /// default: every channel the recordings feed. Repeatable.
        #[arg(long = "channel", value_name = "NAME[COMPONENT]")]
        channel: Vec<String>,
        /// Start of the stretch, from the recording's first sample (`10`, `10s`, `1min`).
        #[arg(long, allow_hyphen_values = true)]
        from: Option<String>,
        /// End of the stretch (exclusive), from the recording's first sample.
        #[arg(long, allow_hyphen_values = true)]
        to: Option<String>,
        /// Parameter values for `correct` declarations (a file of `calc run --save`).
        #[arg(long, value_name = "CAL.json")]
        calibration: Option<PathBuf>,
        /// Also draw the deviations and fitted lines as SVG (atomically).
        #[arg(long, value_name = "FILE.svg")]
        svg: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "text")]
        format: DiagFormat,
    },
    /// Parse and check models; report every error.
    Check {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long, value_enum, default_value = "text")]
        format: DiagFormat,
    },
    /// Lay model files out canonically (folders: every `.cal` file in them).
    Fmt {
        /// Files or folders; `-` formats standard input to standard output.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Rewrite nothing: list the files that are not formatted, exit 1 if any.
        #[arg(long)]
        check: bool,
    },
    /// A language server over stdin and stdout, for editors.
    Lsp,
    /// Print the derived Jacobian of a stage's residuals.
    Jacobian {
        file: PathBuf,
        #[arg(long)]
        stage: String,
        /// Parameter values to evaluate at (data are simulated noise-free at the truth).
        #[arg(long, value_enum, default_value = "truth")]
        at: Point,
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
        /// For time-series stages: sample times, e.g. `0h,6h,12h` or `3600s`.
        #[arg(long, value_delimiter = ',')]
        times: Vec<String>,
    },
}

pub fn main() -> i32 {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = match e.kind() {
                clap::error::ErrorKind::DisplayHelp | clap::error::ErrorKind::DisplayVersion => exit::OK,
                _ => exit::USAGE,
            };
            let _ = e.print();
            return code;
        }
    };
    match cli.command {
        Command::Run { file, format, inputs, stage, save } => {
            run::run(run::RunArgs { file, format, inputs, stage, save })
        }
        Command::Apply { calibration, raw, recording, model, out } => {
            apply::apply(&calibration, &raw, recording.as_deref(), model.as_deref(), out.as_deref())
        }
        Command::Export { calibration, to, model, out, map, noise, value } => {
            apply::export(apply::ExportArgs { calibration, to, model, out, map, noise, value })
        }
        Command::Simulate { file, stage, recording, seed, set, deny_warnings } => {
            run::simulate(&file, stage.as_deref(), recording.as_deref(), seed, &set, deny_warnings)
        }
        Command::Analyze { file, stage, at, format } => analyze::analyze(&file, stage.as_deref(), at, format),
        Command::Compare { files, at, format } => analyze::compare(&files, at, format),
        Command::Design { file, stage, candidates, choose, format } => {
            design::run(&file, &stage, &candidates, choose, format)
        }
        Command::Mc { merge: Some(McCommand::Merge { parts, format }), .. } => mc::merge(&parts, format),
        Command::Mc { merge: None, file, trials, seed, threads, stage, set, format, deny_warnings, shard, out } => {
            // clap requires both without the subcommand.
            let (Some(file), Some(trials)) = (file, trials) else { return exit::USAGE };
            mc::run(&mc::McArgs { file, trials, seed, threads, stage, set, format, deny_warnings, shard, out })
        }
        Command::Plot { file, stage, out, inputs } => plot::run(plot::PlotArgs { file, stage, out, inputs }),
        Command::Report { file, out, inputs } => report::run(report::ReportArgs { file, out, inputs }),
        Command::Check { files, format } => check::run(&files, format),
        Command::Fmt { files, check } => fmt::run(&files, check),
        Command::Lsp => lsp::run(),
        Command::Noise { file, recording, channel, from, to, calibration, svg, format } => {
            noise::run(noise::NoiseArgs { file, recording, channel, from, to, calibration, svg, format })
        }
        Command::Jacobian { file, stage, at, format, times } => jacobian::run(&file, &stage, at, format, &times),
    }
}

/// Loads a model, printing its diagnostics on failure.
pub fn load_or_report(file: &std::path::Path) -> Result<(calc::base::source::Sources, calc::Model), i32> {
    let loaded = calc::lang::loader::load(file);
    match loaded.result {
        Ok(m) => Ok((loaded.sources, m)),
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &loaded.sources));
            eprintln!("{}", summary(&diags));
            Err(exit::MODEL)
        }
    }
}

/// Prints plausibility warnings on standard error, rendered, then their
/// count. With `deny` (`--deny-warnings`) they are errors: rendered as
/// such, and the exit code [`exit::WARNINGS`] to return.
pub fn warnings(ws: &[calc::Diagnostic], sources: &calc::base::source::Sources, deny: bool) -> Result<(), i32> {
    if ws.is_empty() {
        return Ok(());
    }
    let n = ws.len();
    let s = if n == 1 { "" } else { "s" };
    if deny {
        let errs: Vec<calc::Diagnostic> = ws
            .iter()
            .map(|w| calc::Diagnostic { severity: calc::base::diagnostic::Severity::Error, ..w.clone() })
            .collect();
        eprint!("{}", calc::base::diagnostic::render_all(&errs, sources));
        eprintln!("error: {n} warning{s} denied (--deny-warnings)");
        return Err(exit::WARNINGS);
    }
    eprint!("{}", calc::base::diagnostic::render_all(ws, sources));
    eprintln!("{n} warning{s}");
    Ok(())
}

/// Writes to stdout; a closed pipe (`calc ... | head`) is not an error.
pub fn out(text: &str) {
    use std::io::Write;
    let mut o = std::io::stdout().lock();
    let _ = o.write_all(text.as_bytes()).and_then(|_| o.flush());
}

/// The exit code of an error found while running or analysing stages: bad
/// or unweightable data ("has no noise to weight it by") 2, anything else
/// 1 (docs/cli.md). Every command maps such errors the same way.
pub fn error_code(d: &calc::Diagnostic) -> i32 {
    use calc::base::diagnostic::Kind;
    if matches!(d.kind, Kind::Data | Kind::Io) { exit::DATA } else { exit::MODEL }
}

pub fn summary(diags: &[calc::Diagnostic]) -> String {
    let n = diags.iter().filter(|d| d.is_error()).count();
    format!("{n} error{} found", if n == 1 { "" } else { "s" })
}

/// Progress for a person watching a long command: a spinner on stderr
/// with the model, the stage running and the time so far; nothing at all
/// when stderr is not a terminal (a script or a pipe). Cleared when dropped.
pub(crate) struct Busy(Option<indicatif::ProgressBar>);

impl Busy {
    pub(crate) fn start(what: &str) -> Busy {
        use std::io::IsTerminal;
        Busy(std::io::stderr().is_terminal().then(|| {
            let b = indicatif::ProgressBar::new_spinner();
            b.set_style(
                indicatif::ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
            );
            b.set_message(what.to_string());
            b.enable_steady_tick(std::time::Duration::from_millis(120));
            b
        }))
    }

    /// Shows `msg` in place of what it showed.
    pub(crate) fn say(&self, msg: String) {
        if let Some(b) = &self.0 {
            b.set_message(msg);
        }
    }

    /// Runs the pipeline, naming each stage as it starts.
    pub(crate) fn run(
        self,
        model: &calc::Model,
        opts: &mut calc::engine::pipeline::Options,
    ) -> Result<calc::engine::pipeline::RunResult, calc::Diagnostic> {
        if let Some(b) = self.0.clone() {
            let names: Vec<String> = model.stages.iter().map(|s| s.name.clone()).collect();
            let n = names.len();
            opts.on_stage = calc::engine::pipeline::OnStage(Some(std::sync::Arc::new(move |si: usize| {
                b.set_message(format!("stage {} ({} of {n})", names[si], si + 1));
            })));
        }
        let r = calc::engine::pipeline::run(model, opts);
        opts.on_stage = calc::engine::pipeline::OnStage::default();
        r
    }
}

impl Drop for Busy {
    fn drop(&mut self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}

/// Refuses to write `out` over a file the command reads (the model, its
/// imports, data, recordings, the calibration file): nothing the user had
/// is lost to a slip such as `--save m.cal`. A file that does not exist yet
/// is read by nobody.
pub fn refuse_overwrite<'a>(out: &Path, reads: impl IntoIterator<Item = &'a Path>) -> Result<(), i32> {
    let Ok(target) = out.canonicalize() else { return Ok(()) };
    for r in reads {
        if r.canonicalize().is_ok_and(|c| c == target) {
            eprintln!(
                "error: will not write `{}`: it is `{}`, an input of this command (left as it was); write the output \
                 somewhere else",
                out.display(),
                r.display()
            );
            return Err(exit::USAGE);
        }
    }
    Ok(())
}
