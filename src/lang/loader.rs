//! Loading a model: the root file and its imports, parsed and checked.
//!
//! Imports are resolved relative to the importing file and must stay inside
//! the root file's folder tree; a file imported twice is loaded once, and a
//! cycle of imports is an error that names the cycle.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::paths::{self, Refused};
use crate::base::source::{FileId, Sources, Span};
use crate::lang::check;
use crate::lang::model::Model;
use crate::lang::syntax::{self, ast};
use std::path::{Path, PathBuf};

/// A model with the sources its diagnostics point into.
#[derive(Debug)]
pub struct Loaded {
    pub sources: Sources,
    /// The syntax trees of the files that parsed (imports first): what
    /// tools ask "what is declared where" of.
    pub files: Vec<ast::File>,
    pub result: Result<Model, Vec<Diagnostic>>,
}

impl Loaded {
    pub fn diagnostics(&self) -> &[Diagnostic] {
        match &self.result {
            Ok(_) => &[],
            Err(d) => d,
        }
    }
}

/// Loads, parses and checks the model in `path`.
pub fn load(path: &Path) -> Loaded {
    load_with(path, &[])
}

/// [`load`] with constants overridden: `(name, value text)` pairs, the
/// value written as in a model (`45 deg`).
pub fn load_with(path: &Path, overrides: &[(String, String)]) -> Loaded {
    load_with_extra(path, overrides, &[])
}

/// [`load_with`], and more statements checked with the model as if they
/// were part of it: `(name, text)` pairs, each parsed as a file of its own
/// that its diagnostics name (`calc export --map` writes its mapping as an
/// `export` declaration).
pub fn load_with_extra(path: &Path, overrides: &[(String, String)], extra: &[(String, String)]) -> Loaded {
    load_with_origin(path, overrides, "--set", extra)
}

/// [`load_with_extra`] with overrides that come from `origin`, which their
/// diagnostics name (`--set`, or a calibration file's `model.overrides`).
pub fn load_with_origin(
    path: &Path,
    overrides: &[(String, String)],
    origin: &str,
    extra: &[(String, String)],
) -> Loaded {
    let mut sources = Sources::new();
    let mut diags = Vec::new();
    let root_dir = match path.canonicalize() {
        Ok(p) => p.parent().map(Path::to_path_buf).unwrap_or_default(),
        Err(e) => {
            diags.push(Diagnostic::error(Kind::Io, format!("cannot read `{}` ({})", path.display(), e.kind())));
            return Loaded { sources, files: Vec::new(), result: Err(diags) };
        }
    };
    let mut files = Vec::new();
    let mut poisoned = Vec::new();
    let mut stack = Vec::new();
    let display = path.display().to_string();
    let names =
        Names { root_dir: root_dir.clone(), shown_dir: path.parent().map(Path::to_path_buf).unwrap_or_default() };
    visit(path, display, None, &names, &mut sources, &mut files, &mut stack, &mut diags, &mut poisoned);
    let mut parsed = Vec::new();
    for (name, text) in overrides {
        let id = sources.add(PathBuf::from(format!("{origin} {name}")), format!("{origin} {name}"), text.clone());
        let span = crate::base::source::Span::new(id, 0, text.len());
        match syntax::parse_expr(id, text) {
            Ok(e) => parsed.push((ast::Ident { name: name.clone(), span }, e)),
            Err(d) => diags.push(d),
        }
    }
    for (name, text) in extra {
        let id = sources.add(PathBuf::from(name), name.clone(), text.clone());
        let (file, errors) = syntax::parse(id, text);
        diags.extend(errors);
        files.push(file);
    }
    finish(sources, files, diags, poisoned, &parsed)
}

/// Parses and checks a model given as text (imports resolve against `dir`).
pub fn load_str(name: &str, text: &str, dir: &Path) -> Loaded {
    load_str_with(name, text, dir, &[], "")
}

