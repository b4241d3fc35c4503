//! The paper's Q-network and its DQN training step.
//!
//! Architecture (Table 1 of the paper, for 128x128x3 input and 4 actions, 8,515,524
//! parameters): three blocks of 3x3 'same' convolution (32, 64, 128 filters) + ReLU + 2x2 max
//! pooling, flatten (16 x 16 x 128 = 32,768), dense 256 and 128 with ReLU and dropout 0.5, and a
//! linear output with one Q-value per action. Resolution and widths come from [`NetConfig`], so
//! smaller presets keep the same shape.
//!
//! Internally activations are NHWC (frames arrive as row-major `H x W x 3` bytes, so the first
//! layer reads them as they are), convolution kernels are HWIO `[3, 3, c_in, c_out]` and dense
//! weights `[in, out]`. Flattening is therefore in (row, column, channel) order where PyTorch's
//! NCHW flatten is (channel, row, column): the same function up to a fixed permutation of the
//! first dense layer's rows. Everything runs on the CPU, in the rayon pool the caller is in
//! (install a pool to choose the thread count).

use super::{AgentError, Result};
use crate::nn::conv::ConvBlock;
use crate::nn::dense::Dense;
use crate::nn::init::{kaiming_uniform_bound, uniform_tensor};
use crate::nn::optim::{Adam, AdamConfig, Lerp};
use crate::nn::Precision;
use crate::pipeline::limits::{Rule, NETWORK_DROPOUT, RESOLUTION_PX};
use candle_core::{DType, Device, Tensor, Var};
use rand::Rng;
use std::collections::{HashMap, HashSet};
use std::path::Path;

/// The smallest input side the network takes, px: each of the three 2x2 poolings halves it,
/// and the last must leave at least one pixel. Small test networks use it; a pipeline file's
/// render stage has its own, higher minimum, which this asserts is at least this one.
pub(crate) const MIN_RESOLUTION: usize = 8;

const _: () = match RESOLUTION_PX {
    Rule::Int { min, .. } => assert!(min as usize >= MIN_RESOLUTION),
    _ => panic!("pipeline::limits::RESOLUTION_PX is not an integer rule"),
};
/// A train stage's `network.precision` as it runs on this machine: `auto` is bf16 where the CPU
/// has AMX-BF16 and the kernel grants the tile state, fp32 otherwise.
pub(crate) fn resolve_precision(setting: crate::pipeline::config::Precision) -> Precision {
    use crate::pipeline::config::Precision as Setting;
    match setting {
        Setting::Fp32 => Precision::Fp32,
        Setting::Bf16 => Precision::Bf16,
        Setting::Auto => Precision::auto(),
    }
}

/// Shape of the network. `channels` are the three convolution widths, `dense` the two hidden
/// dense widths; `dropout` is the drop probability after each hidden dense layer (training only).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Side of the square input frame, pixels.
    pub resolution: usize,
    pub channels: [usize; 3],
    pub dense: [usize; 2],
    pub actions: usize,
    pub dropout: f64,
    /// Operand precision of the convolutions' and hidden dense layers' products (the Q-value
    /// head, the loss and the optimiser are fp32 in both). Saved with checkpoints, so a run is
    /// never resumed in the other precision.
    #[serde(default)]
    pub precision: Precision,
    /// A dueling head (Wang et al. 2016): the output layer gives one advantage per action and
    /// a state value `V`, and `Q = V + A - mean(A)`. The state's value, which dominates Q and
    /// changes little between neighbouring frames, gets a stream of its own, so the advantages
    /// (micrometres apart near the centre) are learnt from every transition. Off: the paper's
    /// linear head.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub dueling: bool,
    /// The previous action as an input: a one-hot vector of the action taken before this
    /// frame (all zeros at an episode's first frame) joins the flattened features before the
    /// first dense layer. The arm lags its commands, so one frame does not show the motion
    /// still pending; this tells the network which command it is. An input frame then carries
    /// one more byte after its pixels: the previous action's index, or [`NO_PREVIOUS_ACTION`]
    /// (`agent::observation`). Off: the paper's pixels-only input.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub previous_action: bool,
}

/// The byte of an input frame with no previous action (an episode's first frame).
pub(crate) const NO_PREVIOUS_ACTION: u8 = u8::MAX;

impl NetConfig {
    /// The network a train stage trains (and an evaluate stage loads): its `network` block on
    /// the render stage's `resolution`, one output per action.
    pub(crate) fn for_stage(
        cfg: &crate::pipeline::config::TrainConfig,
        resolution: u32,
        actions: usize,
    ) -> Self {
        Self {
            resolution: resolution as usize,
            channels: cfg.network.channels,
            dense: cfg.network.dense,
            actions,
            dropout: cfg.network.dropout,
            precision: resolve_precision(cfg.network.precision),
            dueling: cfg.network.dueling,
            previous_action: cfg.network.previous_action,
        }
    }

    /// The paper's network: 128x128 input, widths 32/64/128 and 256/128, dropout 0.5.
    pub(crate) fn paper(actions: usize) -> Self {
        Self {
            resolution: 128,
            channels: [32, 64, 128],
            dense: [256, 128],
            actions,
            dropout: 0.5,
            precision: Precision::Fp32,
            dueling: false,
            previous_action: false,
        }
    }

    /// The paper's widths on 64x64 frames (2,224,068 parameters with 4 actions): a faster preset
    /// with the same shape.
    #[cfg(test)]
    pub(crate) fn preset64(actions: usize) -> Self {
        Self {
            resolution: 64,
            ..Self::paper(actions)
        }
    }

