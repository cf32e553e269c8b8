//! Solver kinds and their settings: names, documented defaults and valid
//! ranges. Each table is the one source of its names; checking validates a
//! stage's `solve` block (and a detector's settings) against it and builds
//! the typed struct of the kind from it ([`Settings::from_values`]), which
//! the solver then reads by field. docs/language.md lists the tables (a
//! test checks the two agree); a test here checks that each struct and its
//! table name the same settings, one to one.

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
    /// Extended Kalman filter over a stage's states (augmented with its
    /// estimated parameters) and a Rauch-Tung-Striebel smoother.
    Ekf,
    /// No solve: the observations and the information of the `estimate`d
    /// parameters are evaluated at their current values.
    None,
}

impl SolverKind {
    pub const ALL: [(&'static str, SolverKind); 5] = [
        ("lsq", SolverKind::Lsq),
        ("kalman", SolverKind::Kalman),
        ("qp", SolverKind::Qp),
        ("ekf", SolverKind::Ekf),
        ("none", SolverKind::None),
    ];

    pub fn lookup(name: &str) -> Option<SolverKind> {
        SolverKind::ALL.iter().find(|(n, _)| *n == name).map(|(_, k)| *k)
    }

    pub fn name(self) -> &'static str {
        match self {
            SolverKind::Lsq => "lsq",
            SolverKind::Kalman => "kalman",
            SolverKind::Qp => "qp",
            SolverKind::Ekf => "ekf",
            SolverKind::None => "none",
        }
    }

