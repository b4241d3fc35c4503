//! The policies an evaluation runs, behind one interface: given what a frame shows, pick an
//! action and say how strongly each action was preferred (scores summing to 1).
//!
//! What each policy looks at and what its scores are:
//! - `dqn`: the frame's pixels; greedy on the Q-network's Q-values; scores are their softmax.
//! - `tabular`: the marker's exact image offset from the labels, binned as in training
//!   (`agent::tabular`); greedy on its Q-table row; scores are the row's softmax.
//! - `visual_servo`: the frame's pixels (`evaluation::servo`); scores are one-hot on its action.
//!   When no marker is detected it repeats its previous action (keeps moving where the marker
//!   was last seen; `fov_plus_x` before any).
//! - `random`: nothing; uniformly random actions from a seeded stream; uniform scores.
//! - `oracle`: the state's oracle label (`scene::oracle`); one-hot scores.
//! - `external`: a policy decided outside fovea (the Python package's callables,
//!   `evaluation::external`); its scores are its own, or one-hot on its action.

use super::external::ExternalPolicy;
use super::servo::{detect_marker, ServoLaw};
use super::{one_hot, softmax, uniform};
use crate::agent::explore::greedy;
use crate::agent::tabular::{StateBins, TabularQ};
use crate::agent::QNet;
use crate::dataset::{PixelLabels, StateRecord};
use crate::pipeline::config::PolicyKind;
use crate::rng::FoveaRng;
use crate::scene::ActionSet;
use rand::RngExt;

/// A loaded, ready policy.
pub(crate) enum Agent {
    Dqn(QNet),
    Tabular(TabularQ, StateBins),
    VisualServo(ServoLaw),
    Random,
    Oracle,
    External(std::sync::Arc<dyn ExternalPolicy>),
}

impl Agent {
    /// The policy's kind as `metrics.json` names it: a pipeline's policy kind, or `external`.
    pub(crate) fn kind_name(&self) -> &'static str {
        match self {
            Agent::Dqn(_) => PolicyKind::Dqn.name(),
            Agent::Tabular(..) => PolicyKind::Tabular.name(),
            Agent::VisualServo(_) => PolicyKind::VisualServo.name(),
            Agent::Random => PolicyKind::Random.name(),
            Agent::Oracle => PolicyKind::Oracle.name(),
            Agent::External(_) => "external",
        }
    }
}

/// What one frame shows: its pixels (for the policies that see) and its exact state and labels
/// (for the oracle and the tabular agent, and for measuring).
#[derive(Debug, Clone, Copy)]
pub(crate) struct View<'a> {
    /// RGB, `resolution` x `resolution` x 3 bytes, top row first.
    pub rgb: &'a [u8],
    pub resolution: u32,
    pub state: &'a StateRecord,
    pub pixels: &'a PixelLabels,
}

/// A policy's choice on one frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Decision {
    pub action: usize,
    /// One per action, summing to 1.
    pub scores: Vec<f32>,
    /// The raw Q-values, for the policies that have them.
    pub q_values: Option<Vec<f32>>,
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
    let scores = softmax(&q.iter().map(|&x| x as f64).collect::<Vec<_>>());
    Decision {
        action,
        scores,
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
            Agent::Dqn(net) => from_q(net.q_values(&[view.rgb])?.remove(0)),
            Agent::Tabular(q, bins) => {
                let s = bins.state(view.pixels, view.state.marker_visible, view.resolution);
                from_q(q.q_values(s).iter().map(|&x| x as f32).collect())
            }
            Agent::VisualServo(law) => {
                let action = match detect_marker(view.rgb, view.resolution) {
                    Some([u, v]) => {
                        let c = view.resolution as f64 / 2.0;
                        law.action(actions, [u - c, v - c])
                    }
                    None => memory.last_action,
                };
                memory.last_action = action;
                Decision {
                    action,
                    scores: one_hot(action, n),
                    q_values: None,
                }
            }
            Agent::Random => Decision {
                action: memory.rng.random_range(0..n as u64) as usize,
                scores: uniform(n),
                q_values: None,
            },
            Agent::Oracle => {
                let action = view.state.oracle_action as usize;
                Decision {
                    action,
                    scores: one_hot(action, n),
                    q_values: None,
                }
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
            Agent::Dqn(net) => {
                let mut out = Vec::with_capacity(views.len());
                for chunk in views.chunks(64) {
                    let frames: Vec<&[u8]> = chunk.iter().map(|v| v.rgb).collect();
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
