//! The system-level strapdown calibration (models/strapdown_system_level.cal):
//! an extended Kalman filter over the strapdown mechanisation of a
//! simulated turntable recording, with the IMU's 21 coefficients as
//! constant states; and the same method on a sequence about one axis,
//! which must name what it cannot determine.

use calc::engine::pipeline::{self, Options};
use calc::engine::solve::Status;
use calc::study::analysis::{At, analyze_stage};

const REFERENCE: &str = "models/strapdown_system_level.cal";
const ONE_AXIS: &str = "models/strapdown_one_axis.cal";

fn load(path: &str) -> calc::Model {
    calc::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path)).unwrap()
}

/// Every coefficient within 4 sigma of its truth (the bar; at 21
/// parameters a 4-sigma miss has odds of about 1 in 750 per run), rank 21
/// and a fit the chi-square test accepts.
#[test]
fn the_reference_run_recovers_every_coefficient() {
    let m = load(REFERENCE);
    let run = pipeline::run(&m, &Options::default()).unwrap();
    let st = &run.stages[0];
    assert_eq!(st.status, Status::Converged);
    assert_eq!(st.report().rank, 21);
    assert_eq!(st.free.len(), 21);
    let cov = st.covariance.as_ref().unwrap();
    for (k, s) in st.free.iter().enumerate() {
        let err = st.values[*s] - m.simulate.truth[*s];
        let sigma = cov[(k, k)].sqrt();
        assert!(err.abs() < 4.0 * sigma, "{}: error {err:e}, sigma {sigma:e}", m.slots[*s].name);
    }
}

