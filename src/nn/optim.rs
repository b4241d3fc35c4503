//! Adam with the update fused into one pass over each parameter buffer.
//!
//! candle-nn's optimisers express the update as ~10 tensor ops per parameter, each a full pass
//! over memory with a fresh allocation; for the paper network's 8.5 M parameters that took
//! 0.2 s per step on two cores (the project's crate notes), four times PyTorch's. Here the
//! parameter is updated in place (candle's `InplaceOp2`, so the `Var` keeps its storage) while
//! the moments live in plain vectors, and the arithmetic follows `torch.optim.Adam` (no weight
//! decay, no amsgrad) operation for operation, so the two match to float rounding. On AVX-512
//! CPUs the same operations run 16 lanes at a time, with bit-identical results.

use super::kernels::avx512;
use super::storage::slice;
use super::{NnError, Result};
use candle_core::{backprop::GradStore, bail, CpuStorage, DType, InplaceOp2, Layout, Var};
use rayon::prelude::*;
use std::sync::Mutex;

/// Elements per parallel task of the fused update.
const CHUNK: usize = 1 << 15;

/// Adam's hyper-parameters; the default is PyTorch's (lr 1e-3, betas (0.9, 0.999), eps 1e-8).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl AdamConfig {
    fn validate(&self) -> Result<()> {
        let ok = self.lr.is_finite()
            && self.lr >= 0.0
            && (0.0..1.0).contains(&self.beta1)
            && (0.0..1.0).contains(&self.beta2)
            && self.eps.is_finite()
            && self.eps > 0.0;
        if ok {
            Ok(())
        } else {
            Err(NnError::Config(format!("invalid Adam settings {self:?}")))
        }
    }
}

/// Adam state for one network: the step count and both moment estimates of every parameter.
#[derive(Debug, Clone)]
pub struct Adam {
    config: AdamConfig,
    step: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    /// Zero moments for parameters of the given element counts (in the network's order).
    pub(crate) fn with_sizes(config: AdamConfig, sizes: &[usize]) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            step: 0,
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
        })
    }

    /// Rebuilds saved state (see `QNet::load`). The moments must be usable: one second moment
    /// per first, of the same length, every value finite and every second moment at least 0 (a
    /// sum of squares). A NaN moment would turn its parameter into NaN at the first update, and
    /// a negative second moment its square root into NaN.
    pub(crate) fn from_parts(
        config: AdamConfig,
        step: u64,
        m: Vec<Vec<f32>>,
        v: Vec<Vec<f32>>,
    ) -> Result<Self> {
        config.validate()?;
        if m.len() != v.len() || m.iter().zip(&v).any(|(m, v)| m.len() != v.len()) {
            return Err(NnError::Config(
                "Adam's first and second moments differ in shape".into(),
            ));
        }
        for (k, (m, v)) in m.iter().zip(&v).enumerate() {
            if let Some(x) = m.iter().find(|x| !x.is_finite()) {
                return Err(NnError::Config(format!(
                    "Adam's first moment of parameter {k} holds {x}"
                )));
            }
            if let Some(x) = v.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
                return Err(NnError::Config(format!(
                    "Adam's second moment of parameter {k} holds {x}"
                )));
            }
        }
        Ok(Self { config, step, m, v })
    }

    pub(crate) fn config(&self) -> AdamConfig {
        self.config
    }

    /// Changes the learning rate (e.g. for a schedule) without touching the moments.
    pub(crate) fn set_lr(&mut self, lr: f64) -> Result<()> {
        let config = AdamConfig { lr, ..self.config };
        config.validate()?;
        self.config = config;
        Ok(())
    }

    /// Number of updates applied so far.
    pub(crate) fn steps(&self) -> u64 {
        self.step
    }

    pub(crate) fn moments(&self) -> (&[Vec<f32>], &[Vec<f32>]) {
        (&self.m, &self.v)
    }

    /// One update of `params` (f32 `Var`s, in the order the state was built for) from `grads`,
    /// first rescaled to a global L2 norm of at most `max_grad_norm` when given (as
    /// `torch.nn.utils.clip_grad_norm_`: scale `max / (norm + 1e-6)` when it is below one).
    /// A parameter without a gradient is left alone, as PyTorch does. Returns the gradient's
    /// global norm before clipping.
    pub(crate) fn step(
        &mut self,
        params: &[&Var],
        grads: &GradStore,
        max_grad_norm: Option<f64>,
    ) -> Result<f64> {
        if params.len() != self.m.len() {
            return Err(NnError::Config(format!(
                "Adam state has {} parameters, the network {}",
                self.m.len(),
                params.len()
            )));
        }
        let norm = global_norm(params, grads)?;
        let scale = clip_scale(norm, max_grad_norm);
        self.step += 1;
        let c = self.config;
        let t = self.step as f64;
        let bias1 = 1.0 - c.beta1.powf(t);
        let bias2 = 1.0 - c.beta2.powf(t);
        for ((p, m), v) in params.iter().zip(&mut self.m).zip(&mut self.v) {
            let Some(g) = grads.get(p.as_tensor()) else {
                continue;
            };
            if p.dtype() != DType::F32 || g.dtype() != DType::F32 || p.elem_count() != m.len() {
                return Err(NnError::Config(format!(
                    "Adam: parameter {:?} {:?} / gradient {:?} do not match the state ({} values, f32)",
                    p.shape(),
                    p.dtype(),
                    g.dtype(),
                    m.len()
                )));
            }
            let g = match scale {
                Some(s) => g.affine(s, 0.0)?,
                None => g.contiguous()?,
            };
            let op = AdamUpdate {
                moments: Mutex::new((m.as_mut_slice(), v.as_mut_slice())),
                beta1: c.beta1 as f32,
                beta2: c.beta2 as f32,
                step_size: (c.lr / bias1) as f32,
                bias2_sqrt: bias2.sqrt() as f32,
                eps: c.eps as f32,
            };
            p.as_tensor().inplace_op2(&g, &op)?;
        }
        Ok(norm)
    }
}

