//! The search as it was before rank-one updates: every candidate a greedy
//! step or an exchange tries is scored by summing the design's information
//! and taking its log-determinant on the determinable subspace by an SVD,
//! `O(n^3)` a try. Kept as the baseline the faster search is measured
//! against (`benches/design.rs`) and compared with (`tests/analysis.rs`).

use super::search::TIE;
use super::{Criterion, log_det};
use crate::base::diagnostic::Diagnostic;

/// Greedy from the empty design, then exchanges while one helps; the
/// chosen candidates in the order the exchange leaves them.
pub(super) fn choose(crit: &Criterion, k: usize) -> Result<Vec<usize>, Diagnostic> {
    let nc = crit.cands.len();
    let scaled: Vec<Vec<f64>> = (0..nc).map(|c| crit.scaled(c)).collect();
    let score = |set: &[usize]| {
        let mut f = crit.start();
        for c in set {
            crit.add(&mut f, &scaled[*c]);
        }
        log_det(&f, &crit.basis, crit.n, crit.rank)
    };
    let mut chosen: Vec<usize> = Vec::new();
    let mut is_chosen = vec![false; nc];
    // The running information of the rows chosen so far, each candidate
    // added to a copy of it (the same additions in the same order as
    // `score` of the set with the candidate appended).
    let mut f = crit.start();
    let mut scratch = Vec::new();
    while chosen.len() < k {
        let scores: Vec<(f64, usize)> = (0..nc)
            .filter(|c| !is_chosen[*c])
            .map(|c| {
                scratch.clear();
                scratch.extend_from_slice(&f);
                crit.add(&mut scratch, &scaled[c]);
                (log_det(&scratch, &crit.basis, crit.n, crit.rank), c)
            })
            .collect();
        // Ties as the fast search breaks them: the first candidate within
        // `TIE` of the best (symmetric candidates differ by rounding only).
        let top = scores.iter().map(|s| s.0).max_by(f64::total_cmp);
        let near = |v: f64, best: f64| if best.is_finite() { v >= best - TIE } else { v.total_cmp(&best).is_eq() };
        let best = top.and_then(|t| scores.iter().find(|s| near(s.0, t)).copied());
        match best {
            Some((_, c)) => {
                chosen.push(c);
                is_chosen[c] = true;
                crit.add(&mut f, &scaled[c]);
            }
            None => break,
        }
    }
    // Exchange: swap a chosen row for an unchosen one while that helps.
    let mut current = score(&chosen);
    loop {
        let mut improved = false;
        for i in 0..chosen.len() {
            for c in 0..nc {
                if chosen.contains(&c) {
                    continue;
                }
                let mut t = chosen.clone();
                t[i] = c;
                let sc = score(&t);
                if sc > current + 1e-12 * current.abs().max(1.0) {
                    chosen = t;
                    current = sc;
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
