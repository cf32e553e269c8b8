//! Every derived Jacobian against central finite differences, at random
//! points, for every model in models/: each stage's residuals and the
//! models of the channels it reads. The differences use the tape's plain
//! f64 evaluator, a separate code path from the dual-number passes.

mod common;
use calc::Model;
use calc::engine::data::{noise_free_rows, stage_env, stage_expr};
use calc::engine::jacobian::{StageResiduals, stage_point};
use calc::engine::tape::Tape;
use calc::engine::tape::jac::{Plan, Workspace};
use calc::lang::ir::{Expr, Input};
use proptest::prelude::*;

fn models() -> Vec<(String, Model)> {
    let mut out = Vec::new();
    let dir = common::path("models");
    let mut entries: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        if p.extension().is_some_and(|e| e == "cal") {
            let rel = format!("models/{}", p.file_name().unwrap().to_string_lossy());
            out.push((rel.clone(), common::model(&rel)));
        }
    }
    assert!(!out.is_empty());
    out
}

/// Derived and central-difference Jacobians of one row (row-major,
/// outputs by `positions`), after checking the plan's values against the
/// f64 evaluator.
fn row_jacobians(
    name: &str,
    tape: &Tape,
    plan: &Plan,
    inputs: &[f64],
    positions: &[usize],
) -> Result<(Vec<f64>, Vec<f64>), TestCaseError> {
    let n_out = tape.n_outputs();
    let nf = positions.len();
    let mut ws = Workspace::default();
    let mut out = vec![0.0; n_out];
    let mut jac = vec![0.0; n_out * nf];
    plan.eval(&mut ws, inputs, &mut out, &mut jac);
    let mut regs = Vec::new();
    let mut check = vec![0.0; n_out];
    tape.eval_f64(inputs, &mut regs, &mut check);
    for k in 0..n_out {
        prop_assert!((check[k] - out[k]).abs() <= 1e-12 * (1.0 + out[k].abs()), "{name}: value {k} differs");
    }
    // Five-point central differences (truncation error O(h^4)), so that a
    // step large enough to keep rounding small is still accurate.
    let mut f = vec![vec![0.0; n_out]; 4];
    let mut fd = vec![0.0; n_out * nf];
    for (c, pos) in positions.iter().enumerate() {
        let x = inputs[*pos];
        let h = 1e-4 * x.abs().max(1.0);
        let mut p = inputs.to_vec();
        for (k, d) in [-2.0, -1.0, 1.0, 2.0].iter().enumerate() {
            p[*pos] = x + d * h;
            tape.eval_f64(&p, &mut regs, &mut f[k]);
        }
        for r in 0..n_out {
            fd[r * nf + c] = (f[0][r] - 8.0 * f[1][r] + 8.0 * f[2][r] - f[3][r]) / (12.0 * h);
        }
    }
    Ok((jac, fd))
}

/// Compares stacked rows column by column, relative to each column's
/// largest entry over all rows.
fn compare(name: &str, nf: usize, ad: &[f64], fd: &[f64]) -> Result<(), TestCaseError> {
    let rows = ad.len() / nf.max(1);
    for c in 0..nf {
        let scale = (0..rows).map(|r| ad[r * nf + c].abs().max(fd[r * nf + c].abs())).fold(0.0, f64::max);
        for r in 0..rows {
            let (a, f) = (ad[r * nf + c], fd[r * nf + c]);
            prop_assert!(
                (a - f).abs() <= 1e-6 * scale + 1e-9,
                "{name}: row {r}, column {c}: derived {a} vs finite difference {f}"
            );
        }
    }
    Ok(())
}

/// A random point: truth plus up to about 100 display units (or half the
/// truth) in each slot.
fn point(m: &Model, noise: &[f64]) -> Vec<f64> {
    m.truth_values()
        .iter()
        .enumerate()
        .map(|(s, t)| {
            let show = m.groups[m.slots[s].group].show.scale;
            let scale = (0.5 * t.abs()).max(100.0 * show);
            t + noise[s % noise.len()] * scale
        })
        .collect()
}

