//! `fovea inspect` and the report read fovea's own outputs: the evaluate stage's
//! `predictions.parquet` (`u8` columns, which this Polars build has no series for) and a merged
//! sharded stage, whose files lie in `shard=K/` folders its manifest lists.

use crate::common;

use std::path::Path;
use std::process::Command;

/// The frames fixture with an evaluate stage of the two label-free policies and a report.
fn pipeline() -> String {
    common::tiny(
        "frames",
        &[
            "name=insp",
            "threads=2",
            "stages.simulate.episodes=4",
            "stages.simulate.splits={train: 0.5, val: 0.25, test: 0.25}",
            "stages.render.resolution=16",
            "stages.evaluate={kind: evaluate, inputs: [simulate, render], episodes: 2, \
             steps_per_episode: 4, bootstrap_resamples: 10, \
             policies: {random: {kind: random}, oracle: {kind: oracle}}}",
            "stages.report={kind: report, inputs: [evaluate], sample_frames: 2}",
        ],
    )
}

fn fovea(args: &[&str], file: &Path, out: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet"])
        .args(args)
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "fovea {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn inspect(path: &Path) -> Result<String, String> {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .arg("inspect")
        .arg(path)
        .output()
        .unwrap();
    if o.status.success() {
        Ok(String::from_utf8_lossy(&o.stdout).into_owned())
    } else {
        Err(String::from_utf8_lossy(&o.stderr).into_owned())
    }
}

#[test]
fn inspect_and_the_report_read_evaluate_output_and_merged_shards() {
    let dir = common::scratch("inspect-outputs");
    let file = dir.join("p.yaml");
    std::fs::write(&file, pipeline()).unwrap();
    let out = dir.join("out");
    for k in 0..2 {
        fovea(&["run", "--shard", &format!("{k}/2")], &file, &out);
    }
    fovea(&["merge"], &file, &out);
    fovea(&["run"], &file, &out);
    let base = out.join("datasets/insp");

    // A merged shard folder: every listed shard file, taken together.
    let render = inspect(&base.join("render")).unwrap();
    assert!(render.contains("(3 file(s))"), "{render}");
    assert!(render.contains("shard=1/test.parquet"), "{render}");
    assert!(render.contains("rows: 24"), "{render}");
    assert!(render.contains("episodes: 4"), "{render}");

    // The evaluate stage's own output, file and folder.
    let predictions = base.join("evaluate/predictions.parquet");
    let file_summary = inspect(&predictions).unwrap();
    assert!(file_summary.contains("action: u8"), "{file_summary}");
    let folder_summary = inspect(&base.join("evaluate")).unwrap();
    assert!(
        folder_summary.contains("predictions.parquet"),
        "{folder_summary}"
    );

    // Every listed file is checked against its recorded BLAKE3: one flipped bit is reported.
    assert!(
        render.contains("integrity: all ")
            && render.contains(" listed files have their recorded size and BLAKE3"),
        "{render}"
    );
    let victim = base.join("render/shard=1/test.parquet");
    let mut bytes = std::fs::read(&victim).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&victim, &bytes).unwrap();
    let err = inspect(&base.join("render")).unwrap_err();
    assert!(
        err.contains("shard=1/test.parquet: its BLAKE3 is not the one the manifest recorded"),
        "{err}"
    );

    // The report found render's sharded test split for its sample frames.
    let md = std::fs::read_to_string(out.join("reports/insp/report.md")).unwrap();
    assert!(md.contains("Sample test frames"), "{md}");
    assert!(
        !md.contains("no render stage upstream wrote a test split"),
        "the sharded test split was missed"
    );
}
