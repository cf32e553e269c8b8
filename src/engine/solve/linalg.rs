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
    /// The column-major copy a flush reflects, kept between flushes (a new
    /// zeroed one per block of 512 rows cost as much as a fifth of the
    /// QR, most of it clearing memory).
    cols: Vec<f64>,
    /// Sum of squared residuals.
    pub cost: f64,
    /// Rows pushed.
    pub rows: usize,
    /// The factor of the rows before [`Accumulator::mark_data_end`].
    data: Option<Vec<f64>>,
}

const BLOCK: usize = 512;

thread_local! {
    /// The row buffer and column copy of accumulators dropped on this
    /// thread, for the next one: a solve makes an accumulator per
    /// evaluation, and a new zeroed column copy each time took about 2% of
    /// a device-level Monte Carlo trial. The column copy keeps its length
    /// and old values, which a flush overwrites before it reads them.
    static SPARE: std::cell::RefCell<Vec<Vec<f64>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The most vectors [`SPARE`] keeps (two accumulators' worth).
const SPARES: usize = 4;

impl Drop for Accumulator {
    fn drop(&mut self) {
        let (buf, cols) = (std::mem::take(&mut self.buf), std::mem::take(&mut self.cols));
        // A thread being torn down has no pool left: the vectors are freed.
        let _ = SPARE.try_with(|s| {
            let mut s = s.borrow_mut();
            for v in [cols, buf] {
                if v.capacity() > 0 && s.len() < SPARES {
                    s.push(v);
                }
            }
        });
    }
}

/// The factor of a finished accumulation: `min |J x + r|^2` is
/// `min |R x + z|^2 + rho^2`.
#[derive(Debug, Clone)]
pub struct Factor {
    pub n: usize,
    /// n x n, row-major, upper triangular.
    pub r: Vec<f64>,
    pub z: Vec<f64>,
    pub cost: f64,
    /// `rho`, the least residual norm: `|J x + r|^2 = |R x + z|^2 + rho^2`.
    pub rho: f64,
    pub rows: usize,
    /// The n x n factor of the data's rows alone, where rows of priors
    /// followed them.
    pub data: Option<Vec<f64>>,
    /// The data rows' sums over the columns their problem carries beside
    /// the unknowns, where it carries any.
    pub carried: Option<Carried>,
}

/// Sums over rows `[j | c | r]` of the columns `c` carried beside the
/// Jacobian `j` (derivatives by parameters held, not estimated): `B = J' C`,
/// `G = C' C`, `v = C' r` and `r' r`. A consider analysis needs no more of
/// the rows, so the solve's own pass over them gives it.
///
/// Rows are kept and summed only when the sums are asked for (or once
/// they take more than 1 MB), in the order they came: a solve makes them
/// at every point it evaluates and uses those of the last it accepts.
#[derive(Debug, Clone)]
pub struct Carried {
    pub n: usize,
    pub m: usize,
    /// Rows `[j | c | r]` not yet summed.
    kept: Vec<f64>,
    /// `B`, m x n row-major (`B'`: one carried column's products a row).
    bt: Vec<f64>,
    /// `G`, m x m row-major.
    g: Vec<f64>,
    v: Vec<f64>,
    rr: f64,
}

/// The sums of [`Carried`], added up.
#[derive(Debug, Clone)]
pub struct CarriedSums {
    /// `B = J' C`, n x m, column-major (a carried column's products in a row).
    pub b_cols: Vec<f64>,
    /// `G = C' C`, m x m row-major.
    pub g: Vec<f64>,
    /// `v = C' r`.
    pub v: Vec<f64>,
    pub rr: f64,
}

impl Carried {
    /// Rows kept before they are summed: 1 MB.
    const KEPT: usize = 1 << 17;

    pub fn new(n: usize, m: usize) -> Carried {
        Carried {
            n,
            m,
            kept: Vec::with_capacity(64 * (n + m + 1)),
            bt: vec![0.0; m * n],
            g: vec![0.0; m * m],
            v: vec![0.0; m],
            rr: 0.0,
        }
    }

    /// Adds rows: their Jacobian `j` (rows x n), carried columns `c`
    /// (rows x m) and residuals `r`, row-major.
    pub fn add_rows(&mut self, j: &[f64], c: &[f64], r: &[f64]) {
        let (n, m) = (self.n, self.m);
        for ((j, c), r) in j.chunks_exact(n).zip(c.chunks_exact(m)).zip(r) {
            self.kept.extend_from_slice(j);
            self.kept.extend_from_slice(c);
            self.kept.push(*r);
        }
        if self.kept.len() > Self::KEPT {
            self.sum_kept();
        }
    }

    /// The sums over every row added.
    pub fn sums(mut self) -> CarriedSums {
        self.sum_kept();
        CarriedSums { b_cols: self.bt, g: self.g, v: self.v, rr: self.rr }
    }

    fn sum_kept(&mut self) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, as just checked.
            return unsafe { self.sum_kept_avx2() };
        }
        self.sum_kept_portable()
    }

    /// [`Carried::sum_kept`] compiled for AVX2, with the same bits (no fused
    /// multiply-add), as [`householder_avx2`].
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn sum_kept_avx2(&mut self) {
        self.sum_kept_portable()
    }

    #[inline(always)]
    fn sum_kept_portable(&mut self) {
        let (n, m) = (self.n, self.m);
        let kept = std::mem::take(&mut self.kept);
        let w = n + m + 1;
        // B' four entries at a time, held in registers over all the rows:
        // each entry's sum still runs over the rows in order, so the bits
        // are those of a pass row by row, without loading and storing B'
        // for every row.
        for (k, bk) in self.bt.chunks_exact_mut(n).enumerate() {
            let mut quads = bk.chunks_exact_mut(4);
            for (q, b) in (&mut quads).enumerate() {
                let mut acc = [b[0], b[1], b[2], b[3]];
                for row in kept.chunks_exact(w) {
                    let (x, ck) = (&row[4 * q..4 * q + 4], row[n + k]);
                    for l in 0..4 {
                        acc[l] += x[l] * ck;
                    }
                }
                b.copy_from_slice(&acc);
            }
            let done = n - quads.into_remainder().len();
            for (i, b) in bk.iter_mut().enumerate().skip(done) {
                for row in kept.chunks_exact(w) {
                    *b += row[i] * row[n + k];
                }
            }
        }
        for row in kept.chunks_exact(w) {
            let (c, r) = row[n..].split_at(m);
            let r = r[0];
            self.rr += r * r;
            for ((va, ga), ca) in self.v.iter_mut().zip(self.g.chunks_exact_mut(m)).zip(c) {
                *va += ca * r;
                for (gk, ck) in ga.iter_mut().zip(c) {
                    *gk += ca * ck;
                }
            }
        }
        self.kept = kept;
        self.kept.clear();
    }
}

