//! The oracle label: the action whose one-step outcome minimises Eq. 8's distance.
//!
//! The oracle predicts the field-of-view centre after an action as the current centre plus the
//! action's commanded displacement, and the marker as staying where it is (it cannot know the
//! instrument's next random move). It returns the action with the smallest predicted distance
//! between marker and field-of-view centre in the retina plane.
//!
//! The prediction starts from the current, measured field-of-view centre (what the frame
//! shows), not from the set-point the arm's servos are still moving towards. A choice: it makes
//! the label a function of the observation alone (one frame shows where the view is, not the
//! arm's pending motion), which is what a policy that sees one frame can be scored against. The
//! reward (Eq. 8) is measured after the servos have moved, so while the arm lags the label can
//! differ from the reward-best move by the lag; the evaluation's one-step regret and its
//! near-optimal set use this same prediction, so labels, regret and ties agree.
//!
//! Tie rule: distances within [`TIE_TOLERANCE_MM`] of the best count as ties, and the tie goes to
//! the lowest action index (so +x before -x before +y before -y before stay). Ties are rare with
//! continuous positions, but happen exactly on the diagonals (|dx| = |dy|).

use super::action::ActionSet;
use crate::geometry::plane_distance_mm;

/// Two predicted distances closer than this are a tie, mm (1 nm).
pub(crate) const TIE_TOLERANCE_MM: f64 = 1e-6;

/// The oracle action for a marker at `marker_mm` and a field-of-view centre at `fov_mm`, both in
/// the retina plane (mm).
pub(crate) fn oracle_action(actions: &ActionSet, marker_mm: [f64; 2], fov_mm: [f64; 2]) -> usize {
    let mut best = 0;
    let mut best_d = f64::INFINITY;
    for (i, a) in actions.iter().enumerate() {
        let next = [fov_mm[0] + a.delta_mm[0], fov_mm[1] + a.delta_mm[1]];
        let d = plane_distance_mm(marker_mm, next);
        if d < best_d - TIE_TOLERANCE_MM {
            best = i;
            best_d = d;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_towards_the_marker_along_the_larger_offset() {
        let a = ActionSet::new(0.3, false);
        assert_eq!(oracle_action(&a, [1.0, 0.2], [0.0, 0.0]), 0); // +x
        assert_eq!(oracle_action(&a, [-1.0, 0.2], [0.0, 0.0]), 1); // -x
        assert_eq!(oracle_action(&a, [0.1, 2.0], [0.0, 0.0]), 2); // +y
        assert_eq!(oracle_action(&a, [0.1, -2.0], [0.0, 0.0]), 3); // -y
                                                                   // Relative to the current field of view, not the origin.
        assert_eq!(oracle_action(&a, [5.0, 5.0], [5.0, 6.0]), 3);
    }

    #[test]
    fn ties_go_to_the_lowest_index() {
        let a = ActionSet::new(0.3, false);
        // On the diagonal, +x and +y give the same distance: +x (index 0) wins.
        assert_eq!(oracle_action(&a, [1.0, 1.0], [0.0, 0.0]), 0);
        assert_eq!(oracle_action(&a, [-1.0, -1.0], [0.0, 0.0]), 1);
        // Exactly centred: all four moves tie, +x wins.
        assert_eq!(oracle_action(&a, [0.0, 0.0], [0.0, 0.0]), 0);
    }

    #[test]
    fn stay_wins_when_centred_closer_than_half_a_step() {
        let a = ActionSet::new(0.3, true);
        assert_eq!(oracle_action(&a, [0.1, -0.05], [0.0, 0.0]), 4);
        assert_eq!(oracle_action(&a, [0.2, 0.0], [0.0, 0.0]), 0);
    }
}
