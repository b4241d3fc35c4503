//! The pipeline file's schema: what a researcher may write in `pipelines/*.yaml`.
//!
//! Every struct denies unknown fields so that a typo is an error, not a silently ignored
//! setting. Defaults are physically plausible for vitreoretinal surgery; ranges are
//! `[low, high]` pairs from which each episode draws uniformly. Checking values (ranges,
//! positivity, split fractions, stage graph) is `pipeline::validate`'s job, not serde's.
//!
//! Defaults live in one place per struct: a struct whose every field has one is
//! `#[serde(default)]` and takes them from its `impl Default`, so a missing block and a missing
//! field agree; a struct with required fields (a stage's parameters, the file itself) names a
//! `d_*` function per defaulted field instead.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A whole pipeline file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Names the output folders `datasets/<name>/` and `reports/<name>/`.
    pub name: String,
    /// What the experiment is, in a sentence or two (at most 1000 bytes): the results page
    /// shows it beside the run. Not part of any stage's key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Root of every random draw in the run.
    pub seed: u64,
    /// Worker threads for episode-parallel stages.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Named stages, run in dependency order.
    pub stages: BTreeMap<String, StageConfig>,
    /// A sweep: field paths (`stages.train.learning_rate`, `seed`) to lists of values. The
    /// pipeline runs once per combination, each variant under its own name and outputs
    /// (`pipeline::overrides::variants`). Empty: no sweep (and left out of the config hash).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub matrix: BTreeMap<String, Vec<serde_yaml::Value>>,
}

fn default_threads() -> usize {
    2
}

/// One stage: its kind, the stages it reads, and its kind's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StageConfig {
    /// Rolls out episodes of the surgical scene and records their states and labels.
    Simulate(SimulateConfig),
    /// Renders microscope frames for a simulate stage's episodes and writes the datasets.
    Render(RenderConfig),
    /// Trains an agent online against the simulated scene (paper Algorithm 1).
    Train(TrainConfig),
    /// Runs trained agents and baselines on held-out test scenes and measures them.
    Evaluate(EvaluateConfig),
    /// Writes the pipeline's report (`reports/<pipeline>/`) from an evaluate stage's metrics,
    /// the training logs and the test frames upstream of it.
    Report(ReportConfig),
}

impl StageConfig {
    /// The stage's kind.
    pub(crate) fn kind(&self) -> super::StageKind {
        use super::StageKind as K;
        match self {
            StageConfig::Simulate(_) => K::Simulate,
            StageConfig::Render(_) => K::Render,
            StageConfig::Train(_) => K::Train,
            StageConfig::Evaluate(_) => K::Evaluate,
            StageConfig::Report(_) => K::Report,
        }
    }

    /// Names of the stages this one takes input from.
    pub(crate) fn inputs(&self) -> &[String] {
        match self {
            StageConfig::Simulate(_) => &[],
            StageConfig::Render(r) => &r.inputs,
            StageConfig::Train(t) => &t.inputs,
            StageConfig::Evaluate(e) => &e.inputs,
            StageConfig::Report(r) => &r.inputs,
        }
    }
}

/// Fractions of the episodes that go to each split; whole episodes, in episode order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    pub train: f64,
    pub val: f64,
    pub test: f64,
}

impl Default for Splits {
    fn default() -> Self {
        Splits {
            train: 0.7,
            val: 0.15,
            test: 0.15,
        }
    }
}

/// Parameters of a `simulate` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateConfig {
    /// Number of episodes in all splits together.
    pub episodes: u32,
    /// Step limit of an episode (truncation), control steps.
    pub steps_per_episode: u32,
    #[serde(default)]
    pub splits: Splits,
    /// Control (and frame) rate of the microscope loop, Hz.
    #[serde(default = "d_control_hz")]
    pub control_hz: f64,
    /// Physics steps per control step.
    #[serde(default = "d_substeps")]
    pub physics_substeps: u32,
    #[serde(default)]
    pub eye: EyeConfig,
    #[serde(default)]
    pub instrument: InstrumentConfig,
    #[serde(default)]
    pub microscope: MicroscopeConfig,
    #[serde(default)]
    pub behaviour: BehaviourConfig,
}

