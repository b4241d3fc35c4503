//! Tests of the whole check on small pipelines.

use super::rules::RULES;
use super::*;
use crate::pipeline::config::{PenaltySetting, SimulateConfig, TrainConfig};
use crate::pipeline::positions::walk;

const MINIMAL: &str = "name: t\nseed: 1\nstages:\n  sim:\n    kind: simulate\n    episodes: 10\n    steps_per_episode: 5\n  ren:\n    kind: render\n    inputs: [sim]\n  tr:\n    kind: train\n    inputs: [sim, ren]\n    episodes: 3\n  ev:\n    kind: evaluate\n    inputs: [sim, ren, tr]\n    episodes: 2\n    steps_per_episode: 4\n    policies:\n      dqn: {kind: dqn, model: tr}\n      servo: {kind: visual_servo}\n";

fn parse(text: &str) -> (PipelineConfig, PositionMap) {
    (serde_yaml::from_str(text).unwrap(), walk(text).map)
}

/// A simulate stage with every scene condition on, each value inside its rule.
const SCENE_CONDITIONS_ON: &str = "{episodes: 10, steps_per_episode: 5, \
    eye: {saccade_rate_hz: 0.5, saccade_amplitude_mm: [0.3, 0.8], saccade_duration_s: 0.04}, \
    instrument: {start_offset_fraction: [0.5, 0.9]}, microscope: {latency_steps: 2}}";

