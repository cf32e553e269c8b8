//! Schedule design: choose K positions from a candidate schedule to
//! maximise the log-determinant of a stage's Fisher information
//! (D-optimality), greedily and then by exchange.
//!
//! Each candidate row contributes `J_r' J_r` (whitened, noise-free data at
//! the truth, the stage's dwell). Where the stage cannot determine every
//! unknown on any subset (the fine stage's rigid rotations), the
//! determinant is taken on the subspace the whole candidate set determines.
//! The search (`search.rs`) updates a factor of the design's information
//! by the rows a step adds or swaps (the determinant lemma) instead of
//! factoring the information again for every candidate it tries;
//! `reference.rs` is the search that does factor again, kept as the
//! baseline of `benches/design.rs` and of the test that both choose alike
//! ([`design_reference`]).
//! References: Fedorov, *Theory of Optimal Experiments*, 1972; Atkinson,
//! Donev and Tobias, *Optimum Experimental Designs*, 2007, ch. 12.

mod reference;
mod search;

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::data::noise_free_rows;
use crate::engine::jacobian::stage_point;
use crate::engine::problem::Problem;
use crate::engine::solve::linalg::svd;
use crate::lang::model::{Model, StageSource};
use serde::Serialize;
#[derive(Debug, Clone, Serialize)]
pub struct Design {
    pub stage: String,
    pub candidates: String,
    /// Indices of the chosen candidate rows, in candidate order.
    pub chosen: Vec<usize>,
    pub labels: Vec<String>,
    /// log det of the information on the determinable subspace.
    pub log_det: f64,
    /// The rank of all the candidates' information (the determinable
    /// subspace the score is taken on).
    pub rank: usize,
    /// The rank of the chosen rows' information: below the number of
    /// unknowns, the design leaves combinations of them undetermined.
    pub design_rank: usize,
    /// Cramer-Rao bound (SI) of each unknown under the design.
    pub crlb: Vec<Option<f64>>,
    /// The chosen schedule as `.cal` text.
    pub text: String,
}

/// The whitened Jacobian rows of every candidate: what it adds to the
/// information is `A_c' A_c`, `A_c` its rows (`m x n`, row-major).
struct Candidates {
    n: usize,
    rows: Vec<Vec<f64>>,
}

impl Candidates {
    fn len(&self) -> usize {
        self.rows.len()
    }

    /// Candidate `c`'s information matrix (n x n), summed row by row in the
    /// order the stage's residuals come.
    fn info(&self, c: usize) -> Vec<f64> {
        let n = self.n;
        let mut f = vec![0.0; n * n];
        for j in self.rows[c].chunks_exact(n) {
            for a in 0..n {
                for b in 0..n {
                    f[a * n + b] += j[a] * j[b];
                }
            }
        }
        f
    }
}

/// The whitened rows of `stage` on `candidates`, by candidate.
fn contributions(model: &Model, si: usize, cand: usize) -> Result<Candidates, Diagnostic> {
    let mut m = model.clone();
    let dwell = match &m.stages[si].source {
        StageSource::Schedule { dwell, .. } => *dwell,
        _ => {
            return Err(Diagnostic::error(
                Kind::Stage,
                format!("stage `{}` has no schedule to design", m.stages[si].name),
            ));
        }
    };
    m.stages[si].source = StageSource::Schedule { schedule: cand, dwell };
    let stage = &m.stages[si];
    let truth = m.truth_values();
    let point = stage_point(stage, &truth);
    let mut rows = noise_free_rows(&m, stage, &truth, None)?;
    if rows.rows.len() != m.schedules[cand].rows.len() {
        return Err(Diagnostic::error(
            Kind::Stage,
            "designing needs one row of data per schedule row (samples averaged)",
        ));
    }
    let free = stage.estimate.clone();
    let n = free.len();
    let mut p = Problem::new(&m, si, &free, &point)?;
    let groups = p.groups.len();
    let x: Vec<f64> = free.iter().map(|s| point[*s]).collect();
    let mut out = vec![Vec::new(); rows.rows.len()];
    let mut block = 0usize;
    p.evaluate(&mut rows, &x, &mut |w| {
        let r = block / groups;
        if let Some(f) = out.get_mut(r) {
            f.extend_from_slice(&w.j[..w.r.len() * n]);
        }
        block += 1;
    })?;
    Ok(Candidates { n, rows: out })
}

/// log det of `basis' F basis` (F n x n, basis n x k).
fn log_det(f: &[f64], basis: &[f64], n: usize, k: usize) -> f64 {
    let mut fb = vec![0.0; n * k];
    for i in 0..n {
        for j in 0..k {
            fb[i * k + j] = (0..n).map(|l| f[i * n + l] * basis[l * k + j]).sum();
        }
    }
    let mut r = vec![0.0; k * k];
    for i in 0..k {
        for j in 0..k {
            r[i * k + j] = (0..n).map(|l| basis[l * k + i] * fb[l * k + j]).sum();
        }
    }
    match svd(&r, k, k) {
        Some((_, s, _)) if s.iter().all(|x| *x > 0.0) => s.iter().map(|x| x.ln()).sum(),
        _ => f64::NEG_INFINITY,
    }
}

