//! `calc jacobian FILE --stage NAME`

use super::{Format, Point, exit};
use calc::engine::data::noise_free_rows;
use calc::engine::jacobian::stage_jacobian;
use std::path::Path;

pub fn run(file: &Path, stage: &str, at: Point, format: Format, times: &[String]) -> i32 {
    let (sources, model) = match super::load_or_report(file) {
        Ok(x) => x,
        Err(code) => return code,
    };
    let Some(si) = model.stage(stage) else {
        let names: Vec<&str> = model.stages.iter().map(|s| s.name.as_str()).collect();
        eprintln!("error: no stage `{stage}` in {} (stages: {})", file.display(), names.join(", "));
        return exit::DATA;
    };
    let times = match parse_times(times) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::USAGE;
        }
    };
    let st = &model.stages[si];
    let default_times;
    let sel: Option<&[f64]> = if st.source.is_time() {
        if times.is_empty() {
            default_times = default_sample_times(st);
            Some(&default_times)
        } else {
            Some(&times)
        }
    } else {
        None
    };
    let truth = model.truth_values();
    let point = match at {
        Point::Initial => model.initial_values(),
        Point::Truth => truth.clone(),
    };
    if st.dynamics.is_some() {
        // A state-space stage: its transition and observations at steps.
        return match calc::engine::filtered::jacobian_table(&model, si, &point, &truth, &times) {
            Ok(table) => {
                match format {
                    Format::Json => super::out(&(serde_json::to_string_pretty(&table).unwrap_or_default() + "\n")),
                    Format::Table => super::out(&render(&table, at)),
                }
                exit::OK
            }
            Err(d) => {
                eprint!("{}", d.render(&sources));
                super::error_code(&d)
            }
        };
    }
    let rows = match noise_free_rows(&model, st, &truth, sel) {
        Ok(r) => r,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    let table = match stage_jacobian(&model, si, &point, None, &rows) {
        Ok(t) => t,
        Err(d) => {
            eprint!("{}", d.render(&sources));
            return super::error_code(&d);
        }
    };
    match format {
        Format::Json => super::out(&(serde_json::to_string_pretty(&table).unwrap_or_default() + "\n")),
        Format::Table => super::out(&render(&table, at)),
    }
    exit::OK
}

/// The text form of a Jacobian table.
pub fn render(t: &calc::engine::jacobian::JacobianTable, at: Point) -> String {
    let mut header = vec!["row".to_string(), "unit".to_string()];
    header.extend(t.columns.iter().zip(&t.column_units).map(|(c, u)| format!("{c} [{u}]")));
    let rows: Vec<Vec<String>> = (0..t.n_rows())
        .map(|r| {
            let mut row = vec![t.rows[r].clone(), t.row_units[r].clone()];
            row.extend((0..t.n_cols()).map(|c| calc::base::fmt::g(t.get(r, c), 6)));
            row
        })
        .collect();
    let at = match at {
        Point::Initial => "initial values",
        Point::Truth => "the truth",
    };
    format!(
        "stage {}: d(residual)/d(parameter) at {at}, {} rows x {} parameters (SI per SI)\n{}",
        t.stage,
        t.n_rows(),
        t.n_cols(),
        calc::base::fmt::table(&header, &rows)
    )
}

pub(super) fn parse_times(ts: &[String]) -> Result<Vec<f64>, String> {
    ts.iter()
        .map(|s| {
            let s = s.trim();
            let (num, scale) = if let Some(n) = s.strip_suffix('h') {
                (n, 3600.0)
            } else if let Some(n) = s.strip_suffix("min") {
                (n, 60.0)
            } else if let Some(n) = s.strip_suffix('s') {
                (n, 1.0)
            } else {
                (s, 1.0)
            };
            num.trim()
                .parse::<f64>()
                .ok()
                .map(|v| v * scale)
                .filter(|t| t.is_finite())
                .ok_or_else(|| format!("bad time `{s}` (a finite number: write e.g. 6h, 90s, 5min)"))
        })
        .collect()
}

/// At most 13 samples spread over a time-series stage.
fn default_sample_times(st: &calc::lang::model::Stage) -> Vec<f64> {
    match st.source {
        calc::lang::model::StageSource::Time { start, end, .. } => {
            (0..=12).map(|k| start + (end - start) * k as f64 / 12.0).collect()
        }
        _ => Vec::new(),
    }
}
