//! SVG plots of a stage's residuals, drawn with plotters' SVG backend.
//!
//! Pure rendering of a [`ResidualTable`]: every number drawn comes from
//! [`crate::study::residuals`]; here they are only scaled to a display unit and,
//! for time series, decimated ([`crate::out::decimate`]). Decimation is
//! deterministic: the rows are cut into at most [`BUCKETS`] consecutive
//! buckets and each bucket contributes its smallest and its largest value
//! (in row order), so that the envelope of the noise and every outlier stay
//! visible. A time series too long to keep is drawn from its reduction
//! alone ([`render_series`]), made while its rows stream.
//!
//! Text is written as SVG `<text>` elements for the viewer to render;
//! plotters lays it out with its built-in estimate of text extents, so no
//! font file or font library is involved.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::fmt::g;
use crate::base::units::Unit;
use crate::lang::model::Model;
use crate::out::decimate::{MEAN_BUCKETS, Series};
use crate::out::noise::{NoiseReport, RecordingReport, SeriesReport};
use crate::study::residuals::{ResidualTable, Sides};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::ops::Range;

/// Written right after the opening `<svg ...>` tag of every file: `calc
/// plot` overwrites only files that carry it.
pub const MARKER: &str = "<!-- written by calc plot -->";

pub use crate::out::decimate::BUCKETS;

const WIDTH: u32 = 1200;
/// Width of the legend right of each panel.
const LEGEND: u32 = 230;
const PANEL: u32 = 260;
const TITLE: u32 = 56;

const BAND: RGBColor = RGBColor(190, 215, 245);
const EDGE: RGBColor = RGBColor(230, 120, 20);
const RESID: RGBColor = RGBColor(25, 80, 160);
const DATA: RGBColor = RGBColor(160, 160, 160);
const MEAN: RGBColor = RGBColor(40, 40, 40);
const FIT: RGBColor = RGBColor(200, 40, 30);

/// One rendered file.
#[derive(Debug, Clone)]
pub struct Svg {
    /// The file name: `<stage>_residuals.svg`, `<stage>_fit.svg`.
    pub file: String,
    pub text: String,
}

/// The plots of a stage: its residuals, and for a time series with a
/// measured side the data and the fitted model.
pub fn render(model: &Model, t: &ResidualTable) -> Result<Vec<Svg>, Diagnostic> {
    if t.time_series {
        return render_series(model, &Series::of(t));
    }
    let stage = &model.stages[t.stage].name;
    if t.n_components() == 0 || t.n_rows() == 0 {
        return Err(Diagnostic::error(Kind::Data, format!("stage `{stage}` has no residuals to plot")));
    }
    let pass = if t.pass > 0 { format!(" (pass {})", t.pass + 1) } else { String::new() };
    let sub = format!("{}; {} rows", model.name, t.n_rows());
    let head = format!("stage {stage}{pass}: residuals at the final estimates");
    let text = draw(t.n_components(), &head, &sub, |area, c| residuals_by_row(area, t, c))?;
    Ok(vec![Svg { file: format!("{stage}_residuals.svg"), text }])
}

