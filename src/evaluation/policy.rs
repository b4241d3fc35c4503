//! The policies an evaluation runs, behind one interface: given what a frame shows, pick an
//! action and say how strongly each action was preferred: scores summing to 1 (a softmax, for
//! readers who want probabilities) and the margins every AUC ranks by (`evaluation::margins`,
//! which a change of reward units cannot reorder).
//!
//! What each policy looks at and what its scores and margins are:
//! - `dqn`: the frame's pixels (and the previous action, for a network that takes it); greedy
//!   on the Q-network's Q-values; scores are their softmax,
//!   margins the Q-values' margins. (Any network loaded as a `QNet` and acted on greedily, e.g.
//!   one trained on the labels, fits here unchanged: margins of its outputs.)
//! - `tabular`: the marker's exact image offset from the labels, binned as in training
//!   (`agent::tabular`); greedy on its Q-table row; softmax scores, the row's margins.
//! - `visual_servo`: the frame's pixels (`evaluation::marker`, `evaluation::servo`); scores are one-hot on its action.
//!   When no marker is detected it repeats its previous action (keeps moving where the marker
//!   was last seen; `fov_plus_x` before any).
//! - `random`: nothing; uniformly random actions from a seeded stream; uniform scores.
//! - `oracle`: the state's oracle label (`scene::oracle`); one-hot scores.
//! - `external`: a policy decided outside fovea (the Python package's callables,
//!   `evaluation::external`); its scores are its own, or one-hot on its action.
//!
//! For the last three the margins are those of the scores (1 for the chosen action and -1 for
//! the others; 0 everywhere for uniform scores), which rank frames as the scores do.

use super::decision::{Decision, View};
use super::external::ExternalPolicy;
use super::marker::locate_marker;
use super::servo::{Calibration, ServoLaw};
use super::{margins, one_hot, softmax, uniform};
use crate::agent::explore::greedy;
use crate::agent::observation::observation;
use crate::agent::tabular::{StateBins, TabularQ};
use crate::agent::QNet;
use crate::pipeline::config::PolicyKind;
use crate::rng::FoveaRng;
use crate::scene::ActionSet;
use rand::RngExt;

/// A named, loaded policy: what an evaluation plays.
pub(crate) struct Policy {
    /// The name `metrics.json` and `predictions.parquet` give it.
    pub name: String,
    pub agent: Agent,
}

/// A loaded, ready policy.
pub(crate) enum Agent {
    Dqn(QNet),
    /// The supervised baseline's network (same shape as the DQN's), greedy on its outputs.
    Supervised(QNet),
    Tabular(TabularQ, StateBins),
    /// The servo's law, and the calibration it was built from (None: the nominal law).
    VisualServo(ServoLaw, Option<Calibration>),
    Random,
    Oracle,
    External(std::sync::Arc<dyn ExternalPolicy>),
}

impl Agent {
    /// The policy's kind as `metrics.json` names it: a pipeline's policy kind, or `external`.
    pub(crate) fn kind_name(&self) -> &'static str {
        match self {
            Agent::Dqn(_) => PolicyKind::Dqn.name(),
            Agent::Supervised(_) => PolicyKind::Supervised.name(),
            Agent::Tabular(..) => PolicyKind::Tabular.name(),
            Agent::VisualServo(..) => PolicyKind::VisualServo.name(),
            Agent::Random => PolicyKind::Random.name(),
            Agent::Oracle => PolicyKind::Oracle.name(),
            Agent::External(_) => "external",
        }
    }

    /// Whether the policy learned from data (the paired comparisons take each learned policy
    /// against each baseline); an external policy counts as learned.
    pub(crate) fn is_learned(&self) -> bool {
        match self {
            Agent::Dqn(_) => PolicyKind::Dqn.is_learned(),
            Agent::Supervised(_) => PolicyKind::Supervised.is_learned(),
            Agent::Tabular(..) => PolicyKind::Tabular.is_learned(),
            Agent::VisualServo(..) => PolicyKind::VisualServo.is_learned(),
            Agent::Random => PolicyKind::Random.is_learned(),
            Agent::Oracle => PolicyKind::Oracle.is_learned(),
            Agent::External(_) => true,
        }
    }
}

/// The frames of `views` as `net` reads them (`agent::observation`): the pixels as they are, or
/// copies with the previous action's byte for a network that takes it.
fn net_inputs<'a>(net: &QNet, views: &'a [View]) -> Vec<std::borrow::Cow<'a, [u8]>> {
    let with = net.config().previous_action;
    views
        .iter()
        .map(|v| {
            if with {
                std::borrow::Cow::Owned(observation(v.rgb.to_vec(), v.previous_action, true))
            } else {
                std::borrow::Cow::Borrowed(v.rgb)
            }
        })
        .collect()
}

/// What a policy carries from frame to frame within an episode.
pub(crate) struct Memory {
    /// The random policy's stream.
    pub rng: FoveaRng,
    /// The visual servo's previous action.
    pub last_action: usize,
}

impl Memory {
    pub(crate) fn new(rng: FoveaRng) -> Self {
        Memory {
            rng,
            last_action: 0,
        }
    }
}

