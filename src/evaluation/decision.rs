//! What a policy is shown and what it answers: the two types every policy shares, fovea's own
//! (`evaluation::policy`) and one decided outside fovea (`evaluation::external`), so that
//! neither of those modules imports the other's.

use super::margins;
use crate::dataset::{PixelLabels, StateRecord};

/// What one frame shows: its pixels (for the policies that see) and its exact state and labels
/// (for the oracle and the tabular agent, and for measuring).
#[derive(Debug, Clone, Copy)]
pub(crate) struct View<'a> {
    /// RGB, `resolution` x `resolution` x 3 bytes, top row first.
    pub rgb: &'a [u8],
    pub resolution: u32,
    pub state: &'a StateRecord,
    pub pixels: &'a PixelLabels,
    /// The action taken just before this frame in its episode (none at the first frame): what a
    /// network with the previous action as an input reads beside the pixels.
    pub previous_action: Option<usize>,
}

/// A policy's choice on one frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Decision {
    pub action: usize,
    /// One per action, summing to 1.
    pub scores: Vec<f32>,
    /// One per action: what AUC ranks frames by (`evaluation::margins` of the Q-values, or of
    /// the scores for the policies without Q-values).
    pub margins: Vec<f32>,
    /// The raw Q-values, for the policies that have them.
    pub q_values: Option<Vec<f32>>,
}

impl Decision {
    /// The decision of a policy that has scores (summing to 1) but no Q-values: its margins are
    /// those of the scores.
    pub(crate) fn from_scores(action: usize, scores: Vec<f32>) -> Decision {
        let s64: Vec<f64> = scores.iter().map(|&x| x as f64).collect();
        Decision {
            action,
            margins: margins(&s64),
            scores,
            q_values: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::{one_hot, uniform};

    #[test]
    fn policies_without_q_values_rank_by_their_scores() {
        let d = Decision::from_scores(2, one_hot(2, 4));
        assert_eq!(d.margins, [-1.0, -1.0, 1.0, -1.0]);
        assert_eq!(d.q_values, None);
        assert_eq!(Decision::from_scores(0, uniform(3)).margins, [0.0; 3]);
    }
}
