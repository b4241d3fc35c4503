//! Tile packing: operands into the AMX A-tile (row) and B-tile (pair) layouts.

use super::*;

// --- tile packing -----------------------------------------------------------------------
//
// A tile is 16 lines of 64 bytes. An A tile ("row form") holds in line r the 32 bf16
// of row i0 + r, columns (k) c0..c0 + 32. A B tile ("pair form") holds in line u, for each
// of 16 columns j, the pair (b[c0 + 2u][j], b[c0 + 2u + 1][j]) -- the 32-bit transpose of
// the row form of B^T. Each form is read straight from memory when the operand's strides
// allow (row form: k contiguous; pair form: the other index contiguous); otherwise the
// other form is read and transposed in registers (transposed operands), or, for general
// strides, elements are gathered one by one.

/// A bounds-checked view of an operand as `rows x cols`, with the k (pair) dimension
/// along `cols`: element `(i, c)` is `data[i * rs + c * cs]`, in bounds for all
/// `i < rows, c < cols`. A's view is A itself; B's is B^T.
#[derive(Clone, Copy)]
pub(super) struct Src<'a, T> {
    pub(super) data: &'a [T],
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) rs: usize,
    pub(super) cs: usize,
}

pub(super) type Block = [__m512i; 16];

/// Mask of the first `count` (saturating at 16) of 16 lanes.
pub(super) fn mask16(count: usize) -> u16 {
    if count >= 16 {
        0xFFFF
    } else {
        (1u16 << count) - 1
    }
}

