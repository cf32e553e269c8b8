//! Snapshots of the derived Jacobians of the reference model at the truth:
//! the coarse and fine residuals at all 18 positions and the system-level
//! observation at t = 0, 6 h and 12 h. A changed or missing snapshot fails
//! (CI runs insta with CI=true and INSTA_UPDATE=no).

mod common;
use common::*;

#[test]
fn coarse_residual_jacobian() {
    let m = reference();
    let t = jacobian_at_truth(&m, "coarse", None, None);
    assert_eq!((t.n_rows(), t.n_cols()), (54, 14));
    insta::assert_snapshot!(snapshot_text(&t));
}

#[test]
fn fine_residual_jacobian() {
    let m = reference();
    let t = jacobian_at_truth(&m, "fine", None, None);
    assert_eq!((t.n_rows(), t.n_cols()), (18, 15));
    insta::assert_snapshot!(snapshot_text(&t));
}

#[test]
fn system_level_observation_jacobian() {
    let m = reference();
    let t = jacobian_at_truth(&m, "harmonics", None, Some(&[0.0, 6.0 * 3600.0, 12.0 * 3600.0]));
    assert_eq!((t.n_rows(), t.n_cols()), (3, 5));
    insta::assert_snapshot!(snapshot_text(&t));
}
