//! The episode's procedural fundus: the reddish-orange retina seen through the microscope, with
//! choroidal mottling, a darker macula at the posterior pole, a pale optic disc a few
//! millimetres from it, and dark-red vessels branching out of the disc.
//!
//! A [`FundusRecipe`] holds everything random about the episode's fundus (drawn once, cheaply:
//! colours, noise lattices, the disc, the vessel tree) and paints any rectangle of texels on
//! demand, in retina-plane coordinates relative to the eye's pole (so it moves with the eye).
//! What it paints depends only on the recipe and the texel, never on which rectangles were
//! painted before, so `render::texture` can paint only the tiles a frame looks at.

use crate::rng::{gaussian, uniform, unit, FoveaRng};
use rand::SeedableRng;

/// What a vessel lets through of the albedo beneath, per channel (blood absorbs green and blue
/// most): veins darker and wider than arteries. Over the base colour a vein is about
/// (0.42, 0.05, 0.05), an artery (0.60, 0.10, 0.07); being factors, vessels only ever darken.
pub(crate) const VEIN_FACTOR: [f32; 3] = [0.52, 0.17, 0.35];
const ARTERY_FACTOR: [f32; 3] = [0.75, 0.33, 0.50];
/// Optic disc rim and cup colours: pale yellow.
const DISC_RGB: [f32; 3] = [0.96, 0.80, 0.52];
const CUP_RGB: [f32; 3] = [0.99, 0.92, 0.72];
/// Step of the vessels' random walk, mm.
pub(crate) const VESSEL_STEP_MM: f64 = 0.25;
/// Upper bound on vessel segments (bounds generation time).
const MAX_SEGMENTS: usize = 6000;
/// How far from the pole the macula's darkening reaches, mm.
const MACULA_REACH_MM: f64 = 2.8;
/// Soft edge of the optic disc, mm.
const DISC_EDGE_MM: f64 = 0.06;

/// Where texels lie: texel `(i, j)` has its centre at `origin + (i + 0.5, j + 0.5) * texel`
/// mm from the pole (`j` along +y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TexelGrid {
    pub n: usize,
    pub origin_mm: f64,
    pub texel_mm: f64,
}

impl TexelGrid {
    /// Centre of texel `i` along either axis, mm from the pole.
    #[inline]
    pub(crate) fn centre_mm(&self, i: usize) -> f64 {
        self.origin_mm + (i as f64 + 0.5) * self.texel_mm
    }

    /// Texel indices whose centres may lie within `[lo, hi]` mm (clamped to `0..n`).
    pub(crate) fn range(&self, lo: f64, hi: f64) -> std::ops::Range<usize> {
        let to = |x: f64| (x - self.origin_mm) / self.texel_mm - 0.5;
        let a = to(lo).floor().clamp(0.0, self.n as f64) as usize;
        let b = (to(hi).ceil() + 1.0).clamp(0.0, self.n as f64) as usize;
        a.min(b)..b
    }
}

/// One straight piece of vessel, mm from the pole.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Segment {
    pub a: [f64; 2],
    pub b: [f64; 2],
    pub width_mm: f64,
    pub vein: bool,
}

impl Segment {
    /// Bounding box `[x0, y0, x1, y1]` of what the segment paints, mm.
    fn bbox(&self, pad: f64) -> [f64; 4] {
        let p = pad + 0.5 * self.width_mm;
        [
            self.a[0].min(self.b[0]) - p,
            self.a[1].min(self.b[1]) - p,
            self.a[0].max(self.b[0]) + p,
            self.a[1].max(self.b[1]) + p,
        ]
    }
}

/// The optic disc: centre and radius, and its paler cup's radius, mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct OpticDisc {
    pub centre: [f64; 2],
    pub radius: f64,
    pub cup: f64,
}

/// Everything random about one episode's fundus.
#[derive(Debug, Clone)]
pub(crate) struct FundusRecipe {
    base: [f32; 3],
    /// `None`: a plain fundus of the base colour.
    detail: Option<Detail>,
}

#[derive(Debug, Clone)]
struct Detail {
    octaves: [ValueNoise; 2],
    disc: OpticDisc,
    vessels: Vec<Segment>,
}

