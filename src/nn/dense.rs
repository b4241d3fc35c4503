//! Fully connected layer (`y = x W + b`, optionally followed by ReLU) as a candle custom op.
//!
//! Why not candle's `matmul` + `broadcast_add` + `relu`: those are three passes and three graph
//! nodes, and candle's matmul sizes its gemm thread count from `RAYON_NUM_THREADS` instead of
//! the rayon pool the caller installed. Here the bias is pre-filled into the output and added by
//! the gemm itself, the ReLU mask in the backward is read from the op's own result, and every
//! gemm uses the current rayon pool. Weights are `[in, out]` so the forward reads both operands
//! row-major; the backward's transposes are stride swaps.

use super::kernels::avx512 as simd;
use super::kernels::{fill_bias, matmul, matmul_in, pool_parallelism, MatRef, Precision, Real};
use super::storage::{slice, with_slice};
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

/// The op; `relu` fuses the activation; `precision` is that of the batch products (forward
/// and both gradients).
pub(crate) struct Dense {
    pub relu: bool,
    pub precision: Precision,
}

fn dims(x: &Layout, w: &Layout, b: &Layout) -> Result<(usize, usize, usize)> {
    match (x.dims(), w.dims(), b.dims()) {
        (&[n, fin], &[wi, fout], &[bo]) if wi == fin && bo == fout => Ok((n, fin, fout)),
        (xd, wd, bd) => bail!("dense: want x [N,I], w [I,O], b [O]; got {xd:?}, {wd:?}, {bd:?}"),
    }
}

/// Batches below this go through the latency path of [`forward`].
const SMALL_BATCH: usize = 8;

/// Row chunks of the one-sample product (see [`gemv_one`]).
const GEMV_CHUNKS: usize = 8;

fn forward<T: Real>(
    x: &[T],
    w: &[T],
    b: &[T],
    (n, fin, fout): (usize, usize, usize),
    relu: bool,
    precision: Precision,
) -> Vec<T> {
    let mut y = vec![T::from_f64(0.0); n * fout];
    fill_bias(&mut y, b);
    let threads = rayon::current_num_threads();
    if n == 1 && gemv_one(x, w, fin, fout, &mut y) {
        // done by the SIMD matrix-vector path
    } else if n < SMALL_BATCH && threads > 1 && fout >= 32 * threads {
        // Latency path: with a handful of rows the product is bound by reading the weights,
        // which gemm does on one thread; give each thread its own block of output columns
        // (and so its share of the weights).
        let chunk = fout.div_ceil(threads).next_multiple_of(16);
        let starts: Vec<usize> = (0..fout).step_by(chunk).collect();
        let parts: Vec<Vec<T>> = starts
            .par_iter()
            .map(|&c0| {
                let cw = chunk.min(fout - c0);
                let mut part = vec![T::from_f64(0.0); n * cw];
                for (row, yrow) in part.chunks_exact_mut(cw).zip(y.chunks_exact(fout)) {
                    row.copy_from_slice(&yrow[c0..c0 + cw]);
                }
                let wcols = MatRef {
                    data: &w[c0..],
                    row_stride: fout,
                    col_stride: 1,
                };
                let xr = MatRef::rows(x, fin);
                matmul(n, cw, fin, &mut part, true, xr, wcols, Parallelism::None);
                part
            })
            .collect();
        for (&c0, part) in starts.iter().zip(&parts) {
            let cw = part.len() / n;
            for (yrow, prow) in y.chunks_exact_mut(fout).zip(part.chunks_exact(cw)) {
                yrow[c0..c0 + cw].copy_from_slice(prow);
            }
        }
    } else {
        let (xr, wr) = (MatRef::rows(x, fin), MatRef::rows(w, fout));
        matmul_in(
            precision,
            n,
            fout,
            fin,
            &mut y,
            true,
            xr,
            wr,
            pool_parallelism(),
        );
    }
    if relu {
        let zero = T::from_f64(0.0);
        y.iter_mut().for_each(|v| {
            if *v < zero {
                *v = zero
            }
        });
    }
    y
}

