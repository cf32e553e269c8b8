//! The peer models of `models/peers/` on the public recordings copied into
//! `tests/data/`, against the results their authors published (each
//! folder's SOURCE.md says where the numbers come from).

mod common;
use serde_json::Value;
use std::process::Command;

/// `calc run MODEL --format json`, parsed.
fn run(model: &str) -> Value {
    let o = Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["run", model, "--format", "json"])
        .current_dir(common::root())
        .output()
        .expect("calc runs");
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("json")
}

fn stage<'a>(v: &'a Value, name: &str) -> &'a Value {
    v["stages"].as_array().unwrap().iter().find(|s| s["name"] == name).unwrap_or_else(|| panic!("no stage {name}"))
}

/// Display-unit values of `group[...]` in label order.
fn values(st: &Value, group: &str) -> Vec<f64> {
    let prefix = format!("{group}[");
    st["params"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["name"].as_str().unwrap().starts_with(&prefix))
        .map(|p| p["value"].as_f64().unwrap())
        .collect()
}

fn param<'a>(st: &'a Value, name: &str) -> &'a Value {
    st["params"].as_array().unwrap().iter().find(|p| p["name"] == name).unwrap_or_else(|| panic!("no {name}"))
}

fn close(got: &[f64], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: {got:?}");
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() <= rel * w.abs(), "{what}: {g} against {w} (tolerance {rel} relative)");
    }
}

fn json_matrix(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap())).collect()
}

fn json_vector(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn diagonal(m: &[f64]) -> Vec<f64> {
    vec![m[0], m[4], m[8]]
}

#[test]
fn imucal_ferraris_closed_form_matches_imucal() {
    // imucal's own regression snapshot (tests/snapshots/example_cal.json),
    // which its test suite asserts by exact equality.
    let text =
        std::fs::read_to_string(common::root().join("tests/data/imucal_ferraris/expected_example_cal.json")).unwrap();
    let want: Value = serde_json::from_str(&text).unwrap();
    let v = run("models/peers/imucal_ferraris.cal");
    let st = stage(&v, "ferraris");
    assert_eq!(st["solver"], "closed form");
    assert_eq!(st["intervals"]["count"], 9);
    // K_a in counts per m/s^2 (shown in s^2/m), K_g in counts per deg/s.
    close(&values(st, "K_a"), &diagonal(&json_matrix(&want["K_a"])), 1e-9, "K_a");
    close(&values(st, "K_g"), &diagonal(&json_matrix(&want["K_g"])), 1e-9, "K_g");
    close(&values(st, "b_a"), &json_vector(&want["b_a"]), 1e-9, "b_a");
    close(&values(st, "b_g"), &json_vector(&want["b_g"]), 1e-9, "b_g");
    close(&values(st, "R_a"), &json_matrix(&want["R_a"]), 1e-9, "R_a");
    close(&values(st, "R_g"), &json_matrix(&want["R_g"]), 1e-9, "R_g");
    close(&values(st, "K_ga"), &json_matrix(&want["K_ga"]), 1e-9, "K_ga");
}

#[test]
fn imucal_least_squares_differs_only_in_the_bias() {
    // First principles (see the model's comment): for the +-g design the
    // least-squares M = K_a R_a equals the closed form's Ud / (2 g), and the
    // bias is the mean of all six holds instead of one pair per axis.
    let v = run("models/peers/imucal_ferraris.cal");
    let d = stage(&v, "lsq_vs_closed_form");
    for x in values(d, "dM_a") {
        assert!(x.abs() < 1e-9 * 200.0, "dM_a {x}");
    }
    let db = values(d, "db_a");
    assert!(db.iter().all(|x| x.abs() > 0.5 && x.abs() < 20.0), "db_a {db:?}");
    let lsq = stage(&v, "least_squares");
    assert_eq!(lsq["status"], "converged");
    assert!(lsq["residual_sigma"].as_f64().unwrap() > 0.0);
}

#[test]
fn imu_tk_on_the_xsens_recording() {
    let v = run("models/peers/imu_tk.cal");
    let st = stage(&v, "accel");
    assert_eq!(st["status"], "converged");
    // The detector: the team's cross-check (SOURCE.md, 3) keeps k = 6 with
    // 38 intervals.
    assert_eq!(st["intervals"]["threshold"], 6.0);
    assert_eq!(st["intervals"]["count"], 38);
    assert_eq!(st["intervals"]["tried"].as_array().unwrap().len(), 9);
    let k = values(st, "K");
    // Within 0.1 % of the cross-check fit, and 1 % of the datasheet
    // (Xsens factory calibration, 415 / 413 / 415 counts per m/s^2).
    close(&k, &[414.46, 412.01, 414.65], 1e-3, "inverse scale against the cross-check");
    close(&k, &[415.0, 413.0, 415.0], 1e-2, "inverse scale against the datasheet");
    let b = values(st, "b");
    for (got, want) in b.iter().zip([33124.2, 33275.2, 32364.4]) {
        assert!((got - want).abs() <= 10.0, "bias {got} against {want}");
    }
    // Residual RMS 0.0080 m/s^2 in the cross-check.
    let rms = st["groups"][0]["rms"].as_f64().unwrap();
    assert!((rms - 0.0080).abs() < 0.0005, "residual RMS {rms}");
}

/// The mean of the first `seconds` of a column of an imu_tk ASCII table
/// (`t x y z`, gzip), read here independently of calc's reader.
fn initial_mean(file: &str, seconds: f64) -> [f64; 3] {
    use std::io::Read;
    let file = std::fs::File::open(common::root().join(file)).unwrap();
    let mut text = String::new();
    flate2::read::GzDecoder::new(file).read_to_string(&mut text).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect::<Vec<f64>>())
        .filter(|r| r.len() == 4)
        .collect();
    let t0 = rows[0][0];
    let still: Vec<&Vec<f64>> = rows.iter().filter(|r| r[0] - t0 < seconds).collect();
    std::array::from_fn(|k| still.iter().map(|r| r[k + 1]).sum::<f64>() / still.len() as f64)
}

