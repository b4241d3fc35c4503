//! Locating the instrument's marker in a frame from its pixels alone, for the visual-servo
//! baseline: the centre of the ellipse its rim images to (the paper's marker model, 3.1.1: a
//! circle that images as an ellipse, whose centre gives the instrument's position).
//!
//! 1. **Which pixels are marker.** The marker is the one light-green thing in a microscope
//!    image of a red-orange fundus (`render::instrument::MARKER_RGB`), so a pixel belongs to it
//!    when its green channel exceeds its red and exceeds its blue by the factor
//!    [`GREEN_OVER_BLUE`], and is at least [`MIN_GREEN`] bright (the field stop's black surround
//!    and dark, noisy vessels stay out). Two tests because the light's colour temperature tints
//!    everything: under warm light the marker turns yellowish (green barely above red) while the
//!    steel shaft's blue drops, under cool light the shaft's green nears its red but its blue
//!    exceeds its green; the fundus is red in every light. The marker's albedo has green 1.6
//!    times red and blue where the shaft's has about 1, so no light moves the shaft into both.
//! 2. **A first guess:** the centroid of those pixels, each weighted by its excess green
//!    (`g - max(r, b)`), pixel `(i, j)` at its centre `(i + 0.5, j + 0.5)`. It is biased: the
//!    shaft runs through the disc and hides the half-strip between the disc's centre and its
//!    rim on the trocar's side (that part of the shaft is nearer the camera), so the visible
//!    pixels' centroid sits away from the trocar, by about a quarter of the marker's radius.
//! 3. **Rim points.** Along [`RAYS`] rays from the centroid, the greenness `s = g - (r + b) / 2`
//!    (linear in each pixel's marker coverage, about 0.37 of the light on the marker, near 0 on
//!    the steel shaft, negative on the fundus) is sampled bilinearly every [`RAY_STEP_PX`]. The
//!    rim is the outermost fall through the midpoint between the ray's own inside level (the
//!    highest `s` in the [`INSIDE_WINDOW_PX`] before the fall) and outside level (the median `s`
//!    between [`OUTSIDE_NEAR_PX`] and [`OUTSIDE_FAR_PX`] beyond it): local levels, because what
//!    lies outside differs around the rim (fundus, the shaft behind the disc on the tip's side,
//!    the instrument's shadow), and a defocused edge is a ramp whose midpoint is the edge
//!    whatever its two sides. The fall is first found at a global level, the midpoint between
//!    the disc's interior and the fundus in a ring around it.
//! 4. **The ellipse:** the robust conic fit of those points (`geometry::ellipse_fit`), which
//!    drops the rays that ended on the shaft's edge inside the disc.
//!
//! The constants were chosen on the render train splits of the quick and paper-plus pipelines
//! by the mean localisation error against the exact labels (the projected marker centre),
//! never on a test split.

use super::stats::percentile;
use crate::geometry::ellipse_fit::{fit_ellipse_robust, RobustFit};
use crate::geometry::Ellipse;

/// A marker pixel's green exceeds its blue by this factor (and its red at all).
pub(crate) const GREEN_OVER_BLUE: f64 = 1.15;
/// A marker pixel's green is at least this bright (8-bit grey levels).
pub(crate) const MIN_GREEN: u8 = 24;
/// Rays cast from the centroid to find the rim.
pub(crate) const RAYS: usize = 64;
/// Sampling step along a ray, px.
pub(crate) const RAY_STEP_PX: f64 = 0.25;
/// A ray's inside level: the highest greenness within this distance before its fall, px.
pub(crate) const INSIDE_WINDOW_PX: f64 = 2.0;
/// A ray's outside level: the median greenness from this far beyond its fall...
pub(crate) const OUTSIDE_NEAR_PX: f64 = 1.0;
/// ...to this far, px.
pub(crate) const OUTSIDE_FAR_PX: f64 = 2.0;
/// The robust fit's band (see `geometry::ellipse_fit`).
pub(crate) const FIT: RobustFit = RobustFit {
    rounds: 4,
    outside_px: 0.2,
    inside_px: 0.1,
    k_sigma: 2.0,
};

/// Where the marker was found in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MarkerFix {
    /// The excess-green centroid `(u, v)`, px (step 2).
    pub centroid: [f64; 2],
    /// The fitted rim ellipse (step 4), None when too few rim points were found or the fit is
    /// implausible (its centre more than a marker radius from the centroid, or its axes far
    /// from the marker's size).
    pub ellipse: Option<Ellipse>,
}

impl MarkerFix {
    /// The best estimate of the marker's image position, px: the ellipse's centre, else the
    /// centroid.
    pub(crate) fn centre(&self) -> [f64; 2] {
        self.ellipse.map_or(self.centroid, |e| e.centre)
    }
}

