//! `calc noise`'s Allan deviation and noise fit: against allantools on a
//! real recording, and against first principles on white noise and a
//! random walk.

mod common;

use calc::base::noise::Stream;
use calc::study::allan::{self, Source};

/// allantools 2024.06 on the first 50 s of the Xsens accelerometer x
/// column (tests/data/allan/README.md says how it was made).
#[test]
fn matches_allantools_to_1e9_relative() {
    let text = std::fs::read_to_string(common::path("tests/data/allan/xsens_acc_x_50s.csv")).unwrap();
    let rows: Vec<(usize, f64, f64, usize)> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with("m,"))
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[0].parse().unwrap(), f[1].parse().unwrap(), f[2].parse().unwrap(), f[3].parse().unwrap())
        })
        .collect();
    assert_eq!(rows.len(), 16);
    let model = common::model("models/peers/imu_tk.cal");
    let ri = model.recordings.iter().position(|r| r.name == "xsens").unwrap();
    let mut sources = model.sources.clone();
    let samples = calc::engine::recording::load(&model, ri, &model.recordings[ri].path, &mut sources).unwrap();
    let range = allan::window(&samples, None, Some(50.0)).unwrap();
    assert_eq!(range, 0..5001);
    let ch = model.channels.iter().position(|c| c.name == "acc").unwrap();
    let y = samples.channels.iter().find(|(c, _)| *c == ch).unwrap().1[0][range.clone()].to_vec();
    let rate = allan::rate_of(&samples.time.as_ref().unwrap()[range], 0).unwrap();
    let ms: Vec<usize> = rows.iter().map(|r| r.0).collect();
    let points = allan::oadev(&y, rate, &ms).unwrap();
    for (p, (m, tau, adev, n)) in points.iter().zip(&rows) {
        assert_eq!(p.m, *m);
        assert_eq!(p.terms, *n, "m = {m}");
        assert!((p.tau - tau).abs() <= 1e-12 * tau, "m = {m}: tau {} against {tau}", p.tau);
        let rel = (p.adev - adev).abs() / adev;
        assert!(rel <= 1e-9, "m = {m}: adev {} against allantools {adev} (relative {rel:e})", p.adev);
    }
    // And the octave grid calc noise uses is the allantools octave grid up
    // to N / 4: 1 .. 1024 for 5001 samples.
    assert_eq!(allan::octave_grid(5001), vec![1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]);
}

/// Standard normal samples from calc's counter-based generator.
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let s = Stream { seed, stage: 0, trial: 0, pass: 0 };
    (0..n as u64).map(|i| s.normal(i, 0)).collect()
}

/// First principles: white noise of standard deviation sigma at rate r
/// has ADEV(tau) = sigma / sqrt(tau r) (the averages of m = tau r samples
/// have variance sigma^2 / m, and ADEV^2 is half the variance of the
/// difference of two: sigma^2 / m). Every point lies within 3 of its
/// standard deviations, the fit finds white noise and no random walk, and
/// N = sigma / sqrt(r).
#[test]
fn white_noise_gives_sigma_over_sqrt_tau_rate() {
    let (sigma, rate, n) = (0.5, 100.0, 1 << 16);
    let y: Vec<f64> = normals(7, n).into_iter().map(|v| sigma * v).collect();
    let a = allan::analyse(&y, rate).unwrap();
    assert_eq!(a.points.len(), 15); // m = 1 .. 2^14 = N / 4
    for p in &a.points {
        let expected = sigma / (p.tau * rate).sqrt();
        let z = (p.adev / expected - 1.0) / p.rel_sigma;
        assert!(z.abs() < 3.0, "tau {}: adev {} against {expected} ({z:.2} sigma)", p.tau, p.adev);
    }
    let w = a.fit.white.as_ref().expect("white noise is found");
    let truth = sigma / rate.sqrt();
    assert!((w.value - truth).abs() < 3.0 * w.sigma, "N {} +- {} against {truth}", w.value, w.sigma);
    assert!(w.sigma / w.value < 0.02, "N is determined to {:.3}", w.sigma / w.value);
    assert!(a.fit.walk.is_none(), "{:?}", a.fit.walk);
}

