//! Vitreous haze (`HazeConfig`): a cloudy vitreous (haemorrhage, inflammatory cells, asteroid
//! hyalosis) scatters part of the light from every point of the fundus over the whole field,
//! so the image loses contrast towards a veil whose colour is the field's mean (a reddish
//! fundus gives a reddish veil).

use super::Linear;
use crate::pipeline::config::HazeConfig;
use crate::rng::{uniform, FoveaRng};

/// One episode's haze.
#[derive(Debug, Clone)]
pub(crate) struct Haze {
    /// Fraction of the contrast lost, [0, 1).
    strength: f32,
}

impl Haze {
    pub(crate) fn draw(cfg: &HazeConfig, rng: &mut FoveaRng) -> Self {
        Haze {
            strength: uniform(rng, cfg.strength) as f32,
        }
    }

    /// Mixes every pixel with the mean colour inside the field stop (`radius_px` about
    /// `centre`): `x (1 - s) + mean s`.
    pub(crate) fn veil(&self, img: &mut Linear, centre: [f64; 2], radius_px: f64) {
        let Some(mean) = field_mean(img, centre, radius_px) else {
            return;
        };
        let s = self.strength;
        for px in img.rgb.chunks_mut(3) {
            for ch in 0..3 {
                px[ch] = px[ch] * (1.0 - s) + mean[ch] * s;
            }
        }
    }
}

/// The mean colour of the pixels whose centres lie within `radius_px` of `centre`.
fn field_mean(img: &Linear, centre: [f64; 2], radius_px: f64) -> Option<[f32; 3]> {
    let (mut sum, mut n) = ([0f64; 3], 0usize);
    let r2 = radius_px * radius_px;
    for (i, px) in img.rgb.chunks(3).enumerate() {
        let (u, v) = ((i % img.size) as f64 + 0.5, (i / img.size) as f64 + 0.5);
        if (u - centre[0]).powi(2) + (v - centre[1]).powi(2) <= r2 {
            for ch in 0..3 {
                sum[ch] += px[ch] as f64;
            }
            n += 1;
        }
    }
    (n > 0).then(|| sum.map(|s| (s / n as f64) as f32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn haze_scales_contrast_about_the_field_mean() {
        let mut img = Linear::new(8);
        for (i, px) in img.rgb.chunks_mut(3).enumerate() {
            let x = if i % 2 == 0 { 200.0 } else { 100.0 };
            px.copy_from_slice(&[x, x / 2.0, 10.0]);
        }
        let before = img.rgb.clone();
        // A stop covering the whole image: the mean is (150, 75, 10).
        Haze { strength: 0.4 }.veil(&mut img, [4.0, 4.0], 100.0);
        assert!((img.rgb[0] - (200.0 * 0.6 + 150.0 * 0.4)).abs() < 1e-3);
        assert!((img.rgb[4] - (50.0 * 0.6 + 75.0 * 0.4)).abs() < 1e-3);
        assert!((img.rgb[2] - 10.0).abs() < 1e-4, "a flat channel stays");
        let contrast = |x: &[f32]| x[0] - x[3];
        assert!((contrast(&img.rgb) - 0.6 * contrast(&before)).abs() < 1e-3);
        // No pixel in the stop: nothing to veil with.
        let mut dark = Linear::new(4);
        dark.rgb.fill(7.0);
        Haze { strength: 0.9 }.veil(&mut dark, [-50.0, -50.0], 1.0);
        assert!(dark.rgb.iter().all(|&x| x == 7.0));
    }
}