/// Transposes a 16x16 matrix of 32-bit elements held in 16 registers.
#[inline]
#[target_feature(enable = "avx512f")]
pub(super) fn transpose16(r: &Block) -> Block {
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    // u[4i + j], 128-bit lane L, holds rows 4i..4i+4 of column 4L + j.
    let mut u = [_mm512_setzero_si512(); 16];
    for i in 0..4 {
        u[4 * i] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
        u[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
        u[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
        u[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
    }
    let mut out = [_mm512_setzero_si512(); 16];
    for j in 0..4 {
        let x0 = _mm512_shuffle_i32x4::<0x88>(u[j], u[4 + j]);
        let x1 = _mm512_shuffle_i32x4::<0xDD>(u[j], u[4 + j]);
        let y0 = _mm512_shuffle_i32x4::<0x88>(u[8 + j], u[12 + j]);
        let y1 = _mm512_shuffle_i32x4::<0xDD>(u[8 + j], u[12 + j]);
        out[j] = _mm512_shuffle_i32x4::<0x88>(x0, y0);
        out[4 + j] = _mm512_shuffle_i32x4::<0x88>(x1, y1);
        out[8 + j] = _mm512_shuffle_i32x4::<0xDD>(x0, y0);
        out[12 + j] = _mm512_shuffle_i32x4::<0xDD>(x1, y1);
    }
    out
}

#[inline]
#[target_feature(enable = "avx512f")]
fn store_line(line: &mut Line, v: __m512i) {
    // SAFETY: a Line is 64 aligned, writable bytes.
    unsafe { _mm512_store_si512(line.0.as_mut_ptr() as *mut __m512i, v) };
}

/// Row-form line of row `i < rows` at column `c0 < cols`, for `cs == 1`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn row_line<T: Elem>(s: Src<'_, T>, i: usize, c0: usize) -> __m512i {
    debug_assert!(s.cs == 1 && i < s.rows && c0 < s.cols);
    // SAFETY: element (i, c0) is in bounds, and so are the `cols - c0` columns after it,
    // consecutive since cs == 1; load32 reads no more than those.
    unsafe { T::load32(s.data.as_ptr().add(i * s.rs + c0), s.cols - c0) }
}

/// Writes the 16 pair-form lines of the block at `(i0, c0)` (for `rs == 1`) to `out`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn pair_lines<T: Elem>(s: Src<'_, T>, i0: usize, c0: usize, out: &mut [Line]) {
    assert!(s.rs == 1 && i0 < s.rows && c0 < s.cols && out.len() >= TL);
    let mask = mask16(s.rows - i0);
    // Lines whose two columns both exist, then possibly one with only the even column.
    let full = ((s.cols - c0) / 2).min(16);
    let p = s.data[c0 * s.cs + i0..].as_ptr();
    // SAFETY: columns c0..c0 + 2 * full < cols (and, for the half line, c0 + 2 * full)
    // of rows i0.. under the mask are in bounds; out has 16 lines.
    unsafe {
        T::pair_runs(
            p,
            2 * s.cs,
            Some(s.cs),
            full,
            mask,
            mask,
            out.as_mut_ptr(),
            1,
        );
        let mut u = full;
        if u < 16 && c0 + 2 * u < s.cols {
            let p = p.add(2 * u * s.cs);
            T::pair_runs(p, 0, None, 1, mask, mask, out[u..].as_mut_ptr(), 1);
            u += 1;
        }
        for line in &mut out[u..TL] {
            *line = ZERO_LINE;
        }
    }
}

/// The block at `(i0, c0)` in row form (`rows`) or pair form, through whichever memory
/// order the strides allow and a transpose if needed, or by gathering.
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn block_form<T: Elem>(s: Src<'_, T>, i0: usize, c0: usize, rows: bool) -> Block {
    let mut blk = [_mm512_setzero_si512(); 16];
    let direct_rows = s.cs == 1;
    if direct_rows || s.rs == 1 {
        if direct_rows {
            for (r, v) in blk.iter_mut().enumerate() {
                if i0 + r < s.rows {
                    *v = row_line(s, i0 + r, c0);
                }
            }
        } else if i0 < s.rows {
            let mut lines = [ZERO_LINE; 16];
            pair_lines(s, i0, c0, &mut lines);
            for (v, line) in blk.iter_mut().zip(&lines) {
                // SAFETY: a Line is 64 aligned, initialised bytes.
                *v = unsafe { _mm512_load_si512(line.0.as_ptr() as *const __m512i) };
            }
        }
        if direct_rows == rows {
            blk
        } else {
            transpose16(&blk)
        }
    } else {
        // General strides: gather element by element (bounds-checked indexing).
        let mut tile = [ZERO_LINE; 16];
        for (r, line) in tile.iter_mut().enumerate() {
            let i = i0 + r;
            if i >= s.rows {
                break;
            }
            for (w, v) in line.0.iter_mut().enumerate() {
                let c = c0 + w;
                if c < s.cols {
                    *v = s.data[i * s.rs + c * s.cs].bits();
                }
            }
        }
        for (v, line) in blk.iter_mut().zip(&tile) {
            // SAFETY: a Line is 64 aligned, initialised bytes.
            *v = unsafe { _mm512_load_si512(line.0.as_ptr() as *const __m512i) };
        }
        if rows {
            blk
        } else {
            transpose16(&blk)
        }
    }
}

#[inline]
#[target_feature(enable = "avx512f")]
fn store_block(blk: &Block, lines: &mut [Line]) {
    for (line, v) in lines[..TL].iter_mut().zip(blk) {
        store_line(line, *v);
    }
}

/// Packs B (`k x n`) into `out.data`.
pub(crate) fn pack_b(out: &mut PackedB, b: MatRef<'_, f32>, threads: usize) {
    let lines = out.k.div_ceil(32) * out.n.div_ceil(16) * TL;
    let mut data = std::mem::take(&mut out.data);
    data.clear();
    data.resize(lines, ZERO_LINE);
    pack_b_into(&mut data, out.k, out.n, b, threads);
    out.data = data;
}

/// Packs B (`k x n`) into `data` (PackedB's layout), panel groups split over `threads`
/// rayon tasks.
pub(super) fn pack_b_into(
    data: &mut [Line],
    k: usize,
    n: usize,
    b: MatRef<'_, f32>,
    threads: usize,
) {
    let kbt = k.div_ceil(32);
    let panels = n.div_ceil(32);
    let panel_lines = kbt * 2 * TL;
    // The transposed view: rows are B's columns, the pair dimension is B's k.
    let src = Src {
        data: b.data,
        rows: n,
        cols: k,
        rs: b.col_stride,
        cs: b.row_stride,
    };
    let groups = if threads > 1 && k * n >= 1 << 16 {
        (2 * threads).min(panels)
    } else {
        1
    };
    let per = panels.div_ceil(groups);
    let pack = |(g, chunk): (usize, &mut [Line])| {
        // SAFETY: callers checked `super::available()`, which includes AVX-512F/BW/BF16.
        unsafe { pack_b_group(src, g * per, kbt, chunk) }
    };
    if groups > 1 {
        data.par_chunks_mut(per * panel_lines)
            .enumerate()
            .for_each(pack);
    } else {
        pack((0, data));
    }
}

/// Packs the panels from `p0` that fill `out` (whole panels, the last possibly short).
///
/// # Safety
/// The CPU has AVX-512F/BW/BF16.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pack_b_group(src: Src<'_, f32>, p0: usize, kbt: usize, out: &mut [Line]) {
    let panel_lines = kbt * 2 * TL;
    let np = out.len().div_ceil(panel_lines);
    let nt = |p: usize| (src.rows - 32 * p).div_ceil(16).min(2);
    let off = |p: usize, kb: usize, t: usize| (p - p0) * panel_lines + (kb * nt(p) + t) * TL;
    if src.rs == 1 && src.cs != 1 {
        // Row-major B: read the pair form directly, k-rows in memory order.
        for kb in 0..kbt {
            for p in p0..p0 + np {
                for t in 0..nt(p) {
                    let j0 = 32 * p + 16 * t;
                    let o = off(p, kb, t);
                    pair_lines(src, j0, 32 * kb, &mut out[o..o + TL]);
                }
            }
        }
    } else {
        for p in p0..p0 + np {
            for kb in 0..kbt {
                for t in 0..nt(p) {
                    let blk = block_form(src, 32 * p + 16 * t, 32 * kb, false);
                    let o = off(p, kb, t);
                    store_block(&blk, &mut out[o..o + TL]);
                }
            }
        }
    }
}

