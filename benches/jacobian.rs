//! Derived (num-dual over a compiled tape) versus hand-written Jacobians of
//! the space-stable INS model's coarse residual, 18 positions at the truth.
//!
//! Groups:
//! * `coarse_18pos/derived`: one `Plan::eval_batch` call for the 18 rows
//!   into one 54x14 buffer, inputs precomputed outside the timed loop;
//! * `coarse_18pos/derived_per_row`: the same through `Plan::eval`, one call
//!   per row (what callers that have not moved to the batched API pay);
//! * `coarse_18pos/hand_written`: the same residual and Jacobian written out
//!   analytically in `f64` (the speed limit);
//! * `stage_jacobian/coarse`: `calc::engine::jacobian::stage_jacobian`, which also
//!   compiles the tape, plans, allocates and labels (for reference);
//! * `fine_18pos/derived`: the fine stage's derived Jacobian (18 x 15), one
//!   `Plan::eval_batch` call.
//!
//! Setup asserts that the hand-written residuals and Jacobian equal the
//! derived ones to 1e-12 relative (per entry, relative to the column's
//! largest magnitude).

use calc::Model;
use calc::engine::data::{ChannelLayout, Table, noise_free_rows};
use calc::engine::jacobian::{StageResiduals, stage_jacobian, stage_point};
use calc::engine::tape::jac::Workspace;
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::path::Path;

#[path = "common/coarse.rs"]
mod coarse;
use coarse::{COARSE_FREE, CoarseParams, N_FREE, N_POS, N_RES, Position, hand_written};

fn load_model() -> Model {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/space_stable_18pos.cal");
    let loaded = calc::lang::loader::load(&path);
    match loaded.result {
        Ok(m) => m,
        Err(d) => panic!("{} does not load: {d:?}", path.display()),
    }
}

/// A stage compiled for benchmarking: residuals, rows and the tape inputs of
/// every row (rows x tape inputs, row-major).
struct Compiled {
    sr: StageResiduals,
    rows: Table,
    point: Vec<f64>,
    inputs: Vec<f64>,
}

fn compile(model: &Model, name: &str, truth: &[f64]) -> Compiled {
    let si = model.stage(name).unwrap_or_else(|| panic!("no stage `{name}`"));
    let stage = &model.stages[si];
    let rows = noise_free_rows(model, stage, truth, None).expect("rows simulate");
    let point = stage_point(stage, truth);
    let sr = StageResiduals::new(model, stage, &stage.estimate, &point).expect("the stage compiles");
    let estimates = |_: usize, s: usize| point[s];
    let mut inputs = Vec::new();
    let mut buf = Vec::new();
    for row in &rows.rows {
        sr.inputs(row, &point, &estimates, &mut buf);
        inputs.extend_from_slice(&buf);
    }
    let names: Vec<&str> = sr.free.iter().map(|s| model.slots[*s].name.as_str()).collect();
    eprintln!(
        "stage {name}: {} rows x {} outputs, free = [{}], tape: {} nodes, {} ops, {} inputs; pass widths {:?}, \
         batches (value, tangent) {:?}",
        rows.rows.len(),
        sr.plan.n_outputs(),
        names.join(", "),
        sr.tape.nodes.len(),
        sr.tape.n_ops(),
        sr.tape.inputs.len(),
        sr.plan.pass_widths(),
        sr.plan.n_batches()
    );
    Compiled { sr, rows, point, inputs }
}

/// Evaluates the derived residuals and Jacobian of every row into `res`
/// (rows x outputs) and `jac` (rows*outputs x free, row-major).
fn derived(c: &Compiled, ws: &mut Workspace, res: &mut [f64], jac: &mut [f64]) {
    c.sr.plan.eval_batch(ws, &c.inputs, c.rows.rows.len(), res, jac);
}

/// [`derived`] through the one-row API.
fn derived_per_row(c: &Compiled, ws: &mut Workspace, res: &mut [f64], jac: &mut [f64]) {
    let (ni, no) = (c.sr.plan.n_inputs(), c.sr.plan.n_outputs());
    let nj = no * c.sr.plan.n_free();
    for r in 0..c.rows.rows.len() {
        let inp = &c.inputs[r * ni..(r + 1) * ni];
        c.sr.plan.eval(ws, inp, &mut res[r * no..(r + 1) * no], &mut jac[r * nj..(r + 1) * nj]);
    }
}

/// Asserts `a` equals `b` (row-major, `ncols` columns) per entry to `tol`
/// relative to the column's largest magnitude, or to `floor[col]` if that is
/// larger. Returns the largest error relative to the column's magnitude alone.
fn assert_close(what: &str, a: &[f64], b: &[f64], ncols: usize, tol: f64, floor: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "{what}: sizes differ");
    let nrows = a.len() / ncols;
    let mut worst: f64 = 0.0;
    for col in 0..ncols {
        let own = (0..nrows).map(|r| a[r * ncols + col].abs().max(b[r * ncols + col].abs())).fold(0.0, f64::max);
        let scale = own.max(floor.get(col).copied().unwrap_or(0.0));
        for r in 0..nrows {
            let (x, y) = (a[r * ncols + col], b[r * ncols + col]);
            if own > 0.0 {
                worst = worst.max((x - y).abs() / own);
            }
            assert!(
                (x - y).abs() <= tol * scale,
                "{what}: entry ({r}, {col}) differs: derived {x:e}, hand-written {y:e} (column scale {scale:e})"
            );
        }
    }
    worst
}

