//! Tests of tabular Q-learning.

mod agreement;

use super::train::{DiscreteEnv, DiscreteStep};
use super::*;
use crate::agent::explore::greedy;
use crate::agent::explore::EpsilonSchedule;
use crate::agent::log::EpisodeRow;
use crate::dataset::{PixelLabels, Split, StateRecord};
use crate::pipeline::config::*;
use agreement::{clearly_off_centre, oracle_agreement};

/// Bins spanning the circular field stop (radius `field_stop_fraction * resolution / 2` px),
/// the whole region where the marker can be seen.
fn covering_field_stop(
    bins_per_axis: u32,
    resolution: u32,
    field_stop_fraction: f64,
) -> Result<StateBins, TabularError> {
    StateBins::new(bins_per_axis, field_stop_fraction * resolution as f64 / 2.0)
}

/// The offset at the centre of grid state `state`'s bin, px; `None` for "lost" or out of range.
fn bin_centre(b: &StateBins, state: usize) -> Option<[f64; 2]> {
    let n = b.bins_per_axis as usize;
    if state >= n * n {
        return None;
    }
    let w = 2.0 * b.range_px / n as f64;
    let centre = |i: usize| -b.range_px + (i as f64 + 0.5) * w;
    Some([centre(state % n), centre(state / n)])
}

#[test]
fn bins_map_offsets_to_states() {
    let b = StateBins::new(3, 6.0).unwrap();
    assert_eq!(b.n_states(), 10);
    assert_eq!(b.lost_state(), 9);
    assert_eq!(b.state_of_offset(0.0, 0.0), 4, "centre bin");
    assert_eq!(b.state_of_offset(-5.0, -5.0), 0);
    assert_eq!(b.state_of_offset(5.0, -5.0), 2);
    assert_eq!(b.state_of_offset(-5.0, 5.0), 6);
    assert_eq!(b.state_of_offset(2.1, 0.0), 5);
    assert_eq!(b.state_of_offset(1.9, 0.0), 4);
    // Beyond the range: edge bins; undefined: lost.
    assert_eq!(b.state_of_offset(100.0, 0.0), 5);
    assert_eq!(b.state_of_offset(0.0, -100.0), 1);
    assert_eq!(b.state_of_offset(f64::NAN, 0.0), 9);
    let px = PixelLabels {
        marker_u_px: 16.0 + 4.0,
        marker_v_px: 16.0,
        ..PixelLabels::default()
    };
    assert_eq!(b.state(&px, true, 32), 5);
    assert_eq!(b.state(&px, false, 32), 9);
    assert_eq!(bin_centre(&b, 5), Some([4.0, 0.0]));
    assert_eq!(bin_centre(&b, 0), Some([-4.0, -4.0]));
    assert_eq!(bin_centre(&b, 9), None);
    for s in 0..9 {
        let [u, v] = bin_centre(&b, s).unwrap();
        assert_eq!(b.state_of_offset(u, v), s);
    }
    let f = covering_field_stop(5, 64, 0.95).unwrap();
    assert!((f.range_px - 30.4).abs() < 1e-12);
    assert!(StateBins::new(0, 1.0).is_err());
    assert!(StateBins::new(3, 0.0).is_err());
    assert!(StateBins::new(3, f64::NAN).is_err());
}

#[test]
fn update_bootstraps_on_truncation_but_not_termination() {
    let mut q = TabularQ::new(3, 2, 0.5, 0.9).unwrap();
    q.q[2 * 2 + 1] = 10.0; // Q(2, 1) = 10, so max Q(2, .) = 10
    let td = q.update(0, 0, -1.0, 2, false);
    assert!((td - (-1.0 + 9.0)).abs() < 1e-12);
    assert!((q.q_values(0)[0] - 4.0).abs() < 1e-12);
    let td = q.update(1, 1, -1.0, 2, true);
    assert!((td + 1.0).abs() < 1e-12);
    assert!((q.q_values(1)[1] + 0.5).abs() < 1e-12);
    assert_eq!(greedy(q.q_values(2)), 1);
    assert_eq!(greedy(q.q_values(1)), 0);
    assert_eq!(q.max_q(2), 10.0);
    assert!(TabularQ::new(0, 2, 0.5, 0.9).is_err());
    assert!(TabularQ::new(2, 2, 0.0, 0.9).is_err());
    assert!(TabularQ::new(2, 2, 0.5, 1.1).is_err());
    // The rules' bound: gamma 1 would sum an endless episode without discount.
    assert!(TabularQ::new(2, 2, 0.5, 1.0).is_err());
}