/// [`load_str`] with `--set`-style overrides named after `origin` (the
/// Python package's `set=`).
pub fn load_str_with(name: &str, text: &str, dir: &Path, overrides: &[(String, String)], origin: &str) -> Loaded {
    let mut sources = Sources::new();
    let mut diags = Vec::new();
    let mut files = Vec::new();
    let mut poisoned = Vec::new();
    let root_dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let id = sources.add(root_dir.join(name), name, lone_cr_to_lf(text.to_string()));
    let mut stack = vec![root_dir.join(name)];
    let names = Names { root_dir: root_dir.clone(), shown_dir: dir.to_path_buf() };
    parse_and_follow(id, &names, &mut sources, &mut files, &mut stack, &mut diags, &mut poisoned);
    let mut parsed = Vec::new();
    for (name, text) in overrides {
        let id = sources.add(PathBuf::from(format!("{origin} {name}")), format!("{origin} {name}"), text.clone());
        let span = crate::base::source::Span::new(id, 0, text.len());
        match syntax::parse_expr(id, text) {
            Ok(e) => parsed.push((ast::Ident { name: name.clone(), span }, e)),
            Err(d) => diags.push(d),
        }
    }
    finish(sources, files, diags, poisoned, &parsed)
}

fn finish(
    sources: Sources,
    files: Vec<ast::File>,
    mut diags: Vec<Diagnostic>,
    poisoned: Vec<String>,
    overrides: &[(ast::Ident, ast::Expr)],
) -> Loaded {
    crate::base::suggest::reset_budget();
    let result = match check::check_full(&sources, &files, &poisoned, overrides) {
        Ok(mut model) if diags.is_empty() => {
            model.sources = sources.clone();
            Ok(model)
        }
        Ok(_) => Err(diags),
        Err(more) => {
            diags.extend(more);
            Err(diags)
        }
    };
    Loaded { sources, files, result }
}

/// Old Mac line ends (a CR alone) become LF, byte for byte, so that a
/// comment ends at its line and diagnostics count lines right; CRLF stays.
/// The formatter reads text the same way.
pub fn lone_cr_to_lf(text: String) -> String {
    if !text.contains('\r') {
        return text;
    }
    let mut b = text.into_bytes();
    for i in 0..b.len() {
        if b[i] == b'\r' && b.get(i + 1) != Some(&b'\n') {
            b[i] = b'\n';
        }
    }
    // Only ASCII bytes changed, so the text is still UTF-8.
    String::from_utf8(b).unwrap_or_default()
}

/// The root folder, and how to show paths inside it: relative to the folder
/// the root file was named from, so that every file of a model is shown the
/// same way.
struct Names {
    root_dir: PathBuf,
    shown_dir: PathBuf,
}

impl Names {
    fn show(&self, canon: &Path) -> String {
        match canon.strip_prefix(&self.root_dir) {
            Ok(rel) => self.shown_dir.join(rel).display().to_string(),
            Err(_) => canon.display().to_string(),
        }
    }
}

/// How deep imports may nest, the root model counting as the first file:
/// far more than a model needs, and far less than the parser's stack
/// guard allows (an import chain is parsed recursively).
pub const MAX_IMPORT_DEPTH: usize = 64;

