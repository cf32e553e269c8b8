//! `calc lsp`: a language server over standard input and output.
//!
//! Full-text sync: every open or change checks the document as `calc
//! check` does (its imports read from disk) and publishes the diagnostics;
//! a save checks every open document again, since it may be another's
//! import. Hover, definition and completion read the document's last
//! analysis ([`calc::lang::symbols`]); formatting is `calc fmt`'s.
//!
//! Nothing a client sends stops the server but `exit`: a request it cannot
//! read gets an error response, a notification it cannot read is dropped.

mod analysis;
mod convert;

use super::exit;
use analysis::Analysis;
use calc::base::source::FileId;
use lsp_server::{Connection, ErrorCode, Message, Notification, Request, Response};
use lsp_types as lsp;
use serde_json::Value;
use std::collections::HashMap;

pub fn run() -> i32 {
    let (conn, io) = Connection::stdio();
    let caps = lsp::ServerCapabilities {
        text_document_sync: Some(lsp::TextDocumentSyncCapability::Kind(lsp::TextDocumentSyncKind::FULL)),
        hover_provider: Some(lsp::HoverProviderCapability::Simple(true)),
        definition_provider: Some(lsp::OneOf::Left(true)),
        completion_provider: Some(lsp::CompletionOptions::default()),
        document_formatting_provider: Some(lsp::OneOf::Left(true)),
        ..lsp::ServerCapabilities::default()
    };
    if let Err(e) = conn.initialize(serde_json::to_value(caps).unwrap_or(Value::Null)) {
        eprintln!("error: calc lsp: {e}");
        return exit::USAGE;
    }
    let mut server = Server { docs: HashMap::new() };
    let mut code = exit::MODEL; // an exit without a shutdown first (the protocol's rule)
    for msg in &conn.receiver {
        match msg {
            Message::Request(req) => match conn.handle_shutdown(&req) {
                Ok(true) => {
                    code = exit::OK;
                    break;
                }
                Ok(false) => {
                    let _ = conn.sender.send(Message::Response(server.request(req)));
                }
                Err(e) => {
                    eprintln!("error: calc lsp: {e}");
                    break;
                }
            },
            Message::Notification(n) if n.method == "exit" => break,
            Message::Notification(n) => {
                for out in server.notification(n) {
                    let _ = conn.sender.send(Message::Notification(out));
                }
            }
            Message::Response(_) => {}
        }
    }
    drop(conn);
    if let Err(e) = io.join() {
        eprintln!("error: calc lsp: {e}");
    }
    code
}

struct Doc {
    text: String,
    version: i32,
    analysis: Analysis,
}

struct Server {
    /// Open documents by URI.
    docs: HashMap<lsp::Uri, Doc>,
}

fn params<P: serde::de::DeserializeOwned>(v: Value) -> Result<P, (i32, String)> {
    serde_json::from_value(v).map_err(|e| (ErrorCode::InvalidParams as i32, e.to_string()))
}

fn value(v: impl serde::Serialize) -> Value {
    serde_json::to_value(v).unwrap_or(Value::Null)
}

impl Server {
    fn request(&mut self, req: Request) -> Response {
        let result: Result<Value, (i32, String)> = match req.method.as_str() {
            "textDocument/hover" => params::<lsp::HoverParams>(req.params).map(|p| {
                let at = p.text_document_position_params;
                value(self.docs.get(&at.text_document.uri).and_then(|d| d.analysis.hover(at.position)))
            }),
            "textDocument/definition" => params::<lsp::GotoDefinitionParams>(req.params).map(|p| {
                let at = p.text_document_position_params;
                let loc = self.docs.get(&at.text_document.uri).and_then(|d| d.analysis.definition(at.position));
                value(loc.map(lsp::GotoDefinitionResponse::Scalar))
            }),
            "textDocument/completion" => params::<lsp::CompletionParams>(req.params).map(|p| {
                let at = p.text_document_position;
                value(self.docs.get(&at.text_document.uri).map(|d| d.analysis.completion(at.position)))
            }),
            "textDocument/formatting" => {
                params::<lsp::DocumentFormattingParams>(req.params).and_then(|p| self.format(&p.text_document.uri))
            }
            m => Err((ErrorCode::MethodNotFound as i32, format!("calc lsp does not answer `{m}`"))),
        };
        match result {
            Ok(v) => Response { id: req.id, result: Some(v), error: None },
            Err((code, message)) => Response::new_err(req.id, code, message),
        }
    }

    /// The whole document replaced by its formatted text (no edit if it is
    /// formatted already); an error if it does not parse.
    fn format(&self, uri: &lsp::Uri) -> Result<Value, (i32, String)> {
        let Some(doc) = self.docs.get(uri) else { return Ok(Value::Null) };
        match calc::lang::format::format(FileId(0), &doc.text) {
            Ok(f) if f == doc.text => Ok(value(Vec::<lsp::TextEdit>::new())),
            Ok(f) => {
                let range = convert::LineIndex::new(&doc.text).all();
                Ok(value(vec![lsp::TextEdit { range, new_text: f }]))
            }
            Err(d) => Err((ErrorCode::RequestFailed as i32, format!("not formatted: {}", super::summary(&d)))),
        }
    }

    fn notification(&mut self, n: Notification) -> Vec<Notification> {
        match n.method.as_str() {
            "textDocument/didOpen" => {
                let Ok(p) = params::<lsp::DidOpenTextDocumentParams>(n.params) else { return vec![] };
                let d = p.text_document;
                self.update(d.uri, d.text, d.version)
            }
            "textDocument/didChange" => {
                let Ok(p) = params::<lsp::DidChangeTextDocumentParams>(n.params) else { return vec![] };
                // Full sync: the last change holds the whole text.
                let Some(c) = p.content_changes.into_iter().last() else { return vec![] };
                self.update(p.text_document.uri, c.text, p.text_document.version)
            }
            "textDocument/didSave" => {
                let uris: Vec<lsp::Uri> = self.docs.keys().cloned().collect();
                let mut out = Vec::new();
                for uri in uris {
                    if let Some(d) = self.docs.remove(&uri) {
                        out.extend(self.update(uri, d.text, d.version));
                    }
                }
                out
            }
            "textDocument/didClose" => {
                let Ok(p) = params::<lsp::DidCloseTextDocumentParams>(n.params) else { return vec![] };
                self.docs.remove(&p.text_document.uri);
                vec![publish(p.text_document.uri, Vec::new(), None)]
            }
            _ => vec![],
        }
    }

    /// Checks a document's new text and publishes its diagnostics.
    fn update(&mut self, uri: lsp::Uri, text: String, version: i32) -> Vec<Notification> {
        let path = convert::path_of(&uri);
        let analysis = Analysis::new(path.as_deref(), &text);
        let diags = analysis.diagnostics();
        self.docs.insert(uri.clone(), Doc { text, version, analysis });
        vec![publish(uri, diags, Some(version))]
    }
}

fn publish(uri: lsp::Uri, diagnostics: Vec<lsp::Diagnostic>, version: Option<i32>) -> Notification {
    Notification::new(
        "textDocument/publishDiagnostics".to_string(),
        lsp::PublishDiagnosticsParams { uri, diagnostics, version },
    )
}
