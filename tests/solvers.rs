//! The backends on small problems whose answers are known in closed form,
//! each written as a `.cal` model with its data, so the whole stack (check,
//! tapes, whitening, solver, pipeline) is exercised.

mod common;
use calc::Model;
use calc::base::source::Sources;
use calc::engine::data::Table;
use calc::engine::pipeline::{Options, RunResult, run};
use calc::engine::solve::Status;

fn model(text: &str) -> Model {
    let l = calc::lang::loader::load_str("t.cal", text, &common::path("tests"));
    match l.result {
        Ok(m) => m,
        Err(d) => panic!("{}", calc::base::diagnostic::render_all(&d, &l.sources)),
    }
}

fn data(m: &Model, stage: &str, csv: &str) -> Vec<Table> {
    let mut sources = Sources::new();
    let id = sources.add("d.csv", "d.csv", csv);
    let si = m.stage(stage).unwrap();
    match calc::engine::datafile::parse_csv(m, si, &mut sources, id, csv, &mut Vec::new()) {
        Ok(t) => t,
        Err(d) => panic!("{}", calc::base::diagnostic::render_all(&d, &sources)),
    }
}

fn run_with(m: &Model, stage: &str, csv: &str) -> RunResult {
    let mut opts = Options::default();
    opts.data.insert(m.stage(stage).unwrap(), data(m, stage, csv));
    run(m, &opts).expect("runs")
}

const LINE: &str = "
control u : 1
param a = 0
param b = 0
measure y : ppm = a + b * u noise 1 ppm at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2  4: 3  5: 4 }
stage fit on pts dwell 1 s {
  observe y
  estimate a, b
  solve SOLVER
}
";

/// The data of the line fit and its least-squares answer from the normal
/// equations (first principles).
const LINE_DATA: &str = "label,u,y\n1,0,1.1\n2,1,2.9\n3,2,5.2\n4,3,6.8\n5,4,9.1\n";

fn line_answer() -> (f64, f64, f64, f64) {
    let u = [0.0, 1.0, 2.0, 3.0, 4.0];
    let y = [1.1, 2.9, 5.2, 6.8, 9.1];
    let n = 5.0;
    let (su, sy, suu, suy): (f64, f64, f64, f64) =
        (u.iter().sum(), y.iter().sum(), u.iter().map(|x| x * x).sum(), u.iter().zip(&y).map(|(a, b)| a * b).sum());
    let det = n * suu - su * su;
    let b = (n * suy - su * sy) / det;
    let a = (sy - b * su) / n;
    // Covariance (sigma = 1 ppm): inverse of [[n, su], [su, suu]] times 1e-12.
    (a, b, (suu / det).sqrt() * 1e-6, (n / det).sqrt() * 1e-6)
}

#[test]
fn lsq_fits_a_line() {
    let m = model(&LINE.replace("SOLVER", "lsq"));
    let r = run_with(&m, "fit", LINE_DATA);
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    let (a, b, sa, sb) = line_answer();
    let (ia, ib) = (m.slot("a").unwrap(), m.slot("b").unwrap());
    // Values are in SI: the data were in ppm.
    assert!((s.values[ia] - a * 1e-6).abs() < 1e-15, "{} vs {}", s.values[ia], a * 1e-6);
    assert!((s.values[ib] - b * 1e-6).abs() < 1e-15);
    assert!((s.sigma(ia).unwrap() / sa - 1.0).abs() < 1e-9);
    assert!((s.sigma(ib).unwrap() / sb - 1.0).abs() < 1e-9);
}

#[test]
fn kalman_equals_lsq_on_a_linear_static_problem() {
    // Same prior for both: lsq takes it as pseudo-observations, the filter
    // as its initial state and covariance.
    let with_prior = |solver: &str| {
        LINE.replace("SOLVER", solver)
            .replace("param a = 0", "param a = 0 prior 3 ppm")
            .replace("param b = 0", "param b = 0 prior 2 ppm")
    };
    let ml = model(&with_prior("lsq"));
    let mk = model(&with_prior("kalman"));
    let rl = run_with(&ml, "fit", LINE_DATA);
    let rk = run_with(&mk, "fit", LINE_DATA);
    let (l, k) = (&rl.stages[0], &rk.stages[0]);
    assert_eq!(k.status, Status::Converged);
    let cl = l.covariance.as_ref().unwrap().as_slice();
    let ck = k.covariance.as_ref().unwrap().as_slice();
    for s in 0..2 {
        let rel = (l.values[s] - k.values[s]).abs() / l.values[s].abs();
        assert!(rel < 1e-9, "value {s}: {} vs {} ({rel})", l.values[s], k.values[s]);
    }
    for i in 0..4 {
        assert!((cl[i] - ck[i]).abs() <= 1e-9 * cl[0].abs(), "covariance {i}: {} vs {}", cl[i], ck[i]);
    }
}

