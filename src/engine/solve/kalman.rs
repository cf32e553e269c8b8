//! Sequential Kalman filter for static parameters (F = I), in square-root
//! information form (SRIF), with optional process noise, initialised from
//! the prior estimate and covariance.
//!
//! The information of the prior and of every whitened row is kept as an
//! upper-triangular factor `R` with right-hand side `z`; a measurement
//! update is a QR update, which is the numerically stable way to run a
//! filter whose prior is diffuse and whose measurements are precise (the
//! covariance form loses positive definiteness there). With process noise,
//! Bierman's time update follows every row. Each pass linearises all rows
//! (and the prior) about the previous pass's estimate (the first about the
//! start) and filters for the step from there: an iterated extended filter,
//! which without process noise is a Gauss-Newton iteration on the prior and
//! the data. The passes have converged when one moves the estimate by no
//! more than `tol_step` of its sigmas. A problem affine in its unknowns
//! (`Problem::is_affine`) takes one pass, which is exact, and its sums at
//! the estimate come from per-group factors of that pass; with no process
//! noise its result is batch least squares with the same prior, which a
//! test checks to 1e-9. When
//! `iterations` passes end still moving, the solve ends `max_iterations`.
//! References: Bierman, *Factorization Methods for
//! Discrete Sequential Estimation*, 1977, ch. V-VI; Simon, *Optimal State
//! Estimation*, 2006, ch. 6.

use super::*;
use crate::engine::problem::WhiteRows;

