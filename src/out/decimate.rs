//! A long time series' residuals reduced for drawing while its rows
//! stream (`calc plot`, `calc report`): what the time-series panels of
//! [`crate::out::plot`] draw, with memory that does not grow with the
//! number of samples.
//!
//! The rows are cut into at most [`BUCKETS`] consecutive buckets (row `i`
//! of `n` is in bucket `i * b / n`, rounded down, for `b` buckets; the
//! count is known before the first row). Each bucket gives:
//!
//! - of the residuals, the measured and the fitted values: its smallest
//!   and its largest finite value, in row order (the first of equal ones),
//!   so that the envelope of the noise and every outlier stay visible; a
//!   series of at most `2 * BUCKETS` rows is kept whole;
//! - of the standard deviations: the largest, at the bucket's first and
//!   last time (a step curve);
//! - of the measured values, over [`MEAN_BUCKETS`] buckets: the mean, at
//!   the bucket's middle time.
//!
//! Values are kept in SI; the plot scales them to its display unit, which
//! depends on the largest magnitude, known only at the end.

use crate::study::residuals::{Component, ResidualTable};

/// At most this many buckets per series of a time series (each gives two
/// points).
pub const BUCKETS: usize = 1500;

/// Buckets of the averaged data in the lower panel of a fit plot.
pub const MEAN_BUCKETS: usize = 240;

/// Where the buckets of `n` rows cut into at most `max` end.
#[derive(Debug, Clone)]
struct Cut {
    n: usize,
    b: usize,
    k: usize,
    end: usize,
}

impl Cut {
    fn new(n: usize, max: usize) -> Cut {
        let b = n.min(max).max(1);
        Cut { n, b, k: 0, end: n / b }
    }

    /// Moves to the bucket of row `i`; whether that is a new bucket.
    fn at(&mut self, i: usize) -> bool {
        let mut new = false;
        while i >= self.end && self.k + 1 < self.b {
            self.k += 1;
            self.end = (self.k + 1) * self.n / self.b;
            new = true;
        }
        new
    }
}

/// Each bucket's smallest and largest finite value, as (time, value).
#[derive(Debug, Clone)]
pub struct MinMax {
    whole: bool,
    cut: Cut,
    lo: Option<(usize, f64, f64)>,
    hi: Option<(usize, f64, f64)>,
    points: Vec<(f64, f64)>,
}

impl MinMax {
    fn new(n: usize) -> MinMax {
        MinMax { whole: n <= 2 * BUCKETS, cut: Cut::new(n, BUCKETS), lo: None, hi: None, points: Vec::new() }
    }

    fn push(&mut self, i: usize, x: f64, v: f64) {
        if self.whole {
            if v.is_finite() {
                self.points.push((x, v));
            }
            return;
        }
        if self.cut.at(i) {
            self.flush();
        }
        if !v.is_finite() {
            return;
        }
        if self.lo.is_none_or(|(_, _, l)| v < l) {
            self.lo = Some((i, x, v));
        }
        if self.hi.is_none_or(|(_, _, h)| v > h) {
            self.hi = Some((i, x, v));
        }
    }

    fn flush(&mut self) {
        let (lo, hi) = (self.lo.take(), self.hi.take());
        let mut ks: Vec<(usize, f64, f64)> = lo.into_iter().chain(hi).collect();
        ks.sort_by_key(|p| p.0);
        ks.dedup_by_key(|p| p.0);
        self.points.extend(ks.into_iter().map(|(_, x, v)| (x, v)));
    }

    fn finish(&mut self) {
        if !self.whole {
            self.flush();
        }
    }

    /// The points, in row order.
    pub fn points(&self) -> &[(f64, f64)] {
        &self.points
    }
}

/// Each bucket's largest finite value, at its first and last time.
#[derive(Debug, Clone)]
pub struct BucketMax {
    cut: Cut,
    /// (first time, last time, largest) of the current bucket.
    cur: Option<(f64, f64, f64)>,
    points: Vec<(f64, f64)>,
}

