//! Plain-Rust kernels behind the network's custom candle ops: im2col for 3x3 'same'
//! convolutions on NHWC images, the fused ReLU + 2x2 max-pool with its argmax codes, the scatter
//! that is its adjoint, and a checked wrapper around the `gemm` crate.
//!
//! Why by hand: candle 0.11's CPU convolution backward (its `conv_transpose2d`) runs at
//! 3.5-20 GFLOP/s and its `max_pool2d` backward is wrong (the project's crate notes). Writing each
//! convolution as im2col + one large matrix product keeps almost all the arithmetic inside
//! `gemm`'s optimised kernels, and NHWC makes every im2col copy a contiguous run of
//! `3 * channels` values (the three horizontal taps of one kernel row), so the copies are
//! `memcpy`s even though our crate is built at opt-level 1.
//!
//! Conventions: images are row-major `H x W x C` (NHWC without the batch axis); convolution
//! weights are `[ky][kx][c_in][c_out]` (HWIO), which is the im2col matrix `[9 * c_in, c_out]`
//! read row-major; pooling floors odd sizes (the last row/column is dropped), as PyTorch does.

pub(crate) mod amx;
pub(crate) mod avx512;

use candle_core::WithDType;
use gemm::Parallelism;

/// The float types the network runs in: `f32` for training and inference, `f64` for the
/// finite-difference gradient checks. The `f32` views let generic code hand f32 data to the
/// SIMD kernels of [`avx512`] without unsafe casts.
pub(crate) trait Real: WithDType + Default {
    fn as_f32(s: &[Self]) -> Option<&[f32]>;
    fn as_f32_mut(s: &mut [Self]) -> Option<&mut [f32]>;
}
impl Real for f32 {
    fn as_f32(s: &[f32]) -> Option<&[f32]> {
        Some(s)
    }
    fn as_f32_mut(s: &mut [f32]) -> Option<&mut [f32]> {
        Some(s)
    }
}
impl Real for f64 {
    fn as_f32(_: &[f64]) -> Option<&[f32]> {
        None
    }
    fn as_f32_mut(_: &mut [f64]) -> Option<&mut [f32]> {
        None
    }
}

/// Argmax code of a pooling window whose maximum is not positive: after the ReLU the output is
/// 0 and no gradient flows (PyTorch's ReLU has gradient 0 at 0).
pub(crate) const NO_GRAD: u8 = 4;

/// Writes the im2col matrix of conv rows `r0..r1` of one `h x w x c` image into `cols`
/// (`(r1 - r0) * w` rows of `9 * c` values, column `(ky * 3 + kx) * c + ci`), with zero padding
/// of one pixel on every side.
pub(crate) fn im2col<T: Copy + Default>(
    img: &[T],
    h: usize,
    w: usize,
    c: usize,
    r0: usize,
    r1: usize,
    cols: &mut [T],
) {
    let k = 9 * c;
    let run = 3 * c;
    let zero = T::default(); // +0.0, also as bf16 bits
    assert!(img.len() >= h * w * c && r1 <= h && cols.len() >= (r1 - r0) * w * k);
    for r in r0..r1 {
        for x in 0..w {
            let dst = &mut cols[((r - r0) * w + x) * k..((r - r0) * w + x + 1) * k];
            for ky in 0..3 {
                let seg = &mut dst[ky * run..(ky + 1) * run];
                // Input row r + ky - 1, outside the image above or below.
                if r + ky == 0 || r + ky > h {
                    seg.fill(zero);
                    continue;
                }
                let row = &img[(r + ky - 1) * w * c..(r + ky) * w * c];
                if x >= 1 && x + 1 < w {
                    seg.copy_from_slice(&row[(x - 1) * c..(x + 2) * c]);
                } else {
                    for kx in 0..3 {
                        let tap = &mut seg[kx * c..(kx + 1) * c];
                        if x + kx == 0 || x + kx > w {
                            tap.fill(zero);
                        } else {
                            let ix = x + kx - 1;
                            tap.copy_from_slice(&row[ix * c..(ix + 1) * c]);
                        }
                    }
                }
            }
        }
    }
}

