//! Measuring policies: the evaluation loop and the pure metric functions it measures with.
//!
//! - [`run`]: [`Evaluation`], the loop: every policy plays the held-out test scenes in closed
//!   loop and labels the render stage's test frames open loop; it returns the typed metrics and
//!   the prediction rows and writes `metrics.json` and `predictions.parquet`. [`scoring`]
//!   assembles the metrics (the seeded bootstrap, the blocks, the paired differences);
//!   [`metrics`] is their typed shape; [`metrics_json`] serialises it and defines every key.
//! - [`load`]: the policies from the train stages' models and the servo's calibration;
//!   [`error`]: [`EvaluationError`].
//! - [`classification`]: the paper's per-frame metrics of chosen actions against the oracle's
//!   labels (confusion, accuracy, precision / recall / F1, one-vs-rest ROC and AUC), strict and
//!   near-optimal.
//! - [`blocks`]: the classification blocks of prediction rows (strict and near-optimal, with
//!   regret), their episode-bootstrap intervals and the accuracy as epsilon grows.
//! - [`regret`]: the oracle's one-step prediction of every move's outcome, the regret of a
//!   move and the near-optimal set.
//! - [`control`]: closed-loop control metrics over episodes (centring error, time in view and
//!   within tolerance, lost episodes, re-centring after quick moves, retina contacts).
//! - [`stats`]: means, percentiles and the seeded episode bootstrap for 95% intervals.
//! - [`aggregate`]: rliable-style aggregates of one metric over training seeds and scenes (mean,
//!   IQM, stratified-bootstrap intervals, probability of improvement, performance profiles).
//! - [`decision`]: what a policy is shown and what it answers; [`policy`]: the evaluated
//!   policies behind one interface (action, scores, Q-values); [`external`]: a policy decided
//!   outside fovea (the Python package's callables), and the checks that turn its answers into
//!   decisions.
//! - [`predictions`]: the `predictions.parquet` rows and writer.
//! - [`marker`]: locating the marker from a frame's pixels (the centre of its rim's ellipse);
//!   [`servo`]: the classical image-based visual-servoing baseline's discretised proportional
//!   law and its calibration.
//!
//! Everything here is deterministic given its inputs (the bootstrap given its RNG).

// Not used yet: the lead wires the aggregates into the sweep's seeds summary (issue 22).
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) mod aggregate;
pub(crate) mod blocks;
pub(crate) mod classification;
pub(crate) mod conditions;
pub(crate) mod control;
pub(crate) mod decision;
pub(crate) mod error;
pub(crate) mod external;
pub(crate) mod load;
pub(crate) mod marker;
pub(crate) mod metrics;
pub(crate) mod metrics_json;
pub(crate) mod policy;
pub(crate) mod predictions;
pub(crate) mod regret;
pub(crate) mod run;
pub(crate) mod scoring;
pub mod seeds;
pub(crate) mod servo;
pub(crate) mod stats;

pub use error::EvaluationError;
pub(crate) use run::{scene_stream, Evaluation};

/// Softmax of `values` as f32 scores that sum to 1 (computed in f64 after subtracting the
/// maximum, so large Q-values cannot overflow). Non-finite inputs give uniform scores.
pub(crate) fn softmax(values: &[f64]) -> Vec<f32> {
    let n = values.len();
    if n == 0 {
        return Vec::new();
    }
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() || values.iter().any(|v| !v.is_finite()) {
        return vec![1.0 / n as f32; n];
    }
    let exps: Vec<f64> = values.iter().map(|v| (v - max).exp()).collect();
    let sum: f64 = exps.iter().sum();
    exps.iter().map(|e| (e / sum) as f32).collect()
}

