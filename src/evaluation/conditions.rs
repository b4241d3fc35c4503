//! The robustness benchmark's measurement: every policy, frozen as trained, plays the same
//! closed-loop scenes under each severity level of each held-out condition
//! (`EvaluateConfig::conditions`), and labels the same held-out episodes re-simulated (with the
//! behaviour policy, as the simulate stage records them) and re-rendered under it. Each figure
//! is reported beside its nominal value with the change and a paired bootstrap 95% interval
//! (the same resampled scenes, or episodes, for the nominal and the shifted run), so a change
//! is a property of the condition, not of which scenes were drawn.
//!
//! Randomness: the scenes are the nominal ones (the same seed stream and episode indices); a
//! condition changes what happens in them only through its fields, whose own draws come from
//! their own streams. The bootstrap draws from `evaluate-bootstrap-conditions`.

use super::blocks::episode_groups;

use super::error::EvaluationError;
use super::marker::Localisation;
use super::policy::Policy;
use super::predictions::PredictionRow;
use super::regret::near_optimal;
use super::run::Evaluation;
use super::scoring::{control_samples, ControlSamples, Played};
use super::stats::{mean, paired, resamples};
use crate::dataset::{FrameRecord, Split};
use crate::pipeline::config::{RenderConfig, SimulateConfig};
use crate::render::episode::render_episode;
use crate::rng::episode_rng;
use crate::scene::behaviour::record_episode;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;

/// One severity level of one condition, resolved: the scene and the look under it.
#[derive(Debug, Clone)]
pub(crate) struct Level {
    pub condition: String,
    /// 1 for the mildest.
    pub severity: u32,
    /// The fields the level sets, as written (`render.optics.noise_sigma`).
    pub settings: BTreeMap<String, serde_yaml::Value>,
    pub sim: SimulateConfig,
    pub ren: RenderConfig,
}

/// A figure under a level beside its nominal value.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub(crate) struct Change {
    pub nominal: Option<f64>,
    pub shifted: Option<f64>,
    /// `shifted - nominal`.
    pub change: Option<f64>,
    /// Paired bootstrap 95% interval of the change.
    pub change_ci95: Option<[f64; 2]>,
}

/// One level's figures, by policy then metric.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub(crate) struct LevelMetrics {
    pub severity: u32,
    pub settings: BTreeMap<String, serde_yaml::Value>,
    pub policies: BTreeMap<String, BTreeMap<&'static str, Change>>,
}

/// The robustness block of `metrics.json`: condition -> levels, mildest first.
pub(crate) type Robustness = BTreeMap<String, Vec<LevelMetrics>>;

/// A level's prediction rows (for `robustness.parquet`).
pub(crate) struct LevelRows {
    pub condition: String,
    pub severity: u32,
    pub rows: Vec<PredictionRow>,
    /// The middle frame of the first held-out episode under the level, PNG (for the report's
    /// strip of sample frames; None without an open loop).
    pub sample_png: Option<Vec<u8>>,
}

/// Index of the middle frame of the first episode in `frames` (in episode order).
pub(crate) fn sample_index(frames: &[FrameRecord]) -> Option<usize> {
    let first = frames.first()?.state.episode;
    let n = frames
        .iter()
        .take_while(|f| f.state.episode == first)
        .count();
    Some(n / 2)
}

/// The file a level's (or, for severity 0, the nominal) sample frame is written to in the
/// evaluate stage's folder: `condition-<condition>-<severity>.png`, or None for a condition
/// name that is not a plain file-name part.
pub(crate) fn sample_file(condition: &str, severity: u32) -> Option<String> {
    let plain = !condition.is_empty()
        && condition
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    plain.then(|| format!("condition-{condition}-{severity}.png"))
}

/// The closed-loop figures compared under a condition, `metrics.json` keys of the control
/// block.
const CONTROL: [&str; 6] = [
    "centring_error_mm_mean",
    "centring_error_mm_p95",
    "centring_error_mm_budget_mean",
    "within_tolerance_fraction",
    "episodes_lost",
    "recentre_steps_mean",
];