/// How far ahead (in k-rows) packing of transposed A prefetches.
const PREFETCH_KROWS: usize = 64;

/// Row-major A (`cs == 1`): packs rows `part` (within `r0..src.rows`) of the chunk from
/// `r0` into `buf` in [`pack_a`]'s layout, each row in memory order, one line per k step
/// (k steps wholly inside k take the unmasked path). The part that ends the chunk also
/// zeroes the padding rows of its last tile.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn pack_a_rows<T: Elem>(
    src: Src<'_, T>,
    r0: usize,
    part: Range<usize>,
    kbs: Range<usize>,
    buf: &mut [Line],
) {
    debug_assert!(src.cs == 1 && r0 <= part.start && part.end <= src.rows);
    let nkb = kbs.len();
    let mt = |x: usize| (src.rows - r0 - 32 * x).div_ceil(16).min(2);
    let off = |x: usize, j: usize, t: usize| (x * nkb * 2 + j * mt(x) + t) * TL;
    let full_end = (src.cols / 32).clamp(kbs.start, kbs.end);
    for i in part.clone() {
        let rel = i - r0;
        let (x, t, r) = (rel / 32, rel / 16 % 2, rel % 16);
        let step = mt(x) * TL;
        let mut o = off(x, 0, t) + r;
        // In bounds: row i < rows, column 0 < cols.
        let row = src.data[i * src.rs..].as_ptr();
        let full = full_end - kbs.start;
        if full > 0 {
            // The last line written must exist (this also bounds all earlier ones).
            assert!(o + (full - 1) * step < buf.len());
            // SAFETY: columns 32 * kbs.start..32 * full_end <= cols of row i are in
            // bounds and consecutive (cs == 1); lines o, o + step, .. are in buf.
            unsafe { T::pack_runs(row.add(32 * kbs.start), full, buf[o..].as_mut_ptr(), step) };
            o += full * step;
        }
        for kb in full_end..kbs.end {
            store_line(&mut buf[o], row_line(src, i, 32 * kb));
            o += step;
        }
    }
    if part.end == src.rows {
        let pad_start = src.rows - r0;
        let pad_end = pad_start.div_ceil(16) * 16;
        for i in pad_start..pad_end {
            let (x, t, r) = (i / 32, i / 16 % 2, i % 16);
            for j in 0..nkb {
                buf[off(x, j, t) + r] = ZERO_LINE;
            }
        }
    }
}