#[test]
fn every_rule_names_a_field_of_its_scope() {
    let (config, _) = parse(MINIMAL);
    let json = serde_json::to_value(&config).unwrap();
    // A report stage needs an evaluate stage to pass the graph check; its rules are checked
    // on a report stage alone.
    let report: StageConfig = serde_yaml::from_str("{kind: report, inputs: [e]}").unwrap();
    let report = serde_json::to_value(&report).unwrap();
    // The optional fields, set to their defaults where they have one.
    let options: TrainConfig = serde_yaml::from_str(
        "{inputs: [sim, ren], episodes: 3, early_stopping_patience: 3, demonstrations: {}, \
         augment: {}}",
    )
    .unwrap();
    let options = serde_json::to_value(&options).unwrap();
    // Every condition on, at its defaults.
    let render_conditions: StageConfig = serde_yaml::from_str(
        "{kind: render, inputs: [sim], conditions: {glare: {}, second_instrument: {}, \
         motion_blur: {}, haze: {}, floaters: {}, blob: {}, distractors: {}}}",
    )
    .unwrap();
    let render_conditions = serde_json::to_value(&render_conditions).unwrap();
    // The simulate stage's conditions, off by default and so absent from `json`, switched on.
    let conditions: SimulateConfig = serde_yaml::from_str(SCENE_CONDITIONS_ON).unwrap();
    let conditions = serde_json::to_value(&conditions).unwrap();
    // The top level's optional `resources`, every field set.
    let mut top = json.clone();
    top["resources"] = serde_json::json!({"cpus": 2, "memory_mb": 4096, "time_min": 120});
    for r in RULES {
        let root = match r.scope {
            Scope::Top if r.optional => &top,
            Scope::Top => &json,
            Scope::Simulate if r.optional => &conditions,
            Scope::Simulate => &json["stages"]["sim"],
            Scope::Render if r.optional => &render_conditions,
            Scope::Render => &json["stages"]["ren"],
            Scope::Train if r.optional => &options,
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

#[test]
fn oversized_counts_rates_and_names_are_rejected_before_any_work() {
    // Each of these passed validation and then aborted, hung or failed late (issue 12: a 1.4 TB
    // allocation, a hang in the physics loop, `time_s` 0 in every row, "File name too long").
    let cases = [
        (
            "    steps_per_episode: 5\n",
            "    steps_per_episode: 4000000000\n",
            "stages.sim.steps_per_episode",
        ),
        (
            "    steps_per_episode: 5\n",
            "    steps_per_episode: 5\n    physics_substeps: 4000000000\n",
            "stages.sim.physics_substeps",
        ),
        (
            "    steps_per_episode: 5\n",
            "    steps_per_episode: 5\n    control_hz: 1.0e308\n",
            "stages.sim.control_hz",
        ),
        (
            "    episodes: 10\n",
            "    episodes: 4000000000\n",
            "stages.sim.episodes",
        ),
    ];
    for (from, to, path) in cases {
        let (config, map) = parse(&MINIMAL.replacen(from, to, 1));
        let issues = check(&config, &map);
        assert!(
            issues.iter().any(|i| i.path.to_string() == path),
            "{path}: {issues:?}"
        );
    }
    let long = "n".repeat(MAX_NAME_BYTES + 1);
    let (config, map) = parse(&MINIMAL.replacen("name: t\n", &format!("name: {long}\n"), 1));
    assert!(check(&config, &map)
        .iter()
        .any(|i| i.path.to_string() == "name"));
    let (config, map) = parse(
        &MINIMAL
            .replacen("  ren:\n", &format!("  {long}:\n"), 1)
            .replace("[sim, ren]", &format!("[sim, {long}]"))
            .replace("[sim, ren, tr]", &format!("[sim, {long}, tr]")),
    );
    assert!(check(&config, &map)
        .iter()
        .any(|i| i.path.to_string() == format!("stages.{long}")));
    let ok = "n".repeat(MAX_NAME_BYTES);
    let (config, map) = parse(&MINIMAL.replacen("name: t\n", &format!("name: {ok}\n"), 1));
    assert_eq!(check(&config, &map), vec![]);
}

#[test]
fn a_lost_marker_penalty_below_the_discounted_floor_is_rejected() {
    // The paper's gamma 0.9 with a 10 mm penalty over 100-step episodes: losing the marker near
    // the field stop (4.67 mm from the centre with the default microscope) would beat
    // re-centring it, whose discounted cost approaches 4.67 / (1 - 0.9) = 46.7 mm.
    let text = MINIMAL
        .replace(
            "steps_per_episode: 5\n  ren",
            "steps_per_episode: 100\n  ren",
        )
        .replace(
            "    episodes: 3\n",
            "    episodes: 3\n    gamma: 0.9\n    lost_marker_penalty_mm: 10\n",
        );
    let (config, map) = parse(&text);
    let issues = check(&config, &map);
    assert_eq!(issues.len(), 1, "{issues:?}");
    assert_eq!(
        issues[0].path.to_string(),
        "stages.tr.lost_marker_penalty_mm"
    );
    assert!(
        issues[0].message.contains("at least 46.66 mm"),
        "{}",
        issues[0].message
    );
    // At the floor, above it, and `auto` pass.
    for ok in ["46.7", "100", "auto"] {
        let text = text.replace(
            "lost_marker_penalty_mm: 10",
            &format!("lost_marker_penalty_mm: {ok}"),
        );
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert!(issues.is_empty(), "{ok}: {issues:?}");
    }
    // A short horizon lowers the floor: gamma 0.5 over 60 steps needs 2 x 4.67 mm.
    let quick = text.replace("gamma: 0.9", "gamma: 0.5").replace(
        "steps_per_episode: 100\n  ren",
        "steps_per_episode: 60\n  ren",
    );
    let (config, map) = parse(&quick);
    let issues = check(&config, &map);
    assert!(issues.is_empty(), "{issues:?}");
}

#[test]
fn auto_penalty_is_the_floor_and_records_as_written() {
    let (config, _) = parse(MINIMAL);
    let (StageConfig::Simulate(sim), StageConfig::Train(tr)) =
        (&config.stages["sim"], &config.stages["tr"])
    else {
        panic!("fixture kinds")
    };
    assert_eq!(tr.lost_marker_penalty_mm, PenaltySetting::Auto);
    let floor = tr.penalty_floor_mm(sim);
    // R (1 - 0.9^5) / (1 - 0.9) with R = 40 tan(7 deg) 0.95.
    let r = 40.0 * 7f64.to_radians().tan() * 0.95;
    assert!((floor - r * (1.0 - 0.9f64.powi(5)) / 0.1).abs() < 1e-9);
    assert_eq!(tr.lost_marker_penalty_mm(sim), floor);
    let json = serde_json::to_value(tr).unwrap();
    assert_eq!(json["lost_marker_penalty_mm"], "auto");
    let written: TrainConfig = serde_json::from_value(serde_json::json!({
        "inputs": ["sim", "ren"], "episodes": 1, "lost_marker_penalty_mm": 12.5
    }))
    .unwrap();
    assert_eq!(written.lost_marker_penalty_mm, PenaltySetting::Mm(12.5));
    assert_eq!(
        serde_json::to_value(&written).unwrap()["lost_marker_penalty_mm"],
        12.5
    );
}

#[test]
fn the_near_optimal_epsilon_is_finite_non_negative_and_below_the_action_step() {
    let with = |eps: &str| {
        let text = MINIMAL.replace(
            "    episodes: 2\n",
            &format!("    episodes: 2\n    near_optimal_epsilon_mm: {eps}\n"),
        );
        let (config, map) = parse(&text);
        check(&config, &map)
            .into_iter()
            .map(|i| format!("{}: {}", i.path, i.message))
            .collect::<Vec<_>>()
    };
    assert_eq!(with("0"), Vec::<String>::new());
    assert_eq!(with("0.29"), Vec::<String>::new());
    for bad in ["-0.01", ".nan", ".inf"] {
        let got = with(bad);
        assert_eq!(got.len(), 1, "{bad}: {got:?}");
        assert!(
            got[0].starts_with("stages.ev.near_optimal_epsilon_mm: expected a number >= 0"),
            "{got:?}"
        );
    }
    // The default scene's action step is 0.3 mm.
    let got = with("0.3");
    assert_eq!(got.len(), 1, "{got:?}");
    assert!(
        got[0].contains("< the action step of sim (microscope.action_step_mm = 0.3), got 0.3"),
        "{got:?}"
    );
}

#[test]
fn a_bootstrap_too_large_for_its_episodes_is_rejected_before_any_work() {
    // One million resamples of 100 episodes ran past five minutes at 1.2 GB (issue 12).
    let text = MINIMAL.replacen(
        "    episodes: 2\n",
        "    episodes: 100\n    bootstrap_resamples: 1000000\n",
        1,
    );
    let (config, map) = parse(&text);
    let issues = check(&config, &map);
    assert!(
        issues
            .iter()
            .any(|i| i.path.to_string() == "stages.ev.bootstrap_resamples"
                && i.message.contains("100000000 episode draws")),
        "{issues:?}"
    );
    // The default (1000) with as many episodes is fine.
    let text = MINIMAL.replacen("    episodes: 2\n", "    episodes: 100\n", 1);
    let (config, map) = parse(&text);
    assert_eq!(check(&config, &map), vec![]);
}

/// The issues of [`MINIMAL`] with `extra` lines added to its train stage `tr`.
fn train_issues(extra: &str) -> Vec<Issue> {
    let text = MINIMAL.replace("    episodes: 3\n", &format!("    episodes: 3\n{extra}"));
    let (config, map) = parse(&text);
    check(&config, &map)
}

/// Whether an issue at `path` says `words`.
fn has_issue(issues: &[Issue], path: &str, words: &str) -> bool {
    issues
        .iter()
        .any(|i| i.path.to_string() == path && i.message.contains(words))
}

#[test]
fn model_selection_is_for_a_dqn_only() {
    assert_eq!(train_issues("    model_selection: best_val\n"), vec![]);
    let issues = train_issues("    agent: tabular\n    model_selection: best_val\n");
    assert!(
        has_issue(&issues, "stages.tr.model_selection", "tabular"),
        "{issues:?}"
    );
}

#[test]
fn network_options_are_for_the_agents_with_a_network() {
    let on = "    network: {previous_action: true, dueling: true}\n";
    assert_eq!(train_issues(on), vec![]);
    let supervised = train_issues(&format!("    agent: supervised\n{on}"));
    assert!(
        !supervised
            .iter()
            .any(|i| i.path.to_string().contains("network")),
        "{supervised:?}"
    );
    let issues = train_issues(&format!("    agent: tabular\n{on}"));
    for key in ["dueling", "previous_action"] {
        let path = format!("stages.tr.network.{key}");
        assert!(has_issue(&issues, &path, "tabular"), "{key}: {issues:?}");
    }
}

#[test]
fn n_step_is_one_to_ten_and_for_a_dqn_only() {
    assert_eq!(train_issues("    n_step: 3\n"), vec![]);
    for bad in ["0", "11"] {
        let issues = train_issues(&format!("    n_step: {bad}\n"));
        assert!(
            has_issue(&issues, "stages.tr.n_step", ""),
            "{bad}: {issues:?}"
        );
    }
    let issues = train_issues("    agent: supervised\n    n_step: 3\n");
    assert!(
        has_issue(&issues, "stages.tr.n_step", "supervised"),
        "{issues:?}"
    );
}

#[test]
fn advantage_learning_is_in_zero_to_one_and_for_a_dqn_only() {
    assert_eq!(train_issues("    advantage_learning: 0.9\n"), vec![]);
    for bad in ["1.0", "-0.1"] {
        let issues = train_issues(&format!("    advantage_learning: {bad}\n"));
        assert!(
            has_issue(&issues, "stages.tr.advantage_learning", ""),
            "{bad}: {issues:?}"
        );
    }
    let issues = train_issues("    agent: tabular\n    advantage_learning: 0.5\n");
    assert!(
        has_issue(&issues, "stages.tr.advantage_learning", "tabular"),
        "{issues:?}"
    );
}

#[test]
fn a_description_is_free_text_of_at_most_1000_bytes() {
    let ok = MINIMAL.replace(
        "name: t\n",
        "name: t\ndescription: The paper's scene, a better learner.\n",
    );
    let (config, map) = parse(&ok);
    assert_eq!(
        config.description.as_deref(),
        Some("The paper's scene, a better learner.")
    );
    assert_eq!(check(&config, &map), vec![]);
    let long = MINIMAL.replace(
        "name: t\n",
        &format!("name: t\ndescription: {}\n", "x".repeat(1001)),
    );
    let (config, map) = parse(&long);
    let issues = check(&config, &map);
    assert_eq!(issues.len(), 1, "{issues:?}");
    assert_eq!(issues[0].path.to_string(), "description");
    assert!(
        issues[0].message.contains("at most 1000 bytes"),
        "{issues:?}"
    );
}

#[test]
fn a_train_stage_whose_frames_exceed_the_memory_is_refused() {
    let text = MINIMAL.replace(
        "    episodes: 3\n",
        "    episodes: 3\n    buffer_size: 100000\n",
    );
    let (config, _) = parse(&text);
    let (StageConfig::Train(t), StageConfig::Simulate(sim), StageConfig::Render(ren)) = (
        &config.stages["tr"],
        &config.stages["sim"],
        &config.stages["ren"],
    ) else {
        panic!("stages")
    };
    // 3 episodes of 5 steps fill 15 transitions of the 100,000 the buffer could hold.
    let frame = (ren.resolution as u128).pow(2) * 3;
    assert_eq!(cross::train_frame_bytes(t, sim, ren), 15 * frame);
    let base = FieldPath::root().key("stages").key("tr");
    let mut out = Vec::new();
    cross::check_memory(t, sim, ren, Some(15 * frame as u64), &base, &mut out);
    assert!(out.is_empty(), "{out:?}");
    cross::check_memory(t, sim, ren, Some(15 * frame as u64 - 1), &base, &mut out);
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].path.to_string(), "stages.tr.buffer_size");
    assert!(out[0].message.contains("GiB of memory"), "{out:?}");
    // Unknown memory: no check.
    let mut none = Vec::new();
    cross::check_memory(t, sim, ren, None, &base, &mut none);
    assert!(none.is_empty());
    // The paper preset at 128 px: 50,000 transitions' worth is capped by 1000 episodes of 50.
    let paper = crate::pipeline::load(std::path::Path::new("pipelines/paper.yaml")).unwrap();
    let (StageConfig::Train(t), StageConfig::Simulate(sim), StageConfig::Render(ren)) = (
        &paper.config.stages["train"],
        &paper.config.stages["simulate"],
        &paper.config.stages["render"],
    ) else {
        panic!("paper stages")
    };
    assert_eq!(
        cross::train_frame_bytes(t, sim, ren),
        50_000 * 128 * 128 * 3
    );
}

#[test]
fn every_count_has_an_upper_limit() {
    for r in RULES {
        if let Rule::Int { max, .. } = r.rule {
            assert!(max.is_some(), "{} has no upper limit", r.field);
        }
    }
}

#[test]
fn counts_past_their_limits_are_refused() {
    // Issue 26: 4e9 test steps were accepted and ran until killed; train and tabular episodes
    // were uncapped too.
    let train = "    kind: train\n";
    let cases = [
        (
            "    steps_per_episode: 4\n",
            "    steps_per_episode: 4000000000\n",
            "ev.steps_per_episode",
            "<= 100000",
        ),
        (
            "    episodes: 2\n",
            "    episodes: 100001\n",
            "ev.episodes",
            "<= 100000",
        ),
        (
            "    episodes: 3\n",
            "    episodes: 1000001\n",
            "tr.episodes",
            "<= 1000000",
        ),
        (
            train,
            "    kind: train\n    learning_starts: 100000000001\n",
            "tr.learning_starts",
            "<= 100000000000",
        ),
        (
            train,
            "    kind: train\n    buffer_size: 10000001\n",
            "tr.buffer_size",
            "<= 10000000",
        ),
        (
            train,
            "    kind: train\n    train_every: 10001\n",
            "tr.train_every",
            "<= 10000",
        ),
        (
            train,
            "    kind: train\n    target_update_every: 10000001\n",
            "tr.target_update_every",
            "<= 10000000",
        ),
        (
            train,
            "    kind: train\n    eval_every: 1000001\n",
            "tr.eval_every",
            "<= 1000000",
        ),
        (
            train,
            "    kind: train\n    eval_frames: 1000001\n",
            "tr.eval_frames",
            "<= 1000000",
        ),
        (
            train,
            "    kind: train\n    checkpoint_every: 1000001\n",
            "tr.checkpoint_every",
            "<= 1000000",
        ),
        (
            "    kind: render\n",
            "    kind: render\n    row_group_rows: 65537\n",
            "ren.row_group_rows",
            "<= 65536",
        ),
    ];
    for (from, to, field, limit) in cases {
        let text = MINIMAL.replacen(from, to, 1);
        let (config, map) = parse(&text);
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 1, "{field}: {issues:?}");
        assert_eq!(issues[0].path.to_string(), format!("stages.{field}"));
        assert!(
            issues[0].message.contains(limit),
            "{field}: {}",
            issues[0].message
        );
    }
    // At the limit: accepted.
    let text = MINIMAL.replacen(
        "    steps_per_episode: 4\n",
        "    steps_per_episode: 100000\n",
        1,
    );
    let (config, map) = parse(&text);
    assert_eq!(check(&config, &map), vec![]);
}

