//! The network's convolution block as one candle custom op: 3x3 'same' convolution + bias +
//! ReLU + 2x2 max-pool, NHWC, with its own backward.
//!
//! Fusing the four steps means the full-resolution convolution output (134 MB for the first
//! layer of a 128x128 batch of 64) is never a tensor: each task convolves a band of rows into a
//! cache-sized scratch buffer, pools it at once, and keeps only the pooled values plus one argmax
//! byte per pooled value for the backward. The backward rebuilds the band's im2col matrix
//! (cheaper than storing it) and gets the weight gradient as `cols^T * dY` and the input
//! gradient as the 'same' convolution of `dY` with the flipped kernel; both are single gemms.
//! The input gradient is skipped when the input needs none (the first layer's frames).
//!
//! The first layer (3 input channels) is a poor fit for gemm (k = 27), so on AVX-512 CPUs it is
//! computed directly from the padded frame, forward and weight gradient alike, by the kernels of
//! [`super::kernels::avx512`]; everything else, and every layer on other CPUs or in f64, takes the
//! im2col + gemm path.
//!
//! Parallelism runs over images (or bands of one image when the batch is smaller than the rayon
//! pool); the weight gradient is summed per fixed group of images and the groups are added in
//! order, so the result does not depend on how rayon schedules the tasks.

use super::kernels::amx;
use super::kernels::avx512 as simd;
use super::kernels::{
    self, flip_kernel, im2col, matmul_in, relu_pool, relu_pool_bwd, MatRef, Precision, Real,
};
use super::storage::{scratch, slice, with_slice, Pixels};
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;
use std::sync::Mutex;

/// Target number of conv-output pixels per band: the band's im2col matrix
/// (pixels x 9 * c_in) then stays within the per-core L2 cache for the widths used here.
const BAND_PIXELS: usize = 512;

/// Number of image groups the backward splits a batch into (each summing its own weight
/// gradient): a batch of 64 gives 8 groups of 8, enough to balance a small pool, and the split
/// depends only on the batch size, never on the thread count.
const GROUPS: usize = 8;

/// Shapes of one block: batch, input height/width/channels, output channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct BlockDims {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub cin: usize,
    pub cout: usize,
}

impl BlockDims {
    /// Pooled height (floor, as PyTorch).
    pub(crate) fn hp(&self) -> usize {
        self.h / 2
    }
    /// Pooled width (floor).
    pub(crate) fn wp(&self) -> usize {
        self.w / 2
    }
    fn in_len(&self) -> usize {
        self.h * self.w * self.cin
    }
    fn out_len(&self) -> usize {
        self.hp() * self.wp() * self.cout
    }
    /// Pooled rows per band.
    fn band_prows(&self) -> usize {
        (BAND_PIXELS / (2 * self.w)).max(1)
    }

    fn from_layouts(x: &Layout, wk: &Layout, b: &Layout) -> Result<Self> {
        let (xd, wd, bd) = (x.dims(), wk.dims(), b.dims());
        let d = match (xd, wd, bd) {
            (&[n, h, w, cin], &[3, 3, wcin, cout], &[bc]) if wcin == cin && bc == cout => {
                BlockDims { n, h, w, cin, cout }
            }
            _ => bail!(
                "conv block: want x [N,H,W,C], w [3,3,C,O], b [O]; got {xd:?}, {wd:?}, {bd:?}"
            ),
        };
        if d.h < 2 || d.w < 2 {
            bail!("conv block: input {}x{} is too small to pool", d.h, d.w);
        }
        Ok(d)
    }
}

/// Per-task scratch buffers, reused across the bands and images a task handles.
struct Scratch<T> {
    img: Vec<T>,
    cols: Vec<T>,
    y: Vec<T>,
    dy: Vec<T>,
    /// Zero-padded f32 image for the direct first-layer kernels.
    pad: Vec<f32>,
    /// The bf16 path's buffers.
    bf: Bf16Scratch,
}

/// The bf16 path's image and im2col band (bf16 bits) and band output.
#[derive(Default)]
struct Bf16Scratch {
    img: Vec<u16>,
    cols: Vec<u16>,
    y: Vec<f32>,
    dy: Vec<u16>,
}

impl<T> Scratch<T> {
    fn new() -> Self {
        Self {
            img: Vec::new(),
            cols: Vec::new(),
            y: Vec::new(),
            dy: Vec::new(),
            pad: Vec::new(),
            bf: Bf16Scratch::default(),
        }
    }
}