    pub(crate) fn validate(&self) -> Result<()> {
        let mut problems = Vec::new();
        if self.resolution < MIN_RESOLUTION {
            problems.push(format!(
                "resolution {} is below {MIN_RESOLUTION} (three 2x2 poolings)",
                self.resolution
            ));
        }
        if self.channels.contains(&0) || self.dense.contains(&0) {
            problems.push(format!(
                "zero width in channels {:?} / dense {:?}",
                self.channels, self.dense
            ));
        }
        if self.actions == 0 {
            problems.push("no actions".into());
        }
        if !NETWORK_DROPOUT.allows_num(self.dropout) {
            problems.push(format!(
                "dropout {} is not {}",
                self.dropout,
                NETWORK_DROPOUT.describe()
            ));
        }
        if let Err(why) = self.precision.check_available() {
            problems.push(why);
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(AgentError::Config(problems.join("; ")))
        }
    }

    /// Bytes of one input frame: `resolution^2 * 3` RGB, and one more with the previous
    /// action as an input.
    pub(crate) fn frame_len(&self) -> usize {
        self.pixel_len() + usize::from(self.previous_action)
    }

    /// Bytes of one frame's pixels (`resolution^2 * 3`, RGB).
    pub(crate) fn pixel_len(&self) -> usize {
        self.resolution * self.resolution * 3
    }

    /// Width of the first dense layer's input: the flattened features, and the previous
    /// action's one-hot when it is an input.
    fn dense_input(&self) -> usize {
        self.flat_features()
            + if self.previous_action {
                self.actions
            } else {
                0
            }
    }

    /// Spatial side after the `k`-th pooling (floor division, as PyTorch).
    fn side_after(&self, k: usize) -> usize {
        (0..k).fold(self.resolution, |s, _| s / 2)
    }

    /// Width of the output layer: one value per action, and the state value with a dueling
    /// head.
    fn head_width(&self) -> usize {
        self.actions + usize::from(self.dueling)
    }

    /// Length of the flattened features fed to the first dense layer.
    pub(crate) fn flat_features(&self) -> usize {
        let s = self.side_after(3);
        s * s * self.channels[2]
    }

    /// Every layer's name, output shape (per sample: `[H, W, C]` or `[features]`) and parameter
    /// count, as in the paper's Table 1.
    pub(crate) fn layers(&self) -> Vec<LayerInfo> {
        let mut out = vec![LayerInfo::new(
            "input",
            vec![self.resolution, self.resolution, 3],
            0,
        )];
        let mut cin = 3;
        for (k, &c) in self.channels.iter().enumerate() {
            let s = self.side_after(k);
            out.push(LayerInfo::new(
                format!("conv{}", k + 1),
                vec![s, s, c],
                9 * cin * c + c,
            ));
            out.push(LayerInfo::new(
                format!("pool{}", k + 1),
                vec![s / 2, s / 2, c],
                0,
            ));
            cin = c;
        }
        out.push(LayerInfo::new("flatten", vec![self.flat_features()], 0));
        if self.previous_action {
            out.push(LayerInfo::new(
                "previous_action",
                vec![self.dense_input()],
                0,
            ));
        }
        let mut fin = self.dense_input();
        for (k, &f) in self.dense.iter().enumerate() {
            out.push(LayerInfo::new(
                format!("dense{}", k + 1),
                vec![f],
                fin * f + f,
            ));
            out.push(LayerInfo::new(format!("dropout{}", k + 1), vec![f], 0));
            fin = f;
        }
        out.push(LayerInfo::new(
            "output",
            vec![self.actions],
            fin * self.head_width() + self.head_width(),
        ));
        out
    }

    /// Total number of parameters.
    pub fn param_count(&self) -> usize {
        self.layers().iter().map(|l| l.params).sum()
    }

    /// Name, shape and fan-in of every parameter, in the network's order.
    fn param_specs(&self) -> Vec<ParamSpec> {
        let mut specs = Vec::new();
        let mut cin = 3;
        for (k, &c) in self.channels.iter().enumerate() {
            specs.push(ParamSpec::new(
                format!("conv{}.weight", k + 1),
                vec![3, 3, cin, c],
                9 * cin,
            ));
            specs.push(ParamSpec::new(
                format!("conv{}.bias", k + 1),
                vec![c],
                9 * cin,
            ));
            cin = c;
        }
        let mut fin = self.dense_input();
        let outs = [self.dense[0], self.dense[1], self.head_width()];
        for (k, &f) in outs.iter().enumerate() {
            let name = if k < 2 {
                format!("dense{}", k + 1)
            } else {
                "output".to_string()
            };
            specs.push(ParamSpec::new(format!("{name}.weight"), vec![fin, f], fin));
            specs.push(ParamSpec::new(format!("{name}.bias"), vec![f], fin));
            fin = f;
        }
        specs
    }
}

/// One row of Table 1.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub(crate) struct LayerInfo {
    pub name: String,
    pub output: Vec<usize>,
    pub params: usize,
}

impl LayerInfo {
    fn new(name: impl Into<String>, output: Vec<usize>, params: usize) -> Self {
        Self {
            name: name.into(),
            output,
            params,
        }
    }
}

#[derive(Clone, Debug)]
struct ParamSpec {
    name: String,
    shape: Vec<usize>,
    fan_in: usize,
}

impl ParamSpec {
    fn new(name: String, shape: Vec<usize>, fan_in: usize) -> Self {
        Self {
            name,
            shape,
            fan_in,
        }
    }
}

/// The TD loss on the taken actions' Q-values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum TdLoss {
    /// Huber with threshold 1 (PyTorch's `smooth_l1_loss`), mean over the batch.
    #[default]
    Huber,
    /// Mean squared error.
    Mse,
}