/// Fills `rows` with `bias` repeated, so that a following accumulating gemm adds the product to
/// it: the bias add then costs one `memcpy` per pixel instead of a pass of its own.
pub(crate) fn fill_bias<T: Real>(rows: &mut [T], bias: &[T]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}

/// ReLU + 2x2 max-pool of conv rows `2p .. 2p + 2 * out.len() / (wp * c)` held in `y`
/// (`w x c` per row, pre-activation). Writes the pooled values to `out` (`wp = w / 2` columns)
/// and, when asked, each output's argmax code `dy * 2 + dx` (the first maximum in row-major
/// window order, as PyTorch picks it) or [`NO_GRAD`] when the window's maximum is not positive.
pub(crate) fn relu_pool<T: Real>(
    y: &[T],
    w: usize,
    c: usize,
    out: &mut [T],
    mut codes: Option<&mut [u8]>,
) {
    if let (Some(y32), Some(o32)) = (T::as_f32(y), T::as_f32_mut(out)) {
        if avx512::relu_pool(y32, w, c, o32, codes.as_deref_mut()) {
            return;
        }
    }
    relu_pool_scalar(y, w, c, out, codes)
}

/// The portable body of [`relu_pool`] (also the reference the SIMD version is tested against).
pub(crate) fn relu_pool_scalar<T: Real>(
    y: &[T],
    w: usize,
    c: usize,
    out: &mut [T],
    mut codes: Option<&mut [u8]>,
) {
    let wp = w / 2;
    let zero = T::from_f64(0.0);
    let prows = out.len() / (wp * c);
    assert!(y.len() >= 2 * prows * w * c);
    for p in 0..prows {
        let top = &y[2 * p * w * c..(2 * p + 1) * w * c];
        let bot = &y[(2 * p + 1) * w * c..(2 * p + 2) * w * c];
        for q in 0..wp {
            let a = &top[2 * q * c..(2 * q + 1) * c];
            let b = &top[(2 * q + 1) * c..(2 * q + 2) * c];
            let d = &bot[2 * q * c..(2 * q + 1) * c];
            let e = &bot[(2 * q + 1) * c..(2 * q + 2) * c];
            let o = &mut out[(p * wp + q) * c..(p * wp + q + 1) * c];
            match codes.as_deref_mut() {
                Some(codes) => {
                    let k = &mut codes[(p * wp + q) * c..(p * wp + q + 1) * c];
                    for j in 0..c {
                        let (mut m, mut code) = (a[j], 0u8);
                        if b[j] > m {
                            (m, code) = (b[j], 1);
                        }
                        if d[j] > m {
                            (m, code) = (d[j], 2);
                        }
                        if e[j] > m {
                            (m, code) = (e[j], 3);
                        }
                        if m > zero {
                            o[j] = m;
                            k[j] = code;
                        } else {
                            o[j] = zero;
                            k[j] = NO_GRAD;
                        }
                    }
                }
                None => {
                    for j in 0..c {
                        let mut m = if a[j] > zero { a[j] } else { zero };
                        if b[j] > m {
                            m = b[j];
                        }
                        if d[j] > m {
                            m = d[j];
                        }
                        if e[j] > m {
                            m = e[j];
                        }
                        o[j] = m;
                    }
                }
            }
        }
    }
}

/// Adjoint of [`relu_pool`]: writes the gradient of the conv rows (`dy`, `w x c` per row, every
/// value, zeros where no gradient flows) from the pooled gradient `dp` and the argmax `codes`,
/// and adds each channel's total to `db` (the bias gradient).
pub(crate) fn relu_pool_bwd<T: Real>(
    dp: &[T],
    codes: &[u8],
    w: usize,
    c: usize,
    dy: &mut [T],
    db: &mut [T],
) {
    if let (Some(dp32), Some(dy32), Some(db32)) =
        (T::as_f32(dp), T::as_f32_mut(dy), T::as_f32_mut(db))
    {
        if avx512::relu_pool_bwd(dp32, codes, w, c, dy32, db32) {
            return;
        }
    }
    relu_pool_bwd_scalar(dp, codes, w, c, dy, db)
}

