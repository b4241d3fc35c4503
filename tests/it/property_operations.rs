//! A property of the store and the engine (issue 26): for seeded random sequences of `run`,
//! `run --shard K/N`, `merge` and `run --force`, each under one of two settings, every read of
//! the render stage that `status` calls up to date equals what a clean run of those settings
//! writes, and every refused command says why in words (never a panic). Bounded: 6 sequences
//! of 12 operations on a pipeline of 5 tiny episodes, under 60 s on 2 cores (about 8 s).

use crate::common;

use fovea::dataset::{read_frames, read_frames_of, FrameRecord};
use fovea::store::split_files;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn pipeline() -> String {
    common::tiny(
        "frames",
        &[
            "name=prop",
            "seed=5",
            "threads=2",
            "stages.simulate.episodes=5",
            "stages.simulate.steps_per_episode=4",
            "stages.simulate.splits={train: 0.6, val: 0.2, test: 0.2}",
            "stages.render.resolution=16",
        ],
    )
}

/// The two settings the operations choose between.
const SETTINGS: [&str; 2] = ["stages.render.resolution=16", "stages.render.resolution=18"];

fn fovea(file: &Path, out: &Path, args: &[String]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .arg("--quiet")
        .args(args)
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A small seeded generator (splitmix64): the sequences are the same on every machine.
struct Draws(u64);

impl Draws {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) % n
    }
}

/// One random operation's arguments (before the pipeline file), and the setting it uses.
fn operation(d: &mut Draws) -> (Vec<String>, usize) {
    let setting = d.below(2) as usize;
    let mut args: Vec<String> = match d.below(4) {
        0 => vec!["run".into()],
        1 => {
            let n = 2 + d.below(2);
            vec![
                "run".into(),
                "--shard".into(),
                format!("{}/{n}", d.below(n)),
            ]
        }
        2 => vec![
            "merge".into(),
            "--shards".into(),
            (2 + d.below(2)).to_string(),
        ],
        _ => vec!["run".into(), "--force".into()],
    };
    if args[0] == "run" && !args.contains(&"--force".to_string()) {
        args.extend(["--until".into(), "render".into()]);
    }
    args.extend(["-S".into(), SETTINGS[setting].into()]);
    (args, setting)
}

/// Every split of render as a clean run of `setting` writes it.
fn clean(file: &Path, root: &Path, setting: usize) -> Vec<Vec<FrameRecord>> {
    let args = vec!["run".into(), "-S".into(), SETTINGS[setting].into()];
    let (ok, _, err) = fovea(file, root, &args);
    assert!(ok, "{err}");
    ["train", "val", "test"]
        .iter()
        .map(|s| {
            read_frames(&root.join(format!("datasets/prop/render/{s}.parquet")))
                .unwrap()
                .0
        })
        .collect()
}

#[test]
fn random_runs_shards_merges_and_forces_read_what_a_clean_run_writes() {
    let start = Instant::now();
    let dir = common::scratch("property-operations");
    let file = dir.join("prop.yaml");
    std::fs::write(&file, pipeline()).unwrap();
    let reference: Vec<_> = (0..2)
        .map(|s| clean(&file, &dir.join(format!("clean-{s}")), s))
        .collect();
    let (mut reads, mut refusals) = (0, 0);
    for sequence in 0..6u64 {
        let out = dir.join(format!("ops-{sequence}"));
        let mut draws = Draws(0xF0FEA + sequence);
        for step in 0..12 {
            let (args, setting) = operation(&mut draws);
            let (ok, _, err) = fovea(&file, &out, &args);
            let what = format!("sequence {sequence}, step {step}: fovea {}", args.join(" "));
            assert!(!err.contains("panicked"), "{what}: {err}");
            if !ok {
                assert!(err.trim().len() > 10, "{what}: refused without a reason");
                refusals += 1;
            }
            // Whatever happened, a render stage `status` calls up to date reads as a clean run.
            let status_args = vec!["status".into(), "-S".into(), SETTINGS[setting].into()];
            let (_, status, _) = fovea(&file, &out, &status_args);
            if status.contains("render: up to date") {
                let stage = out.join("datasets/prop/render");
                for (k, split) in ["train", "val", "test"].iter().enumerate() {
                    let files = split_files(&stage, &format!("{split}.parquet")).unwrap();
                    let rows = read_frames_of(&files).unwrap().0;
                    assert_eq!(rows, reference[setting][k], "{what}: {split} after it");
                    reads += 1;
                }
            }
        }
    }
    assert!(
        reads > 0 && refusals > 0,
        "reads {reads}, refusals {refusals}"
    );
    assert!(
        start.elapsed() < Duration::from_secs(60),
        "bounded: {:?}",
        start.elapsed()
    );
}
