//! Where a DQN run stands and what it keeps besides its networks: the counters every random
//! draw is derived from, the best-val weights, and everything a resumed run continues from.
//! The learner ([`super::dqn`]) and its checkpoints ([`super::checkpoint`]) both speak these
//! types; neither owns them, so neither imports the other.

use super::log::TrainingLog;
use super::replay::ReplayBuffer;
use super::{Adam, QNet};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Where the training loop stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Counters {
    /// Training episodes completed (the next one to play has this index).
    pub episodes_done: u32,
    /// Environment steps taken (transitions pushed), including offline pre-training ones only
    /// if they were counted by the loop (they are not: they enter the buffer directly).
    pub env_steps: u64,
    /// Gradient steps taken.
    pub grad_steps: u64,
}

/// The online network at the periodic evaluation with the highest val accuracy so far
/// (`model_selection: best_val`), and when that was.
pub(crate) struct BestWeights {
    pub mark: BestMark,
    pub net: QNet,
}

/// When the kept weights were taken and what they scored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct BestMark {
    /// Training episodes done when the weights were copied.
    pub episodes_done: u32,
    /// Their greedy accuracy against the oracle label on the val evaluation set.
    pub val_accuracy: f64,
}

/// Everything a resumed run continues from.
pub(crate) struct Resumed {
    pub counters: Counters,
    pub online: QNet,
    pub target: QNet,
    pub opt: Adam,
    pub replay: ReplayBuffer,
    pub log: TrainingLog,
    pub best: Option<BestWeights>,
    pub folder: PathBuf,
}
