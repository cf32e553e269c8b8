//! How a tape's nodes depend on the unknowns: the structure that tells a
//! solver Gauss-Newton is exact in one step.
//!
//! A residual affine in the unknowns, `r(x) = A x + b`, whose coefficients
//! `A` read no noisy input, has the same Jacobian by the unknowns and by
//! the noisy inputs at every `x`: so the same whitening, and one
//! linearisation that is the whole problem. The classes are propagated
//! through the nodes conservatively (a node is `Nonlinear` unless the rules
//! prove otherwise), so `Affine` is a proof, not a guess.

use super::{Node, Tape};
use crate::lang::ir::{Op1, Op2};

/// A node's dependence on the unknowns and on the noisy inputs, in
/// increasing generality.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Dependence {
    /// Reads neither the unknowns nor a noisy input: fixed within a pass
    /// (constants, held parameters, controls, time).
    Fixed,
    /// Reads noisy inputs (data, earlier estimates), not the unknowns.
    Noisy,
    /// `A x + b` with `A` fixed: its derivatives by the unknowns and by the
    /// noisy inputs do not depend on `x`.
    Affine,
    /// Anything the rules do not prove affine.
    Nonlinear,
}

use Dependence::*;

impl Tape {
    /// The dependence of every node, given that of each input (in
    /// [`Tape::inputs`] order).
    pub fn dependence(&self, input: &[Dependence]) -> Vec<Dependence> {
        let mut d: Vec<Dependence> = Vec::with_capacity(self.nodes.len());
        for node in &self.nodes {
            let v = match *node {
                Node::Const(_) => Fixed,
                Node::Input(i) => input.get(i as usize).copied().unwrap_or(Nonlinear),
                Node::Op1(op, a) => unary(op, d[a as usize]),
                Node::Op2(op, a, b) => binary(op, d[a as usize], d[b as usize]),
            };
            d.push(v);
        }
        d
    }

    /// The dependence of each output.
    pub fn output_dependence(&self, input: &[Dependence]) -> Vec<Dependence> {
        let d = self.dependence(input);
        self.outputs.iter().map(|r| d[*r as usize]).collect()
    }
}

/// Free of the unknowns.
fn known(a: Dependence) -> bool {
    a <= Noisy
}

fn unary(op: Op1, a: Dependence) -> Dependence {
    match op {
        Op1::Neg => a,
        _ if known(a) => a,
        _ => Nonlinear,
    }
}

fn binary(op: Op2, a: Dependence, b: Dependence) -> Dependence {
    match op {
        _ if a == Nonlinear || b == Nonlinear => Nonlinear,
        Op2::Add | Op2::Sub => a.max(b),
        // A fixed factor keeps the other's class; noisy times noisy stays
        // noisy; a noisy coefficient of an unknown would make the weights
        // depend on `x`.
        Op2::Mul if a == Fixed => b,
        Op2::Mul if b == Fixed => a,
        Op2::Div if b == Fixed => a,
        _ if known(a) && known(b) => a.max(b),
        _ => Nonlinear,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // First principles: the classes of products and quotients.
    #[test]
    fn products_keep_affinity_only_with_fixed_coefficients() {
        assert_eq!(binary(Op2::Mul, Fixed, Affine), Affine);
        assert_eq!(binary(Op2::Mul, Affine, Fixed), Affine);
        assert_eq!(binary(Op2::Mul, Noisy, Affine), Nonlinear);
        assert_eq!(binary(Op2::Mul, Affine, Affine), Nonlinear);
        assert_eq!(binary(Op2::Mul, Noisy, Noisy), Noisy);
        assert_eq!(binary(Op2::Div, Affine, Fixed), Affine);
        assert_eq!(binary(Op2::Div, Fixed, Affine), Nonlinear);
        assert_eq!(binary(Op2::Div, Noisy, Noisy), Noisy);
        assert_eq!(binary(Op2::Div, Affine, Noisy), Nonlinear);
        assert_eq!(binary(Op2::Sub, Noisy, Affine), Affine);
        assert_eq!(binary(Op2::Pow, Affine, Fixed), Nonlinear);
        assert_eq!(binary(Op2::Atan2, Noisy, Fixed), Noisy);
        assert_eq!(binary(Op2::Lt, Affine, Fixed), Nonlinear);
        assert_eq!(unary(Op1::Neg, Affine), Affine);
        assert_eq!(unary(Op1::Sin, Affine), Nonlinear);
        assert_eq!(unary(Op1::Sin, Noisy), Noisy);
        assert_eq!(unary(Op1::Abs, Affine), Nonlinear);
    }
}
