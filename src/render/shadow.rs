//! The instrument's shadow on the retina, cast by the endo-illuminator modelled as a small
//! light a few millimetres above its spot (inside the eye).
//!
//! A point light projects the shaft and the marker disc onto the retina plane exactly like a
//! pinhole camera placed at the light: the shaft's shadow is a tapered band (widths scale with
//! the magnification `H / (H - h)`, which is linear along the band) and the disc's shadow is an
//! ellipse from the same conic machinery as the marker's image. The light's finite size gives
//! a penumbra that widens with the occluder's height above the retina.

use super::conic::CentredConic;
use crate::geometry::{project_disc, CameraPose, Pinhole, Point3};
use crate::scene::SceneSnapshot;

/// Height of the light above the retina plane, mm (a light pipe's tip inside the eye).
pub(crate) const LIGHT_HEIGHT_MM: f64 = 8.0;
/// Effective diameter of the light source, mm: sets the penumbra.
const LIGHT_SIZE_MM: f64 = 0.8;
/// Narrowest half-width of the soft shadow edge, mm (scatter in the retina).
const MIN_SOFT_MM: f64 = 0.04;
/// Occluders above this fraction of the light's height are ignored: their shadows would be
/// magnified beyond 4x and washed out by the penumbra.
const MAX_OCCLUDER_FRACTION: f64 = 0.75;

/// Where the shadows fall this frame, in retina-plane mm relative to the eye's pole (the same
/// coordinates the fundus texture uses).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shadow {
    shaft: Option<Band>,
    disc: Option<(CentredConic, f32, [f32; 4])>,
    /// Bounding box `[x0, y0, x1, y1]` of both, mm; outside it there is no shadow.
    bbox: [f32; 4],
}

/// A tapered band `a -> a + d` with half-width `r0 + t dr` and edge softness `s0 + t ds`.
#[derive(Debug, Clone, Copy)]
struct Band {
    a: [f32; 2],
    d: [f32; 2],
    inv_len2: f32,
    /// Unit normal of the axis, and the farthest from the axis line the band reaches: most
    /// pixels are rejected by one dot product.
    normal: [f32; 2],
    reach: f32,
    r0: f32,
    dr: f32,
    s0: f32,
    ds: f32,
}

