//! Expression tapes: checked expressions compiled to a flat list of scalar
//! operations in SSA form, with constants folded, common subexpressions
//! shared and dead nodes dropped.
//!
//! A [`Tape`] is built once per stage (and per set of held-fixed values) and
//! evaluated many times, once per data row, by the generic evaluator in
//! [`eval`]; [`jac`] derives exact Jacobians from it with num-dual.

mod dependence;
pub mod eval;
pub mod jac;
mod lanes;

pub use dependence::Dependence;

use crate::base::diagnostic::Diagnostic;
use crate::lang::ir::interp::{Emit, EvalError, Interp, apply1, apply2};
use crate::lang::ir::{Env, Expr, Input, Op1, Op2};
use std::collections::HashMap;

/// Index of a node (its register) in a tape.
pub type Reg = u32;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Node {
    Const(f64),
    /// The `k`-th entry of [`Tape::inputs`].
    Input(u32),
    Op1(Op1, Reg),
    Op2(Op2, Reg, Reg),
}

/// A compiled tape. Nodes are in evaluation order; every operand precedes
/// its use.
#[derive(Debug, Clone)]
pub struct Tape {
    pub nodes: Vec<Node>,
    /// The inputs the tape reads, in the order values are supplied.
    pub inputs: Vec<Input>,
    /// Registers of the outputs, in order.
    pub outputs: Vec<Reg>,
    /// Number of scalar outputs of each compiled expression.
    pub output_lens: Vec<usize>,
}

impl Tape {
    /// Compiles expressions into one tape whose outputs are their elements,
    /// flattened in order. `known` supplies values for inputs that are
    /// constant for this tape (parameters held fixed); they are folded in.
    pub fn compile(env: Env, exprs: &[&Expr], known: &dyn Fn(Input) -> Option<f64>) -> Result<Tape, Diagnostic> {
        let mut b =
            Builder { nodes: Vec::new(), memo: HashMap::new(), inputs: Vec::new(), input_regs: HashMap::new(), known };
        let mut outputs = Vec::new();
        let mut output_lens = Vec::new();
        {
            // Checking bounds the size of every expression after inlining
            // (`ir::MAX_EXPR_SIZE`); a tape holds a stage's expressions
            // together, so its own budget is unbounded.
            let mut interp = Interp::new(&mut b, env).with_budget(u64::MAX);
            for e in exprs {
                let v = interp.eval(e).map_err(|err| match err {
                    EvalError::Bug(m) => Diagnostic::bug(format!("tape compilation: {m}")),
                    EvalError::NotConstant(i) => Diagnostic::bug(format!("tape compilation: input {i:?} unavailable")),
                    EvalError::TooLarge => Diagnostic::bug("tape compilation: out of budget"),
                })?;
                output_lens.push(v.elems().len());
                outputs.extend_from_slice(v.elems());
            }
        }
        Ok(b.finish(outputs, output_lens))
    }

    /// Evaluates in `f64`. `inputs` follows [`Tape::inputs`]; `regs` is a
    /// scratch buffer of `nodes.len()` values.
    pub fn eval_f64(&self, inputs: &[f64], regs: &mut Vec<f64>, out: &mut [f64]) {
        regs.resize(self.nodes.len(), 0.0);
        for (k, n) in self.nodes.iter().enumerate() {
            regs[k] = match *n {
                Node::Const(c) => c,
                Node::Input(i) => inputs[i as usize],
                Node::Op1(op, a) => apply1(op, regs[a as usize]),
                Node::Op2(op, a, b) => apply2(op, regs[a as usize], regs[b as usize]),
            };
        }
        for (o, r) in out.iter_mut().zip(&self.outputs) {
            *o = regs[*r as usize];
        }
    }

    pub fn n_outputs(&self) -> usize {
        self.outputs.len()
    }

    /// Number of operation nodes (not constants or inputs): the tape's size.
    pub fn n_ops(&self) -> usize {
        self.nodes.iter().filter(|n| matches!(n, Node::Op1(..) | Node::Op2(..))).count()
    }

    /// Position of an input in [`Tape::inputs`].
    pub fn input_index(&self, i: Input) -> Option<usize> {
        self.inputs.iter().position(|x| *x == i)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Key {
    Const(u64),
    Op1(u8, u64, Reg),
    Op2(Op2, Reg, Reg),
}

struct Builder<'k> {
    nodes: Vec<Node>,
    memo: HashMap<Key, Reg>,
    inputs: Vec<Input>,
    input_regs: HashMap<Input, Reg>,
    known: &'k dyn Fn(Input) -> Option<f64>,
}

fn op1_key(op: Op1) -> (u8, u64) {
    match op {
        Op1::Neg => (0, 0),
        Op1::Sin => (1, 0),
        Op1::Cos => (2, 0),
        Op1::Tan => (3, 0),
        Op1::Asin => (4, 0),
        Op1::Acos => (5, 0),
        Op1::Atan => (6, 0),
        Op1::Sqrt => (7, 0),
        Op1::Exp => (8, 0),
        Op1::Ln => (9, 0),
        Op1::Abs => (10, 0),
        Op1::Recip => (11, 0),
        Op1::Powi(n) => (12, n as u64),
        Op1::Powf(p) => (13, p.to_bits()),
        Op1::Not => (14, 0),
    }
}

impl Builder<'_> {
    fn push(&mut self, key: Key, node: Node) -> Reg {
        if let Some(r) = self.memo.get(&key) {
            return *r;
        }
        let r = self.nodes.len() as Reg;
        self.nodes.push(node);
        self.memo.insert(key, r);
        r
    }

