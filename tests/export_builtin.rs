//! The built-in export formats, each read back the way its tool reads it:
//! imu_tk's calibrated-triad file as `CalibratedTriad_::load` does (`file >>
//! mat[i]`, nine, nine and three numbers, row-major), Kalibr's `imu.yaml`
//! with PyYAML's `safe_load` and the checks of Kalibr's `ImuParameters`
//! (kalibr_common/ConfigReader.py).

mod common;

use common::{calc, stderr, stdout};
use std::path::PathBuf;

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("calc-export-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn file(&self, name: &str) -> String {
        self.0.join(name).to_str().unwrap().to_string()
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn ok(o: &std::process::Output) {
    assert_eq!(o.status.code(), Some(0), "{}", stderr(o));
}

/// `CalibratedTriad_::load`: whitespace-separated numbers read with `>>`,
/// the misalignment and scale matrices row-major, then the bias.
fn imu_tk_load(text: &str) -> ([[f64; 3]; 3], [[f64; 3]; 3], [f64; 3]) {
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap_or_else(|_| panic!("`{t}`"))).collect();
    assert_eq!(v.len(), 21, "{text}");
    let m = |o: usize| [[v[o], v[o + 1], v[o + 2]], [v[o + 3], v[o + 4], v[o + 5]], [v[o + 6], v[o + 7], v[o + 8]]];
    (m(0), m(9), [v[18], v[19], v[20]])
}

fn param(cal: &serde_json::Value, name: &str) -> f64 {
    cal["params"].as_array().unwrap().iter().find(|p| p["name"] == name).unwrap()["value_si"].as_f64().unwrap()
}

/// The corrected samples `calc apply` writes, by column.
fn applied(csv: &str, col: &str) -> Vec<[f64; 3]> {
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = head.iter().position(|h| h.starts_with(&format!("{col}[x]"))).unwrap();
    lines
        .map(|l| {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap_or(f64::NAN)).collect();
            [f[k], f[k + 1], f[k + 2]]
        })
        .collect()
}

fn raw(path: &str) -> Vec<[f64; 3]> {
    use std::io::Read;
    let mut s = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(common::path(path)).unwrap()).read_to_string(&mut s).unwrap();
    s.lines()
        .map(|l| {
            let f: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            [f[1], f[2], f[3]]
        })
        .collect()
}