/// The scaled criterion of a given subset of candidate rows (to compare a
/// design with a schedule written by hand).
pub fn score(model: &Model, si: usize, cand: usize, set: &[usize]) -> Result<f64, Diagnostic> {
    let cands = contributions(model, si, cand)?;
    let crit = Criterion::new(&cands)?;
    Ok(crit.score(set))
}

/// log det on the determinable subspace of the candidate set, in columns
/// scaled by the whole set's information (the design is scale-invariant;
/// the scaling keeps the arithmetic well conditioned).
struct Criterion<'a> {
    cands: &'a Candidates,
    n: usize,
    rank: usize,
    /// The columns' scales: the square roots of the whole set's diagonal.
    d: Vec<f64>,
    /// Orthonormal basis of the determinable subspace (n x rank).
    basis: Vec<f64>,
    ridge: f64,
}

impl<'a> Criterion<'a> {
    fn new(cands: &'a Candidates) -> Result<Criterion<'a>, Diagnostic> {
        let n = cands.n;
        let mut total = vec![0.0; n * n];
        for c in 0..cands.len() {
            for (t, v) in total.iter_mut().zip(&cands.info(c)) {
                *t += v;
            }
        }
        let d: Vec<f64> = (0..n).map(|i| total[i * n + i].sqrt().max(f64::MIN_POSITIVE)).collect();
        let tot_s: Vec<f64> = (0..n * n).map(|i| total[i] / (d[i / n] * d[i % n])).collect();
        let (_, s, v) = svd(&tot_s, n, n).ok_or_else(|| Diagnostic::bug("SVD failed"))?;
        let rank = s.iter().filter(|x| **x > 1e-9 * s[0]).count();
        let basis: Vec<f64> = (0..n).flat_map(|i| (0..rank).map(move |j| (i, j))).map(|(i, j)| v[i * n + j]).collect();
        // A small ridge lets the greedy start from an empty design.
        Ok(Criterion { cands, n, rank, d, basis, ridge: 1e-9 * s[0] })
    }

    /// Candidate `c`'s information in the scaled columns (n x n).
    fn scaled(&self, c: usize) -> Vec<f64> {
        let (n, d) = (self.n, &self.d);
        self.cands.info(c).iter().enumerate().map(|(i, f)| f / (d[i / n] * d[i % n])).collect()
    }

    /// Candidate `c`'s rows in the scaled columns, projected on the basis:
    /// `m` vectors of `rank`, whose outer products sum to the projection
    /// of [`Criterion::scaled`].
    fn projected(&self, c: usize) -> Vec<f64> {
        let (n, k) = (self.n, self.rank);
        let mut out = Vec::new();
        for j in self.cands.rows[c].chunks_exact(n) {
            out.extend((0..k).map(|b| (0..n).map(|a| j[a] / self.d[a] * self.basis[a * k + b]).sum::<f64>()));
        }
        out
    }

    fn score(&self, set: &[usize]) -> f64 {
        let mut f = self.start();
        for c in set {
            self.add(&mut f, &self.scaled(*c));
        }
        log_det(&f, &self.basis, self.n, self.rank)
    }

    /// The information of the empty design: the ridge.
    fn start(&self) -> Vec<f64> {
        let n = self.n;
        let mut f = vec![0.0; n * n];
        for i in 0..n {
            f[i * n + i] = self.ridge;
        }
        f
    }

    fn add(&self, f: &mut [f64], scaled: &[f64]) {
        for (a, b) in f.iter_mut().zip(scaled) {
            *a += b;
        }
    }
}

/// The most candidate rows `calc design` chooses from (cli.md). The search
/// keeps each candidate's rows projected on the determinable subspace
/// (`m x rank` numbers) and tries a candidate in `O(m rank^2)`: 200 of
/// 10,000 candidates take seconds, where factoring the information again
/// for each try ran past 120 s.
pub const MAX_CANDIDATES: usize = 20_000;

/// Chooses `k` rows of schedule `cand` for stage `si`.
pub fn design(model: &Model, si: usize, cand: usize, k: usize) -> Result<Design, Diagnostic> {
    design_with(model, si, cand, k, search::choose)
}

/// [`design`] with the search of `reference.rs`: the same choices, each
/// candidate tried by factoring the information again.
pub fn design_reference(model: &Model, si: usize, cand: usize, k: usize) -> Result<Design, Diagnostic> {
    design_with(model, si, cand, k, reference::choose)
}

/// A search: the chosen candidates, in the order the exchange leaves them.
type Search = fn(&Criterion, usize) -> Result<Vec<usize>, Diagnostic>;

fn design_with(model: &Model, si: usize, cand: usize, k: usize, search: Search) -> Result<Design, Diagnostic> {
    let cands = contributions(model, si, cand)?;
    let nc = cands.len();
    let n = cands.n;
    if k == 0 || k > nc {
        return Err(Diagnostic::error(Kind::Value, format!("choose between 1 and {nc} rows")));
    }
    if nc > MAX_CANDIDATES {
        let sched = &model.schedules[cand];
        return Err(Diagnostic::error(
            Kind::Value,
            format!(
                "schedule `{}` has {nc} candidate rows, more than the {MAX_CANDIDATES} a design chooses from",
                sched.name
            ),
        )
        .at(sched.span, "the candidates")
        .with_help("thin the candidate grid, or design in steps on coarser ones"));
    }
    let crit = Criterion::new(&cands)?;
    let rank = crit.rank;
    let mut chosen = search(&crit, k)?;
    // The design's score as [`score`] gives it, whichever search chose.
    let current = crit.score(&chosen);
    chosen.sort();
    // Bounds under the design (unscaled information, pseudo-inverse on the
    // determinable subspace).
    let mut f = vec![0.0; n * n];
    for c in &chosen {
        for (a, b) in f.iter_mut().zip(&cands.info(*c)) {
            *a += b;
        }
    }
    let (crlb, design_rank) = bounds(&f, n);
    let sched = &model.schedules[cand];
    let stage = &model.stages[si];
    let labels: Vec<String> = chosen.iter().map(|c| sched.rows[*c].label.clone()).collect();
    let text = schedule_text(model, cand, &chosen, &stage.name, k, current);
    Ok(Design {
        stage: stage.name.clone(),
        candidates: sched.name.clone(),
        chosen,
        labels,
        log_det: current,
        rank,
        design_rank,
        crlb,
        text,
    })
}

/// The bound of each unknown under information `f`, and its rank.
fn bounds(f: &[f64], n: usize) -> (Vec<Option<f64>>, usize) {
    let d: Vec<f64> = (0..n).map(|i| f[i * n + i].sqrt().max(f64::MIN_POSITIVE)).collect();
    let s_: Vec<f64> = (0..n * n).map(|i| f[i] / (d[i / n] * d[i % n])).collect();
    let Some((_, s, v)) = svd(&s_, n, n) else { return (vec![None; n], 0) };
    let rank = s.iter().filter(|x| **x > 1e-9 * s[0]).count();
    let crlb = (0..n)
        .map(|k| {
            if (rank..n).any(|j| v[k * n + j].abs() > 1e-2) {
                return None;
            }
            let var: f64 = (0..rank).map(|j| v[k * n + j] * v[k * n + j] / s[j]).sum();
            Some(var.sqrt() / d[k])
        })
        .collect();
    (crlb, rank)
}

fn schedule_text(model: &Model, cand: usize, chosen: &[usize], stage: &str, k: usize, score: f64) -> String {
    let sched = &model.schedules[cand];
    let cols: Vec<&str> = sched.columns.iter().map(|c| model.controls[*c].name.as_str()).collect();
    // Angles read best in degrees; every other control is written in its
    // declared unit. Each cell says its unit, so the text means the same
    // pasted into any schedule.
    let in_deg = |ci: usize| {
        let u = &model.controls[ci].unit;
        u.dim.is_none() && u.text == "rad"
    };
    let how = |ci: usize| {
        let u = &model.controls[ci].unit;
        if in_deg(ci) {
            "in deg (declared in rad)".to_string()
        } else if u.text == "1" {
            "dimensionless, as declared".to_string()
        } else {
            format!("in {}, as declared", u.text)
        }
    };
    // Consecutive columns written alike share one description.
    let mut groups: Vec<(Vec<&str>, String)> = Vec::new();
    for ci in &sched.columns {
        let h = how(*ci);
        match groups.last_mut() {
            Some((names, last)) if *last == h => names.push(&model.controls[*ci].name),
            _ => groups.push((vec![&model.controls[*ci].name], h)),
        }
    }
    let values: Vec<String> = groups.iter().map(|(n, h)| format!("{} {h}", n.join(", "))).collect();
    let mut out = format!(
        "# Chosen by `calc design`: {k} of the {} rows of `{}` for stage `{stage}`,\n# maximising log det of its Fisher information ({score:.4} on the scaled,\n# determinable subspace).\n# Values: {}.\nschedule designed ({}) {{\n",
        sched.rows.len(),
        sched.name,
        values.join("; "),
        cols.join(", ")
    );
    for c in chosen {
        let row = &sched.rows[*c];
        let cells: Vec<String> = sched
            .columns
            .iter()
            .zip(&row.values)
            .map(|(ci, v)| {
                let u = &model.controls[*ci].unit;
                if in_deg(*ci) {
                    format!("({} deg)", crate::base::fmt::g(v.to_degrees(), 12))
                } else if u.text == "1" {
                    // `1` is no unit to write after a number.
                    format!("({})", crate::base::fmt::g(*v, 12))
                } else {
                    format!("({} {})", crate::base::fmt::g(v / u.scale, 12), u.text)
                }
            })
            .collect();
        let dwell = row.dwell.map(|d| format!(" dwell {} s", crate::base::fmt::g(d, 12))).unwrap_or_default();
        out.push_str(&format!("  \"{}\": {}{dwell}\n", row.label, cells.join(" ")));
    }
    out.push_str("}\n");
    out
}
