//! Classification metrics of a policy's actions against the oracle's labels, as the paper
//! reports them (section 4, Figs 10, 11, 15): confusion matrix, accuracy, precision / recall /
//! F1 per action with their macro and support-weighted means, and one-vs-rest ROC curves and
//! AUC scored by the policy's per-action margins (`evaluation::margins`: scale- and
//! shift-invariant, unlike a softmax); and the same with the near-optimal rule
//! ([`classify_near_optimal`]).
//!
//! Conventions follow scikit-learn's defaults, so numbers can be checked against it:
//! - a precision or recall whose denominator is 0 is 0 (`zero_division=0`), and so is F1 when
//!   precision + recall is 0;
//! - macro means run over the actions that occur as a label or as a prediction (sklearn's
//!   `labels=None`); weighted means weight each action by its support (label count);
//! - ROC points are one per distinct score threshold (ties form one step), collinear points
//!   dropped as `roc_curve(drop_intermediate=True)` drops them (on the threshold points, before
//!   (0, 0) is prepended), starting at (0, 0); AUC is the trapezoidal area under
//!   the full curve, which equals the Mann-Whitney probability that a positive outscores a
//!   negative with ties counted half. AUC is undefined (None) for an action that is always or
//!   never the label.

/// Per-action figures (field names are `metrics.json` keys).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub(crate) struct PerAction {
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Frames whose label is this action.
    pub support: u64,
    /// One-vs-rest AUC; None when undefined.
    pub auc: Option<f64>,
}

/// A ROC curve: false- and true-positive rates at decreasing thresholds, from (0, 0) to (1, 1).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub(crate) struct Roc {
    pub fpr: Vec<f64>,
    pub tpr: Vec<f64>,
}

/// Everything measured on one set of (label, action, scores) frames.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Classification {
    pub frames: u64,
    pub accuracy: f64,
    pub precision_macro: f64,
    pub recall_macro: f64,
    pub f1_macro: f64,
    pub precision_weighted: f64,
    pub recall_weighted: f64,
    pub f1_weighted: f64,
    /// Mean of the defined per-action AUCs; None if none is defined.
    pub auc_macro: Option<f64>,
    /// Mean and 95th percentile of the chosen moves' one-step regret, mm (`evaluation::regret`);
    /// None where the caller has no regrets.
    pub regret_mm_mean: Option<f64>,
    pub regret_mm_p95: Option<f64>,
    pub per_action: Vec<PerAction>,
    /// `confusion[label][action]`: frames with that oracle label on which that action was chosen.
    pub confusion: Vec<Vec<u64>>,
    /// Per action; None where AUC is undefined.
    pub roc: Vec<Option<Roc>>,
}

/// The confusion matrix of `n_actions` classes: rows are labels, columns chosen actions.
/// Indices at or beyond `n_actions` are a caller bug and panic.
pub(crate) fn confusion(labels: &[usize], actions: &[usize], n_actions: usize) -> Vec<Vec<u64>> {
    let mut m = vec![vec![0u64; n_actions]; n_actions];
    for (&l, &a) in labels.iter().zip(actions) {
        m[l][a] += 1;
    }
    m
}

fn ratio(num: u64, den: u64) -> f64 {
    if den == 0 {
        0.0
    } else {
        num as f64 / den as f64
    }
}

/// True-positive, false-positive (and false-negative) counts at each distinct threshold, from
/// the highest score down: `(fps, tps)` after including every frame scored at or above it.
fn threshold_counts(positive: &[bool], scores: &[f64]) -> Vec<(u64, u64)> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // Descending by score; the order within ties does not matter (a tie group is one step).
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let mut out = Vec::new();
    let (mut fps, mut tps) = (0u64, 0u64);
    for (i, &idx) in order.iter().enumerate() {
        if positive[idx] {
            tps += 1;
        } else {
            fps += 1;
        }
        let last_of_group = order
            .get(i + 1)
            .is_none_or(|&next| scores[next].total_cmp(&scores[idx]).is_ne());
        if last_of_group {
            out.push((fps, tps));
        }
    }
    out
}

