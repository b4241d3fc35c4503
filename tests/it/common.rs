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

/// A test pipeline as YAML text: `tests/it/fixtures/<fixture>.yaml` with `settings` applied in
/// order, so a test states only what differs from a shared fixture. A setting is `PATH=VALUE`
/// as `fovea run -S` takes it (parsed by `fovea::pipeline::overrides::Setting`, so the value is
/// YAML: `3`, `[0.1, 0.3]`, `{kind: random}`), set on the file's own YAML rather than on the
/// resolved configuration, so it may add a field or a whole stage; `PATH=~` removes the field
/// (the others keep their order).
/// With no settings the fixture's text comes back as written (its line numbers are asserted by
/// the tests of error positions); otherwise the edited document is written out by serde_yaml.
pub fn tiny(fixture: &str, settings: &[&str]) -> String {
    let path = repo_root().join(format!("tests/it/fixtures/{fixture}.yaml"));
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
    if settings.is_empty() {
        return text;
    }
    let mut doc: serde_yaml::Value =
        serde_yaml::from_str(&text).unwrap_or_else(|e| panic!("fixture {}: {e}", path.display()));
    for arg in settings {
        let s = fovea::pipeline::overrides::Setting::parse(arg)
            .unwrap_or_else(|e| panic!("fixture {fixture}: {e}"));
        set(&mut doc, &s.path, s.value, arg);
    }
    serde_yaml::to_string(&doc).expect("a YAML document writes out")
}

/// Sets (or, for a null value, removes) the field at the dotted `path`, creating the mappings
/// on the way; a path through something other than a mapping is a mistake in the test.
fn set(doc: &mut serde_yaml::Value, path: &str, value: serde_yaml::Value, arg: &str) {
    let (parents, last) = match path.rsplit_once('.') {
        Some((parents, last)) => (parents.split('.').collect::<Vec<_>>(), last),
        None => (Vec::new(), path),
    };
    let mut node = doc;
    for key in parents {
        let map = node
            .as_mapping_mut()
            .unwrap_or_else(|| panic!("{arg}: {key} is not inside a mapping"));
        node = map
            .entry(key.into())
            .or_insert_with(|| serde_yaml::Value::Mapping(Default::default()));
    }
    let map = node
        .as_mapping_mut()
        .unwrap_or_else(|| panic!("{arg}: {last} is not inside a mapping"));
    if value.is_null() {
        assert!(
            map.shift_remove(last).is_some(),
            "{arg}: no field {last} to remove"
        );
    } else {
        map.insert(last.into(), value);
    }
}

/// The 1-based `line:column` where `needle` first occurs in `text`: where an error about the
/// value written there must point.
pub fn position_of(text: &str, needle: &str) -> String {
    let at = text
        .find(needle)
        .unwrap_or_else(|| panic!("{needle:?} not in:\n{text}"));
    let before = &text[..at];
    let line = before.matches('\n').count() + 1;
    let column = at - before.rfind('\n').map_or(0, |n| n + 1) + 1;
    format!("{line}:{column}")
}

/// `fovea --quiet run FILE --out OUT`, which must succeed; its standard output.
pub fn run(file: &Path, out: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_fovea"))
        .args(["--quiet", "run"])
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}
