//! The layering of ARCHITECTURE.md, enforced: every module of the library
//! lives in a layer folder (`src/base`, `src/lang`, `src/engine`,
//! `src/study`, `src/out`), a layer imports only from itself and the layers
//! below it, the modules form no import cycle, and only the command line
//! prints.
//!
//! The test reads the sources, not the compiler's view: a `crate::a::b`
//! path in code (comments and string literals stripped) is an edge from the
//! file's module to `a::b`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, lowest first. A layer may use itself and every layer before it.
const LAYERS: [&str; 6] = ["base", "lang", "engine", "study", "out", "api"];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The source without comments and without the contents of string and
/// character literals, so that paths and macros named in prose or
/// messages are not taken for code.
fn code_only(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            i += 2;
            while i < b.len() && !b[i..].starts_with(b"*/") {
                i += 1;
            }
            i += 2;
        } else if b[i] == b'r' && (b[i + 1..].starts_with(b"\"") || b[i + 1..].starts_with(b"#")) {
            // Raw string r"..." or r#"..."#.
            let mut j = i + 1;
            let mut hashes = 0;
            while j < b.len() && b[j] == b'#' {
                hashes += 1;
                j += 1;
            }
            if j < b.len() && b[j] == b'"' {
                let close: Vec<u8> = std::iter::once(b'"').chain(std::iter::repeat_n(b'#', hashes)).collect();
                j += 1;
                while j < b.len() && !b[j..].starts_with(&close) {
                    j += 1;
                }
                i = j + close.len();
                out.push_str("\"\"");
            } else {
                out.push('r');
                i += 1;
            }
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("\"\"");
        } else if b[i] == b'\'' && i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') {
            // A char literal ('x' or '\n'); lifetimes ('a) pass through.
            i += 1;
            while i < b.len() && b[i] != b'\'' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("' '");
        } else {
            let c = src[i..].chars().next().unwrap();
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

fn ident_at(s: &str, i: usize) -> &str {
    let b = s.as_bytes();
    let mut j = i;
    while j < b.len() && is_ident(b[j]) {
        j += 1;
    }
    &s[i..j]
}

/// `layer::module` targets of every `crate::` path in `code`, including the
/// members of a `crate::{a::b, c::d}` group.
fn targets(code: &str) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    let mut from = 0;
    while let Some(k) = code[from..].find("crate::") {
        let at = from + k;
        from = at + 7;
        if at > 0 && is_ident(code.as_bytes()[at - 1]) {
            continue; // `$crate::` or part of a longer identifier
        }
        let rest = &code[from..];
        if let Some(group) = rest.strip_prefix('{') {
            // Top-level members of the group: `layer::module`.
            let mut depth = 0;
            let mut start = 0;
            for (i, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => {
                        push_path(&group[start..i], &mut out);
                        break;
                    }
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        push_path(&group[start..i], &mut out);
                        start = i + 1;
                    }
                    _ => {}
                }
            }
        } else {
            push_path(rest, &mut out);
        }
    }
    out
}

fn push_path(p: &str, out: &mut BTreeSet<(String, String)>) {
    let p = p.trim_start();
    let layer = ident_at(p, 0);
    let after = &p[layer.len()..];
    let module = after.strip_prefix("::").map(|m| ident_at(m.trim_start(), 0)).unwrap_or("");
    out.insert((layer.to_string(), module.to_string()));
}

struct Source {
    file: String,
    layer: String,
    module: String,
    code: String,
}

fn sources() -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let rel: Vec<String> =
                p.strip_prefix(&root).unwrap().iter().map(|c| c.to_string_lossy().into_owned()).collect();
            let layer = if rel.len() == 1 { "root".to_string() } else { rel[0].clone() };
            let module = match rel.len() {
                1 | 2 => rel.last().unwrap().trim_end_matches(".rs").to_string(),
                _ => rel[1].clone(),
            };
            let code = code_only(&std::fs::read_to_string(&p).unwrap());
            Source { file: rel.join("/"), layer, module, code }
        })
        .collect()
}

