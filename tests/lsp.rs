//! `calc lsp` driven as an editor drives it: Content-Length framed
//! JSON-RPC over the binary's standard input and output.

mod common;

use serde_json::{Value, json};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::Duration;

struct Client {
    child: Child,
    stdin: Option<ChildStdin>,
    from_server: Receiver<Value>,
    next_id: i64,
    /// Notifications received while waiting for responses.
    notifications: Vec<Value>,
}

/// Reads one framed message; `None` at the end of the stream.
fn read_message(r: &mut impl BufRead) -> Option<Value> {
    let mut len = None;
    loop {
        let mut line = String::new();
        if r.read_line(&mut line).ok()? == 0 {
            return None;
        }
        let line = line.trim_end();
        if line.is_empty() {
            break;
        }
        if let Some(v) = line.strip_prefix("Content-Length: ") {
            len = v.parse::<usize>().ok();
        }
    }
    let mut body = vec![0; len?];
    r.read_exact(&mut body).ok()?;
    serde_json::from_slice(&body).ok()
}

impl Client {
    fn start() -> Client {
        let mut child = Command::new(env!("CARGO_BIN_EXE_calc"))
            .arg("lsp")
            .current_dir(common::root())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("calc lsp starts");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stdout);
            while let Some(m) = read_message(&mut r) {
                if tx.send(m).is_err() {
                    break;
                }
            }
        });
        let stdin = child.stdin.take();
        let mut c = Client { child, stdin, from_server: rx, next_id: 1, notifications: Vec::new() };
        let init = c.request("initialize", json!({"processId": null, "rootUri": null, "capabilities": {}}));
        let caps = &init["result"]["capabilities"];
        for cap in ["hoverProvider", "definitionProvider", "completionProvider", "documentFormattingProvider"] {
            assert!(!caps[cap].is_null(), "no {cap} in {init}");
        }
        c.notify("initialized", json!({}));
        c
    }

    fn send(&mut self, msg: Value) {
        let body = msg.to_string();
        let stdin = self.stdin.as_mut().expect("stdin open");
        write!(stdin, "Content-Length: {}\r\n\r\n{body}", body.len()).unwrap();
        stdin.flush().unwrap();
    }

    fn recv(&mut self) -> Value {
        self.from_server.recv_timeout(Duration::from_secs(30)).expect("the server answers within 30 s")
    }

    fn request(&mut self, method: &str, params: Value) -> Value {
        let id = self.next_id;
        self.next_id += 1;
        self.send(json!({"jsonrpc": "2.0", "id": id, "method": method, "params": params}));
        loop {
            let m = self.recv();
            if m["id"] == json!(id) {
                return m;
            }
            self.notifications.push(m);
        }
    }

    fn notify(&mut self, method: &str, params: Value) {
        self.send(json!({"jsonrpc": "2.0", "method": method, "params": params}));
    }

    /// The next diagnostics published for `uri`.
    fn diagnostics(&mut self, uri: &str) -> Vec<Value> {
        loop {
            let pos = self
                .notifications
                .iter()
                .position(|n| n["method"] == "textDocument/publishDiagnostics" && n["params"]["uri"] == json!(uri));
            if let Some(i) = pos {
                let n = self.notifications.remove(i);
                return n["params"]["diagnostics"].as_array().cloned().unwrap_or_default();
            }
            let m = self.recv();
            self.notifications.push(m);
        }
    }

    fn open(&mut self, uri: &str, text: &str) {
        let doc = json!({"uri": uri, "languageId": "cal", "version": 1, "text": text});
        self.notify("textDocument/didOpen", json!({ "textDocument": doc }));
    }

    fn at(&mut self, method: &str, uri: &str, line: usize, character: usize) -> Value {
        let p = json!({"textDocument": {"uri": uri}, "position": {"line": line, "character": character}});
        self.request(method, p)
    }

    /// Shuts the server down as the protocol says; returns its exit code.
    fn shutdown(mut self) -> Option<i32> {
        let r = self.request("shutdown", Value::Null);
        assert!(r["error"].is_null(), "{r}");
        self.notify("exit", Value::Null);
        drop(self.stdin.take());
        self.child.wait().expect("calc lsp exits").code()
    }
}

fn uri(rel: &str) -> String {
    format!("file://{}", common::path(rel).canonicalize().unwrap().display())
}

/// (line, UTF-16 column) of the `nth` occurrence of `needle` in `text`.
fn position(text: &str, needle: &str, nth: usize) -> (usize, usize) {
    let at = text.match_indices(needle).nth(nth).unwrap_or_else(|| panic!("{needle}")).0;
    let line = text[..at].matches('\n').count();
    let start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    (line, text[start..at].encode_utf16().count())
}

