//! `Model` and `Run`: a checked model and what running it gave. Every
//! command does what the command line's does (the same library calls, the
//! same JSON text), with the GIL released while calc computes, so that
//! threads of a Dask worker run in parallel.

use crate::errors::{Failure, raise};
use crate::frames::{self, Columns};
use calc::base::source::Sources;
use calc::engine::pipeline::{self, RunResult};
use calc::lang::loader;
use calc::lang::model::StageSource;
use calc::out::report::{AnalysisReport, RunReport};
use calc::study::mc_reduce::{McPart, Shard};
use calc::study::montecarlo::{self, McOptions};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;

/// How a model was given, to load it again with overrides.
#[derive(Clone)]
enum Origin {
    File(PathBuf),
    Text { name: String, text: String, dir: PathBuf },
}

/// What overrides are called in diagnostics (`set lat`), after `set=`.
const SET: &str = "set";

fn load_origin(origin: &Origin, set: &[(String, String)]) -> Result<calc::Model, Failure> {
    for (k, (name, _)) in set.iter().enumerate() {
        if set[..k].iter().any(|(n, _)| n == name) {
            return Err(Failure::data(format!("set: `{name}` is given twice")));
        }
    }
    let loaded = match origin {
        Origin::File(p) => loader::load_with_origin(p, set, SET, &[]),
        Origin::Text { name, text, dir } => loader::load_str_with(name, text, dir, set, SET),
    };
    loaded.result.map_err(|d| {
        let mut f = Failure::new(&d, &loaded.sources);
        // An unreadable file is the model's problem here, as for `calc run`.
        f.class = crate::errors::Class::Model;
        f
    })
}

/// A checked model (`calc.load`, `calc.loads`).
#[pyclass(frozen, module = "calc._native")]
pub struct Model {
    origin: Origin,
    model: Arc<calc::Model>,
}

/// Reads and checks the model in `path` and the files it imports.
#[pyfunction]
#[pyo3(signature = (path, set = Vec::new()))]
pub fn load(py: Python<'_>, path: PathBuf, set: Vec<(String, String)>) -> PyResult<Model> {
    let origin = Origin::File(path);
    let model = raise(py, py.detach(|| load_origin(&origin, &set)))?;
    Ok(Model { origin, model: Arc::new(model) })
}

/// A model from text; imports resolve against `dir`.
#[pyfunction]
#[pyo3(signature = (text, name = "<string>".to_string(), dir = PathBuf::from("."), set = Vec::new()))]
pub fn loads(py: Python<'_>, text: String, name: String, dir: PathBuf, set: Vec<(String, String)>) -> PyResult<Model> {
    let origin = Origin::Text { name, text, dir };
    let model = raise(py, py.detach(|| load_origin(&origin, &set)))?;
    Ok(Model { origin, model: Arc::new(model) })
}

fn stage_index(model: &calc::Model, name: &str) -> Result<usize, Failure> {
    model.stage(name).ok_or_else(|| {
        let names: Vec<&str> = model.stages.iter().map(|s| s.name.as_str()).collect();
        let mut msg = format!("no stage `{name}` (stages: {})", names.join(", "));
        if let Some(c) = calc::base::suggest::closest(name, names.iter().copied()) {
            msg.push_str(&format!("; did you mean `{c}`?"));
        }
        Failure::data(msg)
    })
}

/// One stage's frame as Python hands it over: stage, header, numeric
/// columns, labels.
type Frame<'py> = (String, Vec<String>, PyReadonlyArray2<'py, f64>, Option<Vec<String>>);

