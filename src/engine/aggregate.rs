//! Aggregates of recorded samples (`mean(EXPR in a)`, `rotation(w in
//! between)`) with their exact derivatives with respect to the free
//! parameters, for the stages on an interval set.
//!
//! Each aggregate's argument is compiled to one tape and evaluated over its
//! samples in batches (the rows of a [`Plan::eval_batch`] are samples), in
//! one pass per evaluation point; values and Jacobians are reduced as they
//! come. An aggregate that reads no free parameter is computed once. In a
//! stage on pairs an aggregate selecting `prev`, `next` or `between` has one
//! value per pair (row); the others one for the whole stage.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::attitude::{Integrator, Rate};
use crate::engine::recording::{Interval, Samples};
use crate::engine::tape::Tape;
use crate::engine::tape::jac::{Plan, Workspace};
use crate::lang::ir::{Input, Slot};
use crate::lang::model::{AggKind, Model, Select};
use std::ops::Range;
use std::sync::Arc;

/// Samples evaluated together.
const CHUNK: usize = 256;

/// The aggregates of one stage over one cutting of its recording.
pub struct Aggregator {
    samples: Arc<Samples>,
    n_free: usize,
    /// By aggregate id; `None` for aggregates of other interval sets.
    entries: Vec<Option<Entry>>,
    /// The free values the entries that read them were computed at.
    at: Option<Vec<f64>>,
    ws: Workspace,
}

struct Entry {
    kind: AggKind,
    len: usize,
    reads_free: bool,
    tape: Tape,
    plan: Plan,
    /// Where each tape input comes from: a free parameter (its column) or
    /// a sample column (channel position in `Samples::channels`, component).
    inputs: Vec<Source>,
    /// The samples of each row (one entry when the same for every row).
    spans: Vec<Vec<Range<usize>>>,
    /// Row-major: rows by `len`, and rows by `len` by free parameters.
    values: Vec<f64>,
    jac: Vec<f64>,
    /// The variance of one sample of each tape input that is a sample
    /// column (NaN: no noise declared), by input.
    noise: Vec<f64>,
    /// Per row, the covariance (`len` by `len`) the samples' noise induces
    /// in the aggregate; empty when some input has no declared noise.
    cov: Vec<f64>,
    done: bool,
    span: crate::base::source::Span,
}

#[derive(Debug, Clone, Copy)]
enum Source {
    Free(usize),
    Column(usize, usize),
}

