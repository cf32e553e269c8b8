//! The meaning of checked expressions, written once.
//!
//! [`Interp`] walks an [`Expr`] and expresses every shaped operation
//! (matrix products, inverses, rotations...) as scalar operations on an
//! [`Emit`] target. With [`F64`] that computes a number; with the tape
//! builder it records a flat tape. Nothing else in calc knows what `rz` or
//! `inv` mean.

use super::{BinOp, Builtin, Env, Expr, Input, MAX_EXPR_SIZE, Op1, Op2, Val, shared_key};
use std::collections::HashMap;

/// A target for scalar operations.
pub trait Emit {
    type S: Copy;
    fn num(&mut self, v: f64) -> Self::S;
    fn op1(&mut self, op: Op1, a: Self::S) -> Self::S;
    fn op2(&mut self, op: Op2, a: Self::S, b: Self::S) -> Self::S;
    /// The value of an input, or `None` where inputs are unavailable
    /// (constant evaluation).
    fn input(&mut self, i: Input) -> Option<Self::S>;
    /// The value of `s` when it is a known constant.
    fn as_const(&self, s: Self::S) -> Option<f64>;
    /// An identity of `s`: two values with the same key are the same value
    /// (a register, the bits of a number). Calls of a function with the
    /// same argument keys are evaluated once.
    fn key(&self, _s: Self::S) -> Option<u64> {
        None
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum EvalError {
    /// The expression reads an input where only constants are allowed.
    NotConstant(Input),
    /// A shape mismatch the checker should have caught.
    Bug(String),
    /// The expression, inlined, is larger than the interpreter's budget
    /// ([`MAX_EXPR_SIZE`] unless set otherwise).
    TooLarge,
}

type R<T> = Result<T, EvalError>;

fn bug<T>(m: impl Into<String>) -> R<T> {
    Err(EvalError::Bug(m.into()))
}

struct Frame<S> {
    fn_id: usize,
    args: Vec<Val<S>>,
    lets: Vec<Option<Val<S>>>,
}

/// Evaluates expressions against one [`Emit`] target. `let` bindings and
/// shared nodes are evaluated once per interpreter and shared by every use,
/// and so are calls of a function with the same arguments (when the target
/// gives values a [`Emit::key`]): an expression costs its size as a DAG.
///
/// The work is counted: every node evaluated, plus the elements of every
/// vector or matrix it produces. Past the budget ([`MAX_EXPR_SIZE`] by
/// default, counted since the last [`Interp::reset_lets`]) evaluation stops
/// with [`EvalError::TooLarge`].
pub struct Interp<'a, E: Emit> {
    pub emit: &'a mut E,
    env: Env<'a>,
    lets: Vec<Option<Val<E::S>>>,
    frames: Vec<Frame<E::S>>,
    shared: HashMap<usize, Val<E::S>>,
    calls: HashMap<(usize, Vec<u64>), Val<E::S>>,
    work: u64,
    budget: u64,
}

impl<'a, E: Emit> Interp<'a, E> {
    pub fn new(emit: &'a mut E, env: Env<'a>) -> Self {
        Interp {
            emit,
            env,
            lets: vec![None; env.lets.len()],
            frames: Vec::new(),
            shared: HashMap::new(),
            calls: HashMap::new(),
            work: 0,
            budget: MAX_EXPR_SIZE,
        }
    }

    /// Sets the work budget (see [`Interp`]).
    pub fn with_budget(mut self, budget: u64) -> Self {
        self.budget = budget;
        self
    }

    /// The work done since the interpreter was made or last reset.
    pub fn work(&self) -> u64 {
        self.work
    }

    /// Forgets memoised `let`, shared and call values (call when inputs
    /// change meaning) and the work done so far.
    pub fn reset_lets(&mut self) {
        self.lets.iter_mut().for_each(|l| *l = None);
        self.shared.clear();
        self.calls.clear();
        self.work = 0;
    }

    pub fn eval(&mut self, e: &Expr) -> R<Val<E::S>> {
        self.work += 1;
        if self.work > self.budget {
            return Err(EvalError::TooLarge);
        }
        let v = self.eval_node(e)?;
        self.work += v.elems().len() as u64;
        if self.work > self.budget {
            return Err(EvalError::TooLarge);
        }
        Ok(v)
    }

