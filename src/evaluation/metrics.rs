//! The typed metrics of an evaluation: `metrics.json`'s shape, block by block. Field names are
//! the file's keys, a contract with the report stage and other tools (`datasets/README.md`):
//! add fields, never rename them. `metrics_json` serialises a [`Metrics`] and holds every key's
//! definition. An `Option` field is `null` when undefined; a field that is absent in some files
//! is marked `skip_serializing_if`.

use super::classification::{Classification, PerAction, Roc};
use super::control::ControlMetrics;
use super::marker::Localisation;
use super::metrics_json::Definitions;
use super::servo::Calibration;
use super::stats::{mean, percentile};
use crate::pipeline::config::EvalSplit;
use serde::{Serialize, Serializer};
use std::collections::BTreeMap;

/// The whole of `metrics.json`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Metrics {
    pub fovea_version: &'static str,
    pub pipeline: String,
    /// The evaluate stage's name.
    pub stage: String,
    pub config_hash: String,
    pub stage_hash: String,
    pub seed: u64,
    /// The action set's names, in index order.
    pub actions: Vec<String>,
    /// The definition of the label (`metrics_json::LABEL`).
    pub label: &'static str,
    pub definitions: Definitions,
    pub test_scenes: TestScenes,
    pub unambiguous: Unambiguous,
    pub near_optimal: NearOptimal,
    pub bootstrap_resamples: u32,
    /// Closed loop, by policy name.
    pub policies: BTreeMap<String, PolicyMetrics>,
    /// Open loop on the render stage's test split, by policy name (policies with rows only).
    pub open_loop: BTreeMap<String, Blocks>,
    /// Learned policy -> baseline -> metric -> paired difference (learned policies with at
    /// least one baseline only).
    pub paired_differences: BTreeMap<String, BTreeMap<String, BTreeMap<&'static str, Paired>>>,
    /// Learned policy -> baseline -> McNemar's exact test on the open-loop frames (both
    /// labelled the same frames; absent without an open loop).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub open_loop_mcnemar: BTreeMap<String, BTreeMap<String, McNemar>>,
    /// Present when a visual servo is evaluated; `null` inside when it has no calibration.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub servo_calibration: Option<Option<CalibrationBlock>>,
    /// Present when a visual servo is evaluated and the open loop ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub marker_localisation: Option<LocalisationBlock>,
    /// Each policy's figures on each test scene (closed loop, in scene order) and each held-out
    /// episode (open loop, in episode order): what an aggregate over training seeds and scenes
    /// resamples (`fovea run` of a `training_seed` matrix).
    pub per_scene: BTreeMap<String, PerScene>,
    /// Present when the evaluate stage has held-out conditions: condition -> severity levels
    /// -> policy -> figure under the level beside nominal (`evaluation::conditions`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robustness: Option<super::conditions::Robustness>,
}

/// The closed-loop test scenes.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct TestScenes {
    pub episodes: u32,
    pub steps_per_episode: u32,
    pub seed_stream: &'static str,
    /// `<render stage>/test.parquet` (`<render stage>/val.parquet` on val).
    pub open_loop_split: String,
    /// `val` for a development evaluation; left out for the test (as before the option).
    #[serde(skip_serializing_if = "EvalSplit::is_test")]
    pub split: EvalSplit,
}

/// The rule of `classification_unambiguous`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Unambiguous {
    pub min_error_mm: f64,
    pub axis_ratio: f64,
}

/// The near-optimal rule and the scale of its accuracy curve.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct NearOptimal {
    pub epsilon_mm: f64,
    pub half_pixel_mm: f64,
}

/// One policy's closed-loop metrics.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct PolicyMetrics {
    /// `evaluation::policy::Agent::kind_name`.
    pub kind: &'static str,
    #[serde(flatten)]
    pub blocks: Blocks,
    pub control: ControlBlock,
}

