//! The fit verdict (issue 13 item 1): chi2, its degrees of freedom and its
//! probability per stage, `poor_fit` with exit code 4 when the noise model
//! rejects the fit, the unit-slip hints, declared misfits, and how `calc
//! mc` counts poor fits. The cases run on `tests/models/verdict_tilt.cal`
//! (one channel on a tilt table, bias estimated, scale known) with data
//! files made by `calc simulate` and edited here the way a user slips.

mod common;
use common::{calc, stderr, stdout};

const TILT: &str = "tests/models/verdict_tilt.cal";

/// A scratch file that is removed when dropped.
use common::Scratch;

/// The simulated data file of the tilt model, as rows of fields.
fn simulated() -> (Vec<String>, Vec<Vec<String>>) {
    let o = calc(&["simulate", TILT, "--stage", "fit"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stdout(&o);
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    assert_eq!(header, ["label", "a (rad)", "f (m/s^2)", "sigma f (m/s^2)"]);
    (header, lines.map(|l| l.split(',').map(String::from).collect()).collect())
}

fn csv(header: &[String], rows: &[Vec<String>]) -> String {
    let mut s = header.join(",") + "\n";
    for r in rows {
        s += &(r.join(",") + "\n");
    }
    s
}

fn run_json(args: &[&str]) -> (i32, serde_json::Value, String) {
    let mut all = vec!["run", TILT, "--format", "json"];
    all.extend_from_slice(args);
    let o = calc(&all);
    let v = serde_json::from_str(&stdout(&o)).unwrap_or(serde_json::Value::Null);
    (o.status.code().unwrap(), v, stderr(&o))
}

/// The right data: chi2 on 8 values minus 1 unknown = 7 degrees of
/// freedom (first principles), p the chi2 survival function of the
/// reported chi2, the stage converged and exit 0.
#[test]
fn a_fit_the_noise_model_accepts_reports_chi2_dof_and_p() {
    let (code, v, err) = run_json(&[]);
    assert_eq!(code, 0, "{err}");
    let st = &v["stages"][0];
    assert_eq!(st["status"], "converged");
    let fit = &st["fit"];
    assert_eq!(fit["result"], "good");
    assert_eq!(fit["dof"], 7);
    assert_eq!(fit["p_min"], 1e-6);
    let chi2 = fit["chi2"].as_f64().unwrap();
    // The same chi2 as the observation group's.
    assert_eq!(chi2, st["groups"][0]["chi2"].as_f64().unwrap());
    let p = fit["p"].as_f64().unwrap();
    assert!((p - calc::base::special::chi2_sf(chi2, 7)).abs() < 1e-15);
    assert!(p > 1e-3, "{p}");
}

/// Table angles recorded in degrees under a `(rad)` header: the model sees
/// angles 57.3 times too large. The solve (linear in the bias) converges,
/// the noise model rejects it: `poor_fit`, exit 4, and the hint names the
/// control and the unit slip.
#[test]
fn angles_in_degrees_against_a_model_in_rad_are_a_poor_fit_with_the_hint() {
    let (header, mut rows) = simulated();
    for r in &mut rows {
        let rad: f64 = r[1].parse().unwrap();
        r[1] = format!("{}", rad.to_degrees());
    }
    let f = Scratch::new("deg.csv", &csv(&header, &rows));
    let data = format!("fit={}", f.path());
    let (code, v, err) = run_json(&["--data", &data]);
    assert_eq!(code, 4, "{err}");
    let st = &v["stages"][0];
    assert_eq!(st["status"], "poor_fit");
    assert_eq!(st["fit"]["result"], "poor");
    assert!(st["fit"]["p"].as_f64().unwrap() < 1e-6);
    let hint = st["fit"]["hint"].as_str().unwrap();
    assert!(hint.contains("control `a`") && hint.contains("57.3"), "{hint}");
    assert!(hint.contains("degrees given where radians are expected"), "{hint}");
    assert!(err.contains("error: stage `fit` fits poorly"), "{err}");
    assert!(err.contains(hint), "{err}");
    // The table form says the same.
    let o = calc(&["run", TILT, "--data", &data]);
    assert_eq!(o.status.code(), Some(4));
    let text = stdout(&o);
    assert!(text.contains("status poor_fit"), "{text}");
    assert!(text.contains("poor fit: chi2") && text.contains(&format!("hint: {hint}")), "{text}");
}

/// Data in g0 under a header without unit (taken as SI, m/s^2) and no
/// sigma column: the data are the model divided by 9.80665. Poor fit,
/// exit 4, the hint names the channel and g0.
#[test]
fn data_in_g_without_a_header_unit_are_a_poor_fit_with_the_hint() {
    let (_, rows) = simulated();
    let header = vec!["label".to_string(), "a (rad)".into(), "f".into()];
    let rows: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            let si: f64 = r[2].parse().unwrap();
            vec![r[0].clone(), r[1].clone(), format!("{}", si / 9.80665)]
        })
        .collect();
    let f = Scratch::new("g.csv", &csv(&header, &rows));
    let (code, v, err) = run_json(&["--data", &format!("fit={}", f.path())]);
    assert_eq!(code, 4, "{err}");
    let st = &v["stages"][0];
    assert_eq!(st["status"], "poor_fit");
    let hint = st["fit"]["hint"].as_str().unwrap();
    assert!(hint.contains("the data of `f` look like the model divided by 9.807"), "{hint}");
    assert!(hint.contains("g0 given where m/s^2 are expected"), "{hint}");
}

