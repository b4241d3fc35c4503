//! The aggregate of a `training_seed` sweep: every variant's evaluate stage scored the same
//! test scenes and held-out episodes with networks trained from different seeds, and this
//! turns their `metrics.json` files into one `seeds.json` (rliable-style figures, from
//! [`super::aggregate`]): per policy and headline metric the mean and IQM over (seed, scene)
//! runs and over seed means, each with a stratified-bootstrap 95% interval; the probability
//! that each learned policy improves on every other policy; performance profiles; each seed's
//! own figures; and each seed's McNemar test of the open-loop frames.
//!
//! Policies that are not trained (the servo, random, the oracle) score the same in every
//! variant, which is checked and said (`trained: false`): resampling their identical rows
//! changes nothing, so their intervals are over scenes alone.

use super::aggregate::{
    aggregate, improvement, profile, profile_thresholds, Aggregate, AggregateError, Basis,
    Bootstrap, Improvement, Orientation, Profile, Scores,
};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Bootstrap replicates of the intervals and the probabilities of improvement.
const INTERVAL_REPS: usize = 10_000;
/// Bootstrap replicates of the performance profiles' bands (rliable's default for profiles).
const PROFILE_REPS: usize = 2_000;
/// Thresholds of a performance profile.
const PROFILE_POINTS: usize = 101;
/// The bootstrap's RNG stream, derived from the sweep's pipeline seed.
const STREAM: &str = "seeds-aggregate";

/// One headline metric: its key in `seeds.json`, the `per_scene` list it is read from, what a
/// run is, its unit and which way it improves.
struct MetricSpec {
    key: &'static str,
    per_scene: &'static str,
    run: &'static str,
    unit: &'static str,
    orientation: Orientation,
}

const METRICS: [MetricSpec; 3] = [
    MetricSpec {
        key: "strict_accuracy",
        per_scene: "open_loop_accuracy",
        run: "one held-out episode's frames labelled open loop by one seed's network",
        unit: "fraction of frames whose chosen action is the oracle's label",
        orientation: Orientation::HigherIsBetter,
    },
    MetricSpec {
        key: "centring_error_mm",
        per_scene: "centring_error_mm_budget_mean",
        run: "one closed-loop test scene played by one seed's network",
        unit: "mm, mean over the step budget (steps after a loss at the distance of the loss)",
        orientation: Orientation::LowerIsBetter,
    },
    MetricSpec {
        key: "within_tolerance_fraction",
        per_scene: "within_tolerance_fraction",
        run: "one closed-loop test scene played by one seed's network",
        unit: "fraction of the step budget within tolerance_mm of the field-of-view centre",
        orientation: Orientation::HigherIsBetter,
    },
];

/// One variant of the sweep: its name, training seed and evaluate stage's `metrics.json`.
#[derive(Debug, Clone)]
pub struct SeedRun {
    pub variant: String,
    pub training_seed: u64,
    pub metrics: PathBuf,
    /// The BLAKE3 its stage's manifest recorded; other bytes are refused.
    pub blake3: Option<String>,
}

/// Why a sweep's variants cannot be aggregated.
#[derive(Debug, thiserror::Error)]
pub enum SeedsError {
    #[error("a seeds aggregate needs at least two variants, got {0}")]
    TooFew(usize),
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{variant} differs from {first} in {what}: the variants must score the same scenes")]
    Mismatch {
        variant: String,
        first: String,
        what: String,
    },
    #[error("policy {policy}, {metric}: {source}")]
    Aggregate {
        policy: String,
        metric: String,
        source: AggregateError,
    },
}

/// The parts of a variant's `metrics.json` the aggregate reads.
#[derive(Debug, Deserialize)]
struct Input {
    seed: u64,
    test_scenes: serde_json::Value,
    policies: BTreeMap<String, InputPolicy>,
    per_scene: BTreeMap<String, BTreeMap<String, serde_json::Value>>,
    #[serde(default)]
    open_loop_mcnemar: BTreeMap<String, BTreeMap<String, InputMcNemar>>,
}

#[derive(Debug, Deserialize)]
struct InputPolicy {
    kind: String,
}

#[derive(Debug, Deserialize)]
struct InputMcNemar {
    only_learned_right: u64,
    only_baseline_right: u64,
    p_value: f64,
}

