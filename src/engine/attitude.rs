//! Attitude integration: the frame rotation accumulated over samples of an
//! angular rate, with its exact derivatives with respect to the parameters
//! the rate depends on.
//!
//! The moving frame's attitude is a unit quaternion `q` (Hamilton
//! convention, scalar first) that turns the moving frame at time `t` into
//! the frame at the first sample: `q' = q (x) [0, w] / 2`, with `w` the rate
//! in the moving frame's own axes. Between samples `i` and `i + 1` the rate
//! is taken as linear in time, and one classical Runge-Kutta step (rates
//! `w_i`, `(w_i + w_{i+1}) / 2` twice, `w_{i+1}`) advances `q`, which is
//! then normalised: imu_tk's integrator. The step is exact to fourth order
//! for that piecewise-linear rate (local error O(h^5)); for a constant rate
//! the only error is RK4's truncation of the exponential,
//! `(|w| h / 2)^5 / 120` per step.
//!
//! The result is the passive matrix of the language (`rx`, `rot`):
//! coordinates at the last sample = `C *` coordinates at the first. For a
//! constant rate `w` about a fixed axis for a time `T` it is
//! `rot(w / |w|, |w| T)`.
//!
//! Derivatives are those of the discrete integrator itself (forward mode:
//! every stage of every step carries one tangent per parameter), so that
//! they agree with finite differences of what is computed, not of the ODE.

/// One rate sample and its derivatives: `dw[j]` is `d w / d p_j`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rate<'a> {
    pub w: [f64; 3],
    pub dw: &'a [[f64; 3]],
}

/// An integration in progress over samples fed in time order.
#[derive(Debug, Clone)]
pub struct Integrator {
    q: [f64; 4],
    dq: Vec<[f64; 4]>,
    /// The previous sample: its time, rate and rate derivatives.
    prev: Option<(f64, [f64; 3], Vec<[f64; 3]>)>,
    // Scratch for one step (no allocation per sample).
    dk: [Vec<[f64; 4]>; 4],
    dwm: Vec<[f64; 3]>,
}

/// `q (x) [0, w] / 2`.
fn deriv(q: &[f64; 4], w: &[f64; 3]) -> [f64; 4] {
    let [a, b, c, d] = *q;
    let [x, y, z] = *w;
    [
        0.5 * (-b * x - c * y - d * z),
        0.5 * (a * x + c * z - d * y),
        0.5 * (a * y - b * z + d * x),
        0.5 * (a * z + b * y - c * x),
    ]
}

fn axpy(q: &[f64; 4], h: f64, k: &[f64; 4]) -> [f64; 4] {
    [q[0] + h * k[0], q[1] + h * k[1], q[2] + h * k[2], q[3] + h * k[3]]
}

fn add(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3]]
}

impl Integrator {
    /// Starts at the identity, with `n` parameters to differentiate by.
    pub fn new(n: usize) -> Integrator {
        Integrator {
            q: [1.0, 0.0, 0.0, 0.0],
            dq: vec![[0.0; 4]; n],
            prev: None,
            dk: std::array::from_fn(|_| vec![[0.0; 4]; n]),
            dwm: vec![[0.0; 3]; n],
        }
    }