fn d_control_hz() -> f64 {
    10.0
}
fn d_substeps() -> u32 {
    8
}

impl SimulateConfig {
    /// `episodes` episodes of at most `steps_per_episode` control steps, every other parameter
    /// at the default a pipeline file gets when it leaves it out.
    pub fn with_defaults(episodes: u32, steps_per_episode: u32) -> Self {
        SimulateConfig {
            episodes,
            steps_per_episode,
            splits: Splits::default(),
            control_hz: d_control_hz(),
            physics_substeps: d_substeps(),
            eye: EyeConfig::default(),
            instrument: InstrumentConfig::default(),
            microscope: MicroscopeConfig::default(),
            behaviour: BehaviourConfig::default(),
        }
    }
}

/// The eye globe and the patient's slow eye motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EyeConfig {
    /// Outer radius of the globe (sclera), mm. Adult eyes: about 12.
    pub radius_mm: f64,
    /// Thickness of sclera + choroid, mm: the retina is the sphere of radius
    /// `radius_mm - wall_thickness_mm`.
    pub wall_thickness_mm: f64,
    /// Standard deviation of the slow drift of the globe in the retina plane, mm (0 = still).
    pub motion_mm: f64,
    /// Time constant of that drift, s.
    pub motion_time_constant_s: f64,
}

impl Default for EyeConfig {
    fn default() -> Self {
        EyeConfig {
            radius_mm: 12.0,
            wall_thickness_mm: 1.0,
            motion_mm: 0.0,
            motion_time_constant_s: 4.0,
        }
    }
}

/// The instrument, its trocar and its random 3-D motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InstrumentConfig {
    /// Shaft diameter, mm (23 G: 0.6).
    pub shaft_diameter_mm: f64,
    /// Diameter of the circular marker disc, mm.
    pub marker_diameter_mm: f64,
    /// Distance from the tip up the shaft to the marker's centre, mm.
    pub marker_offset_mm: f64,
    /// Polar angle of the trocar from the anterior pole (+z), degrees (pars plana: ~50).
    pub trocar_polar_deg: f64,
    /// Range of the trocar's azimuth about the optical axis, degrees, drawn per episode.
    pub trocar_azimuth_deg: [f64; 2],
    /// Radius of the region of the retina plane the tip wanders in, around the pole, mm.
    pub workspace_radius_mm: f64,
    /// Range of the marker's height above the retina, mm.
    pub marker_height_mm: [f64; 2],
    /// RMS speed of the smooth wander (Ornstein-Uhlenbeck velocity), mm/s, drawn per episode.
    pub wander_speed_mm_s: [f64; 2],
    /// Correlation time of the wander velocity, s.
    pub wander_time_constant_s: f64,
    /// Physiological tremor frequency range, Hz.
    pub tremor_hz: [f64; 2],
    /// Tremor amplitude range, mm (tens of micrometres).
    pub tremor_amplitude_mm: [f64; 2],
    /// Mean rate of quick repositioning moves, per second.
    pub quick_move_rate_hz: f64,
    /// Range of the length of a quick move, mm.
    pub quick_move_distance_mm: [f64; 2],
    /// Duration of a quick move, s.
    pub quick_move_duration_s: f64,
    /// Tip-to-retina distance below which the tip counts as touching the retina, mm.
    pub contact_distance_mm: f64,
}

impl Default for InstrumentConfig {
    fn default() -> Self {
        InstrumentConfig {
            shaft_diameter_mm: 0.6,
            marker_diameter_mm: 1.2,
            marker_offset_mm: 1.5,
            trocar_polar_deg: 50.0,
            trocar_azimuth_deg: [150.0, 210.0],
            workspace_radius_mm: 3.0,
            marker_height_mm: [1.5, 3.5],
            wander_speed_mm_s: [0.4, 1.0],
            wander_time_constant_s: 1.0,
            tremor_hz: [8.0, 12.0],
            tremor_amplitude_mm: [0.01, 0.04],
            quick_move_rate_hz: 0.1,
            quick_move_distance_mm: [1.0, 2.0],
            quick_move_duration_s: 0.3,
            contact_distance_mm: 0.05,
        }
    }
}

