//! Gauss-Newton with Levenberg-Marquardt damping.
//!
//! Each iteration streams the whitened rows into a triangular factor
//! (`linalg::Accumulator`), takes the SVD of its column-scaled form and
//! steps along `-(J'J + lambda I)^+ J' r` in scaled coordinates. Directions
//! below `rank_tol` are either resolved by the stage's gauge (minimum-norm
//! step in the gauge parameters) or stop the solve as rank deficient.
//! Reference: Nocedal and Wright, *Numerical Optimization*, 2nd ed., 10.3.

use super::*;

pub fn solve(input: SolveInput) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, spec, gauge, scales } = input;
    let max_iter = spec.get("max_iter") as usize;
    let tol_step = spec.get("tol_step");
    let tol_cost = spec.get("tol_cost");
    let rank_tol = spec.get("rank_tol");
    let n = problem.n_free();
    let mut x = x0;
    let (mut f, mut sums) = accumulate(problem, rows, &x)?;
    let Some(mut a) = Analysis::new(&f.r, n, n, rank_tol) else {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the Jacobian failed".into()));
    };
    if f.rows < n {
        return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, format!("{} residuals for {n} unknowns", f.rows)));
    }
    if !a.gauge_covers(&gauge) {
        return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, "the data do not determine every unknown".into()));
    }
    let mut lambda = spec.get("lambda");
    let mut trace = Vec::new();
    let mut status = Status::MaxIterations;
    let mut iterations = 0;
    let mut rejected = 0;
    while iterations < max_iter {
        let mut step = a.step(&f.z, n, lambda);
        let null = a.null_space();
        min_norm_in_gauge(&mut step, &null, &gauge, &scales);
        // Converged when the Gauss-Newton step from here is negligible: no
        // need to evaluate the point it leads to.
        if lambda == 0.0 && a.step_sigmas(&step) < tol_step {
            status = Status::Converged;
            break;
        }
        let xn: Vec<f64> = x.iter().zip(&step).map(|(a, b)| a + b).collect();
        let (fnew, snew) = accumulate(problem, rows, &xn)?;
        if fnew.cost.is_finite() && fnew.cost <= f.cost {
            iterations += 1;
            let rel = (f.cost - fnew.cost) / f.cost.max(f64::MIN_POSITIVE);
            let sig = a.step_sigmas(&step);
            trace.push(Iteration { cost: fnew.cost, step_sigmas: sig, lambda });
            x = xn;
            f = fnew;
            sums = snew;
            a = match Analysis::new(&f.r, n, n, rank_tol) {
                Some(a) => a,
                None => {
                    return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the Jacobian failed".into()));
                }
            };
            if !a.gauge_covers(&gauge) {
                return Ok(stopped(
                    Status::RankDeficient,
                    x,
                    Some(&a),
                    sums,
                    "the data stopped determining every unknown".into(),
                ));
            }
            lambda /= 3.0;
            if lambda < 1e-12 * a.s[0] * a.s[0] {
                lambda = 0.0;
            }
            rejected = 0;
            if rel < tol_cost && sig < 1.0 {
                status = Status::Converged;
                break;
            }
        } else {
            rejected += 1;
            let s0 = a.s.first().copied().unwrap_or(1.0);
            lambda = if lambda == 0.0 { 1e-6 * s0 * s0 } else { lambda * 10.0 };
            // No step lowers the cost even when tiny: we are at the minimum
            // to machine precision.
            if rejected > 12 || a.step_sigmas(&step) < tol_step {
                status = Status::Converged;
                break;
            }
        }
    }
    let gauge_used = a.rank < n;
    Ok(SolveReport {
        status,
        x,
        covariance: Some(a.covariance()),
        iterations,
        trace,
        rank: a.rank,
        singular_values: a.s.clone(),
        null_space: a.null_space(),
        gauge_used,
        groups: sums,
        message: gauge_used.then(|| "unobservable directions resolved by the gauge (minimum norm)".to_string()),
    })
}
