//! The instrument layer: the shaft (metallic grey, shaded across its width) and the marker
//! disc, in true perspective and anti-aliased, drawn into a premultiplied RGBA buffer that is
//! composited over the retina.
//!
//! Depth order: the shaft between the tip and the marker lies behind the disc, the shaft from
//! the marker up to the trocar in front of it (it is closer to the camera), so the layer is
//! painted lower shaft, disc, upper shaft.
//!
//! Defocus is applied analytically while painting: a box blur of radius `b` px turns a sharp
//! edge into a linear ramp `2b + 1` px wide, which is what each shape's coverage ramp becomes
//! (`cover = clamp(distance_inside / (1 + 2b) + 1/2)`). That is exact for straight edges, close
//! for the disc's curved rim (a circle gains `pi w^2 / 12` of area), continuous in `b` (no
//! rounding) and free, where a separable blur of the 4-channel layer measured about 0.15 ms per
//! 128x128 frame, half the cost of the rest of the frame.

use super::conic::CentredConic;
use crate::geometry::{Ellipse, Pinhole, Point3};

/// Marker albedo: light green, unlike anything in a fundus.
pub(crate) const MARKER_RGB: [f32; 3] = [0.62, 1.0, 0.64];
/// Shaft albedo: brushed steel.
const SHAFT_RGB: [f32; 3] = [0.56, 0.58, 0.62];
/// Camera-frame depth at which the shaft is clipped before projection, mm.
const NEAR_MM: f64 = 1.0;

/// Premultiplied RGBA, `size * size * 4` floats, row-major; cleared every frame.
#[derive(Debug, Clone)]
pub(crate) struct Layer {
    pub size: usize,
    pub rgba: Vec<f32>,
    /// Rows `[first, last)` touched since the last clear (so clearing is cheap).
    dirty: (usize, usize),
}

impl Layer {
    pub(crate) fn new(size: usize) -> Self {
        Layer {
            size,
            rgba: vec![0.0; size * size * 4],
            dirty: (0, size),
        }
    }

    /// Clears what the previous frame drew.
    pub(crate) fn clear(&mut self) {
        let (a, b) = self.dirty;
        if a < b {
            self.rgba[a * self.size * 4..b * self.size * 4].fill(0.0);
        }
        self.dirty = (self.size, 0);
    }

    /// Rows `[first, last)` that may hold anything (empty when `first >= last`).
    pub(crate) fn dirty_rows(&self) -> (usize, usize) {
        self.dirty
    }

    #[inline]
    fn over(&mut self, idx: usize, rgb: [f32; 3], cover: f32) {
        let px = &mut self.rgba[idx * 4..idx * 4 + 4];
        let keep = 1.0 - cover;
        px[0] = rgb[0] * cover + px[0] * keep;
        px[1] = rgb[1] * cover + px[1] * keep;
        px[2] = rgb[2] * cover + px[2] * keep;
        px[3] = cover + px[3] * keep;
    }

    /// Marks every row as possibly holding something (after an effect spread the layer).
    pub(crate) fn touch_all(&mut self) {
        self.dirty = (0, self.size);
    }

    fn mark(&mut self, rows: (usize, usize)) {
        self.dirty = (self.dirty.0.min(rows.0), self.dirty.1.max(rows.1));
    }

    /// Paints the marker disc (its exact image ellipse) in `rgb`, already lit, defocused by a
    /// box of `blur_px`.
    pub(crate) fn draw_disc(&mut self, e: &Ellipse, rgb: [f32; 3], blur_px: f32) {
        let c = CentredConic::new(e);
        let inv_ramp = 1.0 / (1.0 + 2.0 * blur_px.max(0.0));
        let reach = e.semi_major + 1.0 + blur_px as f64;
        let Some((u0, u1, v0, v1)) = self.clip_box(e.centre, reach) else {
            return;
        };
        for v in v0..v1 {
            let pv = v as f32 + 0.5;
            for u in u0..u1 {
                let d = c.signed_distance(u as f32 + 0.5, pv);
                let cover = (0.5 - d * inv_ramp).clamp(0.0, 1.0);
                if cover > 0.0 {
                    self.over(v * self.size + u, rgb, cover);
                }
            }
        }
        self.mark((v0, v1));
    }

