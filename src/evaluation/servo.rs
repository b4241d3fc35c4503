//! The classical baseline: image-based visual servoing (IBVS) on the marker, discretised to the
//! action set. The marker is located from the frame's pixels only (`evaluation::marker`: the
//! centre of its rim's ellipse), never from the labels.
//!
//! Control law: IBVS drives the feature error `e = (u - c_u, v - c_v)` (marker minus image
//! centre, px) to zero with the proportional law `v_c = -lambda L^+ e`. For a microscope
//! looking straight down and translating parallel to the retina plane, the interaction matrix
//! of a point is `L = -(f / Z) R`, where `f` is the focal length in px, `Z` the point's depth
//! and `R` maps the camera's image axes onto the world's x/y; so the commanded field-of-view
//! displacement in the retina plane is `lambda * (Z / f) * R e` mm per control step: `lambda`
//! times the marker's offset from the field-of-view centre, as the image shows it. That
//! continuous command is discretised to the action whose displacement is nearest to it (ties
//! to the lowest index). With the paper's four moves this picks the axis of the larger offset,
//! so the gain matters only once a `stay` action is enabled (it then sets the deadband); at
//! `lambda = 1` the nearest action is the one that brings the view closest to the estimated
//! marker, the oracle's rule applied to the estimate.
//!
//! Calibration: the nominal map `(Z / f) R` takes `Z` as the working distance, but the marker
//! rides above the retina (so its depth is less) and the detector keeps a small bias. So the
//! evaluate stage fits the map instead, as an affine least-squares map from the located image
//! offset (px) to the marker's offset from the field-of-view centre in the retina plane (mm),
//! on the render stage's train split only ([`Calibration::fit`]): hand-eye calibration from
//! frames whose true offsets are known, as one would calibrate a real microscope on a target.

use crate::geometry::CameraPose;
use crate::geometry::Point3;
use crate::scene::ActionSet;
use nalgebra::{Matrix3, Vector3};

/// The proportional IBVS law for one microscope: the map from the marker's image offset to
/// its offset from the field-of-view centre in the retina plane, and the gain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ServoLaw {
    /// lambda: the share of the measured offset commanded per control step.
    pub gain: f64,
    /// Retina-plane offset (x, y) mm per image offset (u, v) px: rows x and y, columns u and v.
    pub mm_per_px: [[f64; 2]; 2],
    /// Retina-plane offset at zero image offset, mm (0 for the nominal law).
    pub offset_mm: [f64; 2],
}

impl ServoLaw {
    /// The nominal law for a microscope at its home pose (looking straight down) with focal
    /// length `focal_px` at `working_distance_mm` from the retina plane.
    pub(crate) fn new(gain: f64, focal_px: f64, working_distance_mm: f64) -> Self {
        let rot = CameraPose::looking_down(Point3::origin())
            .world_from_camera
            .rotation;
        let u = rot * crate::geometry::Vec3::x();
        let v = rot * crate::geometry::Vec3::y();
        let k = working_distance_mm / focal_px;
        ServoLaw {
            gain,
            mm_per_px: [[k * u.x, k * v.x], [k * u.y, k * v.y]],
            offset_mm: [0.0, 0.0],
        }
    }

    /// The law with a calibrated map.
    pub(crate) fn calibrated(gain: f64, c: &Calibration) -> Self {
        ServoLaw {
            gain,
            mm_per_px: c.mm_per_px,
            offset_mm: c.offset_mm,
        }
    }

    /// The estimated marker offset from the field-of-view centre in the retina plane, mm, for
    /// the marker at image offset `e` px from the image centre.
    pub(crate) fn offset_mm(&self, e: [f64; 2]) -> [f64; 2] {
        let m = &self.mm_per_px;
        [
            m[0][0] * e[0] + m[0][1] * e[1] + self.offset_mm[0],
            m[1][0] * e[0] + m[1][1] * e[1] + self.offset_mm[1],
        ]
    }