/// imu_tk.cal's two triads exported and loaded as imu_tk loads them: the
/// matrices are the model's (T from yz, zy, zx; the scale 1/K; the bias),
/// and imu_tk's `unbiasNormalize`, T K (x - b), of every raw sample equals
/// what `calc apply` writes through the model's `correct` equations.
#[test]
fn imu_tk_triads_read_back_as_imu_tk_loads_them() {
    let dir = Dir::new("imutk");
    let cal = dir.file("xsens.json");
    ok(&calc(&["run", "models/peers/imu_tk.cal", "--save", &cal]));
    let c: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    let out = dir.file("acc.calib");
    ok(&calc(&[
        "export",
        &cal,
        "--to",
        "imu_tk",
        "--map",
        "misalignment=T,scale=inv(diag(K)) in m/s^2,bias=b",
        "--out",
        &out,
    ]));
    let text = std::fs::read_to_string(&out).unwrap();
    // The layout of CalibratedTriad_::save: 3 rows, blank, 3 rows, blank, 3 rows, blank.
    let lines: Vec<&str> = text.split('\n').collect();
    assert_eq!(lines.len(), 13, "{text:?}");
    for k in [3, 7, 11, 12] {
        assert_eq!(lines[k], "", "{text}");
    }
    let (t, k, b) = imu_tk_load(&text);
    let (yz, zy, zx) = (param(&c, "yz"), param(&c, "zy"), param(&c, "zx"));
    assert_eq!(t, [[1.0, -yz, zy], [0.0, 1.0, -zx], [0.0, 0.0, 1.0]]);
    for i in 0..3 {
        let l = ["x", "y", "z"][i];
        // calc inverts diag(K) as a matrix: within an ulp of 1 / K.
        let want = 1.0 / param(&c, &format!("K[{l}]"));
        assert!((k[i][i] - want).abs() <= 2.0 * f64::EPSILON * want, "{} against {want}", k[i][i]);
        assert_eq!(b[i], param(&c, &format!("b[{l}]")));
    }
    assert_eq!([k[0][1], k[0][2], k[1][0], k[1][2], k[2][0], k[2][1]], [0.0; 6]);
    let corrected = |name: &str, rec: &str| applied(&apply_one(&cal, name, rec), name);
    check_normalize(&t, &k, &b, &raw("tests/data/imu_tk_xsens/xsens_acc.mat.gz"), &corrected("acc_cal", "xsens"));

    // calc noise of the corrected output: the white noise in m/s^2 is the
    // raw one over the scale, to 1 % (the misalignments mix in a few mrad
    // of the other axes).
    let o = calc(&[
        "noise",
        "models/peers/imu_tk.cal",
        "--calibration",
        &cal,
        "--channel",
        "acc_cal",
        "--channel",
        "acc",
        "--to",
        "50",
        "--format",
        "json",
    ]);
    ok(&o);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let white = |name: &str| {
        let s = v["recordings"][0]["series"].as_array().unwrap().iter().find(|s| s["name"] == name).unwrap();
        s["white"]["value_si"].as_f64().unwrap()
    };
    let ratio = white("acc_cal[x]") / (white("acc[x]") / param(&c, "K[x]"));
    assert!((ratio - 1.0).abs() < 0.01, "{ratio}");

    // The gyroscope: a full misalignment.
    let out = dir.file("gyro.calib");
    ok(&calc(&[
        "export",
        &cal,
        "--to",
        "imu_tk",
        "--map",
        "misalignment=Tg",
        "--map",
        "scale=inv(diag(Kg)) in rad/s",
        "--map",
        "bias=bg",
        "--out",
        &out,
    ]));
    let (t, k, b) = imu_tk_load(&std::fs::read_to_string(&out).unwrap());
    let mg = |n: &str| param(&c, &format!("mg[{n}]"));
    assert_eq!(t, [[1.0, -mg("yz"), mg("zy")], [mg("xz"), 1.0, -mg("zx")], [-mg("xy"), mg("yx"), 1.0]]);
    check_normalize(
        &t,
        &k,
        &b,
        &raw("tests/data/imu_tk_xsens/xsens_gyro.mat.gz"),
        &corrected("gyro_cal", "xsens_gyro"),
    );
}

/// What `calc apply` writes for one `correct` declaration of imu_tk.cal
/// over one recording, through the library (the command applies every
/// correction of a model to one raw file, and imu_tk.cal's two read two).
fn apply_one(cal: &str, correction: &str, recording: &str) -> String {
    let mut model = common::model("models/peers/imu_tk.cal");
    model.corrections.retain(|c| c.name == correction);
    let file = calc::out::calfile::CalFile::parse(&std::fs::read_to_string(cal).unwrap()).unwrap();
    let values = file.values_for(&model).unwrap();
    let ri = model.recordings.iter().position(|r| r.name == recording).unwrap();
    let mut sources = model.sources.clone();
    let samples = calc::engine::recording::load(&model, ri, &model.recordings[ri].path, &mut sources).unwrap();
    calc::out::apply::apply(&model, &values, &samples).unwrap()
}

/// imu_tk's `unbiasNormalize`: (T K) (x - b), against calc apply.
fn check_normalize(t: &[[f64; 3]; 3], k: &[[f64; 3]; 3], b: &[f64; 3], raw: &[[f64; 3]], cal: &[[f64; 3]]) {
    assert_eq!(raw.len(), cal.len());
    let mut tk = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            tk[i][j] = (0..3).map(|l| t[i][l] * k[l][j]).sum();
        }
    }
    let mut worst = 0.0f64;
    for (x, want) in raw.iter().zip(cal) {
        for i in 0..3 {
            let got: f64 = (0..3).map(|j| tk[i][j] * (x[j] - b[j])).sum();
            let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-3);
            worst = worst.max((got - want[i]).abs() / scale);
        }
    }
    assert!(worst < 1e-12, "imu_tk's normalisation differs from calc apply by {worst:e}");
}

