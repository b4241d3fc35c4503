//! Throughput benchmarks (run by `make bench`, never by tests): frames simulated, rendered,
//! PNG-encoded and written to Parquet per second, end to end, at a given resolution and thread
//! count. Each case prints one JSON line; the 1-thread case is the baseline the others are
//! compared with in the same run.

use crate::dataset::{DatasetMeta, FrameWriter, Split, WriteOptions};
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::scene::behaviour::record_episode;
use crate::scene::ActionSet;
use crate::stage::render::render_episode;
use rayon::prelude::*;
use std::time::Instant;

/// One measured case.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FramesResult {
    pub case: &'static str,
    pub resolution: u32,
    pub threads: usize,
    pub episodes: u32,
    pub frames: u64,
    pub seconds: f64,
    pub frames_per_s: f64,
}

/// Simulates, renders, encodes and writes `episodes` episodes of `steps` steps on `threads`
/// workers, to a temporary Parquet file that is removed afterwards.
pub fn frames(
    sim: &SimulateConfig,
    render: &RenderConfig,
    seed: u64,
    threads: usize,
) -> Result<FramesResult, Box<dyn std::error::Error>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let dir = std::env::temp_dir().join(format!("fovea-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join(format!("frames-{threads}.parquet"));
    let meta = DatasetMeta {
        pipeline: "bench".into(),
        stage: "bench".into(),
        seed,
        config_hash: String::new(),
        fovea_version: env!("CARGO_PKG_VERSION").into(),
        action_names: ActionSet::from_config(&sim.microscope).names(),
    };
    let start = Instant::now();
    let mut w = FrameWriter::create(
        &path,
        &meta,
        WriteOptions {
            overwrite: true,
            ..WriteOptions::default()
        },
    )?;
    let chunk = (threads * 4) as u32;
    let mut frames = 0u64;
    let mut e0 = 0;
    while e0 < sim.episodes {
        let e1 = (e0 + chunk).min(sim.episodes);
        let eps: Vec<_> = pool.install(|| {
            (e0..e1)
                .into_par_iter()
                .map(|e| {
                    let states = record_episode(sim, seed, e, Split::Train);
                    render_episode(sim, render, seed, &states)
                })
                .collect()
        });
        for ep in eps {
            for f in ep? {
                w.push(&f)?;
                frames += 1;
            }
        }
        e0 = e1;
    }
    w.finish()?;
    let seconds = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(FramesResult {
        case: "frames_end_to_end",
        resolution: render.resolution,
        threads,
        episodes: sim.episodes,
        frames,
        seconds,
        frames_per_s: frames as f64 / seconds,
    })
}