/// What a file that is not a regular file is, in words.
fn file_type(m: &std::fs::Metadata) -> &'static str {
    let t = m.file_type();
    if t.is_dir() {
        return "a folder";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() || t.is_block_device() {
            return "a device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

#[allow(clippy::too_many_arguments)]
fn visit(
    path: &Path,
    display: String,
    from: Option<Span>,
    names: &Names,
    sources: &mut Sources,
    files: &mut Vec<ast::File>,
    stack: &mut Vec<PathBuf>,
    diags: &mut Vec<Diagnostic>,
    poisoned: &mut Vec<String>,
) {
    let root_dir = names.root_dir.as_path();
    let canon = if from.is_some() {
        // Paths that leave the root folder are refused before the file
        // system is asked anything about them.
        match paths::confine(root_dir, path) {
            Ok(p) => p,
            Err(Refused::Outside) => {
                diags.push(escape_error(&display, from, names));
                return;
            }
            Err(Refused::Io(e)) => {
                let mut d = Diagnostic::error(Kind::Import, format!("cannot find `{display}` ({})", e.kind()));
                if let Some(s) = from {
                    d = d.at(s, "imported here");
                }
                diags.push(d);
                return;
            }
        }
    } else {
        match path.canonicalize() {
            Ok(p) => p,
            Err(e) => {
                diags.push(Diagnostic::error(Kind::Import, format!("cannot find `{display}` ({})", e.kind())));
                return;
            }
        }
    };
    if let Some(pos) = stack.iter().position(|p| *p == canon) {
        let chain: Vec<String> = stack[pos..].iter().chain(std::iter::once(&canon)).map(|p| names.show(p)).collect();
        let mut d =
            Diagnostic::error(Kind::Import, "cyclic import").with_note(format!("import chain: {}", chain.join(" -> ")));
        if let Some(s) = from {
            d = d.at(s, "this import closes the cycle");
        }
        diags.push(d);
        return;
    }
    if sources.find_path(&canon).is_some() {
        return; // already loaded through another import
    }
    if let Some(s) = from
        && stack.len() >= MAX_IMPORT_DEPTH
    {
        let d = Diagnostic::error(Kind::Import, format!("imports are nested more than {MAX_IMPORT_DEPTH} deep"))
            .at(s, "one import too deep")
            .with_note(format!(
                "a chain of imports may be at most {MAX_IMPORT_DEPTH} files long, the root model first"
            ));
        diags.push(d);
        return;
    }
    // A FIFO, a device or a folder would block or fail the read: only
    // regular files are opened (the type is read without opening).
    let refused = |message: String| {
        let d = Diagnostic::error(Kind::Io, message);
        match from {
            Some(s) => d.at(s, "imported here"),
            None => d,
        }
    };
    let text = match std::fs::metadata(&canon) {
        Ok(m) if m.is_file() => std::fs::read_to_string(&canon).map(lone_cr_to_lf),
        Ok(m) => {
            let d = refused(format!("`{display}` is not a regular file ({})", file_type(&m)));
            diags.push(Diagnostic { kind: Kind::Import, ..d });
            return;
        }
        Err(e) => Err(e),
    };
    let text = match text {
        Ok(t) => t,
        Err(e) => {
            diags.push(refused(format!("cannot read `{display}` ({})", e.kind())));
            return;
        }
    };
    let shown = if from.is_some() { names.show(&canon) } else { display };
    let id = sources.add(canon.clone(), shown, text);
    stack.push(canon);
    parse_and_follow(id, names, sources, files, stack, diags, poisoned);
}

fn escape_error(display: &str, from: Option<Span>, names: &Names) -> Diagnostic {
    let shown =
        if names.shown_dir.as_os_str().is_empty() { ".".to_string() } else { names.shown_dir.display().to_string() };
    let mut d = Diagnostic::error(Kind::Import, format!("`{display}` is outside the model's folder"))
        .with_note(format!("imports must stay inside the folder of the root model ({shown})"));
    if let Some(s) = from {
        d = d.at(s, "escapes the root folder");
    }
    d
}

fn parse_and_follow(
    id: FileId,
    names: &Names,
    sources: &mut Sources,
    files: &mut Vec<ast::File>,
    stack: &mut Vec<PathBuf>,
    diags: &mut Vec<Diagnostic>,
    poisoned: &mut Vec<String>,
) {
    let (text, path) = match sources.get(id) {
        Some(f) => (f.text.clone(), f.path.clone()),
        None => return,
    };
    let (file, syntax_errors) = syntax::parse(id, &text);
    if !syntax_errors.is_empty() {
        poisoned.extend(declared_words(&text));
    }
    diags.extend(syntax_errors);
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    for item in &file.items {
        if let ast::Item::Import { path: p, span } = item {
            let target = dir.join(p);
            visit(&target, p.clone(), Some(*span), names, sources, files, stack, diags, poisoned);
        }
    }
    stack.pop();
    files.push(file);
}

/// Names that lines of a file declare, read without the parser: used after
/// a syntax error so that references to a broken declaration stay silent.
fn declared_words(text: &str) -> Vec<String> {
    const DECL: &[&str] = &["const", "param", "let", "fn", "measure", "control", "schedule", "stage"];
    let mut out = Vec::new();
    for line in text.lines() {
        let mut words = line.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).filter(|w| !w.is_empty());
        if let (Some(kw), Some(name)) = (words.next(), words.next())
            && DECL.contains(&kw)
        {
            out.push(name.to_string());
            if kw == "control" {
                out.extend(words.take_while(|w| *w != "rad").map(str::to_string));
            }
        }
    }
    out
}
