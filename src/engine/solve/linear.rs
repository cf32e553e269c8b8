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
/// evaluating the rows again (`|R dx + z|^2 + rho^2`, stable where the
/// sums of squares at the start are far larger than at the estimate).
pub(crate) struct Linear {
    x0: Vec<f64>,
    /// Per data group: its whitened rows' factor (`None` where the caller
    /// has it: a single group's rows are the data's), its raw rows' factor
    /// and count.
    groups: Vec<(Option<Accumulator>, Accumulator, usize)>,
}

impl Linear {
    /// `shared`: the problem has one data group and the caller factors the
    /// data's whitened rows alone, which are that group's
    /// ([`Linear::finish`] takes that factor).
    pub fn new(p: &Problem, x0: &[f64], shared: bool) -> Linear {
        let n = p.n_free();
        let own = !(shared && p.groups.len() == 1);
        let groups = (0..p.groups.len()).map(|_| (own.then(|| Accumulator::new(n)), Accumulator::new(n), 0)).collect();
        Linear { x0: x0.to_vec(), groups }
    }

    /// Takes a data block's rows (from [`Problem::evaluate_raw`]).
    pub fn push(&mut self, w: &WhiteRows) {
        let n = self.x0.len();
        for (i, g) in w.group.iter().enumerate() {
            let (white, raw, count) = &mut self.groups[*g];
            if let Some(white) = white {
                white.push(&w.j[i * n..(i + 1) * n], w.r[i]);
            }
            raw.push(&w.raw_j[i * n..(i + 1) * n], w.raw_r[i]);
            *count += 1;
        }
    }

    /// `data`: the factor of the data's whitened rows, where [`Linear::new`]
    /// was told it is shared.
    pub fn finish(self, data: Option<&Factor>) -> LinearSums {
        let groups = self
            .groups
            .into_iter()
            .map(|(w, r, c)| {
                let white = w.map(Accumulator::finish).or_else(|| data.cloned());
                (white, r.finish(), c)
            })
            .collect();
        LinearSums { x0: self.x0, groups }
    }
}

/// The finished [`Linear`].
pub(crate) struct LinearSums {
    x0: Vec<f64>,
    groups: Vec<(Option<Factor>, Factor, usize)>,
}

impl LinearSums {
    /// The group sums at `x` (priors last, from the problem's priors).
    pub fn at(&self, p: &Problem, x: &[f64]) -> Vec<GroupSums> {
        let dx: Vec<f64> = x.iter().zip(&self.x0).map(|(a, b)| a - b).collect();
        let mut sums: Vec<GroupSums> = self
            .groups
            .iter()
            .map(|(white, raw, count)| GroupSums {
                chi2: white.as_ref().map_or(f64::NAN, |w| w.cost_at(&dx)),
                raw2: raw.cost_at(&dx),
                count: *count,
            })
            .collect();
        sums.push(p.prior_sums(x));
        sums
    }
}

/// [`super::accumulate`] with the per-group factors of [`Linear`].
pub(crate) fn accumulate_linear(
    p: &mut Problem,
    rows: &mut dyn RowSource,
    x: &[f64],
) -> Result<(Factor, Vec<GroupSums>, LinearSums), Diagnostic> {
    let n = p.n_free();
    let mut acc = Accumulator::new(n);
    // Without priors, the factor is the data's.
    let shared = p.priors.is_empty();
    let mut linear = Linear::new(p, x, shared);
    let sums = p.evaluate_raw(rows, x, &mut |w| {
        if w.prior {
            acc.mark_data_end();
        } else {
            linear.push(&w);
        }
        for (i, r) in w.r.iter().enumerate() {
            acc.push(&w.j[i * n..(i + 1) * n], *r);
        }
    })?;
    let f = acc.finish();
    let linear = linear.finish(shared.then_some(&f));
    Ok((f, sums, linear))
}
