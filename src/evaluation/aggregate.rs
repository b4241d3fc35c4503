//! Aggregates over training seeds in the manner of rliable (Agarwal et al. 2021, "Deep RL at the
//! Edge of the Statistical Precipice"; the `rliable` library's `metrics.py` and `library.py`):
//! the mean and the interquartile mean (IQM), stratified-bootstrap 95% intervals, the
//! probability of improvement and performance profiles.
//!
//! One training run's variance is the larger part of an RL result's uncertainty, so a policy is
//! described by [`Scores`]: `scores[seed][scene]`, the score of the network trained with seed
//! `seed` on held-out scene `scene`, every seed playing the same scenes. rliable's "runs" are
//! our training seeds and its "tasks" our scenes; a *run* below is one (seed, scene) score.
//!
//! **What the bootstrap resamples** ([`Bootstrap`]): each replicate draws the scenes with
//! replacement (one draw per replicate, the same for every policy with that many scenes, so
//! comparisons are paired over scenes: rliable's `task_bootstrap=True`) and, for each policy
//! independently, its seeds with replacement (rliable's `StratifiedIndependentBootstrap`: two
//! policies' seed `k`s are unrelated trainings). A drawn seed brings its whole row: rliable
//! draws runs independently within each task, which fits a suite where every task's runs are
//! separate trainings, but here one seed's network plays every scene, so its scores across the
//! scenes are dependent and only whole rows keep that dependence (drawing per scene would
//! average the seed effect away and give too narrow an interval). Intervals are the percentile
//! method's `[2.5th, 97.5th]` percentiles of the replicates (numpy's linear interpolation, as
//! `arch`'s `conf_int(method="percentile")` that rliable calls).
//!
//! Everything is a pure function of its inputs and the bootstrap's seed: the draws come from
//! `crate::rng` streams [`SCENE_STREAM`] and [`SEED_STREAM`]`/<policy>`, indexed by replicate.

use super::stats::{interval95, mean};
use crate::rng::{episode_rng, FoveaRng};
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// The RNG stream of each replicate's scene draw (episode index = replicate).
pub(crate) const SCENE_STREAM: &str = "aggregate-bootstrap-scenes";
/// The prefix of a policy's seed-draw stream, `aggregate-bootstrap-seeds/<policy>`: a policy's
/// intervals do not depend on which other policies it is aggregated or compared with.
pub(crate) const SEED_STREAM: &str = "aggregate-bootstrap-seeds";

/// Input the aggregates cannot be computed from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum AggregateError {
    #[error("no training seeds")]
    NoSeeds,
    #[error("seed 0 has no scene scores")]
    NoScenes,
    #[error("seed {seed} has {got} scene scores, seed 0 has {expected}")]
    Ragged {
        seed: usize,
        got: usize,
        expected: usize,
    },
    #[error("seed {seed}, scene {scene}: score {value} is not a finite number")]
    NotFinite {
        seed: usize,
        scene: usize,
        value: f64,
    },
    #[error("the policies were scored on {x} and {y} scenes; a comparison needs the same scenes")]
    SceneMismatch { x: usize, y: usize },
    #[error("a bootstrap needs at least one replicate")]
    NoReplicates,
    #[error("a performance profile needs at least one threshold")]
    NoThresholds,
    #[error("threshold {index} is {value}, not a finite number")]
    BadThreshold { index: usize, value: f64 },
}

/// Which way a metric improves: strict accuracy rises, centring error (mm) falls. Means, IQMs
/// and their intervals do not depend on it; the probability of improvement and the performance
/// profile do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum Orientation {
    HigherIsBetter,
    LowerIsBetter,
}

impl Orientation {
    /// Whether score `a` is strictly better than `b`.
    fn better(self, a: f64, b: f64) -> bool {
        match self {
            Orientation::HigherIsBetter => a > b,
            Orientation::LowerIsBetter => a < b,
        }
    }
}

