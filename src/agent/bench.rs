//! `fovea bench net`: times the Q-network on the CPU with the cases, inputs and JSON keys of
//! `bench/torch_net.py` (PyTorch), so the two can be run back to back and compared line by
//! line:
//!
//! * `infer_b1`: eval-mode forward of one frame and its greedy action (5x the iterations);
//! * `forward_b`: eval-mode forward of a batch;
//! * `train_step`: one DQN step (target forward on next states, online forward with dropout,
//!   Huber loss on the taken actions, backward, Adam with lr 1e-4).
//!
//! Frames are random bytes from our RNG (the reference uses uniform floats; the work is the
//! same), rewards are -U(0, 1), no transition is terminal, actions are `i % actions`.

use super::net::{Batch, NetConfig, QNet};
use super::{AdamConfig, AgentError, Result};
use crate::nn::Precision;
use crate::pipeline::config::LossKind;
use rand::Rng;
use std::time::Instant;

/// Settings of one benchmark run (the command-line flags).
#[derive(Clone, Debug)]
pub struct NetBenchOptions {
    pub resolution: usize,
    pub batch: usize,
    pub actions: usize,
    /// Filters of the three convolutions and widths of the two dense layers.
    pub channels: [usize; 3],
    pub dense: [usize; 2],
    /// Operand precision of the network's products (the reference's `--dtype`).
    pub precision: Precision,
    pub threads: usize,
    pub warmup: usize,
    pub iters: usize,
    pub cases: Vec<String>,
}

/// One measured case, serialised with exactly the reference script's keys and key order.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NetBenchResult {
    pub framework: &'static str,
    pub case: String,
    pub resolution: usize,
    pub batch: usize,
    pub actions: usize,
    pub threads: usize,
    pub params: usize,
    /// Activation layout (the reference reports `channels_last` or `nchw`).
    pub layout: &'static str,
    /// `fp32` or `bf16` (the reference's `--dtype`).
    pub dtype: &'static str,
    pub median_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
    pub n: usize,
}

/// Wall times of `iters` calls after `warmup` untimed ones, in milliseconds.
fn timed(warmup: usize, iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..warmup {
        f()?;
    }
    let mut ms = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(ms)
}

fn round3(x: f64) -> f64 {
    (x * 1e3).round() / 1e3
}

/// Median (mean of the middle two for an even count, as Python's `statistics.median`).
pub(crate) fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => 0.5 * (s[n / 2 - 1] + s[n / 2]),
    }
}

