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
