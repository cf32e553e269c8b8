//! Statistics of a finished stage that reports show: readable bases of the
//! unobservable and identifiable combinations, correlated pairs and poorly
//! determined estimates, and each parameter's sensitivity of the measured
//! channels. The numbers are computed here so that `out::report` only formats.

use crate::base::fmt::short_num;
use crate::lang::model::Model;
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct PoorlyDetermined {
    pub name: String,
    /// sigma / (sigma with every other estimate known), >= 1.
    pub inflation: f64,
    /// The estimate it is most correlated with, and that correlation.
    pub partner: Option<Correlation>,
}

/// Sigma inflation above which an estimate counts as poorly determined:
/// its uncertainty is ten times what the data would give it alone (a
/// variance inflation factor of 100).
pub const POOR_INFLATION: f64 = 10.0;

/// An estimate closer than this many sigmas to its parameter's declared
/// initial value is one the data do not tell from it (a two-sided test at
/// about 5 %).
pub const NEAR_INITIAL: f64 = 2.0;

#[derive(Debug, Clone, Serialize)]
pub struct Term {
    pub name: String,
    pub weight: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Unobservable {
    /// A direction in parameter space (display units, largest weight 1)
    /// along which the data do not change.
    pub combination: Vec<Term>,
    pub text: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Correlation {
    pub a: String,
    pub b: String,
    pub rho: f64,
}

/// How much each parameter moves the channel the model's `equivalent CH in
/// S` names: the largest |d CH / d parameter| over the rows of stage S, at
/// the truth (channel units per SI), with the channel's `show` unit. `None`
/// when the model declares no equivalent.
pub fn sensitivities(model: &Model) -> Option<(Vec<f64>, crate::base::units::Unit)> {
    use crate::lang::ir::Input;
    let (channel, si) = model.simulate.equivalent?;
    let stage = &model.stages[si];
    let truth = model.truth_values();
    let rows = crate::engine::data::noise_free_rows(model, stage, &truth, None).ok()?;
    let tape = crate::engine::data::channel_tape(model, stage, &[], &vec![0.0; model.controls.len()]).ok()?;
    let cols: Vec<Input> = (0..model.slots.len()).map(Input::Param).collect();
    let plan = crate::engine::tape::jac::Plan::new(&tape, &cols);
    let mut ws = crate::engine::tape::jac::Workspace::default();
    let mut out = vec![0.0; tape.n_outputs()];
    let mut jac = vec![0.0; tape.n_outputs() * cols.len()];
    let mut sens = vec![0.0f64; cols.len()];
    // The tape's outputs are the stage's channels in order; keep the named one's.
    let at = stage.channels.iter().position(|c| *c == channel)?;
    let first: usize = tape.output_lens[..at].iter().sum();
    let outputs = first..first + tape.output_lens[at];
    for row in &rows.rows {
        let inputs: Vec<f64> = tape
            .inputs
            .iter()
            .map(|i| match i {
                Input::Param(s) => truth[*s],
                Input::Control(c) => row.controls[*c],
                Input::Time => row.time,
                _ => f64::NAN,
            })
            .collect();
        plan.eval(&mut ws, &inputs, &mut out, &mut jac);
        for (k, s) in sens.iter_mut().enumerate() {
            for o in outputs.clone() {
                *s = s.max(jac[o * cols.len() + k].abs());
            }
        }
    }
    Some((sens, model.channels[channel].show.clone()))
}

/// Correlated pairs and poorly determined estimates from a covariance.
/// The inflation of estimate k is sqrt(C_kk (C^-1)_kk): how much larger its
/// sigma is than if all the others were known. It does not depend on units.
/// Parameters marked in `unobservable` (in a direction the data do not
/// see, which a gauge resolved) are left out of the poorly determined:
/// their sigma is the gauge's, their inflation infinite or, after
/// rounding, any large number.
pub fn determination(
    cov: &[f64],
    names: &[String],
    unobservable: &[bool],
) -> (Vec<Correlation>, Vec<PoorlyDetermined>) {
    let n = names.len();
    if n == 0 || cov.len() != n * n {
        return (Vec::new(), Vec::new());
    }
    let rho = |i: usize, j: usize| cov[i * n + j] / (cov[i * n + i] * cov[j * n + j]).sqrt();
    let mut correlated = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let r = rho(i, j);
            if r.abs() > 0.9 {
                correlated.push(Correlation { a: names[i].clone(), b: names[j].clone(), rho: r });
            }
        }
    }
    // Invert the correlation matrix of the observable ones (better
    // conditioned than the covariance when units differ by orders of
    // magnitude): (R^-1)_kk = C_kk (C^-1)_kk.
    let seen: Vec<usize> = (0..n).filter(|k| !unobservable.get(*k).copied().unwrap_or(false)).collect();
    let m = seen.len();
    let corr = nalgebra::DMatrix::from_fn(m, m, |i, j| if i == j { 1.0 } else { rho(seen[i], seen[j]) });
    let Some(inv) = corr.try_inverse() else { return (correlated, Vec::new()) };
    let poorly = (0..m)
        .filter_map(|i| {
            let k = seen[i];
            let inflation = inv[(i, i)].max(0.0).sqrt();
            if !inflation.is_finite() || inflation <= POOR_INFLATION {
                return None;
            }
            let partner = (0..n)
                .filter(|j| *j != k)
                .max_by(|a, b| rho(k, *a).abs().total_cmp(&rho(k, *b).abs()))
                .map(|j| Correlation { a: names[k].clone(), b: names[j].clone(), rho: rho(k, j) });
            Some(PoorlyDetermined { name: names[k].clone(), inflation, partner })
        })
        .collect();
    (correlated, poorly)
}

