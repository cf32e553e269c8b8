//! The spanned syntax tree of a `.cal` file: exactly what was written,
//! nothing resolved. Checking turns it into [`crate::lang::model`].

use crate::base::source::Span;
use crate::base::units::{self, Dim, Unit};

#[derive(Debug, Clone, PartialEq)]
pub struct Ident {
    pub name: String,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct File {
    pub items: Vec<Item>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    Model { name: String, span: Span },
    Import { path: String, span: Span },
    Const(ConstDecl),
    Let(LetDecl),
    Param(ParamDecl),
    Control(ControlDecl),
    Measure(MeasureDecl),
    Fn(FnDecl),
    Schedule(ScheduleDecl),
    Stage(StageDecl),
    Simulate(SimulateDecl),
    Recording(RecordingDecl),
    Intervals(IntervalsDecl),
    Correct(CorrectDecl),
    Export(ExportDecl),
}

impl Item {
    /// The name the item declares, if any (used for name collection).
    pub fn declared_names(&self) -> Vec<&Ident> {
        match self {
            Item::Const(c) => vec![&c.name],
            Item::Let(l) => vec![&l.name],
            Item::Param(p) => vec![&p.name],
            Item::Control(c) => c.names.iter().collect(),
            Item::Measure(m) => vec![&m.name],
            Item::Fn(f) => vec![&f.name],
            Item::Schedule(s) => vec![&s.name],
            Item::Stage(s) => vec![&s.name],
            Item::Recording(r) => vec![&r.name],
            Item::Intervals(i) => vec![&i.name],
            Item::Correct(c) => vec![&c.name],
            Item::Model { .. } | Item::Import { .. } | Item::Simulate(_) | Item::Export(_) => vec![],
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct ConstDecl {
    pub name: Ident,
    pub value: Expr,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LetDecl {
    pub name: Ident,
    pub value: Expr,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Labels {
    List(Vec<Ident>),
    /// `[1..5]`: integer labels, inclusive.
    Range {
        start: i64,
        end: i64,
        span: Span,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct ParamDecl {
    pub name: Ident,
    pub labels: Option<Labels>,
    pub init: Expr,
    pub show: Option<UnitExpr>,
    pub prior: Option<Expr>,
    pub bounds: Option<(Expr, Expr, Span)>,
    pub fixed: Option<Span>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ControlDecl {
    pub names: Vec<Ident>,
    pub unit: UnitExpr,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MeasureDecl {
    pub name: Ident,
    pub labels: Option<Labels>,
    pub unit: UnitExpr,
    /// Unit to show errors of this channel in (default: `unit`).
    pub show: Option<UnitExpr>,
    /// The forward model; `None` for a channel known only from recorded
    /// data.
    pub value: Option<Expr>,
    /// `noise SIGMA at RATE`: white noise, standard deviation of one sample
    /// taken at RATE.
    pub noise: Option<(Expr, Expr)>,
    pub span: Span,
}

/// `recording NAME "PATH" { ... }`: a file of samples and how to read it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingDecl {
    pub name: Ident,
    /// The file, or empty for a simulated recording (`on`).
    pub path: String,
    pub path_span: Span,
    /// `on SCHEDULE`: simulated, visiting the schedule's positions.
    pub on: Option<Ident>,
    /// `move TIME`: the time each move between two positions takes.
    pub move_time: Option<Expr>,
    /// Lines to skip before the header or the first sample.
    pub skip: Option<(i64, Span)>,
    /// Column names for a file without a header line.
    pub columns: Option<(Vec<Ident>, Span)>,
    pub rate: Option<Expr>,
    /// `time COLUMN UNIT`: the column holding each sample's time.
    pub time: Option<(Ident, UnitExpr)>,
    /// The column naming each sample's interval.
    pub label: Option<Ident>,
    /// `data CHANNEL = col, col, ...`
    pub data: Vec<(Ident, Vec<Ident>, Span)>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum IntervalSource {
    /// `by label [only a, b]`: one interval per run of samples with the
    /// same label, optionally only those labels.
    Labels(Vec<Ident>, Span),
    /// `from "FILE"`: start and end sample indices.
    File(String, Span),
    /// `detect CHANNEL { settings }`: still periods found in the data.
    Detect { channel: Ident, settings: Vec<Setting>, span: Span },
}

/// `intervals NAME in RECORDING SOURCE [for SCHEDULE]`.
#[derive(Debug, Clone, PartialEq)]
pub struct IntervalsDecl {
    pub name: Ident,
    pub recording: Ident,
    pub source: IntervalSource,
    pub schedule: Option<Ident>,
    pub span: Span,
}

/// `correct NAME[labels] : UNIT = EXPR`.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectDecl {
    pub name: Ident,
    pub labels: Option<Labels>,
    pub unit: UnitExpr,
    pub value: Expr,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ExportValue {
    Text(String),
    Null,
    /// A value, optionally expressed in a unit.
    Expr(Expr, Option<UnitExpr>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct ExportItem {
    pub key: String,
    pub value: ExportValue,
    pub span: Span,
}

/// `export FORMAT { "key" = value ... }`.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportDecl {
    pub format: Ident,
    pub items: Vec<ExportItem>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct FnDecl {
    pub name: Ident,
    pub params: Vec<Ident>,
    pub lets: Vec<LetDecl>,
    pub body: Expr,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ScheduleDecl {
    pub name: Ident,
    pub columns: Vec<Ident>,
    pub unit: Option<Expr>,
    pub dwell: Option<Expr>,
    pub items: Vec<SchedItem>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum SchedItem {
    Row(Row),
    For(Generator),
}

#[derive(Debug, Clone, PartialEq)]
pub enum RowLabel {
    Int(i64),
    Name(String),
    /// A string; may contain `{var}` interpolations of loop variables.
    Text(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub label: RowLabel,
    pub label_span: Span,
    pub cells: Vec<Cell>,
    pub dwell: Option<Expr>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Cell {
    /// `.`: the previous row's value.
    Keep(Span),
    Value(Expr),
}

impl Cell {
    pub fn span(&self) -> Span {
        match self {
            Cell::Keep(s) => *s,
            Cell::Value(e) => e.span,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Generator {
    pub vars: Vec<(Ident, Vec<i64>, Span)>,
    pub items: Vec<SchedItem>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum StageSource {
    /// `on NAME [dwell T] [take N | pairs]`: a schedule or an interval set.
    Schedule {
        name: Ident,
        dwell: Option<Expr>,
        take: Option<(i64, Span)>,
        /// `pairs`: one row per pair of consecutive intervals.
        pairs: Option<Span>,
    },
    Time {
        var: Ident,
        start: Expr,
        end: Expr,
        step: Expr,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct StageDecl {
    pub name: Ident,
    pub source: Option<StageSource>,
    pub from: Vec<Ident>,
    pub items: Vec<StageItem>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ParamRef {
    pub name: Ident,
    /// `theta0[2, 3]`: the listed elements; empty means the whole group.
    pub labels: Vec<Ident>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    pub name: Ident,
    pub value: Expr,
}

#[derive(Debug, Clone, PartialEq)]
pub enum StageItem {
    Control(Vec<(Ident, Expr)>, Span),
    Let(LetDecl),
    Param(Box<ParamDecl>),
    Observe {
        name: Option<Ident>,
        lhs: Expr,
        rhs: Option<Expr>,
        sigma: Option<Expr>,
        /// `sigma auto` (then `sigma` is `None`).
        sigma_auto: Option<Span>,
        span: Span,
    },
    Estimate(Vec<ParamRef>, Span),
    Fix(Vec<(ParamRef, Option<Expr>)>, Span),
    Gauge {
        kind: Ident,
        params: Vec<ParamRef>,
        span: Span,
    },
    Solve {
        solver: Ident,
        settings: Vec<Setting>,
        span: Span,
    },
    Repeat {
        max: u64,
        max_span: Span,
        until: Expr,
        adjust: Vec<(Ident, Expr)>,
        span: Span,
    },
    Constraint(Expr, Span),
    /// `prior from S, T [for p, q]`: earlier stages' estimates and
    /// covariance as a prior, for the listed parameters (all shared ones if
    /// none are listed).
    PriorFrom {
        stages: Vec<Ident>,
        params: Vec<ParamRef>,
        span: Span,
    },
    /// `consider p, q prior S`: held parameters whose uncertainty is
    /// carried, each with an optional declared standard deviation.
    Consider(Vec<(ParamRef, Option<Expr>)>, Span),
    Simulate(SimulateDecl),
    /// `state v[x, y] = INIT prior S noise Q`: a state of a time-series
    /// stage (a stage-local group whose value evolves), with its process
    /// noise.
    State(Box<ParamDecl>, Option<Expr>),
    /// `d/dt v = EXPR` or `next v = EXPR`: how a state evolves.
    Dynamics {
        kind: DynamicsKind,
        target: Ident,
        value: Expr,
        span: Span,
    },
    /// `set p = EXPR`: a closed-form estimate.
    Set {
        target: ParamRef,
        value: Expr,
        span: Span,
    },
}

/// The form of a state's equation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DynamicsKind {
    /// `d/dt x = f`: the rate, integrated over each step.
    Continuous,
    /// `next x = f`: the value one step later.
    Discrete,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SimulateDecl {
    pub items: Vec<SimItem>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum SimItem {
    Truth(ParamRef, Expr),
    Noise {
        channel: Ident,
        sigma: Expr,
        rate: Expr,
        span: Span,
    },
    Seed(u64, Span),
    Samples(Ident),
    /// `stream S`: simulate with stage S's noise stream (the same data).
    Stream(Ident),
    /// `equivalent CH in S`: the run summary's equivalent errors are the
    /// largest changes they make in channel CH over stage S's rows.
    Equivalent {
        channel: Ident,
        stage: Ident,
        span: Span,
    },
}

// ------------------------------------------------------------ expressions

#[derive(Debug, Clone, PartialEq)]
pub struct Expr {
    pub kind: ExprKind,
    pub span: Span,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
    ElemMul,
    ElemDiv,
    Pow,
    ElemPow,
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
    Ne,
    And,
    Or,
}

impl BinOp {
    pub fn symbol(self) -> &'static str {
        match self {
            BinOp::Add => "+",
            BinOp::Sub => "-",
            BinOp::Mul => "*",
            BinOp::Div => "/",
            BinOp::ElemMul => ".*",
            BinOp::ElemDiv => "./",
            BinOp::Pow => "^",
            BinOp::ElemPow => ".^",
            BinOp::Lt => "<",
            BinOp::Le => "<=",
            BinOp::Gt => ">",
            BinOp::Ge => ">=",
            BinOp::Eq => "==",
            BinOp::Ne => "!=",
            BinOp::And => "and",
            BinOp::Or => "or",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnOp {
    Neg,
    Not,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ExprKind {
    Number {
        value: f64,
        unit: Option<UnitExpr>,
    },
    /// A name, or `stage.name` for an earlier stage's estimate.
    Name {
        qualifier: Option<Ident>,
        name: Ident,
    },
    Vector {
        elems: Vec<Expr>,
        unit: Option<UnitExpr>,
    },
    Unary {
        op: UnOp,
        expr: Box<Expr>,
    },
    Binary {
        op: BinOp,
        op_span: Span,
        lhs: Box<Expr>,
        rhs: Box<Expr>,
    },
    Call {
        func: Box<Expr>,
        args: Vec<Expr>,
    },
    /// `mean(EXPR in a, b)`: a function of the samples of intervals.
    Aggregate {
        func: Box<Expr>,
        args: Vec<Expr>,
        over: Vec<Ident>,
    },
    Index {
        base: Box<Expr>,
        indices: Vec<Expr>,
    },
    Transpose(Box<Expr>),
    Paren(Box<Expr>),
}

/// A unit as written: `m/s^2`, `ug/sqrt(Hz)`.
#[derive(Debug, Clone, PartialEq)]
pub struct UnitExpr {
    pub terms: Vec<UnitTerm>,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub struct UnitTerm {
    /// True for a term after `/`.
    pub divide: bool,
    pub base: UnitBase,
    pub power: f64,
    pub span: Span,
}

#[derive(Debug, Clone, PartialEq)]
pub enum UnitBase {
    Name(String),
    Sqrt(Box<UnitExpr>),
}

impl UnitExpr {
    /// Resolves a unit expression. Errors name the offending term.
    pub fn resolve(&self) -> Result<Unit, (Span, String)> {
        let u = self;
        let mut scale = 1.0;
        let mut dim = Dim::NONE;
        for t in &u.terms {
            let (s, d) = match &t.base {
                UnitBase::Name(n) => units::lookup(n).ok_or((t.span, format!("unknown unit `{n}`")))?,
                UnitBase::Sqrt(inner) => {
                    let r = inner.resolve()?;
                    let d = r.dim.pow(0.5).ok_or((t.span, format!("cannot take the square root of `{}`", r.dim)))?;
                    (r.scale.sqrt(), d)
                }
            };
            let too_large = || (t.span, format!("a unit exponent beyond {}", units::MAX_EXPONENT));
            let d = d.pow(t.power).ok_or_else(|| {
                let big = d.0.iter().any(|e| (*e as f64 * t.power).abs() > 2.0 * units::MAX_EXPONENT as f64);
                if big { too_large() } else { (t.span, "unit exponents must be multiples of 1/2".to_string()) }
            })?;
            let s = s.powf(t.power);
            if t.divide {
                scale /= s;
                dim = dim.per(d);
            } else {
                scale *= s;
                dim = dim.times(d);
            }
            if !dim.in_range() {
                return Err(too_large());
            }
            if !(scale.is_finite() && scale > 0.0) {
                return Err((
                    t.span,
                    "the unit's size overflows (its factor to SI is not a finite number)".to_string(),
                ));
            }
        }
        Ok(Unit { text: u.text(), scale, dim })
    }

    /// The unit as the user wrote it, normalised spacing (`1` when
    /// dimensionless).
    pub fn text(&self) -> String {
        if self.terms.is_empty() {
            return "1".into();
        }
        let mut s = String::new();
        for (i, t) in self.terms.iter().enumerate() {
            if i > 0 {
                s.push(if t.divide { '/' } else { '*' });
            }
            match &t.base {
                UnitBase::Name(n) => s.push_str(n),
                UnitBase::Sqrt(u) => {
                    s.push_str("sqrt(");
                    s.push_str(&u.text());
                    s.push(')');
                }
            }
            if t.power != 1.0 {
                s.push('^');
                s.push_str(&crate::base::units::fmt_power(t.power));
            }
        }
        s
    }
}
