//! The test ledger: one JSON line per evaluation that opened a pipeline's sealed test (an
//! evaluate stage run with `split: test`, or `fovea.evaluate` from Python on the test split),
//! appended before the test scenes are played, so an opening counts even if the run dies
//! afterwards. `fovea publish` copies a publication's openings into its `run.json`, so a reader
//! sees how often the test was looked at before the published result, and with which settings.
//!
//! The ledger lives beside the pipeline's dataset folder
//! (`<root>/datasets/<pipeline>.test-openings.jsonl`), outside every stage folder, so no stage
//! run or `--force` replaces it.

use super::OutputError;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

/// One opening of the test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TestOpening {
    /// The evaluate stage whose test was opened.
    pub stage: String,
    /// That stage's configuration hash (`Pipeline::stage_hash`): which settings looked.
    pub stage_hash: String,
    /// Who looked: `fovea run` or `python` (`fovea.evaluate`, with the policy's name).
    pub by: String,
    /// Closed-loop test scenes played.
    pub episodes: u32,
    /// Seconds since 1970 by this machine's clock when the test was opened; None if the clock
    /// read before 1970.
    pub unix_s: Option<u64>,
}

impl TestOpening {
    /// An opening of `stage` (hash `stage_hash`) by `by` now.
    pub(crate) fn now(stage: &str, stage_hash: String, by: String, episodes: u32) -> Self {
        let unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .ok()
            .map(|d| d.as_secs());
        TestOpening {
            stage: stage.to_string(),
            stage_hash,
            by,
            episodes,
            unix_s,
        }
    }
}

/// Appends `opening` to the ledger at `path` as one line, written in one call and synced to
/// disk before returning (a concurrent appender's line cannot interleave with it: `O_APPEND`).
pub(crate) fn record(path: &Path, opening: &TestOpening) -> Result<(), OutputError> {
    let mut line = serde_json::to_string(opening).map_err(|e| OutputError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    })?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(super::io(path))?;
    f.write_all(line.as_bytes()).map_err(super::io(path))?;
    f.sync_all().map_err(super::io(path))
}

/// Every opening in the ledger at `path`, oldest first; none if there is no ledger. A line that
/// is not an opening is an error naming the line (the ledger is never guessed at).
pub(crate) fn read(path: &Path) -> Result<Vec<TestOpening>, OutputError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(super::io(path)(e)),
    };
    text.lines()
        .enumerate()
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| OutputError::BadLedger {
                path: path.to_path_buf(),
                line: i + 1,
                message: e.to_string(),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openings_are_appended_and_read_back_in_order() {
        let dir = std::env::temp_dir().join(format!("fovea-ledger-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.test-openings.jsonl");
        let _ = std::fs::remove_file(&path);
        assert_eq!(read(&path).unwrap(), vec![]);
        let a = TestOpening::now("evaluate", "h1".into(), "fovea run".into(), 30);
        let b = TestOpening::now("evaluate", "h2".into(), "python: mine".into(), 30);
        record(&path, &a).unwrap();
        record(&path, &b).unwrap();
        assert_eq!(read(&path).unwrap(), vec![a.clone(), b]);
        assert!(a.unix_s.unwrap() > 1_700_000_000, "this machine's clock");
        // A damaged line is an error naming it, not a shorter ledger.
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("{\"stage\": 3}\n");
        std::fs::write(&path, text).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("line 3"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
