//! Solvers: one interface, three backends.
//!
//! Every backend takes a [`Problem`] (whitened residuals of a stage), its
//! rows and a starting point, and returns a [`SolveReport`] whose
//! [`Status`] says how it ended. Backends never print. Rank deficiency is
//! found on the column-scaled whitened Jacobian; the report names the
//! unobservable directions and carries no covariance unless the stage's
//! gauge resolves them.
//!
//! - [`lsq`]: Gauss-Newton with Levenberg-Marquardt damping.
//! - [`kalman`]: sequential (iterated extended) Kalman filter.
//! - [`qp`]: Gauss-Newton whose steps are QPs (clarabel), for bounds and
//!   linear constraints.
//! - [`none`]: no solve; the residuals and the information at the given
//!   values (published parameters, say).

pub mod ekf;
pub mod kalman;
pub mod linalg;
mod linear;
pub mod lsq;
pub mod none;
pub mod qp;

use crate::base::diagnostic::Diagnostic;
use crate::base::settings::{KalmanSettings, LsqSettings, NoneSettings, QpSettings, SolverSpec};
use crate::engine::data::RowSource;
use crate::engine::problem::{EvalError, GroupSums, Problem, WhiteRows};
use linalg::{Accumulator, Factor, qr_r, svd};
pub use linalg::{Carried, CarriedSums};
pub(crate) use linear::{Linear, accumulate_linear};
use serde::Serialize;

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    Converged,
    MaxIterations,
    /// The data cannot determine some combination of the unknowns and the
    /// stage declares no gauge that covers it.
    RankDeficient,
    /// Bounds or constraints admit no solution.
    Infeasible,
    NumericalError,
    /// The solve converged, but the noise model rejects the fit
    /// ([`crate::engine::verdict`]); set by the pipeline, not by solvers.
    PoorFit,
}

impl Status {
    pub fn ok(self) -> bool {
        self == Status::Converged
    }

    pub fn name(self) -> &'static str {
        match self {
            Status::Converged => "converged",
            Status::MaxIterations => "max_iterations",
            Status::RankDeficient => "rank_deficient",
            Status::Infeasible => "infeasible",
            Status::NumericalError => "numerical_error",
            Status::PoorFit => "poor_fit",
        }
    }
}

/// One accepted iteration.
#[derive(Debug, Clone, Serialize)]
pub struct Iteration {
    pub cost: f64,
    /// Largest step, in standard deviations of its parameter.
    pub step_sigmas: f64,
    pub lambda: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SolveReport {
    pub status: Status,
    /// Final values of the free parameters.
    pub x: Vec<f64>,
    /// Row-major covariance of `x`; `None` when it would mean nothing.
    pub covariance: Option<Vec<f64>>,
    pub iterations: usize,
    pub trace: Vec<Iteration>,
    /// Rank of the whitened Jacobian (column-scaled).
    pub rank: usize,
    /// Unobservable directions in free-parameter coordinates (SI).
    pub null_space: Vec<Vec<f64>>,
    /// The stage's gauge fixed the unobservable directions.
    pub gauge_used: bool,
    /// Per observation group (priors last): final sums.
    pub groups: Vec<GroupSums>,
    pub message: Option<String>,
    /// `sigma auto`: the a-posteriori variance factor chi2 / (rows - rank)
    /// the covariance was multiplied by (set by the pipeline, not solvers).
    pub variance_factor: Option<f64>,
    /// The rank of the data alone at `x`, priors left out, where the
    /// solver formed it on the way (`lsq` with priors); else the fit test
    /// evaluates the data once more.
    pub data_rank: Option<usize>,
    /// The sums of the problem's carried columns at `x`, where the solver
    /// evaluated the rows there last (`lsq`'s accepted point).
    #[serde(skip)]
    pub carried: Option<Carried>,
}

/// What a backend needs besides the problem.
pub struct SolveInput<'a> {
    pub problem: &'a mut Problem,
    pub rows: &'a mut dyn RowSource,
    pub x0: Vec<f64>,
    pub spec: &'a SolverSpec,
    /// Free indices a declared `gauge min_norm` covers.
    pub gauge: Vec<usize>,
    /// Display-unit scale of each free parameter (SI per display unit):
    /// the metric of the minimum-norm gauge.
    pub scales: Vec<f64>,
}

