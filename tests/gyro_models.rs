//! The gyroscope models of issue 12, `models/gyro_rate_table.cal` (a
//! rate table) and `models/gyro_multiposition_earth_rate.cal` (a static
//! multi-position test on Earth rate): the run recovers the truth, the
//! Cramer-Rao bounds are the closed forms their schedules give, and the
//! reported sigmas agree with the scatter of a Monte Carlo run.

mod common;
use calc::out::report::AnalysisReport;
use calc::study::analysis::{At, analyze_stage};
use calc::study::montecarlo::{McOptions, monte_carlo};

const RATE_TABLE: &str = "models/gyro_rate_table.cal";
const EARTH_RATE: &str = "models/gyro_multiposition_earth_rate.cal";

const DEG: f64 = std::f64::consts::PI / 180.0;
const HOUR: f64 = 3600.0;

fn analysis(m: &calc::Model) -> AnalysisReport {
    let a = analyze_stage(m, m.stage("cal").expect("stage cal"), At::Truth).expect("analyses");
    AnalysisReport::new(m, &a)
}

fn crlb_si(a: &AnalysisReport, name: &str) -> f64 {
    let p = a.params.iter().find(|p| p.name == name).unwrap_or_else(|| panic!("no bound for {name}"));
    p.crlb_si.unwrap_or_else(|| panic!("{name} is not determined"))
}

fn assert_close(what: &str, got: f64, want: f64, rel: f64) {
    assert!((got / want - 1.0).abs() < rel, "{what}: {got:e} vs {want:e} (relative tolerance {rel})");
}

