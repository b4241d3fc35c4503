//! Value checks on a parsed pipeline, run before any work so that a bad setting fails in
//! milliseconds with its line and column instead of hours later (or never, as a silently
//! implausible dataset).
//!
//! Single-field limits are one declarative table, [`RULES`], checked against the resolved
//! config (defaults filled in, via its JSON form). The same table words the expectation in a
//! type error (`resolution: big` -> "expected an integer >= 16 and <= 1024"), so the two kinds
//! of error never describe one field differently. Limits that involve two fields, the split
//! arithmetic and the stage graph are checked by hand below.

use super::config::{
    AgentKind, EvaluateConfig, PipelineConfig, PolicyKind, SimulateConfig, StageConfig,
};
use super::error::ErrorKind;
use super::graph;
use super::path::{FieldPath, Seg};
use super::positions::PositionMap;
use super::StageKind;
use crate::dataset::record::Split;
// The simulator's own split rule, so that the check and the run cannot disagree.
use super::split::split_counts;
use serde_json::Value as Json;
use std::collections::BTreeMap;

/// One end of an allowed interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bound {
    Free,
    Incl(f64),
    Excl(f64),
}

/// The allowed values of one field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// A whole number in `min..=max`.
    Int { min: u64, max: Option<u64> },
    /// A finite number within the bounds.
    Num { low: Bound, high: Bound },
    /// A `[low, high]` pair of finite numbers with `low <= high`, both within the bounds.
    Range { low: Bound, high: Bound },
}

/// Which part of the file a rule's field path is relative to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// The top level of the file.
    Top,
    /// A stage of kind `simulate` (`stages.<name>.`).
    Simulate,
    /// A stage of kind `render`.
    Render,
    /// A stage of kind `train`.
    Train,
    /// A stage of kind `evaluate`.
    Evaluate,
    /// A stage of kind `report`.
    Report,
}

impl Scope {
    pub fn of(stage: &StageConfig) -> Scope {
        match stage {
            StageConfig::Simulate(_) => Scope::Simulate,
            StageConfig::Render(_) => Scope::Render,
            StageConfig::Train(_) => Scope::Train,
            StageConfig::Evaluate(_) => Scope::Evaluate,
            StageConfig::Report(_) => Scope::Report,
        }
    }
}

/// A rule for the field at the dotted path `field` of `scope`.
#[derive(Debug, Clone, Copy)]
pub struct FieldRule {
    pub scope: Scope,
    pub field: &'static str,
    pub rule: Rule,
}

use Bound::{Excl, Free, Incl};
use Scope::{Evaluate, Render, Report, Simulate, Top, Train};

const fn int(scope: Scope, field: &'static str, min: u64, max: Option<u64>) -> FieldRule {
    FieldRule {
        scope,
        field,
        rule: Rule::Int { min, max },
    }
}
const fn num(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    FieldRule {
        scope,
        field,
        rule: Rule::Num { low, high },
    }
}
const fn range(scope: Scope, field: &'static str, low: Bound, high: Bound) -> FieldRule {
    FieldRule {
        scope,
        field,
        rule: Rule::Range { low, high },
    }
}

