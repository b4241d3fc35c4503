//! The pipeline file's schema: what a researcher may write in `pipelines/*.yaml`.
//!
//! Every struct denies unknown fields so that a typo is an error, not a silently ignored
//! setting. Defaults are physically plausible for vitreoretinal surgery; ranges are
//! `[low, high]` pairs from which each episode draws uniformly. Checking values (ranges,
//! positivity, split fractions, stage graph) is `pipeline::validate`'s job, not serde's.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A whole pipeline file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Names the output folders `datasets/<name>/` and `reports/<name>/`.
    pub name: String,
    /// Root of every random draw in the run.
    pub seed: u64,
    /// Worker threads for episode-parallel stages.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// Named stages, run in dependency order.
    pub stages: BTreeMap<String, StageConfig>,
}

fn default_threads() -> usize {
    2
}

/// One stage: its kind, the stages it reads, and its kind's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StageConfig {
    /// Rolls out episodes of the surgical scene and records their states and labels.
    Simulate(SimulateConfig),
    /// Renders microscope frames for a simulate stage's episodes and writes the datasets.
    Render(RenderConfig),
}

impl StageConfig {
    /// The stage kind as written in YAML.
    pub fn kind(&self) -> &'static str {
        match self {
            StageConfig::Simulate(_) => "simulate",
            StageConfig::Render(_) => "render",
        }
    }

    /// Names of the stages this one takes input from.
    pub fn inputs(&self) -> &[String] {
        match self {
            StageConfig::Simulate(_) => &[],
            StageConfig::Render(r) => &r.inputs,
        }
    }
}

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

/// The eye globe and the patient's slow eye motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EyeConfig {
    /// Outer radius of the globe (sclera), mm. Adult eyes: about 12.
    #[serde(default = "d_eye_radius")]
    pub radius_mm: f64,
    /// Thickness of sclera + choroid, mm: the retina is the sphere of radius
    /// `radius_mm - wall_thickness_mm`.
    #[serde(default = "d_wall")]
    pub wall_thickness_mm: f64,
    /// Standard deviation of the slow drift of the globe in the retina plane, mm (0 = still).
    #[serde(default)]
    pub motion_mm: f64,
    /// Time constant of that drift, s.
    #[serde(default = "d_eye_tau")]
    pub motion_time_constant_s: f64,
}

fn d_eye_radius() -> f64 {
    12.0
}
fn d_wall() -> f64 {
    1.0
}
fn d_eye_tau() -> f64 {
    4.0
}

impl Default for EyeConfig {
    fn default() -> Self {
        EyeConfig {
            radius_mm: d_eye_radius(),
            wall_thickness_mm: d_wall(),
            motion_mm: 0.0,
            motion_time_constant_s: d_eye_tau(),
        }
    }
}

/// The instrument, its trocar and its random 3-D motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstrumentConfig {
    /// Shaft diameter, mm (23 G: 0.6).
    #[serde(default = "d_shaft")]
    pub shaft_diameter_mm: f64,
    /// Diameter of the circular marker disc, mm.
    #[serde(default = "d_marker")]
    pub marker_diameter_mm: f64,
    /// Distance from the tip up the shaft to the marker's centre, mm.
    #[serde(default = "d_marker_offset")]
    pub marker_offset_mm: f64,
    /// Polar angle of the trocar from the anterior pole (+z), degrees (pars plana: ~50).
    #[serde(default = "d_trocar_polar")]
    pub trocar_polar_deg: f64,
    /// Range of the trocar's azimuth about the optical axis, degrees, drawn per episode.
    #[serde(default = "d_trocar_azimuth")]
    pub trocar_azimuth_deg: [f64; 2],
    /// Radius of the region of the retina plane the tip wanders in, around the pole, mm.
    #[serde(default = "d_workspace")]
    pub workspace_radius_mm: f64,
    /// Range of the marker's height above the retina, mm.
    #[serde(default = "d_height")]
    pub marker_height_mm: [f64; 2],
    /// RMS speed of the smooth wander (Ornstein-Uhlenbeck velocity), mm/s, drawn per episode.
    #[serde(default = "d_wander")]
    pub wander_speed_mm_s: [f64; 2],
    /// Correlation time of the wander velocity, s.
    #[serde(default = "d_wander_tau")]
    pub wander_time_constant_s: f64,
    /// Physiological tremor frequency range, Hz.
    #[serde(default = "d_tremor_hz")]
    pub tremor_hz: [f64; 2],
    /// Tremor amplitude range, mm (tens of micrometres).
    #[serde(default = "d_tremor_amp")]
    pub tremor_amplitude_mm: [f64; 2],
    /// Mean rate of quick repositioning moves, per second.
    #[serde(default = "d_quick_rate")]
    pub quick_move_rate_hz: f64,
    /// Range of the length of a quick move, mm.
    #[serde(default = "d_quick_dist")]
    pub quick_move_distance_mm: [f64; 2],
    /// Duration of a quick move, s.
    #[serde(default = "d_quick_dur")]
    pub quick_move_duration_s: f64,
    /// Tip-to-retina distance below which the tip counts as touching the retina, mm.
    #[serde(default = "d_contact")]
    pub contact_distance_mm: f64,
}