impl BucketMax {
    fn new(n: usize) -> BucketMax {
        BucketMax { cut: Cut::new(n, BUCKETS), cur: None, points: Vec::new() }
    }

    fn push(&mut self, i: usize, x: f64, v: f64) {
        if self.cut.at(i) {
            self.flush();
        }
        let (x0, _, m) = self.cur.unwrap_or((x, x, f64::NAN));
        self.cur = Some((x0, x, if v.is_finite() { m.max(v) } else { m }));
    }

    fn flush(&mut self) {
        if let Some((x0, x1, m)) = self.cur.take()
            && m.is_finite()
        {
            self.points.extend([(x0, m), (x1, m)]);
        }
    }

    /// The step curve's corners, in row order.
    pub fn points(&self) -> &[(f64, f64)] {
        &self.points
    }
}

/// Each bucket's mean of finite values, at its middle time.
#[derive(Debug, Clone)]
pub struct BucketMean {
    cut: Cut,
    /// (first time, last time, sum, count) of the current bucket.
    cur: Option<(f64, f64, f64, usize)>,
    points: Vec<(f64, f64)>,
}

impl BucketMean {
    fn new(n: usize) -> BucketMean {
        BucketMean { cut: Cut::new(n, MEAN_BUCKETS), cur: None, points: Vec::new() }
    }

    fn push(&mut self, i: usize, x: f64, v: f64) {
        if self.cut.at(i) {
            self.flush();
        }
        let (x0, _, s, k) = self.cur.unwrap_or((x, x, 0.0, 0));
        self.cur = Some(if v.is_finite() { (x0, x, s + v, k + 1) } else { (x0, x, s, k) });
    }

    fn flush(&mut self) {
        if let Some((x0, x1, s, k)) = self.cur.take()
            && k > 0
        {
            self.points.push(((x0 + x1) / 2.0, s / k as f64));
        }
    }

    /// The means, in row order.
    pub fn points(&self) -> &[(f64, f64)] {
        &self.points
    }
}

/// What is drawn of one residual component.
#[derive(Debug, Clone)]
pub struct Track {
    pub residual: MinMax,
    pub sigma: BucketMax,
    pub measured: MinMax,
    pub fitted: MinMax,
    pub mean: BucketMean,
    /// The largest magnitude of the residuals and sigmas, and of the
    /// measured and fitted values (for the display units).
    pub largest_residual: f64,
    pub largest_value: f64,
}

/// A time series' residuals, reduced.
#[derive(Debug, Clone)]
pub struct Series {
    pub stage: usize,
    /// The pass the rows come from (0-based).
    pub pass: usize,
    pub components: Vec<Component>,
    /// Rows of the series, all of which are pushed.
    pub n: usize,
    /// The first and last finite time, s.
    pub times: (f64, f64),
    pub tracks: Vec<Track>,
    pushed: usize,
}

fn largest(acc: f64, v: f64) -> f64 {
    if v.is_finite() { acc.max(v.abs()) } else { acc }
}

impl Series {
    /// A series of `n` rows of the components of `t` (a table of no rows,
    /// or of all of them).
    pub fn new(t: &ResidualTable, n: usize) -> Series {
        let track = || Track {
            residual: MinMax::new(n),
            sigma: BucketMax::new(n),
            measured: MinMax::new(n),
            fitted: MinMax::new(n),
            mean: BucketMean::new(n),
            largest_residual: 0.0,
            largest_value: 0.0,
        };
        Series {
            stage: t.stage,
            pass: t.pass,
            components: t.components.clone(),
            n,
            times: (f64::INFINITY, f64::NEG_INFINITY),
            tracks: (0..t.n_components()).map(|_| track()).collect(),
            pushed: 0,
        }
    }

    /// The series of a whole table.
    pub fn of(t: &ResidualTable) -> Series {
        let mut s = Series::new(t, t.n_rows());
        s.push(t);
        s.finish();
        s
    }