/// The decision of a Q-value policy.
fn from_q(q: Vec<f32>) -> Decision {
    let action = greedy(&q);
    let q64: Vec<f64> = q.iter().map(|&x| x as f64).collect();
    Decision {
        action,
        scores: softmax(&q64),
        margins: margins(&q64),
        q_values: Some(q),
    }
}

impl Agent {
    /// Decides on one frame. Only the DQN (a frame of the wrong size) and an external policy
    /// (its own error, or an answer that is not a decision) can fail.
    pub(crate) fn decide(
        &self,
        actions: &ActionSet,
        view: &View,
        memory: &mut Memory,
    ) -> crate::agent::Result<Decision> {
        let n = actions.len();
        Ok(match self {
            Agent::Dqn(net) | Agent::Supervised(net) => {
                let input = net_inputs(net, std::slice::from_ref(view));
                from_q(net.q_values(&[&input[0]])?.remove(0))
            }
            Agent::Tabular(q, bins) => {
                let s = bins.state(view.pixels, view.state.marker_visible, view.resolution);
                from_q(q.q_values(s).iter().map(|&x| x as f32).collect())
            }
            Agent::VisualServo(law, _) => {
                let action = match locate_marker(view.rgb, view.resolution).map(|f| f.centre()) {
                    Some([u, v]) => {
                        let c = view.resolution as f64 / 2.0;
                        law.action(actions, [u - c, v - c])
                    }
                    None => memory.last_action,
                };
                memory.last_action = action;
                Decision::from_scores(action, one_hot(action, n))
            }
            Agent::Random => {
                Decision::from_scores(memory.rng.random_range(0..n as u64) as usize, uniform(n))
            }
            Agent::Oracle => {
                let action = view.state.oracle_action as usize;
                Decision::from_scores(action, one_hot(action, n))
            }
            Agent::External(p) => super::external::decide(p.as_ref(), actions, &[*view])?.remove(0),
        })
    }

    /// Decisions on many frames of one episode in order: the DQN and an external policy
    /// evaluate them in batches, the others one by one (so the servo's memory follows the
    /// episode).
    pub(crate) fn decide_all(
        &self,
        actions: &ActionSet,
        views: &[View],
        memory: &mut Memory,
    ) -> crate::agent::Result<Vec<Decision>> {
        match self {
            Agent::Dqn(net) | Agent::Supervised(net) => {
                let mut out = Vec::with_capacity(views.len());
                for chunk in views.chunks(64) {
                    let inputs = net_inputs(net, chunk);
                    let frames: Vec<&[u8]> = inputs.iter().map(|f| &f[..]).collect();
                    out.extend(net.q_values(&frames)?.into_iter().map(from_q));
                }
                Ok(out)
            }
            Agent::External(p) => {
                let mut out = Vec::with_capacity(views.len());
                for chunk in views.chunks(64) {
                    out.extend(super::external::decide(p.as_ref(), actions, chunk)?);
                }
                Ok(out)
            }
            _ => views
                .iter()
                .map(|v| self.decide(actions, v, memory))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::classification::classify;

    /// The macro AUC of greedy decisions on `q` rows against `labels`, ranked as the evaluate
    /// stage ranks them.
    fn auc_of(q: &[[f32; 4]], labels: &[usize]) -> Option<f64> {
        let d: Vec<Decision> = q.iter().map(|r| from_q(r.to_vec())).collect();
        let actions: Vec<usize> = d.iter().map(|d| d.action).collect();
        let margins: Vec<Vec<f32>> = d.iter().map(|d| d.margins.clone()).collect();
        classify(labels, &actions, &margins, 4).unwrap().auc_macro
    }

    #[test]
    fn auc_does_not_change_with_the_units_of_q() {
        // Greedy is right on every frame and each frame's margins rank its label first, so AUC
        // is 1 in any units. A softmax is not: action 0 scores 0.27 on frame 0 (its label, a
        // small lead over three rivals) and 0.49 on frame 1 (not its label, one close rival and
        // two far behind), so frame 1 outranks frame 0; at 10x the order flips (0.48 vs 0.38).
        let q = [
            [0.1, 0.0, 0.0, 0.0],
            [0.0, 0.05, -10.0, -10.0],
            [-1.0, -1.0, 0.5, -1.0],
            [-1.0, -1.0, -1.0, 0.5],
        ];
        let labels = [0, 1, 2, 3];
        let base = auc_of(&q, &labels).unwrap();
        let scaled: Vec<[f32; 4]> = q.iter().map(|r| r.map(|x| 10.0 * x)).collect();
        let shifted: Vec<[f32; 4]> = q.iter().map(|r| r.map(|x| x - 3.0)).collect();
        let shrunk: Vec<[f32; 4]> = q.iter().map(|r| r.map(|x| 0.1 * x + 100.0)).collect();
        assert_eq!(base, 1.0);
        assert_eq!(auc_of(&scaled, &labels), Some(base));
        assert_eq!(auc_of(&shifted, &labels), Some(base));
        assert_eq!(auc_of(&shrunk, &labels), Some(base));
    }
}
