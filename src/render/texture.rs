//! The fundus as a texture, painted lazily in tiles: an episode's frames look at a tenth of the
//! retina the field of view could reach, so painting only the tiles a frame needs (once each)
//! keeps the per-episode cost small. Defocused copies (a box blur of the painted texels, for
//! the retina's defocus) are kept per blur radius and made the same way, tile by tile.

use super::fundus::{FundusRecipe, TexelGrid};

/// Tile side, texels.
pub(crate) const TILE: usize = 16;
/// Defocused copies kept (one per focus setting seen; the oldest goes first).
const MAX_BLURRED: usize = 3;

/// One painted layer (sharp, or blurred by some radius): texels and which tiles are done.
/// Texels of tiles not yet painted hold stale values and are never read.
#[derive(Clone)]
struct Plane {
    texels: Vec<[f32; 3]>,
    ready: Vec<bool>,
}

thread_local! {
    /// Texel buffers of finished episodes, for the next episode on this thread: a fresh
    /// multi-megabyte buffer costs more in page faults than painting what a short episode
    /// sees. Contents are stale and only ever overwritten (tiles are painted before use).
    static SPARE: std::cell::RefCell<Vec<Vec<[f32; 3]>>> = const { std::cell::RefCell::new(Vec::new()) };
}
/// Spare buffers kept per thread.
const MAX_SPARE: usize = 4;

impl Plane {
    fn new(n: usize, tiles: usize) -> Self {
        let spare = SPARE.try_with(|s| s.borrow_mut().pop()).ok().flatten();
        let mut texels = spare.unwrap_or_default();
        texels.resize(n * n, [0.0; 3]);
        Plane {
            texels,
            ready: vec![false; tiles * tiles],
        }
    }
}

impl Drop for Plane {
    fn drop(&mut self) {
        let texels = std::mem::take(&mut self.texels);
        if texels.capacity() > 0 {
            let _ = SPARE.try_with(|s| {
                let mut s = s.borrow_mut();
                if s.len() < MAX_SPARE {
                    s.push(texels);
                }
            });
        }
    }
}

impl std::fmt::Debug for Plane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let painted = self.ready.iter().filter(|&&r| r).count();
        write!(
            f,
            "Plane {{ {} texels, {painted}/{} tiles painted }}",
            self.texels.len(),
            self.ready.len()
        )
    }
}

/// The episode's fundus texture over `[-span/2, span/2]^2` mm around the pole.
#[derive(Debug, Clone)]
pub(crate) struct FundusTexture {
    grid: TexelGrid,
    tiles: usize,
    recipe: FundusRecipe,
    sharp: Plane,
    /// Per tile, the vessel segments that may paint on it.
    bins: Vec<Vec<u32>>,
    blurred: Vec<(usize, Plane)>,
    scratch: Vec<f32>,
    rows: Vec<[f32; 3]>,
}

/// Read access to one prepared layer, for per-pixel bilinear lookups.
#[derive(Debug, Clone, Copy)]
pub(crate) struct TextureView<'a> {
    texels: &'a [[f32; 3]],
    n: usize,
    /// Largest texel coordinate a lookup may start from (`n - 1` less a hair).
    max: f32,
    origin_mm: f32,
    inv_texel: f32,
}

