//! The named library API: load a model, hand stages their data by column
//! name, run, and read estimates, sigmas and covariances by parameter name.
//!
//! Everything here is addressed by the names a `.cal` file declares (stage
//! `fine`, parameter `b[x]`, data column `f[x]`), never by index, and every
//! failure is an [`Error`] holding the same diagnostics `calc` prints. The
//! layers below ([`crate::lang`], [`crate::engine`], ...) stay reachable for
//! what this facade does not cover.
//!
//! ```
//! let model: calc::Model = "param b = 0 m/s^2 show mg\n\
//!     control k : 1\n\
//!     measure y : m/s^2 = k * 9.8 m/s^2 + b noise 1 mg at 1 Hz\n\
//!     schedule s (k) dwell 1 s { \"up\": (1)  \"down\": (-1) }\n\
//!     stage fit on s { observe y  estimate b }\n"
//!     .parse()
//!     .expect("the model checks");
//! // Measurements by column name, SI: a bias of 2 mg.
//! let mut rows = calc::Rows::new(&model, "fit").unwrap();
//! rows.push("up", &[("y", 9.8 + 0.0196133)]).unwrap();
//! rows.push("down", &[("y", -9.8 + 0.0196133)]).unwrap();
//! let results = calc::run(&model, &calc::Options::default().with_data(rows)).unwrap();
//! let b = results.stage("fit").unwrap().estimate("b").unwrap();
//! assert!((b.value - 2.0).abs() < 1e-9 && b.unit == "mg");
//! // Two rows averaging one sample each, 1 mg noise: sigma = 1 mg / sqrt(2).
//! assert!((b.sigma.unwrap() - 0.5f64.sqrt()).abs() < 1e-9);
//! ```

mod rows;

pub use rows::{Position, Rows};

use crate::base::diagnostic::{Diagnostic, Kind, render_all};
use crate::base::matrix::Matrix;
use crate::base::source::Sources;
use crate::base::suggest::closest;
use crate::engine::pipeline::{self, RunResult, StageResult};
use crate::engine::solve::Status;
use crate::lang::loader;
use crate::lang::model::Model;
use crate::out::report::RunReport;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// Why a call failed: one or more diagnostics, as `calc` renders them
/// (file:line:col, source line, caret), and the structured ones.
#[derive(Debug, Clone)]
pub struct Error {
    diagnostics: Vec<Diagnostic>,
    rendered: String,
}

impl Error {
    fn new(diagnostics: Vec<Diagnostic>, sources: &Sources) -> Error {
        let rendered = render_all(&diagnostics, sources);
        Error { diagnostics, rendered }
    }

    /// Diagnostics that point into no file (names, rows built in code).
    pub(crate) fn unlocated(diagnostics: Vec<Diagnostic>) -> Error {
        Error::new(diagnostics, &Sources::default())
    }

    /// A name that is not in the model, with a did-you-mean.
    fn unknown<'a>(what: &str, name: &str, known: impl Iterator<Item = &'a str>) -> Error {
        let mut d = Diagnostic::error(Kind::Name, format!("no {what} named `{name}`"));
        if let Some(c) = closest(name, known) {
            d = d.with_help(format!("did you mean `{c}`?"));
        }
        Error::unlocated(vec![d])
    }

    /// The diagnostics, in the order found.
    pub fn diagnostics(&self) -> &[Diagnostic] {
        &self.diagnostics
    }

    /// Whether every diagnostic is about data rather than the model.
    pub fn is_data_error(&self) -> bool {
        self.diagnostics.iter().all(|d| matches!(d.kind, Kind::Data | Kind::Io))
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.rendered.trim_end())
    }
}

impl std::error::Error for Error {}

/// Reads and checks the model in `path` and the files it imports.
pub fn load(path: impl AsRef<Path>) -> Result<Model, Error> {
    let loaded = loader::load(path.as_ref());
    loaded.result.map_err(|d| Error::new(d, &loaded.sources))
}

/// A model from text; imports resolve against the current folder.
impl FromStr for Model {
    type Err = Error;

    fn from_str(text: &str) -> Result<Model, Error> {
        let loaded = loader::load_str("<string>", text, Path::new("."));
        loaded.result.map_err(|d| Error::new(d, &loaded.sources))
    }
}