/// The L2 norm of all gradients of `params` together, accumulated in f64.
fn global_norm(params: &[&Var], grads: &GradStore) -> Result<f64> {
    let mut sum = 0.0f64;
    for p in params {
        if let Some(g) = grads.get(p.as_tensor()) {
            let s = g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
            sum += s;
        }
    }
    Ok(sum.sqrt())
}

/// The factor that brings a gradient of norm `norm` down to `max` (PyTorch's rule, with its
/// 1e-6 guard), or `None` when no clipping is asked for or needed.
pub(crate) fn clip_scale(norm: f64, max: Option<f64>) -> Option<f64> {
    let max = max?;
    let s = max / (norm + 1e-6);
    (s < 1.0).then_some(s)
}

/// The in-place update of one parameter; the moments are borrowed for the duration.
struct AdamUpdate<'a> {
    moments: Mutex<(&'a mut [f32], &'a mut [f32])>,
    beta1: f32,
    beta2: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
}

/// `torch.optim.Adam`'s single-tensor update, element by element:
/// `m.lerp_(g, 1 - b1)`, `v.mul_(b2).addcmul_(g, g, 1 - b2)`,
/// `p.addcdiv_(m, v.sqrt() / sqrt(1 - b2^t) + eps, -lr / (1 - b1^t))`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn adam_kernel(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    beta1: f32,
    beta2: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
) {
    let (w1, w2) = (1.0 - beta1, 1.0 - beta2);
    for i in 0..p.len() {
        let gi = g[i];
        let mi = m[i] + w1 * (gi - m[i]);
        let vi = v[i] * beta2 + w2 * gi * gi;
        m[i] = mi;
        v[i] = vi;
        p[i] -= step_size * (mi / (vi.sqrt() / bias2_sqrt + eps));
    }
}

impl InplaceOp2 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "fovea-adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let g = slice::<f32>(s2, l2)?;
        let Some((start, end)) = l1.contiguous_offsets() else {
            bail!("adam: parameter is not contiguous")
        };
        let CpuStorage::F32(p) = s1 else {
            bail!("adam: parameter is not f32")
        };
        let p = &mut p[start..end];
        let mut guard = self
            .moments
            .lock()
            .map_err(|_| candle_core::Error::Msg("adam: poisoned lock".into()))?;
        let (m, v) = &mut *guard;
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            bail!("adam: parameter, gradient and moments differ in length");
        }
        p.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| {
                let (b1, b2, s, bs, e) = (
                    self.beta1,
                    self.beta2,
                    self.step_size,
                    self.bias2_sqrt,
                    self.eps,
                );
                let done = avx512::adam(p, g, m, v, b1, b2, s, bs, e);
                let (p, m, v) = (&mut p[done..], &mut m[done..], &mut v[done..]);
                adam_kernel(p, &g[done..], m, v, b1, b2, s, bs, e);
            });
        Ok(())
    }
}

