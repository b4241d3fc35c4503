//! The rows fovea writes: one [`StateRecord`] per simulated step (the `simulate` stage's
//! trajectories) and one [`FrameRecord`] per rendered frame (the `render` stage's datasets,
//! which repeat the state columns and add the image and the pixel labels).
//!
//! Transition convention: row `t` holds the observation at step `t`, the `action` taken from it,
//! the `reward` received after that action (Eq. 8, measured at step `t+1`) and whether the
//! episode `terminated` (marker left the field of view) or was `truncated` (step limit) by it.
//! The next observation is row `(episode, step + 1)`. The final row of an episode is the last
//! observation: its `action` and `reward` are null.

/// Which split an episode belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The split's name as written in the `split` column and in file names.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    pub(crate) fn from_name(s: &str) -> Option<Split> {
        Split::ALL.into_iter().find(|x| x.name() == s)
    }
}

/// Per-episode draws of the scene's randomisation, constant within an episode.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SceneParams {
    /// Azimuth of the trocar about the optical axis, rad.
    pub trocar_azimuth_rad: f64,
    /// Tremor frequency, Hz.
    pub tremor_hz: f64,
    /// Tremor amplitude, mm.
    pub tremor_amplitude_mm: f64,
    /// RMS speed of the tip's smooth wander, mm/s.
    pub wander_speed_mm_s: f64,
}

/// One simulated step: the scene state and the transition taken from it.
#[derive(Debug, Clone, PartialEq)]
pub struct StateRecord {
    pub episode: u32,
    pub step: u32,
    /// Time since the episode started, s.
    pub time_s: f64,
    pub split: Split,
    /// Marker disc centre, world frame, mm.
    pub marker_mm: [f64; 3],
    /// Instrument tip, world frame, mm.
    pub tip_mm: [f64; 3],
    /// Instrument tip in the camera frame (x right, y down, z along the optical axis), mm.
    pub tip_camera_mm: [f64; 3],
    /// Unit vector along the shaft from the tip towards the trocar.
    pub shaft_axis: [f64; 3],
    /// The trocar (remote centre of motion), world frame, mm.
    pub trocar_mm: [f64; 3],
    /// Centre of the eye globe, world frame, mm (moves with the patient's eye motion).
    pub eye_centre_mm: [f64; 3],
    /// Length of shaft inside the eye, trocar to tip, mm.
    pub insertion_depth_mm: f64,
    /// Distance from the tip to the retina sphere, mm (negative: through it).
    pub tip_retina_distance_mm: f64,
    /// Whether the tip touched the retina during the step that led here.
    pub retina_contact: bool,
    /// Camera (lens centre) position, world frame, mm.
    pub camera_mm: [f64; 3],
    /// Camera orientation, world-from-camera unit quaternion `[w, x, y, z]`.
    pub camera_quat: [f64; 4],
    /// The arm's four active joints: x and y translation (mm), focus translation (mm) and tilt
    /// (rad), as measured in the simulation.
    pub arm_joints: [f64; 4],
    /// Where the optical axis meets the retina plane (Eq. 8's `p_arm`), mm.
    pub fov_centre_mm: [f64; 2],
    /// Eq. 8 distance between the marker centre and `fov_centre_mm` in the retina plane, mm.
    pub centring_error_mm: f64,
    /// Whether the marker centre images inside the field stop.
    pub marker_visible: bool,
    /// Index of the action taken from this state (null on an episode's last row).
    pub action: Option<u8>,
    /// Whether that action was a random (exploration) draw rather than the behaviour policy's.
    pub action_random: Option<bool>,
    /// Reward of Eq. 8 received after the action (null on an episode's last row).
    pub reward: Option<f64>,
    /// The action ended the episode because the marker left the field of view.
    pub terminated: bool,
    /// The action ended the episode at its step limit.
    pub truncated: bool,
    /// The oracle's action for this state (see `scene::oracle`).
    pub oracle_action: u8,
    pub params: SceneParams,
}

