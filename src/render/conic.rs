//! An ellipse prepared for per-pixel coverage: the conic re-expressed about its centre in
//! `f32`, so that each evaluation is a handful of multiply-adds and stays precise far from the
//! image origin, with a distance estimate that is exact for circles (so anti-aliasing and the
//! defocus ramps keep a disc's area).

use crate::geometry::Ellipse;

/// The ellipse as `q(x) = a x^2 + 2 b x y + c y^2 = 1` with `(x, y)` taken from the centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct CentredConic {
    pub u0: f32,
    pub v0: f32,
    a: f32,
    b: f32,
    c: f32,
    /// Semi-major axis, in the ellipse's units: bounds the ellipse in every direction.
    pub reach: f32,
}

impl CentredConic {
    /// Re-centres an ellipse's conic (its linear terms vanish about the centre) and scales it
    /// to 1 on the rim.
    pub(crate) fn new(e: &Ellipse) -> Self {
        let m = &e.conic;
        let (u0, v0) = (e.centre[0], e.centre[1]);
        let x = nalgebra::Vector3::new(u0, v0, 1.0);
        // About the centre the conic is x^T A x + k with k < 0 (inside is negative).
        let k = x.dot(&(m * x));
        let s = if k < 0.0 { -1.0 / k } else { 0.0 };
        let (a, b, c) = (
            m[(0, 0)] * s,
            0.5 * (m[(0, 1)] + m[(1, 0)]) * s,
            m[(1, 1)] * s,
        );
        CentredConic {
            u0: u0 as f32,
            v0: v0 as f32,
            a: a as f32,
            b: b as f32,
            c: c as f32,
            reach: e.semi_major as f32,
        }
    }

    /// Signed distance to the rim (negative inside), in the ellipse's units: the first-order
    /// estimate `(rho - 1) / |grad rho|` of the "elliptical radius" `rho = sqrt(q)`, exact for
    /// a circle at any distance and for an ellipse on its axes.
    #[inline(always)]
    pub(crate) fn signed_distance(&self, u: f32, v: f32) -> f32 {
        let (x, y) = (u - self.u0, v - self.v0);
        let (gx, gy) = (self.a * x + self.b * y, self.b * x + self.c * y);
        let q = x * gx + y * gy;
        let g = (gx * gx + gy * gy).sqrt();
        if g > 1e-20 {
            // grad rho = A x / rho, so (rho - 1) / |grad rho| = (q - rho) / |A x|.
            (q - q.sqrt()) / g
        } else {
            -self.reach
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project_disc, CameraPose, Pinhole, Point3, Vec3};

    #[test]
    fn distance_is_exact_for_circles_and_agrees_on_the_rim() {
        let k = Pinhole::from_fov(128, 14f64.to_radians());
        let cam = CameraPose::looking_down(Point3::new(0.0, 0.0, 30.0));
        let circle = project_disc(&k, &cam, &Point3::new(0.0, 0.0, -8.0), &Vec3::z(), 0.6).unwrap();
        let c = CentredConic::new(&circle);
        let r = circle.semi_major;
        for (du, dv) in [
            (0.0f64, 9.0f64),
            (7.0, -3.0),
            (-12.0, 1.0),
            (2.0, 2.0),
            (0.5, 0.0),
        ] {
            let d = c.signed_distance((64.0 + du) as f32, (64.0 + dv) as f32) as f64;
            let exact = (du * du + dv * dv).sqrt() - r;
            assert!((d - exact).abs() < 1e-4, "{d} vs {exact}");
        }
        // A tilted, off-axis disc: zero on the rim (where the f64 estimate is zero too), and
        // the same sign as it elsewhere.
        let n = Vec3::new(0.4, -0.2, 1.0);
        let e = project_disc(&k, &cam, &Point3::new(3.0, 2.0, -8.0), &n, 0.6).unwrap();
        let c = CentredConic::new(&e);
        for t in 0..16 {
            let a = t as f64 * std::f64::consts::TAU / 16.0;
            let (ca, sa) = (e.angle_rad.cos(), e.angle_rad.sin());
            let (x, y) = (e.semi_major * a.cos(), e.semi_minor * a.sin());
            let (u, v) = (e.centre[0] + ca * x - sa * y, e.centre[1] + sa * x + ca * y);
            assert!(e.inside_distance_px(u, v).abs() < 1e-6);
            assert!((c.signed_distance(u as f32, v as f32)).abs() < 1e-3);
            for s in [0.5, 1.5, 3.0] {
                let (uu, vv) = (
                    e.centre[0] + (u - e.centre[0]) * s,
                    e.centre[1] + (v - e.centre[1]) * s,
                );
                let fast = c.signed_distance(uu as f32, vv as f32) as f64;
                assert_eq!(fast < 0.0, e.inside_distance_px(uu, vv) < 0.0);
            }
        }
    }
}