/// Rows of numbers (row-major) as a 2-D array.
fn array2(py: Python<'_>, rows: usize, cols: usize, v: Vec<f64>) -> PyResult<Bound<'_, PyArray2<f64>>> {
    let a = Array2::from_shape_vec((rows, cols), v)
        .map_err(|e| Failure::data(format!("an array of the wrong size ({e}); this is a bug in calc")).into_py(py))?;
    Ok(a.into_pyarray(py))
}

#[pymethods]
impl Model {
    /// The model's name (its first comment line, or the file name).
    #[getter]
    fn name(&self) -> String {
        self.model.name.clone()
    }

    /// The stages, in order.
    #[getter]
    fn stages(&self) -> Vec<String> {
        self.model.stages.iter().map(|s| s.name.clone()).collect()
    }

    /// The same model with constants overridden (`[("lat", "45 deg")]`).
    fn with_set(&self, py: Python<'_>, set: Vec<(String, String)>) -> PyResult<Model> {
        let model = raise(py, py.detach(|| load_origin(&self.origin, &set)))?;
        Ok(Model { origin: self.origin.clone(), model: Arc::new(model) })
    }

    /// Runs the stages (up to `stage`): `data` as (stage, header, numeric
    /// columns, labels) in the data-file format, `recordings` as (name,
    /// path).
    #[pyo3(signature = (data = Vec::new(), recordings = Vec::new(), seed = None, stage = None))]
    fn run(
        &self,
        py: Python<'_>,
        data: Vec<Frame<'_>>,
        recordings: Vec<(String, PathBuf)>,
        seed: Option<u64>,
        stage: Option<String>,
    ) -> PyResult<Run> {
        let mut texts = Vec::with_capacity(data.len());
        for (st, header, numeric, labels) in &data {
            let cols = Columns { header, numeric: numeric.as_array(), labels: labels.as_deref() };
            texts.push((st.clone(), raise(py, frames::to_csv(st, &cols))?));
        }
        let model = self.model.clone();
        raise(py, py.detach(move || run_model(model, texts, recordings, seed, stage)))
    }

    /// The data a stage would see (`calc simulate`): header, numeric
    /// columns (rows by columns), their names, labels.
    #[pyo3(signature = (stage, seed = None))]
    #[allow(clippy::type_complexity)]
    fn simulate<'py>(
        &self,
        py: Python<'py>,
        stage: String,
        seed: Option<u64>,
    ) -> PyResult<(Vec<String>, Bound<'py, PyArray2<f64>>, Vec<String>, Option<Vec<String>>)> {
        let model = self.model.clone();
        let t = raise(py, py.detach(move || simulate(&model, &stage, seed)))?;
        Ok((t.header, t.numeric.into_pyarray(py), t.numeric_names, t.labels))
    }

    /// The Jacobian of a stage's residuals (`calc jacobian`): values (rows
    /// by parameters, SI per SI), row labels, column labels, row units,
    /// column units, residuals.
    #[pyo3(signature = (stage, at = "truth".to_string(), times = None))]
    #[allow(clippy::type_complexity)]
    fn jacobian<'py>(
        &self,
        py: Python<'py>,
        stage: String,
        at: String,
        times: Option<PyReadonlyArray1<'py, f64>>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f64>>,
        Vec<String>,
        Vec<String>,
        Vec<String>,
        Vec<String>,
        Bound<'py, PyArray1<f64>>,
    )> {
        let times: Option<Vec<f64>> = times.map(|t| t.as_array().to_vec());
        let model = self.model.clone();
        let t = raise(py, py.detach(move || jacobian(&model, &stage, &at, times)))?;
        let (r, c) = (t.n_rows(), t.n_cols());
        let values = array2(py, r, c, t.values)?;
        Ok((values, t.rows, t.columns, t.row_units, t.column_units, PyArray1::from_vec(py, t.residuals)))
    }

    /// `calc analyze --format json` for one stage or every stage that reads data.
    #[pyo3(signature = (stage = None, at = "truth".to_string()))]
    fn analyze(&self, py: Python<'_>, stage: Option<String>, at: String) -> PyResult<String> {
        let model = self.model.clone();
        raise(py, py.detach(move || analyze(&model, stage.as_deref(), &at)))
    }

    /// `calc mc --format json`, or with `shard` the part of that shard.
    #[pyo3(signature = (trials, seed = None, stage = None, threads = None, shard = None))]
    fn mc(
        &self,
        py: Python<'_>,
        trials: usize,
        seed: Option<u64>,
        stage: Option<String>,
        threads: Option<usize>,
        shard: Option<(usize, usize)>,
    ) -> PyResult<String> {
        let model = self.model.clone();
        raise(py, py.detach(move || mc(&model, trials, seed, stage.as_deref(), threads, shard)))
    }
}