fn d_shaft() -> f64 {
    0.6
}
fn d_marker() -> f64 {
    1.2
}
fn d_marker_offset() -> f64 {
    1.5
}
fn d_trocar_polar() -> f64 {
    50.0
}
fn d_trocar_azimuth() -> [f64; 2] {
    [150.0, 210.0]
}
fn d_workspace() -> f64 {
    3.0
}
fn d_height() -> [f64; 2] {
    [1.5, 3.5]
}
fn d_wander() -> [f64; 2] {
    [0.4, 1.0]
}
fn d_wander_tau() -> f64 {
    1.0
}
fn d_tremor_hz() -> [f64; 2] {
    [8.0, 12.0]
}
fn d_tremor_amp() -> [f64; 2] {
    [0.01, 0.04]
}
fn d_quick_rate() -> f64 {
    0.1
}
fn d_quick_dist() -> [f64; 2] {
    [1.0, 2.0]
}
fn d_quick_dur() -> f64 {
    0.3
}
fn d_contact() -> f64 {
    0.05
}

impl Default for InstrumentConfig {
    fn default() -> Self {
        InstrumentConfig {
            shaft_diameter_mm: d_shaft(),
            marker_diameter_mm: d_marker(),
            marker_offset_mm: d_marker_offset(),
            trocar_polar_deg: d_trocar_polar(),
            trocar_azimuth_deg: d_trocar_azimuth(),
            workspace_radius_mm: d_workspace(),
            marker_height_mm: d_height(),
            wander_speed_mm_s: d_wander(),
            wander_time_constant_s: d_wander_tau(),
            tremor_hz: d_tremor_hz(),
            tremor_amplitude_mm: d_tremor_amp(),
            quick_move_rate_hz: d_quick_rate(),
            quick_move_distance_mm: d_quick_dist(),
            quick_move_duration_s: d_quick_dur(),
            contact_distance_mm: d_contact(),
        }
    }
}

/// The microscope on its robot arm, and the discrete actions that move its field of view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MicroscopeConfig {
    /// Distance from the (effective) lens centre to the retina plane at home, mm.
    #[serde(default = "d_wd")]
    pub working_distance_mm: f64,
    /// Full field-of-view angle across the image side, degrees.
    #[serde(default = "d_fov")]
    pub field_of_view_deg: f64,
    /// Radius of the circular field stop as a fraction of the half image side, (0, 1].
    #[serde(default = "d_field_stop")]
    pub field_stop_fraction: f64,
    /// How far one action moves the field of view in the retina plane, mm.
    #[serde(default = "d_step")]
    pub action_step_mm: f64,
    /// Adds a fifth action, `stay`, to the paper's four.
    #[serde(default)]
    pub stay_action: bool,
    /// Travel limit of each of the arm's two translation joints from home, mm.
    #[serde(default = "d_travel")]
    pub joint_travel_mm: f64,
    /// Natural frequency of the arm's joint position servos, Hz.
    #[serde(default = "d_servo_hz")]
    pub servo_hz: f64,
}

fn d_wd() -> f64 {
    40.0
}
fn d_fov() -> f64 {
    14.0
}
fn d_field_stop() -> f64 {
    0.95
}
fn d_step() -> f64 {
    0.3
}
fn d_travel() -> f64 {
    8.0
}
fn d_servo_hz() -> f64 {
    6.0
}

impl Default for MicroscopeConfig {
    fn default() -> Self {
        MicroscopeConfig {
            working_distance_mm: d_wd(),
            field_of_view_deg: d_fov(),
            field_stop_fraction: d_field_stop(),
            action_step_mm: d_step(),
            stay_action: false,
            joint_travel_mm: d_travel(),
            servo_hz: d_servo_hz(),
        }
    }
}