/// First principles: a random walk y_k = q (w_1 + ... + w_k) has, for
/// clusters of m samples, ADEV^2 = q^2 (2 m^2 + 1) / (6 m) (the difference
/// of two adjacent cluster means weighs the steps of the first cluster by
/// (i - 1) / m and of the second by (m - i + 1) / m), which tends to
/// K^2 tau / 3 with K = q sqrt(rate): slope +1/2. Every point lies within 3
/// standard deviations of it, the local slopes from m = 4 on are within
/// 0.1 of +1/2, and the fitted K is q sqrt(rate) within 3 sigma.
#[test]
fn random_walk_gives_the_plus_half_slope() {
    let (q, rate, n) = (0.01, 50.0, 1 << 15);
    let mut acc = 0.0;
    let y: Vec<f64> = normals(11, n)
        .into_iter()
        .map(|v| {
            acc += q * v;
            acc
        })
        .collect();
    let a = allan::analyse(&y, rate).unwrap();
    for p in &a.points {
        let m = p.m as f64;
        let expected = (q * q * (2.0 * m * m + 1.0) / (6.0 * m)).sqrt();
        let z = (p.adev / expected - 1.0) / p.rel_sigma;
        assert!(z.abs() < 3.0, "m {}: adev {} against {expected} ({z:.2} sigma)", p.m, p.adev);
    }
    let slopes = allan::slopes(&a.points);
    for (p, s) in a.points.iter().zip(&slopes).filter(|(p, _)| p.m >= 4 && p.clusters >= 64) {
        assert!((s - 0.5).abs() < 0.1, "slope {s} at m {}", p.m);
    }
    let k = a.fit.walk.as_ref().expect("a random walk is found");
    let truth = q * rate.sqrt();
    assert!((k.value - truth).abs() < 3.0 * k.sigma, "K {} +- {} against {truth}", k.value, k.sigma);
    assert!(a.fit.white.is_none(), "{:?}", a.fit.white);
}

/// The sum of the two: the fit separates them, each on its own part of the
/// curve, and the bias instability sits at the flat bottom between them
/// (which for white noise plus a random walk alone is no flicker floor:
/// B is then only the depth of the minimum, as IEEE Std 952 reads it).
#[test]
fn white_noise_and_random_walk_are_told_apart() {
    let (sigma, q, rate, n) = (1.0, 0.002, 100.0, 1 << 17);
    let w = normals(21, n);
    let mut acc = 0.0;
    let y: Vec<f64> = normals(22, n)
        .into_iter()
        .zip(&w)
        .map(|(v, wv)| {
            acc += q * v;
            acc + sigma * wv
        })
        .collect();
    let a = allan::analyse(&y, rate).unwrap();
    let white = a.fit.white.as_ref().expect("white");
    let walk = a.fit.walk.as_ref().expect("walk");
    let (n_true, k_true) = (sigma / rate.sqrt(), q * rate.sqrt());
    assert!((white.value - n_true).abs() < 3.0 * white.sigma, "N {} against {n_true}", white.value);
    assert!((walk.value - k_true).abs() < 3.0 * walk.sigma, "K {} against {k_true}", walk.value);
    assert!(white.tau_to < walk.tau_from);
    let b = a.fit.instability.as_ref().expect("a flat bottom");
    assert!(white.tau_to < b.tau_from && b.tau_to < walk.tau_from);
}

/// The model-level entry point cuts the window and names the series.
#[test]
fn a_recording_stretch_is_analysed_by_channel() {
    let model = common::model("models/peers/mpu6050_tedaldi.cal");
    let mut sources = model.sources.clone();
    let samples = calc::engine::recording::load(&model, 0, &model.recordings[0].path, &mut sources).unwrap();
    // 100 Hz declared: samples 150 .. 3600 are 1.5 s .. 36 s.
    let range = allan::window(&samples, Some(1.5), Some(36.0)).unwrap();
    assert_eq!(range, 150..3600);
    let srcs: Vec<Source> = (0..3).map(|component| Source::Channel { channel: 0, component }).collect();
    let r = allan::analyse_recording(&model, 0, &samples, range, &srcs, None).unwrap();
    assert_eq!(r.rate, 100.0);
    let names: Vec<&str> = r.series.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["acc[x]", "acc[y]", "acc[z]"]);
    assert!(allan::window(&samples, Some(200.0), None).is_err());
}

