//! The `evaluate` stage: reads its inputs (the train stages' models, the render stage's train
//! split for a visual servo's calibration, its test split (val with `split: val`) for the open
//! loop), records a test opening in the pipeline's test ledger (`store::ledger`), runs
//! [`Evaluation`] (the loop, the test scenes and why the files are deterministic:
//! `evaluation::run`) and writes `metrics.json` and `predictions.parquet` (both documented in
//! `datasets/README.md`).

use super::{StageContext, StageError, StageSummary};
use crate::agent::NetConfig;
use crate::dataset::{FrameRecord, Split};
use crate::evaluation::conditions::Level;
use crate::evaluation::load::{self, TrainedModel};
use crate::evaluation::policy::{Agent, Policy};
use crate::evaluation::servo::Calibration;
use crate::evaluation::{Evaluation, EvaluationError};
use crate::pipeline::conditions::condition_pipeline;
use crate::pipeline::config::{
    EvaluateConfig, PolicyConfig, PolicyKind, RenderConfig, SimulateConfig, StageConfig,
};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::scene::ActionSet;
use crate::store::ledger::{self, TestOpening};
use crate::store::Manifest;

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &EvaluateConfig,
) -> Result<StageSummary, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let policies = load_policies(ctx, name, cfg, sim, ren, &render_stage)?;
    let levels = condition_levels(ctx, name, cfg)?;
    let dir = ctx.outputs().begin_stage(name, None, ctx.force)?;
    // Each policy plays every scene nominally and under each condition level.
    let episodes = policies.len() as u64 * cfg.episodes as u64 * (1 + levels.len() as u64);
    let progress = Progress::new(name, episodes, "episodes", ctx.quiet);
    let actions = ActionSet::from_config(&sim.microscope);
    let test_frames = match cfg.open_loop {
        true => open_loop_frames(
            ctx,
            name,
            &render_stage,
            cfg.split.dataset_split(),
            &actions,
        )?,
        false => Vec::new(),
    };
    let evaluation = Evaluation {
        pipeline: ctx.pipeline,
        stage: name,
        cfg,
        sim,
        ren,
        render_stage: &render_stage,
        levels: &levels,
        pool: ctx.pool,
    };
    if cfg.split.is_test() {
        let opening = TestOpening::now(
            name,
            ctx.pipeline.stage_hash(name),
            "fovea run".into(),
            cfg.episodes,
        );
        ledger::record(&ctx.outputs().test_ledger(), &opening)?;
    }
    let evaluated = evaluation
        .run(&policies, &test_frames, &|| progress.inc(1))
        .map_err(failed(name))?;
    let meta = ctx.meta(name, actions.names());
    let (metrics, predictions) = (dir.file("metrics.json")?, dir.file("predictions.parquet")?);
    let robustness = match levels.is_empty() {
        true => None,
        false => Some(dir.file("robustness.parquet")?),
    };
    let written = evaluated
        .write(&metrics, &predictions, robustness.as_deref(), &meta)
        .map_err(failed(name))?;
    for (file, png) in evaluated.condition_samples() {
        crate::dataset::atomic::write_file(&dir.file(&file)?, png)?;
    }
    let wall_s = progress.elapsed_s();
    progress.finish();
    let out = dir.commit(ctx.manifest(name, StageKind::Evaluate, written, wall_s))?;
    Ok(StageSummary {
        stage: name.to_string(),
        kind: StageKind::Evaluate,
        dir: out,
        rows: written,
        wall_s,
    })
}

/// Every severity level of every held-out condition of evaluate stage `name`, resolved: the
/// simulate and render configurations under it (checked when the pipeline loaded).
fn condition_levels(
    ctx: &StageContext,
    name: &str,
    cfg: &EvaluateConfig,
) -> Result<Vec<Level>, StageError> {
    let mut levels = Vec::new();
    for (condition, settings) in &cfg.conditions {
        for (i, level) in settings.iter().enumerate() {
            let p = condition_pipeline(ctx.pipeline, name, level)
                .map_err(|e| StageError::failed(name, e))?;
            let (sim, ren) = match (p.stage(&cfg.inputs[0]), p.stage(&cfg.inputs[1])) {
                (Some(StageConfig::Simulate(s)), Some(StageConfig::Render(r))) => (s, r),
                _ => {
                    let message =
                        "its first two inputs are no longer a simulate and a render stage";
                    return Err(StageError::input(
                        name,
                        format!("condition {condition}: {message}"),
                    ));
                }
            };
            levels.push(Level {
                condition: condition.clone(),
                severity: i as u32 + 1,
                settings: level.clone(),
                sim: sim.clone(),
                ren: ren.clone(),
            });
        }
    }
    Ok(levels)
}

/// The stage error of an evaluation error of stage `name`.
fn failed(name: &str) -> impl Fn(EvaluationError) -> StageError + '_ {
    move |source| StageError::Evaluation {
        stage: name.to_string(),
        source: Box::new(source),
    }
}