    /// Paints a piece of shaft between two camera-frame points, lit by `light` (per channel),
    /// defocused by a box of `blur_px`.
    ///
    /// Both ends are round unless `base` is given: then the start is cut flat and the shaft's
    /// cross-section there (`base`, its image ellipse) is added, which is exactly what the
    /// cylinder looks like where it leaves the marker disc.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn draw_shaft(
        &mut self,
        k: &Pinhole,
        a: &Point3,
        b: &Point3,
        radius_mm: f64,
        light: [f32; 3],
        base: Option<&Ellipse>,
        blur_px: f32,
    ) {
        let Some(band) = Capsule::project(k, a, b, radius_mm, self.size) else {
            return;
        };
        // Clipping may have moved the start: only a start still at `a` gets the flat cut.
        let base = base.filter(|_| band.starts_at_a).map(CentredConic::new);
        let blur = blur_px.max(0.0);
        let inv_ramp = 1.0 / (1.0 + 2.0 * blur);
        let reach = band.ra.max(band.rb) + 1.0 + blur;
        let end = [band.a[0] + band.d[0], band.a[1] + band.d[1]];
        let lo = [band.a[0].min(end[0]) - reach, band.a[1].min(end[1]) - reach];
        let hi = [band.a[0].max(end[0]) + reach, band.a[1].max(end[1]) + reach];
        let size = self.size as f32;
        let v0 = lo[1].floor().clamp(0.0, size) as usize;
        let v1 = hi[1].ceil().clamp(0.0, size) as usize;
        let len = (band.d[0] * band.d[0] + band.d[1] * band.d[1])
            .sqrt()
            .max(1e-6);
        let n = [-band.d[1] / len, band.d[0] / len];
        for v in v0..v1 {
            let pv = v as f32 + 0.5;
            // Columns within `reach` of the band's axis line on this row.
            let (mut s0, mut s1) = (lo[0], hi[0]);
            if n[0].abs() > 1e-4 {
                let off = n[1] * (pv - band.a[1]);
                let e0 = band.a[0] + (-reach - off) / n[0];
                let e1 = band.a[0] + (reach - off) / n[0];
                s0 = s0.max(e0.min(e1) - 1.0);
                s1 = s1.min(e0.max(e1) + 1.0);
            }
            let (c0, c1) = (
                s0.floor().clamp(0.0, size) as usize,
                s1.ceil().clamp(0.0, size) as usize,
            );
            for u in c0..c1 {
                let (px, py) = (u as f32 + 0.5 - band.a[0], pv - band.a[1]);
                let t_raw = (px * band.d[0] + py * band.d[1]) * band.inv_len2;
                let t = t_raw.clamp(0.0, 1.0);
                let (qx, qy) = (px - t * band.d[0], py - t * band.d[1]);
                let r = band.ra + t * (band.rb - band.ra);
                let cover = match &base {
                    None => ((r - (qx * qx + qy * qy).sqrt()) * inv_ramp + 0.5).clamp(0.0, 1.0),
                    Some(c) => {
                        let across = (px * n[0] + py * n[1]).abs();
                        let along = (t_raw * len * inv_ramp + 0.5).clamp(0.0, 1.0);
                        let band_cover = ((r - across) * inv_ramp + 0.5).clamp(0.0, 1.0) * along;
                        let d = c.signed_distance(u as f32 + 0.5, pv);
                        band_cover.max((0.5 - d * inv_ramp).clamp(0.0, 1.0))
                    }
                };
                if cover <= 0.0 {
                    continue;
                }
                // Across the width: s = -1..1; Lambert term of the cylinder plus a specular
                // streak off-centre, as on a polished rod lit from one side.
                let s = ((qx * n[0] + qy * n[1]) / r.max(0.5)).clamp(-1.0, 1.0);
                let diffuse = (1.0 - s * s).sqrt();
                let streak = (1.0 - ((s - 0.35) * 4.0).powi(2)).max(0.0);
                let spec = 0.45 * streak * streak;
                let shade = 0.3 + 0.6 * diffuse;
                let rgb = [0, 1, 2].map(|ch| (SHAFT_RGB[ch] * shade + spec) * light[ch]);
                self.over(v * self.size + u, rgb, cover);
            }
        }
        self.mark((v0, v1));
    }

    /// The integer pixel box around `centre` +- `half`, clipped to the image.
    fn clip_box(&self, centre: [f64; 2], half: f64) -> Option<(usize, usize, usize, usize)> {
        let s = self.size as f64;
        let lo = |x: f64| (x - half).floor().clamp(0.0, s) as usize;
        let hi = |x: f64| (x + half).ceil().clamp(0.0, s) as usize;
        let (u0, u1, v0, v1) = (lo(centre[0]), hi(centre[0]), lo(centre[1]), hi(centre[1]));
        (u0 < u1 && v0 < v1).then_some((u0, u1, v0, v1))
    }
}

