//! Loading a pipeline file: YAML text -> checked [`Pipeline`], or the first error with its
//! file, line, column and field path.
//!
//! Steps, each of which can stop with an error:
//! 0. [`bounds::check`] refuses a file too large or nested too deep, before either parser
//!    (both quadratic in the depth) sees it.
//! 1. serde_yaml parses the text into a `serde_yaml::Value` (syntax errors keep its position),
//!    and yaml-rust2's marked events give every node's position ([`positions`]).
//! 2. The value is deserialised into [`PipelineConfig`] through serde_path_to_error, which
//!    names the failing field. Inside a stage that path (and serde_yaml's position) is lost,
//!    because the internally tagged `StageConfig` buffers the stage before choosing a variant;
//!    so a failing stage is deserialised again by hand: its `kind` is read from the mapping,
//!    and the rest goes straight into `SimulateConfig` or `RenderConfig`, which keeps the path.
//! 3. [`validate::check`] checks values and the stage graph.
//!
//! Positions always come from the position map, looked up by field path, so every error is
//! located the same way.

use super::bounds;
use super::config::{
    EvaluateConfig, PipelineConfig, RenderConfig, ReportConfig, SimulateConfig, StageConfig,
    TrainConfig,
};
use super::error::{ConfigError, ErrorKind};
use super::graph;
use super::path::{FieldPath, Seg};
use super::positions::{self, Pos, PositionMap, StructureIssue, Walk};
use super::validate::{self, At, Scope};
use super::{Pipeline, StageKind};
use serde_yaml::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Parses and checks pipeline YAML `text` (every value and graph error, sorted by position),
/// except the `matrix:` block, which `super::parse_all_errors` checks with the returned
/// positions (its variants are loaded again through here, so it lives beside the overrides).
pub(super) fn parse_document(
    text: &str,
    source_name: &str,
) -> Result<(Pipeline, PositionMap), Vec<ConfigError>> {
    bounds::check(text, source_name).map_err(|e| vec![e])?;
    let walk = positions::walk(text);
    let value: Value = match serde_yaml::from_str(text) {
        Ok(v) => v,
        Err(e) => return Err(vec![syntax_error(&e, &walk, source_name)]),
    };
    let src = Source {
        file: source_name,
        map: &walk.map,
        root: &value,
    };
    if let Some(issue) = &walk.issue {
        return Err(vec![structure_error(issue, source_name)]);
    }
    if value.is_null() {
        // serde would read an empty document as an empty mapping and ask for `name`.
        let message = format!("the file is empty: expected {}", root_expectation());
        return Err(vec![at_pos(
            source_name,
            Pos::START,
            &FieldPath::root(),
            ErrorKind::Schema,
            message,
        )]);
    }
    let config = deserialize(&src).map_err(|e| vec![e])?;

    let mut errors: Vec<ConfigError> = validate::check(&config, &walk.map)
        .into_iter()
        .map(|issue| src.error(&issue.path, issue.at, issue.kind, issue.message))
        .collect();
    // Stable: issues at one position keep the order the checks produced them in.
    errors.sort_by_key(|e| (e.line, e.column));
    if !errors.is_empty() {
        return Err(errors);
    }
    let deps: BTreeMap<String, Vec<String>> = config
        .stages
        .iter()
        .map(|(name, stage)| (name.clone(), stage.inputs().to_vec()))
        .collect();
    let order = graph::topological_order(&deps).map_err(|cycle| {
        // validate::check reports cycles, so this is only a guard.
        let message = format!(
            "the stage inputs form a cycle: {}",
            graph::format_cycle(&cycle)
        );
        vec![src.error(
            &FieldPath::root().key("stages"),
            At::Value,
            ErrorKind::Graph,
            message,
        )]
    })?;
    let pipeline = Pipeline {
        config,
        source: PathBuf::from(source_name),
        order,
    };
    Ok((pipeline, walk.map))
}

pub(super) fn first(mut errors: Vec<ConfigError>) -> ConfigError {
    // parse_all_errors never returns an empty list; this fallback only keeps `first` total.
    if errors.is_empty() {
        return ConfigError {
            file: String::new(),
            line: 1,
            column: 1,
            path: FieldPath::root().to_string(),
            message: "invalid pipeline".to_string(),
            kind: ErrorKind::Schema,
        };
    }
    errors.swap_remove(0)
}

/// The parsed document, its positions and its name: what every error needs.
struct Source<'a> {
    file: &'a str,
    map: &'a PositionMap,
    root: &'a Value,
}