/// The microscope on its robot arm, and the discrete actions that move its field of view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MicroscopeConfig {
    /// Distance from the (effective) lens centre to the retina plane at home, mm.
    pub working_distance_mm: f64,
    /// Full field-of-view angle across the image side, degrees.
    pub field_of_view_deg: f64,
    /// Radius of the circular field stop as a fraction of the half image side, (0, 1].
    pub field_stop_fraction: f64,
    /// How far one action moves the field of view in the retina plane, mm.
    pub action_step_mm: f64,
    /// Adds a fifth action, `stay`, to the paper's four.
    pub stay_action: bool,
    /// Travel limit of each of the arm's two translation joints from home, mm.
    pub joint_travel_mm: f64,
    /// Natural frequency of the arm's joint position servos, Hz.
    pub servo_hz: f64,
}

impl Default for MicroscopeConfig {
    fn default() -> Self {
        MicroscopeConfig {
            working_distance_mm: 40.0,
            field_of_view_deg: 14.0,
            field_stop_fraction: 0.95,
            action_step_mm: 0.3,
            stay_action: false,
            joint_travel_mm: 8.0,
            servo_hz: 6.0,
        }
    }
}

/// The policy that drives the microscope while a dataset is recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BehaviourConfig {
    pub policy: BehaviourPolicy,
    /// Share of steps on which a uniformly random action replaces the policy's, [0, 1].
    pub random_fraction: f64,
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            policy: BehaviourPolicy::Oracle,
            random_fraction: 0.2,
        }
    }
}

/// Behaviour policies available while recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BehaviourPolicy {
    /// The oracle action (see `scene::oracle`).
    Oracle,
    /// Uniformly random actions.
    Random,
}

/// Parameters of a `render` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderConfig {
    /// The simulate stage whose episodes are rendered (exactly one).
    pub inputs: Vec<String>,
    /// Side of the square frames, pixels (the paper: 128).
    #[serde(default = "d_resolution")]
    pub resolution: u32,
    #[serde(default)]
    pub lighting: LightingConfig,
    #[serde(default)]
    pub optics: OpticsConfig,
    /// Rows per Parquet row group (bounded so a group stays well under ~100 MB).
    #[serde(default = "d_row_group")]
    pub row_group_rows: usize,
}

fn d_resolution() -> u32 {
    128
}
fn d_row_group() -> usize {
    4096
}

impl RenderConfig {
    /// `resolution`-pixel frames of the stages `inputs`, every other parameter at the default a
    /// pipeline file gets when it leaves it out.
    pub fn with_defaults(inputs: Vec<String>, resolution: u32) -> Self {
        RenderConfig {
            inputs,
            resolution,
            lighting: LightingConfig::default(),
            optics: OpticsConfig::default(),
            row_group_rows: d_row_group(),
        }
    }
}

/// Endo-illumination and ambient light, drawn per episode and drifting within it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightingConfig {
    /// Range of the spot centre's offset from the pole in the retina plane, mm.
    pub spot_offset_mm: [f64; 2],
    /// Range of the spot's radius (1/e² of the Gaussian), mm.
    pub spot_radius_mm: [f64; 2],
    /// Range of the spot's peak intensity (relative; 1 = nominal).
    pub intensity: [f64; 2],
    /// Range of the light's colour temperature, kelvin.
    pub colour_temperature_k: [f64; 2],
    /// Range of the ambient (diffuse) light level, relative.
    pub ambient: [f64; 2],
    /// RMS drift of the spot centre within an episode, mm.
    pub drift_mm: f64,
    /// Range of the darkness of the instrument's shadow, [0, 1].
    pub shadow_strength: [f64; 2],
}

impl Default for LightingConfig {
    fn default() -> Self {
        LightingConfig {
            spot_offset_mm: [0.0, 3.0],
            spot_radius_mm: [3.0, 6.0],
            intensity: [0.8, 1.2],
            colour_temperature_k: [3500.0, 6500.0],
            ambient: [0.15, 0.35],
            drift_mm: 0.3,
            shadow_strength: [0.3, 0.6],
        }
    }
}

