//! Running a pipeline's stages: each stage kind reads its inputs' outputs, does its work on the
//! shared thread pool, and commits its outputs atomically through [`crate::store`].

pub(crate) mod evaluate;
pub mod render;
pub mod report;
pub mod seeds;
pub(crate) mod simulate;
pub mod train;

use crate::dataset::{DatasetMeta, FrameRecord, Split, StateRecord};
use crate::pipeline::config::{RenderConfig, SimulateConfig, StageConfig};
use crate::pipeline::{Pipeline, StageKind};
use crate::scene::ActionSet;
use crate::store::{Manifest, OutputError, Outputs, Shard, StageDir};
use std::path::PathBuf;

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
    pub shard: Option<Shard>,
}

impl StageContext<'_> {
    /// This pipeline's output paths under the output root.
    pub(crate) fn outputs(&self) -> Outputs {
        Outputs::new(&self.root, &self.pipeline.config.name)
    }

    /// The folder of a stage's dataset outputs (in a sharded run, this shard's folder).
    pub(crate) fn dataset_dir(&self, stage: &str) -> PathBuf {
        self.outputs().stage_or_shard(stage, self.shard)
    }

    /// Reads split `split` of dataset stage `input` for stage `stage` (this shard's, in a
    /// sharded run; for a merged stage, exactly the shards its manifest lists): None when it
    /// has no such split. The reader checks every action index against the file's action set;
    /// this checks that set is `actions`, the one this pipeline's code indexes.
    pub(crate) fn read_states(
        &self,
        stage: &str,
        input: &str,
        split: Split,
        actions: &ActionSet,
    ) -> Result<Option<Vec<StateRecord>>, StageError> {
        self.read_split(stage, input, split, actions, crate::dataset::read_states_of)
    }

    /// [`StageContext::read_states`] for a frames file, images included.
    pub(crate) fn read_frames(
        &self,
        stage: &str,
        input: &str,
        split: Split,
        actions: &ActionSet,
    ) -> Result<Option<Vec<FrameRecord>>, StageError> {
        self.read_split(stage, input, split, actions, crate::dataset::read_frames_of)
    }

    /// [`StageContext::read_frames`] of only the rows in `ranges` (ascending row ranges of the
    /// split read as one: `dataset::read_frames_ranges_of`); the other rows' images are not read.
    pub(crate) fn read_frame_ranges(
        &self,
        stage: &str,
        input: &str,
        split: Split,
        actions: &ActionSet,
        ranges: &[std::ops::Range<usize>],
    ) -> Result<Option<Vec<FrameRecord>>, StageError> {
        self.read_split(stage, input, split, actions, |files| {
            crate::dataset::read_frames_ranges_of(files, ranges)
        })
    }

    fn read_split<R>(
        &self,
        stage: &str,
        input: &str,
        split: Split,
        actions: &ActionSet,
        read: impl Fn(&[PathBuf]) -> Result<(Vec<R>, DatasetMeta), crate::dataset::DatasetError>,
    ) -> Result<Option<Vec<R>>, StageError> {
        let dir = self.dataset_dir(input);
        let files = crate::store::split_files(&dir, &format!("{}.parquet", split.name()))?;
        if files.is_empty() {
            return Ok(None);
        }
        let (rows, meta) = read(&files)?;
        let expected = actions.names();
        if meta.action_names != expected {
            return Err(StageError::input(
                stage,
                format!(
                    "{}: its action set ({}) is not this pipeline's ({})",
                    files[0].display(),
                    meta.action_names.join(", "),
                    expected.join(", ")
                ),
            ));
        }
        Ok(Some(rows))
    }

    /// Starts writing a stage's dataset folder (this shard's, in a sharded run).
    pub(crate) fn begin_output(&self, stage: &str) -> Result<StageDir, OutputError> {
        self.outputs().begin_stage(stage, self.shard, self.force)
    }

    /// The episodes a simulate stage of `episodes` episodes rolls out in this run: all, or this
    /// shard's slice.
    pub(crate) fn episode_range(&self, episodes: u32) -> std::ops::Range<u32> {
        match self.shard {
            Some(s) => s.episodes(episodes),
            None => 0..episodes,
        }
    }

    /// The manifest of a finished stage (file sizes are filled in at commit).
    pub(crate) fn manifest(
        &self,
        stage: &str,
        kind: StageKind,
        rows: u64,
        wall_s: f64,
    ) -> Manifest {
        Manifest {
            pipeline: self.pipeline.config.name.clone(),
            stage: stage.to_string(),
            kind,
            config_hash: self.pipeline.config_hash(),
            stage_hash: self.pipeline.stage_hash(stage),
            fovea_version: env!("CARGO_PKG_VERSION").to_string(),
            files: vec![],
            rows,
            wall_s,
            key: self.key.clone(),
            hashes: Default::default(),
            peak_rss_bytes: crate::memory::peak_rss_bytes(),
            shard: self.shard.map(|s| s.info(self.pipeline.episodes_of(stage))),
            linked_from: None,
            train: Default::default(),
        }
    }

    /// The scene a stage acts in: the simulate and render stages its `inputs` start with (train
    /// and evaluate stages; the validator has checked the shape), and the render stage's name.
    pub(crate) fn scene_inputs(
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

    pub(crate) fn meta(&self, stage: &str, action_names: Vec<String>) -> DatasetMeta {
        DatasetMeta {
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
    Output(#[from] OutputError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    /// A stage's own check failed: its message says what.
    #[error("stage {stage}: {message}")]
    Input { stage: String, message: String },
    /// A learner's, a loader's or a file's own error, kept whole as the source (a caller walks
    /// its chain), under the stage's name.
    #[error("stage {stage}: {source}")]
    Failed {
        stage: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("stage {stage}: {source}")]
    Evaluation {
        stage: String,
        #[source]
        source: Box<crate::evaluation::EvaluationError>,
    },
    #[error("could not start {threads} worker threads: {message}")]
    Threads { threads: usize, message: String },
}

impl StageError {
    /// A stage's own failure, with its message (any error or text).
    pub(crate) fn input(stage: &str, message: impl std::fmt::Display) -> Self {
        StageError::Input {
            stage: stage.to_string(),
            message: message.to_string(),
        }
    }

    /// A stage's failure caused by `source`, an error of a layer below (kept, not flattened
    /// to text).
    pub(crate) fn failed(
        stage: &str,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        StageError::Failed {
            stage: stage.to_string(),
            source: Box::new(source),
        }
    }
}

/// What a finished stage reports.
#[derive(Debug, Clone)]
pub struct StageSummary {
    pub stage: String,
    pub kind: StageKind,
    pub dir: PathBuf,
    pub rows: u64,
    pub wall_s: f64,
}

/// A stage's configuration as it runs on this machine: settings that depend on the CPU are
/// resolved (a train stage's `network.precision: auto` becomes `fp32` or `bf16`). The engine
/// keys stages on this, so an output made in one precision is never reused as the other.
pub(crate) fn resolved_config(stage: &StageConfig) -> StageConfig {
    use crate::pipeline::config::Precision as Setting;
    match stage {
        StageConfig::Train(t)
            if t.agent != crate::pipeline::config::AgentKind::Tabular
                && t.network.precision.is_auto() =>
        {
            let mut t = t.clone();
            t.network.precision = match crate::agent::net::resolve_precision(Setting::Auto) {
                crate::nn::Precision::Fp32 => Setting::Fp32,
                crate::nn::Precision::Bf16 => Setting::Bf16,
            };
            StageConfig::Train(t)
        }
        other => other.clone(),
    }
}

/// Runs one stage: the one place that maps a stage kind to its code (one arm per kind).
pub(crate) fn run_stage(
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
