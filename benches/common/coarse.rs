//! The space-stable INS model's coarse stage written out by hand: the
//! residual r = (1 + dK) .* (C f) + b - N of the 18 positions and its
//! 54 x 14 Jacobian, the speed limit the derived ones are measured against
//! (benches `jacobian` and `coarse_trial`).

#![allow(dead_code)] // each bench uses part of it

pub const G: f64 = 9.8;
pub const N_POS: usize = 18;
pub const N_RES: usize = 3;
pub const N_FREE: usize = 14;

/// Names of the coarse stage's free parameters, in the column order the
/// hand-written Jacobian assumes.
pub const COARSE_FREE: [&str; N_FREE] = [
    "dK[x]",
    "dK[y]",
    "dK[z]",
    "b[x]",
    "b[y]",
    "b[z]",
    "beta[xz]",
    "beta[xy]",
    "beta[yz]",
    "beta[yx]",
    "beta[zy]",
    "beta[zx]",
    "theta0[2]",
    "theta0[3]",
];

/// The data the hand-written Jacobian reads for one position.
#[derive(Debug, Clone, Copy)]
pub struct Position {
    /// Gimbal angle readings t1, t2, t3.
    pub t: [f64; 3],
    /// Measured N.
    pub n: [f64; 3],
}

/// The coarse stage's parameters: free ones in [`COARSE_FREE`] order and the
/// held-fixed `theta0[1]`.
#[derive(Debug, Clone, Copy)]
pub struct CoarseParams {
    pub p: [f64; N_FREE],
    pub theta01: f64,
}

/// Hand-written residual r = (1 + dK) .* (C f) + b - N and its 3x14 Jacobian
/// for every position. `res` is 18x3, `jac` 54x14 row-major.
#[inline(never)]
pub fn hand_written(prm: &CoarseParams, pos: &[Position; N_POS], res: &mut [f64], jac: &mut [f64]) {
    let p = &prm.p;
    let k = [1.0 + p[0], 1.0 + p[1], 1.0 + p[2]];
    let b = [p[3], p[4], p[5]];
    let (bxz, bxy, byz, byx, bzy, bzx) = (p[6], p[7], p[8], p[9], p[10], p[11]);
    let (th2, th3) = (p[12], p[13]);
    // fa = C f with C = I + E.
    let c_mul =
        |v: [f64; 3]| [v[0] + bxz * v[1] - bxy * v[2], -byz * v[0] + v[1] + byx * v[2], bzy * v[0] - bzx * v[1] + v[2]];
    for (r, ps) in pos.iter().enumerate() {
        let (s1, c1) = (ps.t[0] + prm.theta01).sin_cos();
        let (s2, c2) = (ps.t[1] + th2).sin_cos();
        let (s3, c3) = (ps.t[2] + th3).sin_cos();
        // v = ry(a3) [0,0,-g], w = rx(a2) v, f = rz(a1) w; and derivatives.
        let w = [G * s3, -G * s2 * c3, -G * c2 * c3];
        let dw2 = [0.0, -G * c2 * c3, G * s2 * c3];
        let dw3 = [G * c3, G * s2 * s3, G * c2 * s3];
        let rz = |w: [f64; 3]| [c1 * w[0] + s1 * w[1], -s1 * w[0] + c1 * w[1], w[2]];
        let f = rz(w);
        let fa = c_mul(f);
        let ga2 = c_mul(rz(dw2));
        let ga3 = c_mul(rz(dw3));
        let out = &mut res[r * N_RES..(r + 1) * N_RES];
        for i in 0..N_RES {
            out[i] = k[i] * fa[i] + b[i] - ps.n[i];
        }
        let j = &mut jac[r * N_RES * N_FREE..(r + 1) * N_RES * N_FREE];
        let (kx, ky, kz) = (k[0], k[1], k[2]);
        j[..N_FREE].copy_from_slice(&[
            fa[0],
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            kx * f[1],
            -kx * f[2],
            0.0,
            0.0,
            0.0,
            0.0,
            kx * ga2[0],
            kx * ga3[0],
        ]);
        j[N_FREE..2 * N_FREE].copy_from_slice(&[
            0.0,
            fa[1],
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            -ky * f[0],
            ky * f[2],
            0.0,
            0.0,
            ky * ga2[1],
            ky * ga3[1],
        ]);
        j[2 * N_FREE..3 * N_FREE].copy_from_slice(&[
            0.0,
            0.0,
            fa[2],
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            kz * f[0],
            -kz * f[1],
            kz * ga2[2],
            kz * ga3[2],
        ]);
    }
}
