//! The retina, per pixel: where each pixel's ray meets the retina plane, the fundus albedo
//! there times the (shadowed) endo-illumination; composed in the same pass with the instrument
//! layer, the field stop and the sensor noise into the 8-bit frame, so that no intermediate
//! image is written and read back.

use super::field_stop::FieldStop;
use super::instrument::Layer;
use super::lighting::{colour_temperature_rgb, spot_profile, LightGrid};
use super::noise::NoiseSource;
use super::shadow::{self, Shadow};
use super::texture::{FundusTexture, TextureView};
use crate::dataset::record::LookParams;
use crate::geometry::{Pinhole, Point3, Vec3};
use crate::scene::SceneSnapshot;

/// Where pixel rays meet the retina plane. The world direction of the ray through `(u, v)` is
/// linear in `(u, v)`: `du u + dv v + d0`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RayMap {
    du: Vec3,
    dv: Vec3,
    d0: Vec3,
    origin: Point3,
    plane_z: f64,
    /// The eye's centre in the plane: hits are given relative to it (the fundus moves with it).
    eye: [f64; 2],
}

impl RayMap {
    pub(crate) fn new(k: &Pinhole, snap: &SceneSnapshot) -> Self {
        let rot = snap.camera.world_from_camera.rotation.to_rotation_matrix();
        let r = rot.matrix();
        let du = r.column(0) / k.focal_px;
        let dv = r.column(1) / k.focal_px;
        let d0 = r.column(2) - du * k.cx - dv * k.cy;
        RayMap {
            du,
            dv,
            d0,
            origin: snap.camera.position(),
            plane_z: snap.retina_plane().z_mm,
            eye: [snap.eye_centre_mm.x, snap.eye_centre_mm.y],
        }
    }

    /// Where the ray through `(u, v)` px meets the retina plane, mm from the pole; `None` if
    /// it never does.
    pub(crate) fn hit(&self, u: f64, v: f64) -> Option<[f64; 2]> {
        let d = self.du * u + self.dv * v + self.d0;
        let t = (self.plane_z - self.origin.z) / d.z;
        (t > 0.0 && t.is_finite()).then(|| {
            [
                self.origin.x + t * d.x - self.eye[0],
                self.origin.y + t * d.y - self.eye[1],
            ]
        })
    }

    /// Bounding box `[x0, y0, x1, y1]` (mm from the pole) of the retina a `size`-px frame sees:
    /// the plane's image is a projective map of the frame, so its corners bound it.
    pub(crate) fn visible_rect(&self, size: usize) -> Option<[f64; 4]> {
        let s = size as f64;
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        for (u, v) in [(0.0, 0.0), (s, 0.0), (0.0, s), (s, s)] {
            let p = self.hit(u, v)?;
            b = [
                b[0].min(p[0]),
                b[1].min(p[1]),
                b[2].max(p[0]),
                b[3].max(p[1]),
            ];
        }
        Some(b)
    }
}

/// What lights the retina this frame.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Illumination {
    /// Colour of the light times the exposure, per channel.
    pub tint: [f32; 3],
    pub ambient: f32,
    pub intensity: f32,
    pub shadow_strength: f32,
}

impl Illumination {
    pub(crate) fn new(look: &LookParams, exposure: f32) -> Self {
        Illumination {
            tint: colour_temperature_rgb(look.light_colour_temperature_k).map(|c| c * exposure),
            ambient: look.light_ambient as f32,
            intensity: look.light_intensity as f32,
            shadow_strength: look.shadow_strength as f32,
        }
    }
}

/// Everything one frame's retina shading needs, prepared once per frame.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shading<'a> {
    rays: RayMap,
    texture: TextureView<'a>,
    shadow: Option<Shadow>,
    light_xy: [f32; 2],
    light: Illumination,
}

