//! Specular glare from the light pipe (`GlareConfig`): reflex spots on the retina near the
//! light spot's centre, where the wet inner limiting membrane mirrors the endo-illuminator, and
//! a highlight on the marker disc. Both are white (a mirror keeps the light's colour, and the
//! saturated core is white whatever it was) and additive, so they push a frame past full scale
//! as real light-pipe reflexes do; quantisation clips them.

use super::paint::{count, direction, in_unit_disc, near, uniform32};
use super::{FrameGeometry, Linear};
use crate::geometry::Ellipse;
use crate::pipeline::config::GlareConfig;
use crate::render::instrument::Layer;
use crate::rng::{uniform, FoveaRng};

/// Grey levels of a glare of strength 1 at its peak: twice full scale, so strengths above 0.5
/// saturate the core.
const PEAK_PER_STRENGTH: f32 = 2.0 * 255.0;
/// The marker highlight's radius (Gaussian 1/e) as a fraction of the disc's semi-minor axis:
/// the light pipe's fibre mirrored by a matte-finished disc a few millimetres below it spreads
/// over about a third of the disc.
const HIGHLIGHT_FRACTION: f64 = 0.3;
/// How far off the disc's centre the highlight may sit, as a fraction of its semi-axes.
const HIGHLIGHT_OFFSET: f64 = 0.5;
/// Smallest spot radius drawn, px: below it a spot falls between pixel centres.
const MIN_RADIUS_PX: f64 = 0.5;

/// One retinal reflex spot, placed relative to the light spot's centre.
#[derive(Debug, Clone, Copy)]
struct Reflex {
    offset_mm: [f64; 2],
    radius_mm: f64,
    /// Peak, grey levels.
    peak: f32,
}

/// One episode's glare.
#[derive(Debug, Clone)]
pub(crate) struct Glare {
    reflexes: Vec<Reflex>,
    /// The marker highlight's peak, in the layer's units (1: full scale).
    marker_peak: f32,
    /// Its offset from the disc's centre, fractions of the semi-axes (major, minor).
    marker_offset: [f64; 2],
}

impl Glare {
    pub(crate) fn draw(cfg: &GlareConfig, rng: &mut FoveaRng) -> Self {
        let n = count(rng, cfg.count);
        let reflexes = (0..n)
            .map(|_| {
                let d = direction(rng);
                let r = uniform(rng, cfg.offset_mm);
                Reflex {
                    offset_mm: [d[0] * r, d[1] * r],
                    radius_mm: uniform(rng, cfg.radius_mm),
                    peak: uniform32(rng, cfg.strength) * PEAK_PER_STRENGTH,
                }
            })
            .collect();
        let marker_peak = uniform32(rng, cfg.marker_strength) * PEAK_PER_STRENGTH / 255.0;
        let o = in_unit_disc(rng);
        Glare {
            reflexes,
            marker_peak,
            marker_offset: [o[0] * HIGHLIGHT_OFFSET, o[1] * HIGHLIGHT_OFFSET],
        }
    }

    /// Adds the retinal reflexes around the light spot's image, hidden where the instrument
    /// `layer` covers the retina.
    pub(crate) fn paint_retina(&self, img: &mut Linear, layer: &Layer, geo: &FrameGeometry) {
        let Some(spot) = geo.retina_px(geo.spot_xy_mm()) else {
            return;
        };
        let ppm = geo.px_per_mm();
        for r in &self.reflexes {
            let c = [
                spot[0] + r.offset_mm[0] * ppm,
                spot[1] + r.offset_mm[1] * ppm,
            ];
            add_spot(img, Some(&layer.rgba), c, r.radius_mm * ppm, r.peak);
        }
    }

    /// Adds the highlight to the marker disc `e` in the instrument layer (where it covers).
    pub(crate) fn paint_marker(&self, layer: &mut Layer, e: &Ellipse) {
        if self.marker_peak <= 0.0 {
            return;
        }
        let (c, s) = (e.angle_rad.cos(), e.angle_rad.sin());
        let (a, b) = (
            self.marker_offset[0] * e.semi_major,
            self.marker_offset[1] * e.semi_minor,
        );
        let centre = [e.centre[0] + a * c - b * s, e.centre[1] + a * s + b * c];
        let radius = (HIGHLIGHT_FRACTION * e.semi_minor).max(MIN_RADIUS_PX);
        let inv_r2 = 1.0 / (radius * radius);
        let peak = self.marker_peak;
        near(layer.size, centre, 3.0 * radius, |i, du, dv| {
            let px = &mut layer.rgba[i * 4..i * 4 + 4];
            let w = peak * px[3] * (-(du * du + dv * dv) * inv_r2).exp() as f32;
            for v in &mut px[..3] {
                *v += w;
            }
        });
    }
}

