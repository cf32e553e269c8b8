//! The group sums of a problem affine in its unknowns
//! ([`Problem::is_affine`]) at any point, from the one pass that solves it:
//! each group's rows `[J | r]` are factored as they stream, and its sum of
//! squares at the step `dx` is `|R dx + z|^2 + rho^2` (which, unlike sums
//! of squares expanded about the start, does not cancel where the start is
//! many sigmas away).

use super::linalg::{Accumulator, Factor};
use crate::base::diagnostic::Diagnostic;
use crate::engine::data::RowSource;
use crate::engine::problem::{GroupSums, Problem, WhiteRows};

/// One pass over a problem affine in its unknowns
/// ([`Problem::is_affine`]): each data group's factors of its whitened and
/// of its raw rows, from which its sums at any point follow without
/// evaluating the rows again, and the data's factor (that of the groups'
/// factors stacked), so that no row is factored twice.
pub(crate) struct Linear {
    x0: Vec<f64>,
    /// Per data group: its whitened rows' factor, its raw rows' factor
    /// (unless the problem keeps no raw sums, [`Problem::raw_sums`]) and
    /// its count.
    groups: Vec<(Accumulator, Option<Accumulator>, usize)>,
}

impl Linear {
    pub fn new(p: &Problem, x0: &[f64]) -> Linear {
        let n = p.n_free();
        let groups =
            (0..p.groups.len()).map(|_| (Accumulator::new(n), p.raw_sums.then(|| Accumulator::new(n)), 0)).collect();
        Linear { x0: x0.to_vec(), groups }
    }

    /// Takes a data block's rows (from [`Problem::evaluate_raw`]).
    pub fn push(&mut self, w: &WhiteRows) {
        let n = self.x0.len();
        for (i, g) in w.group.iter().enumerate() {
            let (white, raw, count) = &mut self.groups[*g];
            white.push(&w.j[i * n..(i + 1) * n], w.r[i]);
            if let Some(raw) = raw {
                raw.push(&w.raw_j[i * n..(i + 1) * n], w.raw_r[i]);
            }
            *count += 1;
        }
    }

    pub fn finish(self) -> LinearSums {
        let groups = self.groups.into_iter().map(|(w, r, c)| (w.finish(), r.map(Accumulator::finish), c)).collect();
        LinearSums { x0: self.x0, groups }
    }
}

/// The finished [`Linear`].
pub(crate) struct LinearSums {
    x0: Vec<f64>,
    groups: Vec<(Factor, Option<Factor>, usize)>,
}

impl LinearSums {
    /// The group sums at `x` (priors last, from the problem's priors).
    pub fn at(&self, p: &Problem, x: &[f64]) -> Vec<GroupSums> {
        let dx: Vec<f64> = x.iter().zip(&self.x0).map(|(a, b)| a - b).collect();
        let mut sums: Vec<GroupSums> = self
            .groups
            .iter()
            .map(|(white, raw, count)| GroupSums {
                chi2: white.cost_at(&dx),
                raw2: raw.as_ref().map_or(f64::NAN, |r| r.cost_at(&dx)),
                count: *count,
            })
            .collect();
        sums.push(p.prior_sums(x));
        sums
    }

    /// An accumulator holding all the data's whitened rows, from the
    /// groups' factors (the QR of stacked factors is that of the stacked
    /// rows).
    pub fn data(&self) -> Accumulator {
        let mut acc = Accumulator::new(self.x0.len());
        for (white, _, _) in &self.groups {
            acc.absorb(white);
        }
        acc
    }
}

/// [`super::accumulate`] with the per-group factors of [`Linear`]: the
/// data's factor from theirs, the priors' rows after it.
pub(crate) fn accumulate_linear(
    p: &mut Problem,
    rows: &mut dyn RowSource,
    x: &[f64],
) -> Result<(Factor, Vec<GroupSums>, LinearSums), Diagnostic> {
    let n = p.n_free();
    let mut linear = Linear::new(p, x);
    let mut priors: Vec<(Vec<f64>, f64)> = Vec::new();
    let sums = p.evaluate_raw(rows, x, &mut |w| {
        if w.prior {
            priors.extend(w.r.iter().enumerate().map(|(i, r)| (w.j[i * n..(i + 1) * n].to_vec(), *r)));
        } else {
            linear.push(&w);
        }
    })?;
    let linear = linear.finish();
    let mut acc = linear.data();
    if !priors.is_empty() {
        acc.mark_data_end();
        for (j, r) in &priors {
            acc.push(j, *r);
        }
    }
    Ok((acc.finish(), sums, linear))
}
