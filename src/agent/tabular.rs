//! Tabular Q-learning (Eq. 10), the paper's simpler variant of the agent. It does not look at
//! pixels: its state is the marker's exact image offset from the frame centre (from the
//! labels), binned on a square grid, plus one "lost" state for a marker that is not visible.
//! It is the baseline that shows what the reward and action set allow before a CNN has to learn
//! to find the marker.
//!
//! Eq. 10's target is `r + gamma * max_a' Q(s', a')`, except after a *terminated* step (marker
//! lost: nothing follows, the target is `r`). A *truncated* step (step limit) still bootstraps,
//! because the limit is not part of the state and the task itself goes on.
//!
//! Reward scale: Eq. 8 rewards are minus distances in mm, so the zero-initialised table is
//! optimistic, which by itself drives some exploration.

use super::explore::{choose, greedy, EpsilonSchedule, ExploreError};
use super::log::EpisodeRow;
use crate::dataset::atomic::write_file;
use crate::dataset::{DatasetError, PixelLabels, Split, StateRecord};
use crate::env::Environment;
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::render::{pinhole, pixel_labels};
use crate::rng::{episode_rng, FoveaRng};
use crate::scene::episode::Simulation;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Why a table, its bins or its file are unusable.
#[derive(Debug, thiserror::Error)]
pub enum TabularError {
    #[error("{name} = {value}: {expected}")]
    Param {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error(transparent)]
    Output(#[from] DatasetError),
    #[error("{path}: {op}: {source}")]
    Io {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path}: {message}")]
    Contents { path: PathBuf, message: String },
    #[error("exploration schedule: {0}")]
    Schedule(#[from] ExploreError),
    #[error(
        "environment has {env_states} states and {env_actions} actions, table {states} x {actions}"
    )]
    Shape {
        env_states: usize,
        env_actions: usize,
        states: usize,
        actions: usize,
    },
}

fn param(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), TabularError> {
    if ok {
        Ok(())
    } else {
        Err(TabularError::Param {
            name,
            value,
            expected,
        })
    }
}

/// The state discretisation: the marker's offset from the image centre, `(du, dv)` px (u right,
/// v down), cut into `bins_per_axis` equal bins per axis over `[-range_px, range_px]`; offsets
/// beyond the range fall in the edge bins. State `iv * bins_per_axis + iu`; the last state,
/// `bins_per_axis^2`, is "lost" (marker not visible, or its projection undefined). An odd bin
/// count gives a centre bin.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateBins {
    pub bins_per_axis: u32,
    /// Half-width of the binned square, px.
    pub range_px: f64,
}

impl StateBins {
    pub fn new(bins_per_axis: u32, range_px: f64) -> Result<Self, TabularError> {
        let b = StateBins {
            bins_per_axis,
            range_px,
        };
        b.validate()?;
        Ok(b)
    }

    /// Bins spanning the circular field stop (radius `field_stop_fraction * resolution / 2`
    /// px), the whole region where the marker can be seen.
    pub fn covering_field_stop(
        bins_per_axis: u32,
        resolution: u32,
        field_stop_fraction: f64,
    ) -> Result<Self, TabularError> {
        Self::new(bins_per_axis, field_stop_fraction * resolution as f64 / 2.0)
    }

    pub fn validate(&self) -> Result<(), TabularError> {
        param(
            "bins_per_axis",
            self.bins_per_axis as f64,
            (1..=4096).contains(&self.bins_per_axis),
            "must lie in 1..=4096",
        )?;
        param(
            "range_px",
            self.range_px,
            self.range_px.is_finite() && self.range_px > 0.0,
            "must be positive and finite",
        )
    }

    /// Number of states: the grid plus "lost".
    pub fn n_states(&self) -> usize {
        let b = self.bins_per_axis as usize;
        b * b + 1
    }

    pub fn lost_state(&self) -> usize {
        self.n_states() - 1
    }

    fn axis_bin(&self, d: f64) -> usize {
        let b = self.bins_per_axis as f64;
        let x = ((d + self.range_px) / (2.0 * self.range_px) * b).floor();
        x.clamp(0.0, b - 1.0) as usize
    }

    /// The state of an offset from the image centre, px; non-finite offsets are "lost".
    pub fn state_of_offset(&self, du_px: f64, dv_px: f64) -> usize {
        if !(du_px.is_finite() && dv_px.is_finite()) {
            return self.lost_state();
        }
        self.axis_bin(dv_px) * self.bins_per_axis as usize + self.axis_bin(du_px)
    }

    /// The state of a frame of side `resolution` px whose marker images at `pixels` (the
    /// principal point is the image centre, see `geometry::Pinhole`).
    pub fn state(&self, pixels: &PixelLabels, marker_visible: bool, resolution: u32) -> usize {
        if !marker_visible {
            return self.lost_state();
        }
        let c = resolution as f64 / 2.0;
        self.state_of_offset(pixels.marker_u_px - c, pixels.marker_v_px - c)
    }

