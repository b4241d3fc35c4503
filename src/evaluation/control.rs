//! Control metrics: how well a policy keeps the marker centred over whole closed-loop episodes,
//! in the terms visual-servoing and surgical-robotics papers report (centring error in mm and
//! px with its 95th percentile, time in view, time within a tolerance, lost episodes, recovery
//! after a quick instrument move, retina contacts).
//!
//! What is measured: the scene state *after* each action (the initial state is centred by
//! construction and the same for every policy, so it would only dilute the figures). An episode
//! has a budget of `steps_per_episode` actions; when the marker leaves the field stop the
//! episode ends early, and its unplayed steps count as steps with the marker out of view and
//! not within tolerance (the marker is lost for them), so losing the marker cannot improve a
//! fraction. `centring_error_mm_mean` and `_p95` are over the states that were reached (including
//! the one in which the marker was lost), which flatters a policy that loses episodes: the
//! steps it never played, with the marker out of view, are left out. So the `_budget` variants
//! run over the whole step budget, each step never played after a loss counting as the error of
//! the state in which the marker was lost (the marker had just left the field stop, so that is
//! about the field-stop radius in the retina plane; unobserved afterwards it drifts on, so the
//! value is a lower bound of its distance, never an upper one). Losing the marker can then only
//! raise the error.

use super::stats::{mean, percentile};

/// One state after an action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StateAfter {
    /// Time since the episode started, s.
    pub time_s: f64,
    /// Eq. 8 distance between the marker and the field-of-view centre in the retina plane, mm.
    pub error_mm: f64,
    /// Distance between the marker's projected centre and the image centre, px (NaN where the
    /// projection is undefined).
    pub error_px: f64,
    /// The marker centre images inside the field stop.
    pub in_view: bool,
    /// The instrument tip touched the retina during the step.
    pub retina_contact: bool,
}

/// One closed-loop episode of one policy.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct EpisodeTrace {
    /// Actions the episode may take (its step limit).
    pub budget_steps: u32,
    /// The state after each action taken, in order.
    pub states: Vec<StateAfter>,
    /// The episode ended because the marker left the field stop.
    pub lost: bool,
    /// For each quick instrument move that began during the episode: control steps until the
    /// marker was re-centred (see [`recentre_steps`]), None if it was not before the end.
    pub recentres: Vec<Option<u32>>,
}

/// The control metrics of a set of episodes (field names are `metrics.json` keys).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub(crate) struct ControlMetrics {
    pub episodes: u64,
    /// Step budget of all episodes together.
    pub steps: u64,
    /// Actions actually taken.
    pub steps_played: u64,
    pub in_view_fraction: f64,
    pub within_tolerance_fraction: f64,
    pub centring_error_mm_mean: Option<f64>,
    pub centring_error_mm_p95: Option<f64>,
    /// Over the whole step budget, unplayed steps after a loss at the loss state's error, mm.
    pub centring_error_mm_budget_mean: Option<f64>,
    pub centring_error_mm_budget_p95: Option<f64>,
    pub centring_error_px_mean: Option<f64>,
    pub centring_error_px_p95: Option<f64>,
    pub episodes_lost: u64,
    pub quick_moves: u64,
    pub quick_moves_recentred: u64,
    pub recentre_steps_mean: Option<f64>,
    pub retina_contacts: u64,
}

/// Control steps from the step during which a quick move began until the marker is re-centred:
/// the first state at or after the move's end (`end_s`) whose error is within `tolerance_mm`.
/// `start` indexes `states` (the state after the step in which the move began); the count
/// includes that step, so a move absorbed by the time it ends takes its own duration in steps.
/// None if no such state comes before the episode ends.
pub(crate) fn recentre_steps(
    states: &[StateAfter],
    start: usize,
    end_s: f64,
    tolerance_mm: f64,
) -> Option<u32> {
    states
        .iter()
        .enumerate()
        .skip(start)
        .find(|(_, s)| s.time_s >= end_s - 1e-9 && s.error_mm <= tolerance_mm)
        .map(|(j, _)| (j - start + 1) as u32)
}

