//! The one diagnostic type of calc.
//!
//! Syntax, checking, data and solver problems all become a [`Diagnostic`]:
//! plain data with spans, rendered only at the edge (the CLI) either as text
//! with the source line and a caret, or as JSON.

use crate::base::source::{Sources, Span};
use codespan_reporting::diagnostic as cs;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    Error,
    Warning,
    Note,
}

/// What part of calc found the problem. Shown as the diagnostic's code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Syntax,
    Import,
    Name,
    Shape,
    Unit,
    Arity,
    Value,
    Schedule,
    Stage,
    Data,
    Solver,
    Io,
    /// A broken invariant: a bug in calc, never the user's fault.
    Internal,
}

impl Kind {
    pub fn code(self) -> &'static str {
        match self {
            Kind::Syntax => "syntax",
            Kind::Import => "import",
            Kind::Name => "name",
            Kind::Shape => "shape",
            Kind::Unit => "unit",
            Kind::Arity => "arity",
            Kind::Value => "value",
            Kind::Schedule => "schedule",
            Kind::Stage => "stage",
            Kind::Data => "data",
            Kind::Solver => "solver",
            Kind::Io => "io",
            Kind::Internal => "internal",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    pub span: Span,
    pub message: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    pub severity: Severity,
    pub kind: Kind,
    pub message: String,
    /// Where the problem is; `None` for problems without a source location.
    pub primary: Option<Label>,
    pub secondary: Vec<Label>,
    pub notes: Vec<String>,
    pub help: Option<String>,
}

impl Diagnostic {
    pub fn error(kind: Kind, message: impl Into<String>) -> Diagnostic {
        Diagnostic {
            severity: Severity::Error,
            kind,
            message: message.into(),
            primary: None,
            secondary: Vec::new(),
            notes: Vec::new(),
            help: None,
        }
    }

    pub fn warning(kind: Kind, message: impl Into<String>) -> Diagnostic {
        Diagnostic { severity: Severity::Warning, ..Diagnostic::error(kind, message) }
    }

    /// An internal error: something calc itself got wrong.
    pub fn bug(message: impl Into<String>) -> Diagnostic {
        Diagnostic::error(Kind::Internal, format!("{} (this is a bug in calc)", message.into()))
    }

    pub fn at(mut self, span: Span, label: impl Into<String>) -> Diagnostic {
        self.primary = Some(Label { span, message: label.into() });
        self
    }

    pub fn with_label(mut self, span: Span, label: impl Into<String>) -> Diagnostic {
        self.secondary.push(Label { span, message: label.into() });
        self
    }

    pub fn with_note(mut self, note: impl Into<String>) -> Diagnostic {
        self.notes.push(note.into());
        self
    }

    pub fn with_help(mut self, help: impl Into<String>) -> Diagnostic {
        self.help = Some(help.into());
        self
    }

    pub fn is_error(&self) -> bool {
        self.severity == Severity::Error
    }

    fn to_codespan(&self) -> cs::Diagnostic<crate::base::source::FileId> {
        let severity = match self.severity {
            Severity::Error => cs::Severity::Error,
            Severity::Warning => cs::Severity::Warning,
            Severity::Note => cs::Severity::Note,
        };
        let mut labels = Vec::new();
        if let Some(p) = &self.primary {
            labels.push(cs::Label::primary(p.span.file, p.span.range()).with_message(p.message.clone()));
        }
        for l in &self.secondary {
            labels.push(cs::Label::secondary(l.span.file, l.span.range()).with_message(l.message.clone()));
        }
        let mut notes = self.notes.clone();
        if let Some(h) = &self.help {
            notes.push(format!("help: {h}"));
        }
        cs::Diagnostic::new(severity)
            .with_code(self.kind.code())
            .with_message(self.message.clone())
            .with_labels(labels)
            .with_notes(notes)
    }

    /// Renders as text: `error[kind]: message`, then `--> file:line:col`,
    /// the source line and a caret under the span.
    pub fn render(&self, sources: &Sources) -> String {
        let config = codespan_reporting::term::Config::default();
        match codespan_reporting::term::emit_into_string(&config, sources, &self.to_codespan()) {
            Ok(s) => s,
            // A span outside its file is a bug; still show the message.
            Err(_) => format!("{}[{}]: {}\n", severity_word(self.severity), self.kind.code(), self.message),
        }
    }

    /// Machine-readable form (see docs/cli.md for the schema).
    pub fn to_json(&self, sources: &Sources) -> serde_json::Value {
        let loc = |l: &Label| {
            let file = sources.get(l.span.file);
            let (line, column) = file.map(|f| f.line_col(l.span.start as usize)).unwrap_or((0, 0));
            let (end_line, end_column) = file.map(|f| f.line_col(l.span.end as usize)).unwrap_or((0, 0));
            serde_json::json!({
                "file": file.map(|f| f.name.as_str()).unwrap_or(""),
                "line": line, "column": column,
                "end_line": end_line, "end_column": end_column,
                "message": l.message,
            })
        };
        serde_json::json!({
            "severity": self.severity,
            "kind": self.kind,
            "message": self.message,
            "primary": self.primary.as_ref().map(loc),
            "labels": self.secondary.iter().map(loc).collect::<Vec<_>>(),
            "notes": self.notes,
            "help": self.help,
        })
    }
}

fn severity_word(s: Severity) -> &'static str {
    match s {
        Severity::Error => "error",
        Severity::Warning => "warning",
        Severity::Note => "note",
    }
}

/// Renders many diagnostics, each followed by a blank line.
pub fn render_all(diags: &[Diagnostic], sources: &Sources) -> String {
    let mut out = String::new();
    for d in diags {
        out.push_str(&d.render(sources));
        out.push('\n');
    }
    out
}

/// Collects diagnostics while a phase keeps going after the first error.
#[derive(Debug, Default)]
pub struct Sink {
    pub diags: Vec<Diagnostic>,
}

impl Sink {
    pub fn push(&mut self, d: Diagnostic) {
        self.diags.push(d);
    }

    pub fn has_errors(&self) -> bool {
        self.diags.iter().any(Diagnostic::is_error)
    }

    pub fn extend(&mut self, ds: impl IntoIterator<Item = Diagnostic>) {
        self.diags.extend(ds);
    }
}
