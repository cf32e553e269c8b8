//! `calc noise MODEL`: Allan deviations of a still stretch of the model's
//! recordings and the noise terms fitted to them (docs/noise.md).

use super::{DiagFormat, exit};
use calc::Model;
use calc::study::allan::{self, Source};
use std::path::PathBuf;

pub struct NoiseArgs {
    pub file: PathBuf,
    pub recording: Vec<String>,
    pub channel: Vec<String>,
    pub from: Option<String>,
    pub to: Option<String>,
    pub calibration: Option<PathBuf>,
    pub svg: Option<PathBuf>,
    pub format: DiagFormat,
}

/// One `--channel` request: a channel or correction, one component or all.
struct Wanted {
    text: String,
    name: String,
    component: Option<String>,
}

fn parse_wanted(s: &str) -> Result<Wanted, String> {
    let t = s.trim();
    match t.split_once('[') {
        Some((n, rest)) => match rest.strip_suffix(']') {
            Some(c) if !n.is_empty() && !c.is_empty() => {
                Ok(Wanted { text: t.into(), name: n.trim().into(), component: Some(c.trim().into()) })
            }
            _ => Err(format!("--channel `{s}`: expected NAME or NAME[COMPONENT]")),
        },
        None if !t.is_empty() => Ok(Wanted { text: t.into(), name: t.into(), component: None }),
        None => Err("--channel: empty name".into()),
    }
}

pub fn run(a: NoiseArgs) -> i32 {
    // The model, and with a calibration file its parameter values (and the
    // `--set` values it was saved with).
    let (mut sources, model, values) = match &a.calibration {
        Some(cal) => match super::apply::open(cal, Some(&a.file)) {
            Ok((_, s, m, v)) => (s, m, Some(v)),
            Err(c) => return c,
        },
        None => match super::load_or_report(&a.file) {
            Ok((s, m)) => (s, m, None),
            Err(c) => return c,
        },
    };
    let times =
        match super::jacobian::parse_times(&[a.from.clone(), a.to.clone()].into_iter().flatten().collect::<Vec<_>>()) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: --from/--to: {e}");
                return exit::USAGE;
            }
        };
    let mut it = times.into_iter();
    let from = a.from.as_ref().and_then(|_| it.next());
    let to = a.to.as_ref().and_then(|_| it.next());
    if let (Some(f), Some(t)) = (from, to)
        && t <= f
    {
        eprintln!("error: --to ({t} s) must be after --from ({f} s)");
        return exit::USAGE;
    }
    if from.is_some_and(|f| f < 0.0) {
        eprintln!("error: --from must not be negative (it counts from the recording's first sample)");
        return exit::USAGE;
    }
    // The recordings: those named, or every one the model declares.
    let recs = match recordings(&model, &a.recording) {
        Ok(r) => r,
        Err(c) => return c,
    };
    let wanted = match a.channel.iter().map(|s| parse_wanted(s)).collect::<Result<Vec<_>, _>>() {
        Ok(w) => w,
        Err(e) => {
            eprintln!("error: {e}");
            return exit::USAGE;
        }
    };
    let plan = match plan(&model, &recs, &wanted, values.is_some()) {
        Ok(p) => p,
        Err(c) => return c,
    };
    if let Some(svg) = &a.svg {
        let reads = model
            .sources
            .iter()
            .map(|f| f.path.as_path())
            .chain(recs.iter().map(|(_, p)| p.as_path()))
            .chain(a.calibration.as_deref());
        if let Err(c) = super::refuse_overwrite(svg, reads) {
            return c;
        }
        if let Err(e) = super::plot::may_replace(svg) {
            eprintln!("error: {e}");
            return exit::DATA;
        }
    }
    let mut results = Vec::new();
    for ((ri, path), srcs) in recs.iter().zip(&plan) {
        if srcs.is_empty() {
            continue;
        }
        let samples = match calc::engine::recording::load(&model, *ri, path, &mut sources) {
            Ok(s) => s,
            Err(d) => {
                eprint!("{}", d.render(&sources));
                return super::error_code(&d);
            }
        };
        let done = allan::window(&samples, from, to)
            .and_then(|range| allan::analyse_recording(&model, *ri, &samples, range, srcs, values.as_deref()));
        match done {
            Ok(r) => results.push((r, shown(path))),
            Err(d) => {
                let d = calc::Diagnostic {
                    message: format!("recording `{}`: {}", model.recordings[*ri].name, d.message),
                    ..d
                };
                eprint!("{}", d.render(&sources));
                return super::error_code(&d);
            }
        }
    }
    let report = calc::out::noise::NoiseReport::new(&model, &results);
    if let Some(svg) = &a.svg {
        let text = match calc::out::plot::allan(&report) {
            Ok(t) => t,
            Err(d) => {
                eprint!("{}", d.render(&sources));
                return super::error_code(&d);
            }
        };
        if let Err(e) = calc::base::output::write_atomic(svg, text.as_bytes()) {
            eprintln!("error: cannot write `{}`: {e}", svg.display());
            return exit::DATA;
        }
    }
    let text = match a.format {
        DiagFormat::Text => report.render(),
        DiagFormat::Json => serde_json::to_string_pretty(&report).unwrap_or_default() + "\n",
    };
    super::out(&text);
    exit::OK
}