#[test]
fn optional_counts_are_checked_when_present() {
    let text = MINIMAL.replacen(
        "    kind: train\n",
        "    kind: train\n    demonstrations: {pretrain_steps: 1000001}\n",
        1,
    );
    let (config, map) = parse(&text);
    let issues = check(&config, &map);
    assert_eq!(issues.len(), 1, "{issues:?}");
    assert_eq!(
        issues[0].path.to_string(),
        "stages.tr.demonstrations.pretrain_steps"
    );
    assert_eq!(
        issues[0].message,
        "expected an integer >= 0 and <= 1000000, got 1000001"
    );
    let text = MINIMAL.replacen(
        "    kind: train\n",
        "    kind: train\n    agent: supervised\n    early_stopping_patience: 1001\n",
        1,
    );
    let text = text.replace(
        "      dqn: {kind: dqn, model: tr}\n",
        "      sup: {kind: supervised, model: tr}\n",
    );
    let (config, map) = parse(&text);
    let issues = check(&config, &map);
    assert_eq!(issues.len(), 1, "{issues:?}");
    assert_eq!(
        issues[0].path.to_string(),
        "stages.tr.early_stopping_patience"
    );
}

#[test]
fn a_count_past_its_limit_names_the_file_line_and_column() {
    let text = MINIMAL.replacen(
        "    steps_per_episode: 4\n",
        "    steps_per_episode: 4000000000\n",
        1,
    );
    let e = crate::pipeline::parse(&text, "big.yaml")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("big.yaml:19:24: stages.ev.steps_per_episode: expected an integer >= 1 and <= 100000, got 4000000000"),
        "{e}"
    );
}