    /// [`StateBins::state`] for a dataset or environment row.
    pub fn state_of_record(&self, s: &StateRecord, pixels: &PixelLabels, resolution: u32) -> usize {
        self.state(pixels, s.marker_visible, resolution)
    }

    /// The offset at the centre of a grid state's bin, px; `None` for "lost" or out of range.
    pub fn bin_centre(&self, state: usize) -> Option<[f64; 2]> {
        let b = self.bins_per_axis as usize;
        if state >= b * b {
            return None;
        }
        let w = 2.0 * self.range_px / b as f64;
        let centre = |i: usize| -self.range_px + (i as f64 + 0.5) * w;
        Some([centre(state % b), centre(state / b)])
    }
}

/// A Q-table, row-major `n_states x n_actions`, zero-initialised.
#[derive(Debug, Clone, PartialEq)]
pub struct TabularQ {
    n_states: usize,
    n_actions: usize,
    alpha: f64,
    gamma: f64,
    q: Vec<f64>,
}

impl TabularQ {
    /// A zero table. `alpha` (Eq. 10's learning rate) in (0, 1], `gamma` in [0, 1].
    pub fn new(
        n_states: usize,
        n_actions: usize,
        alpha: f64,
        gamma: f64,
    ) -> Result<Self, TabularError> {
        param(
            "n_states",
            n_states as f64,
            n_states > 0,
            "must be at least 1",
        )?;
        param(
            "n_actions",
            n_actions as f64,
            n_actions > 0,
            "must be at least 1",
        )?;
        param(
            "alpha",
            alpha,
            alpha > 0.0 && alpha <= 1.0,
            "must lie in (0, 1]",
        )?;
        param(
            "gamma",
            gamma,
            (0.0..=1.0).contains(&gamma),
            "must lie in [0, 1]",
        )?;
        let len = n_states.checked_mul(n_actions).ok_or(TabularError::Param {
            name: "n_states * n_actions",
            value: f64::INFINITY,
            expected: "must fit in memory",
        })?;
        Ok(TabularQ {
            n_states,
            n_actions,
            alpha,
            gamma,
            q: vec![0.0; len],
        })
    }

    pub fn n_states(&self) -> usize {
        self.n_states
    }

    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// The whole table, row-major: `q_table()[s * n_actions + a]`.
    pub fn q_table(&self) -> &[f64] {
        &self.q
    }

    /// Q-values of state `s` (panics if `s` is out of range, a caller bug).
    pub fn q_values(&self, s: usize) -> &[f64] {
        &self.q[s * self.n_actions..(s + 1) * self.n_actions]
    }