impl Shadow {
    /// Casts the shadows of the shaft (if `with_shaft`) and of the marker disc from a light
    /// above the spot centre `spot_mm` (retina-plane mm relative to the pole). `blur_mm`
    /// widens every edge (the retina's defocus, in mm on the retina).
    pub(crate) fn cast(
        snap: &SceneSnapshot,
        spot_mm: [f64; 2],
        with_shaft: bool,
        blur_mm: f64,
    ) -> Shadow {
        let plane_z = snap.retina_plane().z_mm;
        let (ex, ey) = (snap.eye_centre_mm.x, snap.eye_centre_mm.y);
        let light = Point3::new(ex + spot_mm[0], ey + spot_mm[1], plane_z + LIGHT_HEIGHT_MM);
        let h_max = MAX_OCCLUDER_FRACTION * LIGHT_HEIGHT_MM;
        let height = |p: &Point3| p.z - plane_z;
        // Projection from the light onto the plane, relative to the pole, and magnification.
        let project = |p: &Point3| {
            let m = LIGHT_HEIGHT_MM / (LIGHT_HEIGHT_MM - height(p));
            let x = light.x + (p.x - light.x) * m - ex;
            let y = light.y + (p.y - light.y) * m - ey;
            ([x, y], m)
        };
        let soft = |m: f64| MIN_SOFT_MM + 0.5 * LIGHT_SIZE_MM * (m - 1.0) + blur_mm.max(0.0);
        let mut bbox = [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ];
        let mut grow = |c: [f64; 2], reach: f64| {
            bbox[0] = bbox[0].min((c[0] - reach) as f32);
            bbox[1] = bbox[1].min((c[1] - reach) as f32);
            bbox[2] = bbox[2].max((c[0] + reach) as f32);
            bbox[3] = bbox[3].max((c[1] + reach) as f32);
        };

        let mut shaft = None;
        let (tip, top) = (snap.tip_mm, snap.trocar_mm);
        if with_shaft && height(&tip) < h_max {
            let top = if height(&top) > h_max {
                let t = (h_max - height(&tip)) / (height(&top) - height(&tip));
                tip + (top - tip) * t
            } else {
                top
            };
            let (a, ma) = project(&tip);
            let (b, mb) = project(&top);
            let r = snap.shaft_radius_mm;
            let (ra, rb) = (r * ma, r * mb);
            let (sa, sb) = (soft(ma), soft(mb));
            let d = [b[0] - a[0], b[1] - a[1]];
            grow(a, ra + 2.0 * sa);
            grow(b, rb + 2.0 * sb);
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt().max(1e-12);
            shaft = Some(Band {
                a: [a[0] as f32, a[1] as f32],
                d: [d[0] as f32, d[1] as f32],
                inv_len2: (1.0 / (len * len)) as f32,
                normal: [(-d[1] / len) as f32, (d[0] / len) as f32],
                reach: (ra.max(rb) + sa.max(sb)) as f32,
                r0: ra as f32,
                dr: (rb - ra) as f32,
                s0: sa as f32,
                ds: (sb - sa) as f32,
            });
        }

        let mut disc = None;
        let marker = snap.marker_centre_mm;
        if height(&marker) < h_max {
            // A virtual pinhole at the light looking down, focal length = H: its "pixels" are
            // millimetres on the retina plane, with u = x - light.x and v = light.y - y.
            let k = Pinhole {
                size_px: 0,
                focal_px: LIGHT_HEIGHT_MM,
                cx: 0.0,
                cy: 0.0,
            };
            let cam = CameraPose::looking_down(light);
            let e = project_disc(&k, &cam, &marker, &snap.shaft_axis, snap.marker_radius_mm);
            if let Some(e) = e {
                let conic = CentredConic::new(&e);
                let (_, m) = project(&marker);
                let s = soft(m);
                let centre = [light.x + e.centre[0] - ex, light.y - e.centre[1] - ey];
                let reach = e.semi_major + 2.0 * s;
                grow(centre, reach);
                let (cx, cy, r) = (centre[0] as f32, centre[1] as f32, reach as f32);
                disc = Some((conic, s as f32, [cx - r, cy - r, cx + r, cy + r]));
            }
        }
        Shadow { shaft, disc, bbox }
    }

    /// Whether any shadow falls this frame.
    pub(crate) fn is_empty(&self) -> bool {
        self.shaft.is_none() && self.disc.is_none()
    }

    /// Whether any shadow may fall on the segment `p -> q` (mm from the pole).
    pub(crate) fn may_touch(&self, p: [f64; 2], q: [f64; 2]) -> bool {
        let b = self.bbox.map(|x| x as f64);
        p[0].max(q[0]) >= b[0]
            && p[0].min(q[0]) <= b[2]
            && p[1].max(q[1]) >= b[1]
            && p[1].min(q[1]) <= b[3]
    }

    /// Fraction of the light blocked at `(x, y)` mm from the pole, [0, 1].
    #[inline(always)]
    pub(crate) fn occlusion(&self, x: f32, y: f32, light_xy: [f32; 2]) -> f32 {
        if x < self.bbox[0] || y < self.bbox[1] || x > self.bbox[2] || y > self.bbox[3] {
            return 0.0;
        }
        let mut occ = 0f32;
        if let Some(b) = self
            .shaft
            .as_ref()
            .filter(|b| ((x - b.a[0]) * b.normal[0] + (y - b.a[1]) * b.normal[1]).abs() < b.reach)
        {
            let (px, py) = (x - b.a[0], y - b.a[1]);
            let t = ((px * b.d[0] + py * b.d[1]) * b.inv_len2).clamp(0.0, 1.0);
            let (qx, qy) = (px - t * b.d[0], py - t * b.d[1]);
            let dist = (qx * qx + qy * qy).sqrt();
            let (r, s) = (b.r0 + t * b.dr, b.s0 + t * b.ds);
            occ = ((r - dist) / (2.0 * s) + 0.5).clamp(0.0, 1.0);
        }
        if let Some((c, s, _)) = self
            .disc
            .as_ref()
            .filter(|(_, _, bb)| x >= bb[0] && y >= bb[1] && x <= bb[2] && y <= bb[3])
        {
            // Back to the light's virtual image coordinates (u right, v = -y).
            let d = c.signed_distance(x - light_xy[0], light_xy[1] - y);
            occ = occ.max((0.5 - d / (2.0 * s)).clamp(0.0, 1.0));
        }
        occ
    }
}