/// Loads every policy: trained agents from their train stage's folder.
fn load_policies(
    ctx: &StageContext,
    name: &str,
    cfg: &EvaluateConfig,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    render_stage: &str,
) -> Result<Vec<Policy>, StageError> {
    let action_set = ActionSet::from_config(&sim.microscope);
    let actions = action_set.len();
    // The servo's calibration, fitted once for every visual_servo policy.
    let servo = cfg
        .policies
        .values()
        .any(|p| p.kind == PolicyKind::VisualServo);
    let calibration = match servo {
        true => servo_calibration(ctx, name, render_stage, &action_set)?,
        false => None,
    };
    let mut out = Vec::new();
    for (policy, p) in &cfg.policies {
        let agent = match p.kind {
            PolicyKind::Dqn | PolicyKind::Supervised => {
                let model = trained_model(ctx, name, policy, p)?;
                let net = net_config(&model, ren.resolution, actions);
                load::network(policy, p.kind, &model, net)
            }
            PolicyKind::Tabular => {
                load::tabular(policy, &trained_model(ctx, name, policy, p)?, actions)
            }
            PolicyKind::VisualServo => Ok(load::visual_servo(p.gain, calibration, sim, ren)),
            PolicyKind::Random => Ok(Agent::Random),
            PolicyKind::Oracle => Ok(Agent::Oracle),
        };
        out.push(Policy {
            name: policy.clone(),
            agent: agent.map_err(failed(name))?,
        });
    }
    Ok(out)
}

/// The model of learned policy `policy` of stage `name`: the train stage it names and that
/// stage's folder.
fn trained_model<'p>(
    ctx: &StageContext<'p>,
    name: &str,
    policy: &str,
    p: &PolicyConfig,
) -> Result<TrainedModel<'p>, StageError> {
    let m = p.model.as_deref().unwrap_or_default();
    let Some(StageConfig::Train(train)) = ctx.pipeline.config.stages.get(m) else {
        return Err(StageError::input(
            name,
            format!("policy {policy}: model {m:?} is not a train stage"),
        ));
    };
    Ok(TrainedModel {
        stage: m.to_string(),
        train,
        dir: ctx.dataset_dir(m),
    })
}

/// The network of `model` for frames of `resolution` and `actions` actions: its train stage's
/// network, in the precision it was trained in.
fn net_config(model: &TrainedModel, resolution: u32, actions: usize) -> NetConfig {
    let mut net_cfg = NetConfig::for_stage(model.train, resolution, actions);
    // The model runs in the precision it was trained in (its manifest says which).
    let trained = Manifest::read(&model.dir)
        .ok()
        .and_then(|m| m.train.precision);
    if let Some(p) = trained {
        net_cfg.precision = p;
    }
    net_cfg
}

/// Rows of the render train split decoded at a time for the servo's calibration (bounds the
/// memory it holds).
const CALIBRATION_CHUNK_ROWS: usize = 1024;

/// The visual servo's calibration (`evaluation::servo`), fitted on every frame of the render
/// stage's train split with the marker in view and located; None when there is no train split
/// or too few such frames.
fn servo_calibration(
    ctx: &StageContext,
    name: &str,
    render_stage: &str,
    actions: &ActionSet,
) -> Result<Option<Calibration>, StageError> {
    let Some(states) = ctx.read_states(name, render_stage, Split::Train, actions)? else {
        return Ok(None);
    };
    let mut samples = Vec::new();
    for start in (0..states.len()).step_by(CALIBRATION_CHUNK_ROWS) {
        let end = (start + CALIBRATION_CHUNK_ROWS).min(states.len());
        if !states[start..end].iter().any(|s| s.marker_visible) {
            continue;
        }
        let chunk = start..end;
        let rows = std::slice::from_ref(&chunk);
        let recs = ctx
            .read_frame_ranges(name, render_stage, Split::Train, actions, rows)?
            .unwrap_or_default();
        let found = ctx.pool.install(|| load::calibration_samples(&recs));
        samples.extend(found.map_err(failed(name))?);
    }
    Ok(Calibration::fit(&samples))
}

/// The render stage's split `split` (the held-out one the stage scores on), in file order
/// (episodes in step order), images still PNG: the evaluation decodes each episode only while
/// the policies label it.
fn open_loop_frames(
    ctx: &StageContext,
    name: &str,
    render_stage: &str,
    split: Split,
    actions: &ActionSet,
) -> Result<Vec<FrameRecord>, StageError> {
    let missing = || EvaluationError::MissingHeldOutSplit {
        path: ctx
            .dataset_dir(render_stage)
            .join(format!("{}.parquet", split.name())),
        render_stage: render_stage.to_string(),
    };
    ctx.read_frames(name, render_stage, split, actions)?
        .ok_or_else(|| failed(name)(missing()))
}