#[test]
fn lsq_fits_a_nonlinear_curve() {
    // y = A exp(-t / tau): data generated exactly at A = 2, tau = 3 s, so the
    // optimum is known and the residual is zero.
    let text = "
control t : s
param A = 1
param tau = 1 s in [0.1 s, 100 s]
measure y : 1 = A * exp(-t / tau) noise 0.01 at 1 Hz
schedule pts (t) { for k in 0..9 { \"{k}\": k } }
stage fit on pts dwell 1 s {
  observe y
  estimate A, tau
  solve lsq
}";
    let m = model(text);
    let mut csv = String::from("label,t (s),y\n");
    for k in 0..10 {
        let t = k as f64;
        csv.push_str(&format!("{k},{t},{:?}\n", 2.0 * (-t / 3.0f64).exp()));
    }
    let r = run_with(&m, "fit", &csv);
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    assert!((s.values[m.slot("A").unwrap()] - 2.0).abs() < 1e-9);
    assert!((s.values[m.slot("tau").unwrap()] - 3.0).abs() < 1e-9);
}

#[test]
fn rank_deficiency_names_the_combination() {
    // y depends on a + c only: a - c (in their display units) is unobservable.
    let text = "
control u : 1
param a = 0 show ppm
param c = 0 show ppm
param b = 0
measure y : 1 = (a + c) + b * u noise 1e-6 at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2 }
stage fit on pts dwell 1 s {
  observe y
  estimate a, b, c
  solve lsq
}";
    let m = model(text);
    let r = run_with(&m, "fit", "label,u,y\n1,0,1e-6\n2,1,2e-6\n3,2,3.1e-6\n");
    let s = &r.stages[0];
    assert_eq!(s.status, Status::RankDeficient);
    assert!(s.covariance.is_none(), "no covariance for a rank-deficient stage");
    let rep = calc::out::report::RunReport::new(&m, &r);
    let st = &rep.stages[0];
    assert_eq!(st.rank, 2);
    assert_eq!(st.unobservable.len(), 1);
    assert_eq!(st.unobservable[0].text, "a - c");
    assert!(st.params.iter().all(|p| p.sigma.is_none()));
}

#[test]
fn qp_respects_a_bound_that_the_optimum_violates() {
    // Unconstrained, the line fit gives b = 1.99 ppm per unit (first
    // principles, normal equations above); with b <= 1.5 ppm the optimum is
    // b = 1.5 and a = mean(y - 1.5 u) = 2.0.
    let text = LINE.replace("param b = 0", "param b = 0 show ppm in [-10 ppm, 1.5 ppm]").replace("SOLVER", "qp");
    let m = model(&text);
    let r = run_with(&m, "fit", LINE_DATA);
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    let (_, b_free, _, _) = line_answer();
    assert!(b_free > 1.5);
    let a = s.values[m.slot("a").unwrap()];
    let b = s.values[m.slot("b").unwrap()];
    assert!((b - 1.5e-6).abs() < 1e-13, "b = {b}");
    let u = [0.0, 1.0, 2.0, 3.0, 4.0];
    let y = [1.1, 2.9, 5.2, 6.8, 9.1];
    let a_known = y.iter().zip(&u).map(|(y, u)| y - 1.5 * u).sum::<f64>() / 5.0;
    assert!((a - a_known * 1e-6).abs() < 1e-13, "a = {a} vs {}", a_known * 1e-6);
    // With b held by its bound, a's covariance is that of a mean of 5.
    assert!((s.sigma(m.slot("a").unwrap()).unwrap() - 1e-6 / 5f64.sqrt()).abs() < 1e-12);
}

/// `lsq` does not enforce bounds; the report names the estimate that ends
/// outside them (b = 1.99 ppm per unit against a bound of 1.5, as above).
#[test]
fn lsq_reports_an_estimate_outside_its_bounds() {
    let text = LINE.replace("param b = 0", "param b = 0 show ppm in [-10 ppm, 1.5 ppm]").replace("SOLVER", "lsq");
    let m = model(&text);
    let r = run_with(&m, "fit", LINE_DATA);
    let rep = calc::out::report::RunReport::new(&m, &r);
    assert_eq!(rep.stages[0].outside_bounds, vec!["b".to_string()]);
    assert!(rep.render().contains("outside the declared bounds: b"));
}

#[test]
fn qp_respects_a_linear_constraint() {
    // a + b == 3 ppm: minimise sum (y - a - b u)^2 on that line. With
    // b = 3 - a the residual is y - 3u - a(1 - u): a = sum((y-3u)(1-u)) / sum((1-u)^2).
    let text = LINE.replace("SOLVER", "qp").replace("  estimate a, b", "  estimate a, b\n  subject to a + b == 3 ppm");
    let m = model(&text);
    let r = run_with(&m, "fit", LINE_DATA);
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    let u = [0.0, 1.0, 2.0, 3.0, 4.0];
    let y = [1.1, 2.9, 5.2, 6.8, 9.1];
    let num: f64 = y.iter().zip(&u).map(|(y, u)| (y - 3.0 * u) * (1.0 - u)).sum();
    let den: f64 = u.iter().map(|u| (1.0 - u) * (1.0 - u)).sum();
    let a_known = num / den;
    let a = s.values[m.slot("a").unwrap()];
    let b = s.values[m.slot("b").unwrap()];
    assert!((a - a_known * 1e-6).abs() < 1e-12, "a = {a} vs {}", a_known * 1e-6);
    assert!((a + b - 3e-6).abs() < 1e-13);
}

#[test]
fn qp_reports_infeasible_constraints() {
    let text = LINE
        .replace("SOLVER", "qp")
        .replace("param b = 0", "param b = 0 in [-1 ppm, 1 ppm]")
        .replace("  estimate a, b", "  estimate a, b\n  subject to b >= 2 ppm");
    let m = model(&text);
    let r = run_with(&m, "fit", LINE_DATA);
    assert_eq!(r.stages[0].status, Status::Infeasible);
}

/// `adjust a by -p` turns the control by minus the estimate, so the next
/// pass sees `p - p_hat` of the offset: the truth the report compares with
/// moves by the same amount, for a scalar parameter as for an element.
#[test]
fn adjust_by_minus_a_parameter_moves_its_truth() {
    let text = "
control a : rad
param p = 0 arcsec show arcsec
param q[1] = 0 arcsec show arcsec
param s = 0 show ppm
measure y : 1 = sin(a + p + q[1]) + s noise 1 ppm at 1 Hz
schedule pts (a) unit 1 deg dwell 10 s { 1: 0  2: 90  3: 180  4: 270 }
stage fit on pts {
  observe y
  estimate p, q[1], s
  gauge min_norm p, q
  repeat at most 3 until abs(p) < 1 arcsec {
    adjust a by -p
  }
}
simulate {
  truth p = 70 arcsec
  truth q[1] = 30 arcsec
  seed 3
}";
    let m = model(text);
    let r = run(&m, &Options::default()).expect("runs");
    let st = &r.stages[0];
    assert!(st.passes.len() >= 2, "one adjustment at least");
    let arcsec = std::f64::consts::PI / 180.0 / 3600.0;
    let p = m.slots.iter().position(|s| s.name == "p").unwrap();
    // The gauge splits the 100 arcsec sum evenly (minimum norm), so pass 1
    // estimates p = 50 arcsec and the turn leaves 70 - 50 = 20 arcsec of it.
    let moved: f64 = st.passes.iter().flat_map(|ps| ps.adjust.iter().map(|(_, a)| a)).sum();
    let truth = st.truth.as_ref().unwrap()[p].unwrap();
    assert!((truth - (70.0 * arcsec + moved)).abs() < 1e-15, "truth {truth} moved {moved}");
    assert!((moved + 50.0 * arcsec).abs() < 0.1 * arcsec, "moved {} arcsec", moved / arcsec);
}

/// The filter's diffuse start (`init_sigma`) is not information: with a
/// prior on `b` only, `a - c` is still unobservable and the stage says so.
#[test]
fn kalman_reports_rank_deficiency_despite_an_unrelated_prior() {
    let text = "
control u : 1
param a = 0 show ppm
param c = 0 show ppm
param b = 0 show ppm prior 1 ppm
measure y : 1 = (a + c) + b * u noise 1e-6 at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2 }
stage fit on pts dwell 1 s {
  observe y
  estimate a, b, c
  solve kalman
}";
    let m = model(text);
    let r = run_with(&m, "fit", "label,u,y\n1,0,1e-6\n2,1,2e-6\n3,2,3.1e-6\n");
    let s = &r.stages[0];
    assert_eq!(s.status, Status::RankDeficient);
    let rep = calc::out::report::RunReport::new(&m, &r);
    assert_eq!(rep.stages[0].unobservable[0].text, "a - c");
}

