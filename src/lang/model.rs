//! The checked model: plain data, every name resolved, every constant in SI.
//!
//! This is what checking produces and what everything downstream (tapes,
//! simulation, solvers, analysis) reads. It holds no syntax and no spans
//! beyond those kept for later diagnostics.

pub use crate::base::settings::DetectSettings;
use crate::base::settings::SolverSpec;
use crate::base::source::{Sources, Span};
use crate::base::units::{Dim, Unit};
use crate::lang::ir::{Env, Expr, FnDef, Slot, Val};

#[derive(Debug, Clone)]
pub struct Model {
    pub name: String,
    /// The text of every file of the model: what the spans of its
    /// diagnostics (checking, data, solving) point into.
    pub sources: Sources,
    pub consts: Vec<ConstDef>,
    pub groups: Vec<ParamGroup>,
    /// One entry per parameter scalar, in slot order.
    pub slots: Vec<SlotInfo>,
    pub controls: Vec<Control>,
    pub channels: Vec<Channel>,
    /// Every `let` (model- and stage-level), indexed by [`Expr::Let`].
    pub lets: Vec<Expr>,
    /// What each of `lets` is, for tools (the language server's hover).
    pub bindings: Vec<Binding>,
    pub fns: Vec<FnDef>,
    pub schedules: Vec<Schedule>,
    pub stages: Vec<Stage>,
    pub simulate: Simulate,
    pub recordings: Vec<Recording>,
    pub intervals: Vec<IntervalSet>,
    /// Every aggregate (`mean(acc in x_p)`), indexed by [`Expr::Aggregate`].
    pub aggregates: Vec<Aggregate>,
    /// `correct` declarations: what `calc apply` writes.
    pub corrections: Vec<Correction>,
    /// `export` declarations, by format name.
    pub exports: Vec<Export>,
}

impl Model {
    /// The folder of the root model file, canonical: the files a model
    /// names (imports, recordings, interval files) must lie inside it (see
    /// [`crate::base::paths::confine`]). Empty for a model without files.
    pub fn root_dir(&self) -> std::path::PathBuf {
        self.sources
            .get(crate::base::source::FileId(0))
            .and_then(|f| f.path.parent().map(std::path::Path::to_path_buf))
            .unwrap_or_default()
    }

    pub fn env(&self) -> Env<'_> {
        Env { lets: &self.lets, fns: &self.fns }
    }

    pub fn stage(&self, name: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == name)
    }

    pub fn group(&self, name: &str) -> Option<&ParamGroup> {
        self.groups.iter().find(|g| g.name == name)
    }

    /// The slot of `name` or `name[label]`.
    pub fn slot(&self, name: &str) -> Option<Slot> {
        self.slots.iter().position(|s| s.name == name)
    }

    pub fn initial_values(&self) -> Vec<f64> {
        self.slots.iter().map(|s| s.init).collect()
    }

    pub fn truth_values(&self) -> Vec<f64> {
        self.simulate.truth.clone()
    }
}

/// A `let` as tools show it: its name, where it is declared, and, when it
/// checked, the size of its value (empty for a scalar, `[n]` for a vector,
/// `[r, c]` for a matrix) and its dimension (none for a condition).
#[derive(Debug, Clone)]
pub struct Binding {
    pub name: String,
    pub span: Span,
    pub size: Option<Vec<usize>>,
    pub dim: Option<Dim>,
}

#[derive(Debug, Clone)]
pub struct ConstDef {
    pub name: String,
    pub value: Val<f64>,
    pub dim: Dim,
    pub span: Span,
    /// Where `--set` gave a bare number to a constant declared as a number
    /// in an angle unit (`const lat = 40 deg`, `--set lat=40`): a value
    /// beyond a turn is then most likely degrees given as radians (see
    /// [`crate::engine::plausible`]).
    pub bare_angle_set: Option<Span>,
}

#[derive(Debug, Clone)]
pub struct ParamGroup {
    pub name: String,
    /// Element labels; empty for a scalar parameter.
    pub labels: Vec<String>,
    pub first: Slot,
    pub len: usize,
    pub dim: Dim,
    /// The unit estimates are shown in.
    pub show: Unit,
    pub fixed: bool,
    /// The stage that declares it, for stage-local parameters.
    pub stage: Option<usize>,
    /// A `state` of a time-series stage: its value evolves by the stage's
    /// [`Dynamics`] (its initial value and `prior` describe the start).
    pub state: bool,
    pub span: Span,
}

