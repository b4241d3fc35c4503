//! The `render` stage's parameters: resolution, row groups, lighting, optics and the surgical
//! image conditions.

use super::conditions::ConditionsConfig;
use serde::{Deserialize, Serialize};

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
    /// Surgical image conditions (glare, a second instrument, blur, haze...), all off unless
    /// written. Left out of the serialised config while off, so the stage's key is the one it
    /// had before conditions existed. (Boxed: seven blocks would make a render stage's config
    /// twice the size of any other stage's.)
    #[serde(default, skip_serializing_if = "ConditionsConfig::is_off")]
    pub conditions: Box<ConditionsConfig>,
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

impl RenderConfig {
    /// `resolution`-pixel frames of the stages `inputs`, every other parameter at the default a
    /// pipeline file gets when it leaves it out.
    pub fn with_defaults(inputs: Vec<String>, resolution: u32) -> Self {
        RenderConfig {
            inputs,
            resolution,
            lighting: LightingConfig::default(),
            optics: OpticsConfig::default(),
            conditions: Box::default(),
            row_group_rows: d_row_group(),
        }
    }
}

/// Endo-illumination and ambient light, drawn per episode and drifting within it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightingConfig {
    /// Range of the spot centre's offset from the pole in the retina plane, mm.
    pub spot_offset_mm: [f64; 2],
    /// Range of the spot's radius (1/e² of the Gaussian), mm.
    pub spot_radius_mm: [f64; 2],
    /// Range of the spot's peak intensity (relative; 1 = nominal).
    pub intensity: [f64; 2],
    /// Range of the light's colour temperature, kelvin.
    pub colour_temperature_k: [f64; 2],
    /// Range of the ambient (diffuse) light level, relative.
    pub ambient: [f64; 2],
    /// RMS drift of the spot centre within an episode, mm.
    pub drift_mm: f64,
    /// Range of the darkness of the instrument's shadow, [0, 1].
    pub shadow_strength: [f64; 2],
}

impl Default for LightingConfig {
    fn default() -> Self {
        LightingConfig {
            spot_offset_mm: [0.0, 3.0],
            spot_radius_mm: [3.0, 6.0],
            intensity: [0.8, 1.2],
            colour_temperature_k: [3500.0, 6500.0],
            ambient: [0.15, 0.35],
            drift_mm: 0.3,
            shadow_strength: [0.3, 0.6],
        }
    }
}

/// Sensor and lens effects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpticsConfig {
    /// Range of the sensor noise's standard deviation, in 8-bit grey levels.
    pub noise_sigma: [f64; 2],
    /// Blur radius per millimetre of distance from the focal plane, pixels/mm at 128 px
    /// (scaled with resolution). 0 disables defocus.
    pub defocus_px_per_mm: f64,
    /// Range of the focal plane's height above the retina, mm, drawn per episode.
    pub focus_height_mm: [f64; 2],
}

impl Default for OpticsConfig {
    fn default() -> Self {
        OpticsConfig {
            noise_sigma: [1.0, 4.0],
            defocus_px_per_mm: 0.6,
            focus_height_mm: [0.0, 1.5],
        }
    }
}
