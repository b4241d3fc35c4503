//! The instrument's random 3-D motion, as a surgeon's hand produces it: a smooth wander of the
//! marker (an Ornstein-Uhlenbeck velocity), physiological tremor (8-12 Hz, tens of micrometres)
//! and occasional quick repositioning moves (minimum-jerk, Poisson-timed). All in the eye's frame
//! (the eye centre at the origin), mm and s. The output is the set-point the instrument's
//! joint motors then track in the simulation.

use crate::geometry::Vec3;
use crate::pipeline::config::InstrumentConfig;
use crate::rng::{gaussian, uniform, unit, FoveaRng};

/// Per-episode draws that shape the motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MotionParams {
    pub wander_speed_mm_s: f64,
    pub tremor_hz: f64,
    pub tremor_amplitude_mm: f64,
    /// Unit direction of the tremor oscillation.
    pub tremor_direction: [f64; 3],
    pub tremor_phase_rad: f64,
}

impl MotionParams {
    pub(crate) fn draw(cfg: &InstrumentConfig, rng: &mut FoveaRng) -> Self {
        let dir = Vec3::new(gaussian(rng), gaussian(rng), 0.5 * gaussian(rng));
        let dir = if dir.norm() > 1e-9 {
            dir.normalize()
        } else {
            Vec3::x()
        };
        MotionParams {
            wander_speed_mm_s: uniform(rng, cfg.wander_speed_mm_s),
            tremor_hz: uniform(rng, cfg.tremor_hz),
            tremor_amplitude_mm: uniform(rng, cfg.tremor_amplitude_mm),
            tremor_direction: [dir.x, dir.y, dir.z],
            tremor_phase_rad: std::f64::consts::TAU * unit(rng),
        }
    }
}

/// A quick move in progress: from `start` to `end` over `duration_s`, begun at `t0_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct QuickMove {
    start: Vec3,
    end: Vec3,
    t0_s: f64,
    duration_s: f64,
}

/// Minimum-jerk profile: 0 at s=0, 1 at s=1, zero velocity and acceleration at both ends.
pub(crate) fn minimum_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// The motion generator's state. `base` is the marker's smooth position relative to the eye
/// centre: (x, y) in the retina plane and z as height above the retina plane.
#[derive(Debug, Clone)]
pub(crate) struct InstrumentMotion {
    cfg: InstrumentConfig,
    pub params: MotionParams,
    base: Vec3,
    velocity: Vec3,
    quick: Option<QuickMove>,
    /// Time of the last completed quick move's start, s (for re-centring statistics).
    pub last_quick_move_s: Option<f64>,
}

impl InstrumentMotion {
    /// Starts with the marker at `(0, 0)` above the pole (the centre of the view) at a height
    /// drawn from the configured range.
    pub(crate) fn new(cfg: &InstrumentConfig, rng: &mut FoveaRng) -> Self {
        let params = MotionParams::draw(cfg, rng);
        let h = uniform(rng, cfg.marker_height_mm);
        InstrumentMotion {
            cfg: cfg.clone(),
            params,
            base: Vec3::new(0.0, 0.0, h),
            velocity: Vec3::zeros(),
            quick: None,
            last_quick_move_s: None,
        }
    }

    /// Advances by `dt_s` to time `t_s` (the time at the end of the step).
    pub(crate) fn advance(&mut self, t_s: f64, dt_s: f64, rng: &mut FoveaRng) {
        let c = &self.cfg;
        let tau = c.wander_time_constant_s.max(1e-6);
        // Per-axis RMS speed so that the 3-D RMS speed is the drawn one; height moves less.
        let sigma = self.params.wander_speed_mm_s / 3f64.sqrt();
        let kick = sigma * (2.0 * dt_s / tau).sqrt();
        let decay = (-dt_s / tau).exp();
        self.velocity = Vec3::new(
            self.velocity.x * decay + kick * gaussian(rng),
            self.velocity.y * decay + kick * gaussian(rng),
            self.velocity.z * decay + 0.3 * kick * gaussian(rng),
        );
        if let Some(q) = self.quick {
            let s = (t_s - q.t0_s) / q.duration_s;
            self.base = q.start + (q.end - q.start) * minimum_jerk(s);
            if s >= 1.0 {
                self.quick = None;
            }
        } else {
            self.base += self.velocity * dt_s;
            // Poisson-timed quick moves.
            if unit(rng) < c.quick_move_rate_hz * dt_s {
                let angle = std::f64::consts::TAU * unit(rng);
                let dist = uniform(rng, c.quick_move_distance_mm);
                let end = Vec3::new(
                    self.base.x + dist * angle.cos(),
                    self.base.y + dist * angle.sin(),
                    self.base.z,
                );
                self.quick = Some(QuickMove {
                    start: self.base,
                    end: self.clamp_to_workspace(end),
                    t0_s: t_s,
                    duration_s: c.quick_move_duration_s.max(dt_s),
                });
                self.last_quick_move_s = Some(t_s);
            }
        }
        // Keep the wander inside the workspace: clamp and reflect the velocity at the walls.
        let r = (self.base.x.powi(2) + self.base.y.powi(2)).sqrt();
        if r > c.workspace_radius_mm {
            let n = Vec3::new(self.base.x / r, self.base.y / r, 0.0);
            let outward = self.velocity.dot(&n);
            if outward > 0.0 {
                self.velocity -= 2.0 * outward * n;
            }
        }
        let [lo, hi] = c.marker_height_mm;
        if (self.base.z < lo && self.velocity.z < 0.0)
            || (self.base.z > hi && self.velocity.z > 0.0)
        {
            self.velocity.z = -self.velocity.z;
        }
        self.base = self.clamp_to_workspace(self.base);
    }