/// Single-field limits. Physical reasons, where not obvious: an eye globe is 10-13 mm in
/// radius, so (5, 20) mm admits every real eye and rejects unit mistakes (m, cm, µm); a trocar
/// enters between the anterior pole (0°) and the equator (90°); a microscope's full field of
/// view must be under 90° for the pinhole model to hold; frequencies must be positive while
/// amplitudes, speeds and rates may be 0 (the effect switched off); colour temperatures of
/// real light sources lie in 1000-20000 K.
pub const RULES: &[FieldRule] = &[
    int(Top, "threads", 1, Some(256)),
    int(Simulate, "episodes", 1, None),
    int(Simulate, "steps_per_episode", 1, None),
    num(Simulate, "splits.train", Incl(0.0), Incl(1.0)),
    num(Simulate, "splits.val", Incl(0.0), Incl(1.0)),
    num(Simulate, "splits.test", Incl(0.0), Incl(1.0)),
    num(Simulate, "control_hz", Excl(0.0), Free),
    int(Simulate, "physics_substeps", 1, None),
    num(Simulate, "eye.radius_mm", Excl(5.0), Excl(20.0)),
    num(Simulate, "eye.wall_thickness_mm", Excl(0.0), Free),
    num(Simulate, "eye.motion_mm", Incl(0.0), Free),
    num(Simulate, "eye.motion_time_constant_s", Excl(0.0), Free),
    num(Simulate, "instrument.shaft_diameter_mm", Excl(0.0), Free),
    num(Simulate, "instrument.marker_diameter_mm", Excl(0.0), Free),
    num(Simulate, "instrument.marker_offset_mm", Excl(0.0), Free),
    num(
        Simulate,
        "instrument.trocar_polar_deg",
        Excl(0.0),
        Excl(90.0),
    ),
    range(
        Simulate,
        "instrument.trocar_azimuth_deg",
        Incl(-360.0),
        Incl(360.0),
    ),
    num(Simulate, "instrument.workspace_radius_mm", Excl(0.0), Free),
    range(Simulate, "instrument.marker_height_mm", Excl(0.0), Free),
    range(Simulate, "instrument.wander_speed_mm_s", Incl(0.0), Free),
    num(
        Simulate,
        "instrument.wander_time_constant_s",
        Excl(0.0),
        Free,
    ),
    range(Simulate, "instrument.tremor_hz", Excl(0.0), Free),
    range(Simulate, "instrument.tremor_amplitude_mm", Incl(0.0), Free),
    num(Simulate, "instrument.quick_move_rate_hz", Incl(0.0), Free),
    range(
        Simulate,
        "instrument.quick_move_distance_mm",
        Incl(0.0),
        Free,
    ),
    num(
        Simulate,
        "instrument.quick_move_duration_s",
        Excl(0.0),
        Free,
    ),
    num(Simulate, "instrument.contact_distance_mm", Incl(0.0), Free),
    num(Simulate, "microscope.working_distance_mm", Excl(0.0), Free),
    num(
        Simulate,
        "microscope.field_of_view_deg",
        Excl(0.0),
        Excl(90.0),
    ),
    num(
        Simulate,
        "microscope.field_stop_fraction",
        Excl(0.0),
        Incl(1.0),
    ),
    num(Simulate, "microscope.action_step_mm", Excl(0.0), Free),
    num(Simulate, "microscope.joint_travel_mm", Excl(0.0), Free),
    num(Simulate, "microscope.servo_hz", Excl(0.0), Free),
    num(Simulate, "behaviour.random_fraction", Incl(0.0), Incl(1.0)),
    int(Render, "resolution", 16, Some(1024)),
    int(Render, "row_group_rows", 1, None),
    range(Render, "lighting.spot_offset_mm", Incl(0.0), Free),
    range(Render, "lighting.spot_radius_mm", Excl(0.0), Free),
    range(Render, "lighting.intensity", Incl(0.0), Free),
    range(
        Render,
        "lighting.colour_temperature_k",
        Incl(1000.0),
        Incl(20000.0),
    ),
    range(Render, "lighting.ambient", Incl(0.0), Free),
    num(Render, "lighting.drift_mm", Incl(0.0), Free),
    range(Render, "lighting.shadow_strength", Incl(0.0), Incl(1.0)),
    range(Render, "optics.noise_sigma", Incl(0.0), Free),
    num(Render, "optics.defocus_px_per_mm", Incl(0.0), Free),
    range(Render, "optics.focus_height_mm", Free, Free),
    int(Train, "episodes", 1, None),
    int(Train, "episodes_per_round", 1, Some(256)),
    num(Train, "gamma", Incl(0.0), Excl(1.0)),
    num(Train, "learning_rate", Excl(0.0), Incl(1.0)),
    num(Train, "learning_rate_final_fraction", Excl(0.0), Incl(1.0)),
    int(Train, "batch_size", 1, Some(4096)),
    int(Train, "buffer_size", 1, None),
    int(Train, "train_every", 1, None),
    int(Train, "target_update_every", 1, None),
    num(Train, "tau", Excl(0.0), Incl(1.0)),
    num(Train, "max_grad_norm", Excl(0.0), Free),
    num(Train, "lost_marker_penalty_mm", Incl(0.0), Free),
    num(Train, "exploration.initial", Incl(0.0), Incl(1.0)),
    num(Train, "exploration.final", Incl(0.0), Incl(1.0)),
    num(Train, "exploration.fraction", Excl(0.0), Incl(1.0)),
    int(Train, "eval_every", 1, None),
    int(Train, "eval_frames", 1, None),
    int(Train, "checkpoint_every", 1, None),
    int(Train, "network.channels.0", 1, Some(1024)),
    int(Train, "network.channels.1", 1, Some(1024)),
    int(Train, "network.channels.2", 1, Some(1024)),
    int(Train, "network.dense.0", 1, Some(65536)),
    int(Train, "network.dense.1", 1, Some(65536)),
    num(Train, "network.dropout", Incl(0.0), Excl(1.0)),
    int(Train, "tabular.bins_per_axis", 1, Some(101)),
    num(Train, "tabular.range_fraction", Excl(0.0), Incl(1.0)),
    num(Train, "tabular.learning_rate", Excl(0.0), Incl(1.0)),
    int(Evaluate, "episodes", 1, None),
    int(Evaluate, "steps_per_episode", 1, None),
    num(Evaluate, "tolerance_mm", Excl(0.0), Free),
    int(Evaluate, "bootstrap_resamples", 1, Some(1_000_000)),
    num(Evaluate, "unambiguous_min_error_mm", Incl(0.0), Free),
    num(Evaluate, "unambiguous_axis_ratio", Incl(1.0), Free),
    int(Report, "sample_frames", 0, Some(64)),
];

