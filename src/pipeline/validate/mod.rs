//! Value checks on a parsed pipeline, run before any work so that a bad setting fails in
//! milliseconds with its line and column instead of hours later (or never, as a silently
//! implausible dataset).
//!
//! Three kinds of check, one file each: single-field limits are one declarative table
//! ([`rules`]); limits that combine fields of one stage, such as the split arithmetic, are
//! [`cross`]; the stage graph (which stage may read which) is [`graph_checks`]. [`check`] runs
//! them all and returns every issue; `load` gives each its position.

mod cross;
mod graph_checks;
mod rules;
#[cfg(test)]
mod tests;

pub(crate) use rules::Scope;

use super::config::{PipelineConfig, StageConfig};
use super::error::ErrorKind;
use super::limits::Rule;
use super::path::{FieldPath, Seg};
use super::positions::PositionMap;
use graph_checks::{EVALUATE_INPUTS, REPORT_INPUTS};
use rules::{rule_for, FieldRule};
use serde_json::Value as Json;
use std::collections::BTreeSet;

/// How the value at `path` (a full path) must look, for a type error there: the rule's
/// wording when the table has a rule for it. `stage_scope` is the kind of the stage the path
/// is in, when known.
pub(crate) fn expectation(path: &FieldPath, stage_scope: Option<Scope>) -> Option<String> {
    let segs = path.segments();
    let (scope, rel) = match (segs, stage_scope) {
        ([Seg::Key(s), Seg::Key(_), rest @ ..], Some(scope)) if s == "stages" => {
            let rel = rest.iter().fold(FieldPath::root(), |p, s| match s {
                Seg::Key(k) => p.key(k),
                Seg::Index(i) => p.index(*i),
            });
            (scope, rel)
        }
        ([Seg::Key(s), ..], _) if s != "stages" => (Scope::Top, path.clone()),
        _ => return None,
    };
    if let Some(r) = rule_for(scope, &rel) {
        return Some(r.rule.describe());
    }
    // An element of a `[low, high]` range.
    if let [.., Seg::Index(_)] = rel.segments() {
        if let Some(FieldRule {
            rule: Rule::Range { .. },
            ..
        }) = rule_for(scope, &rel.parent())
        {
            return Some("a number".to_string());
        }
    }
    match (scope, rel.to_string().as_str()) {
        (Scope::Top, "name") => Some(NAME_EXPECTATION.to_string()),
        (Scope::Render, "inputs") => {
            Some("a list holding the name of one simulate stage".to_string())
        }
        (Scope::Train, "inputs") => {
            Some("a list of a simulate stage and a render stage that reads it".to_string())
        }
        (Scope::Evaluate, "inputs") => Some(EVALUATE_INPUTS.to_string()),
        (Scope::Report, "inputs") => Some(REPORT_INPUTS.to_string()),
        _ => None,
    }
}

const NAME_EXPECTATION: &str =
    "a non-empty name of at most 100 letters, digits, \"_\" and \"-\" (it names output folders)";

/// Longest pipeline or stage name, bytes: it becomes folder and file names (a 246-byte name
/// passed validation and then failed in the report stage with "File name too long").
pub(crate) const MAX_NAME_BYTES: usize = 100;

/// Where an issue points: at the key naming the field (for a bad name) or at its value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum At {
    Key,
    Value,
}

/// One failed check, before it is given a position.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Issue {
    pub path: FieldPath,
    pub at: At,
    pub kind: ErrorKind,
    pub message: String,
}

impl Issue {
    fn value(path: FieldPath, message: String) -> Issue {
        Issue {
            path,
            at: At::Value,
            kind: ErrorKind::Value,
            message,
        }
    }
    fn graph(path: FieldPath, message: String) -> Issue {
        Issue {
            path,
            at: At::Value,
            kind: ErrorKind::Graph,
            message,
        }
    }
}

/// The longest `description` a pipeline may have: a sentence or two for the results page.
const MAX_DESCRIPTION_BYTES: usize = 1000;

/// Whether `s` can name a folder on every platform without quoting or escaping:
/// `[A-Za-z0-9_-]+`.
pub(crate) fn is_safe_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_NAME_BYTES
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// A resolved value as the message's "got" part: numbers as Rust prints them (`16`, `0.7`),
/// strings quoted, non-finite numbers (JSON null) by name.
fn show_json(v: &Json) -> String {
    match v {
        Json::Null => "a non-finite number (nan or infinity)".to_string(),
        Json::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
            (Some(u), _, _) => u.to_string(),
            (None, Some(i), _) => i.to_string(),
            (_, _, Some(f)) => f.to_string(),
            _ => n.to_string(),
        },
        Json::Array(items) => format!(
            "[{}]",
            items.iter().map(show_json).collect::<Vec<_>>().join(", ")
        ),
        Json::String(s) => serde_json::to_string(s).unwrap_or_else(|_| s.clone()),
        other => other.to_string(),
    }
}