/// `seeds.json`.
#[derive(Debug, Serialize)]
pub(crate) struct SeedsSummary {
    /// The variants in sweep order, with the BLAKE3 of the `metrics.json` each was read from.
    pub runs: Vec<RunRef>,
    pub bootstrap: BootstrapInfo,
    pub metrics: BTreeMap<&'static str, MetricSummary>,
    /// Learned policy -> baseline -> each seed's McNemar test of the open-loop frames.
    pub open_loop_mcnemar: BTreeMap<String, BTreeMap<String, McNemarSeeds>>,
    pub definitions: BTreeMap<&'static str, &'static str>,
}

#[derive(Debug, Serialize)]
pub(crate) struct RunRef {
    pub variant: String,
    pub training_seed: u64,
    pub metrics_blake3: String,
}

#[derive(Debug, Serialize)]
pub(crate) struct BootstrapInfo {
    pub seed: u64,
    pub stream: &'static str,
    pub interval_reps: usize,
    pub profile_reps: usize,
}

#[derive(Debug, Serialize)]
pub(crate) struct MetricSummary {
    pub run: &'static str,
    pub unit: &'static str,
    pub orientation: Orientation,
    /// Scenes (or held-out episodes) per seed.
    pub scenes: usize,
    pub policies: BTreeMap<String, PolicySummary>,
    /// X -> Y -> the probability that X improves on Y, for every learned policy X.
    pub probability_of_improvement: BTreeMap<String, BTreeMap<String, Improvement>>,
}

#[derive(Debug, Serialize)]
pub(crate) struct PolicySummary {
    pub kind: String,
    /// False when the policy scored the same in every variant (not trained).
    pub trained: bool,
    /// Over every (seed, scene) run.
    pub runs: Aggregate,
    /// Over each seed's mean: the IQM trims whole trainings.
    pub seed_means: Aggregate,
    pub profile: Profile,
}

#[derive(Debug, Serialize)]
pub(crate) struct McNemarSeeds {
    /// In the order of `runs`.
    pub p_values: Vec<f64>,
    pub only_learned_right: Vec<u64>,
    pub only_baseline_right: Vec<u64>,
    /// Seeds with p < 0.05 on which the learned policy was right more often.
    pub learned_better_p05: usize,
    /// Seeds with p < 0.05 on which the baseline was right more often.
    pub baseline_better_p05: usize,
}

const DEFINITIONS: &[(&str, &str)] = &[
    ("runs", "The sweep's variants, in order: each a training of the learned policies from its training_seed, on the same datasets, evaluated on the same test scenes and held-out episodes."),
    ("mean", "The mean over every run (one seed's score on one scene or held-out episode)."),
    ("iqm", "The interquartile mean (scipy's trim_mean at 0.25): the mean of the middle half of the values, rliable's recommended aggregate."),
    ("seed_means", "Each seed's mean over the scenes; its iqm trims whole trainings, so one failed training counts once."),
    ("mean_ci", "95% stratified-bootstrap interval (percentile method): each replicate draws the scenes with replacement (one draw shared by every policy) and each policy's seeds with replacement (whole rows)."),
    ("probability_of_improvement", "rliable's P(X > Y): per scene, the chance that a random training of X scores better than a random training of Y (Mann-Whitney U over the seed pairs, ties half), averaged over the scenes; with its bootstrap interval."),
    ("profile", "rliable's performance profile: at each threshold, the fraction of runs scoring better (above it, or below it when lower is better), with a 95% bootstrap band."),
    ("open_loop_mcnemar", "Per seed, McNemar's exact test of the learned policy against the baseline on the open-loop frames both labelled (evaluate's metrics.json)."),
];

