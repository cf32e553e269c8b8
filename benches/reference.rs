//! The reference model (`models/space_stable_18pos.cal`) end to end, each
//! path beside the baseline it is measured against:
//!
//! * `reference/run` (`calc run`) and `reference/analyze` (`calc analyze`:
//!   the Cramer-Rao analysis of every stage at the truth);
//! * `harmonics`: the harmonics stage beside the same stage written out by
//!   hand, as `calc run` runs it and as a Monte Carlo trial does, and
//!   beside the hand-written pass in vector lanes (`hand_written_lanes`:
//!   the same bits, eight samples at a time);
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

#[path = "common/harmonics.rs"]
mod harmonics;

/// The hand-written harmonics pass's inputs from calc's run of the stages
/// before it: the held device-level estimates and the controls' offsets.
fn hand_written_setup(
    model: &calc::lang::model::Model,
    r: &calc::engine::pipeline::RunResult,
    si: usize,
) -> (harmonics::Setup, harmonics::Sensor, harmonics::Sensor) {
    let constant = |name: &str| match model.consts.iter().find(|c| c.name == name).map(|c| &c.value) {
        Some(calc::lang::ir::Val::Scalar(v)) => *v,
        _ => panic!("a scalar constant {name}"),
    };
    let stage = &model.stages[si];
    let calc::lang::model::StageSource::Time { step, .. } = stage.source else { panic!("a time series") };
    let harm = r.stages.iter().find(|s| s.stage == si).expect("the stage ran");
    let truth = model.truth_values();
    assert_eq!(calc::engine::data::ChannelLayout::new(model).width, 3, "one triad: noise pairs 0 and 1");
    let nz = calc::engine::data::effective_noise(model, stage, 0).expect("the triad's noise");
    let theta = |k: usize| truth[model.slot(&format!("theta0[{k}]")).expect("theta0")];
    let setup = harmonics::Setup {
        g: constant("g"),
        w_ie: constant("w_ie"),
        lat: constant("lat"),
        theta0: [theta(1), theta(2), theta(3)],
        offsets: [harm.offsets[0], harm.offsets[1], harm.offsets[2]],
        samples: harm.n_rows,
        step,
        sigma: nz.sigma / (nz.rate * step).max(1.0).sqrt(),
        stream: calc::base::noise::Stream {
            seed: model.simulate.seed,
            stage: stage.stream.unwrap_or(si) as u64,
            trial: 0,
            pass: 0,
        },
    };
    // The stage starts from the values the stages before it left.
    let before = &r.stages[r.stages.iter().position(|s| s.stage == si).expect("ran") - 1];
    (setup, harmonics::Sensor::of(model, &truth), harmonics::Sensor::of(model, &before.values))
}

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

    // The harmonics stage beside the same stage written out by hand (the
    // arithmetic it needs, nothing generic): the time-series path's limit.
    let hs = model.stage("harmonics").expect("a stage `harmonics`");
    let upto = Options { last: Some(hs), ..Options::default() };
    let r = run(&model, &upto).expect("runs");
    let (setup, truth, held) = hand_written_setup(&model, &r, hs);
    let ours = r.stages.last().expect("ran");
    let (x, _) = harmonics::solve(&setup, &truth, &held);
    let cov = ours.covariance.as_ref().expect("a covariance");
    for (k, s) in ours.free.iter().enumerate() {
        let sigma = cov[(k, k)].sqrt();
        assert!(
            (x[k] - ours.values[*s]).abs() <= 1e-6 * sigma,
            "coefficient {k}: by hand {} against calc {} (sigma {sigma})",
            x[k],
            ours.values[*s]
        );
    }
    // The same pass in vector lanes does the same operations on every
    // sample: the same bits.
    assert_eq!(harmonics::solve_lanes(&setup, &truth, &held), harmonics::solve(&setup, &truth, &held));
    let mut g = c.benchmark_group("harmonics");
    g.sample_size(10);
    g.throughput(Throughput::Elements(setup.samples as u64));
    g.bench_function("calc", |b| b.iter(|| black_box(run(&model, &upto).expect("runs"))));
    g.bench_function("hand_written", |b| b.iter(|| black_box(harmonics::solve(&setup, &truth, &held))));
    g.bench_function("hand_written_lanes", |b| b.iter(|| black_box(harmonics::solve_lanes(&setup, &truth, &held))));
    g.finish();
    ratio::report("harmonics", "calc", "hand_written");
    ratio::interleaved(
        "harmonics: calc / hand-written",
        &mut || {
            black_box(run(&model, &upto).expect("runs"));
        },
        &mut || {
            black_box(harmonics::solve(&setup, &truth, &held));
        },
        9,
        1,
        1,
    );

    // As a Monte Carlo trial runs the stage: without the factor of the raw
    // rows (`Options::no_raw_sums`), which only a report's residual RMS
    // reads and the hand-written pass does not make either.
    let as_trial = Options { no_raw_sums: true, ..upto.clone() };
    ratio::interleaved(
        "harmonics: calc as a trial runs it / hand-written",
        &mut || {
            black_box(run(&model, &as_trial).expect("runs"));
        },
        &mut || {
            black_box(harmonics::solve(&setup, &truth, &held));
        },
        9,
        1,
        1,
    );

    ratio::interleaved(
        "harmonics: calc as a trial runs it / hand-written in vector lanes",
        &mut || {
            black_box(run(&model, &as_trial).expect("runs"));
        },
        &mut || {
            black_box(harmonics::solve_lanes(&setup, &truth, &held));
        },
        9,
        1,
        1,
    );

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