/// The fused block. Build with [`ConvBlock::train`] for a forward that will be differentiated
/// (it keeps the pooling argmax for the backward) or [`ConvBlock::eval`] for inference.
pub(crate) struct ConvBlock {
    /// Argmax code of every pooled output, written by the forward and read by the backward:
    /// the only activation state the backward needs besides the block's input.
    codes: Option<Mutex<Vec<u8>>>,
    /// Operand precision of the im2col products (forward, weight and input gradients).
    precision: Precision,
}

impl ConvBlock {
    pub(crate) fn train(precision: Precision) -> Self {
        Self {
            codes: Some(Mutex::new(Vec::new())),
            precision,
        }
    }
    pub(crate) fn eval(precision: Precision) -> Self {
        Self {
            codes: None,
            precision,
        }
    }
}

/// Forward of pooled rows `p0..p1` of one image.
#[allow(clippy::too_many_arguments)]
fn forward_band<T: Real>(
    img: &[T],
    d: BlockDims,
    wk: &[T],
    bias: &[T],
    (p0, p1): (usize, usize),
    out: &mut [T],
    mut codes: Option<&mut [u8]>,
    s: &mut Scratch<T>,
    precision: Precision,
) {
    let (k, row_out) = (9 * d.cin, d.wp() * d.cout);
    let step = d.band_prows();
    let mut p = p0;
    while p < p1 {
        let pe = (p + step).min(p1);
        let pixels = 2 * (pe - p) * d.w;
        let cols = scratch(&mut s.cols, pixels * k);
        im2col(img, d.h, d.w, d.cin, 2 * p, 2 * pe, cols);
        let y = scratch(&mut s.y, pixels * d.cout);
        kernels::fill_bias(y, bias);
        matmul_in(
            precision,
            pixels,
            d.cout,
            k,
            y,
            true,
            MatRef::rows(cols, k),
            MatRef::rows(wk, d.cout),
            Parallelism::None,
        );
        let range = (p - p0) * row_out..(pe - p0) * row_out;
        relu_pool(
            y,
            d.w,
            d.cout,
            &mut out[range.clone()],
            codes.as_deref_mut().map(|c| &mut c[range]),
        );
        p = pe;
    }
}

/// [`forward_band`] for f32 data in bf16: the image is converted to bf16 once, so im2col copies
/// half the bytes and the AMX product reads each band in place from L2, against weights packed
/// once per call. The same bf16 values as the generic path's, so the same result bit for bit.
#[allow(clippy::too_many_arguments)]
fn forward_band_bf16(
    img: &[f32],
    d: BlockDims,
    wk: &amx::PackedB,
    bias: &[f32],
    (p0, p1): (usize, usize),
    out: &mut [f32],
    mut codes: Option<&mut [u8]>,
    s: &mut Bf16Scratch,
) {
    let (k, row_out) = (9 * d.cin, d.wp() * d.cout);
    s.img.resize(img.len(), 0);
    amx::convert_to_bf16(img, &mut s.img);
    let step = d.band_prows();
    let mut p = p0;
    while p < p1 {
        let pe = (p + step).min(p1);
        let pixels = 2 * (pe - p) * d.w;
        s.cols.resize(pixels * k, 0);
        im2col(&s.img, d.h, d.w, d.cin, 2 * p, 2 * pe, &mut s.cols);
        s.y.resize(pixels * d.cout, 0.0);
        let y = &mut s.y[..pixels * d.cout];
        kernels::fill_bias(y, bias);
        let cols = MatRef::rows(&s.cols[..pixels * k], k);
        amx::matmul_bf16_a16(pixels, d.cout, k, y, true, cols, wk, 1);
        let range = (p - p0) * row_out..(pe - p0) * row_out;
        relu_pool(
            y,
            d.w,
            d.cout,
            &mut out[range.clone()],
            codes.as_deref_mut().map(|c| &mut c[range]),
        );
        p = pe;
    }
}

