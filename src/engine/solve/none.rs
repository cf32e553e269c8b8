//! `solve none`: evaluate, do not estimate.
//!
//! The residuals, their chi-square and the information of the `estimate`d
//! parameters at the values the stage starts from. This is how a model
//! compares someone else's published parameters with its own fit on the
//! same data: same observations, same weighting, no optimisation.

use super::*;

pub fn solve(input: SolveInput, settings: NoneSettings) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, .. } = input;
    let NoneSettings { rank_tol, p_min: _ } = settings;
    let n = problem.n_free();
    let (f, sums) = accumulate(problem, rows, &x0)?;
    if !f.cost.is_finite() {
        return Ok(stopped(
            Status::NumericalError,
            x0,
            None,
            sums,
            "the residuals are not finite at these values".into(),
        ));
    }
    let (covariance, rank, null_space) = match Triangular::new(&f.r, n, rank_tol) {
        Some(t) if f.rows >= n => (Some(t.covariance()), n, Vec::new()),
        _ => match Analysis::new(&f.r, n, n, rank_tol) {
            Some(a) if a.rank == n && f.rows >= n => (Some(a.covariance()), n, Vec::new()),
            Some(a) => (None, a.rank, a.null_space()),
            None => {
                return Ok(stopped(Status::NumericalError, x0, None, sums, "the SVD of the Jacobian failed".into()));
            }
        },
    };
    Ok(SolveReport {
        status: Status::Converged,
        x: x0,
        covariance,
        iterations: 0,
        trace: Vec::new(),
        rank,
        null_space,
        gauge_used: false,
        groups: sums,
        message: None,
        variance_factor: None,
        data_rank: None,
        carried: None,
    })
}
