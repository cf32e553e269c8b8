//! State-space stages (`state`, `d/dt`, `solve ekf`): the smoother of a
//! linear-Gaussian model equals batch least squares over the whole
//! trajectory, and the filter's errors are consistent with its covariance
//! over Monte Carlo trials (NEES and NIS within their chi-square bounds).

use calc::engine::pipeline::{self, Options};
use nalgebra::{DMatrix, DVector};

/// A constant-velocity track with position fixes and a speed sensor whose
/// bias is estimated. `d/dt` of a linear system with constant rates is
/// integrated exactly by RK4 (the transition is `[[1, dt], [0, 1]]`), and
/// the process noise adds `q^2 dt` per step to each state.
const MODEL: &str = "
model \"constant-velocity track\"
measure z : m noise 0.5 m at 10 Hz
measure y : m/s noise 0.05 m/s at 10 Hz
param bv = 0 m/s prior 1 m/s
stage track over t in 0 s .. 30 s step 0.1 s {
  state p = 0 m prior 10 m noise 0.05 m/sqrt(s)
  state v = 1 m/s prior 2 m/s noise 0.02 m/s/sqrt(s)
  d/dt p = v
  d/dt v = 0 m/s^2
  observe z ~ p
  observe y ~ v + bv
  estimate bv
  solve ekf
}
simulate {
  truth bv = 0.3 m/s
  seed 7
}
";

fn model() -> calc::Model {
    // One folder per call: the tests run in parallel and each removes its own.
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("calc-state-space-{}-{call}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("track.cal");
    std::fs::write(&file, MODEL).unwrap();
    let m = calc::load(&file).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    m
}

#[test]
fn the_smoother_equals_batch_least_squares_over_the_trajectory() {
    let m = model();
    let run = pipeline::run(&m, &Options { keep_rows: true, ..Options::default() }).unwrap();
    let st = &run.stages[0];
    let tr = st.trajectory.as_ref().unwrap();
    assert!(tr.smoothed);
    let rows = st.passes[0].rows.as_ref().unwrap();
    let nk = rows.rows.len();
    assert_eq!(nk, 301);
    // Batch least squares by first principles: unknowns x_0 .. x_{N-1}
    // (p, v) and bv; rows are the initial priors, the transitions weighted
    // by the process noise, and the measurements by their noise (0.5 m
    // and 0.05 m/s per sample: one sample of the 10 Hz noise per 0.1 s).
    let (dt, qp, qv, sz, sy) = (0.1, 0.05f64, 0.02f64, 0.5, 0.05);
    let nu = 2 * nk + 1;
    let b = 2 * nk;
    let mut info = DMatrix::<f64>::zeros(nu, nu);
    let mut rhs = DVector::<f64>::zeros(nu);
    let mut add = |coef: &[(usize, f64)], y: f64, sigma: f64| {
        for (i, a) in coef {
            rhs[*i] += a * y / (sigma * sigma);
            for (j, c) in coef {
                info[(*i, *j)] += a * c / (sigma * sigma);
            }
        }
    };
    add(&[(0, 1.0)], 0.0, 10.0);
    add(&[(1, 1.0)], 1.0, 2.0);
    add(&[(b, 1.0)], 0.0, 1.0);
    for k in 0..nk {
        let (p, v) = (2 * k, 2 * k + 1);
        let data = &rows.rows[k].data;
        add(&[(p, 1.0)], data[0], sz);
        add(&[(v, 1.0), (b, 1.0)], data[1], sy);
        if k + 1 < nk {
            add(&[(p + 2, 1.0), (p, -1.0), (v, -dt)], 0.0, qp * dt.sqrt());
            add(&[(v + 2, 1.0), (v, -1.0)], 0.0, qv * dt.sqrt());
        }
    }
    let cov = info.try_inverse().unwrap();
    let x = &cov * rhs;
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-300);
    for k in 0..nk {
        for s in 0..2 {
            let (mean, sigma) = (tr.mean[2 * k + s], tr.sigma[2 * k + s]);
            let (bm, bs) = (x[2 * k + s], cov[(2 * k + s, 2 * k + s)].sqrt());
            assert!((mean - bm).abs() <= 1e-9 * bs.max(bm.abs()), "step {k} state {s}: {mean} vs {bm}");
            assert!(rel(sigma, bs) < 1e-9, "step {k} state {s}: sigma {sigma} vs {bs}");
        }
    }
    let bv = st.values[m.slot("bv").unwrap()];
    let sbv = st.covariance.as_ref().unwrap()[(0, 0)].sqrt();
    assert!((bv - x[b]).abs() <= 1e-9 * cov[(b, b)].sqrt(), "bv {bv} vs {}", x[b]);
    assert!(rel(sbv, cov[(b, b)].sqrt()) < 1e-9, "sigma bv {sbv} vs {}", cov[(b, b)].sqrt());
}

