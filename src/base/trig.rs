//! Sine and cosine, the one definition every part of calc uses: the
//! reference semantics of the language, the tapes' values in vector lanes,
//! their derivatives and the noise generator.
//!
//! Why not the platform's `sin_cos`: it is one call per value, which took a
//! fifth of a long time series' run (a time-dependent angle of every
//! sample, in the simulation and in the observations, and the Box-Muller
//! angle of its noise). Here [`sin_cos_lanes`] computes a block of values with
//! straight-line arithmetic that the compiler vectorises, and gives each
//! lane what [`sin_cos`] gives it alone, bit for bit.
//!
//! The method is fdlibm's (Sun Microsystems, 1993; as in musl's `__sin`,
//! `__cos` and the medium case of `__rem_pio2`): the argument is reduced
//! by the nearest multiple of pi/2 in three parts of pi/2 (exact products
//! for `|x| < 2^20 pi/2`), to a head and a tail, and the minimax
//! polynomials of degree 13 (sine) and 14 (cosine) on `[-pi/4, pi/4]` are
//! evaluated on them; errors stay below one unit in the last place
//! (`tests` checks against the platform's correctly rounded values).
//! Larger arguments, infinities and NaN take the platform's `sin_cos`.

/// Above this, the three-part reduction is not exact: the platform's
/// `sin_cos` decides.
const FAST_MAX: f64 = 1.647_099_3e6; // 2^20 * pi / 2

// fdlibm's constants (e_rem_pio2.c, k_sin.c, k_cos.c), digits as
// published; 2/pi is fdlibm's `invpio2` to the bit.
const INV_PIO2: f64 = std::f64::consts::FRAC_2_PI;
#[allow(clippy::excessive_precision)]
const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0; // first 33 bits of pi/2
#[allow(clippy::excessive_precision)]
const PIO2_2: f64 = 6.077_100_506_303_965_976_60e-11; // second 33 bits
#[allow(clippy::excessive_precision)]
const PIO2_2T: f64 = 2.022_266_248_795_950_732_40e-21; // pi/2 - (PIO2_1 + PIO2_2)
/// 1.5 * 2^52: adding and subtracting it rounds to an integer, which the
/// low bits of the sum then hold.
const TO_INT: f64 = 6_755_399_441_055_744.0;

#[allow(clippy::excessive_precision)]
const S: [f64; 6] = [
    -1.666_666_666_666_663_243_48e-01,
    8.333_333_333_322_489_461_24e-03,
    -1.984_126_982_985_794_931_34e-04,
    2.755_731_370_707_006_767_89e-06,
    -2.505_076_025_340_686_341_95e-08,
    1.589_690_995_211_550_102_21e-10,
];
#[allow(clippy::excessive_precision)]
const C: [f64; 6] = [
    4.166_666_666_666_660_190_37e-02,
    -1.388_888_888_887_410_957_49e-03,
    2.480_158_728_947_672_941_78e-05,
    -2.755_731_435_139_066_330_35e-07,
    2.087_572_321_298_174_827_90e-09,
    -1.135_964_755_778_819_482_65e-11,
];

/// `(sin x, cos x)`.
#[inline]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if fast(x) { reduced(x) } else { x.sin_cos() }
}

/// Whether the fast path computes `x` (false for NaN).
#[inline(always)]
fn fast(x: f64) -> bool {
    x.abs() < FAST_MAX
}

/// `sin x`: the first of [`sin_cos`].
#[inline]
pub fn sin(x: f64) -> f64 {
    sin_cos(x).0
}

/// `cos x`: the second of [`sin_cos`].
#[inline]
pub fn cos(x: f64) -> f64 {
    sin_cos(x).1
}

/// [`sin_cos`] of every lane of `x`, bit for bit, in vector arithmetic
/// where the lanes allow.
#[inline(always)]
pub fn sin_cos_lanes<const N: usize>(x: &[f64; N], s: &mut [f64; N], c: &mut [f64; N]) {
    let mut slow = false;
    for l in 0..N {
        (s[l], c[l]) = reduced(x[l]);
        slow |= !fast(x[l]);
    }
    if slow {
        for l in 0..N {
            if !fast(x[l]) {
                (s[l], c[l]) = x[l].sin_cos();
            }
        }
    }
}

/// The reduction and both polynomials, without branches (so that lanes
/// vectorise); valid for `|x| < FAST_MAX`.
#[inline(always)]
fn reduced(x: f64) -> (f64, f64) {
    // x = n pi/2 + (y0 + y1), |y0 + y1| <= pi/4 (a little more at worst).
    let t = x * INV_PIO2 + TO_INT;
    let n = t.to_bits();
    let f = t - TO_INT;
    let r0 = x - f * PIO2_1;
    // The second round, taken always: it costs less than the test, and
    // keeps the head exact where x is near a multiple of pi/2.
    let w = f * PIO2_2;
    let r = r0 - w;
    let w = f * PIO2_2T - ((r0 - r) - w);
    let y0 = r - w;
    let y1 = (r - y0) - w;
    let (ks, kc) = (kernel_sin(y0, y1), kernel_cos(y0, y1));
    // Quadrant n mod 4: swap on odd, negate sine on 2, 3 and cosine on 1, 2.
    let odd = n & 1 != 0;
    let (a, b) = if odd { (kc, ks) } else { (ks, kc) };
    let neg_s = (n & 2) << 62;
    let neg_c = ((n + 1) & 2) << 62;
    (f64::from_bits(a.to_bits() ^ neg_s), f64::from_bits(b.to_bits() ^ neg_c))
}