#[test]
fn imu_tk_gyroscope_on_the_xsens_recording() {
    let v = run("models/peers/imu_tk.cal");
    // The bias: within 20 counts of the mean of the initial still period
    // (imu_tk's init interval, 50 s), computed here from the file.
    let bias = stage(&v, "gyro_bias");
    let want = initial_mean("tests/data/imu_tk_xsens/xsens_gyro.mat.gz", 50.0);
    for (got, w) in values(bias, "bg").iter().zip(want) {
        assert!((got - w).abs() <= 20.0, "gyroscope bias {got} against the initial mean {w}");
    }
    let st = stage(&v, "gyro");
    assert_eq!(st["status"], "converged");
    // One row per pair of the 38 intervals the accelerometer stage chose.
    assert_eq!(st["rows"], 37);
    assert_eq!(st["intervals"]["count"], 38);
    // Inverse scale: within 1 % of the Xsens factory values (4778, 4758,
    // 4766 counts per rad/s, SOURCE.md 1) and inside the third-party port's
    // regression bounds 4600..4950 (SOURCE.md 2).
    let k = values(st, "Kg");
    close(&k, &[4778.0, 4758.0, 4766.0], 1e-2, "gyroscope inverse scale against the datasheet");
    assert!(k.iter().all(|x| (4600.0..4950.0).contains(x)), "{k:?}");
    // Misalignments are small angles (the factory matrix has entries up to
    // 0.04), each determined to a few mrad.
    for p in st["params"].as_array().unwrap().iter().filter(|p| p["name"].as_str().unwrap().starts_with("mg[")) {
        let (x, s) = (p["value"].as_f64().unwrap(), p["sigma"].as_f64().unwrap());
        assert!(x.abs() < 60.0 && s < 5.0, "{}: {x} +- {s} mrad", p["name"]);
    }
    // The residual: unit gravity directions agree to about 0.5 % (0.3 deg).
    let rms = st["groups"][0]["rms"].as_f64().unwrap();
    assert!(rms > 0.0 && rms < 0.01, "residual RMS {rms}");
}

