//! The command line: exit codes, output formats, data files and bad data.

mod common;
use common::{calc, stderr, stdout};

/// A scratch file that is removed when dropped.
use common::Scratch;

const REF: &str = "models/space_stable_18pos.cal";

#[test]
fn check_reports_and_exits() {
    let o = calc(&["check", REF, "models/space_stable_24pos.cal"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let bad = Scratch::new("bad.cal", "param b = 0 m/s^2\nparam dK = 0\nlet x = dK + b\n");
    let o = calc(&["check", bad.path()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cannot add"), "{}", stderr(&o));
    let o = calc(&["check", "--format", "json", bad.path()]);
    assert_eq!(o.status.code(), Some(1));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let d = &v["files"][0]["diagnostics"][0];
    assert_eq!(d["kind"], "unit");
    assert_eq!(d["primary"]["line"], 3);
    assert_eq!(d["primary"]["column"], 9);
}

#[test]
fn run_json_follows_the_schema() {
    let o = calc(&["run", REF, "--stage", "fine", "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["model"].as_str().unwrap().contains("Wu et al."));
    let stages = v["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 2);
    for s in stages {
        for key in ["name", "solver", "status", "iterations", "rank", "residual_rms", "params", "unobservable"] {
            assert!(s.get(key).is_some(), "stage lacks `{key}`");
        }
        assert_eq!(s["status"], "converged");
        for p in s["params"].as_array().unwrap() {
            for key in ["name", "value", "sigma", "unit", "value_si", "sigma_si", "truth_si"] {
                assert!(p.get(key).is_some(), "param lacks `{key}`: {p}");
            }
        }
    }
    assert_eq!(stages[0]["params"][3]["name"], "b[x]");
    assert_eq!(stages[0]["params"][3]["unit"], "ug");
}

#[test]
fn run_table_prints_every_stage() {
    let o = calc(&["run", REF]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    for s in ["stage coarse (lsq)", "stage fine (lsq)", "stage harmonics (kalman)", "error/sigma", "arcsec"] {
        assert!(out.contains(s), "missing `{s}` in\n{out}");
    }
}

#[test]
fn simulate_then_run_data_matches_the_built_in_run() {
    let o = calc(&["simulate", REF, "--stage", "coarse"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let csv = stdout(&o);
    assert!(csv.starts_with("pass,label,t1 (rad),t2 (rad),t3 (rad),N[x] (m/s^2)"), "{}", &csv[..80]);
    let f = Scratch::new("coarse.csv", &csv);
    let a = calc(&["run", REF, "--stage", "coarse", "--format", "json"]);
    let b = calc(&["run", REF, "--stage", "coarse", "--format", "json", "--data", &format!("coarse={}", f.path())]);
    assert_eq!(b.status.code(), Some(0), "{}", stderr(&b));
    let va: serde_json::Value = serde_json::from_str(&stdout(&a)).unwrap();
    let vb: serde_json::Value = serde_json::from_str(&stdout(&b)).unwrap();
    for (pa, pb) in
        va["stages"][0]["params"].as_array().unwrap().iter().zip(vb["stages"][0]["params"].as_array().unwrap())
    {
        assert_eq!(pa["value_si"], pb["value_si"]);
        assert_eq!(pa["sigma_si"], pb["sigma_si"]);
        // Data from a file have no truth.
        assert!(pb.get("truth_si").is_none());
    }
}

/// A dimensionless control and a channel without noise (weighted by the
/// observation's `sigma`): what `calc simulate` writes reads back.
const NOISELESS: &str = "control k : 1
param r = 0
measure T : 1 = r + k
schedule ks (k) dwell 1 s {
  a: 1
  b: 2
  c: 3
}
stage S on ks {
  observe T sigma 0.1
  estimate r
  solve lsq
}
simulate { truth r = 0.5 }
";

#[test]
fn simulate_then_run_round_trips_dimensionless_and_noiseless_channels() {
    let model = Scratch::new("noiseless.cal", NOISELESS);
    let o = calc(&["simulate", model.path(), "--stage", "S"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let csv = stdout(&o);
    // Dimensionless columns are written `(1)`, as declared; `T` has no
    // noise, so no standard deviation and no `sigma T` column.
    assert!(csv.starts_with("label,k (1),T (1)\n"), "{csv}");
    assert!(!csv.contains("NaN"), "{csv}");
    let data = Scratch::new("noiseless.csv", &csv);
    let o = calc(&["run", model.path(), "--format", "json", "--data", &format!("S={}", data.path())]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let p = &v["stages"][0]["params"][0];
    // Noise-free data at the truth: T - k = r = 0.5 in every row, and three
    // values of sigma 0.1 give 0.1 / sqrt(3).
    assert!((p["value_si"].as_f64().unwrap() - 0.5).abs() < 1e-12, "{p}");
    assert!((p["sigma_si"].as_f64().unwrap() - 0.1 / 3f64.sqrt()).abs() < 1e-12, "{p}");
    // A `(1)` header is read as dimensionless, also when written by hand.
    let hand = Scratch::new("noiseless_hand.csv", "label, k (1), T (1)\na, 1, 1.5\nb, 2, 2.5\n");
    let o = calc(&["run", model.path(), "--format", "json", "--data", &format!("S={}", hand.path())]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn every_command_gives_data_that_cannot_be_weighted_exit_code_2() {
    // No noise on `T` and no `sigma` on the observation.
    let model = Scratch::new("unweighted.cal", &NOISELESS.replace("observe T sigma 0.1", "observe T"));
    let m = model.path();
    let cases: [&[&str]; 5] = [
        &["run", m],
        &["simulate", m, "--stage", "S"],
        &["analyze", m],
        &["compare", m, m],
        &["mc", m, "--trials", "2"],
    ];
    for args in cases {
        let o = calc(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains("has no noise to weight it by"), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn mc_exit_codes_follow_the_error_class() {
    let model = Scratch::new("mc_codes.cal", NOISELESS);
    // `--trials 0` is a bad command line, whatever the model.
    let o = calc(&["mc", model.path(), "--trials", "0"]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("--trials must be at least 1"), "{}", stderr(&o));
    // A model error (a missing file) is 1, an unknown stage 2.
    assert_eq!(calc(&["mc", "no/such/model.cal", "--trials", "2"]).status.code(), Some(1));
    assert_eq!(calc(&["mc", model.path(), "--trials", "2", "--stage", "T"]).status.code(), Some(2));
    // A noise-free run that does not converge is a stage that did not converge.
    let o = calc(&["mc", "tests/models/rank_deficient.cal", "--trials", "2"]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(stderr(&o).contains("does not converge"), "{}", stderr(&o));
    assert_eq!(calc(&["mc", model.path(), "--trials", "2"]).status.code(), Some(0));
}

#[test]
fn samples_kept_counts_only_the_channels_the_stage_reads() {
    // `B` samples at 1 kHz but the stage reads only `A`, at 10 Hz.
    let model = Scratch::new(
        "kept.cal",
        "control k : 1
param r = 0
measure A : 1 = r + k noise 0.1 at 10 Hz
measure B : 1 = k noise 0.1 at 1 kHz
schedule ks (k) dwell 2 s {
  a: 1
  b: 2
}
stage S on ks {
  observe A
  estimate r
  solve lsq
  simulate { samples kept }
}
stage T on ks {
  observe B
  estimate r
  solve lsq
  simulate { samples kept }
}
",
    );
    let rows = |stage: &str| {
        let o = calc(&["simulate", model.path(), "--stage", stage]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        stdout(&o).lines().skip(1).map(|l| l.split(',').next().unwrap_or("").to_string()).collect::<Vec<_>>()
    };
    // 10 Hz for a 2 s dwell: 20 samples per position, 2 positions.
    let s = rows("S");
    assert_eq!(s.len(), 40);
    assert_eq!((s[0].as_str(), s[19].as_str(), s[20].as_str()), ("a#1", "a#20", "b#1"));
    // 1 kHz for 2 s: 2000 per position.
    assert_eq!(rows("T").len(), 4000);
}

#[test]
fn a_stage_reading_only_noiseless_channels_needs_no_dwell_time() {
    // `B` has noise, but the stage reads only the noise-free `A`.
    let model = Scratch::new(
        "nodwell.cal",
        "control k : 1
param r = 0
measure A : 1 = r + k
measure B : 1 = k noise 0.1 at 10 Hz
schedule ks (k) {
  a: 1
  b: 2
}
stage S on ks {
  observe A sigma 0.1
  estimate r
  solve lsq
}
",
    );
    let o = calc(&["simulate", model.path(), "--stage", "S"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(stdout(&o), "label,k (1),A (1)\na,1.0,1.0\nb,2.0,2.0\n");
}

#[test]
fn design_prints_a_schedule_that_pastes_and_says_its_units() {
    let model_text = "control k : 1
control a : rad
control d : mm
param r = 0
param s = 0
measure T : 1 = r * k + s * cos(a) + d / (1 m) noise 0.1 at 1 Hz
schedule cands (k, a, d) dwell 1 s {
  p: 1 0 0
  q: 2 1.5707963267948966 2
  u: 3 3.141592653589793 4
}
stage S on cands {
  observe T
  estimate r, s
  solve lsq
}
";
    let model = Scratch::new("design.cal", model_text);
    let o = calc(&["design", model.path(), "--stage", "S", "--candidates", "cands", "--choose", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.contains("# Values: k dimensionless, as declared; a in deg (declared in rad); d in mm, as declared.\n"),
        "{out}"
    );
    // Candidate `u`: k = 3, a = pi rad = 180 deg, d = 4 mm.
    assert!(out.contains("\"u\": (3) (180 deg) (4 mm)"), "{out}");
    // The schedule, pasted into the model, checks.
    let schedule: String = out.split_inclusive('\n').take_while(|l| !l.trim().is_empty()).collect();
    let pasted = Scratch::new("design_pasted.cal", &format!("{model_text}{schedule}"));
    let o = calc(&["check", pasted.path()]);
    assert_eq!(o.status.code(), Some(0), "{}\n{schedule}", stderr(&o));
}

#[test]
fn compare_finds_the_worst_determined_parameter_per_unit() {
    // One-hot rows and sigma 1e-6: each bound is 1e-6 / |cell| (the
    // whitened Jacobian is diagonal). `c` is the worst in SI (1e-5 against
    // 1e-6) but the smallest number (0.001 percent against 1 ppm), so the
    // bounds must not be compared across units.
    let model = |v: &str| {
        format!(
            "control u, v, w : 1
param a = 0 show ppm
param b = 0 show ppm
param c = 0 show percent
measure y : 1 = a * u + b * v + c * w
schedule s (u, v, w) {{
  1: 1 0 0
  2: 0 {v} 0
  3: 0 0 0.1
}}
stage fit on s {{
  observe y sigma 1e-6
  estimate a, b, c
  solve lsq
}}
"
        )
    };
    let f1 = Scratch::new("cmp_one.cal", &model("2"));
    let f2 = Scratch::new("cmp_two.cal", &model("0.5"));
    let o = calc(&["compare", f1.path(), f2.path()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let rows: Vec<Vec<String>> =
        stdout(&o).lines().map(|l| l.split_whitespace().map(str::to_string).collect()).collect();
    let row = |name: &str| rows.iter().find(|r| r[0] == name).unwrap_or_else(|| panic!("no row {name}")).clone();
    // b: 1e-6 / 2 = 0.5 ppm, 1e-6 / 0.5 = 2 ppm; c: 1e-6 / 0.1 = 0.001 percent.
    assert_eq!(row("b")[2..], ["0.5", "2"]);
    assert_eq!(row("c")[2..], ["0.001", "0.001"]);
    let worst: Vec<&Vec<String>> =
        rows.iter().filter(|r| r.starts_with(&["worst".into(), "determined".into()])).collect();
    assert_eq!(worst.len(), 2, "{}", stdout(&o));
    assert_eq!(worst[0][2..], ["ppm", "a", "b"]);
    assert_eq!(worst[1][2..], ["percent", "c", "c"]);
}

fn bad_data(csv: &str, expect: &str) {
    let f = Scratch::new(&format!("bad{}.csv", csv.len()), csv);
    let o = calc(&["run", REF, "--stage", "coarse", "--data", &format!("coarse={}", f.path())]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains(expect), "expected `{expect}` in\n{}", stderr(&o));
}

const HEADER: &str = "label,N[x] (m/s^2),N[y] (m/s^2),N[z] (m/s^2)\n";

#[test]
fn bad_data_is_refused_with_exit_code_2() {
    let good_rows: String = (1..=18).map(|k| format!("{k},0.1,0.2,-9.8\n")).collect();
    bad_data(&format!("{HEADER}1,NaN,0,0\n{good_rows}"), "`NaN` is not a measurement");
    bad_data(&format!("{HEADER}1,inf,0,0\n{good_rows}"), "`inf` is not a measurement");
    bad_data("label,N[x] (m/s^2),N[y] (m/s^2)\n1,0,0\n", "missing column `N[z]`");
    bad_data(&format!("{HEADER}1,0.1,0.2,-9.8\n2,0.1,0.2,-9.8\n"), "too few rows");
    bad_data(
        &format!("label,N[x] (deg),N[y] (m/s^2),N[z] (m/s^2)\n{good_rows}"),
        "declared in deg but must be in m/s^2",
    );
    bad_data(&format!("{HEADER}99,0.1,0.2,-9.8\n{good_rows}"), "has no row `99`");
    bad_data(&format!("{HEADER}1,abc,0,0\n{good_rows}"), "`abc` is not a number");
    // A column given twice (issue 14: it ran, the later column winning,
    // b[x] came out 4e-27 ug against a truth of 300).
    let dup: String = (1..=18).map(|k| format!("{k},0.1,0.2,-9.8,0\n")).collect();
    bad_data(&format!("label,N[x] (m/s^2),N[y] (m/s^2),N[z] (m/s^2),N[x] (ug)\n{dup}"), "column `N[x]` is given twice");
    let dup_label: String = (1..=18).map(|k| format!("{k},0.1,0.2,-9.8,{k}\n")).collect();
    bad_data(
        &format!("label,N[x] (m/s^2),N[y] (m/s^2),N[z] (m/s^2),label\n{dup_label}"),
        "column `label` is given twice",
    );
    // A pass number is not an allocation size (1e15 aborted on a 6 GB
    // allocation); the reference coarse stage repeats at most 3 times.
    let far: String = (1..=18).map(|k| format!("1000000000000000,{k},0.1,0.2,-9.8\n")).collect();
    bad_data(&format!("pass,{HEADER}{far}"), "pass 1e15 is beyond the 3 pass(es) of stage `coarse`");
    // The location of the bad cell is shown.
    let f = Scratch::new("loc.csv", &format!("{HEADER}1,NaN,0,0\n"));
    let o = calc(&["run", REF, "--stage", "coarse", "--data", &format!("coarse={}", f.path())]);
    assert!(stderr(&o).contains("loc.csv:2:3"), "{}", stderr(&o));
}

#[test]
fn unknown_stage_is_a_data_error() {
    let o = calc(&["run", REF, "--stage", "corase"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("did you mean `coarse`?"), "{}", stderr(&o));
    let o = calc(&["run", REF, "--data", "nosuch=x.csv"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn a_stage_that_cannot_converge_exits_3_and_names_the_combination() {
    let o = calc(&["run", "tests/models/rank_deficient.cal"]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("rank_deficient"), "{out}");
    assert!(out.contains("a - c"), "{out}");
}

#[test]
fn set_overrides_a_constant() {
    let a = calc(&["run", REF, "--stage", "fine", "--format", "json", "--set", "fine_dwell=40 min"]);
    assert_eq!(a.status.code(), Some(0), "{}", stderr(&a));
    let v: serde_json::Value = serde_json::from_str(&stdout(&a)).unwrap();
    // Four times the dwell halves the fine stage's bias sigma (first
    // principles: 1/sqrt(n); the coarse stage's sigmas carry its considered
    // K2 as well).
    let b = calc(&["run", REF, "--stage", "fine", "--format", "json"]);
    let w: serde_json::Value = serde_json::from_str(&stdout(&b)).unwrap();
    let s80 = v["stages"][1]["params"][3]["sigma_si"].as_f64().unwrap();
    let s20 = w["stages"][1]["params"][3]["sigma_si"].as_f64().unwrap();
    assert!((s20 / s80 - 2.0).abs() < 1e-6, "{s20} {s80}");
    let bad = calc(&["run", REF, "--set", "coarse_dwel=80 s"]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(stderr(&bad).contains("did you mean `coarse_dwell`?"), "{}", stderr(&bad));
    let bad = calc(&["run", REF, "--set", "coarse_dwell=80 m"]);
    assert_eq!(bad.status.code(), Some(1));
    // The declared unit, said once.
    assert!(
        stderr(&bad).contains("`--set coarse_dwell` must be a scalar in s, like its declaration"),
        "{}",
        stderr(&bad)
    );
    // A value in another unit gets no unit to copy; a bare number gets the
    // declaration's (`const coarse_dwell = 20 s`, `const span = 48 h`).
    assert!(!stderr(&bad).contains("give the unit"), "{}", stderr(&bad));
    for (set, help) in [
        ("coarse_dwell=80", "--set \"coarse_dwell=80 s\""),
        ("span=24", "--set \"span=24 h\""),
        ("g=9.8", "--set \"g=9.8 m/s^2\""),
    ] {
        let bad = calc(&["run", REF, "--set", set]);
        assert_eq!(bad.status.code(), Some(1), "{set}");
        assert!(stderr(&bad).contains(&format!("help: give the unit, such as `{help}`")), "{}", stderr(&bad));
    }
}

#[test]
fn usage_errors_exit_64() {
    assert_eq!(calc(&["run"]).status.code(), Some(64));
    assert_eq!(calc(&["frobnicate"]).status.code(), Some(64));
    assert_eq!(calc(&["--help"]).status.code(), Some(0));
}

#[test]
fn plot_writes_svgs_and_never_clobbers_a_foreign_file() {
    let dir = std::env::temp_dir().join(format!("calc-plot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let o = calc(&["plot", REF, "--stage", "coarse", "--out", out]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let svg = std::fs::read_to_string(dir.join("coarse_residuals.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    // One panel per component of the observation (N[x], N[y], N[z]), 18
    // positions each.
    for c in ["N[x]", "N[y]", "N[z]"] {
        assert!(svg.contains(c), "no panel for {c}");
    }
    // A second run replaces its own file.
    let o = calc(&["plot", REF, "--stage", "coarse", "--out", out]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // A file calc did not write is left alone, and the run fails.
    std::fs::write(dir.join("coarse_residuals.svg"), "mine").unwrap();
    let o = calc(&["plot", REF, "--stage", "coarse", "--out", out]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not overwriting"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.join("coarse_residuals.svg")).unwrap(), "mine");
    // No temporary file is left behind.
    let names: Vec<String> =
        std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["coarse_residuals.svg"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Command-line values that used to pass silently (issue 14): two values
/// for one constant (the first won), and times that are not finite
/// (`calc jacobian` printed NaN and -inf with exit 0).
#[test]
fn ambiguous_or_non_finite_flags_are_refused() {
    let o = calc(&["run", REF, "--set", "coarse_dwell=30 s", "--set", "coarse_dwell=60 s"]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("--set coarse_dwell is given twice"), "{}", stderr(&o));
    for t in ["nan", "inf", "1e400", "-inf h"] {
        let o = calc(&["jacobian", REF, "--stage", "harmonics", &format!("--times={t}")]);
        assert_eq!(o.status.code(), Some(64), "--times={t}: {}", stderr(&o));
        assert!(stderr(&o).contains("bad time"), "{}", stderr(&o));
    }
}

/// Too few rows for the unknowns: the table says in words how many
/// combinations the design leaves undetermined (3 rows of one residual
/// each determine at most 3 of 4 unknowns: first principles), and the JSON
/// gives the design's rank beside the candidates'.
#[test]
fn design_says_when_its_rows_leave_unknowns_undetermined() {
    let model_text = "control k : 1
param r[a, b, c, d] = 0
measure T : 1 = r[a] + r[b] * k + r[c] * k^2 + r[d] * k^3 noise 0.1 at 1 Hz
schedule cands (k) dwell 1 s {
  p: 1
  q: 2
  u: 3
  v: 4
  w: 5
}
stage S on cands {
  observe T
  estimate r
  solve lsq
}
";
    let model = Scratch::new("design_short.cal", model_text);
    let o = calc(&["design", model.path(), "--stage", "S", "--candidates", "cands", "--choose", "3"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("rank 3 of 4: these 3 rows leave 1 combination(s) of the unknowns undetermined"), "{out}");
    let o =
        calc(&["design", model.path(), "--stage", "S", "--candidates", "cands", "--choose", "3", "--format", "json"]);
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!((j["rank"].as_u64(), j["design_rank"].as_u64()), (Some(4), Some(3)), "{j}");
    // Four rows determine the cubic: nothing to say.
    let o = calc(&["design", model.path(), "--stage", "S", "--candidates", "cands", "--choose", "4"]);
    assert!(!stdout(&o).contains("undetermined"), "{}", stdout(&o));
}
