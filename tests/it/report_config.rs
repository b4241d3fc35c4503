//! The report stage in a pipeline file: its mistakes are located like every other stage's
//! (`file:line:column: field.path: message`) before anything runs.

use fovea::pipeline::parse;

const BASE: &str = "name: r\nseed: 1\nstages:\n  sim:\n    kind: simulate\n    episodes: 10\n    steps_per_episode: 5\n  ren:\n    kind: render\n    inputs: [sim]\n  tr:\n    kind: train\n    inputs: [sim, ren]\n    episodes: 3\n";

fn error_of(report: &str) -> String {
    let text = format!("{BASE}{report}");
    parse(&text, "r.yaml")
        .expect_err("must not validate")
        .to_string()
}

#[test]
fn report_mistakes_are_located() {
    let e = error_of("  report:\n    kind: report\n    inputs: [tr]\n");
    assert_eq!(
        e,
        "r.yaml:17:14: stages.report.inputs[0]: a report stage reads exactly one evaluate stage, but \"tr\" is a train stage"
    );
    let e = error_of("  report:\n    kind: report\n    inputs: [tr]\n    sample_frame: 3\n");
    assert!(
        e.starts_with("r.yaml:18:5: stages.report.sample_frame: unknown field"),
        "{e}"
    );
    let e = error_of("  report:\n    kind: report\n    inputs: [nope]\n    sample_frames: many\n");
    assert!(
        e.starts_with(
            "r.yaml:18:20: stages.report.sample_frames: expected an integer >= 0 and <= 64"
        ),
        "{e}"
    );
    let e = error_of("  report:\n    kind: report\n");
    assert!(e.contains("stages.report") && e.contains("inputs"), "{e}");
}
