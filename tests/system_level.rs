//! The system-level stages: the paper's Table 4 (model-notes section 9),
//! the honest separation (section 8), the full three-stage run, and a time
//! series that streams.

mod common;
use calc::Model;
use calc::engine::pipeline::{Options, RunResult, run};

/// Table 4 of the paper, magnitudes (the signs were lost in extraction;
/// model-notes section 9 gives the signs that reproduce them).
const TABLE4: [(&str, f64); 13] = [
    ("x[1]", 1.1228e-04),
    ("x[2]", 8.6450e-05),
    ("x[3]", 8.2170e-05),
    ("x[4]", 5.0000e-05),
    ("x[5]", 1.2120e-05),
    ("dphi[s1]", 1.3319e-04),
    ("dphi[c1]", 3.5420e-05),
    ("dphi[s2]", 3.8300e-05),
    ("dphi[c2]", 9.2800e-06),
    ("dth[s1]", 5.5210e-05),
    ("dth[c1]", 1.3629e-04),
    ("dth[s2]", 5.9700e-06),
    ("dth[c2]", 2.4620e-05),
];

/// The residuals of Tables 2 and 3 with the signs of model-notes section 9,
/// as the truth of an instrument with no device-level compensation.
fn table2_3(m: &mut Model) {
    let arcsec = std::f64::consts::PI / 648000.0;
    let set = |m: &mut Model, name: &str, v: f64| {
        let s = m.slot(name).unwrap_or_else(|| panic!("{name}"));
        m.simulate.truth[s] = v;
        m.simulate.declared[s] = true;
    };
    for (n, v) in [("dK[x]", 1e-4), ("dK[y]", 2e-4), ("dK[z]", -1e-4), ("b[x]", -1e-3), ("b[y]", 5e-4), ("b[z]", 1e-3)]
    {
        set(m, n, v);
    }
    for (n, v) in [("xz", 5.0), ("yz", 10.0), ("zy", -5.0), ("xy", -10.0), ("yx", 5.0), ("zx", -5.0)] {
        set(m, &format!("beta[{n}]"), v * arcsec);
    }
    for n in ["K2[x]", "K2[y]", "K2[z]", "theta0[1]", "theta0[2]", "theta0[3]"] {
        set(m, n, 0.0);
    }
}

fn value(m: &Model, r: &RunResult, name: &str) -> f64 {
    let s = m.slot(name).unwrap_or_else(|| panic!("no {name}"));
    let stage = r.stages.iter().find(|st| st.free.contains(&s)).unwrap_or_else(|| panic!("{name} not estimated"));
    stage.values[s]
}

#[test]
fn physics_model_reproduces_table_4_where_physics_allows() {
    let mut m = common::reference();
    table2_3(&mut m);
    let opts =
        Options { first: m.stage("harmonics"), last: m.stage("attitude"), noise_free: true, ..Options::default() };
    let r = run(&m, &opts).unwrap();
    assert!(r.ok());
    // x1..x5 and the second harmonics: within 1e-3 of the paper's values.
    for (name, want) in TABLE4 {
        let got = value(&m, &r, name);
        let first_harmonic_attitude = name.starts_with('d') && (name.contains("s1") || name.contains("c1"));
        if first_harmonic_attitude {
            // Physics cannot reproduce these four (model-notes section 9):
            // the values are those of the first-order physics instead.
            continue;
        }
        let rel = (got.abs() - want).abs() / want;
        assert!(rel < 1e-3, "{name}: {got:e} vs Table 4 {want:e} (rel {rel:e})");
    }
    // The four first-harmonic attitude coefficients follow first-principles
    // physics (model-notes section 9, "physics (same signs)" column).
    for (name, want) in
        [("dphi[s1]", 7.0878e-05), ("dphi[c1]", 6.6602e-05), ("dth[s1]", -2.8586e-05), ("dth[c1]", 3.1334e-05)]
    {
        let got = value(&m, &r, name);
        assert!((got - want).abs() / want.abs() < 1e-3, "{name}: {got:e} vs physics {want:e}");
    }
}