    fn eval_node(&mut self, e: &Expr) -> R<Val<E::S>> {
        Ok(match e {
            Expr::Lit(v) => v.map(|x| self.emit.num(x)),
            Expr::Params { first, len, scalar } => self.inputs(*len, *scalar, |k| Input::Param(first + k))?,
            Expr::Input(i) => Val::Scalar(self.input(*i)?),
            Expr::Channel { id, len, scalar } => self.inputs(*len, *scalar, |k| Input::Channel(*id, k))?,
            Expr::Aggregate { id, len, scalar, rows } => {
                match (self.inputs(*len, *scalar, |k| Input::Aggregate(*id, k))?, rows) {
                    (Val::Vector(data), Some(r)) => Val::Matrix { rows: *r, cols: len / r, data },
                    (v, _) => v,
                }
            }
            Expr::Estimates { stage, first, len, scalar } => {
                self.inputs(*len, *scalar, |k| Input::Estimate(*stage, first + k))?
            }
            Expr::Let(i) => {
                if let Some(Some(v)) = self.lets.get(*i) {
                    return Ok(v.clone());
                }
                let env = self.env;
                let Some(def) = env.lets.get(*i) else { return bug("unknown let") };
                let v = self.eval(def)?;
                self.lets[*i] = Some(v.clone());
                v
            }
            Expr::Arg(i) => match self.frames.last().and_then(|f| f.args.get(*i)) {
                Some(v) => v.clone(),
                None => return bug("argument outside a function"),
            },
            Expr::FnLet(i) => {
                let Some(frame) = self.frames.last() else { return bug("fn let outside a function") };
                if let Some(Some(v)) = frame.lets.get(*i) {
                    return Ok(v.clone());
                }
                let env = self.env;
                let Some(def) = env.fns.get(frame.fn_id).and_then(|f| f.lets.get(*i)) else {
                    return bug("unknown fn let");
                };
                let v = self.eval(def)?;
                if let Some(slot) = self.frames.last_mut().and_then(|f| f.lets.get_mut(*i)) {
                    *slot = Some(v.clone());
                }
                v
            }
            Expr::Vector(es) => {
                let vals = es.iter().map(|x| self.eval(x)).collect::<R<Vec<_>>>()?;
                match vals.first() {
                    Some(Val::Vector(first)) => {
                        let cols = first.len();
                        let mut data = Vec::with_capacity(cols * vals.len());
                        for v in &vals {
                            match v {
                                Val::Vector(r) if r.len() == cols => data.extend_from_slice(r),
                                _ => return bug("ragged matrix literal"),
                            }
                        }
                        Val::Matrix { rows: vals.len(), cols, data }
                    }
                    _ => Val::Vector(
                        vals.iter()
                            .map(|v| v.as_scalar().ok_or_else(|| EvalError::Bug("bad vector".into())))
                            .collect::<R<_>>()?,
                    ),
                }
            }
            Expr::Neg(x) => {
                let v = self.eval(x)?;
                v.map(|s| self.emit.op1(Op1::Neg, s))
            }
            Expr::Not(x) => {
                let v = self.eval(x)?;
                v.map(|s| self.emit.op1(Op1::Not, s))
            }
            Expr::Binary(op, a, b) => {
                let a = self.eval(a)?;
                let b = self.eval(b)?;
                self.binary(*op, a, b)?
            }
            Expr::Builtin(f, args) => {
                let args = args.iter().map(|x| self.eval(x)).collect::<R<Vec<_>>>()?;
                self.builtin(*f, args)?
            }
            Expr::Call(fi, args) => {
                let args = args.iter().map(|x| self.eval(x)).collect::<R<Vec<_>>>()?;
                let env = self.env;
                let Some(def) = env.fns.get(*fi) else { return bug("unknown function") };
                if self.frames.len() > 64 {
                    return bug("function calls nested too deep");
                }
                // The shape of each argument, then its elements' identities.
                let key: Option<Vec<u64>> = args
                    .iter()
                    .flat_map(|a| {
                        let (r, c) = a.shape();
                        [Some(r as u64), Some(c as u64)].into_iter().chain(a.elems().iter().map(|s| self.emit.key(*s)))
                    })
                    .collect();
                let key = key.map(|k| (*fi, k));
                if let Some(v) = key.as_ref().and_then(|k| self.calls.get(k)) {
                    return Ok(v.clone());
                }
                self.frames.push(Frame { fn_id: *fi, args, lets: vec![None; def.lets.len()] });
                let r = self.eval(&def.body);
                self.frames.pop();
                let v = r?;
                if let Some(k) = key {
                    self.calls.insert(k, v.clone());
                }
                v
            }
            Expr::Shared(x) => {
                let k = shared_key(x);
                if let Some(v) = self.shared.get(&k) {
                    return Ok(v.clone());
                }
                let v = self.eval(x)?;
                self.shared.insert(k, v.clone());
                v
            }
            Expr::Index(x, idx) => {
                let v = self.eval(x)?;
                match (&v, idx.as_slice()) {
                    (Val::Vector(d), [i]) => Val::Scalar(*d.get(*i).ok_or_else(|| EvalError::Bug("index".into()))?),
                    (Val::Matrix { rows, cols, data }, [i, j]) if i < rows && j < cols => {
                        Val::Scalar(data[i * cols + j])
                    }
                    (Val::Matrix { rows, cols, data }, [i]) if i < rows => {
                        Val::Vector(data[i * cols..(i + 1) * cols].to_vec())
                    }
                    _ => return bug("bad index"),
                }
            }
            Expr::Transpose(x) => {
                let v = self.eval(x)?;
                transpose(v)?
            }
        })
    }