#[test]
fn hover_on_b_in_the_reference_model_gives_its_unit_and_declaration() {
    let mut c = Client::start();
    let root = uri("models/space_stable_18pos.cal");
    let text = std::fs::read_to_string(common::path("models/space_stable_18pos.cal")).unwrap();
    c.open(&root, &text);
    assert_eq!(c.diagnostics(&root), Vec::<Value>::new(), "the reference model checks");
    // `b` in `let gr = (b - fine.b) / g`.
    let (line, col) = position(&text, "(b - fine.b)", 0);
    let h = c.at("textDocument/hover", &root, line, col + 1);
    let shown = h["result"]["contents"]["value"].as_str().unwrap_or_else(|| panic!("{h}")).to_string();
    // Declared in the error model that the reference imports.
    let lib = std::fs::read_to_string(common::path("models/lib/space_stable_ins.cal")).unwrap();
    let (decl_line, decl_col) = position(&lib, "param b[x, y, z]", 0);
    for want in ["param", "b[x, y, z]", "a 3-vector in m/s^2", "shown in ug"] {
        assert!(shown.contains(want), "{want} not in {shown}");
    }
    let decl = format!("lib/space_stable_ins.cal:{}:{}", decl_line + 1, decl_col + 7);
    assert!(shown.contains(&decl), "{decl} not in {shown}");
    assert_eq!(h["result"]["range"]["start"], json!({"line": line, "character": col + 1}));
    // Go to definition lands on the name in the imported file.
    let d = c.at("textDocument/definition", &root, line, col + 1);
    assert_eq!(d["result"]["uri"], json!(uri("models/lib/space_stable_ins.cal")));
    assert_eq!(d["result"]["range"]["start"], json!({"line": decl_line, "character": decl_col + 6}));
    // `fine.b`: the qualifier is the stage.
    let (fl, fc) = position(&text, "fine.b)", 0);
    let h = c.at("textDocument/hover", &root, fl, fc + 1);
    assert!(h["result"]["contents"]["value"].as_str().unwrap().starts_with("stage `fine`"), "{h}");
    // Nothing resolves in a comment.
    let (cl, cc) = position(&text, "# The paper's Table 1", 0);
    assert_eq!(c.at("textDocument/hover", &root, cl, cc + 5)["result"], Value::Null);
    assert_eq!(c.shutdown(), Some(0));
}

#[test]
fn diagnostics_on_open_and_change_have_utf16_ranges() {
    let mut c = Client::start();
    let doc = uri("tests/errors") + "/scratch_lsp.cal";
    // A string with a character outside the BMP (two UTF-16 units, four
    // bytes) before the error on its line.
    let text = "control u : rad\nschedule s (u) { \"\u{e9}\u{1D11E}\": (nope) }\n";
    c.open(&doc, text);
    let d = c.diagnostics(&doc);
    assert_eq!(d.len(), 1, "{d:?}");
    let (line, col) = position(text, "nope", 0);
    assert_eq!((line, col), (1, 25));
    assert_eq!(d[0]["range"], json!({"start": {"line": 1, "character": 25}, "end": {"line": 1, "character": 29}}));
    assert_eq!(d[0]["code"], "name");
    assert_eq!(d[0]["source"], "calc");
    assert!(d[0]["message"].as_str().unwrap().starts_with("unknown name `nope`"), "{}", d[0]);
    // The fix clears it.
    let change = json!({"textDocument": {"uri": doc, "version": 2}, "contentChanges": [{"text": "control u : rad\n"}]});
    c.notify("textDocument/didChange", change);
    assert_eq!(c.diagnostics(&doc), Vec::<Value>::new());
    // An error in an imported file shows on the import line, pointing to it.
    c.notify(
        "textDocument/didChange",
        json!({"textDocument": {"uri": doc, "version": 3},
        "contentChanges": [{"text": "# x\nimport \"imports/bad_units.cal\"\n"}]}),
    );
    let d = c.diagnostics(&doc);
    assert!(!d.is_empty());
    assert_eq!(d[0]["range"]["start"]["line"], 1, "{}", d[0]);
    assert!(d[0]["message"].as_str().unwrap().contains("bad_units.cal:"), "{}", d[0]);
    let related = &d[0]["relatedInformation"][0]["location"]["uri"];
    assert!(related.as_str().unwrap().ends_with("tests/errors/imports/bad_units.cal"), "{}", d[0]);
    assert_eq!(c.shutdown(), Some(0));
}

