//! Simulated motion (`recording NAME on SCHEDULE`, `der`): the samples of
//! a simulated recording, its file round trip, and the full-IMU tumble of
//! `models/imu_tumble.cal` recovering its truth.

mod common;
use calc::engine::motion;
use std::process::Command;

const TUMBLE: &str = "models/imu_tumble.cal";
const YAW: &str = "tests/models/yaw_turns.cal";

fn calc_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_calc"))
}

#[test]
fn a_move_is_smooth_and_integrates_to_its_angle() {
    // First principles: the table holds 1 s at each heading and turns in
    // 2 s along a + (b - a)(u - sin(2 pi u) / (2 pi)); 4 holds and 3 moves
    // at 50 Hz are 10 s, 500 samples. The recorded rate is der(yaw), zero
    // in the holds, and its trapezoid integral over each move is the turn
    // (the profile's rate vanishes at both ends, so the trapezoid rule is
    // exact to rounding for a whole period of the cosine).
    let m = common::model(YAW);
    let r = m.recordings.iter().position(|r| r.name == "turns").unwrap();
    let s = motion::simulate(&m, r, &m.truth_values(), None).unwrap();
    assert_eq!(s.len, 500);
    let labels = s.labels.as_ref().unwrap();
    assert_eq!(labels[0], "h0");
    assert_eq!(labels[49], "h0");
    assert_eq!(labels[50], "");
    assert_eq!(labels[150], "h1");
    let w = s.channels.iter().find(|(c, _)| m.channels[*c].name == "w").unwrap();
    let wz = &w.1[2];
    let deg = std::f64::consts::PI / 180.0;
    for (k, want) in [(0usize, 90.0), (1, 90.0), (2, -90.0)] {
        let a = 50 + 150 * k;
        let turn: f64 = (a..a + 100).map(|i| 0.5 * (wz[i] + wz[i + 1]) / 50.0).sum();
        // The recorded rate carries the true scale 1.02.
        assert!((turn - 1.02 * want * deg).abs() < 1e-12, "move {k}: {turn} rad");
        assert_eq!(wz[a - 1], 0.0);
    }
}

#[test]
fn the_integrated_turn_recovers_the_scale() {
    // Noise-free rate: rotation(w / s) over each move is rz(turn) passively
    // (to the RK4 error of the smooth profile sampled at 50 Hz) only at the
    // true scale, 1.02, which the fit recovers.
    let m = common::model(YAW);
    let r = calc::run(&m, &calc::Options::default()).unwrap();
    let s = r.stage("fit").unwrap();
    let est = s.estimates();
    assert!((est[0].value_si - 1.02).abs() < 1e-6, "s = {}", est[0].value_si);
}

#[test]
fn the_tumble_recovers_every_parameter_within_four_sigma() {
    // 4 sigma: outside with probability 6.3e-5 each, 0.2 % for the 42
    // estimates of the three stages at a fresh seed; the seed is fixed.
    let m = common::model(TUMBLE);
    let truth = m.truth_values();
    let r = calc::run(&m, &calc::Options::default()).unwrap();
    for st in ["accel", "gyro_bias", "gyro"] {
        let s = r.stage(st).unwrap();
        assert_eq!(s.status(), calc::engine::solve::Status::Converged, "{st}");
        for e in s.estimates() {
            let t = truth[m.slot(&e.name).unwrap()];
            let z = (e.value_si - t) / e.sigma_si.unwrap();
            assert!(z.abs() < 4.0, "{st} {}: {z:.2} sigma from the truth", e.name);
        }
    }
}

#[test]
fn a_simulated_recording_written_and_read_back_gives_the_same_run() {
    // `calc simulate --recording` writes the samples the run simulates;
    // given back with `--recording NAME=FILE`, the run sees the same data
    // (numbers written in shortest round-trip form), so its report is the
    // same but for the truth columns of a recorded run.
    let dir = std::env::temp_dir().join(format!("calc-motion-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("tumble.csv");
    let out = calc_bin().args(["simulate", TUMBLE, "--recording", "tumble"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.starts_with("t,label,ax,ay,az,gx,gy,gz\n"), "{}", &text[..60]);
    std::fs::write(&file, &text).unwrap();
    let json = |extra: &[&str]| {
        let mut c = calc_bin();
        c.args(["run", TUMBLE, "--format", "json"]).args(extra);
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let sim = json(&[]);
    let arg = format!("tumble={}", file.display());
    let read = json(&["--recording", &arg]);
    let values = |v: &serde_json::Value| -> Vec<f64> {
        v["stages"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|s| s["params"].as_array().unwrap().iter().map(|p| p["value_si"].as_f64().unwrap()))
            .collect()
    };
    assert_eq!(values(&sim), values(&read));
    std::fs::remove_dir_all(&dir).ok();
}
