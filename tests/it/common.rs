//! Helpers shared by the integration tests.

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

/// A Python interpreter with pyarrow, pandas, pillow, polars and duckdb: `$FOVEA_PYTHON` if set
/// (`make test` sets it), else the one `scripts/test-deps` builds, run once per process. A test
/// environment that cannot be built fails the test loudly, never skips it.
pub fn python() -> PathBuf {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON
        .get_or_init(|| match std::env::var_os("FOVEA_PYTHON") {
            Some(p) if !p.is_empty() => PathBuf::from(p),
            _ => test_deps_python(),
        })
        .clone()
}

fn test_deps_python() -> PathBuf {
    let script = repo_root().join("scripts/test-deps");
    let out = Command::new(&script)
        // Only the venv here: the browser test finds Chromium itself.
        .env("FOVEA_SKIP_BROWSER", "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", script.display()));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{} failed ({}):\n{stdout}\n{}",
        script.display(),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let python = PathBuf::from(stdout.lines().last().unwrap_or_default().trim());
    let ok = Command::new(&python)
        .args(["-c", IMPORT_CHECK])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(ok, "{} lacks {PYTHON_PACKAGES:?}", python.display());
    python
}
