//! From what the policies played to the typed [`Metrics`]: the seeded episode-bootstrap
//! resamples (closed loop: of the test scenes; open loop: of the render test split's episodes;
//! each shared by every policy, a paired bootstrap), each policy's classification and control
//! blocks with their intervals, and each learned policy against each baseline.

use super::blocks::{
    accuracy_by_epsilon, episode_groups, epsilon_grid, intervals, measure, LabelRule,
};
use super::control::{control_metrics, ControlMetrics, EpisodeTrace};
use super::marker::Localisation;
use super::metrics::{
    AccuracyCurve, Blocks, CalibrationBlock, ClassificationBlock, ControlBlock, Intervals,
    LocalisationBlock, McNemar, Metrics, NearOptimal, Paired, PerScene, PolicyMetrics, Ratio,
    TestScenes, Unambiguous,
};
use super::metrics_json::{Definitions, LABEL};
use super::policy::Policy;
use super::predictions::PredictionRow;
use super::run::{scene_stream, Evaluation};
use super::servo::Calibration;
use super::stats::{interval95, mcnemar_exact, paired, resamples};
use super::unambiguous;
use crate::render::pinhole;
use crate::rng::episode_rng;
use crate::scene::ActionSet;
use rayon::prelude::*;
use std::collections::BTreeMap;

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
pub(super) type ControlSamples = (
    Vec<(&'static str, Option<f64>)>,
    Vec<Vec<(&'static str, Option<f64>)>>,
);

/// What the policies played, by policy (in the order of the policies).
pub(crate) struct Played {
    pub closed_rows: Vec<Vec<PredictionRow>>,
    pub traces: Vec<Vec<EpisodeTrace>>,
    /// Empty lists without an open loop.
    pub open_rows: Vec<Vec<PredictionRow>>,
    /// The visual servo's detector on the open-loop frames, when one was evaluated on them.
    pub localisation: Option<Localisation>,
}

/// The metrics of `played` by `policies` in evaluation `ev`; `calibration` is the visual
/// servo's (`Some(None)`: a servo on the nominal law; None: no servo). Runs on the current pool.
pub(crate) fn metrics(
    ev: &Evaluation,
    policies: &[Policy],
    played: &Played,
    calibration: Option<Option<Calibration>>,
) -> Metrics {
    let (cfg, sim, ren) = (ev.cfg, ev.sim, ev.ren);
    let seed = ev.pipeline.config.seed;
    let count = cfg.bootstrap_resamples as usize;
    let boot = resamples(
        cfg.episodes as usize,
        count,
        &mut episode_rng(seed, "evaluate-bootstrap", 0),
    );
    let open_episodes = played
        .open_rows
        .iter()
        .map(|rows| episode_groups(&rows.iter().collect::<Vec<_>>()).len())
        .max()
        .unwrap_or(0);
    let open_boot = resamples(
        open_episodes,
        count,
        &mut episode_rng(seed, "evaluate-bootstrap-open-loop", 0),
    );
    // The accuracy-against-epsilon curve runs from 0 to half a pixel at the retina plane (the
    // image scale there: working distance / focal length).
    let half_pixel_mm =
        0.5 * sim.microscope.working_distance_mm / pinhole(ren, &sim.microscope).focal_px;
    let scoring = Scoring {
        names: ActionSet::from_config(&sim.microscope).names(),
        near: LabelRule::NearOptimal {
            epsilon_mm: cfg.near_optimal_epsilon_mm,
        },
        epsilons: epsilon_grid(half_pixel_mm, EPSILON_POINTS),
        unambiguous: (cfg.unambiguous_min_error_mm, cfg.unambiguous_axis_ratio),
    };
    let mut policies_out = BTreeMap::new();
    let mut open_loop = BTreeMap::new();
    let mut controls = Vec::with_capacity(policies.len());
    let mut per_scene = BTreeMap::new();
    for (p, policy) in policies.iter().enumerate() {
        let (control, samples) = control_of(&played.traces[p], &boot, cfg.tolerance_mm);
        let metrics = PolicyMetrics {
            kind: policy.agent.kind_name(),
            blocks: scoring.blocks(&played.closed_rows[p], &boot),
            control,
        };
        policies_out.insert(policy.name.clone(), metrics);
        per_scene.insert(
            policy.name.clone(),
            per_scene_of(&played.traces[p], &played.open_rows[p], cfg.tolerance_mm),
        );
        controls.push(samples);
        if !played.open_rows[p].is_empty() {
            let blocks = scoring.blocks(&played.open_rows[p], &open_boot);
            open_loop.insert(policy.name.clone(), blocks);
        }
    }
    let split = |name: &str| format!("{}/{name}.parquet", ev.render_stage);
    Metrics {
        fovea_version: env!("CARGO_PKG_VERSION"),
        pipeline: ev.pipeline.config.name.clone(),
        stage: ev.stage.to_string(),
        config_hash: ev.pipeline.config_hash(),
        stage_hash: ev.pipeline.stage_hash(ev.stage),
        seed,
        actions: scoring.names.clone(),
        label: LABEL,
        definitions: Definitions,
        test_scenes: TestScenes {
            episodes: cfg.episodes,
            steps_per_episode: cfg.steps_per_episode,
            seed_stream: scene_stream(cfg.split),
            open_loop_split: split(cfg.split.dataset_split().name()),
            split: cfg.split,
        },
        unambiguous: Unambiguous {
            min_error_mm: cfg.unambiguous_min_error_mm,
            axis_ratio: cfg.unambiguous_axis_ratio,
        },
        near_optimal: NearOptimal {
            epsilon_mm: cfg.near_optimal_epsilon_mm,
            half_pixel_mm,
        },
        bootstrap_resamples: cfg.bootstrap_resamples,
        policies: policies_out,
        open_loop,
        paired_differences: paired_differences(policies, &controls),
        open_loop_mcnemar: open_loop_mcnemar(policies, &played.open_rows),
        per_scene,
        robustness: None,
        // The visual servo's detector and calibration, when one is evaluated.
        servo_calibration: calibration
            .map(|c| c.map(|c| CalibrationBlock::new(&c, split("train")))),
        marker_localisation: calibration
            .and(played.localisation.as_ref())
            .map(|l| LocalisationBlock::new(l, split(cfg.split.dataset_split().name()))),
    }
}

/// One policy's figures per closed-loop scene and per open-loop episode.
fn per_scene_of(traces: &[EpisodeTrace], open: &[PredictionRow], tolerance_mm: f64) -> PerScene {
    let each: Vec<ControlMetrics> = traces
        .iter()
        .map(|t| control_metrics(&[t], tolerance_mm))
        .collect();
    let open_loop_accuracy = episode_groups(&open.iter().collect::<Vec<_>>())
        .iter()
        .map(|g| g.iter().filter(|r| r.action == r.label).count() as f64 / g.len() as f64)
        .collect();
    PerScene {
        centring_error_mm_mean: each.iter().map(|m| m.centring_error_mm_mean).collect(),
        centring_error_mm_budget_mean: each
            .iter()
            .map(|m| m.centring_error_mm_budget_mean)
            .collect(),
        within_tolerance_fraction: each.iter().map(|m| m.within_tolerance_fraction).collect(),
        lost: traces.iter().map(|t| t.lost).collect(),
        open_loop_accuracy,
    }
}

/// How one mode's rows are classified.
struct Scoring {
    names: Vec<String>,
    near: LabelRule,
    epsilons: Vec<f64>,
    /// `(min_error_mm, axis_ratio)` of an unambiguous label (`evaluation::unambiguous`).
    unambiguous: (f64, f64),
}

impl Scoring {
    /// The classification blocks of one policy's `rows` in one mode, with intervals over
    /// `resamples` of their episodes (none for the unambiguous frames).
    fn blocks(&self, rows: &[PredictionRow], resamples: &[Vec<usize>]) -> Blocks {
        let (min_error_mm, axis_ratio) = self.unambiguous;
        let clear =
            |r: &&PredictionRow| r.in_view && unambiguous(r.offset_mm, min_error_mm, axis_ratio);
        let all: Vec<&PredictionRow> = rows.iter().collect();
        let all_clear: Vec<&PredictionRow> = all.iter().copied().filter(clear).collect();
        let names = &self.names;
        Blocks {
            classification: classification_of(&all, names, LabelRule::Strict, Some(resamples)),
            classification_unambiguous: classification_of(
                &all_clear,
                names,
                LabelRule::Strict,
                None,
            ),
            classification_near_optimal: classification_of(&all, names, self.near, Some(resamples)),
            near_optimal_accuracy_by_epsilon: AccuracyCurve {
                epsilon_mm: self.epsilons.clone(),
                accuracy: accuracy_by_epsilon(&all, &self.epsilons),
            },
        }
    }
}

/// The classification block of some rows under `rule`, with its 95% intervals when
/// `resamples` are given (over the episode groups of the rows); None when there are no rows.
fn classification_of(
    rows: &[&PredictionRow],
    names: &[String],
    rule: LabelRule,
    resamples: Option<&[Vec<usize>]>,
) -> Option<ClassificationBlock> {
    let c = measure(rows, names.len(), rule, true)?;
    let mut block = ClassificationBlock::new(c, names);
    if let Some(r) = resamples {
        let ci = intervals(&episode_groups(rows), r, names.len(), rule);
        block.ci95 = Some(Intervals(ci));
    }
    if let Some(reason) = hard_decision(rows) {
        block.withdraw_auc(reason);
    }
    Some(block)
}

/// Why AUC says nothing about these rows' policy, if it does not: each action's score takes
/// at most two values over the frames (a one-hot choice, like the servo's and the oracle's, or
/// a constant, like the random policy's), so the ROC has one threshold and its area is fixed
/// by the kind of score, not by how well the policy ranks frames.
fn hard_decision(rows: &[&PredictionRow]) -> Option<&'static str> {
    let actions = rows.first()?.margins.len();
    let two_values = |k: usize| {
        let mut seen: Vec<u32> = Vec::with_capacity(3);
        for r in rows {
            let bits = r.margins.get(k).copied().unwrap_or(f32::NAN).to_bits();
            if !seen.contains(&bits) {
                seen.push(bits);
                if seen.len() > 2 {
                    return false;
                }
            }
        }
        true
    };
    (0..actions).all(two_values).then_some(
        "not applicable: each action's score takes at most two values over these frames \
(a one-hot choice or a constant), so the ROC has a single threshold and its area measures the \
score type, not the policy's ranking",
    )
}

/// One policy's control figures (by `metrics.json` key) on all its scenes and on each
/// resample in `boot` (the same resamples for every policy, so figures pair).
pub(super) fn control_samples(
    traces: &[EpisodeTrace],
    boot: &[Vec<usize>],
    tolerance_mm: f64,
) -> ControlSamples {
    let all: Vec<&EpisodeTrace> = traces.iter().collect();
    let per_resample = boot
        .par_iter()
        .map(|idx| {
            let eps: Vec<&EpisodeTrace> = idx.iter().map(|&i| &traces[i]).collect();
            control_metrics(&eps, tolerance_mm).interval_metrics()
        })
        .collect();
    (
        control_metrics(&all, tolerance_mm).interval_metrics(),
        per_resample,
    )
}

/// A policy's control block on its episode `traces`, with intervals over the `boot`
/// resamples, and the samples its paired differences are taken from.
fn control_of(
    traces: &[EpisodeTrace],
    boot: &[Vec<usize>],
    tolerance_mm: f64,
) -> (ControlBlock, ControlSamples) {
    let all: Vec<&EpisodeTrace> = traces.iter().collect();
    let control = control_metrics(&all, tolerance_mm);
    let (_, per_resample) = control_samples(traces, boot, tolerance_mm);
    let ci = control
        .interval_metrics()
        .iter()
        .enumerate()
        .map(|(k, (key, _))| (*key, interval95(per_resample.iter().map(|m| m[k].1))))
        .collect();
    let samples = (control.interval_metrics(), per_resample);
    let block = ControlBlock {
        metrics: control,
        tolerance_mm,
        ci95: Intervals(ci),
    };
    (block, samples)
}

/// Each learned policy against each baseline, on the same resampled scenes (`controls` in the
/// order of `policies`); a learned policy without baselines is left out.
fn paired_differences(
    policies: &[Policy],
    controls: &[ControlSamples],
) -> BTreeMap<String, BTreeMap<String, BTreeMap<&'static str, Paired>>> {
    let mut out = BTreeMap::new();
    for (l, learned) in policies.iter().enumerate() {
        if !learned.agent.is_learned() {
            continue;
        }
        let versus: BTreeMap<String, _> = policies
            .iter()
            .enumerate()
            .filter(|(_, b)| !b.agent.is_learned())
            .map(|(b, baseline)| (baseline.name.clone(), paired_of(&controls[l], &controls[b])))
            .collect();
        if !versus.is_empty() {
            out.insert(learned.name.clone(), versus);
        }
    }
    out
}

