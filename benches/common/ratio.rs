//! The ratio of two benchmarks' mean times, from the estimates criterion
//! saved in this run (none under `--test`, which runs each once and
//! leaves the saved ones of an earlier run in place).

use std::path::Path;

/// Prints `a / b` of group `group`.
pub fn report(group: &str, a: &str, b: &str) {
    if std::env::args().any(|a| a == "--test") {
        return;
    }
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target"));
    let dir = target.join("criterion").join(group);
    let mean = |f: &str| -> Option<f64> {
        let text = std::fs::read_to_string(dir.join(f).join("new/estimates.json")).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        v["mean"]["point_estimate"].as_f64()
    };
    if let (Some(x), Some(y)) = (mean(a), mean(b)) {
        eprintln!("{group}: {a} / {b} = {:.2} ({} / {})", x / y, show(x), show(y));
    }
}

/// A time in ns as us, ms or s.
fn show(ns: f64) -> String {
    if ns < 1e6 {
        format!("{:.2} us", ns / 1e3)
    } else if ns < 1e9 {
        format!("{:.2} ms", ns / 1e6)
    } else {
        format!("{:.3} s", ns / 1e9)
    }
}

/// The ratio of `a`'s time to `b`'s measured in alternation: `rounds`
/// rounds of `reps_a` calls of `a` then `reps_b` calls of `b`, the median of
/// the per-round ratios printed. On a shared machine whose speed drifts
/// over seconds, criterion's two estimates are taken minutes apart; this
/// ratio is not moved by the drift.
pub fn interleaved(what: &str, a: &mut dyn FnMut(), b: &mut dyn FnMut(), rounds: usize, reps_a: usize, reps_b: usize) {
    if std::env::args().any(|a| a == "--test") {
        return;
    }
    let time = |f: &mut dyn FnMut(), reps: usize| {
        let t = std::time::Instant::now();
        for _ in 0..reps {
            f();
        }
        t.elapsed().as_secs_f64() / reps as f64
    };
    let mut ratios: Vec<f64> = (0..rounds)
        .map(|_| {
            let ta = time(a, reps_a);
            time(b, reps_b) / ta
        })
        .map(|r| 1.0 / r)
        .collect();
    ratios.sort_by(f64::total_cmp);
    let (lo, mid, hi) = (ratios[rounds / 4], ratios[rounds / 2], ratios[3 * rounds / 4]);
    eprintln!("{what}: {mid:.2} in alternation (median of {rounds} rounds; quartiles {lo:.2} to {hi:.2})");
}