#[test]
fn estimates_recover_the_truth_within_four_sigma() {
    // 4 sigma: a Gaussian estimate is outside with probability 6.3e-5, so
    // for the 33 estimates of both models together 0.2 % at a fresh seed;
    // the models' seeds are fixed, so the test is deterministic.
    for file in [RATE_TABLE, EARTH_RATE] {
        let m = calc::load(common::path(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let truth = m.truth_values();
        let r = calc::run(&m, &calc::Options::default()).unwrap_or_else(|e| panic!("{file}: {e}"));
        let s = r.stage("cal").expect("stage cal");
        assert_eq!(s.status(), calc::engine::solve::Status::Converged, "{file}");
        for e in s.estimates() {
            let t = truth[m.slot(&e.name).expect("slot")];
            let sigma = e.sigma_si.unwrap_or_else(|| panic!("{file} {}: no sigma", e.name));
            let z = (e.value_si - t) / sigma;
            assert!(z.abs() < 4.0, "{file} {}: {} {} is {z:.2} sigma from the truth", e.name, e.value, e.unit);
        }
    }
}

#[test]
fn rate_table_bounds_are_the_closed_forms() {
    // Each row averages 100 Hz samples of 0.02 deg/s over 36 s:
    // sigma_row = 0.02 deg/s / sqrt(3600). Per channel the Jacobian
    // columns are (rows with the table axis along gyro axis j, s = +-1 the
    // axis up or down, w the table rate, e the known Earth rate along the
    // table axis):
    //   b: 1 in all 36 rows;  dK[j], mis[ij]: s (w + e) (mis times 1 + dK[j]);
    //   G[ij]: s g.
    // Over the rates +-10, +-50, +-100 deg/s, sum(w) = 0 and sum(s) = 0, so b
    // is orthogonal to the rest, and after G is projected out the scale
    // information left is sum(w^2) = 2 * 2 * (10^2 + 50^2 + 100^2) deg^2/s^2
    // exactly (the e terms cancel). Hence
    //   sigma(b) = sigma_row / 6,  sigma(dK) = sigma_row / sqrt(sum w^2),
    //   sigma(G) = sigma_row / (g sqrt(12)),  sigma(mis) = sigma(dK) / (1 + dK[j]).
    // The couplings through products mis * dK are of order 1e-6 relative;
    // the 1 + dK[j] of mis (at most 1500 ppm) is left out: tolerance 2e-3.
    let m = common::model(RATE_TABLE);
    let a = analysis(&m);
    assert_eq!((a.rank, a.unknowns), (21, 21));
    assert!(a.unobservable.is_empty() && a.correlated.is_empty());
    let sigma_row = 0.02 * DEG / 3600f64.sqrt();
    let sum_w2 = 4.0 * (10f64.powi(2) + 50f64.powi(2) + 100f64.powi(2)) * DEG * DEG;
    let g = 9.80665;
    for ax in ["x", "y", "z"] {
        assert_close(&format!("b[{ax}]"), crlb_si(&a, &format!("b[{ax}]")), sigma_row / 6.0, 1e-6);
        assert_close(&format!("dK[{ax}]"), crlb_si(&a, &format!("dK[{ax}]")), sigma_row / sum_w2.sqrt(), 1e-6);
        for other in ["x", "y", "z"] {
            let gname = format!("G[{ax}{other}]");
            assert_close(&gname, crlb_si(&a, &gname), sigma_row / (g * 12f64.sqrt()), 1e-6);
            if other != ax {
                let mname = format!("mis[{ax}{other}]");
                assert_close(&mname, crlb_si(&a, &mname), sigma_row / sum_w2.sqrt(), 2e-3);
            }
        }
    }
}

#[test]
fn earth_rate_bounds_are_the_closed_forms() {
    // 0.18 deg/h at 1 Hz over 5 min: sigma_row = 0.18 deg/h / sqrt(300).
    // The body-frame Earth rate is v = ry(tilt) rz(heading) w_n with
    // w_n = w_ie (cos L, 0, -sin L), headings and tilts 0, 90, 180, 270 deg.
    // rz(heading) w_n = w_ie (cos L cos h, -cos L sin h, -sin L); the tilt
    // turns x and z into each other and leaves y. Over the 16 positions
    // every sum v_i and cross sum v_i v_j (i != j) vanishes, so b, and the
    // three columns of (I + N) diag(1 + dK), decouple, with
    //   sum v_x^2 = sum v_z^2 = 2 (2 w^2 cos^2 L) + 2 (4 w^2 sin^2 L),
    //   sum v_y^2 = 4 (2 w^2 cos^2 L):
    // sigma(b) = sigma_row / 4, sigma(dK[j]) = sigma_row / sqrt(sum v_j^2),
    // and sigma(mis[ij]) = sigma(dK[j]) / (1 + dK[j]) (at most 30 ppm;
    // tolerance 1e-4).
    let m = common::model(EARTH_RATE);
    let a = analysis(&m);
    assert_eq!((a.rank, a.unknowns), (12, 12));
    assert!(a.unobservable.is_empty() && a.correlated.is_empty());
    let sigma_row = 0.18 * DEG / HOUR / 300f64.sqrt();
    let (w, lat) = (7.292115e-5, 45.0 * DEG);
    let sum_xz = 4.0 * (w * lat.cos()).powi(2) + 8.0 * (w * lat.sin()).powi(2);
    let sum_y = 8.0 * (w * lat.cos()).powi(2);
    let col = |j: &str| if j == "y" { sigma_row / sum_y.sqrt() } else { sigma_row / sum_xz.sqrt() };
    for ax in ["x", "y", "z"] {
        assert_close(&format!("b[{ax}]"), crlb_si(&a, &format!("b[{ax}]")), sigma_row / 4.0, 1e-6);
        assert_close(&format!("dK[{ax}]"), crlb_si(&a, &format!("dK[{ax}]")), col(ax), 1e-6);
        for other in ["x", "y", "z"] {
            if other != ax {
                let mname = format!("mis[{ax}{other}]");
                assert_close(&mname, crlb_si(&a, &mname), col(other), 1e-4);
            }
        }
    }
    // What the header comment says: Earth rate alone leaves the scale
    // factors at hundreds of ppm (282 and 345 ppm) and the misalignments
    // at tens of arcsec, while the biases are known to 0.0026 deg/h.
    assert!(crlb_si(&a, "dK[x]") > 250e-6 && crlb_si(&a, "dK[y]") > 300e-6);
}

/// The quantile of chi^2_n / n for a standard normal quantile z, by the
/// Wilson-Hilferty approximation (relative error below 1e-3 for n = 200).
fn chi2_over_n(n: f64, z: f64) -> f64 {
    let k = 2.0 / (9.0 * n);
    (1.0 - k + z * k.sqrt()).powi(3)
}

#[test]
fn sigmas_agree_with_the_monte_carlo_scatter() {
    // Both models are linear in their unknowns up to products mis * dK
    // (1e-6 relative), so over N trials the squared errors of an unbiased
    // efficient estimate, divided by CRLB^2, sum to chi^2 with N degrees of
    // freedom: MSE / CRLB^2 = chi^2_N / N. Its band at z = +-4 (two-sided
    // 6.3e-5 per parameter) for N = 200 is [0.649, 1.451]; the efficiency
    // CRLB^2 / MSE lies in the inverse band, the RMS error over the mean
    // reported sigma in its square root. The reported sigma equals the
    // bound up to the linearisation point (estimate against truth: 1e-3
    // relative at most).
    let trials = 200;
    let z = 4.0;
    let (lo, hi) = (chi2_over_n(trials as f64, -z), chi2_over_n(trials as f64, z));
    for file in [RATE_TABLE, EARTH_RATE] {
        let m = common::model(file);
        let opts = McOptions { trials, seed: None, threads: None, last: None, progress: None };
        let r = monte_carlo(&m, &opts).unwrap_or_else(|d| panic!("{file}: {}", d.message));
        assert_eq!(r.failed, 0, "{file}");
        for p in &r.params {
            let (name, sigma) = (&p.name, p.mean_sigma);
            let crlb = p.crlb.expect("bounded");
            let eff = p.efficiency.expect("truth");
            let ratio = p.rms.expect("truth") / sigma;
            assert!((sigma / crlb - 1.0).abs() < 1e-3, "{file} {name}: mean sigma {sigma} vs CRLB {crlb}");
            assert!(eff > 1.0 / hi && eff < 1.0 / lo, "{file} {name}: efficiency {eff} outside [1/{hi}, 1/{lo}]");
            assert!(ratio > lo.sqrt() && ratio < hi.sqrt(), "{file} {name}: RMS / sigma {ratio}");
        }
    }
}