/// The portable body of [`relu_pool_bwd`].
pub(crate) fn relu_pool_bwd_scalar<T: Real>(
    dp: &[T],
    codes: &[u8],
    w: usize,
    c: usize,
    dy: &mut [T],
    db: &mut [T],
) {
    let wp = w / 2;
    let zero = T::from_f64(0.0);
    let prows = dp.len() / (wp * c);
    assert!(codes.len() == dp.len() && dy.len() >= 2 * prows * w * c && db.len() == c);
    dy.fill(zero);
    for p in 0..prows {
        for q in 0..wp {
            let g = &dp[(p * wp + q) * c..(p * wp + q + 1) * c];
            let k = &codes[(p * wp + q) * c..(p * wp + q + 1) * c];
            for j in 0..c {
                let code = k[j] as usize;
                if code < NO_GRAD as usize {
                    let (dyy, dxx) = (code / 2, code % 2);
                    dy[((2 * p + dyy) * w + 2 * q + dxx) * c + j] = g[j];
                    db[j] += g[j];
                }
            }
        }
    }
}

/// Flips a HWIO 3x3 kernel `[9 * cin, cout]` into the kernel of its transposed convolution,
/// `[9 * cout, cin]`: the input gradient of a 'same' 3x3 convolution is the 'same' convolution of
/// the output gradient with this kernel, so it reuses [`im2col`] and one gemm (no scatter-add).
pub(crate) fn flip_kernel<T: Real>(wk: &[T], cin: usize, cout: usize) -> Vec<T> {
    let mut out = vec![T::from_f64(0.0); 9 * cin * cout];
    for ky in 0..3 {
        for kx in 0..3 {
            let src_tap = (2 - ky) * 3 + (2 - kx);
            let dst_tap = ky * 3 + kx;
            for ci in 0..cin {
                for co in 0..cout {
                    out[(dst_tap * cout + co) * cin + ci] = wk[(src_tap * cin + ci) * cout + co];
                }
            }
        }
    }
    out
}

/// A read-only matrix operand for [`matmul`]: its data and the strides (in elements) between
/// consecutive rows and consecutive columns, so transposes are free.
/// A read-only matrix operand: its data and the strides (in elements) between consecutive rows
/// and consecutive columns, so transposes are free. Element `(i, j)` is
/// `data[i * row_stride + j * col_stride]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatRef<'a, T> {
    pub data: &'a [T],
    pub row_stride: usize,
    pub col_stride: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A row-major matrix with `cols` columns.
    pub(crate) fn rows(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }
    /// The transpose of a row-major matrix with `cols` columns.
    pub(crate) fn transposed(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: cols,
        }
    }
    /// Panics unless every element of a `rows x cols` matrix lies inside `data` (checked
    /// arithmetic: no stride can wrap around).
    pub(super) fn check(&self, rows: usize, cols: usize, what: &str) {
        if rows == 0 || cols == 0 {
            return;
        }
        let last = (rows - 1)
            .checked_mul(self.row_stride)
            .zip((cols - 1).checked_mul(self.col_stride))
            .and_then(|(r, c)| r.checked_add(c));
        assert!(
            matches!(last, Some(l) if l < self.data.len()),
            "matmul: operand {what} ({rows} x {cols}, row stride {}, col stride {}) \
             does not fit in its {} elements",
            self.row_stride,
            self.col_stride,
            self.data.len()
        );
    }
}

/// The operand precision of the network's large matrix products. Accumulation, master weights,
/// reductions, the optimiser and the loss stay fp32 (f64 in the gradient checks) in both.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// fp32 operands (gemm's AVX-512, AVX2 or portable kernels).
    #[default]
    Fp32,
    /// bf16 operands with fp32 accumulation in AMX tiles (mixed precision, as PyTorch's CPU
    /// autocast does it).
    Bf16,
}

impl Precision {
    /// As written in YAML and manifests.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }

    /// The precision written `name` (`fp32`, `bf16`).
    pub fn from_name(name: &str) -> Option<Precision> {
        [Precision::Fp32, Precision::Bf16]
            .into_iter()
            .find(|p| p.name() == name)
    }

    /// What `auto` means on this machine: bf16 where the CPU has AMX-BF16 and the kernel grants
    /// the tile state, fp32 otherwise.
    pub(crate) fn auto() -> Precision {
        if amx::available() {
            Precision::Bf16
        } else {
            Precision::Fp32
        }
    }