/// The plots of a time series from its reduction: its residuals, and with
/// a measured side the data and the fitted model.
pub fn render_series(model: &Model, t: &Series) -> Result<Vec<Svg>, Diagnostic> {
    let stage = &model.stages[t.stage].name;
    if t.components.is_empty() || t.n == 0 {
        return Err(Diagnostic::error(Kind::Data, format!("stage `{stage}` has no residuals to plot")));
    }
    let pass = if t.pass > 0 { format!(" (pass {})", t.pass + 1) } else { String::new() };
    let sub = format!("{}; {} samples", model.name, t.n);
    let mut out = Vec::new();
    let head = format!("stage {stage}{pass}: residuals at the final estimates");
    let text = draw(t.components.len(), &head, &sub, |area, c| residuals_over_time(area, t, c))?;
    out.push(Svg { file: format!("{stage}_residuals.svg"), text });
    let fits: Vec<usize> = (0..t.components.len()).filter(|c| t.components[*c].has_fit()).collect();
    if !fits.is_empty() {
        let head = format!("stage {stage}{pass}: the data and the fitted model");
        let text = draw(2 * fits.len(), &head, &sub, |area, k| {
            let c = fits[k / 2];
            if k % 2 == 0 { fit_over_time(area, t, c) } else { fit_averaged(area, t, c) }
        })?;
        out.push(Svg { file: format!("{stage}_fit.svg"), text });
    }
    Ok(out)
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;
type Chart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;
type Drawn<T = ()> = Result<T, Box<dyn std::error::Error>>;

/// How a legend entry is drawn.
#[derive(Clone, Copy)]
enum Swatch {
    Fill(RGBColor),
    Line(RGBColor, u32),
    Dot(RGBColor),
}

/// A legend entry: its swatch, its text and an optional second line.
struct Entry(Swatch, String, Option<String>);

/// A file of `panels` panels stacked under a title and a subtitle, each
/// with its legend on the right.
fn draw(
    panels: usize,
    title: &str,
    sub: &str,
    mut panel: impl FnMut(&Area, usize) -> Drawn<Vec<Entry>>,
) -> Result<String, Diagnostic> {
    let mut buf = String::new();
    let height = TITLE + PANEL * panels as u32;
    let r: Drawn = (|| {
        let root = SVGBackend::with_string(&mut buf, (WIDTH, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let (head, body) = root.split_vertically(TITLE);
        head.draw(&Text::new(title.to_string(), (16, 10), ("sans-serif", 19).into_font()))?;
        head.draw(&Text::new(sub.to_string(), (16, 34), ("sans-serif", 13).into_font().color(&RGBColor(90, 90, 90))))?;
        for (k, area) in body.split_evenly((panels, 1)).iter().enumerate() {
            let (plot, side) = area.split_horizontally(WIDTH - LEGEND);
            let entries = panel(&plot, k)?;
            legend(&side, &entries)?;
        }
        root.present()?;
        Ok(())
    })();
    r.map_err(|e| Diagnostic::bug(format!("drawing a plot: {e}")))?;
    // The marker goes inside the root element, after its opening tag.
    match buf.find("<svg").and_then(|s| buf[s..].find('>').map(|e| s + e + 1)) {
        Some(at) => buf.insert_str(at, &format!("\n{MARKER}")),
        None => return Err(Diagnostic::bug("plotters wrote no <svg> element")),
    }
    Ok(buf)
}

fn legend(area: &Area, entries: &[Entry]) -> Drawn {
    let font = ("sans-serif", 13).into_font();
    let small = ("sans-serif", 11).into_font().color(&RGBColor(90, 90, 90));
    let mut y = 44;
    for Entry(swatch, text, more) in entries {
        let (x0, x1) = (8, 30);
        match *swatch {
            Swatch::Fill(c) => area.draw(&Rectangle::new([(x0, y - 6), (x1, y + 6)], c.filled()))?,
            Swatch::Line(c, w) => area.draw(&PathElement::new(vec![(x0, y), (x1, y)], c.stroke_width(w)))?,
            Swatch::Dot(c) => area.draw(&Circle::new(((x0 + x1) / 2, y), 3, c.filled()))?,
        }
        area.draw(&Text::new(text.clone(), (38, y - 7), font.clone()))?;
        if let Some(m) = more {
            y += 16;
            area.draw(&Text::new(m.clone(), (38, y - 7), small.clone()))?;
        }
        y += 24;
    }
    Ok(())
}

/// A display unit for values shown in `show`: `show` itself, times a power
/// of 1000 when the values are far from 1 in it (`ppm` for dimensionless
/// millionths).
fn display_unit(show: &Unit, largest: f64) -> (f64, String) {
    let base = show.scale;
    let m = largest / base;
    if !(m.is_finite() && m > 0.0) || (1e-2..1e4).contains(&m) {
        return (base, show.text.clone());
    }
    let e = 3 * (m.log10() / 3.0).floor() as i32;
    let text = match (show.text.as_str(), e) {
        ("1", -6) => "ppm".to_string(),
        ("1", -9) => "ppb".to_string(),
        ("1", _) => format!("1e{e}"),
        (u, _) => format!("1e{e} {u}"),
    };
    (base * 10f64.powi(e), text)
}

fn largest(vals: impl Iterator<Item = f64>) -> f64 {
    vals.filter(|v| v.is_finite()).map(f64::abs).fold(0.0, f64::max)
}

fn bounds(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    vals.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)))
}