impl Aggregator {
    /// Prepares the aggregates of stage `si` over `intervals` of its set.
    /// `pairs`: the stage's rows are the pairs of consecutive intervals.
    /// Parameters that are not `free` are held at `values`, earlier
    /// estimates at `estimates` (stage, slot, value).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: &Model,
        si: usize,
        set: usize,
        samples: Arc<Samples>,
        intervals: &[Interval],
        pairs: bool,
        free: &[Slot],
        values: &[f64],
        estimates: &[(usize, Slot, f64)],
    ) -> Result<Aggregator, Diagnostic> {
        let mut entries = Vec::with_capacity(model.aggregates.len());
        let used = stage_aggregates(model, si);
        for (a, agg) in model.aggregates.iter().enumerate() {
            if agg.set != set || !used.contains(&a) {
                entries.push(None);
                continue;
            }
            let spans = spans(model, set, agg, intervals, pairs)?;
            let known = |i: Input| match i {
                Input::Param(s) if !free.contains(&s) => values.get(s).copied(),
                Input::Estimate(st, s) => {
                    estimates.iter().find(|e| e.0 == st && e.1 == s).map(|e| e.2).or(values.get(s).copied())
                }
                _ => None,
            };
            let tape = Tape::compile(model.env(), &[&agg.arg], &known)?;
            let mut inputs = Vec::with_capacity(tape.inputs.len());
            for i in &tape.inputs {
                inputs.push(match *i {
                    Input::Param(s) => Source::Free(free.iter().position(|f| *f == s).unwrap_or(0)),
                    Input::Channel(c, k) => match samples.channels.iter().position(|(ch, _)| *ch == c) {
                        Some(p) => Source::Column(p, k),
                        None => {
                            return Err(Diagnostic::error(
                                Kind::Data,
                                format!(
                                    "`{}` is not in recording `{}`",
                                    model.channels[c].name, model.recordings[model.intervals[set].recording].name
                                ),
                            )
                            .at(agg.span, "aggregated here")
                            .with_help("add a `data` line for it, or a recording sampled with this one"));
                        }
                    },
                    other => return Err(Diagnostic::bug(format!("aggregate reads {other:?}"))),
                });
            }
            // Columns: the free parameters, then the sample inputs (whose
            // derivatives carry the samples' noise into the aggregate).
            let mut cols: Vec<Input> = free.iter().map(|s| Input::Param(*s)).collect();
            cols.extend(tape.inputs.iter().copied().filter(|i| matches!(i, Input::Channel(..))));
            let plan = Plan::new(&tape, &cols);
            let noise = tape
                .inputs
                .iter()
                .filter_map(|i| match *i {
                    Input::Channel(c, _) => Some(
                        crate::engine::data::effective_noise(model, &model.stages[si], c)
                            .map_or(f64::NAN, |nz| samples.sample_sigma(nz).powi(2)),
                    ),
                    _ => None,
                })
                .collect();
            let reads_free = inputs.iter().any(|s| matches!(s, Source::Free(_)));
            if matches!(agg.kind, AggKind::Rotation | AggKind::Integral) && samples.time.is_none() {
                return Err(Diagnostic::error(
                    Kind::Data,
                    format!("`{}` needs the times of the samples", agg.kind.name()),
                )
                .at(agg.span, "integrated here")
                .with_help("give the recording a `time` column or a `rate`"));
            }
            entries.push(Some(Entry {
                kind: agg.kind,
                len: agg.len,
                reads_free,
                tape,
                plan,
                inputs,
                spans,
                values: Vec::new(),
                jac: Vec::new(),
                noise,
                cov: Vec::new(),
                done: false,
                span: agg.span,
            }));
        }
        Ok(Aggregator { samples, n_free: free.len(), entries, at: None, ws: Workspace::default() })
    }

    /// Brings every aggregate up to date at the free values `x`.
    pub fn update(&mut self, x: &[f64]) -> Result<(), Diagnostic> {
        let moved = self.at.as_deref() != Some(x);
        for e in self.entries.iter_mut().flatten() {
            if !e.done || (moved && e.reads_free) {
                e.compute(&self.samples, x, self.n_free, &mut self.ws)?;
            }
        }
        if moved {
            self.at = Some(x.to_vec());
        }
        Ok(())
    }

    /// Component `k` of aggregate `a` in row `row`.
    pub fn value(&self, a: usize, row: usize, k: usize) -> f64 {
        match self.entries.get(a) {
            Some(Some(e)) => {
                let r = if e.spans.len() == 1 { 0 } else { row };
                e.values.get(r * e.len + k).copied().unwrap_or(f64::NAN)
            }
            _ => f64::NAN,
        }
    }

    /// The covariance (row-major, `len` by `len`) that the noise of the
    /// samples induces in aggregate `a` in row `row`, if every sample input
    /// has a declared noise.
    pub fn cov(&self, a: usize, row: usize) -> Option<&[f64]> {
        let e = self.entries.get(a)?.as_ref()?;
        if e.cov.is_empty() {
            return None;
        }
        let r = if e.spans.len() == 1 { 0 } else { row };
        let l = e.len * e.len;
        e.cov.get(r * l..(r + 1) * l)
    }

    /// The derivatives of component `k` of aggregate `a` in row `row` with
    /// respect to the free parameters, if it depends on any.
    pub fn jac(&self, a: usize, row: usize, k: usize) -> Option<&[f64]> {
        let e = self.entries.get(a)?.as_ref()?;
        if !e.reads_free {
            return None;
        }
        let r = if e.spans.len() == 1 { 0 } else { row };
        let at = (r * e.len + k) * self.n_free;
        e.jac.get(at..at + self.n_free)
    }
}

