//! The `simulate` stage: rolls out every episode with the behaviour policy, in parallel, and
//! writes one trajectory file per split (`train.parquet`, `val.parquet`, `test.parquet`),
//! streaming: a chunk of episodes at a time.

use super::{StageContext, StageError, StageSummary};
use crate::dataset::{Split, StateRecord, StateWriter, WriteOptions};
use crate::pipeline::config::SimulateConfig;
use crate::pipeline::split::{split_counts, split_of};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::scene::behaviour::record_episode;
use crate::scene::ActionSet;
use rayon::prelude::*;
use std::collections::btree_map::{BTreeMap, Entry};

/// Episodes rolled out per parallel chunk, per worker thread: memory holds one chunk's states.
const EPISODES_PER_CHUNK_PER_THREAD: usize = 16;

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &SimulateConfig,
) -> Result<StageSummary, StageError> {
    let dir = ctx.begin_output(name)?;
    let range = ctx.episode_range(cfg.episodes);
    let expected = range.len() as u64 * (cfg.steps_per_episode as u64 + 1);
    let progress = Progress::new(name, expected, "steps", ctx.quiet);
    let meta = ctx.meta(name, ActionSet::from_config(&cfg.microscope).names());
    let seed = ctx.pipeline.config.seed;
    let counts = split_counts(cfg.episodes, &cfg.splits);
    // One writer per split, opened at its first episode; episodes are rolled out in parallel a
    // chunk at a time and written in episode order, so the files do not depend on the thread
    // count (each episode's randomness comes from the pipeline seed and its index).
    let mut writers: BTreeMap<Split, StateWriter> = BTreeMap::new();
    let chunk = (ctx.pipeline.config.threads * EPISODES_PER_CHUNK_PER_THREAD).max(1) as u32;
    let mut rows = 0u64;
    let mut start = range.start;
    while start < range.end {
        let end = start.saturating_add(chunk).min(range.end);
        let episodes: Vec<Vec<StateRecord>> = ctx.pool.install(|| {
            (start..end)
                .into_par_iter()
                .map(|e| {
                    let rows = record_episode(cfg, seed, e, split_of(e, counts));
                    progress.inc(rows.len() as u64);
                    rows
                })
                .collect()
        });
        for ep in episodes {
            let Some(split) = ep.first().map(|r| r.split) else {
                continue;
            };
            let w = match writers.entry(split) {
                Entry::Occupied(w) => w.into_mut(),
                Entry::Vacant(slot) => {
                    let path = dir.file(&format!("{}.parquet", split.name()))?;
                    slot.insert(StateWriter::create(&path, &meta, WriteOptions::default())?)
                }
            };
            for r in &ep {
                w.push(r)?;
                rows += 1;
            }
        }
        start = end;
    }
    for w in writers.into_values() {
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
