//! Seeded randomness. Every draw in fovea comes from an RNG derived here from the pipeline seed,
//! a named stream (which part of the program draws) and the episode index, never from the clock
//! or from thread order, so a run is the same whatever the thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The RNG type used everywhere.
pub(crate) type FoveaRng = ChaCha8Rng;

/// SplitMix64 finaliser: a bijective mixer with good avalanche.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Stable 64-bit hash of a stream name (FNV-1a), independent of Rust's hasher.
fn stream_id(stream: &str) -> u64 {
    stream.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01B3)
    })
}

/// Seed for one (pipeline seed, stream, episode) triple.
pub(crate) fn derive_seed(seed: u64, stream: &str, episode: u64) -> u64 {
    mix64(mix64(seed ^ mix64(stream_id(stream))) ^ episode)
}

/// The RNG of one episode for one named stream (e.g. `"scene"`, `"render"`, `"behaviour"`).
pub(crate) fn episode_rng(seed: u64, stream: &str, episode: u64) -> FoveaRng {
    FoveaRng::seed_from_u64(derive_seed(seed, stream, episode))
}

/// A uniform draw in `[lo, hi]` (returns `lo` when the range is empty).
pub(crate) fn uniform(rng: &mut impl Rng, range: [f64; 2]) -> f64 {
    let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    range[0] + (range[1] - range[0]) * u
}

/// A uniform draw in `[0, 1)`.
pub(crate) fn unit(rng: &mut impl Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// A standard normal draw (Box-Muller; one of the pair is discarded for simplicity).
pub(crate) fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1 = 1.0 - unit(rng); // (0, 1]
    let u2 = unit(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_and_episodes_get_distinct_seeds() {
        let a = derive_seed(7, "scene", 0);
        assert_ne!(a, derive_seed(7, "scene", 1));
        assert_ne!(a, derive_seed(7, "render", 0));
        assert_ne!(a, derive_seed(8, "scene", 0));
        assert_eq!(a, derive_seed(7, "scene", 0));
    }

    #[test]
    fn gaussian_has_unit_variance() {
        let mut rng = episode_rng(1, "test", 0);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| gaussian(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
}
