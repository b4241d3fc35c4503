//! The evaluation loop: every policy plays the same held-out test scenes in closed loop, then
//! labels the render stage's test frames open loop; [`Evaluation::run`] returns the typed
//! metrics (`evaluation::metrics`, assembled in `evaluation::scoring`) and the prediction rows,
//! and [`Evaluated::write`] writes them as `metrics.json` and `predictions.parquet` (both
//! documented in `datasets/README.md`). The evaluate stage and `gym::evaluate` (a policy from
//! outside fovea) both measure through here, so they write the same files by the same code.
//!
//! Test scenes: episodes `0..episodes` of the online environment seeded from their own stream,
//! `derive_seed(seed, SCENE_STREAM, 0)`: never a training scene (`train-scenes`) nor a dataset
//! episode. With `split: val` (development) the scenes come from `VAL_SCENE_STREAM` and the
//! open-loop frames are the render stage's val split instead, so no choice sees the test. Every policy sees the same scenes: the instrument's and the eye's motion come from
//! the scene's own random stream, which the microscope's actions never draw from, so two
//! policies face identical instrument motion until one of them loses the marker.
//!
//! Determinism: (policy, episode) pairs run in parallel on the evaluation's pool and are
//! collected in order; the random policy draws from `evaluate-random-<name>` per episode, the
//! bootstrap from `evaluate-bootstrap`. So the same inputs give the same files for the same
//! thread count (the Q-network's parallel kernels may sum in another order under another
//! thread count).

use super::conditions::{sample_file, sample_index, Level, LevelRows};
use super::control::{recentre_steps, EpisodeTrace, StateAfter};
use super::decision::{Decision, View};
use super::error::EvaluationError;
use super::marker::{locate_marker, Localisation};
use super::metrics::Metrics;
use super::metrics_json;
use super::policy::{Agent, Memory, Policy};
use super::predictions::{write_level_rows, write_predictions, Mode, PredictionRow};
use super::regret::{predicted_distances_mm, regrets_mm};
use super::scoring::{self, Played};
use crate::agent::observation::previous_action;
use crate::dataset::atomic::write_file;
use crate::dataset::{episode_ranges, DatasetMeta, FrameRecord, PixelLabels, Split, StateRecord};
use crate::env::Environment;
use crate::pipeline::config::{EvalSplit, EvaluateConfig, RenderConfig, SimulateConfig};
use crate::pipeline::Pipeline;
use crate::render::decode_png;
use crate::rng::{derive_seed, episode_rng};
use crate::scene::ActionSet;
use rayon::prelude::*;
use std::path::Path;

/// The seed stream of the closed-loop test scenes.
pub(crate) const SCENE_STREAM: &str = "evaluate-scenes";
/// The seed stream of the closed-loop validation scenes (`split: val`): disjoint from the test
/// scenes, the training scenes and the dataset episodes, so development never sees a test scene.
pub(crate) const VAL_SCENE_STREAM: &str = "val-scenes";

/// The seed stream of the closed-loop scenes an evaluation on `split` plays.
pub(crate) fn scene_stream(split: EvalSplit) -> &'static str {
    match split {
        EvalSplit::Val => VAL_SCENE_STREAM,
        EvalSplit::Test => SCENE_STREAM,
    }
}

/// One evaluate stage's measurement: its settings, the scene its policies play (the simulate
/// and render stages its inputs start with) and the pool it runs on.
pub(crate) struct Evaluation<'a> {
    pub pipeline: &'a Pipeline,
    /// The evaluate stage's name.
    pub stage: &'a str,
    pub cfg: &'a EvaluateConfig,
    pub sim: &'a SimulateConfig,
    pub ren: &'a RenderConfig,
    /// The render stage's name (its splits are named in `metrics.json`).
    pub render_stage: &'a str,
    /// The held-out conditions' levels (the robustness benchmark; none: nominal only).
    pub levels: &'a [Level],
    pub pool: &'a rayon::ThreadPool,
}

/// What an evaluation measured.
pub(crate) struct Evaluated {
    pub metrics: Metrics,
    /// Every prediction row: closed loop, then open loop, each by policy.
    pub rows: Vec<PredictionRow>,
    /// Each condition level's rows, as `rows` (empty without conditions).
    pub level_rows: Vec<LevelRows>,
    /// With conditions and an open loop: the nominal sample frame (PNG) the levels' samples
    /// are shown beside (the render stage's own frame of the same episode and step).
    pub nominal_sample_png: Option<Vec<u8>>,
}

