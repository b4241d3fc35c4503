//! The scenes a learner trains in: the simulate and render configurations and the seed of the
//! training stream, disjoint from every dataset and evaluation scene, so no val or test scene
//! is ever trained on.

use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::rng::derive_seed;

/// The seed stream of the online training scenes (episode `e` is the scene of
/// `(derive_seed(seed, SCENE_STREAM, 0), e)`), disjoint from the datasets' and the evaluate
/// stage's streams. `gym::Env` draws its train split from it too.
pub(crate) const SCENE_STREAM: &str = "train-scenes";

/// The scene a learner plays in (DQN and tabular alike).
#[derive(Clone, Copy)]
pub(crate) struct TrainingScene<'a> {
    pub sim: &'a SimulateConfig,
    pub ren: &'a RenderConfig,
    /// `derive_seed(pipeline seed, SCENE_STREAM, 0)`.
    pub scene_seed: u64,
}

impl<'a> TrainingScene<'a> {
    /// The training scenes of the pipeline seeded `seed`.
    pub(crate) fn new(sim: &'a SimulateConfig, ren: &'a RenderConfig, seed: u64) -> Self {
        TrainingScene {
            sim,
            ren,
            scene_seed: derive_seed(seed, SCENE_STREAM, 0),
        }
    }
}
