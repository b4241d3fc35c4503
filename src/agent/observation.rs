//! What a network reads for one frame: its pixels, and, for a network that takes the previous
//! action as an input (`NetConfig::previous_action`), one more byte after them: the index of
//! the action taken just before the frame, or `NO_PREVIOUS_ACTION` at an episode's first frame.
//! Every producer of network inputs (the learner's episodes, the transitions and evaluation
//! sets read from a dataset, the evaluated policies) builds them here, so the byte means the
//! same everywhere.

use super::net::NO_PREVIOUS_ACTION;
use crate::dataset::FrameRecord;

/// `rgb` as the input of a network that does (`with_previous`) or does not take the previous
/// action.
pub(crate) fn observation(
    mut rgb: Vec<u8>,
    previous: Option<usize>,
    with_previous: bool,
) -> Vec<u8> {
    if with_previous {
        rgb.push(previous.map_or(NO_PREVIOUS_ACTION, |a| a as u8));
    }
    rgb
}

/// The action taken just before row `i` of recorded `rows` (in episode and step order): row
/// `i - 1`'s action when it is the previous step of the same episode, else none.
pub(crate) fn previous_action(rows: &[FrameRecord], i: usize) -> Option<usize> {
    let (b, this) = (&rows[i.checked_sub(1)?].state, &rows.get(i)?.state);
    preceding((b.episode, b.step, b.action), (this.episode, this.step))
}

/// The action of row `(episode, step, action)` if it is the step just before `(episode, step)`.
fn preceding(before: (u32, u32, Option<u8>), this: (u32, u32)) -> Option<usize> {
    let (episode, step, action) = before;
    (episode == this.0 && step + 1 == this.1)
        .then_some(action)
        .flatten()
        .map(usize::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_byte_follows_the_pixels_only_when_the_network_takes_it() {
        assert_eq!(observation(vec![1, 2, 3], Some(2), true), [1, 2, 3, 2]);
        assert_eq!(
            observation(vec![1, 2, 3], None, true),
            [1, 2, 3, NO_PREVIOUS_ACTION]
        );
        assert_eq!(observation(vec![1, 2, 3], Some(2), false), [1, 2, 3]);
    }

    #[test]
    fn the_previous_action_is_the_previous_steps_of_the_same_episode() {
        assert_eq!(preceding((3, 4, Some(1)), (3, 5)), Some(1));
        // Another episode, a gap, or a row without an action give none.
        assert_eq!(preceding((2, 4, Some(1)), (3, 5)), None);
        assert_eq!(preceding((3, 3, Some(1)), (3, 5)), None);
        assert_eq!(preceding((3, 4, None), (3, 5)), None);
    }
}