impl Evaluation<'_> {
    /// Plays `policies` on the test scenes (calling `on_episode` after each episode played),
    /// then labels `test_frames` (the render stage's test split in file order, images still
    /// PNG; empty for no open loop) with them, and measures both.
    pub(crate) fn run(
        &self,
        policies: &[Policy],
        test_frames: &[FrameRecord],
        on_episode: &(dyn Fn() + Sync),
    ) -> Result<Evaluated, EvaluationError> {
        self.pool
            .install(|| self.run_here(policies, test_frames, on_episode))
    }

    fn run_here(
        &self,
        policies: &[Policy],
        test_frames: &[FrameRecord],
        on_episode: &(dyn Fn() + Sync),
    ) -> Result<Evaluated, EvaluationError> {
        let scene = self.scene(self.sim, self.ren);
        let mut played = self.closed_loop(&scene, policies, on_episode)?;
        let calibration = policies.iter().find_map(|p| match &p.agent {
            Agent::VisualServo(_, c) => Some(*c),
            _ => None,
        });
        if !test_frames.is_empty() {
            let localise = calibration.is_some();
            let (rows, l) = self.label_frames(test_frames, policies, &scene, localise)?;
            played.open_rows = rows;
            played.localisation = localise.then_some(l);
        }
        let mut metrics = scoring::metrics(self, policies, &played, calibration);
        let mut level_rows = Vec::new();
        if !self.levels.is_empty() {
            let open_episodes: Vec<u32> = episode_ranges(test_frames, |r| r.state.episode)
                .into_iter()
                .map(|r| test_frames[r.start].state.episode)
                .collect();
            let (robustness, rows) =
                self.conditions(policies, &played, &open_episodes, on_episode)?;
            metrics.robustness = Some(robustness);
            level_rows = rows;
        }
        let rows = played
            .closed_rows
            .into_iter()
            .flatten()
            .chain(played.open_rows.into_iter().flatten())
            .collect();
        let nominal_sample_png = (!level_rows.is_empty())
            .then(|| sample_index(test_frames).map(|i| test_frames[i].png.clone()))
            .flatten();
        Ok(Evaluated {
            metrics,
            rows,
            level_rows,
            nominal_sample_png,
        })
    }

    /// The closed-loop scene of this evaluation under `sim` and `ren` (the nominal ones, or a
    /// condition level's): the evaluation's step limit, scene stream and split.
    pub(super) fn scene<'s>(&self, sim: &SimulateConfig, ren: &'s RenderConfig) -> Scene<'s> {
        Scene {
            sim: SimulateConfig {
                steps_per_episode: self.cfg.steps_per_episode,
                ..sim.clone()
            },
            ren,
            actions: ActionSet::from_config(&sim.microscope),
            seed: derive_seed(self.pipeline.config.seed, scene_stream(self.cfg.split), 0),
            split: self.cfg.split.dataset_split(),
            tolerance_mm: self.cfg.tolerance_mm,
        }
    }

    /// Every policy's decisions on `frames` (see [`label_frames`]).
    pub(super) fn label_frames(
        &self,
        frames: &[FrameRecord],
        policies: &[Policy],
        scene: &Scene,
        localise: bool,
    ) -> Result<(Vec<Vec<PredictionRow>>, Localisation), EvaluationError> {
        label_frames(frames, policies, scene, self.pipeline.config.seed, localise)
    }

    /// Every (policy, episode) pair, in parallel, collected in order: each policy's rows and
    /// episode traces (no open-loop rows yet).
    pub(super) fn closed_loop(
        &self,
        scene: &Scene,
        policies: &[Policy],
        on_episode: &(dyn Fn() + Sync),
    ) -> Result<Played, EvaluationError> {
        let seed = self.pipeline.config.seed;
        let pairs: Vec<(usize, u32)> = (0..policies.len())
            .flat_map(|p| (0..self.cfg.episodes).map(move |e| (p, e)))
            .collect();
        let played = pairs
            .par_iter()
            .map(|&(p, e)| {
                let out = play(scene, &policies[p], e, seed);
                on_episode();
                out
            })
            .collect::<Vec<_>>();
        let mut rows: Vec<Vec<PredictionRow>> = vec![Vec::new(); policies.len()];
        let mut traces: Vec<Vec<EpisodeTrace>> = vec![Vec::new(); policies.len()];
        for (&(p, _), out) in pairs.iter().zip(played) {
            let (r, trace) = out?;
            rows[p].extend(r);
            traces[p].push(trace);
        }
        Ok(Played {
            closed_rows: rows,
            traces,
            open_rows: vec![Vec::new(); policies.len()],
            localisation: None,
        })
    }
}

