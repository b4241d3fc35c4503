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
//!
//! * `config.rs`: [`NetConfig`], the shape, Table 1's layers and every parameter's name.
//! * `forward.rs`: the layers (each owns its weight and bias), inputs, Q-values, dropout.
//! * `loss.rs`: the minibatch, the TD, margin and cross-entropy losses and the update steps.
//! * `io.rs`: the safetensors file of the weights and the Adam state, checked as it is read.
//! * here: [`QNet`] itself, its initialisation, parameter order and target-network updates.

mod config;
mod forward;
mod io;
mod loss;
#[cfg(test)]
mod tests;

pub use config::NetConfig;
pub(crate) use config::{resolve_precision, NO_PREVIOUS_ACTION};
pub(crate) use loss::{Batch, MarginLoss, StepStats};

use super::{AgentError, Result};
use crate::nn::init::{kaiming_uniform_bound, uniform_tensor};
use crate::nn::optim::{Adam, AdamConfig, Lerp};
use candle_core::{DType, Var};
use forward::{Conv, Head, Linear};

/// The Q-network: its layers, each owning its weight and bias.
pub struct QNet {
    cfg: NetConfig,
    dtype: DType,
    convs: [Conv; 3],
    /// The two hidden dense layers (ReLU, dropout while training).
    hidden: [Linear; 2],
    head: Head,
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

    /// The same initialisation in another float type (f64 for gradient checks). The weights
    /// are drawn in [`QNet::parameters`] order, each layer's weight before its bias.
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
        Self::from_parameters(cfg, dtype, params)
    }

    /// The network of shape `cfg` on `parameters`, given in [`NetConfig::param_specs`] order
    /// (the shapes are the caller's to have checked).
    fn from_parameters(cfg: NetConfig, dtype: DType, parameters: Vec<Var>) -> Result<Self> {
        let [c1w, c1b, c2w, c2b, c3w, c3b, d1w, d1b, d2w, d2b, ow, ob]: [Var; 12] =
            parameters.try_into().map_err(|p: Vec<Var>| {
                AgentError::Config(format!("{} parameters; the network has 12", p.len()))
            })?;
        let conv = |weight, bias| Conv { weight, bias };
        let linear = |weight, bias| Linear { weight, bias };
        let output = linear(ow, ob);
        let head = if cfg.dueling {
            Head::Dueling {
                linear: output,
                actions: cfg.actions,
            }
        } else {
            Head::Q(output)
        };
        Ok(Self {
            convs: [conv(c1w, c1b), conv(c2w, c2b), conv(c3w, c3b)],
            hidden: [linear(d1w, d1b), linear(d2w, d2b)],
            head,
            cfg,
            dtype,
        })
    }

    /// The network's shape (and whether it takes the previous action).
    pub(crate) fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// Every parameter, in the one order that the initialisation, the saved files
    /// ([`QNet::param_names`]), Adam's moments and the target-network updates share: each
    /// layer's weight then bias, conv1 to conv3, dense1, dense2, output.
    pub(crate) fn parameters(&self) -> Vec<&Var> {
        let convs = self.convs.iter().flat_map(|c| [&c.weight, &c.bias]);
        let head = self.head.linear();
        let dense = self
            .hidden
            .iter()
            .chain([head])
            .flat_map(|d| [&d.weight, &d.bias]);
        convs.chain(dense).collect()
    }

    /// Number of scalar parameters (8,515,524 for [`NetConfig::paper`] with 4 actions).
    pub fn param_count(&self) -> usize {
        self.parameters().iter().map(|p| p.elem_count()).sum()
    }

    /// Parameter names in [`QNet::parameters`] order (the keys of a saved checkpoint).
    pub(crate) fn param_names(&self) -> Vec<String> {
        self.cfg.param_specs().into_iter().map(|s| s.name).collect()
    }

    /// Fresh Adam state for this network.
    pub(crate) fn adam(&self, config: AdamConfig) -> Result<Adam> {
        let sizes: Vec<usize> = self.parameters().iter().map(|p| p.elem_count()).collect();
        Ok(Adam::with_sizes(config, &sizes)?)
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
        for (p, o) in self.parameters().into_iter().zip(other.parameters()) {
            p.set(o.as_tensor())?;
        }
        Ok(())
    }

    /// A deep copy of this network (its own weights, the same shape and float type).
    pub(crate) fn duplicate(&self) -> Result<QNet> {
        let params = self
            .parameters()
            .into_iter()
            .map(|p| Var::from_tensor(&p.as_tensor().copy()?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Self::from_parameters(self.cfg.clone(), self.dtype, params)
    }

    /// Polyak update `self <- tau * other + (1 - tau) * self`, in place (`tau` in [0, 1]).
    pub(crate) fn soft_update(&mut self, other: &QNet, tau: f64) -> Result<()> {
        self.check_same_shape(other)?;
        if !(0.0..=1.0).contains(&tau) {
            return Err(AgentError::Config(format!(
                "soft update tau {tau} is outside [0, 1]"
            )));
        }
        for (p, o) in self.parameters().into_iter().zip(other.parameters()) {
            p.as_tensor().inplace_op2(o.as_tensor(), &Lerp { tau })?;
        }
        Ok(())
    }
}