    fn input(&mut self, i: Input) -> R<E::S> {
        self.emit.input(i).ok_or(EvalError::NotConstant(i))
    }

    fn inputs(&mut self, len: usize, scalar: bool, f: impl Fn(usize) -> Input) -> R<Val<E::S>> {
        if scalar {
            return Ok(Val::Scalar(self.input(f(0))?));
        }
        Ok(Val::Vector((0..len).map(|k| self.input(f(k))).collect::<R<_>>()?))
    }

    fn add(&mut self, a: E::S, b: E::S) -> E::S {
        self.emit.op2(Op2::Add, a, b)
    }

    fn mul(&mut self, a: E::S, b: E::S) -> E::S {
        self.emit.op2(Op2::Mul, a, b)
    }

    fn sub(&mut self, a: E::S, b: E::S) -> E::S {
        self.emit.op2(Op2::Sub, a, b)
    }

    fn zip(&mut self, op: Op2, a: Val<E::S>, b: Val<E::S>) -> R<Val<E::S>> {
        match (&a, &b) {
            (Val::Scalar(x), _) if !matches!(b, Val::Scalar(_)) => {
                let x = *x;
                Ok(b.map(|y| self.emit.op2(op, x, y)))
            }
            (_, Val::Scalar(y)) => {
                let y = *y;
                Ok(a.map(|x| self.emit.op2(op, x, y)))
            }
            _ if a.shape() == b.shape() => {
                let ys = b.elems().to_vec();
                let mut k = 0;
                Ok(a.map(|x| {
                    let r = self.emit.op2(op, x, ys[k]);
                    k += 1;
                    r
                }))
            }
            _ => bug(format!("shape mismatch in {op:?}")),
        }
    }

    fn dot(&mut self, a: &[E::S], b: &[E::S]) -> E::S {
        let mut acc = self.mul(a[0], b[0]);
        for k in 1..a.len() {
            let p = self.mul(a[k], b[k]);
            acc = self.add(acc, p);
        }
        acc
    }

