//! The classification blocks of a set of prediction rows (strict and near-optimal, with the
//! one-step regret), their 95% episode-bootstrap intervals, and the near-optimal accuracy as a
//! function of epsilon: what the evaluate stage writes per policy and mode, computed here so the
//! stage only gathers rows and writes files.

use super::classification::{classify, classify_near_optimal, classify_scalars, Classification};
use super::predictions::PredictionRow;
use super::regret::near_optimal;
use super::stats::{interval95, mean, percentile};
use rayon::prelude::*;

/// Which label a block compares the chosen actions against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum LabelRule {
    /// The oracle's label.
    Strict,
    /// A move within this many mm of the best move's predicted distance counts as correct
    /// (`classification::classify_near_optimal`).
    NearOptimal { epsilon_mm: f64 },
}

/// The block of `rows` under `rule` (ROC curves only if `with_roc`), with the regret of the
/// chosen moves; None for no rows.
pub(crate) fn measure(
    rows: &[&PredictionRow],
    n_actions: usize,
    rule: LabelRule,
    with_roc: bool,
) -> Option<Classification> {
    let labels: Vec<usize> = rows.iter().map(|r| r.label as usize).collect();
    let chosen: Vec<usize> = rows.iter().map(|r| r.action as usize).collect();
    let margins: Vec<Vec<f32>> = rows.iter().map(|r| r.margins.clone()).collect();
    let mut c = match rule {
        LabelRule::Strict if with_roc => classify(&labels, &chosen, &margins, n_actions),
        LabelRule::Strict => classify_scalars(&labels, &chosen, &margins, n_actions),
        LabelRule::NearOptimal { epsilon_mm } => {
            let near: Vec<Vec<bool>> = rows
                .iter()
                .map(|r| {
                    r.action_regrets_mm
                        .iter()
                        .map(|&x| near_optimal(x, epsilon_mm))
                        .collect()
                })
                .collect();
            classify_near_optimal(&labels, &chosen, &margins, &near, n_actions, with_roc)
        }
    }?;
    let regrets: Vec<f64> = rows.iter().map(|r| r.regret_mm()).collect();
    c.regret_mm_mean = mean(&regrets);
    c.regret_mm_p95 = percentile(&regrets, 95.0);
    Some(c)
}

/// The rows of each episode, in order of first appearance (rows come in episode order).
pub(crate) fn episode_groups<'a>(rows: &[&'a PredictionRow]) -> Vec<Vec<&'a PredictionRow>> {
    let mut out: Vec<Vec<&PredictionRow>> = Vec::new();
    let mut last = None;
    for &r in rows {
        if last != Some(r.episode) {
            out.push(Vec::new());
            last = Some(r.episode);
        }
        if let Some(g) = out.last_mut() {
            g.push(r);
        }
    }
    out
}

/// One block's frames prepared for the bootstrap: every metric of a resample is a weighted count
/// over these frames, a frame's weight being how often its episode was drawn, so a resample
/// costs one pass per action instead of a sort (the frames are sorted by score once).
struct Prepared {
    /// The label under the block's rule, the chosen action, and per-frame episode group.
    labels: Vec<usize>,
    actions: Vec<usize>,
    group: Vec<usize>,
    /// `positive[k][i]`: frame `i` is a positive of action `k`'s one-vs-rest AUC.
    positive: Vec<Vec<bool>>,
    /// Per action: frame indices by falling score, cut into groups of equal score.
    ties: Vec<Vec<Vec<usize>>>,
    /// Frame indices by rising regret of the chosen move, and those regrets, mm.
    by_regret: Vec<usize>,
    regret: Vec<f64>,
    n_actions: usize,
}