impl Factor {
    /// `|J dx + r|^2` at the step `dx`, from the factor alone.
    pub fn cost_at(&self, dx: &[f64]) -> f64 {
        self.rho * self.rho + self.linearised_at(dx)
    }

    /// `|R dx + z|^2`: the part of the cost the step can change.
    pub fn linearised_at(&self, dx: &[f64]) -> f64 {
        let n = self.n;
        (0..n)
            .map(|i| {
                let v =
                    self.z[i] + self.r[i * n + i..(i + 1) * n].iter().zip(&dx[i..n]).map(|(r, d)| r * d).sum::<f64>();
                v * v
            })
            .sum()
    }
}

impl Accumulator {
    pub fn new(n: usize) -> Accumulator {
        let (mut buf, cols) = SPARE.with(|s| {
            let mut s = s.borrow_mut();
            (s.pop().unwrap_or_default(), s.pop().unwrap_or_default())
        });
        buf.clear();
        Accumulator { n, r: vec![0.0; (n + 1) * (n + 1)], buf, buf_rows: 0, cols, cost: 0.0, rows: 0, data: None }
    }

    /// The rows so far are the data's, the rest priors: the factor of the
    /// data alone is kept (the fit test counts their rank), at the price of
    /// factoring the rows pushed so far now.
    /// Only the first call counts.
    pub fn mark_data_end(&mut self) {
        if self.data.is_none() {
            self.flush();
            self.data = Some(self.leading());
        }
    }