/// The values of a stage's aggregates in each of its rows, kept with the
/// rows of a pass (for residuals read back after the solve).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AggregateValues {
    /// By aggregate id: whether it has a value per row, its length, and its
    /// values (rows by length, or one row).
    entries: Vec<Option<(bool, usize, Vec<f64>)>>,
}

impl AggregateValues {
    /// Component `k` of aggregate `a` in row `row` (NaN if absent).
    pub fn get(&self, a: usize, row: usize, k: usize) -> f64 {
        match self.entries.get(a) {
            Some(Some((per_row, len, v))) => {
                v.get(if *per_row { row * len + k } else { k }).copied().unwrap_or(f64::NAN)
            }
            _ => f64::NAN,
        }
    }
}

impl Aggregator {
    /// The current values, for [`AggregateValues`].
    pub fn snapshot(&self) -> AggregateValues {
        AggregateValues {
            entries: self
                .entries
                .iter()
                .map(|e| e.as_ref().map(|e| (e.spans.len() != 1, e.len, e.values.clone())))
                .collect(),
        }
    }
}

impl Entry {
    fn compute(&mut self, samples: &Samples, x: &[f64], n_free: usize, ws: &mut Workspace) -> Result<(), Diagnostic> {
        let rows = self.spans.len();
        let (ni, no) = (self.tape.inputs.len(), self.tape.n_outputs());
        let nf = if self.reads_free { n_free } else { 0 };
        let nd = self.noise.len();
        let ncol = n_free + nd;
        let noisy = nd > 0 && self.noise.iter().all(|v| v.is_finite());
        let len = self.len;
        self.values.clear();
        self.values.resize(rows * len, 0.0);
        self.jac.clear();
        self.jac.resize(rows * len * n_free, 0.0);
        self.cov.clear();
        if noisy {
            self.cov.resize(rows * len * len, 0.0);
        }
        let mut inputs = Vec::with_capacity(CHUNK * ni);
        let mut out = vec![0.0; CHUNK * no];
        let mut jac = vec![0.0; CHUNK * no * ncol];
        let mut rate_d = vec![[0.0; 3]; nf];
        let time = samples.time.as_deref().unwrap_or(&[]);
        let dt = sample_interval(samples);
        for (r, spans) in self.spans.iter().enumerate() {
            let val = &mut self.values[r * len..(r + 1) * len];
            let dval = &mut self.jac[r * len * n_free..(r + 1) * len * n_free];
            let mut cov = vec![0.0; if noisy { len * len } else { 0 }];
            // Rotation: the noise of the rotation vector at the end is
            // sum_i h_i^2 C_i A_i C_i' (C_i from sample i to the end), kept
            // as sum_i h_i^2 P_i' A_i P_i with P_i from the start to i.
            let mut turn = [0.0; 9];
            let mut count = 0usize;
            let mut integ = (self.kind == AggKind::Rotation).then(|| Integrator::new(nf));
            for span in spans {
                let mut start = span.start;
                while start < span.end {
                    let m = CHUNK.min(span.end - start);
                    inputs.clear();
                    for i in start..start + m {
                        for s in &self.inputs {
                            inputs.push(match *s {
                                Source::Free(j) => x[j],
                                Source::Column(p, k) => samples.channels[p].1[k][i],
                            });
                        }
                    }
                    self.plan.eval_batch(ws, &inputs, m, &mut out[..m * no], &mut jac[..m * no * ncol]);
                    for s in 0..m {
                        let o = &out[s * no..(s + 1) * no];
                        let d = &jac[s * no * ncol..(s + 1) * no * ncol];
                        // d(output a)/d(sample input k), and the covariance
                        // the sample's noise gives outputs a and b.
                        let dd = |a: usize, k: usize| d[a * ncol + n_free + k];
                        let induced =
                            |a: usize, b: usize| (0..nd).map(|k| dd(a, k) * dd(b, k) * self.noise[k]).sum::<f64>();
                        match &mut integ {
                            Some(it) => {
                                for (j, rd) in rate_d.iter_mut().enumerate() {
                                    *rd = [d[j], d[ncol + j], d[2 * ncol + j]];
                                }
                                let i = start + s;
                                it.push(time[i], Rate { w: [o[0], o[1], o[2]], dw: &rate_d });
                                if noisy {
                                    let h = if i == span.start || i + 1 == span.end { 0.5 * dt } else { dt };
                                    let p = it.current();
                                    let a: [f64; 9] = std::array::from_fn(|k| induced(k / 3, k % 3));
                                    // turn += h^2 P' A P
                                    let pap = congruence(&p, &a, true);
                                    for (t, x) in turn.iter_mut().zip(pap) {
                                        *t += h * h * x;
                                    }
                                }
                            }
                            None => {
                                for (v, x) in val.iter_mut().zip(o) {
                                    *v += x;
                                }
                                if nf > 0 {
                                    for a in 0..len {
                                        for j in 0..n_free {
                                            dval[a * n_free + j] += d[a * ncol + j];
                                        }
                                    }
                                }
                                if noisy {
                                    for a in 0..len {
                                        for b in 0..len {
                                            cov[a * len + b] += induced(a, b);
                                        }
                                    }
                                }
                            }
                        }
                    }
                    count += m;
                    start += m;
                }
            }
            let scale = match self.kind {
                AggKind::Sum => 1.0,
                AggKind::Mean => 1.0 / count as f64,
                AggKind::Integral => dt,
                AggKind::Rotation => {
                    let mut dm = vec![[0.0; 9]; nf];
                    if let Some(it) = &integ {
                        it.matrix(val, &mut dm);
                    }
                    for (j, d) in dm.iter().enumerate() {
                        for k in 0..9 {
                            dval[k * n_free + j] = d[k];
                        }
                    }
                    if noisy {
                        rotation_cov(val, &turn, &mut cov);
                    }
                    1.0
                }
            };
            if scale != 1.0 {
                val.iter_mut().for_each(|v| *v *= scale);
                dval.iter_mut().for_each(|v| *v *= scale);
                cov.iter_mut().for_each(|v| *v *= scale * scale);
            }
            if noisy {
                self.cov[r * len * len..(r + 1) * len * len].copy_from_slice(&cov);
            }
            if count == 0 && self.kind == AggKind::Mean {
                return Err(Diagnostic::error(Kind::Data, "a mean over no samples")
                    .at(self.span, "aggregated here")
                    .with_note(format!("row {} selects no samples", r + 1)));
            }
        }
        self.done = true;
        Ok(())
    }
}