    /// Whether this precision runs here; the error names what is missing.
    pub(crate) fn check_available(self) -> Result<(), String> {
        match (self, amx::unavailable_reason()) {
            (Precision::Bf16, Some(why)) => Err(format!(
                "precision bf16 needs Intel AMX-BF16, which this machine cannot use: {why}"
            )),
            _ => Ok(()),
        }
    }
}

/// [`matmul`] in `precision`: for f32 data in [`Precision::Bf16`], both operands are rounded to
/// bf16 and multiplied on AMX with fp32 accumulation (`amx::matmul_bf16`, bit-identical for any
/// thread count); f64 data (the gradient checks) and fp32 go through gemm.
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, destination, two operands
pub(crate) fn matmul_in<T: Real>(
    precision: Precision,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    parallelism: Parallelism,
) {
    if precision == Precision::Bf16 {
        if let (Some(a32), Some(b32)) = (T::as_f32(a.data), T::as_f32(b.data)) {
            if let Some(d32) = T::as_f32_mut(dst) {
                let threads = match parallelism {
                    Parallelism::Rayon(t) => t.max(1),
                    _ => 1,
                };
                let (a, b) = (a.with_data(a32), b.with_data(b32));
                amx::matmul_bf16(m, n, k, d32, accumulate, a, b, threads);
                return;
            }
        }
    }
    matmul(m, n, k, dst, accumulate, a, b, parallelism)
}

impl<T> MatRef<'_, T> {
    /// The same strides over `data` (another view of the same elements).
    fn with_data<'b, U>(&self, data: &'b [U]) -> MatRef<'b, U> {
        MatRef {
            data,
            row_stride: self.row_stride,
            col_stride: self.col_stride,
        }
    }
}