impl Source<'_> {
    fn error(&self, path: &FieldPath, at: At, kind: ErrorKind, message: String) -> ConfigError {
        let pos = match at {
            At::Key => self.map.key_pos(path),
            At::Value => self.map.value_pos(path),
        };
        at_pos(self.file, pos, path, kind, message)
    }

    /// The value the user wrote at `path`, if it is in the document.
    fn value_at(&self, path: &FieldPath) -> Option<&Value> {
        path.segments()
            .iter()
            .try_fold(self.root, |v, seg| match seg {
                Seg::Key(k) => v.as_mapping()?.get(k.as_str()),
                Seg::Index(i) => v.as_sequence()?.get(*i),
            })
    }
}

pub(crate) fn at_pos(
    file: &str,
    pos: Pos,
    path: &FieldPath,
    kind: ErrorKind,
    message: String,
) -> ConfigError {
    ConfigError {
        file: file.to_string(),
        line: pos.line,
        column: pos.column,
        path: path.to_string(),
        message,
        kind,
    }
}

/// A YAML syntax error, at serde_yaml's position. The path is where yaml-rust2's walk was
/// when it failed too (both parsers stop at the same bad token), else the document.
fn syntax_error(e: &serde_yaml::Error, walk: &Walk, file: &str) -> ConfigError {
    // For a duplicate key serde_yaml points at the enclosing mapping, and for a second
    // document nowhere; the walk points at the offending key or document.
    if let Some(issue) = &walk.issue {
        return structure_error(issue, file);
    }
    let Some(loc) = e.location() else {
        return at_pos(
            file,
            Pos::START,
            &FieldPath::root(),
            ErrorKind::Syntax,
            e.to_string(),
        );
    };
    let pos = Pos {
        line: loc.line(),
        column: loc.column(),
    };
    let path = walk
        .scan_failure
        .as_ref()
        .map(|f| f.path.clone())
        .unwrap_or_default();
    at_pos(
        file,
        pos,
        &path,
        ErrorKind::Syntax,
        strip_location(&e.to_string()),
    )
}

fn structure_error(issue: &StructureIssue, file: &str) -> ConfigError {
    match issue {
        StructureIssue::DuplicateKey { path, at, first } => {
            let key = match path.segments().last() {
                Some(Seg::Key(k)) => k.clone(),
                _ => String::new(),
            };
            let message = format!(
                "duplicate key {}, first given at line {}, column {}",
                quote(&key),
                first.line,
                first.column
            );
            at_pos(file, *at, path, ErrorKind::Syntax, message)
        }
        StructureIssue::NonScalarKey { path, at } => {
            let message = "keys must be plain names, not lists or mappings".to_string();
            at_pos(file, *at, path, ErrorKind::Syntax, message)
        }
        StructureIssue::ExtraDocument { at } => {
            let message =
                "a pipeline file holds one YAML document, but a second one starts here".to_string();
            at_pos(file, *at, &FieldPath::root(), ErrorKind::Syntax, message)
        }
    }
}

/// Drops serde_yaml's own " at line L column C" (the error line already starts with the
/// position) and keeps the rest, such as ", while parsing a flow sequence at line 1 column 7".
fn strip_location(message: &str) -> String {
    let Some(start) = message.find(" at line ") else {
        return message.to_string();
    };
    let rest = &message[start + " at line ".len()..];
    let digits = |s: &str| s.bytes().take_while(u8::is_ascii_digit).count();
    let n_line = digits(rest);
    let Some(after_col) = rest[n_line..].strip_prefix(" column ") else {
        return message.to_string();
    };
    let n_col = digits(after_col);
    if n_line == 0 || n_col == 0 {
        return message.to_string();
    }
    format!("{}{}", &message[..start], &after_col[n_col..])
}

/// `s` as a double-quoted string with JSON escapes.
fn quote(s: &str) -> String {
    serde_json::to_string(s).unwrap_or_else(|_| format!("\"{s}\""))
}

/// serde's backtick quoting (`` `a` ``) as the double quotes the rest of the messages use.
fn requote(s: &str) -> String {
    s.replace('`', "\"")
}