/// How to run a model. The default simulates every stage from the model's
/// `simulate` block with its seed.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Overrides the model's seed.
    pub seed: Option<u64>,
    /// Stop after this stage (default: run them all).
    pub until: Option<String>,
    /// Simulate without noise.
    pub noise_free: bool,
    /// Keep the rows each stage saw ([`StageResults::rows`]).
    pub keep_rows: bool,
    /// Measurements for stages, instead of simulation.
    pub data: Vec<Rows>,
}

impl Options {
    /// Adds the measurements of one stage.
    pub fn with_data(mut self, rows: Rows) -> Options {
        self.data.push(rows);
        self
    }

    /// Sets the seed.
    pub fn with_seed(mut self, seed: u64) -> Options {
        self.seed = Some(seed);
        self
    }

    /// Stops after `stage`.
    pub fn until(mut self, stage: &str) -> Options {
        self.until = Some(stage.to_string());
        self
    }
}

/// Runs the stages of `model` in order (up to [`Options::until`]).
pub fn run<'m>(model: &'m Model, opts: &Options) -> Result<Results<'m>, Error> {
    let stage_index = |name: &str| {
        model.stage(name).ok_or_else(|| Error::unknown("stage", name, model.stages.iter().map(|s| s.name.as_str())))
    };
    let mut popts = pipeline::Options {
        seed: opts.seed,
        noise_free: opts.noise_free,
        keep_rows: opts.keep_rows,
        ..pipeline::Options::default()
    };
    if let Some(u) = &opts.until {
        popts.last = Some(stage_index(u)?);
    }
    for rows in &opts.data {
        if !rows.belongs_to(model) {
            return Err(Error::unlocated(vec![Diagnostic::error(
                Kind::Data,
                format!("the rows for stage `{}` were built for another model", rows.stage_name()),
            )]));
        }
        let tables = rows.tables()?;
        popts.data.insert(rows.stage_index(), tables);
    }
    let run = pipeline::run(model, &popts).map_err(|d| Error::new(vec![d], &model.sources))?;
    Ok(Results { model, run })
}

/// The results of a run: one [`StageResults`] per stage that ran.
#[derive(Debug, Clone)]
pub struct Results<'m> {
    model: &'m Model,
    run: RunResult,
}

impl<'m> Results<'m> {
    /// The stage named `name`, if it ran.
    pub fn stage(&self, name: &str) -> Result<StageResults<'_>, Error> {
        let ran = || self.run.stages.iter().map(|r| self.model.stages[r.stage].name.as_str());
        match self.run.stages.iter().find(|r| self.model.stages[r.stage].name == name) {
            Some(r) => Ok(StageResults { model: self.model, result: r }),
            None if self.model.stage(name).is_some() => Err(Error::unlocated(vec![
                Diagnostic::error(Kind::Stage, format!("stage `{name}` did not run"))
                    .with_help(format!("the stages that ran: {}", ran().collect::<Vec<_>>().join(", "))),
            ])),
            None => Err(Error::unknown("stage", name, ran())),
        }
    }

    /// Every stage that ran, in order.
    pub fn stages(&self) -> impl Iterator<Item = StageResults<'_>> {
        self.run.stages.iter().map(|r| StageResults { model: self.model, result: r })
    }

    /// Whether every stage converged.
    pub fn ok(&self) -> bool {
        self.run.ok()
    }

    /// The report `calc run` prints (`.render()`) or writes as JSON (serde).
    pub fn report(&self) -> RunReport {
        RunReport::new(self.model, &self.run)
    }

    /// The pipeline's own result, addressed by index.
    pub fn raw(&self) -> &RunResult {
        &self.run
    }
}

/// One stage's results, by name.
#[derive(Debug, Clone, Copy)]
pub struct StageResults<'a> {
    model: &'a Model,
    result: &'a StageResult,
}

