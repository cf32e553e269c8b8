//! `calc report`: the HTML page of a run. Its content (every stage, every
//! estimate of the first stage, the fit verdicts, the model's hash, the
//! summary against the truth), that it is self-contained and its tags
//! nest, that model text is escaped, that it never replaces an input; and,
//! where `CALC_CHROMIUM` names a Chromium (`.ci/run` installs Debian's),
//! that the page loads in headless Chromium without console messages.

mod common;
use common::{calc, root, stderr, stdout};
use std::path::{Path, PathBuf};

const REF: &str = "models/space_stable_18pos.cal";

/// A scratch folder, removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-report-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn file(&self, name: &str) -> String {
        self.0.join(name).to_str().unwrap().to_string()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes the report of `model` into `dir` and returns its path and text.
fn report(dir: &Dir, model: &str) -> (String, String) {
    let out = dir.file("report.html");
    let o = calc(&["report", model, "--out", &out]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(stdout(&o).trim(), out, "calc report lists the file it wrote");
    let html = std::fs::read_to_string(&out).unwrap();
    (out, html)
}

/// The tags the page itself writes (plotters' SVG elements aside): each
/// opened one is closed, innermost first.
const TRACKED: [&str; 23] = [
    "html", "head", "title", "style", "body", "main", "section", "nav", "h1", "h2", "h3", "p", "table", "tr", "th",
    "td", "ul", "li", "figure", "svg", "code", "span", "a",
];

/// Checks that the tracked tags nest; the error names the first that does
/// not.
fn nesting(html: &str) -> Result<usize, String> {
    let mut stack: Vec<(&str, usize)> = Vec::new();
    let mut opened = 0;
    let mut i = 0;
    while let Some(at) = html[i..].find('<') {
        let start = i + at;
        let rest = &html[start + 1..];
        let close = rest.starts_with('/');
        let name_at = if close { &rest[1..] } else { rest };
        let len = name_at.find(|c: char| !c.is_ascii_alphanumeric()).unwrap_or(name_at.len());
        let name = &name_at[..len];
        let end = rest.find('>').map(|e| start + 1 + e).ok_or_else(|| format!("unterminated tag at {start}"))?;
        let self_closing = html[..end].ends_with('/');
        i = end + 1;
        if !TRACKED.contains(&name) || self_closing {
            continue;
        }
        if close {
            match stack.pop() {
                Some((open, _)) if open == name => {}
                Some((open, at)) => return Err(format!("</{name}> at {start} closes <{open}> of {at}")),
                None => return Err(format!("</{name}> at {start} closes nothing")),
            }
        } else {
            stack.push((name, start));
            opened += 1;
        }
        // Style text is not markup.
        if name == "style" && !close {
            i = start + html[start..].find("</style>").ok_or("<style> not closed")?;
        }
    }
    match stack.last() {
        Some((open, at)) => Err(format!("<{open}> at {at} is never closed")),
        None => Ok(opened),
    }
}

#[test]
fn nesting_check_finds_unclosed_and_crossed_tags() {
    assert!(nesting("<html><body><p>a</p></body></html>").is_ok());
    assert!(nesting("<html><body><p>a</body></html>").unwrap_err().contains("closes <p>"));
    assert!(nesting("<table><tr><td>a</td></tr>").unwrap_err().contains("never closed"));
    assert!(nesting("<svg><path d=\"M0\"/><rect/></svg>").is_ok());
}

/// The text of the `<section id="ID">` (up to its `</section>`).
fn section<'a>(html: &'a str, id: &str) -> &'a str {
    let open = format!("<section id=\"{id}\">");
    let at = html.find(&open).unwrap_or_else(|| panic!("no section {id}"));
    let end = html[at..].find("</section>").expect("section closed");
    &html[at..at + end]
}

