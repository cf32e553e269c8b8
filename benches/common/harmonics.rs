//! The reference's harmonics stage written out by hand: the limit the
//! time-series path is measured against. One pass over the samples does
//! what the stage's equations say, with nothing generic left: the
//! simulated sensor (the truth's scale factors, biases, second-order terms
//! and installation angles, the gimbal rotations), calc's own noise
//! stream, the compensation by the device-level estimates, the squared
//! amplitude and its Earth-rate harmonics, the data noise carried through
//! the compensation into each sample's sigma, and the same streaming QR
//! (`Accumulator`) calc factors the whitened rows with. Everything a
//! sample does not change (the matrix inverse, the latitude's sine and
//! cosine) is computed once, as the shared-input prelude does.
//!
//! The formulas are the model files' (`models/lib/space_stable_ins.cal`,
//! `models/lib/space_stable_system.cal`), with the passive rotations of
//! `docs/language.md`; the bench checks that this pass and calc's stage
//! reach the same estimates.

use calc::base::noise::Stream;
use calc::base::trig::sin_cos;
use calc::engine::solve::linalg::Accumulator;
use calc::lang::model::Model;

/// The sensor's error parameters, by the model's slot names.
pub struct Sensor {
    pub k: [f64; 3],
    pub b: [f64; 3],
    pub k2: [f64; 3],
    /// `p_C_a` of `space_stable_ins.cal`, row-major.
    pub c: [[f64; 3]; 3],
}

impl Sensor {
    pub fn of(model: &Model, values: &[f64]) -> Sensor {
        let v = |name: &str| values[model.slot(name).unwrap_or_else(|| panic!("a slot {name}"))];
        let axes = ["x", "y", "z"];
        let k = axes.map(|a| 1.0 + v(&format!("dK[{a}]")));
        let b = axes.map(|a| v(&format!("b[{a}]")));
        let k2 = axes.map(|a| v(&format!("K2[{a}]")));
        let be = |n: &str| v(&format!("beta[{n}]"));
        let c = [[1.0, be("xz"), -be("xy")], [-be("yz"), 1.0, be("yx")], [be("zy"), -be("zx"), 1.0]];
        Sensor { k, b, k2, c }
    }

    /// `sense(f)`: the triad's output for specific force `f`.
    fn sense(&self, f: [f64; 3]) -> [f64; 3] {
        let fa = mul(&self.c, f);
        std::array::from_fn(|i| self.k[i] * fa[i] + self.b[i] + self.k2[i] * fa[i] * fa[i])
    }
}

