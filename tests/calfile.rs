//! Calibration files: `calc run --save`, `calc apply`, `calc export`.

mod common;
use common::{calc, stderr};
use serde_json::Value;
use std::path::PathBuf;

/// A scratch folder, removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-calfile-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn file(&self, name: &str) -> String {
        self.0.join(name).to_str().unwrap().to_string()
    }
    fn entries(&self) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&self.0)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const IMUCAL: &str = "models/peers/imucal_ferraris.cal";
const SESSION: &str = "tests/data/imucal_ferraris/annotated_session.csv";

fn save(model: &str, to: &str) {
    let o = calc(&["run", model, "--save", to]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

fn flat(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(flat).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap()],
        _ => Vec::new(),
    }
}

#[test]
fn save_writes_a_versioned_file_with_provenance() {
    let dir = Dir::new("save");
    let cal = dir.file("cal.json");
    save(IMUCAL, &cal);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(v["format"], "calc-calibration");
    assert_eq!(v["format_version"], 1);
    assert_eq!(v["model"]["file"], IMUCAL);
    // SHA-256 of the recording as stored (first principles: the file's bytes).
    let bytes = std::fs::read(common::root().join(SESSION)).unwrap();
    let input = &v["data"]["inputs"][0];
    assert_eq!(input["name"], "session");
    assert_eq!(input["sha256"], calc::out::calfile::sha256_hex(&bytes));
    assert_eq!(v["data"]["simulated"].as_array().unwrap().len(), 0);
    assert!(v["created"].as_str().unwrap().ends_with('Z'));
    // Every parameter, with value, sigma and unit; the least-squares stage
    // carries a covariance, the closed-form one none.
    let p = v["params"].as_array().unwrap().iter().find(|p| p["name"] == "M_a[1]").unwrap();
    assert_eq!(p["stage"], "least_squares");
    assert!(p["sigma"].as_f64().unwrap() > 0.0);
    assert_eq!(p["unit"], "s^2/m");
    let stages = v["stages"].as_array().unwrap();
    assert!(stages[0]["covariance_si"].is_null());
    let cov = stages[1]["covariance_si"].as_array().unwrap();
    assert_eq!(cov.len(), 12);
    assert_eq!(cov[0].as_array().unwrap().len(), 12);
    assert_eq!(dir.entries(), ["cal.json"]);
}

