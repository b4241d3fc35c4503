//! Running a pipeline's stages: each stage kind reads its inputs' outputs, does its work on the
//! shared thread pool, and commits its outputs atomically (see [`output`]).

pub mod evaluate;
pub mod output;
pub mod render;
pub mod report;
pub mod simulate;
pub mod split;
pub mod train;

use crate::pipeline::config::{RenderConfig, SimulateConfig, StageConfig};
use crate::pipeline::Pipeline;
use std::path::{Path, PathBuf};

/// Everything a stage needs besides its own parameters.
pub struct StageContext<'a> {
    pub pipeline: &'a Pipeline,
    /// Output root: stages write under `<root>/datasets/` and `<root>/reports/`.
    pub root: PathBuf,
    pub quiet: bool,
    /// Replace stage folders even if they hold files fovea did not write.
    pub force: bool,
    pub pool: &'a rayon::ThreadPool,
    /// The engine's cache key of this stage (recorded in its manifest), if the engine runs it.
    pub key: Option<String>,
    /// For `fovea run --shard K/N`: the slice of the episodes this run makes (simulate and
    /// render only); their folders are then `<stage>/shard=K/`.
    pub shard: Option<crate::engine::shard::Shard>,
}

impl StageContext<'_> {
    /// The folder of a stage's dataset outputs (in a sharded run, this shard's folder).
    pub fn dataset_dir(&self, stage: &str) -> PathBuf {
        let dir = self
            .root
            .join("datasets")
            .join(&self.pipeline.config.name)
            .join(stage);
        match self.shard {
            Some(s) => dir.join(s.dir_name()),
            None => dir,
        }
    }

    /// Starts writing a stage's dataset folder (this shard's, in a sharded run).
    pub fn begin_output(&self, stage: &str) -> Result<output::StageDir, output::OutputError> {
        let name = &self.pipeline.config.name;
        match self.shard {
            None => output::StageDir::begin(&self.root, "datasets", name, stage, self.force),
            Some(s) => {
                output::StageDir::begin_shard(&self.root, name, stage, &s.dir_name(), self.force)
            }
        }
    }

    /// The episodes a simulate stage of `episodes` episodes rolls out in this run: all, or this
    /// shard's slice.
    pub fn episode_range(&self, episodes: u32) -> std::ops::Range<u32> {
        match self.shard {
            Some(s) => s.episodes(episodes),
            None => 0..episodes,
        }
    }

    /// The manifest of a finished stage (file sizes are filled in at commit).
    pub fn manifest(&self, stage: &str, kind: &str, rows: u64, wall_s: f64) -> output::Manifest {
        output::Manifest {
            pipeline: self.pipeline.config.name.clone(),
            stage: stage.to_string(),
            kind: kind.to_string(),
            config_hash: self.pipeline.config_hash(),
            stage_hash: self.pipeline.stage_hash(stage),
            fovea_version: env!("CARGO_PKG_VERSION").to_string(),
            files: vec![],
            rows,
            wall_s,
            key: self.key.clone(),
            hashes: Default::default(),
            peak_rss_bytes: crate::engine::memory::peak_rss_bytes(),
            shard: self.shard.map(|s| s.info(self.stage_episodes(stage))),
            linked_from: None,
        }
    }

    /// The episode count of the simulate stage behind `stage` (itself, or the simulate stage a
    /// render stage reads), for the shard record of a manifest.
    fn stage_episodes(&self, stage: &str) -> u32 {
        let stages = &self.pipeline.config.stages;
        let mut name = stage;
        for _ in 0..stages.len() {
            match stages.get(name) {
                Some(StageConfig::Simulate(c)) => return c.episodes,
                Some(s) => match s.inputs().first() {
                    Some(i) => name = i,
                    None => break,
                },
                None => break,
            }
        }
        0
    }

    /// The scene a stage acts in: the simulate and render stages its `inputs` start with (train
    /// and evaluate stages; the validator has checked the shape), and the render stage's name.
    pub fn scene_inputs(
        &self,
        stage: &str,
        inputs: &[String],
    ) -> Result<(&SimulateConfig, &RenderConfig, String), StageError> {
        let stages = &self.pipeline.config.stages;
        if let [s, r, ..] = inputs {
            if let (Some(StageConfig::Simulate(sim)), Some(StageConfig::Render(ren))) =
                (stages.get(s), stages.get(r))
            {
                return Ok((sim, ren, r.clone()));
            }
        }
        Err(StageError::input(
            stage,
            "inputs must start with [simulate, render]",
        ))
    }

    pub fn meta(&self, stage: &str, action_names: Vec<String>) -> crate::dataset::DatasetMeta {
        crate::dataset::DatasetMeta {
            pipeline: self.pipeline.config.name.clone(),
            stage: stage.to_string(),
            seed: self.pipeline.config.seed,
            config_hash: self.pipeline.config_hash(),
            fovea_version: env!("CARGO_PKG_VERSION").to_string(),
            action_names,
        }
    }
}

/// Errors of a stage run.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error(transparent)]
    Output(#[from] output::OutputError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error("stage {stage}: {message}")]
    Input { stage: String, message: String },
    /// The engine around the stages failed (lock file, run lock, overrides).
    #[error("{0}")]
    Engine(String),
    #[error("could not start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
}

impl StageError {
    /// A stage's own failure, with its message (any error or text).
    pub fn input(stage: &str, message: impl std::fmt::Display) -> Self {
        StageError::Input {
            stage: stage.to_string(),
            message: message.to_string(),
        }
    }
}

/// What a finished stage reports.
#[derive(Debug, Clone)]
pub struct StageSummary {
    pub stage: String,
    pub kind: &'static str,
    pub dir: PathBuf,
    pub rows: u64,
    pub wall_s: f64,
}

/// Runs one stage: the one place that maps a stage kind to its code (one arm per kind).
pub fn run_stage(
    ctx: &StageContext,
    name: &str,
    stage: &StageConfig,
) -> Result<StageSummary, StageError> {
    let summary = match stage {
        StageConfig::Simulate(c) => simulate::run(ctx, name, c)?,
        StageConfig::Render(c) => render::run(ctx, name, c)?,
        StageConfig::Train(c) => train::run(ctx, name, c)?,
        StageConfig::Evaluate(c) => evaluate::run(ctx, name, c)?,
        StageConfig::Report(c) => report::run(ctx, name, c)?,
    };
    Ok(summary)
}

/// Runs every stage (no lock file, no caching: every stage runs), independent stages in
/// parallel on one pool of `threads` workers. `fovea run` goes through [`crate::engine`]
/// instead, which adds the lock file, partial runs and sweeps.
pub fn run_pipeline(
    pipeline: &Pipeline,
    root: &Path,
    quiet: bool,
    force: bool,
) -> Result<Vec<StageSummary>, StageError> {
    let opts = crate::engine::RunOptions {
        root: root.to_path_buf(),
        quiet,
        replace_foreign: force,
        ..crate::engine::RunOptions::default()
    };
    let report =
        crate::engine::run(std::slice::from_ref(pipeline), &opts).map_err(|e| match e {
            crate::engine::EngineError::Stage(e) => e,
            other => StageError::Engine(other.to_string()),
        })?;
    Ok(report.summaries.into_iter().map(|(_, s)| s).collect())
}
