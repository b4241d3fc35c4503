//! An episode's frames: every recorded state of an episode rendered into a labelled frame, and
//! episodes rendered in parallel but written in order. The render stage and `fovea bench frames`
//! both make frames this way, so the benchmark times the stage's own code.

use super::{encode_png, RenderError, Renderer};
use crate::dataset::{FrameRecord, FrameWriter, StateRecord};
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::rng::derive_seed;
use crate::scene::episode::snapshot_from_record;
use rayon::prelude::*;

/// Renders one episode's states into frames, with the episode's render seed.
pub fn render_episode(
    sim: &SimulateConfig,
    cfg: &RenderConfig,
    seed: u64,
    states: &[StateRecord],
) -> Result<Vec<FrameRecord>, RenderError> {
    let Some(first) = states.first() else {
        return Ok(Vec::new());
    };
    let mut renderer = Renderer::new(
        cfg,
        &sim.microscope,
        derive_seed(seed, "render", first.episode as u64),
    );
    states
        .iter()
        .map(|s| {
            let snap = snapshot_from_record(sim, s);
            let frame = renderer.render(&snap);
            Ok(FrameRecord {
                state: s.clone(),
                png: encode_png(&frame.rgb, cfg.resolution)?,
                resolution: cfg.resolution,
                pixels: frame.pixels,
                look: frame.look,
            })
        })
        .collect()
}

/// Produces episodes `0..n` in parallel on `pool`, `chunk` at a time, and writes their frames in
/// episode order on a separate writer thread while the next chunk renders. The order (and so
/// the file) does not depend on the thread count; memory holds at most three chunks.
/// Returns the number of frames written.
pub(crate) fn render_ordered<F>(
    pool: &rayon::ThreadPool,
    n: usize,
    chunk: usize,
    mut writer: FrameWriter,
    produce: F,
) -> Result<u64, RenderError>
where
    F: Fn(usize) -> Result<Vec<FrameRecord>, RenderError> + Sync,
{
    type Chunk = Vec<Result<Vec<FrameRecord>, RenderError>>;
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Chunk>(1);
        let handle = scope.spawn(move || -> Result<u64, RenderError> {
            let mut rows = 0u64;
            for group in rx {
                for ep in group {
                    for f in ep? {
                        writer.push(&f)?;
                        rows += 1;
                    }
                }
            }
            writer.finish()?;
            Ok(rows)
        });
        let mut start = 0;
        while start < n {
            let end = (start + chunk.max(1)).min(n);
            let group: Chunk =
                pool.install(|| (start..end).into_par_iter().map(&produce).collect());
            if tx.send(group).is_err() {
                break; // the writer failed; its error is returned below
            }
            start = end;
        }
        drop(tx);
        handle.join().unwrap_or(Err(RenderError::WriterPanicked))
    })
}
