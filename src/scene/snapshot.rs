//! What the scene looks like at one instant: everything the renderer and the labels need, and
//! nothing about how the simulator got there.

use crate::geometry::{CameraPose, Point3, RetinaPlane, Vec3};

/// The scene's geometric state at one frame, world frame, millimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SceneSnapshot {
    /// Time since the episode started, s.
    pub time_s: f64,
    /// The microscope camera's pose (from the simulated arm).
    pub camera: CameraPose,
    /// How far the arm's focus joint has moved the focal plane from its home height, mm
    /// (0 at home). The renderer adds it to the episode's drawn focal-plane height above the
    /// retina (`LookParams::focus_height_mm` reports the sum).
    pub focus_height_mm: f64,
    /// Centre of the eye globe (moves with the patient's eye motion), mm.
    pub eye_centre_mm: Point3,
    /// Radius of the retina sphere (inner surface of the eye wall), mm.
    pub retina_radius_mm: f64,
    /// The trocar: the remote centre of motion the shaft pivots about, on the sclera.
    pub trocar_mm: Point3,
    /// The instrument tip.
    pub tip_mm: Point3,
    /// Unit vector along the shaft, from the tip towards the trocar (the marker disc's normal).
    pub shaft_axis: Vec3,
    /// Centre of the circular marker disc (on the shaft axis, near the tip).
    pub marker_centre_mm: Point3,
    /// Radius of the marker disc, mm.
    pub marker_radius_mm: f64,
    /// Radius of the shaft, mm.
    pub shaft_radius_mm: f64,
}

impl SceneSnapshot {
    /// The plane tangent to the retina at the posterior pole.
    pub(crate) fn retina_plane(&self) -> RetinaPlane {
        RetinaPlane {
            z_mm: self.eye_centre_mm.z - self.retina_radius_mm,
        }
    }
}
