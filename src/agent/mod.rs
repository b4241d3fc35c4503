//! The learning agents: the paper's CNN Q-network (three conv/ReLU/max-pool blocks, two dense
//! layers with dropout, one Q-value per action) built from the layers of [`crate::nn`], the
//! replay buffer (and n-step returns for it), exploration schedules, tabular Q-learning, training logs and checkpoints.
//!
//! * [`QNet`]: construction from a [`NetConfig`] and a seed, eval-mode [`QNet::q_values`], the
//!   DQN [`QNet::train_step`], target-network [`QNet::copy_from`] / [`QNet::soft_update`], and
//!   safetensors [`QNet::save`] / [`QNet::load`] of weights plus [`Adam`] state.
//! * [`bench`]: `fovea bench net`, timing the same cases as `bench/torch_net.py`.
//!
//! All randomness (initial weights, dropout masks) comes from `crate::rng`, so a seed and a
//! thread count fix a run bit for bit.

pub(crate) mod augment;
pub mod bench;
pub(crate) mod checkpoint;
pub(crate) mod dqn;
pub(crate) mod explore;
pub mod log;
pub(crate) mod n_step;
pub(crate) mod net;
pub(crate) mod observation;
pub(crate) mod replay;
pub(crate) mod run_state;
pub(crate) mod supervised;
pub(crate) mod tabular;
pub(crate) mod training;
pub(crate) mod training_scene;

pub(crate) use crate::nn::{Adam, AdamConfig};
pub(crate) use net::Batch;
pub use net::{NetConfig, QNet};

use std::path::PathBuf;

/// Errors of the agent module.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("invalid agent configuration: {0}")]
    Config(String),
    #[error("invalid training batch: {0}")]
    Batch(String),
    #[error(
        "frame {index} has {found} bytes, expected {expected} ({resolution}x{resolution} RGB, \
         and one for the previous action where the network takes it)"
    )]
    Frame {
        index: usize,
        found: usize,
        expected: usize,
        resolution: usize,
    },
    /// A policy decided outside fovea failed or answered with something that is not a decision.
    #[error("{0}")]
    External(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Nn(#[from] crate::nn::NnError),
    #[error(transparent)]
    Replay(#[from] replay::ReplayError),
    #[error("thread pool: {0}")]
    ThreadPool(#[from] rayon::ThreadPoolBuildError),
}

pub(crate) type Result<T> = std::result::Result<T, AgentError>;
