//! Checks that combine fields of one stage: the split arithmetic, the eye's wall against its
//! radius, the marker against the shaft, the workspace against the retina, a train stage's
//! lost-marker penalty against its discount and scene, each evaluated policy's model and gain
//! against its kind, the near-optimal epsilon against the action step of the scene an
//! evaluate stage reads, and a train stage's frames against the machine's memory.

use super::super::config::{
    AgentKind, EvaluateConfig, PenaltySetting, PolicyKind, RenderConfig, SimulateConfig,
    StageConfig, TrainConfig,
};
use super::super::error::ErrorKind;
use super::super::path::FieldPath;
use super::super::positions::PositionMap;
// The simulator's own split rule, so that the check and the run cannot disagree.
use super::super::split::split_counts;
use super::{is_safe_name, show_json, At, Issue};
use crate::dataset::record::Split;
use serde_json::Value as Json;
use std::collections::{BTreeMap, BTreeSet};

/// Cross-field limits of a simulate stage. Each runs only when the fields it combines passed
/// their own rules (`failed` holds the paths of those that did not), so that one mistake gives
/// one message and no bound of the rules table is written twice.
pub(super) fn check_simulate(
    s: &SimulateConfig,
    base: &FieldPath,
    written: &PositionMap,
    failed: &BTreeSet<FieldPath>,
    out: &mut Vec<Issue>,
) {
    let default_note = |p: &FieldPath| {
        if written.is_written(p) {
            ""
        } else {
            " (the default)"
        }
    };

    let passed = |rel: &str| !failed.contains(&base.join(&FieldPath::from_dotted(rel)));

    let sp = &s.splits;
    let fractions = [sp.train, sp.val, sp.test];
    if ["splits.train", "splits.val", "splits.test"]
        .iter()
        .all(|f| passed(f))
    {
        let sum: f64 = fractions.iter().sum();
        if (sum - 1.0).abs() > 1e-9 {
            let path = base.key("splits");
            // Rounded to 12 digits so that 0.7 + 0.2 + 0.15 reads 1.05, not 1.0499999999999998.
            let shown_sum = (sum * 1e12).round() / 1e12;
            let message = format!(
                "expected split fractions summing to 1, got {} + {} + {} = {shown_sum}{}",
                sp.train,
                sp.val,
                sp.test,
                default_note(&path)
            );
            out.push(Issue::value(path, message));
        } else if passed("episodes") {
            let counts = split_counts(s.episodes, sp);
            let starved = Split::ALL
                .iter()
                .zip(fractions)
                .zip(counts)
                .any(|((_, f), c)| f > 0.0 && c == 0);
            if starved {
                let share: Vec<String> = Split::ALL
                    .iter()
                    .zip(counts)
                    .map(|(split, c)| format!("{} {c}", split.name()))
                    .collect();
                let path = base.key("episodes");
                let message = format!(
                    "expected enough episodes for every split with a non-zero fraction to get at least one, got {} ({})",
                    s.episodes,
                    share.join(", ")
                );
                out.push(Issue::value(path, message));
            }
        }
    }

    let eye = &s.eye;
    let eye_ok = passed("eye.radius_mm") && passed("eye.wall_thickness_mm");
    if eye_ok && eye.wall_thickness_mm >= eye.radius_mm / 4.0 {
        let path = base.key("eye").key("wall_thickness_mm");
        let message = format!(
            "expected a number > 0 and < radius_mm / 4 = {}, got {}{}",
            eye.radius_mm / 4.0,
            eye.wall_thickness_mm,
            default_note(&path)
        );
        out.push(Issue::value(path, message));
    }

    let ins = &s.instrument;
    if passed("instrument.shaft_diameter_mm")
        && passed("instrument.marker_diameter_mm")
        && ins.marker_diameter_mm <= ins.shaft_diameter_mm
    {
        let path = base.key("instrument").key("marker_diameter_mm");
        let message = format!(
            "expected a number > shaft_diameter_mm = {} (the marker disc must stand out from the shaft), got {}{}",
            ins.shaft_diameter_mm,
            ins.marker_diameter_mm,
            default_note(&path)
        );
        out.push(Issue::value(path, message));
    }
    if eye_ok
        && eye.wall_thickness_mm < eye.radius_mm / 4.0
        && passed("instrument.workspace_radius_mm")
    {
        let retina = eye.radius_mm - eye.wall_thickness_mm;
        if ins.workspace_radius_mm >= retina {
            let path = base.key("instrument").key("workspace_radius_mm");
            let message = format!(
                "expected a number < the retina's radius (radius_mm - wall_thickness_mm = {retina}), got {}{}",
                ins.workspace_radius_mm,
                default_note(&path)
            );
            out.push(Issue::value(path, message));
        }
    }
}

