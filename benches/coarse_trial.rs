//! One Monte Carlo trial of the coarse stage (simulate the 18 positions,
//! solve the 54 x 14 least-squares problem once) through calc, beside the
//! same trial written by hand: the model and its Jacobian in `f64`
//! (`common/coarse.rs`), the noise from the same counter-based stream, and
//! Gauss-Newton on the normal equations with calc's stopping rule (step
//! below `tol_step` sigmas of every parameter, or predicted decrease below
//! `tol_cost` of the cost).
//!
//! The model is `models/space_stable_coarse_one_pass.cal` (the reference
//! model's coarse stage without re-execution and without a considered
//! parameter, on an instrument whose model the stage holds exactly).
//!
//! Groups: `coarse_trial/calc` (`Runner::run`, one compiled runner reused
//! across trials as `calc mc` does) and `coarse_trial/hand_written`; the
//! ratio of their mean times is printed after the group, and the ratio
//! measured with the two in alternation (robust to a shared machine's
//! drift). Setup asserts that both reach the same estimates and sigmas on
//! the same data.
//!
//! `cargo bench --bench coarse_trial`

use calc::base::noise::Stream;
use calc::base::settings::{LsqSettings, Settings};
use calc::engine::data::{ChannelLayout, noise_free_rows};
use calc::engine::pipeline::{Options, Runner};
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{SMatrix, SVector};
use std::hint::black_box;
use std::path::Path;

/// The allocator the `calc` binary uses, so that the figures are its own.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[path = "common/coarse.rs"]
mod coarse;
#[path = "common/ratio.rs"]
mod ratio;
use coarse::{COARSE_FREE, CoarseParams, N_FREE, N_POS, N_RES, Position, hand_written};

/// What the hand-written trial needs from the model file (read once).
struct Setup {
    /// Gimbal angles of the 18 positions.
    angles: [[f64; 3]; N_POS],
    truth: CoarseParams,
    /// Noise of one position's averaged N component (m/s^2).
    sigma: f64,
    /// The data columns of N in the noise stream's component numbering.
    n_offset: usize,
    seed: u64,
    stage_stream: u64,
    tol_step: f64,
    tol_cost: f64,
    max_iter: usize,
}

struct Fit {
    x: [f64; N_FREE],
    sigma: [f64; N_FREE],
    iterations: usize,
}

/// Simulates trial `trial` and solves it: calc's coarse stage by hand.
#[inline(never)]
fn hand_trial(s: &Setup, trial: u64) -> Option<Fit> {
    // Simulate: the model at the truth, plus the stream's noise.
    let stream = Stream { seed: s.seed, stage: s.stage_stream, trial, pass: 0 };
    let mut pos = [Position { t: [0.0; 3], n: [0.0; 3] }; N_POS];
    for (p, t) in pos.iter_mut().zip(&s.angles) {
        p.t = *t;
    }
    let mut res = [0.0; N_POS * N_RES];
    let mut jac = [0.0; N_POS * N_RES * N_FREE];
    hand_written(&s.truth, &pos, &mut res, &mut jac);
    for (r, p) in pos.iter_mut().enumerate() {
        for i in 0..N_RES {
            p.n[i] = res[r * N_RES + i] + s.sigma * stream.normal(r as u64, (s.n_offset + i) as u64);
        }
    }
    // Solve: Gauss-Newton from the stage's initial values (all zero).
    let w = 1.0 / (s.sigma * s.sigma);
    let mut prm = CoarseParams { p: [0.0; N_FREE], theta01: 0.0 };
    for it in 0..s.max_iter {
        hand_written(&prm, &pos, &mut res, &mut jac);
        let mut a = SMatrix::<f64, N_FREE, N_FREE>::zeros();
        let mut g = SVector::<f64, N_FREE>::zeros();
        let mut cost = 0.0;
        for (row, r) in res.iter().enumerate() {
            let j = &jac[row * N_FREE..(row + 1) * N_FREE];
            for i in 0..N_FREE {
                g[i] += j[i] * r * w;
                for k in i..N_FREE {
                    a[(i, k)] += j[i] * j[k] * w;
                }
            }
            cost += r * r * w;
        }
        a.fill_lower_triangle_with_upper_triangle();
        let ch = a.cholesky()?;
        let step = -ch.solve(&g);
        let inv = ch.inverse();
        let sigma: [f64; N_FREE] = std::array::from_fn(|i| inv[(i, i)].sqrt());
        let sig = step.iter().zip(&sigma).map(|(d, s)| (d / s).abs()).fold(0.0, f64::max);
        let predicted = -g.dot(&step);
        if sig < s.tol_step || predicted <= s.tol_cost * cost {
            return Some(Fit { x: prm.p, sigma, iterations: it });
        }
        for (p, d) in prm.p.iter_mut().zip(step.iter()) {
            *p += d;
        }
    }
    None
}

