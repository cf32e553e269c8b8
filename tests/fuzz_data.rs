//! Mutated data inputs through their readers, as `tests/fuzz_parse.rs`
//! does for models: data files, recordings (plain and gzip), interval
//! files, calibration files and command lines, each mutated from a real
//! file (`tests/data/`, `calc simulate` and `calc run --save` output). No
//! panic, no abort; a refused input is one error that says where. The
//! number of cases is CALC_FUZZ_CASES (default 256 per target); the long
//! runs under a memory limit are in the closing note of issue 14.

mod common;
use calc::base::source::Sources;
use proptest::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn cases() -> u32 {
    std::env::var("CALC_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(256)
}

fn config() -> ProptestConfig {
    ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() }
}

/// Text that readers trip on: non-numbers, overflow, separators, line
/// ends, a BOM, quotes, huge and signed numbers, control characters.
const SPLICE: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "1e400",
    "-1e400",
    "1e306",
    "5e-324",
    ",",
    ",,",
    ";",
    "\t",
    " ",
    "\r",
    "\n",
    "\r\n",
    "\n\n",
    "\u{feff}",
    "\"",
    "\"a,b\"",
    "#",
    "-",
    "+",
    ".",
    "e",
    "0x10",
    "99999999999999999999999",
    "-0",
    "label",
    "t",
    "\u{0}",
    "é",
    "∞",
    "pass",
    "1,2,3,4,5,6,7,8,9,10,11,12",
];

/// One mutation of `base`: splice a token, delete or duplicate a span,
/// truncate, or swap two lines.
#[derive(Debug, Clone)]
enum Mutation {
    Splice(usize, usize),
    Delete(usize, usize),
    Duplicate(usize, usize),
    Truncate(usize),
    SwapLines(usize, usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0..SPLICE.len()).prop_map(|(a, t)| Mutation::Splice(a, t)),
        (any::<usize>(), 1usize..64).prop_map(|(a, n)| Mutation::Delete(a, n)),
        (any::<usize>(), 1usize..256).prop_map(|(a, n)| Mutation::Duplicate(a, n)),
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Mutation::SwapLines(a, b)),
    ]
}

/// The nearest char boundary at or below `i`.
fn floor(s: &str, i: usize) -> usize {
    let mut i = i.min(s.len());
    while !s.is_char_boundary(i) {
        i -= 1;
    }
    i
}

fn apply(base: &str, muts: &[Mutation]) -> String {
    let mut s = base.to_string();
    for m in muts {
        let n = s.len().max(1);
        match *m {
            Mutation::Splice(a, t) => {
                let a = floor(&s, a % n);
                s.insert_str(a, SPLICE[t]);
            }
            Mutation::Delete(a, len) => {
                let a = floor(&s, a % n);
                let b = floor(&s, a + len);
                s.replace_range(a..b, "");
            }
            Mutation::Duplicate(a, len) => {
                let a = floor(&s, a % n);
                let b = floor(&s, a + len);
                let part = s[a..b].to_string();
                s.insert_str(b, &part);
            }
            Mutation::Truncate(a) => {
                let a = floor(&s, a % n);
                s.truncate(a);
            }
            Mutation::SwapLines(a, b) => {
                let mut lines: Vec<&str> = s.split('\n').collect();
                let k = lines.len();
                lines.swap(a % k, b % k);
                s = lines.join("\n");
            }
        }
    }
    s
}

fn mutations() -> impl Strategy<Value = Vec<Mutation>> {
    prop::collection::vec(mutation(), 1..6)
}

/// A folder of this test process for one target's files.
fn folder(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("calc-fuzz-data-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A refused input's diagnostic renders, says something, and a data
/// error says where: at a line of the file, or at the model's
/// declaration of it (a column the header lacks).
fn located(d: &calc::Diagnostic, sources: &Sources, file: &str) {
    let text = d.render(sources);
    assert!(!d.message.trim().is_empty(), "an empty message");
    if d.kind == calc::base::diagnostic::Kind::Data {
        assert!(d.primary.is_some() || text.contains(file), "a data error that does not say where:\n{text}");
    }
}

// ---------------------------------------------------------------------------
// Data files: `calc simulate` output of the 9-position coarse stage.

fn nine() -> &'static calc::Model {
    static M: OnceLock<calc::Model> = OnceLock::new();
    M.get_or_init(|| common::model("models/space_stable_9pos.cal"))
}

fn simulated() -> &'static str {
    static S: OnceLock<String> = OnceLock::new();
    S.get_or_init(|| {
        let o = common::calc(&["simulate", "models/space_stable_9pos.cal", "--stage", "coarse"]);
        assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
        common::stdout(&o)
    })
}