    pub fn settings(self) -> &'static [SettingSpec] {
        match self {
            SolverKind::Lsq => LSQ,
            SolverKind::Kalman => KALMAN,
            SolverKind::Qp => QP,
            SolverKind::Ekf => EKF,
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

/// The fit test of every solver (docs/cli.md, "Fit verdict").
const P_MIN: SettingSpec = s(
    "p_min",
    1e-6,
    0.0,
    0.5,
    false,
    "a fit whose chi2 is this improbable under the noise model ends poor_fit (0: any misfit is accepted)",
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
    P_MIN,
];

const NONE: &[SettingSpec] = &[RANK_TOL, P_MIN];

const KALMAN: &[SettingSpec] = &[
    s(
        "process_noise",
        0.0,
        0.0,
        1e12,
        false,
        "white process noise added to the state covariance per step, as a fraction of the initial variance",
    ),
    s(
        "iterations",
        20.0,
        1.0,
        100.0,
        true,
        "maximum passes over the data, each re-linearising about the previous pass",
    ),
    s("tol_step", 1e-6, 0.0, 1.0, false, "stop after a pass that moves every estimate by at most this many sigmas"),
    s("init_sigma", 1e3, 0.0, 1e30, false, "initial standard deviation (SI) for parameters with no prior"),
    s("rank_tol", 1e-9, 1e-16, 1e-2, false, "relative information below which a direction counts as unobserved"),
    P_MIN,
];

const EKF: &[SettingSpec] = &[
    s("smoother", 1.0, 0.0, 1.0, true, "1: smooth the states over the whole run (Rauch-Tung-Striebel); 0: filter only"),
    s(
        "iterations",
        1.0,
        1.0,
        100.0,
        true,
        "measurement updates per step, each re-linearising the observations about the last (1: the plain EKF)",
    ),
    s("init_sigma", 1e3, 0.0, 1e30, false, "initial standard deviation (SI) for parameters and states with no prior"),
    RANK_TOL,
    P_MIN,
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
    P_MIN,
];

impl SettingSpec {
    /// Checks one value against this spec; the error says what is allowed.
    pub fn validate(&self, v: f64) -> Result<(), String> {
        if !v.is_finite() || v < self.min || v > self.max {
            return Err(format!("`{}` must be between {} and {}", self.name, short(self.min), short(self.max)));
        }
        if self.integer && v != v.round() {
            return Err(format!("`{}` must be a whole number", self.name));
        }
        Ok(())
    }
}

/// Settings built from their table: one value per row of `TABLE`, in its
/// order (declared or default, each already validated against its row).
pub trait Settings: Sized {
    /// Names, defaults, ranges and docs: the one source of each of them.
    const TABLE: &'static [SettingSpec];

    /// Builds the settings from one value per row of `TABLE`.
    fn from_values(values: &[f64]) -> Self;

    /// Every setting at its default.
    fn defaults() -> Self {
        Self::from_values(&defaults(Self::TABLE))
    }
}

/// The defaults of a table, in its order.
pub fn defaults(table: &[SettingSpec]) -> Vec<f64> {
    table.iter().map(|s| s.default).collect()
}

/// Where `name` is in `table`. Evaluated at compile time by [`build!`], so
/// a field whose name the table does not hold does not compile.
const fn position(table: &[SettingSpec], name: &str) -> usize {
    let mut i = 0;
    while i < table.len() {
        if same(table[i].name.as_bytes(), name.as_bytes()) {
            return i;
        }
        i += 1;
    }
    panic!("a settings field has no row of its name in the table");
}

const fn same(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

/// A field type a setting's value converts to.
trait FromValue {
    fn from_value(v: f64) -> Self;
}

impl FromValue for f64 {
    fn from_value(v: f64) -> f64 {
        v
    }
}

/// Whole-number settings (`integer` in the table); validation has made
/// the value whole and positive.
impl FromValue for usize {
    fn from_value(v: f64) -> usize {
        v as usize
    }
}

/// `build!(Type, TABLE, values, [field, ...]; extra: expr, ...)` builds
/// `Type` with each listed field read from the row of `TABLE` of the same
/// name (found at compile time) and the extra fields, which are not
/// numbers of the table, given. Each field is named once; the struct
/// literal makes the compiler require every field.
macro_rules! build {
    ($ty:ident, $table:expr, $values:expr, [$($field:ident),* $(,)?] $(; $($extra:ident: $e:expr),*)?) => {
        $ty {
            $($field: FromValue::from_value($values[const { position($table, stringify!($field)) }]),)*
            $($($extra: $e,)*)?
        }
    };
}

/// Settings of `solve lsq`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LsqSettings {
    /// Maximum Gauss-Newton iterations (accepted steps). Default 50: the
    /// calibration models are nearly linear in their parameters and
    /// converge in a handful of iterations (the stages of
    /// `models/space_stable_18pos.cal` in 1 to 3); 50 leaves room for
    /// damped steps from a poor start and still bounds a solve that does
    /// not converge.
    pub max_iter: usize,
    /// Stop when every undamped step is below this many standard deviations
    /// of its parameter. Default 1e-10: such a step changes no digit a
    /// report shows, and the cost test usually stops the solve first.
    pub tol_step: f64,
    /// Stop when the relative decrease of the cost, achieved or predicted
    /// for the next step, is below this. Default 1e-12: a few thousand
    /// times the rounding of a sum of squares in f64 (2.2e-16), so a
    /// smaller decrease cannot be told from none.
    pub tol_cost: f64,
    /// Initial Levenberg-Marquardt damping. Default 0, pure Gauss-Newton
    /// first: on nearly linear models the undamped step is accepted, and
    /// damping (1e-6 times the largest squared singular value, then ten
    /// times more per rejection) starts only when a step raises the cost.
    pub lambda: f64,
    /// Singular values of the column-scaled Jacobian below this times the
    /// largest count as zero. Default 1e-9: far above the rounding of the
    /// SVD (about 1e-16 relative), where unobservable combinations lie, and
    /// far below the weakest combination a calibration determines.
    pub rank_tol: f64,
    /// The fit test: a stage whose data chi2 has a probability below this
    /// under its noise model (chi2 on observations minus the rank the data
    /// alone give) ends `poor_fit`. Default 1e-6: a correct noise model
    /// fails it once in a million runs, while the unit slips it is there to
    /// catch give probabilities below 1e-100; 0 declares that the stage
    /// knowingly leaves part of the signal out (any misfit is accepted).
    pub p_min: f64,
}

impl Settings for LsqSettings {
    const TABLE: &'static [SettingSpec] = LSQ;

    fn from_values(v: &[f64]) -> Self {
        build!(LsqSettings, LSQ, v, [max_iter, tol_step, tol_cost, lambda, rank_tol, p_min])
    }
}

/// Settings of `solve kalman`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KalmanSettings {
    /// White process noise added to the state covariance per step, as a
    /// fraction of the initial variance. Default 0: the parameters are
    /// constants (F = I), and then one pass over a linear model is batch
    /// least squares with the same prior.
    pub process_noise: f64,
    /// Maximum passes over the data, each re-linearising about the previous
    /// pass's estimate (an iterated extended filter). Default 20: a model
    /// affine in its unknowns takes one pass (which is exact), a nonlinear
    /// calibration model a few more, and undamped Gauss-Newton converges
    /// quadratically once close, so a solve that still moves after 20 has
    /// a start too far away or a model the filter cannot linearise; 20
    /// full passes also bound the time a long series takes.
    pub iterations: usize,
    /// Stop after a pass that moves every estimate by at most this many of
    /// its standard deviations. Default 1e-6: such a change shows in no
    /// digit a report prints, and it stays well above the rounding of a
    /// pass, which filters for the step rather than the estimate (the
    /// confirming pass of the Kalman stages in `models/` and `docs/examples/`
    /// moves them by 1e-13 to 5e-11 sigma).
    pub tol_step: f64,
    /// Initial standard deviation (SI) of parameters with no prior. Default
    /// 1e3: diffuse next to the calibration parameters (biases, scale
    /// factors and misalignments are all far smaller in SI) while keeping
    /// the information of the start finite; 0 demands a prior for every
    /// unknown.
    pub init_sigma: f64,
    /// Relative information below which a direction counts as unobserved.
    /// Default 1e-9, as `lsq`'s `rank_tol` and for the same reason.
    pub rank_tol: f64,
    /// The fit test, as `lsq`'s `p_min`.
    pub p_min: f64,
}

impl Settings for KalmanSettings {
    const TABLE: &'static [SettingSpec] = KALMAN;

