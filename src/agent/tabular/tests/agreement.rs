//! How often the greedy table agrees with the oracle, on states where the oracle's choice is
//! clear.

use crate::agent::explore::greedy;
use crate::agent::tabular::train::DiscreteEnv;
use crate::agent::tabular::{SceneStates, TabularQ};
use crate::dataset::StateRecord;
use crate::rng::episode_rng;

/// Whether a state has an unambiguous oracle action: the marker is at least `min_error_mm`
/// from the field-of-view centre in the retina plane (Eq. 8's distance) and its offset along
/// one axis is at least `axis_ratio` times the other (the oracle moves along the larger one).
pub(super) fn clearly_off_centre(s: &StateRecord, min_error_mm: f64, axis_ratio: f64) -> bool {
    let dx = (s.marker_mm[0] - s.fov_centre_mm[0]).abs();
    let dy = (s.marker_mm[1] - s.fov_centre_mm[1]).abs();
    s.centring_error_mm >= min_error_mm && dx.max(dy) >= axis_ratio * dx.min(dy)
}

/// Agreement of the greedy table with the oracle over visited states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(super) struct OracleAgreement {
    pub agree: usize,
    pub states: usize,
}

impl OracleAgreement {
    /// Share of states where the two agree; NaN when no state qualified.
    pub(super) fn accuracy(&self) -> f64 {
        self.agree as f64 / self.states as f64
    }
}

/// Runs `episodes` with epsilon-greedy behaviour (`behaviour_epsilon`: 0 follows the table,
/// 1 explores uniformly, which visits off-centre states) without learning, and compares the
/// table's greedy action with the oracle's on every visited state (marker visible) that
/// `judge` accepts, e.g. [`clearly_off_centre`]: near the centre, or on a diagonal, the
/// oracle's choice is nearly arbitrary.
pub(super) fn oracle_agreement(
    env: &mut SceneStates,
    q: &TabularQ,
    episodes: std::ops::Range<u32>,
    behaviour_epsilon: f64,
    judge: impl Fn(&StateRecord) -> bool,
    seed: u64,
) -> OracleAgreement {
    let mut out = OracleAgreement::default();
    for episode in episodes {
        let mut rng = episode_rng(seed, "tabular-eval", episode as u64);
        let mut s = env.reset(episode);
        loop {
            if let Some(rec) = env.current.as_ref() {
                if rec.marker_visible && judge(rec) {
                    out.states += 1;
                    out.agree += usize::from(greedy(q.q_values(s)) == rec.oracle_action as usize);
                }
            }
            let (a, _) = q.act(s, behaviour_epsilon, &mut rng);
            let step = env.step(a);
            s = step.state;
            if step.terminated || step.truncated {
                break;
            }
        }
    }
    out
}