#[test]
fn completion_offers_the_names_in_scope() {
    let mut c = Client::start();
    let root = uri("models/space_stable_18pos.cal");
    let text = std::fs::read_to_string(common::path("models/space_stable_18pos.cal")).unwrap();
    c.open(&root, &text);
    let names = |c: &mut Client, needle: &str| -> Vec<String> {
        let (l, col) = position(&text, needle, 0);
        let r = c.at("textDocument/completion", &root, l, col);
        r["result"].as_array().unwrap().iter().map(|i| i["label"].as_str().unwrap().to_string()).collect()
    };
    let in_corrected = names(&mut c, "let gr =");
    for want in ["b", "dK", "theta0", "compensate", "positions", "fine", "s", "sin", "pi", "lat"] {
        assert!(in_corrected.contains(&want.to_string()), "{want} not in {in_corrected:?}");
    }
    assert!(!in_corrected.contains(&"grad".to_string()), "separation's own parameter leaks");
    let in_separation = names(&mut c, "let k = g * (K2 - fine.K2)\n  # Group");
    assert!(in_separation.contains(&"grad".to_string()));
    assert!(!in_separation.contains(&"gr".to_string()));
    assert_eq!(c.shutdown(), Some(0));
}

#[test]
fn formatting_is_calc_fmt() {
    let mut c = Client::start();
    let doc = uri("tests/models") + "/scratch_format.cal";
    c.open(&doc, "const  a=1\nparam b[x,y]=0\n");
    c.diagnostics(&doc);
    let r = c.request(
        "textDocument/formatting",
        json!({"textDocument": {"uri": doc}, "options": {"tabSize": 2, "insertSpaces": true}}),
    );
    let edits = r["result"].as_array().unwrap_or_else(|| panic!("{r}"));
    assert_eq!(edits.len(), 1);
    assert_eq!(edits[0]["newText"], "const a = 1\nparam b[x, y] = 0\n");
    assert_eq!(edits[0]["range"], json!({"start": {"line": 0, "character": 0}, "end": {"line": 2, "character": 0}}));
    // A file that does not parse is not formatted.
    let change = json!({"textDocument": {"uri": doc, "version": 2}, "contentChanges": [{"text": "const a =\n"}]});
    c.notify("textDocument/didChange", change);
    assert_eq!(c.diagnostics(&doc).len(), 1);
    let r = c.request(
        "textDocument/formatting",
        json!({"textDocument": {"uri": doc}, "options": {"tabSize": 2, "insertSpaces": true}}),
    );
    assert!(r["error"]["message"].as_str().unwrap().contains("not formatted"), "{r}");
    assert_eq!(c.shutdown(), Some(0));
}

#[test]
fn bad_requests_get_errors_and_the_server_goes_on() {
    let mut c = Client::start();
    let r = c.request("textDocument/hover", json!({"nonsense": true}));
    assert_eq!(r["error"]["code"], -32602, "{r}");
    let r = c.request("calc/nothing", json!({}));
    assert_eq!(r["error"]["code"], -32601, "{r}");
    let r = c.at("textDocument/hover", "file:///no/such/doc.cal", 0, 0);
    assert_eq!(r["result"], Value::Null);
    // Arbitrary text: every prefix of a model, positions anywhere.
    let doc = uri("tests/models") + "/scratch_prefix.cal";
    let text = std::fs::read_to_string(common::path("models/peers/imucal_ferraris.cal")).unwrap();
    for (k, (i, _)) in text.char_indices().enumerate().filter(|(k, _)| k % 97 == 0) {
        let change = json!({"textDocument": {"uri": doc, "version": k}, "contentChanges": [{"text": &text[..i]}]});
        if k == 0 {
            c.open(&doc, "");
        }
        c.notify("textDocument/didChange", change);
        let line = text[..i].matches('\n').count();
        for (l, ch) in [(line, 3), (line + 5, 0), (0, 999)] {
            let h = c.at("textDocument/hover", &doc, l, ch);
            assert!(h["error"].is_null(), "{h}");
            let r = c.at("textDocument/completion", &doc, l, ch);
            assert!(r["error"].is_null(), "{r}");
        }
    }
    assert_eq!(c.shutdown(), Some(0));
}

/// The query behind hover, definition and completion, on every prefix of
/// every model (cut at line ends): answers, never a panic.
#[test]
fn symbols_of_truncated_models_never_panic() {
    use calc::base::source::FileId;
    let mut files = Vec::new();
    for d in ["models", "models/lib", "models/peers", "docs/examples"] {
        for e in std::fs::read_dir(common::path(d)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "cal") {
                files.push(p);
            }
        }
    }
    for p in files {
        let text = std::fs::read_to_string(&p).unwrap();
        let dir = p.parent().unwrap();
        for (cut, _) in text.match_indices('\n') {
            let loaded = calc::lang::loader::load_str("prefix.cal", &text[..cut], dir);
            let symbols = calc::lang::symbols::Symbols::new(&loaded.files, loaded.result.as_ref().ok());
            for at in [0, cut / 2, cut.saturating_sub(3), cut + 10] {
                let _ = symbols.at(FileId(0), at);
                let _ = symbols.visible(FileId(0), at);
            }
        }
    }
}