/// `y = a * a` with every sample 9 (issue 13): least squares gives
/// a = sqrt(9) = 3 with zero residual, and sigma(a) = sigma_y / (|dy/da|
/// sqrt(rows)) = 1e-6 / (2 * 3 * sqrt(3)) (first principles). One pass
/// linearised at the start a = 1 lands at (1 + 9) / 2 = 5; the filter
/// iterates until a pass no longer moves the estimate.
const SQUARE: &str = "
control u : 1
param a = START
measure y : 1 = a * a noise 1e-6 at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2 }
stage fit on pts dwell 1 s {
  observe y
  estimate a
  solve SOLVER
}
";

#[test]
fn kalman_iterates_a_nonlinear_observation_to_the_least_squares_answer() {
    let m = model(&SQUARE.replace("START", "1").replace("SOLVER", "kalman"));
    let r = run_with(&m, "fit", "label,u,y\n1,0,9\n2,1,9\n3,2,9\n");
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    let ia = m.slot("a").unwrap();
    assert!((s.values[ia] - 3.0).abs() < 1e-12, "a = {}", s.values[ia]);
    let sigma = 1e-6 / (6.0 * 3f64.sqrt());
    assert!((s.sigma(ia).unwrap() / sigma - 1.0).abs() < 1e-6, "sigma {} vs {sigma}", s.sigma(ia).unwrap());
}