/// One policy's figures per scene: each closed-loop figure is the `control` block's, measured on
/// that scene alone.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct PerScene {
    pub centring_error_mm_mean: Vec<Option<f64>>,
    pub centring_error_mm_budget_mean: Vec<Option<f64>>,
    pub within_tolerance_fraction: Vec<f64>,
    pub lost: Vec<bool>,
    /// Per held-out episode labelled open loop: the share of its frames whose chosen action is
    /// the oracle's label (empty without an open loop).
    pub open_loop_accuracy: Vec<f64>,
}

/// The classification blocks of one policy's rows in one mode; each `null` without rows.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Blocks {
    pub classification: Option<ClassificationBlock>,
    pub classification_unambiguous: Option<ClassificationBlock>,
    pub classification_near_optimal: Option<ClassificationBlock>,
    pub near_optimal_accuracy_by_epsilon: AccuracyCurve,
}

/// The near-optimal accuracy at each epsilon.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct AccuracyCurve {
    pub epsilon_mm: Vec<f64>,
    /// Empty for no rows.
    pub accuracy: Vec<f64>,
}

/// A classification block, per-action entries keyed by action name.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct ClassificationBlock {
    pub frames: u64,
    pub accuracy: f64,
    pub precision_macro: f64,
    pub recall_macro: f64,
    pub f1_macro: f64,
    pub precision_weighted: f64,
    pub recall_weighted: f64,
    pub f1_weighted: f64,
    pub auc_macro: Option<f64>,
    /// Why `auc_macro` and the per-action AUCs are null although they could be computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub auc_not_applicable: Option<&'static str>,
    pub regret_mm_mean: Option<f64>,
    pub regret_mm_p95: Option<f64>,
    pub per_action: BTreeMap<String, PerAction>,
    pub confusion: Vec<Vec<u64>>,
    pub roc: BTreeMap<String, Option<Roc>>,
    /// The bootstrap intervals, where the block was measured with resamples.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ci95: Option<Intervals>,
}

impl ClassificationBlock {
    /// The block of `c`, its per-action entries named by `action_names` (in index order).
    pub(crate) fn new(c: Classification, action_names: &[String]) -> Self {
        let named = |k: usize| action_names[k].clone();
        ClassificationBlock {
            frames: c.frames,
            accuracy: c.accuracy,
            precision_macro: c.precision_macro,
            recall_macro: c.recall_macro,
            f1_macro: c.f1_macro,
            precision_weighted: c.precision_weighted,
            recall_weighted: c.recall_weighted,
            f1_weighted: c.f1_weighted,
            auc_macro: c.auc_macro,
            auc_not_applicable: None,
            regret_mm_mean: c.regret_mm_mean,
            regret_mm_p95: c.regret_mm_p95,
            per_action: c
                .per_action
                .into_iter()
                .enumerate()
                .map(|(k, p)| (named(k), p))
                .collect(),
            confusion: c.confusion,
            roc: c
                .roc
                .into_iter()
                .enumerate()
                .map(|(k, r)| (named(k), r))
                .collect(),
            ci95: None,
        }
    }
}

impl ClassificationBlock {
    /// Nulls every AUC (macro, per action, and the macro's interval) for `reason`; the ROC
    /// points stay, as what the scores do show.
    pub(crate) fn withdraw_auc(&mut self, reason: &'static str) {
        self.auc_macro = None;
        for p in self.per_action.values_mut() {
            p.auc = None;
        }
        if let Some(ci) = &mut self.ci95 {
            for (key, v) in &mut ci.0 {
                if *key == "auc_macro" {
                    *v = None;
                }
            }
        }
        self.auc_not_applicable = Some(reason);
    }
}

/// 95% bootstrap intervals by metric key (`{key: [low, high] or null}`), in the order measured.
#[derive(Debug, Clone, Default)]
pub(crate) struct Intervals(pub Vec<(&'static str, Option<[f64; 2]>)>);

impl Serialize for Intervals {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(k, v)| (k, v)))
    }
}

/// A policy's closed-loop control metrics with their bootstrap intervals.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct ControlBlock {
    #[serde(flatten)]
    pub metrics: ControlMetrics,
    pub tolerance_mm: f64,
    pub ci95: Intervals,
}

