//! The `train` stage: the paper's CNN-DQN (Algorithm 1) or tabular Q-learning (Eq. 10),
//! trained online against the simulated scene, with periodic evaluation on the render stage's
//! labelled frames.
//!
//! Scenes: training episodes come from their own seed stream (`train-scenes`), disjoint from the
//! dataset episodes, so no val or test scene is ever trained on. Rounds: `episodes_per_round`
//! episodes are played in parallel with the same frozen policy, then their transitions enter the
//! replay buffer in episode order and the learner takes its gradient steps; the result depends on
//! the seed (and, through floating-point summation order in parallel kernels, on the thread
//! count), never on thread timing.

use super::output::StageDir;
use super::{StageContext, StageError, StageSummary};
use crate::agent::checkpoint::{CheckpointError, Checkpoints, Counters, Found};
use crate::agent::explore::{greedy, EpsilonSchedule};
use crate::agent::log::{EpisodeRow, EvalRow, StepRow, TrainingLog};
use crate::agent::replay::{Frame, ReplayBuffer, Transition};
use crate::agent::tabular::{
    self, DiscreteEnv, DiscreteStep, SceneStates, StateBins, TabularQ, TabularTrainConfig,
};
use crate::agent::{AdamConfig, Batch, NetConfig, QNet, TdLoss};
use crate::dataset::{read_frames, FrameRecord, Split};
use crate::env::Environment;
use crate::pipeline::config::{AgentKind, LossKind, RenderConfig, SimulateConfig, TrainConfig};
use crate::progress::Progress;
use crate::render::decode_png;
use crate::rng::{derive_seed, episode_rng, unit};
use crate::scene::ActionSet;
use rand::RngExt;
use rayon::prelude::*;
use std::sync::Arc;

/// Labelled frames for evaluation: whole episodes, spread over the split, at most `max` frames.
pub struct EvalSet {
    pub split: Split,
    pub frames: Vec<Frame>,
    pub oracle: Vec<usize>,
    /// Transitions within the selected episodes (for the TD loss).
    pub transitions: Vec<Transition>,
}

/// Picks every k-th episode of `rows` so that at most `max` frames are kept.
pub fn eval_set(split: Split, rows: &[FrameRecord], max: usize) -> Result<EvalSet, String> {
    let mut episodes: Vec<&[FrameRecord]> = Vec::new();
    let mut start = 0;
    while start < rows.len() {
        let ep = rows[start].state.episode;
        let len = rows[start..]
            .iter()
            .take_while(|r| r.state.episode == ep)
            .count();
        episodes.push(&rows[start..start + len]);
        start += len;
    }
    let stride = rows.len().div_ceil(max.max(1)).max(1);
    let mut set = EvalSet {
        split,
        frames: Vec::new(),
        oracle: Vec::new(),
        transitions: Vec::new(),
    };
    for ep in episodes.into_iter().step_by(stride) {
        if set.frames.len() + ep.len() > max && !set.frames.is_empty() {
            break;
        }
        let frames: Vec<Frame> = ep
            .iter()
            .map(|r| decode_png(&r.png).map(Arc::from))
            .collect::<Result<_, _>>()?;
        for (i, r) in ep.iter().enumerate() {
            if let (Some(a), Some(rew), Some(next)) =
                (r.state.action, r.state.reward, frames.get(i + 1))
            {
                set.transitions.push(Transition {
                    state: frames[i].clone(),
                    action: a as usize,
                    reward: rew,
                    next_state: next.clone(),
                    terminated: r.state.terminated,
                });
            }
            set.oracle.push(r.state.oracle_action as usize);
        }
        set.frames.extend(frames);
    }
    Ok(set)
}