    /// `max_a Q(s, a)`.
    pub fn max_q(&self, s: usize) -> f64 {
        self.q_values(s)
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// The greedy action in `s`, ties to the lowest index.
    pub fn greedy(&self, s: usize) -> usize {
        greedy(self.q_values(s))
    }

    /// Eq. 9 in state `s`: `(action, explored)`.
    pub fn act(&self, s: usize, epsilon: f64, rng: &mut FoveaRng) -> (usize, bool) {
        choose(self.q_values(s), epsilon, rng)
    }

    /// Eq. 10 for one transition; returns the TD error (target minus the old value). Only
    /// `terminated` drops the bootstrap term; pass `false` for a truncated step.
    pub fn update(&mut self, s: usize, a: usize, r: f64, s_next: usize, terminated: bool) -> f64 {
        let bootstrap = if terminated {
            0.0
        } else {
            self.gamma * self.max_q(s_next)
        };
        let i = s * self.n_actions + a;
        let td = r + bootstrap - self.q[i];
        self.q[i] += self.alpha * td;
        td
    }

    /// Writes the table (and the bins it was trained on, if any) as JSON, atomically.
    pub fn save_json(&self, path: &Path, bins: Option<&StateBins>) -> Result<(), TabularError> {
        let file = TableFile {
            format: TABLE_FORMAT.to_string(),
            n_states: self.n_states,
            n_actions: self.n_actions,
            alpha: self.alpha,
            gamma: self.gamma,
            bins: bins.copied(),
            q: self.q.chunks(self.n_actions).map(<[f64]>::to_vec).collect(),
        };
        let text = serde_json::to_string_pretty(&file).map_err(|source| TabularError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(write_file(path, text.as_bytes())?)
    }

    /// Reads what [`TabularQ::save_json`] wrote, checking its shape and values.
    pub fn load_json(path: &Path) -> Result<(TabularQ, Option<StateBins>), TabularError> {
        let text = std::fs::read_to_string(path).map_err(|source| TabularError::Io {
            path: path.to_path_buf(),
            op: "read",
            source,
        })?;
        let file: TableFile = serde_json::from_str(&text).map_err(|source| TabularError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |message: String| TabularError::Contents {
            path: path.to_path_buf(),
            message,
        };
        if file.format != TABLE_FORMAT {
            return Err(bad(format!(
                "format `{}`, expected `{TABLE_FORMAT}`",
                file.format
            )));
        }
        let mut t = TabularQ::new(file.n_states, file.n_actions, file.alpha, file.gamma)?;
        if file.q.len() != file.n_states || file.q.iter().any(|r| r.len() != file.n_actions) {
            return Err(bad(format!(
                "table is not {} rows of {} values",
                file.n_states, file.n_actions
            )));
        }
        if let Some(b) = &file.bins {
            b.validate()?;
            if b.n_states() != file.n_states {
                return Err(bad(format!(
                    "bins give {} states, table has {}",
                    b.n_states(),
                    file.n_states
                )));
            }
        }
        t.q = file.q.into_iter().flatten().collect();
        if t.q.iter().any(|x| !x.is_finite()) {
            return Err(bad("non-finite Q-value".into()));
        }
        Ok((t, file.bins))
    }
}

const TABLE_FORMAT: &str = "fovea-tabular-q/1";

/// The JSON layout of a saved table.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TableFile {
    format: String,
    n_states: usize,
    n_actions: usize,
    alpha: f64,
    gamma: f64,
    bins: Option<StateBins>,
    /// One row per state.
    q: Vec<Vec<f64>>,
}

/// What a step of a discrete-state environment returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscreteStep {
    pub state: usize,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// An episodic environment with discrete states, as tabular Q-learning sees it.
pub trait DiscreteEnv {
    fn n_states(&self) -> usize;
    fn n_actions(&self) -> usize;
    /// Starts episode `episode` and returns its first state.
    fn reset(&mut self, episode: u32) -> usize;
    /// Applies an action of a running episode.
    fn step(&mut self, action: usize) -> DiscreteStep;
}

/// The surgical scene seen through [`StateBins`]: an [`Environment`] whose observation is the
/// binned marker offset of the rendered frame (from its labels, not its pixels).
pub struct SceneStates {
    env: Environment,
    sim: SimulateConfig,
    render: RenderConfig,
    seed: u64,
    bins: StateBins,
    split: Split,
    current: Option<StateRecord>,
}

impl SceneStates {
    /// Episodes of the pipeline seeded `pipeline_seed`; `split` only labels the rows.
    pub fn new(
        sim: &SimulateConfig,
        render: &RenderConfig,
        pipeline_seed: u64,
        bins: StateBins,
        split: Split,
    ) -> Self {
        SceneStates {
            env: Environment::new(sim, render, pipeline_seed),
            sim: sim.clone(),
            render: render.clone(),
            seed: pipeline_seed,
            bins,
            split,
            current: None,
        }
    }

    pub fn bins(&self) -> &StateBins {
        &self.bins
    }

    /// The full state record of the current observation (it carries the oracle's action).
    pub fn current(&self) -> Option<&StateRecord> {
        self.current.as_ref()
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
        // `Environment::reset` returns only the frame. The episode's start is a pure function of
        // (config, seed, episode), so an identical simulation gives its exact labels.
        let sim = Simulation::new(&self.sim, self.seed, episode as u64);
        let state = sim.state_record(episode, self.split);
        let pixels = pixel_labels(
            &pinhole(&self.render, &self.sim.microscope),
            &sim.snapshot(),
        );
        let s = self
            .bins
            .state_of_record(&state, &pixels, self.render.resolution);
        self.current = Some(state);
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
pub struct TabularTrainConfig {
    /// Episodes to run; the environment's episodes `first_episode..first_episode + episodes`.
    pub episodes: u32,
    pub first_episode: u32,
    pub schedule: EpsilonSchedule,
    /// Seeds the exploration draws (stream `"tabular-explore"`, one RNG per episode).
    pub seed: u64,
    /// Safety cap on an episode's steps for environments that may never end.
    pub max_steps_per_episode: u32,
}

/// Checks a training run before [`train`]: the schedule's parameters, and that the table's
/// shape matches the environment's.
pub fn check_training(
    env: &impl DiscreteEnv,
    q: &TabularQ,
    cfg: &TabularTrainConfig,
) -> Result<(), TabularError> {
    cfg.schedule.validate()?;
    if (env.n_states(), env.n_actions()) != (q.n_states, q.n_actions) {
        return Err(TabularError::Shape {
            env_states: env.n_states(),
            env_actions: env.n_actions(),
            states: q.n_states,
            actions: q.n_actions,
        });
    }
    Ok(())
}

/// Online Q-learning (Eq. 10 after every step, epsilon-greedy Eq. 9) for `cfg.episodes`
/// episodes. Returns one log row per episode: `mean_loss` is the mean squared TD error,
/// `mean_max_q` the mean of `max_a Q(s, a)` over the states acted from, `epsilon` the value at
/// the episode's first step. Panics if the table's shape differs from the environment's (a
/// caller bug; [`check_training`] reports it, and the schedule's validity, as an error).
pub fn train(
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

/// Whether a state has an unambiguous oracle action: the marker is at least `min_error_mm`
/// from the field-of-view centre in the retina plane (Eq. 8's distance) and its offset along
/// one axis is at least `axis_ratio` times the other (the oracle moves along the larger one).
pub fn clearly_off_centre(s: &StateRecord, min_error_mm: f64, axis_ratio: f64) -> bool {
    let dx = (s.marker_mm[0] - s.fov_centre_mm[0]).abs();
    let dy = (s.marker_mm[1] - s.fov_centre_mm[1]).abs();
    s.centring_error_mm >= min_error_mm && dx.max(dy) >= axis_ratio * dx.min(dy)
}

/// Agreement of the greedy table with the oracle over visited states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct OracleAgreement {
    pub agree: usize,
    pub states: usize,
}

impl OracleAgreement {
    /// Share of states where the two agree; NaN when no state qualified.
    pub fn accuracy(&self) -> f64 {
        self.agree as f64 / self.states as f64
    }
}

/// Runs `episodes` with epsilon-greedy behaviour (`behaviour_epsilon`: 0 follows the table,
/// 1 explores uniformly, which visits off-centre states) without learning, and compares the
/// table's greedy action with the oracle's on every visited state (marker visible) that
/// `judge` accepts, e.g. [`clearly_off_centre`]: near the centre, or on a diagonal, the
/// oracle's choice is nearly arbitrary.
pub fn oracle_agreement(
    env: &mut SceneStates,
    q: &TabularQ,
    episodes: std::ops::Range<u32>,
    behaviour_epsilon: f64,
    judge: impl Fn(&StateRecord) -> bool,
    seed: u64,
) -> OracleAgreement {
    let mut out = OracleAgreement::default();
    for episode in episodes {
        let mut rng = episode_rng(seed, "tabular-eval", episode as u64);
        let mut s = env.reset(episode);
        loop {
            if let Some(rec) = env.current() {
                if rec.marker_visible && judge(rec) {
                    out.states += 1;
                    out.agree += usize::from(q.greedy(s) == rec.oracle_action as usize);
                }
            }
            let (a, _) = q.act(s, behaviour_epsilon, &mut rng);
            let step = env.step(a);
            s = step.state;
            if step.terminated || step.truncated {
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::config::*;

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
        assert_eq!(b.bin_centre(5), Some([4.0, 0.0]));
        assert_eq!(b.bin_centre(0), Some([-4.0, -4.0]));
        assert_eq!(b.bin_centre(9), None);
        for s in 0..9 {
            let [u, v] = b.bin_centre(s).unwrap();
            assert_eq!(b.state_of_offset(u, v), s);
        }
        let f = StateBins::covering_field_stop(5, 64, 0.95).unwrap();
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
        assert_eq!(q.greedy(2), 1);
        assert_eq!(q.greedy(1), 0);
        assert_eq!(q.max_q(2), 10.0);
        assert!(TabularQ::new(0, 2, 0.5, 0.9).is_err());
        assert!(TabularQ::new(2, 2, 0.0, 0.9).is_err());
        assert!(TabularQ::new(2, 2, 0.5, 1.1).is_err());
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
            assert_eq!(q.greedy(s), 1);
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
        check_training(&env2, &q2, &cfg).unwrap();
        assert_eq!(train(&mut env2, &mut q2, &cfg), logs);
        // A table of the wrong shape, or a bad schedule, is reported.
        let wrong = TabularQ::new(n + 1, 2, 0.5, gamma).unwrap();
        assert!(matches!(
            check_training(&env2, &wrong, &cfg),
            Err(TabularError::Shape { .. })
        ));
        let bad = TabularTrainConfig {
            schedule: EpsilonSchedule::Constant { epsilon: 2.0 },
            ..cfg
        };
        assert!(matches!(
            check_training(&env2, &q2, &bad),
            Err(TabularError::Schedule(_))
        ));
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
        let bins =
            StateBins::covering_field_stop(5, 16, sim.microscope.field_stop_fraction).unwrap();
        let mut env = SceneStates::new(&sim, &render, 3, bins, Split::Train);
        assert_eq!((env.n_states(), env.n_actions()), (26, 4));
        let s0 = env.reset(2);
        // The scene starts with the marker centred (paper 3.4): the centre bin.
        assert_eq!(s0, 12);
        let rec = env.current().unwrap().clone();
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
        let bins =
            StateBins::covering_field_stop(5, 8, sim.microscope.field_stop_fraction).unwrap();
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
}