fn lower_text(b: Bound) -> Option<String> {
    match b {
        Free => None,
        Incl(x) => Some(format!(">= {x}")),
        Excl(x) => Some(format!("> {x}")),
    }
}

fn upper_text(b: Bound) -> Option<String> {
    match b {
        Free => None,
        Incl(x) => Some(format!("<= {x}")),
        Excl(x) => Some(format!("< {x}")),
    }
}

fn above(x: f64, b: Bound) -> bool {
    match b {
        Free => true,
        Incl(l) => x >= l,
        Excl(l) => x > l,
    }
}

fn below(x: f64, b: Bound) -> bool {
    match b {
        Free => true,
        Incl(h) => x <= h,
        Excl(h) => x < h,
    }
}

impl Rule {
    /// What the field must be, worded to follow "expected ".
    pub fn describe(&self) -> String {
        match *self {
            Rule::Int { min, max: None } => format!("an integer >= {min}"),
            Rule::Int {
                min,
                max: Some(max),
            } => format!("an integer >= {min} and <= {max}"),
            Rule::Num { low, high } => {
                let parts: Vec<String> = [lower_text(low), upper_text(high)]
                    .into_iter()
                    .flatten()
                    .collect();
                if parts.is_empty() {
                    "a finite number".to_string()
                } else {
                    format!("a number {}", parts.join(" and "))
                }
            }
            Rule::Range { low, high } => {
                let lo = match low {
                    Free => String::new(),
                    Incl(x) => format!("{x} <= "),
                    Excl(x) => format!("{x} < "),
                };
                let hi = match high {
                    Free => String::new(),
                    Incl(x) => format!(" <= {x}"),
                    Excl(x) => format!(" < {x}"),
                };
                format!("a range [low, high] with {lo}low <= high{hi}")
            }
        }
    }

    /// Whether a resolved (JSON) value satisfies the rule. Non-finite floats serialise to
    /// JSON null, so they fail every numeric rule, as they should.
    pub fn accepts(&self, v: &Json) -> bool {
        let finite = |v: &Json| v.as_f64().filter(|x| x.is_finite());
        match *self {
            Rule::Int { min, max } => v
                .as_u64()
                .is_some_and(|x| x >= min && max.is_none_or(|m| x <= m)),
            Rule::Num { low, high } => finite(v).is_some_and(|x| above(x, low) && below(x, high)),
            Rule::Range { low, high } => match v.as_array().map(Vec::as_slice) {
                Some([a, b]) => match (finite(a), finite(b)) {
                    (Some(a), Some(b)) => a <= b && above(a, low) && below(b, high),
                    _ => false,
                },
                _ => false,
            },
        }
    }
}

/// The rule for `field` (a path relative to its scope), if the table has one.
pub fn rule_for(scope: Scope, field: &FieldPath) -> Option<&'static FieldRule> {
    RULES
        .iter()
        .find(|r| r.scope == scope && FieldPath::from_dotted(r.field) == *field)
}

