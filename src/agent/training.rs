//! What every trainer (DQN, supervised, tabular) shares with the train stage that runs it: the
//! hooks through which the stage sees progress and supplies inputs read on demand, and the
//! error that carries a hook's own failure back unchanged. The learning runs themselves live
//! beside their learners ([`super::dqn::Trainer`], [`super::supervised::Trainer`],
//! [`super::tabular::Trainer`]).

use super::checkpoint::CheckpointError;
use super::explore::ExploreError;
use super::AgentError;
use crate::dataset::FrameRecord;
use crate::pipeline::config::{PenaltySetting, SimulateConfig, TrainConfig};

/// What a trainer asks of the stage around it. `Sync`: episodes end on the pool's threads.
pub(crate) trait TrainingHooks: Sync {
    /// What reading an input fails with (the stage's own error).
    type Error;
    /// A line of progress for the user.
    fn note(&self, message: &str);
    /// `n` more episodes (DQN, tabular) or epochs (supervised) done.
    fn advance(&self, n: u64);
    /// The render stage's train split with images, read only when first asked for (DQN:
    /// offline seeding and demonstrations).
    fn train_frames(&self) -> Result<Vec<FrameRecord>, Self::Error>;
    /// Called right after each checkpoint is complete on disk (the stage's fault injection
    /// aborts here, as a crash would).
    fn checkpoint_written(&self);
}

/// Why a training run stopped.
#[derive(Debug, thiserror::Error)]
pub(crate) enum TrainError<E> {
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("exploration schedule: {0}")]
    Schedule(#[from] ExploreError),
    /// A hook failed: the stage's error, unchanged.
    #[error("{0}")]
    Hook(E),
}

/// The progress line naming the lost-marker penalty a stage trains with, and where it came
/// from (DQN and tabular).
pub(crate) fn penalty_note(cfg: &TrainConfig, sim: &SimulateConfig) -> String {
    format!(
        "lost-marker penalty {:.2} mm{}",
        cfg.lost_marker_penalty_mm(sim),
        match cfg.lost_marker_penalty_mm {
            PenaltySetting::Auto => " (auto: the floor for this gamma and field stop)",
            PenaltySetting::Mm(_) => "",
        }
    )
}