/// A y range holding `lo..hi` with a margin (a unit range around a
/// constant).
fn y_range(lo: f64, hi: f64) -> Range<f64> {
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return -1.0..1.0;
    }
    let span = hi - lo;
    let pad = if span > 0.0 { 0.08 * span } else { lo.abs().max(1.0) * 0.1 };
    (lo - pad)..(hi + pad)
}

fn x_range((lo, hi): (f64, f64)) -> Range<f64> {
    if lo.is_finite() && hi > lo { lo..hi } else { y_range(lo, hi) }
}

/// Tick labels in 4 significant digits; a tick that is zero up to rounding
/// is `0`.
fn tick(span: f64) -> impl Fn(&f64) -> String {
    move |v: &f64| if v.abs() <= 1e-9 * span { "0".to_string() } else { g(*v, 4) }
}

/// A chart in `area` with light axes and no minor grid.
fn chart<'a, 'b>(area: &'a Area<'b>, caption: &str, x: Range<f64>, y: Range<f64>) -> Drawn<Chart<'a, 'b>> {
    Ok(ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 15))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(x, y)?)
}

/// The caption of a residual panel: the component, the unit and what the
/// residual is.
fn residual_caption(comp: &crate::study::residuals::Component, unit: &str) -> String {
    let what = match comp.sides {
        Some(Sides::ModelMinusData) => ", model - data",
        Some(Sides::DataMinusModel) => ", data - model",
        None => "",
    };
    format!("{} [{unit}]{what}", comp.name)
}