fn load(path: &Path) -> calc::Model {
    match calc::lang::loader::load(path).result {
        Ok(m) => m,
        Err(d) => panic!("{} does not load: {d:?}", path.display()),
    }
}

fn bench(c: &mut Criterion) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_coarse_one_pass.cal");
    let model = load(&path);
    let si = model.stage("coarse").expect("a stage `coarse`");
    let stage = &model.stages[si];
    let truth = model.truth_values();
    let slot = |name: &str| model.slot(name).unwrap_or_else(|| panic!("no parameter `{name}`"));
    let free: Vec<usize> = COARSE_FREE.iter().map(|n| slot(n)).collect();
    assert_eq!(free, stage.estimate, "the stage estimates what the hand-written Jacobian assumes, in its order");
    assert!(["K2[x]", "K2[y]", "K2[z]", "theta0[1]"].iter().all(|n| truth[slot(n)] == 0.0));
    let rows = noise_free_rows(&model, stage, &truth, None).expect("the positions simulate");
    let ctl = |name: &str| model.controls.iter().position(|c| c.name == name).expect("control");
    let (c1, c2, c3) = (ctl("t1"), ctl("t2"), ctl("t3"));
    let n_ch = model.channels.iter().position(|c| c.name == "N").expect("channel N");
    let n_offset = ChannelLayout::new(&model).offsets[n_ch];
    let angles = std::array::from_fn(|r| {
        let ct = &rows.rows[r].controls;
        [ct[c1], ct[c2], ct[c3]]
    });
    // The declared noise density over the 20 s dwell (first principles:
    // the mean of 20 independent 1 Hz samples).
    let sigma = rows.rows[0].sigma[n_offset];
    assert!((sigma - 5e-5 / 20f64.sqrt()).abs() < 1e-18, "sigma {sigma}");
    let settings = <LsqSettings as Settings>::defaults();
    let setup = Setup {
        angles,
        truth: CoarseParams { p: std::array::from_fn(|i| truth[free[i]]), theta01: 0.0 },
        sigma,
        n_offset,
        seed: model.simulate.seed,
        stage_stream: stage.stream.unwrap_or(si) as u64,
        tol_step: settings.tol_step,
        tol_cost: settings.tol_cost,
        max_iter: settings.max_iter,
    };

    // The same data give the same estimates and sigmas.
    let mut runner = Runner::new(&model);
    for trial in 1..=5 {
        let r = runner.run(&Options { trial, ..Options::default() }).expect("the trial runs");
        let st = &r.stages[0];
        assert!(st.status.ok(), "trial {trial}: {:?}", st.status);
        let h = hand_trial(&setup, trial).expect("the hand-written solve converges");
        for (j, s) in free.iter().enumerate() {
            let (sc, sh) = (st.sigma(*s).expect("a sigma"), h.sigma[j]);
            assert!((st.values[*s] - h.x[j]).abs() < 1e-6 * sh, "trial {trial}, {}", COARSE_FREE[j]);
            assert!((sc - sh).abs() < 1e-9 * sh, "trial {trial}, sigma of {}", COARSE_FREE[j]);
        }
        if trial == 1 {
            eprintln!(
                "coarse trial: calc and the hand-written Gauss-Newton agree (calc {} iterations, hand-written {})",
                st.report().iterations,
                h.iterations
            );
        }
    }

    let mut g = c.benchmark_group("coarse_trial");
    let mut k = 0u64;
    g.bench_function("calc", |b| {
        b.iter(|| {
            k += 1;
            black_box(runner.run(&Options { trial: k, ..Options::default() }).expect("runs"))
        })
    });
    let mut k = 0u64;
    g.bench_function("hand_written", |b| {
        b.iter(|| {
            k += 1;
            black_box(hand_trial(&setup, k))
        })
    });
    g.finish();
    ratio::report("coarse_trial", "calc", "hand_written");
    let (mut ka, mut kb) = (1_000_000u64, 1_000_000u64);
    ratio::interleaved(
        "coarse_trial: calc / hand_written",
        &mut || {
            ka += 1;
            black_box(runner.run(&Options { trial: ka, ..Options::default() }).expect("runs"));
        },
        &mut || {
            kb += 1;
            black_box(hand_trial(&setup, kb));
        },
        41,
        200,
        400,
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
