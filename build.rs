//! Records the git commit fovea is built from as `FOVEA_GIT_COMMIT` (shown in every report's
//! provenance), or "unknown" where git or the repository is absent (a crate tarball, a copy).
//! Cargo reruns this when HEAD moves: on a checkout, a commit on the current branch (its ref
//! file, or packed-refs) or a branch switch. Uncommitted edits are not recorded.

use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    let manifest_dir = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default());
    for p in watched(&manifest_dir.join(".git")) {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    println!("cargo:rerun-if-changed=build.rs");
    let commit = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(&manifest_dir)
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty() && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .unwrap_or_else(|| "unknown".to_string());
    println!("cargo:rustc-env=FOVEA_GIT_COMMIT={commit}");
}

/// HEAD, the ref it names and packed-refs, in the git folder `dot_git` (which is a file
/// `gitdir: <path>` in a worktree; refs then live in the common folder).
fn watched(dot_git: &Path) -> Vec<PathBuf> {
    let git_dir = match std::fs::read_to_string(dot_git) {
        Ok(text) => match text.strip_prefix("gitdir:") {
            Some(p) => PathBuf::from(p.trim()),
            None => return vec![],
        },
        Err(_) if dot_git.is_dir() => dot_git.to_path_buf(),
        Err(_) => return vec![],
    };
    let common = std::fs::read_to_string(git_dir.join("commondir"))
        .map(|c| git_dir.join(c.trim()))
        .unwrap_or_else(|_| git_dir.clone());
    let mut out = vec![git_dir.join("HEAD"), common.join("packed-refs")];
    if let Ok(head) = std::fs::read_to_string(git_dir.join("HEAD")) {
        if let Some(r) = head.trim().strip_prefix("ref: ") {
            out.push(common.join(r));
        }
    }
    out.into_iter().filter(|p| p.exists()).collect()
}
