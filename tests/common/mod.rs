//! Helpers shared by the integration tests.
#![allow(dead_code)] // each test binary uses only some of them

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The Python packages the interop tests need (PyPI names).
pub const PYTHON_PACKAGES: [&str; 5] = ["pyarrow", "pandas", "pillow", "polars", "duckdb"];

/// The same packages as import names, as one statement that fails if any is missing.
const IMPORT_CHECK: &str = "import pyarrow, pandas, PIL, polars, duckdb";

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A scratch folder for one test under the system temp folder, named by test and process so
/// parallel tests and test binaries never share one; emptied first, removed when the test passes
/// (kept for a look when it fails).
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

pub fn scratch(name: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("fovea-it-{}-{}", name, std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    Scratch(dir)
}

/// A Python interpreter with pyarrow, pandas, pillow, polars and duckdb: `$FOVEA_PYTHON` if set,
/// else the virtual environment `<repo>/.venv-test`, created (with pip, from PyPI) on first use.
///
/// Concurrent test processes are safe without a lock file: the environment is built under a
/// temporary name and renamed into place only when complete, so a process either finds a
/// complete environment or builds its own; when two build at once, the first rename wins and the
/// other uses the winner's. Within one process, a `OnceLock` builds it once.
pub fn python() -> PathBuf {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON
        .get_or_init(|| match std::env::var_os("FOVEA_PYTHON") {
            Some(p) if !p.is_empty() => PathBuf::from(p),
            _ => ensure_venv(&repo_root().join(".venv-test")),
        })
        .clone()
}

fn venv_python(venv: &Path) -> PathBuf {
    if cfg!(windows) {
        venv.join("Scripts").join("python.exe")
    } else {
        venv.join("bin").join("python")
    }
}

fn has_packages(python: &Path) -> bool {
    python.exists()
        && Command::new(python)
            .args(["-c", IMPORT_CHECK])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false)
}

/// Runs `cmd`, panicking with its output if it fails: a test environment that cannot be built
/// must fail loudly, never skip.
fn run(cmd: &mut Command, what: &str) {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot start {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn ensure_venv(venv: &Path) -> PathBuf {
    let python = venv_python(venv);
    if has_packages(&python) {
        return python;
    }
    let base = std::env::var_os("FOVEA_BASE_PYTHON").unwrap_or_else(|| "python3".into());
    let building = PathBuf::from(format!("{}.tmp-{}", venv.display(), std::process::id()));
    let _ = std::fs::remove_dir_all(&building);
    run(
        Command::new(&base).arg("-m").arg("venv").arg(&building),
        "creating the test virtual environment",
    );
    // `python -m pip` rather than the `pip` script, whose shebang names the temporary path.
    run(
        Command::new(venv_python(&building))
            .args(["-m", "pip", "install", "-q", "--disable-pip-version-check"])
            .args(PYTHON_PACKAGES),
        "installing the test Python packages",
    );
    // A venv at the final name that lacks the packages (an interrupted manual setup, an older
    // package list) is moved aside first; renaming is atomic, so a reader never sees half.
    if venv.exists() && !has_packages(&python) {
        let stale = PathBuf::from(format!("{}.stale-{}", venv.display(), std::process::id()));
        if std::fs::rename(venv, &stale).is_ok() {
            let _ = std::fs::remove_dir_all(&stale);
        }
    }
    match std::fs::rename(&building, venv) {
        Ok(()) => {}
        // Another process renamed its complete environment into place first: use that one.
        Err(_) if has_packages(&python) => {
            let _ = std::fs::remove_dir_all(&building);
        }
        Err(e) => panic!(
            "cannot move {} to {}: {e}",
            building.display(),
            venv.display()
        ),
    }
    assert!(
        has_packages(&python),
        "{} lacks {PYTHON_PACKAGES:?} after installing them",
        python.display()
    );
    python
}
