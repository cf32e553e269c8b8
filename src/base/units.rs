//! Physical dimensions and the built-in units.
//!
//! Every value is stored in SI. A [`Dim`] is a vector of exponents over the
//! base dimensions (metre, second, and two non-SI bases for raw sensor
//! outputs: volt and LSB). Exponents are kept in halves so that noise
//! densities such as `ug/sqrt(Hz)` are representable. Angles are
//! dimensionless (rad = 1), as in SI.

use std::fmt;

/// Names of the base dimensions, in the order of [`Dim`]'s exponents.
pub const BASES: [&str; 4] = ["m", "s", "V", "LSB"];

/// The largest exponent a unit may have on any base (`m^500`; [`Dim::pow`]
/// refuses more).
pub const MAX_EXPONENT: i32 = 500;

/// Exponents, doubled, over [`BASES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Dim(pub [i16; 4]);

impl Dim {
    pub const NONE: Dim = Dim([0; 4]);
    pub const LENGTH: Dim = Dim([2, 0, 0, 0]);
    pub const TIME: Dim = Dim([0, 2, 0, 0]);

    pub fn is_none(self) -> bool {
        self == Dim::NONE
    }

    /// The product's dimension. Exponents saturate instead of overflowing
    /// (a hostile chain of products); [`MAX_EXPONENT`] is what units may
    /// reach, far below saturation, so a saturated dimension never matches
    /// a real one and is reported as a unit error.
    pub fn times(self, o: Dim) -> Dim {
        let mut r = self.0;
        for (a, b) in r.iter_mut().zip(o.0) {
            *a = a.saturating_add(b);
        }
        Dim(r)
    }

    /// The quotient's dimension (saturating, as [`Dim::times`]).
    pub fn per(self, o: Dim) -> Dim {
        let mut r = self.0;
        for (a, b) in r.iter_mut().zip(o.0) {
            *a = a.saturating_sub(b);
        }
        Dim(r)
    }

    /// Whether every exponent is within [`MAX_EXPONENT`].
    pub fn in_range(self) -> bool {
        self.0.iter().all(|e| (*e as i32).abs() <= 2 * MAX_EXPONENT)
    }

    pub fn inv(self) -> Dim {
        Dim::NONE.per(self)
    }

    /// `self^p`, if every resulting exponent is a multiple of 1/2.
    pub fn pow(self, p: f64) -> Option<Dim> {
        let mut r = [0i16; 4];
        for (i, e) in self.0.iter().enumerate() {
            let v = *e as f64 * p;
            if (v - v.round()).abs() > 1e-9 || v.abs() > 2.0 * MAX_EXPONENT as f64 {
                return None;
            }
            r[i] = v.round() as i16;
        }
        Some(Dim(r))
    }
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let term = |i: usize, e: i16| {
            let p = e.abs() as f64 / 2.0;
            if p == 1.0 { BASES[i].to_string() } else { format!("{}^{}", BASES[i], fmt_power(p)) }
        };
        let num: Vec<String> = (0..4).filter(|&i| self.0[i] > 0).map(|i| term(i, self.0[i])).collect();
        let den: Vec<String> = (0..4).filter(|&i| self.0[i] < 0).map(|i| term(i, self.0[i])).collect();
        if num.is_empty() && den.is_empty() {
            // `{}` prints "1 (dimensionless)"; `{:#}` just "1" (for tables).
            return if f.alternate() { write!(f, "1") } else { write!(f, "1 (dimensionless)") };
        }
        let n = if num.is_empty() { "1".to_string() } else { num.join("*") };
        if den.is_empty() { write!(f, "{n}") } else { write!(f, "{n}/{}", den.join("/")) }
    }
}

/// Prints an exponent without a trailing `.0`.
pub fn fmt_power(p: f64) -> String {
    if p == p.round() { format!("{}", p as i64) } else { format!("{p}") }
}

const PI: f64 = std::f64::consts::PI;
/// Standard gravity (CGPM 1901), m/s^2.
pub const STANDARD_GRAVITY: f64 = 9.80665;

const ACC: Dim = Dim([2, -4, 0, 0]);
const FREQ: Dim = Dim([0, -2, 0, 0]);
const VOLT: Dim = Dim([0, 0, 2, 0]);
const LSB: Dim = Dim([0, 0, 0, 2]);

