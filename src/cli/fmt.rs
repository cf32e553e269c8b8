//! `calc fmt FILE... [--check]`: the canonical layout of model files
//! ([`calc::lang::format`]).

use super::exit;
use calc::base::source::Sources;
use std::path::{Path, PathBuf};

pub fn run(paths: &[PathBuf], check: bool) -> i32 {
    if paths.len() == 1 && paths[0].as_os_str() == "-" {
        return stdin_to_stdout();
    }
    let mut files = Vec::new();
    let mut code = exit::OK;
    for p in paths {
        if p.is_dir() {
            if !cal_files(p, &mut files) {
                code = exit::MODEL;
            }
        } else {
            files.push(p.clone());
        }
    }
    let mut unformatted = Vec::new();
    for f in &files {
        let text = match std::fs::read_to_string(f) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: cannot read `{}` ({})", f.display(), e.kind());
                code = exit::MODEL;
                continue;
            }
        };
        let Some(formatted) = format_or_report(f, &text) else {
            code = exit::MODEL;
            continue;
        };
        if formatted == text {
            continue;
        }
        if check {
            unformatted.push(f.display().to_string());
        } else if let Err(e) = calc::base::output::write_atomic(f, formatted.as_bytes()) {
            eprintln!("error: cannot write `{}` ({e}); it was left as it was", f.display());
            code = code.max(exit::DATA);
        }
    }
    if !unformatted.is_empty() {
        super::out(&(unformatted.join("\n") + "\n"));
        eprintln!(
            "{} file{} not formatted; `calc fmt` rewrites {}",
            unformatted.len(),
            if unformatted.len() == 1 { " is" } else { "s are" },
            if unformatted.len() == 1 { "it" } else { "them" }
        );
        code = code.max(exit::MODEL);
    }
    code
}

/// `calc fmt -`: standard input formatted to standard output (for editors
/// that format through a pipe).
fn stdin_to_stdout() -> i32 {
    use std::io::Read;
    let mut text = String::new();
    if let Err(e) = std::io::stdin().read_to_string(&mut text) {
        eprintln!("error: cannot read standard input ({})", e.kind());
        return exit::MODEL;
    }
    match format_or_report(Path::new("<stdin>"), &text) {
        Some(f) => {
            super::out(&f);
            exit::OK
        }
        None => exit::MODEL,
    }
}

/// The formatted text, or `None` after printing why there is none.
fn format_or_report(name: &Path, text: &str) -> Option<String> {
    let mut sources = Sources::new();
    let id = sources.add(name, name.display().to_string(), calc::lang::loader::lone_cr_to_lf(text.to_string()));
    match calc::lang::format::format(id, text) {
        Ok(f) => Some(f),
        Err(diags) => {
            eprint!("{}", calc::base::diagnostic::render_all(&diags, &sources));
            eprintln!("{}: {}, not formatted", name.display(), super::summary(&diags));
            None
        }
    }
}

/// The `.cal` files under a folder, sorted, recursively (links to folders
/// are not followed). False if a folder could not be read.
fn cal_files(dir: &Path, out: &mut Vec<PathBuf>) -> bool {
    let Ok(entries) = std::fs::read_dir(dir) else {
        eprintln!("error: cannot read the folder `{}`", dir.display());
        return false;
    };
    let mut ok = true;
    let mut entries: Vec<_> = entries.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let p = e.path();
        match e.file_type() {
            Ok(t) if t.is_dir() => ok &= cal_files(&p, out),
            Ok(_) if p.extension().is_some_and(|x| x == "cal") => out.push(p),
            _ => {}
        }
    }
    ok
}
