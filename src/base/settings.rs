//! Solver kinds and their settings: names, documented defaults and valid
//! ranges. Checking validates a stage's `solve` block against these tables;
//! the solvers read the resolved values; docs/language.md lists them (a test
//! checks the two agree).

use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// Gauss-Newton with Levenberg-Marquardt damping.
    Lsq,
    /// Sequential (extended) Kalman filter.
    Kalman,
    /// Gauss-Newton whose steps are bound/constraint-respecting QPs.
    Qp,
    /// No solve: the observations and the information of the `estimate`d
    /// parameters are evaluated at their current values.
    None,
}

impl SolverKind {
    pub const ALL: [(&'static str, SolverKind); 4] =
        [("lsq", SolverKind::Lsq), ("kalman", SolverKind::Kalman), ("qp", SolverKind::Qp), ("none", SolverKind::None)];

    pub fn lookup(name: &str) -> Option<SolverKind> {
        SolverKind::ALL.iter().find(|(n, _)| *n == name).map(|(_, k)| *k)
    }

    pub fn name(self) -> &'static str {
        match self {
            SolverKind::Lsq => "lsq",
            SolverKind::Kalman => "kalman",
            SolverKind::Qp => "qp",
            SolverKind::None => "none",
        }
    }

    pub fn settings(self) -> &'static [SettingSpec] {
        match self {
            SolverKind::Lsq => LSQ,
            SolverKind::Kalman => KALMAN,
            SolverKind::Qp => QP,
            SolverKind::None => NONE,
        }
    }
}

/// One setting: a dimensionless number with a default and a valid range.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SettingSpec {
    pub name: &'static str,
    pub default: f64,
    pub min: f64,
    pub max: f64,
    pub integer: bool,
    pub doc: &'static str,
}

const fn s(name: &'static str, default: f64, min: f64, max: f64, integer: bool, doc: &'static str) -> SettingSpec {
    SettingSpec { name, default, min, max, integer, doc }
}

/// The rank threshold of the Gauss-Newton solvers and of `none`.
const RANK_TOL: SettingSpec = s(
    "rank_tol",
    1e-9,
    1e-16,
    1e-2,
    false,
    "singular values below this times the largest count as zero (column-scaled)",
);

const LSQ: &[SettingSpec] = &[
    s("max_iter", 50.0, 1.0, 1e6, true, "maximum Gauss-Newton iterations"),
    s("tol_step", 1e-10, 0.0, 1.0, false, "stop when every step is below this many sigmas of its parameter"),
    s(
        "tol_cost",
        1e-12,
        0.0,
        1.0,
        false,
        "stop when the relative decrease of the cost, achieved or predicted for the next step, is below this",
    ),
    s("lambda", 0.0, 0.0, 1e12, false, "initial Levenberg-Marquardt damping (0: pure Gauss-Newton first)"),
    RANK_TOL,
];

const NONE: &[SettingSpec] = &[RANK_TOL];

const KALMAN: &[SettingSpec] = &[
    s(
        "process_noise",
        0.0,
        0.0,
        1e12,
        false,
        "white process noise added to the state covariance per step, as a fraction of the initial variance",
    ),
    s("iterations", 1.0, 1.0, 100.0, true, "passes over the data (re-linearising about the previous pass)"),
    s("init_sigma", 1e3, 0.0, 1e30, false, "initial standard deviation (SI) for parameters with no prior"),
    s("rank_tol", 1e-9, 1e-16, 1e-2, false, "relative information below which a direction counts as unobserved"),
];

const QP: &[SettingSpec] = &[
    s("max_iter", 50.0, 1.0, 1e6, true, "maximum outer Gauss-Newton iterations"),
    s("tol_step", 1e-10, 0.0, 1.0, false, "stop when every step is below this many sigmas of its parameter"),
    s(
        "tol_cost",
        1e-12,
        0.0,
        1.0,
        false,
        "stop when the relative decrease of the cost, achieved or predicted for the next step, is below this",
    ),
    RANK_TOL,
    s("qp_tol", 1e-10, 1e-16, 1e-2, false, "tolerance of each QP subproblem (clarabel tol_gap_rel and tol_feas)"),
];

/// A solver with every setting resolved (declared value or default).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolverSpec {
    pub kind: SolverKind,
    /// Values in the order of `kind.settings()`.
    pub values: Vec<f64>,
}

impl SolverSpec {
    pub fn defaults(kind: SolverKind) -> SolverSpec {
        SolverSpec { kind, values: kind.settings().iter().map(|s| s.default).collect() }
    }

    pub fn get(&self, name: &str) -> f64 {
        let specs = self.kind.settings();
        specs.iter().position(|s| s.name == name).map(|i| self.values[i]).unwrap_or(f64::NAN)
    }

    /// Checks one value against its spec; the error says what is allowed.
    pub fn validate(spec: &SettingSpec, v: f64) -> Result<(), String> {
        if !v.is_finite() || v < spec.min || v > spec.max {
            return Err(format!("`{}` must be between {} and {}", spec.name, short(spec.min), short(spec.max)));
        }
        if spec.integer && v != v.round() {
            return Err(format!("`{}` must be a whole number", spec.name));
        }
        Ok(())
    }
}

/// A number in its shortest readable form (`1e-16`, `0.01`, `50`).
fn short(x: f64) -> String {
    let plain = format!("{x}");
    let sci = format!("{x:e}");
    if sci.len() < plain.len() { sci } else { plain }
}

/// Settings of the still-period detector (`intervals ... detect CH { }`).
/// `init` is a time (any time unit, here in seconds); `thresholds` is a
/// vector of multipliers (default 2, 3, ..., 10) and not in this table.
pub const DETECT: &[SettingSpec] = &[
    s("init", 30.0, 0.0, 1e9, false, "length of the initial still period whose variance is the reference, in s"),
    s("window", 101.0, 3.0, 1e6, true, "samples in the sliding variance window (odd)"),
    s("min_intervals", 12.0, 1.0, 1e6, true, "fewest intervals a threshold must give for its fit to count"),
];

/// The default threshold multipliers of the detector (as imu_tk tries).
pub const DETECT_THRESHOLDS: [f64; 9] = [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