/// The most bootstrap index draws an evaluate stage holds at once (`bootstrap_resamples` x
/// `episodes`, 8 bytes each: 80 MB). One million resamples of 100 episodes ran past five
/// minutes at 1.2 GB; this keeps the intervals' cost below the episodes' own.
pub(crate) const MAX_BOOTSTRAP_DRAWS: u64 = 10_000_000;

/// The bootstrap's size against the episodes it resamples (skipped when either field failed
/// its own rule).
pub(super) fn check_bootstrap(
    e: &EvaluateConfig,
    base: &FieldPath,
    failed: &BTreeSet<FieldPath>,
    out: &mut Vec<Issue>,
) {
    let resamples = base.key("bootstrap_resamples");
    if failed.contains(&resamples) || failed.contains(&base.key("episodes")) {
        return;
    }
    let draws = e.bootstrap_resamples as u64 * e.episodes as u64;
    if draws > MAX_BOOTSTRAP_DRAWS {
        out.push(Issue::value(
            resamples,
            format!(
                "{} resamples of {} episodes hold {draws} episode draws, more than \
                 {MAX_BOOTSTRAP_DRAWS}: lower bootstrap_resamples (or episodes)",
                e.bootstrap_resamples, e.episodes
            ),
        ));
    }
}

/// The policies of an evaluate stage, one by one: a safe name, a model exactly where one is
/// needed, a gain only for the visual servo. Whether the model is the right kind of train stage
/// is a graph check.
pub(super) fn check_policies(e: &EvaluateConfig, base: &FieldPath, out: &mut Vec<Issue>) {
    let policies_path = base.key("policies");
    if e.policies.is_empty() {
        out.push(Issue::value(
            policies_path.clone(),
            "expected at least one policy, got none".to_string(),
        ));
    }
    for (name, p) in &e.policies {
        let path = policies_path.key(name);
        if !is_safe_name(name) {
            out.push(Issue {
                path: path.clone(),
                at: At::Key,
                kind: ErrorKind::Value,
                message: format!(
                    "policy name {} is not a safe name: use only letters, digits, \"_\" and \"-\"",
                    show_json(&Json::String(name.clone()))
                ),
            });
        }
        let needs_model = matches!(
            p.kind,
            PolicyKind::Dqn | PolicyKind::Tabular | PolicyKind::Supervised
        );
        match (&p.model, needs_model) {
            (None, true) => out.push(Issue::value(
                path.key("kind"),
                format!(
                    "a {} policy needs \"model\": the train stage whose agent it runs",
                    p.kind.name()
                ),
            )),
            (Some(_), false) => out.push(Issue::value(
                path.key("model"),
                format!(
                    "a {} policy has no model; \"model\" is for dqn, tabular and supervised policies",
                    p.kind.name()
                ),
            )),
            _ => {}
        }
        if let Some(g) = p.gain {
            if p.kind != PolicyKind::VisualServo {
                out.push(Issue::value(
                    path.key("gain"),
                    format!(
                        "a {} policy has no gain; \"gain\" is for visual_servo policies",
                        p.kind.name()
                    ),
                ));
            } else if !(g.is_finite() && g > 0.0) {
                out.push(Issue::value(
                    path.key("gain"),
                    format!(
                        "expected a number > 0, got {}",
                        show_json(&serde_json::json!(g))
                    ),
                ));
            }
        }
    }
}

