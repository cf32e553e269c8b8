//! The one generic evaluator.
//!
//! [`step`] evaluates one tape operation over any num-dual scalar `T`
//! (including plain `f64`); [`sin_cos`] evaluates the fused pair of a sine
//! and a cosine of the same operand. Nothing else in the tape module knows
//! what an operation computes, so values and derivatives cannot disagree
//! about it. [`crate::engine::tape::jac`] uses them three ways:
//!
//! * with `T = f64` for values, which must equal the reference semantics,
//!   [`apply1`](crate::lang::ir::interp::apply1) and
//!   [`apply2`](crate::lang::ir::interp::apply2), bit for bit (a unit test below
//!   pins this);
//! * with `T = Dual64` seeded on one operand, for the local partial
//!   derivative of a node with respect to that operand;
//! * with `T = Dual64` carrying (value, tangent) operands, to push a tangent
//!   through a node directly.
//!
//! Each operand is *active* (a `T`, read through `x`/`y`) or *passive* (a
//! plain `f64` that carries no derivative, read through `px`/`py`): a
//! tangent that does not depend on an operand must not pay for it.
//!
//! `specialize!` lets a caller that loops over many rows with the same
//! instruction hand `step` a literal [`Code`] for the common arithmetic
//! operations, so that the optimiser resolves the match once per
//! instruction instead of once per row and vectorises the loop.

use crate::base::trig;
use crate::lang::ir::{Op1, Op2};
use num_dual::{Dual64, DualNum};

/// The scalars the tapes evaluate on: `f64` for values and `Dual64` for
/// derivatives, with calc's own sine and cosine ([`crate::base::trig`]),
/// of which the dual's derivative parts are the cosine and the negated
/// sine times its tangent, as num-dual's chain rule gives them.
pub trait Scalar: DualNum<Primitive = f64> + Copy {
    fn trig_sin_cos(self) -> (Self, Self);
}

impl Scalar for f64 {
    #[inline(always)]
    fn trig_sin_cos(self) -> (f64, f64) {
        trig::sin_cos(self)
    }
}

impl Scalar for Dual64 {
    #[inline(always)]
    fn trig_sin_cos(self) -> (Dual64, Dual64) {
        let (s, c) = trig::sin_cos(self.re);
        (Dual64::new(s, self.eps * c), Dual64::new(c, self.eps * -s))
    }
}

/// An operation and which of its operands are active.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Code {
    /// Unary operation on an active operand.
    U(Op1),
    /// Both operands active.
    AA(Op2),
    /// Active left operand, passive right operand.
    AP(Op2),
    /// Passive left operand, active right operand.
    PA(Op2),
}

/// Evaluates one operation. Active operands are read from `x` and `y`,
/// passive ones from `px` and `py`; the others are ignored.
#[inline(always)]
pub fn step<T: Scalar>(code: Code, x: T, y: T, px: f64, py: f64) -> T {
    match code {
        Code::U(op) => un(op, x),
        Code::AA(op) => aa(op, x, y),
        Code::AP(op) => ap(op, x, py),
        Code::PA(op) => pa(op, px, y),
    }
}

/// `(sin x, cos x)`: the same values as [`step`] with [`Op1::Sin`] and
/// [`Op1::Cos`], from one evaluation.
#[inline(always)]
pub fn sin_cos<T: Scalar>(x: T) -> (T, T) {
    x.trig_sin_cos()
}

/// Runs `$body` with `$c` bound to `$code`, where the common arithmetic
/// codes are spelled as literals so that an inlined [`step`] folds its
/// match. Semantics are unchanged; only the generated code differs.
macro_rules! specialize {
    ($code:expr, $c:ident => $body:expr) => {
        $crate::engine::tape::eval::specialize!(@arms $code, $c => $body;
            U(Op1::Neg) AA(Op2::Add) AA(Op2::Sub) AA(Op2::Mul) AP(Op2::Add) AP(Op2::Sub) AP(Op2::Mul)
            PA(Op2::Add) PA(Op2::Sub) PA(Op2::Mul))
    };
    (@arms $code:expr, $c:ident => $body:expr; $($k:ident($t:ident::$op:ident))*) => {
        match $code {
            $($crate::engine::tape::eval::Code::$k($crate::lang::ir::$t::$op) => {
                let $c = $crate::engine::tape::eval::Code::$k($crate::lang::ir::$t::$op);
                $body
            })*
            $c => $body,
        }
    };
}
pub(crate) use specialize;

fn truth<T: DualNum<Primitive = f64>>(b: bool) -> T {
    T::from(if b { 1.0 } else { 0.0 })
}

