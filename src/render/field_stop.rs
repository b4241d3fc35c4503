//! The microscope's circular field stop: black outside it, a soft one-pixel edge, and a slight
//! vignette inside, precomputed once per renderer as per-pixel gains.

/// Relative brightness lost at the field stop's edge by vignetting.
const VIGNETTE: f32 = 0.2;

/// The field stop's per-pixel gains, precomputed once per renderer.
#[derive(Debug, Clone)]
pub(crate) struct FieldStop {
    size: usize,
    /// 255 x edge coverage x vignetting, per pixel.
    gain: Vec<f32>,
    /// Edge coverage in [0, 1] (scales the noise, which the stop also blocks).
    cover: Vec<f32>,
    /// Per row, the columns `[a, b)` with non-zero coverage.
    visible: Vec<(usize, usize)>,
}

impl FieldStop {
    /// A stop of `radius_px` about the image centre, with or without vignetting.
    pub(crate) fn new(size: usize, radius_px: f64, vignette: bool) -> Self {
        let c = size as f64 / 2.0;
        let mut gain = vec![0f32; size * size];
        let mut cover = vec![0f32; size * size];
        let mut visible = vec![(0, 0); size];
        for j in 0..size {
            let dy = j as f64 + 0.5 - c;
            for i in 0..size {
                let dx = i as f64 + 0.5 - c;
                let r = (dx * dx + dy * dy).sqrt();
                let cov = (radius_px - r + 0.5).clamp(0.0, 1.0) as f32;
                let v = if vignette {
                    1.0 - VIGNETTE * (r / radius_px.max(1e-9)).powi(2).min(1.0) as f32
                } else {
                    1.0
                };
                cover[j * size + i] = cov;
                gain[j * size + i] = 255.0 * cov * v;
            }
            let row = &cover[j * size..(j + 1) * size];
            let first = row.iter().position(|&x| x > 0.0);
            let last = row.iter().rposition(|&x| x > 0.0);
            visible[j] = match (first, last) {
                (Some(a), Some(b)) => (a, b + 1),
                _ => (0, 0),
            };
        }
        FieldStop {
            size,
            gain,
            cover,
            visible,
        }
    }

    /// Columns `[a, b)` of row `j` that the stop lets through.
    #[inline]
    pub(crate) fn visible(&self, j: usize) -> (usize, usize) {
        self.visible[j]
    }

    /// Row `j` of the per-pixel gain: 255 x edge coverage x vignetting.
    #[inline]
    pub(crate) fn gain_row(&self, j: usize) -> &[f32] {
        &self.gain[j * self.size..(j + 1) * self.size]
    }

    /// Row `j` of the edge coverage, [0, 1] (the stop blocks the noise too).
    #[inline]
    pub(crate) fn cover_row(&self, j: usize) -> &[f32] {
        &self.cover[j * self.size..(j + 1) * self.size]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_stop_blacks_out_the_corners_and_vignettes() {
        let size = 64;
        let radius = 0.95 * 32.0;
        let stop = FieldStop::new(size, radius, true);
        assert_eq!(stop.gain_row(0)[0], 0.0);
        assert!((stop.gain_row(32)[32] - 255.0).abs() < 0.1);
        // Near the edge (r = 27.5 of 30.4) vignetting takes ~16%.
        let edge = stop.gain_row(32)[4] / 255.0;
        assert!(
            (edge - (1.0 - 0.2 * (27.5f32 / 30.4).powi(2))).abs() < 0.01,
            "{edge}"
        );
        for j in 0..size {
            let (a, b) = stop.visible(j);
            for i in 0..size {
                let r = ((i as f64 + 0.5 - 32.0).powi(2) + (j as f64 + 0.5 - 32.0).powi(2)).sqrt();
                let (g, c) = (stop.gain_row(j)[i], stop.cover_row(j)[i]);
                if r > radius + 0.5 {
                    assert!(g == 0.0 && c == 0.0 && !(a..b).contains(&i));
                } else if r < radius - 0.5 {
                    assert!(c == 1.0 && (a..b).contains(&i));
                } else {
                    assert!(c > 0.0 && c < 1.0, "soft edge at {r}: {c}");
                }
            }
        }
        let flat = FieldStop::new(size, radius, false);
        assert_eq!(flat.gain_row(32)[4], 255.0);
    }
}
