//! Distractors (`DistractorsConfig`): green-ish patches on the retina about the marker's size,
//! as indocyanine-green- or trypan-stained membrane remnants and reflexes of green-filtered
//! light are. Their colour is the marker's with its hue turned about the grey axis, lit by the
//! light where they lie; they are fixed on the retina (so they move with the view, as the
//! fundus does), defocused with it, and hidden behind the instruments.
//!
//! They are placed at the episode's first frame, within the field it shows and away from the
//! marker, so every one is seen at the start.

use super::paint::{count, in_unit_disc, near};
use super::{FrameGeometry, Linear};
use crate::pipeline::config::DistractorsConfig;
use crate::render::instrument::{Layer, MARKER_RGB};
use crate::rng::{uniform, unit, FoveaRng};

/// How far from the field's centre distractors are placed, as a fraction of its radius.
const PLACE_RADII: f64 = 0.85;
/// Clearance kept from the marker at placement, mm beyond both radii.
const CLEARANCE_MM: f64 = 0.3;
/// Tries at a place clear of the marker before taking the last one drawn.
const PLACE_TRIES: usize = 20;

#[derive(Debug, Clone, Copy)]
struct Distractor {
    /// Where it lies, retina-plane mm from the pole; `None` until the first frame.
    xy_mm: Option<[f64; 2]>,
    radius_mm: f64,
    /// Albedo, per channel.
    rgb: [f32; 3],
    opacity: f32,
}

/// One episode's distractors, and the stream their placement draws from.
#[derive(Debug, Clone)]
pub(crate) struct Distractors {
    items: Vec<Distractor>,
    rng: FoveaRng,
}

impl Distractors {
    pub(crate) fn draw(cfg: &DistractorsConfig, mut rng: FoveaRng) -> Self {
        let n = count(&mut rng, cfg.count);
        let items = (0..n)
            .map(|_| {
                let sign = if unit(&mut rng) < 0.5 { -1.0 } else { 1.0 };
                let hue = sign * uniform(&mut rng, cfg.hue_offset_rad);
                Distractor {
                    xy_mm: None,
                    radius_mm: uniform(&mut rng, cfg.radius_mm),
                    rgb: rotate_hue(MARKER_RGB, hue),
                    opacity: uniform(&mut rng, cfg.opacity) as f32,
                }
            })
            .collect();
        Distractors { items, rng }
    }

    /// Paints the distractors on the retina where the instrument `layer` does not cover it,
    /// placing them first if this is the episode's first frame.
    pub(crate) fn paint(
        &mut self,
        img: &mut Linear,
        layer: &Layer,
        geo: &FrameGeometry,
        stop_radius_px: f64,
    ) {
        let ppm = geo.px_per_mm();
        self.place(geo, stop_radius_px / ppm);
        let ramp = 1.0 + 2.0 * geo.blur_px(0.0);
        for d in &self.items {
            let Some(xy) = d.xy_mm else { continue };
            let Some(c) = geo.retina_px(xy) else { continue };
            let light = geo.light_at(xy);
            let colour = [0, 1, 2].map(|ch| d.rgb[ch] * light[ch]);
            let patch = Patch {
                centre: c,
                radius_px: d.radius_mm * ppm,
                ramp_px: ramp,
                colour,
                opacity: d.opacity,
            };
            patch.paint(img, Some(&layer.rgba));
        }
    }

    /// Places every distractor not yet placed within the field of radius `field_mm` now seen.
    fn place(&mut self, geo: &FrameGeometry, field_mm: f64) {
        let Some(anchor) = geo.retina_at(geo.centre_px()) else {
            return;
        };
        let m = geo.snap.retina_plane().project(&geo.snap.marker_centre_mm);
        let e = &geo.snap.eye_centre_mm;
        let marker = [m[0] - e.x, m[1] - e.y];
        for d in self.items.iter_mut().filter(|d| d.xy_mm.is_none()) {
            let clear = geo.snap.marker_radius_mm + d.radius_mm + CLEARANCE_MM;
            let mut xy = anchor;
            for _ in 0..PLACE_TRIES {
                let p = in_unit_disc(&mut self.rng);
                xy = [0, 1].map(|i| anchor[i] + p[i] * PLACE_RADII * field_mm);
                if (xy[0] - marker[0]).hypot(xy[1] - marker[1]) > clear {
                    break;
                }
            }
            d.xy_mm = Some(xy);
        }
    }
}

