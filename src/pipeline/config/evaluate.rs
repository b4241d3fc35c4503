//! The `evaluate` stage's parameters: the held-out test scenes, the thresholds of the
//! metrics and the policies measured.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Parameters of an `evaluate` stage: every named policy plays the same held-out test scenes
/// in closed loop, and (optionally) labels the render stage's test frames open loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateConfig {
    /// The simulate stage (the scene), the render stage that reads it (look and resolution of
    /// the frames; its test split for open loop), then the train stages whose agents are
    /// evaluated, in that order.
    pub inputs: Vec<String>,
    /// Closed-loop test scenes each policy plays (from their own seed stream, `evaluate-scenes`,
    /// never a training or dataset scene).
    pub episodes: u32,
    /// Step limit of a test episode, control steps.
    pub steps_per_episode: u32,
    /// The marker counts as centred within this distance of the field-of-view centre, mm.
    #[serde(default = "d_tolerance")]
    pub tolerance_mm: f64,
    /// Bootstrap resamples of the test episodes for the 95% intervals.
    #[serde(default = "d_resamples")]
    pub bootstrap_resamples: u32,
    /// Also label every frame of the render stage's test split (open loop).
    #[serde(default = "d_open_loop")]
    pub open_loop: bool,
    /// Near the centre or on a diagonal the oracle's label is nearly arbitrary (every move
    /// leaves the marker about as far off), so the frames with an unambiguous label also get a
    /// classification block of their own: the marker at least this far from the field-of-view
    /// centre, mm ...
    #[serde(default = "d_unambiguous_mm")]
    pub unambiguous_min_error_mm: f64,
    /// ... and its offset along one axis at least this many times the other.
    #[serde(default = "d_unambiguous_ratio")]
    pub unambiguous_axis_ratio: f64,
    /// A move whose predicted distance (the oracle's one-step prediction) is within this of the
    /// best move's counts as correct in the `classification_near_optimal` blocks, mm. The
    /// default, 10 um, is the low end of physiological hand tremor: a worse move below it harms
    /// nothing. Fixed before the run, never tuned to it; must be below the action step (a whole
    /// step would make every move near-optimal).
    #[serde(default = "d_near_optimal_mm")]
    pub near_optimal_epsilon_mm: f64,
    /// The policies, by name (names appear in `metrics.json` and `predictions.parquet`).
    pub policies: BTreeMap<String, PolicyConfig>,
    /// Which held-out data the policies are scored on: `val` while developing (every choice of
    /// a setting, an ablation's winner, a constant is made there), `test` for a published
    /// result (each test evaluation run is recorded in the pipeline's test ledger, which
    /// `fovea publish` copies into `run.json`). Left out: `test`, as before the option existed.
    #[serde(default, skip_serializing_if = "EvalSplit::is_test")]
    pub split: EvalSplit,
    /// Held-out surgical conditions, applied at evaluation only (the robustness benchmark):
    /// condition name -> its severity levels, mildest first, each a map of fields of the
    /// evaluate stage's simulate stage (`simulate.eye.motion_mm`) or render stage
    /// (`render.optics.noise_sigma`) to the values they take under it. Every policy plays the
    /// same closed-loop scenes, and labels the same held-out episodes re-simulated and
    /// re-rendered, under each level; models and the servo's calibration stay as trained on
    /// nominal conditions. A level is checked like a `-S` setting of the pipeline. Left out:
    /// none, as before the option.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub conditions: BTreeMap<String, Vec<BTreeMap<String, serde_yaml::Value>>>,
}

/// The held-out data an evaluate stage scores on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalSplit {
    /// Closed-loop scenes from the `val-scenes` stream and the render stage's val split.
    Val,
    /// Closed-loop scenes from the `evaluate-scenes` stream and the render stage's test split:
    /// the sealed test.
    #[default]
    Test,
}

impl EvalSplit {
    pub(crate) fn is_test(&self) -> bool {
        *self == EvalSplit::Test
    }

    /// The dataset split whose frames are labelled open loop.
    pub(crate) fn dataset_split(self) -> crate::dataset::Split {
        match self {
            EvalSplit::Val => crate::dataset::Split::Val,
            EvalSplit::Test => crate::dataset::Split::Test,
        }
    }
}

fn d_tolerance() -> f64 {
    0.5
}
fn d_resamples() -> u32 {
    1000
}
fn d_open_loop() -> bool {
    true
}
fn d_unambiguous_mm() -> f64 {
    0.3
}
fn d_unambiguous_ratio() -> f64 {
    1.5
}
fn d_near_optimal_mm() -> f64 {
    0.01
}

/// One evaluated policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub kind: PolicyKind,
    /// The train stage whose agent this is (`dqn`, `tabular` and `supervised` only; it must be one of the
    /// evaluate stage's inputs and have trained that agent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    /// `visual_servo` only: proportional gain of the image-based law, the share of the measured
    /// offset the field of view is commanded to move per control step (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
}

/// Policies an evaluate stage can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// A train stage's CNN-DQN, greedy on its Q-values.
    Dqn,
    /// A train stage's tabular Q-learning agent, greedy.
    Tabular,
    /// A train stage's supervised (behaviour-cloning) network, greedy on its outputs.
    Supervised,
    /// Classical image-based visual servoing on the marker detected in the frame's pixels.
    VisualServo,
    /// Uniformly random actions.
    Random,
    /// The oracle's label (`scene::oracle`).
    Oracle,
}

impl PolicyKind {
    /// The kind as written in YAML.
    pub(crate) fn name(self) -> &'static str {
        match self {
            PolicyKind::Dqn => "dqn",
            PolicyKind::Tabular => "tabular",
            PolicyKind::Supervised => "supervised",
            PolicyKind::VisualServo => "visual_servo",
            PolicyKind::Random => "random",
            PolicyKind::Oracle => "oracle",
        }
    }

    /// Whether the policy was learned by a train stage (the evaluate stage reports each learned
    /// policy's paired difference from each baseline, the others).
    pub(crate) fn is_learned(self) -> bool {
        match self {
            PolicyKind::Dqn | PolicyKind::Tabular | PolicyKind::Supervised => true,
            PolicyKind::VisualServo | PolicyKind::Random | PolicyKind::Oracle => false,
        }
    }
}
