//! The engine as a user meets it through `fovea run` and `fovea status`: stages are skipped when
//! their key and outputs match the lock file, rerun with the reason when not; partial runs and
//! `-S` overrides.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

/// The frames fixture as `cache`.
fn pipeline() -> String {
    common::tiny("frames", &["name=cache"])
}

struct Case {
    dir: common::Scratch,
    file: PathBuf,
}

impl Case {
    fn new(tag: &str, text: &str) -> Case {
        let dir = common::scratch(&format!("engine-cache-{tag}"));
        let file = dir.join("p.yaml");
        std::fs::write(&file, text).unwrap();
        Case { dir, file }
    }

    fn out(&self) -> PathBuf {
        self.dir.join("out")
    }

    /// Runs `fovea <cmd> FILE --out OUT <args>`; (success, stdout, stderr).
    fn fovea(&self, cmd: &str, args: &[&str]) -> (bool, String, String) {
        let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
            .args(["--quiet", cmd])
            .arg(&self.file)
            .arg("--out")
            .arg(self.out())
            .args(args)
            .output()
            .unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    }

    fn ok(&self, cmd: &str, args: &[&str]) -> String {
        let (ok, out, err) = self.fovea(cmd, args);
        assert!(ok, "fovea {cmd} {args:?} failed:\n{out}\n{err}");
        out
    }

    fn data(&self, rel: &str) -> PathBuf {
        self.out().join("datasets/cache").join(rel)
    }
}

fn lines_with<'a>(out: &'a str, prefix: &str) -> Vec<&'a str> {
    out.lines().filter(|l| l.starts_with(prefix)).collect()
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn a_second_run_skips_everything_and_a_change_reruns_only_what_it_touches() {
    let c = Case::new("skip", &pipeline());
    let first = c.ok("run", &[]);
    assert!(first.contains("simulate: not run before"), "{first}");
    assert!(first.contains("render (render): 18 rows"), "{first}");
    let lock = std::fs::read_to_string(c.dir.join("p.lock.yaml")).unwrap();
    assert!(
        lock.contains("key:") && lock.contains("train.parquet"),
        "{lock}"
    );
    let render_file = c.data("render/train.parquet");
    let before = mtime(&render_file);

    let second = c.ok("run", &[]);
    assert_eq!(
        lines_with(&second, ""),
        ["simulate: up to date", "render: up to date"],
        "{second}"
    );
    assert_eq!(mtime(&render_file), before, "nothing rewritten");

    // Formatting, comments and a default written out change nothing.
    std::fs::write(
        &c.file,
        format!(
            "# a comment\n{}",
            pipeline().replace(
                "  render:",
                "    physics_substeps: 8 # the default\n    control_hz: 10.0\n  render:"
            )
        ),
    )
    .unwrap();
    assert!(c.ok("run", &[]).contains("render: up to date"));

    // A render parameter: render reruns with the reason, simulate stays.
    std::fs::write(
        &c.file,
        pipeline().replace("resolution: 24", "resolution: 16"),
    )
    .unwrap();
    let status = c.ok("status", &[]);
    assert!(status.contains("simulate: up to date"), "{status}");
    assert!(
        status.contains("render: stale, stages.render.resolution changed (24 -> 16)"),
        "{status}"
    );
    let third = c.ok("run", &[]);
    assert!(third.contains("simulate: up to date"), "{third}");
    assert!(
        third.contains("render: stages.render.resolution changed (24 -> 16)"),
        "{third}"
    );
    assert!(c.ok("status", &[]).contains("render: up to date"));

    // A simulate parameter: both rerun, render because its input changed.
    std::fs::write(
        &c.file,
        pipeline()
            .replace("resolution: 24", "resolution: 16")
            .replace("steps_per_episode: 5", "steps_per_episode: 6"),
    )
    .unwrap();
    let status = c.ok("status", &[]);
    assert!(
        status.contains("render: stale, input simulate is stale"),
        "{status}"
    );
    let fourth = c.ok("run", &[]);
    assert!(fourth.contains("stages.simulate.steps_per_episode changed (5 -> 6)"));
    assert!(
        fourth.contains("render: input simulate changed"),
        "{fourth}"
    );
}

