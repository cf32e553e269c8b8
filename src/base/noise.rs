//! Counter-based white noise.
//!
//! Every simulated sample's noise is a pure function of
//! `(seed, stage, trial, pass, row, component)`: a SplitMix64-style mix of
//! those counters gives two independent uniforms, and the Box-Muller
//! transform two independent standard normals (components `2k`, `2k+1`). No generator state is carried from one
//! sample to the next, so results do not depend on evaluation order or on
//! the number of threads, and any sample can be regenerated on its own
//! (time series are simulated on the fly, never stored).

/// Identifies one stream of samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Stream {
    pub seed: u64,
    pub stage: u64,
    pub trial: u64,
    pub pass: u64,
}

impl Stream {
    /// A standard normal variate for `(row, component)` of this stream.
    pub fn normal(&self, row: u64, component: u64) -> f64 {
        self.pair(row, component / 2)[(component % 2) as usize]
    }

    /// The two independent standard normals of components `2k` and
    /// `2k + 1` of `row`: one Box-Muller transform yields both (cosine and
    /// sine branch), so callers that walk components in order pay one
    /// logarithm and one `sin_cos` per two samples.
    pub fn pair(&self, row: u64, k: u64) -> [f64; 2] {
        Self::pair_of(self.row_key(row), k)
    }

    /// The key of `row`, which every pair of the row derives from: a caller
    /// drawing several pairs of one row computes it once.
    pub fn row_key(&self, row: u64) -> u64 {
        Self::row_key_of(self.key(), row)
    }

    /// The key of the stream, which every row's key derives from: a caller
    /// drawing many rows computes it once.
    pub fn key(&self) -> u64 {
        mix(mix(mix(mix(self.seed ^ 0x9E37_79B9_7F4A_7C15) ^ self.stage) ^ self.trial) ^ self.pass)
    }

    /// [`Stream::row_key`] of `row` in the stream whose [`Stream::key`] is
    /// `key`.
    pub fn row_key_of(key: u64, row: u64) -> u64 {
        mix(key ^ row)
    }

    /// [`Stream::pair`] `k` of the row whose [`Stream::row_key`] is `key`.
    pub fn pair_of(key: u64, k: u64) -> [f64; 2] {
        Self::pairs_of(&[key], k)[0]
    }

    /// [`Stream::pair_of`] `k` of `N` rows at once (the same values): the
    /// rows' transforms are independent, so their sines and cosines are
    /// computed in vector lanes and their chains of arithmetic overlap.
    #[inline(always)]
    pub fn pairs_of<const N: usize>(keys: &[u64; N], k: u64) -> [[f64; 2]; N] {
        let (mut r, mut angle) = ([0.0; N], [0.0; N]);
        for l in 0..N {
            let a = mix(keys[l] ^ (2 * k + 1).wrapping_mul(0xD1B5_4A32_D192_ED03));
            let b = mix(a ^ 0x8CB9_2BA7_2F3D_8DD7);
            // Uniforms in (0, 1]: the top 53 bits, shifted off zero.
            let u1 = ((a >> 11) as f64 + 1.0) * (1.0 / 9_007_199_254_740_992.0);
            let u2 = (b >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0);
            r[l] = (-2.0 * u1.ln()).sqrt();
            angle[l] = std::f64::consts::TAU * u2;
        }
        let (mut s, mut c) = ([0.0; N], [0.0; N]);
        crate::base::trig::sin_cos_lanes(&angle, &mut s, &mut c);
        std::array::from_fn(|l| [r[l] * c[l], r[l] * s[l]])
    }
}

/// The normals of one row drawn component by component, as
/// [`Stream::normal`] gives them: each Box-Muller pair is transformed once
/// for its two components (a triad's three components cost two transforms,
/// not three), and the row's key is computed once.
#[derive(Debug, Clone, Copy)]
pub struct RowNormals {
    key: u64,
    /// The last pair drawn and its index.
    last: Option<(u64, [f64; 2])>,
}

