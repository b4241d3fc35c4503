//! The `train` stage: the paper's CNN-DQN (Algorithm 1, [`crate::agent::dqn::Trainer`]), the
//! supervised baseline ([`crate::agent::supervised::Trainer`]) or tabular Q-learning (Eq. 10,
//! [`crate::agent::tabular::Trainer`]), trained online against the simulated scene, with
//! periodic evaluation on the render stage's labelled frames. This file reads the inputs, hands
//! the trainer its hooks (progress, the train split on demand, the fault-injection point) and
//! writes what it returns; the trainers run the learning.
//!
//! Scenes: training episodes come from their own seed stream
//! ([`crate::agent::training_scene::SCENE_STREAM`]), disjoint from the dataset episodes, so no
//! val or test scene is ever trained on.

use super::{StageContext, StageError, StageSummary};
use crate::agent::checkpoint::Checkpoints;
use crate::agent::dqn::{self, eval_episodes, eval_set, EvalSet};
use crate::agent::supervised::{self, LabelledFrames};
use crate::agent::tabular;
use crate::agent::training::{TrainError, TrainingHooks};
use crate::agent::training_scene::TrainingScene;
use crate::dataset::{FrameRecord, Split};
use crate::pipeline::config::{AgentKind, TrainConfig};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::scene::ActionSet;
use crate::store::{StageDir, TrainRecord};

/// Fault injection for tests: when this environment variable is set, a DQN train stage aborts
/// the process right after writing its first checkpoint, as a crash or a kill would.
pub const FAULT_ABORT_AFTER_CHECKPOINT: &str = "FOVEA_FAULT_ABORT_AFTER_CHECKPOINT";

/// The checkpoints of train stage `name`, kept beside its output folder.
fn checkpoints(ctx: &StageContext, name: &str) -> Checkpoints {
    Checkpoints::new(&ctx.outputs().datasets(), name)
}

/// What a checkpoint must match to be resumed from: the seeds, the fovea version and the
/// resolved configurations of this stage and its two inputs. Not the thread count (it changes
/// only floating-point summation order) and not unrelated stages.
fn resume_key(ctx: &StageContext, name: &str, cfg: &TrainConfig) -> String {
    let p = ctx.pipeline;
    let mut parts = serde_json::json!({
        "seed": p.config.seed,
        "version": env!("CARGO_PKG_VERSION"),
        "stage": p.stage_hash(name),
        "inputs": cfg.inputs.iter().map(|i| p.stage_hash(i)).collect::<Vec<_>>(),
    });
    if let Some(t) = p.config.training_seed {
        parts["training_seed"] = t.into();
    }
    blake3::hash(parts.to_string().as_bytes())
        .to_hex()
        .to_string()
}

/// What the trainers see of the stage.
struct Hooks<'a> {
    ctx: &'a StageContext<'a>,
    name: &'a str,
    cfg: &'a TrainConfig,
    progress: Progress,
}

impl TrainingHooks for Hooks<'_> {
    type Error = StageError;

    fn note(&self, message: &str) {
        self.progress.note(message);
    }

    fn advance(&self, n: u64) {
        self.progress.inc(n);
    }

    fn train_frames(&self) -> Result<Vec<FrameRecord>, StageError> {
        let render = &self.cfg.inputs[1];
        read_frames(self, Split::Train)?
            .ok_or_else(|| StageError::input(self.name, format!("{render} has no train split")))
    }

    fn checkpoint_written(&self) {
        if std::env::var_os(FAULT_ABORT_AFTER_CHECKPOINT).is_some() {
            eprintln!(
                "{}: {FAULT_ABORT_AFTER_CHECKPOINT} is set: aborting after the checkpoint",
                self.name
            );
            std::process::abort();
        }
    }
}

/// Split `split` of the render stage, images included (None: it has none).
fn read_frames(hooks: &Hooks, split: Split) -> Result<Option<Vec<FrameRecord>>, StageError> {
    let (ctx, cfg) = (hooks.ctx, hooks.cfg);
    let sim = ctx.scene_inputs(hooks.name, &cfg.inputs)?.0;
    let actions = ActionSet::from_config(&sim.microscope);
    ctx.read_frames(hooks.name, &cfg.inputs[1], split, &actions)
}

/// A trainer's error as the stage reports it: the learner's under the stage's name, a hook's
/// as it was.
fn stage_error(name: &str, e: TrainError<StageError>) -> StageError {
    match e {
        TrainError::Hook(e) => e,
        learner => StageError::failed(name, learner),
    }
}

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
) -> Result<StageSummary, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let scene = TrainingScene::new(sim, ren, ctx.pipeline.config.seed);
    let dir = ctx.outputs().begin_stage(name, None, ctx.force)?;
    let eval_sets = read_eval_sets(ctx, name, cfg, &render_stage)?;
    let hooks = Hooks {
        ctx,
        name,
        cfg,
        progress: Progress::new(name, cfg.episodes as u64, "episodes", ctx.quiet),
    };
    let (rows, record) = match cfg.agent {
        AgentKind::Dqn => train_dqn(&hooks, scene, &eval_sets, &dir)?,
        AgentKind::Tabular => train_tabular(&hooks, scene, &dir)?,
        AgentKind::Supervised => train_supervised(&hooks, scene, &eval_sets, &dir)?,
    };
    let wall_s = hooks.progress.elapsed_s();
    hooks.progress.finish();
    let mut manifest = ctx.manifest(name, StageKind::Train, rows, wall_s);
    manifest.train = record;
    let out = dir.commit(manifest)?;
    // The finished output supersedes any checkpoint.
    checkpoints(ctx, name)
        .clear()
        .map_err(|e| StageError::failed(name, e))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Train,
        dir: out,
        rows,
        wall_s,
    })
}

