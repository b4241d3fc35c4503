//! Image augmentation of training frames (`train.augment`): the network learns from frames
//! under nuisances of the operating microscope that leave the marker where it is, so the
//! oracle's label stays right. Applied to each frame of a mini-batch as it is assembled (the
//! DQN's states and next states drawn independently, as in DrQ, Kostrikov et al. 2020; the
//! supervised agent's batches), never to acting, evaluation or the replay buffer itself.
//!
//! Pure: a frame, the parameters and a seed give the augmented frame. The pixels are the
//! network's RGB bytes (`side x side x 3`, rows first); a trailing previous-action byte
//! (`agent::observation`) is left as it is.

use crate::pipeline::config::AugmentConfig;
use crate::render::noise::NoiseSource;
use crate::rng::{episode_rng, FoveaRng};
use rand::RngExt;

/// One frame's draw of every part of the augmentation.
#[derive(Debug, Clone, PartialEq)]
struct Draw {
    gain: [f32; 3],
    noise_sigma: f32,
    blur: bool,
    /// Top-left corner and side of the dark patch, px.
    cutout: Option<(usize, usize, usize)>,
    noise_seed: u64,
}

/// The augmentation of one network's frames.
#[derive(Debug, Clone)]
pub(crate) struct Augment {
    cfg: AugmentConfig,
    side: usize,
}

impl Augment {
    /// The augmentation of `side x side` px frames; None when every part is off.
    pub(crate) fn new(cfg: &AugmentConfig, side: usize) -> Option<Augment> {
        let off = cfg.gain == [1.0, 1.0]
            && cfg.channel_gain == 0.0
            && cfg.noise_sigma == [0.0, 0.0]
            && cfg.blur_probability == 0.0
            && cfg.cutout_probability == 0.0;
        (!off).then_some(Augment { cfg: *cfg, side })
    }

    /// `frames` augmented, frame `i` from stream `(seed, "augment", first + i)`: a batch's
    /// frames differ from each other and from every other batch's.
    pub(crate) fn frames(&self, frames: &[&[u8]], seed: u64, first: u64) -> Vec<Vec<u8>> {
        frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let mut rng = episode_rng(seed, "augment", first + i as u64);
                self.frame(f, &mut rng)
            })
            .collect()
    }

    fn draw(&self, rng: &mut FoveaRng) -> Draw {
        let c = &self.cfg;
        let uniform = |rng: &mut FoveaRng, [lo, hi]: [f64; 2]| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let overall = uniform(rng, c.gain);
        let mut gain = [overall as f32; 3];
        if c.channel_gain > 0.0 {
            for g in &mut gain {
                *g *= 1.0 + rng.random_range(-c.channel_gain..c.channel_gain) as f32;
            }
        }
        let noise_sigma = uniform(rng, c.noise_sigma) as f32;
        let blur = c.blur_probability > 0.0 && rng.random_bool(c.blur_probability);
        let cutout =
            (c.cutout_probability > 0.0 && rng.random_bool(c.cutout_probability)).then(|| {
                let size = ((c.cutout_size_fraction * self.side as f64).round() as usize)
                    .clamp(1, self.side);
                let room = (self.side - size + 1) as u64;
                let (x, y) = (rng.random_range(0..room), rng.random_range(0..room));
                (x as usize, y as usize, size)
            });
        Draw {
            gain,
            noise_sigma,
            blur,
            cutout,
            noise_seed: rng.random_range(0..u64::MAX),
        }
    }

    /// One frame augmented with a fresh draw from `rng`.
    pub(crate) fn frame(&self, frame: &[u8], rng: &mut FoveaRng) -> Vec<u8> {
        let draw = self.draw(rng);
        apply(frame, self.side, &draw)
    }
}

