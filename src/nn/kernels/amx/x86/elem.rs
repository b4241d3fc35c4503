//! Element conversion: f32 to bf16 with `vcvtne2ps2bf16`, and the [`Elem`] operand types.

use super::*;

// --- element conversion -----------------------------------------------------------------

/// Converts 32 f32 (`lo`, then `hi`) to 32 bf16 with `vcvtne2ps2bf16`: exactly
/// `to_bf16` (round to nearest even, NaN quieted, subnormals to signed zero).
#[inline]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn cvt32(lo: __m512, hi: __m512) -> __m512i {
    // SAFETY: __m512bh and __m512i are both 64-byte vectors of plain bits.
    unsafe { std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo)) }
}

/// u16 lane indices that interleave two 16-lane halves: `(x[0], y[0], x[1], y[1], ..)`
/// where y starts at lane `offset`.
const fn interleave_index(offset: u16) -> [u16; 32] {
    let mut idx = [0u16; 32];
    let mut j = 0;
    while j < 16 {
        idx[2 * j] = j as u16;
        idx[2 * j + 1] = offset + j as u16;
        j += 1;
    }
    idx
}
static INTERLEAVE_HALVES: [u16; 32] = interleave_index(16);
static INTERLEAVE_TWO: [u16; 32] = interleave_index(32);

#[inline]
#[target_feature(enable = "avx512f")]
fn load_index(idx: &[u16; 32]) -> __m512i {
    // SAFETY: the array is 64 readable bytes.
    unsafe { _mm512_loadu_si512(idx.as_ptr() as *const __m512i) }
}

/// An element type that can be packed: f32 (rounded to bf16) or u16 (bf16 bits).
pub(crate) trait Elem: Copy + Send + Sync {
    /// The first `min(count, 32)` of 32 consecutive elements at `p` as 32 packed bf16
    /// (zero beyond `count`).
    ///
    /// # Safety
    /// The CPU has AVX-512F/BW/BF16, `count >= 1`, and those elements are readable.
    unsafe fn load32(p: *const Self, count: usize) -> __m512i;
    /// Converts `steps` runs of 32 consecutive elements from `src` (run `s` at
    /// `src + 32 s`) into the lines `dst + s * step` (in lines).
    ///
    /// One flat loop around `asm!`, so it stays tight at opt-level 1 with debug
    /// assertions (nested intrinsic helpers spilled every vector to the stack there).
    ///
    /// # Safety
    /// The CPU has AVX-512F/BW/BF16; the `32 * steps` elements are readable; the lines
    /// are writable.
    unsafe fn pack_runs(src: *const Self, steps: usize, dst: *mut Line, step: usize);
    /// Writes `count` pair-form lines: line `i` (at `dst + i * d_step` lines) interleaves
    /// the 16 elements at `p + i * p_step` (under `mask`, `last_mask` for the last line)
    /// with those `odd` elements further on (zero if `None`): `(even[0], odd[0], even[1],
    /// ..)` as bf16.
    ///
    /// A flat loop of `asm!`, fast at opt-level 1 with debug assertions too.
    ///
    /// # Safety
    /// The CPU has AVX-512F/BW/BF16; the elements under the masks are readable; the
    /// lines are writable.
    #[allow(clippy::too_many_arguments)]
    unsafe fn pair_runs(
        p: *const Self,
        p_step: usize,
        odd: Option<usize>,
        count: usize,
        mask: u16,
        last_mask: u16,
        dst: *mut Line,
        d_step: usize,
    );
    /// The bf16 bits of one element.
    fn bits(self) -> u16;
    /// Whether the elements already are bf16 bits (so A can be read in place).
    const IS_BF16: bool;
}

