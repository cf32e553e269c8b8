//! Problem assembly: one stage, its data and the current parameter values,
//! turned into whitened residuals and their Jacobian with respect to the
//! free parameters.
//!
//! Whitening is by square-root information: each observation's residual is
//! multiplied by `L^-1`, where `L L' = D S D'` is the covariance the data
//! noise `S` induces through the observation (`D` is the residual's
//! derivative with respect to the measured values, derived like every other
//! derivative), or the declared `sigma`. Priors enter as pseudo-observation
//! rows. Bounds and linear constraints are collected for the QP backend.

use crate::base::diagnostic::{Diagnostic, Kind};
use crate::engine::aggregate::Aggregator;
use crate::engine::data::{ChannelLayout, Row, RowSource, stage_env, stage_expr};
use crate::engine::tape::jac::{Plan, Workspace};
use crate::engine::tape::{Dependence, Tape};
use crate::lang::ir::{Expr, Input, Slot};
use crate::lang::model::{ConstraintKind, Model, Stage};

/// One observation group of a stage.
#[derive(Debug, Clone)]
pub struct Group {
    pub name: String,
    /// Offset of its components in a row's residual vector.
    pub start: usize,
    pub len: usize,
    /// SI unit of its raw residual.
    pub unit: String,
    /// Output offset and length of its declared sigma, if any.
    sigma: Option<(usize, usize)>,
    /// The `observe` line.
    span: crate::base::source::Span,
}

/// A prior as square-root-information rows: `A (x - x0)`, one row per
/// entry, over the free parameters.
#[derive(Debug, Clone)]
pub struct Prior {
    pub x0: Vec<f64>,
    /// Row-major, rows by free parameters.
    pub sqrt_info: Vec<f64>,
    pub rows: usize,
}

impl Prior {
    /// Its whitened residuals `A (x - x0)` at `x`.
    pub fn residuals(&self, x: &[f64]) -> Vec<f64> {
        let n = x.len();
        let mut r = vec![0.0; self.rows];
        for (i, ri) in r.iter_mut().enumerate() {
            for ((a, xk), x0k) in self.sqrt_info[i * n..(i + 1) * n].iter().zip(x).zip(&self.x0) {
                if *a != 0.0 {
                    *ri += a * (xk - x0k);
                }
            }
        }
        r
    }
}

/// A linear constraint on the free parameters: `a . x + c (== | <=) 0`.
#[derive(Debug, Clone)]
pub struct LinearConstraint {
    pub a: Vec<f64>,
    pub c: f64,
    pub kind: ConstraintKind,
}

/// Per-group sums of one evaluation.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GroupSums {
    /// Sum of squared whitened residuals.
    pub chi2: f64,
    /// Sum of squared raw residuals (SI).
    pub raw2: f64,
    pub count: usize,
}

/// A whitened row block handed to a solver.
pub struct WhiteRows<'a> {
    /// Whitened residuals (model minus measurement, in sigmas).
    pub r: &'a [f64],
    /// Row-major, `r.len()` by free parameters.
    pub j: &'a [f64],
    /// Row-major, `r.len()` by the parameters the problem carries
    /// ([`Problem::carrying`]): empty where it carries none, and for priors.
    pub c: &'a [f64],
    /// A prior's rows (they come after every row of the data).
    pub prior: bool,
    /// Each row's raw residual (SI, before whitening), its raw Jacobian
    /// row-major like `j`, and the group it counts in: filled only by
    /// [`Problem::evaluate_raw`] (the raw residuals and Jacobian only where
    /// [`Problem::raw_sums`] is set), empty otherwise and for priors.
    pub raw_r: &'a [f64],
    pub raw_j: &'a [f64],
    pub group: &'a [usize],
}

/// The compiled problem of one stage.
pub struct Problem {
    pub free: Vec<Slot>,
    /// Parameters held at their values in `point` whose derivative columns
    /// the whitened rows carry beside the unknowns' ([`WhiteRows::c`]).
    carry: Vec<Slot>,
    /// Values of every slot (the free ones are overwritten by `x`).
    pub point: Vec<f64>,
    pub groups: Vec<Group>,
    pub priors: Vec<Prior>,
    pub bounds: Vec<Option<(f64, f64)>>,
    pub constraints: Vec<LinearConstraint>,
    /// Estimates of earlier stages, by (stage, slot).
    pub estimates: Vec<(usize, Slot, f64)>,
    /// Covariances of earlier stages' estimates: (stage, its estimated
    /// slots, row-major covariance). Observations that read estimates are
    /// weighted by them.
    pub estimate_cov: Vec<(usize, Vec<Slot>, Vec<f64>)>,
    /// The stage's aggregates over its intervals, set before a solve on an
    /// interval set.
    pub aggregator: Option<Aggregator>,
    /// Estimate inputs of the plan's columns after the data columns.
    est_cols: Vec<(usize, Slot)>,
    /// Aggregate inputs (aggregate, component) of the plan's last columns:
    /// their derivatives reach the free columns by the chain rule.
    agg_cols: Vec<(usize, usize)>,
    tape: Tape,
    plan: Plan,
    /// Flattened data index of each data column of the plan.
    data_cols: Vec<usize>,
    layout: ChannelLayout,
    ws: Workspace,
    inputs: Vec<f64>,
    out: Vec<f64>,
    jac: Vec<f64>,
    /// The rows of the batch being evaluated.
    batch: Vec<Row>,
    wr: Vec<f64>,
    wj: Vec<f64>,
    wc: Vec<f64>,
    /// Whether every residual is affine in the unknowns with fixed
    /// coefficients and every sigma free of them ([`Dependence`]).
    affine: bool,
    /// [`Problem::evaluate_raw`] is running: rows carry `raw` as well.
    with_raw: bool,
    /// Whether a solve of this problem wants the sums of its raw
    /// residuals where they need rows of their own
    /// ([`Problem::evaluate_raw`]; `Options::no_raw_sums` in the
    /// pipeline). Set for every solve; on by default.
    pub raw_sums: bool,
    raw: RawRows,
    /// Per-row scratch for the whitening (no allocation per row).
    scratch: Scratch,
}

/// A copy of the compiled problem with scratch of its own, and without the
/// settings of a solve (priors, estimates and their covariance, the
/// aggregates), which every solve sets: what a second runner of the same
/// model would compile.
impl Clone for Problem {
    fn clone(&self) -> Problem {
        Problem {
            free: self.free.clone(),
            carry: self.carry.clone(),
            point: self.point.clone(),
            groups: self.groups.clone(),
            priors: Vec::new(),
            bounds: self.bounds.clone(),
            constraints: self.constraints.clone(),
            estimates: Vec::new(),
            estimate_cov: Vec::new(),
            aggregator: None,
            est_cols: self.est_cols.clone(),
            agg_cols: self.agg_cols.clone(),
            tape: self.tape.clone(),
            plan: self.plan.clone(),
            data_cols: self.data_cols.clone(),
            layout: self.layout.clone(),
            ws: Workspace::default(),
            inputs: Vec::new(),
            out: Vec::new(),
            jac: Vec::new(),
            batch: Vec::new(),
            wr: Vec::new(),
            wj: Vec::new(),
            wc: Vec::new(),
            affine: self.affine,
            with_raw: false,
            raw_sums: true,
            raw: RawRows::default(),
            scratch: Scratch::default(),
        }
    }
}