fn forward<T: Real>(
    x: Pixels<'_, T>,
    d: BlockDims,
    wk: &[T],
    bias: &[T],
    keep_codes: bool,
    precision: Precision,
) -> (Vec<T>, Vec<u8>) {
    let threads = rayon::current_num_threads().max(1);
    // One task per image, or bands of each image when the batch cannot fill the pool.
    let bands = if d.n >= 2 * threads {
        1
    } else {
        (2 * threads).div_ceil(d.n).min(d.hp()).max(1)
    };
    let per_band = d.hp().div_ceil(bands);
    let mut units = Vec::new();
    for i in 0..d.n {
        let mut p = 0;
        while p < d.hp() {
            units.push((i, p, (p + per_band).min(d.hp())));
            p += per_band;
        }
    }
    let lengths: Vec<usize> = units
        .iter()
        .map(|&(_, p0, p1)| (p1 - p0) * d.wp() * d.cout)
        .collect();
    let mut out = vec![T::from_f64(0.0); d.n * d.out_len()];
    let mut codes = vec![0u8; if keep_codes { out.len() } else { 0 }];
    let out_parts = kernels::split_lengths(&mut out, &lengths);
    let code_parts: Vec<Option<&mut [u8]>> = if keep_codes {
        kernels::split_lengths(&mut codes, &lengths)
            .into_iter()
            .map(Some)
            .collect()
    } else {
        units.iter().map(|_| None).collect()
    };
    let direct = simd::first_layer_applies(d.cin, d.cout);
    // bf16: the weights packed into AMX tiles once for every band of the batch.
    let packed = match (precision, T::as_f32(wk)) {
        (Precision::Bf16, Some(w32)) if !direct => Some(amx::PackedB::pack(
            9 * d.cin,
            d.cout,
            MatRef::rows(w32, d.cout),
        )),
        _ => None,
    };
    units
        .into_par_iter()
        .zip(out_parts)
        .zip(code_parts)
        .for_each_init(Scratch::new, |s, ((u, o), c)| {
            let (i, p0, p1) = u;
            let mut img_buf = std::mem::take(&mut s.img);
            let img = x.image(i, d.in_len(), &mut img_buf);
            let views = (
                T::as_f32(img),
                T::as_f32(wk),
                T::as_f32(bias),
                T::as_f32_mut(o),
            );
            match (views, packed.as_ref()) {
                ((Some(img32), Some(wk32), Some(b32), Some(o32)), _) if direct => {
                    simd::pad_image(img32, d.h, d.w, d.cin, &mut s.pad);
                    simd::conv_pool(&s.pad, d.w, d.cin, d.cout, wk32, b32, (p0, p1), o32, c);
                }
                ((Some(img32), _, Some(b32), Some(o32)), Some(pk)) => {
                    forward_band_bf16(img32, d, pk, b32, (p0, p1), o32, c, &mut s.bf);
                }
                _ => forward_band(img, d, wk, bias, (p0, p1), o, c, s, precision),
            }
            s.img = img_buf;
        });
    (out, codes)
}

