//! A render stage's surgical image conditions (issue 23): effects that make a frame harder to
//! read than the nominal scene, each off unless its block is written. Every range is drawn per
//! episode (uniformly, like the look's); each block's fields are the knobs a severity level
//! overrides. Where each range comes from is said at its block; the pixels are made in
//! `render::conditions`.

use serde::{Deserialize, Serialize};

/// Which conditions a render stage applies. Absent (the default) is the nominal render, and a
/// config with every block absent serialises to nothing (`RenderConfig` skips it), so stage
/// keys of existing pipelines do not change.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConditionsConfig {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glare: Option<GlareConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub second_instrument: Option<SecondInstrumentConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub motion_blur: Option<MotionBlurConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub haze: Option<HazeConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub floaters: Option<FloatersConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blob: Option<BlobConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distractors: Option<DistractorsConfig>,
}

impl ConditionsConfig {
    /// Whether no condition is on: the nominal render.
    pub fn is_off(&self) -> bool {
        *self == ConditionsConfig::default()
    }
}

/// Specular glare from the light pipe: small reflex spots on the retina near the light spot's
/// centre (the wet inner limiting membrane mirrors the endo-illuminator, as the cornea and lens
/// give Purkinje images), and a highlight on the marker disc. Light-pipe reflexes saturate a
/// surgical camera, so the default strengths put the spots' cores past full scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GlareConfig {
    /// Range of the number of retinal reflex spots per episode.
    pub count: [u32; 2],
    /// Range of a spot's radius (Gaussian 1/e), mm on the retina: the light pipe's 0.5-1 mm
    /// fibre mirrored at a distance gives spots of 0.1-0.3 mm.
    pub radius_mm: [f64; 2],
    /// Range of a spot's distance from the light spot's centre, mm.
    pub offset_mm: [f64; 2],
    /// Range of a spot's peak as a fraction of twice full scale (0.5 just saturates its core).
    pub strength: [f64; 2],
    /// Range of the marker disc's highlight peak, as `strength` (0: no highlight).
    pub marker_strength: [f64; 2],
}

impl Default for GlareConfig {
    fn default() -> Self {
        GlareConfig {
            count: [1, 3],
            radius_mm: [0.1, 0.3],
            offset_mm: [0.0, 1.0],
            strength: [0.5, 1.0],
            marker_strength: [0.3, 0.8],
        }
    }
}

/// A second instrument (light pipe or forceps) entering through its own trocar: a metallic bar
/// from the field's edge whose tip moves in and out and sweeps sideways within the episode,
/// hiding the marker disc when it crosses it. 20-, 23- and 25-gauge shafts are 0.9, 0.64 and
/// 0.51 mm wide; a bimanual surgeon moves the second hand over seconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SecondInstrumentConfig {
    /// Range of the shaft's diameter, mm.
    pub diameter_mm: [f64; 2],
    /// Range of the shaft's height above the retina, mm (its size and defocus in the image).
    pub height_mm: [f64; 2],
    /// The tip's reach into the field, as a fraction of the field stop's radius measured from
    /// its edge (1: the centre): the tip moves between the range's ends.
    pub reach_fraction: [f64; 2],
    /// Range of the period of the tip's in-and-out motion, s.
    pub period_s: [f64; 2],
    /// Range of the amplitude of the shaft's sideways sweep about its trocar, rad.
    pub sweep_rad: [f64; 2],
    /// Range of the shaft's brightness relative to polished steel (low: a dark, matte light
    /// pipe sleeve).
    pub brightness: [f64; 2],
}

impl Default for SecondInstrumentConfig {
    fn default() -> Self {
        SecondInstrumentConfig {
            diameter_mm: [0.51, 0.9],
            height_mm: [1.0, 4.0],
            reach_fraction: [0.3, 1.1],
            period_s: [3.0, 8.0],
            sweep_rad: [0.0, 0.4],
            brightness: [0.4, 1.0],
        }
    }
}

