//! `calc analyze FILE` and `calc compare FILE...`

use super::{Format, Point, exit};
use calc::base::fmt::{g, table};
use calc::out::report::AnalysisReport;
use calc::study::analysis::{At, analyze_stage};
use std::path::PathBuf;

fn at(p: Point) -> At {
    match p {
        Point::Initial => At::Initial,
        Point::Truth => At::Truth,
    }
}

pub fn analyze(file: &std::path::Path, stage: Option<&str>, point: Point, format: Format) -> i32 {
    let (sources, model) = match super::load_or_report(file) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let stages: Vec<usize> = match stage {
        Some(s) => match model.stage(s) {
            Some(i) => vec![i],
            None => {
                eprintln!("error: no stage `{s}` in {}", file.display());
                return exit::DATA;
            }
        },
        None => (0..model.stages.len())
            .filter(|i| !matches!(model.stages[*i].source, calc::lang::model::StageSource::Estimates))
            .collect(),
    };
    if stages.is_empty() {
        // Nothing to analyse is not an empty success (as `calc run` says).
        let what = match model.stages.is_empty() {
            true => "the model declares no stage to analyse",
            false => "every stage of the model reads earlier stages' estimates: no data to analyse",
        };
        let d = calc::Diagnostic::error(calc::base::diagnostic::Kind::Stage, what);
        eprint!("{}", d.render(&sources));
        return super::error_code(&d);
    }
    let mut reports = Vec::new();
    let busy = super::Busy::start(&model.name);
    for (k, si) in stages.iter().copied().enumerate() {
        busy.say(format!("analysing stage {} ({} of {})", model.stages[si].name, k + 1, stages.len()));
        match analyze_stage(&model, si, at(point)) {
            Ok(a) => reports.push(AnalysisReport::new(&model, &a)),
            Err(d) => {
                drop(busy);
                eprint!("{}", d.render(&sources));
                return super::error_code(&d);
            }
        }
    }
    drop(busy);
    match format {
        Format::Json => super::out(
            &(serde_json::to_string_pretty(&serde_json::json!({ "model": model.name, "stages": reports }))
                .unwrap_or_default()
                + "\n"),
        ),
        Format::Table => super::out(&reports.iter().map(|r| r.render()).collect::<Vec<_>>().join("\n")),
    }
    exit::OK
}

/// One table per stage name the files share: the bound of every parameter
/// under each file's schedule.
pub fn compare(files: &[PathBuf], point: Point, format: Format) -> i32 {
    let mut all = Vec::new();
    for f in files {
        let (sources, model) = match super::load_or_report(f) {
            Ok(x) => x,
            Err(c) => return c,
        };
        let mut reps = Vec::new();
        for si in 0..model.stages.len() {
            if matches!(model.stages[si].source, calc::lang::model::StageSource::Estimates) {
                continue;
            }
            match analyze_stage(&model, si, at(point)) {
                Ok(a) => reps.push(AnalysisReport::new(&model, &a)),
                Err(d) => {
                    eprint!("{}", d.render(&sources));
                    return super::error_code(&d);
                }
            }
        }
        all.push((f.display().to_string(), reps));
    }
    let mut stage_names: Vec<String> = Vec::new();
    for (_, reps) in &all {
        for r in reps {
            if !stage_names.contains(&r.stage) && all.iter().all(|(_, rs)| rs.iter().any(|x| x.stage == r.stage)) {
                stage_names.push(r.stage.clone());
            }
        }
    }
    if format == Format::Json {
        let v: Vec<_> = all.iter().map(|(f, r)| serde_json::json!({ "file": f, "stages": r })).collect();
        super::out(&(serde_json::to_string_pretty(&v).unwrap_or_default() + "\n"));
        return exit::OK;
    }
    let mut out = String::new();
    for st in &stage_names {
        let per: Vec<&AnalysisReport> =
            all.iter().map(|(_, rs)| rs.iter().find(|r| &r.stage == st).expect("shared")).collect();
        let mut params: Vec<(String, String)> = Vec::new();
        for r in &per {
            for p in &r.params {
                if !params.iter().any(|(n, _)| *n == p.name) {
                    params.push((p.name.clone(), p.unit.clone()));
                }
            }
        }
        let short: Vec<String> = all
            .iter()
            .map(|(f, _)| {
                std::path::Path::new(f).file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default()
            })
            .collect();
        // Bounds from the data alone; a second column per file where its
        // declared priors change them.
        let priors: Vec<bool> = per.iter().map(|r| r.has_priors()).collect();
        let mut header = vec![format!("stage {st}"), "unit".to_string()];
        for (s, p) in short.iter().zip(&priors) {
            if *p {
                header.push(format!("{s} (data alone)"));
                header.push(format!("{s} (with priors)"));
            } else {
                header.push(s.clone());
            }
        }
        let cell = |c: Option<f64>| c.map(|v| g(v, 3)).unwrap_or_else(|| "unobs.".into());
        let mut rows: Vec<Vec<String>> = params
            .iter()
            .map(|(n, u)| {
                let mut row = vec![n.clone(), u.clone()];
                for (r, pr) in per.iter().zip(&priors) {
                    let p = r.params.iter().find(|p| &p.name == n);
                    row.push(p.map(|p| cell(p.crlb)).unwrap_or_else(|| "-".into()));
                    if *pr {
                        row.push(p.map(|p| cell(p.crlb_with_priors)).unwrap_or_else(|| "-".into()));
                    }
                }
                row
            })
            .collect();
        let mut tail = |label: &str, f: &dyn Fn(&AnalysisReport, bool) -> String| {
            let mut row = vec![label.to_string(), String::new()];
            for (r, pr) in per.iter().zip(&priors) {
                row.push(f(r, false));
                if *pr {
                    row.push(f(r, true));
                }
            }
            rows.push(row);
        };
        tail("rank", &|r, with| format!("{}/{}", if with { r.rank_with_priors } else { r.rank }, r.unknowns));
        tail("rows", &|r, _| r.rows.to_string());
        tail("total time (s)", &|r, _| g(r.total_time_s, 6));
        // Bounds in different units do not compare (ppm against ug), so
        // the worst-determined parameter is found per display unit: the
        // largest bound among the parameters shown in it.
        let mut units: Vec<&str> = Vec::new();
        for (_, u) in &params {
            if !units.contains(&u.as_str()) {
                units.push(u);
            }
        }
        for u in units {
            let worst = |r: &AnalysisReport, with: bool| {
                r.params
                    .iter()
                    .filter(|p| p.unit == u)
                    .filter_map(|p| if with { p.crlb_with_priors } else { p.crlb }.map(|c| (p, c)))
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(p, _)| p.name.clone())
            };
            if per.iter().zip(&priors).any(|(r, pr)| worst(r, false).is_some() || (*pr && worst(r, true).is_some())) {
                let mut row = vec!["worst determined".to_string(), u.to_string()];
                for (r, pr) in per.iter().zip(&priors) {
                    row.push(worst(r, false).unwrap_or_else(|| "-".into()));
                    if *pr {
                        row.push(worst(r, true).unwrap_or_else(|| "-".into()));
                    }
                }
                rows.push(row);
            }
        }
        out.push_str(&table(&header, &rows));
        out.push('\n');
    }
    super::out(&out);
    exit::OK
}