/// `--recording NAME` or `NAME=FILE`, or every recording of the model, with
/// the file each is read from.
fn recordings(model: &Model, items: &[String]) -> Result<Vec<(usize, PathBuf)>, i32> {
    let names: Vec<&str> = model.recordings.iter().map(|r| r.name.as_str()).collect();
    if model.recordings.is_empty() {
        eprintln!("error: the model declares no recording, so there is nothing to analyse");
        return Err(exit::DATA);
    }
    let declared = |i: usize| {
        calc::engine::recording::declared_path(model, i).map_err(|d| {
            eprint!("{}", d.render(&model.sources));
            super::error_code(&d)
        })
    };
    if items.is_empty() {
        return (0..model.recordings.len()).map(|i| Ok((i, declared(i)?))).collect();
    }
    let mut out: Vec<(usize, PathBuf)> = Vec::new();
    for it in items {
        let (name, file) = match it.split_once('=') {
            Some((n, f)) if !f.trim().is_empty() => (n.trim(), Some(PathBuf::from(f.trim()))),
            Some(_) => {
                eprintln!("error: --recording `{it}`: expected NAME or NAME=FILE");
                return Err(exit::USAGE);
            }
            None => (it.trim(), None),
        };
        let Some(i) = model.recordings.iter().position(|r| r.name == name) else {
            let mut msg = format!(
                "error: --recording {name}: the model has no such recording (recordings: {})",
                names.join(", ")
            );
            if let Some(c) = calc::base::suggest::closest(name, names.iter().copied()) {
                msg.push_str(&format!("; did you mean `{c}`?"));
            }
            eprintln!("{msg}");
            return Err(exit::USAGE);
        };
        if out.iter().any(|(j, _)| *j == i) {
            eprintln!("error: --recording {name} is given twice");
            return Err(exit::USAGE);
        }
        let path = match file {
            Some(f) => f,
            None => declared(i)?,
        };
        out.push((i, path));
    }
    Ok(out)
}

