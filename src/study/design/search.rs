//! The D-optimal search by low-rank updates of the design's information.
//!
//! On the determinable subspace a candidate `c` adds `G_c G_c'` to the
//! information `M` (`G_c`: its `m` whitened rows, scaled and projected,
//! `rank x m`). With `L` the Cholesky factor of `M` and `W_c = L^-1 G_c`,
//! the determinant lemma gives what adding or swapping costs without
//! factoring `M` again:
//!
//! - adding `c`: `det(M + G_c G_c') / det(M) = det(I + W_c' W_c)`;
//! - swapping chosen `e` for `c`: `det(M - G_e G_e' + G_c G_c') / det(M)`
//!   is the determinant of `[[I + W_c' W_c, W_c' W_e], [-W_e' W_c, I - W_e' W_e]]`
//!   (the lemma for `M + U C U'` with `U = [G_c G_e]`, `C = diag(I, -I)`).
//!
//! A try is `O(m rank^2)` for `W_c` (kept until `M` changes) and `O(m^3)`
//! for the small determinant, where factoring again is `O(n^3)`. `M` is
//! factored afresh only when a step is taken, so rounding does not build
//! up. The steps are those of `reference.rs`: greedy from the empty design
//! (the ridge), then first-improvement exchanges, position by position,
//! until a whole pass improves nothing.

use super::Criterion;
use crate::base::diagnostic::Diagnostic;
use nalgebra::DMatrix;

/// Gains closer than this (in log det) are equal, and the candidate that
/// comes first is taken: a greedy step does not hang on rounding where
/// candidates are symmetric (most grids are), so the choice is the same on
/// every machine and build.
pub(super) const TIE: f64 = 1e-10;

/// The Cholesky factor of a design's information on the determinable
/// subspace (`k x k`, lower, row-major) and its log-determinant.
struct Factor {
    k: usize,
    l: Vec<f64>,
    log_det: f64,
}

impl Factor {
    /// The factor of `ridge I + sum G_c G_c'` over `set`.
    fn of(g: &[Vec<f64>], ridge: f64, k: usize, set: &[usize]) -> Result<Factor, Diagnostic> {
        let mut m = DMatrix::<f64>::zeros(k, k);
        for i in 0..k {
            m[(i, i)] = ridge;
        }
        for c in set {
            for v in g[*c].chunks_exact(k) {
                for a in 0..k {
                    for b in 0..k {
                        m[(a, b)] += v[a] * v[b];
                    }
                }
            }
        }
        let l = m.cholesky().ok_or_else(|| Diagnostic::bug("a design's information is not positive definite"))?.l();
        let log_det = 2.0 * (0..k).map(|i| l[(i, i)].ln()).sum::<f64>();
        let l = (0..k).flat_map(|i| (0..k).map(move |j| (i, j))).map(|(i, j)| l[(i, j)]).collect();
        Ok(Factor { k, l, log_det })
    }

    /// `L^-1 v` for each vector of `g` (each `k` long), into `out`.
    fn whiten(&self, g: &[f64], out: &mut Vec<f64>) {
        let k = self.k;
        out.clear();
        for v in g.chunks_exact(k) {
            let base = out.len();
            for i in 0..k {
                let row = &self.l[i * k..i * k + i];
                let s = v[i] - row.iter().zip(&out[base..base + i]).map(|(a, b)| a * b).sum::<f64>();
                out.push(s / self.l[i * k + i]);
            }
        }
    }
}

/// Every candidate's `W_c` for the current factor, made when first asked
/// for after the factor changed.
struct Whitened {
    w: Vec<Vec<f64>>,
    made_for: Vec<usize>,
    factor: usize,
}

impl Whitened {
    fn new(nc: usize) -> Whitened {
        Whitened { w: vec![Vec::new(); nc], made_for: vec![usize::MAX; nc], factor: 0 }
    }

    /// The factor changed: every `W_c` is stale.
    fn refactored(&mut self) {
        self.factor += 1;
    }

