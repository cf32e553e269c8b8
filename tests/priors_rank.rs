//! One meaning per number (issue 13 item 3): every bound says whether
//! priors are in it, and where priors fill the rank the reports say how
//! much the data alone determine. `tests/models/priors_fill_rank.cal`: six
//! poses, nine unknowns, three of them with a prior; its comment derives
//! the data-alone rank, 6.

mod common;
use common::{calc, stderr, stdout};

const M: &str = "tests/models/priors_fill_rank.cal";

#[test]
fn run_says_the_data_alone_determine_6_of_9() {
    let o = calc(&["run", M]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("rank 9 of 9 (the data alone determine 6 of 9; priors fill the rest)"), "{text}");
    assert!(text.contains("1-sigma with priors"), "{text}");
    let o = calc(&["run", M, "--format", "json"]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let st = &v["stages"][0];
    assert_eq!((st["rank"].as_u64(), st["data_rank"].as_u64()), (Some(9), Some(6)));
    assert_eq!(st["sigma_with_priors"], true);
    // Six values, six directions the data determine: nothing left to test.
    assert_eq!(st["fit"]["result"], "not_tested");
}

/// `analyze` shows both columns: a[1] moves along a[1] - b[1], which only
/// the prior on b[1] (10 ppm) fixes, so the data alone leave it
/// undetermined and with the prior its bound is at least the prior's
/// 10 ppm (the data fix a[1] + b[1] only); a[5] lies outside the null
/// space, no prior helps it, so its two bounds agree.
#[test]
fn analyze_and_compare_show_data_alone_and_with_priors() {
    let o = calc(&["analyze", M, "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let st = &v["stages"][0];
    assert_eq!((st["rank"].as_u64(), st["rank_with_priors"].as_u64()), (Some(6), Some(9)));
    let p = |n: &str| st["params"].as_array().unwrap().iter().find(|p| p["name"] == n).unwrap().clone();
    assert!(p("a[1]")["crlb"].is_null());
    assert!(p("a[1]")["crlb_with_priors"].as_f64().unwrap() >= 10.0 - 1e-9);
    let (alone, with) = (p("a[5]")["crlb"].as_f64().unwrap(), p("a[5]")["crlb_with_priors"].as_f64().unwrap());
    assert!((alone - with).abs() < 1e-9 * alone, "{alone} vs {with}");
    let o = calc(&["analyze", M]);
    let text = stdout(&o);
    assert!(
        text.contains("rank 6 of 9 from the data alone (9 of 9 with priors: the data alone determine 6 of 9)"),
        "{text}"
    );
    assert!(text.contains("CRLB data alone") && text.contains("with priors"), "{text}");
    let o = calc(&["compare", M, M]);
    let text = stdout(&o);
    assert!(
        text.contains("priors_fill_rank (data alone)") && text.contains("priors_fill_rank (with priors)"),
        "{text}"
    );
    assert!(text.lines().any(|l| l.starts_with("rank") && l.contains("6/9") && l.contains("9/9")), "{text}");
}
