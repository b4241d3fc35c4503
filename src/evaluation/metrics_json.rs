//! `metrics.json` as text: the typed [`Metrics`] serialised, and the one-sentence definition of
//! every key, which the file carries under `definitions` so that a report can quote them. The
//! key names are a contract with the report stage and other tools: do not rename them.

use super::metrics::Metrics;
use serde::{Serialize, Serializer};

/// The sentence defining the label every classification metric compares against.
pub(crate) const LABEL: &str =
    "The oracle action: the move whose commanded one-step displacement of \
the field of view brings its centre closest to the marker in the retina plane (Eq. 8), the \
marker assumed to stay put; ties go to the lowest action index.";

/// `(key, definition)` for every metric key.
pub(crate) const DEFINITIONS: &[(&str, &str)] = &[
    ("frames", "Frames the policy chose an action on (closed loop: one per step played; open loop: every frame of the render stage's test split)."),
    ("accuracy", "Share of frames on which the chosen action equals the oracle's label."),
    ("per_action", "precision, recall, f1, support and auc of each action, keyed by action name."),
    ("precision", "For one action: of the frames on which the policy chose it, the share whose label it was (0 if never chosen)."),
    ("recall", "For one action: of the frames labelled with it, the share on which the policy chose it (0 if never the label)."),
    ("f1", "For one action: the harmonic mean of its precision and recall (0 if both are 0)."),
    ("support", "For one action: the number of frames labelled with it."),
    ("precision_macro", "Unweighted mean of the per-action precisions over the actions that occur as a label or a choice."),
    ("recall_macro", "Unweighted mean of the per-action recalls over the actions that occur as a label or a choice."),
    ("f1_macro", "Unweighted mean of the per-action F1 scores over the actions that occur as a label or a choice."),
    ("precision_weighted", "Mean of the per-action precisions weighted by each action's support."),
    ("recall_weighted", "Mean of the per-action recalls weighted by each action's support (equals accuracy)."),
    ("f1_weighted", "Mean of the per-action F1 scores weighted by each action's support."),
    ("auc", "For one action, one-vs-rest: the probability that a frame labelled with it scores it higher than a frame that is not (ties count half). The score of action k on a frame is its margin q_k - max over j != k of q_j, which neither scaling nor shifting the Q-values changes (the Q-values for dqn and tabular; the one-hot scores for visual_servo and oracle, the uniform ones for random, which rank frames as those scores do); null if the action is always or never the label."),
    ("regret_mm_mean", "Mean over the frames of the one-step regret of the chosen move, mm: the marker's predicted distance from the field-of-view centre after that move minus after the best move, predicted as the oracle predicts (the commanded displacement applied, the marker staying put)."),
    ("regret_mm_p95", "95th percentile (linear interpolation) of that one-step regret, mm."),
    ("auc_not_applicable", "Present when a block's AUCs are null although its scores exist: why (each action's score takes at most two values over the frames, a one-hot choice or a constant, so the area measures the score type)."),
    ("auc_macro", "Unweighted mean of the defined per-action AUCs; null if none is defined."),
    ("classification_unambiguous", "The classification block restricted to the frames whose oracle label is unambiguous: the marker in view, at least unambiguous_min_error_mm from the field-of-view centre, its offset along one axis at least unambiguous_axis_ratio times the other (near the centre or a diagonal every move is about as good); null if there is no such frame."),
    ("confusion", "Counts of frames by oracle label (rows) and chosen action (columns), in action order."),
    ("roc", "Per action, one-vs-rest: false- and true-positive rates as the score threshold falls, from (0, 0) to (1, 1), collinear points dropped."),
    ("episodes", "Closed-loop test episodes the policy played (the same scenes for every policy)."),
    ("steps", "The step budget: episodes times steps_per_episode; the denominator of the fractions."),
    ("steps_played", "Actions actually taken (fewer than steps when episodes ended by losing the marker)."),
    ("in_view_fraction", "Share of the step budget after whose action the marker centre imaged inside the field stop (steps never played after the marker was lost count as out of view)."),
    ("within_tolerance_fraction", "Share of the step budget after whose action the marker was in view and within tolerance_mm of the field-of-view centre in the retina plane."),
    ("tolerance_mm", "The centring tolerance, mm (from the pipeline)."),
    ("centring_error_mm_mean", "Mean over the states reached after each action of the Eq. 8 distance between the marker and the field-of-view centre in the retina plane, mm. Steps never played after the marker was lost are left out, which flatters a policy that loses episodes: see centring_error_mm_budget_mean."),
    ("centring_error_mm_p95", "95th percentile (linear interpolation) of that distance over the states reached, mm."),
    ("centring_error_mm_budget_mean", "Mean of the Eq. 8 distance over the whole step budget, mm: the states reached after each action, and for each step never played after the marker was lost, the distance in the state in which it was lost (about the field-stop radius; a lower bound of the unobserved distance), so losing the marker can only raise it."),
    ("centring_error_mm_budget_p95", "95th percentile (linear interpolation) of that distance over the whole step budget, mm."),
    ("centring_error_px_mean", "Mean over the states reached after each action of the distance between the marker's projected centre and the image centre, pixels (from the exact pixel labels)."),
    ("centring_error_px_p95", "95th percentile (linear interpolation) of that image distance, pixels."),
    ("episodes_lost", "Episodes that ended because the marker left the field stop."),
    ("quick_moves", "Quick instrument repositioning moves that began during the episodes played."),
    ("quick_moves_recentred", "Quick moves after which the marker was re-centred before its episode ended."),
    ("recentre_steps_mean", "Mean over the re-centred quick moves of the control steps from the step in which the move began to the first state, at or after the move's end, with the marker within tolerance_mm of the centre; null if no move was re-centred."),
    ("retina_contacts", "Steps played during which the instrument tip came within the contact distance of the retina (the instrument moves with the scene, not the microscope, so policies differ here only by the steps they played)."),
    ("ci95", "95% percentile-bootstrap interval [low, high] of a metric, resampling whole episodes with replacement (bootstrap_resamples times, seeded; closed loop the test scenes, open loop the render test split's episodes; the same resamples for every policy); null where the metric is undefined on every resample."),
    ("classification_near_optimal", "The classification block with the near-optimal rule: a chosen move counts as correct when its predicted distance (the oracle's one-step prediction) is within near_optimal.epsilon_mm (plus the oracle's 1 nm tie tolerance) of the best move's. Each frame's label is the chosen action if it was near-optimal, else the oracle's label; so an action's precision is the share of its choices that were near-optimal, and its recall the share of the frames credited to it (chosen and near-optimal) among those plus the frames labelled with it by the oracle on which a move outside the near-optimal set was chosen. Macro and weighted means, confusion and support follow that label. AUC ranks each action's margin against its membership of the near-optimal set."),
    ("near_optimal_accuracy_by_epsilon", "The near-optimal accuracy (share of frames whose chosen move is within epsilon of the best move's predicted distance) at each epsilon_mm from 0 to half a pixel at the retina plane (near_optimal.half_pixel_mm)."),
    ("paired_differences", "For each learned policy (dqn, tabular) and each baseline (visual_servo, random, oracle): the learned policy's control metric minus the baseline's (difference), and for the centring errors their ratio, each with a 95% paired bootstrap interval: both measured on the same resampled test scenes."),
    ("open_loop_mcnemar", "For each learned policy and each baseline, on the open-loop frames both labelled: frames, both_right, only_learned_right, only_baseline_right, both_wrong (right: the chosen action is the oracle's label), and p_value, McNemar's exact two-sided test of the two discordant counts (min(1, 2 P(X <= min)) under Binomial(only_learned_right + only_baseline_right, 1/2), as statsmodels' mcnemar(exact=True))."),
    ("difference", "A paired difference: the learned policy's metric minus the baseline's, on all test scenes."),
    ("ratio", "A paired ratio: the learned policy's metric divided by the baseline's, on all test scenes."),
    ("marker_localisation", "Present when a visual_servo policy is evaluated: how well its marker detector (the centre of the ellipse fitted to the marker's rim in the frame's pixels) locates the marker on the render stage's test frames in which the marker is in view, against the exact label (the projected marker centre)."),
    ("per_scene", "For each policy, its closed-loop figures on each test scene alone, in scene order (centring_error_mm_mean, centring_error_mm_budget_mean and within_tolerance_fraction as in the control block; lost: the marker left the field stop), and open_loop_accuracy: on each held-out episode labelled open loop, in episode order, the share of its frames whose chosen action is the oracle's label. An aggregate over training seeds resamples these."),
    ("lost", "Per scene: whether the marker left the field stop before the step budget ended."),
    ("open_loop_accuracy", "Per held-out episode: the share of its open-loop frames on which the chosen action equals the oracle's label."),
    ("robustness", "Present when the evaluate stage has held-out conditions: for each condition and severity level (1 the mildest; settings: the simulate and render fields it sets), each policy's figures with the models and the servo's calibration as trained on nominal conditions, on the same closed-loop scenes and the same held-out episodes re-simulated and re-rendered under the level; robustness.parquet holds its rows."),
    ("nominal", "A robustness figure on nominal conditions (as in policies and open_loop)."),
    ("shifted", "The same figure under the condition's level."),
    ("change", "shifted minus nominal."),
    ("change_ci95", "95% paired bootstrap interval of the change: nominal and shifted measured on the same resampled scenes (closed loop) or held-out episodes (open loop); null for the servo detector's figures, which are counted over frames."),
    ("servo_located_fraction", "Share of the frames with the marker in view on which the visual servo's detector found it."),
    ("servo_localisation_error_px_mean", "Mean distance between the detector's estimate and the exact label on the frames on which it found the marker, px."),
    ("split", "The dataset file a block was measured on."),
    ("frames_in_view", "Frames of the split with the marker centre imaged inside the field stop: the frames the detector is measured on."),
    ("located_fraction", "Share of the frames with the marker in view on which the detector found it at all."),
    ("ellipse_fitted_fraction", "Share of the frames on which it was found whose rim ellipse was fitted (the others fall back to the excess-green centroid)."),
    ("error_px", "The distance between the detector's estimate (the ellipse centre, or the centroid where no ellipse was fitted) and the exact label, px, over the frames on which it was found: mean, median (p50), 95th percentile (p95, linear interpolation) and max."),
    ("centroid_error_px", "The same for the plain excess-green centroid of the marker's pixels (the first guess, which the shaft's occlusion of the disc biases), px."),
    ("p50", "The median (50th percentile, linear interpolation)."),
    ("p95", "The 95th percentile (linear interpolation)."),
    ("mean", "The arithmetic mean."),
    ("max", "The largest value."),
    ("servo_calibration", "Present when a visual_servo policy is evaluated: the affine map from the located marker's image offset from the image centre (px) to its offset from the field-of-view centre in the retina plane (mm) that the servo's law uses, fitted by least squares on the render stage's train split (never a test frame); null when that split has fewer than 10 usable frames, and the law is then the nominal one (working distance / focal length)."),
    ("mm_per_px", "The map's linear part: rows x and y (mm), columns u and v (px)."),
    ("offset_mm", "The map's constant part, mm."),
    ("calibration_frames", "Frames the map was fitted on: those of the split with the marker in view and located."),
    ("residual_mm_rms", "Root-mean-square distance between the fitted and the true retina-plane offsets over those frames, mm."),
];

