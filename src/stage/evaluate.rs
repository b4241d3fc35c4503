//! The `evaluate` stage: every named policy (trained agents and baselines, see
//! `evaluation::policy`) plays the same held-out test scenes in closed loop, then labels the
//! render stage's test frames open loop; the stage writes `metrics.json` and
//! `predictions.parquet` (both documented in `datasets/README.md`).
//!
//! Test scenes: episodes `0..episodes` of the online environment seeded from their own stream,
//! `derive_seed(seed, "evaluate-scenes", 0)`: never a training scene (`train-scenes`) nor a
//! dataset episode. Every policy sees the same scenes: the instrument's and the eye's motion
//! come from the scene's own random stream, which the microscope's actions never draw from, so
//! two policies face identical instrument motion until one of them loses the marker.
//!
//! Determinism: (policy, episode) pairs run in parallel on the stage pool and are collected in
//! order; the random policy draws from `evaluate-random-<name>` per episode, the bootstrap from
//! `evaluate-bootstrap`. So the same pipeline gives the same files for the same thread count
//! (the Q-network's parallel kernels may sum in another order under another thread count).

use super::{StageContext, StageError, StageSummary};
use crate::agent::tabular::TabularQ;
use crate::agent::{NetConfig, QNet};
use crate::dataset::{atomic::write_file, PixelLabels, Split, StateRecord};
use crate::env::Environment;
use crate::evaluation::blocks::{
    accuracy_by_epsilon, episode_groups, epsilon_grid, intervals, measure as measure_block, Rule,
};
use crate::evaluation::control::{control_metrics, recentre_steps, EpisodeTrace, StateAfter};
use crate::evaluation::marker::{locate_marker, Localisation};
use crate::evaluation::metrics_json::{
    calibration_json, ci95_json, classification_json, control_json, definitions, localisation_json,
    LABEL,
};
use crate::evaluation::policy::{Agent, Decision, Memory, View};
use crate::evaluation::predictions::{write_predictions, Mode, PredictionRow};
use crate::evaluation::regret::{predicted_distances_mm, regrets_mm};
use crate::evaluation::servo::{Calibration, ServoLaw};
use crate::evaluation::stats::{interval95, paired, resamples};
use crate::evaluation::unambiguous;
use crate::pipeline::config::{
    EvaluateConfig, PolicyKind, RenderConfig, SimulateConfig, StageConfig,
};
use crate::pipeline::StageKind;
use crate::progress::Progress;
use crate::render::decode_png;
use crate::render::pinhole;
use crate::rng::{derive_seed, episode_rng};
use crate::scene::ActionSet;
use crate::store::Manifest;
use rayon::prelude::*;
use serde_json::{json, Map, Value};

/// The seed stream of the closed-loop test scenes.
pub(crate) const SCENE_STREAM: &str = "evaluate-scenes";

/// Points of the near-optimal accuracy curve, epsilon from 0 to half a pixel.
const EPSILON_POINTS: usize = 21;

/// The control metrics that get a paired difference between a learned policy and a baseline,
/// and whether a ratio is reported too (for the centring errors, which the goal states as a
/// multiple of the oracle's).
const PAIRED: [(&str, bool); 4] = [
    ("centring_error_mm_budget_mean", true),
    ("centring_error_mm_mean", true),
    ("within_tolerance_fraction", false),
    ("in_view_fraction", false),
];