/// Aggregates `runs` (a sweep's variants over the training seed, in sweep order), with
/// bootstrap draws from `pipeline_seed`.
pub(crate) fn summarise(runs: &[SeedRun], pipeline_seed: u64) -> Result<SeedsSummary, SeedsError> {
    if runs.len() < 2 {
        return Err(SeedsError::TooFew(runs.len()));
    }
    let mut inputs = Vec::with_capacity(runs.len());
    let mut refs = Vec::with_capacity(runs.len());
    for r in runs {
        let bytes = std::fs::read(&r.metrics).map_err(|e| input_error(r, e.to_string()))?;
        let input: Input =
            serde_json::from_slice(&bytes).map_err(|e| input_error(r, e.to_string()))?;
        let hash = blake3::hash(&bytes).to_hex().to_string();
        if r.blake3.as_ref().is_some_and(|h| *h != hash) {
            let message = "changed since its stage recorded it: run the pipeline again";
            return Err(input_error(r, message.into()));
        }
        refs.push(RunRef {
            variant: r.variant.clone(),
            training_seed: r.training_seed,
            metrics_blake3: hash,
        });
        inputs.push(input);
    }
    check_same_scenes(runs, &inputs)?;
    let seed = crate::rng::derive_seed(pipeline_seed, STREAM, 0);
    let boot = Bootstrap::new(seed, INTERVAL_REPS).expect("replicates are positive");
    let profile_boot = Bootstrap::new(seed, PROFILE_REPS).expect("replicates are positive");
    let mut metrics = BTreeMap::new();
    for spec in &METRICS {
        let summary = metric_summary(spec, runs, &inputs, &boot, &profile_boot)?;
        metrics.insert(spec.key, summary);
    }
    Ok(SeedsSummary {
        runs: refs,
        bootstrap: BootstrapInfo {
            seed,
            stream: STREAM,
            interval_reps: INTERVAL_REPS,
            profile_reps: PROFILE_REPS,
        },
        metrics,
        open_loop_mcnemar: mcnemar_seeds(&inputs),
        definitions: DEFINITIONS.iter().copied().collect(),
    })
}

fn input_error(r: &SeedRun, message: String) -> SeedsError {
    SeedsError::Input {
        path: r.metrics.clone(),
        message,
    }
}

/// Every variant scored the same scenes with the same policies: the pipeline seed, the test
/// scenes' block and the policies' names and kinds all equal the first variant's.
fn check_same_scenes(runs: &[SeedRun], inputs: &[Input]) -> Result<(), SeedsError> {
    let first = &inputs[0];
    let kinds = |i: &Input| -> Vec<(String, String)> {
        i.policies
            .iter()
            .map(|(n, p)| (n.clone(), p.kind.clone()))
            .collect()
    };
    for (r, i) in runs.iter().zip(inputs).skip(1) {
        let what = if i.seed != first.seed {
            Some("the pipeline seed (and so its test scenes)")
        } else if i.test_scenes != first.test_scenes {
            Some("test_scenes")
        } else if kinds(i) != kinds(first) {
            Some("its policies")
        } else {
            None
        };
        if let Some(what) = what {
            return Err(SeedsError::Mismatch {
                variant: r.variant.clone(),
                first: runs[0].variant.clone(),
                what: what.into(),
            });
        }
    }
    Ok(())
}

/// One metric's scores of every policy, seed by scene.
fn metric_scores(
    spec: &MetricSpec,
    runs: &[SeedRun],
    inputs: &[Input],
) -> Result<BTreeMap<String, Scores>, SeedsError> {
    let mut out = BTreeMap::new();
    for policy in inputs[0].policies.keys() {
        let mut rows = Vec::with_capacity(inputs.len());
        for (r, i) in runs.iter().zip(inputs) {
            let values = i
                .per_scene
                .get(policy)
                .and_then(|p| p.get(spec.per_scene))
                .and_then(|v| v.as_array())
                .ok_or_else(|| {
                    input_error(r, format!("per_scene.{policy}.{} missing", spec.per_scene))
                })?;
            let row = values
                .iter()
                .enumerate()
                .map(|(k, v)| {
                    v.as_f64().ok_or_else(|| {
                        input_error(
                            r,
                            format!(
                                "per_scene.{policy}.{}[{k}] is {v}, not a number",
                                spec.per_scene
                            ),
                        )
                    })
                })
                .collect::<Result<Vec<f64>, _>>()?;
            rows.push(row);
        }
        let scores = Scores::new(&rows).map_err(|source| SeedsError::Aggregate {
            policy: policy.clone(),
            metric: spec.key.into(),
            source,
        })?;
        out.insert(policy.clone(), scores);
    }
    Ok(out)
}

