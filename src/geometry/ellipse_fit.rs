//! Fitting an ellipse to points on its rim, robust to points that are not on it.
//!
//! The fit is algebraic least squares on the conic `a x^2 + b xy + c y^2 + d x + e y + f = 0`
//! under the constraint `a + c = 1`: the trace of the quadratic block, which rotating or
//! translating the points does not change, so the fit does not depend on the image axes (unlike
//! `f = 1`, which fails for conics through the origin). It is solved in coordinates centred on
//! the points' mean and scaled to unit RMS radius, for conditioning.
//!
//! Robustness: points that are not on the rim (where something in front hides it, the rim
//! found is nearer the centre than the true one) are dropped by refitting a few times on the
//! points whose signed Sampson distance to the current fit (`Ellipse::inside_distance_px`, the
//! first-order geometric distance, negative inside) lies within a band: at most
//! `max(outside_px, k_sigma * sigma)` outside and `max(inside_px, k_sigma * sigma)` inside, where
//! `sigma` is the robust scale `1.4826 * median |distance|` of the points kept so far. The band
//! is narrower inside because occlusion only ever moves rim points inwards.

use super::ellipse::{from_conic, Ellipse};
use nalgebra::{Matrix3, SMatrix, SVector};

/// How the robust fit keeps and drops points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RobustFit {
    /// Rounds of fit-then-reselect; the last round's fit is returned.
    pub rounds: usize,
    /// The band's least reach outside the fit, px.
    pub outside_px: f64,
    /// The band's least reach inside the fit, px.
    pub inside_px: f64,
    /// The band's reach in robust standard deviations of the kept points' distances.
    pub k_sigma: f64,
}

/// Fewest points a fit is made from (five unknowns, and a margin against noise).
pub(crate) const MIN_POINTS: usize = 8;

