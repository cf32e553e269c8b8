//! Gauss-Newton with bound- and constraint-respecting steps: each step is
//! the QP of the linearised whitened problem (solved by clarabel),
//!
//! `min 1/2 |R d + z|^2 + lambda/2 |D d|^2` subject to the parameter bounds
//! and the stage's linear constraints, in column-scaled coordinates. The
//! covariance is that of the problem restricted to the constraints active
//! at the solution.
//!
//! Whitened data make the QP's numbers large: precise data put the gradient
//! at 1e7 from a poor start, and a bound 100 (SI) away at 1e9 to 1e14 in
//! scaled coordinates. clarabel's Ruiz equilibration scales by at most 1e4
//! (`equilibrate_max_scaling`), and its dual-infeasibility test accepts a
//! certificate whose residual is below `tol_infeas_rel` times `q'x` (info.rs,
//! `is_dual_infeasible`), which a gradient of 1e7 makes large: such a
//! bounded QP ended `DualInfeasible` after one iteration, or
//! `NumericalError`. Each QP is therefore solved for the step divided by
//! the gradient's size, and inequalities no step can reach are left out.

use super::*;
use crate::lang::model::ConstraintKind;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

pub fn solve(input: SolveInput, settings: QpSettings) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, spec: _, gauge, scales } = input;
    let QpSettings { max_iter, tol_step, tol_cost, rank_tol, qp_tol, p_min: _ } = settings;
    let n = problem.n_free();
    let bounds = problem.bounds.clone();
    let constraints = problem.constraints.clone();
    let mut x = x0;
    let (mut f, mut sums) = accumulate(problem, rows, &x)?;
    // Equality constraints can fix what the data leave free: analyse the
    // data rows stacked with them.
    let eq_rows: Vec<Vec<f64>> =
        constraints.iter().filter(|c| c.kind == ConstraintKind::Eq).map(|c| c.a.clone()).collect();
    let analyse = |f: &Factor| {
        let m = n + eq_rows.len();
        let mut stacked = f.r.clone();
        for row in &eq_rows {
            // Weight constraint rows like the data so they count for rank.
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
            let fnorm = f.r.iter().map(|v| v * v).sum::<f64>().sqrt().max(1.0);
            stacked.extend(row.iter().map(|v| v / norm * fnorm));
        }
        (Analysis::new(&f.r, n, n, rank_tol), Analysis::new(&stacked, m, n, rank_tol))
    };
    let (Some(mut a), Some(mut full)) = analyse(&f) else {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the Jacobian failed".into()));
    };
    if !full.gauge_covers(&gauge) {
        return Ok(stopped(
            Status::RankDeficient,
            x,
            Some(&full),
            sums,
            "the data and constraints do not determine every unknown".into(),
        ));
    }
    let mut lambda = 0.0;
    let mut trace = Vec::new();
    let mut status = Status::MaxIterations;
    let mut iterations = 0;
    let mut rejected = 0;
    while iterations < max_iter {
        let step = match qp_step(&f, &a, &x, &bounds, &constraints, lambda, qp_tol) {
            Ok(s) => s,
            Err(st) => {
                let msg = if st == Status::Infeasible {
                    "the bounds and constraints admit no solution"
                } else {
                    "the QP solver failed"
                };
                return Ok(stopped(st, x, Some(&a), sums, msg.into()));
            }
        };
        let mut step = step;
        if !gauge.is_empty() {
            min_norm_in_gauge(&mut step, &full.null_space(), &gauge, &scales);
        }
        // Nothing left to gain above the cost's rounding level.
        if predicted_decrease(&f, &step) <= tol_cost * f.cost {
            status = Status::Converged;
            break;
        }
        let xn: Vec<f64> = x.iter().zip(&step).map(|(a, b)| a + b).collect();
        // A trial point where the model is not finite is rejected like one
        // that raises the cost (as in `lsq`).
        let trial = accumulate_trial(problem, rows, &xn)?.filter(|(fnew, _)| fnew.cost.is_finite());
        let not_finite = trial.is_none();
        if let Some((fnew, snew)) = trial.filter(|(fnew, _)| fnew.cost <= f.cost) {
            iterations += 1;
            let rel = (f.cost - fnew.cost) / f.cost.max(f64::MIN_POSITIVE);
            let sig = a.step_sigmas(&step);
            trace.push(Iteration { cost: fnew.cost, step_sigmas: sig, lambda });
            x = xn;
            f = fnew;
            sums = snew;
            (a, full) = match analyse(&f) {
                (Some(a), Some(b)) => (a, b),
                _ => {
                    return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the Jacobian failed".into()));
                }
            };
            lambda /= 3.0;
            rejected = 0;
            if sig < tol_step || rel < tol_cost {
                status = Status::Converged;
                break;
            }
        } else {
            rejected += 1;
            let s0 = a.s.first().copied().unwrap_or(1.0);
            lambda = if lambda == 0.0 { 1e-6 * s0 * s0 } else { lambda * 10.0 };
            if rejected > 12 || a.step_sigmas(&step) < tol_step {
                status = if not_finite { Status::NumericalError } else { Status::Converged };
                break;
            }
        }
    }
    let covariance = active_covariance(&f, &x, &bounds, &constraints, rank_tol);
    let gauge_used = full.rank < n;
    Ok(SolveReport {
        status,
        x,
        covariance,
        iterations,
        trace,
        rank: full.rank,
        null_space: full.null_space(),
        gauge_used,
        groups: sums,
        message: (status == Status::NumericalError).then(|| {
            format!(
                "the trial steps from here leave the region where the model is finite, however damped ({rejected} \
                 rejected): the estimate is at its edge"
            )
        }),
        variance_factor: None,
        data_rank: None,
        carried: None,
    })
}

