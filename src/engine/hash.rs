//! Content hashes of output files, cheap on re-runs.
//!
//! A file's BLAKE3 is remembered with its size, modification time, inode and status-change time
//! (ctime) in `<root>/.fovea-cache/hashes-<pipeline>.json` (local to the machine, never
//! committed), as git and DVC do. A file whose four match the remembered ones is taken to have
//! the remembered hash; any other file is read and hashed again. So an unchanged multi-gigabyte
//! dataset costs a `stat` per file. An edit is caught even when it keeps the size and restores
//! the mtime (`touch -d`, `cp -p`, a tool that preserves times): writing a file, or setting its
//! times, moves its ctime, which no unprivileged program can set back, and replacing it gives a
//! new inode. What it cannot catch: an edit within the file system's timestamp granularity of
//! the moment the hash was taken (a few milliseconds on Linux), a clock set back, or a file
//! system that reports no ctime or inode. `fovea run --force` re-hashes by re-making.
//!
//! One file per pipeline (the `<pipeline>` of `datasets/<pipeline>/...` or
//! `reports/<pipeline>/...`; `hashes.json` for anything else), read when a file of that
//! pipeline is first hashed: two pipelines sharing one `--out` run at once without overwriting
//! each other's entries. Saving re-reads the file and adds only what this run learnt, so two
//! shards of one pipeline writing it one after the other keep both sets too.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::UNIX_EPOCH;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Seen {
    bytes: u64,
    mtime_ns: u128,
    /// Inode and ctime, ns (0 in caches written before they were recorded: such an entry never
    /// matches a real file, so it is re-hashed once).
    #[serde(default)]
    inode: u64,
    #[serde(default)]
    ctime_ns: i128,
    blake3: String,
}

/// What a file's remembered hash is valid for: size (bytes), mtime (ns), inode, ctime (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stat {
    bytes: u64,
    mtime_ns: u128,
    inode: u64,
    ctime_ns: i128,
}

impl Seen {
    fn stat(&self) -> Stat {
        Stat {
            bytes: self.bytes,
            mtime_ns: self.mtime_ns,
            inode: self.inode,
            ctime_ns: self.ctime_ns,
        }
    }
}

/// Remembered hashes keyed by path relative to the root.
type Entries = BTreeMap<String, Seen>;

/// The remembered hashes of one output root, safe to share between stage threads.
pub(crate) struct HashCache {
    root: PathBuf,
    /// Per pipeline (None: files of no pipeline): what its cache file held when first needed.
    seen: Mutex<BTreeMap<Option<String>, Entries>>,
    /// What this run hashed or was told, per pipeline: written back by [`HashCache::save`].
    learnt: Mutex<BTreeMap<Option<String>, Entries>>,
}

/// The pipeline whose cache file holds `rel` (a path relative to the root).
fn group_of(rel: &str) -> Option<String> {
    let mut parts = Path::new(rel).components();
    match (parts.next(), parts.next()) {
        (Some(top), Some(name))
            if top.as_os_str() == "datasets" || top.as_os_str() == "reports" =>
        {
            Some(name.as_os_str().to_string_lossy().into_owned())
        }
        _ => None,
    }
}