proptest! {
    #![proptest_config(config())]
    #[test]
    fn mutated_data_files_are_read_or_refused_with_a_location(muts in mutations()) {
        let m = nine();
        let text = apply(simulated(), &muts);
        let mut sources = Sources::new();
        let id = sources.add("d.csv", "d.csv", &text);
        let si = m.stage("coarse").unwrap();
        match calc::engine::datafile::parse_csv(m, si, &mut sources, id, &text, &mut Vec::new()) {
            Ok(tables) => prop_assert!(!tables.is_empty()),
            Err(ds) => {
                prop_assert!(!ds.is_empty());
                for d in &ds {
                    located(d, &sources, "d.csv");
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Recordings and interval files: the MPU-6050 log, cut to its first 600
// lines, with the authors' interval file.

const RECORDINGS: &str = "model \"fuzz recordings\"
measure acc[x, y, z] : 1
measure gyro[x, y, z] : 1
recording plain \"rec.csv\" {
  skip 4
  rate 100 Hz
  data acc = ax, ay, az
  data gyro = gx, gy, gz
}
recording zipped \"rec.csv.gz\" {
  skip 4
  rate 100 Hz
  data acc = ax, ay, az
  data gyro = gx, gy, gz
}
intervals poses in plain from \"iv.csv\"
";

fn mpu_head() -> &'static str {
    static S: OnceLock<String> = OnceLock::new();
    S.get_or_init(|| {
        let t =
            std::fs::read_to_string(common::path("tests/data/mpu6050_tedaldi/example_data_calibration.csv")).unwrap();
        t.lines().take(600).collect::<Vec<_>>().join("\n") + "\n"
    })
}

struct Recordings {
    dir: PathBuf,
    model: calc::Model,
}

fn recordings() -> &'static Recordings {
    static R: OnceLock<Recordings> = OnceLock::new();
    R.get_or_init(|| {
        let dir = folder("recordings");
        std::fs::write(dir.join("m.cal"), RECORDINGS).unwrap();
        let model = calc::load(dir.join("m.cal")).unwrap_or_else(|e| panic!("{e}"));
        Recordings { dir, model }
    })
}

fn gzip(text: &str) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(text.as_bytes()).unwrap();
    e.finish().unwrap()
}

fn load_recording(r: &Recordings, index: usize, path: &Path) {
    let mut sources = Sources::new();
    if let Err(d) = calc::engine::recording::load(&r.model, index, path, &mut sources) {
        let name = path.file_name().unwrap().to_str().unwrap();
        located(&d, &sources, name);
    }
}

proptest! {
    #![proptest_config(config())]
    #[test]
    fn mutated_recordings_are_read_or_refused_with_a_location(muts in mutations(), zipped in any::<bool>()) {
        let r = recordings();
        let text = apply(mpu_head(), &muts);
        // Each case has its own file: proptest may run cases of one test
        // on one thread only, but the targets run in parallel.
        if zipped {
            let p = r.dir.join("rec.csv.gz");
            std::fs::write(&p, gzip(&text)).unwrap();
            load_recording(r, 1, &p);
        } else {
            let p = r.dir.join("rec.csv");
            std::fs::write(&p, &text).unwrap();
            load_recording(r, 0, &p);
        }
    }

    #[test]
    fn mutated_gzip_bytes_are_refused_not_trusted(cut in any::<usize>(), flip in any::<(usize, u8)>()) {
        let r = recordings();
        let mut bytes = gzip(mpu_head());
        let n = bytes.len();
        let (at, x) = flip;
        bytes[at % n] ^= x | 1;
        bytes.truncate(1 + cut % n);
        let p = r.dir.join("bytes.csv.gz");
        std::fs::write(&p, &bytes).unwrap();
        load_recording(r, 1, &p);
    }
}

fn intervals_base() -> &'static str {
    static S: OnceLock<String> = OnceLock::new();
    S.get_or_init(|| {
        std::fs::read_to_string(common::path("tests/data/mpu6050_tedaldi/expected_static_intervals.csv")).unwrap()
    })
}

