//! Messages that misled (issue 14), each with what the user needs to know:
//! a sigma out of range, a value that overflows once in SI, a calibration
//! file's bad overrides or duplicate parameters, and a failed `--save`.

mod common;
use std::path::PathBuf;
use std::process::{Command, Output};

/// The one-channel tilt-table model of tests/verdict.rs.
const TILT: &str = "tests/models/verdict_tilt.cal";

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-messages-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d.canonicalize().unwrap())
    }
    fn write(&self, name: &str, text: &str) -> String {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn calc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_calc")).args(args).current_dir(common::root()).output().expect("calc runs")
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn out(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn a_sigma_whose_square_leaves_the_doubles_says_so_with_its_value() {
    let dir = Dir::new("sigma");
    let text = std::fs::read_to_string(common::root().join(TILT)).unwrap();
    assert!(text.contains("\n  observe f\n"), "the tilt model observes f without a sigma");
    // 1e300 squared overflows; 5e-324 (the smallest subnormal) squared is 0.
    for (sigma, what) in [("1e300", "too large"), ("5e-324", "too small")] {
        let m = dir.write("s.cal", &text.replace("\n  observe f\n", &format!("\n  observe f sigma {sigma} m/s^2\n")));
        let o = calc(&["run", &m]);
        let e = err(&o);
        assert_eq!(o.status.code(), Some(2), "{e}");
        assert!(e.contains(&format!("observation `f`: sigma {sigma} (SI) is {what} to weight it by")), "{e}");
        assert!(!e.contains("no noise"), "{e}");
        assert!(e.contains("s.cal:26:3"), "located at the observation: {e}");
    }
}

#[test]
fn a_value_that_overflows_in_si_units_is_a_located_data_error() {
    let o = calc(&["simulate", TILT, "--stage", "fit"]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    let csv = out(&o);
    let mut lines: Vec<String> = csv.lines().map(str::to_string).collect();
    assert_eq!(lines[0], "label,a (rad),f (m/s^2),sigma f (m/s^2)");
    // 1e306 km/s^2 is 1e309 m/s^2, past the largest double (1.8e308).
    lines[0] = "label,a (rad),f (km/s^2),sigma f (m/s^2)".into();
    let mut f: Vec<String> = lines[1].split(',').map(str::to_string).collect();
    f[2] = "1e306".into();
    let col = f[0].len() + f[1].len() + 3;
    lines[1] = f.join(",");
    let dir = Dir::new("overflow");
    let data = dir.write("big.csv", &(lines.join("\n") + "\n"));
    let o = calc(&["run", TILT, "--data", &format!("fit={data}")]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("error[data]: `1e306` overflows when converted to SI units"), "{e}");
    assert!(e.contains(&format!("big.csv:2:{col}")), "{e}");
    assert_eq!(e.matches("error[").count(), 1, "{e}");
}

#[test]
fn a_failed_save_still_prints_the_report() {
    let dir = Dir::new("save");
    let missing = dir.0.join("no/such/folder/cal.json");
    let o = calc(&["run", TILT, "--save", missing.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(out(&o).contains("stage fit (lsq)"), "the report: {}", out(&o));
    assert!(err(&o).contains("error: cannot write the calibration file"), "{}", err(&o));
}

/// A calibration file of the tilt model, as JSON.
fn saved(dir: &Dir) -> serde_json::Value {
    let cal = dir.0.join("cal.json");
    let o = calc(&["run", TILT, "--save", cal.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap()
}

#[test]
fn a_calibration_files_bad_override_names_the_file_not_set() {
    let dir = Dir::new("overrides");
    let mut v = saved(&dir);
    v["model"]["overrides"] = serde_json::json!(["garbage"]);
    let bad = dir.write("bad.json", &v.to_string());
    let raw = dir.write("raw.csv", "0 1\n");
    let o = calc(&["apply", &bad, &raw]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("bad.json: model.overrides entry `garbage`: expected NAME=VALUE"), "{e}");
    assert!(!e.contains("--set"), "no --set was given: {e}");
    // A value that does not parse: located in the entry, named by the file.
    v["model"]["overrides"] = serde_json::json!(["kappa=@@"]);
    let bad = dir.write("bad.json", &v.to_string());
    let o = calc(&["export", &bad, "--to", "imu_tk"]);
    let e = err(&o);
    assert!(e.contains("bad.json: model.overrides kappa:1:1"), "{e}");
    assert!(!e.contains("--set"), "{e}");
}

#[test]
fn a_parameter_listed_twice_in_a_calibration_file_is_refused() {
    let dir = Dir::new("dup");
    let mut v = saved(&dir);
    let first = v["params"][0].clone();
    let name = first["name"].as_str().unwrap().to_string();
    let mut other = first.clone();
    other["value_si"] = serde_json::json!(1.0);
    v["params"].as_array_mut().unwrap().push(other);
    let bad = dir.write("dup.json", &v.to_string());
    let raw = dir.write("raw.csv", "0 1\n");
    let o = calc(&["apply", &bad, &raw]);
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains(&format!("parameter `{name}` is listed twice in `params`")), "{}", err(&o));
}

#[test]
fn ten_thousand_unknown_names_are_each_reported_and_only_the_first_get_hints() {
    // Each unknown `zzI` is compared with the 10,001 declared names for a
    // hint: quadratic (issue 14: 5,000 took 47.5 s). The hints are
    // budgeted (`calc::base::suggest::BUDGET` comparisons per check).
    let n = 10_000;
    let dir = Dir::new("unknowns");
    let mut text = String::from("const k = 1\n");
    for i in 0..n {
        text.push_str(&format!("const c{i} = zz{i}\n"));
    }
    let m = dir.write("u.cal", &text);
    let o = calc(&["check", &m]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(e.matches("error[name]: unknown name `zz").count(), n, "every error is reported");
    assert!(e.contains(&format!("u.cal:{}:", n + 1)), "the last one located on line {}", n + 1);
    let hints = e.matches("did you mean").count();
    // The first searches find a hint (`zz0`: the built-in `rz`, 2 edits).
    assert!(e.contains("help: did you mean `"), "{}", &e[..2000.min(e.len())]);
    let most = (calc::base::suggest::BUDGET as usize).div_ceil(n);
    assert!(hints > 0 && hints <= most, "{hints} hints, at most {most} within the budget");
}

#[test]
fn a_thread_count_out_of_range_is_refused_before_any_thread_starts() {
    for t in ["0", "1025", "100000"] {
        let o = calc(&["mc", TILT, "--trials", "2", "--threads", t]);
        assert_eq!(o.status.code(), Some(64), "{}", err(&o));
        assert!(err(&o).contains(&format!("error: --threads {t}: must be between 1 and 1024")), "{}", err(&o));
        assert!(out(&o).is_empty());
    }
    let o = calc(&["mc", TILT, "--trials", "2", "--threads", "1024"]);
    assert_eq!(o.status.code(), Some(0), "the largest allowed runs: {}", err(&o));
}

/// A model without stages (docs/examples/expressions.cal checks only its
/// expressions): every command that runs stages says there are none, with
/// a non-zero exit, instead of panicking (`mc` did) or printing nothing
/// (`analyze` did).
#[test]
fn commands_on_a_model_without_stages_say_so() {
    let m = "docs/examples/expressions.cal";
    let cases: [(&[&str], &str); 3] = [
        (&["run", m], "the model declares no stage to run"),
        (&["mc", m, "--trials", "3"], "the model declares no stage to run"),
        (&["analyze", m], "the model declares no stage to analyse"),
    ];
    for (args, says) in cases {
        let o = calc(args);
        let e = err(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {e}");
        assert!(e.contains(says), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{args:?}: {e}");
        assert!(out(&o).is_empty(), "{args:?} printed {}", out(&o));
    }
}