    fn clamp_to_workspace(&self, p: Vec3) -> Vec3 {
        let c = &self.cfg;
        let r = (p.x.powi(2) + p.y.powi(2)).sqrt();
        let s = if r > c.workspace_radius_mm {
            c.workspace_radius_mm / r
        } else {
            1.0
        };
        Vec3::new(
            p.x * s,
            p.y * s,
            p.z.clamp(c.marker_height_mm[0], c.marker_height_mm[1]),
        )
    }

    /// The tremor displacement at time `t_s`, mm.
    pub(crate) fn tremor(&self, t_s: f64) -> Vec3 {
        let p = &self.params;
        let s = (std::f64::consts::TAU * p.tremor_hz * t_s + p.tremor_phase_rad).sin();
        Vec3::from(p.tremor_direction) * (p.tremor_amplitude_mm * s)
    }

    /// The marker's set-point relative to the eye centre at time `t_s`: wander, quick moves and
    /// tremor; (x, y) in the retina plane, z as height above the retina plane.
    pub(crate) fn marker_setpoint(&self, t_s: f64) -> Vec3 {
        self.base + self.tremor(t_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::episode_rng;

    #[test]
    fn minimum_jerk_is_smooth_and_monotone() {
        assert_eq!(minimum_jerk(0.0), 0.0);
        assert_eq!(minimum_jerk(1.0), 1.0);
        assert!((minimum_jerk(0.5) - 0.5).abs() < 1e-12);
        let mut prev = 0.0;
        for i in 1..=100 {
            let v = minimum_jerk(i as f64 / 100.0);
            assert!(v >= prev);
            prev = v;
        }
    }

    #[test]
    fn wander_stays_in_the_workspace_and_moves() {
        let cfg = InstrumentConfig {
            quick_move_rate_hz: 0.5,
            ..Default::default()
        };
        let mut rng = episode_rng(3, "scene", 0);
        let mut m = InstrumentMotion::new(&cfg, &mut rng);
        let start = m.marker_setpoint(0.0);
        let dt = 0.0125;
        let mut moved: f64 = 0.0;
        for i in 1..=4000 {
            m.advance(i as f64 * dt, dt, &mut rng);
            let p = m.base;
            assert!((p.x.powi(2) + p.y.powi(2)).sqrt() <= cfg.workspace_radius_mm + 1e-9);
            assert!(p.z >= cfg.marker_height_mm[0] - 1e-9 && p.z <= cfg.marker_height_mm[1] + 1e-9);
            moved = moved.max((m.marker_setpoint(i as f64 * dt) - start).norm());
        }
        assert!(
            moved > 0.5,
            "the instrument should wander, moved {moved} mm"
        );
    }

    #[test]
    fn a_fast_wander_moves_at_its_drawn_speed() {
        // Faster instrument motion (issue 23's 2-4 mm/s) is this wander at a higher speed. The
        // per-axis RMS velocity is speed / sqrt(3) in x and y, so the RMS speed in the retina
        // plane is sqrt(2/3) of the drawn speed; reflections at the workspace's wall keep it.
        let cfg = InstrumentConfig {
            wander_speed_mm_s: [2.0, 4.0],
            quick_move_rate_hz: 0.0,
            ..Default::default()
        };
        let dt = 0.0125;
        let (mut sum_sq, mut expected_sq, mut n) = (0.0, 0.0, 0.0);
        for episode in 0..8 {
            let mut rng = episode_rng(8, "scene", episode);
            let mut m = InstrumentMotion::new(&cfg, &mut rng);
            let speed = m.params.wander_speed_mm_s;
            assert!((2.0..=4.0).contains(&speed));
            for i in 1..=4000 {
                m.advance(i as f64 * dt, dt, &mut rng);
                if i > 400 {
                    sum_sq += m.velocity.x.powi(2) + m.velocity.y.powi(2);
                    expected_sq += 2.0 / 3.0 * speed * speed;
                    n += 1.0;
                }
            }
        }
        let ratio = (sum_sq / expected_sq).sqrt();
        assert!(
            (ratio - 1.0).abs() < 0.1,
            "RMS planar speed {ratio} of the expected"
        );
        let rms = (sum_sq / n).sqrt();
        assert!((1.6..=3.3).contains(&rms), "RMS planar speed {rms} mm/s");
    }

    #[test]
    fn tremor_has_the_drawn_amplitude() {
        let cfg = InstrumentConfig::default();
        let mut rng = episode_rng(5, "scene", 2);
        let m = InstrumentMotion::new(&cfg, &mut rng);
        let peak = (0..2000)
            .map(|i| m.tremor(i as f64 * 1e-3).norm())
            .fold(0.0, f64::max);
        assert!((peak - m.params.tremor_amplitude_mm).abs() < 0.02 * m.params.tremor_amplitude_mm);
        assert!((0.01..=0.04).contains(&peak));
    }
}
