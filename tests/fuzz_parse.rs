//! Random and mutated text through parsing and checking: no panic, no
//! hang. The number of cases is CALC_FUZZ_CASES (default 1500 per
//! strategy); a longer local run is reported in the closing note of the
//! language issue.

mod common;
use proptest::prelude::*;
use std::time::{Duration, Instant};

fn cases() -> u32 {
    std::env::var("CALC_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(1500)
}

const TOKENS: &[&str] = &[
    "recording ",
    "intervals ",
    " by label",
    " only ",
    " detect ",
    " take ",
    "set ",
    "mean(",
    " in ",
    "integral(",
    " sigma auto",
    "solve none",
    "correct ",
    "export ",
    "null",
    "vec(",
    "mat(",
    "param ",
    "const ",
    "let ",
    "fn ",
    "measure ",
    "control ",
    "schedule ",
    "stage ",
    "simulate ",
    "observe ",
    "estimate ",
    "fix ",
    "gauge ",
    "solve ",
    "repeat ",
    "until ",
    "adjust ",
    "by ",
    "for ",
    "in ",
    "on ",
    "over ",
    "from ",
    "dwell ",
    "step ",
    "truth ",
    "noise ",
    "seed ",
    "import ",
    "model ",
    "and ",
    "or ",
    "not ",
    "(",
    ")",
    "[",
    "]",
    "{",
    "}",
    ",",
    ":",
    "=",
    "==",
    "<",
    "<=",
    "~",
    "+",
    "-",
    "*",
    "/",
    ".*",
    "./",
    "^",
    ".^",
    "'",
    ".",
    "..",
    "0",
    "1",
    "-1",
    "2.5",
    "1e-3",
    "1e999",
    "m/s^2",
    "deg",
    "arcsec",
    "ug",
    "ppm",
    "s",
    "h",
    "Hz",
    "min",
    "g0",
    "sqrt(Hz)",
    "x",
    "y",
    "z",
    "b",
    "dK",
    "beta",
    "theta0",
    "N",
    "t",
    "t1",
    "g",
    "rz",
    "inv",
    "dot",
    "cross",
    "norm",
    "eye(3)",
    "sigma",
    "\n",
    "#",
    "\"",
    "\"lib/space_stable_ins.cal\"",
    "\u{2014}",
    "é",
    "\t",
];

fn reference_text() -> String {
    std::fs::read_to_string(common::path("models/space_stable_18pos.cal")).unwrap()
        + &std::fs::read_to_string(common::path("models/lib/space_stable_ins.cal")).unwrap()
}

/// The peer models exercise recordings, intervals, aggregates, closed
/// forms, `correct` and `export`.
fn peer_text() -> String {
    ["imucal_ferraris", "imu_tk", "mpu6050_tedaldi"]
        .iter()
        .map(|m| std::fs::read_to_string(common::path(&format!("models/peers/{m}.cal"))).unwrap())
        .collect()
}

fn run(text: &str) {
    let start = Instant::now();
    let loaded = calc::lang::loader::load_str("fuzz.cal", text, &common::path("models"));
    // Rendering must not panic either.
    let _ = calc::base::diagnostic::render_all(loaded.diagnostics(), &loaded.sources);
    for d in loaded.diagnostics() {
        let _ = d.to_json(&loaded.sources);
    }
    assert!(start.elapsed() < Duration::from_secs(5), "took {:?} on {text:?}", start.elapsed());
}

#[derive(Debug, Clone)]
enum Edit {
    Delete(usize, usize),
    Insert(usize, usize),
    Duplicate(usize, usize),
    Swap(usize, usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), 0usize..40).prop_map(|(a, n)| Edit::Delete(a, n)),
        (any::<usize>(), 0usize..TOKENS.len()).prop_map(|(a, t)| Edit::Insert(a, t)),
        (any::<usize>(), 0usize..200).prop_map(|(a, n)| Edit::Duplicate(a, n)),
        (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Edit::Swap(a, b)),
    ]
}

fn apply(text: &str, edits: &[Edit]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for e in edits {
        let n = chars.len().max(1);
        match *e {
            Edit::Delete(a, len) => {
                let a = a % n;
                let b = (a + len).min(chars.len());
                chars.drain(a.min(chars.len())..b);
            }
            Edit::Insert(a, t) => {
                let a = (a % n).min(chars.len());
                let tok: Vec<char> = TOKENS[t].chars().collect();
                chars.splice(a..a, tok);
            }
            Edit::Duplicate(a, len) => {
                let a = (a % n).min(chars.len());
                let b = (a + len).min(chars.len());
                let piece: Vec<char> = chars[a..b].to_vec();
                chars.splice(b..b, piece);
            }
            Edit::Swap(a, b) => {
                if !chars.is_empty() {
                    let (a, b) = (a % chars.len(), b % chars.len());
                    chars.swap(a, b);
                }
            }
        }
    }
    chars.into_iter().collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn random_text_never_panics(text in "[ -~\n\t\u{2014}é]{0,400}") {
        run(&text);
    }

    #[test]
    fn random_tokens_never_panic(toks in prop::collection::vec(0usize..TOKENS.len(), 0..120)) {
        let text: String = toks.iter().map(|t| TOKENS[*t]).collect::<Vec<_>>().join(" ");
        run(&text);
    }

    #[test]
    fn mutated_reference_model_never_panics(edits in prop::collection::vec(edit(), 1..8)) {
        run(&apply(&reference_text(), &edits));
    }

    #[test]
    fn mutated_peer_models_never_panic(edits in prop::collection::vec(edit(), 1..8)) {
        run(&apply(&peer_text(), &edits));
    }
}

#[test]
fn deep_nesting_is_refused_not_overflowed() {
    for open in ["(", "[", "{"] {
        let text = format!("const a = {}1", open.repeat(100_000));
        run(&text);
    }
    let chain = format!("const a = {}1", "1 + ".repeat(50_000));
    run(&chain);
    let negs = format!("const a = {}1", "-".repeat(50_000));
    run(&negs);
    let lets: String = (0..5000).map(|k| format!("let a{k} = a{}\n", k + 1)).collect::<String>() + "let a5000 = 1";
    run(&lets);
}

#[test]
fn right_recursion_is_bounded() {
    run(&format!("const a = {}1", "not ".repeat(50_000)));
    run(&format!("const a = 2{}", " ^ 2".repeat(50_000)));
    run(&format!("const a = 2{}", " .^ -2".repeat(50_000)));
}