/// One minibatch of transitions. Frames are `resolution^2 * 3` RGB bytes; `dones` marks
/// terminated transitions only (a time-limit truncation must keep bootstrapping, so pass
/// `false` for it).
#[derive(Clone, Debug)]
pub(crate) struct Batch<'a> {
    pub states: Vec<&'a [u8]>,
    pub actions: Vec<usize>,
    pub rewards: Vec<f32>,
    pub next_states: Vec<&'a [u8]>,
    pub dones: Vec<bool>,
    /// Per transition, the rewards its reward sums (`Transition::steps`; 1 for one-step): the
    /// bootstrap is discounted by `gamma^steps`. Empty: all one-step.
    pub steps: Vec<u32>,
    /// Discount factor.
    pub gamma: f32,
    pub loss: TdLoss,
    /// Double DQN: the online network picks the next action, the target network values it.
    pub double_dqn: bool,
    /// Advantage learning's `alpha` (0: plain Q-learning); see [`advantage_learning`].
    pub advantage_learning: f32,
    /// Rescale the whole gradient to at most this global L2 norm before the Adam update
    /// (`torch.nn.utils.clip_grad_norm_`); `None` leaves it as it is.
    pub max_grad_norm: Option<f64>,
    /// DQfD's large-margin loss: per transition the demonstrator's action (`None` for the
    /// agent's own transitions); empty when the batch holds no demonstrations.
    pub expert: Vec<Option<usize>>,
    /// The margin loss's parameters; `None` turns it off.
    pub margin: Option<MarginLoss>,
}

/// DQfD's supervised large-margin loss (Hester et al. 2018, Eq. 2): on a demonstration with
/// the demonstrator's action `a_E`, `max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E)` with `l = margin`
/// for `a != a_E` and 0 for `a_E`, averaged over the batch's demonstrations and weighted. It
/// is zero once `a_E`'s value beats every other action's by the margin, so the greedy action on
/// the demonstrated states is the demonstrator's while the TD loss still shapes the values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct MarginLoss {
    /// `l`, in reward units (mm).
    pub margin: f32,
    /// `lambda`, the loss's weight beside the TD loss.
    pub weight: f32,
}

impl Batch<'_> {
    pub(crate) fn len(&self) -> usize {
        self.states.len()
    }

    fn validate(&self, cfg: &NetConfig) -> Result<()> {
        let n = self.states.len();
        if n == 0 {
            return Err(AgentError::Batch("empty batch".into()));
        }
        let lens = [
            self.actions.len(),
            self.rewards.len(),
            self.next_states.len(),
            self.dones.len(),
        ];
        if lens.iter().any(|&l| l != n) {
            return Err(AgentError::Batch(format!(
                "{n} states but {} actions, {} rewards, {} next states, {} dones",
                lens[0], lens[1], lens[2], lens[3]
            )));
        }
        if !self.steps.is_empty() && self.steps.len() != n {
            return Err(AgentError::Batch(format!(
                "{n} states but {} step counts",
                self.steps.len()
            )));
        }
        if self.steps.contains(&0) {
            return Err(AgentError::Batch("a transition sums 0 rewards".into()));
        }
        if let Some(a) = self.actions.iter().find(|&&a| a >= cfg.actions) {
            return Err(AgentError::Batch(format!(
                "action {a} out of range (network has {})",
                cfg.actions
            )));
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            return Err(AgentError::Batch(format!(
                "gamma {} is outside [0, 1]",
                self.gamma
            )));
        }
        if let Some(c) = self.max_grad_norm.filter(|c| !(c.is_finite() && *c > 0.0)) {
            return Err(AgentError::Batch(format!(
                "max_grad_norm {c} must be positive and finite"
            )));
        }
        if let Some(r) = self.rewards.iter().find(|r| !r.is_finite()) {
            return Err(AgentError::Batch(format!("non-finite reward {r}")));
        }
        if !self.expert.is_empty() && self.expert.len() != n {
            return Err(AgentError::Batch(format!(
                "{n} states but {} expert labels",
                self.expert.len()
            )));
        }
        if let Some(a) = self.expert.iter().flatten().find(|&&a| a >= cfg.actions) {
            return Err(AgentError::Batch(format!(
                "expert action {a} out of range (network has {})",
                cfg.actions
            )));
        }
        if let Some(m) = self.margin {
            if !(m.margin.is_finite() && m.margin >= 0.0 && m.weight.is_finite() && m.weight >= 0.0)
            {
                return Err(AgentError::Batch(format!(
                    "margin loss {m:?} must have a finite margin and weight >= 0"
                )));
            }
        }
        Ok(())
    }
}

/// What one training step measured.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub(crate) struct StepStats {
    /// The TD loss before the update.
    pub loss: f32,
    /// The weighted large-margin loss before the update (None: no demonstrations or no
    /// margin loss); the step minimised `loss` plus this.
    pub margin_loss: Option<f32>,
    /// Mean over the batch of max_a Q(s, a) from the online network's training forward.
    pub mean_max_q: f32,
    /// Global L2 norm of the gradient before clipping.
    pub grad_norm: f32,
}

/// The Q-network: parameters as candle `Var`s, in [`NetConfig::param_specs`] order.
pub struct QNet {
    cfg: NetConfig,
    dtype: DType,
    params: Vec<Var>,
}

impl std::fmt::Debug for QNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QNet")
            .field("cfg", &self.cfg)
            .field("dtype", &self.dtype)
            .finish_non_exhaustive()
    }
}

impl QNet {
    /// A freshly initialised f32 network; `seed` fixes every initial weight.
    pub(crate) fn new(cfg: NetConfig, seed: u64) -> Result<Self> {
        Self::with_dtype(cfg, seed, DType::F32)
    }

    /// The same initialisation in another float type (f64 for gradient checks).
    pub(crate) fn with_dtype(cfg: NetConfig, seed: u64, dtype: DType) -> Result<Self> {
        cfg.validate()?;
        let mut rng = crate::rng::episode_rng(seed, "agent-init", 0);
        let mut params = Vec::new();
        for spec in cfg.param_specs() {
            let t = uniform_tensor(
                &mut rng,
                &spec.shape,
                kaiming_uniform_bound(spec.fan_in),
                dtype,
            )?;
            params.push(Var::from_tensor(&t)?);
        }
        Ok(Self { cfg, dtype, params })
    }