    fn from_values(v: &[f64]) -> Self {
        build!(KalmanSettings, KALMAN, v, [process_noise, iterations, tol_step, init_sigma, rank_tol, p_min])
    }
}

/// Settings of `solve ekf`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EkfSettings {
    /// Whether to run the Rauch-Tung-Striebel smoother after the filter
    /// (1) or report the filtered states (0). Default 1: the smoothed states
    /// use every observation, before and after; the estimated parameters,
    /// constant states of the filter, are the filter's final estimate
    /// either way. The smoother stores each step's filtered mean,
    /// covariance and transition (docs/language.md, state-space stages).
    pub smoother: usize,
    /// Measurement updates per step (the iterated EKF): each linearises the
    /// observations about the estimate the last one reached. Default 1, the
    /// plain EKF, exact for observations linear in the states and
    /// parameters.
    pub iterations: usize,
    /// Initial standard deviation (SI) of parameters and states with no
    /// prior. Default 1e3, as `kalman`'s `init_sigma`; 0 demands a prior for
    /// every one.
    pub init_sigma: f64,
    /// Relative information below which a direction of the estimated
    /// parameters counts as unobserved. Default 1e-9, as `lsq`'s `rank_tol`.
    pub rank_tol: f64,
    /// The fit test on the normalised innovations, as `lsq`'s `p_min`.
    pub p_min: f64,
}

impl Settings for EkfSettings {
    const TABLE: &'static [SettingSpec] = EKF;

    fn from_values(v: &[f64]) -> Self {
        build!(EkfSettings, EKF, v, [smoother, iterations, init_sigma, rank_tol, p_min])
    }
}

/// Settings of `solve qp`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct QpSettings {
    /// Maximum outer Gauss-Newton iterations. Default 50, as `lsq`'s
    /// `max_iter` and for the same reason.
    pub max_iter: usize,
    /// Stop when every step is below this many standard deviations of its
    /// parameter. Default 1e-10, as `lsq`'s `tol_step`.
    pub tol_step: f64,
    /// Stop when the relative decrease of the cost, achieved or predicted,
    /// is below this. Default 1e-12, as `lsq`'s `tol_cost`.
    pub tol_cost: f64,
    /// Rank threshold on the column-scaled Jacobian (stacked with the
    /// equality constraints). Default 1e-9, as `lsq`'s `rank_tol`.
    pub rank_tol: f64,
    /// Tolerance of each QP subproblem (clarabel's `tol_gap_rel` and
    /// `tol_feas`). Default 1e-10: tighter than clarabel's own 1e-8, so
    /// that the step is as exact as the `tol_step` the outer iteration
    /// stops at.
    pub qp_tol: f64,
    /// The fit test, as `lsq`'s `p_min`.
    pub p_min: f64,
}

impl Settings for QpSettings {
    const TABLE: &'static [SettingSpec] = QP;

    fn from_values(v: &[f64]) -> Self {
        build!(QpSettings, QP, v, [max_iter, tol_step, tol_cost, rank_tol, qp_tol, p_min])
    }
}

/// Settings of `solve none`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoneSettings {
    /// Rank threshold of the information at the given values. Default 1e-9,
    /// as `lsq`'s `rank_tol`, so that `none` and `lsq` agree on what the
    /// same data determine.
    pub rank_tol: f64,
    /// The fit test, as `lsq`'s `p_min`.
    pub p_min: f64,
}