/// What the mean and IQM are taken over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum Basis {
    /// Every (seed, scene) score, rliable's `aggregate_iqm` (`trim_mean(scores, 0.25,
    /// axis=None)`): the IQM trims the best and worst quarter of single runs.
    Runs,
    /// Each seed's mean over the scenes: the IQM trims whole training runs (the best and
    /// worst quarter of seeds), so one failed training counts as one value, not as many scenes.
    SeedMeans,
}

/// One policy's scores, training seed by scene (row-major), checked to be rectangular,
/// non-empty and finite.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Scores {
    seeds: usize,
    scenes: usize,
    values: Vec<f64>,
}

impl Scores {
    /// `rows[seed][scene]`; every seed must have scored the same number of scenes (the same
    /// scenes in the same order, which the caller guarantees).
    pub(crate) fn new(rows: &[Vec<f64>]) -> Result<Self, AggregateError> {
        let first = rows.first().ok_or(AggregateError::NoSeeds)?;
        let scenes = first.len();
        if scenes == 0 {
            return Err(AggregateError::NoScenes);
        }
        let mut values = Vec::with_capacity(rows.len() * scenes);
        for (seed, row) in rows.iter().enumerate() {
            if row.len() != scenes {
                return Err(AggregateError::Ragged {
                    seed,
                    got: row.len(),
                    expected: scenes,
                });
            }
            if let Some((scene, &value)) = row.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(AggregateError::NotFinite { seed, scene, value });
            }
            values.extend_from_slice(row);
        }
        Ok(Scores {
            seeds: rows.len(),
            scenes,
            values,
        })
    }

    pub(crate) fn seeds(&self) -> usize {
        self.seeds
    }

    pub(crate) fn scenes(&self) -> usize {
        self.scenes
    }

    /// Every run's score, seed by seed.
    pub(crate) fn runs(&self) -> &[f64] {
        &self.values
    }

    fn row(&self, seed: usize) -> &[f64] {
        &self.values[seed * self.scenes..(seed + 1) * self.scenes]
    }

    /// Each seed's mean over the scenes (the per-seed table's column).
    pub(crate) fn seed_means(&self) -> Vec<f64> {
        (0..self.seeds)
            .map(|s| self.row(s).iter().sum::<f64>() / self.scenes as f64)
            .collect()
    }

    /// The scores of the drawn seeds (whole rows) on the drawn scenes.
    fn resample(&self, seeds: &[usize], scenes: &[usize]) -> Scores {
        let values = seeds
            .iter()
            .flat_map(|&s| {
                scenes
                    .iter()
                    .map(move |&c| self.values[s * self.scenes + c])
            })
            .collect();
        Scores {
            seeds: seeds.len(),
            scenes: scenes.len(),
            values,
        }
    }

    fn values_of(&self, basis: Basis) -> Vec<f64> {
        match basis {
            Basis::Runs => self.values.clone(),
            Basis::SeedMeans => self.seed_means(),
        }
    }
}

/// scipy's `trim_mean(values, proportion)`: sort, cut `int(proportion * n)` values from each
/// end (rounded down, so 5 values at 0.25 lose one each side and 3 values none), average the
/// rest. None for no values or a proportion that leaves none (scipy gives NaN or raises there;
/// the IQM's 0.25 leaves at least one of any non-empty set).
pub(crate) fn trim_mean(values: &[f64], proportion: f64) -> Option<f64> {
    let n = values.len();
    let cut = (proportion * n as f64).floor() as usize;
    if 2 * cut >= n {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    mean(&v[cut..n - cut])
}

/// The interquartile mean: the 25% trimmed mean (rliable's `aggregate_iqm`).
pub(crate) fn iqm(values: &[f64]) -> Option<f64> {
    trim_mean(values, 0.25)
}

/// The seeded draws of a stratified bootstrap (see the module doc for what is resampled).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Bootstrap {
    seed: u64,
    reps: usize,
}

impl Bootstrap {
    /// `reps` replicates drawn from `seed` (rliable's default is 50 000 for intervals, 2 000
    /// for profiles).
    pub(crate) fn new(seed: u64, reps: usize) -> Result<Self, AggregateError> {
        if reps == 0 {
            return Err(AggregateError::NoReplicates);
        }
        Ok(Bootstrap { seed, reps })
    }