/// Greedy accuracy against the oracle label, and the TD loss (Huber or MSE, as trained) on the
/// set's transitions with the online and target networks, in eval mode.
pub fn evaluate(
    online: &QNet,
    target: &QNet,
    set: &EvalSet,
    gamma: f64,
    loss: LossKind,
) -> crate::agent::Result<(f64, Option<f64>)> {
    let mut agree = 0usize;
    for (chunk, labels) in set.frames.chunks(64).zip(set.oracle.chunks(64)) {
        let views: Vec<&[u8]> = chunk.iter().map(|f| &f[..]).collect();
        let q = online.q_values(&views)?;
        agree += q
            .iter()
            .zip(labels)
            .filter(|(q, l)| greedy(q) == **l)
            .count();
    }
    let accuracy = agree as f64 / set.frames.len().max(1) as f64;
    if set.transitions.is_empty() {
        return Ok((accuracy, None));
    }
    let mut total = 0.0;
    for chunk in set.transitions.chunks(64) {
        let s: Vec<&[u8]> = chunk.iter().map(|t| &t.state[..]).collect();
        let n: Vec<&[u8]> = chunk.iter().map(|t| &t.next_state[..]).collect();
        let q = online.q_values(&s)?;
        let qn = target.q_values(&n)?;
        for ((t, q), qn) in chunk.iter().zip(&q).zip(&qn) {
            let max_next = qn.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
            let y = t.reward + if t.terminated { 0.0 } else { gamma * max_next };
            let d = q[t.action] as f64 - y;
            total += match loss {
                LossKind::Mse => d * d,
                LossKind::Huber if d.abs() <= 1.0 => 0.5 * d * d,
                LossKind::Huber => d.abs() - 0.5,
            };
        }
    }
    Ok((accuracy, Some(total / set.transitions.len() as f64)))
}

/// Fault injection for tests: when this environment variable is set, a DQN train stage aborts
/// the process right after writing its first checkpoint, as a crash or a kill would.
pub const FAULT_ABORT_AFTER_CHECKPOINT: &str = "FOVEA_FAULT_ABORT_AFTER_CHECKPOINT";

/// The checkpoints of train stage `name`, kept beside its output folder.
fn checkpoints(ctx: &StageContext, name: &str) -> Checkpoints {
    Checkpoints::new(
        &ctx.root.join("datasets").join(&ctx.pipeline.config.name),
        name,
    )
}

/// What a checkpoint must match to be resumed from: the seed, the fovea version and the
/// resolved configurations of this stage and its two inputs. Not the thread count (it changes
/// only floating-point summation order) and not unrelated stages.
fn resume_key(ctx: &StageContext, name: &str, cfg: &TrainConfig) -> String {
    let p = ctx.pipeline;
    let parts = serde_json::json!({
        "seed": p.config.seed,
        "version": env!("CARGO_PKG_VERSION"),
        "stage": p.stage_hash(name),
        "inputs": cfg.inputs.iter().map(|i| p.stage_hash(i)).collect::<Vec<_>>(),
    });
    blake3::hash(parts.to_string().as_bytes())
        .to_hex()
        .to_string()
}

/// Adam's learning rate for the round starting at `episode`: linear from `learning_rate` at
/// episode 0 to `learning_rate * learning_rate_final_fraction` at the last episode.
pub fn learning_rate(cfg: &TrainConfig, episode: u32) -> f64 {
    let t = if cfg.episodes > 1 {
        (episode as f64 / (cfg.episodes - 1) as f64).min(1.0)
    } else {
        0.0
    };
    cfg.learning_rate * (1.0 + t * (cfg.learning_rate_final_fraction - 1.0))
}

/// What one played episode produced.
struct Played {
    transitions: Vec<Transition>,
    steps: Vec<StepRow>,
    reward_sum: f64,
    max_q: Vec<f64>,
    terminated: bool,
    truncated: bool,
}

/// Plays one training episode with the frozen `net`, epsilon-greedy from `schedule` starting at
/// global step `step0`. The network is only run on greedy steps.
#[allow(clippy::too_many_arguments)]
fn play(
    net: &QNet,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    scene_seed: u64,
    explore_seed: u64,
    episode: u32,
    index_in_run: u32,
    schedule: &EpsilonSchedule,
    step0: u64,
) -> crate::agent::Result<Played> {
    let mut env = Environment::new(sim, ren, scene_seed);
    let n_actions = env.actions().len();
    let mut rng = episode_rng(explore_seed, "train-explore", episode as u64);
    let mut frame: Frame = Arc::from(env.reset(episode, Split::Train).rgb);
    let half = ren.resolution as f64 / 2.0;
    let mut out = Played {
        transitions: Vec::new(),
        steps: Vec::new(),
        reward_sum: 0.0,
        max_q: Vec::new(),
        terminated: false,
        truncated: false,
    };
    let mut t = 0u64;
    loop {
        let eps = schedule.epsilon(step0 + t, index_in_run);
        let random = unit(&mut rng) < eps;
        let action = if random {
            rng.random_range(0..n_actions as u64) as usize
        } else {
            let q = net.q_values(&[&frame[..]])?.remove(0);
            out.max_q
                .push(q.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64);
            greedy(&q)
        };
        let seen = env.observed().cloned();
        let s = env.step(action);
        if let Some(o) = seen {
            out.steps.push(StepRow {
                episode,
                step: t as u32,
                offset_x_mm: o.marker_offset_mm[0],
                offset_y_mm: o.marker_offset_mm[1],
                offset_u_px: o.pixels.ellipse_u_px - half,
                offset_v_px: o.pixels.ellipse_v_px - half,
                marker_visible: o.state.marker_visible,
                action: action as u8,
                random,
                oracle: o.state.oracle_action,
                reward: s.reward,
                epsilon: eps,
            });
        }
        let next: Frame = Arc::from(s.observation.rgb);
        out.reward_sum += s.reward;
        out.transitions.push(Transition {
            state: frame,
            action,
            reward: s.reward,
            next_state: next.clone(),
            terminated: s.terminated,
        });
        frame = next;
        t += 1;
        if s.terminated || s.truncated {
            out.terminated = s.terminated;
            out.truncated = s.truncated;
            return Ok(out);
        }
    }
}

