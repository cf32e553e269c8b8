//! Extended Kalman filter and Rauch-Tung-Striebel smoother over a
//! [`System`]: `ns` states that evolve and `np` constant parameters
//! augmented to them (zero process noise), so `z = (x, p)` with
//!
//! ```text
//! x[k+1] = phi_k(x[k], p) + w_k,   w_k ~ N(0, diag(q_k))
//! 0      = r_k(x[k], p) + v_k,     v_k ~ N(0, I)   (whitened residual rows)
//! ```
//!
//! At each step the observations of that instant update the estimate, then
//! the transition moves it to the next step. The transition's Jacobian
//! `[A B]` (states, parameters) and the residuals' `H` come from the
//! system (derived by num-dual on its tapes); nothing here knows what they
//! model.
//!
//! - The time update uses the augmented structure `[[A, B], [0, I]]`: it
//!   costs `O(ns n^2)`, not `O(n^3)`, so a filter of 6 states and 24
//!   parameters pays for 6.
//! - Every whitened row is a scalar update in Joseph form, expanded so it
//!   costs `O(n^2)`: `P - k u' - u k' + (h u) k k' + k k'` with `u = P h'`,
//!   which stays symmetric positive semi-definite for the gain actually
//!   computed, then mirrored so that `P` is exactly symmetric.
//! - `iterations > 1` is the iterated EKF: the updates of a step are
//!   repeated from the predicted estimate, each time linearising the
//!   residuals about the estimate the last repetition reached.
//! - The smoother (Rauch-Tung-Striebel, 1965) stores each step's filtered
//!   mean, covariance and transition: `(n + n^2 + ns n)` numbers per step,
//!   refused past [`MAX_SMOOTHER_BYTES`] with the figure and the way out.
//!
//! The fit test is the normalised innovations squared: with the noise
//! model right, the sum over every scalar update is chi2 with as many
//! degrees of freedom as updates (the innovations are independent), so
//! nothing is subtracted for what the filter fits.
//!
//! References: Simon, *Optimal State Estimation*, 2006, ch. 5, 9, 13;
//! Bar-Shalom, Li, Kirubarajan, *Estimation with Applications to Tracking
//! and Navigation*, 2001, ch. 5.4 (NEES and NIS).

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::base::settings::EkfSettings;
use nalgebra::{DMatrix, DVector};

/// The most the smoother may store (language.md section 19).
pub const MAX_SMOOTHER_BYTES: u64 = 1 << 30;

/// A state-space model the filter runs over.
pub trait System {
    fn n_states(&self) -> usize;
    fn n_params(&self) -> usize;
    fn n_steps(&self) -> usize;
    /// Prepares step `k` (reads its data); called once per step, in order.
    fn begin(&mut self, k: usize) -> Result<(), Diagnostic>;
    /// The whitened residual rows of step `k` at `z`: `r` (m) and `h`
    /// (m x n, row-major), and the observation group of every row. `last`:
    /// the final linearisation of the step (its raw residuals count).
    fn observe(
        &mut self,
        z: &[f64],
        last: bool,
        r: &mut Vec<f64>,
        h: &mut Vec<f64>,
        groups: &mut Vec<usize>,
    ) -> Result<(), Diagnostic>;
    /// The state after step `k`'s transition from `z`: `x` (ns), its
    /// Jacobian `[A B]` (ns x n, row-major) and the process noise
    /// variances `q` (ns).
    fn propagate(&mut self, z: &[f64], x: &mut [f64], phi: &mut [f64], q: &mut [f64]) -> Result<(), Diagnostic>;
}

/// What a run of the filter (and smoother) gives.
#[derive(Debug, Clone)]
pub struct EkfOutput {
    /// The final estimate of `z` and its covariance (n x n, row-major).
    pub z: Vec<f64>,
    pub p: Vec<f64>,
    /// Per step, the states' estimate and standard deviations (ns each),
    /// smoothed when the smoother ran, filtered otherwise.
    pub states: Vec<f64>,
    pub sigmas: Vec<f64>,
    /// Per observation group: sum of normalised innovations squared and
    /// the number of scalar updates.
    pub nis: Vec<(f64, usize)>,
    pub smoothed: bool,
}

