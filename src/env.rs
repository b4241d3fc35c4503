//! The environment an agent drives online: the simulated scene plus the rendered microscope
//! frame, behind the usual `reset` / `step` interface. One `Environment` per episode stream;
//! it owns all its state, so many can run at once on rayon threads.

use crate::dataset::{PixelLabels, Split, StateRecord};
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::render::Renderer;
use crate::rng::derive_seed;
use crate::scene::episode::Simulation;
use crate::scene::ActionSet;

/// A rendered RGB frame, `resolution` x `resolution` x 3 bytes, top row first.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Observation {
    pub rgb: Vec<u8>,
    pub resolution: u32,
}

/// Side information of a step: the exact scene state and labels (not for the agent's eyes).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StepInfo {
    pub state: StateRecord,
    pub pixels: PixelLabels,
    /// The tip came within the contact distance of the retina during the step.
    pub retina_contact: bool,
}

/// What `step` returns.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Step {
    pub observation: Observation,
    /// Eq. 8 reward, mm (negative distance).
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

/// The exact labels of one frame, as an outside agent sees them (the Python package's `info`,
/// and what `evaluation::external` hands a policy that asks for labels). Offsets are the same
/// as `predictions.parquet`'s: marker minus field-of-view centre in mm, marker minus image
/// centre in px.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Labels {
    pub episode: u32,
    pub step: u32,
    /// Time since the episode started, s.
    pub time_s: f64,
    /// Marker centre minus the optical axis' point in the retina plane, mm (x, y).
    pub marker_offset_mm: [f64; 2],
    /// Projected marker centre minus the image centre, px (u right, v down).
    pub marker_offset_px: [f64; 2],
    /// Eq. 8's distance, mm (the reward is its negative).
    pub centring_error_mm: f64,
    /// The marker centre images inside the field stop.
    pub marker_visible: bool,
    /// The oracle's action for this frame (an index into the action set).
    pub oracle_action: u8,
    /// Instrument tip, world frame, mm.
    pub tip_mm: [f64; 3],
    /// Distance from the tip to the retina sphere, mm (negative: through it).
    pub tip_retina_distance_mm: f64,
    /// The tip touched the retina during the step that led to this frame.
    pub retina_contact: bool,
}

impl Labels {
    /// The labels of a frame of side `resolution` px showing `state`, `pixels`.
    pub(crate) fn of(state: &StateRecord, pixels: &PixelLabels, resolution: u32) -> Labels {
        let c = resolution as f64 / 2.0;
        Labels {
            episode: state.episode,
            step: state.step,
            time_s: state.time_s,
            marker_offset_mm: [
                state.marker_mm[0] - state.fov_centre_mm[0],
                state.marker_mm[1] - state.fov_centre_mm[1],
            ],
            marker_offset_px: [pixels.marker_u_px - c, pixels.marker_v_px - c],
            centring_error_mm: state.centring_error_mm,
            marker_visible: state.marker_visible,
            oracle_action: state.oracle_action,
            tip_mm: state.tip_mm,
            tip_retina_distance_mm: state.tip_retina_distance_mm,
            retina_contact: state.retina_contact,
        }
    }
}

/// The exact state behind the latest observation (for logs and evaluation, not the agent).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Observed {
    pub state: StateRecord,
    pub pixels: PixelLabels,
    /// Marker centre minus field-of-view centre in the retina plane, mm.
    pub marker_offset_mm: [f64; 2],
}

/// A scene environment for one pipeline seed.
pub(crate) struct Environment {
    sim_cfg: SimulateConfig,
    render_cfg: RenderConfig,
    seed: u64,
    episode: u32,
    split: Split,
    running: Option<(Simulation, Renderer)>,
    observed: Option<Observed>,
}

impl Environment {
    pub(crate) fn new(sim: &SimulateConfig, render: &RenderConfig, pipeline_seed: u64) -> Self {
        Environment {
            sim_cfg: sim.clone(),
            render_cfg: render.clone(),
            seed: pipeline_seed,
            episode: 0,
            split: Split::Train,
            running: None,
            observed: None,
        }
    }

    /// The state and labels behind the latest observation (`None` before the first reset).
    pub(crate) fn observed(&self) -> Option<&Observed> {
        self.observed.as_ref()
    }

