//! fovea's scene and held-out evaluation for agents that live outside fovea: the API the Python
//! package (`python/`, `fovea.make_env`, `fovea.evaluate`) binds, small and documented so the
//! binding holds no logic of its own.
//!
//! - [`EnvSpec`] picks a pipeline's scene for a split: `train` is a train stage's scene drawn
//!   from the train stream (`agent::training_scene::SCENE_STREAM`), the very scenes fovea's own agents
//!   train on and never an evaluation scene; `val` is the evaluate stage's validation scenes
//!   (`evaluation::VAL_SCENE_STREAM`), for development, and `test` its held-out test scenes
//!   (`evaluation::SCENE_STREAM`), both with its step limit.
//! - [`Env`] is one environment with Gymnasium's contract (reset, step -> reward in mm,
//!   terminated, truncated, exact labels); [`batch::Batch`] steps N of them on a rayon pool.
//! - [`evaluate::evaluate`] plays an [`ExternalPolicy`] on the evaluate stage's test scenes and
//!   frames through the stage's own code (`evaluation::Evaluation`), writing the same
//!   `metrics.json` and `predictions.parquet`.
//!
//! Bad input (an unknown override, a wrong split or stage, an action outside the action set,
//! stepping an ended episode) is a [`GymError`] with fovea's message, never a panic.

pub mod batch;
pub mod evaluate;

pub use crate::env::Labels;
pub use crate::evaluation::external::{ExternalDecision, ExternalPolicy, Frame};

use crate::dataset::Split;
use crate::env::Environment;
use crate::pipeline::config::{EvalSplit, RenderConfig, SimulateConfig, StageConfig};
use crate::pipeline::overrides::{self, OverrideError, Setting};
use crate::pipeline::{ConfigError, Pipeline};
use crate::rng::derive_seed;
use crate::scene::ActionSet;
use std::path::Path;

/// Errors at this API's edge, each with the message a user should see.
#[derive(Debug, thiserror::Error)]
pub enum GymError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Override(#[from] OverrideError),
    #[error(transparent)]
    Evaluation(#[from] crate::evaluation::EvaluationError),
    /// The render stage's test split could not be found or read.
    #[error(transparent)]
    Output(#[from] crate::store::OutputError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    /// An argument that names nothing in the pipeline, or a call out of order.
    #[error("{0}")]
    Invalid(String),
}

/// Reads the pipeline at `path` with `settings` applied, each `PATH=VALUE` as after `-S`
/// (type- and value-checked like the file, with the same messages). A pipeline with a
/// `matrix:` must be narrowed to one variant by the settings.
pub fn load_pipeline(path: &Path, settings: &[String]) -> Result<Pipeline, GymError> {
    let p = crate::pipeline::load(path)?;
    let settings = settings
        .iter()
        .map(|s| Setting::parse(s))
        .collect::<Result<Vec<_>, _>>()?;
    let p = if settings.is_empty() {
        p
    } else {
        overrides::apply(&p, &settings)?
    };
    let mut variants = overrides::variants(&p)?;
    if variants.len() != 1 {
        return Err(GymError::Invalid(format!(
            "{}: its matrix makes {} variants; pick one by overriding each matrix field, or \
             remove the matrix",
            path.display(),
            variants.len()
        )));
    }
    Ok(variants.remove(0).pipeline)
}

/// The stage of `kind` named `stage`, or the first of that kind in stage order.
fn pick_stage<'p>(
    p: &'p Pipeline,
    stage: Option<&str>,
    kind: crate::pipeline::StageKind,
) -> Result<(&'p str, &'p StageConfig), GymError> {
    let of_kind = |n: &str| p.config.stages.get(n).filter(|s| s.kind() == kind);
    match stage {
        Some(n) => match p.config.stages.get_key_value(n) {
            Some((name, s)) if s.kind() == kind => Ok((name.as_str(), s)),
            Some(_) => Err(GymError::Invalid(format!(
                "stage {n:?} is not a {} stage",
                kind.name()
            ))),
            None => Err(GymError::Invalid(format!(
                "pipeline {} has no stage {n:?} (stages: {})",
                p.config.name,
                p.order.join(", ")
            ))),
        },
        None => p
            .order
            .iter()
            .find_map(|n| of_kind(n).map(|s| (n.as_str(), s)))
            .ok_or_else(|| {
                GymError::Invalid(format!(
                    "pipeline {} has no {} stage",
                    p.config.name,
                    kind.name()
                ))
            }),
    }
}

/// The simulate and render stages `inputs` start with.
fn scene_of<'p>(
    p: &'p Pipeline,
    stage: &str,
    inputs: &[String],
) -> Result<(&'p SimulateConfig, &'p RenderConfig), GymError> {
    let stages = &p.config.stages;
    if let [s, r, ..] = inputs {
        if let (Some(StageConfig::Simulate(sim)), Some(StageConfig::Render(ren))) =
            (stages.get(s), stages.get(r))
        {
            return Ok((sim, ren));
        }
    }
    Err(GymError::Invalid(format!(
        "stage {stage}: inputs must start with [simulate, render]"
    )))
}