/// Null-space directions (SI) in display units, brought to reduced row
/// echelon form so that each direction involves as few parameters as
/// possible: `beta[xz] + beta[yz]` rather than a rotated mixture.
pub fn readable_basis(null: &[Vec<f64>], scales: &[f64]) -> Vec<Vec<f64>> {
    let mut m: Vec<Vec<f64>> = null.iter().map(|v| v.iter().zip(scales).map(|(x, s)| x / s).collect()).collect();
    let (k, n) = (m.len(), scales.len());
    let mut row = 0;
    for col in 0..n {
        if row == k {
            break;
        }
        // Each remaining row measured against its own largest entry, so
        // that directions of different sizes are treated alike.
        for r in m.iter_mut().skip(row) {
            let big = r.iter().map(|x| x.abs()).fold(0.0, f64::max);
            if big > 0.0 {
                r.iter_mut().for_each(|x| *x /= big);
            }
        }
        // Pivot: the largest entry of this column among the remaining rows.
        let p = (row..k).max_by(|a, b| m[*a][col].abs().total_cmp(&m[*b][col].abs())).unwrap_or(row);
        if m[p][col].abs() <= 1e-2 {
            continue;
        }
        m.swap(row, p);
        let piv = m[row][col];
        for x in m[row].iter_mut() {
            *x /= piv;
        }
        let pivot_row = m[row].clone();
        for (r, mr) in m.iter_mut().enumerate().take(k) {
            if r != row {
                let f = mr[col];
                if f != 0.0 {
                    for (x, p) in mr.iter_mut().zip(&pivot_row).take(n) {
                        *x -= f * p;
                    }
                }
            }
        }
        row += 1;
    }
    m
}

/// The linear combinations (weights over the parameters in display units)
/// that no unobservable direction changes: what the data determine, in
/// reduced row echelon form. Empty when nothing is unobservable.
pub fn identifiable_basis(null: &[Vec<f64>], scales: &[f64]) -> Vec<Vec<f64>> {
    let n = scales.len();
    if null.is_empty() || n == 0 {
        return Vec::new();
    }
    // Functional c on display values p_k = x_k / scale_k is unchanged along
    // v when sum_k c_k v_k / scale_k = 0.
    let rows: Vec<Vec<f64>> = null.iter().map(|v| v.iter().zip(scales).map(|(x, s)| x / s).collect()).collect();
    let k = rows.len();
    let m = k.max(n);
    let mut a = vec![0.0; m * n];
    for (i, r) in rows.iter().enumerate() {
        a[i * n..(i + 1) * n].copy_from_slice(r);
    }
    let Some((_, s, v)) = crate::engine::solve::linalg::svd(&a, m, n) else { return Vec::new() };
    let smax = s.first().copied().unwrap_or(0.0);
    let r = s.iter().filter(|x| **x > 1e-9 * smax).count();
    // Basis of the annihilator: right singular vectors beyond the rank,
    // passed as "SI" with unit scales so the echelon form is in display units.
    let basis: Vec<Vec<f64>> = (r..n).map(|j| (0..n).map(|i| v[i * n + j]).collect()).collect();
    readable_basis(&basis, &vec![1.0; n])
}