/// `P A P'` of 3 x 3 row-major matrices, or `P' A P` with `transposed`.
fn congruence(p: &[f64], a: &[f64; 9], transposed: bool) -> [f64; 9] {
    let at = |r: usize, c: usize| if transposed { p[c * 3 + r] } else { p[r * 3 + c] };
    std::array::from_fn(|k| {
        let (u, v) = (k / 3, k % 3);
        let mut acc = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                acc += at(u, i) * a[i * 3 + j] * at(v, j);
            }
        }
        acc
    })
}

/// The covariance of the nine elements of a passive rotation `p` whose
/// small error is a rotation vector `e` at the end, `p + dp = (I - [e]x) p`,
/// with covariance `P_end turn P_end'`.
fn rotation_cov(p: &[f64], turn: &[f64; 9], cov: &mut [f64]) {
    // The rotation vector's covariance in the end frame.
    let st = congruence(p, turn, false);
    // g[k][j]: element k of -[e_j]x p.
    let mut g = [[0.0; 3]; 9];
    for (j, e) in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].iter().enumerate() {
        let sk = [0.0, -e[2], e[1], e[2], 0.0, -e[0], -e[1], e[0], 0.0];
        for r in 0..3 {
            for c in 0..3 {
                let mut acc = 0.0;
                for k in 0..3 {
                    acc += sk[r * 3 + k] * p[k * 3 + c];
                }
                g[r * 3 + c][j] = -acc;
            }
        }
    }
    for a in 0..9 {
        for b in 0..9 {
            let mut acc = 0.0;
            for j in 0..3 {
                for l in 0..3 {
                    acc += g[a][j] * st[j * 3 + l] * g[b][l];
                }
            }
            cov[a * 9 + b] = acc;
        }
    }
}

