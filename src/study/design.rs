//! Schedule design: choose K positions from a candidate schedule to
//! maximise the log-determinant of a stage's Fisher information
//! (D-optimality), greedily and then by exchange.
//!
//! Each candidate row contributes `J_r' J_r` (whitened, noise-free data at
//! the truth, the stage's dwell). Where the stage cannot determine every
//! unknown on any subset (the fine stage's rigid rotations), the
//! determinant is taken on the subspace the whole candidate set determines.
//! References: Fedorov, *Theory of Optimal Experiments*, 1972; Atkinson,
//! Donev and Tobias, *Optimum Experimental Designs*, 2007, ch. 12.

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
    pub rank: usize,
    /// Cramer-Rao bound (SI) of each unknown under the design.
    pub crlb: Vec<Option<f64>>,
    /// The chosen schedule as `.cal` text.
    pub text: String,
}

/// Per-candidate information matrices of `stage` on `candidates`.
fn contributions(model: &Model, si: usize, cand: usize) -> Result<(Vec<Vec<f64>>, usize), Diagnostic> {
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
    let mut info = vec![vec![0.0; n * n]; rows.rows.len()];
    let mut block = 0usize;
    p.evaluate(&mut rows, &x, &mut |w| {
        let r = block / groups;
        if let Some(f) = info.get_mut(r) {
            for i in 0..w.r.len() {
                let j = &w.j[i * n..(i + 1) * n];
                for a in 0..n {
                    for b in 0..n {
                        f[a * n + b] += j[a] * j[b];
                    }
                }
            }
        }
        block += 1;
    })?;
    Ok((info, n))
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
    let (info, n) = contributions(model, si, cand)?;
    let crit = Criterion::new(&info, n)?;
    Ok(crit.score(set))
}

/// log det on the determinable subspace of the candidate set, in columns
/// scaled by the whole set's information (the design is scale-invariant;
/// the scaling keeps the arithmetic well conditioned).
struct Criterion {
    n: usize,
    rank: usize,
    scaled: Vec<Vec<f64>>,
    basis: Vec<f64>,
    ridge: f64,
}

impl Criterion {
    fn new(info: &[Vec<f64>], n: usize) -> Result<Criterion, Diagnostic> {
        let mut total = vec![0.0; n * n];
        for f in info {
            for (t, v) in total.iter_mut().zip(f) {
                *t += v;
            }
        }
        let d: Vec<f64> = (0..n).map(|i| total[i * n + i].sqrt().max(f64::MIN_POSITIVE)).collect();
        let scaled: Vec<Vec<f64>> =
            info.iter().map(|f| (0..n * n).map(|i| f[i] / (d[i / n] * d[i % n])).collect()).collect();
        let tot_s: Vec<f64> = (0..n * n).map(|i| total[i] / (d[i / n] * d[i % n])).collect();
        let (_, s, v) = svd(&tot_s, n, n).ok_or_else(|| Diagnostic::bug("SVD failed"))?;
        let rank = s.iter().filter(|x| **x > 1e-9 * s[0]).count();
        let basis: Vec<f64> = (0..n).flat_map(|i| (0..rank).map(move |j| (i, j))).map(|(i, j)| v[i * n + j]).collect();
        // A small ridge lets the greedy start from an empty design.
        Ok(Criterion { n, rank, scaled, basis, ridge: 1e-9 * s[0] })
    }

    fn score(&self, set: &[usize]) -> f64 {
        let mut f = self.start();
        for c in set {
            self.add(&mut f, *c);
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

    fn add(&self, f: &mut [f64], c: usize) {
        for (a, b) in f.iter_mut().zip(&self.scaled[c]) {
            *a += b;
        }
    }

    /// The score of the design whose information is `f` plus candidate
    /// `c`: what [`Criterion::score`] gives for the set with `c` appended,
    /// bit for bit (the same additions in the same order).
    fn score_with(&self, f: &[f64], c: usize, scratch: &mut Vec<f64>) -> f64 {
        scratch.clear();
        scratch.extend_from_slice(f);
        self.add(scratch, c);
        log_det(scratch, &self.basis, self.n, self.rank)
    }
}

/// The most candidate rows `calc design` chooses from (cli.md): the greedy
/// step scores every candidate for every row it adds and the exchange
/// every pair of a chosen and an unchosen row, each score a log-determinant
/// of the stage's unknowns; 200 of 10,000 candidates ran past 120 s.
pub const MAX_CANDIDATES: usize = 2000;

pub fn design(model: &Model, si: usize, cand: usize, k: usize) -> Result<Design, Diagnostic> {
    let (info, n) = contributions(model, si, cand)?;
    let nc = info.len();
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
    let crit = Criterion::new(&info, n)?;
    let rank = crit.rank;
    let score = |set: &[usize]| crit.score(set);
    let mut chosen: Vec<usize> = Vec::new();
    let mut is_chosen = vec![false; nc];
    // The greedy step adds each candidate to the running information of
    // the rows chosen so far (n^2 additions) instead of summing the whole
    // design again for every candidate.
    let mut f = crit.start();
    let mut scratch = Vec::new();
    while chosen.len() < k {
        let best = (0..nc)
            .filter(|c| !is_chosen[*c])
            .map(|c| (crit.score_with(&f, c, &mut scratch), c))
            .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
        match best {
            Some((_, c)) => {
                chosen.push(c);
                is_chosen[c] = true;
                crit.add(&mut f, c);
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
    chosen.sort();
    // Bounds under the design (unscaled information, pseudo-inverse on the
    // determinable subspace).
    let mut f = vec![0.0; n * n];
    for c in &chosen {
        for (a, b) in f.iter_mut().zip(&info[*c]) {
            *a += b;
        }
    }
    let crlb = bounds(&f, n);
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
        crlb,
        text,
    })
}

fn bounds(f: &[f64], n: usize) -> Vec<Option<f64>> {
    let d: Vec<f64> = (0..n).map(|i| f[i * n + i].sqrt().max(f64::MIN_POSITIVE)).collect();
    let s_: Vec<f64> = (0..n * n).map(|i| f[i] / (d[i / n] * d[i % n])).collect();
    let Some((_, s, v)) = svd(&s_, n, n) else { return vec![None; n] };
    let rank = s.iter().filter(|x| **x > 1e-9 * s[0]).count();
    (0..n)
        .map(|k| {
            if (rank..n).any(|j| v[k * n + j].abs() > 1e-2) {
                return None;
            }
            let var: f64 = (0..rank).map(|j| v[k * n + j] * v[k * n + j] / s[j]).sum();
            Some(var.sqrt() / d[k])
        })
        .collect()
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