fn run_model(
    model: Arc<calc::Model>,
    texts: Vec<(String, String)>,
    recordings: Vec<(String, PathBuf)>,
    seed: Option<u64>,
    stage: Option<String>,
) -> Result<Run, Failure> {
    let m = &*model;
    let mut sources = m.sources.clone();
    let mut opts = pipeline::Options { seed, keep_rows: true, ..pipeline::Options::default() };
    if let Some(s) = &stage {
        opts.last = Some(stage_index(m, s)?);
    }
    let mut warnings = Vec::new();
    let mut bad = Vec::new();
    for (st, text) in &texts {
        let si = stage_index(m, st)?;
        let name = format!("data of stage {st}");
        let id = sources.add(PathBuf::from(&name), name, text.clone());
        match calc::engine::datafile::parse_csv(m, si, &mut sources, id, text, &mut warnings) {
            Ok(t) => {
                opts.data.insert(si, t);
            }
            Err(d) => bad.extend(d),
        }
    }
    if !bad.is_empty() {
        return Err(Failure::new(&bad, &sources));
    }
    for (name, path) in &recordings {
        let Some(i) = m.recordings.iter().position(|r| &r.name == name) else {
            let names: Vec<&str> = m.recordings.iter().map(|r| r.name.as_str()).collect();
            return Err(Failure::data(format!(
                "the model has no recording `{name}` (recordings: {})",
                names.join(", ")
            )));
        };
        let samples = calc::engine::recording::load(m, i, path, &mut sources).map_err(|d| Failure::one(d, &sources))?;
        opts.recordings.insert(i, Arc::new(samples));
    }
    let result = pipeline::run(m, &opts).map_err(|d| Failure::one(d, &sources))?;
    warnings.extend(result.warnings.iter().cloned());
    // `calc run --format json`: the report, then its warnings.
    let mut v = serde_json::to_value(RunReport::new(m, &result)).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.insert("warnings".into(), warnings.iter().map(|w| w.to_json(&sources)).collect());
    }
    let json = serde_json::to_string_pretty(&v).unwrap_or_default() + "\n";
    Ok(Run { model, result, json })
}

fn simulate(model: &calc::Model, stage: &str, seed: Option<u64>) -> Result<frames::Table, Failure> {
    let si = stage_index(model, stage)?;
    if matches!(model.stages[si].source, StageSource::Estimates) {
        return Err(Failure::data(format!("stage `{stage}` reads no measurements, so there is nothing to simulate")));
    }
    let opts = pipeline::Options { seed, last: Some(si), keep_rows: true, ..pipeline::Options::default() };
    let result = pipeline::run(model, &opts).map_err(|d| Failure::one(d, &model.sources))?;
    let Some(sr) = result.stages.last().filter(|s| s.stage == si) else {
        return Err(Failure::data(format!("an earlier stage did not converge, so `{stage}` was not reached")));
    };
    let passes: Vec<calc::engine::data::Table> = sr.passes.iter().filter_map(|p| p.rows.clone()).collect();
    frames::from_csv(&calc::engine::datafile::write_csv(model, &model.stages[si], &passes))
}

fn point(model: &calc::Model, at: &str) -> Result<Vec<f64>, Failure> {
    match at {
        "truth" => Ok(model.truth_values()),
        "initial" => Ok(model.initial_values()),
        _ => Err(Failure::data(format!("at = `{at}`: expected `truth` or `initial`"))),
    }
}

