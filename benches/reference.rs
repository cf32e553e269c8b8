//! The reference model (`models/space_stable_18pos.cal`) end to end, each
//! path beside the baseline it is measured against:
//!
//! * `reference/run` (`calc run`) and `reference/analyze` (`calc analyze`:
//!   the Cramer-Rao analysis of every stage at the truth);
//! * `time_series/system_level`: the run up to the attitude stage, whose
//!   time is that of the two system-level stages on 48 h at 1 Hz (172,801
//!   samples simulated, whitened and factored in one streaming pass per
//!   iteration; the device-level stages before them take about 1%),
//!   beside `time_series/memory_pass`, one pass over as many samples of
//!   four values held in memory;
//! * `mc_reference/2_threads`: Monte Carlo trials of the whole three-stage
//!   method (throughput in trials/s).
//!
//! The ratios of the mean times are printed after each pair.
//! `cargo bench --bench reference`

use calc::engine::pipeline::{Options, run};
use calc::study::analysis::{At, analyze_stage};
use calc::study::montecarlo::{McOptions, monte_carlo};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use std::path::Path;

/// The allocator the `calc` binary uses, so that the figures are its own.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "common/ratio.rs"]
mod ratio;

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_18pos.cal");
    let model = match calc::lang::loader::load(&path).result {
        Ok(m) => m,
        Err(d) => panic!("{} does not load: {d:?}", path.display()),
    };
    let analysed: Vec<usize> = (0..model.stages.len())
        .filter(|i| !matches!(model.stages[*i].source, calc::lang::model::StageSource::Estimates))
        .collect();

    let mut g = c.benchmark_group("reference");
    g.sample_size(10);
    g.bench_function("run", |b| b.iter(|| black_box(run(&model, &Options::default()).expect("runs"))));
    g.bench_function("analyze", |b| {
        b.iter(|| {
            for si in &analysed {
                black_box(analyze_stage(&model, *si, At::Truth).expect("analyses"));
            }
        })
    });
    g.finish();
    ratio::report("reference", "analyze", "run");
    ratio::interleaved(
        "reference: analyze / run",
        &mut || {
            for si in &analysed {
                black_box(analyze_stage(&model, *si, At::Truth).expect("analyses"));
            }
        },
        &mut || {
            black_box(run(&model, &Options::default()).expect("runs"));
        },
        9,
        1,
        1,
    );

    let att = model.stage("attitude").expect("a stage `attitude`");
    let one = Options { last: Some(att), ..Options::default() };
    let r = run(&model, &one).expect("the system-level stages run");
    let rows = r.stages.last().expect("stages ran").n_rows;
    assert_eq!(rows, 172_801, "48 h at 1 Hz, both ends");
    // The samples' two channels (a 3-vector and time) as a pass over
    // memory would read them.
    let samples: Vec<[f64; 4]> = (0..rows).map(|k| [k as f64, 1e-3 * k as f64, -9.8, k as f64]).collect();
    let mut g = c.benchmark_group("time_series");
    g.sample_size(10);
    g.throughput(Throughput::Elements(rows as u64));
    g.bench_function("system_level", |b| b.iter(|| black_box(run(&model, &one).expect("runs"))));
    g.bench_function("memory_pass", |b| {
        b.iter(|| {
            let mut acc = [0.0; 4];
            for s in black_box(&samples) {
                for (a, v) in acc.iter_mut().zip(s) {
                    *a += v * v;
                }
            }
            black_box(acc)
        })
    });
    g.finish();
    ratio::report("time_series", "system_level", "memory_pass");

    const TRIALS: usize = 4;
    let mut g = c.benchmark_group("mc_reference");
    g.sample_size(10);
    g.throughput(Throughput::Elements(TRIALS as u64));
    g.bench_function("2_threads", |b| {
        b.iter(|| {
            let opts = McOptions { trials: TRIALS, seed: Some(1), threads: Some(2), last: None, progress: None };
            black_box(monte_carlo(&model, &opts).expect("runs"))
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