/// A poor fit without a unit slip (a scale error of 1e-5 the stage leaves
/// out: 1e-4 m/s^2 at 1 g0, three times the 3.2e-5 noise of a row, a
/// noise-free chi2 of 44.8 on 7 degrees of freedom) gets no
/// hint but the help; declaring `p_min = 0` accepts the misfit: converged,
/// exit 0, the report saying so.
#[test]
fn an_omitted_term_is_a_poor_fit_until_the_model_accepts_it() {
    let (code, v, err) = run_json(&["--set", "kappa=1e-5"]);
    assert_eq!(code, 4, "{err}");
    assert!(v["stages"][0]["fit"].get("hint").is_none(), "{v}");
    assert!(err.contains("p_min = 0"), "{err}");
    let (code, v, err) = run_json(&["--set", "kappa=1e-5", "--set", "pmin=0"]);
    assert_eq!(code, 0, "{err}");
    let fit = &v["stages"][0]["fit"];
    assert_eq!(v["stages"][0]["status"], "converged");
    assert_eq!(fit["result"], "accepted");
    assert!(fit["p"].as_f64().unwrap() < 1e-6);
    assert!(fit["note"].as_str().unwrap().contains("misfit accepted"), "{fit}");
}

/// `sigma auto` estimates the noise from the residuals it would be tested
/// on: no verdict, the status as the solver left it.
#[test]
fn sigma_auto_is_not_tested() {
    let model = "control u : 1
param a = 0
measure y : 1 = a * u
schedule us (u) dwell 1 s { 1: 1  2: 2  3: 3 }
stage S on us {
  observe y ~ a * u sigma auto
  estimate a
}
simulate { truth a = 2 }
";
    let f = Scratch::new("auto.cal", model);
    let o = calc(&["run", f.path(), "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let fit = &v["stages"][0]["fit"];
    assert_eq!(fit["result"], "not_tested");
    assert!(fit["p"].is_null());
    assert!(fit["note"].as_str().unwrap().contains("sigma auto"));
    let o = calc(&["run", f.path()]);
    assert!(stdout(&o).contains("fit not tested: `sigma auto`"), "{}", stdout(&o));
}

/// `calc mc` counts the trials that stop at a poor fit apart from those
/// that fail to converge. With an omitted scale error of 8e-6 the
/// noise-free chi2 (the noncentrality: (8e-6 g0)^2 times the scatter of
/// sin(a) over the 8 rows, 3.72, over the row variance 1e-9, = 28.7) passes
/// the test, and a share of the noisy trials (chi2 about 28.7 + 7 +- 11)
/// exceeds the 1e-6 quantile of chi2 with 7 degrees of freedom (38.9):
/// some, not all. At 2e-5 the noise-free chi2 is 179: no bound.
#[test]
fn mc_counts_poor_fits() {
    let text =
        std::fs::read_to_string(common::root().join(TILT)).unwrap().replace("const kappa = 0", "const kappa = 8e-6");
    let f = Scratch::new("mc.cal", &text);
    let o = calc(&["mc", f.path(), "--trials", "40", "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let poor = v["poor_fit"].as_u64().unwrap();
    assert!(poor > 0 && poor < 40, "{v}");
    assert_eq!(v["failed"], 0);
    let o = calc(&["mc", f.path(), "--trials", "40"]);
    assert!(stdout(&o).contains(&format!("{poor} stopped at a poor fit")), "{}", stdout(&o));
    // A noise-free run that already fits poorly leaves nothing to compare.
    let bad = text.replace("const kappa = 8e-6", "const kappa = 2e-5");
    let f = Scratch::new("mc_bad.cal", &bad);
    let o = calc(&["mc", f.path(), "--trials", "2"]);
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("the noise-free run fits poorly at stage `fit`"), "{}", stderr(&o));
}
