//! The episode's look: the draws from the lighting and optics ranges, and the slow drift of the
//! endo-illuminator spot within the episode.

use crate::dataset::record::LookParams;
use crate::pipeline::config::{LightingConfig, OpticsConfig};
use crate::rng::{gaussian, uniform, unit, FoveaRng};
use rand::Rng;

/// Correlation time of the spot's drift, s: slow against the 10 Hz frame rate, like a surgeon's
/// hand holding the light pipe.
pub(crate) const DRIFT_TIME_CONSTANT_S: f64 = 3.0;

/// Draws one episode's look from the configured ranges. The spot offset's direction is uniform
/// and its distance uniform in `spot_offset_mm`; every other field is uniform in its range.
pub(crate) fn draw_look(
    lighting: &LightingConfig,
    optics: &OpticsConfig,
    rng: &mut FoveaRng,
) -> LookParams {
    let fundus_seed = rng.next_u64();
    let direction = std::f64::consts::TAU * unit(rng);
    let distance = uniform(rng, lighting.spot_offset_mm);
    LookParams {
        fundus_seed,
        light_spot_x_mm: distance * direction.cos(),
        light_spot_y_mm: distance * direction.sin(),
        light_spot_radius_mm: uniform(rng, lighting.spot_radius_mm),
        light_intensity: uniform(rng, lighting.intensity),
        light_colour_temperature_k: uniform(rng, lighting.colour_temperature_k),
        light_ambient: uniform(rng, lighting.ambient),
        shadow_strength: uniform(rng, lighting.shadow_strength),
        noise_sigma: uniform(rng, optics.noise_sigma),
        focus_height_mm: uniform(rng, optics.focus_height_mm),
    }
}

/// Flat white light (ambient 1, no spot, no shadow, no noise, focus on the retina): for tests
/// and for users who want the geometry without the photometry.
#[cfg(test)]
pub(crate) fn plain_look(fundus_seed: u64) -> LookParams {
    LookParams {
        fundus_seed,
        light_spot_x_mm: 0.0,
        light_spot_y_mm: 0.0,
        light_spot_radius_mm: 4.0,
        light_intensity: 0.0,
        light_colour_temperature_k: 6500.0,
        light_ambient: 1.0,
        shadow_strength: 0.0,
        noise_sigma: 0.0,
        focus_height_mm: 0.0,
    }
}

/// An Ornstein-Uhlenbeck drift of the spot centre, mm, per axis, sampled exactly at the frame
/// times it is asked for. Its 2-D RMS displacement is `rms_mm`.
#[derive(Debug, Clone)]
pub(crate) struct SpotDrift {
    sigma_axis_mm: f64,
    offset_mm: [f64; 2],
    last_time_s: Option<f64>,
}

impl SpotDrift {
    /// Starts the drift from its stationary distribution (so the first frame is typical).
    pub(crate) fn new(rms_mm: f64, rng: &mut FoveaRng) -> Self {
        let sigma_axis_mm = rms_mm.max(0.0) / std::f64::consts::SQRT_2;
        let offset_mm = [sigma_axis_mm * gaussian(rng), sigma_axis_mm * gaussian(rng)];
        SpotDrift {
            sigma_axis_mm,
            offset_mm,
            last_time_s: None,
        }
    }

    /// Advances the drift to `time_s` and returns the offset, mm. The first call only records
    /// the time; a time that does not advance leaves the offset unchanged.
    pub(crate) fn advance(&mut self, time_s: f64, rng: &mut FoveaRng) -> [f64; 2] {
        if let Some(last) = self.last_time_s {
            let dt = time_s - last;
            if dt > 0.0 {
                let decay = (-dt / DRIFT_TIME_CONSTANT_S).exp();
                let kick = self.sigma_axis_mm * (1.0 - decay * decay).sqrt();
                for o in &mut self.offset_mm {
                    *o = decay * *o + kick * gaussian(rng);
                }
            }
        }
        if self.last_time_s.is_none_or(|last| time_s > last) {
            self.last_time_s = Some(time_s);
        }
        self.offset_mm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn draws_stay_in_their_ranges() {
        let (l, o) = (LightingConfig::default(), OpticsConfig::default());
        let mut rng = FoveaRng::seed_from_u64(3);
        for _ in 0..200 {
            let k = draw_look(&l, &o, &mut rng);
            let d = k.light_spot_x_mm.hypot(k.light_spot_y_mm);
            assert!(d >= l.spot_offset_mm[0] - 1e-12 && d <= l.spot_offset_mm[1] + 1e-12);
            let within = |x: f64, r: [f64; 2]| x >= r[0] && x <= r[1];
            assert!(within(k.light_spot_radius_mm, l.spot_radius_mm));
            assert!(within(k.light_colour_temperature_k, l.colour_temperature_k));
            assert!(within(k.shadow_strength, l.shadow_strength));
            assert!(within(k.noise_sigma, o.noise_sigma));
            assert!(within(k.focus_height_mm, o.focus_height_mm));
        }
    }

    #[test]
    fn drift_has_the_configured_rms_and_is_slow() {
        let mut rng = FoveaRng::seed_from_u64(5);
        let (mut s2, mut step2, n) = (0.0, 0.0, 20_000);
        let mut d = SpotDrift::new(0.3, &mut rng);
        let mut prev = d.advance(0.0, &mut rng);
        for i in 1..=n {
            let o = d.advance(i as f64 * 0.1, &mut rng);
            s2 += o[0] * o[0] + o[1] * o[1];
            step2 += (o[0] - prev[0]).powi(2) + (o[1] - prev[1]).powi(2);
            prev = o;
        }
        let rms = (s2 / n as f64).sqrt();
        assert!((rms - 0.3).abs() < 0.03, "rms {rms}");
        // Frame-to-frame steps are a small part of the RMS: sqrt(2 (1 - e^-dt/tau)) ~ 0.26.
        let step = (step2 / n as f64).sqrt();
        assert!(step < 0.3 * 0.35 && step > 0.3 * 0.15, "step {step}");
        // Repeating a time does not move it.
        assert_eq!(d.advance(n as f64 * 0.1, &mut rng), prev);
    }
}