/// Runs the stage's backend.
pub fn solve(input: SolveInput) -> Result<SolveReport, Diagnostic> {
    match *input.spec {
        SolverSpec::Lsq(s) => lsq::solve(input, s),
        SolverSpec::Kalman(s) => kalman::solve(input, s),
        SolverSpec::Qp(s) => qp::solve(input, s),
        SolverSpec::None(s) => none::solve(input, s),
        SolverSpec::Ekf(_) => Err(Diagnostic::bug("a state-space stage reached the static solvers")),
    }
}

/// Evaluates and accumulates the whitened problem at `x`.
pub(crate) fn accumulate(
    p: &mut Problem,
    rows: &mut dyn RowSource,
    x: &[f64],
) -> Result<(Factor, Vec<GroupSums>), Diagnostic> {
    let n = p.n_free();
    let (mut acc, mut carried) = (Accumulator::new(n), carried_sums(p));
    let sums = p.evaluate(rows, x, &mut |w| push_rows(&mut acc, carried.as_mut(), &w, n))?;
    Ok((finish(acc, carried), sums))
}

/// Pushes a block of whitened rows into the factor, and the data's rows
/// into the sums of the problem's carried columns.
fn push_rows(acc: &mut Accumulator, carried: Option<&mut Carried>, w: &WhiteRows, n: usize) {
    if w.prior {
        acc.mark_data_end();
    }
    for (i, r) in w.r.iter().enumerate() {
        acc.push(&w.j[i * n..(i + 1) * n], *r);
    }
    if let Some(c) = carried.filter(|_| !w.prior) {
        c.add_rows(w.j, w.c, w.r);
    }
}

/// Empty sums for the columns `p` carries, if it carries any.
fn carried_sums(p: &Problem) -> Option<Carried> {
    (p.n_carried() > 0).then(|| Carried::new(p.n_free(), p.n_carried()))
}

fn finish(acc: Accumulator, carried: Option<Carried>) -> Factor {
    Factor { carried, ..acc.finish() }
}

/// The data alone at `x`: the rank of their whitened Jacobian and their
/// group sums, the problem's priors left out (they are put back), as the
/// fit test and "the data alone determine N of M" count them.
pub fn data_alone(
    p: &mut Problem,
    rows: &mut dyn RowSource,
    x: &[f64],
    rank_tol: f64,
) -> Result<(usize, Vec<GroupSums>), Diagnostic> {
    let n = p.n_free();
    let priors = std::mem::take(&mut p.priors);
    let r = accumulate(p, rows, x);
    p.priors = priors;
    let (f, sums) = r?;
    Ok((Analysis::rank(&f.r, n, rank_tol).unwrap_or(0), sums))
}

/// The group sums of the data alone at `x` ([`data_alone`] without the
/// rank: no factor is formed), the problem's priors left out.
pub fn data_sums(p: &mut Problem, rows: &mut dyn RowSource, x: &[f64]) -> Result<Vec<GroupSums>, Diagnostic> {
    let priors = std::mem::take(&mut p.priors);
    let r = p.evaluate(rows, x, &mut |_| {});
    p.priors = priors;
    r
}

/// [`accumulate`] at a trial point: `None` where the model is not finite
/// there (a step to reject, not an error), the factor otherwise.
pub(crate) fn accumulate_trial(
    p: &mut Problem,
    rows: &mut dyn RowSource,
    x: &[f64],
) -> Result<Option<(Factor, Vec<GroupSums>)>, Diagnostic> {
    let n = p.n_free();
    let (mut acc, mut carried) = (Accumulator::new(n), carried_sums(p));
    let sums = p.try_evaluate(rows, x, &mut |w| push_rows(&mut acc, carried.as_mut(), &w, n));
    match sums {
        Ok(sums) => Ok(Some((finish(acc, carried), sums))),
        Err(EvalError::NotFinite(_)) => Ok(None),
        Err(EvalError::Other(d)) => Err(d),
    }
}

