//! The reference model's device-level stages end to end (simulated data),
//! against the truth of its `simulate` block and the accuracy model-notes
//! section 4 shows is reachable; plus the round trip through data files.

mod common;
use calc::engine::pipeline::{Options, RunResult, run};

const G: f64 = 9.8;

fn device(seed: Option<u64>) -> (calc::Model, RunResult) {
    let m = common::reference();
    let opts = Options { seed, last: m.stage("fine"), ..Options::default() };
    let r = run(&m, &opts).expect("runs");
    (m, r)
}

fn check_fine(m: &calc::Model, r: &RunResult) {
    let coarse = &r.stages[0];
    assert!(coarse.status.ok());
    // The re-execution of the coarse stage converges within 3 passes.
    assert!(coarse.passes.len() <= 3, "{} passes", coarse.passes.len());
    // The models are mildly nonlinear (small angles), so Gauss-Newton
    // converges quadratically from the initial values: a few accepted
    // steps per pass, and no evaluations spent chasing rounding.
    for p in &coarse.passes {
        assert!(p.report.iterations <= 3, "coarse pass: {} iterations", p.report.iterations);
    }
    let fine = &r.stages[1];
    assert!(fine.status.ok());
    assert!(fine.report().iterations <= 3, "fine: {} iterations", fine.report().iterations);
    let truth = fine.truth.as_ref().expect("simulated");
    for s in &fine.free {
        let name = &m.slots[*s].name;
        let t = truth[*s].expect("declared truth");
        let err = fine.values[*s] - t;
        let sigma = fine.sigma(*s).expect("sigma");
        // Every estimate within 4 sigma of the truth.
        assert!(err.abs() <= 4.0 * sigma, "{name}: error {err} vs sigma {sigma}");
        // Accuracy targets of the issue (model-notes section 4 reaches
        // 3e-6 m/s^2 and 2 ppm).
        if name.starts_with("b[") {
            assert!(err.abs() <= 1e-5, "{name}: bias error {err} m/s^2");
        } else if name.starts_with("K2[") {
            assert!(err.abs() * G * G <= 1e-5, "{name}: K2 g^2 error {} m/s^2", err * G * G);
        } else if name.starts_with("dK[") {
            assert!(err.abs() <= 5e-6, "{name}: scale-factor error {err}");
        }
    }
}

#[test]
fn device_level_stages_reach_the_truth() {
    let (m, r) = device(None);
    check_fine(&m, &r);
}

#[test]
fn other_seeds_too() {
    for seed in [2, 3, 4] {
        let (m, r) = device(Some(seed));
        check_fine(&m, &r);
    }
}

#[test]
fn runs_are_bitwise_repeatable() {
    let (_, a) = device(Some(9));
    let (_, b) = device(Some(9));
    for (x, y) in a.stages.iter().zip(&b.stages) {
        assert_eq!(
            x.values.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            y.values.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }
}

#[test]
fn simulate_then_run_with_data_equals_the_built_in_simulation() {
    let m = common::reference();
    let built_in = run(&m, &Options { last: m.stage("fine"), keep_rows: true, ..Options::default() }).unwrap();
    // Write every stage's rows as `calc simulate` does, read them back.
    let mut opts = Options { last: m.stage("fine"), ..Options::default() };
    let mut sources = calc::base::source::Sources::new();
    for s in &built_in.stages {
        let passes: Vec<calc::engine::data::Table> = s.passes.iter().filter_map(|p| p.rows.clone()).collect();
        let csv = calc::engine::datafile::write_csv(&m, &m.stages[s.stage], &passes);
        let id = sources.add("x.csv", "x.csv", csv.clone());
        let back = calc::engine::datafile::parse_csv(&m, s.stage, &mut sources, id, &csv, &mut Vec::new())
            .expect("reads back");
        assert_eq!(back.len(), passes.len());
        for (a, b) in back.iter().zip(&passes) {
            assert_eq!(a.rows, b.rows, "rows differ after the round trip");
        }
        opts.data.insert(s.stage, back);
    }
    let from_files = run(&m, &opts).unwrap();
    for (x, y) in built_in.stages.iter().zip(&from_files.stages) {
        assert_eq!(x.passes.len(), y.passes.len());
        for s in 0..m.slots.len() {
            assert_eq!(x.values[s].to_bits(), y.values[s].to_bits(), "{} differs", m.slots[s].name);
        }
    }
}

/// `Options::on_stage` is told every stage that runs, in order, once each
/// (a progress display's view of the run), and does not change its result.
#[test]
fn the_stage_callback_sees_each_stage_once_in_order() {
    use std::sync::{Arc, Mutex};
    let m = common::reference();
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    let on_stage = calc::engine::pipeline::OnStage(Some(Arc::new(move |si| log.lock().unwrap().push(si))));
    let last = m.stage("fine");
    let with = run(&m, &Options { last, on_stage, ..Options::default() }).expect("runs");
    let without = run(&m, &Options { last, ..Options::default() }).expect("runs");
    let stages: Vec<usize> = with.stages.iter().map(|s| s.stage).collect();
    assert_eq!(*seen.lock().unwrap(), stages);
    assert_eq!(stages, (0..=last.unwrap()).collect::<Vec<_>>());
    for (a, b) in with.stages.iter().zip(&without.stages) {
        assert!(a.values.iter().zip(&b.values).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