    fn konst(&self, r: Reg) -> Option<f64> {
        match self.nodes[r as usize] {
            Node::Const(c) => Some(c),
            _ => None,
        }
    }

    /// Drops nodes no output needs and renumbers.
    fn finish(self, outputs: Vec<Reg>, output_lens: Vec<usize>) -> Tape {
        let n = self.nodes.len();
        let mut live = vec![false; n];
        for o in &outputs {
            live[*o as usize] = true;
        }
        for k in (0..n).rev() {
            if !live[k] {
                continue;
            }
            match self.nodes[k] {
                Node::Op1(_, a) => live[a as usize] = true,
                Node::Op2(_, a, b) => {
                    live[a as usize] = true;
                    live[b as usize] = true;
                }
                _ => {}
            }
        }
        let mut map = vec![0 as Reg; n];
        let mut nodes = Vec::new();
        let mut inputs = Vec::new();
        for k in 0..n {
            if !live[k] {
                continue;
            }
            map[k] = nodes.len() as Reg;
            nodes.push(match self.nodes[k] {
                Node::Input(i) => {
                    inputs.push(self.inputs[i as usize]);
                    Node::Input(inputs.len() as u32 - 1)
                }
                Node::Op1(op, a) => Node::Op1(op, map[a as usize]),
                Node::Op2(op, a, b) => Node::Op2(op, map[a as usize], map[b as usize]),
                c => c,
            });
        }
        Tape { nodes, inputs, outputs: outputs.iter().map(|o| map[*o as usize]).collect(), output_lens }
    }
}

impl Emit for Builder<'_> {
    type S = Reg;

    fn num(&mut self, v: f64) -> Reg {
        // -0.0 and 0.0 are kept apart so that folding stays exact.
        self.push(Key::Const(v.to_bits()), Node::Const(v))
    }

    fn op1(&mut self, op: Op1, a: Reg) -> Reg {
        if let Some(c) = self.konst(a) {
            return self.num(apply1(op, c));
        }
        match (op, self.nodes[a as usize]) {
            (Op1::Neg, Node::Op1(Op1::Neg, x)) => return x,
            (Op1::Powi(1), _) => return a,
            (Op1::Powi(0), _) => return self.num(1.0),
            (Op1::Powi(2), _) => return self.op2(Op2::Mul, a, a),
            (Op1::Powi(-1), _) => return self.op1(Op1::Recip, a),
            _ => {}
        }
        let (tag, extra) = op1_key(op);
        self.push(Key::Op1(tag, extra, a), Node::Op1(op, a))
    }

    fn op2(&mut self, op: Op2, a: Reg, b: Reg) -> Reg {
        let (ca, cb) = (self.konst(a), self.konst(b));
        if let (Some(x), Some(y)) = (ca, cb) {
            return self.num(apply2(op, x, y));
        }
        let is = |c: Option<f64>, v: f64| c == Some(v);
        // Division by a power of two is an exact multiplication.
        if let (Op2::Div, Some(c)) = (op, cb)
            && c != 0.0
            && c.is_finite()
            && c.abs().log2().fract() == 0.0
            && c != 1.0
            && c != -1.0
        {
            let r = self.num(1.0 / c);
            return self.op2(Op2::Mul, a, r);
        }
        match op {
            Op2::Add if is(ca, 0.0) => return b,
            Op2::Add | Op2::Sub if is(cb, 0.0) => return a,
            Op2::Sub if is(ca, 0.0) => return self.op1(Op1::Neg, b),
            Op2::Sub if a == b => return self.num(0.0),
            Op2::Mul if is(ca, 1.0) => return b,
            Op2::Mul | Op2::Div if is(cb, 1.0) => return a,
            Op2::Mul if is(ca, -1.0) => return self.op1(Op1::Neg, b),
            Op2::Mul | Op2::Div if is(cb, -1.0) => return self.op1(Op1::Neg, a),
            // Zero times anything finite is zero; the model's values are finite.
            Op2::Mul if is(ca, 0.0) || is(cb, 0.0) => return self.num(0.0),
            Op2::Div if is(ca, 0.0) => return self.num(0.0),
            _ => {}
        }
        // Canonical operand order for commutative operations.
        let (a, b) = match op {
            Op2::Add | Op2::Mul | Op2::Min | Op2::Max | Op2::Eq | Op2::Ne | Op2::And | Op2::Or if b < a => (b, a),
            _ => (a, b),
        };
        self.push(Key::Op2(op, a, b), Node::Op2(op, a, b))
    }

    fn input(&mut self, i: Input) -> Option<Reg> {
        if let Some(v) = (self.known)(i) {
            return Some(self.num(v));
        }
        if let Some(r) = self.input_regs.get(&i) {
            return Some(*r);
        }
        let r = self.nodes.len() as Reg;
        self.nodes.push(Node::Input(self.inputs.len() as u32));
        self.inputs.push(i);
        self.input_regs.insert(i, r);
        Some(r)
    }

    fn as_const(&self, s: Reg) -> Option<f64> {
        self.konst(s)
    }

    fn key(&self, s: Reg) -> Option<u64> {
        Some(s as u64)
    }
}