/// How the value at `path` (a full path) must look, for a type error there: the rule's
/// wording when the table has a rule for it. `stage_scope` is the kind of the stage the path
/// is in, when known.
pub fn expectation(path: &FieldPath, stage_scope: Option<Scope>) -> Option<String> {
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

const EVALUATE_INPUTS: &str =
    "a list of a simulate stage, a render stage that reads it, then the train stages evaluated";
const REPORT_INPUTS: &str = "a list holding the name of one evaluate stage";

const NAME_EXPECTATION: &str =
    "a non-empty name of letters, digits, \"_\" and \"-\" (it names output folders)";

/// Where an issue points: at the key naming the field (for a bad name) or at its value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum At {
    Key,
    Value,
}

/// One failed check, before it is given a position.
#[derive(Debug, Clone, PartialEq)]
pub struct Issue {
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

/// Whether `s` can name a folder on every platform without quoting or escaping:
/// `[A-Za-z0-9_-]+`.
pub fn is_safe_name(s: &str) -> bool {
    !s.is_empty()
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
pub fn check(config: &PipelineConfig, written: &PositionMap) -> Vec<Issue> {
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
    let check_rules = |scope: Scope, base: &FieldPath, root: &Json, out: &mut Vec<Issue>| {
        for r in RULES.iter().filter(|r| r.scope == scope) {
            let rel = FieldPath::from_dotted(r.field);
            let v = json_at(root, &rel).unwrap_or(&Json::Null);
            if !r.rule.accepts(v) {
                let path = base.join(&rel);
                let message = format!("expected {}, got {}", r.rule.describe(), got(&path, v));
                out.push(Issue::value(path, message));
            }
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
    check_rules(Scope::Top, &FieldPath::root(), &json, &mut out);

    let stages_path = FieldPath::root().key("stages");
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
                    "stage name {} is not a safe folder name: use only letters, digits, \"_\" and \"-\"",
                    show_json(&Json::String(name.clone()))
                ),
            });
        }
        let stage_json = json
            .get("stages")
            .and_then(|s| s.get(name))
            .unwrap_or(&Json::Null);
        check_rules(Scope::of(stage), &base, stage_json, &mut out);
        if let StageConfig::Simulate(s) = stage {
            check_simulate(s, &base, written, &mut out);
        }
        if let StageConfig::Evaluate(e) = stage {
            check_policies(e, &base, &mut out);
        }
    }
    check_graph(config, &stages_path, &mut out);
    out
}

fn finite_in(x: f64, lo: f64, hi: f64) -> bool {
    x.is_finite() && lo <= x && x <= hi
}