fn metric_summary(
    spec: &MetricSpec,
    runs: &[SeedRun],
    inputs: &[Input],
    boot: &Bootstrap,
    profile_boot: &Bootstrap,
) -> Result<MetricSummary, SeedsError> {
    let scores = metric_scores(spec, runs, inputs)?;
    let all: Vec<&Scores> = scores.values().collect();
    let thresholds = profile_thresholds(&all, PROFILE_POINTS);
    let kinds = &inputs[0].policies;
    let fail = |policy: &str, source| SeedsError::Aggregate {
        policy: policy.into(),
        metric: spec.key.into(),
        source,
    };
    let mut policies = BTreeMap::new();
    for (name, s) in &scores {
        let profile = profile(name, s, &thresholds, spec.orientation, profile_boot)
            .map_err(|e| fail(name, e))?;
        let first = &s.runs()[..s.scenes()];
        let trained = s.runs().chunks(s.scenes()).any(|row| row != first);
        policies.insert(
            name.clone(),
            PolicySummary {
                kind: kinds[name].kind.clone(),
                trained,
                runs: aggregate(name, s, Basis::Runs, boot),
                seed_means: aggregate(name, s, Basis::SeedMeans, boot),
                profile,
            },
        );
    }
    let mut probability_of_improvement = BTreeMap::new();
    for (x, sx) in &scores {
        if !policies[x].trained {
            continue;
        }
        let mut versus = BTreeMap::new();
        for (y, sy) in scores.iter().filter(|(y, _)| *y != x) {
            let imp =
                improvement((x, sx), (y, sy), spec.orientation, boot).map_err(|e| fail(x, e))?;
            versus.insert(y.clone(), imp);
        }
        probability_of_improvement.insert(x.clone(), versus);
    }
    Ok(MetricSummary {
        run: spec.run,
        unit: spec.unit,
        orientation: spec.orientation,
        scenes: all.first().map_or(0, |s| s.scenes()),
        policies,
        probability_of_improvement,
    })
}

/// Each learned policy's McNemar tests against each baseline, seed by seed (pairs some
/// variant lacks are left out).
fn mcnemar_seeds(inputs: &[Input]) -> BTreeMap<String, BTreeMap<String, McNemarSeeds>> {
    let mut out: BTreeMap<String, BTreeMap<String, McNemarSeeds>> = BTreeMap::new();
    for (learned, versus) in &inputs[0].open_loop_mcnemar {
        for baseline in versus.keys() {
            let each: Option<Vec<&InputMcNemar>> = inputs
                .iter()
                .map(|i| i.open_loop_mcnemar.get(learned)?.get(baseline))
                .collect();
            let Some(each) = each else { continue };
            let better = |f: fn(&InputMcNemar) -> bool| {
                each.iter().filter(|m| m.p_value < 0.05 && f(m)).count()
            };
            let summary = McNemarSeeds {
                p_values: each.iter().map(|m| m.p_value).collect(),
                only_learned_right: each.iter().map(|m| m.only_learned_right).collect(),
                only_baseline_right: each.iter().map(|m| m.only_baseline_right).collect(),
                learned_better_p05: better(|m| m.only_learned_right > m.only_baseline_right),
                baseline_better_p05: better(|m| m.only_baseline_right > m.only_learned_right),
            };
            out.entry(learned.clone())
                .or_default()
                .insert(baseline.clone(), summary);
        }
    }
    out
}