impl RowNormals {
    /// The row whose [`Stream::row_key`] is `key`.
    pub fn of(key: u64) -> RowNormals {
        RowNormals { key, last: None }
    }

    /// [`Stream::normal`] of `component`.
    pub fn get(&mut self, component: u64) -> f64 {
        let k = component / 2;
        let pair = match self.last {
            Some((at, pair)) if at == k => pair,
            _ => {
                let pair = Stream::pair_of(self.key, k);
                self.last = Some((k, pair));
                pair
            }
        };
        pair[(component % 2) as usize]
    }
}

/// SplitMix64's finaliser: a bijective mix of 64 bits.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// First principles: mean 0, variance 1, no lag-1 correlation, and
    /// different streams are uncorrelated.
    #[test]
    fn normal_moments() {
        let s = Stream { seed: 7, stage: 1, trial: 0, pass: 0 };
        let t = Stream { seed: 7, stage: 2, trial: 0, pass: 0 };
        let n = 200_000;
        let (mut m, mut v, mut c, mut x) = (0.0, 0.0, 0.0, 0.0);
        let mut prev = s.normal(0, 0);
        for k in 0..n {
            let a = s.normal(k, 0);
            m += a;
            v += a * a;
            c += a * prev;
            x += a * t.normal(k, 0);
            prev = a;
        }
        let n = n as f64;
        // 5 standard errors: 5 / sqrt(n) = 0.011.
        assert!((m / n).abs() < 0.011);
        assert!((v / n - 1.0).abs() < 0.016);
        assert!((c / n).abs() < 0.011);
        assert!((x / n).abs() < 0.011);
        assert_eq!(s.normal(42, 1), s.normal(42, 1));
        assert_ne!(s.normal(42, 1), s.normal(42, 2));
    }

    /// A row's normals drawn in any order of components, repeats included,
    /// are [`Stream::normal`]'s, bit for bit.
    #[test]
    fn row_normals_are_the_stream_normals() {
        let s = Stream { seed: 5, stage: 1, trial: 3, pass: 0 };
        for row in [0, 1, 17, 1 << 40] {
            let mut r = RowNormals::of(Stream::row_key_of(s.key(), row));
            for c in [0, 1, 2, 2, 5, 4, 3, 0, 9, 8, 8] {
                assert_eq!(r.get(c).to_bits(), s.normal(row, c).to_bits(), "row {row}, component {c}");
            }
        }
    }

    /// The sine and cosine branches of one transform are independent
    /// (first principles: Box-Muller), and `normal` reads the same values.
    #[test]
    fn pair_components_independent() {
        let s = Stream { seed: 3, stage: 0, trial: 1, pass: 0 };
        let n = 200_000;
        let (mut c, mut v1) = (0.0, 0.0);
        for k in 0..n {
            let [a, b] = s.pair(k, 5);
            assert_eq!(a, s.normal(k, 10));
            assert_eq!(b, s.normal(k, 11));
            c += a * b;
            v1 += b * b;
        }
        let n = n as f64;
        assert!((c / n).abs() < 0.011);
        assert!((v1 / n - 1.0).abs() < 0.016);
    }

    /// Rows drawn four at a time get what each row gets alone, bit for bit,
    /// and the stream's key gives every row's key.
    #[test]
    fn rows_drawn_together_get_their_own_values() {
        let s = Stream { seed: 11, stage: 2, trial: 7, pass: 1 };
        for row in (0..4000).step_by(4) {
            let keys: [u64; 4] = std::array::from_fn(|l| Stream::row_key_of(s.key(), row + l as u64));
            assert_eq!(keys[0], s.row_key(row));
            for k in 0..3 {
                let together = Stream::pairs_of(&keys, k);
                for (l, z) in together.iter().enumerate() {
                    let alone = s.pair(row + l as u64, k);
                    assert_eq!(z.map(f64::to_bits), alone.map(f64::to_bits), "row {row} + {l}, pair {k}");
                }
            }
        }
    }
}