/// The periodic evaluations' labelled frames from render's train and val splits: the rows are
/// picked from the states (read without images), and only theirs are read.
fn read_eval_sets(
    ctx: &StageContext,
    name: &str,
    cfg: &TrainConfig,
    render_stage: &str,
) -> Result<Vec<EvalSet>, StageError> {
    let sim = ctx.scene_inputs(name, &cfg.inputs)?.0;
    let actions = ActionSet::from_config(&sim.microscope);
    let mut eval_sets = Vec::new();
    for split in [Split::Train, Split::Val] {
        if let Some(states) = ctx.read_states(name, render_stage, split, &actions)? {
            let picked = eval_episodes(&states, |s| s.episode, cfg.eval_frames);
            let rows = ctx
                .read_frame_ranges(name, render_stage, split, &actions, &picked)?
                .unwrap_or_default();
            let with_previous = cfg.network.previous_action;
            eval_sets.push(
                eval_set(split, &rows, with_previous).map_err(|e| StageError::input(name, e))?,
            );
        }
    }
    Ok(eval_sets)
}

/// The DQN: resumed from a checkpoint where one fits, trained, its model, target network and
/// logs written.
fn train_dqn(
    hooks: &Hooks,
    scene: TrainingScene,
    eval_sets: &[EvalSet],
    dir: &StageDir,
) -> Result<(u64, TrainRecord), StageError> {
    let (ctx, name, cfg) = (hooks.ctx, hooks.name, hooks.cfg);
    let trained = dqn::Trainer {
        cfg,
        scene,
        eval_sets,
        seed: ctx.pipeline.training_seed(),
        checkpoints: &checkpoints(ctx, name),
        resume_key: &resume_key(ctx, name, cfg),
        start_over: ctx.force,
        pool: ctx.pool,
    }
    .run(hooks)
    .map_err(|e| stage_error(name, e))?;
    let ae = |e: crate::agent::AgentError| StageError::failed(name, e);
    let model = dir.file("model.safetensors")?;
    trained
        .model
        .save(&model, trained.model_optimiser.as_ref())
        .map_err(ae)?;
    trained
        .target
        .save(&dir.file("target.safetensors")?, None)
        .map_err(ae)?;
    write_log(name, &trained.log, dir)?;
    let record = TrainRecord {
        precision: Some(trained.precision),
        lost_marker_penalty_mm: Some(cfg.lost_marker_penalty_mm(scene.sim)),
        model_after_episodes: trained.selected.map(|m| m.episodes_done),
        model_val_accuracy: trained.selected.map(|m| m.val_accuracy),
    };
    Ok((trained.env_steps, record))
}

/// Tabular Q-learning: the table (with its bins) and the episode log written.
fn train_tabular(
    hooks: &Hooks,
    scene: TrainingScene,
    dir: &StageDir,
) -> Result<(u64, TrainRecord), StageError> {
    let (name, cfg) = (hooks.name, hooks.cfg);
    let te = |e: tabular::TabularError| StageError::failed(name, e);
    let trained = tabular::Trainer {
        cfg,
        scene,
        seed: hooks.ctx.pipeline.training_seed(),
    }
    .run(hooks)
    .map_err(te)?;
    trained
        .q
        .save_json(&dir.file("q_table.json")?, Some(&trained.bins))
        .map_err(te)?;
    write_log(name, &trained.log, dir)?;
    let record = TrainRecord {
        lost_marker_penalty_mm: Some(cfg.lost_marker_penalty_mm(scene.sim)),
        ..TrainRecord::default()
    };
    Ok((trained.env_steps, record))
}

/// The supervised baseline: render's train and val splits read and labelled, the best epoch's
/// model and the logs written.
fn train_supervised(
    hooks: &Hooks,
    scene: TrainingScene,
    eval_sets: &[EvalSet],
    dir: &StageDir,
) -> Result<(u64, TrainRecord), StageError> {
    let (ctx, name, cfg) = (hooks.ctx, hooks.name, hooks.cfg);
    let labelled = |s: Split| -> Result<LabelledFrames, StageError> {
        let rows = read_frames(hooks, s)?.ok_or_else(|| {
            let render = &cfg.inputs[1];
            let s = s.name();
            StageError::input(
                name,
                format!(
                    "a supervised agent needs the render stage's {s} split, and {render} has none"
                ),
            )
        })?;
        LabelledFrames::of_rows(&rows, cfg.network.previous_action)
            .map_err(|e| StageError::input(name, e))
    };
    let trained = supervised::Trainer {
        cfg,
        resolution: scene.ren.resolution,
        actions: ActionSet::from_config(&scene.sim.microscope).len(),
        train: labelled(Split::Train)?,
        val: labelled(Split::Val)?,
        eval_sets,
        seed: ctx.pipeline.training_seed(),
    }
    .run(hooks)
    .map_err(|e| StageError::failed(name, e))?;
    trained
        .model
        .save(&dir.file("model.safetensors")?, None)
        .map_err(|e| StageError::failed(name, e))?;
    write_log(name, &trained.log, dir)?;
    let record = TrainRecord {
        precision: Some(trained.precision),
        ..TrainRecord::default()
    };
    Ok((trained.epochs, record))
}

/// The training logs (`episodes.csv`, `eval.csv`, and `steps.csv` where steps were logged).
fn write_log(
    name: &str,
    log: &crate::agent::log::TrainingLog,
    dir: &StageDir,
) -> Result<(), StageError> {
    log.write(dir.partial())
        .map_err(|e| StageError::failed(name, e))
}
