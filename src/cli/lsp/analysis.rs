//! One open document checked as `calc check` would check it (imports read
//! from disk), and what the editor asks of it.

use super::convert::{self, LineIndex};
use calc::base::diagnostic::{Diagnostic, Severity};
use calc::base::source::{FileId, Span};
use calc::lang::loader::{self, Loaded};
use calc::lang::symbols::{Symbol, SymbolKind, Symbols};
use calc::lang::syntax::ast;
use lsp_types as lsp;
use std::path::{Path, PathBuf};

/// The root file of every analysis: the document itself.
const ROOT: FileId = FileId(0);

pub struct Analysis {
    pub loaded: Loaded,
    pub symbols: Symbols,
    /// The document's folder, which imports and shown paths are relative to.
    dir: PathBuf,
}

impl Analysis {
    /// Checks `text` as the file `path` (a document without a path is
    /// checked as if in the current folder).
    pub fn new(path: Option<&Path>, text: &str) -> Analysis {
        let dir = path.and_then(Path::parent).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
        let name = path.and_then(Path::file_name).map_or("untitled.cal".into(), |n| n.to_string_lossy().into_owned());
        let loaded = loader::load_str(&name, text, &dir);
        let symbols = Symbols::new(&loaded.files, loaded.result.as_ref().ok());
        Analysis { loaded, symbols, dir }
    }

    fn root_text(&self) -> &str {
        self.loaded.sources.get(ROOT).map_or("", |f| f.text.as_str())
    }

    fn offset(&self, p: lsp::Position) -> usize {
        LineIndex::new(self.root_text()).offset(p)
    }

    /// The diagnostics of `calc check`, on the document. One found in an
    /// imported file is shown on the `import` line it comes through, and
    /// points to where it is.
    pub fn diagnostics(&self) -> Vec<lsp::Diagnostic> {
        let root = self.root_text();
        let ix = LineIndex::new(root);
        let imports = self.root_imports();
        self.loaded.diagnostics().iter().map(|d| self.diagnostic(d, &ix, &imports)).collect()
    }

    /// The root's `import` lines and the file each brings in, by the order
    /// files were loaded (an import's own imports follow it).
    fn root_imports(&self) -> Vec<(Span, FileId)> {
        let mut out: Vec<(Span, FileId)> = Vec::new();
        for f in &self.loaded.files {
            for item in &f.items {
                if let ast::Item::Import { path, span } = item
                    && span.file == ROOT
                    && let Ok(canon) = self.dir.join(path).canonicalize()
                    && let Some(id) = self.loaded.sources.find_path(&canon)
                {
                    out.push((*span, id));
                }
            }
        }
        out
    }

    fn diagnostic(&self, d: &Diagnostic, ix: &LineIndex, imports: &[(Span, FileId)]) -> lsp::Diagnostic {
        let sources = &self.loaded.sources;
        let mut message = d.message.clone();
        let mut related = Vec::new();
        let range = match &d.primary {
            Some(p) if p.span.file == ROOT => {
                if !p.message.is_empty() {
                    message.push_str(&format!("\n{}", p.message));
                }
                ix.range(p.span.start as usize, p.span.end as usize)
            }
            Some(p) => {
                let file = sources.get(p.span.file);
                let (line, col) = file.map_or((0, 0), |f| f.line_col(p.span.start as usize));
                let name = file.map_or(String::new(), |f| self.shown(&f.path));
                message = format!("{name}:{line}:{col}: {message}");
                if let Some(loc) = convert::location(sources, p.span) {
                    related.push(lsp::DiagnosticRelatedInformation { location: loc, message: p.message.clone() });
                }
                // The import whose subtree holds the file (files are numbered in load order).
                let via = imports.iter().filter(|(_, id)| *id <= p.span.file).max_by_key(|(_, id)| *id);
                via.map_or_else(|| ix.range(0, 0), |(s, _)| ix.range(s.start as usize, s.end as usize))
            }
            None => ix.range(0, 0),
        };
        for n in &d.notes {
            message.push_str(&format!("\n= {n}"));
        }
        if let Some(h) = &d.help {
            message.push_str(&format!("\nhelp: {h}"));
        }
        for l in &d.secondary {
            if let Some(location) = convert::location(sources, l.span) {
                related.push(lsp::DiagnosticRelatedInformation { location, message: l.message.clone() });
            }
        }
        lsp::Diagnostic {
            range,
            severity: Some(match d.severity {
                Severity::Error => lsp::DiagnosticSeverity::ERROR,
                Severity::Warning => lsp::DiagnosticSeverity::WARNING,
                Severity::Note => lsp::DiagnosticSeverity::INFORMATION,
            }),
            code: Some(lsp::NumberOrString::String(d.kind.code().to_string())),
            source: Some("calc".to_string()),
            message,
            related_information: (!related.is_empty()).then_some(related),
            ..lsp::Diagnostic::default()
        }
    }

