//! Illumination of the retina: an ambient term plus the endo-illuminator's Gaussian spot, tinted
//! by the light's colour temperature.

/// RGB of a blackbody-like source at `kelvin`, scaled so its largest channel is 1.
///
/// Tanner Helland's fit to the CIE blackbody colours (good to a few percent between 1,000 K and
/// 40,000 K), which is all a tint needs: warm halogen light at 3,500 K comes out orange
/// (1, 0.76, 0.55), xenon at 6,500 K nearly white.
pub(crate) fn colour_temperature_rgb(kelvin: f64) -> [f32; 3] {
    let t = kelvin.clamp(1000.0, 40000.0) / 100.0;
    let r = if t <= 66.0 {
        255.0
    } else {
        329.698_727_446 * (t - 60.0).powf(-0.133_204_759_2)
    };
    let g = if t <= 66.0 {
        99.470_802_586_1 * t.ln() - 161.119_568_166_1
    } else {
        288.122_169_528_3 * (t - 60.0).powf(-0.075_514_849_2)
    };
    let b = if t >= 66.0 {
        255.0
    } else if t <= 19.0 {
        0.0
    } else {
        138.517_731_223_1 * (t - 10.0).ln() - 305.044_792_730_7
    };
    let rgb = [r, g, b].map(|c: f64| c.clamp(0.0, 255.0));
    let max = rgb.iter().cloned().fold(1e-9, f64::max);
    rgb.map(|c| (c / max) as f32)
}

/// The spot's relative intensity at squared distance `d2_mm2` from its centre, for a spot whose
/// 1/e² radius is `radius_mm`: `exp(-2 d² / R²)`.
pub(crate) fn spot_profile(d2_mm2: f64, radius_mm: f64) -> f64 {
    (-2.0 * d2_mm2 / (radius_mm * radius_mm).max(1e-12)).exp()
}

/// A coarse grid of the spot's profile over the image, bilinearly interpolated per pixel: the
/// spot is millimetres wide (tens of pixels), so a 24x24-cell grid is exact to about 1.5% (far below what the eye or a network sees in
/// a smooth gradient)
/// and saves an `exp` per pixel.
#[derive(Debug, Clone)]
pub(crate) struct LightGrid {
    cells: usize,
    /// `(cells + 1)^2` node values, row-major.
    nodes: Vec<f32>,
    /// Per pixel column (and row): the cell index and the weight of the next node.
    index: Vec<u16>,
    weight: Vec<f32>,
}

impl LightGrid {
    /// Cells across the image.
    pub(crate) const CELLS: usize = 24;

    /// A grid for square frames of `size` pixels.
    pub(crate) fn new(size: usize) -> Self {
        let cells = Self::CELLS;
        let mut index = Vec::with_capacity(size);
        let mut weight = Vec::with_capacity(size);
        for i in 0..size {
            let g = (i as f64 + 0.5) * cells as f64 / size as f64;
            let c = (g.floor() as usize).min(cells - 1);
            index.push(c as u16);
            weight.push((g - c as f64) as f32);
        }
        LightGrid {
            cells,
            nodes: vec![0.0; (cells + 1) * (cells + 1)],
            index,
            weight,
        }
    }

    /// Pixel coordinate of node `i` (along either axis) for frames of `size` pixels.
    pub(crate) fn node_px(&self, i: usize, size: usize) -> f64 {
        i as f64 * size as f64 / self.cells as f64
    }

    /// Fills the nodes from `f(u, v)` at the node positions, px.
    pub(crate) fn fill(&mut self, size: usize, mut f: impl FnMut(f64, f64) -> f32) {
        let n = self.cells + 1;
        for j in 0..n {
            for i in 0..n {
                self.nodes[j * n + i] = f(self.node_px(i, size), self.node_px(j, size));
            }
        }
    }

    /// The interpolated values along pixel row `row`, one per column, into `out`.
    pub(crate) fn interpolate_row(&self, row: usize, out: &mut [f32]) {
        let n = self.cells + 1;
        let c = self.index[row] as usize;
        let wv = self.weight[row];
        let mut mid = [0f32; Self::CELLS + 1];
        let (top, bottom) = (
            &self.nodes[c * n..(c + 1) * n],
            &self.nodes[(c + 1) * n..(c + 2) * n],
        );
        for ((m, &t), &b) in mid.iter_mut().zip(top).zip(bottom) {
            *m = t + (b - t) * wv;
        }
        for ((o, &c), &w) in out.iter_mut().zip(&self.index).zip(&self.weight) {
            let c = c as usize;
            *o = mid[c] + (mid[c + 1] - mid[c]) * w;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_light_is_orange_and_daylight_is_near_white() {
        let warm = colour_temperature_rgb(3500.0);
        assert!(warm[0] == 1.0 && warm[1] < 0.85 && warm[2] < warm[1]);
        let day = colour_temperature_rgb(6500.0);
        assert!(day.iter().all(|&c| c > 0.93), "{day:?}");
    }

    #[test]
    fn spot_profile_is_one_over_e_squared_at_its_radius() {
        assert!((spot_profile(0.0, 4.0) - 1.0).abs() < 1e-12);
        assert!((spot_profile(16.0, 4.0) - (-2.0f64).exp()).abs() < 1e-12);
    }

    #[test]
    fn grid_interpolates_a_smooth_field() {
        let size = 128;
        let mut g = LightGrid::new(size);
        let f = |u: f64, v: f64| spot_profile((u - 50.0).powi(2) + (v - 70.0).powi(2), 45.0);
        g.fill(size, |u, v| f(u, v) as f32);
        let mut worst = 0f64;
        let mut line = vec![0f32; size];
        for row in 0..size {
            g.interpolate_row(row, &mut line);
            for (col, &x) in line.iter().enumerate() {
                let exact = f(col as f64 + 0.5, row as f64 + 0.5);
                worst = worst.max((x as f64 - exact).abs());
            }
        }
        assert!(worst < 0.02, "worst error {worst}");
    }
}
