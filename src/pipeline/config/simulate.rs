//! The `simulate` stage's parameters: the episodes and their splits, the eye, the instrument
//! and its motion, the microscope and its actions, and the behaviour policy that records them.

use serde::{Deserialize, Serialize};

/// Fractions of the episodes that go to each split; whole episodes, in episode order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    pub train: f64,
    pub val: f64,
    pub test: f64,
}

impl Default for Splits {
    fn default() -> Self {
        Splits {
            train: 0.7,
            val: 0.15,
            test: 0.15,
        }
    }
}

/// Parameters of a `simulate` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateConfig {
    /// Number of episodes in all splits together.
    pub episodes: u32,
    /// Step limit of an episode (truncation), control steps.
    pub steps_per_episode: u32,
    #[serde(default)]
    pub splits: Splits,
    /// Control (and frame) rate of the microscope loop, Hz.
    #[serde(default = "d_control_hz")]
    pub control_hz: f64,
    /// Physics steps per control step.
    #[serde(default = "d_substeps")]
    pub physics_substeps: u32,
    #[serde(default)]
    pub eye: EyeConfig,
    #[serde(default)]
    pub instrument: InstrumentConfig,
    #[serde(default)]
    pub microscope: MicroscopeConfig,
    #[serde(default)]
    pub behaviour: BehaviourConfig,
}

fn d_control_hz() -> f64 {
    10.0
}
fn d_substeps() -> u32 {
    8
}

impl SimulateConfig {
    /// `episodes` episodes of at most `steps_per_episode` control steps, every other parameter
    /// at the default a pipeline file gets when it leaves it out.
    pub fn with_defaults(episodes: u32, steps_per_episode: u32) -> Self {
        SimulateConfig {
            episodes,
            steps_per_episode,
            splits: Splits::default(),
            control_hz: d_control_hz(),
            physics_substeps: d_substeps(),
            eye: EyeConfig::default(),
            instrument: InstrumentConfig::default(),
            microscope: MicroscopeConfig::default(),
            behaviour: BehaviourConfig::default(),
        }
    }
}

/// The eye globe and the patient's slow eye motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EyeConfig {
    /// Outer radius of the globe (sclera), mm. Adult eyes: about 12.
    pub radius_mm: f64,
    /// Thickness of sclera + choroid, mm: the retina is the sphere of radius
    /// `radius_mm - wall_thickness_mm`.
    pub wall_thickness_mm: f64,
    /// Standard deviation of the slow drift of the globe in the retina plane, mm (0 = still).
    pub motion_mm: f64,
    /// Time constant of that drift, s.
    pub motion_time_constant_s: f64,
}

impl Default for EyeConfig {
    fn default() -> Self {
        EyeConfig {
            radius_mm: 12.0,
            wall_thickness_mm: 1.0,
            motion_mm: 0.0,
            motion_time_constant_s: 4.0,
        }
    }
}

/// The instrument, its trocar and its random 3-D motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InstrumentConfig {
    /// Shaft diameter, mm (23 G: 0.6).
    pub shaft_diameter_mm: f64,
    /// Diameter of the circular marker disc, mm.
    pub marker_diameter_mm: f64,
    /// Distance from the tip up the shaft to the marker's centre, mm.
    pub marker_offset_mm: f64,
    /// Polar angle of the trocar from the anterior pole (+z), degrees (pars plana: ~50).
    pub trocar_polar_deg: f64,
    /// Range of the trocar's azimuth about the optical axis, degrees, drawn per episode.
    pub trocar_azimuth_deg: [f64; 2],
    /// Radius of the region of the retina plane the tip wanders in, around the pole, mm.
    pub workspace_radius_mm: f64,
    /// Range of the marker's height above the retina, mm.
    pub marker_height_mm: [f64; 2],
    /// RMS speed of the smooth wander (Ornstein-Uhlenbeck velocity), mm/s, drawn per episode.
    pub wander_speed_mm_s: [f64; 2],
    /// Correlation time of the wander velocity, s.
    pub wander_time_constant_s: f64,
    /// Physiological tremor frequency range, Hz.
    pub tremor_hz: [f64; 2],
    /// Tremor amplitude range, mm (tens of micrometres).
    pub tremor_amplitude_mm: [f64; 2],
    /// Mean rate of quick repositioning moves, per second.
    pub quick_move_rate_hz: f64,
    /// Range of the length of a quick move, mm.
    pub quick_move_distance_mm: [f64; 2],
    /// Duration of a quick move, s.
    pub quick_move_duration_s: f64,
    /// Tip-to-retina distance below which the tip counts as touching the retina, mm.
    pub contact_distance_mm: f64,
}

impl Default for InstrumentConfig {
    fn default() -> Self {
        InstrumentConfig {
            shaft_diameter_mm: 0.6,
            marker_diameter_mm: 1.2,
            marker_offset_mm: 1.5,
            trocar_polar_deg: 50.0,
            trocar_azimuth_deg: [150.0, 210.0],
            workspace_radius_mm: 3.0,
            marker_height_mm: [1.5, 3.5],
            wander_speed_mm_s: [0.4, 1.0],
            wander_time_constant_s: 1.0,
            tremor_hz: [8.0, 12.0],
            tremor_amplitude_mm: [0.01, 0.04],
            quick_move_rate_hz: 0.1,
            quick_move_distance_mm: [1.0, 2.0],
            quick_move_duration_s: 0.3,
            contact_distance_mm: 0.05,
        }
    }
}

/// The microscope on its robot arm, and the discrete actions that move its field of view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MicroscopeConfig {
    /// Distance from the (effective) lens centre to the retina plane at home, mm.
    pub working_distance_mm: f64,
    /// Full field-of-view angle across the image side, degrees.
    pub field_of_view_deg: f64,
    /// Radius of the circular field stop as a fraction of the half image side, (0, 1].
    pub field_stop_fraction: f64,
    /// How far one action moves the field of view in the retina plane, mm.
    pub action_step_mm: f64,
    /// Adds a fifth action, `stay`, to the paper's four.
    pub stay_action: bool,
    /// Travel limit of each of the arm's two translation joints from home, mm.
    pub joint_travel_mm: f64,
    /// Natural frequency of the arm's joint position servos, Hz.
    pub servo_hz: f64,
}

impl Default for MicroscopeConfig {
    fn default() -> Self {
        MicroscopeConfig {
            working_distance_mm: 40.0,
            field_of_view_deg: 14.0,
            field_stop_fraction: 0.95,
            action_step_mm: 0.3,
            stay_action: false,
            joint_travel_mm: 8.0,
            servo_hz: 6.0,
        }
    }
}

/// The policy that drives the microscope while a dataset is recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BehaviourConfig {
    pub policy: BehaviourPolicy,
    /// Share of steps on which a uniformly random action replaces the policy's, [0, 1].
    pub random_fraction: f64,
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            policy: BehaviourPolicy::Oracle,
            random_fraction: 0.2,
        }
    }
}

/// Behaviour policies available while recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BehaviourPolicy {
    /// The oracle action (see `scene::oracle`).
    Oracle,
    /// Uniformly random actions.
    Random,
}

impl MicroscopeConfig {
    /// Radius of the field stop's footprint on the retina plane at the working distance, mm:
    /// how far from the field-of-view centre a marker can be and still be seen.
    pub(crate) fn field_stop_radius_mm(&self) -> f64 {
        self.working_distance_mm
            * (self.field_of_view_deg.to_radians() / 2.0).tan()
            * self.field_stop_fraction
    }
}