/// Gradients of one group of images: adds to `dw`, `db`, and writes the group's `dx` if given.
#[allow(clippy::too_many_arguments)]
fn backward_group<T: Real>(
    x: Pixels<'_, T>,
    d: BlockDims,
    images: std::ops::Range<usize>,
    dp: &[T],
    codes: &[u8],
    wflip: &[T],
    dw: &mut [T],
    db: &mut [T],
    mut dx: Option<&mut [T]>,
    s: &mut Scratch<T>,
    precision: Precision,
    wflip_bf16: Option<&amx::PackedB>,
) {
    let (k, kt) = (9 * d.cin, 9 * d.cout);
    let band_rows = 2 * d.band_prows();
    let first = images.start;
    for i in images {
        let mut img_buf = std::mem::take(&mut s.img);
        let img = x.image(i, d.in_len(), &mut img_buf);
        let range = i * d.out_len()..(i + 1) * d.out_len();
        if dx.is_none() && simd::first_layer_applies(d.cin, d.cout) {
            let views = (
                T::as_f32(img),
                T::as_f32(&dp[range.clone()]),
                T::as_f32_mut(dw),
                T::as_f32_mut(db),
            );
            if let (Some(img32), Some(dp32), Some(dw32), Some(db32)) = views {
                simd::pad_image(img32, d.h, d.w, d.cin, &mut s.pad);
                simd::conv3_pool_dw(&s.pad, d.w, d.hp(), d.cout, dp32, &codes[range], dw32, db32);
                s.img = img_buf;
                continue;
            }
        }
        let dy = scratch(&mut s.dy, d.h * d.w * d.cout);
        relu_pool_bwd(&dp[range.clone()], &codes[range], d.w, d.cout, dy, db);
        let views = (wflip_bf16, T::as_f32(img), T::as_f32(dy), T::as_f32_mut(dw));
        if let (Some(wflip16), Some(img32), Some(dy32), Some(dw32)) = views {
            let dxi = dx.as_deref_mut().and_then(|dx| {
                T::as_f32_mut(&mut dx[(i - first) * d.in_len()..(i - first + 1) * d.in_len()])
            });
            backward_image_bf16(d, img32, dy32, wflip16, dw32, dxi, &mut s.bf);
            s.img = img_buf;
            continue;
        }
        // Weight gradient over the rows that were pooled (an odd last row gets none).
        let mut r = 0;
        while r < 2 * d.hp() {
            let re = (r + band_rows).min(2 * d.hp());
            let pixels = (re - r) * d.w;
            let cols = scratch(&mut s.cols, pixels * k);
            im2col(img, d.h, d.w, d.cin, r, re, cols);
            let dyb = &dy[r * d.w * d.cout..re * d.w * d.cout];
            matmul_in(
                precision,
                k,
                d.cout,
                pixels,
                dw,
                true,
                MatRef::transposed(cols, k),
                MatRef::rows(dyb, d.cout),
                Parallelism::None,
            );
            r = re;
        }
        s.img = img_buf;
        if let Some(dx) = dx.as_deref_mut() {
            let dxi = &mut dx[(i - first) * d.in_len()..(i - first + 1) * d.in_len()];
            let mut r = 0;
            while r < d.h {
                let re = (r + band_rows).min(d.h);
                let pixels = (re - r) * d.w;
                let cols = scratch(&mut s.cols, pixels * kt);
                im2col(dy, d.h, d.w, d.cout, r, re, cols);
                let dst = &mut dxi[r * d.w * d.cin..re * d.w * d.cin];
                matmul_in(
                    precision,
                    pixels,
                    d.cin,
                    kt,
                    dst,
                    false,
                    MatRef::rows(cols, kt),
                    MatRef::rows(wflip, d.cin),
                    Parallelism::None,
                );
                r = re;
            }
        }
    }
}

/// The weight gradient and (when `dx` is given) the input gradient of one image in bf16, from
/// its f32 input and the f32 gradient `dy` of its convolution output: both are converted to
/// bf16 once, so every band's im2col copies half the bytes and the AMX products read their
/// bands in place; the flipped kernel is packed once per backward. The same bf16 values as the
/// generic path's, so the same result bit for bit.
fn backward_image_bf16(
    d: BlockDims,
    img: &[f32],
    dy: &[f32],
    wflip: &amx::PackedB,
    dw: &mut [f32],
    dx: Option<&mut [f32]>,
    s: &mut Bf16Scratch,
) {
    let (k, kt) = (9 * d.cin, 9 * d.cout);
    let band_rows = 2 * d.band_prows();
    s.img.resize(img.len(), 0);
    amx::convert_to_bf16(img, &mut s.img);
    // Weight gradient over the rows that were pooled (an odd last row gets none).
    let mut r = 0;
    while r < 2 * d.hp() {
        let re = (r + band_rows).min(2 * d.hp());
        let pixels = (re - r) * d.w;
        s.cols.resize(pixels * k, 0);
        im2col(&s.img, d.h, d.w, d.cin, r, re, &mut s.cols);
        let dyb = amx::PackedB::pack(
            pixels,
            d.cout,
            MatRef::rows(&dy[r * d.w * d.cout..re * d.w * d.cout], d.cout),
        );
        let cols_t = MatRef::transposed(&s.cols[..pixels * k], k);
        amx::matmul_bf16_a16(k, d.cout, pixels, dw, true, cols_t, &dyb, 1);
        r = re;
    }
    let Some(dx) = dx else { return };
    s.dy.resize(dy.len(), 0);
    amx::convert_to_bf16(dy, &mut s.dy);
    let mut r = 0;
    while r < d.h {
        let re = (r + band_rows).min(d.h);
        let pixels = (re - r) * d.w;
        s.cols.resize(pixels * kt, 0);
        im2col(&s.dy, d.h, d.w, d.cout, r, re, &mut s.cols);
        let dst = &mut dx[r * d.w * d.cin..re * d.w * d.cin];
        let cols = MatRef::rows(&s.cols[..pixels * kt], kt);
        amx::matmul_bf16_a16(pixels, d.cin, kt, dst, false, cols, wflip, 1);
        r = re;
    }
}