impl Prepared {
    fn new(groups: &[Vec<&PredictionRow>], n_actions: usize, rule: LabelRule) -> Prepared {
        let rows: Vec<(usize, &PredictionRow)> = groups
            .iter()
            .enumerate()
            .flat_map(|(g, rows)| rows.iter().map(move |r| (g, *r)))
            .collect();
        let near = |r: &PredictionRow, k: usize| match rule {
            LabelRule::Strict => r.label as usize == k,
            LabelRule::NearOptimal { epsilon_mm } => {
                near_optimal(r.action_regrets_mm[k], epsilon_mm)
            }
        };
        let labels = rows
            .iter()
            .map(|(_, r)| match rule {
                LabelRule::NearOptimal { .. } if near(r, r.action as usize) => r.action as usize,
                _ => r.label as usize,
            })
            .collect();
        let positive: Vec<Vec<bool>> = (0..n_actions)
            .map(|k| rows.iter().map(|(_, r)| near(r, k)).collect())
            .collect();
        let ties = (0..n_actions)
            .map(|k| {
                let score = |i: usize| rows[i].1.margins[k];
                let mut order: Vec<usize> = (0..rows.len()).collect();
                order.sort_by(|&a, &b| score(b).total_cmp(&score(a)));
                let mut out: Vec<Vec<usize>> = Vec::new();
                for i in order {
                    match out.last_mut() {
                        Some(g) if score(g[0]).total_cmp(&score(i)).is_eq() => g.push(i),
                        _ => out.push(vec![i]),
                    }
                }
                out
            })
            .collect();
        let regret: Vec<f64> = rows.iter().map(|(_, r)| r.regret_mm()).collect();
        let mut by_regret: Vec<usize> = (0..rows.len()).collect();
        by_regret.sort_by(|&a, &b| regret[a].total_cmp(&regret[b]));
        Prepared {
            labels,
            actions: rows.iter().map(|(_, r)| r.action as usize).collect(),
            group: rows.iter().map(|(g, _)| *g).collect(),
            positive,
            ties,
            by_regret,
            regret,
            n_actions,
        }
    }

    /// The block's scalars (`Classification::interval_metrics`) on frames weighted by `w`; the
    /// same numbers as measuring the frames repeated `w` times. Empty if every weight is 0.
    fn scalars(&self, w: &[u64]) -> Vec<(&'static str, Option<f64>)> {
        let n = self.n_actions;
        let total: u64 = w.iter().sum();
        if total == 0 {
            return Vec::new();
        }
        let mut m = vec![vec![0u64; n]; n];
        for i in 0..w.len() {
            m[self.labels[i]][self.actions[i]] += w[i];
        }
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let mut prf = Vec::with_capacity(n);
        let mut aucs = Vec::new();
        for (k, row) in m.iter().enumerate() {
            let support: u64 = row.iter().sum();
            let predicted: u64 = m.iter().map(|l| l[k]).sum();
            let (p, r) = (ratio(row[k], predicted), ratio(row[k], support));
            let f = if p + r > 0.0 {
                2.0 * p * r / (p + r)
            } else {
                0.0
            };
            prf.push((p, r, f, support, support > 0 || predicted > 0));
            // Weighted Mann-Whitney: each negative beats the positives above its tie group and
            // ties half of those in it.
            let (mut tp, mut area, mut pos, mut neg) = (0u64, 0u128, 0u64, 0u64);
            for g in &self.ties[k] {
                let (mut gp, mut gn) = (0u64, 0u64);
                for &i in g {
                    if self.positive[k][i] {
                        gp += w[i];
                    } else {
                        gn += w[i];
                    }
                }
                area += gn as u128 * (2 * tp + gp) as u128;
                tp += gp;
                pos += gp;
                neg += gn;
            }
            if pos > 0 && neg > 0 {
                aucs.push(area as f64 / (2.0 * pos as f64 * neg as f64));
            }
        }
        let present: Vec<&(f64, f64, f64, u64, bool)> = prf.iter().filter(|x| x.4).collect();
        let macro_of = |f: fn(&(f64, f64, f64, u64, bool)) -> f64| {
            present.iter().map(|x| f(x)).sum::<f64>() / present.len() as f64
        };
        let weighted_of = |f: fn(&(f64, f64, f64, u64, bool)) -> f64| {
            prf.iter().map(|x| f(x) * x.3 as f64).sum::<f64>() / total as f64
        };
        let correct: u64 = (0..n).map(|k| m[k][k]).sum();
        let regret_sum: f64 = (0..w.len()).map(|i| w[i] as f64 * self.regret[i]).sum();
        vec![
            ("accuracy", Some(correct as f64 / total as f64)),
            ("precision_macro", Some(macro_of(|x| x.0))),
            ("recall_macro", Some(macro_of(|x| x.1))),
            ("f1_macro", Some(macro_of(|x| x.2))),
            ("precision_weighted", Some(weighted_of(|x| x.0))),
            ("recall_weighted", Some(weighted_of(|x| x.1))),
            ("f1_weighted", Some(weighted_of(|x| x.2))),
            (
                "auc_macro",
                (!aucs.is_empty()).then(|| aucs.iter().sum::<f64>() / aucs.len() as f64),
            ),
            ("regret_mm_mean", Some(regret_sum / total as f64)),
            (
                "regret_mm_p95",
                Some(self.weighted_percentile(w, total, 95.0)),
            ),
        ]
    }

