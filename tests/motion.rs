//! Motion between static intervals: a stage on pairs whose observations
//! integrate a parameterised rate (`rotation(... in between)`) and average
//! parameterised samples (`mean(... in prev)`), on a recording synthesised
//! here from first principles: static holds and turns about fixed axes
//! with a smooth rate profile, whose attitude is known in closed form.
//!
//! Checked: the derived Jacobian against central differences at random
//! points (proptest), a snapshot of the Jacobian at the truth, and a solve
//! that recovers the truth within 4 sigma.

mod common;
use calc::engine::data::RowSource;
use calc::engine::pipeline::{Options, Runner};
use proptest::prelude::*;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

const MODEL: &str = r#"
model "gyroscope triad from motion between static holds"

measure acc[x, y, z] : m/s^2
measure gyro[x, y, z] : 1         # raw counts

recording rec "rec.csv" {
  rate 100 Hz
  data acc = ax, ay, az
  data gyro = gx, gy, gz
}
intervals holds in rec from "holds.csv"

param bg[x, y, z] = 0
param Kg[x, y, z] = 100 s/rad     # counts per rad/s
param mg[yz, zy, zx, xz, xy, yx] = 0 rad show mrad
let Tg = [[1, -mg[yz], mg[zy]], [mg[xz], 1, -mg[zx]], [-mg[xy], mg[yx], 1]]
fn rate(raw) = Tg * inv(diag(Kg)) * (raw - bg)
fn unit(v) = v / norm(v)

stage gyro on holds pairs {
  observe turn: rotation(rate(gyro) in between) * unit(mean(acc in prev)) ~ unit(mean(acc in next)) sigma auto
  observe still: mean(rate(gyro) in prev) ~ [0, 0, 0] rad/s sigma auto
  estimate bg, Kg, mg
  solve lsq { max_iter = 30 }
}
"#;

/// The instrument the recording is synthesised from.
const BG: [f64; 3] = [3.0, -2.0, 1.5];
const KG: [f64; 3] = [105.0, 98.0, 101.0];
/// (yz, zy, zx, xz, xy, yx), rad.
const MG: [f64; 6] = [0.01, -0.02, 0.015, 0.005, -0.01, 0.02];

/// Turns between holds: axis (body frame) and angle.
fn turns() -> Vec<([f64; 3], f64)> {
    let s = 1.0 / 3f64.sqrt();
    vec![
        ([1.0, 0.0, 0.0], PI / 2.0),
        ([0.0, 1.0, 0.0], PI / 2.0),
        ([0.0, 0.0, 1.0], PI / 2.0),
        ([1.0, 0.0, 0.0], -PI / 2.0),
        ([0.0, 1.0, 0.0], PI),
        ([s, s, s], 2.0 * PI / 3.0),
        ([0.0, 0.0, 1.0], -PI / 2.0),
        ([1.0, 0.0, 0.0], PI),
        ([0.0, s * 2f64.sqrt(), s], PI / 2.0),
        ([0.0, 1.0, 0.0], -PI / 2.0),
        ([0.0, 0.0, 1.0], PI),
        ([s, -s, s], -PI / 2.0),
    ]
}

/// The language's passive `rot(u, a) = cos a I + (1 - cos a) u u' - sin a skew(u)`.
fn rot(u: [f64; 3], a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    let skew = [[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]];
    std::array::from_fn(|i| {
        std::array::from_fn(|j| if i == j { c } else { 0.0 } + (1.0 - c) * u[i] * u[j] - s * skew[i][j])
    })
}

fn mul(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| (0..3).map(|k| m[i][k] * v[k]).sum())
}

/// Deterministic standard normal draws (splitmix64 and Box-Muller).
struct Normal(u64);
impl Normal {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn next(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    }
}