/// The series of each recording: the `--channel` requests, each found in
/// the first recording that feeds it (a correction: every channel it
/// reads), or without requests every component of every channel a
/// recording feeds.
fn plan(
    model: &Model,
    recs: &[(usize, PathBuf)],
    wanted: &[Wanted],
    calibrated: bool,
) -> Result<Vec<Vec<Source>>, i32> {
    let mut plan: Vec<Vec<Source>> = vec![Vec::new(); recs.len()];
    if wanted.is_empty() {
        for (k, (ri, _)) in recs.iter().enumerate() {
            for (ch, _) in &model.recordings[*ri].data {
                for component in 0..model.channels[*ch].len() {
                    plan[k].push(Source::Channel { channel: *ch, component });
                }
            }
        }
        return Ok(plan);
    }
    let fed = |ri: usize, ch: usize| model.recordings[ri].data.iter().any(|(c, _)| *c == ch);
    for w in wanted {
        let component = |labels: &[String], what: &str| -> Result<Vec<usize>, i32> {
            match &w.component {
                None => Ok((0..labels.len().max(1)).collect()),
                Some(c) => match labels.iter().position(|l| l == c) {
                    Some(k) => Ok(vec![k]),
                    None => {
                        let have =
                            if labels.is_empty() { "none: it is a scalar".to_string() } else { labels.join(", ") };
                        eprintln!(
                            "error: --channel {}: {what} `{}` has no component `{c}` (components: {have})",
                            w.text, w.name
                        );
                        Err(exit::USAGE)
                    }
                },
            }
        };
        if let Some(ch) = model.channels.iter().position(|c| c.name == w.name) {
            let ks = component(&model.channels[ch].labels, "channel")?;
            let Some(k) = recs.iter().position(|(ri, _)| fed(*ri, ch)) else {
                let names: Vec<&str> = recs.iter().map(|(ri, _)| model.recordings[*ri].name.as_str()).collect();
                eprintln!(
                    "error: --channel {}: no recording analysed here feeds `{}` ({})",
                    w.text,
                    w.name,
                    names.join(", ")
                );
                return Err(exit::USAGE);
            };
            plan[k].extend(ks.into_iter().map(|component| Source::Channel { channel: ch, component }));
        } else if let Some(ci) = model.corrections.iter().position(|c| c.name == w.name) {
            if !calibrated {
                eprintln!(
                    "error: --channel {}: `{}` is a `correct` declaration, whose values need parameters: give --calibration CAL.json",
                    w.text, w.name
                );
                return Err(exit::USAGE);
            }
            let ks = component(&model.corrections[ci].labels, "correction")?;
            let mut reads = Vec::new();
            model.corrections[ci].expr.visit_inputs(model.env(), &mut |i| {
                if let calc::lang::ir::Input::Channel(ch, _) = i
                    && !reads.contains(&ch)
                {
                    reads.push(ch);
                }
            });
            let Some(k) = recs.iter().position(|(ri, _)| reads.iter().all(|ch| fed(*ri, *ch))) else {
                eprintln!(
                    "error: --channel {}: no recording analysed here feeds every channel `correct {}` reads",
                    w.text, w.name
                );
                return Err(exit::USAGE);
            };
            plan[k].extend(ks.into_iter().map(|component| Source::Correction { correction: ci, component }));
        } else {
            let names: Vec<&str> = model
                .channels
                .iter()
                .map(|c| c.name.as_str())
                .chain(model.corrections.iter().map(|c| c.name.as_str()))
                .collect();
            let mut msg = format!(
                "error: --channel {}: the model has no channel or correction `{}` (it has: {})",
                w.text,
                w.name,
                names.join(", ")
            );
            if let Some(c) = calc::base::suggest::closest(&w.name, names.iter().copied()) {
                msg.push_str(&format!("; did you mean `{c}`?"));
            }
            eprintln!("{msg}");
            return Err(exit::USAGE);
        }
    }
    for p in &mut plan {
        let mut seen = Vec::new();
        p.retain(|s| {
            let new = !seen.contains(s);
            seen.push(*s);
            new
        });
    }
    Ok(plan)
}

/// A path as the user would write it from here: `.` and `..` resolved,
/// relative to the current folder when inside it.
fn shown(p: &std::path::Path) -> String {
    let abs = if p.is_absolute() { p.to_path_buf() } else { std::env::current_dir().unwrap_or_default().join(p) };
    let mut out = PathBuf::new();
    for c in abs.components() {
        match c {
            std::path::Component::ParentDir => {
                out.pop();
            }
            std::path::Component::CurDir => {}
            c => out.push(c),
        }
    }
    let cwd = std::env::current_dir().unwrap_or_default();
    out.strip_prefix(&cwd).map(|r| r.to_path_buf()).unwrap_or(out).display().to_string()
}