/// The per-action ranking scores behind every AUC: the margin of each action over the best
/// other one, `v_k - max_{j != k} v_j`. Unlike a softmax, the margin's ranking across frames
/// does not change when the values are scaled by a positive factor or shifted (a reward in other
/// units, a Q-network with another state value): both are affine maps of every margin alike.
/// The greedy action is the one with a positive margin (or 0 on a tie). One action alone has
/// nothing to beat: margin 0. Non-finite values give 0 everywhere (no ranking).
pub(crate) fn margins(values: &[f64]) -> Vec<f32> {
    let n = values.len();
    if n < 2 || values.iter().any(|v| !v.is_finite()) {
        return vec![0.0; n];
    }
    // The best and second-best values: the best other than k is the best unless k is it.
    let (mut first, mut second) = (0, usize::MAX);
    for k in 1..n {
        if values[k] > values[first] {
            second = first;
            first = k;
        } else if second == usize::MAX || values[k] > values[second] {
            second = k;
        }
    }
    (0..n)
        .map(|k| {
            let other = if k == first {
                values[second]
            } else {
                values[first]
            };
            (values[k] - other) as f32
        })
        .collect()
}

/// Whether a frame's oracle label is unambiguous: the marker (at `offset_mm` from the
/// field-of-view centre in the retina plane) is at least `min_error_mm` off and its offset along
/// one axis is at least `axis_ratio` times the other, so that one move is clearly the best (the
/// rule of `agent::tabular::clearly_off_centre`).
pub(crate) fn unambiguous(offset_mm: [f64; 2], min_error_mm: f64, axis_ratio: f64) -> bool {
    let (dx, dy) = (offset_mm[0].abs(), offset_mm[1].abs());
    dx.hypot(dy) >= min_error_mm && dx.max(dy) >= axis_ratio * dx.min(dy)
}

/// Scores that put all the weight on `action` (policies that commit to one action).
pub(crate) fn one_hot(action: usize, n_actions: usize) -> Vec<f32> {
    (0..n_actions)
        .map(|k| if k == action { 1.0 } else { 0.0 })
        .collect()
}

/// Equal scores for every action (a policy with no preference).
pub(crate) fn uniform(n_actions: usize) -> Vec<f32> {
    vec![1.0 / n_actions as f32; n_actions]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_sums_to_one_and_keeps_the_order() {
        let s = softmax(&[1.0, 2.0, 3.0, 0.0]);
        let sum: f32 = s.iter().sum();
        assert!((sum - 1.0).abs() < 1e-6);
        // exp(3) / (e^0 + e^1 + e^2 + e^3) = 0.6439142598879722
        assert!((s[2] - 0.643_914_3).abs() < 1e-6);
        assert!(s[2] > s[1] && s[1] > s[0] && s[0] > s[3]);
        let big = softmax(&[1000.0, 1000.0]);
        assert_eq!(big, [0.5, 0.5]);
        assert_eq!(softmax(&[f64::NAN, 1.0]), [0.5, 0.5]);
        assert_eq!(one_hot(1, 3), [0.0, 1.0, 0.0]);
        assert_eq!(uniform(4), [0.25; 4]);
    }

    #[test]
    fn margins_beat_the_best_other_action() {
        assert_eq!(margins(&[1.0, 3.0, 2.0, 0.0]), [-2.0, 1.0, -1.0, -3.0]);
        // A tie for the best: both margins 0.
        assert_eq!(margins(&[2.0, 2.0, 1.0]), [0.0, 0.0, -1.0]);
        assert_eq!(margins(&[5.0]), [0.0]);
        assert_eq!(margins(&[]), Vec::<f32>::new());
        assert_eq!(margins(&[f64::NAN, 1.0]), [0.0, 0.0]);
        // Scaled by 10 and shifted by -7: every margin scales by 10, none moves.
        let q = [0.3, -1.2, 0.9, 0.1];
        let m = margins(&q);
        let moved: Vec<f64> = q.iter().map(|v| 10.0 * v - 7.0).collect();
        for (a, b) in m.iter().zip(margins(&moved)) {
            assert!((10.0 * a - b).abs() < 1e-5, "{a} {b}");
        }
    }

    #[test]
    fn unambiguous_labels_are_off_centre_and_off_diagonal() {
        assert!(unambiguous([1.0, 0.2], 0.3, 1.5));
        assert!(
            !unambiguous([0.1, 0.0], 0.3, 1.5),
            "too close to the centre"
        );
        assert!(!unambiguous([1.0, -0.9], 0.3, 1.5), "near the diagonal");
        assert!(unambiguous([0.0, -0.4], 0.3, 1.5));
    }
}