    /// The commanded field-of-view displacement in the retina plane, mm.
    pub(crate) fn command_mm(&self, e: [f64; 2]) -> [f64; 2] {
        let o = self.offset_mm(e);
        [self.gain * o[0], self.gain * o[1]]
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

/// The servo's calibration: the affine map from the located image offset to the retina-plane
/// offset, fitted by least squares, and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Calibration {
    /// As [`ServoLaw::mm_per_px`].
    pub mm_per_px: [[f64; 2]; 2],
    /// As [`ServoLaw::offset_mm`].
    pub offset_mm: [f64; 2],
    /// Frames fitted.
    pub frames: usize,
    /// Root-mean-square distance between the fitted and the true offsets over those frames, mm.
    pub residual_mm_rms: f64,
}

/// Fewest frames a calibration is fitted from.
pub(crate) const MIN_CALIBRATION_FRAMES: usize = 10;

impl Calibration {
    /// Fits the map to `(image offset px, retina-plane offset mm)` pairs (a pair with a
    /// non-finite value, which only a corrupt dataset holds, is left out); None with fewer than
    /// [`MIN_CALIBRATION_FRAMES`] pairs or when the image offsets do not span two directions.
    pub(crate) fn fit(samples: &[([f64; 2], [f64; 2])]) -> Option<Calibration> {
        let finite = |(e, o): &&([f64; 2], [f64; 2])| e.iter().chain(o).all(|x| x.is_finite());
        let samples: Vec<([f64; 2], [f64; 2])> = samples.iter().filter(finite).copied().collect();
        if samples.len() < MIN_CALIBRATION_FRAMES {
            return None;
        }
        // Normal equations of [u, v, 1] -> x and -> y (one 3x3 system, two right-hand sides).
        let mut ata = Matrix3::<f64>::zeros();
        let (mut bx, mut by) = (Vector3::<f64>::zeros(), Vector3::<f64>::zeros());
        for (e, o) in &samples {
            let row = Vector3::new(e[0], e[1], 1.0);
            ata += row * row.transpose();
            bx += row * o[0];
            by += row * o[1];
        }
        // Refuse a map the samples cannot pin down (all image offsets on one line).
        let scale = ata.diagonal().max();
        if !(scale.is_finite() && ata.determinant().abs() > 1e-12 * scale.powi(3)) {
            return None;
        }
        let lu = ata.lu();
        let (px, py) = (lu.solve(&bx)?, lu.solve(&by)?);
        let mut c = Calibration {
            mm_per_px: [[px[0], px[1]], [py[0], py[1]]],
            offset_mm: [px[2], py[2]],
            frames: samples.len(),
            residual_mm_rms: 0.0,
        };
        let law = ServoLaw::calibrated(1.0, &c);
        let sq: f64 = samples
            .iter()
            .map(|(e, o)| {
                let f = law.offset_mm(*e);
                (f[0] - o[0]).powi(2) + (f[1] - o[1]).powi(2)
            })
            .sum();
        c.residual_mm_rms = (sq / samples.len() as f64).sqrt();
        c.residual_mm_rms.is_finite().then_some(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Split;
    use crate::env::Environment;
    use crate::pipeline::config::*;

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
    fn calibration_recovers_an_affine_map_and_refuses_a_line() {
        let truth = ServoLaw {
            gain: 1.0,
            mm_per_px: [[0.021, -0.002], [0.001, -0.019]],
            offset_mm: [0.004, -0.003],
        };
        let samples: Vec<([f64; 2], [f64; 2])> = (0..30)
            .map(|k| {
                let e = [(k % 7) as f64 * 3.0 - 9.0, (k / 7) as f64 * 4.0 - 8.0];
                (e, truth.offset_mm(e))
            })
            .collect();
        let c = Calibration::fit(&samples).unwrap();
        let law = ServoLaw::calibrated(1.0, &c);
        for (a, b) in law
            .mm_per_px
            .iter()
            .flatten()
            .zip(truth.mm_per_px.iter().flatten())
        {
            assert!((a - b).abs() < 1e-12, "{:?}", law.mm_per_px);
        }
        assert!((law.offset_mm[0] - 0.004).abs() < 1e-12);
        assert!(c.residual_mm_rms < 1e-12 && c.frames == 30);
        let line: Vec<([f64; 2], [f64; 2])> = (0..30)
            .map(|k| ([k as f64, 2.0 * k as f64], [0.0, 0.0]))
            .collect();
        assert_eq!(Calibration::fit(&line), None);
        // A corrupt pair is left out, not fitted.
        let mut corrupt = samples.clone();
        corrupt.push(([f64::NAN, 0.0], [0.0, 0.0]));
        corrupt.push(([1.0, 2.0], [f64::INFINITY, 0.0]));
        assert_eq!(Calibration::fit(&corrupt), Some(c));
        assert_eq!(
            Calibration::fit(&samples[..MIN_CALIBRATION_FRAMES - 1]),
            None
        );
    }

    /// `(located image offset px, true retina-plane offset mm, oracle label)` of the frames of a
    /// few episodes of `split` in which the marker is in view.
    fn frames(
        sim: &SimulateConfig,
        render: &RenderConfig,
        split: Split,
    ) -> Vec<([f64; 2], [f64; 2], usize)> {
        let c = render.resolution as f64 / 2.0;
        let mut out = Vec::new();
        for episode in 0..3 {
            let mut env = Environment::new(sim, render, 11);
            env.reset(episode, split);
            // Drive away from the centre with one action, then back with another.
            for t in 0..20 {
                let s = env.step(if t < 6 { 2 } else { 0 });
                if !s.info.state.marker_visible || s.terminated || s.truncated {
                    break;
                }
                let st = &s.info.state;
                let found =
                    super::super::marker::locate_marker(&s.observation.rgb, render.resolution)
                        .expect("a visible marker is located")
                        .centre();
                out.push((
                    [found[0] - c, found[1] - c],
                    [
                        st.marker_mm[0] - st.fov_centre_mm[0],
                        st.marker_mm[1] - st.fov_centre_mm[1],
                    ],
                    st.oracle_action as usize,
                ));
            }
        }
        out
    }

    #[test]
    fn the_servo_mostly_agrees_with_the_oracle_nominal_or_calibrated() {
        let sim = SimulateConfig::with_defaults(1, 30);
        let actions = ActionSet::from_config(&sim.microscope);
        for resolution in [24u32, 64] {
            let render = RenderConfig {
                row_group_rows: 64,
                ..RenderConfig::with_defaults(vec!["simulate".into()], resolution)
            };
            let k = crate::render::pinhole(&render, &sim.microscope);
            let nominal = ServoLaw::new(1.0, k.focal_px, sim.microscope.working_distance_mm);
            let train: Vec<_> = frames(&sim, &render, Split::Train)
                .into_iter()
                .map(|(e, o, _)| (e, o))
                .collect();
            let c = Calibration::fit(&train).expect("enough train frames");
            // The fitted map is near the nominal one (the marker rides above the retina, so
            // its scale is a little smaller), and fits the offsets to well under a pixel.
            let px_mm = sim.microscope.working_distance_mm / k.focal_px;
            assert!(c.residual_mm_rms < 0.5 * px_mm, "{c:?}");
            for (a, b) in c
                .mm_per_px
                .iter()
                .flatten()
                .zip(nominal.mm_per_px.iter().flatten())
            {
                assert!((a - b).abs() < 0.2 * px_mm, "{c:?} vs {nominal:?}");
            }
            let calibrated = ServoLaw::calibrated(1.0, &c);
            let test = frames(&sim, &render, Split::Test);
            for law in [nominal, calibrated] {
                let agree = test
                    .iter()
                    .filter(|(e, _, label)| law.action(&actions, *e) == *label)
                    .count();
                // They differ near the diagonals, where a fraction of a pixel tips the balance.
                assert!(
                    agree as f64 >= 0.85 * test.len() as f64,
                    "{resolution} px: servo agrees with the oracle on {agree} of {}",
                    test.len()
                );
            }
        }
    }
}