/// A train stage's lost-marker penalty must be at least [`TrainConfig::penalty_floor_mm`] for
/// its discount and its simulate stage's field stop and episode length: below it, losing the
/// marker near the field stop is the optimal move (with gamma 0.9 and a 10 mm penalty,
/// re-centring a marker 4.3 mm off costs about 20 mm, stepping out about 14.6 mm).
pub(super) fn check_penalty(
    t: &TrainConfig,
    sim: &SimulateConfig,
    base: &FieldPath,
    failed: &BTreeSet<FieldPath>,
    out: &mut Vec<Issue>,
) {
    let path = base.key("lost_marker_penalty_mm");
    if failed.contains(&path) || failed.contains(&base.key("gamma")) {
        return;
    }
    let PenaltySetting::Mm(mm) = t.lost_marker_penalty_mm else {
        return;
    };
    let floor = t.penalty_floor_mm(sim);
    if mm < floor {
        let message = format!(
            "expected a lost-marker penalty of at least {floor:.2} mm (the field stop's radius \
             {:.2} mm on every step of a {}-step episode, discounted at gamma {}), or \"auto\", \
             got {mm}: below it, losing the marker near the field stop beats re-centring it",
            sim.microscope.field_stop_radius_mm(),
            sim.steps_per_episode,
            t.gamma
        );
        out.push(Issue::value(path, message));
    }
}

/// The frames a train stage holds in memory at its peak, bytes (an estimate from the
/// configuration alone, before any work): a DQN's replay buffer at its fullest (at most
/// `buffer_size` transitions, and no more than the episodes can fill; consecutive transitions
/// share their frame, so about one frame each) plus its demonstrations or offline seed (the
/// render train split, every frame); the supervised agent's decoded train and val frames.
/// A tabular agent holds no frames.
pub(crate) fn train_frame_bytes(t: &TrainConfig, sim: &SimulateConfig, ren: &RenderConfig) -> u128 {
    let frame = u128::from(ren.resolution) * u128::from(ren.resolution) * 3;
    let steps = u128::from(sim.steps_per_episode);
    let [train_eps, val_eps, _] = split_counts(sim.episodes, &sim.splits);
    let train_frames = u128::from(train_eps) * steps;
    let frames = match t.agent {
        AgentKind::Tabular => 0,
        AgentKind::Supervised => train_frames + u128::from(val_eps) * steps,
        AgentKind::Dqn => {
            let online = (u128::from(t.episodes) * steps).min(t.buffer_size as u128);
            let demos = if t.demonstrations.is_some() || t.offline_pretrain {
                train_frames
            } else {
                0
            };
            online + demos
        }
    };
    frames * frame
}

/// A train stage whose frames ([`train_frame_bytes`]) would not fit in `memory_bytes` (this
/// machine's physical memory, when known): refused before any work, naming the figures, since
/// the run would otherwise die of memory hours in.
pub(super) fn check_memory(
    t: &TrainConfig,
    sim: &SimulateConfig,
    ren: &RenderConfig,
    memory_bytes: Option<u64>,
    base: &FieldPath,
    out: &mut Vec<Issue>,
) {
    let Some(limit) = memory_bytes else {
        return;
    };
    let need = train_frame_bytes(t, sim, ren);
    if need > u128::from(limit) {
        let gib = |b: u128| b as f64 / (1u64 << 30) as f64;
        let field = if t.agent == AgentKind::Dqn {
            "buffer_size"
        } else {
            "agent"
        };
        out.push(Issue::value(
            base.key(field),
            format!(
                "expected frames that fit in this machine's {:.1} GiB of memory, got about {:.1} GiB \
                 ({} agent at {} px: replay buffer, demonstrations or labelled frames); lower \
                 buffer_size, the render resolution or the simulate episodes",
                gib(u128::from(limit)),
                gib(need),
                t.agent.name(),
                ren.resolution
            ),
        ));
    }
}

