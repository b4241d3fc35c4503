//! Checks of the stage graph: every input names a stage, no cycle, and each kind reads the
//! kinds it needs (render: one simulate; train: a simulate and a render that reads it;
//! evaluate: that pair, then train stages of it; report: one evaluate stage, at most one
//! report). The graph algorithms themselves are `pipeline::graph`.

use super::super::config::{AgentKind, EvaluateConfig, PipelineConfig, PolicyKind, StageConfig};
use super::super::graph;
use super::super::path::FieldPath;
use super::super::StageKind;
use super::{show_json, Issue};
use serde_json::Value as Json;
use std::collections::BTreeMap;

pub(super) const EVALUATE_INPUTS: &str =
    "a list of a simulate stage, a render stage that reads it, then the train stages evaluated";
pub(super) const REPORT_INPUTS: &str = "a list holding the name of one evaluate stage";

/// An evaluate stage's inputs: `[simulate, render that reads it, train stages of that pair...]`,
/// and every policy's model one of those train stages, with the agent its kind runs.
fn check_evaluate_graph(
    config: &PipelineConfig,
    name: &str,
    e: &EvaluateConfig,
    stages_path: &FieldPath,
    out: &mut Vec<Issue>,
) {
    let stages = &config.stages;
    let base = stages_path.key(name);
    let inputs_path = base.key("inputs");
    let known = |n: &String| stages.contains_key(n);
    let (sim, ren) = match e.inputs.as_slice() {
        [sim, ren, ..] => (sim, ren),
        _ => {
            out.push(Issue::graph(
                inputs_path,
                format!("expected {EVALUATE_INPUTS}, got {} inputs", e.inputs.len()),
            ));
            return;
        }
    };
    if !known(sim) || !known(ren) {
        return; // reported as unknown inputs
    }
    let pair_ok = match (&stages[sim], &stages[ren]) {
        (StageConfig::Simulate(_), StageConfig::Render(r)) => r.inputs.first() == Some(sim),
        _ => false,
    };
    if !pair_ok {
        out.push(Issue::graph(
            inputs_path.clone(),
            format!("expected {EVALUATE_INPUTS}"),
        ));
        return;
    }
    for (i, input) in e.inputs.iter().enumerate().skip(2) {
        match stages.get(input) {
            None => {}
            Some(StageConfig::Train(t)) if t.inputs == [sim.clone(), ren.clone()] => {}
            Some(other) => out.push(Issue::graph(
                inputs_path.index(i),
                format!(
                    "expected a train stage that reads [{sim}, {ren}], but {} is a {} stage{}",
                    show_json(&Json::String(input.clone())),
                    other.kind(),
                    if other.kind() == StageKind::Train {
                        " reading other inputs"
                    } else {
                        ""
                    }
                ),
            )),
        }
    }
    for (policy, p) in &e.policies {
        let Some(model) = &p.model else {
            continue;
        };
        let path = base.key("policies").key(policy).key("model");
        if !e.inputs[2..].contains(model) {
            out.push(Issue::graph(
                path,
                format!(
                    "model {} is not one of this stage's train inputs ({})",
                    show_json(&Json::String(model.clone())),
                    e.inputs[2..].join(", ")
                ),
            ));
            continue;
        }
        let want = match p.kind {
            PolicyKind::Dqn => AgentKind::Dqn,
            PolicyKind::Tabular => AgentKind::Tabular,
            PolicyKind::Supervised => AgentKind::Supervised,
            _ => continue,
        };
        if let Some(StageConfig::Train(t)) = stages.get(model) {
            if t.agent != want {
                let agent = t.agent.name();
                out.push(Issue::graph(
                    path,
                    format!(
                        "a {} policy needs a train stage with agent {}, but {} trains agent {agent}",
                        p.kind.name(),
                        p.kind.name(),
                        show_json(&Json::String(model.clone()))
                    ),
                ));
            }
        }
    }
}

