//! Fast deterministic sensor noise: a wyrand generator indexing a table of standard-normal
//! quantiles. Three Box-Muller draws per pixel would cost more than the rest of the frame;
//! one 64-bit wyrand step yields three 12-bit table indices, one per channel.

use std::sync::OnceLock;

/// Table size (a power of two: indices are 12-bit fields of one random word).
const TABLE_BITS: u32 = 12;
const TABLE_LEN: usize = 1 << TABLE_BITS;

/// The standard-normal quantiles at `(i + 0.5) / TABLE_LEN`: a table whose uniform sampling is
/// an exact discretised N(0, 1) (mean 0, variance within 0.3% of 1, tails to about 3.6 sigma).
fn gaussian_table() -> &'static [f32; TABLE_LEN] {
    static TABLE: OnceLock<Box<[f32; TABLE_LEN]>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = Box::new([0f32; TABLE_LEN]);
        for (i, x) in t.iter_mut().enumerate() {
            *x = inverse_normal_cdf((i as f64 + 0.5) / TABLE_LEN as f64) as f32;
        }
        t
    })
}

/// Acklam's rational approximation of the standard-normal quantile (relative error < 1.2e-9).
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    const P_LOW: f64 = 0.024_25;
    if p < P_LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - P_LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A per-episode stream of Gaussian noise triples.
#[derive(Debug, Clone)]
pub(crate) struct NoiseSource {
    state: u64,
    table: &'static [f32; TABLE_LEN],
}

impl NoiseSource {
    /// A stream seeded from the episode's RNG.
    pub(crate) fn new(seed: u64) -> Self {
        NoiseSource {
            state: seed,
            table: gaussian_table(),
        }
    }

    /// wyrand: one multiply per 64 random bits, passes BigCrush/PractRand.
    #[inline(always)]
    fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0xA076_1D64_78BD_642F);
        let t = (self.state as u128).wrapping_mul((self.state ^ 0xE703_7ED1_A0B4_28DB) as u128);
        ((t >> 64) as u64) ^ (t as u64)
    }

    /// Three independent standard-normal draws (from one random word).
    #[inline(always)]
    pub(crate) fn triple(&mut self) -> [f32; 3] {
        let w = self.next_u64();
        let mask = (TABLE_LEN - 1) as u64;
        [
            self.table[(w & mask) as usize],
            self.table[((w >> TABLE_BITS) & mask) as usize],
            self.table[((w >> (2 * TABLE_BITS)) & mask) as usize],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_known_values() {
        assert!(inverse_normal_cdf(0.5).abs() < 1e-12);
        assert!((inverse_normal_cdf(0.975) - 1.959_963_985).abs() < 1e-7);
        assert!((inverse_normal_cdf(0.01) + 2.326_347_874).abs() < 1e-7);
    }

    #[test]
    fn noise_is_standard_normal_and_deterministic() {
        let mut a = NoiseSource::new(42);
        let n = 30_000;
        let (mut s, mut s2) = (0f64, 0f64);
        for _ in 0..n {
            for x in a.triple() {
                s += x as f64;
                s2 += (x as f64).powi(2);
            }
        }
        let m = s / (3 * n) as f64;
        let var = s2 / (3 * n) as f64 - m * m;
        assert!(m.abs() < 0.02, "mean {m}");
        assert!((var - 1.0).abs() < 0.03, "var {var}");
        let (mut b, mut c) = (NoiseSource::new(42), NoiseSource::new(43));
        let first = b.triple();
        assert_eq!(first, NoiseSource::new(42).triple());
        assert_ne!(first, c.triple());
    }
}