    fn ensure(&mut self, f: &Factor, g: &[Vec<f64>], c: usize) {
        if self.made_for[c] != self.factor {
            f.whiten(&g[c], &mut self.w[c]);
            self.made_for[c] = self.factor;
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// ln det of a small matrix; minus infinity where it is not positive (a
/// design that loses what the subspace needs).
fn ln_det(a: DMatrix<f64>) -> f64 {
    let d = a.determinant();
    if d > 0.0 && d.is_finite() { d.ln() } else { f64::NEG_INFINITY }
}

/// ln det(M + G_c G_c') - ln det(M), from `W_c`.
fn add_gain(wc: &[f64], k: usize) -> f64 {
    let m = wc.len() / k.max(1);
    let col = |i: usize| &wc[i * k..(i + 1) * k];
    ln_det(DMatrix::from_fn(m, m, |i, j| dot(col(i), col(j)) + if i == j { 1.0 } else { 0.0 }))
}

/// ln det(M - G_e G_e' + G_c G_c') - ln det(M), from `W_c` and `W_e`.
fn swap_gain(wc: &[f64], we: &[f64], k: usize) -> f64 {
    let (mc, me) = (wc.len() / k.max(1), we.len() / k.max(1));
    let c = |i: usize| &wc[i * k..(i + 1) * k];
    let e = |i: usize| &we[i * k..(i + 1) * k];
    let s = DMatrix::from_fn(mc + me, mc + me, |i, j| {
        let one = if i == j { 1.0 } else { 0.0 };
        match (i < mc, j < mc) {
            (true, true) => one + dot(c(i), c(j)),
            (true, false) => dot(c(i), e(j - mc)),
            (false, true) => -dot(e(i - mc), c(j)),
            (false, false) => one - dot(e(i - mc), e(j - mc)),
        }
    });
    ln_det(s)
}

/// Greedy from the empty design, then exchanges while one helps; the
/// chosen candidates in the order the exchange leaves them.
pub(super) fn choose(crit: &Criterion, want: usize) -> Result<Vec<usize>, Diagnostic> {
    let nc = crit.cands.len();
    let k = crit.rank;
    if k == 0 {
        // Nothing is determinable: every design scores alike.
        return Ok((0..want.min(nc)).collect());
    }
    let g: Vec<Vec<f64>> = (0..nc).map(|c| crit.projected(c)).collect();
    let mut chosen: Vec<usize> = Vec::new();
    let mut is_chosen = vec![false; nc];
    let mut f = Factor::of(&g, crit.ridge, k, &chosen)?;
    let mut cache = Whitened::new(nc);
    let mut gains = vec![f64::NEG_INFINITY; nc];
    while chosen.len() < want {
        for c in (0..nc).filter(|c| !is_chosen[*c]) {
            cache.ensure(&f, &g, c);
            gains[c] = add_gain(&cache.w[c], k);
        }
        let Some(best) = (0..nc).filter(|c| !is_chosen[*c]).map(|c| gains[c]).max_by(f64::total_cmp) else {
            break;
        };
        let near = |v: f64| if best.is_finite() { v >= best - TIE } else { v.total_cmp(&best).is_eq() };
        let Some(c) = (0..nc).find(|c| !is_chosen[*c] && near(gains[*c])) else { break };
        chosen.push(c);
        is_chosen[c] = true;
        f = Factor::of(&g, crit.ridge, k, &chosen)?;
        cache.refactored();
    }
    // Exchange: swap a chosen row for an unchosen one while that helps.
    loop {
        let mut improved = false;
        for i in 0..chosen.len() {
            for c in 0..nc {
                if is_chosen[c] {
                    continue;
                }
                let e = chosen[i];
                cache.ensure(&f, &g, c);
                cache.ensure(&f, &g, e);
                let gain = swap_gain(&cache.w[c], &cache.w[e], k);
                if gain > 1e-12 * f.log_det.abs().max(1.0) {
                    is_chosen[e] = false;
                    is_chosen[c] = true;
                    chosen[i] = c;
                    f = Factor::of(&g, crit.ridge, k, &chosen)?;
                    cache.refactored();
                    improved = true;
                }
            }
        }
        if !improved {
            break;
        }
    }
    Ok(chosen)
}