impl Elem for f32 {
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn load32(p: *const f32, count: usize) -> __m512i {
        // SAFETY: the masks cover exactly the first `count` elements, which the caller
        // guarantees readable (masked lanes are not accessed); the upper half is only
        // touched when it has one.
        unsafe {
            let lo = _mm512_maskz_loadu_ps(mask16(count), p);
            let hi = if count > 16 {
                _mm512_maskz_loadu_ps(mask16(count - 16), p.add(16))
            } else {
                _mm512_setzero_ps()
            };
            cvt32(lo, hi)
        }
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pack_runs(src: *const f32, steps: usize, dst: *mut Line, step: usize) {
        let (mut p, mut d) = (src, dst);
        for _ in 0..steps {
            // SAFETY: the caller guarantees 32 readable elements at p and a writable,
            // 64-byte aligned line at d.
            unsafe {
                // vcvtne2ps2bf16 puts its second source in the low half.
                asm!(
                    "vmovups {t}, [{p} + 64]",
                    "vcvtne2ps2bf16 {t}, {t}, [{p}]",
                    "vmovaps [{d}], {t}",
                    p = in(reg) p,
                    d = in(reg) d,
                    t = out(zmm_reg) _,
                    options(nostack, preserves_flags),
                );
            }
            p = p.wrapping_add(32);
            d = d.wrapping_add(step);
        }
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pair_runs(
        p: *const f32,
        p_step: usize,
        odd: Option<usize>,
        count: usize,
        mask: u16,
        last_mask: u16,
        dst: *mut Line,
        d_step: usize,
    ) {
        let idx = load_index(&INTERLEAVE_HALVES);
        let (mut p, mut d) = (p, dst);
        for i in 0..count {
            let k = if i + 1 == count { last_mask } else { mask };
            // SAFETY: the caller guarantees the masked elements readable and the line
            // writable (64-byte aligned); masked-off lanes are not accessed.
            // vcvtne2ps2bf16 puts its second source (even) in the low half.
            unsafe {
                match odd {
                    Some(o) => asm!(
                        "vmovups {e} {{{k}}} {{z}}, [{p}]",
                        "vmovups {t} {{{k}}} {{z}}, [{p} + {o}]",
                        "vcvtne2ps2bf16 {t}, {t}, {e}",
                        "vpermw {t}, {idx}, {t}",
                        "vmovdqa64 [{d}], {t}",
                        p = in(reg) p,
                        o = in(reg) 4 * o,
                        d = in(reg) d,
                        k = in(kreg) k,
                        idx = in(zmm_reg) idx,
                        e = out(zmm_reg) _,
                        t = out(zmm_reg) _,
                        options(nostack, preserves_flags),
                    ),
                    None => asm!(
                        "vmovups {e} {{{k}}} {{z}}, [{p}]",
                        "vpxord {t}, {t}, {t}",
                        "vcvtne2ps2bf16 {t}, {t}, {e}",
                        "vpermw {t}, {idx}, {t}",
                        "vmovdqa64 [{d}], {t}",
                        p = in(reg) p,
                        d = in(reg) d,
                        k = in(kreg) k,
                        idx = in(zmm_reg) idx,
                        e = out(zmm_reg) _,
                        t = out(zmm_reg) _,
                        options(nostack, preserves_flags),
                    ),
                }
            }
            p = p.wrapping_add(p_step);
            d = d.wrapping_add(d_step);
        }
    }
    fn bits(self) -> u16 {
        super::super::to_bf16(self)
    }
    const IS_BF16: bool = false;
}

impl Elem for u16 {
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn load32(p: *const u16, count: usize) -> __m512i {
        let mask = if count >= 32 {
            u32::MAX
        } else {
            (1u32 << count) - 1
        };
        // SAFETY: the mask covers exactly the first `count` elements (readable, by the
        // caller's contract); masked lanes are not accessed.
        unsafe { _mm512_maskz_loadu_epi16(mask, p as *const i16) }
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pack_runs(src: *const u16, steps: usize, dst: *mut Line, step: usize) {
        let (mut p, mut d) = (src, dst);
        for _ in 0..steps {
            // SAFETY: the caller guarantees 32 readable elements at p and a writable,
            // 64-byte aligned line at d.
            unsafe {
                let v = _mm512_loadu_si512(p as *const __m512i);
                _mm512_store_si512(d as *mut __m512i, v);
            }
            p = p.wrapping_add(32);
            d = d.wrapping_add(step);
        }
    }
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn pair_runs(
        p: *const u16,
        p_step: usize,
        odd: Option<usize>,
        count: usize,
        mask: u16,
        last_mask: u16,
        dst: *mut Line,
        d_step: usize,
    ) {
        let idx = load_index(&INTERLEAVE_TWO);
        let (mut p, mut d) = (p, dst);
        for i in 0..count {
            let k = if i + 1 == count { last_mask } else { mask };
            // SAFETY: as for f32; the 16-bit mask leaves the upper 16 words unloaded.
            unsafe {
                match odd {
                    Some(o) => asm!(
                        "vmovdqu16 {e} {{{k}}} {{z}}, [{p}]",
                        "vmovdqu16 {t} {{{k}}} {{z}}, [{p} + {o}]",
                        "vpermt2w {e}, {idx}, {t}",
                        "vmovdqa64 [{d}], {e}",
                        p = in(reg) p,
                        o = in(reg) 2 * o,
                        d = in(reg) d,
                        k = in(kreg) k,
                        idx = in(zmm_reg) idx,
                        e = out(zmm_reg) _,
                        t = out(zmm_reg) _,
                        options(nostack, preserves_flags),
                    ),
                    None => asm!(
                        "vmovdqu16 {e} {{{k}}} {{z}}, [{p}]",
                        "vpxord {t}, {t}, {t}",
                        "vpermt2w {e}, {idx}, {t}",
                        "vmovdqa64 [{d}], {e}",
                        p = in(reg) p,
                        d = in(reg) d,
                        k = in(kreg) k,
                        idx = in(zmm_reg) idx,
                        e = out(zmm_reg) _,
                        t = out(zmm_reg) _,
                        options(nostack, preserves_flags),
                    ),
                }
            }
            p = p.wrapping_add(p_step);
            d = d.wrapping_add(d_step);
        }
    }
    fn bits(self) -> u16 {
        self
    }
    const IS_BF16: bool = true;
}

/// Slice conversion, 32 values per step.
///
/// # Safety
/// The CPU has AVX-512F/BW/BF16; `src.len() == dst.len()`.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn convert_avx512(src: &[f32], dst: &mut [u16]) {
    let full = src.len() / 32 * 32;
    let (mut p, mut d) = (src.as_ptr(), dst.as_mut_ptr());
    for _ in 0..full / 32 {
        // SAFETY: 32 elements are readable at p and writable at d (both within the first
        // `full` elements); vcvtne2ps2bf16 puts its second source in the low half.
        unsafe {
            asm!(
                "vmovups {t}, [{p} + 64]",
                "vcvtne2ps2bf16 {t}, {t}, [{p}]",
                "vmovdqu64 [{d}], {t}",
                p = in(reg) p,
                d = in(reg) d,
                t = out(zmm_reg) _,
                options(nostack, preserves_flags),
            );
        }
        p = p.wrapping_add(32);
        d = d.wrapping_add(32);
    }
    for (d, &s) in dst[full..].iter_mut().zip(&src[full..]) {
        *d = super::super::to_bf16(s);
    }
}