/// A learned policy's control metric against a baseline's, on the same resampled scenes.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Paired {
    pub difference: Option<f64>,
    pub ci95: Option<[f64; 2]>,
    /// For the metrics whose ratio is reported too (the centring errors).
    #[serde(flatten)]
    pub ratio: Option<Ratio>,
}

/// Two policies' open-loop answers on the same frames, against the oracle's label.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct McNemar {
    pub frames: u64,
    pub both_right: u64,
    /// The learned policy right, the baseline wrong.
    pub only_learned_right: u64,
    pub only_baseline_right: u64,
    pub both_wrong: u64,
    /// `stats::mcnemar_exact` of the two discordant counts.
    pub p_value: f64,
}

/// A paired ratio and its interval.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Ratio {
    pub ratio: Option<f64>,
    pub ratio_ci95: Option<[f64; 2]>,
}

/// `{mean, p50, p95, max}` of some values (each `null` when there are none).
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Summary {
    pub mean: Option<f64>,
    pub p50: Option<f64>,
    pub p95: Option<f64>,
    pub max: Option<f64>,
}

impl Summary {
    pub(crate) fn of(values: &[f64]) -> Self {
        Summary {
            mean: mean(values),
            p50: percentile(values, 50.0),
            p95: percentile(values, 95.0),
            max: values.iter().cloned().reduce(f64::max),
        }
    }
}

/// The `marker_localisation` block: the visual servo's detector on a split's frames.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct LocalisationBlock {
    pub split: String,
    pub frames_in_view: usize,
    pub located_fraction: Option<f64>,
    pub ellipse_fitted_fraction: Option<f64>,
    pub error_px: Summary,
    pub centroid_error_px: Summary,
}

impl LocalisationBlock {
    /// The block of `l`, measured on `split`.
    pub(crate) fn new(l: &Localisation, split: String) -> Self {
        let share = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
        LocalisationBlock {
            split,
            frames_in_view: l.frames,
            located_fraction: share(l.located, l.frames),
            ellipse_fitted_fraction: share(l.fitted, l.located),
            error_px: Summary::of(&l.error_px),
            centroid_error_px: Summary::of(&l.centroid_error_px),
        }
    }
}

/// The `servo_calibration` block: the servo's affine map, fitted on `split`.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct CalibrationBlock {
    pub split: String,
    pub calibration_frames: usize,
    pub mm_per_px: [[f64; 2]; 2],
    pub offset_mm: [f64; 2],
    pub residual_mm_rms: f64,
}

impl CalibrationBlock {
    pub(crate) fn new(c: &Calibration, split: String) -> Self {
        CalibrationBlock {
            split,
            calibration_frames: c.frames,
            mm_per_px: c.mm_per_px,
            offset_mm: c.offset_mm,
            residual_mm_rms: c.residual_mm_rms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::{json, to_value};

    #[test]
    fn undefined_values_are_null_and_optional_keys_absent() {
        let without = Paired {
            difference: Some(0.25),
            ci95: None,
            ratio: None,
        };
        assert_eq!(
            to_value(&without).unwrap(),
            json!({"difference": 0.25, "ci95": null})
        );
        let with = Paired {
            ratio: Some(Ratio {
                ratio: None,
                ratio_ci95: Some([1.0, 2.0]),
            }),
            ..without
        };
        assert_eq!(
            to_value(&with).unwrap(),
            json!({"difference": 0.25, "ci95": null, "ratio": null, "ratio_ci95": [1.0, 2.0]})
        );
        let ci = Intervals(vec![("b", None), ("a", Some([0.5, 1.5]))]);
        assert_eq!(to_value(&ci).unwrap(), json!({"a": [0.5, 1.5], "b": null}));
        assert_eq!(
            to_value(Summary::of(&[])).unwrap(),
            json!({"mean": null, "p50": null, "p95": null, "max": null})
        );
    }
}