fn check_model(name: &str, m: &Model, noise: &[f64], tfrac: f64) -> Result<(), TestCaseError> {
    let all: Vec<usize> = (0..m.slots.len()).collect();
    let pt = point(m, noise);
    for (si, st) in m.stages.iter().enumerate() {
        // Stages on the intervals of a recording (here a simulated one)
        // take their rows from its samples through aggregates: their
        // derivatives are checked in tests/motion.rs. Stages on every
        // sample of one have states: the transition's and the
        // observations' in tests/strapdown_jacobian.rs.
        if matches!(
            st.source,
            calc::lang::model::StageSource::Intervals { .. } | calc::lang::model::StageSource::Recording { .. }
        ) {
            continue;
        }
        let times: Option<Vec<f64>> = match st.source {
            calc::lang::model::StageSource::Time { start, end, .. } => {
                Some(vec![start, start + tfrac * (end - start), start + (1.0 - tfrac) * (end - start)])
            }
            _ => None,
        };
        let rows =
            noise_free_rows(m, st, &m.truth_values(), times.as_deref()).map_err(|d| TestCaseError::fail(d.message))?;
        let p = stage_point(st, &pt);
        // The residuals, with every parameter free.
        let sr = StageResiduals::new(m, st, &all, &p).map_err(|d| TestCaseError::fail(d.message))?;
        let positions: Vec<usize> = all.iter().filter_map(|s| sr.tape.input_index(Input::Param(*s))).collect();
        let cols: Vec<Input> = positions.iter().map(|k| sr.tape.inputs[*k]).collect();
        let plan = Plan::new(&sr.tape, &cols);
        let mut inputs = Vec::new();
        let (mut ad, mut fd) = (Vec::new(), Vec::new());
        for r in 0..rows.rows.len() {
            sr.inputs(&rows.rows[r], &p, &|_, s| p[s], &mut inputs);
            let (a, f) = row_jacobians(&format!("{name} stage {si} row {r}"), &sr.tape, &plan, &inputs, &positions)?;
            ad.extend(a);
            fd.extend(f);
        }
        compare(&format!("{name} stage {}", st.name), positions.len(), &ad, &fd)?;
        // The channel models the stage reads.
        let env = stage_env(m, st);
        let exprs: Vec<Expr> =
            st.channels.iter().filter_map(|c| m.channels[*c].model.as_ref()).map(|e| stage_expr(st, e)).collect();
        let refs: Vec<&Expr> = exprs.iter().collect();
        let tape = Tape::compile(env.env(), &refs, &|_| None).map_err(|d| TestCaseError::fail(d.message))?;
        let positions: Vec<usize> =
            (0..tape.inputs.len()).filter(|k| matches!(tape.inputs[*k], Input::Param(_))).collect();
        let cols: Vec<Input> = positions.iter().map(|k| tape.inputs[*k]).collect();
        let plan = Plan::new(&tape, &cols);
        let (mut ad, mut fd) = (Vec::new(), Vec::new());
        for r in 0..rows.rows.len() {
            let inputs: Vec<f64> = tape
                .inputs
                .iter()
                .map(|i| match *i {
                    Input::Param(s) => p[s],
                    Input::Control(c) => rows.rows[r].controls[c],
                    Input::Time => rows.rows[r].time,
                    _ => f64::NAN,
                })
                .collect();
            let (a, f) =
                row_jacobians(&format!("{name} stage {si} channel row {r}"), &tape, &plan, &inputs, &positions)?;
            ad.extend(a);
            fd.extend(f);
        }
        compare(&format!("{name} stage {} channel models", st.name), positions.len(), &ad, &fd)?;
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn derived_jacobians_match_finite_differences(
        noise in prop::collection::vec(-1.0f64..1.0, 32),
        tfrac in 0.0f64..1.0,
    ) {
        for (name, m) in models() {
            check_model(&name, &m, &noise, tfrac)?;
        }
    }
}
