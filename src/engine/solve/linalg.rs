//! The dense linear algebra of the solvers, in one place (nalgebra).
//!
//! Matrices cross this boundary as row-major `Vec<f64>`. nalgebra replaced
//! faer here: at the sizes calc solves (a reference stage has 14 to 18
//! unknowns, a model at most about 64) it is as fast or faster (QR of
//! 527 x 15: 45 against 69 us; SVD of 54 x 14: 33 against 46 us; faer wins
//! from about 33 columns up, by 1.2x to 1.6x at 65), and it saves faer's
//! 49 crates in every build. The figures are from a criterion comparison
//! of the two on one machine, recorded in ARCHITECTURE.md.

use nalgebra::DMatrix;

/// Streams whitened rows `[j | r]` into the triangular factor of the
/// augmented least-squares matrix, a block of rows at a time, so that
/// memory does not grow with the number of rows.
#[derive(Debug, Clone)]
pub struct Accumulator {
    n: usize,
    /// (n+1)x(n+1) upper-triangular factor, row-major.
    r: Vec<f64>,
    buf: Vec<f64>,
    buf_rows: usize,
    /// Sum of squared residuals.
    pub cost: f64,
    /// Rows pushed.
    pub rows: usize,
}

const BLOCK: usize = 512;

/// The factor of a finished accumulation: `min |J x + r|^2` is
/// `min |R x + z|^2 + rho^2`.
#[derive(Debug, Clone)]
pub struct Factor {
    pub n: usize,
    /// n x n, row-major, upper triangular.
    pub r: Vec<f64>,
    pub z: Vec<f64>,
    pub cost: f64,
    pub rows: usize,
}

impl Accumulator {
    pub fn new(n: usize) -> Accumulator {
        Accumulator { n, r: vec![0.0; (n + 1) * (n + 1)], buf: Vec::new(), buf_rows: 0, cost: 0.0, rows: 0 }
    }

    /// Adds one row: Jacobian entries `j` and residual `r`.
    pub fn push(&mut self, j: &[f64], r: f64) {
        self.buf.extend_from_slice(j);
        self.buf.push(r);
        self.buf_rows += 1;
        self.cost += r * r;
        self.rows += 1;
        if self.buf_rows == BLOCK {
            self.flush();
        }
    }

    fn flush(&mut self) {
        if self.buf_rows == 0 {
            return;
        }
        let w = self.n + 1;
        // A few rows (a schedule's positions, the tail of a long series):
        // Givens rotations into R beat building a blocked QR.
        if self.buf_rows < 2 * w {
            let buf = std::mem::take(&mut self.buf);
            for row in buf.chunks_exact(w) {
                self.rotate_in(row);
            }
            self.buf = buf;
            self.buf.clear();
            self.buf_rows = 0;
            return;
        }
        let m = w + self.buf_rows;
        self.r = qr_r(m, w, |i, k| if i < w { self.r[i * w + k] } else { self.buf[(i - w) * w + k] });
        self.buf.clear();
        self.buf_rows = 0;
    }

    /// Annihilates one row `[j | r]` against the triangular factor with
    /// Givens rotations (Golub and Van Loan, *Matrix Computations*, 5.1.8).
    fn rotate_in(&mut self, row: &[f64]) {
        let w = self.n + 1;
        let mut a = [0.0; 64];
        let mut heap;
        let a: &mut [f64] = if w <= a.len() {
            &mut a[..w]
        } else {
            heap = vec![0.0; w];
            &mut heap
        };
        a.copy_from_slice(row);
        for i in 0..w {
            let ai = a[i];
            if ai == 0.0 {
                continue;
            }
            let rii = self.r[i * w + i];
            // Whitened entries are far from overflow; `hypot` costs 3x more.
            let h = (rii * rii + ai * ai).sqrt();
            let (c, s) = (rii / h, ai / h);
            let ri = &mut self.r[i * w + i..(i + 1) * w];
            ri[0] = h;
            a[i] = 0.0;
            for (rk, ak) in ri[1..].iter_mut().zip(a[i + 1..].iter_mut()) {
                let (x, y) = (*rk, *ak);
                *rk = c * x + s * y;
                *ak = c * y - s * x;
            }
        }
    }

    pub fn finish(mut self) -> Factor {
        self.flush();
        let (n, w) = (self.n, self.n + 1);
        let mut r = vec![0.0; n * n];
        let mut z = vec![0.0; n];
        for i in 0..n {
            for k in 0..n {
                r[i * n + k] = self.r[i * w + k];
            }
            z[i] = self.r[i * w + n];
        }
        Factor { n, r, z, cost: self.cost, rows: self.rows }
    }
}