/// Schedule rows: one x position per row, labelled.
fn residuals_by_row(area: &Area, t: &ResidualTable, c: usize) -> Drawn<Vec<Entry>> {
    let n = t.n_rows();
    let r: Vec<f64> = (0..n).map(|k| t.residual(k, c)).collect();
    let s: Vec<f64> = (0..n).map(|k| t.sigma(k, c)).collect();
    let (scale, unit) = display_unit(&t.components[c].show, largest(r.iter().chain(&s).copied()));
    let r: Vec<f64> = r.iter().map(|v| v / scale).collect();
    let s: Vec<f64> = s.iter().map(|v| v / scale).collect();
    let (lo, hi) = bounds(r.iter().copied().chain(s.iter().flat_map(|v| [*v, -v])).chain([0.0]));
    let yr = y_range(lo, hi);
    let mut ch = chart(area, &residual_caption(&t.components[c], &unit), -0.5..n as f64 - 0.5, yr.clone())?;
    let labels = &t.labels;
    let x_fmt = |x: &f64| {
        let k = x.round();
        // A sample of an interval (`take`) is labelled `INTERVAL#k`: the
        // axis names the interval.
        if (x - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < n {
            labels[k as usize].split('#').next().unwrap_or_default().to_string()
        } else {
            String::new()
        }
    };
    let y_fmt = tick(yr.end - yr.start);
    ch.configure_mesh()
        .disable_x_mesh()
        .light_line_style(TRANSPARENT)
        .bold_line_style(BLACK.mix(0.12))
        .x_labels(n.min(40))
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .x_desc("row")
        .y_desc(format!("residual [{unit}]"))
        .draw()?;
    ch.draw_series(s.iter().enumerate().filter(|(_, v)| v.is_finite()).map(|(k, v)| {
        let x = k as f64;
        Rectangle::new([(x - 0.5, -v), (x + 0.5, *v)], BAND.filled())
    }))?;
    ch.draw_series(std::iter::once(PathElement::new(vec![(-0.5, 0.0), (n as f64 - 0.5, 0.0)], BLACK.mix(0.5))))?;
    let pts: Vec<(f64, f64)> =
        r.iter().enumerate().filter(|(_, v)| v.is_finite()).map(|(k, v)| (k as f64, *v)).collect();
    ch.draw_series(std::iter::once(PathElement::new(pts.clone(), RESID.mix(0.45))))?;
    ch.draw_series(pts.iter().map(|p| Circle::new(*p, 3, RESID.filled())))?;
    let mut entries = vec![Entry(Swatch::Dot(RESID), "residual".into(), None)];
    if s.iter().any(|v| v.is_finite()) {
        entries.push(Entry(Swatch::Fill(BAND), "±1 sigma".into(), Some("the row's standard deviation".into())));
    }
    Ok(entries)
}

/// The time axis: hours, minutes or seconds, whichever suits the span.
fn time_unit(t: &Series) -> (f64, &'static str) {
    let (lo, hi) = t.times;
    let span = hi - lo;
    if span >= 2.0 * 3600.0 {
        (3600.0, "h")
    } else if span >= 120.0 {
        (60.0, "min")
    } else {
        (1.0, "s")
    }
}

/// A note on how many rows each pair of drawn points stands for.
fn per_bucket(n: usize) -> Option<String> {
    (n > 2 * BUCKETS).then(|| format!("min and max of each {} samples", n.div_ceil(BUCKETS)))
}

/// Points (time in s, value in SI) in the axes' units.
fn scaled(points: &[(f64, f64)], ts: f64, scale: f64) -> Vec<(f64, f64)> {
    points.iter().map(|(x, v)| (x / ts, v / scale)).collect()
}

/// The x range of the series, in the time unit `ts`.
fn series_x(t: &Series, ts: f64) -> Range<f64> {
    let (lo, hi) = t.times;
    if lo.is_finite() { x_range((lo / ts, hi / ts)) } else { x_range((lo, hi)) }
}

fn time_mesh(ch: &mut Chart, x: &Range<f64>, y: &Range<f64>, tu: &str, ydesc: &str) -> Drawn {
    let xf = tick(x.end - x.start);
    let yf = tick(y.end - y.start);
    ch.configure_mesh()
        .light_line_style(TRANSPARENT)
        .bold_line_style(BLACK.mix(0.12))
        .x_label_formatter(&xf)
        .y_label_formatter(&yf)
        .x_desc(format!("time [{tu}]"))
        .y_desc(ydesc)
        .draw()?;
    Ok(())
}

fn residuals_over_time(area: &Area, t: &Series, c: usize) -> Drawn<Vec<Entry>> {
    let n = t.n;
    let (ts, tu) = time_unit(t);
    let tr = &t.tracks[c];
    let (scale, unit) = display_unit(&t.components[c].show, tr.largest_residual);
    let line = scaled(tr.residual.points(), ts, scale);
    let band = scaled(tr.sigma.points(), ts, scale);
    let (lo, hi) = bounds(line.iter().map(|p| p.1).chain(band.iter().flat_map(|p| [p.1, -p.1])).chain([0.0]));
    let (xr, yr) = (series_x(t, ts), y_range(lo, hi));
    let caption = residual_caption(&t.components[c], &unit);
    let mut ch = chart(area, &caption, xr.clone(), yr.clone())?;
    time_mesh(&mut ch, &xr, &yr, tu, &format!("residual [{unit}]"))?;
    let lower: Vec<(f64, f64)> = band.iter().map(|(x, s)| (*x, -s)).collect();
    if !band.is_empty() {
        let poly: Vec<(f64, f64)> = band.iter().copied().chain(lower.iter().rev().copied()).collect();
        ch.draw_series(std::iter::once(Polygon::new(poly, BAND.filled())))?;
    }
    ch.draw_series(std::iter::once(PathElement::new(line, RESID.mix(0.8))))?;
    // The band's edges go over the residuals, which cover most of it.
    if !band.is_empty() {
        ch.draw_series([PathElement::new(band.clone(), EDGE), PathElement::new(lower, EDGE)])?;
    }
    let mut entries = vec![Entry(Swatch::Line(RESID, 1), "residual".into(), per_bucket(n))];
    if !band.is_empty() {
        entries.push(Entry(Swatch::Line(EDGE, 1), "±1 sigma".into(), Some("the sample's standard deviation".into())));
    }
    Ok(entries)
}

/// The data (min/max envelope) with the fitted model over them.
fn fit_over_time(area: &Area, t: &Series, c: usize) -> Drawn<Vec<Entry>> {
    let (ts, tu) = time_unit(t);
    let tr = &t.tracks[c];
    let (scale, unit) = display_unit(&t.components[c].show, tr.largest_value);
    let data = scaled(tr.measured.points(), ts, scale);
    let fit = scaled(tr.fitted.points(), ts, scale);
    let (lo, hi) = bounds(data.iter().chain(&fit).map(|p| p.1));
    let (xr, yr) = (series_x(t, ts), y_range(lo, hi));
    let name = &t.components[c].name;
    let mut ch = chart(area, &format!("{name} [{unit}]: the data and the model"), xr.clone(), yr.clone())?;
    time_mesh(&mut ch, &xr, &yr, tu, &format!("{name} [{unit}]"))?;
    ch.draw_series(std::iter::once(PathElement::new(data, DATA)))?;
    ch.draw_series(std::iter::once(PathElement::new(fit, FIT.stroke_width(2))))?;
    Ok(vec![
        Entry(Swatch::Line(DATA, 1), "data".into(), per_bucket(t.n)),
        Entry(Swatch::Line(FIT, 2), "fitted model".into(), None),
    ])
}

/// The data averaged over buckets, with the fitted model: the fit at the
/// scale of the signal rather than of the noise.
fn fit_averaged(area: &Area, t: &Series, c: usize) -> Drawn<Vec<Entry>> {
    let (ts, tu) = time_unit(t);
    let tr = &t.tracks[c];
    let (scale, unit) = display_unit(&t.components[c].show, tr.largest_value);
    let n = t.n;
    let mean = scaled(tr.mean.points(), ts, scale);
    let fit = scaled(tr.fitted.points(), ts, scale);
    let (lo, hi) = bounds(mean.iter().chain(&fit).map(|p| p.1));
    let (xr, yr) = (series_x(t, ts), y_range(lo, hi));
    let per = n.div_ceil(MEAN_BUCKETS.min(n).max(1));
    let name = &t.components[c].name;
    let caption = format!("{name} [{unit}]: the data averaged, and the model");
    let mut ch = chart(area, &caption, xr.clone(), yr.clone())?;
    time_mesh(&mut ch, &xr, &yr, tu, &format!("{name} [{unit}]"))?;
    ch.draw_series(std::iter::once(PathElement::new(mean.clone(), MEAN.mix(0.7))))?;
    ch.draw_series(mean.iter().map(|p| Circle::new(*p, 2, MEAN.filled())))?;
    ch.draw_series(std::iter::once(PathElement::new(fit, FIT.stroke_width(2))))?;
    let what = if per > 1 { Some(format!("mean of each {per} samples")) } else { None };
    Ok(vec![Entry(Swatch::Dot(MEAN), "data".into(), what), Entry(Swatch::Line(FIT, 2), "fitted model".into(), None)])
}

/// Colours of the components of one panel of an Allan plot.
const COMPONENT: [RGBColor; 6] = [
    RGBColor(200, 40, 30),
    RGBColor(30, 130, 50),
    RGBColor(25, 80, 160),
    RGBColor(150, 60, 170),
    RGBColor(200, 130, 0),
    RGBColor(0, 140, 150),
];

/// `calc noise --svg`: the Allan deviations of a [`NoiseReport`] on
/// log-log axes, one panel per channel or correction of each recording,
/// a colour per component, each point with its 1-sigma confidence bar,
/// and the fitted white-noise (slope -1/2), bias-instability (flat) and
/// random-walk (slope +1/2) lines dashed in the component's colour, each
/// over the cluster times it was fitted on and a factor of 4 beyond.
pub fn allan(report: &NoiseReport) -> Result<String, Diagnostic> {
    let mut panels: Vec<(&RecordingReport, Vec<&SeriesReport>)> = Vec::new();
    for r in &report.recordings {
        let mut groups: Vec<&str> = Vec::new();
        for s in &r.series {
            if !groups.contains(&s.group.as_str()) {
                groups.push(&s.group);
            }
        }
        for grp in groups {
            panels.push((r, r.series.iter().filter(|s| s.group == grp).collect()));
        }
    }
    if panels.is_empty() || panels.iter().all(|(_, s)| s.iter().all(|s| s.points.is_empty())) {
        return Err(Diagnostic::error(Kind::Data, "there is no Allan deviation to plot"));
    }
    let title = "overlapping Allan deviation and fitted noise terms";
    let sub = format!("{}; dashed: white noise (-1/2), bias instability (flat), random walk (+1/2)", report.model);
    draw(panels.len(), title, &sub, |area, k| {
        let (r, series) = &panels[k];
        allan_panel(area, r, series)
    })
}

fn allan_panel(area: &Area, r: &RecordingReport, series: &[&SeriesReport]) -> Drawn<Vec<Entry>> {
    let unit = series.first().map_or("1", |s| s.unit.as_str());
    let taus = bounds(series.iter().flat_map(|s| s.points.iter().map(|p| p.tau)).filter(|t| *t > 0.0));
    let vals = bounds(
        series
            .iter()
            .flat_map(|s| {
                s.points.iter().flat_map(|p| [p.adev * (1.0 - p.rel_sigma.min(0.9)), p.adev * (1.0 + p.rel_sigma)])
            })
            .filter(|v| *v > 0.0),
    );
    let (x0, x1) = if taus.0.is_finite() && taus.1 > taus.0 { (taus.0 / 1.5, taus.1 * 1.5) } else { (0.1, 10.0) };
    let (y0, y1) = if vals.0.is_finite() && vals.1 > vals.0 { (vals.0 / 1.5, vals.1 * 1.5) } else { (0.1, 10.0) };
    let caption =
        format!("{} in {} ({unit}), {} samples at {} Hz", series[0].group, r.name, r.samples, g(r.rate_hz, 5));
    let mut ch = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 15))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?;
    ch.configure_mesh()
        .x_desc("tau (s)")
        .y_desc(format!("ADEV ({unit})"))
        .x_label_formatter(&|x| g(*x, 3))
        .y_label_formatter(&|y| g(*y, 3))
        .label_style(("sans-serif", 12))
        .draw()?;
    let mut entries = Vec::new();
    for (k, s) in series.iter().enumerate() {
        let c = COMPONENT[k % COMPONENT.len()];
        let pts: Vec<(f64, f64)> = s.points.iter().filter(|p| p.adev > 0.0).map(|p| (p.tau, p.adev)).collect();
        ch.draw_series(std::iter::once(PathElement::new(pts.clone(), c.stroke_width(2))))?;
        ch.draw_series(pts.iter().map(|p| Circle::new(*p, 3, c.filled())))?;
        ch.draw_series(s.points.iter().filter(|p| p.adev > 0.0 && p.rel_sigma.is_finite()).map(|p| {
            let lo = (p.adev * (1.0 - p.rel_sigma)).max(y0);
            PathElement::new(vec![(p.tau, lo), (p.tau, p.adev * (1.0 + p.rel_sigma))], c.stroke_width(1))
        }))?;
        let clip = |a: f64, b: f64| (a.max(x0), b.min(x1));
        // A straight line on the log-log axes, in dashes of a twentieth of
        // a decade.
        let dashed = |ch: &mut ChartContext<_, _>, line: Vec<(f64, f64)>| -> Drawn {
            let (a, b) = (line[0], line[1]);
            let (la, lb) = (a.0.ln(), b.0.ln());
            let slope = (b.1.ln() - a.1.ln()) / (lb - la);
            let at = |l: f64| (l.exp(), (a.1.ln() + slope * (l - la)).exp());
            let step = std::f64::consts::LN_10 / 20.0;
            let n = ((lb - la) / step).ceil().max(1.0) as usize;
            let dashes = (0..n).step_by(2).map(|i| {
                let l0 = la + i as f64 * step;
                PathElement::new(vec![at(l0), at((l0 + step).min(lb))], c.stroke_width(1))
            });
            ch.draw_series(dashes)?;
            Ok(())
        };
        let mut lines = Vec::new();
        if let Some(w) = &s.white {
            let (a, b) = clip(w.tau_from / 4.0, w.tau_to * 4.0);
            dashed(&mut ch, vec![(a, w.value / a.sqrt()), (b, w.value / b.sqrt())])?;
            lines.push(format!("N {}", g(w.value, 3)));
        }
        if let Some(bi) = &s.instability {
            let (a, b) = clip(bi.tau_from / 4.0, bi.tau_to * 4.0);
            let y = bi.value * crate::study::allan::FLICKER_FLOOR;
            dashed(&mut ch, vec![(a, y), (b, y)])?;
            lines.push(format!("B {}", g(bi.value, 3)));
        }
        if let Some(kw) = &s.walk {
            let (a, b) = clip(kw.tau_from / 4.0, kw.tau_to * 4.0);
            dashed(&mut ch, vec![(a, kw.value * (a / 3.0).sqrt()), (b, kw.value * (b / 3.0).sqrt())])?;
            lines.push(format!("K {}", g(kw.value, 3)));
        }
        let more = if lines.is_empty() { None } else { Some(lines.join(", ")) };
        entries.push(Entry(Swatch::Line(c, 2), s.name.clone(), more));
    }
    Ok(entries)
}