    /// Feeds the sample at time `t`: one step from the previous sample.
    pub fn push(&mut self, t: f64, rate: Rate) {
        let n = self.dq.len();
        if let Some((t0, w0, dw0)) = self.prev.take() {
            let h = t - t0;
            let w1 = rate.w;
            let wm = [(w0[0] + w1[0]) * 0.5, (w0[1] + w1[1]) * 0.5, (w0[2] + w1[2]) * 0.5];
            for ((m, a), b) in self.dwm.iter_mut().zip(&dw0).zip(rate.dw) {
                *m = [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5, (a[2] + b[2]) * 0.5];
            }
            let q = self.q;
            let q1 = q;
            let k1 = deriv(&q1, &w0);
            let q2 = axpy(&q, 0.5 * h, &k1);
            let k2 = deriv(&q2, &wm);
            let q3 = axpy(&q, 0.5 * h, &k2);
            let k3 = deriv(&q3, &wm);
            let q4 = axpy(&q, h, &k3);
            let k4 = deriv(&q4, &w1);
            // Tangents: the right-hand side is bilinear in (q, w).
            let [dk1, dk2, dk3, dk4] = &mut self.dk;
            for j in 0..n {
                let dq = self.dq[j];
                dk1[j] = add(deriv(&dq, &w0), deriv(&q1, &dw0[j]));
                dk2[j] = add(deriv(&axpy(&dq, 0.5 * h, &dk1[j]), &wm), deriv(&q2, &self.dwm[j]));
                dk3[j] = add(deriv(&axpy(&dq, 0.5 * h, &dk2[j]), &wm), deriv(&q3, &self.dwm[j]));
                dk4[j] = add(deriv(&axpy(&dq, h, &dk3[j]), &w1), deriv(&q4, &rate.dw[j]));
            }
            let s = h / 6.0;
            let mut qn = [0.0; 4];
            for i in 0..4 {
                qn[i] = q[i] + s * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            let norm = qn.iter().map(|x| x * x).sum::<f64>().sqrt();
            let unit = qn.map(|x| x / norm);
            for j in 0..n {
                let mut d = [0.0; 4];
                for i in 0..4 {
                    d[i] = self.dq[j][i] + s * (dk1[j][i] + 2.0 * dk2[j][i] + 2.0 * dk3[j][i] + dk4[j][i]);
                }
                // d(q / |q|) = (dq - u (u . dq)) / |q|
                let along: f64 = (0..4).map(|i| unit[i] * d[i]).sum();
                self.dq[j] = std::array::from_fn(|i| (d[i] - unit[i] * along) / norm);
            }
            self.q = unit;
            self.prev = Some((t, w1, dw0));
        } else {
            self.prev = Some((t, rate.w, vec![[0.0; 3]; n]));
        }
        if let Some((_, _, dw)) = &mut self.prev {
            dw.copy_from_slice(rate.dw);
        }
    }

    /// The passive rotation so far, without derivatives.
    pub fn current(&self) -> [f64; 9] {
        passive(&self.q)
    }

    /// The passive rotation so far (row-major, 9 entries) and its
    /// derivatives (`out_d[j]` is `d C / d p_j`).
    pub fn matrix(&self, out: &mut [f64], out_d: &mut [[f64; 9]]) {
        out.copy_from_slice(&passive(&self.q));
        for (o, dq) in out_d.iter_mut().zip(&self.dq) {
            *o = passive_tangent(&self.q, dq);
        }
    }
}

/// The passive matrix of unit quaternion `q`: the transpose of its active
/// rotation.
fn passive(q: &[f64; 4]) -> [f64; 9] {
    let [a, b, c, d] = *q;
    [
        1.0 - 2.0 * (c * c + d * d),
        2.0 * (b * c + a * d),
        2.0 * (b * d - a * c),
        2.0 * (b * c - a * d),
        1.0 - 2.0 * (b * b + d * d),
        2.0 * (c * d + a * b),
        2.0 * (b * d + a * c),
        2.0 * (c * d - a * b),
        1.0 - 2.0 * (b * b + c * c),
    ]
}

/// The directional derivative of [`passive`] at `q` along `dq`.
fn passive_tangent(q: &[f64; 4], dq: &[f64; 4]) -> [f64; 9] {
    let [a, b, c, d] = *q;
    let [da, db, dc, dd] = *dq;
    [
        -4.0 * (c * dc + d * dd),
        2.0 * (db * c + b * dc + da * d + a * dd),
        2.0 * (db * d + b * dd - da * c - a * dc),
        2.0 * (db * c + b * dc - da * d - a * dd),
        -4.0 * (b * db + d * dd),
        2.0 * (dc * d + c * dd + da * b + a * db),
        2.0 * (db * d + b * dd + da * c + a * dc),
        2.0 * (dc * d + c * dd - da * b - a * db),
        -4.0 * (b * db + c * dc),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The language's passive `rot(u, a) = cos a I + (1 - cos a) u u' - sin a skew(u)`.
    fn rot(u: [f64; 3], a: f64) -> [f64; 9] {
        let (s, c) = a.sin_cos();
        let skew = [0.0, -u[2], u[1], u[2], 0.0, -u[0], -u[1], u[0], 0.0];
        std::array::from_fn(|k| {
            let (i, j) = (k / 3, k % 3);
            let eye = if i == j { c } else { 0.0 };
            eye + (1.0 - c) * u[i] * u[j] - s * skew[k]
        })
    }

    fn integrate(rates: &[[f64; 3]], h: f64) -> [f64; 9] {
        let mut it = Integrator::new(0);
        for (i, w) in rates.iter().enumerate() {
            it.push(i as f64 * h, Rate { w: *w, dw: &[] });
        }
        let mut m = [0.0; 9];
        it.matrix(&mut m, &mut []);
        m
    }

    /// Closed form: a constant rate about a fixed axis turns the frame by
    /// rot(u, |w| T). 0.5 rad/s about (1, 2, 2)/3 for 3.14 s at 100 Hz:
    /// RK4's truncation is (0.0025)^5 / 120 per step, 1e-15 over the run.
    #[test]
    fn constant_rate_is_rot() {
        let u = [1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0];
        let w = u.map(|x| 0.5 * x);
        let h = 0.01;
        let rates = vec![w; 315];
        let got = integrate(&rates, h);
        let want = rot(u, 0.5 * 314.0 * h);
        for k in 0..9 {
            assert!((got[k] - want[k]).abs() < 1e-12, "{k}: {} vs {}", got[k], want[k]);
        }
    }

    /// A single sample, or none, is no motion.
    #[test]
    fn one_sample_is_identity() {
        let got = integrate(&[[1.0, 2.0, 3.0]], 0.01);
        assert_eq!(got, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    }

    /// Turning +90 deg about z and then +90 deg about x: the passive
    /// matrices compose right to left, rx(90) * rz(90).
    #[test]
    fn sequence_composes() {
        let h = 0.001;
        let rate = std::f64::consts::FRAC_PI_2; // 90 deg in 1 s
        // A step between samples of different axes would mix them: hold
        // still for a step between the two turns.
        let mut rates = vec![[0.0, 0.0, rate]; 1001];
        rates.push([0.0; 3]);
        rates.push([0.0; 3]);
        rates.extend(vec![[rate, 0.0, 0.0]; 1001]);
        let got = integrate(&rates, h);
        // The linear ramps into and out of the stop add h/2 * rate to
        // each turn.
        let lost = 0.5 * h * rate;
        let z = rot([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2 + lost);
        let x = rot([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2 + lost);
        let mut want = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                want[i * 3 + j] = (0..3).map(|k| x[i * 3 + k] * z[k * 3 + j]).sum();
            }
        }
        for k in 0..9 {
            assert!((got[k] - want[k]).abs() < 1e-9, "{k}: {} vs {}", got[k], want[k]);
        }
    }
}
