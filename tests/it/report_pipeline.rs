//! The whole pipeline with the real evaluate stage and the report: twice from the same YAML,
//! identical metrics.json and figures, report text identical outside its timing block.
//! Unlike `report_stage.rs`, whose fixture (`report_fixture`, also with the real evaluate stage)
//! runs the report stage on its own after the engine, here the report is a stage of the pipeline
//! file and the engine runs it, as `fovea run` does.

use crate::common;

use fovea::engine::run_pipeline;
use fovea::pipeline::parse;
use fovea::report::doc::without_timing;

#[test]
fn the_same_pipeline_twice_gives_the_same_report() {
    let a = common::scratch("report-pipeline-a");
    let b = common::scratch("report-pipeline-b");
    let text = common::tiny(
        "evtiny",
        &["stages.report={kind: report, inputs: [evaluate], sample_frames: 8}"],
    );
    let p = parse(&text, "evtiny.yaml").unwrap();
    run_pipeline(&p, &a, true, false).unwrap();
    run_pipeline(&p, &b, true, false).unwrap();
    let (ra, rb) = (a.join("reports/evtiny"), b.join("reports/evtiny"));
    let read = |p: std::path::PathBuf| {
        std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    };
    assert_eq!(read(ra.join("metrics.json")), read(rb.join("metrics.json")));
    assert_eq!(
        read(ra.join("metrics.json")),
        read(a.join("datasets/evtiny/evaluate/metrics.json"))
    );
    let mut figures: Vec<_> = std::fs::read_dir(ra.join("figures"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    figures.sort();
    assert!(figures.len() >= 14, "{figures:?}");
    for f in &figures {
        assert!(
            read(ra.join("figures").join(f)) == read(rb.join("figures").join(f)),
            "{f:?} differs"
        );
    }
    for f in ["report.md", "report.html"] {
        let ta = String::from_utf8(read(ra.join(f))).unwrap();
        let tb = String::from_utf8(read(rb.join(f))).unwrap();
        assert_eq!(without_timing(&ta), without_timing(&tb), "{f}");
    }
}