/// Runs the filter from `z0` with covariance `p0` (n x n).
pub fn run(
    sys: &mut dyn System,
    z0: &[f64],
    p0: &[f64],
    n_groups: usize,
    settings: &EkfSettings,
) -> Result<EkfOutput, Diagnostic> {
    let (ns, np, steps) = (sys.n_states(), sys.n_params(), sys.n_steps());
    let n = ns + np;
    let smooth = settings.smoother != 0;
    if smooth {
        let bytes = (steps as u64).saturating_mul(((n + n * n + ns * n) * 8) as u64);
        if bytes > MAX_SMOOTHER_BYTES {
            return Err(Diagnostic::error(
                Kind::Solver,
                format!(
                    "the smoother would store {:.1} GB ({steps} steps of {n} states and parameters), more than its \
                     {} GB limit",
                    bytes as f64 / 1e9,
                    MAX_SMOOTHER_BYTES as f64 / 1e9
                ),
            )
            .with_help(
                "set `smoother = 0` in `solve ekf { }`: the parameters are the filter's final estimate either way",
            ));
        }
    }
    let mut z = z0.to_vec();
    let mut p = p0.to_vec();
    let mut nis = vec![(0.0, 0usize); n_groups];
    let (mut r, mut h, mut groups) = (Vec::new(), Vec::new(), Vec::new());
    let mut x_next = vec![0.0; ns];
    let mut phi = vec![0.0; ns * n];
    let mut q = vec![0.0; ns];
    let mut states = Vec::with_capacity(steps * ns);
    let mut sigmas = Vec::with_capacity(steps * ns);
    // For the smoother: every step's filtered mean and covariance, and its
    // transition to the next.
    let mut store: Vec<Stored> = Vec::new();
    let iterations = settings.iterations.max(1);
    for k in 0..steps {
        sys.begin(k)?;
        // Measurement update (iterated: from the prediction, about the last).
        let (z_pred, p_pred) = (z.clone(), p.clone());
        let mut lin = z.clone();
        for it in 0..iterations {
            if it > 0 {
                z.clone_from(&z_pred);
                p.clone_from(&p_pred);
            }
            let last = it + 1 == iterations;
            sys.observe(&lin, last, &mut r, &mut h, &mut groups)?;
            for (i, g) in groups.iter().enumerate() {
                let hi = &h[i * n..(i + 1) * n];
                // The row linearised about `lin`, at the current estimate.
                let pred: f64 = r[i] + (0..n).map(|j| hi[j] * (z[j] - lin[j])).sum::<f64>();
                let s = scalar_update(&mut z, &mut p, hi, -pred, n);
                if last {
                    nis[*g].0 += pred * pred / s;
                    nis[*g].1 += 1;
                }
            }
            lin.clone_from(&z);
        }
        if z.iter().any(|v| !v.is_finite()) {
            return Err(Diagnostic::error(Kind::Solver, format!("the filter's estimate is not finite at step {k}")));
        }
        states.extend_from_slice(&z[..ns]);
        sigmas.extend((0..ns).map(|i| p[i * n + i].max(0.0).sqrt()));
        if k + 1 == steps {
            if smooth {
                store.push(Stored { z: z.clone(), p: p.clone(), phi: Vec::new(), q: Vec::new(), x_pred: Vec::new() });
            }
            break;
        }
        sys.propagate(&z, &mut x_next, &mut phi, &mut q)?;
        if smooth {
            store.push(Stored { z: z.clone(), p: p.clone(), phi: phi.clone(), q: q.clone(), x_pred: x_next.clone() });
        }
        time_update(&mut p, &phi, &q, ns, n);
        z[..ns].copy_from_slice(&x_next);
    }
    let mut out = EkfOutput { z, p, states, sigmas, nis, smoothed: false };
    if smooth && !store.is_empty() {
        rts(&store, ns, n, &mut out)?;
    }
    Ok(out)
}

/// One scalar update with the whitened row `h` (unit variance) and its
/// innovation, Joseph form; returns the innovation variance.
fn scalar_update(z: &mut [f64], p: &mut [f64], h: &[f64], innov: f64, n: usize) -> f64 {
    let nz: Vec<usize> = (0..n).filter(|j| h[*j] != 0.0).collect();
    let u: Vec<f64> = (0..n).map(|i| nz.iter().map(|j| p[i * n + j] * h[*j]).sum()).collect();
    let hu: f64 = nz.iter().map(|j| h[*j] * u[*j]).sum();
    let s = hu + 1.0;
    let k: Vec<f64> = u.iter().map(|v| v / s).collect();
    for i in 0..n {
        z[i] += k[i] * innov;
    }
    for i in 0..n {
        for j in i..n {
            let v = p[i * n + j] - k[i] * u[j] - u[i] * k[j] + (hu + 1.0) * k[i] * k[j];
            p[i * n + j] = v;
            p[j * n + i] = v;
        }
    }
    s
}

