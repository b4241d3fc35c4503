//! One-step regret and the near-optimal set, from the oracle's own prediction model
//! (`scene::oracle`): after a move, the field-of-view centre is the current one plus the move's
//! commanded displacement and the marker has stayed put; a move's predicted distance is the
//! Eq. 8 distance between the two in the retina plane.
//!
//! - The regret of a move is its predicted distance minus the smallest predicted distance of
//!   any move, mm (0 for the best move; never negative).
//! - A move is near-optimal within `epsilon_mm` when its regret is at most `epsilon_mm` plus the
//!   oracle's tie tolerance ([`TIE_TOLERANCE_MM`], 1 nm), so at `epsilon_mm = 0` the set is the
//!   oracle's ties and always holds the oracle's label.
//!
//! Why: near the centre or a diagonal two moves can leave the marker within micrometres of each
//! other; a strict label counts the second-best one as wrong as a move away from the marker.
//! The regret says how much a wrong move costs, in mm, by the same model that defines the label.

use crate::geometry::plane_distance_mm;
use crate::scene::oracle::TIE_TOLERANCE_MM;
use crate::scene::ActionSet;

/// Each move's predicted distance between the marker (`marker_mm`) and the field-of-view centre
/// (`fov_mm`, both retina-plane x, y, mm) after it, in action order, mm: the prediction
/// `scene::oracle::oracle_action` minimises.
pub(crate) fn predicted_distances_mm(
    actions: &ActionSet,
    marker_mm: [f64; 2],
    fov_mm: [f64; 2],
) -> Vec<f64> {
    actions
        .iter()
        .map(|a| {
            let next = [fov_mm[0] + a.delta_mm[0], fov_mm[1] + a.delta_mm[1]];
            plane_distance_mm(marker_mm, next)
        })
        .collect()
}

/// Each move's regret: its predicted distance minus the best one, mm.
pub(crate) fn regrets_mm(predicted_mm: &[f64]) -> Vec<f64> {
    let best = predicted_mm.iter().copied().fold(f64::INFINITY, f64::min);
    predicted_mm.iter().map(|d| d - best).collect()
}

/// Whether a move with regret `regret_mm` is near-optimal within `epsilon_mm` (see the module
/// doc for the tie tolerance).
pub(crate) fn near_optimal(regret_mm: f64, epsilon_mm: f64) -> bool {
    regret_mm <= epsilon_mm + TIE_TOLERANCE_MM
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::episode_rng;
    use crate::scene::oracle::oracle_action;
    use rand::RngExt;

    #[test]
    fn regret_is_zero_for_the_best_move_and_the_step_for_a_wrong_axis() {
        let a = ActionSet::new(0.3, false);
        // Marker 1 mm along +x: +x leaves 0.7 mm, -x 1.3 mm, +y and -y sqrt(1 + 0.09) mm.
        let d = predicted_distances_mm(&a, [1.0, 0.0], [0.0, 0.0]);
        let r = regrets_mm(&d);
        assert!((r[0]).abs() < 1e-12);
        assert!((r[1] - 0.6).abs() < 1e-12);
        assert!((r[2] - (1.09f64.sqrt() - 0.7)).abs() < 1e-12);
        assert_eq!(r[2], r[3]);
        assert!(near_optimal(r[0], 0.0) && !near_optimal(r[2], 0.01));
        assert!(near_optimal(r[2], 0.35));
        // Relative to the field-of-view centre, not the origin.
        let moved = predicted_distances_mm(&a, [6.0, 5.0], [5.0, 5.0]);
        for (a, b) in regrets_mm(&moved).iter().zip(&r) {
            assert!((a - b).abs() < 1e-12, "{a} {b}");
        }
    }

    #[test]
    fn the_oracles_label_has_no_regret_and_is_near_optimal_at_zero() {
        // The oracle's label is always in the near-optimal set at epsilon 0, and strictly best
        // moves are exactly its label: the two modules share one prediction model.
        let mut rng = episode_rng(3, "regret-test", 0);
        for stay in [false, true] {
            let a = ActionSet::new(0.3, stay);
            for _ in 0..2000 {
                let marker = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
                let fov = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
                let r = regrets_mm(&predicted_distances_mm(&a, marker, fov));
                let label = oracle_action(&a, marker, fov);
                assert!(near_optimal(r[label], 0.0), "{marker:?} {fov:?} {r:?}");
                assert!(r.iter().all(|&x| x >= 0.0));
                let strict: Vec<usize> = (0..r.len()).filter(|&k| r[k] == 0.0).collect();
                if strict.len() == 1 && r.iter().filter(|&&x| near_optimal(x, 0.0)).count() == 1 {
                    assert_eq!(strict[0], label);
                }
            }
        }
        // On the diagonal +x and +y tie: both near-optimal, the label is +x.
        let a = ActionSet::new(0.3, false);
        let r = regrets_mm(&predicted_distances_mm(&a, [1.0, 1.0], [0.0, 0.0]));
        assert!(near_optimal(r[0], 0.0) && near_optimal(r[2], 0.0));
        assert!(!near_optimal(r[1], 0.0));
    }
}
