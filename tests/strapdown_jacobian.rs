//! The derived Jacobians of the system-level strapdown calibration
//! (models/strapdown_system_level.cal): the transition `[A B]` of the
//! mechanisation through the Runge-Kutta stages (the error dynamics of
//! attitude and velocity, by num-dual) and the zero-velocity update's `H`,
//! against central differences at random points of the recording, and an
//! insta snapshot at one step.

mod common;
use calc::engine::solve::ekf::System;
use calc::engine::statespace::{Recorded, Samples, StateSpace};
use common::linearise;
use proptest::prelude::*;
use std::sync::Arc;

fn system() -> (calc::Model, StateSpace) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/strapdown_system_level.cal");
    let m = calc::load(path).unwrap();
    let clean = Arc::new(calc::engine::motion::simulate(&m, 0, &m.simulate.truth, None).unwrap());
    let rec = Recorded::new(&m, 0, clean.clone(), Some(clean)).unwrap();
    let free = m.stages[0].estimate.clone();
    let truth = m.truth_values();
    let ss = StateSpace::new(&m, 0, &free, &truth, &[], Samples::Recording(Box::new(rec))).unwrap();
    (m, ss)
}

/// The state and parameters at step `k`: the true states there, the
/// coefficients at their truth, all moved by `d` (in units of a typical
/// size of each).
fn point(m: &calc::Model, ss: &StateSpace, k: usize, d: &[f64]) -> Vec<f64> {
    let ns = ss.n_states();
    let truth = ss.truth().unwrap();
    let mut z: Vec<f64> = truth[k * ns..(k + 1) * ns].to_vec();
    z.extend(ss.free.iter().map(|s| m.simulate.truth[*s]));
    let scale = |i: usize| {
        if i < 4 {
            1e-3
        } else if i < ns {
            0.01
        } else {
            m.slots[ss.free[i - ns]].prior_sigma.unwrap()
        }
    };
    for (i, v) in z.iter_mut().enumerate() {
        *v += d[i] * scale(i);
    }
    z
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn mechanisation_jacobians_match_finite_differences(
        k in 0usize..6000, d in proptest::collection::vec(-3.0f64..3.0, 28),
    ) {
        let (m, mut ss) = system();
        for j in 0..=k {
            ss.begin(j).unwrap();
        }
        let z = point(&m, &ss, k, &d);
        let (n, ns) = (z.len(), ss.n_states());
        let (_, phi, _, h) = linearise(&mut ss, &z);
        for col in 0..n {
            // Central differences at 1e-5 for the quaternion, 1e-4 m/s for
            // the velocity and a hundredth of each coefficient's prior:
            // the rounding (1e-16 of the states over the step) is below
            // 1e-8 and the truncation (the square of the step times third
            // derivatives, of order one for q and nil for what enters
            // linearly) below 1e-9.
            let e = if col < 4 { 1e-5 } else if col < ns { 1e-4 } else { 0.01 * m.slots[ss.free[col - ns]].prior_sigma.unwrap() };
            let (mut zp, mut zm) = (z.clone(), z.clone());
            zp[col] += e;
            zm[col] -= e;
            let (xp, _, rp, _) = linearise(&mut ss, &zp);
            let (xm, _, rm, _) = linearise(&mut ss, &zm);
            for i in 0..ns {
                let fd = (xp[i] - xm[i]) / (2.0 * e);
                let ad = phi[i * n + col];
                prop_assert!((fd - ad).abs() <= 1e-7 * (1.0 + ad.abs()), "A/B[{i}][{col}]: fd {fd} ad {ad}");
            }
            for i in 0..rp.len() {
                let fd = (rp[i] - rm[i]) / (2.0 * e);
                let ad = h[i * n + col];
                prop_assert!((fd - ad).abs() <= 1e-6 * (1.0 + ad.abs()), "H[{i}][{col}]: fd {fd} ad {ad}");
            }
        }
    }
}

/// One step in the middle of the first turn (t = 22.5 s, outer at 45 deg
/// and turning at 36 deg/s), at the true states and coefficients. By hand:
/// the velocity rows read the attitude through `C_nb(q) f` (gravity leaks
/// into East and North by the tilt, about `2 g dt` per unit of q's vector
/// part), and the zero-velocity rows are `-1 / sigma` on v (sigma 1 mm/s
/// a sample).
#[test]
fn transition_and_observation_at_one_step() {
    let (m, mut ss) = system();
    let k = 2250;
    for j in 0..=k {
        ss.begin(j).unwrap();
    }
    let z = point(&m, &ss, k, &[0.0; 28]);
    let n = z.len();
    let (x, phi, r, h) = linearise(&mut ss, &z);
    let names: Vec<String> = ss.states.iter().chain(&ss.free).map(|s| m.slots[*s].name.clone()).collect();
    let g = |v: f64| format!("{v:.6e}");
    let mut s = format!("columns (SI): {}\n", names.join(" "));
    for i in 0..ss.n_states() {
        let row: Vec<String> = phi[i * n..(i + 1) * n].iter().map(|v| g(*v)).collect();
        s += &format!("[A B] {}: next = {}\n  {}\n", names[i], g(x[i]), row.join(" "));
    }
    for i in 0..r.len() {
        let row: Vec<String> = h[i * n..(i + 1) * n].iter().map(|v| g(*v)).collect();
        s += &format!("H zupt[{}] (whitened): r = {}\n  {}\n", i + 1, g(r[i]), row.join(" "));
    }
    insta::assert_snapshot!(s);
}