/// The least-squares ellipse through `points` (px), or None when they do not determine one
/// (fewer than [`MIN_POINTS`], collinear, or the best conic is not a real ellipse).
pub(crate) fn fit_ellipse(points: &[[f64; 2]]) -> Option<Ellipse> {
    if points.len() < MIN_POINTS {
        return None;
    }
    let n = points.len() as f64;
    let mean = points
        .iter()
        .fold([0.0, 0.0], |m, p| [m[0] + p[0] / n, m[1] + p[1] / n]);
    let rms = (points
        .iter()
        .map(|p| (p[0] - mean[0]).powi(2) + (p[1] - mean[1]).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    if !(rms.is_finite() && rms > 0.0) {
        return None;
    }
    // With c = 1 - a: a (x^2 - y^2) + b xy + d x + e y + f = -y^2, five unknowns; normal
    // equations.
    let mut ata = SMatrix::<f64, 5, 5>::zeros();
    let mut atb = SVector::<f64, 5>::zeros();
    for p in points {
        let (x, y) = ((p[0] - mean[0]) / rms, (p[1] - mean[1]) / rms);
        let row = SVector::<f64, 5>::new(x * x - y * y, x * y, x, y, 1.0);
        ata += row * row.transpose();
        atb += row * (-y * y);
    }
    let sol = ata.lu().solve(&atb)?;
    let (a, b, d, e, f) = (sol[0], sol[1], sol[2], sol[3], sol[4]);
    let c = 1.0 - a;
    let scaled = Matrix3::new(
        a,
        0.5 * b,
        0.5 * d,
        0.5 * b,
        c,
        0.5 * e,
        0.5 * d,
        0.5 * e,
        f,
    );
    // Back to pixels: (x, y, 1) = T (u, v, 1).
    let t = Matrix3::new(
        1.0 / rms,
        0.0,
        -mean[0] / rms,
        0.0,
        1.0 / rms,
        -mean[1] / rms,
        0.0,
        0.0,
        1.0,
    );
    from_conic(&(t.transpose() * scaled * t))
}

/// [`fit_ellipse`] with the outliers dropped as the module doc says; also returns how many
/// points the final fit kept. None when no round can fit.
pub(crate) fn fit_ellipse_robust(points: &[[f64; 2]], rule: RobustFit) -> Option<(Ellipse, usize)> {
    let mut keep = vec![true; points.len()];
    let mut fit = None;
    for _ in 0..rule.rounds.max(1) {
        let kept: Vec<[f64; 2]> = points
            .iter()
            .zip(&keep)
            .filter_map(|(p, &k)| k.then_some(*p))
            .collect();
        let e = fit_ellipse(&kept)?;
        let dist: Vec<f64> = points
            .iter()
            .map(|p| e.inside_distance_px(p[0], p[1]))
            .collect();
        let mut abs: Vec<f64> = dist
            .iter()
            .zip(&keep)
            .filter_map(|(d, &k)| k.then_some(d.abs()))
            .collect();
        let sigma = 1.4826 * median(&mut abs);
        let (out, ins) = (
            rule.outside_px.max(rule.k_sigma * sigma),
            rule.inside_px.max(rule.k_sigma * sigma),
        );
        fit = Some((e, kept.len()));
        for (k, d) in keep.iter_mut().zip(&dist) {
            *k = *d <= out && *d > -ins;
        }
    }
    fit
}

/// The median (mean of the middle two for an even count); 0 for none. Reorders `values`.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f64::total_cmp);
    let m = values.len() / 2;
    if values.len() % 2 == 1 {
        values[m]
    } else {
        0.5 * (values[m - 1] + values[m])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    /// `n` points on the ellipse `(centre, a, b, angle)`, from parameter `t0` over `span`.
    fn rim(centre: [f64; 2], a: f64, b: f64, angle: f64, n: usize, span: f64) -> Vec<[f64; 2]> {
        (0..n)
            .map(|k| {
                let t = span * k as f64 / n as f64;
                let (x, y) = (a * t.cos(), b * t.sin());
                [
                    centre[0] + x * angle.cos() - y * angle.sin(),
                    centre[1] + x * angle.sin() + y * angle.cos(),
                ]
            })
            .collect()
    }

    const RULE: RobustFit = RobustFit {
        rounds: 4,
        outside_px: 0.2,
        inside_px: 0.1,
        k_sigma: 2.0,
    };

    #[test]
    fn exact_rim_points_give_back_their_ellipse() {
        let pts = rim([61.3, 70.8], 8.4, 7.1, 0.6, 40, TAU);
        let e = fit_ellipse(&pts).unwrap();
        assert!((e.centre[0] - 61.3).abs() < 1e-9 && (e.centre[1] - 70.8).abs() < 1e-9);
        assert!((e.semi_major - 8.4).abs() < 1e-9 && (e.semi_minor - 7.1).abs() < 1e-9);
        assert!((e.angle_rad - 0.6).abs() < 1e-9, "{}", e.angle_rad);
        // Part of the rim still determines it.
        let arc = fit_ellipse(&rim([10.0, 12.0], 5.0, 4.0, -0.3, 20, 0.4 * TAU)).unwrap();
        assert!((arc.centre[0] - 10.0).abs() < 1e-9 && (arc.centre[1] - 12.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_or_degenerate_points_give_none() {
        assert!(fit_ellipse(&rim([0.0, 0.0], 3.0, 2.0, 0.0, MIN_POINTS - 1, TAU)).is_none());
        let line: Vec<[f64; 2]> = (0..12).map(|k| [k as f64, 2.0 * k as f64]).collect();
        assert!(fit_ellipse(&line).is_none());
        assert!(fit_ellipse_robust(&line, RULE).is_none());
    }

    #[test]
    fn points_pulled_inwards_are_dropped() {
        // A circle of radius 8 whose rim is hidden over a sixth of its turn: those rim points
        // were found on the occluder's edge, 3 px inside. A plain fit is pulled off centre;
        // the robust fit drops them and recovers the circle.
        let mut pts = rim([40.0, 40.0], 8.0, 8.0, 0.0, 60, TAU);
        for p in pts.iter_mut().take(10) {
            let (dx, dy) = (p[0] - 40.0, p[1] - 40.0);
            *p = [40.0 + dx * 5.0 / 8.0, 40.0 + dy * 5.0 / 8.0];
        }
        let plain = fit_ellipse(&pts).unwrap();
        let off =
            |e: &Ellipse| ((e.centre[0] - 40.0).powi(2) + (e.centre[1] - 40.0).powi(2)).sqrt();
        assert!(off(&plain) > 0.3, "{}", off(&plain));
        let (robust, kept) = fit_ellipse_robust(&pts, RULE).unwrap();
        assert!(off(&robust) < 1e-6, "{}", off(&robust));
        assert_eq!(kept, 50);
    }

    #[test]
    fn median_of_odd_even_and_none() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }
}