#[derive(Debug, Clone)]
pub struct SlotInfo {
    /// `b[x]`, or `c` for a scalar parameter.
    pub name: String,
    pub group: usize,
    pub init: f64,
    pub prior_sigma: Option<f64>,
    pub bounds: Option<(f64, f64)>,
}

#[derive(Debug, Clone)]
pub struct Control {
    pub name: String,
    pub dim: Dim,
    pub unit: Unit,
    pub span: Span,
    /// `der(c)`: this control is the time derivative of control `c`
    /// (declared by its first use; zero wherever `c` holds still).
    pub rate_of: Option<usize>,
}

#[derive(Debug, Clone)]
pub struct Noise {
    /// Standard deviation of one sample, SI.
    pub sigma: f64,
    /// Sample rate, Hz.
    pub rate: f64,
}

/// A measured quantity and its forward model.
#[derive(Debug, Clone)]
pub struct Channel {
    pub name: String,
    pub labels: Vec<String>,
    /// The unit of data files.
    pub unit: Unit,
    /// The unit errors of this channel are shown in.
    pub show: Unit,
    /// Forward model in terms of parameters and controls; `None` for a
    /// channel known only from recorded data (it cannot be simulated).
    pub model: Option<Expr>,
    pub noise: Option<Noise>,
    pub span: Span,
}

impl Channel {
    pub fn len(&self) -> usize {
        self.labels.len().max(1)
    }

    pub fn is_empty(&self) -> bool {
        false
    }

    /// `N[x]`, or `N` for a scalar channel.
    pub fn component_name(&self, k: usize) -> String {
        if self.labels.is_empty() { self.name.clone() } else { format!("{}[{}]", self.name, self.labels[k]) }
    }
}

#[derive(Debug, Clone)]
pub struct Schedule {
    pub name: String,
    /// Control index of each column.
    pub columns: Vec<usize>,
    pub rows: Vec<ScheduleRow>,
    pub span: Span,
}

#[derive(Debug, Clone)]
pub struct ScheduleRow {
    pub label: String,
    /// SI values, one per column, "unchanged" marks already filled in.
    pub values: Vec<f64>,
    /// Dwell time in seconds, if the row or the schedule declares one.
    pub dwell: Option<f64>,
}

/// A file of samples (`recording`): where it is and how to read it.
#[derive(Debug, Clone)]
pub struct Recording {
    pub name: String,
    /// Resolved against the folder of the file that declares it.
    pub path: std::path::PathBuf,
    /// Lines skipped before the header or the first sample.
    pub skip: usize,
    /// Column names of a file without a header line.
    pub columns: Option<Vec<String>>,
    /// Samples per second.
    pub rate: Option<f64>,
    /// The column holding each sample's time and its scale to seconds.
    pub time: Option<(String, f64)>,
    /// The column naming each sample's interval.
    pub label: Option<String>,
    /// Measured channels and the columns of their components.
    pub data: Vec<(usize, Vec<String>)>,
    /// `on SCHEDULE`: the samples are simulated (see `engine::motion`);
    /// `path` is empty, and a file given for it on the command line has
    /// the columns `calc simulate` writes.
    pub motion: Option<Motion>,
    pub span: Span,
    /// Where the path is written.
    pub path_span: Span,
}

/// A simulated recording's motion: the positions of a schedule visited in
/// order, each held for its dwell time, with a smooth move of `move_time`
/// seconds from one to the next.
#[derive(Debug, Clone)]
pub struct Motion {
    pub schedule: usize,
    pub move_time: f64,
}

/// The time and label columns of a simulated recording's file.
pub const MOTION_TIME: &str = "t";
pub const MOTION_LABEL: &str = "label";

/// Where an interval set's intervals come from.
#[derive(Debug, Clone)]
pub enum IntervalSource {
    /// One interval per run of samples with the same label; with `only`,
    /// just the runs with those labels.
    Labels { only: Option<Vec<String>> },
    /// Start and end sample indices (0-based, inclusive) in a file, and
    /// where its path is written.
    File(std::path::PathBuf, Span),
    /// Still periods of a channel, found by a sliding-window variance.
    Detect { channel: usize, settings: DetectSettings },
}

