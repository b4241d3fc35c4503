//! The `render` stage: renders a microscope frame for every state of a simulate stage's
//! episodes and writes the labelled datasets (`train.parquet`, `val.parquet`, `test.parquet`).
//!
//! Episodes are rendered in parallel in chunks and written in episode order
//! (`render::episode`), so memory stays bounded (a chunk of frames at a time) and the files do
//! not depend on the thread count.

use super::{StageContext, StageError, StageSummary};
use crate::dataset::{FrameWriter, Split, StateRecord, WriteOptions};
use crate::pipeline::config::{RenderConfig, StageConfig};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::render::episode::{render_episode, render_ordered};
use crate::scene::ActionSet;

/// Episodes rendered per parallel chunk, per worker thread.
const EPISODES_PER_CHUNK_PER_THREAD: usize = 4;

/// Splits rows (in file order) into episodes.
fn episodes(mut rows: Vec<StateRecord>) -> Vec<Vec<StateRecord>> {
    let ranges = crate::dataset::episode_ranges(&rows, |r| r.episode);
    let mut out: Vec<Vec<StateRecord>> = Vec::with_capacity(ranges.len());
    for r in ranges.into_iter().rev() {
        out.push(rows.split_off(r.start));
    }
    out.reverse();
    out
}

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &RenderConfig,
) -> Result<StageSummary, StageError> {
    let input = cfg.inputs.first().cloned().unwrap_or_default();
    let sim = match ctx.pipeline.config.stages.get(&input) {
        Some(StageConfig::Simulate(s)) => s.clone(),
        _ => {
            return Err(StageError::Input {
                stage: name.into(),
                message: format!("input {input:?} is not a simulate stage"),
            })
        }
    };
    let in_dir = ctx.dataset_dir(&input);
    let mut splits = Vec::new();
    let actions = ActionSet::from_config(&sim.microscope);
    for split in Split::ALL {
        if let Some(rows) = ctx.read_states(name, &input, split, &actions)? {
            splits.push((split, episodes(rows)));
        }
    }
    if splits.is_empty() {
        return Err(StageError::Input {
            stage: name.into(),
            message: format!(
                "no trajectories in {}: run stage {input:?} first",
                in_dir.display()
            ),
        });
    }
    let total: u64 = splits
        .iter()
        .flat_map(|(_, eps)| eps.iter())
        .map(|e| e.len() as u64)
        .sum();
    let dir = ctx.begin_output(name)?;
    let progress = Progress::new(name, total, "frames", ctx.quiet);
    let meta = ctx.meta(name, ActionSet::from_config(&sim.microscope).names());
    let seed = ctx.pipeline.config.seed;
    let chunk = (ctx.pipeline.config.threads * EPISODES_PER_CHUNK_PER_THREAD).max(1);
    let mut rows = 0u64;
    for (split, eps) in &splits {
        let path = dir.file(&format!("{}.parquet", split.name()))?;
        let opts = WriteOptions {
            row_group_rows: cfg.row_group_rows,
            ..WriteOptions::default()
        };
        let w = FrameWriter::create(&path, &meta, opts)?;
        rows += render_ordered(ctx.pool, eps.len(), chunk, w, |i| {
            let f = render_episode(&sim, cfg, seed, &eps[i]);
            progress.inc(eps[i].len() as u64);
            f
        })?;
    }
    let wall_s = progress.elapsed_s();
    progress.finish();
    let out = dir.commit(ctx.manifest(name, StageKind::Render, rows, wall_s))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Render,
        dir: out,
        rows,
        wall_s,
    })
}
