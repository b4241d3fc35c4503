//! An outside policy scored on equal terms with fovea's: it plays exactly the evaluate stage's
//! held-out test scenes and labels the render stage's test split, through the stage's own
//! [`crate::evaluation::Evaluation`], so its `metrics.json` and `predictions.parquet` have the
//! same keys, columns and definitions (any metric the stage gains, this gains) and `fovea diff`
//! compares it with the stage's policies.

use super::{pick_stage, scene_of, GymError};
use crate::dataset::{read_frames_of, DatasetMeta, FrameRecord, Split};
use crate::evaluation::external::ExternalPolicy;
use crate::evaluation::policy::{Agent, Policy};
use crate::evaluation::{Evaluation, EvaluationError};
use crate::pipeline::config::StageConfig;
use crate::pipeline::{Pipeline, StageKind};
use crate::progress::Progress;
use crate::scene::ActionSet;
use crate::store::ledger::{self, TestOpening};
use crate::store::{split_files, Outputs};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What an evaluation wrote.
#[derive(Debug, Clone)]
pub struct Evaluated {
    /// The evaluate stage whose scenes and settings were used.
    pub stage: String,
    pub metrics: PathBuf,
    pub predictions: PathBuf,
    /// Prediction rows written (closed and open loop).
    pub rows: u64,
}

/// Plays `policy` as policy `name` on the test scenes of evaluate stage `stage` (default: the
/// first in stage order) of pipeline `p`, whose render stage's outputs are under output root
/// `root` (`<root>/datasets/<pipeline>/<render>/test.parquet`), and writes `metrics.json` and
/// `predictions.parquet` into folder `out` (created if missing; each file written to a temp
/// name, fsynced and renamed). Closed-loop decisions are asked one frame at a time from the
/// pipeline's worker threads, open-loop ones in batches of up to 64 frames of one episode.
pub fn evaluate(
    p: &Pipeline,
    root: &Path,
    stage: Option<&str>,
    name: &str,
    policy: Arc<dyn ExternalPolicy>,
    out: &Path,
) -> Result<Evaluated, GymError> {
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    {
        return Err(GymError::Invalid(format!(
            "policy name {name:?}: use letters, digits, '_' and '-' (it names the policy in \
             metrics.json and predictions.parquet)"
        )));
    }
    let (stage, cfg) = pick_stage(p, stage, StageKind::Evaluate)?;
    let StageConfig::Evaluate(cfg) = cfg else {
        unreachable!("pick_stage returns a stage of the kind asked for")
    };
    let (sim, ren) = scene_of(p, stage, &cfg.inputs)?;
    // scene_of found the render stage second among the inputs.
    let render_stage = &cfg.inputs[1];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(p.config.threads)
        .build()
        .map_err(|e| GymError::Invalid(format!("cannot start the worker threads: {e}")))?;
    std::fs::create_dir_all(out)
        .map_err(|e| GymError::Invalid(format!("cannot create {}: {e}", out.display())))?;
    let actions = ActionSet::from_config(&sim.microscope);
    let test_frames = match cfg.open_loop {
        true => held_out_frames(p, root, render_stage, cfg.split.dataset_split(), &actions)?,
        false => Vec::new(),
    };
    let policies = [Policy {
        name: name.to_string(),
        agent: Agent::External(policy),
    }];
    let evaluation = Evaluation {
        pipeline: p,
        stage,
        cfg,
        sim,
        ren,
        render_stage,
        // Held-out conditions are the evaluate stage's: a policy from outside is scored on
        // nominal conditions.
        levels: &[],
        pool: &pool,
    };
    if cfg.split.is_test() {
        let by = format!("python: {name}");
        let opening = TestOpening::now(stage, p.stage_hash(stage), by, cfg.episodes);
        ledger::record(&Outputs::new(root, &p.config.name).test_ledger(), &opening)?;
    }
    let progress = Progress::new(stage, cfg.episodes as u64, "episodes", true);
    let evaluated = evaluation.run(&policies, &test_frames, &|| progress.inc(1))?;
    progress.finish();
    let meta = DatasetMeta {
        pipeline: p.config.name.clone(),
        stage: stage.to_string(),
        seed: p.config.seed,
        config_hash: p.config_hash(),
        fovea_version: env!("CARGO_PKG_VERSION").to_string(),
        action_names: actions.names(),
    };
    let (metrics, predictions) = (out.join("metrics.json"), out.join("predictions.parquet"));
    let rows = evaluated.write(&metrics, &predictions, None, &meta)?;
    Ok(Evaluated {
        stage: stage.to_string(),
        metrics,
        predictions,
        rows,
    })
}

/// Split `split` (the evaluate stage's held-out one) of render stage `render_stage` under
/// output root `root` (a merged stage's shards as its manifest lists them), checked to hold
/// this pipeline's action set.
fn held_out_frames(
    p: &Pipeline,
    root: &Path,
    render_stage: &str,
    split: Split,
    actions: &ActionSet,
) -> Result<Vec<FrameRecord>, GymError> {
    let dir = Outputs::new(root, &p.config.name).stage(render_stage);
    let file = format!("{}.parquet", split.name());
    let files = split_files(&dir, &file)?;
    if files.is_empty() {
        return Err(EvaluationError::MissingHeldOutSplit {
            path: dir.join(&file),
            render_stage: render_stage.to_string(),
        }
        .into());
    }
    let (frames, meta) = read_frames_of(&files)?;
    let expected = actions.names();
    if meta.action_names != expected {
        return Err(GymError::Invalid(format!(
            "{}: its action set ({}) is not this pipeline's ({})",
            files[0].display(),
            meta.action_names.join(", "),
            expected.join(", ")
        )));
    }
    Ok(frames)
}
