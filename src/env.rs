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
pub struct Observation {
    pub rgb: Vec<u8>,
    pub resolution: u32,
}

/// Side information of a step: the exact scene state and labels (not for the agent's eyes).
#[derive(Debug, Clone, PartialEq)]
pub struct StepInfo {
    pub state: StateRecord,
    pub pixels: PixelLabels,
    /// The tip came within the contact distance of the retina during the step.
    pub retina_contact: bool,
}

/// What `step` returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Observation,
    /// Eq. 8 reward, mm (negative distance).
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

/// A scene environment for one pipeline seed.
pub struct Environment {
    sim_cfg: SimulateConfig,
    render_cfg: RenderConfig,
    seed: u64,
    episode: u32,
    split: Split,
    running: Option<(Simulation, Renderer)>,
}

impl Environment {
    pub fn new(sim: &SimulateConfig, render: &RenderConfig, pipeline_seed: u64) -> Self {
        Environment {
            sim_cfg: sim.clone(),
            render_cfg: render.clone(),
            seed: pipeline_seed,
            episode: 0,
            split: Split::Train,
            running: None,
        }
    }

    pub fn actions(&self) -> ActionSet {
        ActionSet::from_config(&self.sim_cfg.microscope)
    }

    /// Starts episode `episode`: its scene and look are drawn from (pipeline seed, episode), so
    /// the same index always gives the same episode. `split` only labels the rows.
    pub fn reset(&mut self, episode: u32, split: Split) -> Observation {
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
        let frame = renderer.render(&sim.snapshot());
        (
            Observation {
                rgb: frame.rgb,
                resolution: self.render_cfg.resolution,
            },
            state,
            frame.pixels,
        )
    }

    /// Applies `action` (an index into `actions()`). Panics if no episode is running or it has
    /// ended (a programming error in the caller's loop).
    pub fn step(&mut self, action: usize) -> Step {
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