/// How well the marker was located on a set of frames in which it is in view, against the
/// exact labels (the projected marker centre `marker_u_px, marker_v_px`).
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct Localisation {
    /// Frames with the marker in view.
    pub frames: usize,
    /// Of those, frames on which the marker was located at all.
    pub located: usize,
    /// Of those, frames on which the rim's ellipse was fitted (the rest fall back to the
    /// centroid).
    pub fitted: usize,
    /// Per located frame: the distance from the label of the estimate the servo uses
    /// ([`MarkerFix::centre`]), px.
    pub error_px: Vec<f64>,
    /// Per located frame: the distance from the label of the plain centroid, px.
    pub centroid_error_px: Vec<f64>,
}

impl Localisation {
    /// Adds one frame with the marker in view: what was found (if anything) and the label. A
    /// frame whose label is not finite (only a corrupt dataset has one) is not counted.
    pub(crate) fn add(&mut self, fix: Option<&MarkerFix>, label_px: [f64; 2]) {
        if !label_px.iter().all(|x| x.is_finite()) {
            return;
        }
        let dist =
            |p: [f64; 2]| ((p[0] - label_px[0]).powi(2) + (p[1] - label_px[1]).powi(2)).sqrt();
        self.frames += 1;
        if let Some(f) = fix {
            self.located += 1;
            self.fitted += usize::from(f.ellipse.is_some());
            self.error_px.push(dist(f.centre()));
            self.centroid_error_px.push(dist(f.centroid));
        }
    }
}

/// Whether pixel `px` (RGB) looks like the marker, and its excess green if so.
fn excess_green(px: &[u8]) -> Option<f64> {
    let (r, g, b) = (px[0] as f64, px[1] as f64, px[2] as f64);
    (px[1] >= MIN_GREEN && g > r && g >= GREEN_OVER_BLUE * b).then(|| g - r.max(b))
}

/// The marker in a `resolution` x `resolution` RGB frame (top row first), or None if no pixel
/// looks like the marker.
pub(crate) fn locate_marker(rgb: &[u8], resolution: u32) -> Option<MarkerFix> {
    let n = resolution as usize;
    if rgb.len() < n * n * 3 {
        return None;
    }
    let at = |i: usize| ((i % n) as f64 + 0.5, (i / n) as f64 + 0.5);
    let (mut wsum, mut usum, mut vsum, mut wmax, mut count) = (0.0f64, 0.0, 0.0, 0.0f64, 0usize);
    for (i, px) in rgb.chunks_exact(3).take(n * n).enumerate() {
        if let Some(w) = excess_green(px) {
            let (u, v) = at(i);
            wsum += w;
            usum += w * u;
            vsum += w * v;
            wmax = wmax.max(w);
            count += 1;
        }
    }
    if wsum <= 0.0 {
        return None;
    }
    let centroid = [usum / wsum, vsum / wsum];
    let s: Vec<f64> = rgb
        .chunks_exact(3)
        .take(n * n)
        .map(|p| p[1] as f64 - 0.5 * (p[0] as f64 + p[2] as f64))
        .collect();
    // The marker's radius as if every marker pixel were a full disc, px.
    let radius = (count as f64 / std::f64::consts::PI).sqrt();
    let ellipse = global_level(rgb, &s, n, centroid, radius, wmax).and_then(|level| {
        let points = rim_points(&s, n, centroid, radius, level);
        let (e, _) = fit_ellipse_robust(&points, FIT)?;
        let off =
            ((e.centre[0] - centroid[0]).powi(2) + (e.centre[1] - centroid[1]).powi(2)).sqrt();
        let plausible = off <= radius.max(1.0)
            && e.semi_major <= 2.0 * radius + 2.0
            && e.semi_minor >= 0.25 * radius;
        plausible.then_some(e)
    });
    Some(MarkerFix { centroid, ellipse })
}

/// The midpoint between the disc's interior greenness (median over the marker pixels at least
/// half as green as the greenest) and the fundus's (median over the non-marker pixels in the
/// ring 1.6 to 2.4 marker radii from the centroid, inside the field stop); None with fewer than
/// five fundus pixels.
fn global_level(
    rgb: &[u8],
    s: &[f64],
    n: usize,
    centroid: [f64; 2],
    radius: f64,
    wmax: f64,
) -> Option<f64> {
    let (mut inside, mut outside) = (Vec::new(), Vec::new());
    let (r0, r1) = (1.6 * radius + 1.0, 2.4 * radius + 2.0);
    for (i, px) in rgb.chunks_exact(3).take(n * n).enumerate() {
        match excess_green(px) {
            Some(w) if w >= 0.5 * wmax => inside.push(s[i]),
            Some(_) => {}
            None => {
                let (u, v) = ((i % n) as f64 + 0.5, (i / n) as f64 + 0.5);
                let d = ((u - centroid[0]).powi(2) + (v - centroid[1]).powi(2)).sqrt();
                // Black beyond the field stop is not fundus.
                if d > r0 && d < r1 && px[1] >= 4 {
                    outside.push(s[i]);
                }
            }
        }
    }
    if outside.len() < 5 {
        return None;
    }
    Some(0.5 * (median(&inside)? + median(&outside)?))
}