    /// A path as hover text shows it: relative to the document's folder
    /// when inside it.
    fn shown(&self, path: &Path) -> String {
        let dir = self.dir.canonicalize().unwrap_or_else(|_| self.dir.clone());
        path.strip_prefix(&dir).unwrap_or(path).display().to_string()
    }

    pub fn hover(&self, p: lsp::Position) -> Option<lsp::Hover> {
        let (at, sym) = self.symbols.at(ROOT, self.offset(p))?;
        let file = self.loaded.sources.get(sym.span.file)?;
        let (line, col) = file.line_col(sym.span.start as usize);
        let mut text = format!("{} `{}`", sym.kind.word(), signature(sym));
        if let Some(d) = &sym.detail {
            text.push_str(&format!(": {d}"));
        }
        text.push_str(&format!("\n\ndeclared at {}:{line}:{col}", self.shown(&file.path)));
        let root = self.loaded.sources.get(ROOT)?;
        Some(lsp::Hover {
            contents: lsp::HoverContents::Markup(lsp::MarkupContent { kind: lsp::MarkupKind::Markdown, value: text }),
            range: Some(convert::range(root, at)),
        })
    }

    pub fn definition(&self, p: lsp::Position) -> Option<lsp::Location> {
        let (_, sym) = self.symbols.at(ROOT, self.offset(p))?;
        convert::location(&self.loaded.sources, sym.span)
    }

    /// The names in scope at `p`, then the built-in functions.
    pub fn completion(&self, p: lsp::Position) -> Vec<lsp::CompletionItem> {
        let mut items: Vec<lsp::CompletionItem> = Vec::new();
        for s in self.symbols.visible(ROOT, self.offset(p)) {
            if items.iter().any(|i| i.label == s.name) {
                continue;
            }
            let detail = match &s.detail {
                Some(d) => format!("{} {}: {d}", s.kind.word(), signature(s)),
                None => format!("{} {}", s.kind.word(), signature(s)),
            };
            items.push(lsp::CompletionItem {
                label: s.name.clone(),
                kind: Some(completion_kind(s.kind)),
                detail: Some(detail),
                ..lsp::CompletionItem::default()
            });
        }
        let builtins = calc::lang::ir::Builtin::ALL.iter().map(|(n, _)| (*n, lsp::CompletionItemKind::FUNCTION));
        for (name, kind) in builtins.chain([("pi", lsp::CompletionItemKind::CONSTANT)]) {
            items.push(lsp::CompletionItem {
                label: name.to_string(),
                kind: Some(kind),
                detail: Some("built-in".to_string()),
                ..lsp::CompletionItem::default()
            });
        }
        items
    }
}

/// `b[x, y, z]`, `f(a, b)` or `g`.
fn signature(s: &Symbol) -> String {
    match s.kind {
        SymbolKind::Fn => format!("{}({})", s.name, s.labels.join(", ")),
        _ if !s.labels.is_empty() => format!("{}[{}]", s.name, s.labels.join(", ")),
        _ => s.name.clone(),
    }
}

fn completion_kind(k: SymbolKind) -> lsp::CompletionItemKind {
    use lsp::CompletionItemKind as C;
    match k {
        SymbolKind::Param
        | SymbolKind::State
        | SymbolKind::Let
        | SymbolKind::Argument
        | SymbolKind::LoopVar
        | SymbolKind::Time => C::VARIABLE,
        SymbolKind::Const => C::CONSTANT,
        SymbolKind::Control | SymbolKind::Channel | SymbolKind::Correction => C::FIELD,
        SymbolKind::Fn => C::FUNCTION,
        SymbolKind::Stage | SymbolKind::Schedule | SymbolKind::Recording | SymbolKind::Intervals => C::MODULE,
    }
}