    pub(crate) fn reps(&self) -> usize {
        self.reps
    }

    /// Replicate `rep`'s scene indices: a function of the seed, `rep` and the count only, so
    /// every policy scored on these scenes gets the same draw.
    fn scene_draw(&self, rep: usize, scenes: usize) -> Vec<usize> {
        draw(
            &mut episode_rng(self.seed, SCENE_STREAM, rep as u64),
            scenes,
        )
    }

    /// Replicate `rep`'s seed indices for `policy`, independent of every other policy's.
    fn seed_draw(&self, policy: &str, rep: usize, seeds: usize) -> Vec<usize> {
        let stream = format!("{SEED_STREAM}/{policy}");
        draw(&mut episode_rng(self.seed, &stream, rep as u64), seeds)
    }

    /// `policy`'s scores in replicate `rep`.
    fn replicate(&self, policy: &str, scores: &Scores, rep: usize) -> Scores {
        scores.resample(
            &self.seed_draw(policy, rep, scores.seeds),
            &self.scene_draw(rep, scores.scenes),
        )
    }

    /// The 95% percentile interval of `stat` over the replicates of `policy`'s scores.
    fn interval(&self, policy: &str, scores: &Scores, stat: impl Fn(&Scores) -> f64) -> [f64; 2] {
        ci95((0..self.reps).map(|rep| stat(&self.replicate(policy, scores, rep))))
    }
}

/// `n` indices in `0..n` drawn uniformly with replacement.
fn draw(rng: &mut FoveaRng, n: usize) -> Vec<usize> {
    (0..n)
        .map(|_| rng.random_range(0..n as u64) as usize)
        .collect()
}

/// `[2.5th, 97.5th percentile]` of replicate values, all finite (means and fractions of finite
/// scores) and at least one ([`Bootstrap::new`] refuses zero replicates).
fn ci95(values: impl Iterator<Item = f64>) -> [f64; 2] {
    interval95(values.map(Some)).expect("a bootstrap has at least one finite replicate")
}

/// One policy's mean and IQM with their stratified-bootstrap 95% intervals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Aggregate {
    /// What the mean and IQM are over.
    pub basis: Basis,
    pub mean: f64,
    pub iqm: f64,
    pub mean_ci: [f64; 2],
    pub iqm_ci: [f64; 2],
    /// Each seed's mean over the scenes, in seed order (the per-seed table).
    pub seed_means: Vec<f64>,
    pub seeds: usize,
    pub scenes: usize,
    pub reps: usize,
}

/// `policy`'s mean and IQM over `basis`, with intervals from `boot`. (The mean is the same on
/// both bases, all seeds having the same scenes; the IQM is not.)
pub(crate) fn aggregate(
    policy: &str,
    scores: &Scores,
    basis: Basis,
    boot: &Bootstrap,
) -> Aggregate {
    let stat = |f: fn(&[f64]) -> Option<f64>| {
        move |s: &Scores| f(&s.values_of(basis)).expect("scores are never empty")
    };
    let (mean_of, iqm_of) = (stat(mean), stat(iqm));
    Aggregate {
        basis,
        mean: mean_of(scores),
        iqm: iqm_of(scores),
        mean_ci: boot.interval(policy, scores, mean_of),
        iqm_ci: boot.interval(policy, scores, iqm_of),
        seed_means: scores.seed_means(),
        seeds: scores.seeds,
        scenes: scores.scenes,
        reps: boot.reps,
    }
}