fn json_at<'a>(root: &'a Json, rel: &FieldPath) -> Option<&'a Json> {
    rel.segments().iter().try_fold(root, |v, seg| match seg {
        Seg::Key(k) => v.get(k),
        Seg::Index(i) => v.get(i),
    })
}

/// Checks everything about `config` that serde cannot: value limits, cross-field limits,
/// split arithmetic and the stage graph. Returns every issue found (empty: the config is
/// fine), in a deterministic order; the caller sorts them by position. `written` tells a value
/// the user wrote from a default, so that a message can say "(the default)".
pub(crate) fn check(config: &PipelineConfig, written: &PositionMap) -> Vec<Issue> {
    let mut out = Vec::new();
    // Serialising these types cannot fail (all map keys are strings); a null here would make
    // every rule fail loudly rather than pass silently.
    let json = serde_json::to_value(config).unwrap_or(Json::Null);
    let got = |path: &FieldPath, v: &Json| {
        let shown = show_json(v);
        if written.is_written(path) {
            shown
        } else {
            format!("{shown} (the default)")
        }
    };
    let name_path = FieldPath::root().key("name");
    if !is_safe_name(&config.name) {
        let message = format!(
            "expected {NAME_EXPECTATION}, got {}",
            show_json(&Json::String(config.name.clone()))
        );
        out.push(Issue::value(name_path, message));
    }
    if let Some(d) = config
        .description
        .as_deref()
        .filter(|d| d.len() > MAX_DESCRIPTION_BYTES)
    {
        out.push(Issue::value(
            FieldPath::root().key("description"),
            format!(
                "expected at most {MAX_DESCRIPTION_BYTES} bytes of text, got {}",
                d.len()
            ),
        ));
    }
    out.extend(rules::check(Scope::Top, &FieldPath::root(), &json, &got));

    let stages_path = FieldPath::root().key("stages");
    // Read once for every train stage's memory check.
    let memory = crate::memory::physical_memory_bytes();
    if config.stages.is_empty() {
        out.push(Issue::value(
            stages_path.clone(),
            "expected at least one stage, got none".to_string(),
        ));
    }
    for (name, stage) in &config.stages {
        let base = stages_path.key(name);
        if !is_safe_name(name) {
            out.push(Issue {
                path: base.clone(),
                at: At::Key,
                kind: ErrorKind::Value,
                message: format!(
                    "stage name {} is not a safe folder name: use at most 100 letters, digits, \"_\" and \"-\"",
                    show_json(&Json::String(name.clone()))
                ),
            });
        }
        let stage_json = json
            .get("stages")
            .and_then(|s| s.get(name))
            .unwrap_or(&Json::Null);
        let rule_issues = rules::check(Scope::of(stage), &base, stage_json, &got);
        // A cross-field check skips a field that already failed its own rule.
        let failed: BTreeSet<FieldPath> = rule_issues.iter().map(|i| i.path.clone()).collect();
        out.extend(rule_issues);
        if let StageConfig::Simulate(s) = stage {
            cross::check_simulate(s, &base, written, &failed, &mut out);
        }
        if let StageConfig::Evaluate(e) = stage {
            cross::check_policies(e, &base, &mut out);
            cross::check_epsilon(e, &config.stages, &base, &failed, &mut out);
            cross::check_bootstrap(e, &base, &failed, &mut out);
        }
        if let StageConfig::Train(t) = stage {
            let sim = t.inputs.first().and_then(|i| match config.stages.get(i) {
                Some(StageConfig::Simulate(s)) => Some(s),
                _ => None, // reported by the graph checks
            });
            if let Some(sim) = sim {
                cross::check_penalty(t, sim, &base, &failed, &mut out);
                let ren = t.inputs.get(1).and_then(|i| match config.stages.get(i) {
                    Some(StageConfig::Render(r)) => Some(r),
                    _ => None, // reported by the graph checks
                });
                if let Some(ren) = ren {
                    cross::check_memory(t, sim, ren, memory, &base, &mut out);
                }
            }
            cross::check_demonstrations(t, &base, &mut out);
            cross::check_augment(t, &base, &mut out);
            cross::check_agent_options(t, &base, &mut out);
        }
    }
    graph_checks::check_graph(config, &stages_path, &mut out);
    out
}