/// A chain 0..N-1: action 1 moves right, action 0 left (wall at 0). Entering N-1 pays 1 and
/// terminates; everything else pays 0. Episodes start at `episode % (N - 1)` and are
/// truncated after `limit` steps, too few to reach the goal from the far end, so a learner
/// that treated truncation as termination would undervalue the far states.
struct Chain {
    n: usize,
    limit: u32,
    s: usize,
    t: u32,
}

impl DiscreteEnv for Chain {
    fn n_states(&self) -> usize {
        self.n
    }
    fn n_actions(&self) -> usize {
        2
    }
    fn reset(&mut self, episode: u32) -> usize {
        self.s = episode as usize % (self.n - 1);
        self.t = 0;
        self.s
    }
    fn step(&mut self, action: usize) -> DiscreteStep {
        self.s = if action == 1 {
            self.s + 1
        } else {
            self.s.saturating_sub(1)
        };
        self.t += 1;
        let goal = self.s == self.n - 1;
        DiscreteStep {
            state: self.s,
            reward: if goal { 1.0 } else { 0.0 },
            terminated: goal,
            truncated: !goal && self.t >= self.limit,
        }
    }
}

#[test]
fn chain_converges_to_the_known_optimum() {
    let (n, gamma) = (6usize, 0.9f64);
    let mut env = Chain {
        n,
        limit: 3,
        s: 0,
        t: 0,
    };
    let mut q = TabularQ::new(n, 2, 0.5, gamma).unwrap();
    let cfg = TabularTrainConfig {
        episodes: 3000,
        first_episode: 0,
        schedule: EpsilonSchedule::Constant { epsilon: 1.0 },
        seed: 4,
        max_steps_per_episode: 100,
    };
    let logs = train(&mut env, &mut q, &cfg);
    assert_eq!(logs.len(), 3000);
    assert!(logs.iter().all(|l| l.length <= 3 && l.epsilon == 1.0));
    assert!(logs.iter().any(|l| l.truncated) && logs.iter().any(|l| l.terminated));
    // Q*(s, right) = gamma^(N-2-s); Q*(s, left) = gamma * V*(max(s-1, 0)).
    let v = |s: usize| gamma.powi((n - 2 - s) as i32);
    for s in 0..n - 1 {
        let right = v(s);
        let left = gamma * v(s.saturating_sub(1));
        let got = q.q_values(s);
        assert!(
            (got[1] - right).abs() < 1e-3,
            "Q({s}, right) {got:?} vs {right}"
        );
        assert!(
            (got[0] - left).abs() < 1e-3,
            "Q({s}, left) {got:?} vs {left}"
        );
        assert_eq!(greedy(q.q_values(s)), 1);
    }
    // The terminal state is never updated.
    assert_eq!(q.q_values(n - 1), &[0.0, 0.0]);
    // Deterministic given the seed.
    let mut env2 = Chain {
        n,
        limit: 3,
        s: 0,
        t: 0,
    };
    let mut q2 = TabularQ::new(n, 2, 0.5, gamma).unwrap();
    assert_eq!(train(&mut env2, &mut q2, &cfg), logs);
    // A table of the wrong shape is a caller bug: training refuses it.
    let mut wrong = TabularQ::new(n + 1, 2, 0.5, gamma).unwrap();
    let refused = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train(&mut env2, &mut wrong, &cfg)
    }));
    assert!(refused.is_err());
    assert_eq!(q2, q);
}