pub fn solve(input: SolveInput, settings: KalmanSettings) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, spec: _, gauge, scales: _ } = input;
    let KalmanSettings { process_noise: q, iterations, tol_step, init_sigma, rank_tol, p_min: _ } = settings;
    let passes = iterations.max(1);
    let n = problem.n_free();

    // The prior: its square-root-information rows `a x ~ a m`, each kept
    // with its mean `m`, and a diffuse prior of `init_sigma` about the
    // start for unknowns no prior row touches.
    let priors = std::mem::take(&mut problem.priors);
    let mut prior_rows: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
    let mut touched = vec![false; n];
    for p in &priors {
        for i in 0..p.rows {
            let a = p.sqrt_info[i * n..(i + 1) * n].to_vec();
            for (k, t) in touched.iter_mut().enumerate() {
                *t |= a[k] != 0.0;
            }
            prior_rows.push((a, p.x0.clone()));
        }
    }
    for k in 0..n {
        if !touched[k] {
            if init_sigma <= 0.0 {
                problem.priors = priors;
                return Err(Diagnostic::error(
                    crate::base::diagnostic::Kind::Solver,
                    "the Kalman filter needs a prior for every unknown when `init_sigma` is 0",
                ));
            }
            let mut a = vec![0.0; n];
            a[k] = 1.0 / init_sigma;
            prior_rows.push((a, x0.clone()));
        }
    }
    // The prior as a factor in the step `dx` from `x_lin`:
    // `|a dx + a (x_lin - m)|^2` per row.
    let prior_at = |x_lin: &[f64]| {
        let mut acc = Accumulator::new(n);
        for (a, m) in &prior_rows {
            let r: f64 = (0..n).filter(|k| a[*k] != 0.0).map(|k| a[k] * (x_lin[k] - m[k])).sum();
            acc.push(a, r);
        }
        acc.finish()
    };
    // Diagonal of the prior covariance (scales the process noise); the
    // information does not depend on the linearisation point.
    let pdiag = match Analysis::new(&prior_at(&x0).r, n, n, 1e-15) {
        Some(a) => {
            let c = a.covariance();
            (0..n).map(|k| c[k * n + k]).collect::<Vec<_>>()
        }
        None => vec![init_sigma * init_sigma; n],
    };

    // Each pass filters the rows linearised about `x_lin` for the step
    // `dx` (so that the step, not the estimate, carries the rounding) and
    // moves to `x_lin + dx`. A pass whose step is within `tol_step` sigmas
    // linearised about its own result: the passes have converged.
    let mut x_lin = x0.clone();
    let mut trace = Vec::new();
    let mut sums = Vec::new();
    let mut data_factor = None;
    let mut factor = None;
    let mut status = Status::MaxIterations;
    let mut last_sigmas = f64::NAN;
    // A problem affine in its unknowns is its own linearisation: one pass
    // is the whole filter, and the sums at its estimate come from it.
    let mut linear = problem.is_affine().then(|| Linear::new(problem, &x_lin));
    let mut at_estimate = None;
    for _ in 0..passes {
        let mut filt = Filter::new(&prior_at(&x_lin), q, &pdiag);
        let mut data = Accumulator::new(n);
        let mut cost = 0.0;
        // Without process noise the filter's rows are the data's factor
        // after the prior: an affine pass forms that from the groups'.
        let each_row = linear.is_none() || q > 0.0;
        let affine = linear.is_some();
        let mut sink = |w: WhiteRows| {
            for (i, r) in w.r.iter().enumerate() {
                let h = &w.j[i * n..(i + 1) * n];
                cost += r * r;
                if !affine {
                    data.push(h, *r);
                }
                if each_row {
                    // The linearised row: h dx = -r.
                    filt.update(h, -r);
                }
            }
            if let Some(l) = &mut linear {
                l.push(&w);
            }
        };
        sums = if affine {
            problem.evaluate_raw(rows, &x_lin, &mut sink)?
        } else {
            problem.evaluate(rows, &x_lin, &mut sink)?
        };
        let lin = linear.take().map(Linear::finish);
        let df = match &lin {
            Some(l) => l.data().finish(),
            None => data.finish(),
        };
        if !each_row {
            filt.absorb(&df);
        }
        let f = filt.finish();
        let Some(step) = solve_upper(&f.r, &f.z, n) else {
            problem.priors = priors;
            return Ok(stopped(
                Status::NumericalError,
                x_lin,
                None,
                sums,
                "the filter's information is singular".into(),
            ));
        };
        let variances = Analysis::new(&f.r, n, n, 1e-15).map(|a| a.variances());
        let sig = variances.as_ref().map(|v| sigmas_of(&step, v)).unwrap_or(f64::NAN);
        trace.push(Iteration { cost, step_sigmas: sig, lambda: 0.0 });
        x_lin = x_lin.iter().zip(&step).map(|(a, b)| a + b).collect();
        if let Some(l) = lin {
            at_estimate = Some(l.at(problem, &x_lin));
        }
        data_factor = Some(df);
        factor = Some(f);
        last_sigmas = sig;
        if at_estimate.is_some() {
            status = Status::Converged;
            break;
        }
        if sig <= tol_step {
            status = Status::Converged;
            break;
        }
    }
    problem.priors = priors;
    let x = x_lin;
    if x.iter().any(|v| !v.is_finite()) {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the estimate is not finite".into()));
    }
    // The residuals a report shows are those at the estimate: after passes
    // that converged, within `tol_step` of where the last pass evaluated
    // them; otherwise evaluated once more (where the model is not finite
    // there, those of the last pass).
    let sums_at_estimate = at_estimate.is_some();
    if let Some(s) = at_estimate.take() {
        sums = s;
    } else if status != Status::Converged
        && let Ok(s) = problem.evaluate(rows, &x, &mut |_| {})
    {
        sums = s;
    }
    // What the data and the declared priors determine: the diffuse
    // `init_sigma` start is not information, so a direction only it holds
    // is unobservable.
    let df = data_factor.unwrap_or_else(|| Accumulator::new(n).finish());
    let mut info = Accumulator::new(n);
    for i in 0..n {
        info.push(&df.r[i * n..(i + 1) * n], 0.0);
    }
    for p in &problem.priors {
        for i in 0..p.rows {
            info.push(&p.sqrt_info[i * n..(i + 1) * n], 0.0);
        }
    }
    let info = info.finish();
    // With the sums at the estimate, the fit test needs only the data's
    // own rank, which their factor gives.
    let data_rank = sums_at_estimate.then(|| Analysis::rank(&df.r, n, rank_tol).unwrap_or(0));
    let Some(a) = Analysis::new(&info.r, n, n, rank_tol) else {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the information failed".into()));
    };
    if !a.gauge_covers(&gauge) {
        return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, "the data do not determine every unknown".into()));
    }
    let covariance = factor.and_then(|f| Analysis::new(&f.r, n, n, 1e-15).map(|a| a.covariance()));
    let gauge_used = a.rank < n;
    let message = if status == Status::MaxIterations {
        let g = crate::base::fmt::g;
        Some(format!(
            "pass {0} of {0} still moved an estimate by {1} sigma (more than `tol_step` = {2}): the passes have not \
             converged; raise `iterations` or start closer",
            trace.len(),
            g(last_sigmas, 3),
            g(tol_step, 3)
        ))
    } else {
        gauge_used.then(|| "directions the data do not see keep their prior".to_string())
    };
    Ok(SolveReport {
        status,
        x,
        covariance,
        iterations: trace.len(),
        trace,
        rank: a.rank,
        null_space: a.null_space(),
        gauge_used,
        groups: sums,
        message,
        variance_factor: None,
        data_rank,
        carried: None,
    })
}