/// The raw rows of one whitened block ([`WhiteRows::raw_r`]).
#[derive(Debug, Clone, Default)]
struct RawRows {
    r: Vec<f64>,
    j: Vec<f64>,
    group: Vec<usize>,
}

impl RawRows {
    fn clear(&mut self) {
        self.r.clear();
        self.j.clear();
        self.group.clear();
    }

    /// A data block: its whitened rows `r`, `j`, `c` with these raw ones.
    fn with_white<'a>(&'a self, r: &'a [f64], j: &'a [f64], c: &'a [f64]) -> WhiteRows<'a> {
        WhiteRows { r, j, c, prior: false, raw_r: &self.r, raw_j: &self.j, group: &self.group }
    }

    /// The row of component `comp` in `group`; its raw residual and
    /// Jacobian only if `values`.
    #[allow(clippy::too_many_arguments)]
    fn push(&mut self, out: &[f64], jac: &[f64], comp: usize, ncols: usize, n: usize, group: usize, values: bool) {
        if values {
            self.r.push(out[comp]);
            self.j.extend_from_slice(&jac[comp * ncols..comp * ncols + n]);
        }
        self.group.push(group);
    }
}

#[derive(Debug, Clone, Default)]
struct Scratch {
    cov: Vec<f64>,
    chol: Vec<f64>,
    comps: Vec<usize>,
    /// Residual components weighted jointly (groups without a sigma).
    joint: Vec<usize>,
    /// The group of each, and where that group's components are in `joint`.
    joint_group: Vec<usize>,
    joint_span: Vec<std::ops::Range<usize>>,
    /// Every observation weighted jointly has one component.
    singletons: bool,
    /// Which of them have noise of their own (see [`cholesky_semidefinite`]).
    keep: Vec<bool>,
    /// The largest variance in each one's observation.
    scale: Vec<f64>,
    /// The row's standard deviations of the data inputs.
    sd: Vec<f64>,
    /// An evaluation's inputs the same in every row, and the tape inputs
    /// each row supplies.
    shared: Vec<f64>,
    varying: Vec<RowInput>,
    /// Per pair of `joint` components (a, then b <= a), the columns
    /// through which they can covary ([`PairCols`]).
    pairs: Vec<PairCols>,
}

/// Where a row supplies one of the tape's per-row inputs, resolved once
/// per evaluation (not matched on the input's kind and looked up in the
/// channel layout for every row).
#[derive(Debug, Clone, Copy)]
enum RowInput {
    Control(usize),
    /// The entry of the row's flattened data.
    Data(usize),
    Time,
    Aggregate(usize, usize),
}

/// The data and estimate columns through which two jointly weighted
/// components can covary: the data columns both derivatives can be nonzero
/// in, and the estimate columns each can be nonzero in (both empty when
/// either is). An entry the plan never writes ([`Plan::structure`]) is zero
/// in every row, and [`induced`] skips zero products, so summing over these
/// columns alone makes the same additions in the same order.
///
/// Each column is kept with its offsets in the row's stacked Jacobian (all
/// components, `ncols` each), so that a row's pair reads its entries
/// directly.
#[derive(Debug, Clone, Default)]
struct PairCols {
    /// (offset of a's entry, offset of b's entry, data column).
    data: Vec<(usize, usize, usize)>,
    /// (offset, estimate column) of a's and of b's entries.
    est_a: Vec<(usize, usize)>,
    est_b: Vec<(usize, usize)>,
    /// The two components' rows in the stacked Jacobian, and where their
    /// covariance goes in the joint covariance (row-major, both triangles).
    rows: (usize, usize),
    at: (usize, usize),
    /// Where most data columns are shared: the offsets of a's and b's
    /// first data entry and their number, to sum over all of them in
    /// order (a column the structure leaves out holds zeros, which the sum
    /// skips: the same additions) without a lookup per column.
    dense: Option<(usize, usize, usize)>,
}

impl PairCols {
    /// The columns of components `ra` and `rb` in a plan whose rows have
    /// `ncols` columns, of which the `nd` data and `ne` estimate columns
    /// start at `nx`, and can be nonzero where `structure` holds.
    fn of(structure: &[bool], ncols: usize, nx: usize, nd: usize, ne: usize, ra: usize, rb: usize) -> PairCols {
        let at = |r: usize, col: usize| r * ncols + nx + col;
        let can = |r: usize, col: usize| structure[at(r, col)];
        let data: Vec<_> = (0..nd).filter(|d| can(ra, *d) && can(rb, *d)).map(|d| (at(ra, d), at(rb, d), d)).collect();
        let est = |r: usize| (0..ne).filter(|e| can(r, nd + e)).map(|e| (at(r, nd + e), e)).collect::<Vec<_>>();
        let (est_a, est_b) = (est(ra), est(rb));
        let dense = (!data.is_empty() && 2 * data.len() >= nd).then(|| (at(ra, 0), at(rb, 0), nd));
        if est_a.is_empty() || est_b.is_empty() {
            return PairCols { data, dense, ..PairCols::default() };
        }
        PairCols { data, est_a, est_b, dense, ..PairCols::default() }
    }

    /// [`induced`] over these columns only, from the row's stacked
    /// Jacobian `jac` (`ne` estimate columns, covariance `est_cov`): the
    /// same value, bit for bit.
    #[inline(always)]
    fn induced(&self, jac: &[f64], sd: &[f64], ne: usize, est_cov: &[f64]) -> f64 {
        let mut c = 0.0;
        if let Some((a0, b0, nd)) = self.dense {
            for ((da, db), s) in jac[a0..a0 + nd].iter().zip(&jac[b0..b0 + nd]).zip(sd) {
                if *da != 0.0 && *db != 0.0 {
                    c += da * db * s * s;
                }
            }
        } else {
            for (ia, ib, d) in &self.data {
                let (da, db) = (jac[*ia], jac[*ib]);
                if da != 0.0 && db != 0.0 {
                    c += da * db * sd[*d] * sd[*d];
                }
            }
        }
        for (ia, e) in &self.est_a {
            let de = jac[*ia];
            if de == 0.0 {
                continue;
            }
            for (ib, f) in &self.est_b {
                let df = jac[*ib];
                if df != 0.0 {
                    c += de * est_cov[e * ne + f] * df;
                }
            }
        }
        c
    }
}

impl Problem {
    /// Compiles `stage` with `free` as the unknowns; other parameters are
    /// held at their values in `point`.
    pub fn new(model: &Model, stage_idx: usize, free: &[Slot], point: &[f64]) -> Result<Problem, Diagnostic> {
        Self::carrying(model, stage_idx, free, &[], point)
    }