/// One estimated parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// `b[x]`, or `c` for a scalar parameter.
    pub name: String,
    /// The estimate in the parameter's display unit (`show`).
    pub value: f64,
    /// Its standard deviation in the display unit; `None` when the stage
    /// has no meaningful covariance (rank-deficient, not converged).
    pub sigma: Option<f64>,
    /// The display unit, as written in the model (`ug`, `ppm`, `arcsec`).
    pub unit: String,
    /// The estimate in SI.
    pub value_si: f64,
    /// Its standard deviation in SI.
    pub sigma_si: Option<f64>,
}

impl<'a> StageResults<'a> {
    /// The stage's name.
    pub fn name(&self) -> &'a str {
        &self.model.stages[self.result.stage].name
    }

    /// How the solve ended.
    pub fn status(&self) -> Status {
        self.result.status
    }

    /// The parameters the stage estimated, in covariance order.
    pub fn estimated(&self) -> Vec<&'a str> {
        self.result.free.iter().map(|s| self.model.slots[*s].name.as_str()).collect()
    }

    fn slot(&self, name: &str) -> Result<usize, Error> {
        self.model.slot(name).ok_or_else(|| Error::unknown("parameter", name, self.names()))
    }

    fn names(&self) -> impl Iterator<Item = &'a str> {
        self.model.slots.iter().map(|s| s.name.as_str())
    }

    /// The estimate of `name` (`b[x]`), with its sigma and unit.
    pub fn estimate(&self, name: &str) -> Result<Estimate, Error> {
        let slot = self.slot(name)?;
        if !self.result.free.contains(&slot) {
            return Err(Error::unlocated(vec![
                Diagnostic::error(Kind::Stage, format!("stage `{}` does not estimate `{name}`", self.name()))
                    .with_help(format!("read its value after the stage with `value(\"{name}\")`")),
            ]));
        }
        Ok(self.estimate_of(slot))
    }

    fn estimate_of(&self, slot: usize) -> Estimate {
        let show = &self.model.groups[self.model.slots[slot].group].show;
        let sigma_si = self.result.sigma(slot);
        Estimate {
            name: self.model.slots[slot].name.clone(),
            value: self.result.values[slot] / show.scale,
            sigma: sigma_si.map(|s| s / show.scale),
            unit: show.text.clone(),
            value_si: self.result.values[slot],
            sigma_si,
        }
    }

    /// Every estimate of the stage, in covariance order.
    pub fn estimates(&self) -> Vec<Estimate> {
        self.result.free.iter().map(|s| self.estimate_of(*s)).collect()
    }

    /// The value (SI) of any parameter after the stage, estimated or not.
    pub fn value(&self, name: &str) -> Result<f64, Error> {
        Ok(self.result.values[self.slot(name)?])
    }

    /// The covariance of the estimates (SI), addressed by name; `None` when
    /// the stage has no meaningful covariance.
    pub fn covariance(&self) -> Option<Covariance> {
        let c = self.result.covariance.as_ref()?;
        Some(Covariance { names: self.estimated().into_iter().map(String::from).collect(), matrix: c.clone() })
    }

    /// The rows the stage saw in its last pass, when [`Options::keep_rows`].
    pub fn rows(&self) -> Option<&'a crate::engine::data::Table> {
        self.result.passes.last()?.rows.as_ref()
    }
}

/// A covariance matrix with its rows and columns named by parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Covariance {
    names: Vec<String>,
    matrix: Matrix,
}

impl Covariance {
    /// The parameter of each row and column.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The matrix, SI, in the order of [`Covariance::names`].
    pub fn matrix(&self) -> &Matrix {
        &self.matrix
    }

    fn index(&self, name: &str) -> Result<usize, Error> {
        self.names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| Error::unknown("estimated parameter", name, self.names.iter().map(String::as_str)))
    }

    /// The covariance of `a` and `b` (SI).
    pub fn get(&self, a: &str, b: &str) -> Result<f64, Error> {
        Ok(self.matrix[(self.index(a)?, self.index(b)?)])
    }

    /// The correlation coefficient of `a` and `b`.
    pub fn correlation(&self, a: &str, b: &str) -> Result<f64, Error> {
        let (i, j) = (self.index(a)?, self.index(b)?);
        Ok(self.matrix[(i, j)] / (self.matrix[(i, i)] * self.matrix[(j, j)]).sqrt())
    }
}