/// Rank analysis of an upper-triangular factor (or any square root of the
/// information), with columns scaled to unit norm so that the result does
/// not depend on units.
#[derive(Debug, Clone)]
pub(crate) struct Analysis {
    pub n: usize,
    /// Column norms (the scaling).
    pub d: Vec<f64>,
    pub u: Vec<f64>,
    pub s: Vec<f64>,
    /// Right singular vectors in scaled coordinates, n x n row-major.
    pub v: Vec<f64>,
    pub rank: usize,
}

impl Analysis {
    pub fn new(r: &[f64], m: usize, n: usize, rank_tol: f64) -> Option<Analysis> {
        let (d, sq, rows) = Self::scaled(r, m, n);
        let (u, s, v) = svd(&sq, rows, n)?;
        let rank = Self::count(&s, rank_tol);
        Some(Analysis { n, d, u, s, v, rank })
    }

    /// The rank [`Analysis::new`] finds in the n x n factor `r`, without
    /// the singular vectors: the triangular certificate where it holds,
    /// then that of a pivoted QR (`linalg::certified_rank`), else the
    /// singular values alone (a third of the SVD's work).
    pub fn rank(r: &[f64], n: usize, rank_tol: f64) -> Option<usize> {
        if Triangular::new(r, n, rank_tol).is_some() {
            return Some(n);
        }
        let (_, sq, rows) = Self::scaled(r, n, n);
        if let Some(k) = linalg::certified_rank(&sq, n, rank_tol) {
            return Some(k);
        }
        Some(Self::count(&linalg::singular_values(&sq, rows, n)?, rank_tol))
    }

    /// The column norms of `r` and `r` with its columns scaled to unit
    /// norm, padded to square so that V is complete (n x n).
    fn scaled(r: &[f64], m: usize, n: usize) -> (Vec<f64>, Vec<f64>, usize) {
        let mut d = vec![0.0; n];
        for i in 0..m {
            for k in 0..n {
                d[k] += r[i * n + k] * r[i * n + k];
            }
        }
        let d: Vec<f64> = d.iter().map(|x| if *x > 0.0 { x.sqrt() } else { 1.0 }).collect();
        let rows = m.max(n);
        let mut sq = vec![0.0; rows * n];
        for (i, v) in sq[..m * n].iter_mut().enumerate() {
            *v = r[i] / d[i % n];
        }
        (d, sq, rows)
    }

    fn count(s: &[f64], rank_tol: f64) -> usize {
        let smax = s.first().copied().unwrap_or(0.0);
        s.iter().filter(|x| **x > rank_tol * smax && **x > 0.0).count()
    }

    /// Unobservable directions in SI coordinates, each of unit scaled norm.
    pub fn null_space(&self) -> Vec<Vec<f64>> {
        (self.rank..self.n).map(|j| (0..self.n).map(|k| self.v[k * self.n + j] / self.d[k]).collect()).collect()
    }

    /// Whether every unobservable direction lies within `gauge`: at most 1 %
    /// of its (column-scaled) length outside. Small-angle models make null
    /// spaces only approximately aligned with the parameters a user names.
    pub fn gauge_covers(&self, gauge: &[usize]) -> bool {
        if self.rank == self.n {
            return true;
        }
        (self.rank..self.n).all(|j| {
            let outside: f64 =
                (0..self.n).filter(|k| !gauge.contains(k)).map(|k| self.v[k * self.n + j].powi(2)).sum::<f64>();
            outside.sqrt() < 1e-2
        })
    }

    /// Covariance `(J'J)^+` over the observable part, SI, row-major.
    pub fn covariance(&self) -> Vec<f64> {
        let n = self.n;
        let mut c = vec![0.0; n * n];
        for j in 0..self.rank {
            let w = 1.0 / (self.s[j] * self.s[j]);
            for a in 0..n {
                let va = self.v[a * n + j] / self.d[a];
                if va == 0.0 {
                    continue;
                }
                for b in 0..n {
                    c[a * n + b] += w * va * self.v[b * n + j] / self.d[b];
                }
            }
        }
        c
    }