#[test]
fn a_modified_or_missing_output_is_noticed_by_content() {
    let c = Case::new("modified", &pipeline());
    c.ok("run", &[]);
    let f = c.data("simulate/val.parquet");
    let mut bytes = std::fs::read(&f).unwrap();
    let last = bytes.len() - 1;
    bytes[last / 2] ^= 0xff; // same size, other content
    std::fs::write(&f, &bytes).unwrap();
    let status = c.ok("status", &[]);
    assert!(
        status.contains("simulate: stale, datasets/cache/simulate/val.parquet was modified"),
        "{status}"
    );
    assert!(
        status.contains("render: stale, input simulate is stale"),
        "{status}"
    );
    let run = c.ok("run", &[]);
    assert!(run.contains("simulate (simulate)"), "{run}");
    // Rebuilt simulate is byte-identical to what render was made from: render stays.
    assert!(run.contains("render: up to date"), "{run}");

    std::fs::remove_file(c.data("render/test.parquet")).unwrap();
    let run = c.ok("run", &[]);
    assert!(
        run.contains("render: datasets/cache/render/test.parquet is missing"),
        "{run}"
    );
    assert!(c.data("render/test.parquet").exists());
}

#[test]
fn partial_runs_select_and_force_stages() {
    let c = Case::new("partial", &pipeline());
    let until = c.ok("run", &["--until", "simulate"]);
    assert!(until.contains("simulate (simulate)"), "{until}");
    assert!(until.contains("render: not selected"), "{until}");
    assert!(!c.data("render").exists());

    let (ok, _, err) = c.fovea("run", &["--only", "render", "--only", "nope"]);
    assert!(
        !ok && err.contains("--only nope: no such stage in cache (stages: simulate, render)"),
        "{err}"
    );

    let only = c.ok("run", &["--only", "render"]);
    assert!(only.contains("simulate: not selected"), "{only}");
    assert!(only.contains("render (render)"), "{only}");

    let forced = c.ok("run", &["--force=render"]);
    assert!(forced.contains("simulate: up to date"), "{forced}");
    assert!(forced.contains("render: forced"), "{forced}");

    let all = c.ok("run", &["--force"]);
    assert!(
        all.contains("simulate: forced") && all.contains("render: forced"),
        "{all}"
    );

    let from = c.ok("run", &["--from", "render", "--force"]);
    assert!(from.contains("simulate: not selected"), "{from}");
    assert!(from.contains("render: forced"), "{from}");

    // --only a stage whose input has never been made: a clear error, nothing written.
    let fresh = Case::new("partial-fresh", &pipeline());
    let (ok, _, err) = fresh.fovea("run", &["--only", "render"]);
    assert!(!ok, "must refuse");
    assert!(
        err.contains("render: needs the outputs of simulate"),
        "{err}"
    );
    assert!(!fresh.data("render").exists());
}

#[test]
fn overrides_are_type_checked_and_recorded() {
    let c = Case::new("set", &pipeline());
    let (ok, _, err) = c.fovea("run", &["-S", "stages.render.resolution=big"]);
    assert!(!ok);
    assert!(
        err.contains(
            "-S stages.render.resolution=big: stages.render.resolution: expected an integer"
        ),
        "{err}"
    );
    let (ok, _, err) = c.fovea("run", &["-S", "stages.render.resolutoin=16"]);
    assert!(!ok && err.contains("no such field"), "{err}");
    let (ok, _, err) = c.fovea("run", &["-S", "stages.render.resolution"]);
    assert!(!ok && err.contains("expected PATH=VALUE"), "{err}");
    assert!(
        !c.out().join("datasets").exists(),
        "no work on a bad override"
    );

    c.ok("run", &["-S", "stages.render.resolution=16"]);
    let (frames, _) = fovea::dataset::read_frames(&c.data("render/train.parquet")).unwrap();
    assert_eq!(frames[0].resolution, 16);
    // The file says 24: without the override render is stale.
    let status = c.ok("status", &[]);
    assert!(
        status.contains("stages.render.resolution changed (16 -> 24)"),
        "{status}"
    );
    let again = c.ok("status", &["-S", "stages.render.resolution=16"]);
    assert!(again.contains("render: up to date"), "{again}");
    // Top-level values and values left at their default can be set too.
    let seeded = c.ok(
        "status",
        &["-S", "seed=6", "-S", "stages.simulate.eye.motion_mm=0.05"],
    );
    assert!(
        seeded.contains("simulate: stale, stages.simulate.eye.motion_mm changed (0.0 -> 0.05)"),
        "{seeded}"
    );
}
