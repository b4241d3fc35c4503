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
    /// Mean rate of saccades, per second (Poisson, with a dead time of one saccade's duration);
    /// 0 = none, the default. Under local (topical, sub-Tenon) or an incomplete peribulbar
    /// block the patient's eye still makes sudden small rotations that carry the retina, and
    /// the instrument in its trocar, across the view. How often is not well measured; an eye
    /// that views freely makes about three a second, a blocked one far fewer, so 0.1-1 Hz
    /// spans rare to frequent (the rule's ceiling, 5 Hz, is above any fixating eye).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub saccade_rate_hz: f64,
    /// Range of a saccade's displacement of the globe in the retina plane, mm, drawn per
    /// saccade. 0.2-1 mm is 0.7-3.5 degrees of rotation (one degree is about 0.29 mm on the
    /// retina): the small saccades an eye under a block still makes. Left out when it is the
    /// default.
    #[serde(
        default = "d_saccade_amplitude_mm",
        skip_serializing_if = "is_default_saccade_amplitude_mm"
    )]
    pub saccade_amplitude_mm: [f64; 2],
    /// Duration of a saccade, s (minimum-jerk profile). The main sequence gives about
    /// 21 ms + 2.2 ms per degree, 23-29 ms for 0.7-3.5 degrees; 50 ms, the default, is the slow
    /// end, as an eye under a block moves sluggishly. Either way the move is over within one
    /// 100 ms control step. Left out when it is the default.
    #[serde(
        default = "d_saccade_duration_s",
        skip_serializing_if = "is_default_saccade_duration_s"
    )]
    pub saccade_duration_s: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}
fn d_saccade_amplitude_mm() -> [f64; 2] {
    [0.2, 1.0]
}
fn is_default_saccade_amplitude_mm(x: &[f64; 2]) -> bool {
    *x == d_saccade_amplitude_mm()
}
fn d_saccade_duration_s() -> f64 {
    0.05
}
fn is_default_saccade_duration_s(x: &f64) -> bool {
    *x == d_saccade_duration_s()
}

impl Default for EyeConfig {
    fn default() -> Self {
        EyeConfig {
            radius_mm: 12.0,
            wall_thickness_mm: 1.0,
            motion_mm: 0.0,
            motion_time_constant_s: 4.0,
            saccade_rate_hz: 0.0,
            saccade_amplitude_mm: d_saccade_amplitude_mm(),
            saccade_duration_s: d_saccade_duration_s(),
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
    /// Range of the marker's distance from the view's centre when an episode starts, as a
    /// fraction of the field stop's radius in the image (so under 1 the marker starts in view
    /// at any height), drawn per episode with a uniform direction; the arm starts displaced,
    /// at rest. Absent (the default): the marker starts centred, as paper 3.4 starts every
    /// episode. Surgery often begins a tracking phase this way: an instrument brought in from
    /// the periphery, or the view left behind by a quick move or a saccade, puts the marker
    /// near the edge of the view; 0.5-0.9 covers mid-field to nearly at the stop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_offset_fraction: Option<[f64; 2]>,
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
            start_offset_fraction: None,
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
    /// Control latency, control steps: a move commanded at one step takes effect this many
    /// steps later (0, the default: at once, as in the paper). Camera exposure, image
    /// processing and the robot's actuation add up to 50-200 ms in real microscope and robot
    /// loops, 1-2 steps at 10 Hz. An episode starts with nothing pending, so its first
    /// `latency_steps` steps move nothing (see `scene::latency`).
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    pub latency_steps: u32,
}

fn is_zero_steps(x: &u32) -> bool {
    *x == 0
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
            latency_steps: 0,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The scene conditions' keys (block, field), each off by default.
    const CONDITION_KEYS: [(&str, &str); 5] = [
        ("eye", "saccade_rate_hz"),
        ("eye", "saccade_amplitude_mm"),
        ("eye", "saccade_duration_s"),
        ("instrument", "start_offset_fraction"),
        ("microscope", "latency_steps"),
    ];

    #[test]
    fn conditions_left_off_are_absent_from_the_serialized_config() {
        let json = serde_json::to_value(SimulateConfig::with_defaults(10, 5)).unwrap();
        let text = json.to_string();
        for (_, key) in CONDITION_KEYS {
            assert!(!text.contains(key), "{key} in {text}");
        }
        // Read back, the file means the same scene.
        let back: SimulateConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back, SimulateConfig::with_defaults(10, 5));
    }

    #[test]
    fn conditions_switched_on_are_written_and_read_back() {
        let mut c = SimulateConfig::with_defaults(10, 5);
        c.eye.saccade_rate_hz = 0.5;
        c.eye.saccade_amplitude_mm = [0.3, 0.6];
        c.eye.saccade_duration_s = 0.04;
        c.instrument.start_offset_fraction = Some([0.6, 0.9]);
        c.microscope.latency_steps = 2;
        let json = serde_json::to_value(&c).unwrap();
        for (block, key) in CONDITION_KEYS {
            assert!(
                json[block].get(key).is_some(),
                "{block}.{key} missing from {json}"
            );
        }
        let back: SimulateConfig = serde_json::from_value(json).unwrap();
        assert_eq!(back, c);
    }
}