impl<'a> Shading<'a> {
    /// Prepares a frame: the spot's profile on `grid`, the shadow (if `shadow`; of the shaft
    /// too if `shaft`), and the fundus texels the frame sees, defocused by `blur_px`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn prepare(
        k: &Pinhole,
        snap: &SceneSnapshot,
        look: &LookParams,
        light: Illumination,
        (shadow, shaft): (bool, bool),
        blur_px: f64,
        texture: &'a mut FundusTexture,
        grid: &mut LightGrid,
    ) -> Self {
        let rays = RayMap::new(k, snap);
        let spot = [look.light_spot_x_mm, look.light_spot_y_mm];
        let radius = look.light_spot_radius_mm;
        grid.fill(k.size_px as usize, |u, v| {
            rays.hit(u, v).map_or(0.0, |p| {
                spot_profile((p[0] - spot[0]).powi(2) + (p[1] - spot[1]).powi(2), radius) as f32
            })
        });
        // One pixel's footprint on the retina at the image centre, mm: converts the image's
        // defocus to the retina (shadow edges, texture).
        let mm_per_px = match (rays.hit(k.cx, k.cy), rays.hit(k.cx + 1.0, k.cy)) {
            (Some(a), Some(b)) => (b[0] - a[0]).hypot(b[1] - a[1]),
            _ => 0.0,
        };
        let shadow = (shadow && light.shadow_strength > 0.0)
            .then(|| Shadow::cast(snap, spot, shaft, blur_px * mm_per_px))
            .filter(|s| !s.is_empty());
        let texel_radius = (blur_px * mm_per_px / texture.texel_size_mm()).round() as usize;
        let texture = texture.prepare(rays.visible_rect(k.size_px as usize), texel_radius);
        Shading {
            rays,
            texture,
            shadow,
            light_xy: shadow::light_xy(spot),
            light,
        }
    }

    /// Shades the retina and composes the frame into `out` (`size * size * 3` values, left as
    /// they are outside the field stop): retina under the instrument `layer`, times the stop's
    /// gain, plus the sensor noise (`sigma` grey levels) where the stop is open. `u8` output
    /// is the finished frame; `f32` keeps the grey levels unquantised and unclipped, for the
    /// surgical conditions to work on before the sensor (`super::conditions`).
    pub(crate) fn compose<T: Level>(
        &self,
        grid: &LightGrid,
        light_row: &mut [f32],
        layer: &Layer,
        stop: &FieldStop,
        noise: Option<(&mut NoiseSource, f32)>,
        out: &mut [T],
    ) {
        let size = layer.size;
        let to32 = |v: Vec3| [v.x as f32, v.y as f32, v.z as f32];
        let (du, dv, d0) = (to32(self.rays.du), to32(self.rays.dv), to32(self.rays.d0));
        let (layer_from, layer_to) = layer.dirty_rows();
        let (mut noise, sigma) = match noise.filter(|(_, s)| *s > 0.0) {
            Some((src, s)) => (Some(src), s),
            None => (None, 0.0),
        };
        for j in 0..size {
            let (a, b) = stop.visible(j);
            if a >= b {
                continue;
            }
            grid.interpolate_row(j, light_row);
            // Ray direction at the row's first pixel, stepped along the row.
            let (v, u) = (j as f32 + 0.5, a as f32 + 0.5);
            let mut dir = [0f32; 3];
            for k in 0..3 {
                dir[k] = du[k] * u + dv[k] * v + d0[k];
            }
            let row = Row {
                dir,
                step: du,
                light: &light_row[a..b],
                gain: &stop.gain_row(j)[a..b],
                cover: &stop.cover_row(j)[a..b],
                layer: &layer.rgba[(j * size + a) * 4..(j * size + b) * 4],
                sigma,
            };
            let dst = &mut out[(j * size + a) * 3..(j * size + b) * 3];
            let layered = j >= layer_from && j < layer_to;
            // A row's hits lie on a straight line in the plane (a projective map keeps lines),
            // so its two ends tell whether any shadow can fall on it.
            let shadowed = self.shadow.as_ref().is_some_and(|s| {
                let (v, u0, u1) = (j as f64 + 0.5, a as f64 + 0.5, b as f64 - 0.5);
                match (self.rays.hit(u0, v), self.rays.hit(u1, v)) {
                    (Some(p), Some(q)) => s.may_touch(p, q),
                    _ => true,
                }
            });
            // One branch-free loop per combination of what this row needs.
            let mut unused = NoiseSource::new(0);
            let (noisy, src) = match noise.as_deref_mut() {
                Some(n) => (true, n),
                None => (false, &mut unused),
            };
            match (shadowed, layered, noisy) {
                (true, true, true) => self.row::<true, true, true, T>(&row, dst, src),
                (true, false, true) => self.row::<true, false, true, T>(&row, dst, src),
                (false, true, true) => self.row::<false, true, true, T>(&row, dst, src),
                (false, false, true) => self.row::<false, false, true, T>(&row, dst, src),
                (true, true, false) => self.row::<true, true, false, T>(&row, dst, src),
                (true, false, false) => self.row::<true, false, false, T>(&row, dst, src),
                (false, true, false) => self.row::<false, true, false, T>(&row, dst, src),
                (false, false, false) => self.row::<false, false, false, T>(&row, dst, src),
            }
        }
    }

    /// One row of visible pixels. `SHADOW`: a shadow may fall on this row; `LAYER`: the
    /// instrument layer may hold something on it; `NOISE`: add sensor noise. Monomorphised so
    /// that the per-pixel loop carries no tests of its own options.
    #[inline(always)]
    fn row<const SHADOW: bool, const LAYER: bool, const NOISE: bool, T: Level>(
        &self,
        row: &Row,
        dst: &mut [T],
        noise: &mut NoiseSource,
    ) {
        let origin = self.rays.origin;
        let (ox, oy) = (
            (origin.x - self.rays.eye[0]) as f32,
            (origin.y - self.rays.eye[1]) as f32,
        );
        let height = (self.rays.plane_z - origin.z) as f32;
        let Illumination {
            tint,
            ambient,
            intensity,
            shadow_strength,
        } = self.light;
        // Plain scalars and index loops only: at the crate's opt-level 1, iterator adapters
        // over small arrays stay in memory and stall on store forwarding.
        let [tr, tg, tb] = tint;
        let [sx, sy, sz] = row.step;
        let [mut dx, mut dy, mut dz] = row.dir;
        let n = row.light.len().min(dst.len() / 3);
        for k in 0..n {
            let t = height / dz;
            let (x, y) = (ox + t * dx, oy + t * dy);
            dx += sx;
            dy += sy;
            dz += sz;
            let (mut r, mut g, mut b, alpha) = if LAYER {
                let l = &row.layer[k * 4..k * 4 + 4];
                (l[0], l[1], l[2], l[3])
            } else {
                (0.0, 0.0, 0.0, 0.0)
            };
            // Where the instrument covers the pixel the retina is not seen.
            if (!LAYER || alpha < 1.0) && t > 0.0 {
                let albedo = self.texture.sample(x, y);
                let mut spot = intensity * row.light[k];
                if SHADOW {
                    if let Some(s) = &self.shadow {
                        spot *= 1.0 - shadow_strength * s.occlusion(x, y, self.light_xy);
                    }
                }
                let level = if LAYER {
                    (ambient + spot) * (1.0 - alpha)
                } else {
                    ambient + spot
                };
                r += albedo[0] * tr * level;
                g += albedo[1] * tg * level;
                b += albedo[2] * tb * level;
            }
            let gain = row.gain[k];
            let (mut r, mut g, mut b) = (r * gain, g * gain, b * gain);
            if NOISE {
                let z = noise.triple();
                let amp = row.sigma * row.cover[k];
                r += z[0] * amp;
                g += z[1] * amp;
                b += z[2] * amp;
            }
            let o = &mut dst[k * 3..k * 3 + 3];
            o[0] = T::from_level(r);
            o[1] = T::from_level(g);
            o[2] = T::from_level(b);
        }
    }
}