/// One sample (greedy action selection) in f32 on AVX-512: a matrix-vector product bound by
/// streaming the weights (33.5 MB for the paper's first dense layer). Fixed row chunks, whose
/// number does not depend on the thread count (so neither does the summation order), run in
/// parallel and their partial sums are added to `y` in order. `false` when not applicable.
fn gemv_one<T: Real>(x: &[T], w: &[T], fin: usize, fout: usize, y: &mut [T]) -> bool {
    let (Some(x32), Some(w32), Some(y32)) = (T::as_f32(x), T::as_f32(w), T::as_f32_mut(y)) else {
        return false;
    };
    if !fout.is_multiple_of(16) || !simd::available() {
        return false;
    }
    let chunks = GEMV_CHUNKS.min(fin.div_ceil(1024)).max(1);
    let per = fin.div_ceil(chunks);
    let partials: Vec<Vec<f32>> = (0..chunks)
        .into_par_iter()
        .map(|c| {
            let mut part = vec![0.0f32; fout];
            let rows = c * per..((c + 1) * per).min(fin);
            simd::gemv_rows(x32, w32, fout, rows, &mut part);
            part
        })
        .collect();
    for part in &partials {
        y32.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
    true
}

impl Dense {
    fn bwd_typed<T: Real>(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<[Option<Tensor>; 3]> {
        let (n, fin, fout) = dims(x.layout(), w.layout(), b.layout())?;
        let zero = T::from_f64(0.0);
        // Gradient of the pre-activation: PyTorch's ReLU passes nothing at exactly 0.
        let mut dz = with_slice::<T, _>(grad, |g| g.to_vec())?;
        if self.relu {
            with_slice::<T, _>(res, |y| {
                dz.iter_mut().zip(y).for_each(|(g, &y)| {
                    if y <= zero {
                        *g = zero
                    }
                })
            })?;
        }
        let mut db = vec![zero; fout];
        for row in dz.chunks_exact(fout) {
            db.iter_mut().zip(row).for_each(|(a, &g)| *a += g);
        }
        let par = pool_parallelism();
        let mut dw = vec![zero; fin * fout];
        with_slice::<T, _>(x, |xs| {
            matmul_in(
                self.precision,
                fin,
                fout,
                n,
                &mut dw,
                false,
                MatRef::transposed(xs, fin),
                MatRef::rows(&dz, fout),
                par,
            )
        })?;
        let dx = if x.track_op() {
            let mut dx = vec![zero; n * fin];
            with_slice::<T, _>(w, |ws| {
                matmul_in(
                    self.precision,
                    n,
                    fin,
                    fout,
                    &mut dx,
                    false,
                    MatRef::rows(&dz, fout),
                    MatRef::transposed(ws, fout),
                    par,
                )
            })?;
            Some(Tensor::from_vec(dx, (n, fin), x.device())?)
        } else {
            None
        };
        let dev = w.device();
        Ok([
            dx,
            Some(Tensor::from_vec(dw, (fin, fout), dev)?),
            Some(Tensor::from_vec(db, fout, dev)?),
        ])
    }
}

impl CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        if self.relu {
            "fovea-dense-relu"
        } else {
            "fovea-dense"
        }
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
        let d = dims(l1, l2, l3)?;
        let y = match s2 {
            CpuStorage::F32(_) => CpuStorage::F32(forward(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
                d,
                self.relu,
                self.precision,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(forward(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
                d,
                self.relu,
                self.precision,
            )),
            _ => bail!("dense: weights must be f32 or f64, got {:?}", s2.dtype()),
        };
        Ok((y, Shape::from((d.0, d.2))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, db] = match w.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, w, b, res, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, w, b, res, grad)?,
            other => bail!("dense: weights must be f32 or f64, got {other:?}"),
        };
        Ok((dx, dw, db))
    }
}
