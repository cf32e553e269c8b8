//! The derived Jacobians of a state-space stage: the transition's `[A B]`
//! through the four stages of the Runge-Kutta scheme, and the whitened
//! observations' `H`, checked against central finite differences at random
//! points and snapshot at one step.

mod common;
use calc::base::noise::Stream;
use calc::engine::solve::ekf::System;
use calc::engine::statespace::{Samples, Simulator, StateSpace};
use common::linearise;
use proptest::prelude::*;

/// A damped pendulum whose damping and length are estimated, seen through
/// the horizontal position of its bob with an offset: nonlinear in the
/// states and the parameters.
const MODEL: &str = "
model \"pendulum\"
const g = 9.80665 m/s^2
measure x : m noise 1 mm at 100 Hz
param c = 0.2 Hz prior 1 Hz
param l = 1 m prior 0.1 m
param b = 0 m prior 0.01 m
stage swing over t in 0 s .. 2 s step 10 ms {
  state th = 0.3 rad prior 0.1 rad noise 1e-3 rad/sqrt(s)
  state w = 0 rad/s prior 0.1 rad/s noise 1e-3 rad/s/sqrt(s)
  d/dt th = w
  d/dt w = -g / l * sin(th) - c * w
  observe x ~ l * sin(th) + b
  estimate c, l, b
  solve ekf
}
";

fn system() -> (calc::Model, StateSpace) {
    // One folder per call: the tests run in parallel and each removes its own.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("calc-ss-jac-{}-{call}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("pendulum.cal");
    std::fs::write(&file, MODEL).unwrap();
    let m = calc::load(&file).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let stream = Stream { seed: 1, stage: 0, trial: 0, pass: 0 };
    let sim = Simulator::new(&m, 0, &m.simulate.truth, stream, true).unwrap();
    let free: Vec<usize> = ["c", "l", "b"].iter().map(|n| m.slot(n).unwrap()).collect();
    let point = m.initial_values();
    let ss = StateSpace::new(&m, 0, &free, &point, &[], Samples::Simulated(Box::new(sim))).unwrap();
    (m, ss)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn transition_and_observation_jacobians_match_finite_differences(
        th in -1.5f64..1.5, w in -2.0f64..2.0, c in 0.0f64..1.0, l in 0.5f64..2.0, b in -0.01f64..0.01,
        k in 0usize..200,
    ) {
        let (_, mut ss) = system();
        for j in 0..=k {
            ss.begin(j).unwrap();
        }
        let z = vec![th, w, c, l, b];
        let n = z.len();
        let (_, phi, _, h) = linearise(&mut ss, &z);
        for col in 0..n {
            // Central differences, step 1e-6 of the variable's scale: the
            // error is of order 1e-12 here, far below the tolerance.
            let e = 1e-6 * z[col].abs().max(1.0);
            let (mut zp, mut zm) = (z.clone(), z.clone());
            zp[col] += e;
            zm[col] -= e;
            let (xp, _, rp, _) = linearise(&mut ss, &zp);
            let (xm, _, rm, _) = linearise(&mut ss, &zm);
            for i in 0..2 {
                let fd = (xp[i] - xm[i]) / (2.0 * e);
                let ad = phi[i * n + col];
                prop_assert!((fd - ad).abs() <= 1e-6 * (1.0 + ad.abs()), "A/B[{i}][{col}]: fd {fd} ad {ad}");
            }
            let fd = (rp[0] - rm[0]) / (2.0 * e);
            let ad = h[col];
            prop_assert!((fd - ad).abs() <= 1e-6 * (1.0 + ad.abs()), "H[{col}]: fd {fd} ad {ad}");
        }
    }
}

#[test]
fn transition_and_observation_jacobians_at_the_first_step() {
    let (m, mut ss) = system();
    ss.begin(0).unwrap();
    let z: Vec<f64> = ["th", "w", "c", "l", "b"].iter().map(|n| m.slots[m.slot(n).unwrap()].init).collect();
    let (x, phi, r, h) = linearise(&mut ss, &z);
    let g = |v: f64| format!("{v:.9e}");
    let mut s = String::from("columns: th w c l b (SI)\n");
    for i in 0..2 {
        let row: Vec<String> = phi[i * 5..(i + 1) * 5].iter().map(|v| g(*v)).collect();
        s += &format!("[A B] {}: next = {}  {}\n", ["th", "w"][i], g(x[i]), row.join(" "));
    }
    let row: Vec<String> = h.iter().map(|v| g(*v)).collect();
    s += &format!("H x (whitened): r = {}  {}\n", g(r[0]), row.join(" "));
    insta::assert_snapshot!(s);
}