    fn binary(&mut self, op: BinOp, a: Val<E::S>, b: Val<E::S>) -> R<Val<E::S>> {
        match op {
            BinOp::Add => self.zip(Op2::Add, a, b),
            BinOp::Sub => self.zip(Op2::Sub, a, b),
            BinOp::ElemMul => self.zip(Op2::Mul, a, b),
            BinOp::ElemDiv => self.zip(Op2::Div, a, b),
            BinOp::Cmp(c) => self.zip(c, a, b),
            BinOp::And => self.zip(Op2::And, a, b),
            BinOp::Or => self.zip(Op2::Or, a, b),
            BinOp::Div => match b {
                Val::Scalar(_) => self.zip(Op2::Div, a, b),
                _ => bug("division by a non-scalar"),
            },
            BinOp::Pow | BinOp::ElemPow => {
                let Val::Scalar(e) = b else { return bug("non-scalar exponent") };
                Ok(match self.emit.as_const(e) {
                    Some(c) if c == c.round() && c.abs() <= 64.0 => {
                        let n = c as i32;
                        a.map(|x| match n {
                            1 => x,
                            _ => self.emit.op1(Op1::Powi(n), x),
                        })
                    }
                    Some(0.5) => a.map(|x| self.emit.op1(Op1::Sqrt, x)),
                    Some(c) => a.map(|x| self.emit.op1(Op1::Powf(c), x)),
                    None => a.map(|x| self.emit.op2(Op2::Pow, x, e)),
                })
            }
            BinOp::Mul => match (a, b) {
                (a @ Val::Scalar(_), b) | (b, a @ Val::Scalar(_)) => self.zip(Op2::Mul, a, b),
                (Val::Matrix { rows, cols, data }, Val::Vector(v)) if v.len() == cols => {
                    let out = (0..rows).map(|i| self.dot(&data[i * cols..(i + 1) * cols], &v)).collect();
                    Ok(Val::Vector(out))
                }
                (Val::Matrix { rows, cols, data: x }, Val::Matrix { rows: r2, cols: c2, data: y }) if cols == r2 => {
                    let mut out = Vec::with_capacity(rows * c2);
                    for i in 0..rows {
                        for j in 0..c2 {
                            let col: Vec<E::S> = (0..r2).map(|k| y[k * c2 + j]).collect();
                            out.push(self.dot(&x[i * cols..(i + 1) * cols], &col));
                        }
                    }
                    Ok(Val::Matrix { rows, cols: c2, data: out })
                }
                _ => bug("shape mismatch in product"),
            },
        }
    }