/// A round patch painted over the frame: `colour` (grey levels) at `opacity`, its edge a
/// linear ramp `ramp_px` wide (the defocus model of the instrument layer), under what a
/// premultiplied RGBA `cover` layer hides.
#[derive(Debug, Clone, Copy)]
struct Patch {
    centre: [f64; 2],
    radius_px: f64,
    ramp_px: f64,
    colour: [f32; 3],
    opacity: f32,
}

impl Patch {
    fn paint(&self, img: &mut Linear, cover: Option<&[f32]>) {
        let reach = self.radius_px + self.ramp_px;
        near(img.size, self.centre, reach, |i, du, dv| {
            let inside = (self.radius_px - du.hypot(dv)) / self.ramp_px + 0.5;
            let seen = cover.map_or(1.0, |l| 1.0 - l[i * 4 + 3]);
            let a = self.opacity * inside.clamp(0.0, 1.0) as f32 * seen;
            if a > 0.0 {
                let px = &mut img.rgb[i * 3..i * 3 + 3];
                for (x, c) in px.iter_mut().zip(self.colour) {
                    *x = *x * (1.0 - a) + c * a;
                }
            }
        });
    }
}

/// Turns a colour's hue by `angle_rad` about the grey axis (Rodrigues' rotation, which keeps
/// its brightness `r + g + b` and its saturation), clamped to [0, 1].
fn rotate_hue(rgb: [f32; 3], angle_rad: f64) -> [f32; 3] {
    let k = 1.0 / 3f64.sqrt();
    let v = rgb.map(f64::from);
    let (c, s) = (angle_rad.cos(), angle_rad.sin());
    let dot = k * (v[0] + v[1] + v[2]);
    let cross = [k * (v[2] - v[1]), k * (v[0] - v[2]), k * (v[1] - v[0])];
    [0, 1, 2].map(|i| (v[i] * c + cross[i] * s + k * dot * (1.0 - c)).clamp(0.0, 1.0) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn hue_rotation_keeps_grey_and_brightness_and_turns_green() {
        let g = rotate_hue([0.4; 3], 1.0);
        assert!(g.iter().all(|&x| (x - 0.4).abs() < 1e-6), "{g:?}");
        assert_eq!(rotate_hue(MARKER_RGB, 0.0), MARKER_RGB);
        let turned = rotate_hue(MARKER_RGB, 0.5);
        let sum = |c: [f32; 3]| c.iter().sum::<f32>();
        assert!((sum(turned) - sum(MARKER_RGB)).abs() < 1e-5);
        // Still green-dominant a little way round, no longer the marker's colour.
        assert!(turned[1] > turned[0] && turned[1] > turned[2], "{turned:?}");
        assert!((turned[0] - MARKER_RGB[0]).abs() > 0.05);
    }

    #[test]
    fn a_patch_replaces_the_retina_by_its_opacity_and_spares_the_instrument() {
        let mut img = Linear::new(32);
        img.rgb.fill(100.0);
        let mut layer = vec![0f32; 32 * 32 * 4];
        layer[(16 * 32 + 20) * 4 + 3] = 1.0;
        let p = Patch {
            centre: [16.0, 16.0],
            radius_px: 5.0,
            ramp_px: 1.0,
            colour: [50.0, 200.0, 60.0],
            opacity: 0.5,
        };
        p.paint(&mut img, Some(&layer));
        let px = |u: usize, v: usize| &img.rgb[(v * 32 + u) * 3..(v * 32 + u) * 3 + 3];
        assert_eq!(px(15, 15), &[75.0, 150.0, 80.0]);
        assert_eq!(px(20, 16), &[100.0; 3], "covered by the instrument");
        assert_eq!(px(16, 24), &[100.0; 3], "outside");
    }

    #[test]
    fn draws_are_green_ish_and_unplaced_until_the_first_frame() {
        let cfg = DistractorsConfig {
            count: [4, 4],
            ..DistractorsConfig::default()
        };
        let d = Distractors::draw(&cfg, FoveaRng::seed_from_u64(8));
        assert_eq!(d.items.len(), 4);
        for x in &d.items {
            assert!(x.xy_mm.is_none());
            assert!(x.rgb[1] > x.rgb[0] && x.rgb[1] > x.rgb[2], "{:?}", x.rgb);
        }
    }
}