/// A train stage's options set on an agent that does not use them. Only a DQN uses
/// `model_selection` other than `last` (tabular has no periodic evaluation to select from;
/// supervised always keeps its best val epoch), `advantage_learning` and `n_step` (tabular keeps
/// Eq. 10 as the paper states it; supervised has no TD targets). Tabular has no network, so the
/// network options (a dueling head, the previous action as an input) would be silently ignored
/// there. Each option's range is a field rule.
pub(super) fn check_agent_options(t: &TrainConfig, base: &FieldPath, out: &mut Vec<Issue>) {
    let dqn = t.agent == AgentKind::Dqn;
    let network = t.agent != AgentKind::Tabular;
    let (selects, targets, no_net) = (
        "it selects a DQN's weights",
        "it changes a DQN's TD targets",
        "it has no network",
    );
    let options: [(&[&str], bool, bool, &str); 5] = [
        (
            &["model_selection"],
            !t.model_selection.is_last(),
            dqn,
            selects,
        ),
        (
            &["advantage_learning"],
            t.advantage_learning != 0.0,
            dqn,
            targets,
        ),
        (&["n_step"], t.n_step != 1, dqn, targets),
        (&["network", "dueling"], t.network.dueling, network, no_net),
        (
            &["network", "previous_action"],
            t.network.previous_action,
            network,
            no_net,
        ),
    ];
    for (keys, set, used, why) in options {
        if set && !used {
            let path = keys.iter().fold(base.clone(), |p, k| p.key(k));
            out.push(Issue::value(
                path,
                format!(
                    "expected no {} for the {} agent ({why})",
                    keys.join("."),
                    t.agent.name()
                ),
            ));
        }
    }
}

/// A train stage's `augment` block trains a network on frames: not the tabular agent.
pub(super) fn check_augment(t: &TrainConfig, base: &FieldPath, out: &mut Vec<Issue>) {
    if t.augment.is_some() && t.agent == AgentKind::Tabular {
        out.push(Issue::value(
            base.key("augment"),
            "expected no augment for the tabular agent (it learns from the marker's binned \
             offset, not from frames)"
                .to_string(),
        ));
    }
}

/// A train stage's `demonstrations` block: shares and weights in range, a DQN agent.
pub(super) fn check_demonstrations(t: &TrainConfig, base: &FieldPath, out: &mut Vec<Issue>) {
    let Some(d) = &t.demonstrations else {
        return;
    };
    let at = base.key("demonstrations");
    if t.agent != AgentKind::Dqn {
        out.push(Issue::value(
            at.clone(),
            format!(
                "expected no demonstrations for the {} agent (they train a DQN)",
                t.agent.name()
            ),
        ));
    }
    let checks: [(&str, f64, bool, &str); 3] = [
        (
            "share",
            d.share,
            (0.0..=1.0).contains(&d.share),
            "a number >= 0 and <= 1",
        ),
        (
            "margin_mm",
            d.margin_mm,
            d.margin_mm.is_finite() && d.margin_mm >= 0.0,
            "a finite number >= 0",
        ),
        (
            "weight",
            d.weight,
            d.weight.is_finite() && d.weight >= 0.0,
            "a finite number >= 0",
        ),
    ];
    for (field, v, ok, expected) in checks {
        if !ok {
            out.push(Issue::value(
                at.key(field),
                format!("expected {expected}, got {v}"),
            ));
        }
    }
}

/// An evaluate stage's `near_optimal_epsilon_mm` below its scene's action step (at a whole step
/// every move but the worst would count as near-optimal). Skipped when the field failed its own
/// rule or the first input is not a simulate stage (a graph error of its own).
pub(super) fn check_epsilon(
    e: &EvaluateConfig,
    stages: &BTreeMap<String, StageConfig>,
    base: &FieldPath,
    failed: &BTreeSet<FieldPath>,
    out: &mut Vec<Issue>,
) {
    let path = base.key("near_optimal_epsilon_mm");
    if failed.contains(&path) {
        return;
    }
    let Some((sim, StageConfig::Simulate(s))) =
        e.inputs.first().and_then(|n| stages.get(n).map(|s| (n, s)))
    else {
        return;
    };
    let step = s.microscope.action_step_mm;
    if step.is_finite() && e.near_optimal_epsilon_mm >= step {
        out.push(Issue::value(
            path,
            format!(
                "expected a number >= 0 and < the action step of {sim} (microscope.action_step_mm = {step}), got {}",
                e.near_optimal_epsilon_mm
            ),
        ));
    }
}