    /// `numpy.percentile` of the chosen moves' regrets repeated by weight.
    fn weighted_percentile(&self, w: &[u64], total: u64, q: f64) -> f64 {
        let pos = q / 100.0 * (total - 1) as f64;
        let (lo, hi) = (pos.floor() as u64, pos.ceil() as u64);
        // The values at sorted ranks lo and hi of the repeated data.
        let (mut at_lo, mut at_hi) = (None, None);
        let mut seen = 0u64;
        for &i in &self.by_regret {
            seen += w[i];
            if at_lo.is_none() && seen > lo {
                at_lo = Some(self.regret[i]);
            }
            if seen > hi {
                at_hi = Some(self.regret[i]);
                break;
            }
        }
        let (a, b) = (at_lo.unwrap_or(f64::NAN), at_hi.unwrap_or(f64::NAN));
        a + (b - a) * (pos - lo as f64)
    }
}

/// The 95% percentile-bootstrap interval of every scalar of the block under `rule`, by
/// `metrics.json` key: each resample (indices into `groups`, one group per episode) measures the
/// rows of its episodes, each as often as it was drawn. Resamples are shared by every policy of a
/// mode, so two policies' intervals come from the same episode sets.
pub(crate) fn intervals(
    groups: &[Vec<&PredictionRow>],
    resamples: &[Vec<usize>],
    n_actions: usize,
    rule: LabelRule,
) -> Vec<(&'static str, Option<[f64; 2]>)> {
    let prepared = Prepared::new(groups, n_actions, rule);
    let per: Vec<Vec<(&'static str, Option<f64>)>> = resamples
        .par_iter()
        .map(|idx| {
            let mut drawn = vec![0u64; groups.len()];
            for &i in idx {
                if let Some(d) = drawn.get_mut(i) {
                    *d += 1;
                }
            }
            let w: Vec<u64> = prepared.group.iter().map(|&g| drawn[g]).collect();
            prepared.scalars(&w)
        })
        .collect();
    let keys: Vec<&'static str> = match per.iter().find(|m| !m.is_empty()) {
        Some(m) => m.iter().map(|(k, _)| *k).collect(),
        None => return Vec::new(),
    };
    keys.iter()
        .enumerate()
        .map(|(j, key)| {
            let values = per.iter().map(|m| {
                m.get(j)
                    .and_then(|(k, v)| (k == key).then_some(*v).flatten())
            });
            (*key, interval95(values))
        })
        .collect()
}