    /// The damped step `-(J'J + lambda D'D)^+ J' r` for the factor whose
    /// scaled SVD this is, given `z = Q' r` (length m of the factor).
    pub fn step(&self, z: &[f64], m: usize, lambda: f64) -> Vec<f64> {
        let n = self.n;
        let k = self.s.len();
        let mut y = vec![0.0; n];
        for j in 0..self.rank {
            let mut uz = 0.0;
            for (i, zi) in z.iter().enumerate().take(m) {
                uz += self.u[i * k + j] * zi;
            }
            let f = self.s[j] / (self.s[j] * self.s[j] + lambda);
            for (a, ya) in y.iter_mut().enumerate() {
                *ya -= self.v[a * n + j] * f * uz;
            }
        }
        (0..n).map(|a| y[a] / self.d[a]).collect()
    }

    /// The diagonal of `covariance()`, without forming the matrix.
    pub fn variances(&self) -> Vec<f64> {
        let n = self.n;
        (0..n)
            .map(|a| {
                let row = &self.v[a * n..a * n + self.rank];
                let q: f64 = row.iter().zip(&self.s).map(|(v, s)| (v / s) * (v / s)).sum();
                q / (self.d[a] * self.d[a])
            })
            .collect()
    }

    /// Largest |step_k| / sigma_k.
    pub fn step_sigmas(&self, step: &[f64]) -> f64 {
        sigmas_of(step, &self.variances())
    }
}

/// The undamped Gauss-Newton step, variances and covariance from the
/// triangular factor alone, for a factor proven to have full rank:
/// back-substitution instead of an SVD.
///
/// The proof: with columns scaled to unit norm (`R~ = R D^-1`, as
/// [`Analysis`] scales them), `s_max(R~) <= |R~|_F = sqrt(n)` and
/// `s_min(R~) >= 1 / |R~^-1|_F`, so `|R~^-1|_F < 1 / (rank_tol sqrt(n))`
/// implies `s_min > rank_tol s_max`: the SVD would find rank `n` too.
#[derive(Debug, Clone)]
pub(crate) struct Triangular {
    n: usize,
    /// `R^-1`, upper triangular, row-major.
    rinv: Vec<f64>,
}

impl Triangular {
    /// `None` unless the factor certifiably has full rank at `rank_tol`;
    /// then only the SVD can say what the data determine.
    pub fn new(r: &[f64], n: usize, rank_tol: f64) -> Option<Triangular> {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, as just checked.
            return unsafe { Self::new_avx2(r, n, rank_tol) };
        }
        Self::new_portable(r, n, rank_tol)
    }

    /// [`Triangular::new`] compiled for AVX2, with the same bits (no fused
    /// multiply-add), as the QR is.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn new_avx2(r: &[f64], n: usize, rank_tol: f64) -> Option<Triangular> {
        Self::new_portable(r, n, rank_tol)
    }

    #[inline(always)]
    fn new_portable(r: &[f64], n: usize, rank_tol: f64) -> Option<Triangular> {
        if (0..n).any(|i| !(r[i * n + i].is_finite() && r[i * n + i] != 0.0)) {
            return None;
        }
        // The squared column norms d_i^2 of R.
        let d2: Vec<f64> = (0..n).map(|i| (0..=i).map(|k| r[k * n + i] * r[k * n + i]).sum::<f64>()).collect();
        let fails = |frob2: f64| frob2 * rank_tol * rank_tol * (n as f64) >= 1.0;
        // The inverse's diagonal is 1 / r_ii (as computed below, exactly),
        // and a variance only adds to its square: sum_i d_i^2 / r_ii^2 is
        // at most |R~^-1|_F^2, term by term and in the same roundings (a
        // sum of terms no smaller is no smaller). Where that bound fails
        // the certificate already (a factor of short rank, as of the data
        // alone), the inverse is not needed for the same answer.
        if fails((0..n).map(|i| (1.0 / r[i * n + i]) * (1.0 / r[i * n + i]) * d2[i]).sum::<f64>()) {
            return None;
        }
        // Solve R X = I (X upper triangular), in fixed lanes where they
        // give the same bits.
        let rinv =
            if n <= PADDED && r.iter().all(|v| v.is_finite()) { inverse_padded(r, n) } else { inverse_rows(r, n) };
        let t = Triangular { n, rinv };
        // |R~^-1|_F^2 = sum_i d_i^2 var_i, d_i the column norms of R.
        let frob2: f64 = t.variances().iter().zip(&d2).map(|(v, d2)| v * d2).sum();
        (frob2.is_finite() && !fails(frob2)).then_some(t)
    }

    /// `-R^-1 z`. (The sums here run over slices in index order: the
    /// same sums as over indices, without a bounds check per term.)
    pub fn step(&self, z: &[f64]) -> Vec<f64> {
        let n = self.n;
        (0..n)
            .map(|i| -self.rinv[i * n + i..(i + 1) * n].iter().zip(&z[i..n]).map(|(r, z)| r * z).sum::<f64>())
            .collect()
    }

    /// The diagonal of `(R'R)^-1 = R^-1 R^-T`.
    pub fn variances(&self) -> Vec<f64> {
        let n = self.n;
        (0..n).map(|i| self.rinv[i * n + i..(i + 1) * n].iter().map(|v| v * v).sum()).collect()
    }

    /// `(R'R)^-1`, row-major.
    pub fn covariance(&self) -> Vec<f64> {
        let n = self.n;
        let mut c = vec![0.0; n * n];
        for a in 0..n {
            for b in a..n {
                let v: f64 = self.rinv[a * n + b..(a + 1) * n]
                    .iter()
                    .zip(&self.rinv[b * n + b..(b + 1) * n])
                    .map(|(x, y)| x * y)
                    .sum();
                c[a * n + b] = v;
                c[b * n + a] = v;
            }
        }
        c
    }
}