impl FundusRecipe {
    /// Draws the episode's fundus from `seed`, over `span_mm` around the pole. With `detail`
    /// false it is the plain base colour (no mottling, macula, disc or vessels).
    pub(crate) fn new(seed: u64, span_mm: f64, detail: bool) -> Self {
        let mut rng = FoveaRng::seed_from_u64(seed);
        let pigment = uniform(&mut rng, [0.9, 1.1]) as f32;
        let base = [
            0.80 * pigment,
            0.30 * pigment * uniform(&mut rng, [0.9, 1.1]) as f32,
            0.14 * pigment * uniform(&mut rng, [0.85, 1.15]) as f32,
        ];
        let detail = detail.then(|| {
            let octaves = [
                ValueNoise::new(&mut rng, span_mm, 1.1),
                ValueNoise::new(&mut rng, span_mm, 0.35),
            ];
            let angle = uniform(&mut rng, [0.0, std::f64::consts::TAU]);
            let dist = uniform(&mut rng, [3.5, 4.5]);
            let radius = uniform(&mut rng, [0.7, 0.9]);
            let disc = OpticDisc {
                centre: [dist * angle.cos(), dist * angle.sin()],
                radius,
                cup: radius * uniform(&mut rng, [0.3, 0.5]),
            };
            let vessels = grow_vessels(&mut rng, &disc, span_mm / 2.0);
            Detail {
                octaves,
                disc,
                vessels,
            }
        });
        FundusRecipe { base, detail }
    }

    #[cfg(test)]
    pub(crate) fn parts(&self) -> Option<(&OpticDisc, &[Segment])> {
        self.detail
            .as_ref()
            .map(|d| (&d.disc, d.vessels.as_slice()))
    }

    /// Bounding boxes `[x0, y0, x1, y1]` (mm from the pole) of what each vessel segment
    /// paints on a grid of `texel_mm`, in segment order: lets a caller bin them into tiles.
    pub(crate) fn vessel_boxes(&self, texel_mm: f64) -> Vec<[f64; 4]> {
        self.detail.as_ref().map_or(Vec::new(), |d| {
            d.vessels.iter().map(|s| s.bbox(texel_mm)).collect()
        })
    }

    /// Paints texels `[i0, i1) x [j0, j1)` of `grid` into `out` (row-major with row stride
    /// `grid.n`, the whole texture). `vessels`: the indices (into [`Self::vessel_boxes`]) of
    /// the segments that may touch the rectangle, or `None` to test them all. `scratch` is
    /// reused between calls.
    pub(crate) fn paint(
        &self,
        grid: &TexelGrid,
        (i0, i1): (usize, usize),
        (j0, j1): (usize, usize),
        vessels: Option<&[u32]>,
        out: &mut [[f32; 3]],
        scratch: &mut Vec<f32>,
    ) {
        let n = grid.n;
        for j in j0..j1 {
            out[j * n + i0..j * n + i1].fill(self.base);
        }
        let Some(d) = &self.detail else { return };
        let rect = [
            grid.centre_mm(i0),
            grid.centre_mm(j0),
            grid.centre_mm(i1.max(1) - 1),
            grid.centre_mm(j1.max(1) - 1),
        ];
        d.mottle(grid, (i0, i1), (j0, j1), out);
        if rect[0] < MACULA_REACH_MM
            && rect[2] > -MACULA_REACH_MM
            && rect[1] < MACULA_REACH_MM
            && rect[3] > -MACULA_REACH_MM
        {
            darken_macula(grid, (i0, i1), (j0, j1), out);
        }
        paint_disc(&d.disc, grid, (i0, i1), (j0, j1), out);
        let all: Vec<u32>;
        let candidates = match vessels {
            Some(v) => v,
            None => {
                all = (0..d.vessels.len() as u32).collect();
                &all
            }
        };
        paint_vessels(
            &d.vessels,
            candidates,
            grid,
            (i0, i1),
            (j0, j1),
            out,
            scratch,
        );
    }
}

