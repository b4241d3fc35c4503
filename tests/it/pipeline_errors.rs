//! Pipeline files: a valid one loads with its defaults filled in, and every class of mistake
//! is reported as `file:line:column: field.path: message`, pointing at the offending text.

use fovea::pipeline::config::{LightingConfig, OpticsConfig, StageConfig};
use fovea::pipeline::{self, ConfigError, ErrorKind, Pipeline};

const FILE: &str = "pipelines/x.yaml";

/// The example pipeline from the README, line by line (line numbers are asserted below).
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

/// QUICK with `from` replaced by `to` (which must occur exactly once).
fn edit(from: &str, to: &str) -> String {
    assert_eq!(
        QUICK.matches(from).count(),
        1,
        "{from:?} must occur once in QUICK"
    );
    QUICK.replace(from, to)
}

fn error_of(text: &str) -> ConfigError {
    match pipeline::parse(text, FILE) {
        Ok(p) => panic!("expected an error, got a pipeline: {p:?}"),
        Err(e) => e,
    }
}

/// Asserts the error's location prefix exactly and that the message starts with `message`.
fn assert_error(text: &str, prefix: &str, message: &str, kind: ErrorKind) {
    let e = error_of(text);
    let shown = e.to_string();
    assert!(
        shown.starts_with(prefix),
        "error {shown:?} does not start with {prefix:?}"
    );
    assert!(
        e.message.starts_with(message),
        "message {:?} does not start with {message:?}",
        e.message
    );
    assert_eq!(e.kind, kind, "{shown}");
}

#[test]
fn valid_pipeline_parses_with_defaults_filled() {
    let p = pipeline::parse(QUICK, FILE).unwrap();
    assert_eq!(p.source.to_str(), Some(FILE));
    assert_eq!(p.order, ["simulate", "render"]);
    assert_eq!(p.config.name, "quick");
    assert_eq!(p.config.seed, 7);
    assert_eq!(p.config.threads, 2);
    let StageConfig::Simulate(sim) = &p.config.stages["simulate"] else {
        panic!("simulate is not a simulate stage")
    };
    assert_eq!((sim.episodes, sim.steps_per_episode), (40, 60));
    assert_eq!(sim.instrument.wander_speed_mm_s, [0.4, 1.0]);
    assert_eq!(sim.control_hz, 10.0, "default control rate");
    assert_eq!(sim.eye.radius_mm, 12.0, "default eye radius");
    let StageConfig::Render(ren) = &p.config.stages["render"] else {
        panic!("render is not a render stage")
    };
    assert_eq!(ren.resolution, 64);
    assert_eq!(ren.inputs, ["simulate"]);
    assert_eq!(ren.lighting.ambient, [0.15, 0.35]);
    assert_eq!(
        ren.lighting,
        LightingConfig {
            ambient: [0.15, 0.35],
            ..LightingConfig::default()
        }
    );
    assert_eq!(ren.optics, OpticsConfig::default());
    assert_eq!(ren.row_group_rows, 4096, "default row group size");
    assert!(matches!(Pipeline::parse(QUICK, FILE), Ok(q) if q == p));
}

#[test]
fn shipped_pipelines_are_valid() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        // `make pipeline` writes lock files beside the pipelines (`x.lock.yaml`): not pipelines.
        let is_lock = path.to_string_lossy().ends_with(".lock.yaml");
        if path.extension().is_some_and(|e| e == "yaml") && !is_lock {
            if let Err(e) = pipeline::load(&path) {
                panic!("{e}");
            }
            n += 1;
        }
    }
    assert!(n >= 1, "no pipelines/*.yaml found");
}

#[test]
fn unknown_top_level_key() {
    assert_error(
        &edit("threads: 2\n", "threads: 2\nverbose: true\n"),
        "pipelines/x.yaml:4:1: verbose: ",
        r#"unknown field "verbose", expected one of "name", "description", "seed", "training_seed", "threads", "stages""#,
        ErrorKind::Schema,
    );
}

#[test]
fn unknown_key_deep_in_render_lighting() {
    assert_error(
        &edit(
            "      ambient: [0.15, 0.35]\n",
            "      ambient: [0.15, 0.35]\n      ambiant: 0.2\n",
        ),
        "pipelines/x.yaml:18:7: stages.render.lighting.ambiant: ",
        r#"unknown field "ambiant", expected one of "spot_offset_mm", "#,
        ErrorKind::Schema,
    );
}

