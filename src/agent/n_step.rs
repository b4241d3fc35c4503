//! n-step returns (Sutton 1988; one of Rainbow's parts, Hessel et al. 2018): the transitions of
//! an episode, already shaped, turned into transitions whose reward sums the next `n` rewards,
//! discounted, and whose next state is the one `n` steps on, so that the TD target
//! `R + gamma^k max_a Q(s_{t+k}, a)` (`k` = [`Transition::steps`]) carries a reward `n` steps back
//! in one update instead of `n`.
//!
//! Where the episode ends within `n` steps, fewer are summed: a loss of the marker
//! (`terminated`) ends the return (no bootstrap); the end of the recorded transitions, or a
//! break in their chain (the next transition does not start from this one's next frame: another
//! episode), bootstraps from the last frame reached, as a truncated episode does in Eq. 12.
//! With `n = 1` every transition comes back unchanged.

use super::replay::Transition;
use std::sync::Arc;

/// Whether `b` continues from `a`: it starts from the frame `a` ended at (the same shared
/// frame, as the replay buffer's producers build them).
fn chained(a: &Transition, b: &Transition) -> bool {
    Arc::ptr_eq(&a.next_state, &b.state)
}

/// The n-step transitions of `ts` (one per input, in order; see the module doc). `ts` are
/// one-step transitions (`steps == 1`) in the order they were played or recorded.
pub(crate) fn n_step_returns(ts: &[Transition], n: u32, gamma: f64) -> Vec<Transition> {
    let n = n.max(1) as usize;
    (0..ts.len())
        .map(|i| {
            let mut out = ts[i].clone();
            let mut discount = 1.0;
            let mut j = i;
            out.reward = 0.0;
            loop {
                out.reward += discount * ts[j].reward;
                discount *= gamma;
                let stop = ts[j].terminated
                    || j + 1 - i == n
                    || j + 1 == ts.len()
                    || !chained(&ts[j], &ts[j + 1]);
                if stop {
                    break;
                }
                j += 1;
            }
            out.next_state = ts[j].next_state.clone();
            out.terminated = ts[j].terminated;
            out.steps = (j + 1 - i) as u32;
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::replay::Frame;

    /// An episode of `len` one-step transitions over shared frames, rewards -1, -2, ...; the
    /// last terminates when `lost`.
    fn episode(len: usize, lost: bool) -> Vec<Transition> {
        let frames: Vec<Frame> = (0..=len).map(|k| Arc::from(vec![k as u8; 3])).collect();
        (0..len)
            .map(|k| Transition {
                state: frames[k].clone(),
                action: k % 4,
                reward: -(k as f64 + 1.0),
                next_state: frames[k + 1].clone(),
                terminated: lost && k + 1 == len,
                steps: 1,
            })
            .collect()
    }

    #[test]
    fn one_step_leaves_every_transition_as_it_was() {
        let ts = episode(4, true);
        assert_eq!(n_step_returns(&ts, 1, 0.9), ts);
    }

    #[test]
    fn rewards_are_summed_discounted_and_the_target_frame_moves_on() {
        let ts = episode(5, false);
        let out = n_step_returns(&ts, 3, 0.5);
        assert_eq!(out.len(), 5);
        // -1 + 0.5 * -2 + 0.25 * -3, bootstrapping from frame 3.
        assert_eq!(out[0].reward, -2.75);
        assert_eq!((out[0].steps, out[0].next_state[0]), (3, 3));
        assert_eq!((out[0].action, out[0].state[0]), (0, 0));
        // Near the end of the recorded episode fewer steps remain, still bootstrapped.
        assert_eq!(
            (out[3].reward, out[3].steps, out[3].next_state[0]),
            (-6.5, 2, 5)
        );
        assert_eq!((out[4].reward, out[4].steps), (-5.0, 1));
        assert!(out.iter().all(|t| !t.terminated));
    }

    #[test]
    fn a_lost_marker_ends_the_return_and_episodes_do_not_mix() {
        let mut ts = episode(3, true);
        ts.extend(episode(3, false));
        let out = n_step_returns(&ts, 4, 0.5);
        // From step 1 of the first episode: -2 + 0.5 * -3, terminated, no more.
        assert_eq!(
            (out[1].reward, out[1].steps, out[1].terminated),
            (-3.5, 2, true)
        );
        // Step 2 of the first episode does not reach into the second (terminated anyway), and
        // the second's first transition sums its own three.
        assert_eq!((out[2].reward, out[2].steps), (-3.0, 1));
        assert_eq!((out[3].reward, out[3].steps), (-1.0 - 1.0 - 0.75, 3));
        assert!(!out[3].terminated);
        // A break in the chain without a loss (a truncated episode) stops the sum too.
        let mut a = episode(2, false);
        a.extend(episode(2, false));
        let out = n_step_returns(&a, 3, 0.5);
        assert_eq!((out[0].steps, out[1].steps, out[1].reward), (2, 1, -2.0));
    }
}
