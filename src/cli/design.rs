//! `calc design FILE --stage S --candidates NAME --choose K`

use super::{Format, exit};
use calc::base::fmt::{g, table};
use std::path::Path;

pub fn run(file: &Path, stage: &str, candidates: &str, k: usize, format: Format) -> i32 {
    let (sources, model) = match super::load_or_report(file) {
        Ok(x) => x,
        Err(c) => return c,
    };
    let Some(si) = model.stage(stage) else {
        eprintln!("error: no stage `{stage}` in {}", file.display());
        return exit::DATA;
    };
    let Some(ci) = model.schedules.iter().position(|s| s.name == candidates) else {
        let names: Vec<&str> = model.schedules.iter().map(|s| s.name.as_str()).collect();
        eprintln!("error: no schedule `{candidates}` in {} (schedules: {})", file.display(), names.join(", "));
        return exit::DATA;
    };
    let d = match calc::study::design::design(&model, si, ci, k) {
        Ok(d) => d,
        Err(e) => {
            eprint!("{}", e.render(&sources));
            return exit::DATA;
        }
    };
    match format {
        Format::Json => super::out(&(serde_json::to_string_pretty(&d).unwrap_or_default() + "\n")),
        Format::Table => {
            let st = &model.stages[si];
            let rows: Vec<Vec<String>> = st
                .estimate
                .iter()
                .zip(&d.crlb)
                .map(|(s, c)| {
                    let u = &model.groups[model.slots[*s].group].show;
                    vec![
                        model.slots[*s].name.clone(),
                        c.map(|v| g(v / u.scale, 3)).unwrap_or_else(|| "unobservable".into()),
                        u.text.clone(),
                    ]
                })
                .collect();
            let header = vec!["parameter".to_string(), "CRLB".into(), "unit".into()];
            let n = st.estimate.len();
            // Said in words, not only by the "unobservable" cells.
            let short = if d.design_rank < d.rank {
                format!(
                    "\nrank {} of {n}: these {k} rows leave {} combination(s) of the unknowns undetermined \
                     that the candidates determine; choose more rows\n",
                    d.design_rank,
                    d.rank - d.design_rank
                )
            } else if d.rank < n {
                format!(
                    "\nrank {} of {n}: not even all the candidates together determine every unknown \
                     (`calc analyze` of a stage on them names what is left)\n",
                    d.rank
                )
            } else {
                String::new()
            };
            super::out(&format!("{}\n{}{short}", d.text, table(&header, &rows)));
        }
    }
    exit::OK
}
