//! The checked intermediate representation of expressions.
//!
//! Checking resolves every name of an [`ast::Expr`](crate::lang::syntax::ast::Expr)
//! and produces an [`Expr`]: constants folded to SI values, references to
//! parameters, controls, measured channels, the time variable and `let`
//! bindings by index. [`interp`] gives these expressions their meaning once,
//! generically over an [`interp::Emit`] target: direct `f64` evaluation (used
//! for constants) and tape building (used for everything else).

pub mod interp;
pub mod value;

pub use value::Val;

/// Index of a parameter scalar ("slot") in the model's flat parameter list.
pub type Slot = usize;

/// Something a tape reads from outside.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Input {
    /// A parameter scalar.
    Param(Slot),
    /// A control variable (a schedule column or a stage-defined control).
    Control(usize),
    /// One component of a measured channel (data).
    Channel(usize, usize),
    /// The time variable of a time-series stage, in seconds.
    Time,
    /// An earlier stage's estimate of a parameter scalar.
    Estimate(usize, Slot),
    /// The standard deviation of a stage's current estimate of a slot.
    Sigma(Slot),
    /// One component of an aggregate of recorded samples.
    Aggregate(usize, usize),
}

/// Scalar unary operations (element-wise on vectors and matrices).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Op1 {
    Neg,
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sqrt,
    Exp,
    Ln,
    Abs,
    Recip,
    Powi(i32),
    Powf(f64),
    Not,
}

/// Scalar binary operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Op2 {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
    Atan2,
    Min,
    Max,
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
    Ne,
    And,
    Or,
}

/// Built-in functions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Builtin {
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Atan2,
    Sqrt,
    Exp,
    Ln,
    Abs,
    Min,
    Max,
    Norm,
    Dot,
    Cross,
    Inv,
    Det,
    Transpose,
    Rx,
    Ry,
    Rz,
    Rot,
    Eye,
    Diag,
    Skew,
    Sum,
    /// `vec(M)`: the elements of a matrix, row by row.
    Flatten,
    /// `mat(v, r)`: a vector as a matrix of `r` rows, row by row.
    Reshape,
    Sigma,
    /// `der(c)`: the time derivative of a control, resolved during checking
    /// to the control's rate.
    Der,
}

impl Builtin {
    /// The builtins and their names, for name resolution and hints.
    pub const ALL: &'static [(&'static str, Builtin)] = &[
        ("sin", Builtin::Sin),
        ("cos", Builtin::Cos),
        ("tan", Builtin::Tan),
        ("asin", Builtin::Asin),
        ("acos", Builtin::Acos),
        ("atan", Builtin::Atan),
        ("atan2", Builtin::Atan2),
        ("sqrt", Builtin::Sqrt),
        ("exp", Builtin::Exp),
        ("ln", Builtin::Ln),
        ("abs", Builtin::Abs),
        ("min", Builtin::Min),
        ("max", Builtin::Max),
        ("norm", Builtin::Norm),
        ("dot", Builtin::Dot),
        ("cross", Builtin::Cross),
        ("inv", Builtin::Inv),
        ("det", Builtin::Det),
        ("transpose", Builtin::Transpose),
        ("rx", Builtin::Rx),
        ("ry", Builtin::Ry),
        ("rz", Builtin::Rz),
        ("rot", Builtin::Rot),
        ("eye", Builtin::Eye),
        ("diag", Builtin::Diag),
        ("skew", Builtin::Skew),
        ("sum", Builtin::Sum),
        ("vec", Builtin::Flatten),
        ("mat", Builtin::Reshape),
        ("sigma", Builtin::Sigma),
        ("der", Builtin::Der),
    ];

    pub fn lookup(name: &str) -> Option<Builtin> {
        Builtin::ALL.iter().find(|(n, _)| *n == name).map(|(_, b)| *b)
    }

    pub fn name(self) -> &'static str {
        Builtin::ALL.iter().find(|(_, b)| *b == self).map(|(n, _)| *n).unwrap_or("?")
    }

    /// Number of arguments.
    pub fn arity(self) -> usize {
        match self {
            Builtin::Atan2
            | Builtin::Min
            | Builtin::Max
            | Builtin::Dot
            | Builtin::Cross
            | Builtin::Rot
            | Builtin::Reshape => 2,
            _ => 1,
        }
    }

    /// The scalar operation of an element-wise builtin.
    pub fn elementwise(self) -> Option<Op1> {
        Some(match self {
            Builtin::Sin => Op1::Sin,
            Builtin::Cos => Op1::Cos,
            Builtin::Tan => Op1::Tan,
            Builtin::Asin => Op1::Asin,
            Builtin::Acos => Op1::Acos,
            Builtin::Atan => Op1::Atan,
            Builtin::Sqrt => Op1::Sqrt,
            Builtin::Exp => Op1::Exp,
            Builtin::Ln => Op1::Ln,
            Builtin::Abs => Op1::Abs,
            _ => return None,
        })
    }
}

/// Binary operators after checking. `Mul` is the shape-directed product
/// (scalar scaling, matrix-vector, matrix-matrix).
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
    Cmp(Op2),
    And,
    Or,
}