/// Runs the requested cases on a rayon pool of `threads` threads, calling `emit` after each.
///
/// candle's own element-wise kernels size a separate worker pool from `CANDLE_NUM_THREADS`
/// (else `RAYON_NUM_THREADS`, else the core count) the first time they run; the binary sets
/// those variables from `--threads` before any tensor exists (see [`thread_env`]).
pub fn run(
    opts: &NetBenchOptions,
    mut emit: impl FnMut(&NetBenchResult) + Send,
) -> Result<Vec<NetBenchResult>> {
    if opts.batch == 0 || opts.iters == 0 || opts.threads == 0 {
        return Err(AgentError::Config(
            "batch, iters and threads must be positive".into(),
        ));
    }
    let known = ["infer_b1", "forward_b", "train_step"];
    if let Some(bad) = opts.cases.iter().find(|c| !known.contains(&c.as_str())) {
        return Err(AgentError::Config(format!(
            "unknown case {bad:?} (known: {})",
            known.join(", ")
        )));
    }
    let cfg = NetConfig {
        resolution: opts.resolution,
        actions: opts.actions,
        channels: opts.channels,
        dense: opts.dense,
        precision: opts.precision,
        ..NetConfig::paper(opts.actions)
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads)
        .build()?;
    pool.install(|| {
        let mut online = QNet::new(cfg.clone(), 0)?;
        let mut target = QNet::new(cfg.clone(), 1)?;
        target.copy_from(&online)?;
        let mut opt = online.adam(AdamConfig {
            lr: 1e-4,
            ..AdamConfig::default()
        })?;
        let mut rng = crate::rng::episode_rng(0, "bench-net", 0);
        let frame = |rng: &mut crate::rng::FoveaRng| -> Vec<u8> {
            (0..cfg.frame_len())
                .map(|_| (rng.next_u32() >> 24) as u8)
                .collect()
        };
        let states: Vec<Vec<u8>> = (0..opts.batch).map(|_| frame(&mut rng)).collect();
        let next_states: Vec<Vec<u8>> = (0..opts.batch).map(|_| frame(&mut rng)).collect();
        let one = frame(&mut rng);
        let rewards: Vec<f32> = (0..opts.batch)
            .map(|_| -(crate::rng::unit(&mut rng) as f32))
            .collect();
        let batch = Batch {
            states: states.iter().map(Vec::as_slice).collect(),
            actions: (0..opts.batch).map(|i| i % opts.actions).collect(),
            rewards,
            next_states: next_states.iter().map(Vec::as_slice).collect(),
            dones: vec![false; opts.batch],
            steps: Vec::new(),
            gamma: 0.99,
            loss: LossKind::Huber,
            double_dqn: false,
            advantage_learning: 0.0,
            // The reference step (bench/torch_net.py) does not clip.
            max_grad_norm: None,
            expert: Vec::new(),
            margin: None,
        };
        let params = online.param_count();
        let mut results = Vec::new();
        for case in &opts.cases {
            let (ms, batch_size) = match case.as_str() {
                "infer_b1" => (
                    timed(opts.warmup, opts.iters * 5, || {
                        let q = online.q_values(&[one.as_slice()])?;
                        std::hint::black_box(q);
                        Ok(())
                    })?,
                    1,
                ),
                "forward_b" => (
                    timed(opts.warmup, opts.iters, || {
                        let q = online.q_values(&batch.states)?;
                        std::hint::black_box(q);
                        Ok(())
                    })?,
                    opts.batch,
                ),
                _ => (
                    {
                        // As in the train stage's loops (`memory::ReuseLargeBlocks`).
                        let _reuse = crate::memory::ReuseLargeBlocks::start();
                        timed(opts.warmup, opts.iters, || {
                            let s = online.train_step(&target, &batch, &mut opt, &mut rng)?;
                            std::hint::black_box(s);
                            Ok(())
                        })?
                    },
                    opts.batch,
                ),
            };
            let r = NetBenchResult {
                framework: "fovea",
                case: case.clone(),
                resolution: opts.resolution,
                batch: batch_size,
                actions: opts.actions,
                threads: opts.threads,
                params,
                layout: "nhwc",
                dtype: opts.precision.name(),
                median_ms: round3(median(&ms)),
                min_ms: round3(ms.iter().copied().fold(f64::INFINITY, f64::min)),
                max_ms: round3(ms.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
                n: ms.len(),
            };
            emit(&r);
            results.push(r);
        }
        Ok(results)
    })
}

/// The environment variables that size candle's element-wise worker pool and gemm's default
/// thread count, to be set (by the binary, before any thread or tensor exists) so that
/// `--threads` bounds every pool in the process.
pub fn thread_env(threads: usize) -> [(&'static str, String); 2] {
    [
        ("CANDLE_NUM_THREADS", threads.to_string()),
        ("RAYON_NUM_THREADS", threads.to_string()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_matches_python_statistics() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
    }

    #[test]
    fn result_json_has_the_reference_keys_in_order() {
        let r = NetBenchResult {
            framework: "fovea",
            case: "train_step".into(),
            resolution: 8,
            batch: 2,
            actions: 4,
            threads: 1,
            params: 10,
            layout: "nhwc",
            dtype: "fp32",
            median_ms: 1.0,
            min_ms: 0.5,
            max_ms: 2.0,
            n: 3,
        };
        let v = serde_json::to_value(&r).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        let mut want = vec![
            "framework",
            "case",
            "resolution",
            "batch",
            "actions",
            "threads",
            "params",
            "layout",
            "dtype",
            "median_ms",
            "min_ms",
            "max_ms",
            "n",
        ];
        // serde_json's map is sorted unless preserve_order is on; compare as sets, and check
        // the serialised order separately on the string.
        let mut got = keys.clone();
        got.sort();
        want.sort();
        assert_eq!(got, want);
        let s = serde_json::to_string(&r).unwrap();
        assert!(s.starts_with("{\"framework\":\"fovea\",\"case\":\"train_step\",\"resolution\":8"));
    }

    #[test]
    fn tiny_run_emits_one_line_per_case() {
        let opts = NetBenchOptions {
            resolution: 8,
            batch: 2,
            actions: 3,
            channels: [4, 8, 8],
            dense: [16, 8],
            precision: Precision::Fp32,
            threads: 1,
            warmup: 0,
            iters: 1,
            cases: vec!["infer_b1".into(), "train_step".into()],
        };
        let mut seen = Vec::new();
        let out = run(&opts, |r| seen.push(r.case.clone())).unwrap();
        assert_eq!(seen, ["infer_b1", "train_step"]);
        assert_eq!(out[0].n, 5);
        assert_eq!(out[0].batch, 1);
        assert_eq!(
            out[1].params,
            NetConfig {
                resolution: 8,
                channels: [4, 8, 8],
                dense: [16, 8],
                ..NetConfig::paper(3)
            }
            .param_count()
        );
        let bad = NetBenchOptions {
            cases: vec!["nope".into()],
            ..opts
        };
        assert!(run(&bad, |_| {}).is_err());
    }
}