impl Settings for NoneSettings {
    const TABLE: &'static [SettingSpec] = NONE;

    fn from_values(v: &[f64]) -> Self {
        build!(NoneSettings, NONE, v, [rank_tol, p_min])
    }
}

/// A solver with every setting resolved (declared value or default).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum SolverSpec {
    Lsq(LsqSettings),
    Kalman(KalmanSettings),
    Qp(QpSettings),
    Ekf(EkfSettings),
    None(NoneSettings),
}

impl SolverSpec {
    pub fn kind(&self) -> SolverKind {
        match self {
            SolverSpec::Lsq(_) => SolverKind::Lsq,
            SolverSpec::Kalman(_) => SolverKind::Kalman,
            SolverSpec::Qp(_) => SolverKind::Qp,
            SolverSpec::Ekf(_) => SolverKind::Ekf,
            SolverSpec::None(_) => SolverKind::None,
        }
    }

    /// The solver of `kind` from one value per row of `kind.settings()`.
    pub fn from_values(kind: SolverKind, values: &[f64]) -> SolverSpec {
        match kind {
            SolverKind::Lsq => SolverSpec::Lsq(LsqSettings::from_values(values)),
            SolverKind::Kalman => SolverSpec::Kalman(KalmanSettings::from_values(values)),
            SolverKind::Qp => SolverSpec::Qp(QpSettings::from_values(values)),
            SolverKind::Ekf => SolverSpec::Ekf(EkfSettings::from_values(values)),
            SolverKind::None => SolverSpec::None(NoneSettings::from_values(values)),
        }
    }

    pub fn defaults(kind: SolverKind) -> SolverSpec {
        SolverSpec::from_values(kind, &defaults(kind.settings()))
    }

    /// The rank threshold of the solver.
    pub fn rank_tol(&self) -> f64 {
        match self {
            SolverSpec::Lsq(s) => s.rank_tol,
            SolverSpec::Kalman(s) => s.rank_tol,
            SolverSpec::Qp(s) => s.rank_tol,
            SolverSpec::Ekf(s) => s.rank_tol,
            SolverSpec::None(s) => s.rank_tol,
        }
    }

    /// The probability below which the fit test rejects a fit.
    pub fn p_min(&self) -> f64 {
        match self {
            SolverSpec::Lsq(s) => s.p_min,
            SolverSpec::Kalman(s) => s.p_min,
            SolverSpec::Qp(s) => s.p_min,
            SolverSpec::Ekf(s) => s.p_min,
            SolverSpec::None(s) => s.p_min,
        }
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

/// Settings of the still-period detector (documented in docs/recordings.md).
/// The defaults are imu_tk's (`MultiPosCalibration`, `staticIntervalsDetector`),
/// so that a model written after imu_tk needs to state only what differs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectSettings {
    /// Length of the initial still period whose variance is the reference,
    /// in s. Default 30 s, imu_tk's `init_interval_duration`.
    pub init: f64,
    /// Samples in the variance window (odd, so that it is centred on its
    /// sample). Default 101, imu_tk's detector window.
    pub window: usize,
    /// Multiples of the reference variance tried as thresholds. Default
    /// 2, 3, ..., 10 ([`DETECT_THRESHOLDS`]), the multipliers imu_tk tries;
    /// a vector, so not a row of [`DETECT`].
    pub thresholds: Vec<f64>,
    /// Fewest intervals a threshold must give for its fit to count.
    /// Default 12, imu_tk's `min_num_intervals`: fewer positions leave a
    /// 9-parameter accelerometer model weakly determined.
    pub min_intervals: usize,
}

impl Settings for DetectSettings {
    const TABLE: &'static [SettingSpec] = DETECT;

    /// The thresholds are their default; the checker sets declared ones.
    fn from_values(v: &[f64]) -> Self {
        build!(DetectSettings, DETECT, v, [init, window, min_intervals]; thresholds: DETECT_THRESHOLDS.to_vec())
    }
}

#[cfg(test)]
mod tests {
    //! The settings check: every settings struct and its table name the
    //! same settings, one to one, and the table's values reach the fields
    //! of their own names. The fields are read back through serde, not
    //! through `from_values`, so the check is independent of the builder.

    use super::*;
    use serde_json::{Map, Value};

