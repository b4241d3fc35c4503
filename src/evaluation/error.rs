//! What can go wrong while an evaluation loads its policies, runs and writes its files. Each
//! error keeps what caused it.

use std::path::PathBuf;

/// A failed evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    /// A policy could not decide: a frame of the wrong size for its network, or an external
    /// policy's own error or an answer that is not a decision.
    #[error(transparent)]
    Decide(#[from] crate::agent::AgentError),
    #[error("policy {policy}: the model of train stage {stage}: {source}")]
    Model {
        policy: String,
        stage: String,
        #[source]
        source: Box<crate::agent::AgentError>,
    },
    /// The Q-table file did not load (`agent::tabular::TabularError`, boxed: that type is the
    /// crate's own, and this error reaches the public `stage` and `gym` errors).
    #[error("policy {policy}: the Q-table of train stage {stage}: {source}")]
    QTable {
        policy: String,
        stage: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("policy {policy}: {stage}'s Q-table has no bins")]
    NoBins { policy: String, stage: String },
    #[error("policy {policy}: {stage}'s Q-table has {table} actions, the scene {scene}")]
    Actions {
        policy: String,
        stage: String,
        table: usize,
        scene: usize,
    },
    /// A frame of the render stage's `split` that does not decode as a PNG (the test split's
    /// in the open loop, the train split's in the servo's calibration).
    #[error("{split} split, episode {episode}: {message}")]
    Frame {
        split: &'static str,
        episode: u32,
        /// The PNG decoder's message.
        message: String,
    },
    /// The open loop needs the render stage's held-out split (test, or val), and there is none.
    #[error("{} is missing: run the render stage {render_stage} first", path.display())]
    MissingHeldOutSplit { path: PathBuf, render_stage: String },
    /// Rendering a held-out episode under a condition failed.
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    /// The metrics did not serialise (a key that is not a string: a bug).
    #[error("metrics.json: {0}")]
    Json(#[from] serde_json::Error),
    /// Writing `metrics.json` or `predictions.parquet` failed.
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
}