/// The stage graph: inputs name existing stages, no cycles, and a render stage reads exactly
/// one simulate stage. A cycle hides the kind check on its stages (one mistake, one message).
pub(super) fn check_graph(config: &PipelineConfig, stages_path: &FieldPath, out: &mut Vec<Issue>) {
    let deps: BTreeMap<String, Vec<String>> = config
        .stages
        .iter()
        .map(|(name, stage)| (name.clone(), stage.inputs().to_vec()))
        .collect();
    for u in graph::unknown_inputs(&deps) {
        let others: Vec<String> = config
            .stages
            .keys()
            .filter(|k| **k != u.stage)
            .map(|k| show_json(&Json::String(k.clone())))
            .collect();
        let hint = if others.is_empty() {
            "but the pipeline has no other stage".to_string()
        } else {
            format!("expected one of {}", others.join(", "))
        };
        let path = stages_path.key(&u.stage).key("inputs").index(u.index);
        out.push(Issue::graph(
            path,
            format!(
                "unknown input stage {}, {hint}",
                show_json(&Json::String(u.input))
            ),
        ));
    }
    if let Some(cycle) = graph::find_cycle(&deps) {
        let (first, next) = (&cycle[0], &cycle[1]);
        let index = deps[first].iter().position(|i| i == next).unwrap_or(0);
        let path = stages_path.key(first).key("inputs").index(index);
        let message = format!(
            "the stage inputs form a cycle: {} (each stage reads the next)",
            graph::format_cycle(&cycle)
        );
        out.push(Issue::graph(path, message));
        return;
    }
    for (name, stage) in &config.stages {
        let StageConfig::Train(t) = stage else {
            continue;
        };
        let inputs_path = stages_path.key(name).key("inputs");
        let ok = match t.inputs.as_slice() {
            [sim, ren] => match (config.stages.get(sim), config.stages.get(ren)) {
                (Some(StageConfig::Simulate(_)), Some(StageConfig::Render(r))) => {
                    r.inputs.first() == Some(sim)
                }
                (None, _) | (_, None) => true, // unknown names are reported above
                _ => false,
            },
            _ => false,
        };
        if !ok {
            let message = "expected [simulate stage, render stage that reads it]".to_string();
            out.push(Issue::graph(inputs_path, message));
        }
    }
    check_reports(config, stages_path, out);
    for (name, stage) in &config.stages {
        if let StageConfig::Evaluate(e) = stage {
            check_evaluate_graph(config, name, e, stages_path, out);
        }
    }
    for (name, stage) in &config.stages {
        let StageConfig::Render(r) = stage else {
            continue;
        };
        let inputs_path = stages_path.key(name).key("inputs");
        match r.inputs.as_slice() {
            [input] => match config.stages.get(input) {
                Some(StageConfig::Simulate(_)) | None => {}
                Some(other) => {
                    let message = format!(
                        "a render stage reads exactly one simulate stage, but {} is a {} stage",
                        show_json(&Json::String(input.clone())),
                        other.kind()
                    );
                    out.push(Issue::graph(inputs_path.index(0), message));
                }
            },
            inputs => {
                let message = format!(
                    "expected a list holding the name of one simulate stage, got {} inputs",
                    inputs.len()
                );
                out.push(Issue::graph(inputs_path, message));
            }
        }
    }
}

/// A report stage reads exactly one evaluate stage (the kind is compared by name, so the rule
/// holds whatever kinds the schema has), and a pipeline has at most one report stage, since the
/// report is written to `reports/<pipeline>/` itself.
fn check_reports(config: &PipelineConfig, stages_path: &FieldPath, out: &mut Vec<Issue>) {
    let reports: Vec<&String> = config
        .stages
        .iter()
        .filter(|(_, s)| matches!(s, StageConfig::Report(_)))
        .map(|(n, _)| n)
        .collect();
    if let [first, second, ..] = reports.as_slice() {
        let message = format!(
            "a pipeline has at most one report stage (it writes reports/{}/), but {} is one too",
            config.name,
            show_json(&Json::String(first.to_string()))
        );
        out.push(Issue::graph(stages_path.key(second), message));
    }
    for name in reports {
        let Some(StageConfig::Report(r)) = config.stages.get(name) else {
            continue;
        };
        let inputs_path = stages_path.key(name).key("inputs");
        match r.inputs.as_slice() {
            [input] => match config.stages.get(input) {
                None => {} // reported as an unknown input
                Some(s) if s.kind() == StageKind::Evaluate => {}
                Some(other) => {
                    let message = format!(
                        "a report stage reads exactly one evaluate stage, but {} is a {} stage",
                        show_json(&Json::String(input.clone())),
                        other.kind()
                    );
                    out.push(Issue::graph(inputs_path.index(0), message));
                }
            },
            inputs => {
                let message = format!("expected {REPORT_INPUTS}, got {} inputs", inputs.len());
                out.push(Issue::graph(inputs_path, message));
            }
        }
    }
}
