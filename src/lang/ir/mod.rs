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

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

/// The largest size of one expression after inlining (language.md section
/// 19): `let`s, calls and stage controls expanded, each `let`, each stage
/// control and each call with the same arguments counted once (the
/// expression as a DAG, never as a tree), a vector or matrix counted as its
/// number of elements. A tape of this size is about 16 MB; the reference
/// model's largest expression is under 1,000.
pub const MAX_EXPR_SIZE: u64 = 1_000_000;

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
    /// A subexpression with several uses: a stage control's definition
    /// inlined wherever the control is read. It reads no function argument
    /// nor a function's `let`, so it has one value per evaluation: it is
    /// evaluated, visited and substituted once however many times it is
    /// used, and substituted expressions stay DAGs instead of trees.
    Shared(Arc<Expr>),
}

/// `e` as a [`Expr::Shared`] node (itself if it is one already).
pub fn shared(e: Expr) -> Expr {
    match e {
        Expr::Shared(_) => e,
        e => Expr::Shared(Arc::new(e)),
    }
}

/// The identity of a shared node, for memo tables.
pub(crate) fn shared_key(a: &Arc<Expr>) -> usize {
    Arc::as_ptr(a) as usize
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
    /// function bodies as well). Each let, function body and shared node is
    /// walked once, so the cost is the size of the expression as written,
    /// not after inlining. An input may be reported more than once.
    pub fn visit_inputs(&self, env: Env, f: &mut dyn FnMut(Input)) {
        let mut seen =
            Seen { lets: vec![false; env.lets.len()], fns: vec![false; env.fns.len()], shared: HashSet::new() };
        self.visit(env, &mut seen, &mut |e| match e {
            Expr::Input(i) => f(*i),
            Expr::Params { first, len, .. } => (0..*len).for_each(|k| f(Input::Param(first + k))),
            Expr::Channel { id, len, .. } => (0..*len).for_each(|k| f(Input::Channel(*id, k))),
            Expr::Aggregate { id, len, .. } => (0..*len).for_each(|k| f(Input::Aggregate(*id, k))),
            Expr::Estimates { stage, first, len, .. } => (0..*len).for_each(|k| f(Input::Estimate(*stage, first + k))),
            _ => {}
        });
    }

    fn visit(&self, env: Env, seen: &mut Seen, f: &mut dyn FnMut(&Expr)) {
        f(self);
        match self {
            Expr::Let(i) => {
                if let Some(false) = seen.lets.get(*i).copied() {
                    seen.lets[*i] = true;
                    if let Some(d) = env.lets.get(*i) {
                        d.visit(env, seen, f);
                    }
                }
            }
            Expr::Vector(es) | Expr::Builtin(_, es) => es.iter().for_each(|e| e.visit(env, seen, f)),
            Expr::Call(fi, args) => {
                args.iter().for_each(|e| e.visit(env, seen, f));
                if let Some(false) = seen.fns.get(*fi).copied() {
                    seen.fns[*fi] = true;
                    if let Some(def) = env.fns.get(*fi) {
                        def.lets.iter().for_each(|e| e.visit(env, seen, f));
                        def.body.visit(env, seen, f);
                    }
                }
            }
            Expr::Neg(e) | Expr::Not(e) | Expr::Index(e, _) | Expr::Transpose(e) => e.visit(env, seen, f),
            Expr::Binary(_, a, b) => {
                a.visit(env, seen, f);
                b.visit(env, seen, f);
            }
            Expr::Shared(a) if seen.shared.insert(shared_key(a)) => a.visit(env, seen, f),
            _ => {}
        }
    }
}

impl Expr {
    /// Whether the expression can be larger evaluated than written down:
    /// anything but a literal or a reference to inputs.
    pub fn may_grow(&self) -> bool {
        !matches!(
            self,
            Expr::Lit(_)
                | Expr::Params { .. }
                | Expr::Input(_)
                | Expr::Channel { .. }
                | Expr::Aggregate { .. }
                | Expr::Estimates { .. }
        )
    }
}

struct Seen {
    lets: Vec<bool>,
    fns: Vec<bool>,
    shared: HashSet<usize>,
}

impl Expr {
    /// A copy with every input `i` for which `f(i)` is `Some` replaced.
    /// Shared nodes stay shared: each is substituted once.
    pub fn substitute(&self, f: &dyn Fn(Input) -> Option<Expr>) -> Expr {
        Substitution::new(f).apply(self)
    }
}

/// Replaces inputs in several expressions with one memo, so that a shared
/// node used by all of them is substituted once and stays shared.
pub struct Substitution<'f> {
    f: &'f dyn Fn(Input) -> Option<Expr>,
    /// Substituted shared nodes by the identity of the original; the
    /// originals are kept alive so that their addresses stay unique.
    memo: HashMap<usize, (Arc<Expr>, Expr)>,
}

impl<'f> Substitution<'f> {
    pub fn new(f: &'f dyn Fn(Input) -> Option<Expr>) -> Self {
        Substitution { f, memo: HashMap::new() }
    }

    pub fn apply(&mut self, e: &Expr) -> Expr {
        match e {
            Expr::Input(i) => (self.f)(*i).unwrap_or_else(|| e.clone()),
            Expr::Vector(es) => Expr::Vector(es.iter().map(|x| self.apply(x)).collect()),
            Expr::Builtin(b, es) => Expr::Builtin(*b, es.iter().map(|x| self.apply(x)).collect()),
            Expr::Call(fi, es) => Expr::Call(*fi, es.iter().map(|x| self.apply(x)).collect()),
            Expr::Neg(x) => Expr::Neg(Box::new(self.apply(x))),
            Expr::Not(x) => Expr::Not(Box::new(self.apply(x))),
            Expr::Index(x, ix) => Expr::Index(Box::new(self.apply(x)), ix.clone()),
            Expr::Transpose(x) => Expr::Transpose(Box::new(self.apply(x))),
            Expr::Binary(op, a, b) => Expr::Binary(*op, Box::new(self.apply(a)), Box::new(self.apply(b))),
            Expr::Shared(a) => {
                let k = shared_key(a);
                if let Some((_, done)) = self.memo.get(&k) {
                    return done.clone();
                }
                let done = shared(self.apply(a));
                self.memo.insert(k, (a.clone(), done.clone()));
                done
            }
            _ => e.clone(),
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
        let mut s = Substitution::new(f);
        OwnedEnv {
            lets: env.lets.iter().map(|e| s.apply(e)).collect(),
            fns: env
                .fns
                .iter()
                .map(|d| FnDef {
                    name: d.name.clone(),
                    arity: d.arity,
                    lets: d.lets.iter().map(|e| s.apply(e)).collect(),
                    body: s.apply(&d.body),
                })
                .collect(),
        }
    }

    pub fn env(&self) -> Env<'_> {
        Env { lets: &self.lets, fns: &self.fns }
    }
}