/// The run's own JSON report, to compare the page with.
fn run_json(model: &str) -> serde_json::Value {
    let o = calc(&["run", model, "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn reference_report_holds_the_run_and_loads_nothing() {
    let dir = Dir::new("ref");
    let (_, html) = report(&dir, REF);
    let opened = nesting(&html).unwrap_or_else(|e| panic!("the page's tags do not nest: {e}"));
    assert!(opened > 100, "{opened} tags");
    assert!(html.starts_with("<!DOCTYPE html>\n<html lang=\"en\">"));

    // The model's name and hash: those of the calibration file `calc run
    // --save` writes.
    let model = common::reference();
    let cal = dir.file("cal.json");
    let o = calc(&["run", REF, "--save", &cal]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let cal: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    let hash = cal["model"]["sha256"].as_str().unwrap();
    assert_eq!(hash.len(), 64);
    assert!(section(&html, "provenance").contains(hash), "the model hash {hash}");
    assert!(html.contains(&format!("<h1>{}</h1>", calc::out::html::escape(&model.name))));

    // Every stage, with its fit verdict as `calc run` computes it.
    let run = run_json(REF);
    let stages = run["stages"].as_array().unwrap();
    assert_eq!(stages.len(), model.stages.len());
    for (k, (st, js)) in model.stages.iter().zip(stages).enumerate() {
        let sec = section(&html, &format!("stage-{k}"));
        assert!(sec.contains(&format!("<h2>stage {} ", st.name)), "stage {} heading", st.name);
        assert!(section(&html, "overview").contains(&format!("<a href=\"#stage-{k}\">{}</a>", st.name)));
        let fit = &js["fit"];
        let chi2 = calc::base::fmt::g(fit["chi2"].as_f64().unwrap(), 4);
        let result = fit["result"].as_str().unwrap();
        assert!(sec.contains(&format!("<td class=\"num\">{chi2}</td>")), "stage {}: chi2 {chi2}", st.name);
        assert!(sec.contains(&format!("<span class=\"badge {result}\">")), "stage {}: {result}", st.name);
        // A stage that reads measurements has residual plots; one that
        // compares earlier estimates says why it has none.
        if matches!(st.source, calc::lang::model::StageSource::Estimates) {
            assert!(sec.contains("reads no measurements") && !sec.contains("<svg"), "stage {}", st.name);
        } else {
            assert!(sec.contains("<svg "), "stage {}: a residual plot", st.name);
        }
    }
    // Each estimate of the first stage, with its sigma and unit.
    let coarse = section(&html, "stage-0");
    for p in stages[0]["params"].as_array().unwrap() {
        let name = p["name"].as_str().unwrap();
        let value = calc::base::fmt::g(p["value"].as_f64().unwrap(), 7);
        let sigma = calc::base::fmt::g(p["sigma"].as_f64().unwrap(), 3);
        let unit = p["unit"].as_str().unwrap();
        let row = format!(
            "<tr><td><code>{name}</code></td><td class=\"num\">{value}</td><td class=\"num\">{sigma}</td><td class=\"text\">{}</td>",
            calc::out::html::escape(unit)
        );
        assert!(coarse.contains(&row), "the row of {name}: {row}");
    }
    // Correlations above 0.9, and the errors against the truth.
    let fine = section(&html, "stage-1");
    for c in stages[1]["correlated"].as_array().unwrap() {
        let pair = format!(
            "<td><code>{}</code></td><td class=\"text\"><code>{}</code></td>",
            c["a"].as_str().unwrap(),
            c["b"].as_str().unwrap()
        );
        assert!(fine.contains(&pair), "correlation {pair}");
    }
    let summary = section(&html, "summary");
    for p in run["summary"]["params"].as_array().unwrap() {
        assert!(summary.contains(&format!("<code>{}</code>", p["name"].as_str().unwrap())));
    }
    // What the data cannot determine: the stages with unobservable
    // combinations list them.
    for (k, js) in stages.iter().enumerate() {
        for u in js["unobservable"].as_array().unwrap() {
            let text = calc::out::html::escape(u["text"].as_str().unwrap());
            assert!(section(&html, &format!("stage-{k}")).contains(&format!("<li><code>{text}</code></li>")), "{text}");
        }
    }
    assert!(stages.iter().any(|s| !s["unobservable"].as_array().unwrap().is_empty()), "the reference has a gauge");

    // Self-contained: no address of another host, nothing fetched, every
    // link an anchor of the page.
    assert!(!html.contains("http://") && !html.contains("https://"));
    assert!(!html.contains("src="), "nothing loaded from a source");
    assert!(!html.contains("<script") && !html.contains("<link") && !html.contains("<img"));
    assert!(!html.contains("url("), "no style fetches");
    for (at, _) in html.match_indices("href=\"") {
        let target = &html[at + 6..at + 6 + html[at + 6..].find('"').unwrap()];
        let id = target.strip_prefix('#').unwrap_or_else(|| panic!("a link off the page: {target}"));
        assert!(html.contains(&format!("id=\"{id}\"")), "a link to no anchor: {target}");
    }
}

/// The peer models (recordings, interval sets, motion between them): every
/// stage in the page, tags that nest, nothing loaded.
#[test]
fn peer_reports_hold_every_stage() {
    for peer in &peers() {
        let dir = Dir::new("peer");
        let (_, html) = report(&dir, peer);
        nesting(&html).unwrap_or_else(|e| panic!("{peer}: the page's tags do not nest: {e}"));
        assert!(!html.contains("http://") && !html.contains("https://") && !html.contains("src="), "{peer}");
        let model = common::model(peer);
        for (k, st) in model.stages.iter().enumerate() {
            let sec = section(&html, &format!("stage-{k}"));
            assert!(sec.contains(&format!("<h2>stage {} ", calc::out::html::escape(&st.name))), "{peer}: {}", st.name);
        }
    }
}

/// Every model in `models/peers`.
fn peers() -> Vec<String> {
    let mut p: Vec<String> = std::fs::read_dir(root().join("models/peers"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".cal"))
        .map(|n| format!("models/peers/{n}"))
        .collect();
    p.sort();
    assert!(p.len() >= 3, "{p:?}");
    p
}

#[test]
fn model_text_is_escaped() {
    let dir = Dir::new("escape");
    let text = std::fs::read_to_string(root().join("tests/models/yaw_turns.cal")).unwrap();
    let renamed = text.replace("model \"yaw turns\"", "model \"<b>&amp; 'x' yaw</b>\"");
    assert_ne!(renamed, text, "the model's name line changed");
    let model = dir.file("named.cal");
    std::fs::write(&model, &renamed).unwrap();
    let name = calc::lang::loader::load(Path::new(&model)).result.expect("the renamed model checks").name;
    assert_eq!(name, "<b>&amp; 'x' yaw</b>", "a model name holds no `\"` (strings have no escapes)");
    let (_, html) = report(&dir, &model);
    nesting(&html).unwrap_or_else(|e| panic!("the page's tags do not nest: {e}"));
    let escaped = "&lt;b&gt;&amp;amp; &#39;x&#39; yaw&lt;/b&gt;";
    assert!(html.contains(&format!("<title>calc report: {escaped}</title>")));
    assert!(html.contains(&format!("<h1>{escaped}</h1>")));
    assert!(!html.contains("<b>"), "the name's markup is text");
    // The plots' subtitles name the model too, escaped by plotters.
    assert!(html.contains("&lt;b&gt;&amp;amp; &apos;x&apos; yaw&lt;/b&gt;; 3 rows"), "in the plot");
}

#[test]
fn refuses_to_write_over_an_input() {
    let dir = Dir::new("refuse");
    let model = dir.file("m.cal");
    let text = std::fs::read_to_string(root().join("tests/models/yaw_turns.cal")).unwrap();
    std::fs::write(&model, &text).unwrap();
    let o = calc(&["report", &model, "--out", &model]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("an input of this command"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&model).unwrap(), text, "the model is left as it was");
    // A folder that does not exist: a data error, nothing written.
    let o = calc(&["report", &model, "--out", &dir.file("no/such/folder/r.html")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

/// Loads `page` in headless Chromium twice: a screenshot to `png`, and the
/// parsed DOM (returned), with the lines of Chromium's log that are the
/// page's console messages (a page without scripts has none unless
/// something failed or was blocked).
fn chromium(exe: &str, page: &str, png: &str, profile: &Dir) -> (String, Vec<String>) {
    let url = format!("file://{page}");
    let base = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
    ];
    let mut console = Vec::new();
    let mut dom = String::new();
    for (k, what) in [format!("--screenshot={png}"), "--dump-dom".to_string()].iter().enumerate() {
        let o = std::process::Command::new(exe)
            .args(base)
            .arg(format!("--user-data-dir={}", profile.file(&format!("profile{k}"))))
            .args(["--window-size=1280,2400", what, &url])
            .output()
            .unwrap_or_else(|e| panic!("{exe} runs: {e}"));
        assert!(o.status.success(), "{exe} failed: {}", stderr(&o));
        console.extend(
            stderr(&o).lines().filter(|l| l.contains(":CONSOLE") || l.contains("Uncaught")).map(str::to_string),
        );
        if k == 1 {
            dom = stdout(&o);
        }
    }
    (dom, console)
}

#[test]
fn loads_in_headless_chromium() {
    let Ok(exe) = std::env::var("CALC_CHROMIUM") else {
        eprintln!("notice: CALC_CHROMIUM is not set: skipping the headless Chromium test (.ci/run sets it)");
        return;
    };
    let dir = Dir::new("chromium");
    // The check itself: a page that breaks the policy is caught.
    let bad = dir.file("bad.html");
    std::fs::write(
        &bad,
        "<!DOCTYPE html><html><head><meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'\">\
         </head><body><img src=\"http://127.0.0.1:9/x.png\"><p>x</p></body></html>",
    )
    .unwrap();
    let (_, console) = chromium(&exe, &bad, &dir.file("bad.png"), &dir);
    assert!(!console.is_empty(), "a blocked image shows in the console log");

    let (page, html) = report(&dir, REF);
    let png = dir.file("report.png");
    let (dom, console) = chromium(&exe, &page, &png, &dir);
    assert!(console.is_empty(), "console messages:\n{}", console.join("\n"));
    let bytes = std::fs::read(&png).expect("a screenshot");
    assert!(bytes.len() > 10_000 && bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{} bytes", bytes.len());
    // The browser's parse keeps every section and plot of the file.
    assert_eq!(dom.matches("<section").count(), html.matches("<section").count());
    assert_eq!(dom.matches("<svg").count(), html.matches("<svg").count());
    assert!(dom.contains("id=\"summary\"") && dom.trim_end().ends_with("</html>"));
    if let Ok(keep) = std::env::var("CALC_REPORT_SCREENSHOT") {
        std::fs::copy(&png, keep).unwrap();
    }
    for peer in &peers() {
        let dir = Dir::new("chromium-peer");
        let (page, html) = report(&dir, peer);
        let (dom, console) = chromium(&exe, &page, &dir.file("report.png"), &dir);
        assert!(console.is_empty(), "{peer}: console messages:\n{}", console.join("\n"));
        assert_eq!(dom.matches("<svg").count(), html.matches("<svg").count(), "{peer}");
    }
}
