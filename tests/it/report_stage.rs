//! The report stage on a tiny pipeline (`report_fixture`: every stage kind, the real evaluate
//! stage): every file and figure is written and decodes, the tables show what
//! metrics.json holds, the same pipeline twice gives identical metrics.json, figures and (timing
//! aside) text, a folder with a user's file is not replaced, and `fovea diff` compares two runs.

use crate::common;

use crate::report_fixture::{make_report, pipeline, report_only};
use fovea::report::doc::without_timing;
use std::path::Path;
use std::process::Command;

const FIGURES: [&str; 20] = [
    "fig08_accuracy.png",
    "fig09_loss.png",
    "fig10_confusion.png",
    "fig11_metrics.png",
    "fig12_reward.png",
    "fig13_length.png",
    "fig14a_states_over_time.png",
    "fig14b_actions_over_time.png",
    "fig15_roc.png",
    "fig16_state_action_scatter.png",
    "fig17a_state_histogram.png",
    "fig17b_action_histogram.png",
    "fig18_q_heatmap.png",
    "fig_accuracy_vs_epsilon.png",
    "fig_accuracy_vs_epsilon_open_loop.png",
    "fig19a_states_early_late.png",
    "fig19b_actions_early_late.png",
    "frames_strip.png",
    "../report.md",
    "../report.html",
];

fn decode_png(bytes: &[u8]) -> (u32, u32) {
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    (info.width, info.height)
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn report_is_complete_reproducible_and_owned() {
    let a = common::scratch("report-a");
    let b = common::scratch("report-b");
    let p = pipeline();
    let summary = make_report(&a, &p).unwrap();
    make_report(&b, &p).unwrap();
    let ra = a.join("reports/rtiny");
    let rb = b.join("reports/rtiny");
    assert_eq!(summary.dir, ra);

    // Every figure exists and decodes (Fig. 19 from the DQN's steps.csv).
    for f in FIGURES.iter().filter(|f| f.ends_with(".png")) {
        let (w, h) = decode_png(&read(&ra.join("figures").join(f)));
        assert!(w >= 300 && h >= 200, "{f}: {w}x{h}");
    }
    let md = String::from_utf8(read(&ra.join("report.md"))).unwrap();
    assert!(!md.contains("not drawn"), "{md}");
    for f in FIGURES.iter().filter(|f| f.ends_with(".png")) {
        assert!(
            md.contains(&format!("](figures/{f})")),
            "report.md links {f}"
        );
    }
    // For the reader: results first (the paper's table, the headline figures, the main table),
    // the full tables after the figures; no project-internal references; what each
    // classification block is measured on, and the definitions with tolerance and epsilon.
    let at = |needle: &str| {
        md.find(needle)
            .unwrap_or_else(|| panic!("report.md lacks {needle:?}"))
    };
    assert!(at("The paper's reported figures beside ours") < at("Main results"));
    assert!(at("fig11_metrics.png") < at("Main results"));
    assert!(at("fig_accuracy_vs_epsilon.png") < at("Main results"));
    assert!(at("Main results") < at("fig10_confusion.png"));
    assert!(at("fig18_q_heatmap.png") < at("## All metrics"));
    assert!(at("## All metrics") < at("## Metric definitions"));
    assert!(
        !md.to_lowercase().contains("issue "),
        "an internal reference"
    );
    at("each policy is scored on the states it visited itself");
    at("that is the like-for-like comparison");
    at("dqn vs oracle");
    at("- tolerance: the marker counts as centred within 0.5 mm");
    at("- epsilon: a move counts as near-optimal within 0.01 mm");
    at("- averaging: ");
    at("q_k - max over j != k of q_j");
    // metrics.json is the evaluate stage's, byte for byte, and the tables show its numbers.
    let metrics = read(&a.join("datasets/rtiny/evaluate/metrics.json"));
    assert_eq!(read(&ra.join("metrics.json")), metrics);
    let m: serde_json::Value = serde_json::from_slice(&metrics).unwrap();
    let acc = m["policies"]["dqn"]["classification"]["accuracy"]
        .as_f64()
        .unwrap();
    assert!(
        md.contains(&format!("| classification.accuracy | {acc:.3} [")),
        "{md}"
    );
    assert!(
        md.contains("| accuracy | 0.950 |"),
        "the paper's accuracy beside ours"
    );
    let iv = m["policies"]["dqn"]["control"]["ci95"]["in_view_fraction"]
        .as_array()
        .unwrap();
    assert!(
        md.contains(&format!(
            "[{:.3}, {:.3}]",
            iv[0].as_f64().unwrap(),
            iv[1].as_f64().unwrap()
        )),
        "intervals shown"
    );
    let pa = &m["policies"]["dqn"]["classification"]["per_action"]["fov_plus_x"];
    let row = format!(
        "| fov_plus_x | {:.3} | {:.3} | {:.3} |",
        pa["precision"].as_f64().unwrap(),
        pa["recall"].as_f64().unwrap(),
        pa["f1"].as_f64().unwrap()
    );
    assert!(md.contains(&row), "per-action table: {row}");
    assert!(md.contains("git commit: "), "provenance");
    assert!(md.contains("render/test.parquet"), "dataset file hashes");
    assert!(
        md.contains("kind: report") || md.contains("name: rtiny"),
        "the pipeline as run"
    );
    // The manifest lists the figures inside figures/.
    let manifest: serde_json::Value =
        serde_json::from_slice(&read(&ra.join("fovea-stage.json"))).unwrap();
    let listed: Vec<&str> = manifest["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f[0].as_str().unwrap())
        .collect();
    assert!(
        listed.contains(&"figures/fig10_confusion.png") && listed.contains(&"report.html"),
        "{listed:?}"
    );

    // Same pipeline twice: identical metrics.json and figures; text identical but for timing.
    assert_eq!(
        read(&rb.join("metrics.json")),
        read(&ra.join("metrics.json"))
    );
    for f in FIGURES.iter().filter(|f| f.ends_with(".png")) {
        assert!(
            read(&ra.join("figures").join(f)) == read(&rb.join("figures").join(f)),
            "{f} differs between runs"
        );
    }
    for f in ["report.md", "report.html"] {
        let ta = String::from_utf8(read(&ra.join(f))).unwrap();
        let tb = String::from_utf8(read(&rb.join(f))).unwrap();
        assert_eq!(
            without_timing(&ta),
            without_timing(&tb),
            "{f} differs outside its timing block"
        );
    }

    // `fovea diff` of the two runs: every metric, no change.
    let out = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args([
            "diff",
            ra.to_str().unwrap(),
            rb.to_str().unwrap(),
            "--format",
            "json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = d["metrics"].as_array().unwrap();
    assert!(rows
        .iter()
        .any(|r| r["metric"] == "policies.dqn.classification.accuracy"));
    assert!(
        rows.iter()
            .all(|r| r["change"].is_null() || r["change"] == 0.0),
        "{d}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args([
            "diff",
            ra.to_str().unwrap(),
            rb.join("metrics.json").to_str().unwrap(),
            "--format",
            "markdown",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.starts_with("| metric |")
            && text.contains("| policies.random.control.in_view_fraction |")
            && rows.len() > 50,
        "{text}"
    );

    // A user's file in the report folder stops the next run; fovea's own folder is replaced.
    report_only(&a, &p, false).unwrap();
    std::fs::write(ra.join("figures/notes.txt"), b"mine").unwrap();
    let err = report_only(&a, &p, false).unwrap_err().to_string();
    assert!(err.contains("figures/notes.txt"), "{err}");
    assert!(ra.join("figures/notes.txt").exists());
}