#[derive(Debug, Clone)]
pub struct IntervalSet {
    pub name: String,
    pub recording: usize,
    pub source: IntervalSource,
    /// The schedule whose positions the intervals are: row labels match
    /// interval labels, and give each interval its control values.
    pub schedule: Option<usize>,
    pub span: Span,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AggKind {
    Mean,
    Sum,
    /// The sum times the sample interval.
    Integral,
    /// The rotation integrated from an angular rate (see
    /// `engine::attitude`): a 3 x 3 matrix.
    Rotation,
}

impl AggKind {
    pub fn name(self) -> &'static str {
        match self {
            AggKind::Mean => "mean",
            AggKind::Sum => "sum",
            AggKind::Integral => "integral",
            AggKind::Rotation => "rotation",
        }
    }
}

/// Which samples an aggregate covers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Select {
    /// The intervals with these labels, pooled (the same in every row).
    Labels(Vec<String>),
    /// In a stage on pairs: the first interval of the row's pair.
    Prev,
    /// In a stage on pairs: the second interval of the row's pair.
    Next,
    /// In a stage on pairs: the samples from the last of the first
    /// interval to the first of the second, both included (the motion).
    Between,
}

impl Select {
    /// Whether the samples depend on the row (a stage on pairs).
    pub fn per_row(&self) -> bool {
        !matches!(self, Select::Labels(_))
    }
}

/// `mean(EXPR in a, b)`: `EXPR` evaluated on every sample of the intervals
/// labelled `a` and `b` of the stage's interval set, then reduced.
#[derive(Debug, Clone)]
pub struct Aggregate {
    pub kind: AggKind,
    pub arg: Expr,
    pub select: Select,
    /// The interval set of the stage it appears in.
    pub set: usize,
    /// Number of scalar elements (1 for a scalar).
    pub len: usize,
    /// Whether `arg` reads parameters (then it is re-evaluated as they change).
    pub reads_params: bool,
    pub span: Span,
}

/// `correct NAME : UNIT = EXPR`: corrected output, per sample.
#[derive(Debug, Clone)]
pub struct Correction {
    pub name: String,
    pub labels: Vec<String>,
    pub unit: Unit,
    pub expr: Expr,
    pub span: Span,
}

#[derive(Debug, Clone)]
pub enum ExportValue {
    Text(String),
    Null,
    /// An expression of the parameters, written in a unit (SI per unit).
    Number {
        expr: Expr,
        scale: f64,
    },
}

#[derive(Debug, Clone)]
pub struct Export {
    pub format: String,
    pub items: Vec<(String, ExportValue)>,
    pub span: Span,
}

#[derive(Debug, Clone)]
pub enum StageSource {
    /// One row of data per schedule position.
    Schedule { schedule: usize, dwell: Option<f64> },
    /// Rows from the intervals of a recording.
    Intervals { set: usize, rows: IntervalRows },
    /// A time series: samples at `start + k * step` up to `end`.
    Time { start: f64, end: f64, step: f64 },
    /// Every sample of a recording, in order (a stage with states).
    Recording { recording: usize },
    /// No data of its own: observations read earlier stages' estimates.
    Estimates,
}

/// What the rows of a stage on an interval set are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntervalRows {
    /// One row per interval: the mean of its samples.
    Means,
    /// `take N`: the first `N` samples of every interval long enough.
    Take(usize),
    /// `pairs`: one row per pair of consecutive intervals.
    Pairs,
}

impl StageSource {
    /// A time series: declared (`over`) or a recording's samples.
    pub fn is_time(&self) -> bool {
        matches!(self, StageSource::Time { .. } | StageSource::Recording { .. })
    }
}