/// A projected piece of shaft: the segment `a -> a + d` in pixels with radii `ra`, `rb` at its
/// ends. Under perspective 1/Z, hence the projected radius, is linear along the image segment,
/// so the linear taper is exact.
#[derive(Debug, Clone, Copy)]
struct Capsule {
    a: [f32; 2],
    d: [f32; 2],
    inv_len2: f32,
    ra: f32,
    rb: f32,
    /// Whether the start is the unclipped first point.
    starts_at_a: bool,
}

impl Capsule {
    /// Projects the camera-frame segment `a -> b`, clipped to the near plane and then, in the
    /// image, to the frame (padded by the radius), so far-off ends cannot blow up precision.
    fn project(k: &Pinhole, a: &Point3, b: &Point3, radius_mm: f64, size: usize) -> Option<Self> {
        let (mut a, mut b) = (*a, *b);
        if a.z < NEAR_MM && b.z < NEAR_MM {
            return None;
        }
        let near_clipped_a = a.z < NEAR_MM;
        if a.z < NEAR_MM {
            a = b + (a - b) * ((b.z - NEAR_MM) / (b.z - a.z));
        } else if b.z < NEAR_MM {
            b = a + (b - a) * ((a.z - NEAR_MM) / (a.z - b.z));
        }
        let pa = k.project_camera(&a)?;
        let pb = k.project_camera(&b)?;
        let (ra, rb) = (k.focal_px * radius_mm / a.z, k.focal_px * radius_mm / b.z);
        let pad = ra.max(rb) + 2.0;
        let (t0, t1) = clip_segment(pa, pb, -pad, size as f64 + pad)?;
        let at = |t: f64| [pa[0] + (pb[0] - pa[0]) * t, pa[1] + (pb[1] - pa[1]) * t];
        let (ca, cb) = (at(t0), at(t1));
        let d = [cb[0] - ca[0], cb[1] - ca[1]];
        Some(Capsule {
            a: [ca[0] as f32, ca[1] as f32],
            d: [d[0] as f32, d[1] as f32],
            inv_len2: (1.0 / (d[0] * d[0] + d[1] * d[1]).max(1e-12)) as f32,
            ra: (ra + (rb - ra) * t0) as f32,
            rb: (ra + (rb - ra) * t1) as f32,
            starts_at_a: !near_clipped_a && t0 == 0.0,
        })
    }
}

