//! Exploration: the epsilon-greedy rule of Eq. 9 and the schedules that lower epsilon "over
//! time as the agent learns".
//!
//! Two schedules are offered because the paper names none: Stable-Baselines3's linear decay
//! (from `initial_eps` to `final_eps` over the first `fraction` of the run's environment steps,
//! then constant; SB3's DQN defaults are 1.0, 0.05 and 0.1), and the per-episode exponential
//! decay common in tabular Q-learning write-ups (`epsilon = max(final, initial * decay^episode)`).
//!
//! [`choose`] always draws one uniform number to decide explore-or-exploit and a second only when
//! it explores, so a run's random stream depends on epsilon only through those draws: the same
//! seed and schedule replay the same actions exactly.

use crate::rng::unit;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

/// Why a schedule's parameters are unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum ExploreError {
    #[error("{name} = {value} must lie in [0, 1]")]
    NotAProbability { name: &'static str, value: f64 },
    #[error("fraction = {0} must lie in (0, 1]")]
    Fraction(f64),
    #[error("total_steps must be at least 1")]
    NoSteps,
    #[error("decay = {0} must lie in (0, 1]")]
    Decay(f64),
}

/// How epsilon falls during training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub(crate) enum EpsilonSchedule {
    /// The same epsilon throughout (e.g. 0 for greedy evaluation).
    Constant { epsilon: f64 },
    /// Stable-Baselines3's `get_linear_fn`: `initial_eps` at step 0, falling linearly to
    /// `final_eps` at step `fraction * total_steps`, then `final_eps` for the rest of the run.
    Linear {
        initial_eps: f64,
        final_eps: f64,
        fraction: f64,
        /// Environment steps of the whole run.
        total_steps: u64,
    },
    /// `max(final_eps, initial_eps * decay^episode)`, episode counted from 0.
    ExponentialPerEpisode {
        initial_eps: f64,
        final_eps: f64,
        decay: f64,
    },
}

fn probability(name: &'static str, value: f64) -> Result<(), ExploreError> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(ExploreError::NotAProbability { name, value })
    }
}

impl EpsilonSchedule {
    /// A train stage's schedule (Eq. 9, linear over its total step budget), for either agent,
    /// checked ([`EpsilonSchedule::validate`]): a caller that skipped the pipeline's rules
    /// meets the same bounds.
    pub(crate) fn of_stage(
        cfg: &crate::pipeline::config::TrainConfig,
        sim: &crate::pipeline::config::SimulateConfig,
    ) -> Result<Self, ExploreError> {
        let schedule = EpsilonSchedule::Linear {
            initial_eps: cfg.exploration.initial,
            final_eps: cfg.exploration.final_,
            fraction: cfg.exploration.fraction,
            total_steps: cfg.episodes as u64 * sim.steps_per_episode as u64,
        };
        schedule.validate()?;
        Ok(schedule)
    }

    /// Checks the parameters (NaN fails every range check).
    pub(crate) fn validate(&self) -> Result<(), ExploreError> {
        match *self {
            EpsilonSchedule::Constant { epsilon } => probability("epsilon", epsilon),
            EpsilonSchedule::Linear {
                initial_eps,
                final_eps,
                fraction,
                total_steps,
            } => {
                probability("initial_eps", initial_eps)?;
                probability("final_eps", final_eps)?;
                if !(fraction > 0.0 && fraction <= 1.0) {
                    return Err(ExploreError::Fraction(fraction));
                }
                if total_steps == 0 {
                    return Err(ExploreError::NoSteps);
                }
                Ok(())
            }
            EpsilonSchedule::ExponentialPerEpisode {
                initial_eps,
                final_eps,
                decay,
            } => {
                probability("initial_eps", initial_eps)?;
                probability("final_eps", final_eps)?;
                if !(decay > 0.0 && decay <= 1.0) {
                    return Err(ExploreError::Decay(decay));
                }
                Ok(())
            }
        }
    }