/// Sensor and lens effects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpticsConfig {
    /// Range of the sensor noise's standard deviation, in 8-bit grey levels.
    pub noise_sigma: [f64; 2],
    /// Blur radius per millimetre of distance from the focal plane, pixels/mm at 128 px
    /// (scaled with resolution). 0 disables defocus.
    pub defocus_px_per_mm: f64,
    /// Range of the focal plane's height above the retina, mm, drawn per episode.
    pub focus_height_mm: [f64; 2],
}

impl Default for OpticsConfig {
    fn default() -> Self {
        OpticsConfig {
            noise_sigma: [1.0, 4.0],
            defocus_px_per_mm: 0.6,
            focus_height_mm: [0.0, 1.5],
        }
    }
}

/// Parameters of a `train` stage. Defaults follow Stable-Baselines3's and CleanRL's published
/// DQN defaults, scaled to episodes of tens of steps; `pipelines/*.yaml` explain their choices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The simulate stage (the scene to train in) and the render stage (the look and
    /// resolution of the frames, and the labelled frames used for evaluation), in that order.
    pub inputs: Vec<String>,
    /// Which agent learns.
    #[serde(default)]
    pub agent: AgentKind,
    /// Training episodes (the paper's "epochs": 1000). Each is a fresh scene, never a test one.
    pub episodes: u32,
    /// Episodes collected in parallel between learner updates with the same policy. Fixed here,
    /// not tied to `threads`, so the thread count changes only the speed.
    #[serde(default = "d_round")]
    pub episodes_per_round: u32,
    #[serde(default)]
    pub network: NetworkConfig,
    /// Discount factor.
    #[serde(default = "d_gamma")]
    pub gamma: f64,
    /// Adam's learning rate.
    #[serde(default = "d_lr")]
    pub learning_rate: f64,
    /// The learning rate at the last episode as a fraction of `learning_rate`, reached linearly
    /// over the episodes (1: constant). A decaying rate lets the last weights settle instead of
    /// jittering with the TD targets' noise.
    #[serde(default = "d_lr_final_fraction")]
    pub learning_rate_final_fraction: f64,
    /// Mini-batch size (paper Table 2: 64).
    #[serde(default = "d_batch")]
    pub batch_size: usize,
    /// Replay buffer capacity, transitions.
    #[serde(default = "d_buffer")]
    pub buffer_size: usize,
    /// Environment steps before learning starts.
    #[serde(default = "d_learning_starts")]
    pub learning_starts: u64,
    /// Environment steps per gradient step.
    #[serde(default = "d_train_every")]
    pub train_every: u64,
    /// Gradient steps between target-network refreshes (with `tau` = 1: a hard copy).
    #[serde(default = "d_target_every")]
    pub target_update_every: u64,
    /// Soft-update rate of the target network at each refresh, (0, 1].
    #[serde(default = "d_tau")]
    pub tau: f64,
    /// Double DQN: the online network picks the next action, the target network values it.
    #[serde(default)]
    pub double_dqn: bool,
    /// Advantage learning (Bellemare et al. 2016, "Increasing the action gap"): every TD target
    /// is lowered by `alpha * (max_b Q_target(s, b) - Q_target(s, a))`, which leaves the best
    /// action's target as it is and lowers the others', widening the gap between the greedy
    /// action and the rest (the moves near the centre differ by micrometres). `alpha` in
    /// [0, 1); 0, the default, is plain Q-learning. DQN only.
    #[serde(default)]
    pub advantage_learning: f64,
    /// n-step returns (Sutton 1988; one of Rainbow's parts, Hessel et al. 2018): each stored
    /// transition's reward sums the next `n_step` shaped rewards, discounted, and its target
    /// bootstraps from the state `n_step` steps on with `gamma^n_step` (fewer steps where the
    /// episode ends first; none past a loss of the marker). Rewards reach the values of the
    /// states that earned them in fewer updates, at the price of some off-policy bias. 1, the
    /// default, is the paper's one-step target. 1 to 10; DQN only.
    #[serde(default = "d_n_step")]
    pub n_step: u32,
    #[serde(default)]
    pub loss: LossKind,
    /// Gradient-norm clipping: each update's gradient is rescaled to at most this global L2
    /// norm (Stable-Baselines3's DQN default: 10). A large value turns it off in effect.
    #[serde(default = "d_max_grad_norm")]
    pub max_grad_norm: f64,
    /// Subtracted from the reward of the step that loses the marker (terminates), mm, or
    /// `auto`. Eq. 8 alone pays minus the distance on every step and nothing after the end, so
    /// a far-sighted agent would rather lose the marker than centre it; the penalty makes losing
    /// it cost more than any centring. It must be at least [`TrainConfig::penalty_floor_mm`]
    /// (validated); `auto` is that floor. The datasets keep the plain Eq. 8 reward.
    #[serde(default)]
    pub lost_marker_penalty_mm: PenaltySetting,
    #[serde(default)]
    pub exploration: ExplorationConfig,
    /// Evaluate the greedy policy on the render stage's train and val frames every this many
    /// episodes (and after the last).
    #[serde(default = "d_eval_every")]
    pub eval_every: u32,
    /// At most this many frames per split in each evaluation.
    #[serde(default = "d_eval_frames")]
    pub eval_frames: usize,
    /// Fill the replay buffer with the render stage's train-split transitions before training.
    #[serde(default)]
    pub offline_pretrain: bool,
    /// DQfD (Hester et al. 2018): learn from the render stage's train-split transitions as
    /// demonstrations, with a large-margin loss towards the oracle's label. Absent: off (the
    /// paper's plain DQN).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstrations: Option<DemonstrationConfig>,
    /// `agent: supervised` only: stop after this many epochs without a better val accuracy
    /// (default 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub early_stopping_patience: Option<u32>,
    /// `agent: dqn` only: which weights become the model. `last` (the default): the online
    /// network after the last episode; `best_val`: the online network at the periodic
    /// evaluation with the highest greedy accuracy on the render stage's val split (early
    /// stopping on val; the test scenes are never looked at).
    #[serde(default)]
    pub model_selection: ModelSelection,
    /// Write a resumable checkpoint every this many episodes.
    #[serde(default = "d_checkpoint_every")]
    pub checkpoint_every: u32,
    #[serde(default)]
    pub tabular: TabularConfig,
}

