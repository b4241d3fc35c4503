//! Surgical image conditions (issue 23): effects that make a frame harder to read, each off
//! unless its block of `RenderConfig::conditions` is written, none touching the labels.
//!
//! Order of application (what happens to the light, front of the list first):
//! 1. on the instrument layer, before it is composited over the retina:
//!    [`glare`]'s highlight on the marker disc, the [`second_instrument`] in front of it (an
//!    occluding layer, as the shaft), and the layer's [`motion_blur`] relative to the view;
//! 2. the frame is composed unquantised, with the stop open and no noise
//!    ([`Conditions::buffers`]);
//! 3. on the retina, where the layer does not cover it: [`distractors`], then [`glare`]'s
//!    reflex spots;
//! 4. in the vitreous, in front of everything: the [`blob`] (blood or bubble), the
//!    [`floaters`], the veil of [`haze`];
//! 5. on the sensor: the whole frame's [`motion_blur`] along the view's image motion; then
//!    [`Conditions::finish`] applies the field stop, vignetting, sensor noise and 8-bit
//!    quantisation as the nominal pass does.
//!
//! Each effect's parameters are drawn once per episode from its own stream
//! (`derive_seed(render seed, "render-conditions", i)`, `i` the effect's index), never from the renderer's look, drift
//! or noise streams, so a render without conditions is exactly the nominal one; a renderer
//! without conditions holds none ([`Conditions::new`] is `None`) and takes the nominal pass,
//! which tests nothing per pixel.

mod blob;
mod distractors;
mod floaters;
mod glare;
mod haze;
mod motion_blur;
mod paint;
mod second_instrument;
#[cfg(test)]
mod tests;

use super::field_stop::FieldStop;
use super::instrument::Layer;
use super::noise::NoiseSource;
use super::retina::{to_u8, RayMap};
use crate::dataset::record::LookParams;
use crate::geometry::{Ellipse, Pinhole, Point3};
use crate::pipeline::config::ConditionsConfig;
use crate::rng::{derive_seed, FoveaRng};
use crate::scene::SceneSnapshot;
use blob::Blob;
use distractors::Distractors;
use floaters::Floaters;
use glare::Glare;
use haze::Haze;
use motion_blur::{MotionBlur, MotionTracker};
use rand::SeedableRng;
use second_instrument::SecondInstrument;

/// The stream the conditions draw from, apart from every other stream of the renderer.
const STREAM: &str = "render-conditions";

/// A frame's unquantised grey levels, `size * size * 3`, row-major RGB: 255 is full scale and
/// values may exceed it (glare saturates only at quantisation).
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    pub size: usize,
    pub rgb: Vec<f32>,
}

impl Linear {
    pub(crate) fn new(size: usize) -> Self {
        Linear {
            size,
            rgb: vec![0.0; size * size * 3],
        }
    }
}

/// What the conditions know of one frame: the camera, the scene and the look, and the
/// questions they ask of them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FrameGeometry<'a> {
    pub k: Pinhole,
    pub snap: &'a SceneSnapshot,
    /// The frame's look (drift applied, focal plane as used).
    pub look: &'a LookParams,
    /// The marker disc's image, if it has one.
    pub marker: Option<&'a Ellipse>,
    /// Defocus blur per mm from the focal plane, px (0 when defocus is off).
    pub defocus_px_per_mm: f64,
    pub rays: RayMap,
}

impl FrameGeometry<'_> {
    /// The image centre, px (the field stop's centre).
    pub(crate) fn centre_px(&self) -> [f64; 2] {
        [self.k.cx, self.k.cy]
    }

    /// Pixels per millimetre at the retina plane, at the image centre.
    pub(crate) fn px_per_mm(&self) -> f64 {
        let depth = self.snap.camera.position().z - self.snap.retina_plane().z_mm;
        self.k.focal_px / depth.max(1e-6)
    }

    /// Where a retina-plane point (mm from the eye's pole, moving with it) images, px.
    pub(crate) fn retina_px(&self, xy_mm: [f64; 2]) -> Option<[f64; 2]> {
        let e = &self.snap.eye_centre_mm;
        let p = Point3::new(
            e.x + xy_mm[0],
            e.y + xy_mm[1],
            self.snap.retina_plane().z_mm,
        );
        self.snap.camera.project(&self.k, &p)
    }

    /// The retina-plane point (mm from the pole) seen at image point `p` px.
    pub(crate) fn retina_at(&self, p: [f64; 2]) -> Option<[f64; 2]> {
        self.rays.hit(p[0], p[1])
    }

    /// The unshadowed light reaching a retina point, per channel, in grey levels (255: a white
    /// surface at full scale).
    pub(crate) fn light_at(&self, xy_mm: [f64; 2]) -> [f32; 3] {
        super::light_at(self.look, xy_mm).map(|c| c * 255.0)
    }

    /// The light spot's centre on the retina, mm from the pole.
    pub(crate) fn spot_xy_mm(&self) -> [f64; 2] {
        [self.look.light_spot_x_mm, self.look.light_spot_y_mm]
    }

    /// Box radius of the defocus of something `height_mm` above the retina, px.
    pub(crate) fn blur_px(&self, height_mm: f64) -> f64 {
        (height_mm - self.look.focus_height_mm).abs() * self.defocus_px_per_mm
    }
}