/// The median (the mean of the middle two of an even count); None for no values.
fn median(values: &[f64]) -> Option<f64> {
    percentile(values, 50.0)
}

/// Greenness at image point `(u, v)` px by bilinear interpolation between pixel centres; None
/// where the four neighbours are not all inside the frame.
fn sample(s: &[f64], n: usize, u: f64, v: f64) -> Option<f64> {
    let (x, y) = (u - 0.5, v - 0.5);
    let (i, j) = (x.floor(), y.floor());
    if i < 0.0 || j < 0.0 || i + 1.0 >= n as f64 || j + 1.0 >= n as f64 {
        return None;
    }
    let (fx, fy) = (x - i, y - j);
    let (i, j) = (i as usize, j as usize);
    let at = |a: usize, b: usize| s[b * n + a];
    Some(
        at(i, j) * (1.0 - fx) * (1.0 - fy)
            + at(i + 1, j) * fx * (1.0 - fy)
            + at(i, j + 1) * (1.0 - fx) * fy
            + at(i + 1, j + 1) * fx * fy,
    )
}

/// The last index `k` in `range` of `profile` where it falls through `level` (`profile[k] >=
/// level > profile[k + 1]`), with the fall's sub-sample position `k + fraction`.
fn last_fall(profile: &[f64], range: std::ops::Range<usize>, level: f64) -> Option<(usize, f64)> {
    let end = range.end.min(profile.len());
    (range.start..end.saturating_sub(1))
        .rev()
        .find(|&k| profile[k] >= level && profile[k + 1] < level)
        .map(|k| {
            let f = (profile[k] - level) / (profile[k] - profile[k + 1]);
            (k, k as f64 + f)
        })
}