/// An episode's centring errors over its whole step budget, mm: the states reached, then, if the
/// marker was lost, the lost state's error once for every step never played (see the module
/// doc). Non-finite errors are left out.
pub(crate) fn budget_errors_mm(e: &EpisodeTrace) -> Vec<f64> {
    let mut out: Vec<f64> = e.states.iter().map(|s| s.error_mm).collect();
    if e.lost {
        if let Some(last) = e.states.last() {
            let unplayed = (e.budget_steps as usize).saturating_sub(e.states.len());
            out.extend(std::iter::repeat_n(last.error_mm, unplayed));
        }
    }
    out.retain(|x| x.is_finite());
    out
}

/// The control metrics of `episodes` (an episode may appear more than once, as in a bootstrap
/// resample).
pub(crate) fn control_metrics(episodes: &[&EpisodeTrace], tolerance_mm: f64) -> ControlMetrics {
    let steps: u64 = episodes.iter().map(|e| e.budget_steps as u64).sum();
    let states: Vec<&StateAfter> = episodes.iter().flat_map(|e| e.states.iter()).collect();
    let count = |f: &dyn Fn(&StateAfter) -> bool| states.iter().filter(|s| f(s)).count() as u64;
    let frac = |n: u64| {
        if steps == 0 {
            0.0
        } else {
            n as f64 / steps as f64
        }
    };
    let mm: Vec<f64> = states
        .iter()
        .map(|s| s.error_mm)
        .filter(|x| x.is_finite())
        .collect();
    let budget_mm: Vec<f64> = episodes.iter().flat_map(|e| budget_errors_mm(e)).collect();
    let px: Vec<f64> = states
        .iter()
        .map(|s| s.error_px)
        .filter(|x| x.is_finite())
        .collect();
    let recentres: Vec<Option<u32>> = episodes
        .iter()
        .flat_map(|e| e.recentres.iter().copied())
        .collect();
    let done: Vec<f64> = recentres.iter().flatten().map(|&n| n as f64).collect();
    ControlMetrics {
        episodes: episodes.len() as u64,
        steps,
        steps_played: states.len() as u64,
        in_view_fraction: frac(count(&|s| s.in_view)),
        within_tolerance_fraction: frac(count(&|s| s.in_view && s.error_mm <= tolerance_mm)),
        centring_error_mm_mean: mean(&mm),
        centring_error_mm_p95: percentile(&mm, 95.0),
        centring_error_mm_budget_mean: mean(&budget_mm),
        centring_error_mm_budget_p95: percentile(&budget_mm, 95.0),
        centring_error_px_mean: mean(&px),
        centring_error_px_p95: percentile(&px, 95.0),
        episodes_lost: episodes.iter().filter(|e| e.lost).count() as u64,
        quick_moves: recentres.len() as u64,
        quick_moves_recentred: done.len() as u64,
        recentre_steps_mean: mean(&done),
        retina_contacts: count(&|s| s.retina_contact),
    }
}