/// Adds a white Gaussian spot (1/e radius `radius_px`, peak `peak` grey levels) at `centre`,
/// weighted by what `cover` (a premultiplied RGBA layer, whose alpha hides the retina) leaves
/// visible.
fn add_spot(img: &mut Linear, cover: Option<&[f32]>, centre: [f64; 2], radius_px: f64, peak: f32) {
    let radius = radius_px.max(MIN_RADIUS_PX);
    let inv_r2 = 1.0 / (radius * radius);
    near(img.size, centre, 3.0 * radius, |i, du, dv| {
        let seen = cover.map_or(1.0, |l| 1.0 - l[i * 4 + 3]);
        let w = peak * seen * (-(du * du + dv * dv) * inv_r2).exp() as f32;
        for v in &mut img.rgb[i * 3..i * 3 + 3] {
            *v += w;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project_disc, CameraPose, Pinhole, Point3, Vec3};
    use rand::SeedableRng;

    #[test]
    fn a_strong_reflex_saturates_its_core_and_fades_within_three_radii() {
        let mut img = Linear::new(32);
        img.rgb.fill(100.0);
        add_spot(&mut img, None, [16.0, 16.0], 2.0, PEAK_PER_STRENGTH * 0.8);
        let at = |u: usize, v: usize| img.rgb[(v * 32 + u) * 3];
        assert!(at(15, 15) > 255.0, "{}", at(15, 15));
        assert!(
            (at(15, 15) - at(16, 16)).abs() < 1e-3,
            "symmetric about the centre"
        );
        assert_eq!(at(16 + 7, 16), 100.0);
        assert!(at(17, 15) > at(18, 15) && at(18, 15) > 100.0);
        // White: every channel gains alike.
        let i = (15 * 32 + 15) * 3;
        assert_eq!(img.rgb[i], img.rgb[i + 2]);
    }

    #[test]
    fn the_instrument_hides_retinal_reflexes() {
        let mut img = Linear::new(16);
        let mut layer = vec![0f32; 16 * 16 * 4];
        for px in layer.chunks_mut(4).take(16 * 8) {
            px[3] = 1.0; // the top half covered
        }
        add_spot(&mut img, Some(&layer), [8.0, 8.0], 3.0, 300.0);
        assert!(img.rgb[..16 * 8 * 3].iter().all(|&x| x == 0.0));
        assert!(img.rgb[(9 * 16 + 8) * 3] > 100.0);
    }

    #[test]
    fn the_marker_highlight_stays_on_the_disc() {
        let k = Pinhole::from_fov(64, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(0.0, 0.0, 29.0));
        let e = project_disc(&k, &cam, &Point3::new(0.0, 0.0, -9.0), &Vec3::z(), 0.6).unwrap();
        let mut layer = Layer::new(64);
        layer.draw_disc(&e, [0.5; 3], 0.0);
        let before = layer.rgba.clone();
        let cfg = GlareConfig {
            marker_strength: [1.0, 1.0],
            ..GlareConfig::default()
        };
        let g = Glare::draw(&cfg, &mut FoveaRng::seed_from_u64(2));
        g.paint_marker(&mut layer, &e);
        let mut brighter = 0;
        for (a, b) in layer.rgba.chunks(4).zip(before.chunks(4)) {
            assert_eq!(a[3], b[3], "coverage unchanged");
            if b[3] == 0.0 {
                assert_eq!(a, b, "nothing off the disc");
            }
            brighter += usize::from(a[0] > b[0] + 0.5);
        }
        assert!(brighter >= 3, "{brighter} highlighted pixels");
    }

    #[test]
    fn draws_follow_the_config() {
        let cfg = GlareConfig {
            count: [2, 2],
            offset_mm: [0.5, 0.5],
            ..GlareConfig::default()
        };
        let g = Glare::draw(&cfg, &mut FoveaRng::seed_from_u64(9));
        assert_eq!(g.reflexes.len(), 2);
        for r in &g.reflexes {
            assert!((r.offset_mm[0].hypot(r.offset_mm[1]) - 0.5).abs() < 1e-12);
            assert!(r.peak >= 0.5 * PEAK_PER_STRENGTH && r.peak <= PEAK_PER_STRENGTH);
        }
    }
}
