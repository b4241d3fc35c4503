//! Renders microscope frames of the surgical scene, one [`Renderer`] per episode.
//!
//! What a frame shows, and where each part is made:
//! - the retina: the episode's procedural fundus ([`fundus`]: colour, mottling, macula, optic
//!   disc, vessels), painted lazily in tiles ([`texture`]) in retina-plane coordinates relative
//!   to the eye's pole (so it moves with the eye) and looked up where each pixel's ray meets the
//!   retina plane ([`retina`]);
//! - its light ([`lighting`]): ambient plus the endo-illuminator's Gaussian spot, tinted by
//!   colour temperature, drifting slowly within the episode ([`look`]), with the instrument's
//!   [`shadow`] cut out of the spot;
//! - the [`instrument`]: shaft and marker disc (the exact ellipse of
//!   [`crate::geometry::project_disc`]) in true perspective, anti-aliased, in a premultiplied
//!   layer composited over the retina;
//! - the optics: defocus, from each layer's distance to the focal plane (the retina's as a box
//!   blur of its texture, the instrument's as widened edge ramps), the circular [`field_stop`]
//!   with vignetting, sensor [`noise`], 8-bit quantisation; then PNG encoding
//!   ([`encode_png`]).
//!
//! Everything random is drawn from the episode's seed at construction (the look) or from
//! streams seeded by it (the spot's drift, the sensor noise), so a frame depends only on the
//! seed and the sequence of snapshots rendered.
//!
//! Speed: a 128x128 frame is one pass over its visible pixels (ray, texture lookup, light,
//! shadow, composite, stop, noise, quantise) plus the instrument's pixels; per episode the
//! look is drawn and the fundus tiles a frame needs are painted once. See the `timing` test.

pub(crate) mod conditions;
mod conic;
pub mod episode;
pub(crate) mod field_stop;
pub(crate) mod fundus;
pub(crate) mod instrument;
pub(crate) mod lighting;
pub(crate) mod look;
pub(crate) mod noise;
mod png;
pub(crate) mod retina;
pub(crate) mod shadow;
pub(crate) mod texture;

pub(crate) use self::png::{decode_png, decode_rgb, encode_png, DecodeError};
pub(crate) use look::draw_look;
#[cfg(test)]
pub(crate) use look::plain_look;

use crate::dataset::record::{LookParams, PixelLabels};
use crate::geometry::{project_disc, Ellipse, Pinhole, Point3};
use crate::pipeline::config::{MicroscopeConfig, RenderConfig};
use crate::rng::FoveaRng;
use crate::scene::SceneSnapshot;
use conditions::{Conditions, FrameGeometry};
use field_stop::FieldStop;
use fundus::FundusRecipe;
use instrument::{Layer, MARKER_RGB};
use lighting::{colour_temperature_rgb, spot_profile, LightGrid};
use look::SpotDrift;
use noise::NoiseSource;
use rand::{Rng, SeedableRng};
use retina::{Illumination, Shading};
use texture::FundusTexture;

/// Scales scene radiance to grey levels: a fully lit white surface at nominal intensity plus
/// typical ambient lands just below saturation.
const EXPOSURE: f32 = 0.82;
/// Margin of fundus texture beyond the farthest the field of view can travel, mm.
const TEXTURE_MARGIN_MM: f64 = 3.0;