    /// The n x n factor of the Jacobian columns, out of R.
    fn leading(&self) -> Vec<f64> {
        let (n, w) = (self.n, self.n + 1);
        let mut r = vec![0.0; n * n];
        for i in 0..n {
            r[i * n..(i + 1) * n].copy_from_slice(&self.r[i * w..i * w + n]);
        }
        r
    }

    /// Adds the rows a finished factor stands for: the QR of stacked
    /// factors is that of the stacked rows, so its rows `[R | z]` and
    /// `[0 | rho]` are pushed, counted as the rows and cost it was made of.
    pub fn absorb(&mut self, f: &Factor) {
        let n = self.n;
        let (rows, cost) = (self.rows, self.cost);
        for i in 0..n {
            self.push(&f.r[i * n..(i + 1) * n], f.z[i]);
        }
        self.push(&vec![0.0; n], f.rho);
        self.flush();
        self.rows = rows + f.rows;
        self.cost = cost + f.cost;
    }

    /// Adds one row: Jacobian entries `j` and residual `r`.
    pub fn push(&mut self, j: &[f64], r: f64) {
        if self.buf.capacity() == 0 {
            // Room for a schedule's rows without regrowing.
            self.buf.reserve(64 * (self.n + 1));
        }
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
        // Until the first block is in, R is zero: leave its rows out.
        let first = self.rows == self.buf_rows;
        // A few rows into a factor already formed (the tail of a long
        // series): Givens rotations into R beat building a blocked QR.
        if !first && self.buf_rows < 2 * w {
            let buf = std::mem::take(&mut self.buf);
            for row in buf.chunks_exact(w) {
                self.rotate_in(row);
            }
            self.buf = buf;
            self.buf.clear();
            self.buf_rows = 0;
            return;
        }
        let top = if first { 0 } else { w };
        let m = top + self.buf_rows;
        // Column-major for the reflections, written row by row: one pass
        // over the buffer instead of one per column.
        // Every entry is written: the factor's rows with their zeros, then
        // the block's.
        let mut c = std::mem::take(&mut self.cols);
        c.resize(m * w, 0.0);
        for i in 0..top {
            for k in 0..w {
                c[k * m + i] = if k < i { 0.0 } else { self.r[i * w + k] };
            }
        }
        for (i, row) in self.buf.chunks_exact(w).enumerate() {
            for (k, v) in row.iter().enumerate() {
                c[k * m + top + i] = *v;
            }
        }
        let r = qr_r_cols(&mut c[..m * w], m, w);
        self.cols = c;
        // Fewer rows than columns give the first rows of the factor; the
        // rest stay zero.
        self.r.fill(0.0);
        self.r[..r.len()].copy_from_slice(&r);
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
        let r = self.leading();
        let z = (0..n).map(|i| self.r[i * w + n]).collect();
        let rho = self.r[n * w + n].abs();
        Factor { n, r, z, cost: self.cost, rho, rows: self.rows, data: self.data.take(), carried: None }
    }
}