impl Evaluated {
    /// Writes `metrics.json` at `metrics` and `predictions.parquet` at `predictions` (each to
    /// a temporary name, synced and renamed), the rows under `meta`, and the condition levels'
    /// rows at `robustness` (`robustness.parquet`; the caller names one exactly when the
    /// evaluation has conditions); returns the rows written.
    pub(crate) fn write(
        &self,
        metrics: &Path,
        predictions: &Path,
        robustness: Option<&Path>,
        meta: &DatasetMeta,
    ) -> Result<u64, EvaluationError> {
        write_file(metrics, metrics_json::text(&self.metrics)?.as_bytes())?;
        let mut n = write_predictions(predictions, meta, &self.rows)?;
        if let Some(path) = robustness {
            let levels: Vec<(&str, u32, &[PredictionRow])> = self
                .level_rows
                .iter()
                .map(|l| (l.condition.as_str(), l.severity, l.rows.as_slice()))
                .collect();
            n += write_level_rows(path, meta, &levels)?;
        }
        Ok(n)
    }

    /// The sample frames of the held-out conditions, as `(file name, PNG)`: each level's
    /// (`conditions::sample_file`) and the nominal one of each condition (severity 0).
    pub(crate) fn condition_samples(&self) -> Vec<(String, &[u8])> {
        let mut out = Vec::new();
        for l in &self.level_rows {
            let Some(png) = &l.sample_png else { continue };
            if l.severity == 1 {
                if let (Some(file), Some(nominal)) =
                    (sample_file(&l.condition, 0), &self.nominal_sample_png)
                {
                    out.push((file, &nominal[..]));
                }
            }
            if let Some(file) = sample_file(&l.condition, l.severity) {
                out.push((file, &png[..]));
            }
        }
        out
    }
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
pub(super) struct Scene<'a> {
    sim: SimulateConfig,
    ren: &'a RenderConfig,
    actions: ActionSet,
    seed: u64,
    /// The held-out split the scenes and frames stand for (`EvaluateConfig::split`).
    split: Split,
    tolerance_mm: f64,
}

/// Plays test episode `episode` with `policy` from its first frame to its end.
fn play(
    scene: &Scene,
    policy: &Policy,
    episode: u32,
    pipeline_seed: u64,
) -> Result<(Vec<PredictionRow>, EpisodeTrace), EvaluationError> {
    let res = scene.ren.resolution;
    let mut env = Environment::new(&scene.sim, scene.ren, scene.seed);
    let mut rgb = env.reset(episode, scene.split).rgb;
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

/// Every policy's decisions on the open-loop frames (one row list per policy), episode by
/// episode: an episode's frames are decoded once, labelled by every policy and dropped, so
/// memory holds one episode's images, not the split's. With `localise`, also how well the
/// visual servo's detector locates the marker on them. Runs on the current pool.
fn label_frames(
    recs: &[FrameRecord],
    policies: &[Policy],
    scene: &Scene,
    pipeline_seed: u64,
    localise: bool,
) -> Result<(Vec<Vec<PredictionRow>>, Localisation), EvaluationError> {
    let actions = &scene.actions;
    let mut rows: Vec<Vec<PredictionRow>> = policies
        .iter()
        .map(|_| Vec::with_capacity(recs.len()))
        .collect();
    let mut localisation = Localisation::default();
    for range in episode_ranges(recs, |r| r.state.episode) {
        let ep = recs[range.start].state.episode;
        let eps = &recs[range];
        let rgb = eps
            .par_iter()
            .map(|r| decode_png(&r.png))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|message| EvaluationError::Frame {
                split: scene.split.name(),
                episode: ep,
                message,
            })?;
        let views: Vec<View> = eps
            .iter()
            .zip(&rgb)
            .enumerate()
            .map(|(i, (r, rgb))| View {
                rgb,
                resolution: r.resolution,
                state: &r.state,
                pixels: &r.pixels,
                previous_action: previous_action(eps, i),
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
            let decisions = policy.agent.decide_all(actions, &views, &mut memory)?;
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