    pub(crate) fn actions(&self) -> ActionSet {
        ActionSet::from_config(&self.sim_cfg.microscope)
    }

    /// Starts episode `episode`: its scene and look are drawn from (pipeline seed, episode), so
    /// the same index always gives the same episode. `split` only labels the rows.
    pub(crate) fn reset(&mut self, episode: u32, split: Split) -> Observation {
        let sim = Simulation::new(&self.sim_cfg, self.seed, episode as u64);
        let renderer = Renderer::new(
            &self.render_cfg,
            &self.sim_cfg.microscope,
            derive_seed(self.seed, "render", episode as u64),
        );
        self.episode = episode;
        self.split = split;
        self.running = Some((sim, renderer));
        self.observe().0
    }

    fn observe(&mut self) -> (Observation, StateRecord, PixelLabels) {
        let (sim, renderer) = self.running.as_mut().expect("reset() before observing");
        let state = sim.state_record(self.episode, self.split);
        let snap = sim.snapshot();
        let frame = renderer.render(&snap);
        self.observed = Some(Observed {
            state: state.clone(),
            pixels: frame.pixels,
            marker_offset_mm: sim.marker_offset_mm(&snap),
        });
        (
            Observation {
                rgb: frame.rgb,
                resolution: self.render_cfg.resolution,
            },
            state,
            frame.pixels,
        )
    }

    /// Start time of the instrument's latest quick move in the running episode, s (None before
    /// the first, or before `reset`). Side information, like [`StepInfo`].
    pub(crate) fn last_quick_move_s(&self) -> Option<f64> {
        self.running
            .as_ref()
            .and_then(|(sim, _)| sim.last_quick_move_s())
    }

    /// Applies `action` (an index into `actions()`). Panics if no episode is running or it has
    /// ended (a programming error in the caller's loop).
    pub(crate) fn step(&mut self, action: usize) -> Step {
        let (sim, _) = self.running.as_mut().expect("reset() before step()");
        let out = sim.step(action);
        let (observation, state, pixels) = self.observe();
        Step {
            observation,
            reward: out.reward,
            terminated: out.terminated,
            truncated: out.truncated,
            info: StepInfo {
                state,
                pixels,
                retina_contact: out.retina_contact,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::config::*;

    fn configs() -> (SimulateConfig, RenderConfig) {
        let sim = SimulateConfig::with_defaults(1, 5);
        let render = RenderConfig {
            row_group_rows: 64,
            ..RenderConfig::with_defaults(vec!["simulate".into()], 32)
        };
        (sim, render)
    }

    #[test]
    fn reset_and_step_follow_the_gym_contract() {
        let (sim, render) = configs();
        let mut env = Environment::new(&sim, &render, 9);
        let obs = env.reset(3, Split::Test);
        assert_eq!(obs.rgb.len(), 32 * 32 * 3);
        let mut last = None;
        for i in 0..5 {
            let s = env.step(i % 4);
            assert_eq!(s.observation.rgb.len(), 32 * 32 * 3);
            assert!(
                (s.reward + s.info.state.centring_error_mm).abs() < 1e-12,
                "Eq. 8 on the new state"
            );
            assert_eq!(s.info.state.step, i as u32 + 1);
            assert!(!(s.terminated && s.truncated));
            last = Some(s);
            if last.as_ref().is_some_and(|s| s.terminated) {
                break;
            }
        }
        let last = last.unwrap();
        assert!(
            last.terminated || last.truncated,
            "the step limit ends the episode"
        );
        // The same episode index replays exactly.
        let again = env.reset(3, Split::Test);
        assert_eq!(again, obs);
        assert_ne!(env.reset(4, Split::Test), obs);
    }

    #[test]
    fn environments_run_in_parallel_and_agree_with_sequential_runs() {
        use rayon::prelude::*;
        let (sim, render) = configs();
        let run = |e: u32| {
            let mut env = Environment::new(&sim, &render, 1);
            env.reset(e, Split::Train);
            (0..3).map(|a| env.step(a).reward).collect::<Vec<f64>>()
        };
        let seq: Vec<_> = (0..4).map(run).collect();
        let par: Vec<_> = (0..4).into_par_iter().map(run).collect();
        assert_eq!(seq, par);
    }
}