/// A direction, cleaned: weights scaled so the largest is 1, entries below
/// 1 % of it dropped. `scales` converts SI to display units (empty: the
/// direction is already in display units).
pub fn combination(v: &[f64], scales: &[f64], names: &[String]) -> Unobservable {
    let w: Vec<f64> = if scales.is_empty() { v.to_vec() } else { v.iter().zip(scales).map(|(x, s)| x / s).collect() };
    let big = w.iter().map(|x| x.abs()).fold(0.0, f64::max);
    let lead = w.iter().find(|x| x.abs() >= 1e-2 * big).copied().unwrap_or(1.0);
    // Sign: first kept entry positive.
    let norm = if lead < 0.0 { -big } else { big };
    let terms: Vec<Term> = w
        .iter()
        .zip(names)
        .filter(|(x, _)| x.abs() >= 1e-2 * big)
        .map(|(x, n)| Term { name: n.clone(), weight: round_weight(x / norm) })
        .collect();
    let mut text = String::new();
    for (i, t) in terms.iter().enumerate() {
        let (sign, mag) = if t.weight < 0.0 { ("-", -t.weight) } else { ("+", t.weight) };
        if i == 0 {
            if sign == "-" {
                text.push('-');
            }
        } else {
            text.push_str(&format!(" {sign} "));
        }
        if (mag - 1.0).abs() < 5e-4 {
            text.push_str(&t.name);
        } else {
            text.push_str(&format!("{} {}", short_num(mag), t.name));
        }
    }
    Unobservable { combination: terms, text }
}

fn round_weight(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

#[cfg(test)]
mod tests {
    /// A gauge-resolved pair (a = -b exactly: a singular block) and an
    /// observable pair correlated at 0.999: only the second is poorly
    /// determined, with the inflation 1 / sqrt(1 - 0.999^2) = 22.37 of a
    /// 2 x 2 correlation matrix (first principles).
    #[test]
    fn the_unobservable_are_not_poorly_determined() {
        let r = 0.999;
        #[rustfmt::skip]
        let cov = [
            1.0, -1.0, 0.0, 0.0,
            -1.0, 1.0, 0.0, 0.0,
            0.0, 0.0, 4.0, 2.0 * r,
            0.0, 0.0, 2.0 * r, 1.0,
        ];
        let names: Vec<String> = ["a", "b", "c", "d"].iter().map(|s| s.to_string()).collect();
        let (correlated, poorly) = super::determination(&cov, &names, &[true, true, false, false]);
        assert_eq!(correlated.len(), 2, "{correlated:?}");
        let got: Vec<&str> = poorly.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(got, ["c", "d"]);
        let want = 1.0 / (1.0 - r * r).sqrt();
        assert!(poorly.iter().all(|p| (p.inflation - want).abs() < 1e-9 * want), "{poorly:?}");
    }

    #[test]
    fn echelon_form_of_two_mixed_directions() {
        // Two null directions mixed: (gx + a dxy) and (gy - a dyx), a = 0.32.
        let a = 0.3211;
        let v1 = [1.0, 0.0, a, 0.0];
        let v2 = [0.0, 1.0, 0.0, -a];
        let mix = |p: f64, q: f64| -> Vec<f64> { (0..4).map(|i| p * v1[i] + q * v2[i]).collect() };
        let b = super::readable_basis(&[mix(0.8, 0.6), mix(-0.6, 0.8)], &[1.0; 4]);
        let names: Vec<String> = ["gx", "gy", "dxy", "dyx"].iter().map(|s| s.to_string()).collect();
        let t: Vec<String> = b.iter().map(|v| super::combination(v, &[], &names).text).collect();
        assert_eq!(t, vec!["gx + 0.3211 dxy", "gy - 0.3211 dyx"]);
    }
}