impl TextureView<'_> {
    /// Bilinear albedo at `(x, y)` mm from the pole (clamped to the edge beyond the texture).
    /// Only texels inside the rectangle passed to [`FundusTexture::prepare`] are meaningful.
    ///
    /// This is the renderer's innermost lookup, hence the explicit wrapping index arithmetic
    /// (the clamps already bound it) and one bounds check per texel row.
    #[inline(always)]
    pub(crate) fn sample(&self, x_mm: f32, y_mm: f32) -> [f32; 3] {
        // Branch-free clamps (minss/maxss); NaN goes to 0.
        let clamp = |f: f32| {
            if f > 0.0 {
                if f < self.max {
                    f
                } else {
                    self.max
                }
            } else {
                0.0
            }
        };
        let fx = clamp((x_mm - self.origin_mm) * self.inv_texel - 0.5);
        let fy = clamp((y_mm - self.origin_mm) * self.inv_texel - 0.5);
        let (i, j) = (fx as u32 as usize, fy as u32 as usize);
        let (wx, wy) = (fx - i as f32, fy - j as f32);
        let row = j.wrapping_mul(self.n).wrapping_add(i);
        let top: &[[f32; 3]; 2] = self.texels[row..row.wrapping_add(2)]
            .try_into()
            .unwrap_or(&[[0.0; 3]; 2]);
        let next = row.wrapping_add(self.n);
        let bottom: &[[f32; 3]; 2] = self.texels[next..next.wrapping_add(2)]
            .try_into()
            .unwrap_or(&[[0.0; 3]; 2]);
        let mut out = [0f32; 3];
        for ch in 0..3 {
            let t = top[0][ch] + (top[1][ch] - top[0][ch]) * wx;
            let b = bottom[0][ch] + (bottom[1][ch] - bottom[0][ch]) * wx;
            out[ch] = t + (b - t) * wy;
        }
        out
    }
}

impl FundusTexture {
    /// A texture of about `texels` per side (rounded up to whole tiles) over `span_mm`; nothing
    /// is painted yet.
    pub(crate) fn new(recipe: FundusRecipe, span_mm: f64, texels: usize) -> Self {
        let tiles = texels.div_ceil(TILE).max(1);
        let n = tiles * TILE;
        let grid = TexelGrid {
            n,
            origin_mm: -span_mm / 2.0,
            texel_mm: span_mm / n as f64,
        };
        let mut bins = vec![Vec::new(); tiles * tiles];
        for (k, b) in recipe.vessel_boxes(grid.texel_mm).iter().enumerate() {
            let (ri, rj) = (grid.range(b[0], b[2]), grid.range(b[1], b[3]));
            if ri.is_empty() || rj.is_empty() {
                continue;
            }
            for ty in rj.start / TILE..=(rj.end - 1) / TILE {
                for tx in ri.start / TILE..=(ri.end - 1) / TILE {
                    bins[ty * tiles + tx].push(k as u32);
                }
            }
        }
        FundusTexture {
            grid,
            tiles,
            recipe,
            sharp: Plane::new(n, tiles),
            bins,
            blurred: Vec::new(),
            scratch: Vec::new(),
            rows: Vec::new(),
        }
    }

    /// Side of one texel, mm.
    pub(crate) fn texel_size_mm(&self) -> f64 {
        self.grid.texel_mm
    }

