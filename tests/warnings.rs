//! Plausibility warnings (issue 13 item 2, docs/cli.md "Plausibility
//! warnings"): printed on standard error with a count, listed by `calc run
//! --format json`, and errors (exit code 5) under `--deny-warnings`.

mod common;
use common::{calc, stderr, stdout};
use std::path::PathBuf;

const REF: &str = "models/space_stable_18pos.cal";

/// A scratch folder, removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-warnings-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn write(&self, name: &str, text: &str) -> String {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The reference coarse stage's simulated data file, with every field of
/// the columns `pick` selects passed through `f` (header and value).
fn coarse_csv(pick: impl Fn(&str) -> bool, f: impl Fn(&str, f64) -> (String, f64)) -> String {
    let o = calc(&["simulate", REF, "--stage", "coarse"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stdout(&o);
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let mut out: Vec<String> =
        vec![header.iter().map(|h| if pick(h) { f(h, 0.0).0 } else { h.to_string() }).collect::<Vec<_>>().join(",")];
    for l in lines {
        let cells: Vec<String> = l
            .split(',')
            .zip(&header)
            .map(|(c, h)| if pick(h) { format!("{:?}", f(h, c.parse().unwrap()).1) } else { c.to_string() })
            .collect();
        out.push(cells.join(","));
    }
    out.join("\n") + "\n"
}

fn run_coarse(file: &str, extra: &[&str]) -> std::process::Output {
    let data = format!("coarse={file}");
    let mut args = vec!["run", REF, "--stage", "coarse", "--data", &data];
    args.extend_from_slice(extra);
    calc(&args)
}

fn warnings_in(e: &str) -> usize {
    e.lines().filter(|l| l.starts_with("warning[")).count()
}

#[test]
fn the_reference_model_and_its_own_data_give_no_warning() {
    let o = calc(&["run", REF]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!stderr(&o).contains("warning"), "{}", stderr(&o));
    // Its coarse data read back: every column used, angles in rad within a
    // turn, data at the model's scale (no unit factor).
    let dir = Dir::new("clean");
    let f = dir.write("c.csv", &coarse_csv(|_| false, |h, v| (h.into(), v)));
    let o = run_coarse(&f, &["--deny-warnings"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(warnings_in(&stderr(&o)), 0, "{}", stderr(&o));
}

#[test]
fn columns_the_stage_does_not_read_are_ignored_with_a_warning() {
    let dir = Dir::new("unused");
    let plain = coarse_csv(|_| false, |h, v| (h.into(), v));
    // Two extra columns: a control of the model outside nothing (`junk`,
    // unknown) and a copy of N[x] under a component name no channel has.
    let extra: String = plain
        .lines()
        .enumerate()
        .map(|(i, l)| if i == 0 { format!("{l},junk,N[q] (m/s^2)\n") } else { format!("{l},1,2\n") })
        .collect();
    let f0 = dir.write("plain.csv", &plain);
    let f1 = dir.write("extra.csv", &extra);
    let a = run_coarse(&f0, &["--format", "json"]);
    let b = run_coarse(&f1, &["--format", "json"]);
    assert_eq!(b.status.code(), Some(0), "{}", stderr(&b));
    let e = stderr(&b);
    assert!(e.contains("warning[data]: column `junk` is ignored: it is not a column of stage `coarse`"), "{e}");
    assert!(e.contains("warning[data]: column `N[q]` is ignored"), "{e}");
    assert!(e.contains("did you mean `N[x]`?"), "{e}");
    assert!(e.contains("extra.csv:1:"), "{e}");
    assert!(e.ends_with("2 warnings\n"), "{e}");
    // Ignored means ignored: the same estimates as without the columns.
    let est = |o: &std::process::Output| {
        let v: serde_json::Value = serde_json::from_str(&stdout(o)).unwrap();
        v["stages"][0]["params"].clone()
    };
    assert_eq!(est(&a), est(&b));
    // The JSON lists them, as `calc check --format json` gives diagnostics.
    let v: serde_json::Value = serde_json::from_str(&stdout(&b)).unwrap();
    let w = v["warnings"].as_array().unwrap();
    assert_eq!(w.len(), 2);
    assert_eq!(w[0]["severity"], "warning");
    assert_eq!(w[0]["kind"], "data");
    let none: serde_json::Value = serde_json::from_str(&stdout(&a)).unwrap();
    assert_eq!(none["warnings"].as_array().map(Vec::len), Some(0));
    // Denied: errors, exit code 5, no report.
    let d = run_coarse(&f1, &["--deny-warnings"]);
    assert_eq!(d.status.code(), Some(5), "{}", stderr(&d));
    assert!(stderr(&d).contains("error[data]: column `junk` is ignored"), "{}", stderr(&d));
    assert!(stderr(&d).contains("error: 2 warnings denied (--deny-warnings)"), "{}", stderr(&d));
    assert_eq!(stdout(&d), "");
}

#[test]
fn table_angles_in_degrees_read_as_radians_are_warned_about() {
    // The schedule turns by multiples of 45 deg = pi/4 rad; read as
    // radians, 45 deg is 45 rad > 2 pi = 6.283, one warning per column
    // (t1, t2, t3), and the solve fails too.
    let dir = Dir::new("deg");
    let f = dir.write(
        "deg.csv",
        &coarse_csv(|h| h.starts_with('t'), |h, v| (h.split(' ').next().unwrap().into(), v.to_degrees())),
    );
    let o = run_coarse(&f, &[]);
    let e = stderr(&o);
    assert!(e.contains("warning[data]: angle `t"), "{e}");
    assert!(e.contains("beyond a turn (2 pi)"), "{e}");
    assert!(e.contains("this looks like degrees given as radians? give the unit in the header: `t1 (deg)`"), "{e}");
    assert!(e.contains("3 warnings\n"), "{e}");
    assert_ne!(o.status.code(), Some(0), "{e}");
}

#[test]
fn schedule_cells_and_parameter_values_beyond_a_turn_are_warned_about() {
    let dir = Dir::new("sched");
    // 90 and 180 written without a unit in a schedule of a control in rad:
    // 90 rad > 2 pi = 6.283; `th = 400` is 400 rad, shown in deg. `phi`
    // of 6 rad is within a turn and gives no warning.
    let m = dir.write(
        "m.cal",
        "control t : rad\nparam a = 0\nparam b = 0\nparam th = 400 show deg\nparam phi = 6 show deg\n\
         measure y : ppm = a + b * cos(t) noise 1 ppm at 1 Hz\n\
         schedule pts (t) { 1: 0  2: 1  3: 90  4: 180 }\n\
         stage fit on pts dwell 1 s {\n  observe y\n  estimate a, b\n}\n",
    );
    let o = calc(&["run", &m]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("warning[data]: angle `t` is 90 rad, beyond a turn (2 pi)"), "{e}");
    assert!(e.contains("in row `3` of schedule `pts`"), "{e}");
    assert!(e.contains("warning[data]: angle `th` is 400 rad"), "{e}");
    assert!(!e.contains("`phi`"), "{e}");
    assert!(e.contains("degrees given as radians?"), "{e}");
    assert!(e.ends_with("2 warnings\n"), "{e}");
    for cmd in [&["run", &m, "--deny-warnings"][..], &["simulate", &m, "--stage", "fit", "--deny-warnings"][..]] {
        let o = calc(cmd);
        assert_eq!(o.status.code(), Some(5), "{cmd:?}: {}", stderr(&o));
    }
    let o = calc(&["mc", &m, "--trials", "2", "--deny-warnings"]);
    assert_eq!(o.status.code(), Some(5), "{}", stderr(&o));
}

#[test]
fn data_in_g_against_a_model_in_m_s2_with_free_scale_factors_is_caught() {
    // docs/cli.md, fit verdict: the coarse stage estimates dK, which
    // absorbs data divided by g0 = 9.80665 (dK = 1/9.80665 - 1 = -0.898,
    // -898 000 ppm) and fits well, so the verdict passes it; the data's
    // scale against the model at the start (dK = 0) is 1/9.80665 = 0.102.
    let dir = Dir::new("g");
    let f = dir
        .write("g.csv", &coarse_csv(|h| h.contains("N["), |h, v| (h.split(" (").next().unwrap().into(), v / 9.80665)));
    let o = run_coarse(&f, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stdout(&o).contains("-898"), "{}", stdout(&o));
    let e = stderr(&o);
    assert!(
        e.contains(
            // 9.806, not 9.807: the scale is measured on noisy data with
            // the truth's scale errors.
            "warning[data]: the data of `N` look like the model divided by 9.806: values in g0 given where m/s^2 are expected?"
        ),
        "{e}"
    );
    assert!(e.contains("least-squares scale of the data against the model at the starting point is 0.102"), "{e}");
    assert!(e.ends_with("1 warning\n"), "{e}");
    let d = run_coarse(&f, &["--deny-warnings"]);
    assert_eq!(d.status.code(), Some(5), "{}", stderr(&d));
}

/// `--set lat=40` for `const lat = 40 deg` is 40 rad (a unit slip the
/// declaration's unit gives away); `--set "lat=40 deg"`, a bare value
/// within a turn (0.7 rad), and a bare value for a constant declared
/// without an angle unit are not warned about.
#[test]
fn a_bare_set_of_an_angle_constant_beyond_a_turn_is_warned_about() {
    let stages = ["--stage", "coarse"];
    let o = calc(&[&["mc", REF, "--trials", "1"][..], &stages, &["--set", "lat=40"]].concat());
    let e = stderr(&o);
    assert_eq!(warnings_in(&e), 1, "{e}");
    assert!(e.contains("angle `lat` is 40 rad, beyond a turn"), "{e}");
    assert!(e.contains("--set lat:1:1"), "located at the --set value: {e}");
    assert!(e.contains("declared in an angle unit"), "{e}");
    assert!(e.contains("`--set \"lat=40 deg\"`"), "{e}");
    let strict = calc(&[&["mc", REF, "--trials", "1"][..], &stages, &["--set", "lat=40", "--deny-warnings"]].concat());
    assert_eq!(strict.status.code(), Some(5), "{}", stderr(&strict));
    for set in ["lat=40 deg", "lat=0.7", "dt=100 s"] {
        let o = calc(&[&["mc", REF, "--trials", "1"][..], &stages, &["--set", set]].concat());
        assert_eq!(warnings_in(&stderr(&o)), 0, "{set}: {}", stderr(&o));
    }
}
