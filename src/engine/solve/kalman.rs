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
//! about the previous pass's estimate (the first about the start): an
//! iterated extended filter. With one pass, no process noise and a linear
//! model the result is batch least squares with the same prior, which a
//! test checks to 1e-9. References: Bierman, *Factorization Methods for
//! Discrete Sequential Estimation*, 1977, ch. V-VI; Simon, *Optimal State
//! Estimation*, 2006, ch. 6.

use super::*;

pub fn solve(input: SolveInput, settings: KalmanSettings) -> Result<SolveReport, Diagnostic> {
    let SolveInput { problem, rows, x0, spec: _, gauge, scales: _ } = input;
    let KalmanSettings { process_noise: q, iterations, init_sigma, rank_tol, p_min: _ } = settings;
    let passes = iterations.max(1);
    let n = problem.n_free();

    // The prior: its square-root-information rows, and a diffuse prior of
    // `init_sigma` for unknowns no prior row touches.
    let priors = std::mem::take(&mut problem.priors);
    let mut prior_rows: Vec<(Vec<f64>, f64)> = Vec::new();
    let mut touched = vec![false; n];
    for p in &priors {
        for i in 0..p.rows {
            let a = p.sqrt_info[i * n..(i + 1) * n].to_vec();
            let ax: f64 = (0..n).filter(|k| a[*k] != 0.0).map(|k| a[k] * p.x0[k]).sum();
            for (k, t) in touched.iter_mut().enumerate() {
                *t |= a[k] != 0.0;
            }
            prior_rows.push((a, ax));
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
            prior_rows.push((a, x0[k] / init_sigma));
        }
    }
    // Diagonal of the prior covariance (scales the process noise).
    let mut prior_acc = Accumulator::new(n);
    for (a, y) in &prior_rows {
        prior_acc.push(a, -y);
    }
    let prior = prior_acc.finish();
    let pdiag = match Analysis::new(&prior.r, n, n, 1e-15) {
        Some(a) => {
            let c = a.covariance();
            (0..n).map(|k| c[k * n + k]).collect::<Vec<_>>()
        }
        None => vec![init_sigma * init_sigma; n],
    };

    let mut x_lin = x0.clone();
    let mut trace = Vec::new();
    let mut sums = Vec::new();
    let mut data_factor = None;
    let mut factor = None;
    for _ in 0..passes {
        let mut filt = Filter::new(&prior, q, &pdiag);
        let mut data = Accumulator::new(n);
        let mut cost = 0.0;
        sums = problem.evaluate(rows, &x_lin, &mut |w| {
            for (i, r) in w.r.iter().enumerate() {
                let h = &w.j[i * n..(i + 1) * n];
                data.push(h, *r);
                cost += r * r;
                // The linearised row: h x = h x_lin - r.
                let y: f64 = h.iter().zip(&x_lin).map(|(a, b)| a * b).sum::<f64>() - r;
                filt.update(h, y);
            }
        })?;
        let f = filt.finish();
        let Some(x) = solve_upper(&f.r, &f.z, n) else {
            problem.priors = priors;
            return Ok(stopped(
                Status::NumericalError,
                x_lin,
                None,
                sums,
                "the filter's information is singular".into(),
            ));
        };
        let step: Vec<f64> = x.iter().zip(&x_lin).map(|(a, b)| a - b).collect();
        let cov = Analysis::new(&f.r, n, n, 1e-15).map(|a| a.covariance());
        let sig = cov
            .as_ref()
            .map(|c| {
                (0..n).filter(|k| c[k * n + k] > 0.0).map(|k| step[k].abs() / c[k * n + k].sqrt()).fold(0.0, f64::max)
            })
            .unwrap_or(f64::NAN);
        trace.push(Iteration { cost, step_sigmas: sig, lambda: 0.0 });
        x_lin = x;
        data_factor = Some(data.finish());
        factor = Some(f);
    }
    problem.priors = priors;
    let x = x_lin;
    if x.iter().any(|v| !v.is_finite()) {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the estimate is not finite".into()));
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
    let Some(a) = Analysis::new(&info.r, n, n, rank_tol) else {
        return Ok(stopped(Status::NumericalError, x, None, sums, "the SVD of the information failed".into()));
    };
    if !a.gauge_covers(&gauge) {
        return Ok(stopped(Status::RankDeficient, x, Some(&a), sums, "the data do not determine every unknown".into()));
    }
    let covariance = factor.and_then(|f| Analysis::new(&f.r, n, n, 1e-15).map(|a| a.covariance()));
    let gauge_used = a.rank < n;
    Ok(SolveReport {
        status: Status::Converged,
        x,
        covariance,
        iterations: trace.len(),
        trace,
        rank: a.rank,
        null_space: a.null_space(),
        gauge_used,
        groups: sums,
        message: gauge_used.then(|| "directions the data do not see keep their prior".to_string()),
        variance_factor: None,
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
            None => Factor { n: self.n, r: self.r, z: self.z.iter().map(|v| -v).collect(), cost: 0.0, rows: 0 },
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