#[test]
fn mpu6050_fit_is_at_least_as_good_as_the_published_parameters() {
    let v = run("models/peers/mpu6050_tedaldi.cal");
    let published = stage(&v, "published");
    let fit = stage(&v, "fit");
    assert_eq!(published["solver"], "none");
    assert_eq!(published["iterations"], 0);
    assert_eq!(fit["status"], "converged");
    // The published values are reproduced as given (evaluated, not moved).
    close(&values(published, "b_pub"), &[-711.5163422327075, 358.5054836108664, 1840.128451085784], 1e-15, "b_pub");
    let rms = |s: &Value| s["groups"][0]["rms"].as_f64().unwrap();
    let (mine, theirs) = (rms(fit), rms(published));
    assert!(mine <= theirs, "fit RMS {mine} above the published parameters' {theirs}");
    // The team's cross-check (SOURCE.md): the published parameters on the
    // interval means leave an RMS error of about 0.0045 m/s^2.
    assert!(theirs > 0.003 && theirs < 0.006, "published RMS {theirs}");
    // Both on the same ten interval means.
    assert_eq!(fit["rows"], 10);
    assert_eq!(published["rows"], 10);
    // calc names the poorly determined parameters by itself: the
    // misalignment m[yz] trades against s[y] and b[x].
    let poor: Vec<&str> =
        fit["poorly_determined"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    for p in ["m[yz]", "s[y]", "b[x]"] {
        assert!(poor.contains(&p), "{p} not reported as poorly determined: {poor:?}");
    }
    assert!(!poor.contains(&"s[x]") && !poor.contains(&"s[z]"), "{poor:?}");
    let sigma = param(fit, "m[yz]")["sigma"].as_f64().unwrap();
    assert!(sigma > 1.0, "m[yz] sigma {sigma} mrad");
    assert!(!fit["correlated"].as_array().unwrap().is_empty());
}

#[test]
fn mpu6050_gyroscope_against_the_published_parameters() {
    // expected_params_gyro.csv: misalignments (yz, zy, xz, zx, xy, yx) in
    // rad, scales in rad/s per count (shown in urad/s), biases in counts.
    let v = run("models/peers/mpu6050_tedaldi.cal");
    // The bias is the mean of raw[:3649], the port's t_init average. The
    // port averages in float32 (its values are float32 numbers: 24-bit
    // mantissas), calc in f64: equal to 1e-6 relative.
    let bias = stage(&v, "gyro_bias");
    close(&values(bias, "bg"), &[-427.461_761_474_609_4, 147.947_937_011_718_75, -80.722_663_879_394_53], 1e-6, "bg");
    let published = stage(&v, "gyro_published");
    let fit = stage(&v, "gyro_fit");
    assert_eq!(published["solver"], "none");
    assert_eq!(fit["status"], "converged");
    // Nine pairs of the ten published intervals, 27 residuals.
    assert_eq!(fit["rows"], 9);
    assert_eq!(published["rows"], 9);
    // The cost on the same samples: calc's is not larger.
    let chi2 = |s: &Value| s["groups"][0]["chi2"].as_f64().unwrap();
    let (mine, theirs) = (chi2(fit), chi2(published));
    assert!(mine <= theirs, "calc's cost {mine} above the published parameters' {theirs}");
    // Scales within 2 % of the published.
    close(&values(fit, "sg"), &[137.3743743438648, 132.92497436893997, 133.9443406342994], 2e-2, "gyroscope scale");
    // The misalignments: each within 2 sigma of the published value.
    let want = [
        -9.967_394_130_262_5,
        9.183_836_411_500_55,
        -2.912_198_601_931_083,
        7.234_881_652_289_323,
        -9.841_957_371_310_87,
        5.795_923_574_753_898,
    ];
    for (p, w) in
        fit["params"].as_array().unwrap().iter().filter(|p| p["name"].as_str().unwrap().starts_with("mg[")).zip(want)
    {
        let (x, s) = (p["value"].as_f64().unwrap(), p["sigma"].as_f64().unwrap());
        assert!((x - w).abs() < 2.0 * s, "{}: {x} +- {s} mrad against {w}", p["name"]);
    }
    // The poorly determined ones are named: every misalignment the data do
    // not tell from 0 (its initial value) at 2 sigma, and no other.
    let near: Vec<&str> = fit["near_initial"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    for p in fit["params"].as_array().unwrap() {
        let name = p["name"].as_str().unwrap();
        if name.starts_with("mg[") {
            let ratio = p["value"].as_f64().unwrap().abs() / p["sigma"].as_f64().unwrap();
            assert_eq!(near.contains(&name), ratio < 2.0, "{name}: {ratio} sigma from 0, flagged: {near:?}");
        }
    }
    assert!(near.contains(&"mg[xz]") && near.contains(&"mg[yx]"), "{near:?}");
    // `solve none` moved nothing: it flags nothing.
    assert!(published.get("near_initial").is_none(), "{published}");
}

#[test]
fn the_residuals_of_a_stage_on_pairs_are_read_back_for_plots() {
    // The residuals `calc plot` draws are those the solver minimised: their
    // RMS over the 37 pairs is the reported one.
    let model = common::model("models/peers/imu_tk.cal");
    let mut runner = calc::engine::pipeline::Runner::new(&model);
    let opts = calc::engine::pipeline::Options { keep_rows: true, ..Default::default() };
    let result = runner.run(&opts).unwrap_or_else(|e| panic!("{e:?}"));
    let si = model.stage("gyro").unwrap();
    let table = calc::study::residuals::stage_residuals(&model, &result, si).unwrap_or_else(|e| panic!("{e:?}"));
    assert_eq!(table.n_rows(), 37);
    assert_eq!(table.labels[0], "1..2");
    assert!(table.residuals.iter().all(|r| r.is_finite()));
    let rms = (table.residuals.iter().map(|r| r * r).sum::<f64>() / table.residuals.len() as f64).sqrt();
    let v = run("models/peers/imu_tk.cal");
    let want = stage(&v, "gyro")["groups"][0]["rms"].as_f64().unwrap();
    assert!((rms - want).abs() <= 1e-9 * want, "residual RMS {rms} against the run's {want}");
    let out = std::env::temp_dir().join(format!("calc-peers-plot-{}", std::process::id()));
    let o = common::calc(&["plot", "models/peers/imu_tk.cal", "--stage", "gyro", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
    assert!(out.join("gyro_residuals.svg").exists());
    let _ = std::fs::remove_dir_all(&out);
}