    /// Epsilon at global environment step `step` (0-based, counted over the whole run) during
    /// episode `episode` (0-based, counted over the run). The linear schedule reads only `step`,
    /// the exponential one only `episode`.
    pub(crate) fn epsilon(&self, step: u64, episode: u32) -> f64 {
        match *self {
            EpsilonSchedule::Constant { epsilon } => epsilon,
            EpsilonSchedule::Linear {
                initial_eps,
                final_eps,
                fraction,
                total_steps,
            } => {
                let progress = step as f64 / total_steps.max(1) as f64;
                if progress > fraction {
                    final_eps
                } else {
                    initial_eps + progress * (final_eps - initial_eps) / fraction
                }
            }
            EpsilonSchedule::ExponentialPerEpisode {
                initial_eps,
                final_eps,
                decay,
            } => (initial_eps * decay.powf(episode as f64)).max(final_eps),
        }
    }
}

/// The greedy action: the index of the largest Q-value, ties to the lowest index (the same rule
/// as the oracle's). NaN values are never chosen unless every value is NaN (then 0). Panics on
/// an empty slice: the action count is fixed when the agent is built, so that is a bug.
pub(crate) fn greedy<T: Copy + Into<f64>>(q_values: &[T]) -> usize {
    assert!(!q_values.is_empty(), "greedy() over no actions");
    let mut best = 0;
    let mut best_q = f64::NEG_INFINITY;
    let mut seen = false;
    for (i, &q) in q_values.iter().enumerate() {
        let q: f64 = q.into();
        if q.is_nan() {
            continue;
        }
        if !seen || q > best_q {
            best = i;
            best_q = q;
            seen = true;
        }
    }
    best
}

