//! A blood clot or a bubble in the vitreous cavity (`BlobConfig`), drifting slowly through the
//! field in front of everything. Blood (fresh bleeding from a vessel during peeling) is a
//! translucent red patch: it passes red light and absorbs green and blue, most at its centre,
//! where it is thickest. An air or silicone-oil bubble is clear inside but refracts a dark
//! band just inside its edge and totally reflects the light pipe at its rim, a thin bright
//! ring.

use super::floaters::Drifting;
use super::paint::near;
use super::Linear;
use crate::pipeline::config::BlobConfig;
use crate::rng::{uniform, unit, FoveaRng};

/// Fraction of red light blood absorbs for a given green/blue absorption (haemoglobin's
/// absorption in the red is a few percent of its absorption in the green).
const BLOOD_RED_ABSORPTION: f32 = 0.15;
/// Width of blood's soft edge, a fraction of its radius (a clot thins out at its rim).
const BLOOD_EDGE: f64 = 0.3;
/// A bubble's bright rim and dark refraction band: their radii and widths as fractions of the
/// bubble's radius.
const RIM_AT: f64 = 0.95;
const RIM_WIDTH: f64 = 0.05;
const BAND_AT: f64 = 0.82;
const BAND_WIDTH: f64 = 0.07;
/// How much of the light the dark band blocks for a given opacity.
const BAND_DARKNESS: f32 = 0.6;

/// What the blob is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Blood,
    Bubble,
}

/// One episode's blob.
#[derive(Debug, Clone)]
pub(crate) struct Blob {
    kind: Kind,
    path: Drifting,
    radius_mm: f64,
    opacity: f32,
}

impl Blob {
    pub(crate) fn draw(cfg: &BlobConfig, rng: &mut FoveaRng) -> Self {
        let kind = if unit(rng) < cfg.bubble_probability {
            Kind::Bubble
        } else {
            Kind::Blood
        };
        Blob {
            kind,
            path: Drifting::draw(rng, cfg.drift_speed_mm_s),
            radius_mm: uniform(rng, cfg.radius_mm),
            opacity: uniform(rng, cfg.opacity) as f32,
        }
    }

    /// Paints the blob where it is at `time_s`.
    pub(crate) fn paint(
        &self,
        img: &mut Linear,
        centre: [f64; 2],
        stop_radius_px: f64,
        px_per_mm: f64,
        time_s: f64,
    ) {
        let c = self.path.at(time_s, centre, stop_radius_px, px_per_mm);
        let r = (self.radius_mm * px_per_mm).max(1.0);
        match self.kind {
            Kind::Blood => blood(img, c, r, self.opacity),
            Kind::Bubble => bubble(img, c, r, self.opacity),
        }
    }
}

/// A translucent red disc of radius `r` px: green and blue pass `1 - opacity` at its centre,
/// red `1 - BLOOD_RED_ABSORPTION opacity`, thinning to nothing over its soft edge.
fn blood(img: &mut Linear, c: [f64; 2], r: f64, opacity: f32) {
    let edge = BLOOD_EDGE * r;
    near(img.size, c, r, |i, du, dv| {
        let d = du.hypot(dv);
        let thickness = ((r - d) / edge).clamp(0.0, 1.0) as f32;
        let a = opacity * thickness;
        let px = &mut img.rgb[i * 3..i * 3 + 3];
        px[0] *= 1.0 - BLOOD_RED_ABSORPTION * a;
        px[1] *= 1.0 - a;
        px[2] *= 1.0 - a;
    });
}

/// A bubble of radius `r` px: a dark refraction band inside its edge and a bright white rim
/// (`opacity` of full scale at its peak).
fn bubble(img: &mut Linear, c: [f64; 2], r: f64, opacity: f32) {
    let ring = |d: f64, at: f64, width: f64| {
        let w = (width * r).max(0.5);
        (-((d - at * r) / w).powi(2)).exp() as f32
    };
    near(img.size, c, r * 1.2, |i, du, dv| {
        let d = du.hypot(dv);
        let keep = 1.0 - BAND_DARKNESS * opacity * ring(d, BAND_AT, BAND_WIDTH);
        let glint = 255.0 * opacity * ring(d, RIM_AT, RIM_WIDTH);
        for v in &mut img.rgb[i * 3..i * 3 + 3] {
            *v = *v * keep + glint;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn grey(size: usize) -> Linear {
        let mut img = Linear::new(size);
        img.rgb.fill(120.0);
        img
    }

    #[test]
    fn blood_is_red_and_translucent_thickest_at_its_centre() {
        let mut img = grey(32);
        blood(&mut img, [16.0, 16.0], 8.0, 0.6);
        let px = |u: usize, v: usize| &img.rgb[(v * 32 + u) * 3..(v * 32 + u) * 3 + 3];
        let c = px(15, 15);
        assert!((c[1] - 120.0 * 0.4).abs() < 1e-3, "{c:?}");
        assert!(c[0] > 2.0 * c[1] && c[1] == c[2], "red: {c:?}");
        assert!(px(22, 15)[1] > c[1] && px(22, 15)[1] < 120.0, "soft edge");
        assert_eq!(px(25, 15), &[120.0; 3], "outside");
    }

    #[test]
    fn a_bubble_has_a_bright_rim_a_dark_band_and_a_clear_inside() {
        let mut img = grey(64);
        bubble(&mut img, [32.0, 32.0], 20.0, 0.8);
        let row = |u: usize| img.rgb[(31 * 64 + u) * 3];
        // Pixel centres along v = 31.5: u + 0.5 - 32 from the centre.
        assert!((row(31) - 120.0).abs() < 1.0, "clear: {}", row(31));
        let rim = row(32 + 18); // 18.5 px out: at the rim (19 px)
        let band = row(32 + 16); // 16.5 px out: the band (16.4 px)
        assert!(rim > 200.0, "rim {rim}");
        assert!(band < 80.0, "band {band}");
        assert_eq!(row(0), 120.0);
    }

    #[test]
    fn the_kind_follows_the_bubble_probability() {
        let mut rng = FoveaRng::seed_from_u64(3);
        let all = |p: f64, rng: &mut FoveaRng| {
            let cfg = BlobConfig {
                bubble_probability: p,
                ..BlobConfig::default()
            };
            (0..20)
                .map(|_| Blob::draw(&cfg, rng).kind)
                .collect::<Vec<_>>()
        };
        assert!(all(1.0, &mut rng).iter().all(|&k| k == Kind::Bubble));
        assert!(all(0.0, &mut rng).iter().all(|&k| k == Kind::Blood));
    }
}