/// The chi-square quantile by the Wilson-Hilferty approximation (accurate
/// to about 1e-3 relative at hundreds of degrees of freedom).
fn chi2_quantile(dof: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * dof);
    dof * (1.0 - a + z * a.sqrt()).powi(3)
}

#[test]
fn filter_errors_match_its_covariance_over_200_trials() {
    // Bar-Shalom, Li, Kirubarajan (2001) 5.4: over M trials, the sum of the
    // normalised estimation errors squared of an n-vector is chi2(M n) for
    // a consistent filter, and the sum of the normalised innovations
    // squared is chi2 with as many degrees of freedom as innovations.
    let m = model();
    let trials = 200;
    let bv_slot = m.slot("bv").unwrap();
    let truth_bv = m.simulate.truth[bv_slot];
    let (mut nees_end, mut nees_mid, mut nis, mut nis_dof) = (0.0, 0.0, 0.0, 0usize);
    for trial in 0..trials {
        let run = pipeline::run(&m, &Options { trial, ..Options::default() }).unwrap();
        let st = &run.stages[0];
        let tr = st.trajectory.as_ref().unwrap();
        let truth = tr.truth.as_ref().unwrap();
        let nk = tr.times.len();
        // The last step: the filtered (= smoothed) states and bv, full covariance.
        let last = nk - 1;
        let e = DVector::from_vec(vec![
            tr.mean[2 * last] - truth[2 * last],
            tr.mean[2 * last + 1] - truth[2 * last + 1],
            st.values[bv_slot] - truth_bv,
        ]);
        let p = DMatrix::from_row_slice(3, 3, &tr.last_covariance);
        nees_end += (e.transpose() * p.try_inverse().unwrap() * &e)[(0, 0)];
        // Mid-run, the smoothed position alone.
        let k = nk / 2;
        nees_mid += ((tr.mean[2 * k] - truth[2 * k]) / tr.sigma[2 * k]).powi(2);
        nis += st.verdict().chi2;
        nis_dof += st.verdict().dof;
    }
    let check = |what: &str, sum: f64, dof: f64| {
        let (lo, hi) = (chi2_quantile(dof, -1.959964), chi2_quantile(dof, 1.959964));
        assert!(sum > lo && sum < hi, "{what}: {sum} outside the 95% bounds [{lo}, {hi}] of chi2({dof})");
    };
    check("NEES at the end (p, v, bv)", nees_end, 3.0 * trials as f64);
    check("NEES of the smoothed position mid-run", nees_mid, trials as f64);
    check("NIS", nis, nis_dof as f64);
}