    fn builtin(&mut self, f: Builtin, mut args: Vec<Val<E::S>>) -> R<Val<E::S>> {
        if let Some(op) = f.elementwise() {
            let a = args.pop().ok_or_else(|| EvalError::Bug("missing argument".into()))?;
            return Ok(a.map(|x| self.emit.op1(op, x)));
        }
        let scalar = |v: &Val<E::S>| v.as_scalar().ok_or_else(|| EvalError::Bug(format!("{f:?} needs a scalar")));
        let vector = |v: &Val<E::S>| match v {
            Val::Vector(x) => Ok(x.clone()),
            _ => Err(EvalError::Bug(format!("{f:?} needs a vector"))),
        };
        Ok(match f {
            Builtin::Atan2 | Builtin::Min | Builtin::Max => {
                let op = match f {
                    Builtin::Atan2 => Op2::Atan2,
                    Builtin::Min => Op2::Min,
                    _ => Op2::Max,
                };
                let b = args.pop().ok_or_else(|| EvalError::Bug("arg".into()))?;
                let a = args.pop().ok_or_else(|| EvalError::Bug("arg".into()))?;
                self.zip(op, a, b)?
            }
            Builtin::Norm => {
                let v = vector(&args[0])?;
                let d = self.dot(&v, &v);
                Val::Scalar(self.emit.op1(Op1::Sqrt, d))
            }
            Builtin::Dot => {
                let (a, b) = (vector(&args[0])?, vector(&args[1])?);
                if a.len() != b.len() {
                    return bug("dot of different lengths");
                }
                Val::Scalar(self.dot(&a, &b))
            }
            Builtin::Sum => {
                let v = args[0].elems().to_vec();
                let mut acc = v[0];
                for x in &v[1..] {
                    acc = self.add(acc, *x);
                }
                Val::Scalar(acc)
            }
            Builtin::Cross => {
                let (a, b) = (vector(&args[0])?, vector(&args[1])?);
                if a.len() != 3 || b.len() != 3 {
                    return bug("cross of non-3-vectors");
                }
                let c = |s: &mut Self, i: usize, j: usize| {
                    let p = s.mul(a[i], b[j]);
                    let q = s.mul(a[j], b[i]);
                    s.sub(p, q)
                };
                Val::Vector(vec![c(self, 1, 2), c(self, 2, 0), c(self, 0, 1)])
            }
            Builtin::Skew => {
                let v = vector(&args[0])?;
                let z = self.emit.num(0.0);
                let n = |s: &mut Self, x| s.emit.op1(Op1::Neg, x);
                let (nx, ny, nz) = (n(self, v[0]), n(self, v[1]), n(self, v[2]));
                Val::Matrix { rows: 3, cols: 3, data: vec![z, nz, v[1], v[2], z, nx, ny, v[0], z] }
            }
            Builtin::Transpose => transpose(args.pop().ok_or_else(|| EvalError::Bug("arg".into()))?)?,
            Builtin::Det => {
                let Val::Matrix { rows, data, .. } = &args[0] else { return bug("det of non-matrix") };
                let d = data.clone();
                Val::Scalar(self.det(*rows, &d)?)
            }
            Builtin::Inv => {
                let Val::Matrix { rows, data, .. } = &args[0] else { return bug("inv of non-matrix") };
                let (n, d) = (*rows, data.clone());
                self.inv(n, &d)?
            }
            Builtin::Rx | Builtin::Ry | Builtin::Rz => {
                let a = scalar(&args[0])?;
                let (c, s) = (self.emit.op1(Op1::Cos, a), self.emit.op1(Op1::Sin, a));
                let (o, z) = (self.emit.num(1.0), self.emit.num(0.0));
                let ns = self.emit.op1(Op1::Neg, s);
                // Passive (frame) rotations, see docs/language.md.
                let data = match f {
                    Builtin::Rx => vec![o, z, z, z, c, s, z, ns, c],
                    Builtin::Ry => vec![c, z, ns, z, o, z, s, z, c],
                    _ => vec![c, s, z, ns, c, z, z, z, o],
                };
                Val::Matrix { rows: 3, cols: 3, data }
            }
            Builtin::Rot => {
                let axis = vector(&args[0])?;
                let a = scalar(&args[1])?;
                let d = self.dot(&axis, &axis);
                let n = self.emit.op1(Op1::Sqrt, d);
                let u: Vec<E::S> = axis.iter().map(|x| self.emit.op2(Op2::Div, *x, n)).collect();
                let (c, s) = (self.emit.op1(Op1::Cos, a), self.emit.op1(Op1::Sin, a));
                let one = self.emit.num(1.0);
                let omc = self.sub(one, c);
                // C = c I + (1 - c) u u' - s [u x]  (passive rotation about u)
                let mut data = Vec::with_capacity(9);
                let sk = [
                    [None, Some((2, -1.0)), Some((1, 1.0))],
                    [Some((2, 1.0)), None, Some((0, -1.0))],
                    [Some((1, -1.0)), Some((0, 1.0)), None],
                ];
                for (i, row) in sk.iter().enumerate() {
                    for (j, entry) in row.iter().enumerate() {
                        let uu = self.mul(u[i], u[j]);
                        let mut e = self.mul(omc, uu);
                        if i == j {
                            e = self.add(e, c);
                        }
                        if let Some((k, sign)) = entry {
                            let su = self.mul(s, u[*k]);
                            // -s [u x]_ij with [u x]_ij = sign * u_k
                            e = if *sign > 0.0 { self.sub(e, su) } else { self.add(e, su) };
                        }
                        data.push(e);
                    }
                }
                Val::Matrix { rows: 3, cols: 3, data }
            }
            Builtin::Eye => {
                let n = scalar(&args[0])?;
                let Some(n) = self.emit.as_const(n) else { return bug("eye of a non-constant") };
                let n = n as usize;
                let (o, z) = (self.emit.num(1.0), self.emit.num(0.0));
                let data = (0..n * n).map(|k| if k / n == k % n { o } else { z }).collect();
                Val::Matrix { rows: n, cols: n, data }
            }
            Builtin::Diag if matches!(args[0], Val::Matrix { .. }) => {
                let Val::Matrix { rows, cols, data } = &args[0] else { return bug("diag") };
                if rows != cols {
                    return bug("diagonal of a non-square matrix");
                }
                Val::Vector((0..*rows).map(|k| data[k * cols + k]).collect())
            }
            Builtin::Flatten => match &args[0] {
                Val::Matrix { data, .. } => Val::Vector(data.clone()),
                Val::Vector(v) => Val::Vector(v.clone()),
                Val::Scalar(_) => return bug("vec of a scalar"),
            },
            Builtin::Reshape => {
                let v = vector(&args[0])?;
                let r = scalar(&args[1])?;
                let Some(r) = self.emit.as_const(r) else { return bug("mat with a non-constant row count") };
                let r = r as usize;
                if r == 0 || v.len() % r != 0 {
                    return bug("mat rows do not divide the length");
                }
                Val::Matrix { rows: r, cols: v.len() / r, data: v }
            }
            Builtin::Diag => {
                let v = vector(&args[0])?;
                let n = v.len();
                let z = self.emit.num(0.0);
                let data = (0..n * n).map(|k| if k / n == k % n { v[k / n] } else { z }).collect();
                Val::Matrix { rows: n, cols: n, data }
            }
            Builtin::Sigma | Builtin::Der => return bug("sigma() and der() are resolved during checking"),
            _ => return bug(format!("unhandled builtin {f:?}")),
        })
    }

