//! The forward pass: the layers, each owning its weight and bias (as candle-nn's `Linear`
//! does), and the network's inputs, Q-values and dropout masks.
//!
//! Activations are NHWC, convolution kernels HWIO `[3, 3, c_in, c_out]`, dense weights
//! `[in, out]` (see the module doc of [`super`]).

use super::super::{AgentError, Result};
use super::config::NO_PREVIOUS_ACTION;
use super::QNet;
use crate::nn::conv::ConvBlock;
use crate::nn::dense::Dense;
use crate::nn::Precision;
use candle_core::{DType, Device, Tensor, Var};
use rand::Rng;

/// A 3x3 'same' convolution + bias + ReLU + 2x2 max pooling, one fused op: kernel
/// `[3, 3, c_in, c_out]` (HWIO) and bias `[c_out]`.
pub(super) struct Conv {
    pub(super) weight: Var,
    pub(super) bias: Var,
}

impl Conv {
    fn forward(&self, h: &Tensor, precision: Precision, train: bool) -> Result<Tensor> {
        let (w, b) = (self.weight.as_tensor(), self.bias.as_tensor());
        Ok(if train {
            h.apply_op3(w, b, ConvBlock::train(precision))?
        } else {
            h.apply_op3_no_bwd(w, b, &ConvBlock::eval(precision))?
        })
    }
}

/// A dense layer: weight `[in, out]` and bias `[out]`; `op` says whether a ReLU follows and in
/// which precision the product runs.
pub(super) struct Linear {
    pub(super) weight: Var,
    pub(super) bias: Var,
}

impl Linear {
    fn forward(&self, h: &Tensor, op: Dense, train: bool) -> Result<Tensor> {
        let (w, b) = (self.weight.as_tensor(), self.bias.as_tensor());
        Ok(if train {
            h.apply_op3(w, b, op)?
        } else {
            h.apply_op3_no_bwd(w, b, &op)?
        })
    }
}

/// The output layer, linear and fp32 (its outputs are the action values, whatever precision
/// the hidden layers run in).
pub(super) enum Head {
    /// The paper's head: one Q-value per action.
    Q(Linear),
    /// A dueling head: one advantage per action and the state value, combined by
    /// [`dueling_q`].
    Dueling { linear: Linear, actions: usize },
}

impl Head {
    /// The head's weight and bias.
    pub(super) fn linear(&self) -> &Linear {
        match self {
            Head::Q(linear) | Head::Dueling { linear, .. } => linear,
        }
    }

    fn forward(&self, h: &Tensor, train: bool) -> Result<Tensor> {
        let op = Dense {
            relu: false,
            precision: Precision::Fp32,
        };
        let out = self.linear().forward(h, op, train)?;
        match self {
            Head::Q(_) => Ok(out),
            Head::Dueling { actions, .. } => dueling_q(&out, *actions),
        }
    }
}

impl QNet {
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
        let precision = self.cfg.precision;
        let mut h = x.clone();
        for conv in &self.convs {
            h = conv.forward(&h, precision, train)?;
        }
        let n = h.dim(0)?;
        h = h.reshape((n, self.cfg.flat_features()))?;
        if let Some(prev) = previous {
            h = Tensor::cat(&[&h, &prev.to_dtype(h.dtype())?], 1)?;
        }
        for (l, dense) in self.hidden.iter().enumerate() {
            h = dense.forward(
                &h,
                Dense {
                    relu: true,
                    precision,
                },
                train,
            )?;
            if let Some(mask) = masks.get(l).filter(|_| train) {
                h = h.mul(mask)?;
            }
        }
        self.head.forward(&h, train)
    }

    /// Q-values of a batch of frames, row-major `[N * actions]`, in eval mode.
    pub(super) fn q_flat(&self, frames: &[&[u8]]) -> Result<Vec<f32>> {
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
