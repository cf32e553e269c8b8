//! The documentation stays honest:
//!
//! - every `<!-- include: PATH -->` in `docs/*.md` is followed by a fenced
//!   block that is exactly the file at PATH (up to a trailing newline), and
//!   every top-level example model is included somewhere;
//! - every top-level `docs/examples/*.cal` checks without diagnostics;
//! - the solver settings table of `docs/language.md` lists exactly the
//!   solvers, settings, defaults, ranges and meanings of
//!   `calc::base::settings::SolverKind`.

mod common;

use calc::base::settings::SolverKind;
use std::path::PathBuf;

/// `docs/*.md`, sorted, as (path relative to the crate root, text).
fn doc_pages() -> Vec<(String, String)> {
    let mut pages: Vec<PathBuf> = std::fs::read_dir(common::path("docs"))
        .expect("docs/ exists")
        .map(|e| e.expect("readable docs/ entry").path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "md"))
        .collect();
    pages.sort();
    assert!(!pages.is_empty(), "no docs/*.md");
    pages
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let name = format!("docs/{}", p.file_name().unwrap_or_default().to_string_lossy());
            (name, text)
        })
        .collect()
}

/// Top-level `docs/examples/*.cal` (not `lib/`), sorted, relative to the crate root.
fn example_models() -> Vec<String> {
    let mut files: Vec<String> = std::fs::read_dir(common::path("docs/examples"))
        .expect("docs/examples/ exists")
        .map(|e| e.expect("readable docs/examples/ entry").path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "cal"))
        .map(|p| format!("docs/examples/{}", p.file_name().unwrap_or_default().to_string_lossy()))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no docs/examples/*.cal");
    files
}

/// One `<!-- include: PATH -->` and the fenced block that follows it.
struct Include {
    page: String,
    line: usize,
    path: String,
    block: Result<String, String>,
}

fn includes(page: &str, text: &str) -> Vec<Include> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (k, l) in lines.iter().enumerate() {
        let Some(rest) = l.trim().strip_prefix("<!-- include:") else { continue };
        let path = rest.trim_end().strip_suffix("-->").unwrap_or(rest).trim().to_string();
        let block = match lines.get(k + 1) {
            Some(open) if open.trim_start().starts_with("```") => {
                match lines[k + 2..].iter().position(|c| c.trim_end() == "```") {
                    Some(end) => Ok(lines[k + 2..k + 2 + end].join("\n")),
                    None => Err("the fenced block is not closed".to_string()),
                }
            }
            _ => Err("the next line does not open a fenced code block".to_string()),
        };
        out.push(Include { page: page.to_string(), line: k + 1, path, block });
    }
    out
}

#[test]
fn included_files_match_the_fenced_blocks() {
    let mut problems = Vec::new();
    let mut included = Vec::new();
    for (page, text) in doc_pages() {
        for inc in includes(&page, &text) {
            let at = format!("{}:{}: include of `{}`", inc.page, inc.line, inc.path);
            included.push(inc.path.clone());
            let file = match std::fs::read_to_string(common::path(&inc.path)) {
                Ok(f) => f,
                Err(e) => {
                    problems.push(format!("{at}: cannot read the file ({e})"));
                    continue;
                }
            };
            let want = file.strip_suffix('\n').unwrap_or(&file);
            match inc.block {
                Err(e) => problems.push(format!("{at}: {e}")),
                Ok(block) if block != want => {
                    let first = block.lines().zip(want.lines()).position(|(a, b)| a != b).map_or_else(
                        || {
                            format!(
                                "one is a prefix of the other ({} vs {} lines)",
                                block.lines().count(),
                                want.lines().count()
                            )
                        },
                        |k| format!("first difference at line {} of the block", k + 1),
                    );
                    problems.push(format!("{at}: the fenced block differs from the file; {first}"));
                }
                Ok(_) => {}
            }
        }
    }
    assert!(!included.is_empty(), "no `<!-- include: PATH -->` in docs/*.md");
    for ex in example_models() {
        if !included.contains(&ex) {
            problems.push(format!("{ex} is not included in any docs/*.md"));
        }
    }
    assert!(problems.is_empty(), "the docs drifted from their files:\n{}", problems.join("\n"));
}

#[test]
fn example_models_check_clean() {
    let mut problems = Vec::new();
    for ex in example_models() {
        let loaded = calc::lang::loader::load(&common::path(&ex));
        if loaded.result.is_err() || !loaded.diagnostics().is_empty() {
            problems
                .push(format!("{ex}:\n{}", calc::base::diagnostic::render_all(loaded.diagnostics(), &loaded.sources)));
        }
    }
    assert!(problems.is_empty(), "example models with diagnostics:\n{}", problems.join("\n"));
}

/// One row of the settings table: solver, setting, default, min, max,
/// whole number, meaning.
#[derive(Debug, PartialEq)]
struct SettingRow {
    solver: String,
    setting: String,
    default: f64,
    min: f64,
    max: f64,
    whole: bool,
    meaning: String,
}

const SETTINGS_HEADER: [&str; 5] = ["Solver", "Setting", "Default", "Range", "Meaning"];

fn cells(line: &str) -> Vec<String> {
    let t = line.trim();
    let t = t.strip_prefix('|').unwrap_or(t);
    let t = t.strip_suffix('|').unwrap_or(t);
    t.split('|').map(|c| c.trim().to_string()).collect()
}

fn unquote(s: &str) -> String {
    s.trim_matches('`').to_string()
}

fn number(s: &str, what: &str) -> f64 {
    s.trim().parse::<f64>().unwrap_or_else(|_| panic!("settings table: {what} `{s}` is not a number"))
}

/// The rows of the one table of docs/language.md whose header is
/// `| Solver | Setting | Default | Range | Meaning |`. A range is
/// `MIN to MAX`, followed by `, whole` for whole-number settings.
fn settings_table(text: &str) -> Vec<SettingRow> {
    let lines: Vec<&str> = text.lines().collect();
    let starts: Vec<usize> = (0..lines.len()).filter(|k| cells(lines[*k]) == SETTINGS_HEADER).collect();
    assert_eq!(starts.len(), 1, "docs/language.md needs exactly one table headed {SETTINGS_HEADER:?}");
    let mut rows = Vec::new();
    for l in lines[starts[0] + 2..].iter().take_while(|l| l.trim_start().starts_with('|')) {
        let c = cells(l);
        assert_eq!(c.len(), 5, "settings table row `{l}` does not have 5 cells");
        let (range, whole) = match c[3].strip_suffix(", whole") {
            Some(r) => (r, true),
            None => (c[3].as_str(), false),
        };
        let (lo, hi) =
            range.split_once(" to ").unwrap_or_else(|| panic!("settings table: range `{}` is not `MIN to MAX`", c[3]));
        rows.push(SettingRow {
            solver: unquote(&c[0]),
            setting: unquote(&c[1]),
            default: number(&c[2], "default"),
            min: number(lo, "minimum"),
            max: number(hi, "maximum"),
            whole,
            meaning: c[4].clone(),
        });
    }
    rows
}

/// A number as the table writes it: the shorter of plain and scientific.
fn short(x: f64) -> String {
    let (plain, sci) = (format!("{x}"), format!("{x:e}"));
    if sci.len() < plain.len() { sci } else { plain }
}

#[test]
fn solver_settings_table_matches_the_code() {
    let text = std::fs::read_to_string(common::path("docs/language.md")).expect("docs/language.md");
    let documented = settings_table(&text);
    let expected: Vec<SettingRow> = SolverKind::ALL
        .iter()
        .flat_map(|(name, kind)| {
            kind.settings().iter().map(move |s| SettingRow {
                solver: name.to_string(),
                setting: s.name.to_string(),
                default: s.default,
                min: s.min,
                max: s.max,
                whole: s.integer,
                meaning: s.doc.to_string(),
            })
        })
        .collect();
    if documented != expected {
        let table: Vec<String> = expected
            .iter()
            .map(|r| {
                let whole = if r.whole { ", whole" } else { "" };
                format!(
                    "| `{}` | `{}` | {} | {} to {}{whole} | {} |",
                    r.solver,
                    r.setting,
                    short(r.default),
                    short(r.min),
                    short(r.max),
                    r.meaning
                )
            })
            .collect();
        let diffs: Vec<String> = documented
            .iter()
            .zip(&expected)
            .filter(|(d, e)| d != e)
            .map(|(d, e)| format!("  documented {d:?}\n  code       {e:?}"))
            .collect();
        panic!(
            "the settings table of docs/language.md ({} rows) differs from src/base/settings.rs ({} rows):\n{}\n\
             the table should read:\n| Solver | Setting | Default | Range | Meaning |\n|---|---|---|---|---|\n{}",
            documented.len(),
            expected.len(),
            diffs.join("\n"),
            table.join("\n")
        );
    }
}