#[inline(always)]
fn un<T: Scalar>(op: Op1, x: T) -> T {
    match op {
        Op1::Neg => -x,
        Op1::Sin => x.trig_sin_cos().0,
        Op1::Cos => x.trig_sin_cos().1,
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

/// `x` if `first`, else `y`. `Min` and `Max` select the operand that
/// `f64::min` and `f64::max` return (the other one if one is NaN), so that
/// values agree with `apply2`.
#[inline(always)]
fn pick<T: Scalar>(first: bool, x: T, y: T) -> T {
    if first { x } else { y }
}

#[inline(always)]
fn aa<T: Scalar>(op: Op2, x: T, y: T) -> T {
    match op {
        Op2::Add => x + y,
        Op2::Sub => x - y,
        Op2::Mul => x * y,
        Op2::Div => x / y,
        Op2::Pow => x.powd(y),
        Op2::Atan2 => x.atan2(y),
        Op2::Min => pick(x.re() <= y.re() || y.re().is_nan(), x, y),
        Op2::Max => pick(x.re() >= y.re() || y.re().is_nan(), x, y),
        _ => cmp(op, x.re(), y.re()),
    }
}

#[inline(always)]
fn ap<T: Scalar>(op: Op2, x: T, y: f64) -> T {
    match op {
        Op2::Add => x + y,
        Op2::Sub => x - y,
        Op2::Mul => x * y,
        Op2::Div => x / y,
        Op2::Pow => x.powf(y),
        Op2::Atan2 => x.atan2(T::from(y)),
        Op2::Min | Op2::Max => aa(op, x, T::from(y)),
        _ => cmp(op, x.re(), y),
    }
}

#[inline(always)]
fn pa<T: Scalar>(op: Op2, x: f64, y: T) -> T {
    match op {
        Op2::Add => y + x,
        Op2::Sub => -y + x,
        Op2::Mul => y * x,
        Op2::Div => T::from(x) / y,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lang::ir::interp::{apply1, apply2};
    use num_dual::Dual64;

    const OPS1: [Op1; 16] = [
        Op1::Neg,
        Op1::Sin,
        Op1::Cos,
        Op1::Tan,
        Op1::Asin,
        Op1::Acos,
        Op1::Atan,
        Op1::Sqrt,
        Op1::Exp,
        Op1::Ln,
        Op1::Abs,
        Op1::Recip,
        Op1::Powi(3),
        Op1::Powi(-2),
        Op1::Powf(1.7),
        Op1::Not,
    ];
    const OPS2: [Op2; 16] = [
        Op2::Add,
        Op2::Sub,
        Op2::Mul,
        Op2::Div,
        Op2::Pow,
        Op2::Atan2,
        Op2::Min,
        Op2::Max,
        Op2::Lt,
        Op2::Le,
        Op2::Gt,
        Op2::Ge,
        Op2::Eq,
        Op2::Ne,
        Op2::And,
        Op2::Or,
    ];

    fn samples() -> Vec<f64> {
        let mut v = vec![0.0, -0.0, 1.0, -1.0, 0.5, -0.75, 2.0, 3.1, -7.25, 1e-9, 1e300, f64::NAN];
        v.extend((0..40).map(|k| (k as f64 * 0.731).sin() * 10f64.powi(k % 5 - 2)));
        v
    }

    fn same(a: f64, b: f64) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    /// `step` in f64 is the reference semantics, bit for bit, whichever
    /// operands are marked active.
    #[test]
    fn f64_values_match_apply() {
        let xs = samples();
        for op in OPS1 {
            for &x in &xs {
                assert!(same(step(Code::U(op), x, 0.0, 0.0, 0.0), apply1(op, x)), "{op:?}({x})");
            }
        }
        for op in OPS2 {
            for &x in &xs {
                for &y in &xs {
                    let r = apply2(op, x, y);
                    // Signed zeros: f64::min and max may return either.
                    if matches!(op, Op2::Min | Op2::Max) && x == 0.0 && y == 0.0 {
                        continue;
                    }
                    for code in [Code::AA(op), Code::AP(op), Code::PA(op)] {
                        assert!(same(step(code, x, y, x, y), r), "{code:?}({x}, {y})");
                    }
                }
            }
        }
    }

    /// The fused pair gives the values of the single operations, in f64 and
    /// as the real part of a dual (values are taken from it).
    #[test]
    fn sin_cos_matches_sin_and_cos() {
        for x in samples() {
            let (s, c) = sin_cos(x);
            assert!(same(s, apply1(Op1::Sin, x)) && same(c, apply1(Op1::Cos, x)), "sin_cos({x})");
            let (ds, dc) = sin_cos(Dual64::new(x, 1.0));
            assert!(same(ds.re, s) && same(dc.re, c), "dual sin_cos({x})");
        }
    }
}
