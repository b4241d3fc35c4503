//! `fovea publish` as a run of its own: a finished run's results are published only when they
//! are the pipeline's current ones, and no run of the pipeline writes while they are copied.
//!
//! Publishing is refused unless `status` would call the report stage up to date (so its
//! evaluate stage, and every stage before, is too: the report's key holds its inputs' output
//! digests), under the pipeline's run lock, which `fovea run` and `fovea merge` take too. What
//! is copied, and the check that every copied file comes from that one run, is
//! `report::publish`'s.

use super::{runlock, status, Action, EngineError, RunOptions};
use crate::pipeline::{Pipeline, StageKind};
use std::path::PathBuf;

/// Where to publish from and to.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    /// The output root the run wrote (`--out`).
    pub root: PathBuf,
    /// The pipeline file's lock file.
    pub lock_path: PathBuf,
    /// The folder of publications (`docs/results`): this one goes to `<dest>/<pipeline>/`.
    pub dest: PathBuf,
    /// The results page (`docs/results.md`), rewritten from every publication in `dest`.
    pub page: PathBuf,
    /// If a run of this pipeline is going on, wait for it instead of refusing.
    pub wait: bool,
}

/// Publishes `pipeline`'s current results; returns the folder written.
pub fn publish(pipeline: &Pipeline, opts: &PublishOptions) -> Result<PathBuf, EngineError> {
    let run = run_options(opts);
    let _guard = runlock::acquire(
        &super::guards(std::slice::from_ref(pipeline), &run),
        opts.wait,
    )?;
    report_up_to_date(pipeline, &run)?;
    Ok(crate::report::publish::publish(
        pipeline, &opts.root, &opts.dest, &opts.page,
    )?)
}

/// Publishes a `training_seed` sweep of `base` (its `variants`, every one's report stage up
/// to date, and the aggregate in `seeds_dir`), under every variant's run lock; returns the
/// folder written.
pub fn publish_seeds(
    base: &str,
    variants: &[Pipeline],
    seeds_dir: &std::path::Path,
    opts: &PublishOptions,
) -> Result<PathBuf, EngineError> {
    let run = run_options(opts);
    let _guard = runlock::acquire(&super::guards(variants, &run), opts.wait)?;
    for v in variants {
        report_up_to_date(v, &run)?;
    }
    Ok(crate::report::publish::publish_seeds(
        base, variants, &opts.root, seeds_dir, &opts.dest, &opts.page,
    )?)
}

fn run_options(opts: &PublishOptions) -> RunOptions {
    RunOptions {
        root: opts.root.clone(),
        lock_path: Some(opts.lock_path.clone()),
        ..RunOptions::default()
    }
}

/// Refuses unless `status` calls `pipeline`'s report stage up to date.
fn report_up_to_date(pipeline: &Pipeline, run: &RunOptions) -> Result<(), EngineError> {
    let report = pipeline
        .order
        .iter()
        .find(|n| {
            pipeline
                .stage(n)
                .is_some_and(|s| s.kind() == StageKind::Report)
        })
        .ok_or_else(|| {
            EngineError::Unpublishable(format!(
                "pipeline {} has no report stage",
                pipeline.config.name
            ))
        })?;
    let decisions = status(std::slice::from_ref(pipeline), run)?;
    match decisions
        .iter()
        .find(|d| &d.stage == report)
        .map(|d| &d.action)
    {
        Some(Action::UpToDate) => Ok(()),
        Some(Action::Run(why)) => Err(EngineError::Unpublishable(format!(
            "stage {report} is stale ({why}) in {}: run the pipeline to its report stage first",
            pipeline.config.name
        ))),
        _ => Err(EngineError::Unpublishable(format!(
            "stage {report} was not decided"
        ))),
    }
}