/// The definitions, serialised as `{key: definition}`.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Definitions;

impl Serialize for Definitions {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(DEFINITIONS.iter().map(|(k, v)| (k, v)))
    }
}

/// The text of `metrics.json`: keys sorted at every level (through `serde_json::Value`, whose
/// map keeps its keys in order), pretty-printed, with a final newline.
pub(crate) fn text(metrics: &Metrics) -> Result<String, serde_json::Error> {
    let value = serde_json::to_value(metrics)?;
    Ok(format!("{}\n", serde_json::to_string_pretty(&value)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::classification::classify;
    use crate::evaluation::control::{control_metrics, EpisodeTrace};
    use crate::evaluation::marker::Localisation;
    use crate::evaluation::metrics::{
        CalibrationBlock, ClassificationBlock, ControlBlock, Intervals, LocalisationBlock,
    };
    use crate::evaluation::servo::Calibration;
    use serde_json::{json, Value};

    /// Every key of `v`, at every depth below objects (not inside arrays).
    fn keys(v: &Value, out: &mut Vec<String>) {
        if let Value::Object(m) = v {
            for (k, x) in m {
                out.push(k.clone());
                keys(x, out);
            }
        }
    }

    #[test]
    fn every_emitted_key_is_defined() {
        let names: Vec<String> = ["a", "b"].iter().map(|s| s.to_string()).collect();
        let c = classify(&[0, 1], &[0, 0], &[vec![0.6, 0.4], vec![0.7, 0.3]], 2).unwrap();
        let e = EpisodeTrace {
            budget_steps: 1,
            states: vec![],
            lost: false,
            recentres: vec![],
        };
        let m = control_metrics(&[&e], 0.5);
        let cj = serde_json::to_value(ClassificationBlock::new(c, &names)).unwrap();
        let kj = serde_json::to_value(ControlBlock {
            metrics: m,
            tolerance_mm: 0.5,
            ci95: Intervals::default(),
        })
        .unwrap();
        let mut l = Localisation::default();
        l.add(None, [0.0, 0.0]);
        let lj =
            serde_json::to_value(LocalisationBlock::new(&l, "render/test.parquet".into())).unwrap();
        let samples: Vec<([f64; 2], [f64; 2])> = (0..12)
            .map(|k| ([(k % 4) as f64, (k / 4) as f64], [0.0, 0.0]))
            .collect();
        let cal = Calibration::fit(&samples).unwrap();
        let calj = serde_json::to_value(CalibrationBlock::new(&cal, "render/train.parquet".into()))
            .unwrap();
        let mut all = Vec::new();
        for v in [&cj, &kj, &lj, &calj] {
            keys(v, &mut all);
        }
        let defs = serde_json::to_value(Definitions).unwrap();
        // Action names key the per-action maps; `roc` defines its curves' fpr and tpr.
        let named = |k: &&String| !names.contains(k) && !["fpr", "tpr"].contains(&k.as_str());
        for k in all.iter().filter(named) {
            assert!(defs.get(k).is_some(), "{k} has no definition");
        }
        assert_eq!(lj["error_px"]["mean"], Value::Null);
        // Undefined values are JSON null, never a made-up number; no ci95 without resamples.
        assert_eq!(kj["centring_error_mm_mean"], Value::Null);
        assert_eq!(cj["accuracy"], json!(0.5));
        assert!(cj.get("ci95").is_none());
        assert_eq!(kj["ci95"], json!({}));
    }
}