/// The one-vs-rest ROC curve of `scores` for the frames marked `positive`; None when there is
/// no positive or no negative frame.
pub(crate) fn roc_curve(positive: &[bool], scores: &[f64]) -> Option<Roc> {
    let pos = positive.iter().filter(|&&p| p).count() as u64;
    let neg = positive.len() as u64 - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    // scikit-learn's `drop_intermediate`: among the threshold points (before the (0, 0) start
    // is prepended, and only when there are more than two), keep the first, the last and every
    // point where the curve turns. So the first threshold point stays even when it is collinear
    // with (0, 0) and the next.
    let pts = threshold_counts(positive, scores);
    let mut keep: Vec<(u64, u64)> = vec![(0, 0)];
    if pts.len() > 2 {
        keep.extend(
            (0..pts.len())
                .filter(|&i| {
                    if i == 0 || i + 1 == pts.len() {
                        return true;
                    }
                    let d2 = |f: fn(&(u64, u64)) -> u64| {
                        f(&pts[i + 1]) as i64 - 2 * f(&pts[i]) as i64 + f(&pts[i - 1]) as i64
                    };
                    d2(|p| p.0) != 0 || d2(|p| p.1) != 0
                })
                .map(|i| pts[i]),
        );
    } else {
        keep.extend(pts);
    }
    Some(Roc {
        fpr: keep.iter().map(|p| p.0 as f64 / neg as f64).collect(),
        tpr: keep.iter().map(|p| p.1 as f64 / pos as f64).collect(),
    })
}

/// Area under the one-vs-rest ROC curve (trapezoidal, ties counted half); None when there is no
/// positive or no negative frame.
pub(crate) fn auc(positive: &[bool], scores: &[f64]) -> Option<f64> {
    let pos = positive.iter().filter(|&&p| p).count() as u64;
    let neg = positive.len() as u64 - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    // Twice the area in count units, exact in integers.
    let mut twice = 0u128;
    let mut prev = (0u64, 0u64);
    for p in threshold_counts(positive, scores) {
        twice += (p.0 - prev.0) as u128 * (p.1 + prev.1) as u128;
        prev = p;
    }
    Some(twice as f64 / (2.0 * pos as f64 * neg as f64))
}

/// All the metrics of frames with oracle `labels`, chosen `actions` and per-action `scores`
/// (each `n_actions` long; the margins of [`super::margins`]), with the ROC curves. None for no
/// frames.
pub(crate) fn classify(
    labels: &[usize],
    actions: &[usize],
    scores: &[Vec<f32>],
    n_actions: usize,
) -> Option<Classification> {
    classify_by(labels, actions, scores, n_actions, true, &|i, k| {
        labels[i] == k
    })
}

/// The metrics with the near-optimal rule: `near[i][k]` says whether action `k` was
/// near-optimal on frame `i` (see `evaluation::regret`). A frame's label becomes the chosen
/// action where that action was near-optimal, and stays the oracle's label otherwise; so
/// accuracy is the share of near-optimal choices, action `k`'s precision the share of its
/// choices that were near-optimal, and its recall the share of the frames it was credited on
/// (chosen and near-optimal) or missed on (the oracle's label, and a move outside the
/// near-optimal set chosen). One-vs-rest AUC ranks `scores` against membership of the
/// near-optimal set (`near[i][k]`), not against the relabelled label. `roc` as in
/// [`classify`]. None for no frames.
pub(crate) fn classify_near_optimal(
    labels: &[usize],
    actions: &[usize],
    scores: &[Vec<f32>],
    near: &[Vec<bool>],
    n_actions: usize,
    with_roc: bool,
) -> Option<Classification> {
    let relabelled: Vec<usize> = labels
        .iter()
        .zip(actions)
        .zip(near)
        .map(|((&l, &a), n)| if n[a] { a } else { l })
        .collect();
    classify_by(
        &relabelled,
        actions,
        scores,
        n_actions,
        with_roc,
        &|i, k| near[i][k],
    )
}

/// [`classify`] without the ROC curves (the bootstrap needs only the scalars).
pub(crate) fn classify_scalars(
    labels: &[usize],
    actions: &[usize],
    scores: &[Vec<f32>],
    n_actions: usize,
) -> Option<Classification> {
    classify_by(labels, actions, scores, n_actions, false, &|i, k| {
        labels[i] == k
    })
}