impl Detail {
    /// Choroidal mottling: two octaves of smooth value noise modulating brightness (the red
    /// channel a little more, as the choroid's pigment does).
    fn mottle(
        &self,
        grid: &TexelGrid,
        (i0, i1): (usize, usize),
        (j0, j1): (usize, usize),
        out: &mut [[f32; 3]],
    ) {
        // Per octave: each texel column's lattice cell and weight; per row, the lattice row
        // interpolated once, so a texel costs one lerp per octave.
        let cols: [Vec<(usize, f32)>; 2] = [0, 1].map(|o| {
            (i0..i1)
                .map(|i| self.octaves[o].axis(grid.centre_mm(i)))
                .collect()
        });
        let lo = [0, 1].map(|o| cols[o].first().map_or(0, |c| c.0));
        let hi = [0, 1].map(|o| cols[o].last().map_or(0, |c| c.0 + 2));
        let mut rows = [Vec::new(), Vec::new()];
        for j in j0..j1 {
            let y = grid.centre_mm(j);
            for o in 0..2 {
                self.octaves[o].row(self.octaves[o].axis(y), lo[o]..hi[o], &mut rows[o]);
            }
            let line = &mut out[j * grid.n + i0..j * grid.n + i1];
            for ((t, &(c0, w0)), &(c1, w1)) in line.iter_mut().zip(&cols[0]).zip(&cols[1]) {
                let (a, b) = (
                    &rows[0][c0 - lo[0]..c0 - lo[0] + 2],
                    &rows[1][c1 - lo[1]..c1 - lo[1] + 2],
                );
                let m = 0.07 * (a[0] + (a[1] - a[0]) * w0) + 0.045 * (b[0] + (b[1] - b[0]) * w1);
                t[0] *= 1.0 + 1.2 * m;
                t[1] *= 1.0 + m;
                t[2] *= 1.0 + 0.8 * m;
            }
        }
    }
}

/// The macula: a darker, browner zone about 1 mm across at the pole, darkest at the fovea.
fn darken_macula(
    grid: &TexelGrid,
    (i0, i1): (usize, usize),
    (j0, j1): (usize, usize),
    out: &mut [[f32; 3]],
) {
    let r = grid.range(-MACULA_REACH_MM, MACULA_REACH_MM);
    let (ia, ib) = (i0.max(r.start), i1.min(r.end));
    for j in j0.max(r.start)..j1.min(r.end) {
        let y = grid.centre_mm(j);
        for i in ia..ib {
            let x = grid.centre_mm(i);
            let r2 = x * x + y * y;
            let k = 1.0 - 0.22 * (-r2 / (2.0 * 0.9 * 0.9)).exp() - 0.10 * (-r2 / 0.08).exp();
            let t = &mut out[j * grid.n + i];
            t[0] *= k as f32;
            t[1] *= (k * 0.95) as f32;
            t[2] *= k as f32;
        }
    }
}

/// The optic disc: a pale yellow disc with a paler central cup.
fn paint_disc(
    disc: &OpticDisc,
    grid: &TexelGrid,
    (i0, i1): (usize, usize),
    (j0, j1): (usize, usize),
    out: &mut [[f32; 3]],
) {
    let (c, reach) = (disc.centre, disc.radius + DISC_EDGE_MM);
    let (ri, rj) = (
        grid.range(c[0] - reach, c[0] + reach),
        grid.range(c[1] - reach, c[1] + reach),
    );
    for j in j0.max(rj.start)..j1.min(rj.end) {
        let y = grid.centre_mm(j) - c[1];
        for i in i0.max(ri.start)..i1.min(ri.end) {
            let x = grid.centre_mm(i) - c[0];
            let d = (x * x + y * y).sqrt();
            let a_disc = ((disc.radius - d) / DISC_EDGE_MM + 0.5).clamp(0.0, 1.0) as f32;
            let a_cup = ((disc.cup - d) / (2.0 * DISC_EDGE_MM) + 0.5).clamp(0.0, 1.0) as f32;
            let t = &mut out[j * grid.n + i];
            for ch in 0..3 {
                let colour = DISC_RGB[ch] + (CUP_RGB[ch] - DISC_RGB[ch]) * a_cup;
                t[ch] += (colour - t[ch]) * a_disc;
            }
        }
    }
}

