//! Pure geometry of the surgical scene: the microscope's pinhole camera, the projection of the
//! circular marker to its image ellipse (and the fit of an ellipse to points on its rim), and
//! the retina plane on which Eq. 8 measures distance.
//!
//! Everything here is a pure function of its arguments (no simulator, no RNG), in millimetres
//! and radians, so it is unit-tested on its own. Scalars are `f64`; rapier's `f32` appears only
//! inside `scene::physics`.

pub(crate) mod camera;
pub(crate) mod ellipse;
pub(crate) mod ellipse_fit;

pub(crate) use camera::{CameraPose, Pinhole};
pub(crate) use ellipse::{project_disc, Ellipse};

/// A point or direction in the world frame, millimetres. World frame: origin at the centre of
/// the eye globe, +z towards the microscope (anterior), x and y spanning the retina plane.
pub(crate) type Vec3 = nalgebra::Vector3<f64>;
/// A point in the world frame, millimetres.
pub(crate) type Point3 = nalgebra::Point3<f64>;
/// A rigid transform, millimetres and radians.
pub(crate) type Iso3 = nalgebra::Isometry3<f64>;

/// The plane tangent to the retina at the posterior pole, `z = -retina_radius_mm`. Eq. 8's two
/// points (marker centre and optical-axis hit) are compared here, in (x, y) millimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RetinaPlane {
    /// Height of the plane in the world frame, mm (negative: posterior).
    pub z_mm: f64,
}

impl RetinaPlane {
    /// Orthogonal projection of a world point onto the plane, as (x, y) mm.
    pub(crate) fn project(&self, p: &Point3) -> [f64; 2] {
        [p.x, p.y]
    }

    /// Where a ray (origin, direction) meets the plane, as (x, y) mm; `None` if it runs
    /// parallel to the plane or points away from it.
    pub(crate) fn intersect_ray(&self, origin: &Point3, dir: &Vec3) -> Option<[f64; 2]> {
        if dir.z.abs() < 1e-12 {
            return None;
        }
        let t = (self.z_mm - origin.z) / dir.z;
        if t <= 0.0 {
            return None;
        }
        Some([origin.x + t * dir.x, origin.y + t * dir.y])
    }
}

/// Euclidean distance between two points of the retina plane, mm.
pub(crate) fn plane_distance_mm(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_meets_retina_plane_below_camera() {
        let plane = RetinaPlane { z_mm: -11.0 };
        let hit = plane
            .intersect_ray(&Point3::new(1.0, 2.0, 20.0), &Vec3::new(0.0, 0.0, -1.0))
            .unwrap();
        assert_eq!(hit, [1.0, 2.0]);
        assert!(plane
            .intersect_ray(&Point3::new(0.0, 0.0, 20.0), &Vec3::new(0.0, 0.0, 1.0))
            .is_none());
    }

    #[test]
    fn plane_distance_is_euclidean() {
        assert!((plane_distance_mm([0.0, 0.0], [3.0, 4.0]) - 5.0).abs() < 1e-12);
    }
}