/// The aggregates stage `si` reads, in its observations and `set` lines.
pub fn stage_aggregates(model: &Model, si: usize) -> Vec<usize> {
    let stage = &model.stages[si];
    let mut ids = Vec::new();
    let mut add = |i: Input| {
        if let Input::Aggregate(a, _) = i
            && !ids.contains(&a)
        {
            ids.push(a);
        }
    };
    for o in &stage.observations {
        o.residual.visit_inputs(model.env(), &mut add);
        if let Some(s) = &o.sigma {
            s.visit_inputs(model.env(), &mut add);
        }
    }
    for (_, e) in &stage.sets {
        e.visit_inputs(model.env(), &mut add);
    }
    ids
}

/// The recording's sample interval (NaN without times).
fn sample_interval(samples: &Samples) -> f64 {
    samples.interval().unwrap_or(f64::NAN)
}

/// The samples an aggregate covers in each row of its stage.
fn spans(
    model: &Model,
    set: usize,
    agg: &crate::lang::model::Aggregate,
    intervals: &[Interval],
    pairs: bool,
) -> Result<Vec<Vec<Range<usize>>>, Diagnostic> {
    let pair_rows = || -> Result<usize, Diagnostic> {
        if !pairs || intervals.len() < 2 {
            return Err(Diagnostic::error(
                Kind::Data,
                format!("interval set `{}` has {} interval(s): no pair", model.intervals[set].name, intervals.len()),
            )
            .at(agg.span, "needs a pair of intervals"));
        }
        // Pairs are consecutive in time: each interval ends before the
        // next begins.
        if let Some(k) = (1..intervals.len()).find(|&k| intervals[k].start < intervals[k - 1].end) {
            let (a, b) = (&intervals[k - 1], &intervals[k]);
            return Err(Diagnostic::error(
                Kind::Data,
                format!(
                    "intervals `{}` (samples {}..{}) and `{}` (samples {}..{}) of `{}` overlap or are out of order",
                    a.label, a.start, a.end, b.label, b.start, b.end, model.intervals[set].name
                ),
            )
            .at(agg.span, "pairs need intervals in time order, each ending before the next begins"));
        }
        Ok(intervals.len() - 1)
    };
    Ok(match &agg.select {
        Select::Labels(labels) => {
            for l in labels {
                if !intervals.iter().any(|i| i.label == *l) {
                    let have: Vec<&str> = intervals.iter().map(|i| i.label.as_str()).collect();
                    return Err(Diagnostic::error(
                        Kind::Data,
                        format!(
                            "`{}(... in {l})`: interval set `{}` has no interval `{l}`",
                            agg.kind.name(),
                            model.intervals[set].name
                        ),
                    )
                    .with_note(format!("its intervals: {}", have.join(", ")))
                    .at(agg.span, "aggregated here"));
                }
            }
            let chosen = intervals.iter().filter(|i| labels.contains(&i.label)).map(|i| i.start..i.end).collect();
            vec![chosen]
        }
        Select::Prev => {
            (0..pair_rows()?).map(|k| std::iter::once(intervals[k].start..intervals[k].end).collect()).collect()
        }
        Select::Next => {
            (0..pair_rows()?).map(|k| std::iter::once(intervals[k + 1].start..intervals[k + 1].end).collect()).collect()
        }
        Select::Between => (0..pair_rows()?)
            .map(|k| {
                let a = intervals[k].end.saturating_sub(1);
                let b = (intervals[k + 1].start + 1).max(a);
                std::iter::once(a..b).collect()
            })
            .collect(),
    })
}