/// `p <- p + tau * (src - p)` in place: the soft target-network update.
pub(crate) struct Lerp {
    pub tau: f64,
}

impl InplaceOp2 for Lerp {
    fn name(&self) -> &'static str {
        "fovea-lerp"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let Some((start, end)) = l1.contiguous_offsets() else {
            bail!("lerp: target is not contiguous")
        };
        match s1 {
            CpuStorage::F32(p) => {
                let src = slice::<f32>(s2, l2)?;
                let tau = self.tau as f32;
                p[start..end]
                    .iter_mut()
                    .zip(src)
                    .for_each(|(p, &s)| *p += tau * (s - *p));
            }
            CpuStorage::F64(p) => {
                let src = slice::<f64>(s2, l2)?;
                p[start..end]
                    .iter_mut()
                    .zip(src)
                    .for_each(|(p, &s)| *p += self.tau * (s - *p));
            }
            _ => bail!("lerp: parameters must be f32 or f64"),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_matches_hand_computed_pytorch_steps() {
        // Two steps on one scalar, computed by hand from torch.optim.Adam's formulas in f64.
        let (lr, b1, b2, eps) = (0.1f64, 0.9f64, 0.999f64, 1e-8f64);
        let grads = [0.5f64, -0.25];
        let (mut p64, mut m64, mut v64) = (1.0f64, 0.0f64, 0.0f64);
        let (mut p, mut m, mut v) = ([1.0f32], [0.0f32], [0.0f32]);
        for (t, &g) in grads.iter().enumerate() {
            let t = (t + 1) as f64;
            m64 = b1 * m64 + (1.0 - b1) * g;
            v64 = b2 * v64 + (1.0 - b2) * g * g;
            let mhat = m64 / (1.0 - b1.powf(t));
            let vhat = v64 / (1.0 - b2.powf(t));
            p64 -= lr * mhat / (vhat.sqrt() + eps);
            let step_size = (lr / (1.0 - b1.powf(t))) as f32;
            let bias2_sqrt = (1.0 - b2.powf(t)).sqrt() as f32;
            adam_kernel(
                &mut p,
                &[g as f32],
                &mut m,
                &mut v,
                b1 as f32,
                b2 as f32,
                step_size,
                bias2_sqrt,
                eps as f32,
            );
        }
        assert!((p[0] as f64 - p64).abs() < 1e-6, "{} vs {p64}", p[0]);
        // The first step moves by ~lr whatever the gradient's scale (Adam's normalisation).
        let mut q = [0.0f32];
        adam_kernel(
            &mut q,
            &[1e-3],
            &mut [0.0],
            &mut [0.0],
            0.9,
            0.999,
            0.1 / 0.1,
            (0.001f32).sqrt(),
            1e-8,
        );
        assert!((q[0] + 0.1).abs() < 1e-4, "{}", q[0]);
    }

    #[test]
    fn clipping_scales_only_gradients_above_the_limit() {
        assert_eq!(clip_scale(5.0, None), None);
        assert_eq!(clip_scale(5.0, Some(10.0)), None);
        let s = clip_scale(20.0, Some(10.0)).unwrap();
        assert!((s * 20.0 - 10.0).abs() < 1e-5, "{s}");
    }

    #[test]
    fn invalid_settings_are_rejected() {
        let bad = AdamConfig {
            beta1: 1.0,
            ..AdamConfig::default()
        };
        assert!(Adam::with_sizes(bad, &[3]).is_err());
        assert!(Adam::with_sizes(AdamConfig::default(), &[3]).is_ok());
    }

    #[test]
    fn saved_state_with_unusable_moments_is_refused() {
        let parts = |m: f32, v: f32| {
            Adam::from_parts(
                AdamConfig::default(),
                3,
                vec![vec![0.0, 0.1], vec![m]],
                vec![vec![0.0, 0.2], vec![v]],
            )
        };
        assert!(parts(0.5, 0.25).is_ok());
        for (m, v) in [
            (f32::NAN, 0.25),
            (f32::INFINITY, 0.25),
            (0.5, f32::NAN),
            (0.5, -1.0),
        ] {
            let e = parts(m, v).unwrap_err().to_string();
            assert!(e.contains("moment of parameter 1"), "{m} {v}: {e}");
        }
        let ragged = Adam::from_parts(AdamConfig::default(), 1, vec![vec![0.0]], vec![vec![]]);
        assert!(ragged.is_err());
    }
}