impl ControlMetrics {
    /// The metrics that get bootstrap intervals, by their `metrics.json` key.
    pub(crate) fn interval_metrics(&self) -> Vec<(&'static str, Option<f64>)> {
        vec![
            ("in_view_fraction", Some(self.in_view_fraction)),
            (
                "within_tolerance_fraction",
                Some(self.within_tolerance_fraction),
            ),
            ("centring_error_mm_mean", self.centring_error_mm_mean),
            ("centring_error_mm_p95", self.centring_error_mm_p95),
            (
                "centring_error_mm_budget_mean",
                self.centring_error_mm_budget_mean,
            ),
            (
                "centring_error_mm_budget_p95",
                self.centring_error_mm_budget_p95,
            ),
            ("centring_error_px_mean", self.centring_error_px_mean),
            ("centring_error_px_p95", self.centring_error_px_p95),
            ("episodes_lost", Some(self.episodes_lost as f64)),
            ("recentre_steps_mean", self.recentre_steps_mean),
            ("retina_contacts", Some(self.retina_contacts as f64)),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(t: f64, mm: f64, in_view: bool) -> StateAfter {
        StateAfter {
            time_s: t,
            error_mm: mm,
            error_px: mm * 10.0,
            in_view,
            retina_contact: false,
        }
    }

    #[test]
    fn lost_steps_count_against_the_fractions() {
        // Budget 4; the marker is lost on the 2nd action, so 2 steps are never played.
        let lost = EpisodeTrace {
            budget_steps: 4,
            states: vec![state(0.1, 0.2, true), state(0.2, 3.0, false)],
            lost: true,
            recentres: vec![],
        };
        let kept = EpisodeTrace {
            budget_steps: 4,
            states: vec![
                state(0.1, 0.1, true),
                state(0.2, 0.6, true),
                StateAfter {
                    retina_contact: true,
                    ..state(0.3, 0.4, true)
                },
                state(0.4, 0.3, true),
            ],
            lost: false,
            recentres: vec![Some(3), None],
        };
        let m = control_metrics(&[&lost, &kept], 0.5);
        assert_eq!((m.episodes, m.steps, m.steps_played), (2, 8, 6));
        assert_eq!(m.in_view_fraction, 5.0 / 8.0);
        assert_eq!(m.within_tolerance_fraction, 4.0 / 8.0);
        let mean_mm = (0.2 + 3.0 + 0.1 + 0.6 + 0.4 + 0.3) / 6.0;
        assert!((m.centring_error_mm_mean.unwrap() - mean_mm).abs() < 1e-12);
        assert!((m.centring_error_px_mean.unwrap() - 10.0 * mean_mm).abs() < 1e-9);
        // numpy.percentile([0.1, 0.2, 0.3, 0.4, 0.6, 3.0], 95) = 2.4
        assert!((m.centring_error_mm_p95.unwrap() - 2.4).abs() < 1e-12);
        assert_eq!(m.episodes_lost, 1);
        assert_eq!((m.quick_moves, m.quick_moves_recentred), (2, 1));
        assert_eq!(m.recentre_steps_mean, Some(3.0));
        assert_eq!(m.retina_contacts, 1);
        // Resampling the same episode twice doubles the counts, not the fractions.
        let twice = control_metrics(&[&kept, &kept], 0.5);
        assert_eq!(twice.in_view_fraction, 1.0);
        assert_eq!(twice.retina_contacts, 2);
    }

    #[test]
    fn losing_the_marker_cannot_lower_the_budget_centring_error() {
        // Policy a centres well for two steps and loses the marker on the third (2.5 mm off);
        // policy b keeps it in view for all 100 steps at 1 mm. Over the states reached, a looks
        // better (0.97 mm against 1.0 mm): the flattery of leaving out its 97 unplayed steps.
        let a = EpisodeTrace {
            budget_steps: 100,
            states: vec![
                state(0.1, 0.2, true),
                state(0.2, 0.2, true),
                state(0.3, 2.5, false),
            ],
            lost: true,
            recentres: vec![],
        };
        let b = EpisodeTrace {
            budget_steps: 100,
            states: (0..100).map(|i| state(0.1 * i as f64, 1.0, true)).collect(),
            lost: false,
            recentres: vec![],
        };
        let (ma, mb) = (control_metrics(&[&a], 0.5), control_metrics(&[&b], 0.5));
        assert!(ma.centring_error_mm_mean < mb.centring_error_mm_mean);
        // Over the budget: (0.2 + 0.2 + 98 x 2.5) / 100 = 2.454 mm.
        let budget = ma.centring_error_mm_budget_mean.unwrap();
        assert!((budget - 2.454).abs() < 1e-12, "{budget}");
        assert_eq!(ma.centring_error_mm_budget_p95, Some(2.5));
        assert_eq!(mb.centring_error_mm_budget_mean, Some(1.0));
        assert_eq!(budget_errors_mm(&a).len(), 100);
        // An episode that ran to its step limit is the same either way.
        assert_eq!(budget_errors_mm(&b).len(), 100);
    }

    #[test]
    fn recentring_waits_for_the_move_to_end() {
        let s = [
            state(0.1, 0.2, true), // the move begins during this step (index 0)
            state(0.2, 0.9, true),
            state(0.3, 0.4, true), // within tolerance but the move lasts until 0.35 s
            state(0.4, 0.7, true),
            state(0.5, 0.3, true), // re-centred: 5 steps from the move's first
        ];
        assert_eq!(recentre_steps(&s, 0, 0.35, 0.5), Some(5));
        assert_eq!(recentre_steps(&s, 0, 0.25, 0.5), Some(3));
        assert_eq!(recentre_steps(&s, 0, 0.35, 0.1), None);
        assert_eq!(recentre_steps(&s, 4, 0.5, 0.5), Some(1));
    }
}