/// Most 16-row tiles of transposed A packed in one sweep over its k-rows (one MC chunk).
const TRANSPOSE_TILES: usize = MC / 16;

/// Packs rows `r0..src.rows` of A for k steps `kbs` into `buf`: 32-row blocks, each
/// holding per k step its one or two 16-row tiles (zero rows pad the last tile).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(super) fn pack_a<T: Elem>(src: Src<'_, T>, r0: usize, kbs: Range<usize>, buf: &mut [Line]) {
    let nkb = kbs.len();
    let blocks = (src.rows - r0).div_ceil(32);
    let mt = |x: usize| (src.rows - r0 - 32 * x).div_ceil(16).min(2);
    let off = |x: usize, j: usize, t: usize| (x * nkb * 2 + j * mt(x) + t) * TL;
    if src.cs == 1 {
        pack_a_rows(src, r0, r0..src.rows, kbs, buf);
    } else if src.rs == 1 && src.rows - r0 <= 16 * TRANSPOSE_TILES {
        // Transposed A: per k step, read each of its 32 k-rows (a run of the chunk's
        // columns, contiguous) into pair form, one line per 16-column tile, then transpose
        // the tiles. Reading a k-row in one sweep keeps the hardware prefetchers busy;
        // tile by tile it was 128 bytes per row per pass and latency-bound.
        let tiles = (src.rows - r0).div_ceil(16);
        let mut pairs = [ZERO_LINE; 16 * TRANSPOSE_TILES];
        for (j, kb) in kbs.enumerate() {
            for u in 0..16 {
                let c = 32 * kb + 2 * u;
                if c >= src.cols {
                    for tile in 0..tiles {
                        pairs[tile * TL + u] = ZERO_LINE;
                    }
                    continue;
                }
                // Prefetch the same runs PREFETCH_KROWS k-rows ahead (the address is only
                // a hint; it may lie outside the operand).
                let ahead = src
                    .data
                    .as_ptr()
                    .wrapping_add((c + PREFETCH_KROWS) * src.cs + r0);
                for tile in 0..tiles {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(16 * tile) as *const i8);
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(src.cs + 16 * tile) as *const i8);
                }
                let odd = (c + 1 < src.cols).then_some(src.cs);
                let last = mask16(src.rows - (r0 + 16 * (tiles - 1)));
                // SAFETY: elements (r0.., c) and, with `odd`, (r0.., c + 1) are in bounds
                // for the rows under the masks (rows r0..rows, consecutive since rs ==
                // 1); `pairs` has a line u for every tile.
                unsafe {
                    let p = src.data[c * src.cs + r0..].as_ptr();
                    let d = pairs[u..].as_mut_ptr();
                    T::pair_runs(p, 16, odd, tiles, 0xFFFF, last, d, TL);
                }
            }
            for tile in 0..tiles {
                let mut blk = [_mm512_setzero_si512(); 16];
                for (v, line) in blk.iter_mut().zip(&pairs[tile * TL..tile * TL + TL]) {
                    // SAFETY: a Line is 64 aligned, initialised bytes.
                    *v = unsafe { _mm512_load_si512(line.0.as_ptr() as *const __m512i) };
                }
                let o = off(tile / 2, j, tile % 2);
                store_block(&transpose16(&blk), &mut buf[o..o + TL]);
            }
        }
    } else {
        for (j, kb) in kbs.enumerate() {
            for x in 0..blocks {
                for t in 0..mt(x) {
                    let blk = block_form(src, r0 + 32 * x + 16 * t, 32 * kb, true);
                    let o = off(x, j, t);
                    store_block(&blk, &mut buf[o..o + TL]);
                }
            }
        }
    }
}
