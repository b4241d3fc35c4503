//! The tabular training run as the train stage runs it: the bins over the frame, the table,
//! the training scenes seen through the bins with the lost-marker penalty, and the loop.

use super::{train, Penalised, SceneStates, StateBins, TabularError, TabularQ, TabularTrainConfig};
use crate::agent::explore::EpsilonSchedule;
use crate::agent::log::TrainingLog;
use crate::agent::training::{penalty_note, TrainingHooks};
use crate::agent::training_scene::{TrainingScene, SCENE_STREAM};
use crate::dataset::Split;
use crate::pipeline::config::TrainConfig;
use crate::rng::derive_seed;
use crate::scene::ActionSet;

/// A tabular training run, as the train stage sets it up.
pub(crate) struct Trainer<'a> {
    pub cfg: &'a TrainConfig,
    pub scene: TrainingScene<'a>,
    /// The training seed (`Pipeline::training_seed`): the root of the exploration draws.
    pub seed: u64,
}

/// What a finished tabular run leaves for the stage to write.
pub(crate) struct Trained {
    pub q: TabularQ,
    pub bins: StateBins,
    pub log: TrainingLog,
    /// Environment steps taken (the stage's rows).
    pub env_steps: u64,
}

impl Trainer<'_> {
    /// Runs the whole training, noting progress through `hooks`.
    pub(crate) fn run(&self, hooks: &impl TrainingHooks) -> Result<Trained, TabularError> {
        let (
            cfg,
            TrainingScene {
                sim,
                ren,
                scene_seed,
            },
        ) = (self.cfg, self.scene);
        let half = ren.resolution as f64 / 2.0;
        let bins = StateBins::new(
            cfg.tabular.bins_per_axis as u32,
            cfg.tabular.range_fraction * half,
        )?;
        let actions = ActionSet::from_config(&sim.microscope).len();
        let mut q = TabularQ::new(
            bins.n_states(),
            actions,
            cfg.tabular.learning_rate,
            cfg.gamma,
        )?;
        let mut env = Penalised {
            inner: SceneStates::new(sim, ren, scene_seed, bins, Split::Train),
            penalty_mm: cfg.lost_marker_penalty_mm(sim),
        };
        hooks.note(&penalty_note(cfg, sim));
        let rows = train(
            &mut env,
            &mut q,
            &TabularTrainConfig {
                episodes: cfg.episodes,
                first_episode: 0,
                schedule: EpsilonSchedule::of_stage(cfg, sim)?,
                // Derived through the scene stream's name, as when this seed was the scene
                // seed, so a pipeline without a training seed explores as it always did.
                seed: derive_seed(derive_seed(self.seed, SCENE_STREAM, 0), "tabular", 0),
                max_steps_per_episode: sim.steps_per_episode,
            },
        );
        hooks.advance(cfg.episodes as u64);
        let env_steps = rows.iter().map(|r| r.length as u64).sum();
        Ok(Trained {
            q,
            bins,
            log: TrainingLog {
                episodes: rows,
                ..TrainingLog::default()
            },
            env_steps,
        })
    }
}
