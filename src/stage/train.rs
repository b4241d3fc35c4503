//! The `train` stage: the paper's CNN-DQN (Algorithm 1, [`crate::agent::dqn`]) or tabular
//! Q-learning (Eq. 10, [`crate::agent::tabular`]), trained online against the simulated scene,
//! with periodic evaluation on the render stage's labelled frames. This file does the stage's
//! file I/O, checkpoint files and progress; the learners decide what is learnt.
//!
//! Scenes: training episodes come from their own seed stream (`train-scenes`), disjoint from the
//! dataset episodes, so no val or test scene is ever trained on.

use super::{StageContext, StageError, StageSummary};
use crate::agent::checkpoint::{CheckpointError, Checkpoints, Found};
use crate::agent::dqn::{eval_episodes, eval_set, BestMark, Dqn, EvalSet, Scene, Shaping};
use crate::agent::explore::EpsilonSchedule;
use crate::agent::log::{EpisodeRow, EvalRow, TrainingLog};
use crate::agent::net::resolve_precision;
use crate::agent::supervised::{self, LabelledFrames, SupervisedRun};
use crate::agent::tabular::{
    self, Penalised, SceneStates, StateBins, TabularQ, TabularTrainConfig,
};
use crate::agent::{AdamConfig, NetConfig, QNet};
use crate::dataset::Split;
use crate::pipeline::config::{
    AgentKind, PenaltySetting, RenderConfig, SimulateConfig, TrainConfig,
};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::rng::derive_seed;
use crate::scene::ActionSet;
use crate::store::StageDir;

/// Fault injection for tests: when this environment variable is set, a DQN train stage aborts
/// the process right after writing its first checkpoint, as a crash or a kill would.
pub const FAULT_ABORT_AFTER_CHECKPOINT: &str = "FOVEA_FAULT_ABORT_AFTER_CHECKPOINT";

/// The seed stream of the online training scenes (episode `e` is the scene of
/// `(derive_seed(seed, SCENE_STREAM, 0), e)`), disjoint from the datasets' and the evaluate
/// stage's streams. `gym::Env` draws its train split from it too.
pub(crate) const SCENE_STREAM: &str = "train-scenes";

/// The checkpoints of train stage `name`, kept beside its output folder.
fn checkpoints(ctx: &StageContext, name: &str) -> Checkpoints {
    Checkpoints::new(&ctx.outputs().datasets(), name)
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

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
) -> Result<StageSummary, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let seed = ctx.pipeline.config.seed;
    let scene_seed = derive_seed(seed, SCENE_STREAM, 0);
    let dir = ctx.outputs().begin_stage(name, None, ctx.force)?;
    let actions = ActionSet::from_config(&sim.microscope);
    let mut eval_sets = Vec::new();
    for split in [Split::Train, Split::Val] {
        // The rows are picked from the states (read without images); only theirs are read.
        if let Some(states) = ctx.read_states(name, &render_stage, split, &actions)? {
            let picked = eval_episodes(&states, |s| s.episode, cfg.eval_frames);
            let rows = ctx
                .read_frame_ranges(name, &render_stage, split, &actions, &picked)?
                .unwrap_or_default();
            let with_previous = cfg.network.previous_action;
            eval_sets.push(
                eval_set(split, &rows, with_previous).map_err(|e| StageError::input(name, e))?,
            );
        }
    }
    let schedule = EpsilonSchedule::of_stage(cfg, sim);
    let progress = Progress::new(name, cfg.episodes as u64, "episodes", ctx.quiet);
    let mut log = TrainingLog::default();
    let mut selected = None;
    let rows = match cfg.agent {
        AgentKind::Dqn => {
            let scene = Scene {
                sim,
                ren,
                scene_seed,
            };
            train_dqn(
                ctx,
                name,
                cfg,
                scene,
                &schedule,
                &eval_sets,
                &progress,
                &dir,
                &mut log,
                &mut selected,
            )?
        }
        AgentKind::Tabular => train_tabular(
            name, cfg, sim, ren, scene_seed, &schedule, &progress, &dir, &mut log,
        )?,
        AgentKind::Supervised => train_supervised(
            ctx, name, cfg, sim, ren, &eval_sets, &progress, &dir, &mut log,
        )?,
    };
    log.write(dir.partial())
        .map_err(|e| StageError::input(name, e))?;
    let wall_s = progress.elapsed_s();
    progress.finish();
    let mut manifest = ctx.manifest(name, StageKind::Train, rows, wall_s);
    if cfg.agent != AgentKind::Tabular {
        manifest.precision = Some(resolve_precision(cfg.network.precision).name().to_string());
    }
    if cfg.agent != AgentKind::Supervised {
        manifest.lost_marker_penalty_mm = Some(cfg.lost_marker_penalty_mm(sim));
    }
    if let Some(mark) = selected {
        manifest.model_after_episodes = Some(mark.episodes_done);
        manifest.model_val_accuracy = Some(mark.val_accuracy);
    }
    let out = dir.commit(manifest)?;
    // The finished output supersedes any checkpoint.
    checkpoints(ctx, name)
        .clear()
        .map_err(|e| StageError::input(name, e))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Train,
        dir: out,
        rows,
        wall_s,
    })
}