/// `seeds.json`'s text: [`summarise`] of `runs`, pretty-printed.
pub fn summary_json(runs: &[SeedRun], pipeline_seed: u64) -> Result<String, SeedsError> {
    let summary = summarise(runs, pipeline_seed)?;
    serde_json::to_string_pretty(&summary).map_err(|e| SeedsError::Input {
        path: PathBuf::from("seeds.json"),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A variant's `metrics.json` with a learned `dqn` (scores shifted by `shift`) and a
    /// `servo` that scores the same in every variant.
    fn metrics(shift: f64) -> serde_json::Value {
        let acc = |base: f64| vec![base + shift, base - 0.1 + shift, base + 0.05 + shift];
        let err = |base: f64| vec![base - shift, base + 0.02 - shift, base + 0.01 - shift];
        let per_scene = |a: Vec<f64>, e: Vec<f64>| {
            json!({"open_loop_accuracy": a, "centring_error_mm_budget_mean": e,
                   "within_tolerance_fraction": [0.5, 0.6, 0.7], "lost": [false, false, false]})
        };
        json!({
            "seed": 7,
            "test_scenes": {"episodes": 3, "steps_per_episode": 60, "seed_stream": "evaluate-scenes"},
            "policies": {"dqn": {"kind": "dqn"}, "servo": {"kind": "visual_servo"}},
            "per_scene": {
                "dqn": per_scene(acc(0.8), err(0.3)),
                "servo": {"open_loop_accuracy": [0.9, 0.9, 0.9],
                          "centring_error_mm_budget_mean": [0.3, 0.3, 0.3],
                          "within_tolerance_fraction": [0.5, 0.6, 0.7], "lost": [false, false, false]},
            },
            "open_loop_mcnemar": {"dqn": {"servo": {"only_learned_right": 3,
                "only_baseline_right": 20, "p_value": 0.0003}}},
        })
    }

    fn scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("fovea-seeds-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn write_runs(dir: &std::path::Path, values: &[serde_json::Value]) -> Vec<SeedRun> {
        values
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let path = dir.join(format!("m{i}.json"));
                std::fs::write(&path, serde_json::to_vec(v).unwrap()).unwrap();
                SeedRun {
                    variant: format!("v{i}"),
                    training_seed: i as u64 + 1,
                    metrics: path,
                    blake3: None,
                }
            })
            .collect()
    }

    #[test]
    fn a_sweep_is_aggregated_per_policy_with_trained_ones_marked() {
        let dir = scratch("aggregate");
        let runs = write_runs(&dir, &[metrics(0.0), metrics(0.02), metrics(-0.01)]);
        let s = summarise(&runs, 7).unwrap();
        let acc = &s.metrics["strict_accuracy"];
        assert!(acc.policies["dqn"].trained);
        assert!(
            !acc.policies["servo"].trained,
            "the servo scores the same in every variant"
        );
        let dqn = &acc.policies["dqn"].runs;
        assert_eq!((dqn.seeds, dqn.scenes), (3, 3));
        // Seed means of dqn: 0.8 - 0.05/3 plus each shift.
        let base = (0.8 + 0.7 + 0.85) / 3.0;
        for (m, shift) in dqn.seed_means.iter().zip([0.0, 0.02, -0.01]) {
            assert!((m - (base + shift)).abs() < 1e-12);
        }
        assert!(dqn.mean_ci[0] <= dqn.mean && dqn.mean <= dqn.mean_ci[1]);
        // dqn is below the servo's 0.9 on every scene but one (0.85 + 0.02 < 0.9 too).
        let p = &acc.probability_of_improvement["dqn"]["servo"];
        assert_eq!(p.p, 0.0);
        assert!(!acc.probability_of_improvement.contains_key("servo"));
        // Lower is better for the centring error: dqn's 0.3 - shift against 0.3.
        let err = &s.metrics["centring_error_mm"];
        assert_eq!(err.orientation, Orientation::LowerIsBetter);
        let m = &s.open_loop_mcnemar["dqn"]["servo"];
        assert_eq!((m.learned_better_p05, m.baseline_better_p05), (0, 3));
        // Deterministic: the same inputs, the same text.
        assert_eq!(
            summary_json(&runs, 7).unwrap(),
            summary_json(&runs, 7).unwrap()
        );
    }

    #[test]
    fn variants_of_other_scenes_or_changed_files_are_refused() {
        let dir = scratch("refused");
        let mut other = metrics(0.0);
        other["seed"] = json!(8);
        let runs = write_runs(&dir, &[metrics(0.0), other]);
        let e = summarise(&runs, 7).unwrap_err().to_string();
        assert!(e.contains("v1 differs from v0 in the pipeline seed"), "{e}");
        let mut runs = write_runs(&dir, &[metrics(0.0), metrics(0.1)]);
        runs[1].blake3 = Some("0".repeat(64));
        let e = summarise(&runs, 7).unwrap_err().to_string();
        assert!(e.contains("changed since its stage recorded it"), "{e}");
        let mut broken = metrics(0.0);
        broken["per_scene"]["dqn"]["open_loop_accuracy"] = json!([0.5, null, 0.5]);
        let runs = write_runs(&dir, &[metrics(0.0), broken]);
        let e = summarise(&runs, 7).unwrap_err().to_string();
        assert!(
            e.contains("open_loop_accuracy[1] is null, not a number"),
            "{e}"
        );
        assert!(matches!(
            summarise(&runs[..1], 7),
            Err(SeedsError::TooFew(1))
        ));
    }
}