/// The states of a state-space stage over time: each component's estimate
/// (smoothed, or filtered), its ±1 sigma band and, where simulated, the
/// truth, decimated as the residuals are.
pub fn states(model: &Model, si: usize, t: &crate::engine::filtered::Trajectory) -> Result<Svg, Diagnostic> {
    let stage = &model.stages[si].name;
    let ns = t.slots.len();
    if ns == 0 || t.times.is_empty() {
        return Err(Diagnostic::error(Kind::Data, format!("stage `{stage}` has no states to plot")));
    }
    let how = if t.smoothed { "smoothed" } else { "filtered" };
    let head = format!("stage {stage}: the states, {how}, with their standard deviation");
    let sub = format!("{}; {} steps", model.name, t.times.len());
    let text = draw(ns, &head, &sub, |area, c| state_over_time(area, model, t, c))?;
    Ok(Svg { file: format!("{stage}_states.svg"), text })
}

/// Row ranges of at most [`BUCKETS`] consecutive buckets covering `n` rows.
fn state_buckets(n: usize) -> impl Iterator<Item = std::ops::Range<usize>> {
    let b = n.clamp(1, BUCKETS);
    (0..b).map(move |k| (k * n / b)..((k + 1) * n / b)).filter(|r| !r.is_empty())
}

