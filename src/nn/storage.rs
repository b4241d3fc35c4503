//! Borrowing the contiguous CPU buffer behind a candle tensor or storage, so the custom ops and
//! the fused optimiser can run plain-Rust loops over it without copying.

use super::kernels::Real;
use candle_core::{bail, CpuStorage, Layout, Result, Storage, Tensor, WithDType};

/// The contiguous elements of `layout` in `storage`, or an error for strided views (the
/// network only ever hands contiguous tensors to its ops).
pub(crate) fn slice<'a, T: WithDType>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<T>()?[start..end]),
        None => bail!(
            "fovea agent: expected a contiguous tensor, got strides {:?}",
            layout.stride()
        ),
    }
}

/// Runs `f` on the contiguous CPU data of `t` (read-locked for the duration).
pub(crate) fn with_slice<T: WithDType, R>(t: &Tensor, f: impl FnOnce(&[T]) -> R) -> Result<R> {
    let t = if t.is_contiguous() {
        t.clone()
    } else {
        t.contiguous()?
    };
    let (guard, layout) = t.storage_and_layout();
    match &*guard {
        Storage::Cpu(cpu) => Ok(f(slice::<T>(cpu, layout)?)),
        _ => bail!("fovea agent: only the CPU device is supported"),
    }
}

/// A pixel source for the first layer: raw `u8` frames (scaled to [0, 1] on the fly, so the
/// float copy of the batch is never materialised) or float activations.
#[derive(Clone, Copy)]
pub(crate) enum Pixels<'a, T> {
    Bytes(&'a [u8]),
    Real(&'a [T]),
}

impl<'a, T: Real> Pixels<'a, T> {
    /// Reads the pixel operand of a custom op: `u8` or the op's float type.
    pub(crate) fn from_storage(storage: &'a CpuStorage, layout: &Layout) -> Result<Self> {
        Ok(match storage {
            CpuStorage::U8(_) => Pixels::Bytes(slice::<u8>(storage, layout)?),
            _ => Pixels::Real(slice::<T>(storage, layout)?),
        })
    }

    /// Image `i` of `len` elements as floats, borrowed when it already is, else converted into
    /// `buf` (x / 255, through a 256-entry table).
    pub(crate) fn image<'b>(&'b self, i: usize, len: usize, buf: &'b mut Vec<T>) -> &'b [T] {
        match self {
            Pixels::Real(x) => &x[i * len..(i + 1) * len],
            Pixels::Bytes(b) => {
                let lut: [T; 256] = std::array::from_fn(|v| T::from_f64(v as f64 / 255.0));
                buf.clear();
                buf.extend(b[i * len..(i + 1) * len].iter().map(|&v| lut[v as usize]));
                buf
            }
        }
    }
}

/// `v` resized to at least `n` elements (growing only, so a reused buffer never re-zeroes) and
/// viewed as its first `n`.
pub(crate) fn scratch<T: Real>(v: &mut Vec<T>, n: usize) -> &mut [T] {
    if v.len() < n {
        v.resize(n, T::from_f64(0.0));
    }
    &mut v[..n]
}