/// The built-in units: name, SI scale, dimension. `grammar/cal.pest` lists
/// the same names (a test checks that they agree).
pub const UNITS: &[(&str, f64, Dim)] = &[
    ("rad", 1.0, Dim::NONE),
    ("mrad", 1e-3, Dim::NONE),
    ("urad", 1e-6, Dim::NONE),
    ("deg", PI / 180.0, Dim::NONE),
    ("arcmin", PI / 10800.0, Dim::NONE),
    ("arcsec", PI / 648000.0, Dim::NONE),
    ("rev", 2.0 * PI, Dim::NONE),
    ("m", 1.0, Dim::LENGTH),
    ("km", 1e3, Dim::LENGTH),
    ("mm", 1e-3, Dim::LENGTH),
    ("um", 1e-6, Dim::LENGTH),
    ("s", 1.0, Dim::TIME),
    ("ms", 1e-3, Dim::TIME),
    ("us", 1e-6, Dim::TIME),
    ("ns", 1e-9, Dim::TIME),
    ("min", 60.0, Dim::TIME),
    ("h", 3600.0, Dim::TIME),
    ("day", 86400.0, Dim::TIME),
    ("Hz", 1.0, FREQ),
    ("kHz", 1e3, FREQ),
    ("g0", STANDARD_GRAVITY, ACC),
    ("mg", STANDARD_GRAVITY * 1e-3, ACC),
    ("ug", STANDARD_GRAVITY * 1e-6, ACC),
    ("ppm", 1e-6, Dim::NONE),
    ("ppb", 1e-9, Dim::NONE),
    ("percent", 1e-2, Dim::NONE),
    ("V", 1.0, VOLT),
    ("mV", 1e-3, VOLT),
    ("LSB", 1.0, LSB),
];

/// The built-in units of plane angle (all dimensionless in SI).
pub const ANGLE_UNITS: &[&str] = &["rad", "mrad", "urad", "deg", "arcmin", "arcsec", "rev"];

/// Whether a written unit is one of the angle units.
pub fn is_angle(text: &str) -> bool {
    ANGLE_UNITS.contains(&text.trim())
}

/// A unit mix-up: values written in one unit where another is expected,
/// so that they come out `factor` times what they should be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slip {
    pub factor: f64,
    /// "degrees given where radians are expected".
    pub what: &'static str,
}

const DEG_PER_RAD: f64 = 180.0 / PI;

/// The unit mix-ups that can make values of dimension `dim` come out
/// wrong by a constant factor: degrees and radians (in quantities without
/// a length, where an angle may hide in a dimensionless factor), g0 and
/// m/s^2 (accelerations), and a milli prefix (any dimension).
pub fn slips(dim: Dim) -> Vec<Slip> {
    let mut v = Vec::new();
    if dim.0[0] == 0 {
        v.push(Slip { factor: DEG_PER_RAD, what: "degrees given where radians are expected" });
        v.push(Slip { factor: 1.0 / DEG_PER_RAD, what: "radians given where degrees are expected" });
    }
    if dim == ACC {
        v.push(Slip { factor: 1.0 / STANDARD_GRAVITY, what: "values in g0 given where m/s^2 are expected" });
        v.push(Slip { factor: STANDARD_GRAVITY, what: "values in m/s^2 given where g0 are expected" });
    }
    v.push(Slip { factor: 1e3, what: "values in a milli unit given where the unit itself is expected" });
    v.push(Slip { factor: 1e-3, what: "values in a unit given where its milli unit is expected" });
    v
}

/// The slip whose factor `ratio` is within 2 % of, if any.
pub fn slip_of(dim: Dim, ratio: f64) -> Option<Slip> {
    slips(dim).into_iter().find(|s| (ratio / s.factor - 1.0).abs() < 0.02)
}

pub fn lookup(name: &str) -> Option<(f64, Dim)> {
    UNITS.iter().find(|(n, _, _)| *n == name).map(|(_, s, d)| (*s, *d))
}

/// A unit resolved to SI: `value_si = value_in_unit * scale`.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    pub text: String,
    pub scale: f64,
    pub dim: Dim,
}

impl Unit {
    pub fn si(dim: Dim) -> Unit {
        Unit { text: format!("{dim:#}"), scale: 1.0, dim }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_of_dims() {
        assert_eq!(ACC.to_string(), "m/s^2");
        assert_eq!(ACC.inv().times(Dim::NONE).to_string(), "s^2/m");
        assert_eq!(FREQ.to_string(), "1/s");
        assert_eq!(FREQ.pow(0.5).unwrap().to_string(), "1/s^0.5");
        assert_eq!(format!("{:#}", Dim::NONE), "1");
        assert_eq!(Dim::NONE.to_string(), "1 (dimensionless)");
    }

    #[test]
    fn grammar_lists_every_unit() {
        let grammar = include_str!("../../grammar/cal.pest");
        let start = grammar.find("unit_name = @{").unwrap();
        let body = &grammar[start..start + grammar[start..].find('}').unwrap()];
        let mut names: Vec<&str> = body.split('"').skip(1).step_by(2).collect();
        let mut table: Vec<&str> = UNITS.iter().map(|u| u.0).collect();
        names.sort();
        table.sort();
        assert_eq!(names, table);
    }
}
