//! `consider`: a stage that holds a parameter at an earlier stage's
//! estimate carries that estimate's uncertainty into its own covariance.

mod common;

const MODEL: &str = "
model \"consider\"
control u : 1
param c = 0
param a = 0
measure y1 : 1 = c noise 0.1 at 1 Hz
measure y2 : 1 = a + c * u noise 0.01 at 1 Hz
schedule pts (u) dwell 1 s { 1: 1  2: 2  3: 3 }
stage first on pts {
  observe y1
  estimate c
}
stage held on pts from first {
  observe y2
  estimate a
}
stage carried on pts from first {
  observe y2
  estimate a
  consider c
  simulate { stream held }
}
simulate {
  truth c = 0.5
  truth a = 2
}
";

#[test]
fn a_considered_parameter_adds_its_variance_through_the_sensitivity() {
    // First principles: `first` averages three values of sigma 0.1, so
    // var(c) = 0.01 / 3. With c held, a = mean(y2 - c u) has var 1e-4 / 3
    // from its own data and moves by -mean(u) = -2 per unit of c, so the
    // considered variance is 1e-4 / 3 + 4 * 0.01 / 3.
    let dir = std::env::temp_dir().join(format!("calc-consider-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("m.cal");
    std::fs::write(&file, MODEL).unwrap();
    let m = calc::load(&file).unwrap();
    let r = calc::run(&m, &calc::Options::default()).unwrap();
    let sigma = |stage: &str| {
        let s = r.stage(stage).unwrap();
        s.estimates()[0].sigma_si.unwrap()
    };
    let own = (1e-4f64 / 3.0).sqrt();
    let carried = (1e-4f64 / 3.0 + 4.0 * 0.01 / 3.0).sqrt();
    assert!((sigma("held") / own - 1.0).abs() < 1e-9, "held: {}", sigma("held"));
    assert!((sigma("carried") / carried - 1.0).abs() < 1e-9, "carried: {}", sigma("carried"));
    // On the same data (one noise stream) the estimates are the same:
    // only the covariance changes.
    let v = |stage: &str| r.stage(stage).unwrap().estimates()[0].value_si;
    assert_eq!(v("held"), v("carried"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A stage that holds `c` at 0 while the data have c = 0.5, and considers
/// it with a declared standard deviation.
const DECLARED: &str = "
model \"consider, declared\"
control u : 1
param c = 0
param a = 0
measure y : 1 = a + c * u noise 0.01 at 1 Hz
schedule pts (u) dwell 1 s { 1: 1  2: 2  3: 3 }
stage held on pts {
  observe y
  estimate a
  fix c = 0
  consider c prior 0.5
}
simulate {
  truth c = 0.5
  truth a = 2
}
";

#[test]
fn a_declared_prior_is_carried_and_the_fit_test_lets_the_parameter_move() {
    let s = common::Scratch::new("consider-declared.cal", DECLARED);
    let m = calc::load(s.path()).unwrap();
    let opts = calc::Options { noise_free: true, ..calc::Options::default() };
    let r = calc::run(&m, &opts).unwrap();
    // First principles, u = 1, 2, 3 and sigma = 0.01: with c held at 0 the
    // estimate is mean(y) = 2 + 0.5 * 2 and the residuals 0.5 (u - 2), so
    // chi2 = 0.5 / 1e-4 = 5000. Free within sigma_c = 0.5 the minimum of
    // (0.5 - c)^2 * 2 / sigma^2 + c^2 / sigma_c^2 is
    // 0.25 * (2e4 * 4) / (2e4 + 4) = 0.99980, on 3 - 1 = 2 degrees of
    // freedom: p = exp(-0.9998 / 2).
    let rep = r.report();
    let fit = &rep.stages[0].fit;
    assert!((fit.chi2 - 5000.0).abs() < 1e-6, "{}", fit.chi2);
    let want = 0.25 * 2e4 * 4.0 / (2e4 + 4.0);
    let got = fit.chi2_considered.expect("considered");
    assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
    assert_eq!(fit.dof, 2);
    assert!((fit.p.unwrap() - (-want / 2.0).exp()).abs() < 1e-9);
    assert_eq!(fit.result, "good");
    // var(a) = sigma^2 / 3 + mean(u)^2 sigma_c^2.
    let sigma = r.stage("held").unwrap().estimates()[0].sigma_si.unwrap();
    let carried = (1e-4f64 / 3.0 + 4.0 * 0.25).sqrt();
    assert!((sigma / carried - 1.0).abs() < 1e-9, "{sigma} vs {carried}");
}

#[test]
fn without_the_prior_the_same_misfit_is_a_poor_fit() {
    let s = common::Scratch::new("consider-none.cal", &DECLARED.replace("  consider c prior 0.5\n", ""));
    let m = calc::load(s.path()).unwrap();
    let opts = calc::Options { noise_free: true, ..calc::Options::default() };
    let r = calc::run(&m, &opts).unwrap();
    assert_eq!(r.report().stages[0].fit.result, "poor");
}

#[test]
fn a_stage_nonlinear_in_its_unknowns_carries_the_same_uncertainty() {
    // Gauss-Newton takes the considered columns from its own last pass
    // over the rows (an affine stage evaluates them apart): the same
    // first principles as above with a^2 for a. Noise-free, a^2 = mean(y) =
    // 4 + 0.5 * 2, so a = sqrt(5); the residuals and chi2 = 5000 are
    // unchanged, and J_a = 2a / sigma spans the same direction as before,
    // so the considered chi2 is the same 0.9998. var(a) = sigma^2 / (3 (2a)^2)
    // and da/dc = -mean(u) / (2a) = -1 / a: var(a) = 1e-4 / 60 + 0.25 / 5.
    let text = DECLARED.replace("= a + c * u", "= a * a + c * u").replace("param a = 0", "param a = 1");
    let s = common::Scratch::new("consider-nonlinear.cal", &text);
    let m = calc::load(s.path()).unwrap();
    let opts = calc::Options { noise_free: true, ..calc::Options::default() };
    let r = calc::run(&m, &opts).unwrap();
    let st = r.stage("held").unwrap();
    assert!(r.raw().stages[0].report().iterations > 1, "solved by iterating");
    let a = st.estimates()[0].value_si;
    assert!((a - 5f64.sqrt()).abs() < 1e-9, "{a}");
    let fit = &r.report().stages[0].fit;
    assert!((fit.chi2 - 5000.0).abs() < 1e-6, "{}", fit.chi2);
    let want = 0.25 * 2e4 * 4.0 / (2e4 + 4.0);
    // The misfit (chi2 5000 without noise) stops the iteration by its cost
    // (relative decrease below 1e-12) with a^2 a few 1e-9 from 5, which
    // moves J_c' r by 6 (5 - a^2) of itself: hence 1e-7.
    let got = fit.chi2_considered.expect("considered");
    assert!((got - want).abs() < 1e-7 * want, "{got} vs {want}");
    let sigma = st.estimates()[0].sigma_si.unwrap();
    let carried = (1e-4f64 / 60.0 + 0.25 / 5.0).sqrt();
    assert!((sigma / carried - 1.0).abs() < 1e-9, "{sigma} vs {carried}");
}
