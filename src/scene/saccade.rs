//! Saccades of the patient's eye: sudden rotations of the globe under local or peribulbar
//! anaesthesia, modelled as displacements of the eye centre in the retina plane (mm), on top of
//! the slow drift (`eye.motion_mm`). Both move the eye the same way in `episode::Simulation`:
//! the retina, the trocar and with it the instrument's set-point follow the eye centre, while
//! the microscope stays where its arm holds it, so the marker and the fundus jump across the
//! view together.
//!
//! Timing is Poisson at `eye.saccade_rate_hz` with a dead time of one saccade's duration (a
//! saccade starts only after the previous one ended). Each saccade moves the eye by an
//! amplitude drawn from `eye.saccade_amplitude_mm` along a uniform direction, flipped when it
//! points away from the rest position: fixations then stay within about one amplitude of it
//! (the mean squared offset settles where a jump's growth `a^2` balances its pull back
//! `4 a |p| / pi`), as a blocked eye does not walk away across the fundus. The profile is
//! minimum-jerk (as the instrument's quick moves), a fair stand-in for the bell-shaped
//! velocity of a saccade. Every draw comes from the episode's own `eye-saccades` stream, so
//! switching saccades on leaves every other draw of the scene as it was.

use super::motion::minimum_jerk;
use crate::pipeline::config::EyeConfig;
use crate::rng::{uniform, unit, FoveaRng};

/// One saccade: the eye offset moves from `from_mm` to `to_mm` (retina plane, mm) over
/// `duration_s` from time `t0_s` (s since the episode started).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Saccade {
    pub t0_s: f64,
    pub duration_s: f64,
    pub from_mm: [f64; 2],
    pub to_mm: [f64; 2],
}

impl Saccade {
    /// Time the saccade is over, s.
    pub(crate) fn end_s(&self) -> f64 {
        self.t0_s + self.duration_s
    }

    /// The eye offset at time `t_s`, mm: `from_mm` before the start, `to_mm` after the end.
    pub(crate) fn offset_at(&self, t_s: f64) -> [f64; 2] {
        let s = (t_s - self.t0_s) / self.duration_s;
        if s >= 1.0 {
            // Exactly where the next saccade starts from.
            return self.to_mm;
        }
        let s = minimum_jerk(s);
        [
            self.from_mm[0] + (self.to_mm[0] - self.from_mm[0]) * s,
            self.from_mm[1] + (self.to_mm[1] - self.from_mm[1]) * s,
        ]
    }
}

/// The saccade parameters of the eye, as configured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SaccadeParams {
    /// Mean rate, per second (> 0).
    pub rate_hz: f64,
    /// Range of a saccade's displacement, mm.
    pub amplitude_mm: [f64; 2],
    /// Duration of one saccade, s (> 0).
    pub duration_s: f64,
}

impl SaccadeParams {
    /// The eye's saccades, or `None` when they are off (`saccade_rate_hz` 0).
    pub(crate) fn of(eye: &EyeConfig) -> Option<SaccadeParams> {
        (eye.saccade_rate_hz > 0.0).then_some(SaccadeParams {
            rate_hz: eye.saccade_rate_hz,
            amplitude_mm: eye.saccade_amplitude_mm,
            duration_s: eye.saccade_duration_s,
        })
    }
}

/// The saccade after one that ended at `after_s` with the eye at `from_mm`: an exponential wait
/// at `p.rate_hz`, then a jump of a drawn amplitude along a uniform direction, flipped to point
/// towards the rest position (0, 0) when it pointed away. Pure in the RNG.
pub(crate) fn next_saccade(
    p: &SaccadeParams,
    after_s: f64,
    from_mm: [f64; 2],
    rng: &mut FoveaRng,
) -> Saccade {
    // 1 - unit is in (0, 1], so the logarithm is finite.
    let wait_s = -(1.0 - unit(rng)).ln() / p.rate_hz;
    let amplitude = uniform(rng, p.amplitude_mm);
    let angle = std::f64::consts::TAU * unit(rng);
    let mut dir = [angle.cos(), angle.sin()];
    if dir[0] * from_mm[0] + dir[1] * from_mm[1] > 0.0 {
        dir = [-dir[0], -dir[1]];
    }
    Saccade {
        t0_s: after_s + wait_s,
        duration_s: p.duration_s,
        from_mm,
        to_mm: [
            from_mm[0] + amplitude * dir[0],
            from_mm[1] + amplitude * dir[1],
        ],
    }
}

/// The eye's saccades through an episode, drawn one ahead as time goes on.
#[derive(Debug, Clone)]
pub(crate) struct EyeSaccades {
    params: SaccadeParams,
    rng: FoveaRng,
    /// The latest saccade drawn: under way, or still to come.
    current: Saccade,
}