/// From a = 0.5 against samples of 10000 (a = 100), each pass is one
/// Newton step for a^2 = 10000: a' = (a^2 + 10000) / (2 a) (first
/// principles; the diffuse `init_sigma` start weighs 1e-18 of the data),
/// 10000.25, 5000.6, 2501.3, ..., so 1 to 10 passes all end still moving,
/// `max_iterations` at the Newton iterate, and the default converges to 100.
#[test]
fn kalman_passes_that_still_move_end_max_iterations() {
    let csv = "label,u,y\n1,0,10000\n2,1,10000\n3,2,10000\n";
    for passes in [1usize, 2, 3, 5, 10] {
        let text = SQUARE.replace("START", "0.5").replace("SOLVER", &format!("kalman {{ iterations = {passes} }}"));
        let m = model(&text);
        let r = run_with(&m, "fit", csv);
        let s = &r.stages[0];
        assert_eq!(s.status, Status::MaxIterations, "{passes} passes");
        let mut newton = 0.5f64;
        for _ in 0..passes {
            newton = (newton * newton + 1e4) / (2.0 * newton);
        }
        let a = s.values[m.slot("a").unwrap()];
        assert!((a / newton - 1.0).abs() < 1e-12, "{passes} passes: a = {a}, Newton {newton}");
    }
    let m = model(&SQUARE.replace("START", "0.5").replace("SOLVER", "kalman"));
    let r = run_with(&m, "fit", csv);
    assert_eq!(r.stages[0].status, Status::Converged);
    assert!((r.stages[0].values[m.slot("a").unwrap()] - 100.0).abs() < 1e-10);
}