/// What every environment of one `make_env` shares: the scene, its seed stream and the reward.
#[derive(Debug, Clone)]
pub struct EnvSpec {
    sim: SimulateConfig,
    ren: RenderConfig,
    /// The seed of the scene stream: episode `e` is the scene `(scene_seed, e)`.
    scene_seed: u64,
    split: Split,
    /// Subtracted from the Eq. 8 reward of a terminating step, mm (0: Eq. 8 alone).
    penalty_mm: f64,
    threads: usize,
    stage: String,
    /// The stage's episodes (a train stage's training episodes, an evaluate stage's scenes).
    episodes: u32,
}

impl EnvSpec {
    /// The scene of `split` in pipeline `p`: `"train"` plays train stage `stage` (default: the
    /// first train stage in stage order), `"val"` and `"test"` evaluate stage `stage`'s
    /// validation and held-out test scenes (default: the first evaluate stage). `lost_marker_penalty` adds the train stage's
    /// `lost_marker_penalty_mm` to terminating steps, as its learner sees them (train only:
    /// the evaluation scores Eq. 8 alone).
    pub fn new(
        p: &Pipeline,
        split: &str,
        stage: Option<&str>,
        lost_marker_penalty: bool,
    ) -> Result<EnvSpec, GymError> {
        use crate::pipeline::StageKind;
        let seed = p.config.seed;
        let (split, name, sim, ren, stream, steps, penalty_mm, episodes) = match split {
            "train" => {
                let (name, s) = pick_stage(p, stage, StageKind::Train)?;
                let StageConfig::Train(t) = s else {
                    unreachable!("pick_stage returns a stage of the kind asked for")
                };
                let (sim, ren) = scene_of(p, name, &t.inputs)?;
                let penalty = if lost_marker_penalty {
                    t.lost_marker_penalty_mm(sim)
                } else {
                    0.0
                };
                let stream = crate::agent::training_scene::SCENE_STREAM;
                (
                    Split::Train,
                    name,
                    sim,
                    ren,
                    stream,
                    sim.steps_per_episode,
                    penalty,
                    t.episodes,
                )
            }
            held_out @ ("test" | "val") => {
                let (name, s) = pick_stage(p, stage, StageKind::Evaluate)?;
                let StageConfig::Evaluate(e) = s else {
                    unreachable!("pick_stage returns a stage of the kind asked for")
                };
                if lost_marker_penalty {
                    return Err(GymError::Invalid(
                        "lost_marker_penalty is a train stage's reward shaping: the held-out \
                         splits score Eq. 8 alone"
                            .into(),
                    ));
                }
                let (sim, ren) = scene_of(p, name, &e.inputs)?;
                let split = if held_out == "val" {
                    EvalSplit::Val
                } else {
                    EvalSplit::Test
                };
                (
                    split.dataset_split(),
                    name,
                    sim,
                    ren,
                    crate::evaluation::scene_stream(split),
                    e.steps_per_episode,
                    0.0,
                    e.episodes,
                )
            }
            other => {
                return Err(GymError::Invalid(format!(
                    "split {other:?}: an environment plays \"train\" (a train stage's scenes), \
                     \"val\" (the evaluate stage's validation scenes, for development) or \
                     \"test\" (its held-out test scenes)"
                )))
            }
        };
        Ok(EnvSpec {
            sim: SimulateConfig {
                steps_per_episode: steps,
                ..sim.clone()
            },
            ren: ren.clone(),
            scene_seed: derive_seed(seed, stream, 0),
            split,
            penalty_mm,
            threads: p.config.threads,
            stage: name.to_string(),
            episodes,
        })
    }

