//! `calc fmt`: idempotent, meaning-preserving, never panicking, and the
//! command line around it.
//!
//! Meaning is compared twice, independently of the formatter's own check:
//! the syntax trees before and after with spans removed (every file that
//! parses), and the checked models (`Debug` with spans removed and the
//! source texts left out; every file that checks), or, for a file that
//! parses but does not check, its diagnostics without their positions.
//! The checked model holds every value, unit, expression and name the
//! pipeline reads, so equal models run identically; spans only say where
//! diagnostics point.

mod common;

use calc::base::diagnostic::{Diagnostic, Kind};
use calc::base::source::FileId;
use calc::lang::format::{format, strip_spans};
use calc::lang::loader::{Loaded, load_str};
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn cal_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            cal_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "cal") {
            out.push(p);
        }
    }
}

/// Every model of models/, docs/examples/, tests/models/ and tests/errors/.
fn corpus() -> Vec<PathBuf> {
    let mut files = Vec::new();
    for d in ["models", "docs/examples", "tests/models", "tests/errors"] {
        cal_files(&common::path(d), &mut files);
    }
    assert!(files.len() > 90, "only {} files", files.len());
    files
}

fn tree(text: &str) -> Result<String, Vec<Diagnostic>> {
    let (file, diags) = calc::lang::syntax::parse(FileId(0), text);
    if diags.is_empty() { Ok(strip_spans(&format!("{file:?}"))) } else { Err(diags) }
}

/// What a checked file means: its model, or its diagnostics, positions aside.
fn meaning(loaded: Loaded) -> String {
    match loaded.result {
        Ok(mut m) => {
            m.sources = Default::default();
            strip_spans(&format!("{m:?}"))
        }
        Err(diags) => {
            let words: Vec<String> = diags
                .iter()
                .map(|d| {
                    let labels: Vec<&str> = d.primary.iter().chain(&d.secondary).map(|l| l.message.as_str()).collect();
                    format!("{:?} {} {labels:?} {:?} {:?}", d.kind, d.message, d.notes, d.help)
                })
                .collect();
            format!("errors: {words:#?}")
        }
    }
}

#[test]
fn every_model_formats_idempotently_and_means_the_same() {
    let mut formatted = 0;
    for path in corpus() {
        let name = path.strip_prefix(common::root()).unwrap().display().to_string();
        let text = std::fs::read_to_string(&path).unwrap();
        let Ok(before) = tree(&text) else {
            // Refused with the diagnostics `calc check` gives.
            let refused = format(FileId(0), &text).expect_err(&name);
            assert_eq!(Err(refused), tree(&text), "{name}");
            continue;
        };
        let once = format(FileId(0), &text).unwrap_or_else(|d| panic!("{name}: {d:?}"));
        let twice = format(FileId(0), &once).unwrap_or_else(|d| panic!("{name} formatted: {d:?}"));
        assert_eq!(once, twice, "{name}: formatting is not idempotent");
        assert_eq!(Ok(before), tree(&once), "{name}: the syntax tree changed");
        let dir = path.parent().unwrap();
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        let (a, b) = (meaning(load_str(&file, &text, dir)), meaning(load_str(&file, &once, dir)));
        assert!(a == b, "{name}: the checked model changed:\n{a}\n---\n{b}");
        formatted += 1;
    }
    assert!(formatted > 60, "only {formatted} files parse");
}

/// Every prefix of every model (cut at every line end and every 13th
/// character) and every error file: an answer, never a panic, never an
/// internal error, and what formats, formats to itself again.
#[test]
fn truncated_models_never_panic() {
    for path in corpus() {
        let text = std::fs::read_to_string(&path).unwrap();
        let cuts: Vec<usize> = text
            .char_indices()
            .enumerate()
            .filter(|(k, (_, c))| *c == '\n' || k % 13 == 0)
            .map(|(_, (i, _))| i)
            .chain([text.len()])
            .collect();
        for cut in cuts {
            check_answer(&text[..cut]);
        }
    }
}

fn check_answer(text: &str) {
    match format(FileId(0), text) {
        Ok(out) => {
            let again =
                format(FileId(0), &out).unwrap_or_else(|d| panic!("{text:?} formats to text that does not: {d:?}"));
            assert_eq!(out, again, "not idempotent on {text:?}");
        }
        Err(diags) => {
            assert!(!diags.is_empty());
            assert!(diags.iter().all(|d| d.kind != Kind::Internal), "{text:?}: {diags:?}");
        }
    }
}

