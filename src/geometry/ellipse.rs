//! Exact perspective projection of the circular marker disc to its image ellipse.
//!
//! A circle in a plane is mapped to the image by a plane-to-plane homography, and a homography
//! maps conics to conics, so the image of the disc is exactly an ellipse (as long as the whole
//! disc lies in front of the lens). With the disc's centre `c` and two orthonormal vectors
//! `e1, e2` spanning its plane (camera frame), the rim is `c + r (cos t e1 + sin t e2)`, i.e.
//! `H (cos t, sin t, 1)` with `H = K [r e1, r e2, c]`. The unit circle is the conic
//! `Q0 = diag(1, 1, -1)`, so the image conic is `C = H^-T Q0 H^-1`. Note that the ellipse's
//! centre is *not* the projection of the disc's centre (perspective shifts it slightly): the
//! labels carry both.

use super::{CameraPose, Pinhole, Point3, Vec3};
use nalgebra::{Matrix3, Vector3};

/// The image of the marker disc: an ellipse in pixel coordinates (origin at the top-left
/// corner, `u` right, `v` down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Ellipse {
    /// Centre of the ellipse `(u, v)`, px.
    pub centre: [f64; 2],
    /// Half the long axis, px.
    pub semi_major: f64,
    /// Half the short axis, px.
    pub semi_minor: f64,
    /// Angle of the long axis from +u towards +v, rad, in (-pi/2, pi/2].
    pub angle_rad: f64,
    /// The conic `C` with `(u, v, 1) C (u, v, 1)^T = 0` on the rim, scaled so that it is
    /// negative inside the ellipse (and of unit Frobenius norm in its 2x2 quadratic block).
    pub conic: Matrix3<f64>,
}

impl Ellipse {
    /// The conic's value at `(u, v)`: negative inside, zero on the rim, positive outside.
    pub(crate) fn conic_value(&self, u: f64, v: f64) -> f64 {
        let x = Vector3::new(u, v, 1.0);
        x.dot(&(self.conic * x))
    }

    /// Approximate signed distance from `(u, v)` to the rim, px (negative inside): the first
    /// order estimate `f / |grad f|`, exact on the rim and accurate to a fraction of a pixel
    /// within a pixel or two of it, which is all anti-aliasing needs. Further inside it is
    /// only indicative, but stays negative; at the exact centre, where the gradient vanishes,
    /// it returns `-semi_minor`. (The Sampson distance, by which `ellipse_fit` weighs points.)
    pub(crate) fn inside_distance_px(&self, u: f64, v: f64) -> f64 {
        let c = &self.conic;
        let f = self.conic_value(u, v);
        let gu = 2.0 * (c[(0, 0)] * u + c[(0, 1)] * v + c[(0, 2)]);
        let gv = 2.0 * (c[(1, 0)] * u + c[(1, 1)] * v + c[(1, 2)]);
        let g = (gu * gu + gv * gv).sqrt();
        if g > 1e-12 {
            f / g
        } else {
            -self.semi_minor
        }
    }
}

/// Projects a circular disc (world frame: `centre`, unit-or-not `normal`, `radius_mm`) through
/// the camera to its exact image ellipse.
///
/// Returns `None` when part of the disc is behind (or on) the lens plane, when it is seen
/// exactly edge-on, or when the result is otherwise degenerate (zero radius, non-finite input).
pub(crate) fn project_disc(
    k: &Pinhole,
    cam: &CameraPose,
    centre: &Point3,
    normal: &Vec3,
    radius_mm: f64,
) -> Option<Ellipse> {
    let n_norm = normal.norm();
    // Written to reject NaN as well as non-positive values.
    if radius_mm.is_nan()
        || radius_mm <= 0.0
        || n_norm.is_nan()
        || n_norm <= 1e-12
        || n_norm.is_infinite()
    {
        return None;
    }
    let c = cam.to_camera(centre).coords;
    let n = cam
        .world_from_camera
        .rotation
        .inverse_transform_vector(&(normal / n_norm));
    // Nearest point of the rim to the lens plane: c.z - r * |z-axis component in the plane|.
    let in_plane_z = (1.0 - n.z * n.z).max(0.0).sqrt();
    if c.z - radius_mm * in_plane_z <= 1e-9 {
        return None;
    }
    // Edge-on: the viewing direction lies in the disc's plane (det H = f^2 r^2 n.c).
    if n.dot(&c).abs() <= 1e-9 * c.norm() {
        return None;
    }
    let (e1, e2) = plane_basis(&n);
    let h = k.k() * Matrix3::from_columns(&[e1 * radius_mm, e2 * radius_mm, c]);
    let h_inv = h.try_inverse()?;
    let q0 = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
    let conic = h_inv.transpose() * q0 * h_inv;
    from_conic(&conic)
}

