//! Recording episodes: the microscope driven by a behaviour policy (default: the oracle with a
//! share of random actions), every step written down as a transition.

use super::episode::Simulation;
use crate::dataset::{Split, StateRecord};
use crate::pipeline::config::{BehaviourPolicy, SimulateConfig};
use crate::rng::{episode_rng, unit};
use rand::Rng;

/// Rolls out episode `episode` (seeded from the pipeline `seed`) with the configured behaviour
/// policy and returns its rows: one per observation, the last with no action (see
/// `dataset::record` for the transition convention).
pub(crate) fn record_episode(
    cfg: &SimulateConfig,
    seed: u64,
    episode: u32,
    split: Split,
) -> Vec<StateRecord> {
    let mut sim = Simulation::new(cfg, seed, episode as u64);
    let mut rng = episode_rng(seed, "behaviour", episode as u64);
    let n = sim.actions().len();
    let mut rows = Vec::with_capacity(cfg.steps_per_episode as usize + 1);
    loop {
        let mut row = sim.state_record(episode, split);
        if sim.is_done() {
            rows.push(row);
            return rows;
        }
        let explore = unit(&mut rng) < cfg.behaviour.random_fraction;
        let random_action = (rng.next_u32() as usize) % n;
        let (action, random) = match cfg.behaviour.policy {
            BehaviourPolicy::Random => (random_action, true),
            BehaviourPolicy::Oracle if explore => (random_action, true),
            BehaviourPolicy::Oracle => (row.oracle_action as usize, false),
        };
        let out = sim.step(action);
        row.action = Some(action as u8);
        row.action_random = Some(random);
        row.reward = Some(out.reward);
        row.terminated = out.terminated;
        row.truncated = out.truncated;
        rows.push(row);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::config::*;

    fn cfg() -> SimulateConfig {
        SimulateConfig {
            behaviour: BehaviourConfig {
                policy: BehaviourPolicy::Oracle,
                random_fraction: 0.0,
            },
            ..SimulateConfig::with_defaults(1, 40)
        }
    }

    #[test]
    fn episode_starts_centred_and_rows_chain() {
        let rows = record_episode(&cfg(), 11, 0, Split::Train);
        let first = &rows[0];
        assert!(
            first.centring_error_mm < 0.05,
            "starts centred: {}",
            first.centring_error_mm
        );
        assert!(first.marker_visible);
        for (i, r) in rows.iter().enumerate() {
            assert_eq!(r.step as usize, i);
        }
        let last = rows.last().unwrap();
        assert!(last.action.is_none() && last.reward.is_none());
        let ends = rows.iter().filter(|r| r.terminated || r.truncated).count();
        assert_eq!(ends, 1, "exactly one row ends the episode");
        assert!(rows.iter().all(|r| !(r.terminated && r.truncated)));
    }

    #[test]
    fn oracle_keeps_the_marker_in_view_and_near_centre() {
        let mut c = cfg();
        c.steps_per_episode = 100;
        let rows = record_episode(&c, 5, 3, Split::Train);
        assert_eq!(rows.len(), 101, "the oracle should never lose the marker");
        let mean = rows.iter().map(|r| r.centring_error_mm).sum::<f64>() / rows.len() as f64;
        assert!(mean < 0.5, "mean centring error {mean} mm");
        // The reward is Eq. 8 measured on the next row.
        for w in rows.windows(2) {
            assert!((w[0].reward.unwrap() + w[1].centring_error_mm).abs() < 1e-12);
        }
    }

    #[test]
    fn same_seed_same_episode_different_seed_different() {
        let a = record_episode(&cfg(), 1, 2, Split::Val);
        let b = record_episode(&cfg(), 1, 2, Split::Val);
        let c = record_episode(&cfg(), 2, 2, Split::Val);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    /// Every scene condition at its off value, written out (the values a file may write to
    /// switch one off), with the parameters that only matter when it is on set away from their
    /// defaults: none of them may change a draw or a row.
    fn conditions_written_off(mut c: SimulateConfig) -> SimulateConfig {
        c.eye.saccade_rate_hz = 0.0;
        c.eye.saccade_amplitude_mm = [0.5, 0.9];
        c.eye.saccade_duration_s = 0.03;
        c.instrument.start_offset_fraction = None;
        c.microscope.latency_steps = 0;
        c
    }

    #[test]
    fn scene_conditions_left_off_leave_every_row_as_it_was() {
        let mut c = cfg();
        c.steps_per_episode = 60;
        c.behaviour.random_fraction = 0.3;
        c.instrument.quick_move_rate_hz = 0.5;
        for eye_motion_mm in [0.0, 0.4] {
            c.eye.motion_mm = eye_motion_mm;
            for episode in 0..3 {
                let nominal = record_episode(&c, 7, episode, Split::Train);
                let off =
                    record_episode(&conditions_written_off(c.clone()), 7, episode, Split::Train);
                assert_eq!(
                    nominal, off,
                    "episode {episode}, eye motion {eye_motion_mm} mm"
                );
            }
        }
    }

    #[test]
    fn saccades_jump_the_eye_and_the_marker_across_the_view() {
        let mut c = cfg();
        c.steps_per_episode = 100;
        let still = record_episode(&c, 3, 1, Split::Train);
        c.eye.saccade_rate_hz = 1.0;
        c.eye.saccade_amplitude_mm = [0.5, 1.0];
        let moving = record_episode(&c, 3, 1, Split::Train);
        assert!(still.iter().all(|r| r.eye_centre_mm == [0.0, 0.0, 0.0]));
        // Within one 100 ms control step the eye jumps by at least the smallest amplitude
        // (a saccade lasts 50 ms, so one always completes between two rows), several times.
        let jumps = moving
            .windows(2)
            .filter(|w| {
                let d = |i: usize| w[1].eye_centre_mm[i] - w[0].eye_centre_mm[i];
                (d(0).powi(2) + d(1).powi(2)).sqrt() > 0.3
            })
            .count();
        assert!(jumps >= 3, "{jumps} saccades in 10 s at 1 Hz");
        assert!(moving.iter().all(|r| r.eye_centre_mm[2] == 0.0));
        // The instrument rides in its trocar with the eye: the trocar moves with the eye
        // centre, so the marker's offset from the view changes with each jump.
        for (a, b) in still.iter().zip(&moving) {
            for i in 0..2 {
                let shift = b.trocar_mm[i] - a.trocar_mm[i];
                // rapier's f32 positions, at about 10 mm from the eye centre.
                assert!((shift - b.eye_centre_mm[i]).abs() < 1e-4);
            }
        }
        // The scene's own draws are untouched: the instrument's motion parameters agree.
        assert_eq!(still[0].params, moving[0].params);
    }

    #[test]
    fn episodes_can_start_with_the_marker_near_the_field_stop() {
        use crate::geometry::Pinhole;
        let mut c = cfg();
        c.steps_per_episode = 60;
        c.instrument.start_offset_fraction = Some([0.85, 0.85]);
        let k = Pinhole::from_fov(1024, c.microscope.field_of_view_deg.to_radians());
        let stop_px = k.field_stop_radius_px(c.microscope.field_stop_fraction);
        let mut directions = Vec::new();
        for episode in 0..4 {
            let rows = record_episode(&c, 2, episode, Split::Train);
            let first = crate::scene::episode::snapshot_from_record(&c, &rows[0]);
            let [u, v] = first.camera.project(&k, &first.marker_centre_mm).unwrap();
            let r = ((u - k.cx).powi(2) + (v - k.cy).powi(2)).sqrt();
            assert!(
                (r / stop_px - 0.85).abs() < 1e-3,
                "starts at {} of the stop",
                r / stop_px
            );
            assert!(rows[0].marker_visible && rows[0].centring_error_mm > 3.0);
            directions.push((v - k.cy).atan2(u - k.cx));
            assert!(rows[1].marker_visible, "one step later it is still in view");
            // And the oracle brings the marker back to the centre.
            let last = rows.last().unwrap();
            assert!(
                last.centring_error_mm < 1.0,
                "{} mm",
                last.centring_error_mm
            );
        }
        // Directions are drawn per episode.
        assert!(directions.windows(2).all(|w| (w[0] - w[1]).abs() > 1e-3));
        // The start does not touch the scene's own draws.
        c.instrument.start_offset_fraction = None;
        let centred = record_episode(&c, 2, 0, Split::Train);
        c.instrument.start_offset_fraction = Some([0.85, 0.85]);
        let off = record_episode(&c, 2, 0, Split::Train);
        assert_eq!(centred[0].params, off[0].params);
        assert_eq!(centred[0].marker_mm, off[0].marker_mm);
    }

    #[test]
    fn with_latency_rows_still_chain_and_labels_follow_the_frame() {
        let mut c = cfg();
        c.steps_per_episode = 100;
        c.microscope.latency_steps = 2;
        let rows = record_episode(&c, 5, 3, Split::Train);
        assert_eq!(
            rows.len(),
            101,
            "the oracle keeps the marker in view through 200 ms"
        );
        for w in rows.windows(2) {
            // The reward is Eq. 8 on the scene as it is after the step.
            assert!((w[0].reward.unwrap() + w[1].centring_error_mm).abs() < 1e-12);
        }
        // The recorded action is the one commanded at that frame (the oracle's label).
        assert!(rows[..100]
            .iter()
            .all(|r| r.action == Some(r.oracle_action)));
        // The first two commands are still pending after their steps: the view has not moved.
        let nominal = {
            let mut n = c.clone();
            n.microscope.latency_steps = 0;
            record_episode(&n, 5, 3, Split::Train)
        };
        assert_eq!(rows[1].fov_centre_mm, rows[0].fov_centre_mm);
        assert_ne!(nominal[1].fov_centre_mm, nominal[0].fov_centre_mm);
        let mean = |rows: &[StateRecord]| {
            rows.iter().map(|r| r.centring_error_mm).sum::<f64>() / rows.len() as f64
        };
        assert!(
            mean(&rows) > mean(&nominal),
            "a late oracle centres worse: {} vs {} mm",
            mean(&rows),
            mean(&nominal)
        );
    }

    #[test]
    fn an_idle_microscope_loses_a_wandering_marker() {
        // With the random policy and a fast wander the marker leaves the view: terminated.
        let mut c = cfg();
        c.steps_per_episode = 600;
        c.behaviour.policy = BehaviourPolicy::Random;
        c.instrument.wander_speed_mm_s = [3.0, 3.0];
        let rows = record_episode(&c, 9, 0, Split::Test);
        let end = rows.iter().find(|r| r.terminated || r.truncated).unwrap();
        assert!(end.terminated, "expected the marker to leave the view");
        assert!(!rows.last().unwrap().marker_visible);
    }
}