/// The light's position in the plane relative to the pole, as [`Shadow::occlusion`] wants it.
pub(crate) fn light_xy(spot_mm: [f64; 2]) -> [f32; 2] {
    [spot_mm[0] as f32, spot_mm[1] as f32]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec3;

    pub(crate) fn snapshot() -> SceneSnapshot {
        let tip = Point3::new(0.0, 0.0, -10.0);
        let axis = Vec3::new(-0.6, 0.0, 0.8);
        SceneSnapshot {
            time_s: 0.0,
            camera: CameraPose::looking_down(Point3::new(0.0, 0.0, 29.0)),
            focus_height_mm: 0.0,
            eye_centre_mm: Point3::origin(),
            retina_radius_mm: 11.0,
            trocar_mm: tip + axis * 20.0,
            tip_mm: tip,
            shaft_axis: axis,
            marker_centre_mm: tip + axis * 1.5,
            marker_radius_mm: 0.6,
            shaft_radius_mm: 0.3,
        }
    }

    #[test]
    fn shadow_falls_away_from_the_light_and_starts_at_the_tip() {
        let snap = snapshot();
        let spot = [2.0, 0.0];
        let s = Shadow::cast(&snap, spot, true, 0.0);
        let l = light_xy(spot);
        // The tip is 1 mm above the retina: its shadow is displaced away from the light (-x).
        let m = LIGHT_HEIGHT_MM / (LIGHT_HEIGHT_MM - 1.0);
        let tip_shadow_x = (2.0 + (0.0 - 2.0) * m) as f32;
        assert!(s.occlusion(tip_shadow_x, 0.0, l) > 0.9);
        // The shaft rises towards -x: its shadow continues that way; nothing on the other side.
        assert!(s.occlusion(tip_shadow_x - 1.0, 0.0, l) > 0.9);
        assert_eq!(s.occlusion(2.5, 0.0, l), 0.0);
        assert_eq!(s.occlusion(tip_shadow_x, 3.0, l), 0.0);
        assert!(s.may_touch([-5.0, 0.1], [5.0, 0.2]));
        assert!(!s.may_touch([-5.0, 6.0], [5.0, 6.5]));
        // Without the shaft only the disc's shadow remains, around the marker's projection.
        let d = Shadow::cast(&snap, spot, false, 0.0);
        let mk = snap.marker_centre_mm;
        let mm = LIGHT_HEIGHT_MM / (LIGHT_HEIGHT_MM - (mk.z + 11.0));
        let mx = (2.0 + (mk.x - 2.0) * mm) as f32;
        assert!(d.occlusion(mx, 0.0, l) > 0.9);
        assert_eq!(d.occlusion(tip_shadow_x - 4.0, 0.0, l), 0.0);
    }

    #[test]
    fn edge_is_soft() {
        let snap = snapshot();
        let s = Shadow::cast(&snap, [2.0, 0.0], true, 0.0);
        let l = light_xy([2.0, 0.0]);
        let x = -3.0f32;
        let mut seen_partial = false;
        for i in 0..200 {
            let occ = s.occlusion(x, i as f32 * 0.01, l);
            seen_partial |= occ > 0.05 && occ < 0.95;
        }
        assert!(seen_partial);
    }
}