    /// The network's shape (and whether it takes the previous action).
    pub(crate) fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// Number of scalar parameters (8,515,524 for [`NetConfig::paper`] with 4 actions).
    pub fn param_count(&self) -> usize {
        self.params.iter().map(|p| p.elem_count()).sum()
    }

    /// Parameter names in order (the keys of a saved checkpoint).
    pub(crate) fn param_names(&self) -> Vec<String> {
        self.cfg.param_specs().into_iter().map(|s| s.name).collect()
    }

    #[cfg(test)]
    pub(crate) fn params(&self) -> &[Var] {
        &self.params
    }

    /// Fresh Adam state for this network.
    pub(crate) fn adam(&self, config: AdamConfig) -> Result<Adam> {
        let sizes: Vec<usize> = self.params.iter().map(|p| p.elem_count()).collect();
        Ok(Adam::with_sizes(config, &sizes)?)
    }

    /// Stacks frames into a `[N, H, W, 3]` u8 tensor, checking each one's size.
    pub(crate) fn frames_tensor(&self, frames: &[&[u8]]) -> Result<Tensor> {
        let want = self.cfg.frame_len();
        let mut bytes = Vec::with_capacity(frames.len() * want);
        for (index, f) in frames.iter().enumerate() {
            if f.len() != want {
                return Err(AgentError::Frame {
                    index,
                    found: f.len(),
                    expected: want,
                    resolution: self.cfg.resolution,
                });
            }
            bytes.extend_from_slice(&f[..self.cfg.pixel_len()]);
        }
        let r = self.cfg.resolution;
        Ok(Tensor::from_vec(
            bytes,
            (frames.len(), r, r, 3),
            &Device::Cpu,
        )?)
    }

    /// The previous actions of `frames` (their last byte) as a one-hot `[N, actions]` tensor,
    /// all zeros for [`NO_PREVIOUS_ACTION`]; None when the previous action is not an input. The
    /// frames' sizes are [`QNet::frames_tensor`]'s to check.
    pub(crate) fn previous_tensor(&self, frames: &[&[u8]]) -> Result<Option<Tensor>> {
        if !self.cfg.previous_action {
            return Ok(None);
        }
        let a = self.cfg.actions;
        let mut onehot = vec![0.0f32; frames.len() * a];
        for (i, f) in frames.iter().enumerate() {
            match f.get(self.cfg.pixel_len()).copied() {
                Some(NO_PREVIOUS_ACTION) => {}
                Some(k) if (k as usize) < a => onehot[i * a + k as usize] = 1.0,
                found => {
                    return Err(AgentError::Batch(format!(
                        "frame {i}: previous action {found:?} out of range (network has {a})"
                    )))
                }
            }
        }
        Ok(Some(
            Tensor::from_vec(onehot, (frames.len(), a), &Device::Cpu)?.to_dtype(self.dtype)?,
        ))
    }

    /// The network's inputs for `frames`: the pixels and, when it is an input, the previous
    /// action.
    pub(crate) fn inputs(&self, frames: &[&[u8]]) -> Result<(Tensor, Option<Tensor>)> {
        let x = self.frames_tensor(frames)?;
        Ok((x, self.previous_tensor(frames)?))
    }

