//! `calc report`: a run as one self-contained HTML page.
//!
//! The page holds what `calc run` prints (every stage's estimates, the fit
//! verdict, what the data cannot determine, correlations, the errors
//! against the truth of a simulated run), the provenance a calibration file
//! records (the model's name and hash, the inputs' hashes, the seed), and
//! each stage's residual plots as inline SVG. Nothing on the page loads
//! anything: the style is inline, there are no scripts, images or links
//! beyond the page's own anchors, and a Content-Security-Policy says so to
//! the browser. Every text from the model (names, labels, units, notes) is
//! escaped.
//!
//! Formatting only: the numbers come from [`RunReport`] and [`CalFile`];
//! the SVG text from [`crate::out::plot`], passed in as strings, so that
//! this module needs no plotting crate.

use crate::base::fmt::g;
use crate::out::calfile::CalFile;
use crate::out::report::{
    FitReport, NEAR_INITIAL, POOR_INFLATION, RunReport, StageReport, Summary, fit_line, intervals_line,
};

/// The plots of one stage of the report, or why it has none.
#[derive(Debug, Clone, Default)]
pub struct StagePlots {
    /// Complete SVG documents (`<svg ...>...</svg>`), drawn in order.
    pub svgs: Vec<String>,
    /// Shown instead of (or under) the plots.
    pub note: Option<String>,
    /// The plots are a state-space stage's states, not residuals.
    pub states: bool,
}

/// `text` with `& < > " '` written as character references: safe in
/// element content and in quoted attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Escaped text in which each pair of backticks marks code, as in the
/// messages of `calc run` (`p_min = 0`): the code is set as `<code>`.
fn prose(text: &str) -> String {
    let parts: Vec<&str> = text.split('`').collect();
    let mut out = String::new();
    for (k, part) in parts.iter().enumerate() {
        let inside = k % 2 == 1 && k + 1 < parts.len();
        match (inside, k) {
            (true, _) => out.push_str(&format!("<code>{}</code>", escape(part))),
            // A backtick without its pair stays a backtick.
            (false, 0) => out.push_str(&escape(part)),
            (false, _) if k % 2 == 1 => out.push_str(&format!("`{}", escape(part))),
            (false, _) => out.push_str(&escape(part)),
        }
    }
    out
}

/// `n` and the noun, singular for one.
fn count(n: usize, noun: &str) -> String {
    format!("{n} {noun}{}", if n == 1 { "" } else { "s" })
}