/// The share of `rows` whose chosen move is near-optimal at each of `epsilons_mm` (the
/// near-optimal accuracy as epsilon grows); empty for no rows.
pub(crate) fn accuracy_by_epsilon(rows: &[&PredictionRow], epsilons_mm: &[f64]) -> Vec<f64> {
    if rows.is_empty() {
        return Vec::new();
    }
    epsilons_mm
        .iter()
        .map(|&e| {
            rows.iter()
                .filter(|r| near_optimal(r.regret_mm(), e))
                .count() as f64
                / rows.len() as f64
        })
        .collect()
}

/// `points` epsilons evenly from 0 to `max_mm` inclusive, mm.
pub(crate) fn epsilon_grid(max_mm: f64, points: usize) -> Vec<f64> {
    match points {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => (0..points)
            .map(|i| max_mm * i as f64 / (points - 1) as f64)
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::predictions::Mode;

    /// A row on which `action` was chosen, `label` is the oracle's, and the actions' regrets are
    /// `regrets` (mm); margins prefer the chosen action.
    fn row(episode: u32, label: u8, action: u8, regrets: [f64; 4]) -> PredictionRow {
        let margins = (0..4)
            .map(|k| if k == action as usize { 1.0 } else { -1.0 })
            .collect();
        PredictionRow {
            mode: Mode::ClosedLoop,
            policy: "p".into(),
            episode,
            step: 0,
            label,
            action,
            scores: vec![0.25; 4],
            margins,
            q_values: None,
            action_regrets_mm: regrets.to_vec(),
            offset_mm: [0.0; 2],
            offset_px: [0.0; 2],
            centring_error_mm: 0.0,
            centring_error_px: 0.0,
            in_view: true,
            reward: None,
            terminated: None,
        }
    }

    #[test]
    fn near_optimal_credits_a_move_within_epsilon_as_its_own_class() {
        let rows = [
            // Label 0, chose 2 which is 5 um worse: near-optimal at 10 um, credited as class 2.
            row(0, 0, 2, [0.0, 0.6, 0.005, 0.3]),
            // Label 0, chose 1, 0.6 mm worse: missed, counts against class 0's recall and
            // class 1's precision.
            row(0, 0, 1, [0.0, 0.6, 0.3, 0.3]),
            // Right.
            row(1, 3, 3, [0.2, 0.3, 0.4, 0.0]),
        ];
        let refs: Vec<&PredictionRow> = rows.iter().collect();
        let strict = measure(&refs, 4, LabelRule::Strict, true).unwrap();
        assert!((strict.accuracy - 1.0 / 3.0).abs() < 1e-12);
        let near = measure(&refs, 4, LabelRule::NearOptimal { epsilon_mm: 0.01 }, true).unwrap();
        assert!((near.accuracy - 2.0 / 3.0).abs() < 1e-12);
        // Relabelled: [2, 0, 3] against chosen [2, 1, 3].
        assert_eq!(near.confusion[2][2], 1);
        assert_eq!(near.confusion[0][1], 1);
        assert_eq!(near.confusion[3][3], 1);
        let p = &near.per_action;
        assert_eq!((p[2].precision, p[2].recall), (1.0, 1.0));
        assert_eq!((p[0].precision, p[0].recall, p[0].support), (0.0, 0.0, 1));
        assert_eq!((p[1].precision, p[1].recall, p[1].support), (0.0, 0.0, 0));
        // Macro over the classes present (0, 1, 2, 3): F1 (0 + 0 + 1 + 1) / 4.
        assert!((near.f1_macro - 0.5).abs() < 1e-12);
        // AUC against the near-optimal set: action 2 is in it on row 0 only, where its margin
        // is highest (1 against -1, -1): AUC 1. Action 0 is near-optimal on rows 0 and 1, never
        // chosen there (margin -1 on all three rows): ties, 0.5.
        assert_eq!(near.per_action[2].auc, Some(1.0));
        assert_eq!(near.per_action[0].auc, Some(0.5));
        // Regret of the chosen moves: 0.005, 0.6, 0.
        assert!((near.regret_mm_mean.unwrap() - 0.605 / 3.0).abs() < 1e-12);
        assert_eq!(strict.regret_mm_mean, near.regret_mm_mean);
        // At epsilon 0 only ties count: the strict accuracy here.
        let zero = measure(&refs, 4, LabelRule::NearOptimal { epsilon_mm: 0.0 }, false).unwrap();
        assert_eq!(zero.accuracy, strict.accuracy);
        assert_eq!(
            accuracy_by_epsilon(&refs, &[0.0, 0.01, 0.7]),
            [1.0 / 3.0, 2.0 / 3.0, 1.0]
        );
        assert_eq!(epsilon_grid(0.1, 3), [0.0, 0.05, 0.1]);
    }

    #[test]
    fn weighted_resamples_measure_what_the_repeated_rows_measure() {
        // Three episodes of varied rows; a resample drawing episode 2 twice and 0 once must give
        // the numbers of measuring those rows concatenated.
        let mut rows = Vec::new();
        for i in 0..30u32 {
            let label = (i * 7 % 4) as u8;
            let action = if i % 3 == 0 { (label + 1) % 4 } else { label };
            let mut r = row(i / 10, label, action, [0.0; 4]);
            r.action_regrets_mm = (0..4)
                .map(|k| {
                    if k == label as usize {
                        0.0
                    } else {
                        0.002 * ((i + k as u32) % 9) as f64
                    }
                })
                .collect();
            r.margins = (0..4)
                .map(|k| ((i * 13 + k as u32 * 5) % 11) as f32 * 0.1 - 0.5)
                .collect();
            rows.push(r);
        }
        let refs: Vec<&PredictionRow> = rows.iter().collect();
        let groups = episode_groups(&refs);
        for rule in [
            LabelRule::Strict,
            LabelRule::NearOptimal { epsilon_mm: 0.01 },
        ] {
            let prepared = Prepared::new(&groups, 4, rule);
            let w: Vec<u64> = prepared.group.iter().map(|&g| [1, 0, 2][g]).collect();
            let joined: Vec<&PredictionRow> = groups[0]
                .iter()
                .chain(&groups[2])
                .chain(&groups[2])
                .copied()
                .collect();
            let direct = measure(&joined, 4, rule, false).unwrap().interval_metrics();
            let weighted = prepared.scalars(&w);
            assert_eq!(direct.len(), weighted.len());
            for ((k, a), (k2, b)) in direct.iter().zip(&weighted) {
                assert_eq!(k, k2);
                let (a, b) = (a.unwrap(), b.unwrap());
                assert!((a - b).abs() < 1e-12, "{rule:?} {k}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn intervals_resample_whole_episodes() {
        let rows = [
            row(0, 0, 0, [0.0, 0.6, 0.3, 0.3]),
            row(0, 0, 0, [0.0, 0.6, 0.3, 0.3]),
            row(1, 0, 1, [0.0, 0.6, 0.3, 0.3]),
        ];
        let refs: Vec<&PredictionRow> = rows.iter().collect();
        let groups = episode_groups(&refs);
        assert_eq!(groups.iter().map(Vec::len).collect::<Vec<_>>(), [2, 1]);
        // Resamples: episode 0 twice (accuracy 1), episode 1 twice (0), both (2/3).
        let ci = intervals(
            &groups,
            &[vec![0, 0], vec![1, 1], vec![0, 1]],
            4,
            LabelRule::Strict,
        );
        let acc = ci
            .iter()
            .find(|(k, _)| *k == "accuracy")
            .unwrap()
            .1
            .unwrap();
        // numpy.percentile([0, 2/3, 1], [2.5, 97.5]) = [0.0333.., 0.9833..]
        assert!((acc[0] - 1.0 / 30.0).abs() < 1e-12 && (acc[1] - (1.0 - 1.0 / 60.0)).abs() < 1e-12);
        let regret = ci
            .iter()
            .find(|(k, _)| *k == "regret_mm_mean")
            .unwrap()
            .1
            .unwrap();
        assert!(regret[0] >= 0.0 && regret[1] <= 0.6);
    }
}