/// The rim points found along the rays (step 3 of the module doc), px.
fn rim_points(s: &[f64], n: usize, centroid: [f64; 2], radius: f64, level: f64) -> Vec<[f64; 2]> {
    let reach = 2.5 * radius + 4.0;
    let steps = |px: f64| (px / RAY_STEP_PX) as usize;
    let mut points = Vec::with_capacity(RAYS);
    for k in 0..RAYS {
        let t = std::f64::consts::TAU * k as f64 / RAYS as f64;
        let (du, dv) = (t.cos(), t.sin());
        let mut profile = Vec::new();
        let mut r = 0.0;
        while r < reach {
            match sample(s, n, centroid[0] + r * du, centroid[1] + r * dv) {
                Some(x) => profile.push(x),
                None => break,
            }
            r += RAY_STEP_PX;
        }
        let Some((k0, _)) = last_fall(&profile, 0..profile.len(), level) else {
            continue;
        };
        let back = k0.saturating_sub(steps(INSIDE_WINDOW_PX));
        let inside = profile[back..=k0].iter().cloned().fold(f64::MIN, f64::max);
        let far = (k0 + 1 + steps(OUTSIDE_FAR_PX)).min(profile.len());
        let near = (k0 + 1 + steps(OUTSIDE_NEAR_PX)).min(far);
        let Some(outside) = median(&profile[near..far]) else {
            continue;
        };
        let local = 0.5 * (inside + outside);
        let window = back..k0 + steps(INSIDE_WINDOW_PX);
        if let Some((_, at)) = last_fall(&profile, window, local) {
            let r = at * RAY_STEP_PX;
            points.push([centroid[0] + r * du, centroid[1] + r * dv]);
        }
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Split;
    use crate::env::Environment;
    use crate::pipeline::config::*;

    #[test]
    fn the_centroid_of_a_painted_marker() {
        let n = 8u32;
        let mut rgb = vec![0u8; (n * n * 3) as usize];
        for (i, px) in rgb.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[120, 40, 20]); // fundus-like red
            let (u, v) = (i % 8, i / 8);
            if (u == 2 || u == 3) && v == 5 {
                px.copy_from_slice(&[100, 160, 100]);
            }
        }
        let fix = locate_marker(&rgb, n).unwrap();
        let [u, v] = fix.centroid;
        assert!(
            (u - 3.0).abs() < 1e-12 && (v - 5.5).abs() < 1e-12,
            "({u}, {v})"
        );
        // The two pixels' rim is symmetric about the same point.
        let c = fix.centre();
        assert!(
            (c[0] - 3.0).abs() < 1e-9 && (c[1] - 5.5).abs() < 1e-9,
            "{c:?}"
        );
        assert_eq!(locate_marker(&[0; 8 * 8 * 3], 8), None);
        assert_eq!(locate_marker(&[0; 5], 8), None);
    }

    #[test]
    fn localisation_counts_and_measures_against_the_label() {
        let mut l = Localisation::default();
        let fix = MarkerFix {
            centroid: [3.0, 4.0],
            ellipse: None,
        };
        l.add(Some(&fix), [0.0, 0.0]);
        l.add(None, [1.0, 1.0]);
        l.add(Some(&fix), [f64::NAN, 0.0]);
        assert_eq!((l.frames, l.located, l.fitted), (2, 1, 0));
        assert_eq!(
            (l.error_px.clone(), l.centroid_error_px.clone()),
            (vec![5.0], vec![5.0])
        );
    }

    #[test]
    fn a_disc_cut_by_a_strip_is_found_at_its_centre() {
        // A flat green disc of radius 9 px on red, anti-aliased, with a grey strip from its
        // centre to its rim (the shaft in front): the centroid is pulled off, the ellipse not.
        let n = 64usize;
        let (cu, cv, r) = (30.3, 33.6, 9.0);
        let mut rgb = vec![0u8; n * n * 3];
        for j in 0..n {
            for i in 0..n {
                let (u, v) = (i as f64 + 0.5, j as f64 + 0.5);
                let d = ((u - cu).powi(2) + (v - cv).powi(2)).sqrt();
                let disc = (r - d + 0.5).clamp(0.0, 1.0);
                let strip = ((1.5 - (v - cv).abs() + 0.5).clamp(0.0, 1.0))
                    * ((u - cu + 0.5).clamp(0.0, 1.0))
                    * ((r + 3.0 - (u - cu)).clamp(0.0, 1.0));
                let mix = |fundus: f64, marker: f64, steel: f64| {
                    let x = fundus * (1.0 - disc) + marker * disc;
                    (x * (1.0 - strip) + steel * strip).round() as u8
                };
                let px = &mut rgb[(j * n + i) * 3..(j * n + i) * 3 + 3];
                px.copy_from_slice(&[
                    mix(150.0, 120.0, 110.0),
                    mix(50.0, 190.0, 112.0),
                    mix(30.0, 122.0, 118.0),
                ]);
            }
        }
        let fix = locate_marker(&rgb, n as u32).unwrap();
        let off = |p: [f64; 2]| ((p[0] - cu).powi(2) + (p[1] - cv).powi(2)).sqrt();
        assert!(off(fix.centroid) > 0.5, "{:?}", fix.centroid);
        let e = fix.ellipse.expect("a rim to fit");
        assert!(off(e.centre) < 0.15, "{:?}", e.centre);
        assert!(
            (e.semi_major - r).abs() < 0.3 && (e.semi_minor - r).abs() < 0.3,
            "{e:?}"
        );
    }

    #[test]
    fn the_rendered_marker_is_located_to_a_fraction_of_a_pixel() {
        let sim = SimulateConfig::with_defaults(1, 30);
        for resolution in [64u32, 128] {
            let render = RenderConfig {
                row_group_rows: 64,
                ..RenderConfig::with_defaults(vec!["simulate".into()], resolution)
            };
            let (mut centroid, mut fitted, mut frames) = (0.0, 0.0, 0usize);
            for episode in 0..3 {
                let mut env = Environment::new(&sim, &render, 11);
                env.reset(episode, Split::Test);
                for t in 0..12 {
                    let s = env.step(if t < 4 { 2 } else { 0 });
                    if !s.info.state.marker_visible || s.terminated || s.truncated {
                        break;
                    }
                    let p = s.info.pixels;
                    let fix = locate_marker(&s.observation.rgb, resolution)
                        .expect("a visible marker is located");
                    let err = |q: [f64; 2]| {
                        ((q[0] - p.marker_u_px).powi(2) + (q[1] - p.marker_v_px).powi(2)).sqrt()
                    };
                    centroid += err(fix.centroid);
                    fitted += err(fix.centre());
                    frames += 1;
                }
            }
            let (centroid, fitted) = (centroid / frames as f64, fitted / frames as f64);
            // The fit is several times closer to the exact label than the biased centroid.
            assert!(frames >= 20, "{frames} frames");
            assert!(fitted < 0.25, "{resolution} px: ellipse off by {fitted} px");
            assert!(
                fitted < 0.5 * centroid,
                "{resolution} px: ellipse {fitted} px, centroid {centroid} px"
            );
        }
    }
}