fn jacobian(
    model: &calc::Model,
    stage: &str,
    at: &str,
    times: Option<Vec<f64>>,
) -> Result<calc::engine::jacobian::JacobianTable, Failure> {
    let si = stage_index(model, stage)?;
    let point = point(model, at)?;
    let st = &model.stages[si];
    // As `calc jacobian`: 13 times from the start to the end of a time series.
    let times = match (&st.source, times) {
        (StageSource::Time { .. }, Some(t)) => Some(t),
        (StageSource::Time { start, end, .. }, None) => {
            Some((0..=12).map(|k| start + (end - start) * k as f64 / 12.0).collect())
        }
        _ => None,
    };
    let truth = model.truth_values();
    let rows = calc::engine::data::noise_free_rows(model, st, &truth, times.as_deref())
        .map_err(|d| Failure::one(d, &model.sources))?;
    calc::engine::jacobian::stage_jacobian(model, si, &point, None, &rows).map_err(|d| Failure::one(d, &model.sources))
}

fn analyze(model: &calc::Model, stage: Option<&str>, at: &str) -> Result<String, Failure> {
    let at = match at {
        "truth" => calc::study::analysis::At::Truth,
        "initial" => calc::study::analysis::At::Initial,
        _ => return Err(Failure::data(format!("at = `{at}`: expected `truth` or `initial`"))),
    };
    let stages: Vec<usize> = match stage {
        Some(s) => vec![stage_index(model, s)?],
        None => {
            (0..model.stages.len()).filter(|i| !matches!(model.stages[*i].source, StageSource::Estimates)).collect()
        }
    };
    let mut reports = Vec::new();
    for si in stages {
        let a = calc::study::analysis::analyze_stage(model, si, at).map_err(|d| Failure::one(d, &model.sources))?;
        reports.push(AnalysisReport::new(model, &a));
    }
    let v = serde_json::json!({ "model": model.name, "stages": reports });
    Ok(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n")
}

fn mc(
    model: &calc::Model,
    trials: usize,
    seed: Option<u64>,
    stage: Option<&str>,
    threads: Option<usize>,
    shard: Option<(usize, usize)>,
) -> Result<String, Failure> {
    if trials == 0 {
        return Err(Failure::data("trials must be at least 1"));
    }
    if let Some(t) = threads
        && !(1..=1024).contains(&t)
    {
        return Err(Failure::data(format!("threads = {t}: must be between 1 and 1024")));
    }
    let last = stage.map(|s| stage_index(model, s)).transpose()?;
    let which = match shard {
        Some((i, n)) => Shard::new(i, n).map_err(Failure::data)?,
        None => Shard::WHOLE,
    };
    let opts = McOptions { trials, seed, threads, last, progress: None };
    let part = montecarlo::run_part(model, &opts, which).map_err(|d| Failure::one(d, &model.sources))?;
    if shard.is_some() {
        return Ok(serde_json::to_string(&part).unwrap_or_default());
    }
    report_json(&[("the run".to_string(), part)])
}

fn report_json(parts: &[(String, McPart)]) -> Result<String, Failure> {
    let report = montecarlo::merge(parts).map_err(|d| Failure::one(d, &Sources::default()))?;
    Ok(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n")
}

/// `calc mc merge`: parts as (name, JSON text) to the report's JSON text.
#[pyfunction]
pub fn mc_merge(py: Python<'_>, parts: Vec<(String, String)>) -> PyResult<String> {
    raise(
        py,
        py.detach(move || {
            let mut read = Vec::with_capacity(parts.len());
            for (name, text) in parts {
                let p = McPart::from_json(&text).map_err(|d| Failure::data(format!("`{name}`: {}", d.message)))?;
                read.push((name, p));
            }
            report_json(&read)
        }),
    )
}

/// What running a model gave (`Model.run`).
#[pyclass(frozen, module = "calc._native")]
pub struct Run {
    model: Arc<calc::Model>,
    result: RunResult,
    json: String,
}

impl Run {
    fn stage(&self, name: &str) -> Result<&pipeline::StageResult, Failure> {
        let si = stage_index(&self.model, name)?;
        self.result
            .stages
            .iter()
            .find(|r| r.stage == si)
            .ok_or_else(|| Failure::data(format!("stage `{name}` did not run")))
    }
}

#[pymethods]
impl Run {
    /// The text `calc run --format json` prints.
    fn json(&self) -> String {
        self.json.clone()
    }

    /// The tables `calc run` prints.
    fn text(&self) -> String {
        RunReport::new(&self.model, &self.result).render()
    }

    /// Whether every stage converged and fitted.
    #[getter]
    fn ok(&self) -> bool {
        self.result.ok()
    }

    /// Every estimate: stages, names, values and sigmas in display units
    /// (NaN: no sigma), units, values and sigmas in SI.
    #[allow(clippy::type_complexity)]
    fn estimates<'py>(
        &self,
        py: Python<'py>,
    ) -> (
        Vec<String>,
        Vec<String>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Vec<String>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
    ) {
        let m = &self.model;
        let (mut stages, mut names, mut units) = (Vec::new(), Vec::new(), Vec::new());
        let (mut value, mut sigma, mut value_si, mut sigma_si) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in &self.result.stages {
            for s in &r.free {
                let show = &m.groups[m.slots[*s].group].show;
                let sg = r.sigma(*s).unwrap_or(f64::NAN);
                stages.push(m.stages[r.stage].name.clone());
                names.push(m.slots[*s].name.clone());
                units.push(show.text.clone());
                value.push(r.values[*s] / show.scale);
                sigma.push(sg / show.scale);
                value_si.push(r.values[*s]);
                sigma_si.push(sg);
            }
        }
        let a = |v: Vec<f64>| PyArray1::from_vec(py, v);
        (stages, names, a(value), a(sigma), units, a(value_si), a(sigma_si))
    }

    /// The covariance of a stage's estimates (SI) and their names; None
    /// where the stage has no meaningful covariance.
    #[allow(clippy::type_complexity)]
    fn covariance<'py>(
        &self,
        py: Python<'py>,
        stage: String,
    ) -> PyResult<Option<(Vec<String>, Bound<'py, PyArray2<f64>>)>> {
        let r = raise(py, self.stage(&stage))?;
        let Some(c) = &r.covariance else { return Ok(None) };
        let names = r.free.iter().map(|s| self.model.slots[*s].name.clone()).collect();
        Ok(Some((names, array2(py, c.rows(), c.cols(), c.as_slice().to_vec())?)))
    }

    /// A stage's residuals at its estimates: labels, times (s), component
    /// names, their SI units, then residuals, sigmas, measured and fitted
    /// values (rows by components, SI; NaN where there is none).
    #[allow(clippy::type_complexity)]
    fn residuals<'py>(
        &self,
        py: Python<'py>,
        stage: String,
    ) -> PyResult<(
        Vec<String>,
        Bound<'py, PyArray1<f64>>,
        Vec<String>,
        Vec<String>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
    )> {
        let si = raise(py, stage_index(&self.model, &stage))?;
        let t = raise(
            py,
            calc::study::residuals::stage_residuals(&self.model, &self.result, si)
                .map_err(|d| Failure::one(d, &self.model.sources)),
        )?;
        let (r, c) = (t.n_rows(), t.n_components());
        let names = t.components.iter().map(|c| c.name.clone()).collect();
        let units = t.components.iter().map(|c| c.unit.clone()).collect();
        Ok((
            t.labels,
            PyArray1::from_vec(py, t.times),
            names,
            units,
            array2(py, r, c, t.residuals)?,
            array2(py, r, c, t.sigmas)?,
            array2(py, r, c, t.measured)?,
            array2(py, r, c, t.fitted)?,
        ))
    }
}
