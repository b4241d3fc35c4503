//! Small pieces the effects share: the pixels near a point, and the draws of counts and
//! positions.

use crate::rng::{uniform, unit, FoveaRng};

/// Calls `f(index, du, dv)` for every pixel of a `size`-px square image whose centre lies
/// within the box `centre +- reach` px: `index` is the pixel's row-major index, `(du, dv)` its
/// centre's offset from `centre`, px.
pub(crate) fn near(size: usize, centre: [f64; 2], reach: f64, mut f: impl FnMut(usize, f64, f64)) {
    if !(centre[0].is_finite() && centre[1].is_finite() && reach.is_finite()) {
        return;
    }
    let s = size as f64;
    let lo = |x: f64| (x - reach - 0.5).floor().clamp(0.0, s) as usize;
    let hi = |x: f64| (x + reach + 0.5).ceil().clamp(0.0, s) as usize;
    for v in lo(centre[1])..hi(centre[1]) {
        let dv = v as f64 + 0.5 - centre[1];
        for u in lo(centre[0])..hi(centre[0]) {
            f(v * size + u, u as f64 + 0.5 - centre[0], dv);
        }
    }
}

/// A count drawn uniformly from the inclusive range `[lo, hi]` (`lo` if the range is empty).
pub(crate) fn count(rng: &mut FoveaRng, range: [u32; 2]) -> usize {
    let [lo, hi] = range;
    if hi <= lo {
        return lo as usize;
    }
    let n = (hi - lo) as u64 + 1;
    (lo as u64 + ((unit(rng) * n as f64) as u64).min(n - 1)) as usize
}

/// A unit vector in a uniformly drawn direction.
pub(crate) fn direction(rng: &mut FoveaRng) -> [f64; 2] {
    let a = std::f64::consts::TAU * unit(rng);
    [a.cos(), a.sin()]
}

/// A point drawn uniformly from the unit disc.
pub(crate) fn in_unit_disc(rng: &mut FoveaRng) -> [f64; 2] {
    let r = unit(rng).sqrt();
    let d = direction(rng);
    [r * d[0], r * d[1]]
}

/// A draw from `range` as `f32`.
pub(crate) fn uniform32(rng: &mut FoveaRng, range: [f64; 2]) -> f32 {
    uniform(rng, range) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn near_visits_the_clipped_box_once_each() {
        let mut seen = vec![0; 16];
        near(4, [0.2, 3.9], 1.0, |i, du, dv| {
            seen[i] += 1;
            assert!(du.abs() <= 1.5 && dv.abs() <= 1.5, "{du} {dv}");
        });
        // Columns 0..2, rows 2..4.
        let want: Vec<usize> = (0..16)
            .map(|i| usize::from(i % 4 < 2 && i / 4 >= 2))
            .collect();
        assert_eq!(seen, want);
        near(4, [f64::NAN, 1.0], 1.0, |_, _, _| panic!("visited"));
    }

    #[test]
    fn counts_cover_their_inclusive_range() {
        let mut rng = FoveaRng::seed_from_u64(1);
        let mut hits = [0; 4];
        for _ in 0..400 {
            hits[count(&mut rng, [1, 3])] += 1;
        }
        assert_eq!(hits[0], 0);
        assert!(hits[1..].iter().all(|&h| h > 100), "{hits:?}");
        assert_eq!(count(&mut rng, [2, 2]), 2);
        for _ in 0..100 {
            let p = in_unit_disc(&mut rng);
            assert!(p[0].hypot(p[1]) <= 1.0);
        }
    }
}