/// `calc noise` on the Xsens recording's initial still period: the JSON
/// document, the SVG, the lines to paste (which check as model text), and
/// bad requests refused with their exit codes.
#[test]
fn calc_noise_on_the_xsens_still_start() {
    use common::{calc, stderr, stdout};
    let dir = std::env::temp_dir().join(format!("calc-noise-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let svg = dir.join("xsens.svg");
    let svg_s = svg.to_str().unwrap();
    let o = calc(&["noise", "models/peers/imu_tk.cal", "--to", "50s", "--format", "json", "--svg", svg_s]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["format"], "calc-noise");
    let recs = v["recordings"].as_array().unwrap();
    assert_eq!(recs.len(), 2);
    assert_eq!(recs[0]["name"], "xsens");
    assert_eq!(recs[0]["samples"], 5001);
    let x = &recs[0]["series"][0];
    assert_eq!(x["name"], "acc[x]");
    // The first point is allantools' m = 1 value (tests/data/allan).
    let a1 = x["points"][0]["adev"].as_f64().unwrap();
    assert!((a1 - 3.1877578327093796).abs() < 1e-9 * a1, "{a1}");
    // N * sqrt(rate) is the per-sample sigma; for white noise it is the
    // standard deviation of the samples, 3.342 counts over these 50 s
    // (numpy's std of the column): the Xsens noise is nearly white there.
    let sigma = x["sample_sigma"].as_f64().unwrap();
    assert!((sigma / 3.342 - 1.0).abs() < 0.01, "{sigma}");
    let lines: Vec<&str> = v["noise_lines"].as_array().unwrap().iter().map(|l| l.as_str().unwrap()).collect();
    assert_eq!(lines.len(), 2);
    assert!(lines[0].starts_with("noise 3.33 at 100.01 Hz"), "{lines:?}");
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains(calc::out::plot::MARKER) && text.contains("acc[x]") && text.contains("gyro[z]"));
    // The lines paste into a model.
    let m = dir.join("pasted.cal");
    std::fs::write(&m, format!("measure a[x, y, z] : 1\n  {}\n", lines[0])).unwrap();
    let o = calc(&["check", m.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // One component of one channel.
    let o = calc(&["noise", "models/peers/imu_tk.cal", "--channel", "gyro[y]", "--to", "50", "--format", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["recordings"].as_array().unwrap().len(), 1);
    assert_eq!(v["recordings"][0]["series"].as_array().unwrap().len(), 1);
    // Bad requests.
    let cases: [(&[&str], i32, &str); 6] = [
        (&["--channel", "acx"], 64, "did you mean `acc`?"),
        (&["--channel", "acc[w]"], 64, "has no component `w`"),
        (&["--channel", "acc_cal"], 64, "give --calibration"),
        (&["--from", "20", "--to", "10"], 64, "must be after --from"),
        (&["--from", "900"], 2, "no samples of"),
        (&["--recording", "xsen"], 64, "did you mean `xsens`?"),
    ];
    for (args, code, want) in cases {
        let mut a = vec!["noise", "models/peers/imu_tk.cal"];
        a.extend_from_slice(args);
        let o = calc(&a);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }
    // A file calc did not write is not replaced by --svg.
    let mine = dir.join("mine.svg");
    std::fs::write(&mine, "<svg/>").unwrap();
    let o = calc(&["noise", "models/peers/imu_tk.cal", "--to", "50", "--svg", mine.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&mine).unwrap(), "<svg/>");
    let _ = std::fs::remove_dir_all(&dir);
}