/// A checked expression.
#[derive(Debug, Clone, PartialEq)]
pub enum Expr {
    /// A constant, in SI.
    Lit(Val<f64>),
    /// A whole parameter group: `len` slots from `first` (a scalar if `scalar`).
    Params {
        first: Slot,
        len: usize,
        scalar: bool,
    },
    Input(Input),
    /// A measured channel as a whole (vector, or scalar if `scalar`).
    Channel {
        id: usize,
        len: usize,
        scalar: bool,
    },
    /// An aggregate of recorded samples as a whole (see
    /// [`crate::lang::model::Aggregate`]).
    Aggregate {
        id: usize,
        len: usize,
        scalar: bool,
        /// The number of rows, when the aggregate is a matrix (`rotation`).
        rows: Option<usize>,
    },
    /// An earlier stage's estimate of a whole group.
    Estimates {
        stage: usize,
        first: Slot,
        len: usize,
        scalar: bool,
    },
    /// A model- or stage-level `let` binding.
    Let(usize),
    /// An argument of the enclosing function.
    Arg(usize),
    /// A `let` inside the enclosing function's body.
    FnLet(usize),
    /// `[a, b, c]`: scalars make a vector, vectors make the rows of a matrix.
    Vector(Vec<Expr>),
    Neg(Box<Expr>),
    Not(Box<Expr>),
    Binary(BinOp, Box<Expr>, Box<Expr>),
    Builtin(Builtin, Vec<Expr>),
    Call(usize, Vec<Expr>),
    /// 0-based constant indices.
    Index(Box<Expr>, Vec<usize>),
    Transpose(Box<Expr>),
}

/// A user function with its body resolved against its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct FnDef {
    pub name: String,
    pub arity: usize,
    pub lets: Vec<Expr>,
    pub body: Expr,
}

/// The definitions an expression may refer to.
#[derive(Debug, Clone, Copy)]
pub struct Env<'a> {
    pub lets: &'a [Expr],
    pub fns: &'a [FnDef],
}

impl Expr {
    /// Calls `f` on every input the expression reads (through lets and
    /// function bodies as well).
    pub fn visit_inputs(&self, env: Env, f: &mut dyn FnMut(Input)) {
        let mut seen_lets = vec![false; env.lets.len()];
        self.visit(env, &mut seen_lets, &mut |e| match e {
            Expr::Input(i) => f(*i),
            Expr::Params { first, len, .. } => (0..*len).for_each(|k| f(Input::Param(first + k))),
            Expr::Channel { id, len, .. } => (0..*len).for_each(|k| f(Input::Channel(*id, k))),
            Expr::Aggregate { id, len, .. } => (0..*len).for_each(|k| f(Input::Aggregate(*id, k))),
            Expr::Estimates { stage, first, len, .. } => (0..*len).for_each(|k| f(Input::Estimate(*stage, first + k))),
            _ => {}
        });
    }

    fn visit(&self, env: Env, seen: &mut Vec<bool>, f: &mut dyn FnMut(&Expr)) {
        f(self);
        match self {
            Expr::Let(i) => {
                if let Some(false) = seen.get(*i).copied() {
                    seen[*i] = true;
                    if let Some(d) = env.lets.get(*i) {
                        d.visit(env, seen, f);
                    }
                }
            }
            Expr::Vector(es) | Expr::Builtin(_, es) => es.iter().for_each(|e| e.visit(env, seen, f)),
            Expr::Call(fi, args) => {
                args.iter().for_each(|e| e.visit(env, seen, f));
                if let Some(def) = env.fns.get(*fi) {
                    def.lets.iter().for_each(|e| e.visit(env, seen, f));
                    def.body.visit(env, seen, f);
                }
            }
            Expr::Neg(e) | Expr::Not(e) | Expr::Index(e, _) | Expr::Transpose(e) => e.visit(env, seen, f),
            Expr::Binary(_, a, b) => {
                a.visit(env, seen, f);
                b.visit(env, seen, f);
            }
            _ => {}
        }
    }
}

impl Expr {
    /// A copy with every input `i` for which `f(i)` is `Some` replaced.
    pub fn substitute(&self, f: &dyn Fn(Input) -> Option<Expr>) -> Expr {
        let sub = |e: &Expr| e.substitute(f);
        match self {
            Expr::Input(i) => f(*i).unwrap_or_else(|| self.clone()),
            Expr::Vector(es) => Expr::Vector(es.iter().map(sub).collect()),
            Expr::Builtin(b, es) => Expr::Builtin(*b, es.iter().map(sub).collect()),
            Expr::Call(fi, es) => Expr::Call(*fi, es.iter().map(sub).collect()),
            Expr::Neg(e) => Expr::Neg(Box::new(sub(e))),
            Expr::Not(e) => Expr::Not(Box::new(sub(e))),
            Expr::Index(e, ix) => Expr::Index(Box::new(sub(e)), ix.clone()),
            Expr::Transpose(e) => Expr::Transpose(Box::new(sub(e))),
            Expr::Binary(op, a, b) => Expr::Binary(*op, Box::new(sub(a)), Box::new(sub(b))),
            _ => self.clone(),
        }
    }
}

/// An environment whose lets and function bodies have inputs substituted
/// (a stage's control definitions inlined, for example).
#[derive(Debug, Clone)]
pub struct OwnedEnv {
    pub lets: Vec<Expr>,
    pub fns: Vec<FnDef>,
}

impl OwnedEnv {
    pub fn substituted(env: Env, f: &dyn Fn(Input) -> Option<Expr>) -> OwnedEnv {
        OwnedEnv {
            lets: env.lets.iter().map(|e| e.substitute(f)).collect(),
            fns: env
                .fns
                .iter()
                .map(|d| FnDef {
                    name: d.name.clone(),
                    arity: d.arity,
                    lets: d.lets.iter().map(|e| e.substitute(f)).collect(),
                    body: d.body.substitute(f),
                })
                .collect(),
        }
    }

    pub fn env(&self) -> Env<'_> {
        Env { lets: &self.lets, fns: &self.fns }
    }
}
