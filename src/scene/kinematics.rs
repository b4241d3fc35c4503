//! Kinematics of the instrument about its trocar (the remote centre of motion) and of the eye.
//!
//! The instrument's joints, from the trocar outwards: yaw about the world z axis, pitch about the
//! yawed y axis, then insertion along the shaft. With yaw `psi`, pitch `alpha` and depth `d`, the
//! shaft direction (trocar to tip) is `Rz(psi) Ry(alpha) (0, 0, -1)` and the tip is
//! `trocar + d * direction`. Pure functions: the simulator uses them for the motor set-points and
//! tests use them to check what rapier did.

use crate::geometry::{Point3, Vec3};
use nalgebra::{UnitQuaternion, Vector3};

/// The instrument's three joint coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RcmJoints {
    /// Rotation about world z, rad.
    pub yaw_rad: f64,
    /// Rotation about the yawed y axis, rad (negative tilts the shaft towards +x of the yawed frame).
    pub pitch_rad: f64,
    /// Shaft length from trocar to tip, mm.
    pub depth_mm: f64,
}

/// Orientation of the shaft frame (its local -z runs from the trocar to the tip).
pub(crate) fn shaft_rotation(yaw_rad: f64, pitch_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch_rad)
}

/// Tip position for joint coordinates (forward kinematics).
#[cfg(test)]
pub(crate) fn rcm_tip(trocar: &Point3, j: &RcmJoints) -> Point3 {
    trocar + shaft_rotation(j.yaw_rad, j.pitch_rad) * Vec3::new(0.0, 0.0, -j.depth_mm)
}

/// Joint coordinates that put the tip at `tip` (inverse kinematics). The shaft must point into
/// the eye (downwards, `tip.z < trocar.z`), which the pars-plana geometry guarantees.
pub(crate) fn rcm_joints(trocar: &Point3, tip: &Point3) -> RcmJoints {
    let v = tip - trocar;
    let depth = v.norm();
    let d = v / depth.max(1e-12);
    // Rz(psi) Ry(alpha) (0,0,-1) = (-sin a cos psi, -sin a sin psi, -cos a).
    let alpha = -(-d.z).clamp(-1.0, 1.0).acos();
    let psi = d.y.atan2(d.x);
    RcmJoints {
        yaw_rad: psi,
        pitch_rad: alpha,
        depth_mm: depth,
    }
}

/// A point on the sphere of radius `r` about `centre` at polar angle `polar_rad` from +z and
/// azimuth `azimuth_rad` from +x: where the trocar sits on the sclera.
pub(crate) fn sphere_point(centre: &Point3, r: f64, polar_rad: f64, azimuth_rad: f64) -> Point3 {
    centre
        + Vec3::new(
            r * polar_rad.sin() * azimuth_rad.cos(),
            r * polar_rad.sin() * azimuth_rad.sin(),
            r * polar_rad.cos(),
        )
}

/// Signed distance from a point inside the eye to the retina sphere, mm (negative: beyond it).
pub(crate) fn retina_distance_mm(eye_centre: &Point3, retina_radius_mm: f64, p: &Point3) -> f64 {
    retina_radius_mm - (p - eye_centre).norm()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_kinematics_round_trips() {
        let trocar = sphere_point(&Point3::origin(), 12.0, 50f64.to_radians(), 3.0);
        for tip in [
            Point3::new(0.5, -1.0, -9.0),
            Point3::new(-2.0, 2.5, -8.0),
            Point3::new(0.0, 0.0, -10.5),
        ] {
            let j = rcm_joints(&trocar, &tip);
            let back = rcm_tip(&trocar, &j);
            assert!((back - tip).norm() < 1e-9, "{back} vs {tip}");
            assert!(j.depth_mm > 0.0);
        }
    }

    #[test]
    fn trocar_lies_on_the_sclera() {
        let c = Point3::new(0.1, 0.2, 0.0);
        let p = sphere_point(&c, 12.0, 0.9, 2.0);
        assert!(((p - c).norm() - 12.0).abs() < 1e-12);
        assert!(retina_distance_mm(&c, 11.0, &p) < 0.0);
        assert!((retina_distance_mm(&c, 11.0, &c) - 11.0).abs() < 1e-12);
    }
}