/// Liang-Barsky: the parameter range of `a -> b` inside the square `[lo, hi]^2`.
fn clip_segment(a: [f64; 2], b: [f64; 2], lo: f64, hi: f64) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for axis in 0..2 {
        let d = b[axis] - a[axis];
        for (p, q) in [(-d, a[axis] - lo), (d, hi - a[axis])] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project_disc, CameraPose, Vec3};

    fn coverage(layer: &Layer) -> f64 {
        layer.rgba.chunks(4).map(|p| p[3] as f64).sum()
    }

    #[test]
    fn disc_coverage_is_its_area() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(0.0, 0.0, 29.0));
        let n = Vec3::new(0.5, 0.2, 1.0);
        let e = project_disc(&k, &cam, &Point3::new(1.0, 0.5, -9.0), &n, 0.6).unwrap();
        let mut layer = Layer::new(128);
        layer.draw_disc(&e, MARKER_RGB, 0.0);
        let area = std::f64::consts::PI * e.semi_major * e.semi_minor;
        assert!(
            (coverage(&layer) / area - 1.0).abs() < 0.01,
            "{} vs {area}",
            coverage(&layer)
        );
        layer.clear();
        assert_eq!(coverage(&layer), 0.0);
    }

    #[test]
    fn defocus_spreads_the_disc_but_keeps_its_coverage() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(0.0, 0.0, 29.0));
        let e = project_disc(&k, &cam, &Point3::new(0.0, 0.0, -9.0), &Vec3::z(), 0.6).unwrap();
        let (mut sharp, mut soft) = (Layer::new(128), Layer::new(128));
        sharp.draw_disc(&e, MARKER_RGB, 0.0);
        soft.draw_disc(&e, MARKER_RGB, 2.0);
        // Same total coverage up to the rim's curvature: a ramp of width w across a circle's
        // rim adds pi w^2 / 12 to its area pi R^2.
        let (w, r) = (5.0, e.semi_major);
        let expect = 1.0 + w * w / (12.0 * r * r);
        let ratio = coverage(&soft) / coverage(&sharp);
        assert!((ratio / expect - 1.0).abs() < 0.01, "{ratio} vs {expect}");
        let touched = |l: &Layer| l.rgba.chunks(4).filter(|p| p[3] > 0.0).count();
        assert!(touched(&soft) > touched(&sharp) + 40);
        // Far from the rim the disc is still solid.
        assert!((soft.rgba[(64 * 128 + 64) * 4 + 3] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn shaft_coverage_is_its_projected_area_and_is_clipped() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let mut layer = Layer::new(128);
        // A horizontal rod 40 mm deep from u = 30 to u = 90 (camera frame), radius 0.3 mm.
        let z = 40.0;
        let x = |u: f64| (u - 64.0) * z / k.focal_px;
        let (a, b) = (Point3::new(x(30.0), 0.0, z), Point3::new(x(90.0), 0.0, z));
        layer.draw_shaft(&k, &a, &b, 0.3, [1.0; 3], None, 0.0);
        let r = k.focal_px * 0.3 / z;
        let area = 60.0 * 2.0 * r + std::f64::consts::PI * r * r;
        assert!(
            (coverage(&layer) / area - 1.0).abs() < 0.02,
            "{} vs {area}",
            coverage(&layer)
        );
        // A rod reaching far outside the frame and behind the lens is clipped, not lost.
        layer.clear();
        let far = Point3::new(400.0, -300.0, -5.0);
        layer.draw_shaft(
            &k,
            &Point3::new(0.0, 0.0, z),
            &far,
            0.3,
            [1.0; 3],
            None,
            0.0,
        );
        assert!(coverage(&layer) > 20.0);
        // Liang-Barsky clipping.
        assert_eq!(
            clip_segment([-10.0, 0.0], [10.0, 0.0], 0.0, 5.0),
            Some((0.5, 0.75))
        );
        assert_eq!(clip_segment([-10.0, -1.0], [10.0, -1.0], 0.0, 5.0), None);
    }
}
