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

//!
//! * [`bins`]: the state discretisation ([`StateBins`]).
//! * [`table`]: the Q-table, its update and its JSON file ([`TabularQ`]).
//! * [`train`]: the discrete-state environment, the surgical scene seen through the bins, and the
//!   training loop with the lost-marker penalty.
//! * [`trainer`]: the train stage's whole run ([`Trainer`]).

pub(crate) mod bins;
pub(crate) mod table;
#[cfg(test)]
mod tests;
pub(crate) mod train;
pub(crate) mod trainer;

pub(crate) use bins::StateBins;
pub(crate) use table::TabularQ;
pub(crate) use train::{train, Penalised, SceneStates, TabularTrainConfig};
pub(crate) use trainer::Trainer;

use super::explore::ExploreError;
use crate::dataset::DatasetError;
use std::path::PathBuf;

/// Why a table, its bins or its file are unusable.
#[derive(Debug, thiserror::Error)]
pub(crate) enum TabularError {
    #[error("{name} = {value}: {expected}")]
    Param {
        name: &'static str,
        value: f64,
        expected: String,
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
}

fn param(
    name: &'static str,
    value: f64,
    ok: bool,
    expected: impl Into<String>,
) -> Result<(), TabularError> {
    if ok {
        Ok(())
    } else {
        Err(TabularError::Param {
            name,
            value,
            expected: expected.into(),
        })
    }
}