/// Removes from a stage's serialised parameters (`serde_json`, as the engine keys them) the
/// train options added after stage keys were first recorded, while each has the value that
/// behaves exactly as before it existed: `advantage_learning: 0`, `n_step: 1`,
/// `network.dueling: false` and `network.previous_action: false`.
/// Adding an option thus left every stage made before it, and every committed lock file, up to
/// date; set, it is keyed like any other parameter. A new option with such an off value is
/// listed here.
pub(crate) fn drop_options_left_off(params: &mut serde_json::Value) {
    let Some(m) = params.as_object_mut() else {
        return;
    };
    if m.get("kind").and_then(|k| k.as_str()) != Some("train") {
        return;
    }
    if m.get("advantage_learning").and_then(|v| v.as_f64()) == Some(0.0) {
        m.remove("advantage_learning");
    }
    if m.get("n_step").and_then(|v| v.as_u64()) == Some(1) {
        m.remove("n_step");
    }
    if let Some(n) = m.get_mut("network").and_then(|n| n.as_object_mut()) {
        for option in ["dueling", "previous_action"] {
            if n.get(option) == Some(&serde_json::Value::Bool(false)) {
                n.remove(option);
            }
        }
    }
}

fn d_n_step() -> u32 {
    1
}
fn d_round() -> u32 {
    2
}
fn d_gamma() -> f64 {
    0.9
}
fn d_lr() -> f64 {
    1e-4
}
fn d_lr_final_fraction() -> f64 {
    1.0
}
fn d_batch() -> usize {
    64
}
fn d_buffer() -> usize {
    20_000
}
fn d_learning_starts() -> u64 {
    500
}
fn d_train_every() -> u64 {
    4
}
fn d_target_every() -> u64 {
    250
}
fn d_tau() -> f64 {
    1.0
}
fn d_max_grad_norm() -> f64 {
    10.0
}
fn d_eval_every() -> u32 {
    10
}
fn d_eval_frames() -> usize {
    256
}
fn d_checkpoint_every() -> u32 {
    25
}

/// `lost_marker_penalty_mm` as written: a value in mm, or `auto` (the smallest value that
/// keeps re-centring better than losing the marker from anywhere in view; see
/// [`TrainConfig::penalty_floor_mm`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub enum PenaltySetting {
    #[default]
    Auto,
    Mm(f64),
}

