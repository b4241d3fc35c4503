//! The pipeline file's schema: what a researcher may write in `pipelines/*.yaml`.
//!
//! Every struct denies unknown fields so that a typo is an error, not a silently ignored
//! setting. Defaults are physically plausible for vitreoretinal surgery; ranges are
//! `[low, high]` pairs from which each episode draws uniformly. Checking values (ranges,
//! positivity, split fractions, stage graph) is `pipeline::validate`'s job, not serde's.
//!
//! Defaults live in one place per struct: a struct whose every field has one is
//! `#[serde(default)]` and takes them from its `impl Default`, so a missing block and a missing
//! field agree; a struct with required fields (a stage's parameters, the file itself) names a
//! `d_*` function per defaulted field instead.

//!
//! One file per stage kind (`simulate.rs`, `render.rs`, `train.rs`, `evaluate.rs`,
//! `report.rs`) holds that kind's parameters and the blocks only it reads; this file holds the
//! pipeline file itself and the stage enum. Every type is re-exported here, so
//! `pipeline::config::X` is the one path to it.

mod conditions;
mod evaluate;
mod render;
mod report;
mod simulate;
mod train;

pub use conditions::{
    BlobConfig, ConditionsConfig, DistractorsConfig, FloatersConfig, GlareConfig, HazeConfig,
    MotionBlurConfig, SecondInstrumentConfig,
};
pub use evaluate::{EvalSplit, EvaluateConfig, PolicyConfig, PolicyKind};
pub use render::{LightingConfig, OpticsConfig, RenderConfig};
pub use report::ReportConfig;
pub use simulate::{
    BehaviourConfig, BehaviourPolicy, EyeConfig, InstrumentConfig, MicroscopeConfig,
    SimulateConfig, Splits,
};
pub(crate) use train::drop_options_left_off;
pub use train::{
    AgentKind, AugmentConfig, DemonstrationConfig, ExplorationConfig, LossKind, ModelSelection,
    NetworkConfig, PenaltySetting, Precision, TabularConfig, TrainConfig,
};

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A whole pipeline file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Names the output folders `datasets/<name>/` and `reports/<name>/`.
    pub name: String,
    /// What the experiment is, in a sentence or two (at most 1000 bytes): the results page
    /// shows it beside the run. Not part of any stage's key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Root of every random draw in the run.
    pub seed: u64,
    /// The training seed: the root of what a learner draws (network initialisation,
    /// exploration, mini-batches, dropout masks, the supervised shuffle), never of a scene or a
    /// frame, which stay on `seed`. So a `matrix:` over it trains the same learners on the same
    /// datasets, training scenes and test scenes, differing only in those draws. Absent: `seed`
    /// (and left out of every key, so pipelines that do not set it keep their stages).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_seed: Option<u64>,
    /// Worker threads for episode-parallel stages.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Named stages, run in dependency order.
    pub stages: BTreeMap<String, StageConfig>,
    /// A sweep: field paths (`stages.train.learning_rate`, `seed`) to lists of values. The
    /// pipeline runs once per combination, each variant under its own name and outputs
    /// (`pipeline::overrides::variants`). Empty: no sweep (and left out of the config hash).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub matrix: BTreeMap<String, Vec<serde_yaml::Value>>,
    /// What one job asks a cluster for when `fovea submit` runs the pipeline there (each
    /// variant of a sweep one job). Not part of any stage's key. Absent: `threads` CPUs,
    /// 4096 MB, 120 minutes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resources: Option<Resources>,
}

/// A cluster job's request (`fovea submit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// CPUs of the job (Slurm's `--cpus-per-task`); default: the pipeline's `threads`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpus: Option<u32>,
    /// Memory of the job, MB (`--mem`).
    #[serde(default = "default_memory_mb")]
    pub memory_mb: u64,
    /// Wall-time limit of the job, minutes (`--time`).
    #[serde(default = "default_time_min")]
    pub time_min: u64,
}

fn default_memory_mb() -> u64 {
    4096
}

fn default_time_min() -> u64 {
    120
}

impl Default for Resources {
    fn default() -> Self {
        Resources {
            cpus: None,
            memory_mb: default_memory_mb(),
            time_min: default_time_min(),
        }
    }
}

fn default_threads() -> usize {
    2
}

/// One stage: its kind, the stages it reads, and its kind's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StageConfig {
    /// Rolls out episodes of the surgical scene and records their states and labels.
    Simulate(SimulateConfig),
    /// Renders microscope frames for a simulate stage's episodes and writes the datasets.
    Render(RenderConfig),
    /// Trains an agent online against the simulated scene (paper Algorithm 1).
    Train(TrainConfig),
    /// Runs trained agents and baselines on held-out test scenes and measures them.
    Evaluate(EvaluateConfig),
    /// Writes the pipeline's report (`reports/<pipeline>/`) from an evaluate stage's metrics,
    /// the training logs and the test frames upstream of it.
    Report(ReportConfig),
}

impl StageConfig {
    /// The stage's kind.
    pub(crate) fn kind(&self) -> super::StageKind {
        use super::StageKind as K;
        match self {
            StageConfig::Simulate(_) => K::Simulate,
            StageConfig::Render(_) => K::Render,
            StageConfig::Train(_) => K::Train,
            StageConfig::Evaluate(_) => K::Evaluate,
            StageConfig::Report(_) => K::Report,
        }
    }

    /// Names of the stages this one takes input from.
    pub(crate) fn inputs(&self) -> &[String] {
        match self {
            StageConfig::Simulate(_) => &[],
            StageConfig::Render(r) => &r.inputs,
            StageConfig::Train(t) => &t.inputs,
            StageConfig::Evaluate(e) => &e.inputs,
            StageConfig::Report(r) => &r.inputs,
        }
    }
}
