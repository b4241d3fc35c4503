//! The `simulate` stage: rolls out every episode with the behaviour policy, in parallel, and
//! writes one trajectory file per split (`train.parquet`, `val.parquet`, `test.parquet`).

use super::{StageContext, StageError, StageSummary};
use crate::dataset::{Split, StateRecord, StateWriter, WriteOptions};
use crate::pipeline::config::SimulateConfig;
use crate::pipeline::split::{split_counts, split_of};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::scene::behaviour::record_episode;
use crate::scene::ActionSet;
use rayon::prelude::*;

/// Rolls out all episodes of a simulate stage, in episode order (the thread count changes only
/// the speed: each episode's randomness comes from the pipeline seed and its index).
pub(crate) fn rollouts(
    ctx: &StageContext,
    cfg: &SimulateConfig,
    progress: &Progress,
) -> Vec<Vec<StateRecord>> {
    let seed = ctx.pipeline.config.seed;
    let counts = split_counts(cfg.episodes, &cfg.splits);
    ctx.pool.install(|| {
        ctx.episode_range(cfg.episodes)
            .into_par_iter()
            .map(|e| {
                let rows = record_episode(cfg, seed, e, split_of(e, counts));
                progress.inc(rows.len() as u64);
                rows
            })
            .collect()
    })
}

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &SimulateConfig,
) -> Result<StageSummary, StageError> {
    let dir = ctx.begin_output(name)?;
    let expected =
        ctx.episode_range(cfg.episodes).len() as u64 * (cfg.steps_per_episode as u64 + 1);
    let progress = Progress::new(name, expected, "steps", ctx.quiet);
    let episodes = rollouts(ctx, cfg, &progress);
    let meta = ctx.meta(name, ActionSet::from_config(&cfg.microscope).names());
    let mut rows = 0u64;
    for split in Split::ALL {
        let mut in_split = episodes
            .iter()
            .filter(|ep| ep.first().map(|r| r.split) == Some(split))
            .peekable();
        if in_split.peek().is_none() {
            continue;
        }
        let path = dir.file(&format!("{}.parquet", split.name()))?;
        let mut w = StateWriter::create(&path, &meta, WriteOptions::default())?;
        for ep in in_split {
            for r in ep {
                w.push(r)?;
                rows += 1;
            }
        }
        w.finish()?;
    }
    let wall_s = progress.elapsed_s();
    progress.finish();
    let out = dir.commit(ctx.manifest(name, StageKind::Simulate, rows, wall_s))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Simulate,
        dir: out,
        rows,
        wall_s,
    })
}