/// Two orthonormal vectors spanning the plane with unit normal `n`.
fn plane_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    // Cross with the axis least aligned with n, for conditioning.
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = n.cross(&a).normalize();
    let e2 = n.cross(&e1);
    (e1, e2)
}

/// Ellipse parameters of a symmetric conic matrix; `None` unless it is a real ellipse.
pub(crate) fn from_conic(conic: &Matrix3<f64>) -> Option<Ellipse> {
    let sym = (conic + conic.transpose()) * 0.5;
    let (p, q, s) = (sym[(0, 0)], sym[(0, 1)], sym[(1, 1)]);
    let scale = (p * p + 2.0 * q * q + s * s).sqrt();
    if !scale.is_finite() || scale <= 0.0 {
        return None;
    }
    // A real ellipse has a definite quadratic block; choose the sign that makes it positive
    // definite, so that the inside (around the centre) is negative.
    let det = p * s - q * q;
    if det.is_nan() || det <= 0.0 {
        return None;
    }
    let sign = if p > 0.0 { 1.0 } else { -1.0 };
    let m = sym * (sign / scale);
    let (p, q, s) = (m[(0, 0)], m[(0, 1)], m[(1, 1)]);
    let (d0, d1, g) = (m[(0, 2)], m[(1, 2)], m[(2, 2)]);
    let det = p * s - q * q;
    // Centre: solve [[p, q], [q, s]] x = -d.
    let u0 = (-d0 * s + d1 * q) / det;
    let v0 = (-d1 * p + d0 * q) / det;
    // Value at the centre; the ellipse is (x - x0)^T A (x - x0) = -k.
    let kc = g + d0 * u0 + d1 * v0;
    if kc.is_nan() || kc >= 0.0 {
        return None;
    }
    let mean = 0.5 * (p + s);
    let half_diff = (0.25 * (p - s) * (p - s) + q * q).sqrt();
    let (l_small, l_large) = (mean - half_diff, mean + half_diff);
    if l_small.is_nan() || l_small <= 0.0 {
        return None;
    }
    let semi_major = (-kc / l_small).sqrt();
    let semi_minor = (-kc / l_large).sqrt();
    // The long axis is the eigenvector of the smaller eigenvalue, i.e. of the larger
    // eigenvalue of -A: angle 0.5 * atan2(-2q, s - p).
    let mut angle = 0.5 * (-2.0 * q).atan2(s - p);
    if angle <= -std::f64::consts::FRAC_PI_2 {
        angle += std::f64::consts::PI;
    }
    if angle > std::f64::consts::FRAC_PI_2 {
        angle -= std::f64::consts::PI;
    }
    if !(semi_major.is_finite() && semi_minor.is_finite() && u0.is_finite() && v0.is_finite()) {
        return None;
    }
    Some(Ellipse {
        centre: [u0, v0],
        semi_major,
        semi_minor,
        angle_rad: angle,
        conic: m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, TAU};

    const Z: f64 = 38.0;

    fn setup() -> (Pinhole, CameraPose) {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        (k, CameraPose::looking_down(Point3::new(0.0, 0.0, Z)))
    }

    /// Normal of a disc facing the camera (+z), tilted by `angle` about the world `axis`.
    fn tilted(axis: Vec3, angle: f64) -> Vec3 {
        nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
            * Vec3::z()
    }

    #[test]
    fn facing_disc_is_a_circle_of_radius_f_r_over_z() {
        let (k, cam) = setup();
        let r = 0.6;
        let e = project_disc(&k, &cam, &Point3::origin(), &Vec3::z(), r).unwrap();
        let expect = k.focal_px * r / Z;
        assert!(
            (e.semi_major - expect).abs() < 1e-9,
            "{} vs {expect}",
            e.semi_major
        );
        assert!((e.semi_minor - expect).abs() < 1e-9);
        assert!((e.centre[0] - 64.0).abs() < 1e-9 && (e.centre[1] - 64.0).abs() < 1e-9);
    }

    #[test]
    fn tilt_keeps_long_axis_and_shrinks_short_axis_by_cos() {
        let (k, cam) = setup();
        let r = 0.6;
        let circle = k.focal_px * r / Z;
        for deg in [10.0f64, 30.0, 50.0, 70.0] {
            let t = deg.to_radians();
            for axis in [Vec3::x(), Vec3::y(), Vec3::new(1.0, 1.0, 0.0)] {
                let e = project_disc(&k, &cam, &Point3::origin(), &tilted(axis, t), r).unwrap();
                assert!(
                    (e.semi_major / circle - 1.0).abs() < 0.01,
                    "{deg} {}",
                    e.semi_major
                );
                let ratio = e.semi_minor / e.semi_major;
                assert!(
                    (ratio - t.cos()).abs() < 0.01,
                    "{deg}: {ratio} vs {}",
                    t.cos()
                );
            }
        }
    }

    #[test]
    fn angle_follows_the_tilt_axis() {
        let (k, cam) = setup();
        // Tilt about world x foreshortens world y (image v): the long axis lies along u.
        let ex = project_disc(&k, &cam, &Point3::origin(), &tilted(Vec3::x(), 0.6), 0.6).unwrap();
        assert!(ex.angle_rad.abs() < 1e-6, "{}", ex.angle_rad);
        // Tilt about world y foreshortens u: the long axis lies along v.
        let ey = project_disc(&k, &cam, &Point3::origin(), &tilted(Vec3::y(), 0.6), 0.6).unwrap();
        assert!((ey.angle_rad - FRAC_PI_2).abs() < 1e-6, "{}", ey.angle_rad);
        // Tilt about world (1, 1): world y is image -v, so that axis images along (1, -1) in
        // (u, v), and the long axis lies along it: -45 degrees.
        let diag = Vec3::new(1.0, 1.0, 0.0);
        let ed = project_disc(&k, &cam, &Point3::origin(), &tilted(diag, 0.6), 0.6).unwrap();
        assert!(
            (ed.angle_rad + FRAC_PI_2 / 2.0).abs() < 1e-3,
            "{}",
            ed.angle_rad
        );
    }

    #[test]
    fn rim_points_lie_on_the_conic_and_centre_is_near_projected_centre() {
        let (k, cam) = setup();
        let centre = Point3::new(2.0, -1.5, 1.0);
        let normal = tilted(Vec3::new(0.3, -1.0, 0.0), 0.9);
        let r = 0.6;
        let e = project_disc(&k, &cam, &centre, &normal, r).unwrap();
        let nu = normal.normalize();
        let (e1, e2) = plane_basis(&nu);
        for i in 0..24 {
            let t = TAU * i as f64 / 24.0;
            let p = centre + r * (t.cos() * e1 + t.sin() * e2);
            let [u, v] = cam.project(&k, &p).unwrap();
            assert!(
                e.inside_distance_px(u, v).abs() < 1e-6,
                "rim point off by {}",
                { e.inside_distance_px(u, v) }
            );
            let q = centre + 0.5 * r * (t.cos() * e1 + t.sin() * e2);
            let [u, v] = cam.project(&k, &q).unwrap();
            assert!(e.inside_distance_px(u, v) < 0.0);
        }
        let [pu, pv] = cam.project(&k, &centre).unwrap();
        let shift = ((e.centre[0] - pu).powi(2) + (e.centre[1] - pv).powi(2)).sqrt();
        assert!(
            shift < 0.2 && shift > 0.0,
            "ellipse centre shifted by {shift} px"
        );
        // Signed distance is about one pixel one pixel outside the rim along u.
        let e0 = project_disc(&k, &cam, &Point3::origin(), &Vec3::z(), r).unwrap();
        let d = e0.inside_distance_px(64.0 + e0.semi_major + 1.0, 64.0);
        // First order: (rho^2 - R^2) / (2 rho) = 1 - 1 / (2R + 2) at rho = R + 1.
        let expect = 1.0 - 1.0 / (2.0 * e0.semi_major + 2.0);
        assert!((d - expect).abs() < 1e-9, "{d} vs {expect}");
        assert!(e0.inside_distance_px(64.0, 64.0) < -e0.semi_minor * 0.4);
    }

    #[test]
    fn behind_or_edge_on_or_degenerate_is_none() {
        let (k, cam) = setup();
        let behind = Point3::new(0.0, 0.0, Z + 5.0);
        assert!(project_disc(&k, &cam, &behind, &Vec3::z(), 0.6).is_none());
        // Straddling the lens plane.
        let straddle = Point3::new(0.0, 0.0, Z - 0.1);
        assert!(project_disc(&k, &cam, &straddle, &Vec3::x(), 0.6).is_none());
        // Edge-on: the disc's plane contains the line of sight to its centre.
        assert!(project_disc(&k, &cam, &Point3::origin(), &Vec3::x(), 0.6).is_none());
        assert!(project_disc(&k, &cam, &Point3::origin(), &Vec3::zeros(), 0.6).is_none());
        assert!(project_disc(&k, &cam, &Point3::origin(), &Vec3::z(), 0.0).is_none());
    }
}
