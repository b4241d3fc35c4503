//! The classical baseline: image-based visual servoing (IBVS) on the marker, discretised to the
//! action set.
//!
//! Detection works on the frame's pixels only, never on the labels: the marker is the one light
//! green thing in a microscope image of a red-orange fundus (`render::instrument::MARKER_RGB`),
//! so a pixel belongs to it when its green channel exceeds its red and exceeds its blue by the
//! factor [`GREEN_OVER_BLUE`], and is at least [`MIN_GREEN`] bright (the field stop's black
//! surround and dark, noisy vessels stay out). Two tests because the light's colour temperature
//! tints everything: under warm light the marker turns yellowish (green barely above red) while
//! the steel shaft's blue drops, under cool light the shaft's green nears its red but its blue
//! exceeds its green; the fundus is red in every light. The marker's albedo has green 1.6 times
//! red and blue where the shaft's has about 1, so no light moves the shaft into both tests. The marker's image position is the centroid of those pixels,
//! each weighted by its excess green (`g - max(r, b)`), so anti-aliased rim pixels count
//! partially; pixel `(i, j)` sits at its centre `(i + 0.5, j + 0.5)`.
//!
//! Control law: IBVS drives the feature error `e = (u - c_u, v - c_v)` (marker minus image
//! centre, px) to zero with the proportional law `v_c = -lambda L^+ e`. For a microscope
//! looking straight down and translating parallel to the retina plane, the interaction matrix
//! of a point is `L = -(f / Z) R`, where `f` is the focal length in px, `Z` the working distance
//! and `R` maps the camera's image axes onto the world's x/y; so the commanded field-of-view
//! displacement in the retina plane is `lambda * (Z / f) * R e` mm per control step. That
//! continuous command is discretised to the action whose displacement is nearest to it (ties to
//! the lowest index). With the paper's four moves this picks the axis of the larger offset, so
//! the gain matters only once a `stay` action is enabled (it then sets the deadband).

use crate::geometry::CameraPose;
use crate::geometry::Point3;
use crate::scene::ActionSet;

/// A marker pixel's green exceeds its blue by this factor (and its red at all).
pub(crate) const GREEN_OVER_BLUE: f64 = 1.15;
/// A marker pixel's green is at least this bright (8-bit grey levels).
pub(crate) const MIN_GREEN: u8 = 24;

/// The marker's image position `(u, v)` px in a `resolution` x `resolution` RGB frame (top row
/// first), or None if no pixel looks like the marker.
pub(crate) fn detect_marker(rgb: &[u8], resolution: u32) -> Option<[f64; 2]> {
    let n = resolution as usize;
    let (mut wsum, mut usum, mut vsum) = (0.0f64, 0.0f64, 0.0f64);
    for (i, px) in rgb.chunks_exact(3).take(n * n).enumerate() {
        let (r, g, b) = (px[0] as f64, px[1] as f64, px[2] as f64);
        if px[1] < MIN_GREEN || g <= r || g < GREEN_OVER_BLUE * b {
            continue;
        }
        let w = g - r.max(b);
        let (u, v) = ((i % n) as f64 + 0.5, (i / n) as f64 + 0.5);
        wsum += w;
        usum += w * u;
        vsum += w * v;
    }
    (wsum > 0.0).then(|| [usum / wsum, vsum / wsum])
}

/// The proportional IBVS law for one microscope: its pixel scale and image orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ServoLaw {
    /// lambda: the share of the measured offset commanded per control step.
    pub gain: f64,
    /// Retina-plane millimetres per image pixel at the working distance: `Z / f`.
    pub mm_per_px: f64,
    /// World (x, y) direction of the image's +u and +v axes at the home pose.
    pub u_axis: [f64; 2],
    pub v_axis: [f64; 2],
}

impl ServoLaw {
    /// The law for a microscope at its home pose (looking straight down) with focal length
    /// `focal_px` at `working_distance_mm` from the retina plane.
    pub(crate) fn new(gain: f64, focal_px: f64, working_distance_mm: f64) -> Self {
        let rot = CameraPose::looking_down(Point3::origin())
            .world_from_camera
            .rotation;
        let u = rot * crate::geometry::Vec3::x();
        let v = rot * crate::geometry::Vec3::y();
        ServoLaw {
            gain,
            mm_per_px: working_distance_mm / focal_px,
            u_axis: [u.x, u.y],
            v_axis: [v.x, v.y],
        }
    }

    /// The commanded field-of-view displacement in the retina plane, mm, for the marker at
    /// image offset `e` px from the image centre.
    pub(crate) fn command_mm(&self, e: [f64; 2]) -> [f64; 2] {
        let k = self.gain * self.mm_per_px;
        [
            k * (e[0] * self.u_axis[0] + e[1] * self.v_axis[0]),
            k * (e[0] * self.u_axis[1] + e[1] * self.v_axis[1]),
        ]
    }