/// rliable's `probability_of_improvement` with scenes as tasks: for each scene, the
/// Mann-Whitney U of X's seeds' scores against Y's, over `n_x * n_y` (the chance that a random
/// X training beats a random Y training there, a tie counting one half), averaged over the
/// scenes. rliable sets a task whose two score vectors are equal to 0.5; the count gives 0.5
/// there already. Seeds' counts may differ (the servo, which is not trained, has one).
pub(crate) fn probability_of_improvement(
    x: &Scores,
    y: &Scores,
    orientation: Orientation,
) -> Result<f64, AggregateError> {
    if x.scenes != y.scenes {
        return Err(AggregateError::SceneMismatch {
            x: x.scenes,
            y: y.scenes,
        });
    }
    let pairs = (x.seeds * y.seeds) as f64;
    let per_scene = |c: usize| {
        let mut u = 0.0;
        for i in 0..x.seeds {
            for j in 0..y.seeds {
                let (a, b) = (x.values[i * x.scenes + c], y.values[j * y.scenes + c]);
                if orientation.better(a, b) {
                    u += 1.0;
                } else if a == b {
                    u += 0.5;
                }
            }
        }
        u / pairs
    };
    Ok((0..x.scenes).map(per_scene).sum::<f64>() / x.scenes as f64)
}

/// The probability that policy X improves on policy Y, with its 95% interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Improvement {
    pub p: f64,
    pub ci: [f64; 2],
    pub reps: usize,
}

/// [`probability_of_improvement`] of `x` over `y` (each a policy's name and scores), the
/// interval from replicates that share the scene draw and draw each policy's seeds apart.
pub(crate) fn improvement(
    x: (&str, &Scores),
    y: (&str, &Scores),
    orientation: Orientation,
    boot: &Bootstrap,
) -> Result<Improvement, AggregateError> {
    let p = probability_of_improvement(x.1, y.1, orientation)?;
    let replicate = |rep| {
        let (xr, yr) = (boot.replicate(x.0, x.1, rep), boot.replicate(y.0, y.1, rep));
        probability_of_improvement(&xr, &yr, orientation)
    };
    let values = (0..boot.reps)
        .map(replicate)
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Improvement {
        p,
        ci: ci95(values.into_iter()),
        reps: boot.reps,
    })
}

/// A performance profile (rliable's score distribution, `create_performance_profile` with
/// `use_score_distribution=True`): at each threshold tau, the fraction of runs better than
/// tau (score > tau, or < tau when lower is better), with its 95% band.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Profile {
    pub orientation: Orientation,
    pub thresholds: Vec<f64>,
    pub fractions: Vec<f64>,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub reps: usize,
}

/// `policy`'s performance profile at `thresholds` (in the metric's unit), bands from `boot`.
pub(crate) fn profile(
    policy: &str,
    scores: &Scores,
    thresholds: &[f64],
    orientation: Orientation,
    boot: &Bootstrap,
) -> Result<Profile, AggregateError> {
    if thresholds.is_empty() {
        return Err(AggregateError::NoThresholds);
    }
    if let Some((index, &value)) = thresholds.iter().enumerate().find(|(_, t)| !t.is_finite()) {
        return Err(AggregateError::BadThreshold { index, value });
    }
    let replicates: Vec<Vec<f64>> = (0..boot.reps)
        .map(|rep| {
            fractions(
                boot.replicate(policy, scores, rep).runs(),
                thresholds,
                orientation,
            )
        })
        .collect();
    let bands: Vec<[f64; 2]> = (0..thresholds.len())
        .map(|t| ci95(replicates.iter().map(|r| r[t])))
        .collect();
    Ok(Profile {
        orientation,
        thresholds: thresholds.to_vec(),
        fractions: fractions(scores.runs(), thresholds, orientation),
        lower: bands.iter().map(|b| b[0]).collect(),
        upper: bands.iter().map(|b| b[1]).collect(),
        reps: boot.reps,
    })
}

/// The fraction of `runs` strictly better than each threshold.
fn fractions(runs: &[f64], thresholds: &[f64], orientation: Orientation) -> Vec<f64> {
    let mut v = runs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    let count = |tau: f64| match orientation {
        Orientation::HigherIsBetter => v.len() - v.partition_point(|&x| x <= tau),
        Orientation::LowerIsBetter => v.partition_point(|&x| x < tau),
    };
    thresholds
        .iter()
        .map(|&tau| count(tau) as f64 / n)
        .collect()
}