    /// The next rows, in order.
    pub fn push(&mut self, t: &ResidualTable) {
        for k in 0..t.n_rows() {
            let i = self.pushed;
            let x = t.times[k];
            if x.is_finite() {
                self.times = (self.times.0.min(x), self.times.1.max(x));
            }
            for (c, tr) in self.tracks.iter_mut().enumerate() {
                let (r, s, m, f) = (t.residual(k, c), t.sigma(k, c), t.measured(k, c), t.fitted(k, c));
                tr.residual.push(i, x, r);
                tr.sigma.push(i, x, s);
                tr.measured.push(i, x, m);
                tr.fitted.push(i, x, f);
                tr.mean.push(i, x, m);
                tr.largest_residual = largest(largest(tr.largest_residual, r), s);
                tr.largest_value = largest(largest(tr.largest_value, m), f);
            }
            self.pushed += 1;
        }
    }

    /// After the last row.
    pub fn finish(&mut self) {
        for tr in &mut self.tracks {
            tr.residual.finish();
            tr.sigma.flush();
            tr.measured.finish();
            tr.fitted.finish();
            tr.mean.flush();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The buckets of the old whole-table decimation: `k * n / b ..`.
    fn old_buckets(n: usize, max: usize) -> Vec<std::ops::Range<usize>> {
        let b = n.min(max).max(1);
        (0..b).map(|k| (k * n / b)..((k + 1) * n / b)).filter(|r| !r.is_empty()).collect()
    }

    #[test]
    fn buckets_are_cut_where_the_whole_table_cut_them() {
        for n in [1, 7, 1499, 1500, 1501, 3001, 10_007, 123_457] {
            for max in [BUCKETS, MEAN_BUCKETS] {
                let mut cut = Cut::new(n, max);
                let mut starts = vec![0];
                for i in 1..n {
                    if cut.at(i) {
                        starts.push(i);
                    }
                }
                let want: Vec<usize> = old_buckets(n, max).iter().map(|r| r.start).collect();
                assert_eq!(starts, want, "n = {n}, max = {max}");
            }
        }
    }

    #[test]
    fn min_max_keeps_each_buckets_extremes_in_row_order() {
        // 10,000 rows in 1,500 buckets of 6 or 7: v = (i * 7919) mod 10007,
        // a permutation, so every extreme is unique.
        let n = 10_000;
        let v: Vec<f64> = (0..n).map(|i| ((i * 7919) % 10007) as f64).collect();
        let mut mm = MinMax::new(n);
        for (i, x) in v.iter().enumerate() {
            mm.push(i, i as f64, *x);
        }
        mm.finish();
        let mut want = Vec::new();
        for b in old_buckets(n, BUCKETS) {
            let lo = b.clone().min_by(|a, c| v[*a].total_cmp(&v[*c])).unwrap();
            let hi = b.clone().max_by(|a, c| v[*a].total_cmp(&v[*c])).unwrap();
            let mut ks = vec![lo, hi];
            ks.sort();
            ks.dedup();
            want.extend(ks.into_iter().map(|k| (k as f64, v[k])));
        }
        assert_eq!(mm.points(), &want[..]);
    }

    #[test]
    fn decimation_keeps_extremes_in_order() {
        let n = 10 * BUCKETS;
        let mut v: Vec<f64> = (0..n).map(|k| (k as f64 * 0.1).sin()).collect();
        v[1234] = 50.0;
        v[777] = -50.0;
        let run = || {
            let mut mm = MinMax::new(n);
            for (k, y) in v.iter().enumerate() {
                mm.push(k, k as f64, *y);
            }
            mm.finish();
            mm.points
        };
        let d = run();
        assert!(d.len() <= 2 * BUCKETS);
        assert!(d.contains(&(1234.0, 50.0)) && d.contains(&(777.0, -50.0)));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0));
        // Deterministic, and every point is a real sample.
        assert_eq!(d, run());
        assert!(d.iter().all(|(x, y)| v[*x as usize] == *y));
    }
}