/// `dst[m x n] (row-major) = (accumulate ? dst : 0) + a[m x k] * b[k x n]`, through the `gemm`
/// crate (which picks AVX-512, AVX2+FMA or scalar kernels at run time). Bounds are checked
/// before the unsafe call.
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, destination, two operands
pub(crate) fn matmul<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    parallelism: Parallelism,
) {
    assert!(dst.len() >= m * n, "gemm destination too small");
    a.check(m, k, "a");
    b.check(k, n, "b");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(T::from_f64(0.0));
        }
        return;
    }
    // SAFETY: all three operands were bounds-checked above for the given sizes and strides,
    // `dst` is borrowed mutably and so cannot alias `a` or `b`, and `T` is f32 or f64, which
    // gemm supports.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            T::from_f64(1.0),
            T::from_f64(1.0),
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// gemm's parallelism for work that should use the whole current rayon pool.
pub(crate) fn pool_parallelism() -> Parallelism {
    match rayon::current_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// Splits `data` into consecutive pieces of the given lengths (which must sum to at most
/// `data.len()`), so parallel tasks can each own one disjoint piece without unsafe code.
pub(crate) fn split_lengths<'a, T>(mut data: &'a mut [T], lengths: &[usize]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(lengths.len());
    for &len in lengths {
        let (head, tail) = std::mem::take(&mut data).split_at_mut(len);
        out.push(head);
        data = tail;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3x3 'same' convolution (the definition), for checking im2col + gemm.
    fn conv_direct(
        img: &[f64],
        h: usize,
        w: usize,
        cin: usize,
        wk: &[f64],
        cout: usize,
    ) -> Vec<f64> {
        let mut out = vec![0.0; h * w * cout];
        for y in 0..h {
            for x in 0..w {
                for co in 0..cout {
                    let mut s = 0.0;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let (iy, ix) =
                                (y as isize + ky as isize - 1, x as isize + kx as isize - 1);
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            for ci in 0..cin {
                                let v = img[(iy as usize * w + ix as usize) * cin + ci];
                                s += v * wk[((ky * 3 + kx) * cin + ci) * cout + co];
                            }
                        }
                    }
                    out[(y * w + x) * cout + co] = s;
                }
            }
        }
        out
    }

    fn pseudo(n: usize, salt: u64) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let z = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ salt;
                ((z >> 11) % 2001) as f64 / 1000.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn im2col_gemm_matches_direct_convolution() {
        let (h, w, cin, cout) = (5, 4, 3, 2);
        let img = pseudo(h * w * cin, 1);
        let wk = pseudo(9 * cin * cout, 2);
        let want = conv_direct(&img, h, w, cin, &wk, cout);
        // Rows 1..4 only, to exercise a band that touches neither border row.
        let mut cols = vec![0.0; 3 * w * 9 * cin];
        im2col(&img, h, w, cin, 1, 4, &mut cols);
        let mut got = vec![0.0; 3 * w * cout];
        matmul(
            3 * w,
            cout,
            9 * cin,
            &mut got,
            false,
            MatRef::rows(&cols, 9 * cin),
            MatRef::rows(&wk, cout),
            Parallelism::None,
        );
        for (g, e) in got.iter().zip(&want[w * cout..4 * w * cout]) {
            assert!((g - e).abs() < 1e-12, "{g} vs {e}");
        }
    }

    #[test]
    fn flipped_kernel_gives_the_input_gradient() {
        // <conv(x), g> = <x, conv_flip(g)> for every x, g: the adjoint identity.
        let (h, w, cin, cout) = (4, 5, 2, 3);
        let x = pseudo(h * w * cin, 3);
        let g = pseudo(h * w * cout, 4);
        let wk = pseudo(9 * cin * cout, 5);
        let y = conv_direct(&x, h, w, cin, &wk, cout);
        let dx = conv_direct(&g, h, w, cout, &flip_kernel(&wk, cin, cout), cin);
        let lhs: f64 = y.iter().zip(&g).map(|(a, b)| a * b).sum();
        let rhs: f64 = x.iter().zip(&dx).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() < 1e-10, "{lhs} vs {rhs}");
    }

    #[test]
    fn relu_pool_picks_first_positive_maximum_and_floors_odd_sizes() {
        // 2 rows x 3 columns x 1 channel: the third column is dropped (floor).
        let y = [1.0, 3.0, 9.0, 3.0, 2.0, 9.0];
        let mut out = [0.0];
        let mut codes = [9u8];
        relu_pool(&y, 3, 1, &mut out, Some(&mut codes));
        assert_eq!((out[0], codes[0]), (3.0, 1)); // tie 3.0 at codes 1 and 2: the first wins
        let neg = [-1.0, -2.0, -3.0, -4.0];
        relu_pool(&neg, 2, 1, &mut out, Some(&mut codes));
        assert_eq!((out[0], codes[0]), (0.0, NO_GRAD));
        let mut plain = [7.0];
        relu_pool(&y, 3, 1, &mut plain, None);
        assert_eq!(plain[0], 3.0);
    }

    #[test]
    fn relu_pool_bwd_routes_gradient_to_the_argmax() {
        let codes = [3u8, NO_GRAD];
        let dp = [2.0, 5.0];
        let mut dy = [1.0; 8]; // 2 rows x 4 columns x 1 channel, overwritten
        let mut db = [0.5];
        relu_pool_bwd(&dp, &codes, 4, 1, &mut dy, &mut db);
        assert_eq!(dy, [0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0]);
        assert_eq!(db, [2.5]);
    }

    #[test]
    fn matmul_handles_transposed_operands_and_accumulation() {
        // a = [[1,2],[3,4]] given transposed, b = [[5],[6]]
        let at = [1.0, 3.0, 2.0, 4.0];
        let b = [5.0, 6.0];
        let mut dst = [1.0, 1.0];
        matmul(
            2,
            1,
            2,
            &mut dst,
            true,
            MatRef::transposed(&at, 2),
            MatRef::rows(&b, 1),
            Parallelism::None,
        );
        assert_eq!(dst, [18.0, 40.0]);
    }

    #[test]
    fn split_lengths_partitions_in_order() {
        let mut v = [1, 2, 3, 4, 5, 6];
        let parts = split_lengths(&mut v, &[2, 3]);
        assert_eq!(parts.len(), 2);
        assert_eq!(&*parts[0], &[1, 2]);
        assert_eq!(&*parts[1], &[3, 4, 5]);
    }
}