/// The triangular factor `R` (min(m, n) x n, row-major, zero below the
/// diagonal) of the QR decomposition of the m x n matrix with entries
/// `a(i, k)`, by Householder reflections (Golub and Van Loan, *Matrix
/// Computations*, 5.2.1) on a column-major copy, without forming `Q`:
/// `R[j][j] = -sign(a_jj) |a_j|` (a row's sign is free; nalgebra picks the
/// opposite one). Written out because the generic strides of nalgebra's QR made it 3x slower at the
/// sizes the solvers stream (54 x 15: 3.3 against 1.1 us).
pub fn qr_r(m: usize, n: usize, a: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let mut c = vec![0.0; m * n];
    for j in 0..n {
        for (i, v) in c[j * m..(j + 1) * m].iter_mut().enumerate() {
            *v = a(i, j);
        }
    }
    qr_r_cols(&mut c, m, n)
}

/// [`qr_r`] of the m x n matrix stored column-major in `c` (overwritten).
pub fn qr_r_cols(c: &mut [f64], m: usize, n: usize) -> Vec<f64> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, as just checked.
        return unsafe { householder_avx2(c, m, n) };
    }
    householder(c, m, n)
}

/// [`householder`] compiled for AVX2: twice the vector width, and the same
/// bits (no fused multiply-add: the operations and their order are those
/// of the portable build).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn householder_avx2(c: &mut [f64], m: usize, n: usize) -> Vec<f64> {
    householder(c, m, n)
}

/// The reflections of [`qr_r`] on the column-major `c` (overwritten).
#[inline(always)]
fn householder(c: &mut [f64], m: usize, n: usize) -> Vec<f64> {
    let k = m.min(n);
    if k == 0 {
        return Vec::new();
    }
    let mut out = vec![0.0; k * n];
    for j in 0..k {
        let x0 = c[j * m + j];
        // Where the column is zero below the diagonal, nothing is reflected.
        out[j * n + j] = reflect(c, m, j).unwrap_or(x0);
        for l in j + 1..n {
            out[j * n + l] = c[l * m + j];
        }
    }
    out
}

/// Reflects column `j` of the column-major `c` (`m` rows) onto its
/// diagonal and applies the reflection `H = I - tau v v'` to the columns
/// after it (rows `j..`); the diagonal entry of R, `-sign(a_jj) |a_j|`, or
/// `None` where the column is zero below the diagonal (nothing to do).
#[inline(always)]
fn reflect(c: &mut [f64], m: usize, j: usize) -> Option<f64> {
    let (left, right) = c.split_at_mut((j + 1) * m);
    let v = &mut left[j * m + j..];
    let norm = dot(v, v).sqrt();
    let x0 = v[0];
    let alpha = if x0 > 0.0 { -norm } else { norm };
    let v0 = x0 - alpha;
    if norm == 0.0 || v0 == 0.0 {
        return None;
    }
    v[0] = v0;
    // v'v = -2 alpha v0.
    let tau = -1.0 / (alpha * v0);
    for col in right.chunks_exact_mut(m) {
        let col = &mut col[j..];
        let d = tau * dot(v, col);
        for (x, vi) in col.iter_mut().zip(v.iter()) {
            *x -= d * vi;
        }
    }
    Some(alpha)
}

/// `a . b` in eight interleaved sums (a fixed order: the same bits on
/// every machine), which the compiler keeps in two vector registers (so
/// that one addition's latency overlaps the next).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    // The tail into the same sums: no chain of dependent additions.
    for (l, (x, y)) in ta.iter().zip(tb).enumerate() {
        acc[l] += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// The rank that counting singular values above `tol` times the largest
/// would give for the square n x n row-major `a` whose nonzero columns have
/// unit norm, certified without the SVD; `None` where the certificate does
/// not decide (then only the SVD can).
///
/// QR with column pivoting (Golub and Van Loan, 5.4.2) gives `A P = Q [R11
/// R12; 0 R22]` with R11 k x k. Deleting columns lowers singular values, so
/// `s_k(A) >= s_min(R11) >= 1 / |R11^-1|_F`, and `s_k+1(A) <= |R22|_F`;
/// unit columns bound `1 <= s_max <= sqrt(n)`. So `|R22|_F <= tol/2` and
/// `|R11^-1|_F < 1 / (2 tol sqrt(n))` prove rank k, with a factor two of
/// room for the rounding of the factorisation.
pub fn certified_rank(a: &[f64], n: usize, tol: f64) -> Option<usize> {
    if a.len() != n * n || a.iter().any(|x| !x.is_finite()) {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, as just checked.
        return unsafe { certified_rank_avx2(a, n, tol) };
    }
    certified_rank_portable(a, n, tol)
}

/// [`certified_rank`] compiled for AVX2, with the same bits (no fused
/// multiply-add), as [`householder_avx2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn certified_rank_avx2(a: &[f64], n: usize, tol: f64) -> Option<usize> {
    certified_rank_portable(a, n, tol)
}

