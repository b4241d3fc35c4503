//! Content hashes of output files, cheap on re-runs.
//!
//! A file's BLAKE3 is remembered with its size and modification time in
//! `<root>/.fovea-cache/hashes.json` (local to the machine, never committed). A file whose size
//! and mtime match the remembered ones is taken to have the remembered hash; any other file is
//! read and hashed again. So an unchanged multi-gigabyte dataset costs a `stat` per file, and an
//! edited one is always caught by its content.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::UNIX_EPOCH;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Seen {
    bytes: u64,
    mtime_ns: u128,
    blake3: String,
}

/// The remembered hashes of one output root, safe to share between stage threads.
pub(crate) struct HashCache {
    path: PathBuf,
    root: PathBuf,
    seen: Mutex<BTreeMap<String, Seen>>,
    dirty: Mutex<bool>,
}

/// Size and mtime of a file, or None if it is not there.
fn stat(path: &Path) -> Option<(u64, u128)> {
    let m = std::fs::metadata(path).ok()?;
    let mtime = m
        .modified()
        .ok()?
        .duration_since(UNIX_EPOCH)
        .ok()?
        .as_nanos();
    m.is_file().then_some((m.len(), mtime))
}

impl HashCache {
    /// The cache of `root` (empty if it has none or it does not read).
    pub(crate) fn open(root: &Path) -> HashCache {
        let path = crate::store::Outputs::hash_cache(root);
        let seen = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        HashCache {
            path,
            root: root.to_path_buf(),
            seen: Mutex::new(seen),
            dirty: Mutex::new(false),
        }
    }

    fn rel(&self, path: &Path) -> String {
        path.strip_prefix(&self.root)
            .unwrap_or(path)
            .to_string_lossy()
            .into_owned()
    }

    /// The file's size and BLAKE3, or None if it is missing or unreadable.
    pub(crate) fn hash(&self, path: &Path) -> Option<(u64, String)> {
        let (bytes, mtime_ns) = stat(path)?;
        let key = self.rel(path);
        if let Ok(seen) = self.seen.lock() {
            if let Some(s) = seen.get(&key) {
                if s.bytes == bytes && s.mtime_ns == mtime_ns {
                    return Some((bytes, s.blake3.clone()));
                }
            }
        }
        let blake3 = crate::store::hash_file(path).ok()?;
        self.remember_stat(key, bytes, mtime_ns, &blake3);
        Some((bytes, blake3))
    }

    /// Records a hash computed elsewhere (a stage's manifest) for the file as it is now.
    pub(crate) fn remember(&self, path: &Path, blake3: &str) {
        if let Some((bytes, mtime_ns)) = stat(path) {
            self.remember_stat(self.rel(path), bytes, mtime_ns, blake3);
        }
    }

    fn remember_stat(&self, key: String, bytes: u64, mtime_ns: u128, blake3: &str) {
        if let Ok(mut seen) = self.seen.lock() {
            seen.insert(
                key,
                Seen {
                    bytes,
                    mtime_ns,
                    blake3: blake3.to_string(),
                },
            );
        }
        if let Ok(mut d) = self.dirty.lock() {
            *d = true;
        }
    }

    /// Writes the cache back if it learnt anything (atomically; a failure only costs a re-hash
    /// next time, so it is not an error).
    pub(crate) fn save(&self) {
        let dirty = self.dirty.lock().map(|d| *d).unwrap_or(false);
        if !dirty {
            return;
        }
        let Ok(seen) = self.seen.lock() else { return };
        if let Ok(text) = serde_json::to_string(&*seen) {
            let _ = crate::dataset::atomic::write_file(&self.path, text.as_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_edit_is_caught_even_with_the_same_size() {
        let root = std::env::temp_dir().join(format!("fovea-hash-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let f = root.join("a.bin");
        std::fs::write(&f, b"aaaa").unwrap();
        let cache = HashCache::open(&root);
        let (n, h1) = cache.hash(&f).unwrap();
        assert_eq!(n, 4);
        cache.save();
        let again = HashCache::open(&root);
        assert_eq!(again.hash(&f).unwrap().1, h1, "remembered across runs");
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::fs::write(&f, b"aaab").unwrap();
        assert_ne!(again.hash(&f).unwrap().1, h1, "same size, new content");
        assert!(again.hash(&root.join("missing")).is_none());
        let _ = std::fs::remove_dir_all(&root);
    }
}