impl Evaluation<'_> {
    /// Every level of every condition played and labelled by `policies`, compared with
    /// `nominal`; `open_episodes` are the held-out episodes labelled open loop (empty: no open
    /// loop). Runs on the current pool.
    pub(super) fn conditions(
        &self,
        policies: &[Policy],
        nominal: &Played,
        open_episodes: &[u32],
        on_episode: &(dyn Fn() + Sync),
    ) -> Result<(Robustness, Vec<LevelRows>), EvaluationError> {
        let mut out = Robustness::new();
        let mut rows = Vec::new();
        // One set of resamples for every level, and the nominal figures on them measured once.
        let resampled = self.resamples(nominal);
        let tolerance_mm = self.cfg.tolerance_mm;
        let nominal_control: Vec<ControlSamples> = nominal
            .traces
            .iter()
            .map(|t| control_samples(t, &resampled.0, tolerance_mm))
            .collect();
        for level in self.levels {
            let scene = self.scene(&level.sim, &level.ren);
            let mut played = self.closed_loop(&scene, policies, on_episode)?;
            let mut sample_png = None;
            if !open_episodes.is_empty() {
                let split = self.cfg.split.dataset_split();
                let seed = self.pipeline.config.seed;
                let frames = held_out_frames(&level.sim, &level.ren, seed, open_episodes, split)?;
                let localise = nominal.localisation.is_some();
                sample_png = sample_index(&frames).map(|i| frames[i].png.clone());
                let (open, l) = self.label_frames(&frames, policies, &scene, localise)?;
                played.open_rows = open;
                played.localisation = localise.then_some(l);
            }
            let metrics = self.compare(policies, nominal, &nominal_control, &played, &resampled);
            out.entry(level.condition.clone())
                .or_default()
                .push(LevelMetrics {
                    severity: level.severity,
                    settings: level.settings.clone(),
                    policies: metrics,
                });
            let level_rows = played
                .closed_rows
                .into_iter()
                .flatten()
                .chain(played.open_rows.into_iter().flatten())
                .collect();
            rows.push(LevelRows {
                condition: level.condition.clone(),
                severity: level.severity,
                rows: level_rows,
                sample_png,
            });
        }
        Ok((out, rows))
    }

    /// The resamples of the closed-loop scenes and of the open-loop episodes that every level
    /// is paired on (drawn from `evaluate-bootstrap-conditions`).
    fn resamples(&self, nominal: &Played) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
        let count = self.cfg.bootstrap_resamples as usize;
        let mut rng = episode_rng(
            self.pipeline.config.seed,
            "evaluate-bootstrap-conditions",
            0,
        );
        let boot = resamples(self.cfg.episodes as usize, count, &mut rng);
        let open_n = nominal
            .open_rows
            .first()
            .map_or(0, |r| episode_groups(&r.iter().collect::<Vec<_>>()).len());
        (boot, resamples(open_n, count, &mut rng))
    }

    /// Each policy's figures under a level against nominal (`nominal_control`: each policy's
    /// nominal control figures on `resampled`), paired on the same resamples.
    fn compare(
        &self,
        policies: &[Policy],
        nominal: &Played,
        nominal_control: &[ControlSamples],
        shifted: &Played,
        (boot, open_boot): &(Vec<Vec<usize>>, Vec<Vec<usize>>),
    ) -> BTreeMap<String, BTreeMap<&'static str, Change>> {
        let eps = self.cfg.near_optimal_epsilon_mm;
        let mut out = BTreeMap::new();
        for (p, policy) in policies.iter().enumerate() {
            let a = control_samples(&shifted.traces[p], boot, self.cfg.tolerance_mm);
            let b = &nominal_control[p];
            let mut m: BTreeMap<&'static str, Change> = CONTROL
                .iter()
                .map(|&key| (key, control_change(&a, b, key)))
                .collect();
            if !nominal.open_rows[p].is_empty() {
                let (a, b) = (&shifted.open_rows[p], &nominal.open_rows[p]);
                let strict = |r: &PredictionRow| r.action == r.label;
                let near = |r: &PredictionRow| near_optimal(r.regret_mm(), eps);
                m.insert("accuracy", accuracy_change(a, b, open_boot, &strict));
                m.insert(
                    "near_optimal_accuracy",
                    accuracy_change(a, b, open_boot, &near),
                );
            }
            let servo = policy.agent.kind_name() == "visual_servo";
            if let (Some(a), Some(b), true) = (&shifted.localisation, &nominal.localisation, servo)
            {
                m.insert(
                    "servo_located_fraction",
                    point_change(located(a), located(b)),
                );
                m.insert(
                    "servo_localisation_error_px_mean",
                    point_change(mean(&a.error_px), mean(&b.error_px)),
                );
            }
            out.insert(policy.name.clone(), m);
        }
        out
    }
}