#[test]
fn every_library_module_is_in_a_layer_folder() {
    for s in sources() {
        assert!(
            LAYERS.contains(&s.layer.as_str()) || s.layer == "cli" || s.file == "lib.rs" || s.file == "main.rs",
            "{} is outside the layer folders {LAYERS:?}",
            s.file
        );
    }
}

#[test]
fn layers_import_only_from_below() {
    let mut wrong = Vec::new();
    for s in sources() {
        let Some(rank) = LAYERS.iter().position(|l| *l == s.layer) else { continue };
        for (layer, module) in targets(&s.code) {
            match LAYERS.iter().position(|l| *l == layer) {
                Some(r) if r <= rank => {}
                Some(_) => wrong.push(format!("{} ({}) uses {layer}::{module}", s.file, s.layer)),
                None => wrong.push(format!("{} uses crate::{layer}, which is not a layer", s.file)),
            }
        }
    }
    assert!(wrong.is_empty(), "imports against the layering:\n{}", wrong.join("\n"));
}

#[test]
fn modules_form_no_cycle() {
    // Nodes: layer::module. An edge a -> b when a file of a names b.
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for s in sources() {
        if !LAYERS.contains(&s.layer.as_str()) || s.module == "mod" {
            continue;
        }
        let from = format!("{}::{}", s.layer, s.module);
        let to = edges.entry(from.clone()).or_default();
        for (layer, module) in targets(&s.code) {
            let t = format!("{layer}::{module}");
            if t != from && !module.is_empty() {
                to.insert(t);
            }
        }
    }
    // Depth-first search with colours; a grey node reached again closes a cycle.
    fn visit<'a>(
        n: &'a str,
        edges: &'a BTreeMap<String, BTreeSet<String>>,
        colour: &mut BTreeMap<&'a str, u8>,
        stack: &mut Vec<&'a str>,
        cycles: &mut Vec<String>,
    ) {
        colour.insert(n, 1);
        stack.push(n);
        for m in edges.get(n).into_iter().flatten() {
            match colour.get(m.as_str()).copied().unwrap_or(0) {
                0 => visit(m, edges, colour, stack, cycles),
                1 => {
                    let start = stack.iter().position(|x| *x == m).unwrap();
                    let mut c: Vec<&str> = stack[start..].to_vec();
                    c.push(m);
                    cycles.push(c.join(" -> "));
                }
                _ => {}
            }
        }
        stack.pop();
        colour.insert(n, 2);
    }
    let mut colour = BTreeMap::new();
    let mut cycles = Vec::new();
    for n in edges.keys() {
        if colour.get(n.as_str()).copied().unwrap_or(0) == 0 {
            visit(n, &edges, &mut colour, &mut Vec::new(), &mut cycles);
        }
    }
    assert!(cycles.is_empty(), "module import cycles:\n{}", cycles.join("\n"));
}

#[test]
fn only_the_command_line_prints() {
    let mut printing = Vec::new();
    for s in sources() {
        if s.layer == "cli" || s.file == "main.rs" {
            continue;
        }
        for m in ["println!", "eprintln!", "print!", "eprint!", "dbg!", "std::process::exit"] {
            if s.code.contains(m) {
                printing.push(format!("{}: {m}", s.file));
            }
        }
    }
    assert!(printing.is_empty(), "the library prints or exits:\n{}", printing.join("\n"));
}

#[test]
fn the_scanner_sees_paths_and_groups_and_skips_prose() {
    // First principles: the three forms a path takes, and two that are not code.
    let code = code_only(
        "use crate::base::units::Dim;\n\
         use crate::{lang::model::{Model, Stage}, engine::tape};\n\
         // crate::out::report in a comment\n\
         let s = \"crate::study::design\";\n\
         let c = 'x'; fn f<'a>(x: &'a str) {}\n",
    );
    let t: Vec<(String, String)> = targets(&code).into_iter().collect();
    let want: Vec<(String, String)> = [("base", "units"), ("engine", "tape"), ("lang", "model")]
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
    assert_eq!(t, want);
}