fn mul(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

fn inverse(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c = |i: usize, j: usize| {
        let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
        let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
        m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    std::array::from_fn(|i| std::array::from_fn(|j| c(j, i) / det))
}

/// What the pass needs besides the two sensors.
pub struct Setup {
    pub g: f64,
    pub w_ie: f64,
    pub lat: f64,
    /// The gimbal zero offsets of the truth (`theta0`).
    pub theta0: [f64; 3],
    /// The controls' offsets the device-level stages left.
    pub offsets: [f64; 3],
    pub samples: usize,
    pub step: f64,
    pub sigma: f64,
    pub stream: Stream,
}

/// The least-squares estimates of the five coefficients and the sum of
/// squared whitened residuals at the start (zero).
pub fn solve(s: &Setup, truth: &Sensor, held: &Sensor) -> ([f64; 5], f64) {
    let cl = calc::base::trig::cos(s.lat);
    let cinv = inverse(&held.c);
    let key = s.stream.key();
    let g2 = s.g * s.g;
    let mut acc = Accumulator::new(5);
    for k in 0..s.samples {
        let t = k as f64 * s.step;
        // The simulated instrument: f_p(t1, t2, t3) with
        // t1 = -w_ie t, t2 = 0, t3 = 90 deg + lat, each with its offset.
        let a1 = -s.w_ie * t + s.offsets[0] + s.theta0[0];
        let a2 = s.offsets[1] + s.theta0[1];
        let a3 = std::f64::consts::FRAC_PI_2 + s.lat + s.offsets[2] + s.theta0[2];
        let (s1, c1) = sin_cos(a1);
        let (s2, c2) = sin_cos(a2);
        let (s3, c3) = sin_cos(a3);
        // rz(a1) rx(a2) ry(a3) [0, 0, -g]
        let v = [s3 * s.g, 0.0, -c3 * s.g];
        let v = [v[0], c2 * v[1] + s2 * v[2], -s2 * v[1] + c2 * v[2]];
        let f = [c1 * v[0] + s1 * v[1], -s1 * v[0] + c1 * v[1], v[2]];
        let mut n = truth.sense(f);
        let row = Stream::row_key_of(key, k as u64);
        let (z0, z1) = (Stream::pair_of(row, 0), Stream::pair_of(row, 1));
        n[0] += s.sigma * z0[0];
        n[1] += s.sigma * z0[1];
        n[2] += s.sigma * z1[0];
        // compensate(N) by the held estimates, and d fa / d N.
        let mut fa = [0.0; 3];
        let mut dfa = [0.0; 3];
        for i in 0..3 {
            let u = n[i] - held.b[i];
            let root = (held.k[i] * held.k[i] + 4.0 * held.k2[i] * u).sqrt();
            let d = held.k[i] + root;
            fa[i] = 2.0 * u / d;
            dfa[i] = 2.0 / d * (1.0 - 2.0 * u * held.k2[i] / (d * root));
        }
        let fc = mul(&cinv, fa);
        let z = (fc[0] * fc[0] + fc[1] * fc[1] + fc[2] * fc[2] - g2) / (2.0 * g2);
        // The sample's sigma: the data noise through d z / d N.
        let mut var = 0.0;
        for i in 0..3 {
            let dz = (fc[0] * cinv[0][i] + fc[1] * cinv[1][i] + fc[2] * cinv[2][i]) / g2 * dfa[i];
            var += dz * dz * s.sigma * s.sigma;
        }
        let w = 1.0 / var.sqrt();
        let ph = s.w_ie * t;
        let (sw, cw) = sin_cos(ph);
        let (s2w, c2w) = sin_cos(2.0 * ph);
        let h = [1.0, cl * cw, cl * sw, cl * cl * c2w, cl * cl * s2w];
        // residual z - H x at x = 0, Jacobian -H, whitened.
        acc.push(&h.map(|x| -x * w), z * w);
    }
    estimates(acc)
}

/// The coefficients from the factor of the whitened rows (`R x + z = 0`,
/// by back substitution) and the sum of squares at the start.
fn estimates(acc: Accumulator) -> ([f64; 5], f64) {
    let f = acc.finish();
    let mut x = [0.0; 5];
    for i in (0..5).rev() {
        let row = &f.r[i * 5..(i + 1) * 5];
        let sum: f64 = row[i + 1..].iter().zip(&x[i + 1..]).map(|(r, v)| r * v).sum();
        x[i] = (-f.z[i] - sum) / row[i];
    }
    (x, f.cost)
}

/// Samples a block of [`solve_lanes`] takes at once.
const LANES: usize = 8;

/// [`solve`] in vector lanes: [`LANES`] samples at a time, each step of the
/// pass over every lane of the block (arrays the compiler vectorises, built
/// for AVX2 where the CPU has it), and the gimbal's two constant angles
/// rotated once instead of per sample. The same operations on each sample
/// as [`solve`], so the same estimates, bit for bit; the rows go into the
/// same streaming QR one by one. What a time-series pass with nothing
/// generic in it could reach on this machine.
pub fn solve_lanes(s: &Setup, truth: &Sensor, held: &Sensor) -> ([f64; 5], f64) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, as just checked.
        return unsafe { solve_lanes_avx2(s, truth, held) };
    }
    solve_lanes_in(s, truth, held)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn solve_lanes_avx2(s: &Setup, truth: &Sensor, held: &Sensor) -> ([f64; 5], f64) {
    solve_lanes_in(s, truth, held)
}

/// One value per lane.
#[inline(always)]
fn lanes(f: impl FnMut(usize) -> f64) -> [f64; LANES] {
    std::array::from_fn(f)
}

#[inline(always)]
fn solve_lanes_in(s: &Setup, truth: &Sensor, held: &Sensor) -> ([f64; 5], f64) {
    use calc::base::trig::sin_cos_lanes;
    let cl = calc::base::trig::cos(s.lat);
    let cinv = inverse(&held.c);
    let key = s.stream.key();
    let g2 = s.g * s.g;
    // rx(a2) ry(a3) [0, 0, -g]: the same in every sample.
    let (s2, c2) = sin_cos(s.offsets[1] + s.theta0[1]);
    let (s3, c3) = sin_cos(std::f64::consts::FRAC_PI_2 + s.lat + s.offsets[2] + s.theta0[2]);
    let v = [s3 * s.g, 0.0, -c3 * s.g];
    let v = [v[0], c2 * v[1] + s2 * v[2], -s2 * v[1] + c2 * v[2]];
    let mut acc = Accumulator::new(5);
    let (mut s1, mut c1, mut sw, mut cw, mut s2w, mut c2w) =
        ([0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES], [0.0; LANES]);
    let mut k0 = 0;
    while k0 < s.samples {
        let m = LANES.min(s.samples - k0);
        // Lanes past the last sample repeat it (and are not pushed).
        let row = |l: usize| (k0 + l.min(m - 1)) as u64;
        let t = lanes(|l| row(l) as f64 * s.step);
        sin_cos_lanes(&lanes(|l| -s.w_ie * t[l] + s.offsets[0] + s.theta0[0]), &mut s1, &mut c1);
        let f = [lanes(|l| c1[l] * v[0] + s1[l] * v[1]), lanes(|l| -s1[l] * v[0] + c1[l] * v[1]), [v[2]; LANES]];
        let keys: [u64; LANES] = std::array::from_fn(|l| Stream::row_key_of(key, row(l)));
        let (z0, z1) = (Stream::pairs_of(&keys, 0), Stream::pairs_of(&keys, 1));
        let noise = [lanes(|l| z0[l][0]), lanes(|l| z0[l][1]), lanes(|l| z1[l][0])];
        // sense(f) plus noise, then compensate(N) and d fa / d N, per axis.
        let (mut fa, mut dfa) = ([[0.0; LANES]; 3], [[0.0; LANES]; 3]);
        for i in 0..3 {
            let c = &truth.c[i];
            for l in 0..LANES {
                let fi = c[0] * f[0][l] + c[1] * f[1][l] + c[2] * f[2][l];
                let n = truth.k[i] * fi + truth.b[i] + truth.k2[i] * fi * fi + s.sigma * noise[i][l];
                let u = n - held.b[i];
                let root = (held.k[i] * held.k[i] + 4.0 * held.k2[i] * u).sqrt();
                let d = held.k[i] + root;
                fa[i][l] = 2.0 * u / d;
                dfa[i][l] = 2.0 / d * (1.0 - 2.0 * u * held.k2[i] / (d * root));
            }
        }
        let fc: [[f64; LANES]; 3] =
            std::array::from_fn(|i| lanes(|l| cinv[i][0] * fa[0][l] + cinv[i][1] * fa[1][l] + cinv[i][2] * fa[2][l]));
        let z = lanes(|l| (fc[0][l] * fc[0][l] + fc[1][l] * fc[1][l] + fc[2][l] * fc[2][l] - g2) / (2.0 * g2));
        let mut var = [0.0; LANES];
        for i in 0..3 {
            for l in 0..LANES {
                let dz = (fc[0][l] * cinv[0][i] + fc[1][l] * cinv[1][i] + fc[2][l] * cinv[2][i]) / g2 * dfa[i][l];
                var[l] += dz * dz * s.sigma * s.sigma;
            }
        }
        let w = lanes(|l| 1.0 / var[l].sqrt());
        let ph = lanes(|l| s.w_ie * t[l]);
        sin_cos_lanes(&ph, &mut sw, &mut cw);
        sin_cos_lanes(&lanes(|l| 2.0 * ph[l]), &mut s2w, &mut c2w);
        for l in 0..m {
            let h = [1.0, cl * cw[l], cl * sw[l], cl * cl * c2w[l], cl * cl * s2w[l]];
            acc.push(&h.map(|x| -x * w[l]), z[l] * w[l]);
        }
        k0 += m;
    }
    estimates(acc)
}