/// How a value the user wrote reads in a message's "got" part.
fn show_yaml(v: &Value) -> String {
    match v {
        Value::Null => "an empty value".to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) => n.to_string(),
        Value::String(s) => quote(s),
        Value::Sequence(items) => {
            let scalar = |v: &Value| {
                matches!(
                    v,
                    Value::Null | Value::Bool(_) | Value::Number(_) | Value::String(_)
                )
            };
            if items.len() <= 8 && items.iter().all(scalar) {
                format!(
                    "[{}]",
                    items.iter().map(show_yaml).collect::<Vec<_>>().join(", ")
                )
            } else {
                let n = items.len();
                format!("a list of {n} item{}", if n == 1 { "" } else { "s" })
            }
        }
        Value::Mapping(_) => "a mapping".to_string(),
        Value::Tagged(t) => format!("a value tagged {}", t.tag),
    }
}

/// serde's name for what it wanted, in the words of a pipeline author.
fn humanize_expected(e: &str) -> String {
    match e {
        "u8" | "u16" | "u32" | "u64" | "u128" | "usize" => "a non-negative integer".to_string(),
        "i8" | "i16" | "i32" | "i64" | "i128" | "isize" => "an integer".to_string(),
        "f32" | "f64" => "a number".to_string(),
        "a boolean" => "true or false".to_string(),
        "a sequence" => "a list".to_string(),
        "a map" => "a mapping".to_string(),
        "fewer elements in sequence" => "a shorter list".to_string(),
        _ if e.starts_with("struct ") => "a mapping".to_string(),
        _ if e.starts_with("an array of length ") => {
            format!("a list of {} items", &e["an array of length ".len()..])
        }
        _ if e.ends_with(" elements in sequence") => {
            format!(
                "a list of {} items",
                e.trim_end_matches(" elements in sequence")
            )
        }
        _ => requote(e),
    }
}

/// The largest value of the unsigned integer type serde names.
fn unsigned_max(type_name: &str) -> Option<u64> {
    match type_name {
        "u8" => Some(u8::MAX.into()),
        "u16" => Some(u16::MAX.into()),
        "u32" => Some(u32::MAX.into()),
        "u64" => Some(u64::MAX),
        "usize" => u64::try_from(usize::MAX).ok(),
        _ => None,
    }
}

/// Expectations for the structural nodes, which have no value rule.
fn structural_expectation(path: &FieldPath) -> Option<String> {
    match path.segments() {
        [] => Some(root_expectation()),
        [Seg::Key(s)] if s == "stages" => Some("a mapping from stage names to stages".to_string()),
        [Seg::Key(s), Seg::Key(_)] if s == "stages" => Some(stage_expectation()),
        _ => None,
    }
}

fn root_expectation() -> String {
    "a mapping with the keys name, seed, threads and stages".to_string()
}

fn stage_expectation() -> String {
    format!("a stage mapping with a \"kind\" ({})", kinds_list())
}

fn kinds_list() -> String {
    StageKind::ALL.map(|k| quote(k.name())).join(" or ")
}

/// Turns a serde error at `path` into a located, readable error. `scope` is the kind of the
/// stage the path lies in, when known (it picks the value rule for the expectation).
fn schema_error(src: &Source, path: FieldPath, scope: Option<Scope>, raw: &str) -> ConfigError {
    let kind = ErrorKind::Schema;
    if raw.starts_with("unknown field `") {
        return src.error(&path, At::Key, kind, requote(raw));
    }
    if let Some(field) = raw
        .strip_prefix("missing field `")
        .and_then(|r| r.strip_suffix('`'))
    {
        // Point at the mapping that lacks the field: its key, where one would add it.
        let pos = src.map.key_pos(&path);
        return at_pos(
            src.file,
            pos,
            &path.key(field),
            kind,
            format!("missing required field {}", quote(field)),
        );
    }
    if let Some(rest) = raw.strip_prefix("unknown variant ") {
        return src.error(
            &path,
            At::Value,
            kind,
            format!("unknown value {}", requote(rest)),
        );
    }
    // "invalid type: U, expected E", "invalid value: U, expected E", "invalid length N, expected E".
    let parsed = ["invalid type: ", "invalid value: ", "invalid length "]
        .iter()
        .find_map(|p| raw.strip_prefix(p))
        .and_then(|rest| rest.split_once(", expected "));
    if let Some((unexpected, expected_raw)) = parsed {
        let expected = validate::expectation(&path, scope)
            .or_else(|| structural_expectation(&path))
            .unwrap_or_else(|| humanize_expected(expected_raw));
        let got = src
            .value_at(&path)
            .map(show_yaml)
            .unwrap_or_else(|| requote(unexpected));
        let mut message = format!("expected {expected}, got {got}");
        // A whole number too large for its field: the rule's wording may not show the limit.
        if let (Some(max), Some(Value::Number(n))) =
            (unsigned_max(expected_raw), src.value_at(&path))
        {
            if n.as_u64().is_some_and(|v| v > max) {
                message.push_str(&format!(", more than the largest allowed, {max}"));
            }
        }
        return src.error(&path, At::Value, kind, message);
    }
    src.error(&path, At::Value, kind, requote(raw))
}