/// Each bucket's smallest and largest value in row order (every point of a
/// short series), as the residual panels decimate.
fn min_max(x: &[f64], v: &[f64]) -> Vec<(f64, f64)> {
    if v.len() <= 2 * BUCKETS {
        return x.iter().zip(v).filter(|(_, v)| v.is_finite()).map(|(x, v)| (*x, *v)).collect();
    }
    let mut out = Vec::new();
    for b in state_buckets(v.len()) {
        let fin = b.clone().filter(|i| v[*i].is_finite());
        let lo = fin.clone().min_by(|i, j| v[*i].total_cmp(&v[*j]));
        let hi = fin.max_by(|i, j| v[*i].total_cmp(&v[*j]));
        let mut ks: Vec<usize> = lo.into_iter().chain(hi).collect();
        ks.sort_unstable();
        ks.dedup();
        out.extend(ks.into_iter().map(|i| (x[i], v[i])));
    }
    out
}

fn state_over_time(area: &Area, model: &Model, t: &crate::engine::filtered::Trajectory, c: usize) -> Drawn<Vec<Entry>> {
    let ns = t.slots.len();
    let n = t.times.len();
    let (lo_t, hi_t) = bounds(t.times.iter().copied());
    let (ts, tu) = if hi_t - lo_t >= 7200.0 {
        (3600.0, "h")
    } else if hi_t - lo_t >= 120.0 {
        (60.0, "min")
    } else {
        (1.0, "s")
    };
    let x: Vec<f64> = t.times.iter().map(|v| v / ts).collect();
    let slot = &model.slots[t.slots[c]];
    let show = &model.groups[slot.group].show;
    let mean: Vec<f64> = (0..n).map(|k| t.mean[k * ns + c]).collect();
    let sig: Vec<f64> = (0..n).map(|k| t.sigma[k * ns + c]).collect();
    let truth: Option<Vec<f64>> = t.truth.as_ref().map(|v| (0..n).map(|k| v[k * ns + c]).collect());
    let (scale, unit) = display_unit(show, largest(mean.iter().chain(truth.iter().flatten()).copied()));
    let up: Vec<f64> = mean.iter().zip(&sig).map(|(m, s)| (m + s) / scale).collect();
    let down: Vec<f64> = mean.iter().zip(&sig).map(|(m, s)| (m - s) / scale).collect();
    let mean: Vec<f64> = mean.iter().map(|v| v / scale).collect();
    // The band's envelope per bucket: the highest upper and lowest lower edge.
    let mut upper = Vec::new();
    let mut lower = Vec::new();
    for b in state_buckets(n) {
        let hi = up[b.clone()].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lo = down[b.clone()].iter().cloned().fold(f64::INFINITY, f64::min);
        let xm = x[b.start];
        if hi.is_finite() && lo.is_finite() {
            upper.push((xm, hi));
            lower.push((xm, lo));
        }
    }
    let line = min_max(&x, &mean);
    let truth_line = truth.map(|v| min_max(&x, &v.iter().map(|v| v / scale).collect::<Vec<_>>()));
    let (lo, hi) = bounds(upper.iter().chain(&lower).chain(&line).chain(truth_line.iter().flatten()).map(|p| p.1));
    let (xr, yr) = (x_range(bounds(x.iter().copied())), y_range(lo, hi));
    let mut ch = chart(area, &format!("{} [{unit}]", slot.name), xr.clone(), yr.clone())?;
    time_mesh(&mut ch, &xr, &yr, tu, &format!("{} [{unit}]", slot.name))?;
    if !upper.is_empty() {
        let poly: Vec<(f64, f64)> = upper.iter().copied().chain(lower.iter().rev().copied()).collect();
        ch.draw_series(std::iter::once(Polygon::new(poly, BAND.filled())))?;
    }
    let mut entries = vec![Entry(Swatch::Fill(BAND), "±1 sigma".into(), None)];
    if let Some(tl) = truth_line {
        ch.draw_series(std::iter::once(PathElement::new(tl, DATA.stroke_width(2))))?;
        entries.push(Entry(Swatch::Line(DATA, 2), "truth".into(), Some("simulated".into())));
    }
    ch.draw_series(std::iter::once(PathElement::new(line, FIT.stroke_width(1))))?;
    entries.push(Entry(Swatch::Line(FIT, 1), "estimate".into(), per_bucket(n)));
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_units() {
        let one = Unit::si(crate::base::units::Dim::NONE);
        assert_eq!(display_unit(&one, 5e-6), (1e-6, "ppm".to_string()));
        assert_eq!(display_unit(&one, 0.5), (1.0, "1".to_string()));
        let acc = crate::base::units::Dim([2, -4, 0, 0]);
        let ug = Unit { text: "ug".into(), scale: 9.80665e-6, dim: acc };
        assert_eq!(display_unit(&ug, 3e-5).1, "ug");
        assert_eq!(display_unit(&Unit::si(acc), 3e-5), (1e-6, "1e-6 m/s^2".to_string()));
    }
}