/// fdlibm's `__kernel_sin(x, y, 1)`: sine of `x + y` on `[-pi/4, pi/4]`.
#[inline(always)]
fn kernel_sin(x: f64, y: f64) -> f64 {
    let z = x * x;
    let v = z * x;
    let r = S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5])));
    x - ((z * (0.5 * y - v * r) - y) - v * S[0])
}

/// fdlibm's `__kernel_cos(x, y)` (musl's form): cosine of `x + y` on
/// `[-pi/4, pi/4]`.
#[inline(always)]
fn kernel_cos(x: f64, y: f64) -> f64 {
    let z = x * x;
    let w = z * z;
    let r = z * (C[0] + z * (C[1] + z * C[2])) + w * w * (C[3] + z * (C[4] + z * C[5]));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    w + (((1.0 - w) - hz) + (z * r - x * y))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Units in the last place between `a` and the platform's `b` (glibc's
    /// sin and cos are correctly rounded in practice: an independent
    /// reference).
    fn ulps(a: f64, b: f64) -> f64 {
        if a == b {
            return 0.0;
        }
        let unit = f64::from_bits(b.abs().to_bits() + 1) - b.abs();
        ((a - b) / unit).abs()
    }

    fn points() -> Vec<f64> {
        let mut v = vec![0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e-9, 0.5, 1.0, 2.0, 3.0, 100.0, 1e5, 1.6e6];
        // Multiples of pi/4 and pi/2 (where the reduction cancels most).
        for k in -200..=200 {
            let x = k as f64 * std::f64::consts::FRAC_PI_4;
            v.extend([x, f64::from_bits(x.to_bits() + 1), f64::from_bits(x.to_bits().wrapping_sub(1))]);
        }
        // A spread over the fast range, both signs, and a slowly growing
        // angle sampled densely (a turn in 24 h, 48 h at 100 Hz).
        let mut u: u64 = 0x9E37_79B9_7F4A_7C15;
        for _ in 0..200_000 {
            u ^= u << 13;
            u ^= u >> 7;
            u ^= u << 17;
            let m = (u >> 11) as f64 / (1u64 << 53) as f64;
            let e = ((u & 63) as i32) - 40;
            v.push((m * 2.0 - 1.0) * 2f64.powi(e.min(20)));
        }
        v.extend((0..100_000).map(|k| std::f64::consts::TAU / 86_400.0 * (k as f64 * 1.728)));
        v
    }

    /// Within one unit in the last place of the platform's values
    /// everywhere (fdlibm's bound is below one ulp).
    #[test]
    fn within_an_ulp_of_the_platform() {
        let (mut worst_s, mut worst_c) = (0.0f64, 0.0f64);
        for x in points().into_iter().filter(|x| x.is_finite()) {
            let (s, c) = sin_cos(x);
            let (rs, rc) = x.sin_cos();
            worst_s = worst_s.max(ulps(s, rs));
            worst_c = worst_c.max(ulps(c, rc));
            assert!(ulps(s, rs) <= 1.0, "sin({x:e}) = {s:e}, platform {rs:e}");
            assert!(ulps(c, rc) <= 1.0, "cos({x:e}) = {c:e}, platform {rc:e}");
        }
        assert!(worst_s <= 1.0 && worst_c <= 1.0);
    }

    /// Signs and the values that must be exact.
    #[test]
    fn exact_values_and_signs() {
        assert_eq!(sin_cos(0.0), (0.0, 1.0));
        let (s, c) = sin_cos(-0.0);
        assert!(s == 0.0 && s.is_sign_negative() && c == 1.0);
        assert_eq!(sin(1e-300), 1e-300);
        assert_eq!(sin(-5e-324), -5e-324);
        for x in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(sin(x).is_nan() && cos(x).is_nan(), "{x}");
        }
        // Beyond the fast range the platform decides.
        assert_eq!(sin_cos(1e300), 1e300f64.sin_cos());
        for x in points().into_iter().step_by(97) {
            let (s, c) = sin_cos(x);
            assert_eq!((s, c), (sin(x), cos(x)));
            assert_eq!((sin_cos(-x).0, sin_cos(-x).1), (-s, c), "odd sine, even cosine at {x}");
        }
    }

    /// Lanes give what each value gives alone, whichever lanes are slow.
    #[test]
    fn lanes_give_each_value_alone() {
        let xs = points();
        for block in xs.chunks_exact(4).step_by(7) {
            let mut x: [f64; 4] = block.try_into().expect("4");
            for slow in [None, Some(2)] {
                if let Some(l) = slow {
                    x[l] = if l % 2 == 0 { 1e10 } else { f64::NAN };
                }
                let (mut s, mut c) = ([0.0; 4], [0.0; 4]);
                sin_cos_lanes(&x, &mut s, &mut c);
                for l in 0..4 {
                    let (a, b) = sin_cos(x[l]);
                    assert!(s[l].to_bits() == a.to_bits() || (a.is_nan() && s[l].is_nan()));
                    assert!(c[l].to_bits() == b.to_bits() || (b.is_nan() && c[l].is_nan()));
                }
            }
        }
    }
}