/// One QP step in scaled coordinates `y = D d`.
fn qp_step(
    f: &Factor,
    a: &Analysis,
    x: &[f64],
    bounds: &[Option<(f64, f64)>],
    constraints: &[crate::engine::problem::LinearConstraint],
    lambda: f64,
    tol: f64,
) -> Result<Vec<f64>, Status> {
    let n = f.n;
    let d = &a.d;
    // Hessian H = Rs' Rs + lambda I, gradient g = Rs' z, Rs = R D^-1.
    let mut h = vec![0.0; n * n];
    let mut g = vec![0.0; n];
    for i in 0..n {
        for j in 0..n {
            let mut s = 0.0;
            for k in 0..n {
                s += f.r[k * n + i] * f.r[k * n + j];
            }
            h[i * n + j] = s / (d[i] * d[j]) + if i == j { lambda } else { 0.0 };
        }
        g[i] = (0..n).map(|k| f.r[k * n + i] * f.z[k]).sum::<f64>() / d[i];
    }
    // Upper triangle of H in CSC form.
    let mut colptr = vec![0usize];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..n {
        for i in 0..=j {
            if h[i * n + j] != 0.0 || i == j {
                rowval.push(i);
                nzval.push(h[i * n + j]);
            }
        }
        colptr.push(rowval.len());
    }
    let p = CscMatrix::new(n, n, colptr, rowval, nzval);
    // Constraints A y + s = b: equalities first (zero cone), then
    // inequalities and bounds (nonnegative cone).
    let mut arows: Vec<(Vec<f64>, f64)> = Vec::new();
    let mut n_eq = 0;
    for c in constraints.iter().filter(|c| c.kind == ConstraintKind::Eq) {
        let ax: f64 = c.a.iter().zip(x).map(|(a, b)| a * b).sum();
        arows.push(((0..n).map(|k| c.a[k] / d[k]).collect(), -(ax + c.c)));
        n_eq += 1;
    }
    for c in constraints.iter().filter(|c| c.kind == ConstraintKind::Le) {
        let ax: f64 = c.a.iter().zip(x).map(|(a, b)| a * b).sum();
        arows.push(((0..n).map(|k| c.a[k] / d[k]).collect(), -(ax + c.c)));
    }
    for (k, b) in bounds.iter().enumerate() {
        if let Some((lo, hi)) = b {
            let mut e = vec![0.0; n];
            e[k] = 1.0;
            arows.push((e.clone(), d[k] * (hi - x[k])));
            e[k] = -1.0;
            arows.push((e, -d[k] * (lo - x[k])));
        }
    }
    // Rows no step can reach: with the current point feasible (y = 0), the
    // solution has 1/2 y'Hy + g'y <= 0, so |y| <= 2 |g| / l_min(H), with
    // l_min(H) = s_min^2 + lambda from the scaled factor's SVD. An
    // inequality farther away than ten times that cannot be active and is
    // left out (the margin covers a current point off a constraint by up to
    // a thousandth of the radius, as a previous QP step leaves it): the far
    // side of a bound puts numbers of 1e12 next to steps of 1 into the
    // interior-point iteration, which then fails.
    let l_min = a.s.last().map_or(0.0, |s| s * s) + lambda;
    let radius = 2.0 * g.iter().map(|v| v * v).sum::<f64>().sqrt() / l_min;
    let norm = |row: &[f64]| row.iter().map(|v| v * v).sum::<f64>().sqrt();
    let slack = 1e-3 * radius;
    let feasible = arows[..n_eq].iter().all(|(row, b)| b.abs() <= slack * norm(row))
        && arows[n_eq..].iter().all(|(row, b)| *b >= -slack * norm(row));
    if feasible && radius.is_finite() {
        let mut k = 0;
        arows.retain(|(row, b)| {
            k += 1;
            k <= n_eq || *b <= 10.0 * radius * norm(row)
        });
    }
    let m = arows.len();
    let mut colptr = vec![0usize];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..n {
        for (i, (row, _)) in arows.iter().enumerate() {
            if row[j] != 0.0 {
                rowval.push(i);
                nzval.push(row[j]);
            }
        }
        colptr.push(rowval.len());
    }
    let amat = CscMatrix::new(m, n, colptr, rowval, nzval);
    // The step's own scale: with unit columns H is of order 1, so the step
    // is of the order of the gradient, |g| (the whitened residual, 1e7 from
    // a poor start with precise data). Solving for w = y / c, c = max(|g|, 1),
    // divides g and b by c and leaves H: the same QP with data of order 1.
    let c = g.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let g: Vec<f64> = g.iter().map(|v| v / c).collect();
    let b: Vec<f64> = arows.iter().map(|r| r.1 / c).collect();
    let mut cones: Vec<SupportedConeT<f64>> = Vec::new();
    if n_eq > 0 {
        cones.push(SupportedConeT::ZeroConeT(n_eq));
    }
    if m > n_eq {
        cones.push(SupportedConeT::NonnegativeConeT(m - n_eq));
    }
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_rel(tol)
        .tol_gap_abs(tol)
        .tol_feas(tol)
        .max_iter(200)
        .build()
        .map_err(|_| Status::NumericalError)?;
    let mut solver = DefaultSolver::new(&p, &g, &amat, &b, &cones, settings).map_err(|_| Status::NumericalError)?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {}
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => return Err(Status::Infeasible),
        _ => return Err(Status::NumericalError),
    }
    Ok(solver.solution.x.iter().zip(d).map(|(w, dk)| c * w / dk).collect())
}