/// The entries of one cache file (none if it is missing or does not read).
fn read_entries(path: &Path) -> Entries {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

/// A file's [`Stat`], or None if it is not a file there.
fn stat(path: &Path) -> Option<Stat> {
    let m = std::fs::metadata(path).ok()?;
    let mtime_ns = m
        .modified()
        .ok()?
        .duration_since(UNIX_EPOCH)
        .ok()?
        .as_nanos();
    #[cfg(unix)]
    let (inode, ctime_ns) = {
        use std::os::unix::fs::MetadataExt;
        (
            m.ino(),
            m.ctime() as i128 * 1_000_000_000 + m.ctime_nsec() as i128,
        )
    };
    #[cfg(not(unix))]
    let (inode, ctime_ns) = (0, 0);
    m.is_file().then_some(Stat {
        bytes: m.len(),
        mtime_ns,
        inode,
        ctime_ns,
    })
}

impl HashCache {
    /// The cache of `root` (each pipeline's file is read when first needed).
    pub(crate) fn open(root: &Path) -> HashCache {
        HashCache {
            root: root.to_path_buf(),
            seen: Mutex::new(BTreeMap::new()),
            learnt: Mutex::new(BTreeMap::new()),
        }
    }

    fn rel(&self, path: &Path) -> String {
        path.strip_prefix(&self.root)
            .unwrap_or(path)
            .to_string_lossy()
            .into_owned()
    }

    fn file_of(&self, group: &Option<String>) -> PathBuf {
        crate::store::Outputs::hash_cache(&self.root, group.as_deref())
    }

    /// The remembered hash of `key` if its stat is still `now`.
    fn remembered(&self, key: &str, now: Stat) -> Option<String> {
        let group = group_of(key);
        let mut seen = self.seen.lock().ok()?;
        let entries = seen
            .entry(group.clone())
            .or_insert_with(|| read_entries(&self.file_of(&group)));
        let s = entries.get(key)?;
        (s.stat() == now).then(|| s.blake3.clone())
    }

    /// The file's size and BLAKE3, or None if it is missing or unreadable.
    pub(crate) fn hash(&self, path: &Path) -> Option<(u64, String)> {
        let now = stat(path)?;
        let key = self.rel(path);
        if let Some(blake3) = self.remembered(&key, now) {
            return Some((now.bytes, blake3));
        }
        let blake3 = crate::store::hash_file(path).ok()?;
        self.remember_stat(key, now, &blake3);
        Some((now.bytes, blake3))
    }

    /// Records a hash computed elsewhere (a stage's manifest) for the file as it is now.
    pub(crate) fn remember(&self, path: &Path, blake3: &str) {
        if let Some(now) = stat(path) {
            self.remember_stat(self.rel(path), now, blake3);
        }
    }

    fn remember_stat(&self, key: String, now: Stat, blake3: &str) {
        let seen = Seen {
            bytes: now.bytes,
            mtime_ns: now.mtime_ns,
            inode: now.inode,
            ctime_ns: now.ctime_ns,
            blake3: blake3.to_string(),
        };
        let group = group_of(&key);
        if let Ok(mut all) = self.seen.lock() {
            if let Some(entries) = all.get_mut(&group) {
                entries.insert(key.clone(), seen.clone());
            }
        }
        if let Ok(mut learnt) = self.learnt.lock() {
            learnt.entry(group).or_default().insert(key, seen);
        }
    }

    /// Writes back what this run learnt, each pipeline's into its own file, over what that
    /// file holds now (atomically; a failure only costs a re-hash next time, so it is not an
    /// error).
    pub(crate) fn save(&self) {
        let Ok(learnt) = self.learnt.lock() else {
            return;
        };
        for (group, entries) in learnt.iter() {
            let path = self.file_of(group);
            let mut on_disk = read_entries(&path);
            on_disk.extend(entries.iter().map(|(k, v)| (k.clone(), v.clone())));
            if let Ok(text) = serde_json::to_string(&on_disk) {
                let _ = crate::dataset::atomic::write_file(&path, text.as_bytes());
            }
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

    #[test]
    fn two_pipelines_sharing_one_root_keep_each_others_entries() {
        let root = std::env::temp_dir().join(format!("fovea-hash-two-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        for p in ["a", "b"] {
            std::fs::create_dir_all(root.join(format!("datasets/{p}/s"))).unwrap();
            std::fs::write(root.join(format!("datasets/{p}/s/f.bin")), p).unwrap();
        }
        let (fa, fb) = (
            root.join("datasets/a/s/f.bin"),
            root.join("datasets/b/s/f.bin"),
        );
        // Two runs at once, one per pipeline: both open, both hash, both save.
        let (run_a, run_b) = (HashCache::open(&root), HashCache::open(&root));
        let ha = run_a.hash(&fa).unwrap().1;
        let hb = run_b.hash(&fb).unwrap().1;
        run_a.save();
        run_b.save();
        let next = HashCache::open(&root);
        let key = |f: &Path| next.rel(f);
        assert_eq!(next.remembered(&key(&fa), stat(&fa).unwrap()), Some(ha));
        assert_eq!(next.remembered(&key(&fb), stat(&fb).unwrap()), Some(hb));
        assert!(root.join(".fovea-cache/hashes-a.json").is_file());
        assert!(root.join(".fovea-cache/hashes-b.json").is_file());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_same_size_edit_with_its_mtime_restored_is_caught() {
        let root = std::env::temp_dir().join(format!("fovea-hash-mtime-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let f = root.join("a.bin");
        std::fs::write(&f, b"aaaa").unwrap();
        let mtime = std::fs::metadata(&f).unwrap().modified().unwrap();
        let cache = HashCache::open(&root);
        let (_, h1) = cache.hash(&f).unwrap();
        // Past the file system's timestamp granularity (coarse clock ticks, a few ms).
        std::thread::sleep(std::time::Duration::from_millis(50));
        std::fs::write(&f, b"aaab").unwrap();
        std::fs::File::options()
            .write(true)
            .open(&f)
            .unwrap()
            .set_modified(mtime)
            .unwrap();
        assert_eq!(std::fs::metadata(&f).unwrap().modified().unwrap(), mtime);
        assert_ne!(
            cache.hash(&f).unwrap().1,
            h1,
            "edited in place, mtime restored"
        );
        let (_, h2) = cache.hash(&f).unwrap();

        // Replaced by another file of the same size and mtime (a new inode).
        std::thread::sleep(std::time::Duration::from_millis(50));
        let g = root.join("b.bin");
        std::fs::write(&g, b"aaac").unwrap();
        std::fs::File::options()
            .write(true)
            .open(&g)
            .unwrap()
            .set_modified(mtime)
            .unwrap();
        std::fs::rename(&g, &f).unwrap();
        assert_ne!(
            cache.hash(&f).unwrap().1,
            h2,
            "replaced, same size and mtime"
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