fn benches(c: &mut Criterion) {
    let model = load_model();
    let truth = model.truth_values();

    // --- coarse: derived -------------------------------------------------
    let coarse = compile(&model, "coarse", &truth);
    let names: Vec<&str> = coarse.sr.free.iter().map(|s| model.slots[*s].name.as_str()).collect();
    assert_eq!(names, COARSE_FREE, "the coarse stage's column order");
    assert_eq!(coarse.rows.rows.len(), N_POS);
    assert_eq!(coarse.sr.plan.n_outputs(), N_RES);
    let mut ws = Workspace::default();
    let mut res_d = vec![0.0; N_POS * N_RES];
    let mut jac_d = vec![0.0; N_POS * N_RES * N_FREE];
    derived(&coarse, &mut ws, &mut res_d, &mut jac_d);
    let (mut res_r, mut jac_r) = (res_d.clone(), jac_d.clone());
    derived_per_row(&coarse, &mut ws, &mut res_r, &mut jac_r);
    assert!(
        res_r.iter().chain(&jac_r).zip(res_d.iter().chain(&jac_d)).all(|(a, b)| a.to_bits() == b.to_bits()),
        "Plan::eval and Plan::eval_batch agree bit for bit"
    );

    // --- coarse: hand-written --------------------------------------------
    let ctl = |name: &str| model.controls.iter().position(|c| c.name == name).expect("control");
    let (c1, c2, c3) = (ctl("t1"), ctl("t2"), ctl("t3"));
    let n_ch = model.channels.iter().position(|c| c.name == "N").expect("channel N");
    let n_off = ChannelLayout::new(&model).offsets[n_ch];
    let pos: [Position; N_POS] = std::array::from_fn(|r| {
        let row = &coarse.rows.rows[r];
        let (ct, d) = (&row.controls, &row.data);
        Position { t: [ct[c1], ct[c2], ct[c3]], n: [d[n_off], d[n_off + 1], d[n_off + 2]] }
    });
    let slot = |name: &str| model.slot(name).expect("slot");
    let prm = CoarseParams {
        p: std::array::from_fn(|i| coarse.point[slot(COARSE_FREE[i])]),
        theta01: coarse.point[slot("theta0[1]")],
    };
    assert_eq!(prm.theta01, 0.0, "theta0[1] is the coarse stage's gauge");
    assert!(["K2[x]", "K2[y]", "K2[z]"].iter().all(|n| coarse.point[slot(n)] == 0.0), "K2 is held at 0");
    let mut res_h = vec![0.0; N_POS * N_RES];
    let mut jac_h = vec![0.0; N_POS * N_RES * N_FREE];
    hand_written(&prm, &pos, &mut res_h, &mut jac_h);
    let worst_jac = assert_close("coarse Jacobian", &jac_d, &jac_h, N_FREE, 1e-12, &[]);
    // A residual is model minus data: terms of ~g cancelling to ~1e-4 m/s^2
    // (K2 and theta0[1] are held at 0 while the data carry their truth), so
    // rounding in the terms (~1e-15 m/s^2) is ~1e-11 of the residual itself.
    // Its scale is therefore at least that of the data it cancels against.
    let n_scale: Vec<f64> = (0..N_RES).map(|i| pos.iter().map(|p| p.n[i].abs()).fold(0.0, f64::max)).collect();
    let worst_res = assert_close("coarse residuals", &res_d, &res_h, N_RES, 1e-12, &n_scale);
    eprintln!(
        "coarse: hand-written equals derived to 1e-12 relative (largest error relative to the column's max: \
         Jacobian {worst_jac:.1e}, residuals {worst_res:.1e}; residuals checked against max |N| per axis)"
    );

    let mut g = c.benchmark_group("coarse_18pos");
    g.bench_function("derived", |bch| {
        bch.iter(|| {
            derived(black_box(&coarse), &mut ws, &mut res_d, &mut jac_d);
            black_box((&res_d, &jac_d));
        })
    });
    g.bench_function("derived_per_row", |bch| {
        bch.iter(|| {
            derived_per_row(black_box(&coarse), &mut ws, &mut res_r, &mut jac_r);
            black_box((&res_r, &jac_r));
        })
    });
    g.bench_function("hand_written", |bch| {
        bch.iter(|| {
            hand_written(black_box(&prm), black_box(&pos), &mut res_h, &mut jac_h);
            black_box((&res_h, &jac_h));
        })
    });
    g.finish();

    // --- coarse through stage_jacobian (compiles, plans, allocates) --------
    let si = model.stage("coarse").expect("coarse");
    let table = stage_jacobian(&model, si, &truth, None, &coarse.rows).expect("stage_jacobian");
    assert_eq!(table.values, jac_d, "stage_jacobian agrees with Plan::eval");
    let mut g = c.benchmark_group("stage_jacobian");
    g.bench_function("coarse", |bch| {
        bch.iter(|| black_box(stage_jacobian(&model, si, black_box(&truth), None, &coarse.rows)))
    });
    g.finish();

    // --- fine: derived only ------------------------------------------------
    let fine = compile(&model, "fine", &truth);
    assert_eq!(fine.rows.rows.len(), N_POS);
    let (no, nf) = (fine.sr.plan.n_outputs(), fine.sr.plan.n_free());
    let mut res_f = vec![0.0; fine.rows.rows.len() * no];
    let mut jac_f = vec![0.0; fine.rows.rows.len() * no * nf];
    let mut g = c.benchmark_group("fine_18pos");
    g.bench_function("derived", |bch| {
        bch.iter(|| {
            derived(black_box(&fine), &mut ws, &mut res_f, &mut jac_f);
            black_box((&res_f, &jac_f));
        })
    });
    g.finish();
}

criterion_group!(jacobian, benches);
criterion_main!(jacobian);
