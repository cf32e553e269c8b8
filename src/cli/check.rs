//! `calc check FILE...`

use super::{DiagFormat, exit};
use std::path::PathBuf;

pub fn run(files: &[PathBuf], format: DiagFormat) -> i32 {
    let mut code = exit::OK;
    let mut json = Vec::new();
    for f in files {
        let loaded = calc::lang::loader::load(f);
        let diags = loaded.diagnostics();
        if !diags.is_empty() {
            code = exit::MODEL;
        }
        match format {
            DiagFormat::Text => {
                if diags.is_empty() {
                    if let Ok(m) = &loaded.result {
                        let params: usize = m.slots.len();
                        super::out(&format!(
                            "{}: ok ({} parameters, {} schedules, {} stages)\n",
                            f.display(),
                            params,
                            m.schedules.len(),
                            m.stages.len()
                        ));
                    }
                } else {
                    eprint!("{}", calc::base::diagnostic::render_all(diags, &loaded.sources));
                    eprintln!("{}: {}", f.display(), super::summary(diags));
                }
            }
            DiagFormat::Json => json.push(serde_json::json!({
                "file": f.display().to_string(),
                "ok": diags.is_empty(),
                "diagnostics": diags.iter().map(|d| d.to_json(&loaded.sources)).collect::<Vec<_>>(),
            })),
        }
    }
    if format == DiagFormat::Json {
        super::out(&(serde_json::to_string_pretty(&serde_json::json!({ "files": json })).unwrap_or_default() + "\n"));
    }
    code
}
