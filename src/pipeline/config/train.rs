//! The `train` stage's parameters: the agent, the network, the TD loss, exploration,
//! demonstrations, the tabular agent and the learning schedule.

use super::SimulateConfig;
use serde::{Deserialize, Serialize};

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
    /// Image augmentation of the frames the network learns from (DQN mini-batches, the
    /// supervised agent's batches; never evaluation or acting): each frame of a batch gets its
    /// own draw. Absent: off, as before the option (the stage key is unchanged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<AugmentConfig>,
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

/// Image augmentation of training frames, each part a nuisance of the operating microscope
/// that does not change where the marker is (so the label stays right). Every part is off at
/// its default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Overall gain range: the endo-illuminator's irradiance on the retina falls with the
    /// square of its distance, and a light pipe moved between 5 and 10 mm from the retina
    /// halves or doubles it; [1, 1]: off.
    pub gain: [f64; 2],
    /// Largest per-channel gain change (fraction): the colour of xenon, halogen and LED
    /// sources differs by some 10-30% between channels; 0: off.
    pub channel_gain: f64,
    /// Range of the sigma of added Gaussian sensor noise, 8-bit levels (the render stage's
    /// noise is 1-4 by default; low light raises it); [0, 0]: off.
    pub noise_sigma: [f64; 2],
    /// Probability of a 3x3 box blur (defocus of a fraction of a depth of field, or motion
    /// blur over one exposure).
    pub blur_probability: f64,
    /// Probability of one dark square patch (cutout, DeVries and Taylor 2017): a shadow or a
    /// second instrument passing over part of the fundus.
    pub cutout_probability: f64,
    /// The patch's side as a fraction of the frame's side.
    pub cutout_size_fraction: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            gain: [1.0, 1.0],
            channel_gain: 0.0,
            noise_sigma: [0.0, 0.0],
            blur_probability: 0.0,
            cutout_probability: 0.0,
            cutout_size_fraction: 0.25,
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

/// The TD loss on the taken actions' Q-values, mean over the batch. The one type for it: the
/// network's training step (`agent::net`) takes it as the config gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Huber with threshold 1 (smooth L1, PyTorch's `smooth_l1_loss`), robust to large TD
    /// errors early on.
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