/// The true states of a stage on a simulated recording are the equations
/// integrated at the truth over the noise-free samples. First principles:
/// the sequence ends where it started (outer and inner at 1080 deg), so
/// the attitude from the IMU to the local level frame is the identity
/// again and the velocity zero; what is left is the integration error of
/// 100 Hz samples interpolated linearly within each step.
#[test]
fn the_true_states_come_back_to_the_start() {
    let m = load(REFERENCE);
    let run = pipeline::run(&m, &Options { noise_free: true, ..Options::default() }).unwrap();
    let tr = run.stages[0].trajectory.as_ref().unwrap();
    let truth = tr.truth.as_ref().unwrap();
    let ns = tr.slots.len();
    assert_eq!(ns, 7);
    let last = &truth[truth.len() - ns..];
    let q = &last[..4];
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    // The vector part is half the attitude error: below 0.1 arcsec.
    let angle = 2.0 * (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt() / norm;
    assert!(angle < 0.1 / 206_265.0, "attitude error {} arcsec: {q:?}", angle * 206_265.0);
    assert!(last[4..].iter().all(|v| v.abs() < 1e-4), "velocity {:?}", &last[4..]);
    // On noise-free data the filter follows the truth to within its sigma.
    for k in (0..tr.times.len()).step_by(5000) {
        for i in 4..7 {
            let (e, s) = (tr.mean[k * ns + i] - truth[k * ns + i], tr.sigma[k * ns + i]);
            assert!(e.abs() < 3.0 * s, "step {k} v[{i}]: error {e:e}, sigma {s:e}");
        }
    }
}

/// `calc analyze` bounds each coefficient by the sigma the run reports:
/// both come from the filter, on noise-free and on noisy samples of the
/// same sequence (the covariance of a filter does not depend on the
/// noise drawn, only on where it linearises).
#[test]
fn analyze_bounds_are_the_run_sigmas() {
    let m = load(REFERENCE);
    let a = analyze_stage(&m, 0, At::Truth).unwrap();
    assert_eq!(a.rank, 21);
    let run = pipeline::run(&m, &Options::default()).unwrap();
    let cov = run.stages[0].covariance.as_ref().unwrap();
    for k in 0..21 {
        let (bound, sigma) = (a.crlb_with_priors[k].unwrap(), cov[(k, k)].sqrt());
        assert!((bound / sigma - 1.0).abs() < 0.02, "{}: analyze {bound:e}, run {sigma:e}", m.slots[a.free[k]].name);
    }
}

/// About one axis, z up all the while: the x and y accelerometers never
/// see gravity (their scale factors and the misalignment of y towards x
/// never act, nor do those of z towards x and y), the z accelerometer
/// sees only +g (its bias and scale factor are one number, `ba[z] + g
/// ka[z]`), and the z gyro senses no level rate but the Earth's (its
/// misalignments towards x and y make a heading drift of 0.001 deg/h,
/// which zero velocity does not show).
#[test]
fn one_axis_names_what_it_cannot_determine() {
    let m = load(ONE_AXIS);
    let a = analyze_stage(&m, 0, At::Truth).unwrap();
    assert_eq!(a.rank, 13);
    let run = pipeline::run(&m, &Options::default()).unwrap();
    let st = &run.stages[0];
    assert_eq!(st.status, Status::RankDeficient);
    assert!(st.covariance.is_none());
    let null = &st.report().null_space;
    assert_eq!(null.len(), 8);
    // The null space is a subspace (its basis is any): each direction the
    // physics says the data cannot see must lie in it, and these eight
    // span it. ba[z] and ka[z] in SI: g ka[z] + ba[z] is all the data see,
    // so that direction is (-g, 1) in (ba[z], ka[z]).
    let at = |name: &str| st.free.iter().position(|s| m.slots[*s].name == name).unwrap();
    let basis = nalgebra::DMatrix::from_fn(21, 8, |i, j| null[j][i]);
    let g = 9.7966;
    let mut wanted: Vec<(String, nalgebra::DVector<f64>)> = Vec::new();
    for single in ["ka[x]", "ka[y]", "ma[yx]", "ma[zx]", "ma[zy]", "mg[zx]", "mg[zy]"] {
        let mut v = nalgebra::DVector::zeros(21);
        v[at(single)] = 1.0;
        wanted.push((single.to_string(), v));
    }
    let mut v = nalgebra::DVector::zeros(21);
    v[at("ba[z]")] = -g;
    v[at("ka[z]")] = 1.0;
    wanted.push(("g ka[z] + ba[z]".to_string(), v));
    let svd = basis.clone().svd(true, false);
    let u = svd.u.unwrap();
    for (what, v) in &wanted {
        let v = v / v.norm();
        let off = (&v - &u * (u.transpose() * &v)).norm();
        // Within a few percent: the run decides its null space at
        // `rank_tol`, and couplings the data barely show tilt it a little
        // (ka[x] is 0.3 % off it).
        assert!(off < 0.03, "{what} is {off} outside the null space {null:?}");
    }
    let span = nalgebra::DMatrix::from_columns(&wanted.iter().map(|(_, v)| v.clone()).collect::<Vec<_>>());
    assert_eq!(span.rank(1e-9), 8);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["run", ONE_AXIS])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{stdout}");
    assert!(stdout.contains("not observable:") && stdout.contains("    ka[x]\n"), "{stdout}");
}

/// The filter's covariance of the 21 coefficients holds over Monte Carlo
/// trials: the sum of `e' P^-1 e` over 24 trials is chi-square on 504
/// degrees of freedom (its standard deviation 6 % of its mean, so a
/// covariance 10 % too small or too large shows at about 3 sigma), and
/// the mean of each coefficient's error is within 4 standard errors of
/// zero. `calc mc --trials 200` gives the per-coefficient efficiencies the
/// model's header quotes.
#[test]
fn the_covariance_holds_over_trials() {
    let m = load(REFERENCE);
    let opts = calc::study::montecarlo::McOptions { trials: 24, seed: None, threads: None, last: None, progress: None };
    let r = calc::study::montecarlo::monte_carlo(&m, &opts).unwrap();
    assert_eq!(r.failed + r.poor_fit, 0);
    let c = &r.consistency[0];
    assert_eq!((c.parameters, c.trials, c.dof), (21, 24, 504));
    assert!(c.p > 0.001, "NEES {} on average over {} trials of 21: p = {}", c.mean, c.trials, c.p);
    for p in &r.params {
        let (bias, rms) = (p.bias.unwrap(), p.rms.unwrap());
        assert!(bias.abs() < 4.0 * rms / (24f64).sqrt(), "{}: bias {bias:e}, RMS {rms:e}", p.name);
    }
}