/// `points` thresholds evenly spaced from the lowest to the highest run score of all
/// `policies`, so that the profiles of one figure share an axis (one point: the lowest, as numpy's `linspace`).
pub(crate) fn profile_thresholds(policies: &[&Scores], points: usize) -> Vec<f64> {
    let all = policies.iter().flat_map(|s| s.runs().iter().copied());
    let (lo, hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    if points == 0 || !lo.is_finite() {
        return Vec::new();
    }
    let step = if points > 1 {
        (hi - lo) / (points - 1) as f64
    } else {
        0.0
    };
    // The last is the highest exactly (as numpy's linspace), not lo + (hi - lo) rounded.
    (0..points)
        .map(|k| {
            if k > 0 && k + 1 == points {
                hi
            } else {
                lo + step * k as f64
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(rows: &[&[f64]]) -> Scores {
        Scores::new(&rows.iter().map(|r| r.to_vec()).collect::<Vec<_>>()).unwrap()
    }

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    /// Policy X: 3 seeds by 5 scenes; Y: 4 seeds on the same scenes (ties with X included).
    fn x() -> Scores {
        scores(&[
            &[0.90, 0.75, 0.80, 0.95, 0.60],
            &[0.85, 0.70, 0.80, 0.90, 0.65],
            &[0.40, 0.95, 0.85, 0.70, 0.75],
        ])
    }

    fn y() -> Scores {
        scores(&[
            &[0.80, 0.75, 0.70, 0.90, 0.60],
            &[0.85, 0.60, 0.75, 0.95, 0.50],
            &[0.70, 0.80, 0.80, 0.85, 0.55],
            &[0.90, 0.65, 0.65, 0.80, 0.70],
        ])
    }

    #[test]
    fn trimmed_means_follow_scipy() {
        // IQM of 1..8: cut 2 each side, mean of 3, 4, 5, 6.
        let one_to_eight: Vec<f64> = (1..=8).map(f64::from).collect();
        assert_eq!(iqm(&one_to_eight), Some(4.5));
        // Odd sizes round the cut down, as scipy.stats.trim_mean(v, 0.25): 5 values lose one
        // each side (3.0), 7 values one (7.2, not the 5.0 of cutting two), 3 values none.
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 100.0]), Some(3.0));
        close(iqm(&[0.0, 1.0, 2.0, 3.0, 10.0, 20.0, 100.0]).unwrap(), 7.2);
        assert_eq!(iqm(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(iqm(&[7.0]), Some(7.0));
        assert_eq!(iqm(&[]), None);
        // Half of two values cut from each side leaves nothing.
        assert_eq!(trim_mean(&[1.0, 2.0], 0.5), None);
        assert_eq!(trim_mean(&[1.0, 2.0, 9.0], 0.4), Some(2.0));
    }

    #[test]
    fn point_estimates_match_numpy_scipy_and_rliable() {
        // Expected values from a Python one-off (numpy 2.4.6, scipy 1.17.1) on the matrices of
        // x() and y(): X.mean(), scipy.stats.trim_mean(X, 0.25, axis=None), X.mean(axis=1) and
        // trim_mean of those; rliable.metrics.probability_of_improvement's formula (per scene,
        // scipy.stats.mannwhitneyu(X[:, m], Y[:, m], alternative='greater') U / (n_x n_y), 0.5
        // for equal columns, averaged); np.mean(X > tau) and np.mean(X < tau); and trim_mean
        // of X[np.ix_([2, 0, 2], [1, 1, 4, 0, 3])].
        let (x, y) = (x(), y());
        assert_eq!((x.seeds(), x.scenes(), y.seeds()), (3, 5, 4));
        let boot = Bootstrap::new(1, 1).unwrap();
        let ax = aggregate("x", &x, Basis::Runs, &boot);
        close(ax.mean, 0.7699999999999999);
        close(ax.iqm, 0.7888888888888889);
        let ay = aggregate("y", &y, Basis::Runs, &boot);
        close(ay.mean, 0.74);
        close(ay.iqm, 0.7449999999999999);
        for (got, want) in ax.seed_means.iter().zip([0.8, 0.7799999999999999, 0.73]) {
            close(*got, want);
        }
        close(aggregate("x", &x, Basis::SeedMeans, &boot).iqm, 0.77);
        close(aggregate("y", &y, Basis::SeedMeans, &boot).iqm, 0.74);
        let higher = Orientation::HigherIsBetter;
        close(
            probability_of_improvement(&x, &y, higher).unwrap(),
            0.6833333333333333,
        );
        close(
            probability_of_improvement(&y, &x, higher).unwrap(),
            0.31666666666666665,
        );
        let lower = Orientation::LowerIsBetter;
        close(
            probability_of_improvement(&x, &y, lower).unwrap(),
            0.31666666666666665,
        );
        let taus = [0.5, 0.7, 0.8, 0.9];
        let above = [
            0.9333333333333333,
            0.6666666666666666,
            0.4,
            0.13333333333333333,
        ];
        let below = [
            0.06666666666666667,
            0.2,
            0.4666666666666667,
            0.7333333333333333,
        ];
        for (got, want) in fractions(x.runs(), &taus, higher).iter().zip(above) {
            close(*got, want);
        }
        for (got, want) in fractions(x.runs(), &taus, lower).iter().zip(below) {
            close(*got, want);
        }
        let r = x.resample(&[2, 0, 2], &[1, 1, 4, 0, 3]);
        assert_eq!(r.row(1), [0.75, 0.75, 0.60, 0.90, 0.95]);
        close(iqm(r.runs()).unwrap(), 0.8);
        // rliable's own metrics_test.py: IQM 1.5 and 2, P(x > y) = 1/3.
        let rx = scores(&[&[1.0, 2.0], &[2.0, 2.0], &[1.0, 1.0], &[2.0, 1.0]]);
        let ry = scores(&[&[1.0, 1.0], &[2.0, 2.0], &[3.0, 3.0]]);
        assert_eq!(iqm(rx.runs()), Some(1.5));
        assert_eq!(iqm(ry.runs()), Some(2.0));
        close(
            probability_of_improvement(&rx, &ry, higher).unwrap(),
            1.0 / 3.0,
        );
    }

    #[test]
    fn improvement_is_one_for_dominance_and_one_half_for_identical_policies() {
        let low = scores(&[&[0.1, 0.2, 0.3], &[0.2, 0.1, 0.0]]);
        let high = scores(&[&[0.5, 0.6, 0.4], &[0.9, 0.8, 0.7], &[0.5, 0.5, 0.5]]);
        let (higher, lower) = (Orientation::HigherIsBetter, Orientation::LowerIsBetter);
        assert_eq!(probability_of_improvement(&high, &low, higher), Ok(1.0));
        assert_eq!(probability_of_improvement(&low, &high, higher), Ok(0.0));
        // A centring error: the low scores are the better ones.
        assert_eq!(probability_of_improvement(&low, &high, lower), Ok(1.0));
        assert_eq!(probability_of_improvement(&high, &high, higher), Ok(0.5));
        assert_eq!(probability_of_improvement(&high, &high, lower), Ok(0.5));
        let boot = Bootstrap::new(3, 200).unwrap();
        let dominant = improvement(("high", &high), ("low", &low), higher, &boot).unwrap();
        assert_eq!((dominant.p, dominant.ci), (1.0, [1.0, 1.0]));
        // Under one name the two draws are the same: every replicate is a tie.
        let same = improvement(("a", &high), ("a", &high), higher, &boot).unwrap();
        assert_eq!((same.p, same.ci), (0.5, [0.5, 0.5]));
        // Drawn apart, the seeds of the two copies differ: the interval spreads around 0.5.
        let apart = improvement(("a", &high), ("b", &high), higher, &boot).unwrap();
        assert!(apart.ci[0] < 0.5 && 0.5 < apart.ci[1], "{:?}", apart.ci);
    }

    #[test]
    fn scenes_are_drawn_once_for_both_policies_of_a_comparison() {
        // One seed each, Y 0.01 below X on every scene and the scenes far apart: only a shared
        // scene draw keeps X ahead in every replicate.
        let xs: Vec<f64> = (0..12).map(|c| f64::from(c) / 10.0).collect();
        let ys: Vec<f64> = xs.iter().map(|v| v - 0.01).collect();
        let (x, y) = (scores(&[&xs]), scores(&[&ys]));
        let boot = Bootstrap::new(5, 300).unwrap();
        let up = improvement(("x", &x), ("y", &y), Orientation::HigherIsBetter, &boot).unwrap();
        assert_eq!((up.p, up.ci), (1.0, [1.0, 1.0]));
    }

    #[test]
    fn a_drawn_seed_brings_its_whole_row() {
        // Seed 0 scores 0 on every scene, seed 1 scores 1: a replicate's mean is 0, 1/2 or 1
        // (two seeds drawn whole); drawing seeds per scene would give other means, near 1/2.
        let s = scores(&[&[0.0; 20], &[1.0; 20]]);
        let boot = Bootstrap::new(9, 200).unwrap();
        for rep in 0..boot.reps() {
            let m = mean(boot.replicate("p", &s, rep).runs()).unwrap();
            assert!([0.0, 0.5, 1.0].contains(&m), "replicate {rep}: {m}");
        }
        assert_eq!(aggregate("p", &s, Basis::Runs, &boot).mean_ci, [0.0, 1.0]);
    }

    #[test]
    fn intervals_contain_the_point_estimates_and_are_seeded() {
        let (x, y) = (x(), y());
        let boot = Bootstrap::new(11, 500).unwrap();
        for basis in [Basis::Runs, Basis::SeedMeans] {
            let a = aggregate("x", &x, basis, &boot);
            assert!(a.mean_ci[0] <= a.mean && a.mean <= a.mean_ci[1], "{a:?}");
            assert!(a.iqm_ci[0] <= a.iqm && a.iqm <= a.iqm_ci[1], "{a:?}");
            assert!(a.mean_ci[0] < a.mean_ci[1], "{a:?}");
            assert_eq!((a.seeds, a.scenes, a.reps), (3, 5, 500));
            assert_eq!(
                a,
                aggregate("x", &x, basis, &boot),
                "same seed, same result"
            );
        }
        // Another seed, other draws.
        let other = Bootstrap::new(12, 500).unwrap();
        let draws = |b: &Bootstrap| -> Vec<Scores> {
            (0..b.reps()).map(|rep| b.replicate("x", &x, rep)).collect()
        };
        assert_ne!(draws(&boot), draws(&other));
        let higher = Orientation::HigherIsBetter;
        let imp = improvement(("x", &x), ("y", &y), higher, &boot).unwrap();
        assert!(imp.ci[0] <= imp.p && imp.p <= imp.ci[1], "{imp:?}");
        assert_eq!(
            imp,
            improvement(("x", &x), ("y", &y), higher, &boot).unwrap()
        );
        let taus = profile_thresholds(&[&x, &y], 9);
        let prof = profile("x", &x, &taus, Orientation::LowerIsBetter, &boot).unwrap();
        for (t, tau) in taus.iter().enumerate() {
            let (lo, f, hi) = (prof.lower[t], prof.fractions[t], prof.upper[t]);
            assert!(lo <= f && f <= hi, "tau {tau}: {lo} {f} {hi}");
        }
        assert_eq!(
            prof,
            profile("x", &x, &taus, Orientation::LowerIsBetter, &boot).unwrap()
        );
    }

    #[test]
    fn profiles_fall_or_rise_with_the_threshold() {
        let (x, y) = (x(), y());
        let taus = profile_thresholds(&[&x, &y], 5);
        // The lowest run is 0.40 (X), the highest 0.95: steps of 0.1375.
        close(taus[0], 0.40);
        assert_eq!(taus[4], 0.95);
        close(taus[1], 0.5375);
        let boot = Bootstrap::new(2, 100).unwrap();
        let up = profile("x", &x, &taus, Orientation::HigherIsBetter, &boot).unwrap();
        assert!(up.fractions.windows(2).all(|w| w[0] >= w[1]), "{up:?}");
        // Above the lowest score, all but it; above the highest, none.
        close(up.fractions[0], 14.0 / 15.0);
        assert_eq!(up.fractions[4], 0.0);
        let down = profile("x", &x, &taus, Orientation::LowerIsBetter, &boot).unwrap();
        assert!(down.fractions.windows(2).all(|w| w[0] <= w[1]), "{down:?}");
        assert_eq!(down.fractions[0], 0.0);
        assert_eq!(profile_thresholds(&[&x], 1), [0.40]);
        assert!(profile_thresholds(&[&x], 0).is_empty());
    }

    #[test]
    fn bad_input_is_refused_with_its_place() {
        assert_eq!(Scores::new(&[]), Err(AggregateError::NoSeeds));
        assert_eq!(Scores::new(&[vec![]]), Err(AggregateError::NoScenes));
        let ragged = Scores::new(&[vec![1.0, 2.0], vec![1.0, 2.0], vec![3.0]]);
        let want = AggregateError::Ragged {
            seed: 2,
            got: 1,
            expected: 2,
        };
        assert_eq!(ragged, Err(want));
        let nan = Scores::new(&[vec![1.0, 2.0], vec![1.0, f64::NAN]]);
        assert!(matches!(
            nan,
            Err(AggregateError::NotFinite {
                seed: 1,
                scene: 1,
                ..
            })
        ));
        let inf = Scores::new(&[vec![f64::INFINITY]]);
        assert!(matches!(
            inf,
            Err(AggregateError::NotFinite { seed: 0, .. })
        ));
        let two = scores(&[&[1.0, 2.0]]);
        let three = scores(&[&[1.0, 2.0, 3.0]]);
        let mismatch = AggregateError::SceneMismatch { x: 2, y: 3 };
        let higher = Orientation::HigherIsBetter;
        assert_eq!(
            probability_of_improvement(&two, &three, higher),
            Err(mismatch.clone())
        );
        let boot = Bootstrap::new(0, 10).unwrap();
        assert_eq!(
            improvement(("a", &two), ("b", &three), higher, &boot),
            Err(mismatch)
        );
        assert_eq!(Bootstrap::new(0, 0), Err(AggregateError::NoReplicates));
        assert_eq!(
            profile("a", &two, &[], higher, &boot),
            Err(AggregateError::NoThresholds)
        );
        assert!(matches!(
            profile("a", &two, &[0.5, f64::NAN], higher, &boot),
            Err(AggregateError::BadThreshold { index: 1, .. })
        ));
    }

    #[test]
    fn results_serialise_with_snake_case_names() {
        let boot = Bootstrap::new(4, 20).unwrap();
        let a = aggregate("x", &x(), Basis::SeedMeans, &boot);
        let json = serde_json::to_value(&a).unwrap();
        assert_eq!(json["basis"], "seed_means");
        assert_eq!(json["iqm_ci"].as_array().map(Vec::len), Some(2));
        assert_eq!(json["seeds"], 3);
        assert_eq!(serde_json::from_value::<Aggregate>(json).unwrap(), a);
        let p = profile("x", &x(), &[0.7], Orientation::LowerIsBetter, &boot).unwrap();
        let json = serde_json::to_value(&p).unwrap();
        assert_eq!(json["orientation"], "lower_is_better");
        assert_eq!(serde_json::from_value::<Profile>(json).unwrap(), p);
        let imp = improvement(("x", &x()), ("y", &y()), Orientation::HigherIsBetter, &boot);
        let imp = imp.unwrap();
        let json = serde_json::to_value(&imp).unwrap();
        assert_eq!(serde_json::from_value::<Improvement>(json).unwrap(), imp);
    }
}