/// One episode's conditions: each effect's draws, the motion since the previous frame, and
/// the buffers of the unquantised frame.
#[derive(Debug, Clone)]
pub(crate) struct Conditions {
    glare: Option<Glare>,
    second: Option<SecondInstrument>,
    blur: Option<MotionBlur>,
    haze: Option<Haze>,
    floaters: Option<Floaters>,
    blob: Option<Blob>,
    distractors: Option<Distractors>,
    tracker: MotionTracker,
    /// A stop letting everything through at gain 255 (grey levels), for the unquantised pass.
    open: FieldStop,
    linear: Linear,
    stop_radius_px: f64,
}

impl Conditions {
    /// The conditions of the episode whose render seed is `seed`, for `size`-px frames whose
    /// field stop is `stop_radius_px`; `None` when every condition is off.
    pub(crate) fn new(
        cfg: &ConditionsConfig,
        seed: u64,
        size: usize,
        stop_radius_px: f64,
    ) -> Option<Self> {
        if cfg.is_off() {
            return None;
        }
        // Each effect draws from its own sub-stream of the conditions' stream, so switching
        // one effect on or off does not change another's draws.
        let sub = |i: u64| FoveaRng::seed_from_u64(derive_seed(seed, STREAM, i));
        Some(Conditions {
            glare: cfg.glare.as_ref().map(|c| Glare::draw(c, &mut sub(0))),
            second: cfg
                .second_instrument
                .as_ref()
                .map(|c| SecondInstrument::draw(c, &mut sub(1))),
            blur: cfg
                .motion_blur
                .as_ref()
                .map(|c| MotionBlur::draw(c, &mut sub(2))),
            haze: cfg.haze.as_ref().map(|c| Haze::draw(c, &mut sub(3))),
            floaters: cfg
                .floaters
                .as_ref()
                .map(|c| Floaters::draw(c, &mut sub(4))),
            blob: cfg.blob.as_ref().map(|c| Blob::draw(c, &mut sub(5))),
            distractors: cfg
                .distractors
                .as_ref()
                .map(|c| Distractors::draw(c, sub(6))),
            tracker: MotionTracker::default(),
            open: FieldStop::new(size, 2.0 * size as f64, false),
            linear: Linear::new(size),
            stop_radius_px,
        })
    }

    /// Step 1: the effects on the instrument layer, before it is composited.
    pub(crate) fn on_layer(&mut self, geo: &FrameGeometry, layer: &mut Layer) {
        self.tracker.advance(geo);
        if let (Some(g), Some(e)) = (&self.glare, geo.marker) {
            g.paint_marker(layer, e);
        }
        if let Some(s) = &self.second {
            s.paint(layer, geo, self.stop_radius_px);
        }
        if let Some(b) = &mut self.blur {
            b.blur_layer(layer, self.tracker.motion());
        }
    }

    /// Step 2: the stop that lets everything through and the unquantised frame to compose into.
    pub(crate) fn buffers(&mut self) -> (&FieldStop, &mut [f32]) {
        (&self.open, &mut self.linear.rgb)
    }

    /// Steps 3-5 before the sensor: the effects on the composed, unquantised frame. `layer` is
    /// the composited instrument layer (its coverage hides the retina's effects).
    pub(crate) fn on_frame(&mut self, geo: &FrameGeometry, layer: &Layer) {
        let img = &mut self.linear;
        if let Some(d) = &mut self.distractors {
            d.paint(img, layer, geo, self.stop_radius_px);
        }
        if let Some(g) = &self.glare {
            g.paint_retina(img, layer, geo);
        }
        let (centre, mm) = (geo.centre_px(), geo.px_per_mm());
        let t = geo.snap.time_s;
        if let Some(b) = &self.blob {
            b.paint(img, centre, self.stop_radius_px, mm, t);
        }
        if let Some(f) = &self.floaters {
            f.paint(img, centre, self.stop_radius_px, mm, t);
        }
        if let Some(h) = &self.haze {
            h.veil(img, centre, self.stop_radius_px);
        }
        if let Some(b) = &mut self.blur {
            b.blur_frame(img, self.tracker.motion());
        }
    }

    /// The sensor: the field `stop`'s gain (255 x coverage x vignetting, so the unquantised
    /// frame is scaled by `gain / 255`), `sigma` grey levels of noise where it is open, and
    /// 8-bit quantisation into `out`, as the nominal pass does.
    pub(crate) fn finish(
        &self,
        stop: &FieldStop,
        noise: &mut NoiseSource,
        sigma: f32,
        out: &mut [u8],
    ) {
        let size = self.linear.size;
        for j in 0..size {
            let (a, b) = stop.visible(j);
            let (gain, cover) = (stop.gain_row(j), stop.cover_row(j));
            for i in a..b {
                let idx = (j * size + i) * 3;
                let g = gain[i] / 255.0;
                let z = if sigma > 0.0 {
                    noise.triple()
                } else {
                    [0.0; 3]
                };
                for ch in 0..3 {
                    let x = self.linear.rgb[idx + ch] * g + z[ch] * sigma * cover[i];
                    out[idx + ch] = to_u8(x);
                }
            }
        }
    }
}
