//! Special functions for fit tests: the log-gamma function and the
//! regularised upper incomplete gamma function `Q(a, x)`, whose value at
//! `(dof / 2, chi2 / 2)` is the probability that a chi-square variable of
//! `dof` degrees of freedom is at least `chi2`.
//!
//! The method is that of Numerical Recipes (Press et al., 3rd ed., 6.2):
//! the series of `P(a, x)` for `x < a + 1`, where it converges fast, and
//! the continued fraction of `Q(a, x)` (modified Lentz) beyond, each
//! scaled by `exp(-x + a ln x - ln Gamma(a))`, computed in logarithms so
//! that tiny probabilities do not underflow before they must.

/// `ln Gamma(x)` for `x > 0`: Lanczos' approximation with the coefficients
/// of Numerical Recipes (3rd ed., `gammln`, g = 671/128, 14 terms), relative
/// error below 1e-15.
pub fn ln_gamma(x: f64) -> f64 {
    // The coefficients as published, digits beyond f64's included.
    #[allow(clippy::excessive_precision)]
    const COF: [f64; 14] = [
        57.156_235_665_862_923_5,
        -59.597_960_355_475_491_2,
        14.136_097_974_741_747_1,
        -0.491_913_816_097_620_199,
        0.339_946_499_848_118_887e-4,
        0.465_236_289_270_485_756e-4,
        -0.983_744_753_048_795_646e-4,
        0.158_088_703_224_912_494e-3,
        -0.210_264_441_724_104_883e-3,
        0.217_439_618_115_212_643e-3,
        -0.164_318_106_536_763_890e-3,
        0.844_182_239_838_527_433e-4,
        -0.261_908_384_015_814_087e-4,
        0.368_991_826_595_316_234e-5,
    ];
    let mut y = x;
    let tmp = x + 5.242_187_5; // 671/128
    let tmp = (x + 0.5) * tmp.ln() - tmp;
    #[allow(clippy::excessive_precision)]
    let mut ser = 0.999_999_999_999_997_092;
    for c in COF {
        y += 1.0;
        ser += c / y;
    }
    tmp + (2.506_628_274_631_000_5 * ser / x).ln()
}

/// The regularised upper incomplete gamma function `Q(a, x) = 1 - P(a, x)`
/// for `a > 0`, `x >= 0` (NaN outside).
pub fn gamma_q(a: f64, x: f64) -> f64 {
    if a.is_nan() || x.is_nan() || a <= 0.0 || x < 0.0 || !a.is_finite() {
        return f64::NAN;
    }
    if x == 0.0 {
        return 1.0;
    }
    if x.is_infinite() {
        return 0.0;
    }
    if x < a + 1.0 { 1.0 - gamma_p_series(a, x) } else { gamma_q_fraction(a, x) }
}

/// The regularised lower incomplete gamma function `P(a, x) = 1 - Q(a, x)`,
/// accurate where it is tiny (NaN outside `a > 0`, `x >= 0`).
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if a.is_nan() || x.is_nan() || a <= 0.0 || x < 0.0 || !a.is_finite() {
        return f64::NAN;
    }
    if x == 0.0 {
        return 0.0;
    }
    if x.is_infinite() {
        return 1.0;
    }
    if x < a + 1.0 { gamma_p_series(a, x) } else { 1.0 - gamma_q_fraction(a, x) }
}

/// `exp(-x + a ln x - ln Gamma(a))`, the factor both expansions share.
fn prefactor(a: f64, x: f64) -> f64 {
    (-x + a * x.ln() - ln_gamma(a)).exp()
}

/// `P(a, x)` by its series `e^-x x^a / Gamma(a) * sum x^n / (a (a+1) ... (a+n))`.
fn gamma_p_series(a: f64, x: f64) -> f64 {
    let mut ap = a;
    let mut del = 1.0 / a;
    let mut sum = del;
    for _ in 0..100_000 {
        ap += 1.0;
        del *= x / ap;
        sum += del;
        if del.abs() < sum.abs() * f64::EPSILON {
            break;
        }
    }
    sum * prefactor(a, x)
}

