//! The microscope camera: a pinhole with square pixels and a circular field stop.
//!
//! Conventions (used by every label and by the renderer):
//! - camera frame: +z along the optical axis (away from the lens), +x to the image's right,
//!   +y down the image;
//! - pixel coordinates `(u, v)`: origin at the top-left corner of the top-left pixel, `u` to the
//!   right, `v` down; pixel `(i, j)` covers `[i, i+1) x [j, j+1)`, so its centre is `(i+0.5, j+0.5)`.

use super::{Iso3, Point3, Vec3};

/// Intrinsics of a square pinhole camera, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Pinhole {
    /// Image side, pixels (frames are square).
    pub size_px: u32,
    /// Focal length, pixels.
    pub focal_px: f64,
    /// Principal point, pixels (the image centre).
    pub cx: f64,
    /// Principal point, pixels (the image centre).
    pub cy: f64,
}

impl Pinhole {
    /// Intrinsics from the full field-of-view angle across the image side (radians).
    pub(crate) fn from_fov(size_px: u32, fov_rad: f64) -> Self {
        let half = size_px as f64 / 2.0;
        Pinhole {
            size_px,
            focal_px: half / (fov_rad / 2.0).tan(),
            cx: half,
            cy: half,
        }
    }

    /// Projects a point given in the camera frame; `None` behind or on the lens plane.
    pub(crate) fn project_camera(&self, p: &Point3) -> Option<[f64; 2]> {
        if p.z <= 1e-9 {
            return None;
        }
        Some([
            self.cx + self.focal_px * p.x / p.z,
            self.cy + self.focal_px * p.y / p.z,
        ])
    }

    /// Unnormalised direction, camera frame, of the ray through pixel coordinates `(u, v)`.
    #[cfg(test)]
    pub(crate) fn ray_camera(&self, u: f64, v: f64) -> Vec3 {
        Vec3::new(
            (u - self.cx) / self.focal_px,
            (v - self.cy) / self.focal_px,
            1.0,
        )
    }

    /// The intrinsic matrix K.
    pub(crate) fn k(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::new(
            self.focal_px,
            0.0,
            self.cx,
            0.0,
            self.focal_px,
            self.cy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Radius of the circular field stop in pixels, given as a fraction of the half side.
    pub(crate) fn field_stop_radius_px(&self, field_stop_fraction: f64) -> f64 {
        field_stop_fraction * self.size_px as f64 / 2.0
    }
}

/// Where the microscope camera is: its frame in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CameraPose {
    /// Maps camera-frame coordinates to world coordinates, mm.
    pub world_from_camera: Iso3,
}

impl CameraPose {
    /// A camera at `position` looking straight down the world -z axis, image +x along world +x
    /// and image +y (down) along world -y: the microscope's home orientation.
    pub(crate) fn looking_down(position: Point3) -> Self {
        // Columns: camera x, y, z axes expressed in the world frame.
        let r = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let rot = nalgebra::UnitQuaternion::from_matrix(&r);
        CameraPose {
            world_from_camera: Iso3::from_parts(position.coords.into(), rot),
        }
    }

    /// The lens centre in the world, mm.
    pub(crate) fn position(&self) -> Point3 {
        Point3::from(self.world_from_camera.translation.vector)
    }

    /// Unit optical axis in the world frame.
    pub(crate) fn optical_axis(&self) -> Vec3 {
        self.world_from_camera.rotation * Vec3::z()
    }

    /// A world point in the camera frame.
    pub(crate) fn to_camera(self, p: &Point3) -> Point3 {
        self.world_from_camera.inverse_transform_point(p)
    }

    /// Projects a world point to pixel coordinates.
    pub(crate) fn project(&self, k: &Pinhole, p: &Point3) -> Option<[f64; 2]> {
        k.project_camera(&self.to_camera(p))
    }

    /// Whether a world point images inside the field stop (and in front of the lens).
    pub(crate) fn sees(&self, k: &Pinhole, field_stop_fraction: f64, p: &Point3) -> bool {
        match self.project(k, p) {
            Some([u, v]) => {
                let r = k.field_stop_radius_px(field_stop_fraction);
                (u - k.cx).powi(2) + (v - k.cy).powi(2) <= r * r
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_point_projects_to_image_centre() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(1.0, -2.0, 30.0));
        let [u, v] = cam.project(&k, &Point3::new(1.0, -2.0, -11.0)).unwrap();
        assert!((u - 64.0).abs() < 1e-9 && (v - 64.0).abs() < 1e-9);
    }

    #[test]
    fn world_x_is_image_right_and_world_y_is_image_up() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(0.0, 0.0, 30.0));
        let [u, _] = cam.project(&k, &Point3::new(1.0, 0.0, -11.0)).unwrap();
        let [_, v] = cam.project(&k, &Point3::new(0.0, 1.0, -11.0)).unwrap();
        assert!(u > 64.0, "world +x should image to the right");
        assert!(v < 64.0, "world +y should image upwards");
    }

    #[test]
    fn field_of_view_spans_the_image() {
        // A point at the edge of the field of view (half-angle off axis) lands on the border.
        let fov = 14f64.to_radians();
        let k = Pinhole::from_fov(128, fov);
        let d = 41.0;
        let p = Point3::new((fov / 2.0).tan() * d, 0.0, d);
        let [u, _] = k.project_camera(&p).unwrap();
        assert!((u - 128.0).abs() < 1e-9);
        let ray = k.ray_camera(u, 64.0);
        assert!((ray.x * d - p.x).abs() < 1e-9);
    }
}