/// Writes the model, a 100 Hz recording (holds of 100 samples, turns of 100
/// samples with rate `A / D (1 - cos 2 pi tau)`, which starts and ends at
/// rest) and its hold intervals into a fresh folder. `noise`: standard
/// deviations of the accelerometer (m/s^2) and gyroscope (counts) samples.
fn synthesise(name: &str, noise: (f64, f64)) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("calc-motion-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("m.cal"), MODEL).unwrap();
    // Raw = diag(K) * inv(T) * w + b.
    let t = [[1.0, -MG[0], MG[1]], [MG[3], 1.0, -MG[2]], [-MG[4], MG[5], 1.0]];
    let tinv = invert(&t);
    let raw = |w: [f64; 3]| -> [f64; 3] {
        let v = mul(&tinv, w);
        std::array::from_fn(|i| KG[i] * v[i] + BG[i])
    };
    let (hold, turn) = (100usize, 100usize);
    let dt = 0.01;
    let mut rng = Normal(7);
    let mut csv = String::from("ax,ay,az,gx,gy,gz\n");
    let mut push = |f: [f64; 3], w: [f64; 3], rng: &mut Normal| {
        let g = raw(w);
        let a: Vec<f64> = f.iter().map(|x| x + noise.0 * rng.next()).collect();
        let r: Vec<f64> = g.iter().map(|x| x + noise.1 * rng.next()).collect();
        csv.push_str(&format!("{},{},{},{},{},{}\n", a[0], a[1], a[2], r[0], r[1], r[2]));
    };
    let mut holds = String::new();
    let mut g = [0.3, -0.2, 9.79];
    let mut at = 0;
    for (k, (u, angle)) in turns().into_iter().chain([([1.0, 0.0, 0.0], 0.0)]).enumerate() {
        for _ in 0..hold {
            push(g, [0.0; 3], &mut rng);
        }
        holds.push_str(&format!("{}, {}\n", at, at + hold));
        at += hold;
        if k == turns().len() {
            break;
        }
        // The turn runs from the last hold sample (tau = 0) to the first
        // sample of the next hold (tau = 1): turn + 1 steps.
        let steps = (turn + 1) as f64;
        let d = steps * dt;
        for i in 1..=turn {
            let tau = i as f64 / steps;
            let theta = angle * (tau - (2.0 * PI * tau).sin() / (2.0 * PI));
            let w = angle / d * (1.0 - (2.0 * PI * tau).cos());
            push(mul(&rot(u, theta), g), u.map(|x| x * w), &mut rng);
        }
        at += turn;
        g = mul(&rot(u, angle), g);
    }
    std::fs::write(dir.join("rec.csv"), csv).unwrap();
    std::fs::write(dir.join("holds.csv"), holds).unwrap();
    dir
}

fn invert(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let c = |i: usize, j: usize| {
        let (r, s) = ([(1, 2), (0, 2), (0, 1)][i], [(1, 2), (0, 2), (0, 1)][j]);
        let minor = m[r.0][s.0] * m[r.1][s.1] - m[r.0][s.1] * m[r.1][s.0];
        if (i + j).is_multiple_of(2) { minor } else { -minor }
    };
    std::array::from_fn(|i| std::array::from_fn(|j| c(j, i) / det))
}

fn load(dir: &Path) -> calc::Model {
    calc::load(dir.join("m.cal")).unwrap_or_else(|e| panic!("{e}"))
}

/// Residuals and Jacobian (row-major, by every slot) of the stage at `x`.
fn evaluate(model: &calc::Model, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let free: Vec<usize> = (0..model.slots.len()).collect();
    let mut runner = Runner::new(model);
    let (mut problem, mut rows) = runner.interval_problem(0, &free, x, &Options::default()).unwrap();
    assert_eq!(rows.len(), turns().len(), "one row per pair");
    let (mut r, mut j) = (Vec::new(), Vec::new());
    problem
        .evaluate(&mut rows, x, &mut |w| {
            r.extend_from_slice(w.r);
            j.extend_from_slice(w.j);
        })
        .unwrap();
    (r, j)
}