    /// Frame side, px (frames are `resolution` x `resolution` x 3 bytes, top row first).
    pub fn resolution(&self) -> u32 {
        self.ren.resolution
    }

    /// The action names, in index order.
    pub fn action_names(&self) -> Vec<String> {
        ActionSet::from_config(&self.sim.microscope).names()
    }

    /// An episode's step limit, control steps.
    pub fn steps_per_episode(&self) -> u32 {
        self.sim.steps_per_episode
    }

    /// Control period, s (1 / control_hz).
    pub fn control_period_s(&self) -> f64 {
        1.0 / self.sim.control_hz
    }

    /// The pipeline's worker threads (a [`batch::Batch`]'s pool size).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The lost-marker penalty on terminating steps, mm (0 when off).
    pub fn penalty_mm(&self) -> f64 {
        self.penalty_mm
    }

    /// `"train"`, `"val"` or `"test"`.
    pub fn split(&self) -> &'static str {
        self.split.name()
    }

    /// The train or evaluate stage whose scene this is.
    pub fn stage(&self) -> &str {
        &self.stage
    }

    /// That stage's episodes: a train stage's training episodes (its environment-step budget
    /// is `episodes * steps_per_episode`), an evaluate stage's test scenes.
    pub fn episodes(&self) -> u32 {
        self.episodes
    }

    fn check_action(&self, action: i64) -> Result<usize, GymError> {
        let names = self.action_names();
        usize::try_from(action)
            .ok()
            .filter(|&a| a < names.len())
            .ok_or_else(|| {
                GymError::Invalid(format!(
                    "action {action}: the scene has {} actions, 0..{} ({})",
                    names.len(),
                    names.len() - 1,
                    names.join(", ")
                ))
            })
    }
}

/// A frame and its labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// RGB, `resolution` x `resolution` x 3 bytes, top row first.
    pub rgb: Vec<u8>,
    pub labels: Labels,
}

/// What a step returns (Gymnasium's five values; `info` is `labels`).
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub observation: Observation,
    /// Eq. 8's reward after the action, mm (the negative centring error), less the lost-marker
    /// penalty on a terminating step when the spec has one.
    pub reward_mm: f64,
    /// The marker left the field stop.
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
}

/// One environment: episodes `first, first + stride, first + 2 stride, ...` of its spec's
/// scene stream, unless `reset` names one.
pub struct Env {
    spec: std::sync::Arc<EnvSpec>,
    env: Environment,
    next_episode: u64,
    stride: u64,
    running: bool,
    frame: Option<Vec<u8>>,
}