    /// [`Problem::new`], its whitened rows carrying the derivatives by the
    /// held parameters `carry` as well: what a `consider` analysis needs of
    /// the rows, from the solve's own evaluations.
    pub fn carrying(
        model: &Model,
        stage_idx: usize,
        free: &[Slot],
        carry: &[Slot],
        point: &[f64],
    ) -> Result<Problem, Diagnostic> {
        let stage = &model.stages[stage_idx];
        let env = stage_env(model, stage);
        let mut exprs: Vec<Expr> = stage.observations.iter().map(|o| stage_expr(stage, &o.residual)).collect();
        let n_obs = exprs.len();
        for o in &stage.observations {
            if let Some(s) = &o.sigma {
                exprs.push(stage_expr(stage, s));
            }
        }
        let refs: Vec<&Expr> = exprs.iter().collect();
        // Fold what can never change: parameters declared `fixed` and the
        // stage's fixed values. Every other parameter stays an input, so
        // that one compiled problem serves every pass and every trial.
        let free_v: Vec<Slot> = free.iter().chain(carry).copied().collect();
        let constants: Vec<(Slot, f64)> = (0..model.slots.len())
            .filter(|s| !free_v.contains(s))
            .filter_map(|s| {
                let declared = model.groups[model.slots[s].group].fixed.then_some(model.slots[s].init);
                let by_stage = stage.fixes.iter().find(|(f, _)| *f == s).and_then(|(_, v)| *v);
                by_stage.or(declared).map(|v| (s, v))
            })
            .collect();
        let known = move |i: Input| match i {
            Input::Param(s) => constants.iter().find(|(k, _)| *k == s).map(|(_, v)| *v),
            _ => None,
        };
        let tape = Tape::compile(env.env(), &refs, &known)?;
        let layout = ChannelLayout::new(model);
        let data_inputs: Vec<Input> = tape.inputs.iter().copied().filter(|i| matches!(i, Input::Channel(..))).collect();
        let data_cols = data_inputs
            .iter()
            .map(|i| match i {
                Input::Channel(c, k) => layout.offsets[*c] + k,
                _ => 0,
            })
            .collect();
        let mut cols: Vec<Input> = free.iter().chain(carry).map(|s| Input::Param(*s)).collect();
        cols.extend(&data_inputs);
        let est_inputs: Vec<Input> = tape.inputs.iter().copied().filter(|i| matches!(i, Input::Estimate(..))).collect();
        let est_cols: Vec<(usize, Slot)> = est_inputs
            .iter()
            .filter_map(|i| if let Input::Estimate(st, s) = i { Some((*st, *s)) } else { None })
            .collect();
        cols.extend(&est_inputs);
        let agg_cols: Vec<(usize, usize)> = tape
            .inputs
            .iter()
            .filter_map(|i| if let Input::Aggregate(a, k) = i { Some((*a, *k)) } else { None })
            .collect();
        cols.extend(agg_cols.iter().map(|(a, k)| Input::Aggregate(*a, *k)));
        // Every row of one evaluation reads the same point and estimates.
        let plan = Plan::new_shared(&tape, &cols, &|i| !varies_by_row(i));
        let mut groups = Vec::new();
        let mut start = 0;
        let mut sig_expr = n_obs;
        for (k, o) in stage.observations.iter().enumerate() {
            let len = tape.output_lens[k];
            let sigma = o.sigma.as_ref().map(|_| {
                let at: usize = tape.output_lens[..sig_expr].iter().sum();
                let l = tape.output_lens[sig_expr];
                sig_expr += 1;
                (at, l)
            });
            groups.push(Group { name: o.name.clone(), start, len, unit: format!("{:#}", o.dim), sigma, span: o.span });
            start += len;
        }
        let bounds = free.iter().map(|s| model.slots[*s].bounds).collect();
        let affine = is_affine(&tape, free, tape.output_lens[..n_obs].iter().sum());
        let n_out = tape.n_outputs();
        let ncols = cols.len();
        let mut p = Problem {
            free: free.to_vec(),
            carry: carry.to_vec(),
            point: point.to_vec(),
            groups,
            priors: Vec::new(),
            bounds,
            constraints: Vec::new(),
            estimates: Vec::new(),
            estimate_cov: Vec::new(),
            aggregator: None,
            est_cols,
            agg_cols,
            tape,
            plan,
            data_cols,
            layout,
            ws: Workspace::default(),
            inputs: Vec::new(),
            out: vec![0.0; n_out],
            jac: vec![0.0; n_out * ncols],
            batch: Vec::new(),
            wr: Vec::new(),
            wj: Vec::new(),
            wc: Vec::new(),
            affine,
            with_raw: false,
            raw_sums: true,
            raw: RawRows::default(),
            scratch: Scratch::default(),
        };
        p.constraints = linear_constraints(model, stage, free, point)?;
        Ok(p)
    }

    /// The parameter slots the compiled residuals read (free or not).
    pub fn reads_params(&self) -> Vec<Slot> {
        let mut v: Vec<Slot> =
            self.tape.inputs.iter().filter_map(|i| if let Input::Param(s) = i { Some(*s) } else { None }).collect();
        v.sort();
        v
    }

    pub fn n_free(&self) -> usize {
        self.free.len()
    }

    /// The number of carried parameters ([`Problem::carrying`]).
    pub fn n_carried(&self) -> usize {
        self.carry.len()
    }

    /// Whether the whitened residuals are affine in the unknowns with the
    /// same Jacobian and weights at every point, so that one linearisation
    /// is the whole problem: every residual affine in them with fixed
    /// coefficients, every sigma free of them, and no aggregate (whose
    /// intervals move with the unknowns).
    pub fn is_affine(&self) -> bool {
        self.affine && self.aggregator.is_none()
    }

    /// The priors' sums at `x` (the last entry of an evaluation's sums).
    pub fn prior_sums(&self, x: &[f64]) -> GroupSums {
        let mut s = GroupSums::default();
        for p in &self.priors {
            s.chi2 += p.residuals(x).iter().map(|v| v * v).sum::<f64>();
            s.count += p.rows;
        }
        s
    }

