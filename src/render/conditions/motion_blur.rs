//! Motion blur (`MotionBlurConfig`): a camera integrates the scene over its exposure, so what
//! moves in the image during it smears along its motion. The motion is taken as uniform
//! between the previous frame and this one and the exposure as ending at this frame's time
//! (the labels are the geometry at that instant): a pixel averages the scene at the points the
//! content now under it passed, `x + a d` for `a` in `[0, f]`, with `d` the image motion since
//! the previous frame and `f = exposure / frame period` (at most 1).
//!
//! The view (the camera's and the eye's motion) moves the whole frame, the instrument moves
//! relative to it: the instrument layer is blurred along its motion relative to the view
//! before compositing, then the whole frame along the view's motion. (Two line blurs in a row
//! are not exactly one along their sum; the instrument's relative motion is small whenever
//! the microscope tracks it, which is when the difference would show.)

use super::{FrameGeometry, Linear};
use crate::pipeline::config::MotionBlurConfig;
use crate::render::instrument::Layer;
use crate::rng::{uniform, FoveaRng};

/// Blur vectors shorter than this, px, change nothing visible and are skipped.
const MIN_BLUR_PX: f64 = 0.05;
/// Samples per pixel of blur length (two keep the box smooth under bilinear sampling), and
/// the most taken.
const TAPS_PER_PX: f64 = 2.0;
const MAX_TAPS: usize = 64;

/// The image motion between the previous frame and this one, px.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Motion {
    /// The marker's motion.
    pub instrument_px: [f64; 2],
    /// The motion of the retina point at the image centre.
    pub view_px: [f64; 2],
    /// Time since the previous frame, s (0 for the first frame).
    pub dt_s: f64,
}

/// What a frame showed where.
#[derive(Debug, Clone, Copy)]
struct Seen {
    time_s: f64,
    /// The marker's image, px.
    marker_px: Option<[f64; 2]>,
    /// The retina point at the image centre, mm from the pole.
    anchor_mm: Option<[f64; 2]>,
}

/// What the previous frame showed where, to measure this frame's [`Motion`].
#[derive(Debug, Clone, Default)]
pub(crate) struct MotionTracker {
    previous: Option<Seen>,
    motion: Motion,
}

impl MotionTracker {
    /// Measures the motion since the previous frame and remembers this one.
    pub(crate) fn advance(&mut self, geo: &FrameGeometry) {
        let t = geo.snap.time_s;
        let marker = geo.snap.camera.project(&geo.k, &geo.snap.marker_centre_mm);
        let centre = geo.centre_px();
        let anchor = geo.retina_at(centre);
        self.motion = Motion::default();
        if let Some(Seen {
            time_s: t0,
            marker_px: m0,
            anchor_mm: a0,
        }) = self.previous
        {
            if t > t0 {
                let view = a0.and_then(|a| geo.retina_px(a)).map(|p| sub(p, centre));
                let view_px = view.unwrap_or_default();
                self.motion = Motion {
                    instrument_px: match (m0, marker) {
                        (Some(a), Some(b)) => sub(b, a),
                        _ => view_px,
                    },
                    view_px,
                    dt_s: t - t0,
                };
            }
        }
        if self.previous.is_none_or(|p| t > p.time_s) {
            self.previous = Some(Seen {
                time_s: t,
                marker_px: marker,
                anchor_mm: anchor,
            });
        }
    }

    pub(crate) fn motion(&self) -> Motion {
        self.motion
    }
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

/// One episode's exposure.
#[derive(Debug, Clone)]
pub(crate) struct MotionBlur {
    exposure_s: f64,
    scratch: Vec<f32>,
}

impl MotionBlur {
    pub(crate) fn draw(cfg: &MotionBlurConfig, rng: &mut FoveaRng) -> Self {
        MotionBlur {
            exposure_s: uniform(rng, cfg.exposure_s),
            scratch: Vec::new(),
        }
    }

    /// The fraction of the motion since the previous frame that the exposure spans.
    fn fraction(&self, m: &Motion) -> f64 {
        if m.dt_s > 0.0 {
            (self.exposure_s / m.dt_s).min(1.0)
        } else {
            0.0
        }
    }

