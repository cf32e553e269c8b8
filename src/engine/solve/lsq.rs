//! Gauss-Newton with Levenberg-Marquardt damping.
//!
//! Each iteration streams the whitened rows into a triangular factor
//! (`linalg::Accumulator`). Where the factor provably has full rank
//! (`Triangular`), the Gauss-Newton step, the variances and the final
//! covariance come from back-substitution. Otherwise, and whenever the step
//! is damped, the SVD of the column-scaled factor decides: the step is
//! `-(J'J + lambda I)^+ J' r` in scaled coordinates, and directions below
//! `rank_tol` are either resolved by the stage's gauge (minimum-norm step in
//! the gauge parameters) or stop the solve as rank deficient. A trial
//! point where the model is not finite (a square root stepped below zero)
//! is a rejected step, damped like one that raises the cost; only a start
//! where it is not finite is an error. A problem affine in its unknowns
//! (`Problem::is_affine`) is solved by its first, undamped step, which is
//! exact; the group sums at the estimate come from per-group factors of the
//! same pass instead of a second one (`solve::Linear`).
//! Reference: Nocedal and Wright, *Numerical Optimization*, 2nd ed., 10.3.

use super::*;

/// The linearisation at the current point: a rank analysis, or (proven full
/// rank) just the triangular inverse.
enum Lin {
    Svd(Analysis),
    Tri(Triangular),
}

pub fn solve(input: SolveInput, settings: LsqSettings) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, spec: _, gauge, scales } = input;
    let LsqSettings { max_iter, tol_step, tol_cost, lambda: lambda0, rank_tol, p_min: _ } = settings;
    let n = problem.n_free();
    let mut x = x0;
    // A problem affine in its unknowns is its own linearisation: the first
    // step is exact, and the sums at its end come from the same pass.
    let (mut f, mut sums, linear) = if problem.is_affine() {
        let (f, sums, linear) = accumulate_linear(problem, rows, &x)?;
        (f, sums, Some(linear))
    } else {
        let (f, sums) = accumulate(problem, rows, &x)?;
        (f, sums, None)
    };
    let mut lin = match Triangular::new(&f.r, n, rank_tol) {
        Some(t) if f.rows >= n => Lin::Tri(t),
        _ => {
            let Some(a) = Analysis::new(&f.r, n, n, rank_tol) else {
                return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the Jacobian failed".into()));
            };
            if f.rows < n {
                let msg = format!("{} residuals for {n} unknowns", f.rows);
                return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, msg));
            }
            if !a.gauge_covers(&gauge) {
                let msg = "the data do not determine every unknown".into();
                return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, msg));
            }
            Lin::Svd(a)
        }
    };
    let mut lambda = lambda0;
    let mut trace = Vec::new();
    let mut status = Status::MaxIterations;
    let mut iterations = 0;
    let mut rejected = 0;
    let step_at = |lin: &Lin, f: &Factor, lambda: f64| match lin {
        Lin::Tri(t) => {
            let step = t.step(&f.z);
            let sig = sigmas_of(&step, &t.variances());
            (step, sig)
        }
        Lin::Svd(a) => {
            let mut step = a.step(&f.z, n, lambda);
            min_norm_in_gauge(&mut step, &a.null_space(), &gauge, &scales);
            let sig = a.step_sigmas(&step);
            (step, sig)
        }
    };
    if let Some(linear) = &linear {
        // The undamped step minimises the cost exactly (the damping only
        // guards a linearisation that may not hold).
        // A negligible one (a start at the minimum) is not taken, as below.
        let (step, sig) = step_at(&lin, &f, 0.0);
        if sig >= tol_step && predicted_decrease(&f, &step) > tol_cost * f.cost {
            x = x.iter().zip(&step).map(|(a, b)| a + b).collect();
            sums = linear.at(problem, &x);
            trace.push(Iteration { cost: sums.iter().map(|s| s.chi2).sum(), step_sigmas: sig, lambda: 0.0 });
            iterations = 1;
        }
        status = Status::Converged;
    }
    while linear.is_none() && iterations < max_iter {
        let (step, sig) = step_at(&lin, &f, lambda);
        // Converged when the step from here is negligible, in sigmas or in
        // the cost it could gain: no need to evaluate the point it leads to.
        if (lambda == 0.0 && sig < tol_step) || predicted_decrease(&f, &step) <= tol_cost * f.cost {
            status = Status::Converged;
            break;
        }
        let xn: Vec<f64> = x.iter().zip(&step).map(|(a, b)| a + b).collect();
        // A trial point where the model is not finite is rejected like one
        // that raises the cost: the damping shortens the step towards the
        // current point, where the model is finite.
        let trial = accumulate_trial(problem, rows, &xn)?.filter(|(fnew, _)| fnew.cost.is_finite());
        let not_finite = trial.is_none();
        if let Some((fnew, snew)) = trial.filter(|(fnew, _)| fnew.cost <= f.cost) {
            iterations += 1;
            let rel = (f.cost - fnew.cost) / f.cost.max(f64::MIN_POSITIVE);
            trace.push(Iteration { cost: fnew.cost, step_sigmas: sig, lambda });
            let s0 = match &lin {
                Lin::Svd(a) => a.s.first().copied().unwrap_or(0.0),
                Lin::Tri(_) => 0.0,
            };
            x = xn;
            f = fnew;
            sums = snew;
            lambda /= 3.0;
            if lambda < 1e-12 * s0 * s0 {
                lambda = 0.0;
            }
            let tri = if lambda == 0.0 { Triangular::new(&f.r, n, rank_tol) } else { None };
            lin = match tri {
                Some(t) => Lin::Tri(t),
                None => match analyse(&f, n, rank_tol, &gauge, &x, &sums) {
                    Ok(a) => Lin::Svd(a),
                    Err(report) => return Ok(report),
                },
            };
            rejected = 0;
            if rel < tol_cost && sig < 1.0 {
                status = Status::Converged;
                break;
            }
        } else {
            rejected += 1;
            // Damping needs the SVD.
            if let Lin::Tri(_) = lin {
                lin = match analyse(&f, n, rank_tol, &gauge, &x, &sums) {
                    Ok(a) => Lin::Svd(a),
                    Err(report) => return Ok(report),
                };
            }
            let Lin::Svd(a) = &lin else { unreachable!("just analysed") };
            let s0 = a.s.first().copied().unwrap_or(1.0);
            lambda = if lambda == 0.0 { 1e-6 * s0 * s0 } else { lambda * 10.0 };
            // No step lowers the cost even when tiny: we are at the minimum
            // to machine precision; unless the steps keep leaving the
            // region where the model is finite, which says nothing of it.
            if rejected > 12 || sig < tol_step {
                status = if not_finite { Status::NumericalError } else { Status::Converged };
                break;
            }
        }
    }
    let (covariance, rank, null_space) = match lin {
        Lin::Tri(t) => (t.covariance(), n, Vec::new()),
        Lin::Svd(a) => {
            let null = a.null_space();
            (gauge_covariance(a.covariance(), &null, &gauge, &scales), a.rank, null)
        }
    };
    let gauge_used = rank < n;
    let data_rank = f.data.as_ref().map(|d| Analysis::rank(d, n, rank_tol).unwrap_or(0));
    Ok(SolveReport {
        status,
        x,
        covariance: Some(covariance),
        iterations,
        trace,
        rank,
        null_space,
        gauge_used,
        groups: sums,
        message: if status == Status::NumericalError {
            Some(format!(
                "the trial steps from here leave the region where the model is finite, however damped ({rejected} \
                 rejected): the estimate is at its edge"
            ))
        } else {
            gauge_used.then(|| "unobservable directions resolved by the gauge (minimum norm)".to_string())
        },
        variance_factor: None,
        data_rank,
        // The factor is that of `x`, unless the affine problem stepped
        // from it without another pass.
        carried: if linear.is_none() { f.carried } else { None },
    })
}