/// The held-out episodes `episodes` re-simulated under `sim` (the behaviour policy, as the
/// simulate stage records them) and rendered under `ren`, in episode order, images as PNG.
/// Under nominal settings these are the render stage's own frames, byte for byte.
pub(crate) fn held_out_frames(
    sim: &SimulateConfig,
    ren: &RenderConfig,
    seed: u64,
    episodes: &[u32],
    split: Split,
) -> Result<Vec<FrameRecord>, EvaluationError> {
    let per_episode = episodes
        .par_iter()
        .map(|&e| render_episode(sim, ren, seed, &record_episode(sim, seed, e, split)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(per_episode.into_iter().flatten().collect())
}

/// The change of control metric `key` from the nominal to the shifted figures of the same
/// scenes.
fn control_change(shifted: &ControlSamples, nominal: &ControlSamples, key: &str) -> Change {
    let pick =
        |m: &[(&'static str, Option<f64>)]| m.iter().find(|(k, _)| *k == key).and_then(|(_, v)| *v);
    let per = |s: &ControlSamples| -> Vec<Option<f64>> { s.1.iter().map(|m| pick(m)).collect() };
    change(
        pick(&shifted.0),
        pick(&nominal.0),
        &per(shifted),
        &per(nominal),
    )
}

/// The change of an open-loop accuracy (the share of frames `correct`), paired on resampled
/// episodes (the same held-out episodes under both).
fn accuracy_change(
    shifted: &[PredictionRow],
    nominal: &[PredictionRow],
    boot: &[Vec<usize>],
    correct: &dyn Fn(&PredictionRow) -> bool,
) -> Change {
    let counts = |rows: &[PredictionRow]| -> Vec<(usize, usize)> {
        episode_groups(&rows.iter().collect::<Vec<_>>())
            .iter()
            .map(|g| (g.iter().filter(|r| correct(r)).count(), g.len()))
            .collect()
    };
    let (a, b) = (counts(shifted), counts(nominal));
    let acc = |c: &[(usize, usize)], idx: Option<&[usize]>| -> Option<f64> {
        let (k, n) = match idx {
            Some(idx) => idx
                .iter()
                .filter_map(|&i| c.get(i))
                .fold((0, 0), |(k, n), (a, b)| (k + a, n + b)),
            None => c.iter().fold((0, 0), |(k, n), (a, b)| (k + a, n + b)),
        };
        (n > 0).then(|| k as f64 / n as f64)
    };
    let per = |c: &[(usize, usize)]| -> Vec<Option<f64>> {
        boot.iter()
            .map(|idx| acc(c, Some(idx.as_slice())))
            .collect()
    };
    change(acc(&a, None), acc(&b, None), &per(&a), &per(&b))
}

fn change(
    shifted: Option<f64>,
    nominal: Option<f64>,
    shifted_r: &[Option<f64>],
    nominal_r: &[Option<f64>],
) -> Change {
    let (change, change_ci95) = paired(shifted, nominal, shifted_r, nominal_r, |a, b| a - b);
    Change {
        nominal,
        shifted,
        change,
        change_ci95,
    }
}

/// A figure without resamples (the servo detector's, summed over frames).
fn point_change(shifted: Option<f64>, nominal: Option<f64>) -> Change {
    Change {
        nominal,
        shifted,
        change: shifted.zip(nominal).map(|(a, b)| a - b),
        change_ci95: None,
    }
}

/// The share of in-view frames on which the servo's detector found the marker.
fn located(l: &Localisation) -> Option<f64> {
    (l.frames > 0).then(|| l.located as f64 / l.frames as f64)
}