#[inline(always)]
fn certified_rank_portable(a: &[f64], n: usize, tol: f64) -> Option<usize> {
    // Column-major, so that columns are contiguous.
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            c[j * n + i] = a[i * n + j];
        }
    }
    let mut norms = Vec::with_capacity(n);
    for j in 0..n {
        // Norms of the remaining columns below row j, exactly (no
        // downdating: n is small).
        norms.clear();
        norms.extend((j..n).map(|k| dot(&c[k * n + j..(k + 1) * n], &c[k * n + j..(k + 1) * n])));
        let rest: f64 = norms.iter().sum();
        if rest.sqrt() <= 0.5 * tol {
            return (inverse_frobenius2(&c, n, j) * (2.0 * tol).powi(2) * (n as f64) < 1.0).then_some(j);
        }
        let p = j + (0..norms.len()).fold(0, |b, k| if norms[k] > norms[b] { k } else { b });
        if p != j {
            let (left, right) = c.split_at_mut(p * n);
            left[j * n..(j + 1) * n].swap_with_slice(&mut right[..n]);
        }
        if let Some(alpha) = reflect(&mut c, n, j) {
            c[j * n + j] = alpha;
        }
    }
    // Full rank: the certificate of `Triangular` decides that.
    None
}

/// `|R11^-1|_F^2` of the leading k x k upper triangle of the column-major
/// n x n `c` (infinite where a pivot is zero).
fn inverse_frobenius2(c: &[f64], n: usize, k: usize) -> f64 {
    let r = |i: usize, j: usize| c[j * n + i];
    let mut total = 0.0;
    // Column l of R11^-1 by back-substitution of e_l.
    let mut x = vec![0.0; k];
    for l in 0..k {
        x.iter_mut().for_each(|v| *v = 0.0);
        for i in (0..=l).rev() {
            let mut s = if i == l { 1.0 } else { 0.0 };
            for (m, xm) in x.iter().enumerate().take(l + 1).skip(i + 1) {
                s -= r(i, m) * xm;
            }
            x[i] = s / r(i, i);
        }
        total += x[..=l].iter().map(|v| v * v).sum::<f64>();
    }
    if total.is_finite() { total } else { f64::INFINITY }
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

/// The singular values of a row-major m x n matrix, in decreasing order:
/// [`svd`] without its vectors. `None` as for [`svd`].
pub fn singular_values(a: &[f64], m: usize, n: usize) -> Option<Vec<f64>> {
    if m == 0 || n == 0 {
        return Some(Vec::new());
    }
    if a.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let svd = DMatrix::from_row_slice(m, n, a).try_svd(false, false, f64::EPSILON, 100 * (m + n) * m.min(n))?;
    let s: Vec<f64> = svd.singular_values.iter().copied().collect();
    s.iter().all(|x| x.is_finite()).then_some(s)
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

    /// A fixed pseudo-random m x n matrix (a 64-bit LCG, Knuth's MMIX
    /// constants), entries in [-1, 1), some of them zero.
    fn matrix(m: usize, n: usize, seed: u64) -> Vec<f64> {
        let mut x = seed;
        (0..m * n)
            .map(|k| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                if k % 7 == 3 { 0.0 } else { (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0 }
            })
            .collect()
    }

    #[test]
    fn householder_r_is_nalgebras_factor() {
        // R is unique up to the sign of each row: given the signs of the
        // diagonal, the entries agree to rounding.
        for (m, n) in [(54, 15), (15, 15), (69, 15), (5, 9), (1, 3), (40, 1)] {
            let a = matrix(m, n, (m * 31 + n) as u64);
            let mine = qr_r(m, n, |i, k| a[i * n + k]);
            let theirs = DMatrix::from_row_slice(m, n, &a).qr().r();
            let k = m.min(n);
            assert_eq!(mine.len(), k * n);
            for i in 0..k {
                let sign = if (mine[i * n + i] < 0.0) == (theirs[(i, i)] < 0.0) { 1.0 } else { -1.0 };
                for j in 0..n {
                    let want = if j < i { 0.0 } else { sign * theirs[(i, j)] };
                    assert!((mine[i * n + j] - want).abs() < 1e-12, "{m}x{n} ({i}, {j}): {} {want}", mine[i * n + j]);
                }
            }
        }
    }

    /// The carried sums are those of the rows summed one by one, in order
    /// (the definition), to the bit: for widths with and without a
    /// remainder after the quads of B', one to three carried columns, and
    /// rows enough to be summed in two parts (past the 1 MB mark).
    #[test]
    fn carried_sums_are_the_row_by_row_sums() {
        for (n, m, rows) in [(1, 1, 5), (4, 2, 9), (14, 3, 54), (15, 1, 33), (7, 3, 15000)] {
            let (j, c, r) = (matrix(rows, n, 1 + n as u64), matrix(rows, m, 2 + m as u64), matrix(rows, 1, 3));
            let mut carried = Carried::new(n, m);
            for block in 0..rows.div_ceil(64) {
                let at = block * 64..(block * 64 + 64).min(rows);
                carried.add_rows(&j[at.start * n..at.end * n], &c[at.start * m..at.end * m], &r[at.clone()]);
            }
            let sums = carried.sums();
            let (mut bt, mut g, mut v, mut rr) = (vec![0.0; m * n], vec![0.0; m * m], vec![0.0; m], 0.0);
            for i in 0..rows {
                let (ji, ci, ri) = (&j[i * n..(i + 1) * n], &c[i * m..(i + 1) * m], r[i]);
                for k in 0..m {
                    for a in 0..n {
                        bt[k * n + a] += ji[a] * ci[k];
                    }
                    v[k] += ci[k] * ri;
                    for l in 0..m {
                        g[k * m + l] += ci[k] * ci[l];
                    }
                }
                rr += ri * ri;
            }
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&sums.b_cols), bits(&bt), "{n} x {m}, {rows} rows: B");
            assert_eq!(bits(&sums.g), bits(&g), "{n} x {m}, {rows} rows: G");
            assert_eq!(bits(&sums.v), bits(&v), "{n} x {m}, {rows} rows: v");
            assert_eq!(rr.to_bits(), sums.rr.to_bits());
        }
    }

    #[test]
    fn a_zero_column_leaves_the_factor_finite() {
        // Column 1 is zero: no reflection for it, a zero pivot, no NaN.
        let a = [1.0, 0.0, 2.0, 3.0, 0.0, 4.0, 5.0, 0.0, 6.0];
        let r = qr_r(3, 3, |i, k| a[i * 3 + k]);
        assert!(r.iter().all(|v| v.is_finite()), "{r:?}");
        assert_eq!(r[4], 0.0);
        // R'R = A'A (first principles: Q is orthogonal).
        let (ga, gr) = (gram(&a, 3, 3), gram(&r, 3, 3));
        assert!(ga.iter().zip(&gr).all(|(x, y)| (x - y).abs() < 1e-12), "{ga:?} {gr:?}");
    }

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

    /// The first rows, however few, are factored by Householder: the
    /// normal equations of a 3-point line fit (first principles) give
    /// intercept 1/6 and slope 1.5 for y = (0, 2, 3) at t = (0, 1, 2); R'R
    /// must equal J'J. One row of two unknowns leaves the second row of R
    /// zero.
    #[test]
    fn first_rows_match_the_normal_equations() {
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
        let mut one = Accumulator::new(2);
        one.push(&[3.0, 4.0], 1.0);
        let f = one.finish();
        assert_eq!(f.r[2..], [0.0, 0.0]);
        for (got, want) in gram(&f.r, 2, 2).iter().zip([9.0, 12.0, 12.0, 16.0]) {
            assert!((got - want).abs() < 1e-14);
        }
    }

    /// Stacked factors are the factor of the stacked rows (Q is
    /// orthogonal: R'R and R'z and the least residual are J'J, J'r and the
    /// least squares cost of all the rows; first principles): two groups
    /// of 700 and 3 rows, absorbed, against all 703 pushed directly.
    #[test]
    fn absorbed_factors_are_the_factor_of_all_rows() {
        let (n, m) = (4, 703);
        let a = matrix(m, n + 1, 17);
        let row = |i: usize| (&a[i * (n + 1)..i * (n + 1) + n], a[i * (n + 1) + n]);
        let (mut direct, mut g1, mut g2) = (Accumulator::new(n), Accumulator::new(n), Accumulator::new(n));
        for i in 0..m {
            let (j, r) = row(i);
            direct.push(j, r);
            if i < 700 { g1.push(j, r) } else { g2.push(j, r) }
        }
        let mut stacked = Accumulator::new(n);
        stacked.absorb(&g1.finish());
        stacked.absorb(&g2.finish());
        let (d, s) = (direct.finish(), stacked.finish());
        assert_eq!((d.rows, s.rows), (m, m));
        assert!((d.cost - s.cost).abs() < 1e-12 * d.cost);
        assert!((d.rho - s.rho).abs() < 1e-12 * d.rho, "{} {}", d.rho, s.rho);
        // [R | z], n x (n + 1): its Gram is [R'R R'z; z'R z'z].
        let aug = |f: &Factor| -> Vec<f64> {
            (0..n).flat_map(|i| f.r[i * n..(i + 1) * n].iter().chain([&f.z[i]])).copied().collect()
        };
        let (gd, gs) = (gram(&aug(&d), n, n + 1), gram(&aug(&s), n, n + 1));
        for (x, y) in gd.iter().zip(&gs) {
            assert!((x - y).abs() < 1e-10, "{x} {y}");
        }
        // The sum of squares at a step, from either.
        let dx = [0.1, -0.2, 0.3, 0.05];
        let want: f64 =
            (0..m).map(row).map(|(j, r)| (r + j.iter().zip(&dx).map(|(a, b)| a * b).sum::<f64>()).powi(2)).sum();
        assert!((d.cost_at(&dx) / want - 1.0).abs() < 1e-12 && (s.cost_at(&dx) / want - 1.0).abs() < 1e-12);
    }

    /// A few rows after a full block take the Givens path: R'R equals J'J
    /// summed directly (first principles) over a block of a line fit and
    /// three more rows.
    #[test]
    fn givens_path_matches_the_normal_equations() {
        let mut acc = Accumulator::new(2);
        let rows: Vec<(f64, f64)> =
            (0..BLOCK).map(|k| (k as f64 / 100.0, 1.0)).chain([(0.5, 2.0), (1.5, -1.0), (2.5, 0.0)]).collect();
        let mut jtj = [0.0; 4];
        for (t, y) in &rows {
            acc.push(&[1.0, *t], -y);
            jtj[0] += 1.0;
            jtj[1] += t;
            jtj[3] += t * t;
        }
        jtj[2] = jtj[1];
        let f = acc.finish();
        for (got, want) in gram(&f.r, 2, 2).iter().zip(jtj) {
            assert!((got - want).abs() < 1e-12 * want.abs(), "{got} {want}");
        }
    }
}
