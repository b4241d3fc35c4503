//! An evaluate stage's held-out conditions (`EvaluateConfig::conditions`): each severity level
//! is a set of fields of the stage's simulate and render stages, applied to the pipeline as
//! `-S` settings would be, so a level is type- and value-checked by the same loader as a file,
//! with the same messages, before any work. The evaluation then plays and renders with the
//! level's simulate and render configurations ([`condition_pipeline`]).

use super::config::{EvaluateConfig, PipelineConfig, StageConfig};
use super::error::{ConfigError, ErrorKind};
use super::load::at_pos;
use super::overrides::{apply_config, OverrideError, Setting};
use super::path::FieldPath;
use super::positions::PositionMap;
use super::Pipeline;
use serde_yaml::Value;
use std::collections::BTreeMap;

/// Fields a condition may not change: they fix what the policies were trained for (the frame
/// size, the action set and step) or which episodes are held out.
const FROZEN: [&str; 9] = [
    "simulate.episodes",
    "simulate.splits",
    "simulate.steps_per_episode",
    "simulate.control_hz",
    "simulate.microscope.stay_action",
    "simulate.microscope.action_step_mm",
    "render.inputs",
    "render.resolution",
    "render.row_group_rows",
];

/// The `-S` settings of one severity level of evaluate stage `cfg` (`simulate.X` ->
/// `stages.<its simulate stage>.X`, `render.X` -> `stages.<its render stage>.X`), or the
/// message for the first field that is not one a condition may set.
fn settings(
    cfg: &EvaluateConfig,
    level: &BTreeMap<String, Value>,
) -> Result<Vec<Setting>, (String, String)> {
    level
        .iter()
        .map(|(field, value)| {
            let stage = match field.split_once('.') {
                Some(("simulate", rest)) if !rest.is_empty() => {
                    cfg.inputs.first().map(|s| (s, rest))
                }
                Some(("render", rest)) if !rest.is_empty() => cfg.inputs.get(1).map(|s| (s, rest)),
                _ => None,
            };
            let Some((stage, rest)) = stage else {
                return Err((
                    field.clone(),
                    "expected a field of the evaluate stage's simulate stage (simulate.<field>) \
                     or render stage (render.<field>)"
                        .to_string(),
                ));
            };
            if let Some(f) = FROZEN
                .iter()
                .find(|f| field == *f || field.starts_with(&format!("{f}.")))
            {
                return Err((
                    field.clone(),
                    format!(
                        "{f} cannot change under a condition: it fixes what the policies were \
                         trained for or which episodes are held out"
                    ),
                ));
            }
            Ok(Setting {
                path: format!("stages.{stage}.{rest}"),
                value: value.clone(),
            })
        })
        .collect()
}

/// `config` without any evaluate stage's conditions (a level's pipeline has none of its own).
fn without_conditions(config: &PipelineConfig) -> PipelineConfig {
    let mut c = config.clone();
    c.matrix.clear();
    for s in c.stages.values_mut() {
        if let StageConfig::Evaluate(e) = s {
            e.conditions.clear();
        }
    }
    c
}

/// The pipeline under level `level` of a condition of evaluate stage `stage`: its simulate and
/// render stages with the level's fields set (and no conditions, no matrix).
pub(crate) fn condition_pipeline(
    pipeline: &Pipeline,
    stage: &str,
    level: &BTreeMap<String, Value>,
) -> Result<Pipeline, OverrideError> {
    let Some(StageConfig::Evaluate(cfg)) = pipeline.stage(stage) else {
        return Err(OverrideError::Invalid {
            arg: stage.to_string(),
            path: format!("stages.{stage}"),
            message: "not an evaluate stage".into(),
        });
    };
    let settings = settings(cfg, level).map_err(|(field, message)| OverrideError::Invalid {
        arg: field.clone(),
        path: field,
        message,
    })?;
    apply_config(&without_conditions(&pipeline.config), &settings, pipeline)
}

/// Every evaluate stage's conditions checked: each level's fields are ones a condition may set,
/// and the pipeline under it loads; errors point at the level's field.
pub(super) fn check_conditions(
    pipeline: &Pipeline,
    map: &PositionMap,
    file: &str,
) -> Vec<ConfigError> {
    let mut errors = Vec::new();
    for (name, stage) in &pipeline.config.stages {
        let StageConfig::Evaluate(cfg) = stage else {
            continue;
        };
        let at_conditions = FieldPath::root().key("stages").key(name).key("conditions");
        for (condition, levels) in &cfg.conditions {
            let at_condition = at_conditions.key(condition);
            let mut at = |path: &FieldPath, message: String| {
                errors.push(at_pos(
                    file,
                    map.value_pos(path),
                    path,
                    ErrorKind::Value,
                    message,
                ));
            };
            let plain = |c: char| c.is_ascii_alphanumeric() || c == '_' || c == '-';
            if condition.is_empty() || !condition.chars().all(plain) {
                let message = "a condition's name uses letters, digits, '_' and '-' (it names \
                               the report's figure of it)";
                at(&at_condition, message.into());
            }
            if levels.is_empty() {
                at(
                    &at_condition,
                    "expected a list of at least one severity level".into(),
                );
            }
            for (i, level) in levels.iter().enumerate() {
                let at_level = at_condition.index(i);
                if level.is_empty() {
                    at(
                        &at_level,
                        "expected at least one field of simulate or render".into(),
                    );
                    continue;
                }
                let err = match settings(cfg, level) {
                    Err((field, message)) => Some((field, message)),
                    Ok(s) => apply_config(&without_conditions(&pipeline.config), &s, pipeline)
                        .err()
                        .map(|e| (level_field(&e, level), e.to_string())),
                };
                if let Some((field, message)) = err {
                    at(&at_level.key(&field), message);
                }
            }
        }
    }
    errors
}

