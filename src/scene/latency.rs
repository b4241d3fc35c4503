//! Control latency: the queue of commanded moves that have not taken effect yet.
//!
//! A real microscope loop sees a frame only after the camera's exposure and readout, decides
//! after the image processing, and moves only after the robot's actuation: 50-200 ms from the
//! light that made a frame to the move it prompted, 1-2 control steps at 10 Hz. The queue lives
//! in `episode::Simulation`, the one place every caller steps the scene through (the simulate
//! stage's recorder, the online `Environment` of training, evaluation and the Python package),
//! so all of them see the same latency. What is recorded does not change meaning: a row's action
//! is the move the policy commanded at that frame, its reward and labels follow the scene as it
//! then is, and the oracle's label stays the best move for the frame shown (it ignores the
//! moves still pending, as a policy that ignores latency would).

use std::collections::VecDeque;

/// Commands delayed by a fixed number of control steps.
#[derive(Debug, Clone)]
pub(crate) struct LatencyQueue<T> {
    delay_steps: usize,
    pending: VecDeque<T>,
}

impl<T> LatencyQueue<T> {
    /// A queue that delays every command by `delay_steps` control steps (0: none), empty: an
    /// episode starts with nothing commanded.
    pub(crate) fn new(delay_steps: u32) -> Self {
        let delay_steps = delay_steps as usize;
        LatencyQueue {
            delay_steps,
            pending: VecDeque::with_capacity(delay_steps + 1),
        }
    }

    /// Queues the command of this step and returns the one that takes effect now: the command
    /// pushed `delay_steps` steps ago, or `None` while the queue is still filling.
    pub(crate) fn push(&mut self, command: T) -> Option<T> {
        self.pending.push_back(command);
        if self.pending.len() > self.delay_steps {
            self.pending.pop_front()
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_latency_a_command_takes_effect_at_once() {
        let mut q = LatencyQueue::new(0);
        for a in 0..5 {
            assert_eq!(q.push(a), Some(a));
        }
    }

    #[test]
    fn a_command_takes_effect_after_its_delay_in_order() {
        let mut q = LatencyQueue::new(2);
        let out: Vec<Option<u32>> = (10..16).map(|a| q.push(a)).collect();
        assert_eq!(out, [None, None, Some(10), Some(11), Some(12), Some(13)]);
        // It never holds more than the delay's worth.
        assert_eq!(q.pending.len(), 2);
    }
}
