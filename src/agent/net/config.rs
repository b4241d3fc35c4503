//! The network's shape: [`NetConfig`] (resolution, widths, head, inputs), the layer table of
//! the paper's Table 1 it implies, and the name, shape and fan-in of every parameter. Nothing
//! here holds weights; the forward pass, the initialisation and the safetensors files all take
//! their shapes from here.

use super::super::{AgentError, Result};
use crate::nn::Precision;
use crate::pipeline::limits::{Rule, NETWORK_DROPOUT, RESOLUTION_PX};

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

    /// Name, shape and fan-in of every parameter, in the network's order: each layer's weight
    /// then its bias, conv1 to conv3, dense1, dense2, output. The initial draws, the saved
    /// files' tensors and Adam's moments all follow this order.
    pub(super) fn param_specs(&self) -> Vec<ParamSpec> {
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

/// One parameter as the configuration implies it: its name in a saved file, its shape, and the
/// fan-in its initialisation is scaled by.
#[derive(Clone, Debug)]
pub(super) struct ParamSpec {
    pub(super) name: String,
    pub(super) shape: Vec<usize>,
    pub(super) fan_in: usize,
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