pub fn run(ctx: &StageContext, name: &str, cfg: &TrainConfig) -> Result<StageSummary, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let seed = ctx.pipeline.config.seed;
    let scene_seed = derive_seed(seed, "train-scenes", 0);
    let dir = StageDir::begin(
        &ctx.root,
        "datasets",
        &ctx.pipeline.config.name,
        name,
        ctx.force,
    )?;
    let ren_dir = ctx.dataset_dir(&render_stage);
    let mut eval_sets = Vec::new();
    for split in [Split::Train, Split::Val] {
        let path = ren_dir.join(format!("{}.parquet", split.name()));
        if crate::dataset::split_file_exists(&path) {
            let (rows, _) = read_frames(&path)?;
            eval_sets.push(
                eval_set(split, &rows, cfg.eval_frames).map_err(|e| StageError::input(name, e))?,
            );
        }
    }
    let total_steps = cfg.episodes as u64 * sim.steps_per_episode as u64;
    let schedule = EpsilonSchedule::Linear {
        initial_eps: cfg.exploration.initial,
        final_eps: cfg.exploration.final_,
        fraction: cfg.exploration.fraction,
        total_steps,
    };
    let progress = Progress::new(name, cfg.episodes as u64, "episodes", ctx.quiet);
    let mut log = TrainingLog::default();
    let rows = match cfg.agent {
        AgentKind::Dqn => train_dqn(
            ctx, name, cfg, sim, ren, scene_seed, &schedule, &eval_sets, &progress, &dir, &mut log,
        )?,
        AgentKind::Tabular => train_tabular(
            name, cfg, sim, ren, scene_seed, &schedule, &progress, &dir, &mut log,
        )?,
    };
    log.write(dir.partial())
        .map_err(|e| StageError::input(name, e))?;
    let wall_s = progress.elapsed_s();
    progress.finish();
    let out = dir.commit(ctx.manifest(name, "train", rows, wall_s))?;
    // The finished output supersedes any checkpoint.
    checkpoints(ctx, name)
        .clear()
        .map_err(|e| StageError::input(name, e))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: "train",
        dir: out,
        rows,
        wall_s,
    })
}

