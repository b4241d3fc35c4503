//! Initial weights drawn from fovea's seeded RNG, matching PyTorch's default initialisation of
//! `nn.Conv2d` and `nn.Linear`.
//!
//! PyTorch draws weights with `kaiming_uniform_(a = sqrt(5))`, i.e. U(-b, b) with
//! b = gain * sqrt(3 / fan_in) and gain = sqrt(2 / (1 + a^2)), which simplifies to
//! b = 1 / sqrt(fan_in); biases are U(-1/sqrt(fan_in), 1/sqrt(fan_in)) too. candle's own
//! initialisers draw from an unseedable RNG, so the values are built here and handed to candle
//! with `Tensor::from_vec`, which makes a seed fix the whole run.

use crate::rng::uniform;
use candle_core::{DType, Device, Result, Tensor};
use rand::Rng;

/// PyTorch's default bound for a layer with `fan_in` inputs per output.
pub(crate) fn kaiming_uniform_bound(fan_in: usize) -> f64 {
    1.0 / (fan_in.max(1) as f64).sqrt()
}

/// A tensor of `shape` with entries U(-bound, bound) from `rng`, in `dtype`.
pub(crate) fn uniform_tensor(
    rng: &mut impl Rng,
    shape: &[usize],
    bound: f64,
    dtype: DType,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let values: Vec<f64> = (0..n).map(|_| uniform(rng, [-bound, bound])).collect();
    Tensor::from_vec(values, shape, &Device::Cpu)?.to_dtype(dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bound_matches_pytorch_kaiming_uniform_with_a_sqrt5() {
        let a: f64 = 5f64.sqrt();
        let gain = (2.0 / (1.0 + a * a)).sqrt();
        for fan_in in [27usize, 288, 32_768] {
            let torch = gain * (3.0 / fan_in as f64).sqrt();
            assert!((kaiming_uniform_bound(fan_in) - torch).abs() < 1e-15);
        }
    }

    #[test]
    fn draws_are_seeded_and_within_bounds() {
        let mut r1 = crate::rng::episode_rng(3, "init-test", 0);
        let mut r2 = crate::rng::episode_rng(3, "init-test", 0);
        let a = uniform_tensor(&mut r1, &[64, 10], 0.2, DType::F32).unwrap();
        let b = uniform_tensor(&mut r2, &[64, 10], 0.2, DType::F32).unwrap();
        let (va, vb) = (
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(va, vb);
        assert!(va.iter().all(|v| v.abs() <= 0.2));
        let mean = va.iter().map(|&v| v as f64).sum::<f64>() / va.len() as f64;
        let var = va.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / va.len() as f64;
        // U(-b, b) has variance b^2 / 3.
        assert!((var - 0.04 / 3.0).abs() < 0.003, "variance {var}");
    }
}