/// Blends the vessels in: coverage is accumulated per texel as the maximum over segments (so
/// joints between segments do not darken), then blended once per vessel kind.
fn paint_vessels(
    vessels: &[Segment],
    candidates: &[u32],
    grid: &TexelGrid,
    (i0, i1): (usize, usize),
    (j0, j1): (usize, usize),
    out: &mut [[f32; 3]],
    scratch: &mut Vec<f32>,
) {
    let (w, h) = (i1 - i0, j1 - j0);
    scratch.clear();
    scratch.resize(2 * w * h, 0.0);
    let texel = grid.texel_mm;
    let rect = [
        grid.centre_mm(i0) - texel,
        grid.centre_mm(j0) - texel,
        grid.centre_mm(i1.max(1) - 1) + texel,
        grid.centre_mm(j1.max(1) - 1) + texel,
    ];
    let mut any = [false; 2];
    for s in candidates.iter().filter_map(|&k| vessels.get(k as usize)) {
        let b = s.bbox(texel);
        if b[0] > rect[2] || b[2] < rect[0] || b[1] > rect[3] || b[3] < rect[1] {
            continue;
        }
        any[s.vein as usize] = true;
        let half = 0.5 * s.width_mm;
        let d = [s.b[0] - s.a[0], s.b[1] - s.a[1]];
        let len2 = (d[0] * d[0] + d[1] * d[1]).max(1e-12);
        let cover = &mut scratch[s.vein as usize * w * h..(s.vein as usize + 1) * w * h];
        let (ri, rj) = (grid.range(b[0], b[2]), grid.range(b[1], b[3]));
        for j in j0.max(rj.start)..j1.min(rj.end) {
            let y = grid.centre_mm(j);
            for i in i0.max(ri.start)..i1.min(ri.end) {
                let x = grid.centre_mm(i);
                let (px, py) = (x - s.a[0], y - s.a[1]);
                let t = ((px * d[0] + py * d[1]) / len2).clamp(0.0, 1.0);
                let (qx, qy) = (px - t * d[0], py - t * d[1]);
                let dist = (qx * qx + qy * qy).sqrt();
                let c = ((half - dist) / texel + 0.5).clamp(0.0, 1.0) as f32;
                let slot = &mut cover[(j - j0) * w + (i - i0)];
                *slot = slot.max(c);
            }
        }
    }
    for (kind, (factor, opacity)) in [(ARTERY_FACTOR, 0.75f32), (VEIN_FACTOR, 0.85)]
        .into_iter()
        .enumerate()
    {
        if !any[kind] {
            continue;
        }
        let cover = &scratch[kind * w * h..(kind + 1) * w * h];
        for j in j0..j1 {
            let line = &mut out[j * grid.n + i0..j * grid.n + i1];
            for (t, &c) in line.iter_mut().zip(&cover[(j - j0) * w..(j - j0 + 1) * w]) {
                if c > 0.0 {
                    let a = c * opacity;
                    for ch in 0..3 {
                        t[ch] *= 1.0 - a * (1.0 - factor[ch]);
                    }
                }
            }
        }
    }
}

/// Smooth value noise: random values on a square lattice, interpolated with smoothstep.
#[derive(Debug, Clone)]
struct ValueNoise {
    cells: usize,
    inv_cell: f64,
    half_span: f64,
    values: Vec<f32>,
}

impl ValueNoise {
    fn new(rng: &mut FoveaRng, span_mm: f64, cell_mm: f64) -> Self {
        let cells = (span_mm / cell_mm).ceil().max(1.0) as usize;
        let values = (0..(cells + 1) * (cells + 1)).map(|_| uniform(rng, [-1.0, 1.0]) as f32);
        ValueNoise {
            cells,
            inv_cell: cells as f64 / span_mm,
            half_span: span_mm / 2.0,
            values: values.collect(),
        }
    }

    /// Lattice cell and smoothstep weight of a coordinate (mm from the pole) along an axis
    /// (computed once per texel column and row, not per texel).
    fn axis(&self, x: f64) -> (usize, f32) {
        let f = ((x + self.half_span) * self.inv_cell).clamp(0.0, self.cells as f64 - 1e-9);
        let (i, t) = (f as usize, f - f.floor());
        (i, (t * t * (3.0 - 2.0 * t)) as f32)
    }