/// `y = sqrt(a)` with every sample 0.1 from a = 1 (issue 13): the
/// Gauss-Newton step a - 2 sqrt(a) (sqrt(a) - 0.1) = 1 - 1.8 lands at
/// a = -0.8, where the model is not finite; that trial is rejected and
/// damped, and the solve reaches a = 0.1^2 = 0.01 with sigma(a) =
/// sigma_y / (|dy/da| sqrt(rows)) = 1e-3 / (5 sqrt(3)) (first principles),
/// for both Gauss-Newton solvers.
#[test]
fn a_trial_step_where_the_model_is_not_finite_is_damped() {
    let text = "
control u : 1
param a = 1
measure y : 1 = sqrt(a) noise 1e-3 at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2 }
stage fit on pts dwell 1 s {
  observe y
  estimate a
  solve SOLVER
}";
    for solver in ["lsq", "qp"] {
        let m = model(&text.replace("SOLVER", solver));
        let r = run_with(&m, "fit", "label,u,y\n1,0,0.1\n2,1,0.1\n3,2,0.1\n");
        let s = &r.stages[0];
        assert_eq!(s.status, Status::Converged, "{solver}: {:?}", s.report().message);
        let ia = m.slot("a").unwrap();
        assert!((s.values[ia] - 0.01).abs() < 1e-12, "{solver}: a = {}", s.values[ia]);
        let sigma = 1e-3 / (5.0 * 3f64.sqrt());
        assert!((s.sigma(ia).unwrap() / sigma - 1.0).abs() < 1e-6, "{solver}: sigma {}", s.sigma(ia).unwrap());
    }
}

/// Only the start being where the model is not finite is an error.
#[test]
fn a_start_where_the_model_is_not_finite_is_an_error() {
    let text = "
control u : 1
param a = -1
measure y : 1 = sqrt(a) noise 1e-3 at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2 }
stage fit on pts dwell 1 s {
  observe y
  estimate a
}";
    let m = model(text);
    let mut opts = Options::default();
    opts.data.insert(m.stage("fit").unwrap(), data(&m, "fit", "label,u,y\n1,0,0.1\n2,1,0.1\n3,2,0.1\n"));
    let err = run(&m, &opts).expect_err("a start where sqrt is not finite");
    assert!(err.message.contains("is not finite"), "{}", err.message);
}

/// `solve qp` on precise data with a one-sided bound far from the start
/// (issue 13: `in [0, 100]` ended `numerical_error` where `in [-1000,
/// 1000]` converged). The data lie on y = 3 + 2 u exactly, so the
/// unconstrained least squares is a = 3, b = 2 with sigma(a) = sigma
/// sqrt(sum u^2 / det) and sigma(b) = sigma sqrt(5 / det), det = 5 * 30 -
/// 10^2 = 50 (normal equations). With `a in [0, 2]` the bound is active:
/// a = 2 and b = sum u (y - 2) / sum u^2 = 70 / 30, sigma(b) = sigma /
/// sqrt(30) (first principles).
#[test]
fn qp_converges_with_far_one_sided_bounds_on_precise_data() {
    let text = "
control u : 1
param a = A0 in BOUND
param b = 1
measure y : 1 = a + b * u noise NOISE at 1 Hz
schedule pts (u) { 1: 0  2: 1  3: 2  4: 3  5: 4 }
stage fit on pts dwell 1 s {
  observe y
  estimate a, b
  solve qp
}";
    let csv = "label,u,y\n1,0,3\n2,1,5\n3,2,7\n4,3,9\n5,4,11\n";
    for noise in [1e-3, 1e-6, 1e-9, 1e-12] {
        for a0 in ["0", "1", "1.5"] {
            for bound in ["[0, 100]", "[-1000, 1000]", "[0, 1e6]", "[-1e12, 1e12]", "[0, 2]"] {
                let mut t = text.replace("A0", a0).replace("BOUND", bound).replace("NOISE", &format!("{noise:e}"));
                if bound == "[0, 2]" {
                    // The active bound holds a 1 away from what the data
                    // say: a fit the noise rejects, accepted here.
                    t = t.replace("solve qp", "solve qp { p_min = 0 }");
                }
                let m = model(&t);
                let r = run_with(&m, "fit", csv);
                let s = &r.stages[0];
                let case = format!("noise {noise:e}, a0 {a0}, a in {bound}");
                assert_eq!(s.status, Status::Converged, "{case}: {:?}", s.report().message);
                let (ia, ib) = (m.slot("a").unwrap(), m.slot("b").unwrap());
                let (a, b) = (s.values[ia], s.values[ib]);
                let (sa, sb) = (s.sigma(ia).unwrap(), s.sigma(ib).unwrap());
                if bound == "[0, 2]" {
                    assert!((a - 2.0).abs() < 1e-9, "{case}: a = {a}");
                    assert!((b - 70.0 / 30.0).abs() < 1e-9, "{case}: b = {b}");
                    assert_eq!(sa, 0.0, "{case}: a is held by its bound");
                    assert!((sb / (noise / 30f64.sqrt()) - 1.0).abs() < 1e-6, "{case}: sigma(b) = {sb}");
                } else {
                    assert!((a - 3.0).abs() < 1e-9, "{case}: a = {a}");
                    assert!((b - 2.0).abs() < 1e-9, "{case}: b = {b}");
                    assert!((sa / (noise * (30.0f64 / 50.0).sqrt()) - 1.0).abs() < 1e-6, "{case}: sigma(a) = {sa}");
                    assert!((sb / (noise * (5.0f64 / 50.0).sqrt()) - 1.0).abs() < 1e-6, "{case}: sigma(b) = {sb}");
                }
            }
        }
    }
}