#[test]
fn imu_tk_mapping_errors_are_command_line_errors() {
    let dir = Dir::new("imutk-bad");
    let cal = dir.file("xsens.json");
    ok(&calc(&["run", "models/peers/imu_tk.cal", "--save", &cal]));
    let cases: [(&[&str], &str); 5] = [
        (&["--map", "misalignment=T,scale=inv(diag(K)) in m/s^2"], "needs --map bias=EXPR"),
        (&["--map", "misalignment=T,scale=K in s^2/m,bias=b,offset=b"], "imu_tk's file holds"),
        (&["--map", "misalignment=Tq,scale=inv(diag(K)) in m/s^2,bias=b"], "did you mean `T`?"),
        (&["--map", "misalignment=T,scale=inv(diag(K)),bias=b"], "say which unit"),
        (&["--map", "misalignment=b,scale=inv(diag(K)) in m/s^2,bias=b"], "nothing"),
    ];
    for (args, want) in cases {
        let mut a = vec!["export", cal.as_str(), "--to", "imu_tk"];
        a.extend_from_slice(args);
        let o = calc(&a);
        if want == "nothing" {
            // A vector of 3 is a diagonal matrix: accepted.
            ok(&o);
            continue;
        }
        assert_eq!(o.status.code(), Some(64), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }
    let o = calc(&["export", &cal, "--to", "imu_tk", "--map", "misalignment=T,scale=inv(diag(K)) in m/s^2,bias=yz"]);
    assert_eq!(o.status.code(), Some(64), "{}", stderr(&o));
    assert!(stderr(&o).contains("bias is a vector of 3, not a scalar"), "{}", stderr(&o));
    let o = calc(&["export", &cal, "--to", "nope"]);
    assert_eq!(o.status.code(), Some(64));
    assert!(stderr(&o).contains("imu_tk, kalibr"), "{}", stderr(&o));
}

/// A synthetic six-channel recording in SI at 200 Hz: per sample, white
/// noise of standard deviation `sigma` plus a random walk of steps `q`,
/// so that (first principles) N = sigma / sqrt(200) and K = q sqrt(200).
fn synthetic(dir: &Dir) -> (String, [f64; 4]) {
    use calc::base::noise::Stream;
    let rate = 200.0f64;
    let n = 1usize << 17;
    let (sa, qa, sw, qw) = (0.01, 1e-4 / rate.sqrt(), 0.002, 2e-5 / rate.sqrt());
    let s = Stream { seed: 5, stage: 0, trial: 0, pass: 0 };
    let mut walk = [0.0; 6];
    let mut text = String::from("ax,ay,az,wx,wy,wz\n");
    for i in 0..n as u64 {
        let mut row = Vec::new();
        for c in 0..6u64 {
            let (sig, q) = if c < 3 { (sa, qa) } else { (sw, qw) };
            walk[c as usize] += q * s.normal(i, 2 * c + 1);
            row.push(format!("{}", sig * s.normal(i, 2 * c) + walk[c as usize]));
        }
        text.push_str(&row.join(","));
        text.push('\n');
    }
    std::fs::write(dir.0.join("imu.csv"), text).unwrap();
    std::fs::write(dir.0.join("all.csv"), format!("0, {n}\n")).unwrap();
    let model = r#"model "synthetic IMU for the Kalibr export"
measure a[x, y, z] : m/s^2 noise 0.01 m/s^2 at 200 Hz
measure w[x, y, z] : rad/s
recording imu "imu.csv" {
  rate 200 Hz
  data a = ax, ay, az
  data w = wx, wy, wz
}
intervals all in imu from "all.csv"
param m[x, y, z] = 0 m/s^2
stage mean on all {
  set m = mean(a in 1)
}
"#;
    std::fs::write(dir.0.join("imu.cal"), model).unwrap();
    (dir.file("imu.cal"), [sa / rate.sqrt(), 1e-4, sw / rate.sqrt(), 2e-5])
}

/// Kalibr's reader, run by Python: PyYAML's safe_load and the checks and
/// accessors of kalibr_common's ImuParameters (update rate, noise densities
/// and random walks positive, rostopic a string), printed as JSON.
const KALIBR_READER: &str = r#"
import json, math, sys, yaml
data = yaml.safe_load(open(sys.argv[1]))
def check(nd, rw, what):
    if not isinstance(nd, float) or nd <= 0.0: raise RuntimeError("invalid %s_noise_density" % what)
    if not isinstance(rw, float) or rw <= 0.0: raise RuntimeError("invalid %s_random_walk" % what)
if not isinstance(data["rostopic"], str): raise RuntimeError("rostopic has to be a string")
if data["update_rate"] <= 0.0: raise RuntimeError("invalid update_rate")
for w in ["accelerometer", "gyroscope"]:
    check(data[w + "_noise_density"], data[w + "_random_walk"], w)
    data[w + "_discrete"] = data[w + "_noise_density"] / math.sqrt(1.0 / data["update_rate"])
print(json.dumps(data))
"#;

fn kalibr_read(path: &str) -> serde_json::Value {
    // `.ci/run` sets CALC_PYTHON to a virtual environment with PyYAML from
    // PyPI; elsewhere the machine's python3 (which needs PyYAML).
    let python = std::env::var("CALC_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let o = std::process::Command::new(&python)
        .args(["-c", KALIBR_READER, path])
        .output()
        .unwrap_or_else(|e| panic!("{python} runs (the Kalibr read-back test needs python3 with PyYAML): {e}"));
    assert!(o.status.success(), "Kalibr's reader refused the file: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn kalibr_imu_yaml_reads_back_as_kalibr_reads_it() {
    let dir = Dir::new("kalibr");
    let (model, truth) = synthetic(&dir);
    let cal = dir.file("cal.json");
    ok(&calc(&["run", &model, "--save", &cal]));
    let o = calc(&["noise", &model, "--format", "json"]);
    ok(&o);
    let noise = dir.file("noise.json");
    std::fs::write(&noise, stdout(&o)).unwrap();
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let out = dir.file("imu.yaml");
    ok(&calc(&[
        "export",
        &cal,
        "--to",
        "kalibr",
        "--map",
        "accelerometer=a,gyroscope=w",
        "--noise",
        &noise,
        "--value",
        "rostopic=/imu/data",
        "--out",
        &out,
    ]));
    let y = kalibr_read(&out);
    assert_eq!(y["rostopic"], "/imu/data");
    assert_eq!(y["update_rate"], 200.0);
    // Each value is the largest of the triad's three, exactly (the YAML
    // holds the shortest text of each double).
    let series = report["recordings"][0]["series"].as_array().unwrap();
    let largest = |group: &str, term: &str| {
        series.iter().filter(|s| s["group"] == group).map(|s| s[term]["value_si"].as_f64().unwrap()).fold(0.0, f64::max)
    };
    assert_eq!(y["accelerometer_noise_density"].as_f64().unwrap(), largest("a", "white"));
    assert_eq!(y["accelerometer_random_walk"].as_f64().unwrap(), largest("a", "walk"));
    assert_eq!(y["gyroscope_noise_density"].as_f64().unwrap(), largest("w", "white"));
    assert_eq!(y["gyroscope_random_walk"].as_f64().unwrap(), largest("w", "walk"));
    // And near the truth the data were made with: the densities to 2 %
    // (each determined to 0.3 %; the largest of three sits a little high),
    // the random walks, from a few octaves of few clusters, to 40 %.
    let near = |got: f64, want: f64, tol: f64| assert!((got / want - 1.0).abs() < tol, "{got} against {want}");
    near(y["accelerometer_noise_density"].as_f64().unwrap(), truth[0], 0.02);
    near(y["accelerometer_random_walk"].as_f64().unwrap(), truth[1], 0.4);
    near(y["gyroscope_noise_density"].as_f64().unwrap(), truth[2], 0.02);
    near(y["gyroscope_random_walk"].as_f64().unwrap(), truth[3], 0.4);
    // The default topic.
    let out2 = dir.file("imu2.yaml");
    ok(&calc(&[
        "export",
        &cal,
        "--to",
        "kalibr",
        "--map",
        "accelerometer=a",
        "--map",
        "gyroscope=w",
        "--noise",
        &noise,
        "--out",
        &out2,
    ]));
    assert_eq!(kalibr_read(&out2)["rostopic"], "/imu0");

    // Refused: a triad in the wrong unit, a role left out, an unknown
    // value, and the model's `noise` alone (white noise, no random walk).
    let cases: [(&[&str], i32, &str); 4] = [
        (
            &["--map", "accelerometer=w,gyroscope=a", "--noise", &noise],
            64,
            "writes the white noise of `accelerometer` in m/s^2/sqrt(Hz)",
        ),
        (&["--map", "accelerometer=a", "--noise", &noise], 64, "needs --map gyroscope=NAME"),
        (&["--map", "accelerometer=a,gyroscope=w", "--noise", &noise, "--value", "topic=/x"], 64, "takes rostopic"),
        (&["--map", "accelerometer=a,gyroscope=w"], 2, "no --noise file has a result for `w`"),
    ];
    for (args, code, want) in cases {
        let mut a = vec!["export", cal.as_str(), "--to", "kalibr"];
        a.extend_from_slice(args);
        let o = calc(&a);
        assert_eq!(o.status.code(), Some(code), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    }
}