/// Errors at the render module's edge.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("PNG encoding failed: {0}")]
    Png(#[from] ::png::EncodingError),
    #[error("frame buffer holds {actual} bytes, a square RGB frame of that side needs {expected}")]
    BufferSize { expected: usize, actual: usize },
    /// Writing rendered frames to their Parquet file failed.
    #[error(transparent)]
    Write(#[from] crate::dataset::DatasetError),
    #[error("the thread writing rendered frames panicked")]
    WriterPanicked,
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RenderedFrame {
    /// `size * size * 3` bytes, RGB, row-major, top row first.
    pub rgb: Vec<u8>,
    /// The look of this frame: the episode's draws with the spot's drift applied (spot centre
    /// in retina-plane mm relative to the eye's pole, which it moves with) and the focal plane
    /// as used (the episode's focus height plus the snapshot's `focus_height_mm`).
    pub look: LookParams,
    pub pixels: PixelLabels,
}

/// Which effects a renderer applies. The pipeline uses [`Effects::ALL`]; tests and users who
/// want clean geometry switch some off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Effects {
    /// Sensor noise.
    pub noise: bool,
    /// Defocus of the retina and instrument by their distances to the focal plane.
    pub defocus: bool,
    /// The instrument's shadow on the retina.
    pub shadow: bool,
    /// Vessels, optic disc, macula and mottling (otherwise a uniform fundus colour).
    pub fundus_detail: bool,
    /// The spot's drift within the episode.
    pub drift: bool,
    /// Vignetting inside the field stop.
    pub vignette: bool,
    /// The shaft (off: only the marker disc is drawn, e.g. to measure it unoccluded).
    pub shaft: bool,
}

impl Effects {
    /// Everything: what the pipeline renders.
    pub(crate) const ALL: Effects = Effects {
        noise: true,
        defocus: true,
        shadow: true,
        fundus_detail: true,
        drift: true,
        vignette: true,
        shaft: true,
    };
    /// Nothing but flat geometry: uniform fundus, marker disc only, no shadow, blur or noise.
    #[cfg(test)]
    pub(crate) const NONE: Effects = Effects {
        noise: false,
        defocus: false,
        shadow: false,
        fundus_detail: false,
        drift: false,
        vignette: false,
        shaft: false,
    };
}

/// The microscope's camera intrinsics for a render configuration.
pub(crate) fn pinhole(render: &RenderConfig, microscope: &MicroscopeConfig) -> Pinhole {
    Pinhole::from_fov(render.resolution, microscope.field_of_view_deg.to_radians())
}

/// Where the marker images: the projection of its centre and its ellipse (full axis lengths).
/// Fields are NaN where undefined (marker behind the lens, or its disc seen edge-on).
#[cfg(test)]
pub(crate) fn pixel_labels(k: &Pinhole, snap: &SceneSnapshot) -> PixelLabels {
    labels(k, snap, marker_ellipse(k, snap).as_ref())
}

fn marker_ellipse(k: &Pinhole, snap: &SceneSnapshot) -> Option<Ellipse> {
    let (c, n) = (&snap.marker_centre_mm, &snap.shaft_axis);
    project_disc(k, &snap.camera, c, n, snap.marker_radius_mm)
}

fn labels(k: &Pinhole, snap: &SceneSnapshot, e: Option<&Ellipse>) -> PixelLabels {
    let [mu, mv] = snap
        .camera
        .project(k, &snap.marker_centre_mm)
        .unwrap_or([f64::NAN; 2]);
    let nan = f64::NAN;
    let (eu, ev, major, minor, angle) = e.map_or((nan, nan, nan, nan, nan), |e| {
        (
            e.centre[0],
            e.centre[1],
            2.0 * e.semi_major,
            2.0 * e.semi_minor,
            e.angle_rad,
        )
    });
    PixelLabels {
        marker_u_px: mu,
        marker_v_px: mv,
        ellipse_u_px: eu,
        ellipse_v_px: ev,
        ellipse_major_px: major,
        ellipse_minor_px: minor,
        ellipse_angle_rad: angle,
    }
}

/// The light of `look` reaching a point at retina-plane offset `xy` mm from the pole, per
/// channel, scaled to the exposure (unshadowed; 1 is full scale).
fn light_at(look: &LookParams, xy: [f64; 2]) -> [f32; 3] {
    let d2 = (xy[0] - look.light_spot_x_mm).powi(2) + (xy[1] - look.light_spot_y_mm).powi(2);
    let level =
        look.light_ambient + look.light_intensity * spot_profile(d2, look.light_spot_radius_mm);
    colour_temperature_rgb(look.light_colour_temperature_k).map(|c| c * level as f32 * EXPOSURE)
}

/// Renders one episode's frames. Holds the episode's look, fundus texture, random streams and
/// every buffer a frame needs, so rendering allocates only the output image.
#[derive(Debug, Clone)]
pub(crate) struct Renderer {
    k: Pinhole,
    size: usize,
    effects: Effects,
    /// The episode's draws; the spot position here is before drift.
    look: LookParams,
    /// Defocus blur radius per mm from the focal plane, px (already scaled to the resolution).
    defocus_px_per_mm: f64,
    rng: FoveaRng,
    drift: SpotDrift,
    noise: NoiseSource,
    fundus: FundusTexture,
    stop: FieldStop,
    grid: LightGrid,
    /// One row of the spot's profile, per pixel.
    light_row: Vec<f32>,
    layer: Layer,
    /// The episode's surgical image conditions; `None` (the nominal render) when all are off.
    conditions: Option<Conditions>,
}

impl Renderer {
    /// The renderer of one episode, its look drawn from the configured ranges with every
    /// effect on. `seed` is the episode's render seed
    /// (`crate::rng::derive_seed(pipeline_seed, "render", episode)`).
    ///
    /// `render.resolution` must be at least 1 (a pipeline file asks more:
    /// `pipeline::limits::RESOLUTION_PX`).
    pub(crate) fn new(render: &RenderConfig, microscope: &MicroscopeConfig, seed: u64) -> Self {
        let mut rng = FoveaRng::seed_from_u64(seed);
        let look = draw_look(&render.lighting, &render.optics, &mut rng);
        Self::build(render, microscope, look, Effects::ALL, (seed, rng))
    }

    /// A renderer with a given look and choice of effects (e.g. [`plain_look`] and
    /// [`Effects::NONE`] for clean geometry). `seed` seeds the drift and noise streams, and the
    /// conditions' stream as [`Renderer::new`]'s does.
    #[cfg(test)]
    pub(crate) fn with_look(
        render: &RenderConfig,
        microscope: &MicroscopeConfig,
        look: LookParams,
        effects: Effects,
        seed: u64,
    ) -> Self {
        Self::build(
            render,
            microscope,
            look,
            effects,
            (seed, FoveaRng::seed_from_u64(seed)),
        )
    }

    fn build(
        render: &RenderConfig,
        microscope: &MicroscopeConfig,
        look: LookParams,
        effects: Effects,
        (seed, mut rng): (u64, FoveaRng),
    ) -> Self {
        let k = pinhole(render, microscope);
        let size = render.resolution as usize;
        let drift = SpotDrift::new(render.lighting.drift_mm, &mut rng);
        let noise = NoiseSource::new(rng.next_u64());
        // Texture: about one texel per pixel at the working distance, covering everywhere the
        // field of view can travel.
        let half_view_mm = microscope.working_distance_mm
            * (microscope.field_of_view_deg.to_radians() / 2.0).tan();
        let mm_per_px = 2.0 * half_view_mm / size.max(1) as f64;
        let span_mm = 2.0 * (microscope.joint_travel_mm + half_view_mm + TEXTURE_MARGIN_MM);
        let texels = (span_mm / mm_per_px).ceil().clamp(64.0, 2048.0) as usize;
        let recipe = FundusRecipe::new(look.fundus_seed, span_mm, effects.fundus_detail);
        let fundus = FundusTexture::new(recipe, span_mm, texels);
        let stop_radius = k.field_stop_radius_px(microscope.field_stop_fraction);
        Renderer {
            k,
            size,
            effects,
            look,
            defocus_px_per_mm: render.optics.defocus_px_per_mm * size as f64 / 128.0,
            rng,
            drift,
            noise,
            fundus,
            stop: FieldStop::new(size, stop_radius, effects.vignette),
            grid: LightGrid::new(size),
            light_row: vec![0.0; size],
            layer: Layer::new(size),
            conditions: Conditions::new(&render.conditions, seed, size, stop_radius),
        }
    }

    /// Renders the scene at one instant and advances the spot's drift to `snap.time_s`.
    pub(crate) fn render(&mut self, snap: &SceneSnapshot) -> RenderedFrame {
        let mut look = self.look;
        if self.effects.drift {
            let d = self.drift.advance(snap.time_s, &mut self.rng);
            look.light_spot_x_mm += d[0];
            look.light_spot_y_mm += d[1];
        }
        // The snapshot's focus (what the arm's focus setting adds, 0 at home) moves the
        // episode's focal plane.
        look.focus_height_mm += snap.focus_height_mm;
        let ellipse = marker_ellipse(&self.k, snap);

        // Defocus, px of box radius: the retina lies at height 0, the instrument (taken at its
        // marker) at its height above the retina.
        let marker_height = snap.marker_centre_mm.z - snap.retina_plane().z_mm;
        let retina_blur_px = self.blur_px(look.focus_height_mm);
        let tool_blur_px = self.blur_px(marker_height - look.focus_height_mm);

        self.draw_instrument(snap, &look, ellipse.as_ref(), tool_blur_px as f32);
        let geo = self.frame_geometry(snap, &look, ellipse.as_ref());
        if let (Some(c), Some(g)) = (&mut self.conditions, &geo) {
            c.on_layer(g, &mut self.layer);
        }
        let shading = Shading::prepare(
            &self.k,
            snap,
            &look,
            Illumination::new(&look, EXPOSURE),
            (self.effects.shadow, self.effects.shaft),
            retina_blur_px,
            &mut self.fundus,
            &mut self.grid,
        );
        let mut rgb = vec![0u8; self.size * self.size * 3];
        let sigma = if self.effects.noise {
            look.noise_sigma as f32
        } else {
            0.0
        };
        match (&mut self.conditions, &geo) {
            (Some(c), Some(g)) => {
                let (open, linear) = c.buffers();
                shading.compose(
                    &self.grid,
                    &mut self.light_row,
                    &self.layer,
                    open,
                    None,
                    linear,
                );
                c.on_frame(g, &self.layer);
                c.finish(&self.stop, &mut self.noise, sigma, &mut rgb);
            }
            _ => {
                let noise = Some((&mut self.noise, sigma));
                shading.compose(
                    &self.grid,
                    &mut self.light_row,
                    &self.layer,
                    &self.stop,
                    noise,
                    &mut rgb,
                );
            }
        }
        RenderedFrame {
            rgb,
            look,
            pixels: labels(&self.k, snap, ellipse.as_ref()),
        }
    }

    /// The conditions' view of a frame; made only when there are conditions.
    fn frame_geometry<'a>(
        &self,
        snap: &'a SceneSnapshot,
        look: &'a LookParams,
        marker: Option<&'a Ellipse>,
    ) -> Option<FrameGeometry<'a>> {
        self.conditions.as_ref().map(|_| FrameGeometry {
            k: self.k,
            snap,
            look,
            marker,
            // Blur per mm from the focal plane (0 with defocus off).
            defocus_px_per_mm: self.blur_px(1.0),
            rays: retina::RayMap::new(&self.k, snap),
        })
    }

    /// Box radius of the defocus, px, at a distance from the focal plane, mm.
    fn blur_px(&self, distance_mm: f64) -> f64 {
        if self.effects.defocus {
            distance_mm.abs() * self.defocus_px_per_mm
        } else {
            0.0
        }
    }

    /// The light reaching a point at retina-plane offset `xy` mm from the pole, per channel,
    /// scaled to the exposure (unshadowed).
    fn light_at(&self, look: &LookParams, xy: [f64; 2]) -> [f32; 3] {
        light_at(look, xy)
    }

    /// Paints the instrument layer: lower shaft, marker disc, upper shaft (back to front),
    /// defocused by `blur_px`.
    fn draw_instrument(
        &mut self,
        snap: &SceneSnapshot,
        look: &LookParams,
        e: Option<&Ellipse>,
        blur_px: f32,
    ) {
        self.layer.clear();
        // The instrument is lit by the same light as the retina under the marker (no shadow).
        let plane = snap.retina_plane();
        let m = plane.project(&snap.marker_centre_mm);
        let light = self.light_at(
            look,
            [m[0] - snap.eye_centre_mm.x, m[1] - snap.eye_centre_mm.y],
        );
        let cam = |p: &Point3| snap.camera.to_camera(p);
        let (tip, marker, trocar) = (
            cam(&snap.tip_mm),
            cam(&snap.marker_centre_mm),
            cam(&snap.trocar_mm),
        );
        let r = snap.shaft_radius_mm;
        if self.effects.shaft {
            self.layer
                .draw_shaft(&self.k, &tip, &marker, r, light, None, blur_px);
        }
        if let Some(e) = e {
            self.layer
                .draw_disc(e, [0, 1, 2].map(|ch| MARKER_RGB[ch] * light[ch]), blur_px);
        }
        if self.effects.shaft {
            // Where the shaft leaves the disc: its cross-section, in the disc's plane.
            let base = project_disc(
                &self.k,
                &snap.camera,
                &snap.marker_centre_mm,
                &snap.shaft_axis,
                r,
            );
            self.layer
                .draw_shaft(&self.k, &marker, &trocar, r, light, base.as_ref(), blur_px);
        }
    }
}

#[cfg(test)]
mod tests;
