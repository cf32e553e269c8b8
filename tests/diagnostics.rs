//! Data-driven diagnostics suite.
//!
//! Every `tests/errors/*.cal` is a small malformed model whose first line is
//! a `#` comment saying what is wrong with it. Each one is loaded, must fail
//! with at least one error, and the rendered diagnostics are compared with a
//! snapshot in `tests/snapshots/`. Helper files (imported by the cases) live
//! in `tests/errors/imports/` and are not cases themselves.
//!
//! To add a case, drop a file in `tests/errors/` and run
//! `INSTA_UPDATE=always cargo test --test diagnostics`, then read the new
//! snapshot: it must point at the right place and say what was expected.

use calc::base::diagnostic::{Diagnostic, Kind};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

/// How long one model may take to load before the case counts as hung.
const TIMEOUT: Duration = Duration::from_secs(60);

/// Cases whose import or I/O diagnostics may lack a source position.
///
/// A diagnostic about an import is placed on the `import` line that caused
/// it; only a file that cannot be read at all (the root file) has no line
/// to point at. These cases are about import cycles, missing files and
/// imports that escape the model's folder, so an `import` or `io`
/// diagnostic without a position is tolerated there, and nowhere else.
/// (Today every one of them does carry a position.)
const MAY_LACK_POSITION: &[&str] = &[
    "import_cycle.cal",
    "import_cycle_through_root.cal",
    "import_escapes_folder.cal",
    "import_escapes_folder_existing.cal",
    "import_missing_file.cal",
];

fn crate_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `path` relative to the crate root, with `/` separators, so that file
/// names in the rendered diagnostics are the same on every machine.
fn relative_to_root(path: &Path) -> PathBuf {
    let root = crate_root();
    let canonical_root = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
    let rel = path
        .strip_prefix(&canonical_root)
        .or_else(|_| path.strip_prefix(root))
        .unwrap_or_else(|_| panic!("{} is not inside the crate root {}", path.display(), root.display()));
    let parts: Vec<String> = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    PathBuf::from(parts.join("/"))
}

/// Replaces the machine-specific location of the crate with `<root>`.
fn redact_root(text: &str) -> String {
    let root = crate_root();
    let mut out = text.to_string();
    if let Ok(canonical) = root.canonicalize() {
        out = out.replace(&canonical.display().to_string(), "<root>");
    }
    out.replace(&root.display().to_string(), "<root>")
}

/// Loads a model on a separate thread, so that a panic or a hang becomes a
/// reported failure instead of taking the whole suite down.
fn load_guarded(path: &Path) -> Result<calc::lang::loader::Loaded, String> {
    let (tx, rx) = mpsc::channel();
    let owned = path.to_path_buf();
    let worker = std::thread::Builder::new()
        .name(format!("load {}", path.display()))
        .spawn(move || {
            let _ = tx.send(calc::lang::loader::load(&owned));
        })
        .map_err(|e| format!("cannot spawn a loader thread: {e}"))?;
    match rx.recv_timeout(TIMEOUT) {
        Ok(loaded) => {
            let _ = worker.join();
            Ok(loaded)
        }
        Err(mpsc::RecvTimeoutError::Timeout) => Err(format!("loading did not finish within {TIMEOUT:?}")),
        Err(mpsc::RecvTimeoutError::Disconnected) => {
            let msg = match worker.join() {
                Err(payload) => payload
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_else(|| "(no message)".into()),
                Ok(()) => "(the loader thread ended without a result)".into(),
            };
            Err(format!("loading panicked: {msg}"))
        }
    }
}

/// The first line of a case, without its `#`: what is wrong with the file.
fn description(text: &str) -> Option<String> {
    let first = text.lines().next()?;
    let rest = first.strip_prefix('#')?;
    let rest = rest.trim();
    (!rest.is_empty()).then(|| rest.to_string())
}