#[test]
fn surgical_conditions_are_checked_when_written_and_absent_by_default() {
    let (config, _) = parse(MINIMAL);
    let json = serde_json::to_value(&config).unwrap();
    assert!(json["stages"]["ren"].get("conditions").is_none());
    let with = |block: &str| {
        MINIMAL.replacen(
            "    kind: render\n",
            &format!("    kind: render\n    conditions:\n{block}"),
            1,
        )
    };
    // Written at their defaults: valid.
    let text = with("      glare: {}\n      haze: {}\n      floaters: {count: [0, 16]}\n");
    let (config, map) = parse(&text);
    assert_eq!(check(&config, &map), vec![]);
    let cases = [
        (
            "      glare: {count: [1, 17]}\n",
            "conditions.glare.count",
            "<= 16",
        ),
        (
            "      motion_blur: {exposure_s: [0.01, 0.2]}\n",
            "conditions.motion_blur.exposure_s",
            "<= 0.1",
        ),
        (
            "      haze: {strength: [0.5, 1.0]}\n",
            "conditions.haze.strength",
            "< 1",
        ),
        (
            "      second_instrument: {diameter_mm: [0.9, 0.5]}\n",
            "conditions.second_instrument.diameter_mm",
            "",
        ),
        (
            "      blob: {bubble_probability: 1.5}\n",
            "conditions.blob.bubble_probability",
            "<= 1",
        ),
        (
            "      distractors: {hue_offset_rad: [0.0, 2.0]}\n",
            "conditions.distractors.hue_offset_rad",
            "<= 1.57",
        ),
        (
            "      floaters: {radius_mm: [0.0, 0.5]}\n",
            "conditions.floaters.radius_mm",
            "0 < low",
        ),
    ];
    for (block, field, words) in cases {
        let (config, map) = parse(&with(block));
        let issues = check(&config, &map);
        assert_eq!(issues.len(), 1, "{field}: {issues:?}");
        assert_eq!(issues[0].path.to_string(), format!("stages.ren.{field}"));
        assert!(
            issues[0].message.contains(words),
            "{field}: {}",
            issues[0].message
        );
    }
    // An unknown condition or field is a parse error.
    for block in ["      smoke: {}\n", "      glare: {size_mm: 1}\n"] {
        assert!(
            serde_yaml::from_str::<PipelineConfig>(&with(block)).is_err(),
            "{block}"
        );
    }
}

