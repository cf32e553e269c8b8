//! `calc design` choosing 200 of 10,000 candidates (issue 14: past 120 s),
//! with the rank-one search and, as the baseline, the search that factors
//! the information again for every candidate it tries
//! (`design_reference`), in the same run.
//!
//! `cargo bench --bench design`. Each search takes seconds, more than
//! criterion's ten samples are worth, so each is timed once, as a plain
//! program. The baseline on 10,000 candidates takes many minutes: by
//! default it runs on the 256 candidates of `models/space_stable_design.cal`
//! and on 1,000 of the grid below, beside the rank-one search on the same;
//! `CALC_BENCH_FULL=1` runs it on the 10,000 too.

use calc::study::design::{Design, design, design_reference};
use std::path::Path;
use std::time::Instant;

/// The paper's model with a grid of `a x a x c` gimbal positions as
/// candidates, in steps of 14.4 deg (25 x 25 x 16 = 10,000).
fn model(a: usize, c: usize) -> calc::lang::model::Model {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let text = std::fs::read_to_string(dir.join("space_stable_design.cal")).expect("the design model");
    let start = text.find("schedule candidates").expect("a candidate schedule");
    let end = start + text[start..].find("\n}\n").expect("its end") + 3;
    let grid = format!(
        "schedule candidates (t1, t2, t3) unit 14.4 deg {{\n  for a in 0..{} {{\n    for b in 0..{} {{\n      for c in -{}..0 {{\n        \"{{a}}.{{b}}.{{c}}\": a b c\n      }}\n    }}\n  }}\n}}\n",
        a - 1,
        a - 1,
        c - 1
    );
    let text = format!("{}{grid}{}", &text[..start], &text[end..]);
    let loaded = calc::lang::loader::load_str("bench_design.cal", &text, &dir);
    loaded.result.unwrap_or_else(|_| panic!("the bench model checks"))
}

fn time(name: &str, f: impl FnOnce() -> Design) -> Design {
    let t = Instant::now();
    let d = f();
    println!("{name:<46} {:>9.3} s   log det {:.6}", t.elapsed().as_secs_f64(), d.log_det);
    d
}

fn compare(m: &calc::lang::model::Model, what: &str, k: usize, baseline: bool) {
    let si = m.stage("coarse").expect("stage coarse");
    let cand = m.schedules.iter().position(|s| s.name == "candidates").expect("candidates");
    let n = m.schedules[cand].rows.len();
    let fast = time(&format!("rank-one search, {k} of {n} ({what})"), || design(m, si, cand, k).expect("designs"));
    if baseline {
        let slow = time(&format!("refactoring search, {k} of {n} ({what})"), || {
            design_reference(m, si, cand, k).expect("designs")
        });
        println!("  same rows: {}", fast.labels == slow.labels);
    }
}

fn main() {
    // `cargo test --benches` runs bench binaries with no arguments and
    // `cargo bench` with `--bench`: only the latter measures.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let full = std::env::var("CALC_BENCH_FULL").is_ok_and(|v| v == "1");
    let paper = {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_design.cal");
        calc::lang::loader::load(&dir).result.unwrap_or_else(|_| panic!("the design model checks"))
    };
    compare(&paper, "the paper's grid", 18, true);
    compare(&model(10, 10), "grid", 200, true);
    compare(&model(25, 16), "grid", 200, full);
}
