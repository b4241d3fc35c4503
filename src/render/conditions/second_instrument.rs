//! A second instrument crossing the field (`SecondInstrumentConfig`): in bimanual surgery the
//! other hand holds a light pipe or forceps, whose shaft enters from the field's edge, moves in
//! and out and sweeps about its own trocar, and hides whatever it passes over, the marker disc
//! included. It is painted into the instrument layer in front of the first instrument, as a
//! metallic rod parallel to the image plane at its height above the retina (a trocar's shaft
//! is within a few tens of degrees of the view axis in the field's few millimetres, so the
//! taper of a tilted rod is a small change to its width).

use super::paint::{direction, uniform32};
use super::FrameGeometry;
use crate::geometry::Point3;
use crate::pipeline::config::SecondInstrumentConfig;
use crate::render::instrument::Layer;
use crate::rng::{uniform, unit, FoveaRng};
use std::f64::consts::TAU;

/// Where the shaft pivots, in field-stop radii from the image centre: its trocar lies outside
/// the field, so the shaft always reaches in from the edge.
const PIVOT_RADII: f64 = 1.6;

/// One episode's second instrument.
#[derive(Debug, Clone)]
pub(crate) struct SecondInstrument {
    /// Direction from the image centre to the trocar's image (unit).
    entry: [f64; 2],
    radius_mm: f64,
    height_mm: f64,
    /// The tip's reach, fractions of the stop radius from its edge: the motion's two ends.
    reach: [f64; 2],
    period_s: f64,
    phase_rad: f64,
    sweep_rad: f64,
    sweep_phase_rad: f64,
    brightness: f32,
}

impl SecondInstrument {
    pub(crate) fn draw(cfg: &SecondInstrumentConfig, rng: &mut FoveaRng) -> Self {
        SecondInstrument {
            entry: direction(rng),
            radius_mm: uniform(rng, cfg.diameter_mm) / 2.0,
            height_mm: uniform(rng, cfg.height_mm),
            reach: cfg.reach_fraction,
            period_s: uniform(rng, cfg.period_s),
            phase_rad: TAU * unit(rng),
            sweep_rad: uniform(rng, cfg.sweep_rad),
            sweep_phase_rad: TAU * unit(rng),
            brightness: uniform32(rng, cfg.brightness),
        }
    }

    /// The shaft's image at `time_s` in a frame with its stop of `stop_radius_px` about
    /// `centre` px: (pivot, tip), px. The tip moves between the reach's ends (cosine in time),
    /// the shaft sweeps sinusoidally about the pivot with the same period.
    pub(crate) fn segment_px(
        &self,
        time_s: f64,
        centre: [f64; 2],
        stop_radius_px: f64,
    ) -> ([f64; 2], [f64; 2]) {
        let w = TAU * time_s / self.period_s.max(1e-6);
        let s = 0.5 - 0.5 * (w + self.phase_rad).cos();
        let reach = self.reach[0] + (self.reach[1] - self.reach[0]) * s;
        let r = stop_radius_px;
        let pivot = [
            centre[0] + PIVOT_RADII * r * self.entry[0],
            centre[1] + PIVOT_RADII * r * self.entry[1],
        ];
        let a = self.sweep_rad * (w + self.sweep_phase_rad).sin();
        let (c, sn) = (a.cos(), a.sin());
        // Inwards, turned by the sweep.
        let d = [
            -(self.entry[0] * c - self.entry[1] * sn),
            -(self.entry[0] * sn + self.entry[1] * c),
        ];
        let length = (PIVOT_RADII - 1.0 + reach) * r;
        (pivot, [pivot[0] + d[0] * length, pivot[1] + d[1] * length])
    }

    /// Paints the shaft into `layer`, lit by the light on the retina under its tip and
    /// defocused by its height's distance from the focal plane.
    pub(crate) fn paint(&self, layer: &mut Layer, geo: &FrameGeometry, stop_radius_px: f64) {
        let (pivot, tip) = self.segment_px(geo.snap.time_s, geo.centre_px(), stop_radius_px);
        let depth = geo.snap.camera.position().z - geo.snap.retina_plane().z_mm - self.height_mm;
        if depth <= 0.0 {
            return;
        }
        let k = &geo.k;
        let cam = |p: [f64; 2]| {
            Point3::new(
                (p[0] - k.cx) * depth / k.focal_px,
                (p[1] - k.cy) * depth / k.focal_px,
                depth,
            )
        };
        let under = geo.retina_at(tip).unwrap_or_else(|| geo.spot_xy_mm());
        let light = super::super::light_at(geo.look, under).map(|c| c * self.brightness);
        let blur = geo.blur_px(self.height_mm) as f32;
        layer.draw_shaft(k, &cam(tip), &cam(pivot), self.radius_mm, light, None, blur);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn instrument() -> SecondInstrument {
        SecondInstrument {
            entry: [1.0, 0.0],
            radius_mm: 0.3,
            height_mm: 2.0,
            reach: [0.2, 1.0],
            period_s: 4.0,
            phase_rad: 0.0,
            sweep_rad: 0.0,
            sweep_phase_rad: 0.0,
            brightness: 1.0,
        }
    }

    #[test]
    fn the_tip_moves_between_its_reach_from_outside_the_field() {
        let s = instrument();
        let (c, r) = ([32.0, 32.0], 30.0);
        // At t = 0 the cosine puts the tip at the first reach: 0.2 radii in from the edge.
        let (pivot, tip) = s.segment_px(0.0, c, r);
        assert!((pivot[0] - (32.0 + 1.6 * 30.0)).abs() < 1e-9 && pivot[1] == 32.0);
        assert!((tip[0] - (32.0 + 0.8 * 30.0)).abs() < 1e-9, "{tip:?}");
        // Half a period later at the other end: the centre.
        let (_, tip) = s.segment_px(2.0, c, r);
        assert!((tip[0] - 32.0).abs() < 1e-9 && (tip[1] - 32.0).abs() < 1e-9);
        // A sweep turns the shaft about the pivot, keeping its length.
        let swept = SecondInstrument {
            sweep_rad: 0.3,
            ..instrument()
        };
        let (p, t) = swept.segment_px(1.0, c, r);
        let (_, t0) = s.segment_px(1.0, c, r);
        let len = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
        assert!((len(p, t) - len(pivot, t0)).abs() < 1e-9);
        assert!((t[1] - 32.0).abs() > 1.0, "swept sideways: {t:?}");
    }

    #[test]
    fn draws_stay_in_their_ranges() {
        let cfg = SecondInstrumentConfig::default();
        let mut rng = FoveaRng::seed_from_u64(4);
        for _ in 0..50 {
            let s = SecondInstrument::draw(&cfg, &mut rng);
            let d = 2.0 * s.radius_mm;
            assert!(d >= cfg.diameter_mm[0] && d <= cfg.diameter_mm[1]);
            assert!((s.entry[0].hypot(s.entry[1]) - 1.0).abs() < 1e-12);
            assert!(s.period_s >= cfg.period_s[0] && s.period_s <= cfg.period_s[1]);
        }
    }
}