    /// Blurs the instrument layer along its motion relative to the view.
    pub(crate) fn blur_layer(&mut self, layer: &mut Layer, m: Motion) {
        let f = self.fraction(&m);
        let d = [
            (m.instrument_px[0] - m.view_px[0]) * f,
            (m.instrument_px[1] - m.view_px[1]) * f,
        ];
        if line_blur(&mut layer.rgba, layer.size, 4, d, &mut self.scratch) {
            layer.touch_all();
        }
    }

    /// Blurs the whole frame along the view's motion.
    pub(crate) fn blur_frame(&mut self, img: &mut Linear, m: Motion) {
        let f = self.fraction(&m);
        let d = [m.view_px[0] * f, m.view_px[1] * f];
        line_blur(&mut img.rgb, img.size, 3, d, &mut self.scratch);
    }
}

/// Replaces each pixel of `buf` (`size * size * channels`, row-major) by the mean of the image
/// along `x + a d`, `a` in `[0, 1]`, sampled bilinearly with edges clamped. Returns whether it
/// changed anything (it skips vectors under [`MIN_BLUR_PX`]).
pub(crate) fn line_blur(
    buf: &mut [f32],
    size: usize,
    channels: usize,
    d: [f64; 2],
    scratch: &mut Vec<f32>,
) -> bool {
    let len = d[0].hypot(d[1]);
    if len.is_nan() || len < MIN_BLUR_PX || size == 0 {
        return false;
    }
    let taps = ((len * TAPS_PER_PX).ceil() as usize + 1).min(MAX_TAPS);
    scratch.clear();
    scratch.extend_from_slice(buf);
    let src = &scratch[..];
    let last = (size - 1) as f64;
    let w = 1.0 / taps as f32;
    for v in 0..size {
        for u in 0..size {
            let out = &mut buf[(v * size + u) * channels..(v * size + u + 1) * channels];
            out.fill(0.0);
            for t in 0..taps {
                let a = (t as f64 + 0.5) / taps as f64;
                let x = (u as f64 + a * d[0]).clamp(0.0, last);
                let y = (v as f64 + a * d[1]).clamp(0.0, last);
                let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(size - 1), (y0 + 1).min(size - 1));
                let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
                let at = |xx: usize, yy: usize, c: usize| src[(yy * size + xx) * channels + c];
                for (c, o) in out.iter_mut().enumerate() {
                    let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
                    let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
                    *o += w * (top * (1.0 - fy) + bottom * fy);
                }
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_smears_into_a_line_of_the_blur_length_keeping_its_energy() {
        let size = 32;
        let mut img = vec![0f32; size * size];
        img[16 * size + 20] = 1.0;
        let mut scratch = Vec::new();
        // Content moved 8 px to +u since the previous frame; the exposure spans half of it.
        assert!(line_blur(&mut img, size, 1, [-4.0, 0.0], &mut scratch));
        let total: f32 = img.iter().sum();
        assert!((total - 1.0).abs() < 1e-4, "energy {total}");
        // The trail: row 16, columns 20..=24 (behind the point's current place), nothing else.
        for (i, &x) in img.iter().enumerate() {
            let (u, v) = (i % size, i / size);
            if x > 1e-6 {
                assert!(v == 16 && (20..=24).contains(&u), "({u}, {v}) = {x}");
            }
        }
        assert!(img[16 * size + 22] > 0.1);
    }

    #[test]
    fn a_uniform_image_and_a_tiny_vector_are_left_alone() {
        let mut img = vec![3.0f32; 16 * 16 * 3];
        let mut scratch = Vec::new();
        assert!(line_blur(&mut img, 16, 3, [5.0, -3.0], &mut scratch));
        assert!(img.iter().all(|&x| (x - 3.0).abs() < 1e-5));
        let before = img.clone();
        assert!(!line_blur(&mut img, 16, 3, [0.01, 0.0], &mut scratch));
        assert!(!line_blur(&mut img, 16, 3, [f64::NAN, 0.0], &mut scratch));
        assert_eq!(img, before);
    }

    #[test]
    fn the_exposure_takes_its_share_of_the_frame_period() {
        let b = MotionBlur {
            exposure_s: 0.02,
            scratch: Vec::new(),
        };
        let m = |dt_s| Motion {
            dt_s,
            ..Motion::default()
        };
        assert!((b.fraction(&m(0.1)) - 0.2).abs() < 1e-12);
        assert_eq!(b.fraction(&m(0.01)), 1.0);
        assert_eq!(b.fraction(&m(0.0)), 0.0);
    }
}