const STYLE: &str = "
:root { color-scheme: light; }
body { font-family: system-ui, -apple-system, 'Segoe UI', Roboto, 'DejaVu Sans', sans-serif; margin: 0; color: #1d1d1f;
  background: #f6f7f9; line-height: 1.4; }
main { max-width: 1240px; margin: 0 auto; padding: 24px 28px 48px; }
h1 { font-size: 1.6em; margin: 0 0 4px; }
h2 { font-size: 1.3em; margin: 0 0 10px; }
h3 { font-size: 1.02em; margin: 18px 0 6px; color: #333; }
section { background: #fff; border: 1px solid #dde1e6; border-radius: 6px; padding: 16px 20px; margin: 18px 0; }
table { border-collapse: collapse; margin: 4px 0 8px; font-size: 0.92em; }
th, td { padding: 3px 10px; border-bottom: 1px solid #e6e8eb; text-align: right; white-space: nowrap; }
th { background: #eef1f4; font-weight: 600; }
th:first-child, td:first-child { text-align: left; }
td.text, th.text { text-align: left; white-space: normal; }
td.num { font-variant-numeric: tabular-nums; }
.prov td, .prov th { text-align: left; white-space: normal; }
code, .hash { font-family: ui-monospace, 'DejaVu Sans Mono', monospace; font-size: 0.92em; word-break: break-all; }
.sub { color: #555; margin: 0 0 8px; }
.badge { display: inline-block; padding: 1px 8px; border-radius: 10px; font-size: 0.85em; font-weight: 600;
  border: 1px solid transparent; }
.good { background: #e3f4e6; color: #1c6b2c; border-color: #b5dfbd; }
.poor, .failed { background: #fbe4e2; color: #9b1c13; border-color: #f0b9b3; }
.accepted { background: #fdf1d8; color: #7a5300; border-color: #f0d9a0; }
.not_tested { background: #eceef1; color: #4a4f57; border-color: #d3d7dc; }
.note { color: #444; }
.warn { color: #9b1c13; }
ul { margin: 4px 0 8px; padding-left: 22px; }
nav ul { columns: 3; }
figure { margin: 12px 0; }
figure svg { display: block; width: 100%; height: auto; max-width: 1200px; border: 1px solid #e6e8eb; }
figcaption { color: #555; font-size: 0.9em; }
";

/// The page: provenance from `cal` (as `calc run --save` would write it),
/// results from `report`, `plots[k]` under `report.stages[k]`, and the
/// lines that say why the run stopped early (empty when it did not).
pub fn render(cal: &CalFile, report: &RunReport, plots: &[StagePlots], stopped: &[String]) -> String {
    let mut h = String::new();
    let name = if cal.model.name.is_empty() { cal.model.file.as_str() } else { cal.model.name.as_str() };
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n");
    // Nothing may be fetched: inline style and inline SVG only.
    h.push_str(
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; style-src 'unsafe-inline'\">\n",
    );
    h.push_str("<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n");
    h.push_str(&format!("<title>calc report: {}</title>\n", escape(name)));
    h.push_str(&format!("<style>{STYLE}</style>\n</head>\n<body>\n<main>\n"));
    h.push_str(&format!("<h1>{}</h1>\n", escape(name)));
    h.push_str(&format!(
        "<p class=\"sub\">calibration report by calc {}, {}</p>\n",
        escape(&cal.calc_version),
        escape(&cal.created)
    ));
    provenance(&mut h, cal);
    overview(&mut h, report, stopped);
    for (k, s) in report.stages.iter().enumerate() {
        stage(&mut h, k, s, plots.get(k));
    }
    if let Some(sm) = &report.summary {
        summary(&mut h, sm);
    }
    h.push_str("</main>\n</body>\n</html>\n");
    h
}

fn provenance(h: &mut String, cal: &CalFile) {
    h.push_str("<section id=\"provenance\">\n<h2>Model and data</h2>\n<table class=\"prov\">\n");
    let row = |h: &mut String, k: &str, v: String| h.push_str(&format!("<tr><th>{k}</th><td>{v}</td></tr>\n"));
    row(h, "model", escape(&cal.model.name));
    row(h, "file", format!("<code>{}</code>", escape(&cal.model.file)));
    row(h, "model sha256", format!("<span class=\"hash\">{}</span>", escape(&cal.model.sha256)));
    if !cal.model.overrides.is_empty() {
        let o: Vec<String> = cal.model.overrides.iter().map(|o| format!("<code>--set {}</code>", escape(o))).collect();
        row(h, "overrides", o.join(" "));
    }
    if !cal.data.simulated.is_empty() {
        let seed = cal.data.seed.map(|s| format!(", seed {s}")).unwrap_or_default();
        row(h, "simulated", format!("{}{seed}", escape(&cal.data.simulated.join(", "))));
    }
    if !cal.data.inputs.is_empty() {
        row(h, "data sha256", format!("<span class=\"hash\">{}</span>", escape(&cal.data.sha256)));
    }
    h.push_str("</table>\n");
    if !cal.data.inputs.is_empty() {
        h.push_str("<h3>Inputs</h3>\n<table class=\"prov\">\n<tr><th>kind</th><th>name</th><th>path</th><th>sha256</th></tr>\n");
        for i in &cal.data.inputs {
            h.push_str(&format!(
                "<tr><td>{}</td><td>{}</td><td><code>{}</code></td><td><span class=\"hash\">{}</span></td></tr>\n",
                escape(&i.kind),
                escape(&i.name),
                escape(&i.path),
                escape(&i.sha256)
            ));
        }
        h.push_str("</table>\n");
    }
    h.push_str("</section>\n");
}

/// A status or fit result as a coloured badge.
fn badge(class: &str, text: &str) -> String {
    format!("<span class=\"badge {}\">{}</span>", escape(class), escape(text))
}

fn fit_badge(f: &FitReport) -> String {
    badge(&f.result, &f.result.replace('_', " "))
}

fn status_badge(status: &str) -> String {
    let class = if status == "converged" { "good" } else { "failed" };
    badge(class, &status.replace('_', " "))
}

fn overview(h: &mut String, r: &RunReport, stopped: &[String]) {
    h.push_str("<section id=\"overview\">\n<h2>Stages</h2>\n");
    h.push_str(
        "<table>\n<tr><th>stage</th><th class=\"text\">solver</th><th class=\"text\">status</th><th class=\"text\">fit</th><th>chi2</th><th>dof</th>\
         <th>p</th><th>rank</th><th>not determined</th><th>rows</th></tr>\n",
    );
    for (k, s) in r.stages.iter().enumerate() {
        let closed = s.solver == "closed form";
        let (chi2, dof, p) = if closed {
            ("-".to_string(), "-".to_string(), "-".to_string())
        } else {
            // Untested (a solve that did not converge, `sigma auto`): the
            // degrees of freedom and p belong to no test.
            match s.fit.p {
                Some(p) => (g(s.fit.chi2, 4), s.fit.dof.to_string(), g(p, 3)),
                None => (g(s.fit.chi2, 4), "-".to_string(), "-".to_string()),
            }
        };
        h.push_str(&format!(
            "<tr><td><a href=\"#stage-{k}\">{}</a></td><td class=\"text\">{}</td><td class=\"text\">{}</td><td class=\"text\">{}</td><td class=\"num\">{chi2}</td>\
             <td class=\"num\">{dof}</td><td class=\"num\">{p}</td><td class=\"num\">{} of {}</td>\
             <td class=\"num\">{}</td><td class=\"num\">{}</td></tr>\n",
            escape(&s.name),
            escape(&s.solver),
            status_badge(&s.status),
            if closed { "-".to_string() } else { fit_badge(&s.fit) },
            s.rank,
            s.unknowns,
            if s.unobservable.is_empty() { "-".to_string() } else { s.unobservable.len().to_string() },
            s.rows
        ));
    }
    h.push_str("</table>\n");
    for line in stopped {
        h.push_str(&format!("<p class=\"warn\">{}</p>\n", prose(line)));
    }
    if r.summary.is_some() {
        h.push_str("<p class=\"note\"><a href=\"#summary\">Errors against the simulated truth</a></p>\n");
    }
    h.push_str("</section>\n");
}

fn stage(h: &mut String, k: usize, s: &StageReport, plots: Option<&StagePlots>) {
    h.push_str(&format!(
        "<section id=\"stage-{k}\">\n<h2>stage {} <span class=\"note\">({})</span> {}</h2>\n",
        escape(&s.name),
        escape(&s.solver),
        status_badge(&s.status)
    ));
    estimates(h, s);
    if let Some(iv) = &s.intervals {
        h.push_str(&format!("<p>{}</p>\n", prose(intervals_line(iv).trim())));
    }
    if s.solver == "closed form" {
        h.push_str(&format!("<p>computed in closed form from {}</p>\n", count(s.rows, "interval")));
    } else {
        let passes = if s.passes > 1 { format!(" in {} passes", s.passes) } else { String::new() };
        let priors = if s.data_rank < s.rank {
            format!(" (the data alone determine {} of {}; priors fill the rest)", s.data_rank, s.unknowns)
        } else {
            String::new()
        };
        h.push_str(&format!(
            "<p>{}{passes}, rank {} of {}{priors}, residual RMS {} (whitened), {}</p>\n",
            count(s.iterations, "iteration"),
            s.rank,
            s.unknowns,
            g(s.residual_rms, 4),
            count(s.rows, "row")
        ));
        verdict(h, &s.fit);
        observations(h, s);
    }
    determination(h, s);
    if !s.adjustments.is_empty() {
        h.push_str("<h3>Adjustments between passes</h3>\n<ul>\n");
        for a in &s.adjustments {
            h.push_str(&format!(
                "<li>after pass {}: {} adjusted by {} {}</li>\n",
                a.pass,
                escape(&a.control),
                g(a.amount / a.scale, 6),
                escape(&a.unit)
            ));
        }
        h.push_str("</ul>\n");
    }
    if let Some(s0) = s.residual_sigma {
        h.push_str(&format!(
            "<p class=\"note\">sigma auto: the 1-sigma column is scaled by the residual scatter, {} per value (SI)</p>\n",
            g(s0, 4)
        ));
    }
    if !s.outside_bounds.is_empty() {
        h.push_str(&format!(
            "<p class=\"warn\">outside the declared bounds: {} (only <code>solve qp</code> enforces bounds)</p>\n",
            escape(&s.outside_bounds.join(", "))
        ));
    }
    if let Some(m) = &s.message {
        h.push_str(&format!("<p class=\"note\">note: {}</p>\n", prose(m)));
    }
    if let Some(p) = plots {
        if !p.svgs.is_empty() {
            h.push_str(if p.states { "<h3>States</h3>\n" } else { "<h3>Residuals</h3>\n" });
        }
        for svg in &p.svgs {
            h.push_str("<figure>\n");
            h.push_str(&inline_svg(svg));
            h.push_str("</figure>\n");
        }
        if let Some(n) = &p.note {
            h.push_str(&format!("<p class=\"note\">{}</p>\n", prose(n)));
        }
    }
    h.push_str("</section>\n");
}

/// An SVG document as an element of the page: without an XML declaration
/// and without the namespace attribute, which HTML supplies.
fn inline_svg(svg: &str) -> String {
    let body = match svg.find("<svg") {
        Some(at) => &svg[at..],
        None => svg,
    };
    let mut out = body.replacen(" xmlns=\"http://www.w3.org/2000/svg\"", "", 1);
    if !out.ends_with('\n') {
        out.push('\n');
    }
    out
}

fn estimates(h: &mut String, s: &StageReport) {
    let with_truth = s.params.iter().any(|p| p.truth_si.is_some());
    let sigma = if s.sigma_with_priors { "1-sigma with priors" } else { "1-sigma" };
    h.push_str(&format!(
        "<table>\n<tr><th>parameter</th><th>estimate</th><th>{sigma}</th><th class=\"text\">unit</th>{}</tr>\n",
        if with_truth { "<th>truth</th><th>error/sigma</th>" } else { "" }
    ));
    for p in &s.params {
        h.push_str(&format!(
            "<tr><td><code>{}</code></td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"text\">{}</td>",
            escape(&p.name),
            g(p.value, 7),
            p.sigma.map(|v| g(v, 3)).unwrap_or_else(|| "-".into()),
            escape(&p.unit)
        ));
        if with_truth {
            let (truth, z) = match (p.truth_si, p.truth) {
                (Some(t), Some(t_disp)) => (
                    g(t_disp, 7),
                    match p.sigma_si {
                        Some(sg) if sg > 0.0 => format!("{:.2}", (p.value_si - t) / sg),
                        _ => "-".into(),
                    },
                ),
                _ => ("-".into(), "-".into()),
            };
            h.push_str(&format!("<td class=\"num\">{truth}</td><td class=\"num\">{z}</td>"));
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</table>\n");
}

fn verdict(h: &mut String, f: &FitReport) {
    h.push_str(&format!("<h3>Fit verdict {}</h3>\n", fit_badge(f)));
    if f.p.is_some() {
        h.push_str(&format!(
            "<table>\n<tr><th>chi2</th><th>dof</th><th>p</th><th>p_min</th><th class=\"text\">result</th></tr>\n\
             <tr><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>\
             <td class=\"text\">{}</td></tr>\n</table>\n",
            g(f.chi2, 4),
            f.dof,
            f.p.map(|p| g(p, 3)).unwrap_or_else(|| "-".into()),
            g(f.p_min, 3),
            escape(&f.result)
        ));
    }
    // The sentence `calc run` prints, and its hint on the next line.
    for line in fit_line(f).lines() {
        h.push_str(&format!("<p>{}</p>\n", prose(line.trim())));
    }
}

fn observations(h: &mut String, s: &StageReport) {
    if s.groups.is_empty() {
        return;
    }
    h.push_str(
        "<table>\n<tr><th>observation</th><th>values</th><th>RMS</th><th class=\"text\">unit</th><th>chi2</th></tr>\n",
    );
    for grp in &s.groups {
        h.push_str(&format!(
            "<tr><td><code>{}</code></td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"text\">{}</td>\
             <td class=\"num\">{}</td></tr>\n",
            escape(&grp.name),
            grp.count,
            g(grp.rms, 4),
            escape(&grp.unit),
            g(grp.chi2, 4)
        ));
    }
    h.push_str("</table>\n");
}

/// What the data cannot determine, what they determine instead, the
/// correlations above 0.9 and the poorly determined estimates.
fn determination(h: &mut String, s: &StageReport) {
    if s.unobservable.is_empty() {
        if s.solver != "closed form" && s.status == "converged" {
            h.push_str(&format!(
                "<p class=\"note\">The data determine every unknown of this stage (rank {} of {}).</p>\n",
                s.rank, s.unknowns
            ));
        }
    } else {
        let held = if s.gauge { " (held by the gauge)" } else { "" };
        h.push_str(&format!("<h3>What the data cannot determine{held}</h3>\n<ul>\n"));
        for u in &s.unobservable {
            h.push_str(&format!("<li><code>{}</code></li>\n", escape(&u.text)));
        }
        h.push_str("</ul>\n<h3>What the data determine</h3>\n<ul>\n");
        for u in &s.identifiable {
            h.push_str(&format!("<li><code>{}</code></li>\n", escape(&u.text)));
        }
        h.push_str("</ul>\n");
    }
    if !s.correlated.is_empty() {
        h.push_str("<h3>Correlations above 0.9</h3>\n<table>\n<tr><th>parameter</th><th class=\"text\">parameter</th><th>correlation</th></tr>\n");
        for c in &s.correlated {
            h.push_str(&format!(
                "<tr><td><code>{}</code></td><td class=\"text\"><code>{}</code></td><td class=\"num\">{:+.3}</td></tr>\n",
                escape(&c.a),
                escape(&c.b),
                c.rho
            ));
        }
        h.push_str("</table>\n");
    }
    if !s.poorly_determined.is_empty() {
        h.push_str(&format!(
            "<h3>Poorly determined</h3>\n<p class=\"note\">sigma over {}x what the data would give it alone</p>\n\
             <table>\n<tr><th>parameter</th><th>inflation</th><th class=\"text\">most correlated with</th><th>correlation</th></tr>\n",
            g(POOR_INFLATION, 3)
        ));
        for p in &s.poorly_determined {
            let (with, rho) = match &p.partner {
                Some(c) => (format!("<code>{}</code>", escape(&c.b)), format!("{:+.3}", c.rho)),
                None => ("-".into(), "-".into()),
            };
            h.push_str(&format!(
                "<tr><td><code>{}</code></td><td class=\"num\">{}x</td><td class=\"text\">{with}</td><td class=\"num\">{rho}</td></tr>\n",
                escape(&p.name),
                g(p.inflation, 3)
            ));
        }
        h.push_str("</table>\n");
    }
    if !s.near_initial.is_empty() {
        let names: Vec<String> = s.near_initial.iter().map(|n| format!("<code>{}</code>", escape(n))).collect();
        h.push_str(&format!(
            "<h3>Not told from their initial value</h3>\n<p class=\"note\">within {} sigma of it: {}</p>\n",
            g(NEAR_INITIAL, 3),
            names.join(", ")
        ));
    }
}

fn summary(h: &mut String, s: &Summary) {
    h.push_str("<section id=\"summary\">\n<h2>Errors against the simulated truth</h2>\n");
    h.push_str("<p class=\"note\">estimate - truth, in the display unit, after each stage that estimates it</p>\n");
    h.push_str("<table>\n<tr><th>parameter</th><th class=\"text\">unit</th><th>truth</th>");
    for n in &s.stages {
        h.push_str(&format!("<th>error after {}</th>", escape(n)));
    }
    if let Some(u) = &s.equivalent_unit {
        h.push_str(&format!("<th>equivalent ({})</th>", escape(u)));
    }
    h.push_str("</tr>\n");
    let cell = |v: Option<f64>| v.map(|x| g(x, 3)).unwrap_or_else(|| "-".into());
    for p in &s.params {
        h.push_str(&format!(
            "<tr><td><code>{}</code></td><td class=\"text\">{}</td><td class=\"num\">{}</td>",
            escape(&p.name),
            escape(&p.unit),
            g(p.truth, 6)
        ));
        for e in &p.errors {
            h.push_str(&format!("<td class=\"num\">{}</td>", cell(*e)));
        }
        if s.equivalent_unit.is_some() {
            h.push_str(&format!("<td class=\"num\">{}</td>", cell(p.equivalent.last().copied().flatten())));
        }
        h.push_str("</tr>\n");
    }
    h.push_str("</table>\n");
    if let Some(u) = &s.equivalent_unit {
        let worst: Vec<String> =
            s.stages.iter().zip(&s.worst).map(|(n, w)| format!("{} {} {}", escape(n), g(*w, 3), escape(u))).collect();
        h.push_str(&format!("<p>largest equivalent error after each stage: {}</p>\n", worst.join(", ")));
    }
    h.push_str("</section>\n");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_markup_and_quotes() {
        assert_eq!(escape(r#"<b>&"x"'y'"#), "&lt;b&gt;&amp;&quot;x&quot;&#39;y&#39;");
        assert_eq!(escape("plain"), "plain");
    }

    #[test]
    fn backticks_mark_code() {
        assert_eq!(prose("sets `p_min = 0` <"), "sets <code>p_min = 0</code> &lt;");
        assert_eq!(prose("`a` and `b<`"), "<code>a</code> and <code>b&lt;</code>");
        assert_eq!(prose("one ` alone"), "one ` alone");
        assert_eq!(prose("`a` b `c"), "<code>a</code> b `c");
    }

    #[test]
    fn inline_svg_drops_the_namespace_and_declaration() {
        let s = inline_svg("<?xml version=\"1.0\"?>\n<svg width=\"1\" xmlns=\"http://www.w3.org/2000/svg\"><g/></svg>");
        assert_eq!(s, "<svg width=\"1\"><g/></svg>\n");
    }
}