#[test]
fn the_covariance_of_a_min_norm_gauge_is_that_of_its_choice() {
    // y = a + b sees only the sum s, var(s) = sigma^2 / n. The gauge takes
    // the smallest change in show units (a in ppm, b in ppb): minimising
    // (a / 1e-6)^2 + (b / 1e-9)^2 on a + b = s gives a = s w_a and b = s w_b
    // with w_a = 1e-12 / (1e-12 + 1e-18), w_b = 1e-18 / (1e-12 + 1e-18)
    // (Lagrange), so sigma_a = w_a sigma / sqrt(n), sigma_b = w_b sigma /
    // sqrt(n), and their correlation is 1.
    let m = model(
        "model \"gauge\"
        control u : 1
        param a = 0 show ppm
        param b = 0 show ppb
        measure y : 1 = a + b + 0 * u noise 0.01 at 1 Hz
        schedule pts (u) dwell 1 s { 1: 1  2: 2  3: 3  4: 4 }
        stage s on pts {
          observe y
          estimate a, b
          gauge min_norm a, b
        }
        simulate { truth a = 1e-3  truth b = 0 }",
    );
    let r = run(&m, &Options { noise_free: true, ..Options::default() }).unwrap();
    let st = &r.stages[0];
    assert_eq!(st.status, Status::Converged);
    let c = st.covariance.as_ref().unwrap();
    let (wa, wb) = (1e-12 / (1e-12 + 1e-18), 1e-18 / (1e-12 + 1e-18));
    let s = 0.01 / 2.0;
    assert!((c[(0, 0)].sqrt() / (wa * s) - 1.0).abs() < 1e-9, "{}", c[(0, 0)].sqrt());
    assert!((c[(1, 1)].sqrt() / (wb * s) - 1.0).abs() < 1e-6, "{}", c[(1, 1)].sqrt());
    assert!((c[(0, 1)] / (c[(0, 0)] * c[(1, 1)]).sqrt() - 1.0).abs() < 1e-6);
    // The estimate is the same choice: a carries the sum.
    let a = st.values[m.slot("a").unwrap()];
    assert!((a / (wa * 1e-3) - 1.0).abs() < 1e-9, "{a}");
}

/// The line fit's whitened and raw sums of squares at `(a, b)` (in ppm)
/// with the data offset by `dy` ppm, from first principles.
fn line_sums(a: f64, b: f64, dy: f64) -> (f64, f64) {
    let u = [0.0, 1.0, 2.0, 3.0, 4.0];
    let y = [1.1, 2.9, 5.2, 6.8, 9.1];
    let chi2: f64 = u.iter().zip(&y).map(|(u, y)| (a + b * u - (y + dy)).powi(2)).sum();
    // sigma 1 ppm: the whitened residual is the residual in ppm; the raw one is in SI.
    (chi2, chi2 * 1e-12)
}