fn truth(model: &calc::Model) -> Vec<f64> {
    let mut x = vec![0.0; model.slots.len()];
    for (k, v) in BG.iter().chain(&KG).chain(&MG).enumerate() {
        x[k] = *v;
    }
    x
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    /// The derived Jacobian (through the rotation integrator and the
    /// means) against five-point central differences of the residuals.
    #[test]
    fn jacobian_matches_finite_differences(
        db in prop::array::uniform3(-5.0f64..5.0),
        dk in prop::array::uniform3(-0.1f64..0.1),
        dm in prop::array::uniform6(-0.05f64..0.05),
    ) {
        let dir = synthesise("fd", (0.01, 0.5));
        let model = load(&dir);
        let mut x = truth(&model);
        for k in 0..3 {
            x[k] += db[k];
            x[3 + k] *= 1.0 + dk[k];
        }
        for k in 0..6 {
            x[6 + k] += dm[k];
        }
        let (r, j) = evaluate(&model, &x);
        let n = x.len();
        let m = r.len();
        // Steps of 1e-4 of each parameter's size (bias 1 count, scale
        // 100 counts per rad/s, angles 0.01 rad), not of its value, which
        // may be near zero.
        let size = |c: usize| [1.0f64, 100.0, 0.01][(c / 3).min(2)].max(x[c].abs());
        for c in 0..n {
            let h = 1e-4 * size(c);
            let mut f = Vec::new();
            for s in [-2.0, -1.0, 1.0, 2.0] {
                let mut p = x.clone();
                p[c] += s * h;
                f.push(evaluate(&model, &p).0);
            }
            let scale = (0..m).map(|i| j[i * n + c].abs()).fold(0.0, f64::max).max(1e-12);
            for i in 0..m {
                let fd = (f[0][i] - 8.0 * f[1][i] + 8.0 * f[2][i] - f[3][i]) / (12.0 * h);
                let d = j[i * n + c];
                // Relative 1e-6; entries 100 times below their column's
                    // largest, at 1e-8 of it: the residuals pass through a
                    // hundred integrator steps, whose rounding (1e-14 of
                    // them) the differences divide by h.
                prop_assert!(
                    (d - fd).abs() <= 1e-6 * d.abs().max(scale * 1e-2),
                    "row {i}, column {c}: derived {d}, differences {fd}"
                );
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// The stage's Jacobian at the truth, noise-free data, first pairs.
#[test]
fn jacobian_snapshot() {
    let dir = synthesise("snap", (0.0, 0.0));
    let model = load(&dir);
    let x = truth(&model);
    let (r, j) = evaluate(&model, &x);
    let n = x.len();
    let mut text = String::from("row");
    for s in &model.slots {
        text.push_str(&format!(" {}", s.name));
    }
    text.push('\n');
    for i in 0..12 {
        text.push_str(&format!("{i}"));
        for c in 0..n {
            // Entries at rounding level are zeros, whatever their digits.
            let v = j[i * n + c];
            text.push_str(&if v.abs() < 1e-14 { " 0".to_string() } else { format!(" {v:.6e}") });
        }
        text.push('\n');
    }
    // Noise-free data: the residuals at the truth are the integrator's
    // error only. RK4's is about (|w| h / 2)^5 / 120 per step: the half
    // turns peak at 2 pi / 1.01 s = 6.2 rad/s, 2.4e-10 per step at 100 Hz,
    // 2.4e-8 over a turn at most.
    let worst = r.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    assert!(worst < 5e-8, "residual at the truth {worst}");
    let _ = std::fs::remove_dir_all(&dir);
    insta::assert_snapshot!(text);
}

/// Solving from the initial values recovers the truth within 4 sigma.
#[test]
fn recovers_the_truth() {
    let dir = synthesise("solve", (0.01, 0.5));
    let model = load(&dir);
    let res = calc::run(&model, &calc::Options::default()).unwrap_or_else(|e| panic!("{e}"));
    let x = truth(&model);
    let stage = res.stage("gyro").unwrap();
    assert!(stage.status().ok(), "status {:?}", stage.status());
    for e in stage.estimates() {
        let s = model.slot(&e.name).unwrap();
        let z = (e.value_si - x[s]) / e.sigma_si.unwrap();
        assert!(z.abs() < 4.0, "{}: {} vs truth {} ({z:.2} sigma)", e.name, e.value, x[s]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Pairs need intervals in time order: a file listing them otherwise is a
/// data error that names the two intervals, not a silent empty motion.
#[test]
fn pairs_of_intervals_out_of_order_are_an_error() {
    let dir = synthesise("order", (0.0, 0.0));
    let holds = std::fs::read_to_string(dir.join("holds.csv")).unwrap();
    let mut lines: Vec<&str> = holds.lines().collect();
    lines.swap(2, 3);
    std::fs::write(dir.join("holds.csv"), lines.join("\n") + "\n").unwrap();
    let model = load(&dir);
    let err = calc::run(&model, &calc::Options::default()).map(|_| ()).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("overlap or are out of order"), "{text}");
    // Intervals are labelled in file order: the third line (now 600..700)
    // is `3`, the fourth (400..500) is `4`.
    assert!(text.contains("`3` (samples 600..700) and `4` (samples 400..500)"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}