#[allow(clippy::too_many_arguments)]
fn train_dqn(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    scene_seed: u64,
    schedule: &EpsilonSchedule,
    eval_sets: &[EvalSet],
    progress: &Progress,
    dir: &StageDir,
    log: &mut TrainingLog,
) -> Result<u64, StageError> {
    let seed = ctx.pipeline.config.seed;
    let actions = ActionSet::from_config(&sim.microscope).len();
    let net_cfg = NetConfig {
        resolution: ren.resolution as usize,
        channels: cfg.network.channels,
        dense: cfg.network.dense,
        actions,
        dropout: cfg.network.dropout,
    };
    let ae = |e: crate::agent::AgentError| StageError::input(name, e);
    let ce = |e: CheckpointError| StageError::input(name, e);
    let checkpoints = checkpoints(ctx, name);
    let key = resume_key(ctx, name, cfg);
    let found = checkpoints
        .find(&key, &net_cfg, cfg.buffer_size, ren.resolution)
        .map_err(ce)?;
    let mut counters = Counters {
        episodes_done: 0,
        env_steps: 0,
        grad_steps: 0,
    };
    let (mut online, mut target, mut opt, mut replay) = match found {
        Found::Resumable(r) => {
            progress.note(&format!(
                "resuming from {} ({} of {} episodes done)",
                r.folder.display(),
                r.counters.episodes_done,
                cfg.episodes
            ));
            progress.inc(r.counters.episodes_done as u64);
            counters = r.counters;
            *log = r.log;
            (r.online, r.target, r.opt, r.replay)
        }
        found => {
            if let Found::Stale { folder } = found {
                progress.note(&format!(
                    "not resuming from {}: it was made for another configuration",
                    folder.display()
                ));
                checkpoints.clear().map_err(ce)?;
            }
            let online =
                QNet::new(net_cfg.clone(), derive_seed(seed, "net-init", 0)).map_err(&ae)?;
            let mut target =
                QNet::new(net_cfg.clone(), derive_seed(seed, "net-init", 0)).map_err(&ae)?;
            target.copy_from(&online).map_err(&ae)?;
            let opt = online
                .adam(AdamConfig {
                    lr: cfg.learning_rate,
                    ..AdamConfig::default()
                })
                .map_err(&ae)?;
            let mut replay = ReplayBuffer::new(cfg.buffer_size, ren.resolution)
                .map_err(|e| StageError::input(name, e))?;
            if cfg.offline_pretrain {
                let path = ctx.dataset_dir(&cfg.inputs[1]).join("train.parquet");
                let (rows, _) = read_frames(&path)?;
                replay
                    .extend_from_frames(&rows)
                    .map_err(|e| StageError::input(name, e))?;
            }
            (online, target, opt, replay)
        }
    };
    let loss = match cfg.loss {
        LossKind::Huber => TdLoss::Huber,
        LossKind::Mse => TdLoss::Mse,
    };
    let Counters {
        episodes_done: mut episode,
        env_steps: mut steps,
        mut grad_steps,
    } = counters;
    while episode < cfg.episodes {
        let round: Vec<u32> =
            (episode..(episode + cfg.episodes_per_round).min(cfg.episodes)).collect();
        opt.set_lr(learning_rate(cfg, episode)).map_err(&ae)?;
        let step0 = steps;
        let played: Vec<crate::agent::Result<Played>> = ctx.pool.install(|| {
            round
                .par_iter()
                .map(|&e| {
                    // Each episode of a round starts its epsilon count at the round's step.
                    let p = play(&online, sim, ren, scene_seed, seed, e, e, schedule, step0);
                    progress.inc(1);
                    p
                })
                .collect()
        });
        for (e, p) in round.iter().zip(played) {
            let mut p = p.map_err(&ae)?;
            log.steps.append(&mut p.steps);
            let mut losses = Vec::new();
            let mut qs = p.max_q.clone();
            let (length, terminated, truncated, reward_sum) = (
                p.transitions.len() as u32,
                p.terminated,
                p.truncated,
                p.reward_sum,
            );
            for mut t in p.transitions {
                if t.terminated {
                    t.reward -= cfg.lost_marker_penalty_mm;
                }
                replay.push(t).map_err(|e| StageError::input(name, e))?;
                steps += 1;
                if steps >= cfg.learning_starts && steps.is_multiple_of(cfg.train_every) {
                    let mut rng = episode_rng(seed, "learner", grad_steps);
                    let sample = replay
                        .sample(cfg.batch_size, &mut rng)
                        .map_err(|e| StageError::input(name, e))?;
                    let batch = Batch {
                        states: sample.iter().map(|t| &t.state[..]).collect(),
                        actions: sample.iter().map(|t| t.action).collect(),
                        rewards: sample.iter().map(|t| t.reward as f32).collect(),
                        next_states: sample.iter().map(|t| &t.next_state[..]).collect(),
                        dones: sample.iter().map(|t| t.terminated).collect(),
                        gamma: cfg.gamma as f32,
                        loss,
                        double_dqn: cfg.double_dqn,
                        max_grad_norm: Some(cfg.max_grad_norm),
                    };
                    let stats = online
                        .train_step(&target, &batch, &mut opt, &mut rng)
                        .map_err(&ae)?;
                    losses.push(stats.loss as f64);
                    qs.push(stats.mean_max_q as f64);
                    grad_steps += 1;
                    if grad_steps.is_multiple_of(cfg.target_update_every) {
                        if cfg.tau >= 1.0 {
                            target.copy_from(&online).map_err(&ae)?;
                        } else {
                            target.soft_update(&online, cfg.tau).map_err(&ae)?;
                        }
                    }
                }
            }
            let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
            log.episodes.push(EpisodeRow {
                episode: *e,
                reward_sum,
                length,
                mean_loss: mean(&losses),
                epsilon: schedule.epsilon(step0, *e),
                mean_max_q: mean(&qs),
                terminated,
                truncated,
            });
            let done = e + 1;
            if done % cfg.eval_every == 0 || done == cfg.episodes {
                for set in eval_sets {
                    let (accuracy, l) =
                        evaluate(&online, &target, set, cfg.gamma, cfg.loss).map_err(&ae)?;
                    progress.note(&format!(
                        "after {done} episodes: greedy agreement with the oracle on {} frames {:.1}%{}",
                        set.split.name(),
                        100.0 * accuracy,
                        l.map_or_else(String::new, |l| format!(", TD loss {l:.4}"))
                    ));
                    log.evals.push(EvalRow {
                        episode: *e,
                        split: set.split,
                        accuracy_vs_oracle: accuracy,
                        loss: l,
                    });
                }
            }
        }
        let before = episode;
        episode += round.len() as u32;
        if episode < cfg.episodes && episode / cfg.checkpoint_every > before / cfg.checkpoint_every
        {
            let counters = Counters {
                episodes_done: episode,
                env_steps: steps,
                grad_steps,
            };
            checkpoints
                .save(&key, counters, &online, &target, &opt, &replay, log)
                .map_err(ce)?;
            if std::env::var_os(FAULT_ABORT_AFTER_CHECKPOINT).is_some() {
                eprintln!(
                    "{name}: {FAULT_ABORT_AFTER_CHECKPOINT} is set: aborting after the checkpoint"
                );
                std::process::abort();
            }
        }
    }
    online
        .save(&dir.file("model.safetensors")?, Some(&opt))
        .map_err(&ae)?;
    target
        .save(&dir.file("target.safetensors")?, None)
        .map_err(&ae)?;
    Ok(steps)
}