/// The policy that drives the microscope while a dataset is recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BehaviourConfig {
    #[serde(default = "d_policy")]
    pub policy: BehaviourPolicy,
    /// Share of steps on which a uniformly random action replaces the policy's, [0, 1].
    #[serde(default = "d_random_fraction")]
    pub random_fraction: f64,
}

fn d_policy() -> BehaviourPolicy {
    BehaviourPolicy::Oracle
}
fn d_random_fraction() -> f64 {
    0.2
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            policy: BehaviourPolicy::Oracle,
            random_fraction: d_random_fraction(),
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

/// Parameters of a `render` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderConfig {
    /// The simulate stage whose episodes are rendered (exactly one).
    pub inputs: Vec<String>,
    /// Side of the square frames, pixels (the paper: 128).
    #[serde(default = "d_resolution")]
    pub resolution: u32,
    #[serde(default)]
    pub lighting: LightingConfig,
    #[serde(default)]
    pub optics: OpticsConfig,
    /// Rows per Parquet row group (bounded so a group stays well under ~100 MB).
    #[serde(default = "d_row_group")]
    pub row_group_rows: usize,
}

fn d_resolution() -> u32 {
    128
}
fn d_row_group() -> usize {
    4096
}

/// Endo-illumination and ambient light, drawn per episode and drifting within it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightingConfig {
    /// Range of the spot centre's offset from the pole in the retina plane, mm.
    #[serde(default = "d_spot_offset")]
    pub spot_offset_mm: [f64; 2],
    /// Range of the spot's radius (1/e² of the Gaussian), mm.
    #[serde(default = "d_spot_radius")]
    pub spot_radius_mm: [f64; 2],
    /// Range of the spot's peak intensity (relative; 1 = nominal).
    #[serde(default = "d_intensity")]
    pub intensity: [f64; 2],
    /// Range of the light's colour temperature, kelvin.
    #[serde(default = "d_temperature")]
    pub colour_temperature_k: [f64; 2],
    /// Range of the ambient (diffuse) light level, relative.
    #[serde(default = "d_ambient")]
    pub ambient: [f64; 2],
    /// RMS drift of the spot centre within an episode, mm.
    #[serde(default = "d_drift")]
    pub drift_mm: f64,
    /// Range of the darkness of the instrument's shadow, [0, 1].
    #[serde(default = "d_shadow")]
    pub shadow_strength: [f64; 2],
}

fn d_spot_offset() -> [f64; 2] {
    [0.0, 3.0]
}
fn d_spot_radius() -> [f64; 2] {
    [3.0, 6.0]
}
fn d_intensity() -> [f64; 2] {
    [0.8, 1.2]
}
fn d_temperature() -> [f64; 2] {
    [3500.0, 6500.0]
}
fn d_ambient() -> [f64; 2] {
    [0.15, 0.35]
}
fn d_drift() -> f64 {
    0.3
}
fn d_shadow() -> [f64; 2] {
    [0.3, 0.6]
}

impl Default for LightingConfig {
    fn default() -> Self {
        LightingConfig {
            spot_offset_mm: d_spot_offset(),
            spot_radius_mm: d_spot_radius(),
            intensity: d_intensity(),
            colour_temperature_k: d_temperature(),
            ambient: d_ambient(),
            drift_mm: d_drift(),
            shadow_strength: d_shadow(),
        }
    }
}

/// Sensor and lens effects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpticsConfig {
    /// Range of the sensor noise's standard deviation, in 8-bit grey levels.
    #[serde(default = "d_noise")]
    pub noise_sigma: [f64; 2],
    /// Blur radius per millimetre of distance from the focal plane, pixels/mm at 128 px
    /// (scaled with resolution). 0 disables defocus.
    #[serde(default = "d_defocus")]
    pub defocus_px_per_mm: f64,
    /// Range of the focal plane's height above the retina, mm, drawn per episode.
    #[serde(default = "d_focus")]
    pub focus_height_mm: [f64; 2],
}

fn d_noise() -> [f64; 2] {
    [1.0, 4.0]
}
fn d_defocus() -> f64 {
    0.6
}
fn d_focus() -> [f64; 2] {
    [0.0, 1.5]
}

impl Default for OpticsConfig {
    fn default() -> Self {
        OpticsConfig {
            noise_sigma: d_noise(),
            defocus_px_per_mm: d_defocus(),
            focus_height_mm: d_focus(),
        }
    }
}