    /// Paints (if not yet done) the texels bilinear lookups inside `rect_mm` = `[x0, y0, x1,
    /// y1]` (mm from the pole; `None`: everywhere) need, defocused by a box of `blur` texels,
    /// and returns that layer for sampling.
    pub(crate) fn prepare(&mut self, rect_mm: Option<[f64; 4]>, blur: usize) -> TextureView<'_> {
        let tiles = self.tile_range(rect_mm);
        if blur == 0 {
            self.paint_sharp(tiles);
            return view(&self.grid, &self.sharp.texels);
        }
        // Sharp tiles under the blur's reach first, then the blurred ones.
        let reach = blur.div_ceil(TILE);
        let grown = (
            (
                tiles.0 .0.saturating_sub(reach),
                (tiles.0 .1 + reach).min(self.tiles),
            ),
            (
                tiles.1 .0.saturating_sub(reach),
                (tiles.1 .1 + reach).min(self.tiles),
            ),
        );
        self.paint_sharp(grown);
        let slot = match self.blurred.iter().position(|(r, _)| *r == blur) {
            Some(i) => i,
            None => {
                if self.blurred.len() >= MAX_BLURRED {
                    self.blurred.remove(0);
                }
                self.blurred
                    .push((blur, Plane::new(self.grid.n, self.tiles)));
                self.blurred.len() - 1
            }
        };
        for ty in tiles.1 .0..tiles.1 .1 {
            for tx in tiles.0 .0..tiles.0 .1 {
                if !self.blurred[slot].1.ready[ty * self.tiles + tx] {
                    self.blur_tile(slot, blur, tx, ty);
                    self.blurred[slot].1.ready[ty * self.tiles + tx] = true;
                }
            }
        }
        view(&self.grid, &self.blurred[slot].1.texels)
    }

    /// Tiles `((tx0, tx1), (ty0, ty1))` holding the texels within `rect_mm` plus one texel.
    fn tile_range(&self, rect_mm: Option<[f64; 4]>) -> ((usize, usize), (usize, usize)) {
        let Some(r) = rect_mm.filter(|r| r.iter().all(|x| x.is_finite())) else {
            return ((0, self.tiles), (0, self.tiles));
        };
        let t = self.grid.texel_mm;
        let (ri, rj) = (
            self.grid.range(r[0] - t, r[2] + t),
            self.grid.range(r[1] - t, r[3] + t),
        );
        let tiles = |r: std::ops::Range<usize>| {
            if r.is_empty() {
                // Entirely off the texture: the clamped lookups read its edge.
                let edge = if r.start == 0 { 0 } else { self.tiles - 1 };
                (edge, edge + 1)
            } else {
                (r.start / TILE, (r.end - 1) / TILE + 1)
            }
        };
        (tiles(ri), tiles(rj))
    }

    fn paint_sharp(&mut self, ((tx0, tx1), (ty0, ty1)): ((usize, usize), (usize, usize))) {
        for ty in ty0..ty1 {
            for tx in tx0..tx1 {
                let k = ty * self.tiles + tx;
                if !self.sharp.ready[k] {
                    let (i, j) = ((tx * TILE, tx * TILE + TILE), (ty * TILE, ty * TILE + TILE));
                    let bin = Some(self.bins[k].as_slice());
                    let (texels, scratch) = (&mut self.sharp.texels, &mut self.scratch);
                    self.recipe.paint(&self.grid, i, j, bin, texels, scratch);
                    self.sharp.ready[k] = true;
                }
            }
        }
    }

    /// Box-blurs one tile of the sharp layer into blurred layer `slot` (a separable box of
    /// `2 blur + 1` texels, edges clamped): horizontal running sums over the tile's rows and
    /// the `blur` rows either side, then vertical ones, O(1) per texel whatever the radius.
    fn blur_tile(&mut self, slot: usize, blur: usize, tx: usize, ty: usize) {
        let n = self.grid.n;
        let (i0, j0) = (tx * TILE, ty * TILE);
        let r = blur as isize;
        let last = n as isize - 1;
        let clamp = |x: isize| x.clamp(0, last) as usize;
        let inv = 1.0 / (2 * blur + 1) as f32;
        let src = &self.sharp.texels;
        let h = TILE + 2 * blur;
        self.rows.clear();
        self.rows.resize(h * TILE, [0.0; 3]);
        for k in 0..h {
            let line = &src[clamp(j0 as isize + k as isize - r) * n..][..n];
            let mut sum = [0f32; 3];
            for d in -r..=r {
                let t = line[clamp(i0 as isize + d)];
                for ch in 0..3 {
                    sum[ch] += t[ch];
                }
            }
            for x in 0..TILE {
                self.rows[k * TILE + x] = sum.map(|s| s * inv);
                let xi = (i0 + x) as isize;
                let (add, sub) = (line[clamp(xi + r + 1)], line[clamp(xi - r)]);
                for ch in 0..3 {
                    sum[ch] += add[ch] - sub[ch];
                }
            }
        }
        let out = &mut self.blurred[slot].1.texels;
        for x in 0..TILE {
            let mut sum = [0f32; 3];
            for k in 0..2 * blur + 1 {
                let t = self.rows[k * TILE + x];
                for ch in 0..3 {
                    sum[ch] += t[ch];
                }
            }
            for y in 0..TILE {
                out[(j0 + y) * n + i0 + x] = sum.map(|s| s * inv);
                if y + 1 < TILE {
                    let (add, sub) = (
                        self.rows[(y + 2 * blur + 1) * TILE + x],
                        self.rows[y * TILE + x],
                    );
                    for ch in 0..3 {
                        sum[ch] += add[ch] - sub[ch];
                    }
                }
            }
        }
    }
}