impl Serialize for PenaltySetting {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match *self {
            PenaltySetting::Auto => s.serialize_str("auto"),
            PenaltySetting::Mm(mm) => s.serialize_f64(mm),
        }
    }
}

impl<'de> Deserialize<'de> for PenaltySetting {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = PenaltySetting;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number of mm or \"auto\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Self::Value, E> {
                Ok(PenaltySetting::Mm(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Ok(PenaltySetting::Mm(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Self::Value, E> {
                Ok(PenaltySetting::Mm(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
                if v == "auto" {
                    Ok(PenaltySetting::Auto)
                } else {
                    Err(E::invalid_value(serde::de::Unexpected::Str(v), &self))
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl MicroscopeConfig {
    /// Radius of the field stop's footprint on the retina plane at the working distance, mm:
    /// how far from the field-of-view centre a marker can be and still be seen.
    pub(crate) fn field_stop_radius_mm(&self) -> f64 {
        self.working_distance_mm
            * (self.field_of_view_deg.to_radians() / 2.0).tan()
            * self.field_stop_fraction
    }
}

impl TrainConfig {
    /// The smallest lost-marker penalty under which losing the marker is never the better
    /// move, mm: the largest discounted cost of staying in view for the rest of an episode,
    /// the field stop's radius `R` on every one of the `T` steps left, `R (1 - gamma^T) /
    /// (1 - gamma)` (`R T` at gamma 1). Below it, with gamma 0.9 and a marker near the field
    /// stop, stepping out costs less than re-centring.
    pub(crate) fn penalty_floor_mm(&self, sim: &SimulateConfig) -> f64 {
        let r = sim.microscope.field_stop_radius_mm();
        let t = sim.steps_per_episode as f64;
        let horizon = if self.gamma >= 1.0 {
            t
        } else {
            (1.0 - self.gamma.powf(t)) / (1.0 - self.gamma)
        };
        r * horizon
    }

    /// The lost-marker penalty this stage trains with, mm: the value written, or the floor for
    /// `auto`.
    pub(crate) fn lost_marker_penalty_mm(&self, sim: &SimulateConfig) -> f64 {
        match self.lost_marker_penalty_mm {
            PenaltySetting::Mm(mm) => mm,
            PenaltySetting::Auto => self.penalty_floor_mm(sim),
        }
    }
}

/// Demonstrations for a DQN (DQfD, Hester et al. 2018): every transition of the render
/// stage's train split, kept apart from the replay ring (never evicted), with the oracle's
/// label of its state as the demonstrator's action. They get the TD loss like any transition,
/// and a large-margin loss that makes the labelled action's value beat every other by
/// `margin_mm`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemonstrationConfig {
    /// Share of each mini-batch drawn from the demonstrations (the rest from the replay
    /// buffer), [0, 1].
    pub share: f64,
    /// The margin `l`, in reward units (mm of Eq. 8's distance).
    pub margin_mm: f64,
    /// The margin loss's weight `lambda` beside the TD loss.
    pub weight: f64,
    /// Gradient steps on the demonstrations alone before the first episode (DQfD's
    /// pre-training phase).
    pub pretrain_steps: u64,
}

impl Default for DemonstrationConfig {
    fn default() -> Self {
        DemonstrationConfig {
            share: 0.25,
            margin_mm: 0.1,
            weight: 1.0,
            pretrain_steps: 0,
        }
    }
}

/// Agents a train stage can run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    /// The paper's CNN-DQN on frames.
    #[default]
    Dqn,
    /// Tabular Q-learning (Eq. 10) on the binned marker offset.
    Tabular,
    /// Not the paper's method: the same network trained with cross-entropy on the oracle's
    /// labels of the render stage's train frames (behaviour cloning), early-stopped on val;
    /// `episodes` is then the most epochs.
    Supervised,
}

impl AgentKind {
    /// The agent as written in YAML.
    pub(crate) fn name(self) -> &'static str {
        match self {
            AgentKind::Dqn => "dqn",
            AgentKind::Tabular => "tabular",
            AgentKind::Supervised => "supervised",
        }
    }
}

/// Which of a DQN's weights the train stage keeps as its model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSelection {
    /// The online network after the last episode.
    #[default]
    Last,
    /// The online network at the periodic evaluation (`eval_every`) with the highest greedy
    /// accuracy against the oracle label on the val split; the earliest such on a tie.
    BestVal,
}

impl ModelSelection {
    pub(crate) fn is_last(&self) -> bool {
        *self == ModelSelection::Last
    }
}

/// The TD loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Huber (smooth L1), robust to large TD errors early on.
    #[default]
    Huber,
    /// Squared error, as Eq. 12.
    Mse,
}

/// The CNN of paper Table 1, with widths configurable so smaller presets keep its shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetworkConfig {
    /// Filters of the three 3x3 convolutions.
    pub channels: [usize; 3],
    /// Widths of the two dense layers.
    pub dense: [usize; 2],
    /// Dropout after each dense layer, [0, 1).
    pub dropout: f64,
    /// Operand precision of the large matrix products: `fp32`, `bf16` (Intel AMX, fp32
    /// accumulation; fp32 master weights, optimiser, loss and Q-value head) or `auto` (bf16 where
    /// the CPU has AMX-BF16, fp32 otherwise). The engine keys the stage on the resolved value,
    /// which the manifest, the checkpoint and the report record.
    pub precision: Precision,
    /// A dueling head (Wang et al. 2016): `Q = V + A - mean(A)` from one more output (the state
    /// value `V`), 129 more parameters on Table 1's network. Off (the default): the paper's head.
    pub dueling: bool,
    /// The previous action as an input: its one-hot vector (zeros at an episode's first frame)
    /// joins the flattened features before the first dense layer (`actions x dense[0]` more
    /// weights: 1,024 on Table 1's network). The arm lags its commands, so one frame does not
    /// show the motion still pending. Off (the default): the paper's pixels-only input. For the
    /// agents with a network (dqn, supervised).
    pub previous_action: bool,
}

/// `network.precision` as written: a concrete precision or `auto`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    Fp32,
    Bf16,
    #[default]
    Auto,
}

impl Precision {
    pub(crate) fn is_auto(&self) -> bool {
        *self == Precision::Auto
    }
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            channels: [32, 64, 128],
            dense: [256, 128],
            dropout: 0.5,
            precision: Precision::Auto,
            dueling: false,
            previous_action: false,
        }
    }
}