/// Two biases on one sensor: the run cannot tell them apart. It says so
/// (`rank_deficient`, the combination `bv - bw` by name in the report) and
/// gives no sigmas; `calc analyze` names the same direction before any run.
#[test]
fn a_run_that_cannot_separate_two_parameters_names_the_combination() {
    let text = MODEL
        .replace("param bv = 0 m/s prior 1 m/s", "param bv = 0 m/s\nparam bw = 0 m/s")
        .replace("observe y ~ v + bv", "observe y ~ v + bv + bw")
        .replace("estimate bv", "estimate bv, bw");
    let dir = std::env::temp_dir().join(format!("calc-state-space-poor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("poor.cal");
    std::fs::write(&file, text).unwrap();
    let m = calc::load(&file).unwrap();
    let run = pipeline::run(&m, &Options::default()).unwrap();
    let st = &run.stages[0];
    assert_eq!(st.status, calc::engine::solve::Status::RankDeficient);
    assert!(st.covariance.is_none());
    let null = &st.report().null_space;
    assert_eq!(null.len(), 1);
    // First principles: only bv + bw enters, so the null direction is (1, -1) / sqrt 2.
    assert!((null[0][0] + null[0][1]).abs() < 1e-6 && (null[0][0].abs() - 0.5f64.sqrt()).abs() < 1e-6, "{null:?}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_calc")).arg("run").arg(&file).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("not observable:\n    bv - bw"), "{stdout}");
    assert_eq!(out.status.code(), Some(3));
    let a = calc::study::analysis::analyze_stage(&m, 0, calc::study::analysis::At::Truth).unwrap();
    assert_eq!(a.rank, 1);
    assert!((a.unobservable[0][0] + a.unobservable[0][1]).abs() < 1e-6 * a.unobservable[0][0].abs());
    std::fs::remove_dir_all(&dir).ok();
}

/// `calc analyze` of a state-space stage bounds what the run determines:
/// on the track its bound of bv is the filter's sigma on noise-free data,
/// and `calc plot` draws the states with their sigma band.
#[test]
fn analyze_bounds_and_plot_draws_the_states() {
    let m = model();
    let a = calc::study::analysis::analyze_stage(&m, 0, calc::study::analysis::At::Truth).unwrap();
    let run = pipeline::run(&m, &Options { noise_free: true, ..Options::default() }).unwrap();
    let sigma = run.stages[0].covariance.as_ref().unwrap()[(0, 0)].sqrt();
    // bv has a prior of 1 m/s, which the bound with priors includes.
    let with = a.crlb_with_priors[0].unwrap();
    assert!((with / sigma - 1.0).abs() < 1e-6, "analyze {with} vs run {sigma}");
    assert!(a.crlb[0].unwrap() >= with);
    let dir = std::env::temp_dir().join(format!("calc-state-space-plot-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("track.cal"), MODEL).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["plot", "track.cal", "--stage", "track", "--out", "plots"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let svg = std::fs::read_to_string(dir.join("plots/track_states.svg")).unwrap();
    assert!(svg.contains("smoothed") && svg.contains("truth") && svg.contains("sigma"));
    // The HTML report shows the same states, not residuals.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_calc"))
        .args(["report", "track.cal", "--out", "report.html"])
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    assert!(html.contains("<h3>States</h3>") && !html.contains("<h3>Residuals</h3>"));
    std::fs::remove_dir_all(&dir).ok();
}

/// `calc jacobian` of a state-space stage prints the transition `[A B]`
/// and the observations' `H` at a step. First principles for the track:
/// one step of 0.1 s moves p by 0.1 v; the residuals `z - p` and
/// `y - v - bv` have derivatives -1.
#[test]
fn jacobian_prints_the_transition_and_the_observations_at_a_step() {
    let m = model();
    let t = calc::engine::filtered::jacobian_table(&m, 0, &m.truth_values(), &m.truth_values(), &[1.5]).unwrap();
    assert_eq!(t.rows, ["t=1.5s next p", "t=1.5s next v", "t=1.5s obs1[1]", "t=1.5s obs2[1]"]);
    assert_eq!(t.columns, ["p", "v", "bv"]);
    let want = [1.0, 0.1, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0, -1.0];
    for (a, b) in t.values.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{:?}", t.values);
    }
}
