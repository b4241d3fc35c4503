//! The command line as a user meets it: errors name file, line, column and field before any
//! work starts; a good pipeline runs and `inspect` describes its output.

use std::path::PathBuf;
use std::process::Command;

fn fovea() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fovea"))
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fovea-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A dataset pipeline that runs in a second.
fn good() -> String {
    crate::common::tiny("frames", &["name=clitest", "seed=3"])
}

#[test]
fn a_bad_value_is_reported_with_its_position_and_nothing_runs() {
    let dir = temp_dir("bad");
    let file = dir.join("bad.yaml");
    let bad = crate::common::tiny(
        "frames",
        &["name=clitest", "seed=3", "stages.render.resolution=big"],
    );
    std::fs::write(&file, &bad).unwrap();
    for cmd in ["validate", "run"] {
        let mut c = fovea();
        c.arg(cmd);
        if cmd == "run" {
            c.arg("--out").arg(&dir);
        }
        let out = c.arg(&file).output().unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        let expected = format!(
            "{}:{}: stages.render.resolution:",
            file.display(),
            crate::common::position_of(&bad, "big")
        );
        assert!(err.contains(&expected), "{cmd}: {err}");
    }
    assert!(
        !dir.join("datasets").exists(),
        "no work may start on a bad file"
    );
}

#[test]
fn validate_run_and_inspect_a_good_pipeline() {
    let dir = temp_dir("good");
    let file = dir.join("good.yaml");
    std::fs::write(&file, good()).unwrap();
    let v = fovea().arg("validate").arg(&file).output().unwrap();
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    let r = fovea()
        .args(["--quiet", "run"])
        .arg(&file)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(
        r.stderr.is_empty(),
        "--quiet prints no progress: {}",
        String::from_utf8_lossy(&r.stderr)
    );
    let i = fovea()
        .arg("inspect")
        .arg(dir.join("datasets/clitest/render"))
        .output()
        .unwrap();
    assert!(i.status.success(), "{}", String::from_utf8_lossy(&i.stderr));
    let text = String::from_utf8_lossy(&i.stdout);
    for word in [
        "marker_u_px",
        "oracle_action",
        "train",
        "test",
        "fov_plus_x",
    ] {
        assert!(text.contains(word), "inspect output lacks {word}:\n{text}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Output into a closed pipe (`fovea status ... | head -2`) ends the process quietly, without
/// the panic "failed printing to stdout: Broken pipe".
#[test]
fn a_closed_stdout_ends_the_run_quietly() {
    let (reader, writer) = std::io::pipe().expect("a pipe");
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["validate", "pipelines/quick.yaml"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run fovea");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stderr.contains("Broken pipe"), "{stderr}");
}

#[test]
fn status_into_a_closed_pipe_ends_quietly() {
    let dir = temp_dir("status-pipe");
    let file = dir.join("p.yaml");
    std::fs::write(&file, good()).unwrap();
    let (reader, writer) = std::io::pipe().expect("a pipe");
    drop(reader);
    let out = fovea()
        .arg("status")
        .arg(&file)
        .arg("--out")
        .arg(dir.join("out"))
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run fovea");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!stderr.contains("Broken pipe"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