    /// [`Problem::evaluate`] with each data row's raw residual, raw
    /// Jacobian and group in [`WhiteRows`] as well.
    pub fn evaluate_raw(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, Diagnostic> {
        self.with_raw = true;
        let r = self.evaluate(rows, x, sink);
        self.with_raw = false;
        r
    }

    /// Adds declared per-parameter priors (`prior SIGMA` at the initial
    /// value) for the free parameters that have one.
    pub fn add_declared_priors(&mut self, model: &Model) {
        let n = self.free.len();
        for (k, row) in declared_prior_rows(model, &self.free) {
            let mut x0 = vec![f64::NAN; n];
            x0[k] = model.slots[self.free[k]].init;
            self.priors.push(Prior { x0, sqrt_info: row, rows: 1 });
        }
    }

    /// Evaluates every row at the free values `x`: whitened residuals and
    /// Jacobian go to `sink`, per-group sums are returned (priors last).
    pub fn evaluate(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, Diagnostic> {
        self.try_evaluate(rows, x, sink).map_err(EvalError::into_diagnostic)
    }

    /// [`Problem::evaluate`], telling a model that is not finite at `x`
    /// (which a solver's trial step may reach and step back from) apart
    /// from every other failure.
    pub fn try_evaluate(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, EvalError> {
        let mut point = std::mem::take(&mut self.point);
        for (k, s) in self.free.iter().enumerate() {
            point[*s] = x[k];
        }
        let r = self.evaluate_at(rows, x, &point, sink);
        self.point = point;
        r
    }

    /// Sets the values of the parameters the stage does not estimate.
    pub fn set_point(&mut self, point: &[f64]) {
        self.point.clear();
        self.point.extend_from_slice(point);
    }

    fn evaluate_at(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        point: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, EvalError> {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, as just checked.
            return unsafe { self.evaluate_at_avx2(rows, x, point, sink) };
        }
        self.evaluate_at_portable(rows, x, point, sink)
    }

    /// [`Problem::evaluate_at`] compiled for AVX2: the same operations in
    /// the same order (no fused multiply-add), so the same bits, in wider
    /// vectors where the whitening and the induced covariance vectorise.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn evaluate_at_avx2(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        point: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, EvalError> {
        self.evaluate_at_portable(rows, x, point, sink)
    }

    #[inline(always)]
    fn evaluate_at_portable(
        &mut self,
        rows: &mut dyn RowSource,
        x: &[f64],
        point: &[f64],
        sink: &mut dyn FnMut(WhiteRows),
    ) -> Result<Vec<GroupSums>, EvalError> {
        let n = self.free.len();
        let mut sums = vec![GroupSums::default(); self.groups.len() + 1];
        let nd = self.data_cols.len();
        let ne = self.est_cols.len();
        // The plan's columns: the unknowns, the carried parameters, the
        // data, the estimates, the aggregates.
        let nx = n + self.carry.len();
        let ncols = nx + nd + ne + self.agg_cols.len();
        if let Some(ag) = &mut self.aggregator {
            ag.update(x)?;
        }
        // Covariance among the estimate inputs (stages are independent).
        let est_cov = estimate_covariance(&self.est_cols, &self.estimate_cov);
        let n_out = self.tape.n_outputs();
        let total = rows.len();
        // Inputs that are the same in every row, looked up once and given to
        // the plan once per batch; each row supplies the others (`varying`).
        // Both in vectors kept from the last evaluation (an early return
        // leaves them to be made again).
        let mut shared = std::mem::take(&mut self.scratch.shared);
        shared.clear();
        shared.extend(self.tape.inputs.iter().filter(|i| !varies_by_row(**i)).map(|i| match *i {
            Input::Param(s) => point[s],
            Input::Estimate(st, s) => {
                self.estimates.iter().find(|e| e.0 == st && e.1 == s).map(|e| e.2).unwrap_or(point[s])
            }
            _ => f64::NAN,
        }));
        let mut varying = std::mem::take(&mut self.scratch.varying);
        varying.clear();
        varying.extend(self.tape.inputs.iter().filter_map(|i| match *i {
            Input::Control(c) => Some(RowInput::Control(c)),
            Input::Channel(c, k) => Some(RowInput::Data(self.layout.offsets[c] + k)),
            Input::Time => Some(RowInput::Time),
            Input::Aggregate(a, j) => Some(RowInput::Aggregate(a, j)),
            Input::Param(_) | Input::Estimate(..) | Input::Sigma(_) => None,
        }));
        let nv = varying.len();
        // Groups with a declared sigma are weighted on their own; the
        // others together (`joint`, set up once per problem).
        let sc = &mut self.scratch;
        if sc.joint.is_empty() {
            for (gi, g) in self.groups.iter().enumerate().filter(|(_, g)| g.sigma.is_none()) {
                let at = sc.joint.len();
                sc.joint.extend(g.start..g.start + g.len);
                sc.joint_group.extend(std::iter::repeat_n(gi, g.len));
                sc.joint_span.extend(std::iter::repeat_n(at..at + g.len, g.len));
            }
            // A stage whose every group declares its sigma has no joint
            // components, and looks again (cheaply) at every evaluation.
            sc.singletons = sc.joint_span.iter().all(|s| s.len() == 1);
            if !sc.joint.is_empty() {
                let structure = self.plan.structure();
                let l = sc.joint.len();
                sc.pairs = (0..l)
                    .flat_map(|a| (0..=a).map(move |b| (a, b)))
                    .map(|(a, b)| {
                        let rows = (sc.joint[a], sc.joint[b]);
                        let pair = PairCols::of(&structure, ncols, nx, nd, ne, rows.0, rows.1);
                        PairCols { rows, at: (a * l + b, b * l + a), ..pair }
                    })
                    .collect();
            }
        }
        let mut start = 0;
        while start < total {
            // Rows are evaluated BATCH at a time (the tape evaluator runs
            // them together in vector lanes), then whitened one by one.
            let m = BATCH.min(total - start);
            if self.batch.len() < m {
                self.batch.resize_with(m, Row::default);
            }
            self.inputs.resize(m * nv, f64::NAN);
            for (k, row) in self.batch[..m].iter_mut().enumerate() {
                rows.fill(start + k, row);
                for (v, i) in self.inputs[k * nv..(k + 1) * nv].iter_mut().zip(&varying) {
                    *v = match *i {
                        RowInput::Control(c) => row.controls.get(c).copied().unwrap_or(f64::NAN),
                        RowInput::Data(at) => row.data.get(at).copied().unwrap_or(f64::NAN),
                        RowInput::Time => row.time,
                        RowInput::Aggregate(a, j) => {
                            self.aggregator.as_ref().map_or(f64::NAN, |ag| ag.value(a, start + k, j))
                        }
                    };
                }
            }
            self.out.resize(m * n_out, 0.0);
            self.jac.resize(m * n_out * ncols, 0.0);
            self.plan.eval_rows(&mut self.ws, &shared, &self.inputs, m, &mut self.out, &mut self.jac);
            if let Some(ag) = &self.aggregator {
                chain_aggregates(ag, &self.agg_cols, start, m, n_out, ncols, n, &mut self.jac);
            }
            for k in 0..m {
                let r = start + k;
                let out = &self.out[k * n_out..(k + 1) * n_out];
                let jac = &self.jac[k * n_out * ncols..(k + 1) * n_out * ncols];
                let row = &self.batch[k];
                // Groups with a declared sigma are weighted on their own; the
                // others together, by the covariance the data noise and the
                // estimates' covariances induce through the observations (so
                // observations sharing inputs are weighted as correlated).
                let sc = &mut self.scratch;
                for (gi, g) in self.groups.iter().enumerate().filter(|(_, g)| g.sigma.is_some()) {
                    let (so, sl) = g.sigma.unwrap_or((0, 1));
                    let l = g.len;
                    sc.cov.clear();
                    sc.cov.resize(l * l, 0.0);
                    for a in 0..l {
                        let s = out[so + if sl == 1 { 0 } else { a }];
                        // A sigma whose square leaves the doubles (1e300,
                        // 5e-324) is not "no noise": say which it is.
                        if s.is_finite() && s != 0.0 && !(s * s).is_normal() {
                            return Err(EvalError::Other(
                                sigma_out_of_range(&g.name, &rows.label(r), s).at(g.span, "weighted by this sigma"),
                            ));
                        }
                        sc.cov[a * l + a] = s * s;
                    }
                    sc.comps.clear();
                    sc.comps.extend(g.start..g.start + l);
                    if !cholesky(&sc.cov, l, &mut sc.chol) {
                        return Err(EvalError::Other(no_noise(&g.name, &rows.label(r))));
                    }
                    Self::whiten(&sc.comps, &sc.chol, out, jac, ncols, n, &mut self.wr, &mut self.wj, &mut sums[gi]);
                    whiten_carried(&sc.comps, &sc.chol, jac, ncols, n..nx, &mut self.wc);
                    if !finite(&self.wr, &self.wj) {
                        return Err(EvalError::NotFinite(not_finite(&g.name, &rows.label(r))));
                    }
                    self.raw.clear();
                    if self.with_raw {
                        for c in &sc.comps {
                            self.raw.push(out, jac, *c, ncols, n, gi, self.raw_sums);
                        }
                    }
                    sink(self.raw.with_white(&self.wr, &self.wj, &self.wc));
                }
                let joint = &sc.joint;
                if joint.is_empty() {
                    continue;
                }
                let l = joint.len();
                // Every entry is written below (both triangles).
                let cov = &mut sc.cov;
                cov.resize(l * l, 0.0);
                let first_agg = nx + nd + ne;
                sc.sd.resize(nd, f64::NAN);
                for (s, v) in sc.sd.iter_mut().zip(data_sigmas(&self.data_cols, &row.sigma)) {
                    *s = v;
                }
                for pair in &sc.pairs {
                    let mut c = pair.induced(jac, &sc.sd, ne, &est_cov);
                    if let Some(ag) = &self.aggregator {
                        let (ra, rb) = pair.rows;
                        c += aggregate_covariance(
                            ag,
                            &self.agg_cols,
                            start + k,
                            &jac[ra * ncols + first_agg..(ra + 1) * ncols],
                            &jac[rb * ncols + first_agg..(rb + 1) * ncols],
                        );
                    }
                    cov[pair.at.0] = c;
                    cov[pair.at.1] = c;
                }
                // Each component's yardstick: the largest variance in its
                // observation (one unit).
                sc.scale.clear();
                if sc.singletons {
                    // One component each: its own variance, whatever it is
                    // (what the fold below gives then, zeros and NaN
                    // included).
                    sc.scale.extend((0..l).map(|a| cov[a * l + a]));
                } else {
                    for (a, span) in sc.joint_span.iter().enumerate() {
                        let m = span.clone().fold(0.0f64, |m, b| m.max(cov[b * l + b]));
                        sc.scale.push(if m > 0.0 { m } else { cov[a * l + a] });
                    }
                }
                let no_noise_here = || {
                    let name =
                        self.groups.iter().find(|g| g.sigma.is_none()).map(|g| g.name.clone()).unwrap_or_default();
                    EvalError::Other(no_noise(&name, &rows.label(r)))
                };
                self.wr.clear();
                self.wj.clear();
                self.wc.clear();
                let diagonal = (0..l).all(|a| (0..a).all(|b| cov[a * l + b] == 0.0));
                if diagonal {
                    // Uncorrelated components (one data input each): the
                    // factor is the square roots of the variances, and the
                    // whitening a product with their reciprocals.
                    sc.keep.clear();
                    for (a, s) in (0..l).map(|a| (a, cov[a * l + a])) {
                        let Some(kept) = semidefinite_pivot(s, sc.scale[a]) else {
                            return Err(no_noise_here());
                        };
                        sc.keep.push(kept);
                        if kept {
                            let (comp, w) = (joint[a], 1.0 / s.sqrt());
                            self.wr.push(out[comp] * w);
                            self.wj.extend(jac[comp * ncols..comp * ncols + n].iter().map(|v| v * w));
                            self.wc.extend(jac[comp * ncols + n..comp * ncols + nx].iter().map(|v| v * w));
                        }
                    }
                    if self.wr.is_empty() {
                        return Err(no_noise_here());
                    }
                } else {
                    if !cholesky_semidefinite(cov, l, &sc.scale, &mut sc.chol, &mut sc.keep) {
                        return Err(no_noise_here());
                    }
                    Self::whiten(
                        joint,
                        &sc.chol,
                        out,
                        jac,
                        ncols,
                        n,
                        &mut self.wr,
                        &mut self.wj,
                        &mut GroupSums::default(),
                    );
                    whiten_carried(joint, &sc.chol, jac, ncols, n..nx, &mut self.wc);
                    // Components the others determine carry no noise of
                    // their own: they are left out (and not counted).
                    if sc.keep.iter().any(|k| !k) {
                        let (mut w, m) = (0, nx - n);
                        for (k, keep) in sc.keep.iter().enumerate() {
                            if *keep {
                                self.wr[w] = self.wr[k];
                                self.wj.copy_within(k * n..(k + 1) * n, w * n);
                                self.wc.copy_within(k * m..(k + 1) * m, w * m);
                                w += 1;
                            }
                        }
                        self.wr.truncate(w);
                        self.wj.truncate(w * n);
                        self.wc.truncate(w * m);
                    }
                }
                // Per-group sums: each whitened component to the group it comes from.
                self.raw.clear();
                for (k, a) in (0..l).filter(|a| sc.keep[*a]).enumerate() {
                    let (comp, gi) = (joint[a], sc.joint_group[a]);
                    let raw = out[comp];
                    sums[gi].raw2 += raw * raw;
                    sums[gi].chi2 += self.wr[k] * self.wr[k];
                    sums[gi].count += 1;
                    if self.with_raw {
                        self.raw.push(out, jac, comp, ncols, n, gi, self.raw_sums);
                    }
                }
                if !finite(&self.wr, &self.wj) {
                    let first =
                        self.groups.iter().find(|g| g.sigma.is_none()).map(|g| g.name.clone()).unwrap_or_default();
                    return Err(EvalError::NotFinite(not_finite(&first, &rows.label(r))));
                }
                sink(self.raw.with_white(&self.wr, &self.wj, &self.wc));
            }
            start += m;
        }
        // Priors.
        let prior_sums = sums.last_mut().expect("one slot for priors");
        for p in &self.priors {
            let r = p.residuals(x);
            for v in &r {
                prior_sums.chi2 += v * v;
            }
            prior_sums.count += p.rows;
            sink(WhiteRows { r: &r, j: &p.sqrt_info, c: &[], prior: true, raw_r: &[], raw_j: &[], group: &[] });
        }
        (self.scratch.shared, self.scratch.varying) = (shared, varying);
        Ok(sums)
    }
}

/// The carried columns `cols` of components `comps` of a row's Jacobian,
/// whitened by the factor `chol` of their covariance, into `wc`.
fn whiten_carried(
    comps: &[usize],
    chol: &[f64],
    jac: &[f64],
    ncols: usize,
    cols: std::ops::Range<usize>,
    wc: &mut Vec<f64>,
) {
    wc.clear();
    if cols.is_empty() {
        return;
    }
    let m = cols.len();
    for c in comps {
        wc.extend_from_slice(&jac[c * ncols + cols.start..c * ncols + cols.end]);
    }
    forward_solve(chol, comps.len(), wc, m);
}

/// Adds to the free columns of a batch's Jacobian what the observations
/// depend on through the aggregates: `d r / d agg * d agg / d x`.
#[allow(clippy::too_many_arguments)]
fn chain_aggregates(
    ag: &Aggregator,
    agg_cols: &[(usize, usize)],
    start: usize,
    rows: usize,
    n_out: usize,
    ncols: usize,
    n: usize,
    jac: &mut [f64],
) {
    let first = ncols - agg_cols.len();
    for row in 0..rows {
        for (c, (a, k)) in agg_cols.iter().enumerate() {
            let Some(d) = ag.jac(*a, start + row, *k) else { continue };
            for o in 0..n_out {
                let at = (row * n_out + o) * ncols;
                let g = jac[at + first + c];
                if g != 0.0 {
                    for (j, dj) in d.iter().enumerate().take(n) {
                        jac[at + j] += g * dj;
                    }
                }
            }
        }
    }
}

/// Covariance among the earlier estimates an observation reads, in the
/// order of `est_cols` (stage, slot): from each stage's covariance, zero
/// across stages (they are independent). The one rule `Problem` weights by
/// and `study::residuals` shows.
pub fn estimate_covariance(est_cols: &[(usize, Slot)], stages: &[(usize, Vec<Slot>, Vec<f64>)]) -> Vec<f64> {
    let ne = est_cols.len();
    let mut est_cov = vec![0.0; ne * ne];
    for a in 0..ne {
        for b in 0..ne {
            let ((sa, xa), (sb, xb)) = (est_cols[a], est_cols[b]);
            if sa != sb {
                continue;
            }
            if let Some((_, free, c)) = stages.iter().find(|e| e.0 == sa)
                && let (Some(i), Some(j)) = (free.iter().position(|s| *s == xa), free.iter().position(|s| *s == xb))
            {
                est_cov[a * ne + b] = c[i * free.len() + j];
            }
        }
    }
    est_cov
}

/// The covariance two residual components inherit from the data noise and
/// the earlier estimates: `ja` and `jb` are their derivatives with respect
/// to the data inputs (`data_cols` index `sigma`, the row's standard
/// deviations), then the estimate inputs (covariance `est_cov`).
pub fn induced_covariance(ja: &[f64], jb: &[f64], data_cols: &[usize], sigma: &[f64], est_cov: &[f64]) -> f64 {
    induced(ja, jb, data_sigmas(data_cols, sigma), data_cols.len(), est_cov)
}

/// The standard deviations of the data inputs `data_cols` among a row's
/// `sigma` (NaN where it has none).
fn data_sigmas<'a>(data_cols: &'a [usize], sigma: &'a [f64]) -> impl Iterator<Item = f64> + 'a {
    data_cols.iter().map(|idx| sigma.get(*idx).copied().unwrap_or(f64::NAN))
}

/// [`induced_covariance`] with the `nd` data inputs' standard deviations
/// `sd` given (the evaluation looks them up once per row, not once per pair
/// of components).
#[inline(always)]
fn induced(ja: &[f64], jb: &[f64], sd: impl Iterator<Item = f64>, nd: usize, est_cov: &[f64]) -> f64 {
    let ne = ja.len() - nd;
    let mut c = 0.0;
    for ((da, db), sd) in ja[..nd].iter().zip(&jb[..nd]).zip(sd) {
        if *da != 0.0 && *db != 0.0 {
            c += da * db * sd * sd;
        }
    }
    for e in 0..ne {
        let de = ja[nd + e];
        if de == 0.0 {
            continue;
        }
        for f in 0..ne {
            let df = jb[nd + f];
            if df != 0.0 {
                c += de * est_cov[e * ne + f] * df;
            }
        }
    }
    c
}

/// The covariance of two residual components through the aggregates they
/// read (`ja`, `jb`: their derivatives by the aggregate columns `cols`):
/// the noise of each aggregate's samples, aggregates taken as independent
/// of each other (they cover other samples or other channels). NaN when a
/// component depends on an aggregate whose samples declare no noise.
fn aggregate_covariance(ag: &Aggregator, cols: &[(usize, usize)], row: usize, ja: &[f64], jb: &[f64]) -> f64 {
    let mut c = 0.0;
    for (x, (a, k)) in cols.iter().enumerate() {
        if ja[x] == 0.0 {
            continue;
        }
        let Some(cov) = ag.cov(*a, row) else {
            return f64::NAN;
        };
        let len = (cov.len() as f64).sqrt() as usize;
        for (y, (b, l)) in cols.iter().enumerate() {
            if b == a && jb[y] != 0.0 {
                c += ja[x] * cov[k * len + l] * jb[y];
            }
        }
    }
    c
}

fn sigma_out_of_range(group: &str, row: &str, sigma: f64) -> Diagnostic {
    let (what, why) = if sigma.abs() > 1.0 { ("large", "overflows") } else { ("small", "underflows") };
    Diagnostic::error(
        Kind::Data,
        format!("observation `{group}`: sigma {sigma:e} (SI) is too {what} to weight it by (row `{row}`)"),
    )
    .with_note(format!("its square, the variance, {why} the range of double-precision numbers"))
    .with_help("give the observation's sigma in range: between about 1e-150 and 1e150 in SI units")
}

fn no_noise(group: &str, row: &str) -> Diagnostic {
    Diagnostic::error(Kind::Data, format!("observation `{group}` has no noise to weight it by (row `{row}`)"))
        .with_help("declare `noise SIGMA at RATE` on the measured channel, or `sigma EXPR` on the observation")
}

impl Problem {
    /// Whitens residual components `comps` (and their Jacobian rows) by the
    /// Cholesky factor of their covariance.
    #[allow(clippy::too_many_arguments)]
    fn whiten(
        comps: &[usize],
        chol: &[f64],
        out: &[f64],
        jac: &[f64],
        ncols: usize,
        n: usize,
        wr: &mut Vec<f64>,
        wj: &mut Vec<f64>,
        sums: &mut GroupSums,
    ) {
        let l = comps.len();
        wr.clear();
        wj.clear();
        for c in comps {
            wr.push(out[*c]);
            sums.raw2 += out[*c] * out[*c];
            wj.extend_from_slice(&jac[c * ncols..c * ncols + n]);
        }
        sums.count += l;
        forward_solve(chol, l, wr, 1);
        forward_solve(chol, l, wj, n);
        for v in wr.iter() {
            sums.chi2 += v * v;
        }
    }
}

/// Whether the tape's first `residuals` outputs are affine in the unknowns
/// `free` with fixed coefficients and the rest (sigmas) free of them.
fn is_affine(tape: &Tape, free: &[Slot], residuals: usize) -> bool {
    let input: Vec<Dependence> = tape
        .inputs
        .iter()
        .map(|i| match *i {
            Input::Param(s) if free.contains(&s) => Dependence::Affine,
            Input::Param(_) | Input::Control(_) | Input::Time | Input::Sigma(_) => Dependence::Fixed,
            Input::Channel(..) | Input::Estimate(..) => Dependence::Noisy,
            Input::Aggregate(..) => Dependence::Nonlinear,
        })
        .collect();
    let out = tape.output_dependence(&input);
    out[..residuals].iter().all(|d| *d <= Dependence::Affine)
        && out[residuals..].iter().all(|d| *d <= Dependence::Noisy)
}

/// The square-root information rows of the declared priors (`param ...
/// prior SIGMA`) over the unknowns `free`: one row `1/SIGMA` on each that
/// has one, with its column.
pub fn declared_prior_rows(model: &Model, free: &[Slot]) -> Vec<(usize, Vec<f64>)> {
    let n = free.len();
    free.iter()
        .enumerate()
        .filter_map(|(k, s)| {
            model.slots[*s].prior_sigma.map(|sig| {
                let mut row = vec![0.0; n];
                row[k] = 1.0 / sig;
                (k, row)
            })
        })
        .collect()
}

/// Why an evaluation of the problem failed.
#[derive(Debug)]
pub enum EvalError {
    /// A residual or its derivative is NaN or infinite at the values given:
    /// elsewhere the model may be defined.
    NotFinite(Diagnostic),
    /// Anything else (the data, the noise model), whatever the values.
    Other(Diagnostic),
}

impl EvalError {
    pub fn into_diagnostic(self) -> Diagnostic {
        match self {
            EvalError::NotFinite(d) | EvalError::Other(d) => d,
        }
    }
}

impl From<Diagnostic> for EvalError {
    fn from(d: Diagnostic) -> EvalError {
        EvalError::Other(d)
    }
}

fn not_finite(group: &str, row: &str) -> Diagnostic {
    Diagnostic::error(Kind::Solver, format!("observation `{group}` is not finite at row `{row}`"))
        .with_note("the residual or its derivative is NaN or infinite at the current estimates")
}

/// Rows evaluated together: four of the evaluator's chunks of vector
/// lanes, so that the nodes on shared inputs (computed once per call) cost
/// little beside them.
const BATCH: usize = 128;

/// Whether an input of the residuals can differ from row to row (data,
/// controls, time, aggregates) rather than being the same in every row of an
/// evaluation (the point, earlier estimates).
fn varies_by_row(i: Input) -> bool {
    matches!(i, Input::Control(_) | Input::Channel(..) | Input::Time | Input::Aggregate(..))
}

/// Lower Cholesky factor of a small symmetric matrix into `l`; false when
/// it is not positive definite.
pub fn cholesky(a: &[f64], n: usize, l: &mut Vec<f64>) -> bool {
    factor(a, n, None, l, &mut Vec::new())
}

/// A component whose variance, given the components before it, is below
/// this fraction of the largest variance in its observation counts as
/// determined (its sigma under 1/100 of the observation's largest): the
/// residual of two unit vectors has no noise along them, only the
/// second-order difference of their lengths, which no Gaussian weight fits.
const DETERMINED: f64 = 1e-4;

/// [`cholesky`] of a covariance that may be singular: a component whose
/// conditional variance is below `DETERMINED` (1e-4) times `scale` of it gets a
/// unit pivot and no influence on the later ones, and `keep[i]` false, so
/// that its whitened value is dropped. False when the matrix is not
/// positive semidefinite or nothing is left.
pub fn cholesky_semidefinite(a: &[f64], n: usize, scale: &[f64], l: &mut Vec<f64>, keep: &mut Vec<bool>) -> bool {
    factor(a, n, Some(scale), l, keep)
}

/// The Cholesky factorisation of both: without `scale` every pivot must be
/// positive; with it, small ones are dropped as [`cholesky_semidefinite`]
/// says.
fn factor(a: &[f64], n: usize, scale: Option<&[f64]>, l: &mut Vec<f64>, keep: &mut Vec<bool>) -> bool {
    if n <= 2 { factor_small(a, n, scale, l, keep) } else { factor_general(a, n, scale, l, keep) }
}

fn factor_general(a: &[f64], n: usize, scale: Option<&[f64]>, l: &mut Vec<f64>, keep: &mut Vec<bool>) -> bool {
    l.clear();
    l.resize(n * n, 0.0);
    keep.clear();
    keep.resize(n, true);
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                let kept = match scale {
                    Some(sc) => match semidefinite_pivot(s, sc[i]) {
                        Some(kept) => kept,
                        None => return false,
                    },
                    None if s.is_finite() && s > 0.0 => true,
                    None => return false,
                };
                if kept {
                    l[i * n + i] = s.sqrt();
                } else {
                    keep[i] = false;
                    l[i * n + i] = 1.0;
                }
            } else if keep[j] {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    keep.iter().any(|k| *k) || n == 0
}

/// [`factor`] of a 1 x 1 or 2 x 2 matrix (an observation of one or two
/// components weighted together, once per row of a time series) written
/// out: the same operations in the same order, so the same bits, without
/// the loops' and the vectors' overhead (a third of the whitening of a
/// two-component row). `small_factors_are_the_general_ones` checks it.
fn factor_small(a: &[f64], n: usize, scale: Option<&[f64]>, l: &mut Vec<f64>, keep: &mut Vec<bool>) -> bool {
    debug_assert!(n <= 2);
    // Whether to keep pivot `s` of component `i`; `None`: not (semi)definite.
    let pivot = |s: f64, i: usize| match scale {
        Some(sc) => semidefinite_pivot(s, sc[i]),
        None => (s.is_finite() && s > 0.0).then_some(true),
    };
    let root = |s: f64, kept: bool| if kept { s.sqrt() } else { 1.0 };
    l.clear();
    keep.clear();
    match n {
        0 => true,
        1 => match pivot(a[0], 0) {
            None => {
                l.push(0.0);
                keep.push(true);
                false
            }
            Some(k0) => {
                l.push(root(a[0], k0));
                keep.push(k0);
                k0
            }
        },
        _ => {
            let Some(k0) = pivot(a[0], 0) else {
                l.extend([0.0; 4]);
                keep.extend([true, true]);
                return false;
            };
            let l00 = root(a[0], k0);
            let l10 = if k0 { a[2] / l00 } else { 0.0 };
            let s = a[3] - l10 * l10;
            let Some(k1) = pivot(s, 1) else {
                l.extend([l00, 0.0, l10, 0.0]);
                keep.extend([k0, true]);
                return false;
            };
            l.extend([l00, 0.0, l10, root(s, k1)]);
            keep.extend([k0, k1]);
            k0 || k1
        }
    }
}

/// A pivot `s` of [`cholesky_semidefinite`] for a component whose
/// observation's largest variance is `scale`: `Some(true)` to keep it,
/// `Some(false)` where the others determine it (below `DETERMINED` times
/// `scale`), `None` where the matrix is not positive semidefinite there.
fn semidefinite_pivot(s: f64, scale: f64) -> Option<bool> {
    let tol = DETERMINED * scale;
    if !s.is_finite() || tol.is_nan() || tol <= 0.0 || s < -tol { None } else { Some(s > tol) }
}

/// Whether every entry is finite: `v * 0` is a zero for a finite `v` and
/// NaN for an infinite or NaN one, so their sum is 0 exactly when all are
/// finite, in any order (four lanes, which vectorise where `all` would
/// branch on every entry; a row has a few dozen).
fn finite(wr: &[f64], wj: &[f64]) -> bool {
    fn nan_sum(s: &[f64]) -> f64 {
        let mut lanes = [0.0; 4];
        let mut chunks = s.chunks_exact(4);
        for c in &mut chunks {
            for (l, v) in lanes.iter_mut().zip(c) {
                *l += v * 0.0;
            }
        }
        chunks.remainder().iter().fold(lanes[0] + lanes[1] + lanes[2] + lanes[3], |t, v| t + v * 0.0)
    }
    nan_sum(wr) + nan_sum(wj) == 0.0
}

/// Solves `L Y = B` in place for `B` with `cols` columns (row-major).
fn forward_solve(l: &[f64], n: usize, b: &mut [f64], cols: usize) {
    if n == 2 {
        // Both rows in one sweep over the columns: each entry takes the
        // same operations as below, in the same order.
        let (d0, l10, d1) = (l[0], l[2], l[3]);
        let (b0, b1) = b[..2 * cols].split_at_mut(cols);
        if l10 != 0.0 {
            for (x0, x1) in b0.iter_mut().zip(b1.iter_mut()) {
                *x0 /= d0;
                *x1 -= l10 * *x0;
                *x1 /= d1;
            }
        } else {
            for (x0, x1) in b0.iter_mut().zip(b1.iter_mut()) {
                *x0 /= d0;
                *x1 /= d1;
            }
        }
    } else {
        forward_solve_general(l, n, b, cols);
    }
}

fn forward_solve_general(l: &[f64], n: usize, b: &mut [f64], cols: usize) {
    for i in 0..n {
        let (done, rest) = b.split_at_mut(i * cols);
        let bi = &mut rest[..cols];
        // Row by row over the columns (vectorised); the zeros of `l` (a
        // diagonal covariance has only zeros off the diagonal) skipped.
        for k in 0..i {
            let lik = l[i * n + k];
            if lik != 0.0 {
                for (x, y) in bi.iter_mut().zip(&done[k * cols..(k + 1) * cols]) {
                    *x -= lik * y;
                }
            }
        }
        let d = l[i * n + i];
        for x in bi.iter_mut() {
            *x /= d;
        }
    }
}

/// The stage's `subject to` constraints as linear functions of the free
/// parameters. A constraint that is not linear in them is an error.
fn linear_constraints(
    model: &Model,
    stage: &Stage,
    free: &[Slot],
    point: &[f64],
) -> Result<Vec<LinearConstraint>, Diagnostic> {
    if stage.constraints.is_empty() {
        return Ok(Vec::new());
    }
    let env = stage_env(model, stage);
    let mut out = Vec::new();
    for c in &stage.constraints {
        let e = stage_expr(stage, &c.expr);
        let fixed = point.to_vec();
        let free_v = free.to_vec();
        let known = move |i: Input| match i {
            Input::Param(s) if !free_v.contains(&s) => fixed.get(s).copied(),
            _ => None,
        };
        let tape = Tape::compile(env.env(), &[&e], &known)?;
        if tape.inputs.iter().any(|i| !matches!(i, Input::Param(_))) {
            return Err(Diagnostic::error(Kind::Stage, "a constraint may only involve parameters")
                .at(c.span, "reads data, controls or time"));
        }
        let cols: Vec<Input> = free.iter().map(|s| Input::Param(*s)).collect();
        let plan = Plan::new(&tape, &cols);
        let mut ws = Workspace::default();
        let eval = |x: &[f64], ws: &mut Workspace| {
            let inputs: Vec<f64> = tape
                .inputs
                .iter()
                .map(|i| match i {
                    Input::Param(s) => free.iter().position(|f| f == s).map(|k| x[k]).unwrap_or(point[*s]),
                    _ => f64::NAN,
                })
                .collect();
            let mut v = [0.0];
            let mut g = vec![0.0; free.len()];
            plan.eval(ws, &inputs, &mut v, &mut g);
            (v[0], g)
        };
        let x0: Vec<f64> = free.iter().map(|s| point[*s]).collect();
        let (v0, g0) = eval(&x0, &mut ws);
        // Linear means: the gradient is the same elsewhere.
        let x1: Vec<f64> = x0.iter().enumerate().map(|(k, v)| v + (1.0 + v.abs()) * 0.37 * (k as f64 + 1.0)).collect();
        let (_, g1) = eval(&x1, &mut ws);
        let scale = g0.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-300);
        if g0.iter().zip(&g1).any(|(a, b)| (a - b).abs() > 1e-9 * scale) {
            return Err(Diagnostic::error(Kind::Stage, "a constraint must be linear in the estimated parameters")
                .at(c.span, "not linear"));
        }
        let c0 = v0 - g0.iter().zip(&x0).map(|(a, x)| a * x).sum::<f64>();
        out.push(LinearConstraint { a: g0, c: c0, kind: c.kind });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Entries that reach every branch of the factor: ordinary values,
    /// zeros of both signs, tiny and huge ones, negatives and NaN.
    fn entry() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => -2.0..2.0f64,
            1 => Just(0.0),
            1 => Just(-0.0),
            1 => Just(1e-300),
            1 => Just(1e300),
            1 => Just(f64::NAN),
            1 => -1e-5..1e-5f64,
        ]
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    proptest! {
        // The written-out factor of one or two components is the loops'
        // one, to the bit, in what it returns, its factor and which
        // components it keeps (with and without a scale, on matrices that
        // are and are not semidefinite: a near-singular pair is built as
        // a v v' plus a small diagonal).
        #[test]
        fn small_factors_are_the_general_ones(
            n in 0usize..=2,
            e in proptest::collection::vec(entry(), 4),
            v in proptest::collection::vec(-2.0..2.0f64, 2),
            singular in any::<bool>(),
            scale in proptest::option::of(proptest::collection::vec(prop_oneof![0.0..4.0f64, Just(0.0), Just(f64::NAN)], 2)),
        ) {
            let a: Vec<f64> = match (n, singular) {
                (2, true) => vec![v[0] * v[0] + e[0].abs() * 1e-6, v[0] * v[1], v[0] * v[1], v[1] * v[1] + e[3].abs() * 1e-6],
                (2, false) => vec![e[0], e[1], e[1], e[3]],
                _ => e[..n * n].to_vec(),
            };
            let sc = scale.as_deref();
            let (mut l1, mut k1, mut l2, mut k2) = (vec![7.0; 3], vec![false; 5], Vec::new(), Vec::new());
            let small = factor_small(&a, n, sc, &mut l1, &mut k1);
            let general = factor_general(&a, n, sc, &mut l2, &mut k2);
            prop_assert_eq!(small, general);
            prop_assert_eq!(bits(&l1), bits(&l2));
            prop_assert_eq!(k1, k2);
        }

        // Two rows solved in one sweep over the columns are the row by row
        // solve's, to the bit, with and without an off-diagonal entry.
        #[test]
        fn two_rows_solve_as_the_general_solve(
            l in proptest::collection::vec(entry(), 4),
            zero_off in any::<bool>(),
            b in proptest::collection::vec(entry(), 0..24),
        ) {
            let cols = b.len() / 2;
            let mut l = l;
            l[1] = 0.0;
            if zero_off {
                l[2] = 0.0;
            }
            let (mut b1, mut b2) = (b[..2 * cols].to_vec(), b[..2 * cols].to_vec());
            forward_solve(&l, 2, &mut b1, cols);
            forward_solve_general(&l, 2, &mut b2, cols);
            prop_assert_eq!(bits(&b1), bits(&b2));
        }

        // The induced covariance over the columns the plan can write is
        // the one over all columns, to the bit, wherever the others are
        // zero (as the plan leaves them): for every pair of two
        // components, including a component with itself, with NaN sigmas
        // and estimate covariances of every sign.
        #[test]
        fn induced_over_the_structure_is_the_dense_one(
            nd in 0usize..4,
            ne in 0usize..4,
            extra in 0usize..3,
            structure in proptest::collection::vec(any::<bool>(), 2 * 9),
            values in proptest::collection::vec(entry(), 2 * 9),
            sd in proptest::collection::vec(entry(), 3),
            cov in proptest::collection::vec(entry(), 9),
        ) {
            // Two components' rows of `nx` leading columns, then the data
            // and estimate columns.
            let (nx, ncols) = (extra, extra + nd + ne);
            let mut s = vec![false; 2 * ncols];
            let mut jac = vec![0.0; 2 * ncols];
            for r in 0..2 {
                for k in 0..nd + ne {
                    let at = r * ncols + nx + k;
                    s[at] = structure[r * 9 + k];
                    if s[at] {
                        jac[at] = values[r * 9 + k];
                    }
                }
            }
            let est_cov: Vec<f64> = (0..ne * ne).map(|i| cov[i]).collect();
            let row = |r: usize| &jac[r * ncols + nx..r * ncols + nx + nd + ne];
            for (a, b) in [(0, 0), (1, 0), (1, 1)] {
                let pc = PairCols::of(&s, ncols, nx, nd, ne, a, b);
                let sparse = pc.induced(&jac, &sd[..nd], ne, &est_cov);
                let dense = induced(row(a), row(b), sd[..nd].iter().copied(), nd, &est_cov);
                prop_assert_eq!(sparse.to_bits(), dense.to_bits());
            }
        }
    }
}