struct Grads<T> {
    dx: Option<Vec<T>>,
    dw: Vec<T>,
    db: Vec<T>,
}

fn backward<T: Real>(
    x: Pixels<'_, T>,
    d: BlockDims,
    wk: &[T],
    dp: &[T],
    codes: &[u8],
    need_dx: bool,
    precision: Precision,
) -> Grads<T> {
    let zero = T::from_f64(0.0);
    let per_group = d.n.div_ceil(GROUPS).max(1);
    let groups: Vec<std::ops::Range<usize>> = (0..d.n)
        .step_by(per_group)
        .map(|i| i..(i + per_group).min(d.n))
        .collect();
    let wflip = flip_kernel(wk, d.cin, d.cout);
    // bf16: the flipped kernel packed into AMX tiles once for every image.
    let wflip_bf16 = match (precision, T::as_f32(&wflip)) {
        (Precision::Bf16, Some(w32)) => Some(amx::PackedB::pack(
            9 * d.cout,
            d.cin,
            MatRef::rows(w32, d.cin),
        )),
        _ => None,
    };
    let mut dx = vec![zero; if need_dx { d.n * d.in_len() } else { 0 }];
    let dx_parts: Vec<Option<&mut [T]>> = if need_dx {
        let lengths: Vec<usize> = groups.iter().map(|g| g.len() * d.in_len()).collect();
        kernels::split_lengths(&mut dx, &lengths)
            .into_iter()
            .map(Some)
            .collect()
    } else {
        groups.iter().map(|_| None).collect()
    };
    let partials: Vec<(Vec<T>, Vec<T>)> = groups
        .into_par_iter()
        .zip(dx_parts)
        .map_init(Scratch::new, |s, (g, dxg)| {
            let mut dw = vec![zero; 9 * d.cin * d.cout];
            let mut db = vec![zero; d.cout];
            backward_group(
                x,
                d,
                g,
                dp,
                codes,
                &wflip,
                &mut dw,
                &mut db,
                dxg,
                s,
                precision,
                wflip_bf16.as_ref(),
            );
            (dw, db)
        })
        .collect();
    let mut dw = vec![zero; 9 * d.cin * d.cout];
    let mut db = vec![zero; d.cout];
    for (pw, pb) in partials {
        dw.iter_mut().zip(&pw).for_each(|(a, b)| *a += *b);
        db.iter_mut().zip(&pb).for_each(|(a, b)| *a += *b);
    }
    Grads {
        dx: need_dx.then_some(dx),
        dw,
        db,
    }
}

impl ConvBlock {
    fn fwd_typed<T: Real>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = BlockDims::from_layouts(l1, l2, l3)?;
        let x = Pixels::<T>::from_storage(s1, l1)?;
        let (out, codes) = forward(
            x,
            d,
            slice::<T>(s2, l2)?,
            slice::<T>(s3, l3)?,
            self.codes.is_some(),
            self.precision,
        );
        if let Some(saved) = &self.codes {
            *saved
                .lock()
                .map_err(|_| candle_core::Error::Msg("conv block: poisoned lock".into()))? = codes;
        }
        Ok((
            T::to_cpu_storage_owned(out),
            Shape::from((d.n, d.hp(), d.wp(), d.cout)),
        ))
    }

    fn bwd_typed<T: Real>(
        &self,
        x: &Tensor,
        wk: &Tensor,
        b: &Tensor,
        grad: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (xl, wl, bl) = (x.layout().clone(), wk.layout().clone(), b.layout().clone());
        let d = BlockDims::from_layouts(&xl, &wl, &bl)?;
        let Some(saved) = &self.codes else {
            bail!("conv block: backward through an eval-mode forward");
        };
        let codes = saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("conv block: poisoned lock".into()))?;
        if codes.len() != d.n * d.out_len() {
            bail!(
                "conv block: saved {} argmax codes, expected {}",
                codes.len(),
                d.n * d.out_len()
            );
        }
        let need_dx = x.track_op() && x.dtype() == T::DTYPE;
        let x = if x.is_contiguous() {
            x.clone()
        } else {
            x.contiguous()?
        };
        let (xg, xl) = x.storage_and_layout();
        let candle_core::Storage::Cpu(xs) = &*xg else {
            bail!("conv block: only the CPU device is supported");
        };
        let pixels = Pixels::<T>::from_storage(xs, xl)?;
        let g = with_slice::<T, _>(wk, |wks| {
            with_slice::<T, _>(grad, |dp| {
                backward(pixels, d, wks, dp, &codes, need_dx, self.precision)
            })
        })??;
        let dev = wk.device();
        let dx = match g.dx {
            Some(dx) => Some(Tensor::from_vec(dx, (d.n, d.h, d.w, d.cin), dev)?),
            None => None,
        };
        Ok([
            dx,
            Some(Tensor::from_vec(g.dw, (3, 3, d.cin, d.cout), dev)?),
            Some(Tensor::from_vec(g.db, d.cout, dev)?),
        ])
    }
}

