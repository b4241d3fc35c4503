//! Running a pipeline's stages: each stage kind reads its inputs' outputs, does its work on the
//! shared thread pool, and commits its outputs atomically (see [`output`]).

pub mod output;
pub mod render;
pub mod report;
pub mod simulate;
pub mod split;
pub mod train;

use crate::pipeline::config::StageConfig;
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
}

impl StageContext<'_> {
    /// The folder of a stage's dataset outputs.
    pub fn dataset_dir(&self, stage: &str) -> PathBuf {
        self.root
            .join("datasets")
            .join(&self.pipeline.config.name)
            .join(stage)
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
        }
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
    #[error("could not start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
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

/// Runs every stage in dependency order.
pub fn run_pipeline(
    pipeline: &Pipeline,
    root: &Path,
    quiet: bool,
    force: bool,
) -> Result<Vec<StageSummary>, StageError> {
    let threads = pipeline.config.threads;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| StageError::Threads {
            threads,
            message: e.to_string(),
        })?;
    let ctx = StageContext {
        pipeline,
        root: root.to_path_buf(),
        quiet,
        force,
        pool: &pool,
    };
    let mut out = Vec::new();
    for name in &pipeline.order {
        let Some(stage) = pipeline.config.stages.get(name) else {
            continue;
        };
        let summary = match stage {
            StageConfig::Simulate(c) => simulate::run(&ctx, name, c)?,
            StageConfig::Render(c) => render::run(&ctx, name, c)?,
            StageConfig::Train(c) => train::run(&ctx, name, c)?,
            StageConfig::Report(c) => report::run(&ctx, name, c)?,
        };
        out.push(summary);
    }
    Ok(out)
}
