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