#[derive(Debug, Clone)]
pub struct Observation {
    pub name: String,
    /// The residual: model minus measurement, or `lhs - rhs`.
    pub residual: Expr,
    /// Number of scalar residuals.
    pub len: usize,
    pub dim: Dim,
    /// Explicit standard deviation of the residual, if declared.
    pub sigma: Option<Expr>,
    /// `observe N`: the residual is channel N's model minus its data.
    pub channel: Option<usize>,
    pub span: Span,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GaugeKind {
    /// Among equally good solutions, the smallest change of these slots.
    MinNorm,
}

#[derive(Debug, Clone)]
pub struct Gauge {
    pub kind: GaugeKind,
    pub slots: Vec<Slot>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConstraintKind {
    /// `expr == 0`
    Eq,
    /// `expr <= 0`
    Le,
}

#[derive(Debug, Clone)]
pub struct Constraint {
    pub expr: Expr,
    pub kind: ConstraintKind,
    pub span: Span,
}

#[derive(Debug, Clone)]
pub struct Repeat {
    pub max: u64,
    /// Evaluated after each solve; stop when true.
    pub until: Expr,
    /// Control offsets added before the next pass: (control, amount).
    pub adjust: Vec<(usize, Expr)>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Samples {
    /// One averaged row per position (noise sigma / sqrt(rate * dwell)).
    Averaged,
    /// Every sample is its own row.
    Kept,
}

#[derive(Debug, Clone)]
pub struct Stage {
    pub name: String,
    pub source: StageSource,
    /// Stages whose estimates this one starts from, in order.
    pub from: Vec<usize>,
    /// Stages whose estimates and covariance become this stage's prior,
    /// and the slots the prior is for (empty: every slot they share).
    pub prior_from: Vec<usize>,
    pub prior_slots: Vec<Slot>,
    /// `consider`: slots held at their values whose covariance (from the
    /// stage that estimated them last, else their declared prior) is
    /// carried into this stage's covariance.
    pub consider: Vec<Slot>,
    /// Per considered slot, the standard deviation declared with
    /// `consider p prior S` (SI); `None` takes the carried covariance.
    pub consider_sigma: Vec<Option<f64>>,
    /// Controls the stage defines (for time series, functions of time).
    pub controls: Vec<(usize, Expr)>,
    pub observations: Vec<Observation>,
    /// Slots estimated, in declaration order.
    pub estimate: Vec<Slot>,
    /// Slots held fixed, with the value to hold them at if given.
    pub fixes: Vec<(Slot, Option<f64>)>,
    pub gauges: Vec<Gauge>,
    pub solver: SolverSpec,
    pub repeat: Option<Repeat>,
    pub constraints: Vec<Constraint>,
    /// Noise overrides for simulation in this stage: (channel, noise).
    pub noise: Vec<(usize, Noise)>,
    pub samples: Option<Samples>,
    /// Simulate with this stage's noise stream instead of its own.
    pub stream: Option<usize>,
    /// Channels the stage's observations read as data.
    pub channels: Vec<usize>,
    /// `set p = EXPR` in order: a closed-form stage (no solver).
    pub sets: Vec<(Vec<Slot>, Expr)>,
    /// `sigma auto`: every observation has unit weight (sigma 1 in SI), and
    /// the covariance is scaled by the a-posteriori variance factor
    /// chi2 / (rows - rank).
    pub sigma_auto: bool,
    /// States and their equations: a state-space stage (solved by `ekf`).
    pub dynamics: Option<Dynamics>,
    pub span: Span,
}

/// The form of a stage's state equations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DynamicsKind {
    /// `d/dt x = f(x, ...)`: integrated over each step by the classical
    /// fourth-order Runge-Kutta scheme, the data held at the step's start.
    Continuous,
    /// `next x = f(x, ...)`: the value one step later.
    Discrete,
}

/// How the process noise of a state is given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseForm {
    /// The square root of a white-noise spectral density (state unit per
    /// root second): a step of `dt` adds variance `q^2 dt`.
    Density,
    /// A standard deviation added at every step.
    PerStep,
}

/// One state group of a state-space stage.
#[derive(Debug, Clone)]
pub struct StateDef {
    /// Its parameter group (stage-local, `state` set).
    pub group: usize,
    /// The right-hand side of its equation, one value per component.
    pub equation: Expr,
    /// Process noise per component (SI), and its form.
    pub noise: Vec<f64>,
    pub noise_form: NoiseForm,
    pub span: Span,
}

/// A state-space stage's states, in declaration order.
#[derive(Debug, Clone)]
pub struct Dynamics {
    pub kind: DynamicsKind,
    pub states: Vec<StateDef>,
}

impl Dynamics {
    /// The state slots in order: the filter's state vector.
    pub fn slots<'a>(&'a self, model: &'a Model) -> impl Iterator<Item = Slot> + 'a {
        self.states.iter().flat_map(move |s| {
            let g = &model.groups[s.group];
            g.first..g.first + g.len
        })
    }

    pub fn len(&self, model: &Model) -> usize {
        self.states.iter().map(|s| model.groups[s.group].len).sum()
    }
}

#[derive(Debug, Clone)]
pub struct Simulate {
    /// Truth value of every slot (the initial value unless declared).
    pub truth: Vec<f64>,
    /// Which slots had a declared truth.
    pub declared: Vec<bool>,
    pub noise: Vec<(usize, Noise)>,
    pub seed: u64,
    pub samples: Samples,
    /// `equivalent CH in S`: (channel, stage) the run summary expresses
    /// parameter errors in. `None`: the summary shows errors only.
    pub equivalent: Option<(usize, usize)>,
}
