//! Throughput benchmarks (run by `make bench`, never by tests): frames simulated, rendered,
//! PNG-encoded and written to Parquet per second, end to end, at a given resolution and thread
//! count. Each case prints one JSON line; the 1-thread case is the baseline the others are
//! compared with in the same run.

use crate::dataset::{DatasetMeta, FrameWriter, Split, WriteOptions};
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::render::episode::{render_episode, render_ordered};
use crate::scene::behaviour::record_episode;
use crate::scene::ActionSet;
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
    let w = FrameWriter::create(
        &path,
        &meta,
        WriteOptions {
            overwrite: true,
            ..WriteOptions::default()
        },
    )?;
    let frames = render_ordered(&pool, sim.episodes as usize, threads * 4, w, |e| {
        let states = record_episode(sim, seed, e as u32, Split::Train);
        render_episode(sim, render, seed, &states)
    })?;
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

/// Time spent in each part of the frame pipeline, on one thread: simulation, rendering with
/// PNG encoding, and Parquet writing, so a slow total can be traced to its stage.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Breakdown {
    pub case: &'static str,
    pub resolution: u32,
    pub frames: u64,
    pub simulate_us_per_frame: f64,
    pub render_png_us_per_frame: f64,
    pub write_us_per_frame: f64,
    /// Frames per second with all three parts on one thread, one after the other: the
    /// single-core baseline (the end-to-end cases write on a thread of their own).
    pub sequential_frames_per_s: f64,
}

/// Measures [`Breakdown`] on the calling thread.
pub fn breakdown(
    sim: &SimulateConfig,
    render: &RenderConfig,
    seed: u64,
) -> Result<Breakdown, Box<dyn std::error::Error>> {
    let t0 = Instant::now();
    let states: Vec<_> = (0..sim.episodes)
        .map(|e| record_episode(sim, seed, e, Split::Train))
        .collect();
    let t_sim = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let mut frames = Vec::new();
    for ep in &states {
        frames.extend(render_episode(sim, render, seed, ep)?);
    }
    let t_render = t1.elapsed().as_secs_f64();
    let dir = std::env::temp_dir().join(format!("fovea-bench-b-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let meta = DatasetMeta {
        pipeline: "bench".into(),
        stage: "bench".into(),
        seed,
        config_hash: String::new(),
        fovea_version: env!("CARGO_PKG_VERSION").into(),
        action_names: ActionSet::from_config(&sim.microscope).names(),
    };
    let t2 = Instant::now();
    let mut w = FrameWriter::create(
        &dir.join("b.parquet"),
        &meta,
        WriteOptions {
            overwrite: true,
            ..WriteOptions::default()
        },
    )?;
    for f in &frames {
        w.push(f)?;
    }
    w.finish()?;
    let t_write = t2.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    let n = frames.len() as f64;
    Ok(Breakdown {
        case: "frames_breakdown_1_thread",
        resolution: render.resolution,
        frames: frames.len() as u64,
        simulate_us_per_frame: t_sim / n * 1e6,
        render_png_us_per_frame: t_render / n * 1e6,
        write_us_per_frame: t_write / n * 1e6,
        sequential_frames_per_s: n / (t_sim + t_render + t_write),
    })
}