/// The lost-marker penalty the stage trains with, and where it came from.
fn penalty_note(cfg: &TrainConfig, sim: &SimulateConfig) -> String {
    format!(
        "lost-marker penalty {:.2} mm{}",
        cfg.lost_marker_penalty_mm(sim),
        match cfg.lost_marker_penalty_mm {
            PenaltySetting::Auto => " (auto: the floor for this gamma and field stop)",
            PenaltySetting::Mm(_) => "",
        }
    )
}

#[allow(clippy::too_many_arguments)]
fn train_dqn(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
    scene: Scene<'_>,
    schedule: &EpsilonSchedule,
    eval_sets: &[EvalSet],
    progress: &Progress,
    dir: &StageDir,
    log: &mut TrainingLog,
    selected: &mut Option<BestMark>,
) -> Result<u64, StageError> {
    let seed = ctx.pipeline.config.seed;
    let (sim, ren) = (scene.sim, scene.ren);
    let actions = ActionSet::from_config(&sim.microscope).len();
    let net_cfg = NetConfig::for_stage(cfg, ren.resolution, actions);
    progress.note(&format!(
        "network precision {}{}",
        net_cfg.precision.name(),
        if cfg.network.precision.is_auto() {
            " (auto)"
        } else {
            ""
        }
    ));
    let shaping = Shaping {
        penalty_mm: cfg.lost_marker_penalty_mm(sim),
    };
    progress.note(&penalty_note(cfg, sim));
    let ae = |e: crate::agent::AgentError| StageError::input(name, e);
    let ce = |e: CheckpointError| StageError::input(name, e);
    // The render stage's train split, read once for offline seeding and demonstrations alike.
    let train_split: std::cell::OnceCell<Vec<crate::dataset::FrameRecord>> =
        std::cell::OnceCell::new();
    let train_rows = || -> Result<&[crate::dataset::FrameRecord], StageError> {
        if let Some(rows) = train_split.get() {
            return Ok(rows);
        }
        let actions = ActionSet::from_config(&sim.microscope);
        let rows = ctx
            .read_frames(name, &cfg.inputs[1], Split::Train, &actions)?
            .ok_or_else(|| {
                StageError::input(name, format!("{} has no train split", cfg.inputs[1]))
            })?;
        Ok(train_split.get_or_init(|| rows))
    };
    let checkpoints = checkpoints(ctx, name);
    if ctx.force {
        // `--force` means start over: a checkpoint is never resumed into a forced run.
        checkpoints.clear().map_err(ce)?;
    }
    let key = resume_key(ctx, name, cfg);
    let found = checkpoints
        .find(&key, &net_cfg, cfg.buffer_size, ren.resolution, &|m| {
            progress.note(m)
        })
        .map_err(ce)?;
    let mut dqn = match found {
        Found::Resumable(mut r) => {
            progress.note(&format!(
                "resuming from {} ({} of {} episodes done)",
                r.folder.display(),
                r.counters.episodes_done,
                cfg.episodes
            ));
            progress.inc(r.counters.episodes_done as u64);
            *log = std::mem::take(&mut r.log);
            Dqn::resume(*r, cfg, shaping, seed)
        }
        found => {
            if let Found::Stale { folder } = found {
                progress.note(&format!(
                    "not resuming from {}: it was made for another configuration",
                    folder.display()
                ));
                checkpoints.clear().map_err(ce)?;
            }
            let mut dqn = Dqn::new(net_cfg, cfg, shaping, seed, ren.resolution).map_err(&ae)?;
            if cfg.offline_pretrain {
                dqn.seed_from_frames(train_rows()?).map_err(&ae)?;
            }
            dqn
        }
    };
    let demonstrations = match cfg.demonstrations {
        Some(_) => Some(dqn.load_demonstrations(train_rows()?).map_err(&ae)?),
        None => None,
    };
    // From here on, data is read only for checkpoints: the gradient steps (pre-training and
    // online) ask for the same large blocks step after step (`memory::HugePageAlloc`).
    let _reuse = crate::memory::ReuseLargeBlocks::start();
    if let Some(n) = demonstrations {
        progress.note(&format!(
            "{n} demonstrations from the render stage's train split (DQfD margin loss)"
        ));
        // A line every 10% of the pre-training steps, with rate and ETA (it can take many
        // minutes at 128 px before the first episode moves the bar).
        let start = std::time::Instant::now();
        let report = |k: u64, of: u64| {
            if k.is_multiple_of((of / 10).max(1)) || k == of {
                let s = start.elapsed().as_secs_f64();
                let rate = k as f64 / s.max(1e-9);
                progress.note(&format!(
                    "pre-training on the demonstrations: {k}/{of} gradient steps ({rate:.2} steps/s, ETA {:.0} s)",
                    (of - k) as f64 / rate.max(1e-9)
                ));
            }
        };
        if let Some((td, margin)) = dqn.pretrain(&report).map_err(&ae)? {
            progress.note(&format!(
                "pre-trained on the demonstrations: {} gradient steps, mean TD loss {td:.4}{}",
                dqn.counters.grad_steps,
                margin.map_or_else(String::new, |m| format!(", margin loss {m:.4}"))
            ));
        }
    }
    while dqn.counters.episodes_done < cfg.episodes {
        let first = dqn.counters.episodes_done;
        let round: Vec<u32> = (first..(first + cfg.episodes_per_round).min(cfg.episodes)).collect();
        dqn.start_round().map_err(&ae)?;
        let step0 = dqn.counters.env_steps;
        let played = ctx
            .pool
            .install(|| dqn.play(scene, schedule, &round, &|| progress.inc(1)));
        for p in played {
            let mut p = p.map_err(&ae)?;
            let e = p.episode;
            log.steps.append(&mut p.steps);
            let (length, terminated, truncated, reward_sum) = (
                p.transitions.len() as u32,
                p.terminated,
                p.truncated,
                p.reward_sum,
            );
            let learnt = dqn.learn(p).map_err(&ae)?;
            log.episodes.push(EpisodeRow {
                episode: e,
                reward_sum,
                length,
                mean_loss: learnt.mean_loss,
                epsilon: schedule.epsilon(step0, e),
                mean_max_q: learnt.mean_max_q,
                terminated,
                truncated,
            });
            let done = e + 1;
            if done % cfg.eval_every == 0 || done == cfg.episodes {
                for set in eval_sets {
                    let (accuracy, l) = dqn.evaluate(set).map_err(&ae)?;
                    progress.note(&format!(
                        "after {done} episodes: greedy agreement with the oracle on {} frames {:.1}%{}",
                        set.split.name(),
                        100.0 * accuracy,
                        l.map_or_else(String::new, |l| format!(", TD loss {l:.4}"))
                    ));
                    log.evals.push(EvalRow {
                        episode: e,
                        split: set.split,
                        accuracy_vs_oracle: accuracy,
                        loss: l,
                    });
                    if set.split == Split::Val
                        && dqn.offer_val_accuracy(done, accuracy).map_err(&ae)?
                    {
                        progress.note(
                            "the best val accuracy so far: kept as the model (model_selection: best_val)",
                        );
                    }
                }
            }
        }
        let before = dqn.counters.episodes_done;
        dqn.counters.episodes_done += round.len() as u32;
        let episode = dqn.counters.episodes_done;
        if episode < cfg.episodes && episode / cfg.checkpoint_every > before / cfg.checkpoint_every
        {
            checkpoints
                .save(
                    &key,
                    dqn.counters,
                    &dqn.online,
                    &dqn.target,
                    &dqn.opt,
                    &dqn.replay,
                    log,
                    dqn.best.as_ref(),
                )
                .map_err(ce)?;
            if std::env::var_os(FAULT_ABORT_AFTER_CHECKPOINT).is_some() {
                eprintln!(
                    "{name}: {FAULT_ABORT_AFTER_CHECKPOINT} is set: aborting after the checkpoint"
                );
                std::process::abort();
            }
        }
    }
    match dqn.model() {
        (_, None) => dqn
            .online
            .save(&dir.file("model.safetensors")?, Some(&dqn.opt))
            .map_err(&ae)?,
        (best, Some(mark)) => {
            progress.note(&format!(
                "model: the weights after {} episodes (val accuracy {:.1}%, the best of the \
                 periodic evaluations)",
                mark.episodes_done,
                100.0 * mark.val_accuracy
            ));
            best.save(&dir.file("model.safetensors")?, None)
                .map_err(&ae)?;
            *selected = Some(mark);
        }
    }
    dqn.target
        .save(&dir.file("target.safetensors")?, None)
        .map_err(&ae)?;
    Ok(dqn.counters.env_steps)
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
        penalty_mm: cfg.lost_marker_penalty_mm(sim),
    };
    progress.note(&penalty_note(cfg, sim));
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