    /// The action nearest to the commanded displacement (ties to the lowest index).
    pub(crate) fn action(&self, actions: &ActionSet, e: [f64; 2]) -> usize {
        let c = self.command_mm(e);
        let mut best = (0, f64::INFINITY);
        for (i, a) in actions.iter().enumerate() {
            let d = (a.delta_mm[0] - c[0]).powi(2) + (a.delta_mm[1] - c[1]).powi(2);
            if d < best.1 - 1e-12 {
                best = (i, d);
            }
        }
        best.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Split;
    use crate::env::Environment;
    use crate::pipeline::config::*;

    #[test]
    fn detects_a_painted_marker_at_its_centroid() {
        let n = 8u32;
        let mut rgb = vec![0u8; (n * n * 3) as usize];
        for (i, px) in rgb.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[120, 40, 20]); // fundus-like red
            let (u, v) = (i % 8, i / 8);
            if (u == 2 || u == 3) && v == 5 {
                px.copy_from_slice(&[100, 160, 100]);
            }
        }
        let [u, v] = detect_marker(&rgb, n).unwrap();
        assert!(
            (u - 3.0).abs() < 1e-12 && (v - 5.5).abs() < 1e-12,
            "({u}, {v})"
        );
        assert_eq!(detect_marker(&[0; 8 * 8 * 3], 8), None);
    }

    #[test]
    fn law_moves_the_view_towards_the_marker() {
        let law = ServoLaw::new(1.0, 100.0, 40.0);
        let a = ActionSet::new(0.3, false);
        // Image right is world +x, image down is world -y (camera::looking_down).
        assert_eq!(law.action(&a, [10.0, 1.0]), 0);
        assert_eq!(law.action(&a, [-10.0, 1.0]), 1);
        assert_eq!(law.action(&a, [1.0, -10.0]), 2);
        assert_eq!(law.action(&a, [1.0, 10.0]), 3);
        let c = law.command_mm([10.0, 0.0]);
        assert!((c[0] - 4.0).abs() < 1e-12 && c[1].abs() < 1e-12);
        // With `stay`, offsets under half a step are left alone.
        let s = ActionSet::new(0.3, true);
        assert_eq!(law.action(&s, [0.2, 0.1]), 4);
        assert_eq!(law.action(&s, [1.0, 0.1]), 0);
    }

    #[test]
    fn detection_finds_the_rendered_marker_and_agrees_with_the_oracle() {
        let sim = SimulateConfig::with_defaults(1, 30);
        for resolution in [24u32, 64] {
            let render = RenderConfig {
                row_group_rows: 64,
                ..RenderConfig::with_defaults(vec!["simulate".into()], resolution)
            };
            let k = crate::render::pinhole(&render, &sim.microscope);
            let law = ServoLaw::new(1.0, k.focal_px, sim.microscope.working_distance_mm);
            let actions = ActionSet::from_config(&sim.microscope);
            let (mut worst, mut agree, mut total) = (0.0f64, 0, 0);
            for episode in 0..3 {
                let mut env = Environment::new(&sim, &render, 11);
                env.reset(episode, Split::Test);
                // Drive away from the centre with one action, then follow the servo's choice.
                for t in 0..20 {
                    let s = env.step(if t < 6 { 2 } else { 0 });
                    if !s.info.state.marker_visible || s.terminated || s.truncated {
                        break;
                    }
                    let p = s.info.pixels;
                    let found = detect_marker(&s.observation.rgb, resolution)
                        .expect("a visible marker is detected");
                    let err = ((found[0] - p.ellipse_u_px).powi(2)
                        + (found[1] - p.ellipse_v_px).powi(2))
                    .sqrt();
                    // In units of the marker's image radius.
                    worst = worst.max(err / (0.5 * p.ellipse_major_px));
                    let c = resolution as f64 / 2.0;
                    let a = law.action(&actions, [found[0] - c, found[1] - c]);
                    total += 1;
                    agree += usize::from(a == s.info.state.oracle_action as usize);
                }
            }
            // Inside the marker's image (the shaft above the disc hides part of it, which pulls
            // the centroid of the visible part off the ellipse centre), and mostly the oracle's
            // choice (they differ near the diagonals, where perspective and noise tip the balance).
            assert!(
                worst < 0.5,
                "{resolution} px: detection off by {worst} marker radii"
            );
            assert!(
                agree as f64 >= 0.8 * total as f64,
                "{resolution} px: servo agrees with the oracle on {agree} of {total}"
            );
        }
    }
}
