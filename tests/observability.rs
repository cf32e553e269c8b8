//! Structural facts of the reference model derived from its Jacobians
//! alone, checked against the team's independent numeric reference
//! (tests/data/reference-numbers.json, copied from shared/paper/, built with
//! numpy from model-notes.md) and first principles.

mod common;
use common::*;

const ARCSEC: f64 = std::f64::consts::PI / 648000.0;
const UG: f64 = 9.80665e-6;
const G: f64 = 9.8;

fn reference_numbers() -> serde_json::Value {
    let text = std::fs::read_to_string(path("tests/data/reference-numbers.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// Column scaling of model-notes section 5: 1 ppm for scale factors, 1 ug
/// for biases and for the K2 effect at 1 g, 1 arcsec for angles.
fn scale_for(name: &str) -> f64 {
    if name.starts_with("dK") {
        1e-6
    } else if name.starts_with("b[") {
        UG
    } else if name.starts_with("K2") {
        UG / (G * G)
    } else {
        ARCSEC
    }
}

fn scaled(t: &calc::engine::jacobian::JacobianTable) -> Vec<f64> {
    let mut v = t.values.clone();
    for r in 0..t.n_rows() {
        for c in 0..t.n_cols() {
            v[r * t.n_cols() + c] *= scale_for(&t.columns[c]);
        }
    }
    v
}

fn rank(s: &[f64]) -> usize {
    s.iter().filter(|x| **x > 1e-6 * s[0]).count()
}

#[test]
fn coarse_stage_has_rank_14_of_15_with_theta10_free() {
    let m = reference();
    let free = slots_of(&m, &["dK", "b", "beta", "theta0"]);
    let names: Vec<&str> = free.iter().map(|s| s.as_str()).collect();
    let t = jacobian_at_truth(&m, "coarse", Some(&names), None);
    assert_eq!(t.n_cols(), 15);
    let (s, v) = right_singular_vectors(t.n_rows(), t.n_cols(), &scaled(&t));
    assert_eq!(rank(&s), 14, "singular values {s:?}");
    // The reference: the null space is (beta_xz, beta_yz, theta10) = (-1, -1, +1)
    // in natural units (model-notes section 5, reference-numbers coarse15).
    let null = &v[14];
    let idx = |n: &str| t.column(n).unwrap();
    let (a, b, c) = (null[idx("beta[xz]")], null[idx("beta[yz]")], null[idx("theta0[1]")]);
    assert!((a / c + 1.0).abs() < 1e-3 && (b / c + 1.0).abs() < 1e-3, "null vector {null:?}");
    for (k, x) in null.iter().enumerate() {
        if !["beta[xz]", "beta[yz]", "theta0[1]"].contains(&t.columns[k].as_str()) {
            assert!(x.abs() < 1e-3 * c.abs(), "{} enters the null vector: {x}", t.columns[k]);
        }
    }
    // Condition number of the column-scaled matrix over the observable part.
    let reference = reference_numbers();
    let cond_ref = reference["observability"]["coarse15"]["cond_scaled_observable"].as_f64().unwrap();
    let cond = s[0] / s[13];
    assert!((cond / cond_ref - 1.0).abs() < 2e-3, "cond {cond} vs reference {cond_ref}");
}

#[test]
fn coarse_stage_as_declared_has_full_rank() {
    // theta0[1] held as the gauge: the 14 remaining unknowns are observable.
    let m = reference();
    let t = jacobian_at_truth(&m, "coarse", None, None);
    let s = singular_values(t.n_rows(), t.n_cols(), &scaled(&t));
    assert_eq!(rank(&s), 14);
}

#[test]
fn fine_stage_has_rank_12_of_18() {
    let m = reference();
    let free = slots_of(&m, &["dK", "b", "K2", "beta", "theta0"]);
    let names: Vec<&str> = free.iter().map(|s| s.as_str()).collect();
    let t = jacobian_at_truth(&m, "fine", Some(&names), None);
    assert_eq!(t.n_cols(), 18);
    let (s, v) = right_singular_vectors(t.n_rows(), t.n_cols(), &scaled(&t));
    assert_eq!(rank(&s), 12, "singular values {s:?}");
    let reference = reference_numbers();
    let cond_ref = reference["observability"]["fine_physical18"]["cond_scaled_observable"].as_f64().unwrap();
    let cond = s[0] / s[11];
    // The reference differentiates z with respect to the true parameters;
    // calc's fine residual is written in the estimated ones (compensation
    // with the current estimates, Eq. 9). The two agree to first order, so
    // the conditions agree to well under 1 %.
    assert!((cond / cond_ref - 1.0).abs() < 1e-2, "cond {cond} vs reference {cond_ref}");
    // Blind to the three gimbal offsets: their columns are zero.
    for k in 1..=3 {
        let c = t.column(&format!("theta0[{k}]")).unwrap();
        assert!((0..t.n_rows()).all(|r| t.get(r, c) == 0.0));
    }
    // ...and to the three rigid rotations of the triad: beta[xz] + beta[yz]
    // (about z), beta[zy] + beta[xy] (about y), beta[yx] + beta[zx] (about x)
    // lie in the null space (first principles: |C f| is invariant under a
    // rotation of the a-frame).
    let null: Vec<&Vec<f64>> = v[12..].iter().collect();
    for (p, q) in [("beta[xz]", "beta[yz]"), ("beta[zy]", "beta[xy]"), ("beta[yx]", "beta[zx]")] {
        let mut dir = vec![0.0; t.n_cols()];
        dir[t.column(p).unwrap()] = 1.0 / 2f64.sqrt();
        dir[t.column(q).unwrap()] = 1.0 / 2f64.sqrt();
        let in_null: f64 = null.iter().map(|n| n.iter().zip(&dir).map(|(a, b)| a * b).sum::<f64>().powi(2)).sum();
        assert!((in_null - 1.0).abs() < 1e-3, "{p} + {q} is not unobservable: projection {in_null}");
    }
}

#[test]
fn coarse_jacobian_gives_the_p_frame_gravity_projections() {
    // d N_i / d dK_i = (C f^p)_i, and d N_i / d theta0_j = K_i (C d f^p/d theta_j)_i:
    // to first order in the small angles these are Table 1's projections
    // (model-notes section 2; reference-numbers table1).
    let m = reference();
    let free = slots_of(&m, &["dK", "b", "beta", "theta0"]);
    let names: Vec<&str> = free.iter().map(|s| s.as_str()).collect();
    let t = jacobian_at_truth(&m, "coarse", Some(&names), None);
    let reference = reference_numbers();
    let table = reference["table1"].as_array().unwrap();
    assert_eq!(table.len(), 18);
    let axes = ["x", "y", "z"];
    // First-order agreement: the truth's angles are up to 40 arcsec = 2e-4 rad.
    let tol = 1e-3;
    for (p, row) in table.iter().enumerate() {
        for (i, ax) in axes.iter().enumerate() {
            let r = 3 * p + i;
            assert_eq!(t.rows[r], format!("{} N[{ax}]", p + 1));
            let f0 = row["f0_over_g"][i].as_f64().unwrap();
            let got = t.get(r, t.column(&format!("dK[{ax}]")).unwrap()) / G;
            assert!((got - f0).abs() < tol, "pos {} axis {ax}: {got} vs {f0}", p + 1);
            for j in 0..3 {
                let d = row["dfdth0_over_g"][i][j].as_f64().unwrap();
                let got = t.get(r, t.column(&format!("theta0[{}]", j + 1)).unwrap()) / G;
                assert!((got - d).abs() < tol, "pos {} axis {ax} theta{}0: {got} vs {d}", p + 1, j + 1);
            }
        }
    }
}