/// The widest factor [`inverse_padded`] takes: rows of 16 lanes.
const PADDED: usize = 16;

/// `R^-1` row by row from the bottom: row i of X is
/// `(e_i - sum_k>i r_ik X_k) / r_ii`, whole rows at a time so that the
/// sums run along contiguous memory, each update over the columns from k.
/// (Inlined, as [`inverse_padded`], into [`Triangular::new`]'s AVX2 build.)
#[inline(always)]
fn inverse_rows(r: &[f64], n: usize) -> Vec<f64> {
    let mut rinv = vec![0.0; n * n];
    for i in (0..n).rev() {
        let (head, below) = rinv.split_at_mut((i + 1) * n);
        let xi = &mut head[i * n..];
        for k in i + 1..n {
            let rik = r[i * n + k];
            if rik != 0.0 {
                for (x, y) in xi[k..].iter_mut().zip(&below[(k - i - 1) * n + k..(k - i) * n]) {
                    *x -= rik * y;
                }
            }
        }
        let d = 1.0 / r[i * n + i];
        xi[i] = d;
        for x in xi[i + 1..].iter_mut() {
            *x *= d;
        }
    }
    rinv
}

/// [`inverse_rows`] with every row of X held in [`PADDED`] lanes and each
/// update over all of them: fixed-width vector arithmetic in place of
/// loops a few columns long (a fifth of the time of the loops at 15
/// columns). The same bits, for a finite `R`: the lanes left of column k
/// take `r_ik * 0`, and an entry that is never `-0` (a sum from `+0` of
/// finite terms, rounded to nearest, is not) is unchanged by subtracting
/// a zero (`inverses_in_lanes_are_those_of_the_rows` checks it).
#[inline(always)]
fn inverse_padded(r: &[f64], n: usize) -> Vec<f64> {
    debug_assert!(n <= PADDED);
    let mut x = vec![[0.0f64; PADDED]; n];
    for i in (0..n).rev() {
        let (head, below) = x.split_at_mut(i + 1);
        let xi = &mut head[i];
        for (k, xk) in (i + 1..n).zip(below.iter()) {
            let rik = r[i * n + k];
            if rik != 0.0 {
                for (a, b) in xi.iter_mut().zip(xk) {
                    *a -= rik * b;
                }
            }
        }
        let d = 1.0 / r[i * n + i];
        xi[i] = d;
        for v in xi[i + 1..n].iter_mut() {
            *v *= d;
        }
    }
    let mut rinv = Vec::with_capacity(n * n);
    for row in &x {
        rinv.extend_from_slice(&row[..n]);
    }
    rinv
}