/// The rank analysis at an accepted point, or the report that stops the
/// solve there.
fn analyse(
    f: &Factor,
    n: usize,
    rank_tol: f64,
    gauge: &[usize],
    x: &[f64],
    sums: &[GroupSums],
) -> Result<Analysis, SolveReport> {
    let Some(a) = Analysis::new(&f.r, n, n, rank_tol) else {
        return Err(stopped(
            Status::NumericalError,
            x.to_vec(),
            None,
            sums.to_vec(),
            "the SVD of the Jacobian failed".into(),
        ));
    };
    if !a.gauge_covers(gauge) {
        let msg = "the data stopped determining every unknown".to_string();
        return Err(stopped(Status::RankDeficient, x.to_vec(), Some(&a), sums.to_vec(), msg));
    }
    Ok(a)
}

/// The covariance of the gauge's estimate. `(J'J)^+` is that of the
/// minimum-norm solution in the factor's column scaling; the gauge picks
/// the minimum-norm one in the display units of its parameters, a
/// projection `G` of any solution along the unobservable directions, so
/// its covariance is `G C G'`.
fn gauge_covariance(mut c: Vec<f64>, null: &[Vec<f64>], gauge: &[usize], scales: &[f64]) -> Vec<f64> {
    let n = scales.len();
    if null.is_empty() || gauge.is_empty() {
        return c;
    }
    let mut col = vec![0.0; n];
    for j in 0..n {
        for i in 0..n {
            col[i] = c[i * n + j];
        }
        min_norm_in_gauge(&mut col, null, gauge, scales);
        for i in 0..n {
            c[i * n + j] = col[i];
        }
    }
    for i in 0..n {
        min_norm_in_gauge(&mut c[i * n..(i + 1) * n], null, gauge, scales);
    }
    c
}