#[test]
fn table_round_trips_through_json() {
    let dir = std::env::temp_dir().join(format!("fovea-agent-tabular-{}", std::process::id()));
    let path = dir.join("q.json");
    let bins = StateBins::new(2, 3.0).unwrap();
    let mut q = TabularQ::new(bins.n_states(), 4, 0.1, 0.95).unwrap();
    for (i, x) in q.q.iter_mut().enumerate() {
        *x = -(i as f64) / 7.0 + 1e-17;
    }
    q.save_json(&path, Some(&bins)).unwrap();
    let (back, back_bins) = TabularQ::load_json(&path).unwrap();
    assert_eq!(back, q);
    assert_eq!(back_bins, Some(bins));
    // Shape mismatches are caught.
    let other = TabularQ::new(4, 4, 0.1, 0.95).unwrap();
    other.save_json(&path, None).unwrap();
    assert_eq!(TabularQ::load_json(&path).unwrap().1, None);
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("\"n_states\": 4", "\"n_states\": 5")).unwrap();
    assert!(matches!(
        TabularQ::load_json(&path),
        Err(TabularError::Contents { .. })
    ));
    std::fs::write(&path, "{").unwrap();
    assert!(matches!(
        TabularQ::load_json(&path),
        Err(TabularError::Json { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

fn scene(steps: u32, resolution: u32) -> (SimulateConfig, RenderConfig) {
    let sim = SimulateConfig::with_defaults(1, steps);
    let render = RenderConfig {
        row_group_rows: 64,
        ..RenderConfig::with_defaults(vec!["simulate".into()], resolution)
    };
    (sim, render)
}

#[test]
fn scene_states_start_where_the_environment_does() {
    let (sim, render) = scene(5, 16);
    let bins = covering_field_stop(5, 16, sim.microscope.field_stop_fraction).unwrap();
    let mut env = SceneStates::new(&sim, &render, 3, bins, Split::Train);
    assert_eq!((env.n_states(), env.n_actions()), (26, 4));
    let s0 = env.reset(2);
    // The scene starts with the marker centred (paper 3.4): the centre bin.
    assert_eq!(s0, 12);
    let rec = env.current.as_ref().unwrap().clone();
    assert_eq!((rec.episode, rec.step), (2, 0));
    // A run that moves the view away loses the centre bin.
    let mut last = s0;
    for _ in 0..5 {
        let out = env.step(0);
        last = out.state;
        if out.terminated || out.truncated {
            break;
        }
    }
    assert_ne!(last, 12, "five +x moves of 0.3 mm leave the centre bin");
}

/// 100 episodes of 30 steps (~3000 updates of a 26 x 4 table). Over 16 pipeline seeds this
/// configuration scored 0.74-0.95 (mean 0.84) against an always-`+x` table's 0.25-0.50.
/// gamma is kept at 0.5: with Eq. 8's negative rewards, a far-sighted agent is drawn
/// towards rarely visited, still-optimistic outer states and towards termination, which ends
/// the negative rewards (at gamma 0.9 the same run scored below chance).
#[test]
fn learns_to_centre_the_real_scene() {
    let (sim, render) = scene(30, 8);
    let bins = covering_field_stop(5, 8, sim.microscope.field_stop_fraction).unwrap();
    let mut env = SceneStates::new(&sim, &render, 21, bins, Split::Train);
    let mut q = TabularQ::new(bins.n_states(), env.n_actions(), 0.1, 0.5).unwrap();
    let cfg = TabularTrainConfig {
        episodes: 100,
        first_episode: 0,
        schedule: EpsilonSchedule::ExponentialPerEpisode {
            initial_eps: 1.0,
            final_eps: 0.2,
            decay: 0.97,
        },
        seed: 5,
        max_steps_per_episode: 1000,
    };
    let logs = train(&mut env, &mut q, &cfg);
    assert_eq!(logs.len(), 100);
    assert!(logs.iter().all(|l| l.length >= 1 && l.length <= 30));
    assert!((logs[99].epsilon - 0.2).abs() < 1e-12);
    // Learning centres the marker: later (mostly greedy) episodes lose less per step than
    // the first (random) ones.
    let per_step = |ls: &[EpisodeRow]| {
        ls.iter().map(|l| l.reward_sum).sum::<f64>()
            / ls.iter().map(|l| l.length as f64).sum::<f64>()
    };
    let (early, late) = (per_step(&logs[..20]), per_step(&logs[80..]));
    assert!(late > early, "mean reward per step {early} -> {late}");
    // Held-out episodes under random behaviour (to visit off-centre states), judged where
    // the oracle's action is unambiguous.
    let judge = |r: &StateRecord| clearly_off_centre(r, 1.0, 2.0);
    let trained = oracle_agreement(&mut env, &q, 1000..1020, 1.0, judge, 8);
    let zero = TabularQ::new(bins.n_states(), 4, 0.1, 0.5).unwrap();
    let base = oracle_agreement(&mut env, &zero, 1000..1020, 1.0, judge, 8);
    assert!(trained.states >= 100, "{trained:?}");
    assert_eq!(trained.states, base.states, "same seeded visits");
    assert!(trained.accuracy() > 0.6, "{trained:?}");
    assert!(
        trained.accuracy() > base.accuracy() + 0.2,
        "{trained:?} vs {base:?}"
    );
}