impl CustomOp3 for ConvBlock {
    fn name(&self) -> &'static str {
        "fovea-conv3x3-relu-maxpool2"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s2 {
            CpuStorage::F32(_) => self.fwd_typed::<f32>(s1, l1, s2, l2, s3, l3),
            CpuStorage::F64(_) => self.fwd_typed::<f64>(s1, l1, s2, l2, s3, l3),
            _ => bail!(
                "conv block: weights must be f32 or f64, got {:?}",
                s2.dtype()
            ),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        wk: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, db] = match wk.dtype() {
            candle_core::DType::F32 => self.bwd_typed::<f32>(x, wk, b, grad)?,
            candle_core::DType::F64 => self.bwd_typed::<f64>(x, wk, b, grad)?,
            other => bail!("conv block: weights must be f32 or f64, got {other:?}"),
        };
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(n: usize, salt: u64) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let z = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ salt;
                ((z >> 17) % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// The bf16 fast paths (image and gradient converted once, weights packed once) give the
    /// generic bf16 products' results (operands rounded while the AMX kernel packs them), bit
    /// for bit, over several bands.
    #[test]
    fn bf16_fast_paths_equal_the_generic_bf16_products() {
        if let Err(why) = Precision::Bf16.check_available() {
            eprintln!("skipping the bf16 conv test: {why}");
            return;
        }
        let d = BlockDims {
            n: 2,
            h: 40,
            w: 36,
            cin: 16,
            cout: 32,
        };
        let x = pseudo(d.n * d.in_len(), 1);
        let (wk, b) = (pseudo(9 * d.cin * d.cout, 2), pseudo(d.cout, 3));
        let (fast, codes) = forward(Pixels::Real(&x), d, &wk, &b, true, Precision::Bf16);
        let mut generic = vec![0.0f32; fast.len()];
        let mut gcodes = vec![0u8; fast.len()];
        let mut s = Scratch::new();
        for i in 0..d.n {
            let o = i * d.out_len()..(i + 1) * d.out_len();
            let img = &x[i * d.in_len()..(i + 1) * d.in_len()];
            let (out, c) = (&mut generic[o.clone()], Some(&mut gcodes[o]));
            forward_band(
                img,
                d,
                &wk,
                &b,
                (0, d.hp()),
                out,
                c,
                &mut s,
                Precision::Bf16,
            );
        }
        assert_eq!(fast, generic);
        assert_eq!(codes, gcodes);

        // One image, so the fast backward's per-group sum is the generic one's.
        let d1 = BlockDims { n: 1, ..d };
        let x1 = &x[..d1.in_len()];
        let dp = pseudo(d1.out_len(), 4);
        let c1 = &codes[..d1.out_len()];
        let fast = backward(Pixels::Real(x1), d1, &wk, &dp, c1, true, Precision::Bf16);
        let wflip = flip_kernel(&wk, d.cin, d.cout);
        let (mut dw, mut db) = (vec![0.0f32; 9 * d.cin * d.cout], vec![0.0f32; d.cout]);
        let mut dx = vec![0.0f32; d1.in_len()];
        backward_group(
            Pixels::Real(x1),
            d1,
            0..1,
            &dp,
            c1,
            &wflip,
            &mut dw,
            &mut db,
            Some(&mut dx),
            &mut Scratch::new(),
            Precision::Bf16,
            None,
        );
        assert_eq!(fast.dw, dw);
        assert_eq!(fast.db, db);
        assert_eq!(fast.dx, Some(dx));
    }
}