/// `frame` under `draw`: blur, then gain, then noise, then the patch, each pixel rounded and
/// clamped to 0-255 once at the end of the arithmetic.
fn apply(frame: &[u8], side: usize, draw: &Draw) -> Vec<u8> {
    let pixels = side * side * 3;
    let mut out = frame.to_vec();
    if frame.len() < pixels {
        return out;
    }
    let src: Vec<f32> = if draw.blur {
        box_blur(&frame[..pixels], side)
    } else {
        frame[..pixels].iter().map(|&v| v as f32).collect()
    };
    let mut noise = NoiseSource::new(draw.noise_seed);
    for (p, chunk) in src.chunks_exact(3).enumerate() {
        let n = if draw.noise_sigma > 0.0 {
            noise.triple()
        } else {
            [0.0; 3]
        };
        for c in 0..3 {
            let v = chunk[c] * draw.gain[c] + n[c] * draw.noise_sigma;
            out[p * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    if let Some((x0, y0, size)) = draw.cutout {
        for y in y0..y0 + size {
            for x in x0..x0 + size {
                let at = (y * side + x) * 3;
                out[at..at + 3].fill(0);
            }
        }
    }
    out
}

/// The 3x3 box mean of an RGB image, the border replicated.
fn box_blur(rgb: &[u8], side: usize) -> Vec<f32> {
    let at = |x: isize, y: isize, c: usize| {
        let (x, y) = (x.clamp(0, side as isize - 1), y.clamp(0, side as isize - 1));
        rgb[(y as usize * side + x as usize) * 3 + c] as f32
    };
    let mut out = vec![0.0; rgb.len()];
    for y in 0..side as isize {
        for x in 0..side as isize {
            for c in 0..3 {
                let mut sum = 0.0;
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        sum += at(x + dx, y + dy, c);
                    }
                }
                out[(y as usize * side + x as usize) * 3 + c] = sum / 9.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(side: usize) -> Vec<u8> {
        (0..side * side * 3)
            .map(|i| (i * 7 % 200) as u8 + 20)
            .collect()
    }

    fn plain() -> Draw {
        Draw {
            gain: [1.0; 3],
            noise_sigma: 0.0,
            blur: false,
            cutout: None,
            noise_seed: 1,
        }
    }

    #[test]
    fn every_part_off_is_no_augmentation_and_the_identity() {
        assert!(Augment::new(&AugmentConfig::default(), 8).is_none());
        let f = frame(8);
        assert_eq!(apply(&f, 8, &plain()), f);
    }

    #[test]
    fn gain_scales_and_saturates_each_channel() {
        let f = vec![100, 200, 10, 0, 255, 128];
        let d = Draw {
            gain: [1.5, 0.5, 2.0],
            ..plain()
        };
        // 1 x 2 px is not square: only the first `side * side * 3` bytes form the image.
        let out = apply(&f, 1, &d);
        assert_eq!(&out[..3], &[150, 100, 20]);
        assert_eq!(
            &out[3..],
            &f[3..],
            "bytes past the image are left as they are"
        );
    }

    #[test]
    fn the_previous_action_byte_is_untouched_and_the_patch_is_dark() {
        let mut f = frame(4);
        f.push(3);
        let d = Draw {
            cutout: Some((1, 2, 2)),
            gain: [0.5; 3],
            ..plain()
        };
        let out = apply(&f, 4, &d);
        assert_eq!(out.len(), f.len());
        assert_eq!(out[out.len() - 1], 3);
        for y in 0..4 {
            for x in 0..4 {
                let at = (y * 4 + x) * 3;
                let inside = (1..3).contains(&x) && (2..4).contains(&y);
                let want: Vec<u8> = if inside {
                    vec![0; 3]
                } else {
                    f[at..at + 3]
                        .iter()
                        .map(|&v| (v as f32 * 0.5).round() as u8)
                        .collect()
                };
                assert_eq!(&out[at..at + 3], &want[..], "({x}, {y})");
            }
        }
    }

    #[test]
    fn blur_is_the_three_by_three_mean_with_replicated_borders() {
        let mut f = vec![0u8; 3 * 3 * 3];
        f[4 * 3] = 90; // the centre pixel (1, 1), its red
        let out = apply(
            &f,
            3,
            &Draw {
                blur: true,
                ..plain()
            },
        );
        // Every pixel's 3x3 window (borders replicated) holds the centre once.
        for p in 0..9 {
            assert_eq!(out[p * 3], 10, "pixel {p}");
            assert_eq!(out[p * 3 + 1], 0);
        }
    }

    #[test]
    fn noise_has_its_sigma_and_draws_are_seeded() {
        let side = 32;
        let f = vec![128u8; side * side * 3];
        let out = apply(
            &f,
            side,
            &Draw {
                noise_sigma: 8.0,
                ..plain()
            },
        );
        let n = out.len() as f64;
        let mean = out.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sd = (out.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - 128.0).abs() < 0.5, "{mean}");
        assert!((sd - 8.0).abs() < 0.5, "{sd}");
        let cfg = AugmentConfig {
            gain: [0.5, 2.0],
            channel_gain: 0.2,
            noise_sigma: [0.0, 6.0],
            blur_probability: 0.5,
            cutout_probability: 0.5,
            cutout_size_fraction: 0.25,
        };
        let a = Augment::new(&cfg, side).unwrap();
        let frames = [&f[..], &f[..]];
        let once = a.frames(&frames, 7, 100);
        assert_eq!(once, a.frames(&frames, 7, 100), "same seed, same frames");
        assert_ne!(once[0], once[1], "each frame its own draw");
        assert_ne!(once, a.frames(&frames, 7, 102));
    }
}