#[allow(clippy::too_many_arguments)]
fn train_tabular(
    name: &str,
    cfg: &TrainConfig,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    scene_seed: u64,
    schedule: &EpsilonSchedule,
    progress: &Progress,
    dir: &StageDir,
    log: &mut TrainingLog,
) -> Result<u64, StageError> {
    let half = ren.resolution as f64 / 2.0;
    let bins = StateBins::new(
        cfg.tabular.bins_per_axis as u32,
        cfg.tabular.range_fraction * half,
    )
    .map_err(|e| StageError::input(name, e))?;
    let actions = ActionSet::from_config(&sim.microscope).len();
    let mut q = TabularQ::new(
        bins.n_states(),
        actions,
        cfg.tabular.learning_rate,
        cfg.gamma,
    )
    .map_err(|e| StageError::input(name, e))?;
    let mut env = Penalised {
        inner: SceneStates::new(sim, ren, scene_seed, bins, Split::Train),
        penalty: cfg.lost_marker_penalty_mm,
    };
    let rows = tabular::train(
        &mut env,
        &mut q,
        &TabularTrainConfig {
            episodes: cfg.episodes,
            first_episode: 0,
            schedule: *schedule,
            seed: derive_seed(scene_seed, "tabular", 0),
            max_steps_per_episode: sim.steps_per_episode,
        },
    );
    progress.inc(cfg.episodes as u64);
    let steps = rows.iter().map(|r| r.length as u64).sum();
    log.episodes = rows;
    q.save_json(&dir.file("q_table.json")?, Some(&bins))
        .map_err(|e| StageError::input(name, e))?;
    Ok(steps)
}

/// The scene for the tabular agent, with the lost-marker penalty on terminating steps.
struct Penalised<E> {
    inner: E,
    penalty: f64,
}

impl<E: DiscreteEnv> DiscreteEnv for Penalised<E> {
    fn n_states(&self) -> usize {
        self.inner.n_states()
    }
    fn n_actions(&self) -> usize {
        self.inner.n_actions()
    }
    fn reset(&mut self, episode: u32) -> usize {
        self.inner.reset(episode)
    }
    fn step(&mut self, action: usize) -> DiscreteStep {
        let mut s = self.inner.step(action);
        if s.terminated {
            s.reward -= self.penalty;
        }
        s
    }
}