#[test]
fn a_failed_run_leaves_an_earlier_file_intact() {
    let dir = Dir::new("intact");
    let cal = dir.file("cal.json");
    std::fs::write(&cal, "the earlier calibration").unwrap();
    // Bad data: the recording is not there.
    let missing = dir.file("missing.csv");
    let o = calc(&["run", IMUCAL, "--save", &cal, "--recording", &format!("session={missing}")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("cannot read recording `session`"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&cal).unwrap(), "the earlier calibration");
    // A stage that does not converge (a + b cannot be separated): not
    // saved either.
    let model = dir.file("deficient.cal");
    std::fs::write(
        &model,
        "control u : 1\nparam a = 0\nparam b = 0\nmeasure y : 1 = (a + b) * u noise 0.01 at 1 Hz\n\
         schedule s (u) {\n  1: 1\n  2: 2\n}\nstage fit on s dwell 1 s {\n  observe y\n  estimate a, b\n}\n",
    )
    .unwrap();
    let o = calc(&["run", &model, "--save", &cal]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(stderr(&o).contains("not saving"), "{}", stderr(&o));
    std::fs::remove_file(&model).unwrap();
    assert_eq!(std::fs::read_to_string(&cal).unwrap(), "the earlier calibration");
    // A folder that does not exist: an error, nothing written.
    let o = calc(&["run", IMUCAL, "--save", &dir.file("no/such/cal.json")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(dir.entries(), ["cal.json"]);
    // The write itself is atomic: tested with an injected failure before
    // the rename in calc::base::output (unit tests).
}

#[test]
fn export_to_imucal_matches_imucal_own_file() {
    let dir = Dir::new("export");
    let cal = dir.file("cal.json");
    save(IMUCAL, &cal);
    let out = dir.file("imucal.json");
    let o = calc(&["export", &cal, "--to", "imucal", "--out", &out]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let want: Value = serde_json::from_str(
        &std::fs::read_to_string(common::root().join("tests/data/imucal_ferraris/expected_example_cal.json")).unwrap(),
    )
    .unwrap();
    // The same keys in the same order, strings and nulls equal, numbers to
    // 1e-9 relative (imucal's snapshot, SOURCE.md).
    let keys = |v: &Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&got), keys(&want));
    for (k, w) in want.as_object().unwrap() {
        let g = &got[k];
        if w.is_array() {
            let (a, b) = (flat(g), flat(w));
            assert_eq!(a.len(), b.len(), "{k}");
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-9 * y.abs().max(1e-300), "{k}: {x} against {y}");
            }
        } else {
            assert_eq!(g, w, "{k}");
        }
    }
    let o = calc(&["export", &cal, "--to", "nope"]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("formats: imucal, imu_tk, kalibr"), "{}", stderr(&o));
    // A built-in format needs its mapping (tests/export_builtin.rs).
    let o = calc(&["export", &cal, "--to", "kalibr"]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("needs --map"), "{}", stderr(&o));
}

/// Columns of a CSV with a header, by header name.
fn columns(csv: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let mut lines = csv.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(str::to_string).collect();
    let rows = lines.map(|l| l.split(',').map(str::to_string).collect()).collect();
    (header, rows)
}

#[test]
fn apply_after_run_gives_gravity_on_the_static_holds() {
    let dir = Dir::new("apply");
    let cal = dir.file("cal.json");
    save(IMUCAL, &cal);
    let out = dir.file("corrected.csv");
    let o = calc(&["apply", &cal, SESSION, "--out", &out]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let (header, rows) = columns(&std::fs::read_to_string(&out).unwrap());
    assert_eq!(header[..3], ["sample", "time (s)", "label"]);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no {name}"));
    let (ax, ay, az, label) = (col("acc_out[x] (m/s^2)"), col("acc_out[y] (m/s^2)"), col("acc_out[z] (m/s^2)"), 2);
    assert_eq!(rows.len(), 9414);
    // On each static hold, |a| averages to imucal's g = 9.81 m/s^2 within
    // the scatter of the samples (first principles: a calibrated
    // accelerometer at rest reads gravity).
    for part in ["x_p", "x_a", "y_p", "y_a", "z_p", "z_a"] {
        let norms: Vec<f64> = rows
            .iter()
            .filter(|r| r[label] == part)
            .map(|r| {
                let v = |k: usize| r[k].parse::<f64>().unwrap();
                (v(ax).powi(2) + v(ay).powi(2) + v(az).powi(2)).sqrt()
            })
            .collect();
        let n = norms.len() as f64;
        let mean = norms.iter().sum::<f64>() / n;
        let sd = (norms.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        assert!((mean - 9.81).abs() < sd, "{part}: mean |a| {mean} against 9.81 (sample sd {sd})");
        assert!(sd < 0.1, "{part}: sd {sd}");
    }
}

#[test]
fn apply_checks_the_model_it_came_from() {
    let dir = Dir::new("hash");
    // A model that fits a gain on simulated data and declares the format
    // of raw files and the correction.
    let model = dir.file("gain.cal");
    let text = |k: &str| {
        format!(
            "control u : 1
param k = {k}
measure y : 1 = k * u noise 0.01 at 1 Hz
schedule s (u) {{
  1: 1
  2: 2
}}
stage fit on s dwell 10 s {{
  observe y
  estimate k
}}
simulate {{ truth k = 2  seed 3 }}
recording raw \"raw.csv\" {{
  columns t, v
  time t s
  data y = v
}}
correct yc : 1 = y / k
"
        )
    };
    std::fs::write(&model, text("1")).unwrap();
    let cal = dir.file("cal.json");
    save(&model, &cal);
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(v["data"]["simulated"][0], "fit");
    assert_eq!(v["data"]["seed"], 3);
    let k = v["params"][0]["value"].as_f64().unwrap();
    let raw = dir.file("raw.csv");
    std::fs::write(&raw, "0 2.0\n1 4.0\n").unwrap();
    let o = calc(&["apply", &cal, &raw]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let (header, rows) = columns(&String::from_utf8_lossy(&o.stdout));
    assert_eq!(header, ["sample", "time (s)", "yc (1)"]);
    let y1: f64 = rows[1][2].parse().unwrap();
    assert!((y1 - 4.0 / k).abs() < 1e-12, "{y1} against {}", 4.0 / k);
    // The model changes: apply refuses, unless told which model to use.
    std::fs::write(&model, text("1.5")).unwrap();
    let o = calc(&["apply", &cal, &raw]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("changed since"), "{}", stderr(&o));
    let o = calc(&["apply", &cal, &raw, "--model", &model]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).contains("warning"), "{}", stderr(&o));
    // Bad raw data: a NaN gets a located error and exit 2.
    std::fs::write(&raw, "0 2.0\n1 nan\n").unwrap();
    let o = calc(&["apply", &cal, &raw, "--model", &model]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // Not a calibration file.
    let o = calc(&["apply", &raw, &raw]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not JSON"), "{}", stderr(&o));
}

#[test]
fn bad_recordings_get_located_errors() {
    // The MPU-6050 model: 4 lines skipped, then a header `ax,ay,az,gx,gy,gz`.
    let dir = Dir::new("badrec");
    let model = "models/peers/mpu6050_tedaldi.cal";
    let head = "Fs,100\nLogging Type,0\nInitialization time,36.5\nWaiting time,3\n";
    let cases = [
        // (file, text, message, where the caret is)
        (
            "nan.csv",
            format!("{head}ax,ay,az,gx,gy,gz\n1,2,3,4,5,6\n1,nan,3,4,5,6\n"),
            "`nan` is not a measurement",
            "nan.csv:7:3",
        ),
        ("cols.csv", format!("{head}ax,ay,gx,gy,gz\n1,2,4,5,6\n"), "has no column `az`", "mpu6050_tedaldi.cal:"),
        (
            "fields.csv",
            format!("{head}ax,ay,az,gx,gy,gz\n1,2,3,4,5,6\n1,2,3\n"),
            "3 fields, expected 6",
            "fields.csv:7:1",
        ),
        ("empty.csv", head.to_string(), "has no samples", "empty.csv:"),
        // A header naming a column twice (issue 14: it was accepted, the
        // first feeding the channel): the caret at the second, line 5 col 10.
        ("twice.csv", format!("{head}ax,ay,az,ax,gy,gz\n1,2,3,4,5,6\n"), "names column `ax` twice", "twice.csv:5:10"),
        // Too few samples for the published intervals (which reach 10095):
        // the caret is on the interval file's first end index.
        (
            "short.csv",
            format!("{head}ax,ay,az,gx,gy,gz\n1,2,3,4,5,6\n1,2,3,4,5,6\n"),
            "interval 1 ends at sample 3613, after the last (2)",
            "expected_static_intervals.csv:2:1",
        ),
    ];
    for (name, text, want, at) in cases {
        let path = dir.file(name);
        std::fs::write(&path, text).unwrap();
        let o = calc(&["run", model, "--recording", &format!("mpu={path}")]);
        assert_eq!(o.status.code(), Some(2), "{name}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{name}: wanted {want:?} in\n{}", stderr(&o));
        assert!(stderr(&o).contains(at), "{name}: no {at} in\n{}", stderr(&o));
        assert_eq!(stderr(&o).matches("error[").count(), 1, "{name}: one error\n{}", stderr(&o));
    }
    let o = calc(&["run", model, "--recording", "imu=x.csv"]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("no recording `imu` (recordings: mpu)"), "{}", stderr(&o));
}

#[test]
fn monte_carlo_refuses_recorded_data() {
    // Every trial would see the same samples.
    let o = calc(&["mc", "models/peers/imu_tk.cal", "--trials", "3"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("reads a recording"), "{}", stderr(&o));
}

#[test]
fn intervals_that_match_no_pose_are_named() {
    // imucal's session has nine labelled parts; a schedule of the six
    // holds cannot place the three turns, and one without `z_a` misses one.
    let dir = Dir::new("poses");
    // A copy inside the model's folder: a model reads no file outside it.
    let session = PathBuf::from(dir.file("session.csv"));
    std::fs::copy(common::root().join(SESSION), &session).unwrap();
    let model = |rows: &str, only: &str| {
        format!(
            "measure acc[x, y, z] : 1
control gx, gy, gz : 1
param M[1..9] = [200, 0, 0, 0, 200, 0, 0, 0, 200] s^2/m
param b[x, y, z] = 0
recording session {:?} {{
  label part
  data acc = acc_x, acc_y, acc_z
}}
schedule holds (gx, gy, gz) {{
{rows}}}
intervals static in session by label{only} for holds
stage fit on static {{
  observe acc ~ mat(M, 3) * [gx, gy, gz] * 9.81 m/s^2 + b sigma auto
  estimate M, b
}}
",
            session.to_str().unwrap()
        )
    };
    let six = "  x_p: 1 0 0\n  x_a: -1 0 0\n  y_p: 0 1 0\n  y_a: 0 -1 0\n  z_p: 0 0 1\n  z_a: 0 0 -1\n";
    let path = dir.file("m.cal");
    std::fs::write(&path, model(six, "")).unwrap();
    let o = calc(&["run", &path]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("interval `x_rot` (samples "), "{e}");
    assert!(e.contains("matches no row of schedule `holds`"), "{e}");
    assert!(e.contains("rows: x_p, x_a, y_p, y_a, z_p, z_a"), "{e}");
    // A position without an interval.
    let five = &six.replace("  z_a: 0 0 -1\n", "  z_b: 0 0 -1\n");
    std::fs::write(&path, model(five, " only x_p, x_a, y_p, y_a, z_p")).unwrap();
    let o = calc(&["run", &path]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("row `z_b` of schedule `holds` has no interval in `static`"), "{}", stderr(&o));
    // With `only` the six holds fit.
    std::fs::write(&path, model(six, " only x_p, x_a, y_p, y_a, z_p, z_a")).unwrap();
    let o = calc(&["run", &path]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// `calc run IMUCAL --save OUT` with `SOURCE_DATE_EPOCH` set.
fn save_at_epoch(out: &str, epoch: &str) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["run", IMUCAL, "--save", out])
        .env("SOURCE_DATE_EPOCH", epoch)
        .current_dir(common::root())
        .output()
        .unwrap()
}

/// Hostile calibration files and environments end in an error, never a
/// panic (exit 101): a `model.sha256` that is not ASCII (it was sliced by
/// bytes), and a `SOURCE_DATE_EPOCH` past what RFC 3339 can write or past
/// u64 (date arithmetic overflowed).
#[test]
fn hostile_hashes_and_dates_get_errors_not_panics() {
    let dir = Dir::new("hostile");
    let cal = dir.file("cal.json");
    save(IMUCAL, &cal);
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    // Twelve bytes end inside the second 'é' of this hash (2 bytes each).
    v["model"]["sha256"] = Value::String("aéééééééééééééé".into());
    let bad = dir.file("bad.json");
    std::fs::write(&bad, serde_json::to_string(&v).unwrap()).unwrap();
    for cmd in [vec!["apply", &bad, SESSION], vec!["export", &bad, "--to", "imucal"]] {
        let o = calc(&cmd);
        assert_ne!(o.status.code(), Some(101), "{cmd:?} panicked: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    }
    // `format_version` 1.0 is not "missing": it is the wrong kind of number.
    let mut v1: Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    v1["format_version"] = serde_json::json!(1.0);
    std::fs::write(&bad, serde_json::to_string(&v1).unwrap()).unwrap();
    let o = calc(&["export", &bad, "--to", "imucal"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("`format_version` is 1.0: it must be the whole number 1"), "{}", stderr(&o));
    // 253402300800 is 10000-01-01T00:00:00Z, one second past RFC 3339.
    for epoch in ["253402300800", "18446744073709551615", "-1", "soon"] {
        let out = dir.file("epoch.json");
        let o = save_at_epoch(&out, epoch);
        assert_eq!(o.status.code(), Some(64), "SOURCE_DATE_EPOCH={epoch}: {}", stderr(&o));
        assert!(stderr(&o).contains("SOURCE_DATE_EPOCH"), "{}", stderr(&o));
        assert!(!std::path::Path::new(&out).exists(), "nothing is written");
    }
    // The last second RFC 3339 can write is accepted.
    let out = dir.file("last.json");
    let o = save_at_epoch(&out, "253402300799");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["created"], "9999-12-31T23:59:59Z");
}

/// Nothing the user had is overwritten (issue 14): `--save` onto the model
/// or an imported file, or onto a data file the run reads, and `apply
/// --out` onto the recording, are refused with exit 64, the file intact. A
/// calibration file with a BOM still reads.
#[test]
fn outputs_never_replace_inputs() {
    let dir = Dir::new("inputs");
    // A copy of the peer model and its recording, so that a broken guard
    // could only ever damage the copies.
    let session = dir.file("session.csv");
    std::fs::copy(common::path(SESSION), &session).unwrap();
    let model = dir.file("m.cal");
    let text = std::fs::read_to_string(common::path(IMUCAL)).unwrap();
    std::fs::write(&model, text.replace("../../tests/data/imucal_ferraris/annotated_session.csv", "session.csv"))
        .unwrap();
    let (model_before, session_before) = (std::fs::read(&model).unwrap(), std::fs::read(&session).unwrap());
    for target in [&model, &session] {
        let o = calc(&["run", &model, "--save", target]);
        assert_eq!(o.status.code(), Some(64), "--save {target}: {}", stderr(&o));
        assert!(stderr(&o).contains("an input of this command"), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&model).unwrap(), model_before, "the model is intact");
    assert_eq!(std::fs::read(&session).unwrap(), session_before, "the recording is intact");
    let cal = dir.file("cal.json");
    save(IMUCAL, &cal);
    let raw = dir.file("raw.csv");
    std::fs::copy(common::path(SESSION), &raw).unwrap();
    let raw_before = std::fs::read(&raw).unwrap();
    let o = calc(&["apply", &cal, &raw, "--out", &raw]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert_eq!(std::fs::read(&raw).unwrap(), raw_before, "the recording is intact");
    let o = calc(&["export", &cal, "--to", "imucal", "--out", &cal]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    // A BOM before the JSON (Windows editors) is not "not JSON".
    let bom = dir.file("bom.json");
    std::fs::write(&bom, [b"\xef\xbb\xbf".as_slice(), &std::fs::read(&cal).unwrap()].concat()).unwrap();
    let o = calc(&["export", &bom, "--to", "imucal"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}