#[test]
fn an_affine_stage_is_solved_in_one_pass_with_its_sums_at_the_estimate() {
    // `a + b u` is affine in the unknowns with fixed coefficients: one
    // linearisation is the problem, so both backends take one pass, and
    // the sums they report (which the fit test reads) are those at the
    // estimate, as evaluating there gives them.
    // The offset data start the solve 1e4 sigma away: the sums there are
    // 1e9 times those at the estimate, which the factors (unlike sums of
    // squares expanded about the start) still give to 1e-9.
    let (a, b, _, _) = line_answer();
    for (dy, tol) in [(0.0, 1e-12), (1e4, 1e-9)] {
        let (chi2, raw2) = line_sums(a + dy, b, dy);
        let csv: String = LINE_DATA
            .lines()
            .enumerate()
            .map(|(i, l)| {
                let f: Vec<&str> = l.split(',').collect();
                if i == 0 {
                    format!("{l}\n")
                } else {
                    format!("{},{},{}\n", f[0], f[1], f[2].parse::<f64>().unwrap() + dy)
                }
            })
            .collect();
        for solver in ["lsq", "kalman"] {
            let m = model(&LINE.replace("SOLVER", solver));
            let r = run_with(&m, "fit", &csv);
            let s = &r.stages[0];
            assert_eq!(s.status, Status::Converged, "{solver}");
            assert_eq!(s.report().iterations, 1, "{solver}");
            let g = &s.report().groups[0];
            assert_eq!(g.count, 5);
            assert!((g.chi2 / chi2 - 1.0).abs() < tol, "{solver} dy {dy}: chi2 {} vs {chi2}", g.chi2);
            assert!((g.raw2 / raw2 - 1.0).abs() < tol, "{solver} dy {dy}: raw2 {} vs {raw2}", g.raw2);
            assert_eq!(s.verdict().data_rank, 2, "{solver}");
            let rel = (s.values[m.slot("a").unwrap()] / ((a + dy) * 1e-6) - 1.0).abs();
            assert!(rel < 1e-12, "{solver} dy {dy}: a off by {rel}");
        }
    }
}

#[test]
fn affinity_is_proven_only_for_fixed_coefficients() {
    // Which stages the one-pass solve may take (`Problem::is_affine`): an
    // unknown times a fixed control is affine; times a measured value, or
    // inside a function, it is not (the weights or the Jacobian move with it).
    let cases = [
        ("a + b * u", true),
        ("(a - 2 * b) / 4 + u", true),
        ("a * exp(b)", false),
        ("a * b", false),
        ("sin(u) * a + b", true),
        ("sin(a) + b", false),
    ];
    for (expr, affine) in cases {
        let text = LINE.replace("SOLVER", "lsq").replace("= a + b * u", &format!("= {expr}"));
        let m = model(&text);
        let si = m.stage("fit").unwrap();
        let free = [m.slot("a").unwrap(), m.slot("b").unwrap()];
        let point: Vec<f64> = m.slots.iter().map(|s| s.init).collect();
        let p = calc::engine::problem::Problem::new(&m, si, &free, &point).expect("compiles");
        assert_eq!(p.is_affine(), affine, "{expr}");
    }
    // An unknown scaling the measured value: the induced weights move with it.
    let text = LINE.replace("SOLVER", "lsq").replace("observe y", "observe scaled: b * y ~ a");
    let m = model(&text);
    let si = m.stage("fit").unwrap();
    let free = [m.slot("a").unwrap(), m.slot("b").unwrap()];
    let point: Vec<f64> = m.slots.iter().map(|s| s.init).collect();
    let p = calc::engine::problem::Problem::new(&m, si, &free, &point).expect("compiles");
    assert!(!p.is_affine());
}

#[test]
fn an_affine_filter_with_process_noise_reports_its_sums_at_its_last_state() {
    // With process noise the filter's estimate is its last state; one pass
    // is exact for an affine model, and the sums it reports are those of
    // every row at that state (first principles: `line_sums`).
    let m = model(&LINE.replace("solve SOLVER", "solve kalman { process_noise = 0.01 }"));
    let r = run_with(&m, "fit", LINE_DATA);
    let s = &r.stages[0];
    assert_eq!(s.status, Status::Converged);
    assert_eq!(s.report().iterations, 1);
    let (a, b) = (s.values[m.slot("a").unwrap()] * 1e6, s.values[m.slot("b").unwrap()] * 1e6);
    let (chi2, raw2) = line_sums(a, b, 0.0);
    let g = &s.report().groups[0];
    assert!((g.chi2 / chi2 - 1.0).abs() < 1e-12, "chi2 {} vs {chi2}", g.chi2);
    assert!((g.raw2 / raw2 - 1.0).abs() < 1e-12, "raw2 {} vs {raw2}", g.raw2);
    // The random walk lets the last state differ from batch least squares.
    let (la, _, _, _) = line_answer();
    assert!((a - la).abs() > 1e-6, "{a} vs {la}");
}
