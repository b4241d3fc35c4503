//! End to end: a tiny pipeline runs both stages, and its Parquet files read back with the
//! labels the scene had; thread count does not change the datasets.

use fovea::dataset::{read_frames, read_states, Split};
use fovea::engine::run_pipeline;
use fovea::pipeline::parse;
use std::path::{Path, PathBuf};

fn tiny(threads: usize) -> String {
    crate::common::tiny(
        "frames",
        &[
            "name=tiny",
            "seed=42",
            &format!("threads={threads}"),
            "stages.simulate.episodes=5",
            "stages.simulate.steps_per_episode=8",
            "stages.simulate.splits={train: 0.6, val: 0.2, test: 0.2}",
            "stages.simulate.eye={motion_mm: 0.05}",
            "stages.render.resolution=32",
        ],
    )
}

fn temp_root(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fovea-e2e-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(threads: usize, root: &Path) {
    let p = parse(&tiny(threads), "tiny.yaml").unwrap();
    run_pipeline(&p, root, true, false).unwrap();
}

#[test]
fn tiny_pipeline_writes_whole_episodes_per_split_and_reads_back() {
    let root = temp_root("layout");
    run(2, &root);
    let sim_dir = root.join("datasets/tiny/simulate");
    let ren_dir = root.join("datasets/tiny/render");
    let mut seen_episodes = Vec::new();
    for split in Split::ALL {
        let (states, meta) =
            read_states(&sim_dir.join(format!("{}.parquet", split.name()))).unwrap();
        assert_eq!(meta.pipeline, "tiny");
        assert_eq!(meta.action_names.len(), 4);
        let (frames, _) = read_frames(&ren_dir.join(format!("{}.parquet", split.name()))).unwrap();
        assert_eq!(frames.len(), states.len(), "{split:?}: one frame per state");
        for (f, s) in frames.iter().zip(&states) {
            assert_eq!(&f.state, s, "frames carry the simulated state unchanged");
            assert_eq!(s.split, split);
            assert!(f.png.starts_with(b"\x89PNG"));
            if s.marker_visible {
                let r = 32.0 / 2.0;
                let d = ((f.pixels.marker_u_px - r).powi(2) + (f.pixels.marker_v_px - r).powi(2))
                    .sqrt();
                assert!(d <= r, "a visible marker images inside the frame");
            }
        }
        let mut eps: Vec<u32> = states.iter().map(|s| s.episode).collect();
        eps.dedup();
        for e in &eps {
            assert!(!seen_episodes.contains(e), "episode {e} in two splits");
        }
        seen_episodes.extend(eps);
    }
    seen_episodes.sort();
    assert_eq!(seen_episodes, vec![0, 1, 2, 3, 4]);
    assert!(sim_dir.join("fovea-stage.json").exists() && ren_dir.join("fovea-stage.json").exists());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn one_and_two_threads_give_identical_datasets() {
    let a = temp_root("t1");
    let b = temp_root("t2");
    run(1, &a);
    run(2, &b);
    for stage in ["simulate", "render"] {
        for split in Split::ALL {
            let f = format!("datasets/tiny/{stage}/{}.parquet", split.name());
            let x = std::fs::read(a.join(&f)).unwrap();
            let y = std::fs::read(b.join(&f)).unwrap();
            assert!(x == y, "{f} differs between 1 and 2 threads");
        }
    }
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}

#[test]
fn rerun_replaces_own_outputs_but_not_user_files() {
    let root = temp_root("rerun");
    run(2, &root);
    run(2, &root); // fovea's own output is replaced
    std::fs::write(root.join("datasets/tiny/render/my-notes.txt"), "keep").unwrap();
    let p = parse(&tiny(2), "tiny.yaml").unwrap();
    let err = run_pipeline(&p, &root, true, false).expect_err("must refuse");
    assert!(err.to_string().contains("my-notes.txt"), "{err}");
    assert_eq!(
        std::fs::read_to_string(root.join("datasets/tiny/render/my-notes.txt")).unwrap(),
        "keep"
    );
    let _ = std::fs::remove_dir_all(&root);
}