proptest! {
    #![proptest_config(config())]
    #[test]
    fn mutated_interval_files_are_read_or_refused_with_a_location(muts in mutations()) {
        // A separate folder: the recording target rewrites rec.csv.
        static SETUP: OnceLock<(PathBuf, calc::Model, calc::engine::recording::Samples)> = OnceLock::new();
        let (dir, model, samples) = SETUP.get_or_init(|| {
            let dir = folder("intervals");
            std::fs::write(dir.join("m.cal"), RECORDINGS).unwrap();
            std::fs::write(dir.join("rec.csv"), mpu_head()).unwrap();
            let model = calc::load(dir.join("m.cal")).unwrap_or_else(|e| panic!("{e}"));
            let samples = calc::engine::recording::load(&model, 0, &dir.join("rec.csv"), &mut Sources::new())
                .unwrap_or_else(|d| panic!("{}", d.message));
            (dir, model, samples)
        });
        // The first 600 lines hold 596 samples: interval indices of the
        // authors' file reach 10,000, so most cases end in a range error.
        let text = apply(intervals_base(), &muts);
        std::fs::write(dir.join("iv.csv"), &text).unwrap();
        let set = model.intervals.iter().position(|i| i.name == "poses").unwrap();
        let mut sources = Sources::new();
        if let Err(d) = calc::engine::recording::candidates(model, set, samples, &mut sources) {
            located(&d, &sources, "iv.csv");
        }
    }
}

// ---------------------------------------------------------------------------
// Calibration files and command lines, through the binary: its exit code
// is one of the documented ones, it never panics, and it ends in bounded
// time.

/// Exit codes of docs/cli.md.
const CODES: &[i32] = &[0, 1, 2, 3, 4, 5, 64];

/// Runs calc with `args` from the crate root, killed after 60 s.
fn bounded(args: &[String]) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(args)
        .current_dir(common::root())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("calc starts");
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            let mut err = String::new();
            use std::io::Read;
            child.stderr.take().unwrap().read_to_string(&mut err).ok();
            return (status.code().unwrap_or(-1), err);
        }
        if start.elapsed() > Duration::from_secs(60) {
            child.kill().ok();
            panic!("calc {args:?} ran past 60 s");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn calibration() -> &'static (PathBuf, String) {
    static C: OnceLock<(PathBuf, String)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = folder("calibration");
        let cal = dir.join("cal.json");
        let o = common::calc(&[
            "run",
            "models/space_stable_9pos.cal",
            "--stage",
            "coarse",
            "--save",
            cal.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
        (dir, std::fs::read_to_string(&cal).unwrap())
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases() / 4, ..config() })]
    #[test]
    fn mutated_calibration_files_give_a_documented_exit(muts in mutations(), export in any::<bool>()) {
        let (dir, base) = calibration();
        let p = dir.join("mutated.json");
        std::fs::write(&p, apply(base, &muts)).unwrap();
        let p = p.to_str().unwrap().to_string();
        let args: Vec<String> = if export {
            vec!["export".into(), p, "--to".into(), "imu_tk".into()]
        } else {
            vec!["apply".into(), p, "tests/data/mpu6050_tedaldi/expected_static_intervals.csv".into()]
        };
        let (code, err) = bounded(&args);
        prop_assert!(CODES.contains(&code), "exit {code}: {err}");
        prop_assert!(!err.contains("panicked"), "{err}");
    }
}

/// Command-line words: commands, flags with and without values, values
/// that are wrong in kind, and files.
const WORDS: &[&str] = &[
    "run",
    "check",
    "simulate",
    "jacobian",
    "analyze",
    "compare",
    "mc",
    "fmt",
    "noise",
    "export",
    "apply",
    "help",
    "--stage",
    "coarse",
    "fine",
    "nosuch",
    "--set",
    "coarse_dwell=80 s",
    "coarse_dwell=80 m",
    "x=",
    "=",
    "--seed",
    "0",
    "-1",
    "18446744073709551616",
    "--trials",
    "1",
    "2",
    "--threads",
    "0",
    "100000",
    "--format",
    "json",
    "table",
    "text",
    "--data",
    "coarse=nosuch.csv",
    "--recording",
    "a=b",
    "--times",
    "nan,1",
    "0,1",
    "--at",
    "truth",
    "initial",
    "--check",
    "--deny-warnings",
    "-",
    "",
    "models/space_stable_9pos.cal",
    "models/space_stable_6pos.cal",
    "tests/errors",
    "nosuch.cal",
    "README.md",
];

proptest! {
    #![proptest_config(ProptestConfig { cases: cases() / 4, ..config() })]
    #[test]
    fn random_command_lines_give_a_documented_exit(words in prop::collection::vec(0..WORDS.len(), 1..7)) {
        let mut args: Vec<String> = words.iter().map(|w| WORDS[*w].to_string()).collect();
        // Nothing the fuzzer names may be written: no `--out` or `--save`
        // among the words, and no `--`, after which `--check` would be a
        // file name; `fmt` without `--check` would rewrite the models.
        if args.iter().any(|a| a == "fmt") && !args.iter().any(|a| a == "--check") {
            args.push("--check".into());
        }
        let (code, err) = bounded(&args);
        prop_assert!(CODES.contains(&code), "calc {args:?}: exit {code}: {err}");
        prop_assert!(!err.contains("panicked"), "calc {args:?}: {err}");
    }
}
