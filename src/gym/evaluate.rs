//! An outside policy scored on equal terms with fovea's: it plays exactly the evaluate stage's
//! held-out test scenes and labels the render stage's test split, through the stage's own
//! `stage::evaluate::measure`, so its `metrics.json` and `predictions.parquet` have the same
//! keys, columns and definitions (any metric the stage gains, this gains) and `fovea diff`
//! compares it with the stage's policies.

use super::{pick_stage, GymError};
use crate::evaluation::external::ExternalPolicy;
use crate::evaluation::policy::Agent;
use crate::pipeline::config::StageConfig;
use crate::pipeline::{Pipeline, StageKind};
use crate::progress::Progress;
use crate::stage::evaluate::{measure, Policy};
use crate::stage::StageContext;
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
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(p.config.threads)
        .build()
        .map_err(|e| GymError::Invalid(format!("cannot start the worker threads: {e}")))?;
    let ctx = StageContext {
        pipeline: p,
        root: root.to_path_buf(),
        quiet: true,
        force: false,
        pool: &pool,
        key: None,
        shard: None,
    };
    std::fs::create_dir_all(out)
        .map_err(|e| GymError::Invalid(format!("cannot create {}: {e}", out.display())))?;
    let policies = [Policy {
        name: name.to_string(),
        agent: Agent::External(policy),
    }];
    let progress = Progress::new(stage, cfg.episodes as u64, "episodes", true);
    let rows = measure(&ctx, stage, cfg, &policies, &progress, |f| Ok(out.join(f)))?;
    progress.finish();
    Ok(Evaluated {
        stage: stage.to_string(),
        metrics: out.join("metrics.json"),
        predictions: out.join("predictions.parquet"),
        rows,
    })
}