/// Labelled frames of one render split: every frame with the oracle's label, as a network that
/// does (`previous_action`) or does not take the previous action reads it.
fn labelled_frames(
    name: &str,
    rows: &[crate::dataset::FrameRecord],
    previous_action: bool,
) -> Result<LabelledFrames, StageError> {
    use crate::agent::observation::{observation, previous_action as previous_action_of};
    let mut out = LabelledFrames::default();
    for (i, r) in rows.iter().enumerate() {
        let rgb = crate::render::decode_png(&r.png).map_err(|e| {
            StageError::input(
                name,
                format!("episode {} step {}: {e}", r.state.episode, r.state.step),
            )
        })?;
        let previous = previous_action_of(rows, i);
        out.frames
            .push(observation(rgb, previous, previous_action).into());
        out.labels.push(r.state.oracle_action as usize);
    }
    Ok(out)
}

/// The supervised baseline: cross-entropy on the render stage's train-split labels, at most
/// `episodes` epochs, early-stopped on the val split; the best epoch's weights are the model.
#[allow(clippy::too_many_arguments)]
fn train_supervised(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    eval_sets: &[EvalSet],
    progress: &Progress,
    dir: &StageDir,
    log: &mut TrainingLog,
) -> Result<u64, StageError> {
    let seed = ctx.pipeline.config.seed;
    let ae = |e: crate::agent::AgentError| StageError::input(name, e);
    let actions = ActionSet::from_config(&sim.microscope).len();
    let net_cfg = NetConfig::for_stage(cfg, ren.resolution, actions);
    progress.note(&format!("network precision {}", net_cfg.precision.name()));
    let action_set = ActionSet::from_config(&sim.microscope);
    let split = |s: Split| -> Result<LabelledFrames, StageError> {
        let rows = ctx
            .read_frames(name, &cfg.inputs[1], s, &action_set)?
            .ok_or_else(|| {
                StageError::input(
                    name,
                    format!(
                        "a supervised agent needs the render stage's {} split, and {} has none",
                        s.name(),
                        cfg.inputs[1]
                    ),
                )
            })?;
        labelled_frames(name, &rows, cfg.network.previous_action)
    };
    let (train, val) = (split(Split::Train)?, split(Split::Val)?);
    progress.note(&format!(
        "{} train frames, {} val frames (oracle labels)",
        train.frames.len(),
        val.frames.len()
    ));
    let init = derive_seed(seed, "net-init", 0);
    let mut net = QNet::new(net_cfg.clone(), init).map_err(&ae)?;
    let mut best = QNet::new(net_cfg, init).map_err(&ae)?;
    let mut opt = net
        .adam(AdamConfig {
            lr: cfg.learning_rate,
            ..AdamConfig::default()
        })
        .map_err(&ae)?;
    let run = SupervisedRun {
        max_epochs: cfg.episodes,
        patience: cfg.early_stopping_patience.unwrap_or(3),
        batch_size: cfg.batch_size,
        max_grad_norm: Some(cfg.max_grad_norm),
        seed: derive_seed(seed, "supervised", 0),
    };
    let train_eval = eval_sets.iter().find(|s| s.split == Split::Train);
    let _reuse = crate::memory::ReuseLargeBlocks::start();
    let epochs = supervised::train(
        &mut net,
        &mut best,
        &mut opt,
        &train,
        &val,
        run,
        &mut |e, net| {
            progress.inc(1);
            // The train split's accuracy on the same frames the DQN's log uses.
            if let Some(set) = train_eval {
                let sub = LabelledFrames {
                    frames: set.frames.clone(),
                    labels: set.oracle.clone(),
                };
                let (accuracy, loss) = sub.score(net)?;
                log.evals.push(EvalRow {
                    episode: e.epoch - 1,
                    split: Split::Train,
                    accuracy_vs_oracle: accuracy,
                    loss: Some(loss),
                });
            }
            log.evals.push(EvalRow {
                episode: e.epoch - 1,
                split: Split::Val,
                accuracy_vs_oracle: e.val_accuracy,
                loss: Some(e.val_loss),
            });
            progress.note(&format!(
                "epoch {}: train cross-entropy {:.4}, val accuracy {:.1}%, val cross-entropy {:.4}",
                e.epoch,
                e.train_loss,
                100.0 * e.val_accuracy,
                e.val_loss
            ));
            Ok(())
        },
    )
    .map_err(&ae)?;
    let best_epoch = epochs
        .iter()
        .fold(None::<&supervised::Epoch>, |b, e| match b {
            Some(b) if b.val_accuracy >= e.val_accuracy => Some(b),
            _ => Some(e),
        });
    if let Some(b) = best_epoch {
        progress.note(&format!(
            "kept epoch {} of {} (val accuracy {:.1}%)",
            b.epoch,
            epochs.len(),
            100.0 * b.val_accuracy
        ));
    }
    best.save(&dir.file("model.safetensors")?, None)
        .map_err(&ae)?;
    Ok(epochs.len() as u64)
}
