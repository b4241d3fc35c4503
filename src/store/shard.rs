//! The shard of a sharded run: `fovea run FILE --shard K/N` makes the K-th of N
//! equal, consecutive slices of the episodes of every simulate and render stage, in
//! `<stage>/shard=K/` (a Hive-style partition); `fovea merge FILE` checks that all N shards are
//! there and agree, and records the merged stages in the lock file, after which the rest of the
//! pipeline runs as usual and readers see the shards as one dataset (`store::split_files`:
//! exactly the shards the merged manifest lists). Episode `e` is the same in every layout (its
//! randomness comes from the seed and `e`, its split from the full episode count), so the union
//! of the shards is the unsharded run.

use super::ShardInfo;

/// The `index`-th (from 0) of `count` slices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

/// A `--shard` argument that is not `K/N` with `0 <= K < N`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--shard {0}: expected K/N with 0 <= K < N, such as 0/4 (shards count from 0)")]
pub struct ShardSyntax(pub String);

impl std::str::FromStr for Shard {
    type Err = ShardSyntax;
    fn from_str(s: &str) -> Result<Shard, ShardSyntax> {
        let bad = || ShardSyntax(s.to_string());
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let index: u32 = k.trim().parse().map_err(|_| bad())?;
        let count: u32 = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// This shard's episodes of `episodes`: `[E*K/N, E*(K+1)/N)`. The slices are consecutive,
    /// disjoint, cover `0..E` and differ in length by at most one.
    pub(crate) fn episodes(&self, episodes: u32) -> std::ops::Range<u32> {
        let at = |k: u32| (episodes as u64 * k as u64 / self.count as u64) as u32;
        at(self.index)..at(self.index + 1)
    }

    /// The partition folder, `shard=K`.
    pub(crate) fn dir_name(&self) -> String {
        format!("shard={}", self.index)
    }

    /// The record of this shard in a manifest.
    pub(crate) fn info(&self, episodes: u32) -> ShardInfo {
        let r = self.episodes(episodes);
        ShardInfo {
            index: self.index,
            count: self.count,
            episodes: [r.start, r.end],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slices_cover_the_episodes_once() {
        for episodes in [0u32, 1, 5, 7, 40, 41] {
            for count in 1..=6u32 {
                let mut next = 0;
                for index in 0..count {
                    let r = Shard { index, count }.episodes(episodes);
                    assert_eq!(r.start, next);
                    assert!(r.len() as u32 <= episodes.div_ceil(count));
                    next = r.end;
                }
                assert_eq!(next, episodes);
            }
        }
    }

    #[test]
    fn parses_k_of_n() {
        assert_eq!("1/3".parse(), Ok(Shard { index: 1, count: 3 }));
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