/// `P <- Phi P Phi' + Q` for `Phi = [[A, B], [0, I]]`, `phi = [A B]`.
fn time_update(p: &mut [f64], phi: &[f64], q: &[f64], ns: usize, n: usize) {
    // T = [A B] P: ns x n.
    let mut t = vec![0.0; ns * n];
    for i in 0..ns {
        let row = &phi[i * n..(i + 1) * n];
        for (j, rj) in row.iter().enumerate() {
            if *rj == 0.0 {
                continue;
            }
            let pj = &p[j * n..(j + 1) * n];
            let ti = &mut t[i * n..(i + 1) * n];
            for c in 0..n {
                ti[c] += rj * pj[c];
            }
        }
    }
    // New state-state block T [A B]', state-parameter block T[:, ns..].
    let mut xx = vec![0.0; ns * ns];
    for i in 0..ns {
        for j in i..ns {
            let v: f64 = (0..n).map(|c| t[i * n + c] * phi[j * n + c]).sum();
            xx[i * ns + j] = v;
            xx[j * ns + i] = v;
        }
        xx[i * ns + i] += q[i];
    }
    for i in 0..ns {
        for j in 0..ns {
            p[i * n + j] = xx[i * ns + j];
        }
        for c in ns..n {
            p[i * n + c] = t[i * n + c];
            p[c * n + i] = t[i * n + c];
        }
    }
}

/// What the smoother keeps of one filter step.
struct Stored {
    /// Filtered mean (n) and covariance (n x n).
    z: Vec<f64>,
    p: Vec<f64>,
    /// The transition to the next step `[A B]`, its noise and the
    /// predicted state (empty at the last step).
    phi: Vec<f64>,
    q: Vec<f64>,
    x_pred: Vec<f64>,
}

/// The Rauch-Tung-Striebel pass over the stored filter steps.
fn rts(store: &[Stored], ns: usize, n: usize, out: &mut EkfOutput) -> Result<(), Diagnostic> {
    let steps = store.len();
    let (zl, pl) = (&store[steps - 1].z, &store[steps - 1].p);
    let mut zs = DVector::from_column_slice(zl);
    let mut ps = DMatrix::from_row_slice(n, n, pl);
    for k in (0..steps - 1).rev() {
        let Stored { z: zf, p: pf, phi, q, x_pred } = &store[k];
        let pf_m = DMatrix::from_row_slice(n, n, pf);
        let mut full = DMatrix::<f64>::identity(n, n);
        for i in 0..ns {
            for c in 0..n {
                full[(i, c)] = phi[i * n + c];
            }
        }
        // The prediction from step k: the state part of its mean is the
        // next step's filtered mean before its update.
        let mut pp = &full * &pf_m * full.transpose();
        for i in 0..ns {
            pp[(i, i)] += q[i];
        }
        let pp = (&pp + pp.transpose()) * 0.5;
        let zf_v = DVector::from_column_slice(zf);
        // The prediction: the propagated state, the parameters unchanged.
        let mut zp = zf_v.clone();
        zp.rows_mut(0, ns).copy_from_slice(x_pred);
        // C = Pf Phi' Pp^-1, solved as Pp C' = Phi Pf.
        let rhs = &full * &pf_m;
        let ct = match pp.clone().cholesky() {
            Some(ch) => ch.solve(&rhs),
            None => match pp.clone().pseudo_inverse(1e-14) {
                Ok(inv) => inv * rhs,
                Err(_) => {
                    return Err(Diagnostic::error(Kind::Solver, "the smoother's predicted covariance is singular"));
                }
            },
        };
        let c = ct.transpose();
        let zn = &zf_v + &c * (&zs - zp);
        let pn = &pf_m + &c * (&ps - &pp) * c.transpose();
        let pn = (&pn + pn.transpose()) * 0.5;
        for i in 0..ns {
            out.states[k * ns + i] = zn[i];
            out.sigmas[k * ns + i] = pn[(i, i)].max(0.0).sqrt();
        }
        zs = zn;
        ps = pn;
    }
    let last = steps - 1;
    for i in 0..ns {
        out.states[last * ns + i] = zl[i];
        out.sigmas[last * ns + i] = pl[i * n + i].max(0.0).sqrt();
    }
    out.smoothed = true;
    Ok(())
}