impl EyeSaccades {
    /// Starts at rest (offset 0) at time 0, drawing from `rng` (the episode's `eye-saccades`
    /// stream).
    pub(crate) fn new(params: SaccadeParams, mut rng: FoveaRng) -> Self {
        let current = next_saccade(&params, 0.0, [0.0, 0.0], &mut rng);
        EyeSaccades {
            params,
            rng,
            current,
        }
    }

    /// The eye offset at `t_s`, mm (retina plane); `t_s` must not decrease between calls.
    pub(crate) fn offset_at(&mut self, t_s: f64) -> [f64; 2] {
        while t_s >= self.current.end_s() {
            let c = self.current;
            self.current = next_saccade(&self.params, c.end_s(), c.to_mm, &mut self.rng);
        }
        self.current.offset_at(t_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::episode_rng;

    fn params() -> SaccadeParams {
        SaccadeParams {
            rate_hz: 0.5,
            amplitude_mm: [0.2, 1.0],
            duration_s: 0.05,
        }
    }

    fn norm(p: [f64; 2]) -> f64 {
        (p[0] * p[0] + p[1] * p[1]).sqrt()
    }

    #[test]
    fn a_saccade_moves_between_its_ends_within_its_duration() {
        let s = Saccade {
            t0_s: 1.0,
            duration_s: 0.05,
            from_mm: [0.1, -0.2],
            to_mm: [0.7, 0.6],
        };
        assert_eq!(s.offset_at(0.5), s.from_mm);
        assert_eq!(s.offset_at(1.0), s.from_mm);
        assert_eq!(s.offset_at(1.05), s.to_mm);
        assert_eq!(s.offset_at(3.0), s.to_mm);
        let mid = s.offset_at(1.025);
        assert!((mid[0] - 0.4).abs() < 1e-12 && (mid[1] - 0.2).abs() < 1e-12);
    }

    #[test]
    fn saccades_are_off_at_rate_zero() {
        let eye = EyeConfig::default();
        assert_eq!(SaccadeParams::of(&eye), None);
        let on = EyeConfig {
            saccade_rate_hz: 0.5,
            ..eye
        };
        assert_eq!(SaccadeParams::of(&on), Some(params()));
    }

    #[test]
    fn draws_have_the_configured_amplitude_wait_and_pull_back() {
        let p = params();
        let mut rng = episode_rng(4, "eye-saccades", 0);
        let mut from = [0.0, 0.0];
        let mut after = 0.0;
        let mut waits = 0.0;
        let n = 4000;
        let mut farthest: f64 = 0.0;
        for _ in 0..n {
            let s = next_saccade(&p, after, from, &mut rng);
            assert!(s.t0_s >= after && s.from_mm == from);
            let jump = norm([s.to_mm[0] - from[0], s.to_mm[1] - from[1]]);
            assert!(
                (0.2 - 1e-12..=1.0 + 1e-12).contains(&jump),
                "jump {jump} mm"
            );
            let towards = (s.to_mm[0] - from[0]) * from[0] + (s.to_mm[1] - from[1]) * from[1];
            assert!(towards <= 1e-12, "a saccade never points away from rest");
            waits += s.t0_s - after;
            after = s.end_s();
            from = s.to_mm;
            farthest = farthest.max(norm(from));
        }
        let mean_wait = waits / n as f64;
        assert!(
            (mean_wait - 2.0).abs() < 0.15,
            "mean wait {mean_wait} s at 0.5 Hz"
        );
        // Bounded near the rest position: a free random walk of 4000 such jumps would reach
        // tens of mm.
        assert!(farthest < 2.5, "the eye walked {farthest} mm from rest");
    }

    #[test]
    fn the_eye_follows_its_saccades_in_time() {
        let mut eye = EyeSaccades::new(params(), episode_rng(1, "eye-saccades", 3));
        let first = eye.current;
        assert_eq!(eye.offset_at(0.0), [0.0, 0.0]);
        let during = eye.offset_at(first.t0_s + first.duration_s / 2.0);
        assert!(norm(during) > 0.0 && norm(during) < norm(first.to_mm));
        assert_eq!(eye.offset_at(first.end_s()), first.to_mm);
        // Long after: several saccades later, each continuing from where the last ended.
        let late = eye.offset_at(first.end_s() + 60.0);
        assert!(eye.current.t0_s > first.t0_s && eye.current.from_mm != first.to_mm);
        assert!(norm(late) < 2.5);
        // Same stream, same saccades.
        let mut again = EyeSaccades::new(params(), episode_rng(1, "eye-saccades", 3));
        assert_eq!(again.offset_at(first.end_s() + 60.0), late);
    }
}