/// The decrease of the cost the linearisation predicts for `step`:
/// `|z|^2 - |R step + z|^2`. Below the cost's rounding level a solver has
/// nothing left to gain, however large the step looks in sigmas.
pub(crate) fn predicted_decrease(f: &Factor, step: &[f64]) -> f64 {
    f.z.iter().map(|v| v * v).sum::<f64>() - f.linearised_at(step)
}

/// Largest |step_k| / sigma_k given the variances.
pub(crate) fn sigmas_of(step: &[f64], variances: &[f64]) -> f64 {
    variances.iter().zip(step).filter(|(v, _)| **v > 0.0).map(|(v, s)| s.abs() / v.sqrt()).fold(0.0, f64::max)
}

/// Removes from `step` its component along the unobservable directions,
/// measured in the display units of the gauge parameters: among equally
/// good steps, the one that changes the gauge parameters least.
pub(crate) fn min_norm_in_gauge(step: &mut [f64], null: &[Vec<f64>], gauge: &[usize], scales: &[f64]) {
    let k = null.len();
    if k == 0 {
        return;
    }
    let w = |i: usize| if gauge.contains(&i) { 1.0 / (scales[i] * scales[i]) } else { 0.0 };
    let n = step.len();
    // Solve (N' W N) c = N' W step, then step -= N c.
    let mut g = vec![0.0; k * k];
    let mut rhs = vec![0.0; k];
    for a in 0..k {
        for b in 0..k {
            g[a * k + b] = (0..n).map(|i| null[a][i] * w(i) * null[b][i]).sum();
        }
        rhs[a] = (0..n).map(|i| null[a][i] * w(i) * step[i]).sum();
    }
    let Some((u, s, v)) = svd(&g, k, k) else { return };
    let smax = s.first().copied().unwrap_or(0.0);
    let mut c = vec![0.0; k];
    for j in 0..k {
        if s[j] <= 1e-12 * smax {
            continue;
        }
        let uz: f64 = (0..k).map(|i| u[i * k + j] * rhs[i]).sum();
        for a in 0..k {
            c[a] += v[a * k + j] * uz / s[j];
        }
    }
    for (a, ca) in c.iter().enumerate() {
        for i in 0..n {
            step[i] -= ca * null[a][i];
        }
    }
}