/// One policy's control metrics on all episodes and on each resample (same resamples for all).
type ControlSamples = (
    Vec<(&'static str, Option<f64>)>,
    Vec<Vec<(&'static str, Option<f64>)>>,
);

/// `{metric: {difference, ci95[, ratio, ratio_ci95]}}` of policy `a` minus policy `b`.
fn paired_json_of(a: &ControlSamples, b: &ControlSamples) -> Value {
    let get = |m: &[(&'static str, Option<f64>)], key: &str| {
        m.iter().find(|(k, _)| *k == key).and_then(|(_, v)| *v)
    };
    let mut out = Map::new();
    for (key, with_ratio) in PAIRED {
        let (pa, pb) = (get(&a.0, key), get(&b.0, key));
        let ra: Vec<Option<f64>> = a.1.iter().map(|m| get(m, key)).collect();
        let rb: Vec<Option<f64>> = b.1.iter().map(|m| get(m, key)).collect();
        let (d, d_ci) = paired(pa, pb, &ra, &rb, |x, y| x - y);
        let mut entry = json!({"difference": d, "ci95": d_ci});
        if with_ratio {
            let (r, r_ci) = paired(pa, pb, &ra, &rb, |x, y| x / y);
            entry["ratio"] = json!(r);
            entry["ratio_ci95"] = json!(r_ci);
        }
        out.insert(key.to_string(), entry);
    }
    Value::Object(out)
}

/// A named, loaded policy.
pub(crate) struct Policy {
    pub name: String,
    pub agent: Agent,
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
    let calibration = if servo {
        servo_calibration(ctx, name, render_stage, &action_set)?
    } else {
        None
    };
    let stages = &ctx.pipeline.config.stages;
    let mut out = Vec::new();
    for (policy, p) in &cfg.policies {
        let model = || {
            let m = p.model.as_deref().unwrap_or_default();
            match stages.get(m) {
                Some(StageConfig::Train(t)) => Ok((m, t, ctx.dataset_dir(m))),
                _ => Err(StageError::input(
                    name,
                    format!("policy {policy}: model {m:?} is not a train stage"),
                )),
            }
        };
        let agent = match p.kind {
            PolicyKind::Dqn | PolicyKind::Supervised => {
                let (m, t, dir) = model()?;
                // The model runs in the precision it was trained in (its manifest says which).
                let mut net_cfg = NetConfig::for_stage(t, ren.resolution, actions);
                let trained = Manifest::read(&dir).ok().and_then(|m| m.train.precision);
                if let Some(p) = trained {
                    net_cfg.precision = p;
                }
                let path = dir.join("model.safetensors");
                let (net, _) = QNet::load(net_cfg, &path).map_err(|e| {
                    StageError::input(
                        name,
                        format!("policy {policy}: the model of train stage {m}: {e}"),
                    )
                })?;
                if p.kind == PolicyKind::Supervised {
                    Agent::Supervised(net)
                } else {
                    Agent::Dqn(net)
                }
            }
            PolicyKind::Tabular => {
                let (m, _, dir) = model()?;
                let (q, bins) = TabularQ::load_json(&dir.join("q_table.json")).map_err(|e| {
                    StageError::input(
                        name,
                        format!("policy {policy}: the Q-table of train stage {m}: {e}"),
                    )
                })?;
                let bins = bins.ok_or_else(|| {
                    StageError::input(name, format!("policy {policy}: {m}'s Q-table has no bins"))
                })?;
                if q.n_actions() != actions {
                    return Err(StageError::input(
                        name,
                        format!(
                            "policy {policy}: {m}'s Q-table has {} actions, the scene {actions}",
                            q.n_actions()
                        ),
                    ));
                }
                Agent::Tabular(q, bins)
            }
            PolicyKind::VisualServo => {
                let gain = p.gain.unwrap_or(1.0);
                match calibration {
                    Some(c) => Agent::VisualServo(ServoLaw::calibrated(gain, &c), Some(c)),
                    None => Agent::VisualServo(
                        ServoLaw::new(
                            gain,
                            pinhole(ren, &sim.microscope).focal_px,
                            sim.microscope.working_distance_mm,
                        ),
                        None,
                    ),
                }
            }
            PolicyKind::Random => Agent::Random,
            PolicyKind::Oracle => Agent::Oracle,
        };
        out.push(Policy {
            name: policy.clone(),
            agent,
        });
    }
    Ok(out)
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
        let found = ctx.pool.install(|| {
            recs.par_iter()
                .filter(|r| r.state.marker_visible)
                .map(|r| {
                    let rgb = decode_png(&r.png).map_err(|e| {
                        StageError::input(
                            name,
                            format!("train split, episode {}: {e}", r.state.episode),
                        )
                    })?;
                    let c = 0.5 * r.resolution as f64;
                    Ok(locate_marker(&rgb, r.resolution).map(|f| {
                        let [u, v] = f.centre();
                        let (m, o) = (r.state.marker_mm, r.state.fov_centre_mm);
                        ([u - c, v - c], [m[0] - o[0], m[1] - o[1]])
                    }))
                })
                .collect::<Result<Vec<_>, StageError>>()
        })?;
        samples.extend(found.into_iter().flatten());
    }
    Ok(Calibration::fit(&samples))
}

/// Distance of the marker's projected centre from the image centre, px.
fn error_px(pixels: &PixelLabels, resolution: u32) -> f64 {
    let c = resolution as f64 / 2.0;
    ((pixels.marker_u_px - c).powi(2) + (pixels.marker_v_px - c).powi(2)).sqrt()
}

/// The row of one decision on one frame.
fn row(
    mode: Mode,
    policy: &str,
    actions: &ActionSet,
    state: &StateRecord,
    pixels: &PixelLabels,
    resolution: u32,
    d: Decision,
) -> PredictionRow {
    let c = resolution as f64 / 2.0;
    let marker = [state.marker_mm[0], state.marker_mm[1]];
    let predicted = predicted_distances_mm(actions, marker, state.fov_centre_mm);
    PredictionRow {
        mode,
        policy: policy.to_string(),
        episode: state.episode,
        step: state.step,
        label: state.oracle_action,
        action: d.action as u8,
        scores: d.scores,
        margins: d.margins,
        q_values: d.q_values,
        action_regrets_mm: regrets_mm(&predicted),
        offset_mm: [
            state.marker_mm[0] - state.fov_centre_mm[0],
            state.marker_mm[1] - state.fov_centre_mm[1],
        ],
        offset_px: [pixels.marker_u_px - c, pixels.marker_v_px - c],
        centring_error_mm: state.centring_error_mm,
        centring_error_px: error_px(pixels, resolution),
        in_view: state.marker_visible,
        reward: None,
        terminated: None,
    }
}

/// The test scene: the simulate stage's scene with the evaluation's step limit.
struct Scene<'a> {
    sim: SimulateConfig,
    ren: &'a RenderConfig,
    actions: ActionSet,
    seed: u64,
    tolerance_mm: f64,
}

/// Plays test episode `episode` with `policy` from its first frame to its end.
fn play(
    scene: &Scene,
    policy: &Policy,
    episode: u32,
    pipeline_seed: u64,
) -> crate::agent::Result<(Vec<PredictionRow>, EpisodeTrace)> {
    let res = scene.ren.resolution;
    let mut env = Environment::new(&scene.sim, scene.ren, scene.seed);
    let mut rgb = env.reset(episode, Split::Test).rgb;
    let first = env
        .observed()
        .cloned()
        .expect("reset() observes the first frame");
    let (mut state, mut pixels) = (first.state, first.pixels);
    let stream = format!("evaluate-random-{}", policy.name);
    let mut memory = Memory::new(episode_rng(pipeline_seed, &stream, episode as u64));
    let mut rows = Vec::new();
    let mut states = Vec::new();
    let mut moves = Vec::new();
    let mut previous_action = None;
    let mut last_move = env.last_quick_move_s();
    let duration = scene.sim.instrument.quick_move_duration_s;
    let lost = loop {
        let view = View {
            rgb: &rgb,
            resolution: res,
            state: &state,
            pixels: &pixels,
            previous_action,
        };
        let d = policy.agent.decide(&scene.actions, &view, &mut memory)?;
        previous_action = Some(d.action);
        let s = env.step(d.action);
        let mut r = row(
            Mode::ClosedLoop,
            &policy.name,
            &scene.actions,
            &state,
            &pixels,
            res,
            d,
        );
        r.reward = Some(s.reward);
        r.terminated = Some(s.terminated);
        rows.push(r);
        states.push(StateAfter {
            time_s: s.info.state.time_s,
            error_mm: s.info.state.centring_error_mm,
            error_px: error_px(&s.info.pixels, res),
            in_view: s.info.state.marker_visible,
            retina_contact: s.info.retina_contact,
        });
        let now = env.last_quick_move_s();
        if now != last_move {
            if let Some(t0) = now {
                moves.push((states.len() - 1, t0 + duration));
            }
            last_move = now;
        }
        if s.terminated || s.truncated {
            break s.terminated;
        }
        state = s.info.state;
        pixels = s.info.pixels;
        rgb = s.observation.rgb;
    };
    let recentres = moves
        .iter()
        .map(|&(i, end)| recentre_steps(&states, i, end, scene.tolerance_mm))
        .collect();
    let trace = EpisodeTrace {
        budget_steps: scene.sim.steps_per_episode,
        states,
        lost,
        recentres,
    };
    Ok((rows, trace))
}

/// The render stage's test split, in file order (episodes in step order), images still PNG:
/// each episode is decoded only while the policies label it.
fn open_loop_frames(
    ctx: &StageContext,
    name: &str,
    render_stage: &str,
    actions: &ActionSet,
) -> Result<Vec<crate::dataset::FrameRecord>, StageError> {
    let path = ctx.dataset_dir(render_stage).join("test.parquet");
    ctx.read_frames(name, render_stage, Split::Test, actions)?
        .ok_or_else(|| {
            StageError::input(
                name,
                format!(
                    "{} is missing: run the render stage {render_stage} first",
                    path.display()
                ),
            )
        })
}

/// Every policy's decisions on the open-loop frames (one row list per policy), episode by
/// episode: an episode's frames are decoded once, labelled by every policy and dropped, so
/// memory holds one episode's images, not the split's. With `localise`, also how well the
/// visual servo's detector locates the marker on them. Runs on the caller's pool.
fn label_frames(
    name: &str,
    recs: &[crate::dataset::FrameRecord],
    policies: &[Policy],
    actions: &ActionSet,
    pipeline_seed: u64,
    localise: bool,
) -> Result<(Vec<Vec<PredictionRow>>, Localisation), StageError> {
    let mut rows: Vec<Vec<PredictionRow>> = policies
        .iter()
        .map(|_| Vec::with_capacity(recs.len()))
        .collect();
    let mut localisation = Localisation::default();
    for range in crate::dataset::episode_ranges(recs, |r| r.state.episode) {
        let ep = recs[range.start].state.episode;
        let eps = &recs[range];
        let rgb = eps
            .par_iter()
            .map(|r| decode_png(&r.png))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| StageError::input(name, format!("test split, episode {ep}: {e}")))?;
        let views: Vec<View> = eps
            .iter()
            .zip(&rgb)
            .enumerate()
            .map(|(i, (r, rgb))| View {
                rgb,
                resolution: r.resolution,
                state: &r.state,
                pixels: &r.pixels,
                previous_action: crate::agent::observation::previous_action(eps, i),
            })
            .collect();
        if localise {
            let fixes: Vec<_> = views
                .par_iter()
                .map(|v| {
                    v.state
                        .marker_visible
                        .then(|| locate_marker(v.rgb, v.resolution))
                })
                .collect();
            for (v, fix) in views.iter().zip(fixes) {
                if let Some(fix) = fix {
                    let label = [v.pixels.marker_u_px, v.pixels.marker_v_px];
                    localisation.add(fix.as_ref(), label);
                }
            }
        }
        for (policy, out) in policies.iter().zip(rows.iter_mut()) {
            let stream = format!("evaluate-random-open-loop-{}", policy.name);
            let mut memory = Memory::new(episode_rng(pipeline_seed, &stream, ep as u64));
            let decisions = policy
                .agent
                .decide_all(actions, &views, &mut memory)
                .map_err(|e| StageError::input(name, e))?;
            for (v, d) in views.iter().zip(decisions) {
                out.push(row(
                    Mode::OpenLoop,
                    &policy.name,
                    actions,
                    v.state,
                    v.pixels,
                    v.resolution,
                    d,
                ));
            }
        }
    }
    Ok((rows, localisation))
}

