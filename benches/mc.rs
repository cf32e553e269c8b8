//! Monte Carlo throughput: device-level trials (the reference model's
//! coarse and fine stages, simulate and estimate) per second, with one and
//! with two worker threads.
//!
//! `cargo bench --bench mc`; criterion reports the time per study of
//! `TRIALS` trials (plus the one noise-free run that sets the bound, the
//! workers' copies of its runner and the report) and the throughput in
//! trials/s; `2_threads_2000` is a study ten times as long on two threads,
//! where that setup is a tenth as large a part (the throughput of a long
//! study, as `calc mc --trials 20000` runs one).

use calc::study::montecarlo::{McOptions, monte_carlo};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::path::Path;

/// The allocator the `calc` binary uses, so that the figures are its own.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const TRIALS: usize = 200;

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_18pos.cal");
    let loaded = calc::lang::loader::load(&path);
    let model = loaded.result.expect("the reference model checks");
    let last = model.stage("fine");
    let mut g = c.benchmark_group("mc_device_level");
    g.throughput(Throughput::Elements(TRIALS as u64));
    g.sample_size(10);
    for threads in [1, 2] {
        g.bench_function(format!("{threads}_thread{}", if threads == 1 { "" } else { "s" }), |b| {
            b.iter(|| {
                let opts = McOptions { trials: TRIALS, seed: Some(1), threads: Some(threads), last, progress: None };
                monte_carlo(&model, &opts).expect("runs")
            })
        });
    }
    g.finish();
    let mut g = c.benchmark_group("mc_device_level_long");
    g.throughput(Throughput::Elements(10 * TRIALS as u64));
    g.sample_size(10);
    g.bench_function("2_threads_2000", |b| {
        b.iter(|| {
            let opts = McOptions { trials: 10 * TRIALS, seed: Some(1), threads: Some(2), last, progress: None };
            monte_carlo(&model, &opts).expect("runs")
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
