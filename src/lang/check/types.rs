//! Types of checked expressions: shape, dimension and constness.

use crate::base::units::Dim;
use std::fmt;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Shape {
    Scalar,
    Vector(usize),
    Matrix(usize, usize),
    /// The result of a comparison; only `until` and `subject to` take one.
    Bool,
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self {
            Shape::Scalar => write!(f, "a scalar"),
            Shape::Vector(n) => write!(f, "a {n}-vector"),
            Shape::Matrix(r, c) => write!(f, "a {r}x{c} matrix"),
            Shape::Bool => write!(f, "a condition"),
        }
    }
}

impl Shape {
    /// Number of scalar elements.
    pub fn n_elems(self) -> usize {
        match self {
            Shape::Scalar | Shape::Bool => 1,
            Shape::Vector(n) => n,
            Shape::Matrix(r, c) => r * c,
        }
    }

    pub fn is_numeric(self) -> bool {
        self != Shape::Bool
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Ty {
    pub shape: Shape,
    pub dim: Dim,
    /// True when the value depends on constants only.
    pub constant: bool,
    /// A literal zero written without a unit: it fits any unit, so that
    /// `[0, 0, -g]` and `param b[x, y, z] = 0 show ug` need no `0 m/s^2`.
    pub zero: bool,
}

impl Ty {
    pub fn new(shape: Shape, dim: Dim, constant: bool) -> Ty {
        Ty { shape, dim, constant, zero: false }
    }

    pub fn scalar(dim: Dim) -> Ty {
        Ty::new(Shape::Scalar, dim, true)
    }

    /// Whether a value of this type may stand where `dim` is expected.
    pub fn fits(&self, dim: Dim) -> bool {
        self.zero || self.dim == dim
    }

    pub fn describe(&self) -> String {
        match self.shape {
            Shape::Bool => "a condition".into(),
            s => format!("{s} in {}", self.dim),
        }
    }
}