fn view<'a>(grid: &TexelGrid, texels: &'a [[f32; 3]]) -> TextureView<'a> {
    TextureView {
        texels,
        n: grid.n,
        max: (grid.n - 1) as f32 - 1e-3,
        origin_mm: grid.origin_mm as f32,
        inv_texel: (1.0 / grid.texel_mm) as f32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The box blur by its definition (a (2r+1)^2 mean per texel, edges clamped).
    fn reference_blur(t: &[[f32; 3]], n: usize, r: usize) -> Vec<[f32; 3]> {
        let clamp = |x: isize| x.clamp(0, n as isize - 1) as usize;
        let mut out = vec![[0.0; 3]; n * n];
        let w = (2 * r + 1).pow(2) as f64;
        for j in 0..n {
            for i in 0..n {
                let mut sum = [0f64; 3];
                for dj in -(r as isize)..=r as isize {
                    for di in -(r as isize)..=r as isize {
                        let x = t[clamp(j as isize + dj) * n + clamp(i as isize + di)];
                        for ch in 0..3 {
                            sum[ch] += x[ch] as f64;
                        }
                    }
                }
                out[j * n + i] = sum.map(|s| (s / w) as f32);
            }
        }
        out
    }

    fn texture(seed: u64) -> FundusTexture {
        FundusTexture::new(FundusRecipe::new(seed, 32.0, true), 32.0, 200)
    }

    #[test]
    fn lazy_tiles_equal_painting_everything() {
        let mut lazy = texture(3);
        // A few overlapping windows in an arbitrary order, then everything.
        for rect in [
            [-1.0, -1.0, 2.0, 2.0],
            [4.0, -9.0, 9.0, -3.0],
            [-15.0, 10.0, -12.0, 15.0],
        ] {
            lazy.prepare(Some(rect), 0);
        }
        let painted = lazy.sharp.ready.iter().filter(|&&r| r).count();
        assert!(painted < lazy.sharp.ready.len() / 2, "{painted} tiles");
        let lazy_all = lazy.prepare(None, 0).texels.to_vec();
        let mut eager = texture(3);
        assert_eq!(eager.prepare(None, 0).texels, &lazy_all[..]);
    }

    #[test]
    fn blurred_tiles_equal_the_box_blur() {
        let mut t = texture(4);
        let n = t.grid.n;
        let reference = reference_blur(t.prepare(None, 0).texels, n, 2);
        // Blur lazily, a window first, then the rest.
        t.prepare(Some([-3.0, -3.0, 3.0, 3.0]), 2);
        let blurred = t.prepare(None, 2).texels;
        for (a, b) in blurred.iter().zip(&reference) {
            for ch in 0..3 {
                assert!((a[ch] - b[ch]).abs() < 1e-4, "{a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn sample_hits_texel_centres_and_window_is_painted() {
        let mut t = texture(9);
        let grid = t.grid;
        let (x, y) = (grid.centre_mm(70), grid.centre_mm(101));
        let v = t.prepare(Some([x - 0.5, y - 0.5, x + 0.5, y + 0.5]), 0);
        let s = v.sample(x as f32, y as f32);
        let texel = v.texels[101 * grid.n + 70];
        for ch in 0..3 {
            assert!((s[ch] - texel[ch]).abs() < 1e-4);
        }
        assert!(texel[0] > 0.3, "painted: {texel:?}");
    }
}