/// Per-frame draws of the renderer's randomisation (drawn per episode, drifting per frame).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LookParams {
    /// Seed of the episode's procedural fundus (vessels, optic disc).
    pub fundus_seed: u64,
    /// Endo-illuminator spot centre in the retina plane relative to the posterior pole (it moves
    /// with the eye), mm.
    pub light_spot_x_mm: f64,
    pub light_spot_y_mm: f64,
    /// Spot radius, mm.
    pub light_spot_radius_mm: f64,
    /// Spot peak intensity, relative.
    pub light_intensity: f64,
    /// Colour temperature, K.
    pub light_colour_temperature_k: f64,
    /// Ambient level, relative.
    pub light_ambient: f64,
    /// Darkness of the instrument's shadow, [0, 1].
    pub shadow_strength: f64,
    /// Sensor noise standard deviation, grey levels.
    pub noise_sigma: f64,
    /// Focal plane height above the retina, mm.
    pub focus_height_mm: f64,
}

/// Where the marker images, pixels (origin top-left corner, u right, v down). Fields are NaN
/// when undefined (the marker behind the lens plane, or the disc seen exactly edge-on).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PixelLabels {
    /// Projection of the marker disc's centre.
    pub marker_u_px: f64,
    pub marker_v_px: f64,
    /// Centre of the marker's image ellipse (differs from the projected centre by perspective).
    pub ellipse_u_px: f64,
    pub ellipse_v_px: f64,
    /// Full long and short axis lengths of the ellipse, px.
    pub ellipse_major_px: f64,
    pub ellipse_minor_px: f64,
    /// Angle of the long axis from the +u axis towards +v, rad, in (-pi/2, pi/2].
    pub ellipse_angle_rad: f64,
}

/// One rendered frame: the state, the image and the labels in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub state: StateRecord,
    /// The frame as PNG bytes (RGB, 8 bit).
    pub png: Vec<u8>,
    /// Frame side, pixels.
    pub resolution: u32,
    pub pixels: PixelLabels,
    pub look: LookParams,
}

/// File-level metadata written into every Parquet file's key-value metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetMeta {
    pub pipeline: String,
    pub stage: String,
    pub seed: u64,
    /// Hex BLAKE3 of the canonical resolved pipeline configuration.
    pub config_hash: String,
    pub fovea_version: String,
    /// Names of the action indices, in order.
    pub action_names: Vec<String>,
}

/// Version of the column layout; bump on any change to the columns.
pub const SCHEMA_VERSION: u32 = 1;

/// The rows of each episode, in file order: a split file holds whole episodes, each as one
/// consecutive run of rows in step order, so an episode is a maximal run of equal `episode`.
pub(crate) fn episode_ranges<T>(
    rows: &[T],
    episode: impl Fn(&T) -> u32,
) -> Vec<std::ops::Range<usize>> {
    let mut out: Vec<std::ops::Range<usize>> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match out.last_mut() {
            Some(run) if episode(&rows[run.start]) == episode(r) => run.end = i + 1,
            _ => out.push(i..i + 1),
        }
    }
    out
}

/// [`episode_ranges`] as slices.
pub(crate) fn episodes<T>(rows: &[T], episode: impl Fn(&T) -> u32) -> Vec<&[T]> {
    episode_ranges(rows, episode)
        .into_iter()
        .map(|r| &rows[r])
        .collect()
}

#[cfg(test)]
mod episode_tests {
    use super::*;

    #[test]
    fn episodes_are_maximal_runs() {
        let rows = [3u32, 3, 5, 5, 5, 3];
        assert_eq!(episode_ranges(&rows, |r| *r), [0..2, 2..5, 5..6]);
        assert_eq!(episodes(&rows, |r| *r)[1], [5, 5, 5]);
        assert!(episodes(&[] as &[u32], |r| *r).is_empty());
    }
}