/// The square-root information filter's state: `|R x - z|^2` is the
/// information so far (plus a constant).
struct Filter {
    n: usize,
    q: f64,
    /// Process-noise standard deviation per unknown and step.
    qs: Vec<f64>,
    /// Without process noise, rows are batched into a QR accumulator.
    acc: Option<Accumulator>,
    /// With process noise: R (n x n) and z, row-major.
    r: Vec<f64>,
    z: Vec<f64>,
}

impl Filter {
    fn new(prior: &Factor, q: f64, pdiag: &[f64]) -> Filter {
        let n = prior.n;
        let qs = pdiag.iter().map(|p| (q * p).sqrt()).collect();
        if q == 0.0 {
            // Start the accumulator from the prior factor.
            let mut acc = Accumulator::new(n);
            for i in 0..n {
                acc.push(&prior.r[i * n..(i + 1) * n], prior.z[i]);
            }
            acc.cost = 0.0;
            return Filter { n, q, qs, acc: Some(acc), r: Vec::new(), z: Vec::new() };
        }
        // Here z is the right-hand side of R x = z (the accumulator's -z).
        Filter { n, q, qs, acc: None, r: prior.r.clone(), z: prior.z.iter().map(|v| -v).collect() }
    }

    /// Measurement updates with every row a factor of whitened rows stands
    /// for (without process noise only, where the order does not matter).
    fn absorb(&mut self, f: &Factor) {
        if let Some(acc) = &mut self.acc {
            acc.absorb(f);
        }
    }

    /// Measurement update with the whitened row `h x = y`.
    fn update(&mut self, h: &[f64], y: f64) {
        if let Some(acc) = &mut self.acc {
            acc.push(h, -y);
            return;
        }
        let n = self.n;
        // QR of [R z; h y].
        let w = n + 1;
        let rr = qr_r(w, w, |i, k| {
            if i < n {
                if k < n { self.r[i * n + k] } else { self.z[i] }
            } else if k < n {
                h[k]
            } else {
                y
            }
        });
        for i in 0..n {
            for k in 0..n {
                self.r[i * n + k] = rr[i * w + k];
            }
            self.z[i] = rr[i * w + n];
        }
        self.time_update();
    }

    /// Bierman's time update for x+ = x + w, w ~ N(0, diag(qs^2)):
    /// triangularise [Rw 0 0; -R R z] and keep the lower-right block.
    fn time_update(&mut self) {
        if self.q == 0.0 {
            return;
        }
        let n = self.n;
        let w = 2 * n + 1;
        let rr = qr_r(2 * n, w, |i, k| {
            if i < n {
                if k == i { 1.0 / self.qs[i].max(f64::MIN_POSITIVE) } else { 0.0 }
            } else {
                let r = i - n;
                if k < n {
                    -self.r[r * n + k]
                } else if k < 2 * n {
                    self.r[r * n + (k - n)]
                } else {
                    self.z[r]
                }
            }
        });
        for i in 0..n {
            for k in 0..n {
                self.r[i * n + k] = if k >= i { rr[(n + i) * w + n + k] } else { 0.0 };
            }
            self.z[i] = rr[(n + i) * w + 2 * n];
        }
    }

    /// The factor in accumulator convention: `|R x + z|^2`.
    fn finish(self) -> Factor {
        match self.acc {
            Some(acc) => acc.finish(),
            None => Factor {
                n: self.n,
                r: self.r,
                z: self.z.iter().map(|v| -v).collect(),
                cost: 0.0,
                rho: 0.0,
                rows: 0,
                data: None,
                carried: None,
            },
        }
    }
}

/// Solves `R x = -z` for upper-triangular `R`.
fn solve_upper(r: &[f64], z: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let mut s = -z[i];
        for k in i + 1..n {
            s -= r[i * n + k] * x[k];
        }
        let d = r[i * n + i];
        if d == 0.0 || !d.is_finite() {
            return None;
        }
        x[i] = s / d;
    }
    Some(x)
}