/// Problems with the diagnostics of one case that a snapshot cannot show.
fn structural_problems(case: &str, loaded: &calc::lang::loader::Loaded, diags: &[Diagnostic]) -> Vec<String> {
    let mut problems = Vec::new();
    if !diags.iter().any(Diagnostic::is_error) {
        problems.push(format!("{case}: expected at least one error, got none"));
    }
    for d in diags.iter().filter(|d| d.is_error()) {
        if d.kind == Kind::Internal {
            problems.push(format!("{case}: internal error (a bug in calc): {}", d.message));
        }
        match &d.primary {
            Some(label) => {
                let in_file = loaded
                    .sources
                    .get(label.span.file)
                    .is_some_and(|f| label.span.start <= label.span.end && (label.span.end as usize) <= f.text.len());
                if !in_file {
                    problems.push(format!("{case}: `{}` points outside its file", d.message));
                }
            }
            None => {
                let tolerated = MAY_LACK_POSITION.contains(&case) && matches!(d.kind, Kind::Import | Kind::Io);
                if !tolerated {
                    problems.push(format!("{case}: `{}` has no file:line:col", d.message));
                }
            }
        }
    }
    problems
}

#[test]
fn malformed_models() {
    let mut problems: Vec<String> = Vec::new();
    let mut cases = 0;
    insta::glob!("errors/*.cal", |path| {
        cases += 1;
        let case = path.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
        let rel = relative_to_root(path);
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let Some(what) = description(&text) else {
            problems.push(format!("{case}: the first line must be a `#` comment saying what is wrong"));
            return;
        };
        if !rel.exists() {
            problems.push(format!(
                "{case}: {} does not exist relative to {}; run the tests from the crate root",
                rel.display(),
                std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_default()
            ));
            return;
        }
        let loaded = match load_guarded(&rel) {
            Ok(l) => l,
            Err(msg) => {
                problems.push(format!("{case}: {msg}"));
                return;
            }
        };
        let diags = loaded.diagnostics();
        problems.extend(structural_problems(&case, &loaded, diags));
        let rendered = redact_root(&calc::base::diagnostic::render_all(diags, &loaded.sources));
        insta::with_settings!({ description => what, omit_expression => true }, {
            insta::assert_snapshot!(rendered);
        });
    });
    assert!(cases >= 36, "expected at least 36 cases in tests/errors, found {cases}");
    assert!(problems.is_empty(), "{} problem(s):\n{}", problems.len(), problems.join("\n"));
}

#[test]
fn reference_models_check_clean() {
    let dir = crate_root().join("models");
    let mut models: Vec<PathBuf> = [dir.clone(), dir.join("peers")]
        .iter()
        .flat_map(|d| std::fs::read_dir(d).unwrap_or_else(|e| panic!("cannot list {}: {e}", d.display())))
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "cal"))
        .collect();
    models.sort();
    assert!(!models.is_empty(), "no reference models in {}", dir.display());
    let mut failures = Vec::new();
    for model in &models {
        let rel = relative_to_root(model);
        match load_guarded(&rel) {
            Ok(loaded) => {
                let diags = loaded.diagnostics();
                if !diags.is_empty() || loaded.result.is_err() {
                    failures.push(redact_root(&calc::base::diagnostic::render_all(diags, &loaded.sources)));
                }
            }
            Err(msg) => failures.push(format!("{}: {msg}", rel.display())),
        }
    }
    assert!(failures.is_empty(), "reference models have diagnostics:\n{}", failures.join("\n"));
}

/// A time span that fails its check has no samples: that is its own error,
/// not also "reads measured ... but has no data" (whose "no schedule or
/// time span" would mislead, coming first).
#[test]
fn a_failed_time_span_is_one_error_not_two() {
    for (set, says) in [("span=0 h", "the time span must end after it starts"), ("dt=1e-7 s", "more than 2e9 samples")]
    {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
            .args(["run", "models/space_stable_18pos.cal", "--set", set])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("calc runs");
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{set}: {e}");
        // One for each of the two time-series stages.
        assert_eq!(e.matches(says).count(), 2, "{set}: {e}");
        assert!(e.contains("2 errors found"), "{set}: {e}");
        assert!(!e.contains("has no data"), "{set}: {e}");
    }
}