    /// The network on `x` (`[N, H, W, 3]` u8) and, when it is an input, `previous` (the
    /// previous actions' one-hot, [`QNet::previous_tensor`]). With `train`, the graph is
    /// recorded for the backward and `masks` (one `[N, width]` tensor per hidden dense layer,
    /// already scaled by 1 / (1 - p); empty for no dropout) are applied; without it this is
    /// inference.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        previous: Option<&Tensor>,
        train: bool,
        masks: &[Tensor],
    ) -> Result<Tensor> {
        if previous.is_some() != self.cfg.previous_action {
            return Err(AgentError::Config(format!(
                "the network {} the previous action as an input",
                if self.cfg.previous_action {
                    "takes"
                } else {
                    "does not take"
                }
            )));
        }
        let p = |i: usize| self.params[i].as_tensor();
        let mut h = x.clone();
        for l in 0..3 {
            h = if train {
                h.apply_op3(p(2 * l), p(2 * l + 1), ConvBlock::train(self.cfg.precision))?
            } else {
                h.apply_op3_no_bwd(p(2 * l), p(2 * l + 1), &ConvBlock::eval(self.cfg.precision))?
            };
        }
        let n = h.dim(0)?;
        h = h.reshape((n, self.cfg.flat_features()))?;
        if let Some(prev) = previous {
            h = Tensor::cat(&[&h, &prev.to_dtype(h.dtype())?], 1)?;
        }
        for l in 0..3 {
            let (w, b) = (p(6 + 2 * l), p(7 + 2 * l));
            // The Q-value head (l = 2) stays fp32: its outputs are the action values.
            let op = Dense {
                relu: l < 2,
                precision: if l < 2 {
                    self.cfg.precision
                } else {
                    Precision::Fp32
                },
            };
            h = if train {
                h.apply_op3(w, b, op)?
            } else {
                h.apply_op3_no_bwd(w, b, &op)?
            };
            if let Some(mask) = masks.get(l).filter(|_| l < 2 && train) {
                h = h.mul(mask)?;
            }
        }
        if self.cfg.dueling {
            h = dueling_q(&h, self.cfg.actions)?;
        }
        Ok(h)
    }

    /// Q-values of a batch of frames, row-major `[N * actions]`, in eval mode.
    fn q_flat(&self, frames: &[&[u8]]) -> Result<Vec<f32>> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let (x, prev) = self.inputs(frames)?;
        let q = self.forward(&x, prev.as_ref(), false, &[])?;
        Ok(q.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Q-values of each frame (one `Vec` of `actions` values per frame), in eval mode (no
    /// dropout).
    pub(crate) fn q_values(&self, frames: &[&[u8]]) -> Result<Vec<Vec<f32>>> {
        let q = self.q_flat(frames)?;
        Ok(q.chunks(self.cfg.actions).map(<[f32]>::to_vec).collect())
    }

    /// Dropout masks for a training forward of `n` samples: keep with probability 1 - p, scaled
    /// by 1 / (1 - p), drawn from `rng`. Empty when dropout is off.
    pub(crate) fn dropout_masks(&self, n: usize, rng: &mut impl Rng) -> Result<Vec<Tensor>> {
        let p = self.cfg.dropout;
        if p == 0.0 {
            return Ok(Vec::new());
        }
        let scale = 1.0 / (1.0 - p);
        self.cfg
            .dense
            .iter()
            .map(|&width| {
                let m: Vec<f64> = (0..n * width)
                    .map(|_| {
                        if crate::rng::unit(rng) < p {
                            0.0
                        } else {
                            scale
                        }
                    })
                    .collect();
                Ok(Tensor::from_vec(m, (n, width), &Device::Cpu)?.to_dtype(self.dtype)?)
            })
            .collect()
    }

    /// The TD loss graph: training forward on `x`, Q of the taken actions, loss against the
    /// fixed targets `y`. Returns (loss scalar, Q-values `[N, actions]`).
    pub(crate) fn loss_graph(
        &self,
        x: &Tensor,
        previous: Option<&Tensor>,
        actions: &[usize],
        y: &[f64],
        masks: &[Tensor],
        loss: TdLoss,
    ) -> Result<(Tensor, Tensor)> {
        let (n, a) = (actions.len(), self.cfg.actions);
        let q = self.forward(x, previous, true, masks)?;
        let mut onehot = vec![0.0f64; n * a];
        for (i, &act) in actions.iter().enumerate() {
            onehot[i * a + act] = 1.0;
        }
        let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)?.to_dtype(self.dtype)?;
        let y = Tensor::from_vec(y.to_vec(), n, &Device::Cpu)?.to_dtype(self.dtype)?;
        let diff = q.mul(&onehot)?.sum(1)?.sub(&y)?;
        let loss = match loss {
            TdLoss::Huber => {
                // 0.5 d^2 for |d| < 1, |d| - 0.5 beyond: with c = min(|d|, 1) that is
                // 0.5 c^2 + (|d| - c).
                let ad = diff.abs()?;
                let c = ad.minimum(1.0)?;
                (c.sqr()?.affine(0.5, 0.0)? + ad.sub(&c)?)?.mean_all()?
            }
            TdLoss::Mse => diff.sqr()?.mean_all()?,
        };
        Ok((loss, q))
    }

    /// One DQN update on `batch`: targets `r + gamma * (1 - done) * max_a Q_target(s', a)`
    /// (Double DQN: the online network's argmax valued by the target network), computed without
    /// gradients and without dropout; online forward with fresh dropout masks from `rng`; loss
    /// on the taken actions; backward; one Adam update of this network.
    pub(crate) fn train_step(
        &mut self,
        target: &QNet,
        batch: &Batch<'_>,
        opt: &mut Adam,
        rng: &mut impl Rng,
    ) -> Result<StepStats> {
        if target.cfg != self.cfg {
            return Err(AgentError::Config(format!(
                "target network {:?} differs from online {:?}",
                target.cfg, self.cfg
            )));
        }
        batch.validate(&self.cfg)?;
        let (n, a) = (batch.len(), self.cfg.actions);
        let y = self.targets(target, batch)?;
        let (x, prev) = self.inputs(&batch.states)?;
        let masks = self.dropout_masks(n, rng)?;
        let (td, q) = self.loss_graph(&x, prev.as_ref(), &batch.actions, &y, &masks, batch.loss)?;
        let margin = match batch.margin {
            Some(m) => margin_loss(&q, &batch.expert, m)?,
            None => None,
        };
        let total = match &margin {
            Some(m) => td.add(m)?,
            None => td.clone(),
        };
        let grads = total.backward()?;
        let grad_norm = opt.step(&self.params, &grads, batch.max_grad_norm)?;
        let q = q.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mean_max_q = q.chunks(a).map(|r| r[argmax(r)]).sum::<f32>() / n as f32;
        let scalar =
            |t: &Tensor| -> Result<f32> { Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?) };
        Ok(StepStats {
            loss: scalar(&td)?,
            margin_loss: margin.as_ref().map(scalar).transpose()?,
            mean_max_q,
            grad_norm: grad_norm as f32,
        })
    }

    /// One supervised update (behaviour cloning): training forward on `frames` with fresh
    /// dropout masks from `rng`, the mean cross-entropy of the softmax of the outputs against
    /// `labels`, backward, one Adam update. Returns the loss before the update.
    pub(crate) fn cross_entropy_step(
        &mut self,
        frames: &[&[u8]],
        labels: &[usize],
        opt: &mut Adam,
        max_grad_norm: Option<f64>,
        rng: &mut impl Rng,
    ) -> Result<f32> {
        if frames.is_empty() || frames.len() != labels.len() {
            return Err(AgentError::Batch(format!(
                "{} frames but {} labels",
                frames.len(),
                labels.len()
            )));
        }
        if let Some(a) = labels.iter().find(|&&a| a >= self.cfg.actions) {
            return Err(AgentError::Batch(format!(
                "label {a} out of range (network has {})",
                self.cfg.actions
            )));
        }
        let (x, prev) = self.inputs(frames)?;
        let masks = self.dropout_masks(frames.len(), rng)?;
        let logits = self.forward(&x, prev.as_ref(), true, &masks)?;
        let loss = cross_entropy(&logits, labels)?;
        let grads = loss.backward()?;
        opt.step(&self.params, &grads, max_grad_norm)?;
        Ok(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?)
    }

    /// The mean cross-entropy of `frames` against `labels` in eval mode (no dropout, no update).
    pub(crate) fn cross_entropy_loss(&self, frames: &[&[u8]], labels: &[usize]) -> Result<f64> {
        let (x, prev) = self.inputs(frames)?;
        let logits = self.forward(&x, prev.as_ref(), false, &[])?;
        Ok(cross_entropy(&logits, labels)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?)
    }

    /// The TD targets of `batch` (this network online, `target` the target network), without
    /// gradients and without dropout: the one rule for the training step and the logged loss.
    fn targets(&self, target: &QNet, batch: &Batch<'_>) -> Result<Vec<f64>> {
        let q_next = target.q_flat(&batch.next_states)?;
        let chooser = if batch.double_dqn {
            self.q_flat(&batch.next_states)?
        } else {
            q_next.clone()
        };
        let mut y = td_targets(
            &q_next,
            &chooser,
            self.cfg.actions,
            &batch.rewards,
            &batch.dones,
            &batch.steps,
            batch.gamma,
        );
        if batch.advantage_learning != 0.0 {
            let q_state = target.q_flat(&batch.states)?;
            advantage_learning(
                &mut y,
                &q_state,
                self.cfg.actions,
                &batch.actions,
                batch.advantage_learning,
            );
        }
        Ok(y)
    }

    /// The mean TD loss of `batch` in eval mode (no dropout, no update): what
    /// [`QNet::train_step`] minimises, with the same targets and loss, for logging.
    pub(crate) fn td_loss(&self, target: &QNet, batch: &Batch<'_>) -> Result<f64> {
        if target.cfg != self.cfg {
            return Err(AgentError::Config(format!(
                "target network {:?} differs from online {:?}",
                target.cfg, self.cfg
            )));
        }
        batch.validate(&self.cfg)?;
        let y = self.targets(target, batch)?;
        let q = self.q_flat(&batch.states)?;
        let a = self.cfg.actions;
        let total: f64 = y
            .iter()
            .zip(&batch.actions)
            .enumerate()
            .map(|(i, (&y, &act))| {
                let d = q[i * a + act] as f64 - y;
                match batch.loss {
                    TdLoss::Mse => d * d,
                    TdLoss::Huber if d.abs() <= 1.0 => 0.5 * d * d,
                    TdLoss::Huber => d.abs() - 0.5,
                }
            })
            .sum();
        Ok(total / y.len() as f64)
    }

    fn check_same_shape(&self, other: &QNet) -> Result<()> {
        if other.cfg != self.cfg || other.dtype != self.dtype {
            return Err(AgentError::Config(format!(
                "networks differ: {:?} ({:?}) vs {:?} ({:?})",
                self.cfg, self.dtype, other.cfg, other.dtype
            )));
        }
        Ok(())
    }

    /// Copies every weight of `other` into this network (a deep copy: later updates of either
    /// leave the other alone). Used to refresh the target network.
    pub(crate) fn copy_from(&mut self, other: &QNet) -> Result<()> {
        self.check_same_shape(other)?;
        for (p, o) in self.params.iter().zip(&other.params) {
            p.set(o.as_tensor())?;
        }
        Ok(())
    }

    /// A deep copy of this network (its own weights, the same shape and float type).
    pub(crate) fn duplicate(&self) -> Result<QNet> {
        let params = self
            .params
            .iter()
            .map(|p| Var::from_tensor(&p.as_tensor().copy()?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(QNet {
            cfg: self.cfg.clone(),
            dtype: self.dtype,
            params,
        })
    }

    /// Polyak update `self <- tau * other + (1 - tau) * self`, in place (`tau` in [0, 1]).
    pub(crate) fn soft_update(&mut self, other: &QNet, tau: f64) -> Result<()> {
        self.check_same_shape(other)?;
        if !(0.0..=1.0).contains(&tau) {
            return Err(AgentError::Config(format!(
                "soft update tau {tau} is outside [0, 1]"
            )));
        }
        for (p, o) in self.params.iter().zip(&other.params) {
            p.as_tensor().inplace_op2(o.as_tensor(), &Lerp { tau })?;
        }
        Ok(())
    }

    /// Writes the weights (and, if given, the Adam state) to a safetensors file, atomically
    /// (temporary file + rename). Keys: the parameter names, `adam.m.<name>`, `adam.v.<name>`,
    /// `adam.step` (i64) and `adam.hyper` (f64: lr, beta1, beta2, eps).
    pub(crate) fn save(&self, path: &Path, opt: Option<&Adam>) -> Result<()> {
        let names = self.param_names();
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (name, p) in names.iter().zip(&self.params) {
            map.insert(name.clone(), p.as_tensor().to_dtype(DType::F32)?);
        }
        if let Some(opt) = opt {
            let (m, v) = opt.moments();
            if m.len() != self.params.len() {
                return Err(AgentError::Config(
                    "Adam state belongs to another network".into(),
                ));
            }
            for ((name, p), (m, v)) in names.iter().zip(&self.params).zip(m.iter().zip(v)) {
                map.insert(
                    format!("adam.m.{name}"),
                    Tensor::from_slice(m, p.shape(), &Device::Cpu)?,
                );
                map.insert(
                    format!("adam.v.{name}"),
                    Tensor::from_slice(v, p.shape(), &Device::Cpu)?,
                );
            }
            map.insert(
                "adam.step".into(),
                Tensor::from_vec(vec![opt.steps() as i64], 1, &Device::Cpu)?,
            );
            let c = opt.config();
            map.insert(
                "adam.hyper".into(),
                Tensor::from_vec(vec![c.lr, c.beta1, c.beta2, c.eps], 4, &Device::Cpu)?,
            );
        }
        let tmp = path.with_extension("safetensors.tmp");
        candle_core::safetensors::save(&map, &tmp).map_err(|e| AgentError::Checkpoint {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        std::fs::rename(&tmp, path).map_err(|e| AgentError::Io {
            path: path.to_path_buf(),
            source: e,
        })
    }

    /// Reads a file written by [`QNet::save`] into a network of shape `cfg`, with the Adam state
    /// when the file has one. Every tensor must be present with the shape `cfg` implies, and
    /// nothing else may be in the file, so a checkpoint of another configuration is refused
    /// with the first differing tensor named.
    pub fn load(cfg: NetConfig, path: &Path) -> Result<(QNet, Option<Adam>)> {
        cfg.validate()?;
        let err = |message: String| AgentError::Checkpoint {
            path: path.to_path_buf(),
            message,
        };
        let map =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| err(e.to_string()))?;
        let specs = cfg.param_specs();
        let has_adam = map.contains_key("adam.step");
        let mut expected: HashSet<String> = specs.iter().map(|s| s.name.clone()).collect();
        if has_adam {
            for s in &specs {
                expected.insert(format!("adam.m.{}", s.name));
                expected.insert(format!("adam.v.{}", s.name));
            }
            expected.insert("adam.step".into());
            expected.insert("adam.hyper".into());
        }
        let mut unexpected: Vec<&String> = map.keys().filter(|k| !expected.contains(*k)).collect();
        unexpected.sort();
        if let Some(k) = unexpected.first() {
            return Err(err(format!(
                "unexpected tensor {k:?} (written for another network?)"
            )));
        }
        let get = |name: &str, shape: &[usize]| -> Result<Tensor> {
            let t = map
                .get(name)
                .ok_or_else(|| err(format!("missing tensor {name:?}")))?;
            if t.dims() != shape {
                return Err(err(format!(
                    "tensor {name:?} has shape {:?} but the config {cfg:?} expects {shape:?}",
                    t.dims()
                )));
            }
            Ok(t.to_dtype(DType::F32)?)
        };
        let mut params = Vec::new();
        for s in &specs {
            params.push(Var::from_tensor(&get(&s.name, &s.shape)?)?);
        }
        let net = QNet {
            cfg: cfg.clone(),
            dtype: DType::F32,
            params,
        };
        let adam = if has_adam {
            let mut m = Vec::new();
            let mut v = Vec::new();
            for s in &specs {
                m.push(
                    get(&format!("adam.m.{}", s.name), &s.shape)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
                v.push(
                    get(&format!("adam.v.{}", s.name), &s.shape)?
                        .flatten_all()?
                        .to_vec1::<f32>()?,
                );
            }
            let step = map
                .get("adam.step")
                .map(|t| t.to_dtype(DType::I64)?.to_vec1::<i64>())
                .transpose()?;
            let hyper = map
                .get("adam.hyper")
                .map(|t| t.to_dtype(DType::F64)?.to_vec1::<f64>())
                .transpose()?;
            match (step.as_deref(), hyper.as_deref()) {
                (Some(&[step]), Some(&[lr, beta1, beta2, eps])) if step >= 0 => {
                    Some(Adam::from_parts(
                        AdamConfig {
                            lr,
                            beta1,
                            beta2,
                            eps,
                        },
                        step as u64,
                        m,
                        v,
                    )?)
                }
                _ => return Err(err("adam.step / adam.hyper are malformed".into())),
            }
        } else {
            None
        };
        Ok((net, adam))
    }
}

/// Mean cross-entropy of softmax(`logits`) (`[N, actions]`) against `labels`:
/// `logsumexp(z) - z[label]`, with the row maximum taken out (as a constant) for stability.
fn cross_entropy(logits: &Tensor, labels: &[usize]) -> Result<Tensor> {
    let (n, a) = logits.dims2()?;
    let mut onehot = vec![0f32; n * a];
    for (i, &l) in labels.iter().enumerate() {
        onehot[i * a + l] = 1.0;
    }
    let onehot = Tensor::from_vec(onehot, (n, a), &Device::Cpu)?.to_dtype(logits.dtype())?;
    let m = logits.max_keepdim(1)?.detach();
    let shifted = logits.broadcast_sub(&m)?;
    let lse = shifted.exp()?.sum(1)?.log()?;
    let picked = shifted.mul(&onehot)?.sum(1)?;
    Ok(lse.sub(&picked)?.mean_all()?)
}

/// The weighted [`MarginLoss`] of the training Q-values `q` (`[N, actions]`) on the rows with
/// an expert action; `None` when there are none.
fn margin_loss(q: &Tensor, expert: &[Option<usize>], m: MarginLoss) -> Result<Option<Tensor>> {
    let demos = expert.iter().flatten().count();
    if demos == 0 || m.weight == 0.0 {
        return Ok(None);
    }
    let (n, a) = q.dims2()?;
    let mut margins = vec![0f32; n * a];
    let mut onehot = vec![0f32; n * a];
    let mut mask = vec![0f32; n];
    for (i, e) in expert.iter().enumerate() {
        if let Some(e) = *e {
            for k in 0..a {
                if k != e {
                    margins[i * a + k] = m.margin;
                }
            }
            onehot[i * a + e] = 1.0;
            mask[i] = m.weight / demos as f32;
        }
    }
    let dev = &Device::Cpu;
    let dt = q.dtype();
    let margins = Tensor::from_vec(margins, (n, a), dev)?.to_dtype(dt)?;
    let onehot = Tensor::from_vec(onehot, (n, a), dev)?.to_dtype(dt)?;
    let mask = Tensor::from_vec(mask, n, dev)?.to_dtype(dt)?;
    let best = q.add(&margins)?.max(1)?;
    let taken = q.mul(&onehot)?.sum(1)?;
    Ok(Some(best.sub(&taken)?.mul(&mask)?.sum_all()?))
}

/// TD targets `r + gamma^k * (1 - done) * q_next[argmax chooser]`, per transition: `chooser` is
/// `q_next` itself for DQN and the online network's next-state values for Double DQN, `k` the
/// transition's `steps` (1 where `steps` is empty).
pub(crate) fn td_targets(
    q_next: &[f32],
    chooser: &[f32],
    actions: usize,
    rewards: &[f32],
    dones: &[bool],
    steps: &[u32],
    gamma: f32,
) -> Vec<f64> {
    rewards
        .iter()
        .zip(dones)
        .enumerate()
        .map(|(i, (&r, &done))| {
            let k = steps.get(i).map_or(1, |&k| k as i32);
            let best = argmax(&chooser[i * actions..(i + 1) * actions]);
            let bootstrap = if done {
                0.0
            } else {
                q_next[i * actions + best] as f64
            };
            r as f64 + (gamma as f64).powi(k) * bootstrap
        })
        .collect()
}

/// The dueling head's Q-values (Wang et al. 2016, Eq. 9): `head` is `[N, actions + 1]`, the
/// advantages then the state value; `Q = V + A - mean_a(A)`. Subtracting the mean makes V and
/// A identifiable (any constant could move between them otherwise).
pub(crate) fn dueling_q(head: &Tensor, actions: usize) -> Result<Tensor> {
    let adv = head.narrow(1, 0, actions)?;
    let value = head.narrow(1, actions, 1)?;
    Ok(adv
        .broadcast_sub(&adv.mean_keepdim(1)?)?
        .broadcast_add(&value)?)
}

/// Advantage learning (Bellemare et al. 2016, Eq. 6): lowers each TD target `y[i]` by
/// `alpha * (max_b q_state[i, b] - q_state[i, a_i])`, `q_state` being the target network's values
/// of the transition's own state and `a_i` its action. The greedy action's target is unchanged;
/// every other action's falls by `alpha` times its current gap, so the learnt gaps grow by up to
/// `1 / (1 - alpha)` while the greedy action's value (and so the policy's) stays Q-learning's.
pub(crate) fn advantage_learning(
    y: &mut [f64],
    q_state: &[f32],
    actions: usize,
    taken: &[usize],
    alpha: f32,
) {
    for (i, (y, &a)) in y.iter_mut().zip(taken).enumerate() {
        let row = &q_state[i * actions..(i + 1) * actions];
        let gap = row[argmax(row)] as f64 - row[a] as f64;
        *y -= alpha as f64 * gap;
    }
}

/// Index of the first maximum (NaN never wins).
fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod margin_tests {
    use super::*;

    fn q(rows: &[[f32; 3]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 3), &Device::Cpu).unwrap()
    }

    #[test]
    fn margin_loss_is_dqfds_hinge_on_demonstrations_only() {
        let m = MarginLoss {
            margin: 0.5,
            weight: 2.0,
        };
        // Row 0: max(1 + 0, 2 + 0.5, 0 + 0.5) - Q(a_E = 0) = 1.5. Row 1 is the agent's own.
        // Row 2: the demonstrator's action already wins by more than the margin: 0.
        let t = q(&[[1.0, 2.0, 0.0], [5.0, -5.0, 0.0], [3.0, 2.0, 0.0]]);
        let loss = margin_loss(&t, &[Some(0), None, Some(0)], m)
            .unwrap()
            .unwrap();
        // Mean over the two demonstrations, times the weight.
        let v = loss.to_scalar::<f32>().unwrap();
        assert!((v - 2.0 * (1.5 + 0.0) / 2.0).abs() < 1e-6, "{v}");
        // No demonstrations, or weight 0: no loss at all.
        assert!(margin_loss(&t, &[None, None, None], m).unwrap().is_none());
        let off = MarginLoss { weight: 0.0, ..m };
        assert!(margin_loss(&t, &[Some(0), None, None], off)
            .unwrap()
            .is_none());
    }

    #[test]
    fn margin_loss_gradient_raises_the_demonstrated_action() {
        let var = candle_core::Var::from_tensor(&q(&[[1.0, 2.0, 0.0]])).unwrap();
        let m = MarginLoss {
            margin: 0.5,
            weight: 1.0,
        };
        let loss = margin_loss(var.as_tensor(), &[Some(0)], m)
            .unwrap()
            .unwrap();
        let g = loss.backward().unwrap();
        let g: Vec<f32> = g
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        // d/dQ: -1 on the demonstrated action, +1 on the margin-augmented maximum (action 1).
        assert_eq!(g, vec![-1.0, 1.0, 0.0]);
    }

    #[test]
    fn cross_entropy_matches_the_closed_form_and_its_gradient_is_softmax_minus_onehot() {
        let z = [[1.0f32, 2.0, 0.5], [0.0, 0.0, 3.0]];
        let labels = [1usize, 0];
        let var = candle_core::Var::from_tensor(&q(&z)).unwrap();
        let loss = cross_entropy(var.as_tensor(), &labels).unwrap();
        let mut want = 0.0f64;
        let mut grad_want = Vec::new();
        for (row, &l) in z.iter().zip(&labels) {
            let lse = row.iter().map(|&v| (v as f64).exp()).sum::<f64>().ln();
            want += lse - row[l] as f64;
            for (k, &v) in row.iter().enumerate() {
                let p = ((v as f64) - lse).exp();
                grad_want.push((p - if k == l { 1.0 } else { 0.0 }) / 2.0);
            }
        }
        want /= 2.0;
        let got = loss.to_scalar::<f32>().unwrap() as f64;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        let g: Vec<f32> = loss
            .backward()
            .unwrap()
            .get(&var)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (g, w) in g.iter().zip(&grad_want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
        }
    }
}