/// What a composed pixel's channel is stored as: the 8-bit frame, or an unquantised grey level.
pub(crate) trait Level: Copy {
    fn from_level(x: f32) -> Self;
}

impl Level for u8 {
    #[inline(always)]
    fn from_level(x: f32) -> u8 {
        to_u8(x)
    }
}

impl Level for f32 {
    #[inline(always)]
    fn from_level(x: f32) -> f32 {
        x
    }
}

/// Rounds a grey level to 8 bits, saturating: clamped to [0, 255], then rounded by adding
/// 2^23 (the f32 whose unit in the last place is 1, so the addition rounds to an integer held
/// in the low mantissa bits). Cheaper than a saturating float-to-int `as` conversion.
#[inline(always)]
pub(crate) fn to_u8(x: f32) -> u8 {
    let clamped = if x > 0.0 {
        if x < 255.0 {
            x
        } else {
            255.0
        }
    } else {
        0.0
    };
    ((clamped + 8_388_608.0).to_bits() & 0xFF) as u8
}

/// One row's slices and starting ray, for [`Shading::row`].
struct Row<'r> {
    dir: [f32; 3],
    step: [f32; 3],
    light: &'r [f32],
    gain: &'r [f32],
    cover: &'r [f32],
    layer: &'r [f32],
    sigma: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn to_u8_rounds_and_saturates() {
        assert_eq!(to_u8(-3.0), 0);
        assert_eq!(to_u8(0.49), 0);
        assert_eq!(to_u8(0.51), 1);
        assert_eq!(to_u8(127.7), 128);
        assert_eq!(to_u8(254.6), 255);
        assert_eq!(to_u8(1e9), 255);
        assert_eq!(to_u8(f32::NAN), 0);
        for i in 0..=255u8 {
            assert_eq!(to_u8(i as f32), i);
        }
    }
}