/// Covariance of the estimate with the active constraints held: the
/// inverse information restricted to the directions they leave free.
fn active_covariance(
    f: &Factor,
    x: &[f64],
    bounds: &[Option<(f64, f64)>],
    constraints: &[crate::engine::problem::LinearConstraint],
    rank_tol: f64,
) -> Option<Vec<f64>> {
    let n = f.n;
    let mut normals: Vec<Vec<f64>> = Vec::new();
    for c in constraints {
        let v: f64 = c.a.iter().zip(x).map(|(a, b)| a * b).sum::<f64>() + c.c;
        let scale = c.a.iter().zip(x).map(|(a, b)| (a * b).abs()).sum::<f64>().max(c.c.abs()).max(1e-300);
        if c.kind == ConstraintKind::Eq || v.abs() <= 1e-7 * scale {
            normals.push(c.a.clone());
        }
    }
    for (k, b) in bounds.iter().enumerate() {
        if let Some((lo, hi)) = b {
            let tol = 1e-9 * (hi - lo);
            if (x[k] - lo).abs() <= tol || (x[k] - hi).abs() <= tol {
                let mut e = vec![0.0; n];
                e[k] = 1.0;
                normals.push(e);
            }
        }
    }
    let a = Analysis::new(&f.r, n, n, rank_tol)?;
    if normals.is_empty() {
        return (a.rank == n).then(|| a.covariance());
    }
    // Basis Z of the directions orthogonal to the active normals.
    let m = normals.len();
    let flat: Vec<f64> = normals.iter().flatten().copied().collect();
    let rows = m.max(n);
    let mut sq = vec![0.0; rows * n];
    sq[..m * n].copy_from_slice(&flat);
    let (_, s, v) = svd(&sq, rows, n)?;
    let smax = s.first().copied().unwrap_or(0.0);
    let r = s.iter().filter(|x| **x > 1e-12 * smax).count();
    let k = n - r;
    let z: Vec<f64> = (0..n).flat_map(|i| (r..n).map(move |j| (i, j))).map(|(i, j)| v[i * n + j]).collect();
    // Reduced information Z' R' R Z.
    let mut rz = vec![0.0; n * k];
    for i in 0..n {
        for j in 0..k {
            rz[i * k + j] = (0..n).map(|l| f.r[i * n + l] * z[l * k + j]).sum();
        }
    }
    let ra = Analysis::new(&rz, n, k, rank_tol)?;
    if ra.rank < k {
        return None;
    }
    let cr = ra.covariance();
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let mut s = 0.0;
            for p in 0..k {
                for q in 0..k {
                    s += z[i * k + p] * cr[p * k + q] * z[j * k + q];
                }
            }
            c[i * n + j] = s;
        }
    }
    Some(c)
}
