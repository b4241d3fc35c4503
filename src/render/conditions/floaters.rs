//! Floaters (`FloatersConfig`): vitreous opacities (condensed collagen strands, asteroid
//! bodies, cells) far out of focus, seen as soft dark blobs that drift slowly with the
//! vitreous. Each absorbs part of the light through it: a Gaussian shadow over everything
//! behind it (retina and instrument alike), moving in the image at its drift speed.

use super::paint::{count, direction, in_unit_disc, near};
use super::Linear;
use crate::pipeline::config::FloatersConfig;
use crate::rng::{uniform, FoveaRng};

/// Where floaters start, as a fraction of the field stop's radius from its centre: inside the
/// field, so every floater drawn is seen at the start.
pub(crate) const START_RADII: f64 = 0.8;

/// A soft round thing drifting through the image: a start in field-stop radii from the centre
/// and a velocity, mm/s at the retina.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Drifting {
    pub start: [f64; 2],
    pub velocity_mm_s: [f64; 2],
}

impl Drifting {
    pub(crate) fn draw(rng: &mut FoveaRng, speed_mm_s: [f64; 2]) -> Self {
        let p = in_unit_disc(rng);
        let d = direction(rng);
        let speed = uniform(rng, speed_mm_s);
        Drifting {
            start: [p[0] * START_RADII, p[1] * START_RADII],
            velocity_mm_s: [d[0] * speed, d[1] * speed],
        }
    }

    /// Where it images at `time_s`, px, in a frame with its stop of `stop_radius_px` about
    /// `centre` and `px_per_mm` at the retina.
    pub(crate) fn at(
        &self,
        time_s: f64,
        centre: [f64; 2],
        stop_radius_px: f64,
        px_per_mm: f64,
    ) -> [f64; 2] {
        [0, 1].map(|i| {
            centre[i] + self.start[i] * stop_radius_px + self.velocity_mm_s[i] * time_s * px_per_mm
        })
    }
}

#[derive(Debug, Clone, Copy)]
struct Floater {
    path: Drifting,
    radius_mm: f64,
    darkness: f32,
}

/// One episode's floaters.
#[derive(Debug, Clone)]
pub(crate) struct Floaters {
    floaters: Vec<Floater>,
}

impl Floaters {
    pub(crate) fn draw(cfg: &FloatersConfig, rng: &mut FoveaRng) -> Self {
        let n = count(rng, cfg.count);
        let floaters = (0..n)
            .map(|_| Floater {
                path: Drifting::draw(rng, cfg.drift_speed_mm_s),
                radius_mm: uniform(rng, cfg.radius_mm),
                darkness: uniform(rng, cfg.darkness) as f32,
            })
            .collect();
        Floaters { floaters }
    }

    /// Darkens the frame under each floater at `time_s`.
    pub(crate) fn paint(
        &self,
        img: &mut Linear,
        centre: [f64; 2],
        stop_radius_px: f64,
        px_per_mm: f64,
        time_s: f64,
    ) {
        for f in &self.floaters {
            let c = f.path.at(time_s, centre, stop_radius_px, px_per_mm);
            shade(img, c, f.radius_mm * px_per_mm, f.darkness);
        }
    }
}

/// Multiplies the frame by `1 - darkness exp(-d^2 / r^2)` about `centre` (radius `radius_px`).
fn shade(img: &mut Linear, centre: [f64; 2], radius_px: f64, darkness: f32) {
    let r = radius_px.max(0.5);
    let inv_r2 = 1.0 / (r * r);
    near(img.size, centre, 3.0 * r, |i, du, dv| {
        let keep = 1.0 - darkness * (-(du * du + dv * dv) * inv_r2).exp() as f32;
        for v in &mut img.rgb[i * 3..i * 3 + 3] {
            *v *= keep;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn a_floater_darkens_softly_by_its_darkness_at_the_centre() {
        let mut img = Linear::new(32);
        img.rgb.fill(200.0);
        shade(&mut img, [16.0, 16.0], 4.0, 0.5);
        let at = |u: usize, v: usize| img.rgb[(v * 32 + u) * 3 + 1];
        // The pixel centre (15.5, 15.5) is 0.71 px off: exp(-0.5/16) of the darkness.
        let expect = 200.0 * (1.0 - 0.5 * (-0.5f32 / 16.0).exp());
        assert!((at(15, 15) - expect).abs() < 1e-3, "{}", at(15, 15));
        assert!(at(15, 15) < at(19, 15) && at(19, 15) < at(22, 15));
        assert_eq!(at(0, 0), 200.0);
    }

    #[test]
    fn floaters_start_in_the_field_and_drift_at_their_speed() {
        let cfg = FloatersConfig {
            count: [3, 3],
            drift_speed_mm_s: [0.2, 0.2],
            ..FloatersConfig::default()
        };
        let f = Floaters::draw(&cfg, &mut FoveaRng::seed_from_u64(5));
        assert_eq!(f.floaters.len(), 3);
        for x in &f.floaters {
            let p0 = x.path.at(0.0, [64.0, 64.0], 60.0, 13.0);
            assert!((p0[0] - 64.0).hypot(p0[1] - 64.0) <= 0.8 * 60.0 + 1e-9);
            let p1 = x.path.at(2.0, [64.0, 64.0], 60.0, 13.0);
            let moved = (p1[0] - p0[0]).hypot(p1[1] - p0[1]);
            assert!((moved - 0.2 * 2.0 * 13.0).abs() < 1e-9, "{moved}");
        }
    }
}
