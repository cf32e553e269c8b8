//! The one generic evaluator.
//!
//! [`run`] executes a list of [`Inst`]s over any num-dual scalar `T`
//! (including plain `f64`). Each operand is either *active* (a `T` register
//! of this pass) or *passive* (an `f64` computed by an earlier value pass):
//! derivative passes only touch the nodes that depend on their seeds and
//! read everything else as plain numbers. Nothing here allocates.

use crate::ir::{Op1, Op2};
use num_dual::DualNum;

/// Where an operand comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Code {
    /// Unary operation on an active register.
    U(Op1),
    /// Both operands active.
    AA(Op2),
    /// Active left operand, passive right operand.
    AP(Op2),
    /// Passive left operand, active right operand.
    PA(Op2),
}

/// One instruction: `act[out] = code(a, b)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inst {
    pub code: Code,
    pub out: u32,
    pub a: u32,
    pub b: u32,
}

/// Runs instructions. `act` holds the active registers (seeds already
/// written), `pas` the passive values.
#[inline]
pub fn run<T: DualNum<Primitive = f64> + Copy>(insts: &[Inst], act: &mut [T], pas: &[f64]) {
    for i in insts {
        let r = match i.code {
            Code::U(op) => un(op, act[i.a as usize]),
            Code::AA(op) => aa(op, act[i.a as usize], act[i.b as usize]),
            Code::AP(op) => ap(op, act[i.a as usize], pas[i.b as usize]),
            Code::PA(op) => pa(op, pas[i.a as usize], act[i.b as usize]),
        };
        act[i.out as usize] = r;
    }
}

fn truth<T: DualNum<Primitive = f64>>(b: bool) -> T {
    T::from(if b { 1.0 } else { 0.0 })
}

#[inline]
fn un<T: DualNum<Primitive = f64> + Copy>(op: Op1, x: T) -> T {
    match op {
        Op1::Neg => -x,
        Op1::Sin => x.sin(),
        Op1::Cos => x.cos(),
        Op1::Tan => x.tan(),
        Op1::Asin => x.asin(),
        Op1::Acos => x.acos(),
        Op1::Atan => x.atan(),
        Op1::Sqrt => x.sqrt(),
        Op1::Exp => x.exp(),
        Op1::Ln => x.ln(),
        Op1::Abs => x.abs(),
        Op1::Recip => x.recip(),
        Op1::Powi(n) => x.powi(n),
        Op1::Powf(p) => x.powf(p),
        Op1::Not => truth(x.re() == 0.0),
    }
}

#[inline]
fn aa<T: DualNum<Primitive = f64> + Copy>(op: Op2, x: T, y: T) -> T {
    match op {
        Op2::Add => x + y,
        Op2::Sub => x - y,
        Op2::Mul => x * y,
        Op2::Div => x / y,
        Op2::Pow => x.powd(y),
        Op2::Atan2 => x.atan2(y),
        Op2::Min => {
            if x.re() <= y.re() {
                x
            } else {
                y
            }
        }
        Op2::Max => {
            if x.re() >= y.re() {
                x
            } else {
                y
            }
        }
        _ => cmp(op, x.re(), y.re()),
    }
}

#[inline]
fn ap<T: DualNum<Primitive = f64> + Copy>(op: Op2, x: T, y: f64) -> T {
    match op {
        Op2::Add => x + y,
        Op2::Sub => x - y,
        Op2::Mul => x * y,
        Op2::Div => x / y,
        Op2::Pow => x.powf(y),
        Op2::Atan2 => x.atan2(T::from(y)),
        Op2::Min => {
            if x.re() <= y {
                x
            } else {
                T::from(y)
            }
        }
        Op2::Max => {
            if x.re() >= y {
                x
            } else {
                T::from(y)
            }
        }
        _ => cmp(op, x.re(), y),
    }
}

#[inline]
fn pa<T: DualNum<Primitive = f64> + Copy>(op: Op2, x: f64, y: T) -> T {
    match op {
        Op2::Add => y + x,
        Op2::Sub => -y + x,
        Op2::Mul => y * x,
        Op2::Div => y.recip() * x,
        Op2::Pow => T::from(x).powd(y),
        Op2::Atan2 => T::from(x).atan2(y),
        Op2::Min | Op2::Max => aa(op, T::from(x), y),
        _ => cmp(op, x, y.re()),
    }
}

fn cmp<T: DualNum<Primitive = f64>>(op: Op2, x: f64, y: f64) -> T {
    truth(match op {
        Op2::Lt => x < y,
        Op2::Le => x <= y,
        Op2::Gt => x > y,
        Op2::Ge => x >= y,
        Op2::Eq => x == y,
        Op2::Ne => x != y,
        Op2::And => x != 0.0 && y != 0.0,
        Op2::Or => x != 0.0 || y != 0.0,
        _ => false,
    })
}