/// Epsilon-greedy exploration (Eq. 9), decaying linearly over the first `fraction` of the
/// training steps from `initial` to `final`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExplorationConfig {
    pub initial: f64,
    #[serde(rename = "final")]
    pub final_: f64,
    pub fraction: f64,
}

impl Default for ExplorationConfig {
    fn default() -> Self {
        ExplorationConfig {
            initial: 1.0,
            final_: 0.05,
            fraction: 0.3,
        }
    }
}

/// The tabular agent's state discretisation and step size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TabularConfig {
    /// Bins per image axis of the marker's offset from the centre (odd keeps a centre bin).
    pub bins_per_axis: usize,
    /// Half-width of the binned offset range, as a fraction of the half image side.
    pub range_fraction: f64,
    /// Step size alpha of Eq. 10.
    pub learning_rate: f64,
}

impl Default for TabularConfig {
    fn default() -> Self {
        TabularConfig {
            bins_per_axis: 9,
            range_fraction: 0.5,
            learning_rate: 0.1,
        }
    }
}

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

/// Parameters of a `report` stage. The report reads its evaluate stage's `metrics.json` and
/// `predictions.parquet`, and, found through the stage graph upstream of it, the train stages'
/// logs, the render stage's test frames and every stage's manifest (for provenance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportConfig {
    /// The evaluate stage whose results the report shows (exactly one).
    pub inputs: Vec<String>,
    /// Test frames in the strip of samples (label, marker ellipse and the agent's action drawn
    /// over each); 0 leaves the strip out.
    #[serde(default = "d_sample_frames")]
    pub sample_frames: usize,
    /// The evaluated policy whose per-policy figures (confusion matrix, ROC, states and actions,
    /// Q-values, sample frames) the report draws. Default: the first `dqn` policy by name, else
    /// the first policy by name.
    #[serde(default)]
    pub policy: Option<String>,
}

fn d_sample_frames() -> usize {
    8
}