/// The metrics of `labels` against `actions`, AUC and ROC of action `k` ranking `scores[.][k]`
/// against the frames `i` with `positive(i, k)`.
fn classify_by(
    labels: &[usize],
    actions: &[usize],
    scores: &[Vec<f32>],
    n_actions: usize,
    with_roc: bool,
    positive: &dyn Fn(usize, usize) -> bool,
) -> Option<Classification> {
    let n = labels.len();
    if n == 0 {
        return None;
    }
    let m = confusion(labels, actions, n_actions);
    let correct: u64 = (0..n_actions).map(|k| m[k][k]).sum();
    let mut per_action = Vec::with_capacity(n_actions);
    let mut roc = Vec::with_capacity(n_actions);
    for k in 0..n_actions {
        let tp = m[k][k];
        let support: u64 = m[k].iter().sum();
        let predicted: u64 = (0..n_actions).map(|l| m[l][k]).sum();
        let precision = ratio(tp, predicted);
        let recall = ratio(tp, support);
        let f1 = if precision + recall > 0.0 {
            2.0 * precision * recall / (precision + recall)
        } else {
            0.0
        };
        let pos: Vec<bool> = (0..n).map(|i| positive(i, k)).collect();
        let s: Vec<f64> = scores.iter().map(|s| s[k] as f64).collect();
        per_action.push(PerAction {
            precision,
            recall,
            f1,
            support,
            auc: auc(&pos, &s),
        });
        roc.push(if with_roc { roc_curve(&pos, &s) } else { None });
    }
    let present: Vec<usize> = (0..n_actions)
        .filter(|&k| {
            let predicted: u64 = (0..n_actions).map(|l| m[l][k]).sum();
            per_action[k].support > 0 || predicted > 0
        })
        .collect();
    let macro_of = |f: fn(&PerAction) -> f64| {
        present.iter().map(|&k| f(&per_action[k])).sum::<f64>() / present.len() as f64
    };
    let weighted_of = |f: fn(&PerAction) -> f64| {
        per_action
            .iter()
            .map(|p| f(p) * p.support as f64)
            .sum::<f64>()
            / n as f64
    };
    let aucs: Vec<f64> = per_action.iter().filter_map(|p| p.auc).collect();
    Some(Classification {
        frames: n as u64,
        accuracy: correct as f64 / n as f64,
        precision_macro: macro_of(|p| p.precision),
        recall_macro: macro_of(|p| p.recall),
        f1_macro: macro_of(|p| p.f1),
        precision_weighted: weighted_of(|p| p.precision),
        recall_weighted: weighted_of(|p| p.recall),
        f1_weighted: weighted_of(|p| p.f1),
        auc_macro: (!aucs.is_empty()).then(|| aucs.iter().sum::<f64>() / aucs.len() as f64),
        regret_mm_mean: None,
        regret_mm_p95: None,
        per_action,
        confusion: m,
        roc,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    impl Classification {
        /// The scalar metrics that get bootstrap intervals, by their `metrics.json` key: the
        /// reference that `evaluation::blocks`' weighted bootstrap is tested against.
        pub(crate) fn interval_metrics(&self) -> Vec<(&'static str, Option<f64>)> {
            vec![
                ("accuracy", Some(self.accuracy)),
                ("precision_macro", Some(self.precision_macro)),
                ("recall_macro", Some(self.recall_macro)),
                ("f1_macro", Some(self.f1_macro)),
                ("precision_weighted", Some(self.precision_weighted)),
                ("recall_weighted", Some(self.recall_weighted)),
                ("f1_weighted", Some(self.f1_weighted)),
                ("auc_macro", self.auc_macro),
                ("regret_mm_mean", self.regret_mm_mean),
                ("regret_mm_p95", self.regret_mm_p95),
            ]
        }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn auc_and_roc_match_sklearns_documented_example() {
        // sklearn.metrics.roc_curve docs: y = [1, 1, 2, 2], scores = [0.1, 0.4, 0.35, 0.8],
        // pos_label = 2 -> fpr [0, 0, 0.5, 0.5, 1], tpr [0, 0.5, 0.5, 1, 1], AUC 0.75.
        let positive = [false, false, true, true];
        let scores = [0.1, 0.4, 0.35, 0.8];
        let roc = roc_curve(&positive, &scores).unwrap();
        assert_eq!(roc.fpr, [0.0, 0.0, 0.5, 0.5, 1.0]);
        assert_eq!(roc.tpr, [0.0, 0.5, 0.5, 1.0, 1.0]);
        assert!(close(auc(&positive, &scores).unwrap(), 0.75));
    }

    #[test]
    fn roc_points_match_sklearns_drop_intermediate() {
        // Each case as scikit-learn 1.9.1 gives it, roc_curve(y, s) with drop_intermediate=True.
        type Case<'a> = (&'a [bool], &'a [f64], &'a [f64], &'a [f64]);
        let cases: [Case; 5] = [
            // The first threshold point (0, 0.5) is collinear with (0, 0) and (0, 1) but kept:
            // sklearn drops only among the threshold points, before prepending (0, 0).
            (
                &[true, true, false, false, false],
                &[0.9, 0.8, 0.5, 0.4, 0.1],
                &[0.0, 0.0, 0.0, 1.0],
                &[0.0, 0.5, 1.0, 1.0],
            ),
            (
                &[true, true, false, true, false],
                &[0.9, 0.9, 0.5, 0.5, 0.1],
                &[0.0, 0.0, 0.5, 1.0],
                &[0.0, 2.0 / 3.0, 1.0, 1.0],
            ),
            // Two threshold points: nothing is dropped.
            (
                &[true, false, false],
                &[0.7, 0.2, 0.2],
                &[0.0, 0.0, 1.0],
                &[0.0, 1.0, 1.0],
            ),
            // A straight run of negatives in the middle loses its inner points.
            (
                &[true, false, false, false, true, false],
                &[0.9, 0.8, 0.7, 0.6, 0.5, 0.4],
                &[0.0, 0.0, 0.75, 0.75, 1.0],
                &[0.0, 0.5, 0.5, 1.0, 1.0],
            ),
            (
                &[false, true, false, true],
                &[0.1, 0.4, 0.35, 0.8],
                &[0.0, 0.0, 0.0, 1.0],
                &[0.0, 0.5, 1.0, 1.0],
            ),
        ];
        for (positive, scores, fpr, tpr) in cases {
            let roc = roc_curve(positive, scores).unwrap();
            assert_eq!(
                (roc.fpr.as_slice(), roc.tpr.as_slice()),
                (fpr, tpr),
                "{scores:?}"
            );
        }
    }

    #[test]
    fn ties_count_half_and_degenerate_labels_have_no_auc() {
        // All scores equal: one threshold step from (0,0) to (1,1), area 0.5.
        let positive = [true, false, false, true, false];
        let flat = [0.25; 5];
        assert!(close(auc(&positive, &flat).unwrap(), 0.5));
        assert_eq!(
            roc_curve(&positive, &flat).unwrap(),
            Roc {
                fpr: vec![0.0, 1.0],
                tpr: vec![0.0, 1.0]
            }
        );
        // A positive tied with one negative: pairs (p1 > n1, p1 > n2, p1 = n3 -> 0.5 ...).
        // positives scores [0.9, 0.5], negatives [0.5, 0.1]: pairs 1 + 1 + 0.5 + 1 = 3.5 / 4.
        let p = [true, true, false, false];
        let s = [0.9, 0.5, 0.5, 0.1];
        assert!(close(auc(&p, &s).unwrap(), 0.875));
        assert_eq!(auc(&[true, true], &[0.1, 0.2]), None);
        assert_eq!(roc_curve(&[false], &[0.1]), None);
        // Perfect and inverted rankings.
        assert!(close(auc(&p, &[0.9, 0.8, 0.2, 0.1]).unwrap(), 1.0));
        assert!(close(auc(&p, &[0.1, 0.2, 0.8, 0.9]).unwrap(), 0.0));
    }

    #[test]
    fn precision_recall_f1_match_hand_counts() {
        // sklearn: y_true = [0, 1, 2, 0, 1, 2], y_pred = [0, 2, 1, 0, 0, 1]
        // precision per class [2/3, 0, 0], recall [1, 0, 0], f1 [0.8, 0, 0];
        // macro P 0.2222, R 0.3333, F1 0.2667; weighted P 0.2222, R 0.3333, F1 0.2667.
        let labels = [0, 1, 2, 0, 1, 2];
        let actions = [0, 2, 1, 0, 0, 1];
        let scores: Vec<Vec<f32>> = actions
            .iter()
            .map(|&a| (0..4).map(|k| if k == a { 1.0 } else { 0.0 }).collect())
            .collect();
        let c = classify(&labels, &actions, &scores, 4).unwrap();
        assert_eq!(c.frames, 6);
        assert!(close(c.accuracy, 2.0 / 6.0));
        assert_eq!(c.confusion[0], [2, 0, 0, 0]);
        assert_eq!(c.confusion[1], [1, 0, 1, 0]);
        assert_eq!(c.confusion[2], [0, 2, 0, 0]);
        assert!(close(c.per_action[0].precision, 2.0 / 3.0));
        assert!(close(c.per_action[0].f1, 0.8));
        // Action 3 never occurs: left out of the macro means, support 0, no AUC.
        assert_eq!(c.per_action[3].support, 0);
        assert_eq!(c.per_action[3].auc, None);
        assert!(close(c.precision_macro, 2.0 / 9.0));
        assert!(close(c.recall_macro, 1.0 / 3.0));
        assert!(close(c.f1_macro, 0.8 / 3.0));
        assert!(close(c.precision_weighted, 2.0 / 9.0));
        assert!(close(c.recall_weighted, 1.0 / 3.0));
        assert!(close(c.f1_weighted, 0.8 / 3.0));
        assert!(c.roc[3].is_none() && c.roc[0].is_some());
        assert_eq!(classify(&[], &[], &[], 4), None);
    }

    #[test]
    fn a_perfect_policy_scores_one_everywhere() {
        let labels = [0, 1, 2, 3, 1, 0];
        let scores: Vec<Vec<f32>> = labels
            .iter()
            .map(|&a| (0..4).map(|k| if k == a { 0.7 } else { 0.1 }).collect())
            .collect();
        let c = classify(&labels, &labels, &scores, 4).unwrap();
        assert_eq!(c.accuracy, 1.0);
        assert_eq!(c.f1_macro, 1.0);
        assert_eq!(c.f1_weighted, 1.0);
        assert_eq!(c.auc_macro, Some(1.0));
    }
}