#[test]
fn scene_conditions_are_checked_where_they_are_written() {
    let with = |block: &str| {
        let text = MINIMAL.replacen(
            "    steps_per_episode: 5\n",
            &format!("    steps_per_episode: 5\n    {block}\n"),
            1,
        );
        let (config, map) = parse(&text);
        check(&config, &map)
    };
    let good = [
        "eye: {saccade_rate_hz: 1.0, saccade_amplitude_mm: [0.2, 1.0], saccade_duration_s: 0.05}",
        "eye: {saccade_rate_hz: 0.1, saccade_amplitude_mm: [0.5, 0.5], saccade_duration_s: 0.03}",
        "instrument: {start_offset_fraction: [0.0, 0.95]}",
        "microscope: {latency_steps: 2}",
        // Faster instrument motion is the existing wander speed (issue 23: 2-4 mm/s).
        "instrument: {wander_speed_mm_s: [2.0, 4.0]}",
    ];
    for block in good {
        assert_eq!(with(block), vec![], "{block}");
    }
    let eye = "stages.sim.eye";
    let start = "stages.sim.instrument.start_offset_fraction";
    let bad = [
        (
            "eye: {saccade_rate_hz: -0.1}",
            format!("{eye}.saccade_rate_hz"),
        ),
        (
            "eye: {saccade_rate_hz: 30.0}",
            format!("{eye}.saccade_rate_hz"),
        ),
        (
            "eye: {saccade_amplitude_mm: [1.0, 0.2]}",
            format!("{eye}.saccade_amplitude_mm"),
        ),
        (
            "eye: {saccade_amplitude_mm: [0.2, 200.0]}",
            format!("{eye}.saccade_amplitude_mm"),
        ),
        (
            "eye: {saccade_duration_s: 0.0}",
            format!("{eye}.saccade_duration_s"),
        ),
        (
            "eye: {saccade_duration_s: 50.0}",
            format!("{eye}.saccade_duration_s"),
        ),
        (
            "instrument: {start_offset_fraction: [0.5, 1.0]}",
            start.into(),
        ),
        (
            "instrument: {start_offset_fraction: [-0.1, 0.5]}",
            start.into(),
        ),
        (
            "instrument: {start_offset_fraction: [0.9, 0.5]}",
            start.into(),
        ),
        (
            "microscope: {latency_steps: 21}",
            "stages.sim.microscope.latency_steps".into(),
        ),
    ];
    for (block, path) in bad {
        let issues = with(block);
        assert!(
            issues.len() == 1 && issues[0].path.to_string() == path,
            "{block}: {issues:?}"
        );
    }
}