#[test]
fn unknown_key_in_a_stage_suggests_the_stage_fields() {
    let e = error_of(&edit("resolution: 64", "resolutoin: 64"));
    assert!(
        e.to_string()
            .starts_with("pipelines/x.yaml:15:5: stages.render.resolutoin: "),
        "{e}"
    );
    assert!(
        e.message
            .starts_with(r#"unknown field "resolutoin", expected one of "inputs", "resolution""#),
        "{e}"
    );
}

#[test]
fn wrong_type() {
    let e = error_of(&edit("resolution: 64", "resolution: big"));
    assert_eq!(
        e.to_string(),
        r#"pipelines/x.yaml:15:17: stages.render.resolution: expected an integer >= 16 and <= 1024, got "big""#
    );
    assert_eq!((e.line, e.column, e.kind), (15, 17, ErrorKind::Schema));
}

#[test]
fn wrong_type_inside_a_range() {
    assert_error(
        &edit("ambient: [0.15, 0.35]", "ambient: [0.15, high]"),
        "pipelines/x.yaml:17:23: stages.render.lighting.ambient[1]: ",
        r#"expected a number, got "high""#,
        ErrorKind::Schema,
    );
}

#[test]
fn missing_required_field() {
    assert_error(
        &edit("    steps_per_episode: 60\n", ""),
        "pipelines/x.yaml:5:3: stages.simulate.steps_per_episode: ",
        r#"missing required field "steps_per_episode""#,
        ErrorKind::Schema,
    );
    assert_error(
        &edit("seed: 7\n", ""),
        "pipelines/x.yaml:1:1: seed: ",
        r#"missing required field "seed""#,
        ErrorKind::Schema,
    );
}

#[test]
fn missing_kind() {
    assert_error(
        &edit("    kind: simulate\n", ""),
        "pipelines/x.yaml:5:3: stages.simulate.kind: ",
        r#"missing required field "kind" ("simulate" or "render" or "train" or "evaluate" or "report")"#,
        ErrorKind::Schema,
    );
}

#[test]
fn unknown_kind() {
    assert_error(
        &edit("kind: render", "kind: rendr"),
        "pipelines/x.yaml:13:11: stages.render.kind: ",
        r#"unknown stage kind "rendr", expected "simulate" or "render" or "train" or "evaluate" or "report""#,
        ErrorKind::Schema,
    );
}

#[test]
fn bad_range() {
    let e = error_of(&edit("resolution: 64", "resolution: 8"));
    assert_eq!(
        e.to_string(),
        "pipelines/x.yaml:15:17: stages.render.resolution: expected an integer >= 16 and <= 1024, got 8"
    );
    assert_eq!(e.kind, ErrorKind::Value);
    assert_error(
        &edit("ambient: [0.15, 0.35]", "ambient: [0.35, 0.15]"),
        "pipelines/x.yaml:17:16: stages.render.lighting.ambient: ",
        "expected a range [low, high] with 0 <= low <= high, got [0.35, 0.15]",
        ErrorKind::Value,
    );
    assert_error(
        &edit("episodes: 40", "episodes: 99999999999"),
        "pipelines/x.yaml:7:15: stages.simulate.episodes: ",
        "expected an integer >= 1 and <= 1000000, got 99999999999, more than the largest allowed, 4294967295",
        ErrorKind::Schema,
    );
    assert_error(
        &edit("episodes: 40", "episodes: -3"),
        "pipelines/x.yaml:7:15: stages.simulate.episodes: ",
        "expected an integer >= 1 and <= 1000000, got -3",
        ErrorKind::Schema,
    );
}

#[test]
fn value_that_breaks_a_default_points_at_its_section() {
    // A 2 mm shaft is thicker than the default 1.2 mm marker: the error names the default
    // field and points at the instrument section the user wrote.
    assert_error(
        &edit(
            "      wander_speed_mm_s",
            "      shaft_diameter_mm: 2.0\n      wander_speed_mm_s",
        ),
        "pipelines/x.yaml:11:7: stages.simulate.instrument.marker_diameter_mm: ",
        "expected a number > shaft_diameter_mm = 2",
        ErrorKind::Value,
    );
}

#[test]
fn splits_not_summing_to_one() {
    assert_error(
        &edit("val: 0.15,", "val: 0.2,"),
        "pipelines/x.yaml:9:13: stages.simulate.splits: ",
        "expected split fractions summing to 1, got 0.7 + 0.2 + 0.15 = 1.05",
        ErrorKind::Value,
    );
}

#[test]
fn unknown_input_stage() {
    assert_error(
        &edit("inputs: [simulate]", "inputs: [simulat]"),
        "pipelines/x.yaml:14:14: stages.render.inputs[0]: ",
        r#"unknown input stage "simulat", expected one of "simulate""#,
        ErrorKind::Graph,
    );
}

#[test]
fn cycle() {
    let text = r#"name: loop
seed: 1
stages:
  b:
    kind: render
    inputs: [a]
  a:
    kind: render
    inputs: [b]
"#;
    assert_error(
        text,
        "pipelines/x.yaml:9:14: stages.a.inputs[0]: ",
        "the stage inputs form a cycle: a -> b -> a",
        ErrorKind::Graph,
    );
}

#[test]
fn render_input_that_is_a_render_stage() {
    let text = format!("{QUICK}  preview:\n    kind: render\n    inputs: [render]\n");
    assert_error(
        &text,
        "pipelines/x.yaml:20:14: stages.preview.inputs[0]: ",
        r#"a render stage reads exactly one simulate stage, but "render" is a render stage"#,
        ErrorKind::Graph,
    );
    assert_error(
        &edit("inputs: [simulate]", "inputs: []"),
        "pipelines/x.yaml:14:13: stages.render.inputs: ",
        "expected a list holding the name of one simulate stage, got 0 inputs",
        ErrorKind::Graph,
    );
}

#[test]
fn unsafe_names() {
    assert_error(
        &edit("name: quick", "name: quick run"),
        "pipelines/x.yaml:1:7: name: ",
        "expected a non-empty name of at most 100 letters, digits",
        ErrorKind::Value,
    );
    let text = edit("  render:\n", "  ren/der:\n");
    assert_error(
        &text,
        "pipelines/x.yaml:12:3: stages.ren/der: ",
        r#"stage name "ren/der" is not a safe"#,
        ErrorKind::Value,
    );
}

#[test]
fn yaml_syntax_error() {
    let e = error_of(&edit("test: 0.15}", "test: 0.15"));
    assert_eq!(e.kind, ErrorKind::Syntax, "{e}");
    // libyaml notices the missing `}` at the `:` after `instrument` on the next line.
    assert_eq!(
        e.to_string(),
        "pipelines/x.yaml:10:15: stages.simulate.splits: did not find expected ',' or '}', \
         while parsing a flow mapping at line 9 column 13"
    );
}

#[test]
fn duplicate_key() {
    assert_error(
        &edit("    episodes: 40\n", "    episodes: 40\n    episodes: 50\n"),
        "pipelines/x.yaml:8:5: stages.simulate.episodes: ",
        r#"duplicate key "episodes", first given at line 7, column 5"#,
        ErrorKind::Syntax,
    );
}

#[test]
fn empty_file() {
    assert_error(
        "# nothing yet\n",
        "pipelines/x.yaml:1:1: <document>: ",
        "the file is empty: expected a mapping with the keys name, seed, threads and stages",
        ErrorKind::Schema,
    );
    assert_error(
        "- name: quick\n",
        "pipelines/x.yaml:1:1: <document>: ",
        "expected a mapping with the keys name, seed, threads and stages, got a list of 1 item",
        ErrorKind::Schema,
    );
}

#[test]
fn first_error_is_the_earliest_in_the_file() {
    let text = edit("resolution: 64", "resolution: 8").replace("threads: 2", "threads: 0");
    let e = error_of(&text);
    assert!(
        e.to_string().starts_with(
            "pipelines/x.yaml:3:10: threads: expected an integer >= 1 and <= 256, got 0"
        ),
        "{e}"
    );
    let all = pipeline::parse_all_errors(&text, FILE).unwrap_err();
    let where_: Vec<(usize, &str)> = all.iter().map(|e| (e.line, e.path.as_str())).collect();
    assert_eq!(where_, [(3, "threads"), (15, "stages.render.resolution")]);
}

#[test]
fn load_names_the_file() {
    let dir = std::env::temp_dir().join(format!("fovea-pipeline-errors-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.yaml");
    std::fs::write(&path, edit("resolution: 64", "resolution: 8")).unwrap();
    let e = pipeline::load(&path).unwrap_err();
    assert!(
        e.to_string().starts_with(&format!(
            "{}:15:17: stages.render.resolution: ",
            path.display()
        )),
        "{e}"
    );
    std::fs::write(&path, QUICK).unwrap();
    let p = Pipeline::load(&path).unwrap();
    assert_eq!(p.source, path);
    let missing = pipeline::load(&dir.join("missing.yaml")).unwrap_err();
    assert_eq!(missing.kind, ErrorKind::Io);
    assert!(
        missing
            .to_string()
            .contains("missing.yaml:1:1: <document>: cannot read the pipeline file"),
        "{missing}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