/// The level's field an override error is about (the first, when it does not say).
fn level_field(e: &OverrideError, level: &BTreeMap<String, Value>) -> String {
    let path = match e {
        OverrideError::NoField { path, .. } | OverrideError::Invalid { path, .. } => path.as_str(),
        _ => "",
    };
    level
        .keys()
        .find(|f| {
            let rest = f.split_once('.').map_or("", |(_, r)| r);
            !rest.is_empty() && path.ends_with(rest)
        })
        .or_else(|| level.keys().next())
        .cloned()
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_conditions(conditions: &str) -> Result<Pipeline, Vec<ConfigError>> {
        let text = format!(
            "name: c
seed: 1
stages:
  simulate: {{kind: simulate, episodes: 3, steps_per_episode: 5, splits: {{train: 0.34, val: 0.33, test: 0.33}}}}
  render: {{kind: render, inputs: [simulate], resolution: 24}}
  evaluate:
    kind: evaluate
    inputs: [simulate, render]
    episodes: 2
    steps_per_episode: 5
    policies: {{oracle: {{kind: oracle}}}}
    conditions:
{conditions}
"
        );
        crate::pipeline::parse_all_errors(&text, "c.yaml")
    }

    fn first_error(conditions: &str) -> String {
        with_conditions(conditions).unwrap_err()[0].to_string()
    }

    #[test]
    fn a_level_sets_fields_of_the_simulate_and_render_stages_and_nothing_else() {
        let p = with_conditions(
            "      dim:\n        - {render.lighting.intensity: [0.3, 0.4], simulate.eye.motion_mm: 0.5}",
        )
        .unwrap();
        let Some(StageConfig::Evaluate(e)) = p.stage("evaluate") else {
            panic!("an evaluate stage")
        };
        let level = condition_pipeline(&p, "evaluate", &e.conditions["dim"][0]).unwrap();
        let (Some(StageConfig::Simulate(s)), Some(StageConfig::Render(r))) =
            (level.stage("simulate"), level.stage("render"))
        else {
            panic!("the level's pipeline keeps its stages")
        };
        assert_eq!(r.lighting.intensity, [0.3, 0.4]);
        assert_eq!(s.eye.motion_mm, 0.5);
        // The nominal pipeline is untouched, and the level's has no conditions of its own.
        assert_ne!(level.stage_hash("render"), p.stage_hash("render"));
        let Some(StageConfig::Evaluate(le)) = level.stage("evaluate") else {
            panic!("an evaluate stage")
        };
        assert!(le.conditions.is_empty());
    }

    #[test]
    fn bad_levels_are_reported_at_the_level_before_any_work() {
        let e = first_error("      dim:\n        - {render.lighting.intensity: [-1, 0.4]}");
        assert!(e.contains("c.yaml:"), "{e}");
        assert!(
            e.contains("stages.evaluate.conditions.dim[0].render.lighting.intensity"),
            "{e}"
        );
        let e = first_error("      dim:\n        - {render.nope: 1}");
        assert!(e.contains("nope") && e.contains("no such field"), "{e}");
        let e = first_error("      big:\n        - {render.resolution: 32}");
        assert!(e.contains("render.resolution cannot change"), "{e}");
        let e = first_error("      split:\n        - {simulate.splits.test: 0.5}");
        assert!(e.contains("simulate.splits cannot change"), "{e}");
        let e = first_error("      odd:\n        - {evaluate.episodes: 5}");
        assert!(e.contains("simulate.<field>"), "{e}");
        let e = first_error("      \"a/b\":\n        - {render.lighting.intensity: [0.3, 0.4]}");
        assert!(e.contains("letters, digits"), "{e}");
        let e = first_error("      none: []");
        assert!(e.contains("at least one severity level"), "{e}");
    }

    #[test]
    fn conditions_key_only_the_evaluate_stage() {
        let plain = with_conditions("      {}").unwrap();
        let with = with_conditions("      dim:\n        - {render.lighting.intensity: [0.3, 0.4]}")
            .unwrap();
        for stage in ["simulate", "render"] {
            assert_eq!(plain.stage_hash(stage), with.stage_hash(stage), "{stage}");
        }
        assert_ne!(plain.stage_hash("evaluate"), with.stage_hash("evaluate"));
    }
}