/// A report for a solve that cannot start or continue.
pub(crate) fn stopped(
    status: Status,
    x: Vec<f64>,
    a: Option<&Analysis>,
    groups: Vec<GroupSums>,
    message: String,
) -> SolveReport {
    SolveReport {
        status,
        x,
        covariance: None,
        iterations: 0,
        trace: Vec::new(),
        rank: a.map(|a| a.rank).unwrap_or(0),
        null_space: a.map(|a| a.null_space()).unwrap_or_default(),
        gauge_used: false,
        groups,
        message: Some(message),
        variance_factor: None,
        data_rank: None,
        carried: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        // The inverse in fixed lanes is the row by row one, to the bit, on
        // finite triangular factors of every width it takes, with zeros of
        // both signs above the diagonal (skipped updates, signed zero
        // products) and entries of very different sizes.
        #[test]
        fn inverses_in_lanes_are_those_of_the_rows(
            n in 0usize..=PADDED,
            e in proptest::collection::vec(
                prop_oneof![4 => -3.0..3.0f64, 1 => Just(0.0), 1 => Just(-0.0), 1 => -1e-150..1e-150f64, 1 => -1e150..1e150f64],
                PADDED * PADDED,
            ),
            diag in proptest::collection::vec(prop_oneof![0.1..5.0f64, -5.0..-0.1f64, Just(1e-200), Just(-1e200)], PADDED),
        ) {
            let mut r = vec![0.0; n * n];
            for i in 0..n {
                r[i * n + i] = diag[i];
                for k in i + 1..n {
                    r[i * n + k] = e[i * PADDED + k];
                }
            }
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            prop_assert_eq!(bits(&inverse_padded(&r, n)), bits(&inverse_rows(&r, n)));
        }

        // The certificate's early refusal (the bound from the inverse's
        // diagonal) refuses exactly what the whole certificate refuses, and
        // what it accepts carries the same inverse: on factors of full and
        // of short rank (tiny pivots), with thresholds from lenient to
        // strict and entries that overflow the bound.
        #[test]
        fn the_early_refusal_is_the_certificates(
            n in 1usize..=PADDED + 2,
            e in proptest::collection::vec(
                prop_oneof![4 => -3.0..3.0f64, 1 => Just(0.0), 1 => -1e150..1e150f64],
                (PADDED + 2) * (PADDED + 2),
            ),
            diag in proptest::collection::vec(prop_oneof![0.1..5.0f64, -5.0..-0.1f64, 1e-14..1e-6f64, Just(1e-200)], PADDED + 2),
            fixed in prop_oneof![Just(1e-12), Just(1e-9), Just(1e-6), Just(1e-3), 1e-10..1e-2f64],
            near in proptest::option::of(0.2..5.0f64),
        ) {
            let w = PADDED + 2;
            let mut r = vec![0.0; n * n];
            for i in 0..n {
                r[i * n + i] = diag[i];
                for k in i + 1..n {
                    r[i * n + k] = e[i * w + k];
                }
            }
            // The certificate as it was, without the early refusal.
            let rinv = if n <= PADDED && r.iter().all(|v| v.is_finite()) { inverse_padded(&r, n) } else { inverse_rows(&r, n) };
            let t = Triangular { n, rinv };
            let frob2: f64 = t
                .variances()
                .iter()
                .enumerate()
                .map(|(i, v)| v * (0..=i).map(|k| r[k * n + i] * r[k * n + i]).sum::<f64>())
                .sum();
            // A threshold fixed, or set near where this factor's
            // certificate turns (frob2 tol^2 n = 1 at `near` = 1).
            let tol = match near {
                Some(q) if frob2.is_finite() && frob2 > 0.0 => (q / (frob2 * n as f64)).sqrt(),
                _ => fixed,
            };
            let whole = (frob2.is_finite() && frob2 * tol * tol * (n as f64) < 1.0).then_some(t);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let new = Triangular::new(&r, n, tol);
            prop_assert_eq!(new.as_ref().map(|t| bits(&t.rinv)), whole.as_ref().map(|t| bits(&t.rinv)));
        }
    }

    /// The rank without the singular vectors is the rank with them: full
    /// (the certificate), one short (a zero row and a repeated column:
    /// first principles), and two short.
    #[test]
    fn rank_alone_is_the_analysis_rank() {
        let full = [2.0, 0.5, -1.0, 0.0, 1.5, 0.25, 0.0, 0.0, 0.75];
        let one_short = [1.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0];
        let two_short = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        for (r, want) in [(&full, 3), (&one_short, 2), (&two_short, 1)] {
            assert_eq!(Analysis::new(r, 3, 3, 1e-9).expect("svd").rank, want);
            assert_eq!(Analysis::rank(r, 3, 1e-9), Some(want));
        }
    }

    /// The pivoted-QR certificate agrees with the SVD on factors of known
    /// rank (first principles: the triangular factor of a product of n x k
    /// and k x n matrices has rank k), including ones a singular value
    /// 1e-12 below the rest (certified) and 1e-9 (near the threshold: the
    /// certificate declines and the SVD decides), and with columns of very
    /// different scales (the count is in unit-column scaling).
    #[test]
    fn certified_rank_is_the_svd_rank() {
        let lcg = |seed: u64, len: usize| -> Vec<f64> {
            let mut x = seed;
            (0..len)
                .map(|_| {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
                })
                .collect()
        };
        let n = 15;
        let mut certified = 0;
        for (seed, k, tiny) in [(1, 15, 0.0), (2, 13, 0.0), (3, 9, 0.0), (4, 1, 0.0), (5, 12, 1e-12), (6, 14, 1e-9)] {
            let (b, c) = (lcg(seed, 2 * n * k), lcg(seed + 100, k * n));
            let extra = lcg(seed + 200, 2 * n * n);
            // A = B C + tiny E, 2n x n, columns scaled by 10^(j mod 5).
            let a: Vec<f64> = (0..2 * n * n)
                .map(|idx| {
                    let (i, j) = (idx / n, idx % n);
                    let bc: f64 = (0..k).map(|l| b[i * k + l] * c[l * n + j]).sum();
                    (bc + tiny * extra[idx]) * 10f64.powi((j % 5) as i32)
                })
                .collect();
            let r = qr_r(2 * n, n, |i, j| a[i * n + j]);
            let want = Analysis::new(&r, n, n, 1e-9).expect("svd").rank;
            assert_eq!(Analysis::rank(&r, n, 1e-9), Some(want), "seed {seed}");
            if tiny == 0.0 || tiny == 1e-12 {
                assert_eq!(want, k, "seed {seed}");
            }
            let (_, sq, _) = Analysis::scaled(&r, n, n);
            if let Some(got) = linalg::certified_rank(&sq, n, 1e-9) {
                assert_eq!(got, want, "seed {seed}");
                certified += 1;
            }
        }
        // The rank-deficient cases away from the threshold (and only those).
        assert_eq!(certified, 4);
        // And over 300 more of every size up to 12, rank, gap and column
        // scaling: whenever the certificate speaks, it says the SVD's rank.
        let (mut spoke, mut total) = (0, 0);
        for seed in 0..300u64 {
            let n = 2 + (seed % 11) as usize;
            let k = (seed / 11 % (n as u64 + 1)) as usize;
            let tiny = [0.0, 1e-13, 1e-6][(seed % 3) as usize];
            let (b, c, e) = (lcg(seed + 1000, 2 * n * k), lcg(seed + 2000, k * n), lcg(seed + 3000, 2 * n * n));
            let scale = lcg(seed + 4000, n);
            let a: Vec<f64> = (0..2 * n * n)
                .map(|idx| {
                    let (i, j) = (idx / n, idx % n);
                    let bc: f64 = (0..k).map(|l| b[i * k + l] * c[l * n + j]).sum();
                    (bc + tiny * e[idx]) * 10f64.powf(4.0 * scale[j])
                })
                .collect();
            let r = qr_r(2 * n, n, |i, j| a[i * n + j]);
            let want = Analysis::new(&r, n, n, 1e-9).expect("svd").rank;
            assert_eq!(Analysis::rank(&r, n, 1e-9), Some(want), "seed {seed}");
            let (_, sq, _) = Analysis::scaled(&r, n, n);
            if let Some(got) = linalg::certified_rank(&sq, n, 1e-9) {
                assert_eq!(got, want, "seed {seed}: n {n}, k {k}, gap {tiny}");
                spoke += 1;
            }
            total += 1;
        }
        assert!(spoke > total / 3, "the certificate decided {spoke} of {total}");
    }

    /// On a full-rank factor the back-substitution path and the SVD path
    /// are the same linear algebra: equal steps and variances.
    #[test]
    fn triangular_path_equals_the_svd_path() {
        let n = 3;
        let r = [2.0, 0.5, -1.0, 0.0, 1.5, 0.25, 0.0, 0.0, 0.75];
        let z = [0.3, -1.2, 0.9];
        let t = Triangular::new(&r, n, 1e-9).expect("well conditioned");
        let a = Analysis::new(&r, n, n, 1e-12).expect("svd");
        for (x, y) in t.step(&z).iter().zip(a.step(&z, n, 0.0)) {
            assert!((x - y).abs() < 1e-13, "{x} vs {y}");
        }
        for (x, y) in t.covariance().iter().zip(a.covariance()) {
            assert!((x - y).abs() < 1e-13, "{x} vs {y}");
        }
        // The last column within 1e-10 of the span of the first two: the
        // SVD finds rank 2 at rank_tol 1e-9, and the certificate fails.
        let singular = [1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1e-10];
        assert_eq!(Analysis::new(&singular, n, n, 1e-9).unwrap().rank, 2);
        assert!(Triangular::new(&singular, n, 1e-9).is_none());
    }
}