#[test]
fn paper_implied_variant_reproduces_all_13_and_separates() {
    let m = common::model("models/space_stable_18pos_paper_eq.cal");
    let r = run(&m, &Options { noise_free: true, ..Options::default() }).unwrap();
    assert!(r.ok());
    for (name, want) in TABLE4 {
        let got = value(&m, &r, name);
        let rel = (got.abs() - want).abs() / want;
        assert!(rel < 1e-3, "{name}: {got:e} vs Table 4 {want:e} (rel {rel:e})");
    }
    // Eq. (41) has rank 6 here: the six residuals come back.
    let sep = r.stages.iter().find(|s| m.stages[s.stage].name == "separation").unwrap();
    assert_eq!(sep.report().rank, 8);
    assert!(!sep.report().gauge_used);
    let arcsec = std::f64::consts::PI / 648000.0;
    let ug = 9.80665e-6;
    for (name, want) in [
        ("grad[x]", -1e-3 / ug),
        ("grad[y]", 5e-4 / ug),
        ("dbeta[xy]", -10.0),
        ("dbeta[zy]", -5.0),
        ("dbeta[yx]", 5.0),
        ("dbeta[zx]", -5.0),
    ] {
        let s = m.slot(name).unwrap();
        let scale = if name.starts_with("grad") { ug } else { arcsec };
        let got = sep.values[s] / scale;
        assert!((got - want).abs() < 2e-3 * want.abs(), "{name}: {got} vs {want}");
    }
}

#[test]
fn with_noise_the_coefficients_are_within_the_papers_error_column() {
    // Noise: 5e-5 m/s^2 per 1 Hz sample on the triad (the device-level
    // level, model-notes section 4) and 1e-6 rad per 1 Hz sample on the
    // levels; 48 h at 1 Hz. The paper's errors are 1e-7 to 7e-7.
    let m = common::model("models/space_stable_18pos_paper_eq.cal");
    let exact = run(&m, &Options { noise_free: true, ..Options::default() }).unwrap();
    let noisy = run(&m, &Options { seed: Some(3), ..Options::default() }).unwrap();
    for (name, _) in TABLE4 {
        let e = value(&m, &noisy, name) - value(&m, &exact, name);
        assert!(e.abs() < 1e-6, "{name}: error {e:e}");
    }
}

#[test]
fn physics_separation_has_rank_4_and_names_what_it_determines() {
    let m = common::reference();
    let r = run(&m, &Options::default()).unwrap();
    assert!(r.ok());
    let rep = calc::out::report::RunReport::new(&m, &r);
    let sep = rep.stages.iter().find(|s| s.name == "separation").unwrap();
    // A and B separate; the six-parameter block of Eq. (41) has rank 4.
    assert_eq!((sep.rank, sep.unknowns), (6, 8));
    let unobs: Vec<&str> = sep.unobservable.iter().map(|u| u.text.as_str()).collect();
    assert_eq!(unobs, vec!["grad[x] + 0.3211 dbeta[xy]", "grad[y] - 0.3211 dbeta[yx]"], "{unobs:?}");
    // What the gauge resolved is unobservable, not "poorly determined"
    // (whose inflation, the inverse of a singular correlation matrix, would
    // be whatever rounding leaves).
    let poor: Vec<&str> = sep.poorly_determined.iter().map(|p| p.name.as_str()).collect();
    assert!(poor.is_empty(), "{poor:?}");
    // What they determine: grad_x/g - sinL dbeta_xy, grad_y/g + sinL
    // dbeta_yx, dbeta_zy and dbeta_zx (model-notes section 8), here in
    // display units (ug, arcsec): 0.3211 = (1 ug / g) / (sin 40 deg * 1 arcsec).
    let ident: Vec<&str> = sep.identifiable.iter().map(|u| u.text.as_str()).collect();
    assert_eq!(
        ident,
        vec!["A", "B", "0.3211 grad[x] - dbeta[xy]", "0.3211 grad[y] + dbeta[yx]", "dbeta[zy]", "dbeta[zx]"]
    );
}

#[test]
fn three_stages_reach_one_microg() {
    let m = common::reference();
    let r = run(&m, &Options { seed: Some(21), ..Options::default() }).unwrap();
    assert!(r.ok());
    let rep = calc::out::report::RunReport::new(&m, &r);
    let s = rep.summary.expect("simulated");
    assert_eq!(s.stages.last().map(|x| x.as_str()), Some("corrected"));
    assert_eq!(s.equivalent_unit.as_deref(), Some("ug"));
    let worst = *s.worst.last().unwrap();
    assert!(worst <= 1.0, "largest equivalent error after three stages: {worst} ug");
}