impl Env {
    /// An environment whose first `reset()` without an episode plays episode `first`.
    pub fn new(spec: std::sync::Arc<EnvSpec>, first: u32, stride: u32) -> Env {
        let env = Environment::new(&spec.sim, &spec.ren, spec.scene_seed);
        Env {
            spec,
            env,
            next_episode: first as u64,
            stride: stride.max(1) as u64,
            running: false,
            frame: None,
        }
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Starts episode `episode` (Gymnasium's `reset(seed=episode)`), or the next one of this
    /// environment's sequence; the same index always gives the same scene.
    pub fn reset(&mut self, episode: Option<u32>) -> Result<Observation, GymError> {
        let e = match episode {
            Some(e) => e as u64,
            None => self.next_episode,
        };
        let e32 = u32::try_from(e).map_err(|_| {
            GymError::Invalid(format!(
                "episode {e} is past the scene stream's last index, {}",
                u32::MAX
            ))
        })?;
        self.next_episode = e + self.stride;
        let rgb = self.env.reset(e32, self.spec.split).rgb;
        self.running = true;
        Ok(self.observation(rgb))
    }

    fn observation(&mut self, rgb: Vec<u8>) -> Observation {
        let o = self.env.observed().expect("reset() observed a frame");
        let labels = Labels::of(&o.state, &o.pixels, self.spec.ren.resolution);
        self.frame = Some(rgb.clone());
        Observation { rgb, labels }
    }

    /// Applies action index `action`.
    pub fn step(&mut self, action: i64) -> Result<Transition, GymError> {
        let a = self.spec.check_action(action)?;
        if !self.running {
            return Err(GymError::Invalid(
                "step() before reset(), or after the episode ended: call reset()".into(),
            ));
        }
        let s = self.env.step(a);
        self.running = !(s.terminated || s.truncated);
        let mut reward_mm = s.reward;
        // The train stage's shaping (agent::dqn::Shaping, agent::tabular's Penalised).
        if s.terminated {
            reward_mm -= self.spec.penalty_mm;
        }
        let mut observation = self.observation(s.observation.rgb);
        observation.labels.retina_contact = s.info.retina_contact;
        Ok(Transition {
            observation,
            reward_mm,
            terminated: s.terminated,
            truncated: s.truncated,
        })
    }

    /// The latest frame (Gymnasium's `render()`), `None` before the first reset.
    pub fn frame(&self) -> Option<&[u8]> {
        self.frame.as_deref()
    }
}

/// Steps per second of `n_envs` environments of `spec` stepped `steps` times each with the
/// actions `0, 1, 2, ...` modulo the action count, in Rust alone (a [`batch::Batch`] for
/// `n_envs > 1`): the baseline that the Python package's overhead is measured against.
pub fn rust_steps_per_second(spec: &EnvSpec, n_envs: usize, steps: u32) -> Result<f64, GymError> {
    let spec = std::sync::Arc::new(spec.clone());
    let n_actions = spec.action_names().len() as i64;
    let start = std::time::Instant::now();
    if n_envs <= 1 {
        let mut env = Env::new(spec, 0, 1);
        env.reset(None)?;
        for t in 0..steps {
            let s = env.step(t as i64 % n_actions)?;
            if s.terminated || s.truncated {
                env.reset(None)?;
            }
        }
    } else {
        let mut b = batch::Batch::new(spec, n_envs, 0)?;
        b.reset(None)?;
        for t in 0..steps {
            let actions = vec![t as i64 % n_actions; n_envs];
            b.step(&actions)?;
        }
    }
    Ok(n_envs.max(1) as f64 * steps as f64 / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PIPELINE: &str = r#"
name: gymtiny
seed: 5
stages:
  simulate: {kind: simulate, episodes: 10, steps_per_episode: 6}
  render: {kind: render, inputs: [simulate], resolution: 16}
  learn: {kind: train, inputs: [simulate, render], agent: tabular, episodes: 3,
          lost_marker_penalty_mm: 50.0}
  evaluate:
    kind: evaluate
    inputs: [simulate, render]
    episodes: 2
    steps_per_episode: 9
    policies: {oracle: {kind: oracle}}
"#;

    fn pipeline() -> Pipeline {
        crate::pipeline::parse(PIPELINE, "gymtiny.yaml").unwrap()
    }

    fn stage_scene(p: &Pipeline) -> (SimulateConfig, RenderConfig) {
        match (p.stage("simulate"), p.stage("render")) {
            (Some(StageConfig::Simulate(s)), Some(StageConfig::Render(r))) => {
                (s.clone(), r.clone())
            }
            _ => unreachable!(),
        }
    }

    #[test]
    fn the_train_split_plays_the_train_stages_scenes() {
        let p = pipeline();
        let spec = std::sync::Arc::new(EnvSpec::new(&p, "train", None, false).unwrap());
        assert_eq!(
            (spec.stage(), spec.split(), spec.resolution()),
            ("learn", "train", 16)
        );
        let mut env = Env::new(spec.clone(), 3, 1);
        let first = env.reset(None).unwrap();
        // What the train stage's environment shows for its episode 3 (stage::train).
        let (sim, ren) = stage_scene(&p);
        let mut reference = Environment::new(
            &sim,
            &ren,
            derive_seed(5, crate::agent::training_scene::SCENE_STREAM, 0),
        );
        assert_eq!(first.rgb, reference.reset(3, Split::Train).rgb);
        for a in [0, 2, 1, 3] {
            let ours = env.step(a).unwrap();
            let theirs = reference.step(a as usize);
            assert_eq!(ours.observation.rgb, theirs.observation.rgb);
            assert_eq!(ours.reward_mm, theirs.reward);
            assert_eq!(
                ours.observation.labels.oracle_action,
                theirs.info.state.oracle_action
            );
            assert_eq!(
                ours.observation.labels.centring_error_mm,
                theirs.info.state.centring_error_mm
            );
            assert_eq!(
                (ours.terminated, ours.truncated),
                (theirs.terminated, theirs.truncated)
            );
            if ours.terminated {
                break;
            }
        }
        // The next reset plays episode 4; an explicit one replays.
        assert_eq!(env.reset(None).unwrap().labels.episode, 4);
        assert_eq!(env.reset(Some(3)).unwrap(), first);
        // Never a test scene: the evaluate stream's episode 3 differs.
        let test = std::sync::Arc::new(EnvSpec::new(&p, "test", None, false).unwrap());
        assert_ne!(Env::new(test, 3, 1).reset(None).unwrap().rgb, first.rgb);
    }

    #[test]
    fn the_val_split_plays_the_evaluate_stages_validation_scenes() {
        let p = pipeline();
        let play = |split: &str| {
            let spec = EnvSpec::new(&p, split, None, false).unwrap();
            assert_eq!((spec.split(), spec.steps_per_episode()), (split, 9));
            Env::new(std::sync::Arc::new(spec), 0, 1)
                .reset(None)
                .unwrap()
                .rgb
        };
        // Their own stream: never a test scene.
        assert_ne!(play("val"), play("test"));
    }

    #[test]
    fn the_test_split_has_the_evaluate_stages_step_limit() {
        let p = pipeline();
        let spec = EnvSpec::new(&p, "test", None, false).unwrap();
        assert_eq!((spec.stage(), spec.steps_per_episode()), ("evaluate", 9));
        assert_eq!(spec.episodes(), 2);
        let mut env = Env::new(std::sync::Arc::new(spec), 0, 1);
        let mut labels = env.reset(None).unwrap().labels;
        let mut n = 0;
        loop {
            let s = env.step(labels.oracle_action as i64).unwrap();
            n += 1;
            assert_eq!(s.observation.labels.step, n);
            assert_eq!(
                s.truncated,
                n == 9,
                "the evaluate stage's limit, not simulate's 6"
            );
            if s.terminated || s.truncated {
                break;
            }
            labels = s.observation.labels;
        }
        assert!(n <= 9);
        let e = env.step(0).unwrap_err().to_string();
        assert!(e.contains("call reset()"), "{e}");
    }

    #[test]
    fn the_penalty_applies_to_terminating_steps_only() {
        // Steps enough for one action repeated to push the marker out of the field stop.
        let text = PIPELINE.replace("steps_per_episode: 6", "steps_per_episode: 60");
        let p = crate::pipeline::parse(&text, "gymtiny.yaml").unwrap();
        let spec = EnvSpec::new(&p, "train", Some("learn"), true).unwrap();
        assert_eq!(spec.penalty_mm(), 50.0);
        let plain = std::sync::Arc::new(EnvSpec::new(&p, "train", None, false).unwrap());
        let spec = std::sync::Arc::new(spec);
        // Push the field of view one way until the marker leaves it (or the limit ends it).
        let (mut a, mut b) = (Env::new(spec, 0, 1), Env::new(plain, 0, 1));
        a.reset(None).unwrap();
        b.reset(None).unwrap();
        loop {
            let (x, y) = (a.step(0).unwrap(), b.step(0).unwrap());
            let want = if x.terminated {
                y.reward_mm - 50.0
            } else {
                y.reward_mm
            };
            assert_eq!(x.reward_mm, want);
            if x.terminated || x.truncated {
                assert!(x.terminated, "the marker left the field stop");
                break;
            }
        }
    }

    #[test]
    fn bad_arguments_are_errors_with_messages() {
        let p = pipeline();
        let msg = |r: Result<EnvSpec, GymError>| r.unwrap_err().to_string();
        assert!(msg(EnvSpec::new(&p, "dev", None, false)).contains("split \"dev\""));
        assert!(msg(EnvSpec::new(&p, "train", Some("render"), false)).contains("not a train"));
        assert!(msg(EnvSpec::new(&p, "train", Some("nope"), false)).contains("no stage \"nope\""));
        assert!(msg(EnvSpec::new(&p, "test", None, true)).contains("Eq. 8 alone"));
        let mut env = Env::new(
            std::sync::Arc::new(EnvSpec::new(&p, "train", None, false).unwrap()),
            0,
            1,
        );
        assert!(env
            .step(0)
            .unwrap_err()
            .to_string()
            .contains("before reset()"));
        env.reset(None).unwrap();
        for bad in [-1, 4] {
            let e = env.step(bad).unwrap_err().to_string();
            assert!(
                e.contains(&format!("action {bad}")) && e.contains("fov_plus_x"),
                "{e}"
            );
        }
    }
}