    /// The lattice row at `(j, wy)` (from [`Self::axis`]) interpolated between its two
    /// lattice rows, for lattice columns `cols`, into `out`.
    fn row(&self, (j, wy): (usize, f32), cols: std::ops::Range<usize>, out: &mut Vec<f32>) {
        let n = self.cells + 1;
        let cols = cols.start.min(n)..cols.end.min(n);
        let (r0, r1) = (
            &self.values[j * n..(j + 1) * n],
            &self.values[(j + 1) * n..(j + 2) * n],
        );
        out.clear();
        out.extend(cols.map(|c| r0[c] + (r1[c] - r0[c]) * wy));
    }
}

/// A vessel being grown: where it is, where it heads, how wide it is.
struct Sprout {
    at: [f64; 2],
    heading: f64,
    turn: f64,
    width_mm: f64,
    length_left_mm: f64,
    depth: u32,
    vein: bool,
}

/// Grows the vessel tree out of the optic disc: for each of four directions (the superior and
/// inferior temporal arcades, which bend around the macula, and two nasal trunks) an artery and
/// a vein, each a curving random walk that branches, thins and stops near the fovea.
fn grow_vessels(rng: &mut FoveaRng, disc: &OpticDisc, half_span: f64) -> Vec<Segment> {
    let c = disc.centre;
    let to_pole = (-c[1]).atan2(-c[0]);
    let mut stack = Vec::new();
    for side in [1.0, -1.0] {
        // Temporal arcade: leaves at ~80 degrees from the pole direction, bends towards it.
        let arcade = (to_pole + side * 1.4, -side * 0.04);
        let nasal = (to_pole + std::f64::consts::PI - side * 0.7, side * 0.01);
        for (heading, turn) in [arcade, nasal] {
            for vein in [false, true] {
                let jitter = 0.12 * gaussian(rng) + if vein { 0.12 * side } else { 0.0 };
                let width = if vein { 0.13 } else { 0.10 };
                stack.push(Sprout {
                    at: c,
                    heading: heading + jitter,
                    turn,
                    width_mm: width * uniform(rng, [0.9, 1.1]),
                    length_left_mm: uniform(rng, [11.0, 15.0]),
                    depth: 0,
                    vein,
                });
            }
        }
    }
    let mut segments = Vec::new();
    while let Some(mut s) = stack.pop() {
        while s.length_left_mm > 0.0 && s.width_mm > 0.022 && segments.len() < MAX_SEGMENTS {
            s.heading += s.turn + 0.09 * gaussian(rng);
            let next = [
                s.at[0] + VESSEL_STEP_MM * s.heading.cos(),
                s.at[1] + VESSEL_STEP_MM * s.heading.sin(),
            ];
            // Small vessels stop short of the foveal avascular zone; all stop at the edge.
            let r_pole = (next[0] * next[0] + next[1] * next[1]).sqrt();
            if r_pole < 0.35 + 3.0 * s.width_mm || next[0].abs().max(next[1].abs()) > half_span {
                break;
            }
            segments.push(Segment {
                a: s.at,
                b: next,
                width_mm: s.width_mm,
                vein: s.vein,
            });
            s.at = next;
            s.length_left_mm -= VESSEL_STEP_MM;
            s.width_mm *= 0.993;
            if s.depth < 4 && s.width_mm > 0.035 && unit(rng) < 0.09 {
                let side = if unit(rng) < 0.5 { 1.0 } else { -1.0 };
                stack.push(Sprout {
                    at: s.at,
                    heading: s.heading + side * uniform(rng, [0.4, 1.0]),
                    turn: side * uniform(rng, [-0.01, 0.03]),
                    width_mm: s.width_mm * uniform(rng, [0.55, 0.75]),
                    length_left_mm: uniform(rng, [2.0, 6.0]),
                    depth: s.depth + 1,
                    vein: s.vein,
                });
                s.width_mm *= 0.9;
            }
        }
    }
    segments
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paint_all(recipe: &FundusRecipe, n: usize, span: f64) -> (TexelGrid, Vec<[f32; 3]>) {
        let grid = TexelGrid {
            n,
            origin_mm: -span / 2.0,
            texel_mm: span / n as f64,
        };
        let mut out = vec![[0.0; 3]; n * n];
        recipe.paint(&grid, (0, n), (0, n), None, &mut out, &mut Vec::new());
        (grid, out)
    }

    fn mean_rgb(t: &[[f32; 3]]) -> [f64; 3] {
        let mut m = [0.0; 3];
        for x in t {
            for ch in 0..3 {
                m[ch] += x[ch] as f64 / t.len() as f64;
            }
        }
        m
    }

    #[test]
    fn fundus_is_red_with_a_pale_disc() {
        let (_, t) = paint_all(&FundusRecipe::new(11, 32.0, true), 400, 32.0);
        let m = mean_rgb(&t);
        assert!(m[0] > 1.8 * m[1] && m[1] > m[2], "{m:?}");
        // A 1.4-1.8 mm disc covers 1.5-2.5 mm^2, 240-400 texels of 0.08 mm.
        let pale = t.iter().filter(|x| x[1] > 0.7).count();
        assert!(pale > 150 && pale < 600, "disc texels {pale}");
    }

    #[test]
    fn vessels_branch_out_of_the_disc_and_only_darken() {
        let recipe = FundusRecipe::new(11, 32.0, true);
        let (disc, segments) = recipe.parts().unwrap();
        // Trunks start at the disc and branch (many more vessels than the 8 trunks).
        assert_eq!(segments.iter().filter(|s| s.a == disc.centre).count(), 8);
        let starts = segments.windows(2).filter(|w| w[0].b != w[1].a).count();
        assert!(starts > 20, "{starts} vessels");
        // Compare with the same fundus painted without its vessels.
        let mut bare = recipe.clone();
        if let Some(d) = bare.detail.as_mut() {
            d.vessels.clear();
        }
        let (span, n) = (32.0, 400);
        let (_, with) = paint_all(&recipe, n, span);
        let (_, without) = paint_all(&bare, n, span);
        let area: f64 = segments.iter().map(|s| VESSEL_STEP_MM * s.width_mm).sum();
        let texel2 = (span / n as f64).powi(2);
        let darkened: f64 = without
            .iter()
            .zip(&with)
            .map(|(b, a)| {
                assert!(a[0] <= b[0] + 1e-6, "vessels only darken");
                // Coverage of a vein this darkening would mean.
                ((1.0 - a[0] / b[0]) / (0.85 * (1.0 - VEIN_FACTOR[0]))) as f64
            })
            .sum();
        let ratio = darkened * texel2 / area;
        // Arteries darken about half as much as veins: between half and all of the area.
        assert!(
            ratio > 0.5 && ratio < 1.05,
            "painted {ratio} of the vessels' area"
        );
    }

    #[test]
    fn painting_by_pieces_equals_painting_at_once() {
        let recipe = FundusRecipe::new(21, 32.0, true);
        let n = 128;
        let (grid, whole) = paint_all(&recipe, n, 32.0);
        let mut pieces = vec![[0.0; 3]; n * n];
        let mut scratch = Vec::new();
        for (ir, jr) in [
            ((0, 50), (0, 128)),
            ((50, 128), (70, 128)),
            ((50, 128), (0, 70)),
        ] {
            recipe.paint(&grid, ir, jr, None, &mut pieces, &mut scratch);
        }
        assert_eq!(pieces, whole);
    }

    #[test]
    fn same_seed_same_fundus_and_plain_is_uniform() {
        let a = paint_all(&FundusRecipe::new(5, 32.0, true), 100, 32.0).1;
        let b = paint_all(&FundusRecipe::new(5, 32.0, true), 100, 32.0).1;
        let c = paint_all(&FundusRecipe::new(6, 32.0, true), 100, 32.0).1;
        assert_eq!(a, b);
        assert_ne!(a, c);
        let plain = paint_all(&FundusRecipe::new(5, 32.0, false), 100, 32.0).1;
        assert!(plain.iter().all(|t| *t == plain[0]));
    }
}
