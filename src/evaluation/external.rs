//! A policy decided outside fovea: the Python package's callables (`gym::evaluate`). fovea
//! hands it batches of frames (and, if it asks, their exact labels) and checks every answer
//! before it reaches the scene, so a wrong action is an error naming it, never an index out of
//! range in the simulation.

use super::decision::{Decision, View};
use super::one_hot;
use crate::env::Labels;
use crate::scene::ActionSet;

/// One frame as an external policy sees it.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// RGB, `resolution` x `resolution` x 3 bytes, top row first.
    pub rgb: &'a [u8],
    pub resolution: u32,
    /// The frame's exact labels (for baselines that read the state, like fovea's oracle).
    pub labels: Labels,
}

/// An external policy's answer for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ExternalDecision {
    /// An index into the scene's action set (checked here).
    pub action: i64,
    /// How strongly each action was preferred (one per action, finite, not negative, not all
    /// zero; normalised to sum to 1 here). `None`: all the weight on `action`.
    pub scores: Option<Vec<f64>>,
}

/// A policy outside fovea. Called from the evaluation's worker threads, so it must be `Sync`;
/// frames of one call come from one episode (open loop) or are one closed-loop frame.
pub trait ExternalPolicy: Send + Sync {
    /// One decision per frame, in order; `Err` carries the policy's own message.
    fn decide(&self, frames: &[Frame<'_>]) -> Result<Vec<ExternalDecision>, String>;
}

/// The policy's decisions on `views`, checked against the action set.
pub(crate) fn decide(
    policy: &dyn ExternalPolicy,
    actions: &ActionSet,
    views: &[View],
) -> crate::agent::Result<Vec<Decision>> {
    let frames: Vec<Frame> = views
        .iter()
        .map(|v| Frame {
            rgb: v.rgb,
            resolution: v.resolution,
            labels: Labels::of(v.state, v.pixels, v.resolution),
        })
        .collect();
    let answers = policy
        .decide(&frames)
        .map_err(crate::agent::AgentError::External)?;
    if answers.len() != frames.len() {
        return Err(crate::agent::AgentError::External(format!(
            "the policy returned {} decisions for {} frames",
            answers.len(),
            frames.len()
        )));
    }
    answers
        .into_iter()
        .map(|a| checked(a, actions).map_err(crate::agent::AgentError::External))
        .collect()
}

/// `answer` as a decision, or why it is not one.
pub(crate) fn checked(answer: ExternalDecision, actions: &ActionSet) -> Result<Decision, String> {
    let n = actions.len();
    let action = usize::try_from(answer.action)
        .ok()
        .filter(|&a| a < n)
        .ok_or_else(|| {
            format!(
                "the policy chose action {}: the scene has {n} actions, 0..{} ({})",
                answer.action,
                n - 1,
                actions.names().join(", ")
            )
        })?;
    let scores = match answer.scores {
        None => one_hot(action, n),
        Some(s) => normalised(&s, n)?,
    };
    Ok(Decision::from_scores(action, scores))
}

/// `scores` scaled to sum to 1, or why they cannot be.
fn normalised(scores: &[f64], n: usize) -> Result<Vec<f32>, String> {
    if scores.len() != n {
        return Err(format!(
            "the policy gave {} scores for {n} actions",
            scores.len()
        ));
    }
    if let Some(bad) = scores.iter().find(|s| !s.is_finite() || **s < 0.0) {
        return Err(format!(
            "the policy gave a score of {bad}: scores must be finite and not negative"
        ));
    }
    let sum: f64 = scores.iter().sum();
    if sum <= 0.0 {
        return Err("the policy's scores are all zero".into());
    }
    Ok(scores.iter().map(|s| (s / sum) as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn four() -> ActionSet {
        ActionSet::new(0.3, false)
    }

    #[test]
    fn answers_are_checked_against_the_action_set() {
        let d = checked(
            ExternalDecision {
                action: 2,
                scores: None,
            },
            &four(),
        )
        .unwrap();
        assert_eq!((d.action, d.scores), (2, vec![0.0, 0.0, 1.0, 0.0]));
        for bad in [-1, 4, i64::MAX] {
            let e = checked(
                ExternalDecision {
                    action: bad,
                    scores: None,
                },
                &four(),
            )
            .unwrap_err();
            assert!(e.contains(&format!("action {bad}")), "{e}");
            assert!(e.contains("4 actions"), "{e}");
        }
    }

    #[test]
    fn scores_are_normalised_or_refused() {
        let d = checked(
            ExternalDecision {
                action: 0,
                scores: Some(vec![3.0, 1.0, 0.0, 0.0]),
            },
            &four(),
        )
        .unwrap();
        assert_eq!(d.scores, [0.75, 0.25, 0.0, 0.0]);
        for (s, why) in [
            (vec![1.0; 3], "3 scores"),
            (vec![1.0, f64::NAN, 0.0, 0.0], "NaN"),
            (vec![1.0, -0.5, 0.0, 0.0], "-0.5"),
            (vec![0.0; 4], "all zero"),
        ] {
            let e = checked(
                ExternalDecision {
                    action: 0,
                    scores: Some(s),
                },
                &four(),
            )
            .unwrap_err();
            assert!(e.contains(why), "{e}");
        }
    }
}
