//! Summary statistics and the bootstrap: means, percentiles (numpy's default, linear
//! interpolation between order statistics) and 95% percentile-bootstrap intervals over
//! episodes, drawn from a seeded RNG.
//!
//! The resamples are drawn once ([`resamples`]) and shared by every policy and metric, so the
//! intervals of two policies come from the same resampled episode sets (a paired bootstrap,
//! which the test scenes being shared by all policies makes meaningful).

use crate::rng::FoveaRng;
use rand::RngExt;

/// Arithmetic mean; None for no values.
pub(crate) fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// The `q`-th percentile (`q` in [0, 100]) with linear interpolation between the closest
/// ranks, as `numpy.percentile(values, q)`; None for no values. NaNs are a caller bug (they sort
/// last and so bias the result): filter them first.
pub(crate) fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    Some(percentile_sorted(&v, q))
}

fn percentile_sorted(v: &[f64], q: f64) -> f64 {
    let pos = (q / 100.0).clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// `count` resamples of `n` items drawn uniformly with replacement (item indices).
pub(crate) fn resamples(n: usize, count: usize, rng: &mut FoveaRng) -> Vec<Vec<usize>> {
    (0..count)
        .map(|_| {
            (0..n)
                .map(|_| rng.random_range(0..n as u64) as usize)
                .collect()
        })
        .collect()
}

/// `[2.5th, 97.5th percentile]` of the defined, finite values of a statistic over bootstrap
/// resamples; None when there is none.
pub(crate) fn interval95(values: impl IntoIterator<Item = Option<f64>>) -> Option<[f64; 2]> {
    let mut values: Vec<f64> = values
        .into_iter()
        .flatten()
        .filter(|x| x.is_finite())
        .collect();
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    Some([
        percentile_sorted(&values, 2.5),
        percentile_sorted(&values, 97.5),
    ])
}

/// A paired bootstrap of `f(a, b)` (a difference or a ratio of one metric of two policies): the
/// point value from the full sets, the 95% interval from `f` on each resample, where `a_r[i]`
/// and `b_r[i]` were measured on the same resampled episodes. Resamples where either is
/// undefined are left out.
pub(crate) fn paired(
    a: Option<f64>,
    b: Option<f64>,
    a_r: &[Option<f64>],
    b_r: &[Option<f64>],
    f: fn(f64, f64) -> f64,
) -> (Option<f64>, Option<[f64; 2]>) {
    let point = a.zip(b).map(|(a, b)| f(a, b));
    let ci = interval95(
        a_r.iter()
            .zip(b_r)
            .map(|(a, b)| a.zip(*b).map(|(a, b)| f(a, b))),
    );
    (point.filter(|x| x.is_finite()), ci)
}

/// McNemar's exact test of two classifiers on the same frames: `b` frames only the first got
/// right, `c` only the second. The two-sided p-value of `min(b, c)` under Binomial(b + c, 1/2),
/// `min(1, 2 P(X <= min(b, c)))`, as statsmodels' `mcnemar(table, exact=True)`; 1 when the two
/// never disagree. Summed in log space, so thousands of discordant frames do not underflow.
pub(crate) fn mcnemar_exact(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k_max = b.min(c);
    // ln P(X = k) = ln C(n, k) - n ln 2, stepped from k = 0.
    let mut ln_pmf = -(n as f64) * std::f64::consts::LN_2;
    let mut ln_cdf = ln_pmf;
    for k in 0..k_max {
        ln_pmf += ((n - k) as f64).ln() - ((k + 1) as f64).ln();
        let (hi, lo) = if ln_cdf > ln_pmf {
            (ln_cdf, ln_pmf)
        } else {
            (ln_pmf, ln_cdf)
        };
        ln_cdf = hi + (lo - hi).exp().ln_1p();
    }
    (2.0 * ln_cdf.exp()).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::episode_rng;

    /// Values from scipy.stats.binomtest(min(b, c), b + c, 0.5).pvalue (two-sided; symmetric
    /// at p = 1/2, so equal to statsmodels' exact McNemar).
    #[test]
    fn mcnemar_matches_the_exact_binomial_test() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        // binomtest(0, 5): 2 * 0.5^5 = 0.0625
        assert!((mcnemar_exact(5, 0) - 0.0625).abs() < 1e-12);
        // binomtest(2, 12): 2 * (1 + 12 + 66) / 4096 = 0.03857421875
        assert!((mcnemar_exact(2, 10) - 0.038_574_218_75).abs() < 1e-12);
        assert_eq!(mcnemar_exact(10, 2), mcnemar_exact(2, 10));
        // 3,000 discordant frames, 1,450 against 1,550: finite and between 0 and 1 (scipy:
        // 0.070669...), where 0.5^3000 alone underflows.
        let p = mcnemar_exact(1450, 1550);
        assert!((p - 0.070_669_044_811_757_74).abs() < 1e-9, "{p}");
    }

    /// The 95% percentile-bootstrap interval `[2.5th, 97.5th percentile]` of `stat` over the
    /// resamples. Resamples on which the statistic is undefined (None) are left out; None when it
    /// is undefined on all of them.
    fn bootstrap_ci(
        resamples: &[Vec<usize>],
        stat: impl Fn(&[usize]) -> Option<f64>,
    ) -> Option<[f64; 2]> {
        interval95(resamples.iter().map(|r| stat(r)))
    }

    #[test]
    fn percentiles_match_numpy() {
        // numpy.percentile([1, 2, 3, 4], [0, 25, 50, 95, 100]) = [1, 1.75, 2.5, 3.85, 4].
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 25.0), Some(1.75));
        assert_eq!(percentile(&v, 50.0), Some(2.5));
        assert!((percentile(&v, 95.0).unwrap() - 3.85).abs() < 1e-12);
        assert_eq!(percentile(&v, 100.0), Some(4.0));
        assert_eq!(percentile(&[7.0], 95.0), Some(7.0));
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(mean(&[1.0, 2.0, 6.0]), Some(3.0));
        assert_eq!(mean(&[]), None);
    }

    #[test]
    fn a_paired_interval_is_narrower_than_the_gap_between_unpaired_ones() {
        // Two policies on the same 40 episodes: b is a plus a constant 0.1 plus small noise, and
        // the episodes vary a lot. Unpaired, their intervals overlap; paired, the difference's
        // interval is tight around 0.1 and excludes 0.
        let a: Vec<f64> = (0..40).map(|i| (i % 9) as f64).collect();
        let b: Vec<f64> = a
            .iter()
            .enumerate()
            .map(|(i, x)| x + 0.1 + 0.01 * (i % 3) as f64)
            .collect();
        let r = resamples(40, 400, &mut episode_rng(2, "boot", 0));
        let m = |v: &[f64], idx: &[usize]| mean(&idx.iter().map(|&i| v[i]).collect::<Vec<_>>());
        let a_r: Vec<Option<f64>> = r.iter().map(|idx| m(&a, idx)).collect();
        let b_r: Vec<Option<f64>> = r.iter().map(|idx| m(&b, idx)).collect();
        let (d, ci) = paired(mean(&b), mean(&a), &b_r, &a_r, |x, y| x - y);
        // 0.1 plus the noise's mean, 0.01 x (13 x 1 + 13 x 2) / 40.
        assert!((d.unwrap() - (0.1 + 0.01 * 39.0 / 40.0)).abs() < 1e-9);
        let [lo, hi] = ci.unwrap();
        assert!(lo > 0.1 && hi < 0.12, "[{lo}, {hi}]");
        let ia = interval95(a_r.iter().copied()).unwrap();
        let ib = interval95(b_r.iter().copied()).unwrap();
        assert!(ib[0] < ia[1], "the unpaired intervals overlap");
        let (ratio, _) = paired(Some(2.0), Some(4.0), &[], &[], |x, y| x / y);
        assert_eq!(ratio, Some(0.5));
        assert_eq!(
            paired(None, Some(1.0), &[], &[], |x, y| x - y),
            (None, None)
        );
    }

    #[test]
    fn bootstrap_is_seeded_and_brackets_the_mean() {
        let data: Vec<f64> = (0..40).map(|i| (i % 7) as f64).collect();
        let stat = |idx: &[usize]| mean(&idx.iter().map(|&i| data[i]).collect::<Vec<_>>());
        let r1 = resamples(data.len(), 500, &mut episode_rng(1, "boot", 0));
        let r2 = resamples(data.len(), 500, &mut episode_rng(1, "boot", 0));
        assert_eq!(r1, r2, "same seed, same resamples");
        let [lo, hi] = bootstrap_ci(&r1, stat).unwrap();
        let m = mean(&data).unwrap();
        assert!(lo < m && m < hi, "{lo} < {m} < {hi}");
        // Standard error of the mean is about 2 / sqrt(40) = 0.32: the interval is ~ +-0.6.
        assert!(hi - lo > 0.6 && hi - lo < 1.8, "width {}", hi - lo);
        // A constant statistic gives a point interval; an undefined one none.
        assert_eq!(bootstrap_ci(&r1, |_| Some(2.0)), Some([2.0, 2.0]));
        assert_eq!(bootstrap_ci(&r1, |_| None), None);
    }
}
