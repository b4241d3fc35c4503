//! Training the table online: the discrete-state environment it sees, the surgical scene
//! through [`StateBins`], the lost-marker penalty, and the loop.

use super::{StateBins, TabularQ};
use crate::agent::explore::EpsilonSchedule;
use crate::agent::log::EpisodeRow;
use crate::dataset::{Split, StateRecord};
use crate::env::Environment;
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::rng::episode_rng;

/// What a step of a discrete-state environment returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DiscreteStep {
    pub state: usize,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// An episodic environment with discrete states, as tabular Q-learning sees it.
pub(crate) trait DiscreteEnv {
    fn n_states(&self) -> usize;
    fn n_actions(&self) -> usize;
    /// Starts episode `episode` and returns its first state.
    fn reset(&mut self, episode: u32) -> usize;
    /// Applies an action of a running episode.
    fn step(&mut self, action: usize) -> DiscreteStep;
}

/// The surgical scene seen through [`StateBins`]: an [`Environment`] whose observation is the
/// binned marker offset of the rendered frame (from its labels, not its pixels).
pub(crate) struct SceneStates {
    env: Environment,
    render: RenderConfig,
    bins: StateBins,
    split: Split,
    /// The state record of the current observation (it carries the oracle's action).
    pub(super) current: Option<StateRecord>,
}

impl SceneStates {
    /// Episodes of the pipeline seeded `pipeline_seed`; `split` only labels the rows.
    pub(crate) fn new(
        sim: &SimulateConfig,
        render: &RenderConfig,
        pipeline_seed: u64,
        bins: StateBins,
        split: Split,
    ) -> Self {
        SceneStates {
            env: Environment::new(sim, render, pipeline_seed),
            render: render.clone(),
            bins,
            split,
            current: None,
        }
    }
}

impl DiscreteEnv for SceneStates {
    fn n_states(&self) -> usize {
        self.bins.n_states()
    }

    fn n_actions(&self) -> usize {
        self.env.actions().len()
    }

    fn reset(&mut self, episode: u32) -> usize {
        self.env.reset(episode, self.split);
        // The environment keeps the exact labels of the observation it returned.
        let Some(o) = self.env.observed() else {
            unreachable!("Environment::reset always records the observed state")
        };
        let s = self
            .bins
            .state_of_record(&o.state, &o.pixels, self.render.resolution);
        self.current = Some(o.state.clone());
        s
    }

    fn step(&mut self, action: usize) -> DiscreteStep {
        let step = self.env.step(action);
        let s =
            self.bins
                .state_of_record(&step.info.state, &step.info.pixels, self.render.resolution);
        self.current = Some(step.info.state);
        DiscreteStep {
            state: s,
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
        }
    }
}

/// How [`train`] runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TabularTrainConfig {
    /// Episodes to run; the environment's episodes `first_episode..first_episode + episodes`.
    pub episodes: u32,
    pub first_episode: u32,
    pub schedule: EpsilonSchedule,
    /// Seeds the exploration draws (stream `"tabular-explore"`, one RNG per episode).
    pub seed: u64,
    /// Safety cap on an episode's steps for environments that may never end.
    pub max_steps_per_episode: u32,
}

/// Online Q-learning (Eq. 10 after every step, epsilon-greedy Eq. 9) for `cfg.episodes`
/// episodes. Returns one log row per episode: `mean_loss` is the mean squared TD error,
/// `mean_max_q` the mean of `max_a Q(s, a)` over the states acted from, `epsilon` the value at
/// the episode's first step. Panics if the table's shape differs from the environment's (a
/// caller bug).
pub(crate) fn train(
    env: &mut impl DiscreteEnv,
    q: &mut TabularQ,
    cfg: &TabularTrainConfig,
) -> Vec<EpisodeRow> {
    assert_eq!(
        (env.n_states(), env.n_actions()),
        (q.n_states, q.n_actions),
        "table shape differs from the environment's"
    );
    let mut global_step = 0u64;
    let mut rows = Vec::with_capacity(cfg.episodes as usize);
    for i in 0..cfg.episodes {
        let episode = cfg.first_episode + i;
        let mut rng = episode_rng(cfg.seed, "tabular-explore", episode as u64);
        let mut s = env.reset(episode);
        let epsilon0 = cfg.schedule.epsilon(global_step, i);
        let (mut reward_sum, mut sq_td, mut max_q_sum) = (0.0, 0.0, 0.0);
        let mut length = 0u32;
        let (mut terminated, mut truncated) = (false, false);
        while length < cfg.max_steps_per_episode {
            let eps = cfg.schedule.epsilon(global_step, i);
            max_q_sum += q.max_q(s);
            let (a, _) = q.act(s, eps, &mut rng);
            let out = env.step(a);
            let td = q.update(s, a, out.reward, out.state, out.terminated);
            sq_td += td * td;
            reward_sum += out.reward;
            length += 1;
            global_step += 1;
            s = out.state;
            terminated = out.terminated;
            truncated = out.truncated;
            if terminated || truncated {
                break;
            }
        }
        let n = length.max(1) as f64;
        rows.push(EpisodeRow {
            episode: i,
            reward_sum,
            length,
            mean_loss: (length > 0).then_some(sq_td / n),
            epsilon: epsilon0,
            mean_max_q: (length > 0).then_some(max_q_sum / n),
            terminated,
            truncated,
        });
    }
    rows
}

/// A discrete environment with the lost-marker penalty on terminating steps (the reward
/// shaping the DQN applies through `agent::dqn::Shaping`).
pub(crate) struct Penalised<E> {
    pub inner: E,
    /// Subtracted from the reward of a step that terminates, mm.
    pub penalty_mm: f64,
}

impl<E: DiscreteEnv> DiscreteEnv for Penalised<E> {
    fn n_states(&self) -> usize {
        self.inner.n_states()
    }
    fn n_actions(&self) -> usize {
        self.inner.n_actions()
    }
    fn reset(&mut self, episode: u32) -> usize {
        self.inner.reset(episode)
    }
    fn step(&mut self, action: usize) -> DiscreteStep {
        let mut s = self.inner.step(action);
        if s.terminated {
            s.reward -= self.penalty_mm;
        }
        s
    }
}