/// Each learned policy against each baseline on the open-loop frames both labelled (rows
/// paired by episode and step); a pair without shared frames is left out.
fn open_loop_mcnemar(
    policies: &[Policy],
    open: &[Vec<PredictionRow>],
) -> BTreeMap<String, BTreeMap<String, McNemar>> {
    let mut out = BTreeMap::new();
    for (l, learned) in policies.iter().enumerate() {
        if !learned.agent.is_learned() {
            continue;
        }
        let versus: BTreeMap<String, McNemar> = policies
            .iter()
            .enumerate()
            .filter(|(_, b)| !b.agent.is_learned())
            .filter_map(|(b, base)| Some((base.name.clone(), mcnemar_of(&open[l], &open[b])?)))
            .collect();
        if !versus.is_empty() {
            out.insert(learned.name.clone(), versus);
        }
    }
    out
}

/// McNemar's table of `a`'s rows against `b`'s on the frames (episode, step) both labelled.
fn mcnemar_of(a: &[PredictionRow], b: &[PredictionRow]) -> Option<McNemar> {
    let right: BTreeMap<(u32, u32), bool> = b
        .iter()
        .map(|r| ((r.episode, r.step), r.action == r.label))
        .collect();
    let mut t = McNemar {
        frames: 0,
        both_right: 0,
        only_learned_right: 0,
        only_baseline_right: 0,
        both_wrong: 0,
        p_value: 1.0,
    };
    for r in a {
        let Some(&other) = right.get(&(r.episode, r.step)) else {
            continue;
        };
        t.frames += 1;
        match (r.action == r.label, other) {
            (true, true) => t.both_right += 1,
            (true, false) => t.only_learned_right += 1,
            (false, true) => t.only_baseline_right += 1,
            (false, false) => t.both_wrong += 1,
        }
    }
    t.p_value = mcnemar_exact(t.only_learned_right, t.only_baseline_right);
    (t.frames > 0).then_some(t)
}

/// `{metric: paired difference (and ratio)}` of policy `a` minus policy `b`.
fn paired_of(a: &ControlSamples, b: &ControlSamples) -> BTreeMap<&'static str, Paired> {
    let get = |m: &[(&'static str, Option<f64>)], key: &str| {
        m.iter().find(|(k, _)| *k == key).and_then(|(_, v)| *v)
    };
    PAIRED
        .iter()
        .map(|&(key, with_ratio)| {
            let (pa, pb) = (get(&a.0, key), get(&b.0, key));
            let ra: Vec<Option<f64>> = a.1.iter().map(|m| get(m, key)).collect();
            let rb: Vec<Option<f64>> = b.1.iter().map(|m| get(m, key)).collect();
            let (difference, ci95) = paired(pa, pb, &ra, &rb, |x, y| x - y);
            let ratio = with_ratio.then(|| {
                let (ratio, ratio_ci95) = paired(pa, pb, &ra, &rb, |x, y| x / y);
                Ratio { ratio, ratio_ci95 }
            });
            let entry = Paired {
                difference,
                ci95,
                ratio,
            };
            (key, entry)
        })
        .collect()
}
