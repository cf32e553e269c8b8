//! The extended Kalman filter's time: a one-hour run at 100 Hz (360,000
//! steps) of `benches/ekf_30_states.cal`, 30 states of which 24 are
//! constant parameters, on one core; beside it, its baseline in the same
//! run: the same samples simulated and read with no filter (the pass over
//! the data every run pays).
//!
//! `cargo bench --bench ekf`; issue 15's goal is under 5 s for the filter.

use calc::base::noise::Stream;
use calc::base::settings::SolverSpec;
use calc::engine::solve::ekf::{self, System};
use calc::engine::statespace::{Samples, Simulator, StateSpace};
use criterion::{Criterion, criterion_group, criterion_main};
use std::path::Path;

fn system(model: &calc::Model) -> StateSpace {
    let stream = Stream { seed: 1, stage: 0, trial: 0, pass: 0 };
    let sim = Simulator::new(model, 0, &model.simulate.truth, stream, true).expect("simulates");
    let free = model.stages[0].estimate.clone();
    StateSpace::new(model, 0, &free, &model.initial_values(), &[], Samples::Simulated(Box::new(sim))).expect("compiles")
}

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/ekf_30_states.cal");
    let model = calc::load(&path).expect("the bench model checks");
    let SolverSpec::Ekf(settings) = model.stages[0].solver else { panic!("solve ekf") };
    let mut g = c.benchmark_group("ekf_1h_100hz_30_states");
    g.sample_size(10);
    g.bench_function("baseline_samples_only", |b| {
        b.iter(|| {
            let mut ss = system(&model);
            for k in 0..ss.n_steps() {
                ss.begin(k).expect("a sample");
            }
        })
    });
    g.bench_function("filter", |b| {
        b.iter(|| {
            let mut ss = system(&model);
            let n = ss.n_states() + ss.n_params();
            let z0: Vec<f64> = vec![0.0; n];
            let mut p0 = vec![0.0; n * n];
            for k in 0..n {
                p0[k * n + k] = 1e-6;
            }
            ekf::run(&mut ss, &z0, &p0, 1, &settings).expect("filters")
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