    fn det(&mut self, n: usize, m: &[E::S]) -> R<E::S> {
        Ok(match n {
            1 => m[0],
            2 => {
                let a = self.mul(m[0], m[3]);
                let b = self.mul(m[1], m[2]);
                self.sub(a, b)
            }
            3 => {
                let c0 = self.minor(m, 4, 8, 5, 7);
                let c1 = self.minor(m, 5, 6, 3, 8);
                let c2 = self.minor(m, 3, 7, 4, 6);
                let t0 = self.mul(m[0], c0);
                let t1 = self.mul(m[1], c1);
                let t2 = self.mul(m[2], c2);
                let s = self.add(t0, t1);
                self.add(s, t2)
            }
            _ => return bug("det of a matrix larger than 3x3"),
        })
    }

    /// `m[a] m[b] - m[c] m[d]`
    fn minor(&mut self, m: &[E::S], a: usize, b: usize, c: usize, d: usize) -> E::S {
        let p = self.mul(m[a], m[b]);
        let q = self.mul(m[c], m[d]);
        self.sub(p, q)
    }

    fn inv(&mut self, n: usize, m: &[E::S]) -> R<Val<E::S>> {
        let det = self.det(n, m)?;
        let r = self.emit.op1(Op1::Recip, det);
        let adj: Vec<E::S> = match n {
            1 => vec![self.emit.num(1.0)],
            2 => {
                let (a, b) = (self.emit.op1(Op1::Neg, m[1]), self.emit.op1(Op1::Neg, m[2]));
                vec![m[3], a, b, m[0]]
            }
            3 => vec![
                self.minor(m, 4, 8, 5, 7),
                self.minor(m, 2, 7, 1, 8),
                self.minor(m, 1, 5, 2, 4),
                self.minor(m, 5, 6, 3, 8),
                self.minor(m, 0, 8, 2, 6),
                self.minor(m, 2, 3, 0, 5),
                self.minor(m, 3, 7, 4, 6),
                self.minor(m, 1, 6, 0, 7),
                self.minor(m, 0, 4, 1, 3),
            ],
            _ => return bug("inv of a matrix larger than 3x3"),
        };
        let data = adj.into_iter().map(|x| self.mul(x, r)).collect();
        Ok(Val::Matrix { rows: n, cols: n, data })
    }
}

fn transpose<S: Copy>(v: Val<S>) -> R<Val<S>> {
    match v {
        Val::Matrix { rows, cols, data } => {
            let t = (0..rows * cols).map(|k| data[(k % rows) * cols + k / rows]).collect();
            Ok(Val::Matrix { rows: cols, cols: rows, data: t })
        }
        _ => bug("transpose of a non-matrix"),
    }
}

/// Direct evaluation in `f64`. Inputs come from a closure; the constant
/// evaluator passes one that returns `None`.
pub struct F64<F: FnMut(Input) -> Option<f64>> {
    pub inputs: F,
}

/// Evaluates one scalar operation (shared by [`F64`] and the tape evaluator's
/// `f64` path, so both agree bit for bit).
pub fn apply1(op: Op1, a: f64) -> f64 {
    match op {
        Op1::Neg => -a,
        Op1::Sin => crate::base::trig::sin(a),
        Op1::Cos => crate::base::trig::cos(a),
        Op1::Tan => a.tan(),
        Op1::Asin => a.asin(),
        Op1::Acos => a.acos(),
        Op1::Atan => a.atan(),
        Op1::Sqrt => a.sqrt(),
        Op1::Exp => a.exp(),
        Op1::Ln => a.ln(),
        Op1::Abs => a.abs(),
        Op1::Recip => 1.0 / a,
        Op1::Powi(n) => a.powi(n),
        Op1::Powf(p) => a.powf(p),
        Op1::Not => bool_f(a == 0.0),
    }
}

pub fn apply2(op: Op2, a: f64, b: f64) -> f64 {
    match op {
        Op2::Add => a + b,
        Op2::Sub => a - b,
        Op2::Mul => a * b,
        Op2::Div => a / b,
        Op2::Pow => a.powf(b),
        Op2::Atan2 => a.atan2(b),
        Op2::Min => a.min(b),
        Op2::Max => a.max(b),
        Op2::Lt => bool_f(a < b),
        Op2::Le => bool_f(a <= b),
        Op2::Gt => bool_f(a > b),
        Op2::Ge => bool_f(a >= b),
        Op2::Eq => bool_f(a == b),
        Op2::Ne => bool_f(a != b),
        Op2::And => bool_f(a != 0.0 && b != 0.0),
        Op2::Or => bool_f(a != 0.0 || b != 0.0),
    }
}

fn bool_f(b: bool) -> f64 {
    if b { 1.0 } else { 0.0 }
}

impl<F: FnMut(Input) -> Option<f64>> Emit for F64<F> {
    type S = f64;
    fn num(&mut self, v: f64) -> f64 {
        v
    }
    fn op1(&mut self, op: Op1, a: f64) -> f64 {
        apply1(op, a)
    }
    fn op2(&mut self, op: Op2, a: f64, b: f64) -> f64 {
        apply2(op, a, b)
    }
    fn input(&mut self, i: Input) -> Option<f64> {
        (self.inputs)(i)
    }
    fn as_const(&self, s: f64) -> Option<f64> {
        Some(s)
    }
    fn key(&self, s: f64) -> Option<u64> {
        Some(s.to_bits())
    }
}

/// A symbolic target that only measures: values are node numbers, with
/// constants folded and equal operations on equal operands shared, as a
/// tape shares them. Checking runs expressions through it to bound their
/// size after inlining.
#[derive(Default)]
pub struct Counter {
    consts: Vec<Option<f64>>,
    memo: HashMap<(u8, u64, u32, u32), u32>,
}

impl Counter {
    fn node(&mut self, key: (u8, u64, u32, u32), value: Option<f64>) -> u32 {
        if let Some(n) = self.memo.get(&key) {
            return *n;
        }
        let n = self.consts.len() as u32;
        self.consts.push(value);
        self.memo.insert(key, n);
        n
    }
}

impl Emit for Counter {
    type S = u32;
    fn num(&mut self, v: f64) -> u32 {
        self.node((0, v.to_bits(), 0, 0), Some(v))
    }
    fn op1(&mut self, op: Op1, a: u32) -> u32 {
        if let Some(c) = self.consts[a as usize] {
            return self.num(apply1(op, c));
        }
        let (tag, extra) = match op {
            Op1::Powi(n) => (1, n as u64),
            Op1::Powf(p) => (2, p.to_bits()),
            _ => (3, op1_index(op)),
        };
        self.node((tag, extra, a, 0), None)
    }
    fn op2(&mut self, op: Op2, a: u32, b: u32) -> u32 {
        if let (Some(x), Some(y)) = (self.consts[a as usize], self.consts[b as usize]) {
            return self.num(apply2(op, x, y));
        }
        self.node((4, op as u64, a, b), None)
    }
    fn input(&mut self, i: Input) -> Option<u32> {
        let (tag, k) = match i {
            Input::Param(s) => (0, s as u64),
            Input::Control(c) => (1, c as u64),
            Input::Channel(c, k) => (2, ((c as u64) << 32) | k as u64),
            Input::Time => (3, 0),
            Input::Estimate(st, s) => (4, ((st as u64) << 32) | s as u64),
            Input::Sigma(s) => (5, s as u64),
            Input::Aggregate(a, k) => (6, ((a as u64) << 32) | k as u64),
        };
        Some(self.node((5, k, tag, 0), None))
    }
    fn as_const(&self, s: u32) -> Option<f64> {
        self.consts[s as usize]
    }
    fn key(&self, s: u32) -> Option<u64> {
        Some(s as u64)
    }
}

fn op1_index(op: Op1) -> u64 {
    match op {
        Op1::Neg => 0,
        Op1::Sin => 1,
        Op1::Cos => 2,
        Op1::Tan => 3,
        Op1::Asin => 4,
        Op1::Acos => 5,
        Op1::Atan => 6,
        Op1::Sqrt => 7,
        Op1::Exp => 8,
        Op1::Ln => 9,
        Op1::Abs => 10,
        Op1::Recip => 11,
        Op1::Not => 12,
        Op1::Powi(_) | Op1::Powf(_) => 13,
    }
}

/// Evaluates an expression that must not read any input.
pub fn eval_const(e: &Expr, env: Env) -> Result<Val<f64>, EvalError> {
    let mut emit = F64 { inputs: |_| None };
    let mut it = Interp::new(&mut emit, env);
    it.eval(e)
}