    /// The fields of `x` by name, as serde writes the struct.
    fn fields<T: Serialize>(x: &T) -> Map<String, Value> {
        match serde_json::to_value(x).expect("settings serialize") {
            Value::Object(m) => m,
            v => panic!("settings serialize as an object, not {v}"),
        }
    }

    fn sorted<'a>(names: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
        let mut v: Vec<&str> = names.collect();
        v.sort_unstable();
        v
    }

    /// Checks `T` against its table; `extra` are the fields that are not
    /// numbers of the table (the detector's vector of thresholds).
    fn check<T: Settings + Serialize>(what: &str, extra: &[&str]) {
        let table = T::TABLE;
        let d = fields(&T::defaults());
        assert_eq!(
            sorted(d.keys().map(String::as_str).filter(|k| !extra.contains(k))),
            sorted(table.iter().map(|s| s.name)),
            "{what}: the struct's fields and the table's rows differ"
        );
        assert_eq!(d.len(), table.len() + extra.len(), "{what}: a declared extra field is missing");
        for s in table {
            let v = &d[s.name];
            assert_eq!(v.as_f64(), Some(s.default), "{what}.{}: the default does not round-trip", s.name);
            assert_eq!(v.is_u64(), s.integer, "{what}.{}: whole-number rows, and only they, are usize fields", s.name);
        }
        // Defaults may coincide (`qp`'s `tol_step` and `qp_tol` are both
        // 1e-10), so move one value at a time to a bound of its range and
        // see it arrive in its own field and nowhere else.
        for (i, s) in table.iter().enumerate() {
            let mut values = defaults(table);
            values[i] = if s.max != s.default { s.max } else { s.min };
            assert_ne!(values[i], s.default, "{what}.{}: a range of one value", s.name);
            let f = fields(&T::from_values(&values));
            for (t, want) in table.iter().zip(&values) {
                assert_eq!(f[t.name].as_f64(), Some(*want), "{what}.{} after setting `{}`", t.name, s.name);
            }
        }
    }

    #[test]
    fn every_settings_struct_matches_its_table() {
        for (name, kind) in SolverKind::ALL {
            assert_eq!(SolverKind::lookup(name), Some(kind));
            assert_eq!(kind.name(), name);
            let spec = SolverSpec::defaults(kind);
            assert_eq!(spec.kind(), kind, "{name}: defaults build another solver");
            // The kind's table is the table of the struct its variant holds.
            let table = match spec {
                SolverSpec::Lsq(_) => {
                    check::<LsqSettings>(name, &[]);
                    LsqSettings::TABLE
                }
                SolverSpec::Kalman(_) => {
                    check::<KalmanSettings>(name, &[]);
                    KalmanSettings::TABLE
                }
                SolverSpec::Qp(_) => {
                    check::<QpSettings>(name, &[]);
                    QpSettings::TABLE
                }
                SolverSpec::Ekf(_) => {
                    check::<EkfSettings>(name, &[]);
                    EkfSettings::TABLE
                }
                SolverSpec::None(_) => {
                    check::<NoneSettings>(name, &[]);
                    NoneSettings::TABLE
                }
            };
            assert_eq!(sorted(kind.settings().iter().map(|s| s.name)), sorted(table.iter().map(|s| s.name)));
            let mut f = fields(&spec);
            assert_eq!(f.remove("kind"), Some(Value::from(name)));
            assert_eq!(sorted(f.keys().map(String::as_str)), sorted(table.iter().map(|s| s.name)));
        }
        check::<DetectSettings>("detect", &["thresholds"]);
        assert_eq!(DetectSettings::defaults().thresholds, DETECT_THRESHOLDS);
    }

    #[test]
    fn defaults_are_valid_and_ranges_ordered() {
        let tables = SolverKind::ALL.iter().map(|(n, k)| (*n, k.settings())).chain([("detect", DETECT)]);
        for (what, table) in tables {
            for s in table {
                assert!(s.min <= s.max, "{what}.{}: empty range", s.name);
                assert_eq!(s.validate(s.default), Ok(()), "{what}.{}", s.name);
            }
        }
    }

    #[test]
    fn validation_names_the_range_and_refuses_fractions() {
        let max_iter = &LSQ[position(LSQ, "max_iter")];
        assert_eq!(max_iter.validate(0.0), Err("`max_iter` must be between 1 and 1e6".into()));
        assert_eq!(max_iter.validate(f64::NAN), Err("`max_iter` must be between 1 and 1e6".into()));
        assert_eq!(max_iter.validate(2.5), Err("`max_iter` must be a whole number".into()));
    }
}