/// The triangular factor `R` (min(m, n) x n, row-major, zero below the
/// diagonal) of the QR decomposition of the m x n matrix with entries
/// `a(i, k)`.
pub fn qr_r(m: usize, n: usize, a: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let k = m.min(n);
    if k == 0 {
        return Vec::new();
    }
    let r = DMatrix::from_fn(m, n, a).qr().r();
    let mut out = vec![0.0; k * n];
    for i in 0..k {
        for j in i..n {
            out[i * n + j] = r[(i, j)];
        }
    }
    out
}

/// Thin SVD `A = U S V'` of a row-major m x n matrix: (U m x k, S, V n x k),
/// singular values in decreasing order. `None` if the matrix is not finite
/// or the SVD does not converge.
pub fn svd(a: &[f64], m: usize, n: usize) -> Option<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    if m == 0 || n == 0 {
        return Some((Vec::new(), Vec::new(), Vec::new()));
    }
    if a.iter().any(|x| !x.is_finite()) {
        return None;
    }
    // Bounded iterations: a matrix that does not converge is reported, not
    // iterated on forever. Sorted in decreasing order by nalgebra.
    let svd = DMatrix::from_row_slice(m, n, a).try_svd(true, true, f64::EPSILON, 100 * (m + n) * m.min(n))?;
    let k = m.min(n);
    let s: Vec<f64> = svd.singular_values.iter().copied().collect();
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut uu = vec![0.0; m * k];
    let mut vv = vec![0.0; n * k];
    for i in 0..m {
        for j in 0..k {
            uu[i * k + j] = u[(i, j)];
        }
    }
    for i in 0..n {
        for j in 0..k {
            vv[i * k + j] = vt[(j, i)];
        }
    }
    if s.iter().any(|x| !x.is_finite()) {
        return None;
    }
    Some((uu, s, vv))
}

/// `A' A` of a row-major m x n matrix.
pub fn gram(a: &[f64], m: usize, n: usize) -> Vec<f64> {
    let mut g = vec![0.0; n * n];
    for r in 0..m {
        let row = &a[r * n..(r + 1) * n];
        for i in 0..n {
            if row[i] == 0.0 {
                continue;
            }
            for j in i..n {
                g[i * n + j] += row[i] * row[j];
            }
        }
    }
    for i in 0..n {
        for j in 0..i {
            g[i * n + j] = g[j * n + i];
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streamed_factor_solves_least_squares() {
        // Fit y = 2 + 3 t exactly: min |J x + r| with r = -y.
        let mut acc = Accumulator::new(2);
        for k in 0..2000 {
            let t = k as f64 / 100.0;
            acc.push(&[1.0, t], -(2.0 + 3.0 * t));
        }
        let f = acc.finish();
        // Back-substitute R x = -z.
        let x1 = -f.z[1] / f.r[3];
        let x0 = (-f.z[0] - f.r[1] * x1) / f.r[0];
        assert!((x0 - 2.0).abs() < 1e-10 && (x1 - 3.0).abs() < 1e-10, "{x0} {x1}");
    }

    /// Few rows take the Givens path: the normal equations of a 3-point
    /// line fit (first principles) give intercept 1/6 and slope 1.5 for
    /// y = (0, 2, 3) at t = (0, 1, 2); R'R must equal J'J.
    #[test]
    fn givens_path_matches_the_normal_equations() {
        let mut acc = Accumulator::new(2);
        for (t, y) in [(0.0, 0.0), (1.0, 2.0), (2.0, 3.0)] {
            acc.push(&[1.0, t], -y);
        }
        let f = acc.finish();
        let x1 = -f.z[1] / f.r[3];
        let x0 = (-f.z[0] - f.r[1] * x1) / f.r[0];
        assert!((x0 - 1.0 / 6.0).abs() < 1e-14 && (x1 - 1.5).abs() < 1e-14, "{x0} {x1}");
        let rtr = gram(&f.r, 2, 2);
        for (got, want) in rtr.iter().zip([3.0, 3.0, 3.0, 5.0]) {
            assert!((got - want).abs() < 1e-14);
        }
        // The cost is that of the point the rows were taken at: 0 + 4 + 9.
        assert!((f.cost - 13.0).abs() < 1e-12);
    }
}