/// Eq. 9: with probability `epsilon` a uniformly random action (all actions, the greedy one
/// included, as in SB3), otherwise [`greedy`]. Returns the action and whether it was the random
/// draw (the datasets' `action_random`). Panics on an empty slice, like [`greedy`].
pub(crate) fn choose<T: Copy + Into<f64>>(
    q_values: &[T],
    epsilon: f64,
    rng: &mut impl Rng,
) -> (usize, bool) {
    assert!(!q_values.is_empty(), "choose() over no actions");
    if unit(rng) < epsilon {
        (rng.random_range(0..q_values.len() as u64) as usize, true)
    } else {
        (greedy(q_values), false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::episode_rng;

    /// Stable-Baselines3's DQN defaults (1.0 to 0.05 over the first 10% of `total_steps`).
    fn sb3_default(total_steps: u64) -> EpsilonSchedule {
        EpsilonSchedule::Linear {
            initial_eps: 1.0,
            final_eps: 0.05,
            fraction: 0.1,
            total_steps,
        }
    }

    #[test]
    fn linear_schedule_matches_sb3() {
        let s = EpsilonSchedule::Linear {
            initial_eps: 1.0,
            final_eps: 0.1,
            fraction: 0.5,
            total_steps: 1000,
        };
        s.validate().unwrap();
        assert_eq!(s.epsilon(0, 0), 1.0);
        // Half-way through the decay window (step 250 of 500): 1.0 + 0.25 * (0.1 - 1.0) / 0.5.
        assert!((s.epsilon(250, 7) - 0.55).abs() < 1e-12);
        assert!((s.epsilon(500, 0) - 0.1).abs() < 1e-12);
        assert_eq!(s.epsilon(501, 0), 0.1);
        assert_eq!(s.epsilon(5000, 0), 0.1);
        // Monotone non-increasing.
        let e: Vec<f64> = (0..1000).map(|t| s.epsilon(t, 0)).collect();
        assert!(e.windows(2).all(|w| w[1] <= w[0] + 1e-15));
        let d = sb3_default(10_000);
        assert!((d.epsilon(500, 0) - (1.0 - 0.5 * 0.95)).abs() < 1e-12);
        assert_eq!(d.epsilon(1001, 0), 0.05);
    }

    #[test]
    fn exponential_schedule_decays_per_episode_to_its_floor() {
        let s = EpsilonSchedule::ExponentialPerEpisode {
            initial_eps: 0.8,
            final_eps: 0.1,
            decay: 0.5,
        };
        s.validate().unwrap();
        assert_eq!(s.epsilon(999, 0), 0.8);
        assert_eq!(s.epsilon(0, 1), 0.4);
        assert_eq!(s.epsilon(0, 2), 0.2);
        assert_eq!(s.epsilon(0, 3), 0.1);
        assert_eq!(s.epsilon(0, 40), 0.1);
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let bad = [
            EpsilonSchedule::Constant { epsilon: 1.5 },
            EpsilonSchedule::Constant { epsilon: f64::NAN },
            EpsilonSchedule::Linear {
                initial_eps: 1.0,
                final_eps: 0.05,
                fraction: 0.0,
                total_steps: 10,
            },
            EpsilonSchedule::Linear {
                initial_eps: 1.0,
                final_eps: 0.05,
                fraction: 0.1,
                total_steps: 0,
            },
            EpsilonSchedule::ExponentialPerEpisode {
                initial_eps: 1.0,
                final_eps: -0.1,
                decay: 0.9,
            },
            EpsilonSchedule::ExponentialPerEpisode {
                initial_eps: 1.0,
                final_eps: 0.1,
                decay: 1.1,
            },
        ];
        for s in bad {
            assert!(s.validate().is_err(), "{s:?}");
        }
    }

    #[test]
    fn schedules_round_trip_through_yaml() {
        let s: EpsilonSchedule = serde_yaml::from_str(
            "kind: linear\ninitial_eps: 1.0\nfinal_eps: 0.05\nfraction: 0.1\ntotal_steps: 100\n",
        )
        .unwrap();
        assert_eq!(s, sb3_default(100));
        let back: EpsilonSchedule =
            serde_yaml::from_str(&serde_yaml::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
        assert!(serde_yaml::from_str::<EpsilonSchedule>("kind: constant\neps: 0.1\n").is_err());
    }

    #[test]
    fn greedy_breaks_ties_by_lowest_index_and_skips_nan() {
        assert_eq!(greedy(&[1.0f32, 3.0, 3.0, 2.0]), 1);
        assert_eq!(greedy(&[-2.0f64, -1.0, -1.0]), 1);
        assert_eq!(greedy(&[0.0f64; 4]), 0);
        assert_eq!(greedy(&[f64::NAN, -5.0, -7.0]), 1);
        assert_eq!(greedy(&[f32::NAN, f32::NAN]), 0);
        assert_eq!(greedy(&[f64::NEG_INFINITY, -1e300]), 1);
    }

    #[test]
    fn choose_explores_at_rate_epsilon_uniformly() {
        let q = [0.0f64, 10.0, 0.0, 0.0];
        let mut rng = episode_rng(3, "explore-test", 0);
        let n = 20_000;
        let mut explored = 0;
        let mut counts = [0usize; 4];
        for _ in 0..n {
            let (a, e) = choose(&q, 0.3, &mut rng);
            if e {
                explored += 1;
                counts[a] += 1;
            } else {
                assert_eq!(a, 1, "exploitation is greedy");
            }
        }
        let rate = explored as f64 / n as f64;
        assert!((rate - 0.3).abs() < 0.015, "explore rate {rate}");
        for c in counts {
            let share = c as f64 / explored as f64;
            assert!((share - 0.25).abs() < 0.03, "random action share {share}");
        }
        // Epsilon 0 never explores, epsilon 1 always does.
        assert!((0..200).all(|_| choose(&q, 0.0, &mut rng) == (1, false)));
        assert!((0..200).all(|_| choose(&q, 1.0, &mut rng).1));
    }

    #[test]
    fn choose_is_deterministic_given_the_seed() {
        let q = [0.5f32, 0.1, 0.2];
        let run = || {
            let mut rng = episode_rng(11, "explore-test", 2);
            (0..100)
                .map(|i| choose(&q, (i % 10) as f64 / 10.0, &mut rng))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }
}
