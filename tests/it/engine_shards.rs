//! Shards: `fovea run --shard K/N` for each K, then `fovea merge`, equals the unsharded run row
//! for row; the stages after them read the merged (Hive-style) layout; merge refuses missing or
//! inconsistent shards; Polars and DuckDB read the shards as one dataset.

use crate::common;

use fovea::dataset::{read_frames, read_frames_of, read_states, read_states_of};
use fovea::store::split_files;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Seven episodes (so three shards are uneven) and a DQN of two episodes.
fn pipeline() -> String {
    common::tiny(
        "frames",
        &[
            "name=sharded",
            "seed=21",
            "threads=2",
            "stages.simulate.episodes=7",
            "stages.simulate.steps_per_episode=6",
            "stages.simulate.splits={train: 0.6, val: 0.2, test: 0.2}",
            "stages.render.resolution=16",
            "stages.dqn={kind: train, inputs: [simulate, render], episodes: 2, learning_starts: 8, \
             batch_size: 4, target_update_every: 5, eval_every: 1, \
             network: {channels: [2, 2, 2], dense: [4, 4], dropout: 0.0}}",
        ],
    )
}

fn fovea(cmd: &str, file: &Path, out: &Path, args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", cmd])
        .arg(file)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn ok(cmd: &str, file: &Path, out: &Path, args: &[&str]) -> String {
    let (success, stdout, stderr) = fovea(cmd, file, out, args);
    assert!(success, "fovea {cmd} {args:?}:\n{stdout}\n{stderr}");
    stdout
}

struct Setup {
    dir: common::Scratch,
    file: PathBuf,
}

fn setup(tag: &str) -> Setup {
    let dir = common::scratch(&format!("engine-shards-{tag}"));
    let file = dir.join("s.yaml");
    std::fs::write(&file, pipeline()).unwrap();
    Setup { dir, file }
}

#[test]
fn the_union_of_the_shards_is_the_unsharded_run_and_later_stages_read_it() {
    let s = setup("union");
    let whole = s.dir.join("whole");
    let parts = s.dir.join("parts");
    ok("run", &s.file, &whole, &[]);
    for k in 0..3 {
        let out = ok("run", &s.file, &parts, &["--shard", &format!("{k}/3")]);
        assert!(out.contains("dqn: skipped (does not shard"), "{out}");
    }
    assert!(!parts.join("datasets/sharded/dqn").exists());
    let merged = ok("merge", &s.file, &parts, &[]);
    assert!(
        merged.contains("sharded/render: 3 shards, 49 rows merged"),
        "{merged}"
    );

    for split in ["train", "val", "test"] {
        let f = |root: &Path, stage: &str| {
            root.join(format!("datasets/sharded/{stage}/{split}.parquet"))
        };
        assert!(
            !f(&parts, "simulate").exists(),
            "merged in place, as partitions"
        );
        let listed = |stage: &str| {
            let dir = parts.join(format!("datasets/sharded/{stage}"));
            split_files(&dir, &format!("{split}.parquet")).unwrap()
        };
        let (a, ma) = read_states(&f(&whole, "simulate")).unwrap();
        let (b, mb) = read_states_of(&listed("simulate")).unwrap();
        assert_eq!(a, b, "simulate {split}");
        assert_eq!(ma, mb);
        let (a, _) = read_frames(&f(&whole, "render")).unwrap();
        let (b, _) = read_frames_of(&listed("render")).unwrap();
        assert_eq!(a, b, "render {split}");
    }

    // The rest of the pipeline runs on the merged shards as on the whole run.
    let after = ok("run", &s.file, &parts, &[]);
    assert!(after.contains("simulate: up to date"), "{after}");
    assert!(after.contains("render: up to date"), "{after}");
    assert!(after.contains("dqn (train)"), "{after}");
    let eval =
        |root: &Path| std::fs::read_to_string(root.join("datasets/sharded/dqn/eval.csv")).unwrap();
    assert!(
        eval(&whole).contains(",val,"),
        "evaluated on render's frames"
    );
    assert_eq!(eval(&whole), eval(&parts), "train read the same frames");
    assert!(ok("status", &s.file, &parts, &[]).contains("dqn: up to date"));

    // A shard rerun is up to date (its folder's manifest has its key).
    let again = ok("run", &s.file, &parts, &["--shard", "1/3"]);
    assert!(again.contains("render: up to date"), "{again}");

    // Re-sharded into 4, a shard of 3 is another slice: made again, and the 4 merge into the
    // same rows as the whole run.
    let four = ok("run", &s.file, &parts, &["--shard", "0/4"]);
    assert!(
        four.contains("render: made as shard 0/3, not this run's slice"),
        "{four}"
    );
    for k in 1..4 {
        ok("run", &s.file, &parts, &["--shard", &format!("{k}/4")]);
    }
    let merged = ok("merge", &s.file, &parts, &["--shards", "4"]);
    assert!(
        merged.contains("sharded/render: 4 shards, 49 rows merged"),
        "{merged}"
    );
    let dir = parts.join("datasets/sharded/render");
    let (b, _) = read_frames_of(&split_files(&dir, "test.parquet").unwrap()).unwrap();
    let (a, _) = read_frames(&whole.join("datasets/sharded/render/test.parquet")).unwrap();
    assert_eq!(a, b, "the 4 shards are the whole run's test split");
}

#[test]
fn merge_refuses_missing_or_inconsistent_shards() {
    let s = setup("refuse");
    let out = s.dir.join("out");
    ok("run", &s.file, &out, &["--shard", "0/3"]);
    ok("run", &s.file, &out, &["--shard", "2/3"]);
    let (success, _, err) = fovea("merge", &s.file, &out, &[]);
    assert!(!success);
    assert!(err.contains("simulate: shards 1 of 3 are missing"), "{err}");
    assert!(!s.dir.join("s.lock.yaml").exists(), "nothing recorded");

    // Shard 1 made with another render setting does not belong.
    ok(
        "run",
        &s.file,
        &out,
        &["--shard", "1/3", "-S", "stages.render.resolution=24"],
    );
    let (success, _, err) = fovea("merge", &s.file, &out, &[]);
    assert!(!success);
    assert!(
        err.contains("render: shard 1 was made from other settings or inputs"),
        "{err}"
    );
    ok("run", &s.file, &out, &["--shard", "1/3"]);
    let (success, _, err) = fovea("merge", &s.file, &out, &["--shards", "4"]);
    assert!(
        !success && err.contains("shards 3 of 4 are missing"),
        "{err}"
    );
    ok("merge", &s.file, &out, &[]);

    // A modified shard file is caught.
    let f = out.join("datasets/sharded/simulate/shard=0/train.parquet");
    let mut bytes = std::fs::read(&f).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    std::fs::write(&f, bytes).unwrap();
    let (success, _, err) = fovea("merge", &s.file, &out, &[]);
    assert!(
        !success
            && err
                .contains("shard 0: datasets/sharded/simulate/shard=0/train.parquet was modified"),
        "{err}"
    );
}

#[test]
fn a_shard_folder_the_merge_did_not_list_is_modified_output_and_never_read() {
    let s = setup("stray");
    let out = s.dir.join("out");
    let until = ["--until", "render"];
    ok("run", &s.file, &out, &["--shard", "0/2"]);
    ok("run", &s.file, &out, &["--shard", "1/2"]);
    ok("merge", &s.file, &out, &[]);
    let sim = out.join("datasets/sharded/simulate");
    let listed = split_files(&sim, "test.parquet").unwrap();
    assert!(ok("status", &s.file, &out, &[]).contains("render: up to date"));
    // A stray run of another layout adds shard=3 beside the merged shards.
    ok("run", &s.file, &out, &["--shard", "3/4"]);
    assert!(sim.join("shard=3/test.parquet").exists());
    assert_eq!(
        split_files(&sim, "test.parquet").unwrap(),
        listed,
        "read as listed"
    );
    let status = ok("status", &s.file, &out, &[]);
    assert!(
        status.contains("datasets/sharded/simulate/shard=3 is not in its recorded outputs"),
        "{status}"
    );
    assert!(!status.contains("simulate: up to date"), "{status}");
    // Re-making the stage would disown files fovea did not list: refused without --force.
    let (success, _, err) = fovea("run", &s.file, &out, &until);
    assert!(!success && err.contains("shard=3"), "{err}");
}

#[test]
fn merge_refuses_zero_shards_and_an_unsharded_stage() {
    let s = setup("unsharded");
    let out = s.dir.join("out");
    ok("run", &s.file, &out, &["--until", "render"]);
    let manifest = out.join("datasets/sharded/simulate/fovea-stage.json");
    let before = std::fs::read(&manifest).unwrap();
    let (success, stdout, err) = fovea("merge", &s.file, &out, &["--shards", "0"]);
    assert!(!success && err.contains("N >= 1"), "{stdout}{err}");
    let (success, stdout, err) = fovea("merge", &s.file, &out, &[]);
    assert!(
        !success && err.contains("holds an unsharded run's outputs"),
        "{stdout}{err}"
    );
    assert_eq!(
        std::fs::read(&manifest).unwrap(),
        before,
        "manifest untouched"
    );
    assert!(ok("status", &s.file, &out, &[]).contains("render: up to date"));
}

const HIVE_SCRIPT: &str = r#"
import json, sys
import duckdb, polars as pl
root = sys.argv[1]
lf = pl.scan_parquet(f"{root}/*/*.parquet", hive_partitioning=True)
df = lf.select(["episode", "step", "split", "shard"]).collect()
con = duckdb.connect()
n = con.execute(f"SELECT count(*), count(DISTINCT shard) FROM read_parquet('{root}/*/*.parquet', hive_partitioning = true)").fetchone()
print(json.dumps({
    "polars_rows": df.height,
    "polars_shards": sorted(set(int(s) for s in df["shard"].to_list())),
    "episodes": sorted(set(df["episode"].to_list())),
    "duckdb_rows": n[0],
    "duckdb_shards": n[1],
}))
"#;

#[test]
fn polars_and_duckdb_read_the_shards_as_one_dataset() {
    let s = setup("hive");
    let out = s.dir.join("out");
    for k in 0..3 {
        ok(
            "run",
            &s.file,
            &out,
            &["--shard", &format!("{k}/3"), "--until", "render"],
        );
    }
    ok("merge", &s.file, &out, &[]);
    let script = s.dir.join("hive.py");
    std::fs::write(&script, HIVE_SCRIPT).unwrap();
    let o = Command::new(common::python())
        .arg(&script)
        .arg(out.join("datasets/sharded/render"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["polars_rows"], 49, "{v}");
    assert_eq!(v["duckdb_rows"], 49, "{v}");
    assert_eq!(v["polars_shards"], serde_json::json!([0, 1, 2]));
    assert_eq!(v["duckdb_shards"], 3);
    assert_eq!(v["episodes"], serde_json::json!([0, 1, 2, 3, 4, 5, 6]));
}

/// A merged stage re-made unsharded after a setting change replaces the merged folder (its
/// shard folders and their manifests are fovea's own), and its rows are the unsharded run's.
#[test]
fn a_merged_stage_is_remade_unsharded_after_a_setting_change() {
    let s = setup("remade");
    let (out, whole) = (s.dir.join("out"), s.dir.join("whole"));
    for k in 0..2 {
        ok(
            "run",
            &s.file,
            &out,
            &["--until", "render", "--shard", &format!("{k}/2")],
        );
    }
    ok("merge", &s.file, &out, &[]);
    let other = ["--until", "render", "-S", "stages.render.resolution=20"];
    let after = ok("run", &s.file, &out, &other);
    assert!(after.contains("render (render)"), "{after}");
    let render = out.join("datasets/sharded/render");
    assert!(
        !render.join("shard=0").exists(),
        "the shards went with the merged stage"
    );
    ok("run", &s.file, &whole, &other);
    for split in ["train", "test"] {
        let (a, _) = read_frames(&render.join(format!("{split}.parquet"))).unwrap();
        let (b, _) =
            read_frames(&whole.join(format!("datasets/sharded/render/{split}.parquet"))).unwrap();
        assert_eq!(a, b, "{split}");
    }
}