const PIECES: &[&str] = &[
    " ", "\n", "\n\n\n", "\t", "# c\n", "(", ")", "[", "]", "{", "}", ",", ":", "=", "-", "^", ".", "..", "'", "1",
    "-1", "x", "m/s^2", " * ", "\"", "\u{2014}", "é", "\r", "\r\n", "\u{FEFF}",
];

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    /// Models with pieces inserted or text deleted: the same as above.
    #[test]
    fn mutated_models_never_panic(
        which in 0usize..8,
        edits in proptest::collection::vec((any::<usize>(), 0usize..PIECES.len() + 8), 1..6),
    ) {
        let files = ["models/space_stable_18pos.cal", "models/lib/space_stable_ins.cal", "models/peers/imucal_ferraris.cal",
            "docs/examples/schedules.cal", "docs/examples/expressions.cal", "models/space_stable_24pos.cal",
            "docs/examples/multistage.cal", "models/peers/imu_tk.cal"];
        let mut chars: Vec<char> = std::fs::read_to_string(common::path(files[which])).unwrap().chars().collect();
        for (at, what) in edits {
            let at = at % (chars.len() + 1);
            match PIECES.get(what) {
                Some(p) => {
                    chars.splice(at..at, p.chars());
                }
                None => {
                    let end = (at + what - PIECES.len() + 1).min(chars.len());
                    chars.drain(at..end);
                }
            }
        }
        check_answer(&chars.into_iter().collect::<String>());
    }
}

/// A scratch folder with one unformatted model, one formatted, and one
/// with a syntax error in a subfolder.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("calc-fmt-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("sub")).unwrap();
    std::fs::write(dir.join("messy.cal"), "const  a=1\nparam b[x,y]=0 show ug\n").unwrap();
    std::fs::write(dir.join("tidy.cal"), "const a = 1\n").unwrap();
    std::fs::write(dir.join("sub/broken.cal"), "const a = \nconst b = 2\n").unwrap();
    std::fs::write(dir.join("sub/notes.txt"), "const  a=1\n").unwrap();
    dir
}

#[test]
fn check_lists_unformatted_files_and_changes_nothing() {
    let dir = scratch("check");
    let s = |p: &str| dir.join(p).display().to_string();
    let o = common::calc(&["fmt", "--check", &s("messy.cal"), &s("tidy.cal")]);
    assert_eq!(o.status.code(), Some(1), "{}", common::stderr(&o));
    assert_eq!(common::stdout(&o), format!("{}\n", s("messy.cal")));
    assert!(common::stderr(&o).contains("1 file is not formatted"), "{}", common::stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.join("messy.cal")).unwrap(), "const  a=1\nparam b[x,y]=0 show ug\n");
    let o = common::calc(&["fmt", "--check", &s("tidy.cal")]);
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(common::stdout(&o), "");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fmt_rewrites_files_in_folders_and_refuses_a_syntax_error() {
    let dir = scratch("write");
    let o = common::calc(&["fmt", &dir.display().to_string()]);
    // The broken file is refused with its diagnostic and left as it was.
    assert_eq!(o.status.code(), Some(1));
    let err = common::stderr(&o);
    assert!(err.contains("error[syntax]") && err.contains("broken.cal:2:1"), "{err}");
    assert!(err.contains("1 error found, not formatted"), "{err}");
    assert_eq!(std::fs::read_to_string(dir.join("sub/broken.cal")).unwrap(), "const a = \nconst b = 2\n");
    // The others are formatted; what is not a .cal file is not touched.
    assert_eq!(std::fs::read_to_string(dir.join("messy.cal")).unwrap(), "const a = 1\nparam b[x, y] = 0 show ug\n");
    assert_eq!(std::fs::read_to_string(dir.join("sub/notes.txt")).unwrap(), "const  a=1\n");
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    let o = common::calc(&["fmt", "--check", &dir.join("messy.cal").display().to_string()]);
    assert_eq!(o.status.code(), Some(0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fmt_dash_formats_standard_input() {
    use std::io::Write;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["fmt", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(b"let  x=[1,2]'\n").unwrap();
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(common::stdout(&o), "let x = [1, 2]'\n");
}
/// The repository's own models are formatted (what `.ci/run` checks too).
#[test]
fn the_models_and_examples_are_formatted() {
    let o = common::calc(&["fmt", "--check", "models", "docs/examples"]);
    assert_eq!(o.status.code(), Some(0), "not formatted:\n{}", common::stdout(&o));
}

/// Found by `mutated_models_never_panic`: a lone carriage return (a line
/// end) right after an opening brace made a blank line that rendering
/// drops but that ended the run of trailing comments being aligned, so a
/// second formatting aligned them again, differently.
#[test]
fn a_blank_line_after_an_opening_brace_does_not_split_comment_alignment() {
    let text = "control h, e : deg\nschedule s (h, e) {  # header comment\n \r a: 90 10   # one\n  b: 1 2 # two\n}\n";
    check_answer(text);
}

/// Found by `mutated_models_never_panic`: in `1 s^- 1` the space after the
/// minus makes `^` a power of the quantity; without it `1 s^-1` is a unit,
/// another syntax tree, and formatting was refused as a bug.
#[test]
fn a_negated_exponent_keeps_its_space() {
    check_answer("const a8 = 1 s^- 1 + 1 Hz\n");
    assert_eq!(format(FileId(0), "const a = 1 s^- 1\n").unwrap(), "const a = 1 s^- 1\n");
}