/// `Q(a, x)` by its continued fraction, evaluated with the modified Lentz
/// method.
fn gamma_q_fraction(a: f64, x: f64) -> f64 {
    const FPMIN: f64 = f64::MIN_POSITIVE / f64::EPSILON;
    let mut b = x + 1.0 - a;
    let mut c = 1.0 / FPMIN;
    let mut d = 1.0 / b;
    let mut h = d;
    for i in 1..100_000 {
        let an = -(i as f64) * (i as f64 - a);
        b += 2.0;
        d = an * d + b;
        if d.abs() < FPMIN {
            d = FPMIN;
        }
        c = b + an / c;
        if c.abs() < FPMIN {
            c = FPMIN;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() <= f64::EPSILON {
            break;
        }
    }
    prefactor(a, x) * h
}

/// The probability that a chi-square variable with `dof` degrees of freedom
/// is at least `chi2`: `Q(dof / 2, chi2 / 2)`. NaN for `dof == 0`.
pub fn chi2_sf(chi2: f64, dof: usize) -> f64 {
    if dof == 0 {
        return f64::NAN;
    }
    gamma_q(dof as f64 / 2.0, chi2.max(0.0) / 2.0)
}

/// The probability that a chi-square variable with `dof` degrees of freedom
/// is at most `chi2`: `P(dof / 2, chi2 / 2)`. NaN for `dof == 0`.
pub fn chi2_cdf(chi2: f64, dof: usize) -> f64 {
    if dof == 0 {
        return f64::NAN;
    }
    gamma_p(dof as f64 / 2.0, chi2.max(0.0) / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a - b).abs() <= rel * b.abs()
    }

    /// ln Gamma at integers is ln((n-1)!), at 1/2 it is ln(sqrt(pi)): exact values.
    #[test]
    fn ln_gamma_at_known_points() {
        let mut fact: f64 = 1.0;
        for n in 1..30 {
            assert!(close(ln_gamma(n as f64), fact.ln(), 1e-14) || fact == 1.0 && ln_gamma(n as f64).abs() < 1e-14);
            fact *= n as f64;
        }
        assert!(close(ln_gamma(0.5), std::f64::consts::PI.sqrt().ln(), 1e-14));
    }

    /// For two degrees of freedom the survival function is exp(-x/2) in
    /// closed form; for one it is erfc(sqrt(x/2)): erfc(1) = 0.157299207050285
    /// and erfc(2) = 0.004677734981047 (scipy.special.erfc, agreeing with
    /// Abramowitz & Stegun table 7.1 to its 10 digits).
    #[test]
    fn chi2_closed_forms() {
        for x in [0.01, 0.5, 1.0, 2.0, 3.0, 10.0, 50.0, 200.0, 1000.0] {
            assert!(
                close(chi2_sf(x, 2), (-x / 2.0).exp(), 1e-13),
                "x = {x}: {} vs {}",
                chi2_sf(x, 2),
                (-x / 2.0).exp()
            );
        }
        assert!(close(chi2_sf(2.0, 1), 0.157_299_207_050_285, 1e-12));
        assert!(close(chi2_sf(8.0, 1), 0.004_677_734_981_047, 1e-11));
        assert_eq!(chi2_sf(0.0, 5), 1.0);
        assert!(chi2_sf(1.0, 0).is_nan());
    }

    /// Values of scipy.stats.chi2.sf(x, k) (scipy 1.17.1), on both sides of
    /// the switch between series and continued fraction, and far in the tail.
    #[test]
    fn chi2_against_scipy() {
        let cases: &[(f64, usize, f64)] = &[
            (3.0, 5, 0.6999858358786276),
            (10.0, 5, 0.07523524614651217),
            (40.0, 40, 0.4702572668392401),
            (60.0, 40, 0.02187346844139091),
            (611.676, 40, 2.2041558216354133e-103),
            (6.36, 40, 0.9999999997750609),
            (1.5, 3, 0.6822703303362125),
            (100.0, 3, 1.5541594313896026e-21),
            (172000.0, 172796, 0.9122895437122714),
            (1.0e6, 100, 0.0),
            (0.1, 1, 0.7518296340458492),
            (2.0, 1, 0.15729920705028105),
            (8.0, 1, 0.004677734981047276),
        ];
        // scipy.stats.chi2.cdf(x, k), the lower tail, tiny values included.
        let lower: &[(f64, usize, f64)] = &[
            (6.36, 40, 2.2493902866098243e-10),
            (0.00065, 40, 7.102449889049058e-89),
            (20.0, 40, 0.0034543419758568334),
            (3.0, 5, 0.3000141641213724),
            (100.0, 3, 1.0),
            (0.01, 2, 0.004987520807317688),
        ];
        for &(x, k, want) in lower {
            let got = chi2_cdf(x, k);
            assert!(close(got, want, 1e-10), "chi2_cdf({x}, {k}) = {got}, scipy {want}");
        }
        for &(x, k, want) in cases {
            let got = chi2_sf(x, k);
            if want == 0.0 {
                assert!(got < 1e-300, "chi2_sf({x}, {k}) = {got}");
            } else {
                assert!(close(got, want, 1e-10), "chi2_sf({x}, {k}) = {got}, scipy {want}");
            }
        }
    }
}