/// The classification block of some rows under `rule`, with its 95% intervals when
/// `resamples` are given (over the episode `groups` of the rows), or null when there are none.
fn classification_of(
    rows: &[&PredictionRow],
    names: &[String],
    rule: Rule,
    resamples: Option<&[Vec<usize>]>,
) -> Value {
    let Some(c) = measure_block(rows, names.len(), rule, true) else {
        return Value::Null;
    };
    let mut block = classification_json(&c, names);
    if let (Some(r), Some(map)) = (resamples, block.as_object_mut()) {
        let ci = intervals(&episode_groups(rows), r, names.len(), rule);
        map.insert("ci95".into(), ci95_json(&ci));
    }
    block
}

pub(crate) fn run(
    ctx: &StageContext,
    name: &str,
    cfg: &EvaluateConfig,
) -> Result<StageSummary, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let policies = load_policies(ctx, name, cfg, sim, ren, &render_stage)?;
    let dir = ctx.outputs().begin_stage(name, None, ctx.force)?;
    let progress = Progress::new(
        name,
        policies.len() as u64 * cfg.episodes as u64,
        "episodes",
        ctx.quiet,
    );
    let written = measure(ctx, name, cfg, &policies, &progress, |f| Ok(dir.file(f)?))?;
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

/// Plays `policies` on the test scenes of evaluate stage `name`, labels the render stage's
/// test frames with them, and writes `metrics.json` and `predictions.parquet` at the paths
/// `file` gives for those names; returns the number of prediction rows. The stage's run and
/// `gym::evaluate` (a policy from outside fovea) both measure through here, so they write the
/// same files by the same code.
pub(crate) fn measure(
    ctx: &StageContext,
    name: &str,
    cfg: &EvaluateConfig,
    policies: &[Policy],
    progress: &Progress,
    file: impl Fn(&str) -> Result<std::path::PathBuf, StageError>,
) -> Result<u64, StageError> {
    let (sim, ren, render_stage) = ctx.scene_inputs(name, &cfg.inputs)?;
    let seed = ctx.pipeline.config.seed;
    let scene = Scene {
        sim: SimulateConfig {
            steps_per_episode: cfg.steps_per_episode,
            ..sim.clone()
        },
        ren,
        actions: ActionSet::from_config(&sim.microscope),
        seed: derive_seed(seed, SCENE_STREAM, 0),
        tolerance_mm: cfg.tolerance_mm,
    };
    let names = scene.actions.names();

    // Closed loop: every (policy, episode) pair, in parallel, collected in order.
    let pairs: Vec<(usize, u32)> = (0..policies.len())
        .flat_map(|p| (0..cfg.episodes).map(move |e| (p, e)))
        .collect();
    let played = ctx.pool.install(|| {
        pairs
            .par_iter()
            .map(|&(p, e)| {
                let out = play(&scene, &policies[p], e, seed);
                progress.inc(1);
                out
            })
            .collect::<Vec<_>>()
    });
    let mut closed_rows: Vec<Vec<PredictionRow>> = vec![Vec::new(); policies.len()];
    let mut traces: Vec<Vec<EpisodeTrace>> = vec![Vec::new(); policies.len()];
    for (&(p, _), out) in pairs.iter().zip(played) {
        let (rows, trace) = out.map_err(|e| StageError::input(name, e))?;
        closed_rows[p].extend(rows);
        traces[p].push(trace);
    }

    // Open loop on the render stage's test frames.
    let mut open_rows: Vec<Vec<PredictionRow>> = vec![Vec::new(); policies.len()];
    let calibration = policies.iter().find_map(|p| match &p.agent {
        Agent::VisualServo(_, c) => Some(*c),
        _ => None,
    });
    let mut localisation = None;
    if cfg.open_loop {
        let frames = open_loop_frames(ctx, name, &render_stage, &scene.actions)?;
        if !frames.is_empty() {
            let localise = calibration.is_some();
            let (rows, l) = ctx.pool.install(|| {
                label_frames(name, &frames, policies, &scene.actions, seed, localise)
            })?;
            open_rows = rows;
            localisation = localise.then_some(l);
        }
    }

    // Metrics. Closed loop: bootstrap resamples of the test scenes, shared by every policy (a
    // paired bootstrap); open loop: of the render test split's episodes, likewise shared.
    let boot = resamples(
        cfg.episodes as usize,
        cfg.bootstrap_resamples as usize,
        &mut episode_rng(seed, "evaluate-bootstrap", 0),
    );
    let open_episodes = open_rows
        .iter()
        .map(|rows| episode_groups(&rows.iter().collect::<Vec<_>>()).len())
        .max()
        .unwrap_or(0);
    let open_boot = resamples(
        open_episodes,
        cfg.bootstrap_resamples as usize,
        &mut episode_rng(seed, "evaluate-bootstrap-open-loop", 0),
    );
    let strict = Rule::Strict;
    let near = Rule::NearOptimal {
        epsilon_mm: cfg.near_optimal_epsilon_mm,
    };
    // The accuracy-against-epsilon curve runs from 0 to half a pixel at the retina plane (the
    // image scale there: working distance / focal length).
    let half_pixel_mm =
        0.5 * sim.microscope.working_distance_mm / pinhole(ren, &sim.microscope).focal_px;
    let epsilons = epsilon_grid(half_pixel_mm, EPSILON_POINTS);
    let curve = |rows: &[&PredictionRow]| {
        json!({
            "epsilon_mm": epsilons,
            "accuracy": accuracy_by_epsilon(rows, &epsilons),
        })
    };
    let mut policies_json = Map::new();
    let mut open_json = Map::new();
    let mut controls = Vec::with_capacity(policies.len());
    for (p, policy) in policies.iter().enumerate() {
        let all: Vec<&EpisodeTrace> = traces[p].iter().collect();
        let control = control_metrics(&all, cfg.tolerance_mm);
        let per_resample: Vec<Vec<(&'static str, Option<f64>)>> = ctx.pool.install(|| {
            boot.par_iter()
                .map(|idx| {
                    let eps: Vec<&EpisodeTrace> = idx.iter().map(|&i| &traces[p][i]).collect();
                    control_metrics(&eps, cfg.tolerance_mm).interval_metrics()
                })
                .collect()
        });
        let ci: Vec<(&'static str, Option<[f64; 2]>)> = control
            .interval_metrics()
            .iter()
            .enumerate()
            .map(|(k, (key, _))| (*key, interval95(per_resample.iter().map(|m| m[k].1))))
            .collect();
        let clear = |r: &&PredictionRow| {
            r.in_view
                && unambiguous(
                    r.offset_mm,
                    cfg.unambiguous_min_error_mm,
                    cfg.unambiguous_axis_ratio,
                )
        };
        let closed: Vec<&PredictionRow> = closed_rows[p].iter().collect();
        let closed_clear: Vec<&PredictionRow> = closed.iter().copied().filter(clear).collect();
        let (classification, near_optimal) = ctx.pool.install(|| {
            (
                classification_of(&closed, &names, strict, Some(&boot)),
                classification_of(&closed, &names, near, Some(&boot)),
            )
        });
        policies_json.insert(
            policy.name.clone(),
            json!({
                "kind": policy.agent.kind_name(),
                "classification": classification,
                "classification_unambiguous": classification_of(&closed_clear, &names, strict, None),
                "classification_near_optimal": near_optimal,
                "near_optimal_accuracy_by_epsilon": curve(&closed),
                "control": control_json(&control, cfg.tolerance_mm, &ci),
            }),
        );
        controls.push((control.interval_metrics(), per_resample));
        if !open_rows[p].is_empty() {
            let open: Vec<&PredictionRow> = open_rows[p].iter().collect();
            let open_clear: Vec<&PredictionRow> = open.iter().copied().filter(clear).collect();
            let (classification, near_optimal) = ctx.pool.install(|| {
                (
                    classification_of(&open, &names, strict, Some(&open_boot)),
                    classification_of(&open, &names, near, Some(&open_boot)),
                )
            });
            open_json.insert(
                policy.name.clone(),
                json!({
                    "classification": classification,
                    "classification_unambiguous": classification_of(&open_clear, &names, strict, None),
                    "classification_near_optimal": near_optimal,
                    "near_optimal_accuracy_by_epsilon": curve(&open),
                }),
            );
        }
    }

    // Each learned policy against each baseline, on the same resampled scenes.
    let mut paired_json = Map::new();
    for (l, learned) in policies.iter().enumerate() {
        if !learned.agent.is_learned() {
            continue;
        }
        let mut versus = Map::new();
        for (b, baseline) in policies.iter().enumerate() {
            if baseline.agent.is_learned() {
                continue;
            }
            versus.insert(
                baseline.name.clone(),
                paired_json_of(&controls[l], &controls[b]),
            );
        }
        if !versus.is_empty() {
            paired_json.insert(learned.name.clone(), Value::Object(versus));
        }
    }
    let mut metrics = json!({
        "fovea_version": env!("CARGO_PKG_VERSION"),
        "pipeline": ctx.pipeline.config.name,
        "stage": name,
        "config_hash": ctx.pipeline.config_hash(),
        "stage_hash": ctx.pipeline.stage_hash(name),
        "seed": seed,
        "actions": names,
        "label": LABEL,
        "definitions": definitions(),
        "test_scenes": {
            "episodes": cfg.episodes,
            "steps_per_episode": cfg.steps_per_episode,
            "seed_stream": SCENE_STREAM,
            "open_loop_split": format!("{render_stage}/test.parquet"),
        },
        "unambiguous": {
            "min_error_mm": cfg.unambiguous_min_error_mm,
            "axis_ratio": cfg.unambiguous_axis_ratio,
        },
        "near_optimal": {
            "epsilon_mm": cfg.near_optimal_epsilon_mm,
            "half_pixel_mm": half_pixel_mm,
        },
        "bootstrap_resamples": cfg.bootstrap_resamples,
        "policies": policies_json,
        "open_loop": open_json,
        "paired_differences": paired_json,
    });
    // The visual servo's detector and calibration, when one is evaluated.
    if let (Some(c), Some(map)) = (calibration, metrics.as_object_mut()) {
        let train = format!("{render_stage}/train.parquet");
        map.insert(
            "servo_calibration".into(),
            calibration_json(c.as_ref(), &train),
        );
        if let Some(l) = &localisation {
            let test = format!("{render_stage}/test.parquet");
            map.insert("marker_localisation".into(), localisation_json(l, &test));
        }
    }
    let text = serde_json::to_string_pretty(&metrics).map_err(|e| StageError::input(name, e))?;
    write_file(&file("metrics.json")?, format!("{text}\n").as_bytes())?;

    let rows: Vec<PredictionRow> = closed_rows
        .into_iter()
        .flatten()
        .chain(open_rows.into_iter().flatten())
        .collect();
    let written = write_predictions(
        &file("predictions.parquet")?,
        &ctx.meta(name, names.clone()),
        &rows,
    )?;
    Ok(written)
}