/// Motion blur: the image integrates the scene over the camera's exposure, so the instrument
/// and the view (camera or eye motion) smear along their image motion. Surgical cameras expose
/// for 5-30 ms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionBlurConfig {
    /// Range of the exposure time, s (capped at the time between frames).
    pub exposure_s: [f64; 2],
}

impl Default for MotionBlurConfig {
    fn default() -> Self {
        MotionBlurConfig {
            exposure_s: [0.005, 0.03],
        }
    }
}

/// Vitreous haze: light scattered by a cloudy vitreous (vitreous haemorrhage, inflammation,
/// asteroid hyalosis) veils the image, pulling every pixel towards the frame's mean colour.
/// Mild haze costs a fifth of the contrast, dense haemorrhage most of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HazeConfig {
    /// Range of the fraction of contrast lost, [0, 1).
    pub strength: [f64; 2],
}

impl Default for HazeConfig {
    fn default() -> Self {
        HazeConfig {
            strength: [0.2, 0.5],
        }
    }
}

/// Floaters: vitreous opacities (condensed collagen, asteroid bodies, cells) out of focus as
/// dark, soft blobs a fraction of a millimetre to a millimetre across, drifting slowly with the
/// vitreous' own motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FloatersConfig {
    /// Range of the number of floaters per episode.
    pub count: [u32; 2],
    /// Range of a floater's radius (Gaussian 1/e), mm at the retina.
    pub radius_mm: [f64; 2],
    /// Range of the fraction of light a floater absorbs at its centre, [0, 1].
    pub darkness: [f64; 2],
    /// Range of a floater's drift speed, mm/s at the retina.
    pub drift_speed_mm_s: [f64; 2],
}

impl Default for FloatersConfig {
    fn default() -> Self {
        FloatersConfig {
            count: [1, 4],
            radius_mm: [0.2, 0.6],
            darkness: [0.2, 0.5],
            drift_speed_mm_s: [0.05, 0.3],
        }
    }
}

/// A blood clot or a bubble in the vitreous cavity: fresh bleeding from a vessel during
/// membrane peeling floats as a translucent red patch; an air or silicone-oil bubble (after
/// fluid-air exchange or oil tamponade) as a round patch with a bright, totally reflecting
/// rim. Either is a millimetre or so across and drifts slowly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BlobConfig {
    /// Range of the blob's radius, mm at the retina.
    pub radius_mm: [f64; 2],
    /// Range of its opacity: blood's absorption of green and blue at its centre, a bubble's rim
    /// brightness as a fraction of full scale, [0, 1].
    pub opacity: [f64; 2],
    /// The chance that an episode's blob is a bubble rather than blood, [0, 1].
    pub bubble_probability: f64,
    /// Range of its drift speed, mm/s at the retina.
    pub drift_speed_mm_s: [f64; 2],
}

impl Default for BlobConfig {
    fn default() -> Self {
        BlobConfig {
            radius_mm: [0.5, 1.2],
            opacity: [0.3, 0.7],
            bubble_probability: 0.5,
            drift_speed_mm_s: [0.02, 0.15],
        }
    }
}

/// Distractors: green-ish patches on the retina the size of the marker (indocyanine-green or
/// trypan-stained membrane remnants, reflexes of a green-filtered light), their hue a rotation
/// of the marker's about the grey axis. Fixed on the retina, so they move with the view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistractorsConfig {
    /// Range of the number of distractors per episode.
    pub count: [u32; 2],
    /// Range of a distractor's radius, mm on the retina (the default marker's is 0.6 mm).
    pub radius_mm: [f64; 2],
    /// Range of a distractor's hue offset from the marker's, rad (sign drawn at random; 0 is
    /// the marker's own colour).
    pub hue_offset_rad: [f64; 2],
    /// Range of its opacity at the centre, [0, 1].
    pub opacity: [f64; 2],
}

impl Default for DistractorsConfig {
    fn default() -> Self {
        DistractorsConfig {
            count: [1, 3],
            radius_mm: [0.3, 0.6],
            hue_offset_rad: [0.1, 0.6],
            opacity: [0.5, 0.9],
        }
    }
}
