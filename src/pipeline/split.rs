//! Assigning whole episodes to train/val/test: a pure function of the episode count and the split
//! fractions, so every stage (and every later session) agrees on which episodes are held out.
//! Episodes `0..n_train` are train, the next `n_val` are val, the rest test; the counts come
//! from the largest-remainder rule, so they sum to the episode count exactly.

use super::config::Splits;
use crate::dataset::Split;

/// Episodes per split, `[train, val, test]`.
pub(crate) fn split_counts(episodes: u32, splits: &Splits) -> [u32; 3] {
    let f = [splits.train, splits.val, splits.test];
    let total: f64 = f.iter().sum();
    let exact: Vec<f64> = f.iter().map(|x| x / total * episodes as f64).collect();
    let mut counts: Vec<u32> = exact.iter().map(|x| x.floor() as u32).collect();
    let mut left = episodes - counts.iter().sum::<u32>();
    // Hand out the remaining episodes by largest remainder, ties to the earlier split.
    let mut order: Vec<usize> = (0..3).collect();
    order.sort_by(|&a, &b| {
        let ra = exact[a] - exact[a].floor();
        let rb = exact[b] - exact[b].floor();
        rb.partial_cmp(&ra)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(&b))
    });
    for i in order {
        if left == 0 {
            break;
        }
        counts[i] += 1;
        left -= 1;
    }
    [counts[0], counts[1], counts[2]]
}

/// The split of one episode.
pub(crate) fn split_of(episode: u32, counts: [u32; 3]) -> Split {
    if episode < counts[0] {
        Split::Train
    } else if episode < counts[0] + counts[1] {
        Split::Val
    } else {
        Split::Test
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_sum_to_the_episodes() {
        let s = Splits {
            train: 0.7,
            val: 0.15,
            test: 0.15,
        };
        for n in 1..200 {
            assert_eq!(split_counts(n, &s).iter().sum::<u32>(), n);
        }
        assert_eq!(split_counts(40, &s), [28, 6, 6]);
        assert_eq!(split_counts(10, &s), [7, 2, 1]);
    }

    #[test]
    fn episodes_are_assigned_in_order() {
        let c = [3, 1, 2];
        let got: Vec<Split> = (0..6).map(|e| split_of(e, c)).collect();
        use Split::*;
        assert_eq!(got, vec![Train, Train, Train, Val, Test, Test]);
    }
}