/// Step 2: the schema. Deserialises the whole document; if that fails inside a stage, the
/// stage is deserialised again by hand to find the exact field (see the module doc).
fn deserialize(src: &Source) -> Result<PipelineConfig, ConfigError> {
    let err = match serde_path_to_error::deserialize::<_, PipelineConfig>(src.root.clone()) {
        Ok(config) => return Ok(config),
        Err(err) => err,
    };
    let path = FieldPath::from_serde(err.path());
    if let [Seg::Key(s), Seg::Key(stage), ..] = path.segments() {
        if s == "stages" {
            let stage_path = FieldPath::root().key("stages").key(stage);
            if let Some(stage_value) = src.value_at(&stage_path) {
                check_stage(src, &stage_path, stage_value)?;
            }
        }
    }
    Err(schema_error(src, path, None, &err.inner().to_string()))
}

/// Deserialises one stage the way `StageConfig`'s derive would, but without losing the path:
/// `kind` first, then the remaining keys straight into the kind's parameter struct.
fn check_stage(
    src: &Source,
    stage_path: &FieldPath,
    stage: &Value,
) -> Result<StageConfig, ConfigError> {
    let kind = ErrorKind::Schema;
    let Some(mapping) = stage.as_mapping() else {
        let message = format!("expected {}, got {}", stage_expectation(), show_yaml(stage));
        return Err(src.error(stage_path, At::Value, kind, message));
    };
    let kind_path = stage_path.key("kind");
    let stage_kind = match mapping.get("kind") {
        Some(Value::String(k)) => k.as_str(),
        None => {
            let message = format!("missing required field \"kind\" ({})", kinds_list());
            return Err(at_pos(
                src.file,
                src.map.key_pos(stage_path),
                &kind_path,
                kind,
                message,
            ));
        }
        Some(other) => {
            let message = format!(
                "expected a stage kind ({}), got {}",
                kinds_list(),
                show_yaml(other)
            );
            return Err(src.error(&kind_path, At::Value, kind, message));
        }
    };
    let mut body = mapping.clone();
    body.remove("kind");
    let body = Value::Mapping(body);
    let to_error = |scope: Scope| {
        move |e: serde_path_to_error::Error<serde_yaml::Error>| {
            let path = stage_path.join(&FieldPath::from_serde(e.path()));
            schema_error(src, path, Some(scope), &e.inner().to_string())
        }
    };
    match StageKind::from_name(stage_kind) {
        Some(StageKind::Simulate) => serde_path_to_error::deserialize::<_, SimulateConfig>(body)
            .map(StageConfig::Simulate)
            .map_err(to_error(Scope::Simulate)),
        Some(StageKind::Render) => serde_path_to_error::deserialize::<_, RenderConfig>(body)
            .map(StageConfig::Render)
            .map_err(to_error(Scope::Render)),
        Some(StageKind::Train) => serde_path_to_error::deserialize::<_, TrainConfig>(body)
            .map(StageConfig::Train)
            .map_err(to_error(Scope::Train)),
        Some(StageKind::Evaluate) => serde_path_to_error::deserialize::<_, EvaluateConfig>(body)
            .map(StageConfig::Evaluate)
            .map_err(to_error(Scope::Evaluate)),
        Some(StageKind::Report) => serde_path_to_error::deserialize::<_, ReportConfig>(body)
            .map(StageConfig::Report)
            .map_err(to_error(Scope::Report)),
        None => {
            let message = format!(
                "unknown stage kind {}, expected {}",
                quote(stage_kind),
                kinds_list()
            );
            Err(src.error(&kind_path, At::Value, kind, message))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::parse;

    const QUICK: &str = r#"name: quick
seed: 7
threads: 2
stages:
  simulate:
    kind: simulate
    episodes: 40
    steps_per_episode: 60
    splits: {train: 0.7, val: 0.15, test: 0.15}
    instrument:
      wander_speed_mm_s: [0.4, 1.0]
  render:
    kind: render
    inputs: [simulate]
    resolution: 64
    lighting:
      ambient: [0.15, 0.35]
"#;

    #[test]
    fn stage_kinds_match_the_schema() {
        let with_train = format!(
            "{QUICK}  train:\n    kind: train\n    inputs: [simulate, render]\n    episodes: 4\n  evaluate:\n    kind: evaluate\n    inputs: [simulate, render, train]\n    episodes: 2\n    steps_per_episode: 5\n    policies: {{dqn: {{kind: dqn, model: train}}}}\n"
        );
        let p = parse(&with_train, "q.yaml").unwrap();
        let mut kinds: Vec<StageKind> = ["simulate", "render", "train", "evaluate"]
            .iter()
            .map(|n| p.config.stages[*n].kind())
            .collect();
        // A report needs an evaluate stage upstream to validate: checked on its own.
        let report: StageConfig = serde_yaml::from_str("{kind: report, inputs: [e]}").unwrap();
        kinds.push(report.kind());
        assert_eq!(kinds, StageKind::ALL);
    }

    #[test]
    fn hand_deserialisation_of_a_stage_agrees_with_serde() {
        let value: Value = serde_yaml::from_str(QUICK).unwrap();
        let map = positions::walk(QUICK).map;
        let src = Source {
            file: "q.yaml",
            map: &map,
            root: &value,
        };
        let config: PipelineConfig = serde_yaml::from_str(QUICK).unwrap();
        for (name, stage) in &config.stages {
            let path = FieldPath::root().key("stages").key(name);
            let by_hand = check_stage(&src, &path, src.value_at(&path).unwrap()).unwrap();
            assert_eq!(&by_hand, stage);
        }
    }

    #[test]
    fn strips_serde_yaml_locations_only() {
        assert_eq!(
            strip_location("did not find expected ',' or ']' at line 2 column 1, while parsing a flow sequence at line 1 column 7"),
            "did not find expected ',' or ']', while parsing a flow sequence at line 1 column 7"
        );
        assert_eq!(strip_location("no location here"), "no location here");
    }

    #[test]
    fn humanizes_serde_expectations() {
        assert_eq!(humanize_expected("u32"), "a non-negative integer");
        assert_eq!(humanize_expected("struct PipelineConfig"), "a mapping");
        assert_eq!(
            humanize_expected("an array of length 2"),
            "a list of 2 items"
        );
        assert_eq!(
            humanize_expected("2 elements in sequence"),
            "a list of 2 items"
        );
        assert_eq!(
            humanize_expected("`oracle` or `random`"),
            "\"oracle\" or \"random\""
        );
    }

    #[test]
    fn config_hash_ignores_formatting_but_not_values() {
        let base = parse(QUICK, "q.yaml").unwrap().config_hash();
        // Same settings: comments, flow vs block style, key order, quoting, number spelling,
        // and a default written out explicitly.
        let restyled = r#"# a comment
stages:
  render: {kind: render, inputs: ["simulate"], resolution: 64, lighting: {ambient: [0.15, 0.35]}}
  simulate:
    kind: simulate   # trailing comment
    steps_per_episode: 60
    episodes: 40
    splits:
      test: 0.15
      val: 0.15
      train: 0.70
    instrument: {wander_speed_mm_s: [4e-1, 1.0]}
    control_hz: 10
threads: 2
seed: 7
name: "quick"
"#;
        assert_eq!(parse(restyled, "other.yaml").unwrap().config_hash(), base);
        for (from, to) in [
            ("resolution: 64", "resolution: 65"),
            ("seed: 7", "seed: 8"),
            ("[0.4, 1.0]", "[0.4, 1.1]"),
        ] {
            let changed = parse(&QUICK.replace(from, to), "q.yaml")
                .unwrap()
                .config_hash();
            assert_ne!(changed, base, "{from} -> {to} kept the hash");
        }
    }

    #[test]
    fn stage_hash_follows_its_stage_only() {
        let a = parse(QUICK, "q.yaml").unwrap();
        let b = parse(&QUICK.replace("resolution: 64", "resolution: 96"), "q.yaml").unwrap();
        assert_eq!(a.stage_hash("simulate"), b.stage_hash("simulate"));
        assert_ne!(a.stage_hash("render"), b.stage_hash("render"));
        assert_ne!(a.config_hash(), b.config_hash());
        assert_ne!(a.stage_hash("nope"), a.stage_hash("simulate"));
        assert_eq!(a.config_hash().len(), 64);
    }

    #[test]
    fn config_hash_ignores_the_thread_count() {
        let two = parse(QUICK, "q.yaml").unwrap();
        let one = parse(&QUICK.replace("threads: 2", "threads: 1"), "q.yaml").unwrap();
        assert_eq!(one.config.threads, 1);
        assert_eq!(one.config_hash(), two.config_hash());
    }
}