/// Cross-field limits of a simulate stage. Each runs only when the fields it combines passed
/// their own rules, so that one mistake gives one message.
fn check_simulate(
    s: &SimulateConfig,
    base: &FieldPath,
    written: &PositionMap,
    out: &mut Vec<Issue>,
) {
    let default_note = |p: &FieldPath| {
        if written.is_written(p) {
            ""
        } else {
            " (the default)"
        }
    };

    let sp = &s.splits;
    let fractions = [sp.train, sp.val, sp.test];
    if fractions.iter().all(|&f| finite_in(f, 0.0, 1.0)) {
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
        } else if s.episodes >= 1 {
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
    let radius_ok = eye.radius_mm.is_finite() && eye.radius_mm > 5.0 && eye.radius_mm < 20.0;
    let wall_ok = eye.wall_thickness_mm.is_finite() && eye.wall_thickness_mm > 0.0;
    if radius_ok && wall_ok && eye.wall_thickness_mm >= eye.radius_mm / 4.0 {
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
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if positive(ins.shaft_diameter_mm)
        && positive(ins.marker_diameter_mm)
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
    if radius_ok
        && wall_ok
        && eye.wall_thickness_mm < eye.radius_mm / 4.0
        && positive(ins.workspace_radius_mm)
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

/// The policies of an evaluate stage, one by one: a safe name, a model exactly where one is
/// needed, a gain only for the visual servo. Whether the model is the right kind of train stage
/// is a graph check.
fn check_policies(e: &EvaluateConfig, base: &FieldPath, out: &mut Vec<Issue>) {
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
        let needs_model = matches!(p.kind, PolicyKind::Dqn | PolicyKind::Tabular);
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
                    "a {} policy has no model; \"model\" is for dqn and tabular policies",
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
            _ => continue,
        };
        if let Some(StageConfig::Train(t)) = stages.get(model) {
            if t.agent != want {
                let agent = match t.agent {
                    AgentKind::Dqn => "dqn",
                    AgentKind::Tabular => "tabular",
                };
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
fn check_graph(config: &PipelineConfig, stages_path: &FieldPath, out: &mut Vec<Issue>) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::positions::walk;

    const MINIMAL: &str = "name: t\nseed: 1\nstages:\n  sim:\n    kind: simulate\n    episodes: 10\n    steps_per_episode: 5\n  ren:\n    kind: render\n    inputs: [sim]\n  tr:\n    kind: train\n    inputs: [sim, ren]\n    episodes: 3\n  ev:\n    kind: evaluate\n    inputs: [sim, ren, tr]\n    episodes: 2\n    steps_per_episode: 4\n    policies:\n      dqn: {kind: dqn, model: tr}\n      servo: {kind: visual_servo}\n";

    fn parse(text: &str) -> (PipelineConfig, PositionMap) {
        (serde_yaml::from_str(text).unwrap(), walk(text).map)
    }

    #[test]
    fn every_rule_names_a_field_of_its_scope() {
        let (config, _) = parse(MINIMAL);
        let json = serde_json::to_value(&config).unwrap();
        // A report stage needs an evaluate stage to pass the graph check; its rules are checked
        // on a report stage alone.
        let report: StageConfig = serde_yaml::from_str("{kind: report, inputs: [e]}").unwrap();
        let report = serde_json::to_value(&report).unwrap();
        for r in RULES {
            let root = match r.scope {
                Scope::Top => &json,
                Scope::Simulate => &json["stages"]["sim"],
                Scope::Render => &json["stages"]["ren"],
                Scope::Train => &json["stages"]["tr"],
                Scope::Evaluate => &json["stages"]["ev"],
                Scope::Report => &report,
            };
            let v = json_at(root, &FieldPath::from_dotted(r.field));
            assert!(v.is_some(), "rule for {} names no field", r.field);
            // And the defaults satisfy every rule.
            assert!(
                r.rule.accepts(v.unwrap()),
                "default of {} breaks its rule",
                r.field
            );
        }
    }

    #[test]
    fn minimal_config_with_defaults_passes() {
        let (config, map) = parse(MINIMAL);
        assert_eq!(check(&config, &map), vec![]);
    }

    #[test]
    fn describes_rules() {
        assert_eq!(
            Rule::Int {
                min: 16,
                max: Some(1024)
            }
            .describe(),
            "an integer >= 16 and <= 1024"
        );
        assert_eq!(
            Rule::Num {
                low: Excl(0.0),
                high: Incl(1.0)
            }
            .describe(),
            "a number > 0 and <= 1"
        );
        assert_eq!(
            Rule::Range {
                low: Incl(1000.0),
                high: Incl(20000.0)
            }
            .describe(),
            "a range [low, high] with 1000 <= low <= high <= 20000"
        );
        assert_eq!(
            Rule::Range {
                low: Free,
                high: Free
            }
            .describe(),
            "a range [low, high] with low <= high"
        );
    }

    #[test]
    fn rules_accept_and_reject() {
        let r = Rule::Range {
            low: Excl(0.0),
            high: Free,
        };
        assert!(r.accepts(&serde_json::json!([1.0, 2.0])));
        assert!(r.accepts(&serde_json::json!([1.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([2.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([0.0, 1.0])));
        assert!(!r.accepts(&serde_json::json!([null, 1.0])));
        let n = Rule::Num {
            low: Excl(5.0),
            high: Excl(20.0),
        };
        assert!(n.accepts(&serde_json::json!(12)));
        assert!(!n.accepts(&serde_json::json!(20.0)));
        assert!(!n.accepts(&Json::Null));
        let i = Rule::Int {
            min: 1,
            max: Some(256),
        };
        assert!(i.accepts(&serde_json::json!(256)) && !i.accepts(&serde_json::json!(0)));
    }

    #[test]
    fn names_type_error_expectations_from_the_table() {
        let p = FieldPath::from_dotted("stages.r.resolution");
        assert_eq!(
            expectation(&p, Some(Scope::Render)).as_deref(),
            Some("an integer >= 16 and <= 1024")
        );
        assert_eq!(
            expectation(&FieldPath::from_dotted("threads"), None).as_deref(),
            Some("an integer >= 1 and <= 256")
        );
        let elem = FieldPath::from_dotted("stages.r.lighting.ambient").index(0);
        assert_eq!(
            expectation(&elem, Some(Scope::Render)).as_deref(),
            Some("a number")
        );
        assert_eq!(expectation(&p, Some(Scope::Simulate)), None);
    }

    #[test]
    fn cross_field_checks_mark_defaults() {
        let text = MINIMAL.replace(
            "    steps_per_episode: 5\n",
            "    steps_per_episode: 5\n    instrument: {shaft_diameter_mm: 2.0}\n",
        );
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 1, "{issues:?}");
        assert_eq!(
            issues[0].path.to_string(),
            "stages.sim.instrument.marker_diameter_mm"
        );
        assert!(
            issues[0].message.ends_with("got 1.2 (the default)"),
            "{}",
            issues[0].message
        );
    }

    #[test]
    fn starved_splits_are_reported_at_episodes() {
        let text = MINIMAL.replace("episodes: 10", "episodes: 2");
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 1, "{issues:?}");
        assert_eq!(issues[0].path.to_string(), "stages.sim.episodes");
        assert!(
            issues[0].message.contains("got 2 (train 2, val 0, test 0)"),
            "{}",
            issues[0].message
        );
    }

    #[test]
    fn a_report_reads_one_evaluate_stage_and_is_the_only_one() {
        let text = format!(
            "{MINIMAL}  rep:\n    kind: report\n    inputs: [tr]\n  rep2:\n    kind: report\n    inputs: [tr, ren]\n    sample_frames: 65\n"
        );
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        let shown: Vec<(String, &str)> = issues
            .iter()
            .map(|i| (i.path.to_string(), i.message.as_str()))
            .collect();
        assert_eq!(issues.len(), 4, "{shown:?}");
        assert!(shown.iter().any(|(p, m)| p == "stages.rep2.sample_frames"
            && m.starts_with("expected an integer >= 0 and <= 64")));
        assert!(shown
            .iter()
            .any(|(p, m)| p == "stages.rep2" && m.contains("at most one report stage")));
        assert!(shown.iter().any(|(p, m)| p == "stages.rep.inputs[0]"
            && m.contains("reads exactly one evaluate stage, but \"tr\" is a train stage")));
        assert!(shown
            .iter()
            .any(|(p, m)| p == "stages.rep2.inputs" && m.ends_with("got 2 inputs")));
    }

    #[test]
    fn safe_names() {
        assert!(is_safe_name("run_1-b"));
        assert!(!is_safe_name(""));
        assert!(!is_safe_name("a b"));
        assert!(!is_safe_name("../x"));
        assert!(!is_safe_name("é"));
    }

    #[test]
    fn evaluate_policies_are_checked_where_they_are_written() {
        let text = MINIMAL
            .replace("dqn: {kind: dqn, model: tr}", "dqn: {kind: tabular, model: tr}")
            .replace("servo: {kind: visual_servo}", "servo: {kind: visual_servo, model: tr}\n      bad: {kind: dqn, model: nope}\n      g: {kind: random, gain: 2}");
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        let got: Vec<(String, &str)> = issues
            .iter()
            .map(|i| (i.path.to_string(), i.message.as_str()))
            .collect();
        let paths: Vec<&str> = got.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(
            paths,
            [
                "stages.ev.policies.g.gain",
                "stages.ev.policies.servo.model",
                "stages.ev.policies.bad.model",
                "stages.ev.policies.dqn.model",
            ],
            "{got:?}"
        );
        assert!(got[3].1.contains("trains agent dqn"), "{}", got[3].1);
        assert!(
            got[2].1.contains("not one of this stage's train inputs"),
            "{}",
            got[2].1
        );
    }

    #[test]
    fn evaluate_inputs_must_start_with_simulate_and_render() {
        let text = MINIMAL.replace("inputs: [sim, ren, tr]", "inputs: [ren, sim, tr]");
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 1, "{issues:?}");
        assert_eq!(issues[0].path.to_string(), "stages.ev.inputs");
        let text = MINIMAL.replace("inputs: [sim, ren, tr]", "inputs: [sim, ren, ren]");
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 2, "{issues:?}"); // ren is no train stage; tr is no input
        assert_eq!(issues[0].path.to_string(), "stages.ev.inputs[2]");
    }
}
