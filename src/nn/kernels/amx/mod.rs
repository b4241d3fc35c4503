//! bf16 matrix multiply on Intel AMX (Sapphire Rapids and later).
//!
//! A leaf module: it uses only `std` and `rayon`, so it can be dropped into another crate as is.
//!
//! # What it computes
//!
//! `dst[m x n] (row-major, contiguous) = (accumulate ? dst : 0) + a[m x k] * b[k x n]`, where
//! `a` and `b` are f32 matrices with arbitrary strides ([`MatRef`]). Both operands are rounded
//! to bf16 (round to nearest even) while they are packed into AMX tile layouts; products are
//! accumulated in fp32 tiles by `tdpbf16ps`.
//!
//! # Precision
//!
//! bf16 keeps 8 significant bits, so each rounded operand carries a relative error of at most
//! 2^-8 and each product at most 2^-7 + 2^-16. With fp32 accumulation of `k` terms the honest
//! bound per output element is
//! `|err| <= (2^-7 + 2^-16) * S + k * 2^-24 * (|dst0| + S)`, where `S = sum_k |a_ik| |b_kj|`;
//! the tests check exactly this bound (and a much tighter one against an f64 product of the
//! bf16-rounded operands). Conversion matches `vcvtne2ps2bf16` bit for bit ([`to_bf16`]),
//! which flushes f32 subnormals to zero; `tdpbf16ps` likewise treats subnormal inputs as zero.
//!
//! # Determinism
//!
//! Every output element is computed by exactly one task, always in the same k order (k-blocks
//! of `KC` 32-wide steps; a partial sum leaves the tile only as an exact fp32 store and
//! reload), so results are bit-identical for any `threads` value, any rayon pool and any
//! scheduling, and identical between [`matmul_bf16`], `matmul_bf16_packed` (tests only) and
//! [`matmul_bf16_a16`] given the same bf16 values, and between operand layouts. (The task
//! split and the packing strategy change only where the bf16 values are read from, never the
//! order in which they are summed.)
//!
//! # Design
//!
//! All eight tiles are in use: a 32x32 block of C lives in `tmm0..tmm3` (2x2 tiles of 16x16
//! fp32); each 32-wide k step loads two A tiles (`tmm4`, `tmm5`: 16 rows x 32 bf16) and two B
//! tiles (`tmm6`, `tmm7`: 16 k-pairs x 16 columns) and issues four `tdpbf16ps`. One core
//! sustains about 2.4 TFLOP/s on that loop when the tiles come from L1 (measured).
//!
//! * B is packed once per call (or once ever, with [`PackedB`]) into 32-column panels whose
//!   tiles are contiguous 1 KiB blocks.
//! * The output is split into tasks (row ranges x panel ranges, picked to move the fewest
//!   bytes); a task walks its rows in chunks of `MC` and k in blocks of `KC` steps.
//! * Row-major A is packed one 32-row block at a time, right before that block meets every
//!   panel, so its tiles come from L1. With many panels, or with transposed A, a whole chunk
//!   is packed first (into L2) and each B panel is reused from L1 across its row blocks.
//!   bf16 row-major A with `k % 32 == 0` that fits in L2 is not packed at all.
//! * Interior C blocks are loaded and stored by tile instructions directly in `dst`; edge
//!   blocks go through a staging block.
//! * The packing loops are flat `asm!`/intrinsic loops, so they stay fast at opt-level 1 with
//!   debug assertions too (nested helpers spilled every vector to the stack there).
//!
//! Products whose fp32 operands stream from DRAM are memory-bound (each element of A is read
//! once for `2n` flops); the multiply is compute-bound when A is cache-resident, e.g. one
//! 512-row im2col band at a time.
//!
//! Linux grants the tile state per process on request (`arch_prctl(ARCH_REQ_XCOMP_PERM)`);
//! without that request the first tile instruction raises SIGILL. [`available`] makes the
//! request once per process. Each thread loads the tile configuration (`ldtilecfg`) once, on
//! its first multiply.

#![deny(unsafe_op_in_unsafe_fn)]
// Elsewhere everything but the portable conversions is a stub that panics.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code, unused_variables))]

use std::sync::OnceLock;

use super::MatRef;

// ---------------------------------------------------------------------------------------------
// Availability
// ---------------------------------------------------------------------------------------------

/// Whether AMX bf16 can be used in this process: the CPU has AMX-TILE, AMX-BF16 and
/// AVX-512F/BW/BF16 (used for packing), and the kernel granted the tile state. The first call
/// (from any entry point) makes the permission request; later calls return the cached answer.
pub(crate) fn available() -> bool {
    support().is_ok()
}

/// Why [`available`] is false (`None` when it is true), e.g. "CPU lacks AMX-BF16",
/// "kernel refused tile state: errno 22" or "not x86_64".
pub(crate) fn unavailable_reason() -> Option<String> {
    support().as_ref().err().cloned()
}

fn support() -> &'static Result<(), String> {
    static SUPPORT: OnceLock<Result<(), String>> = OnceLock::new();
    SUPPORT.get_or_init(detect)
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Result<(), String> {
    Err("not x86_64".to_string())
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Result<(), String> {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    // `is_x86_feature_detected!("amx-bf16")` is still unstable (x86_amx_intrinsics), so read
    // CPUID leaf 7 directly: EDX bit 22 is AMX-BF16, bit 24 is AMX-TILE.
    // (CPUID is safe to execute on every x86_64 CPU; leaf 7 is read only when leaf 0 says the
    // CPU has it.)
    let max_leaf = __cpuid(0).eax;
    let edx7 = if max_leaf >= 7 {
        __cpuid_count(7, 0).edx
    } else {
        0
    };
    if max_leaf < 7 || edx7 & (1 << 24) == 0 {
        return Err("CPU lacks AMX-TILE".to_string());
    }
    if edx7 & (1 << 22) == 0 {
        return Err("CPU lacks AMX-BF16".to_string());
    }
    if !has_avx512_bf16() {
        return Err("CPU lacks AVX-512F/BW/BF16 (used for packing)".to_string());
    }
    const SYS_ARCH_PRCTL: u64 = 158;
    const ARCH_REQ_XCOMP_PERM: u64 = 0x1023;
    const XFEATURE_XTILEDATA: u64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) only changes which XSAVE
    // features this process may use; it reads and writes no user memory. `syscall` clobbers
    // rcx and r11, declared below, and returns its result in rax.
    unsafe {
        std::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL as i64 => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    if ret != 0 {
        return Err(format!("kernel refused tile state: errno {}", -ret));
    }
    Ok(())
}

/// Whether the CPU has the AVX-512 subsets the packing code is compiled for.
#[cfg(target_arch = "x86_64")]
fn has_avx512_bf16() -> bool {
    is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512bf16")
}

/// Panics with the reason when AMX is unavailable.
fn require_available() {
    if let Err(reason) = support() {
        panic!("amx matmul called but AMX is unavailable: {reason} (check amx::available())");
    }
}

// ---------------------------------------------------------------------------------------------
// bf16 conversion
// ---------------------------------------------------------------------------------------------

/// Rounds an f32 to bf16 exactly as the hardware's `vcvtne(2)ps2bf16` does: round to nearest,
/// ties to even; NaN stays NaN (made quiet, so a signalling NaN whose payload sits in the low
/// bits does not turn into infinity); values beyond the bf16 range become infinity; and f32
/// subnormals (|x| < 2^-126) become zero of the same sign, as AMX would treat them as zero
/// anyway. Matching the instruction bit for bit keeps every path of this module identical.
pub(crate) fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        ((bits >> 16) | 0x0040) as u16
    } else if bits & 0x7F80_0000 == 0 {
        ((bits >> 16) & 0x8000) as u16
    } else {
        // No overflow: the largest non-NaN pattern is 0xFF80_0000.
        ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16) as u16
    }
}

/// Widens a bf16 to f32 (exact).
#[cfg(test)]
pub(crate) fn from_bf16(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

/// Converts a slice to bf16 with [`to_bf16`] (bit-identical results), 32 values per
/// `vcvtne2ps2bf16` where the CPU has AVX-512 BF16.
pub(crate) fn convert_to_bf16(src: &[f32], dst: &mut [u16]) {
    assert_eq!(
        src.len(),
        dst.len(),
        "convert_to_bf16: source and destination lengths differ"
    );
    #[cfg(target_arch = "x86_64")]
    if has_avx512_bf16() {
        // SAFETY: the CPU has the features `convert_avx512` is compiled for, and the lengths
        // are equal.
        unsafe { x86::convert_avx512(src, dst) };
        return;
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = to_bf16(s);
    }
}

// ---------------------------------------------------------------------------------------------
// Public GEMM entry points
// ---------------------------------------------------------------------------------------------

/// Rows of A packed per block (the A block, `MC x KC*32` bf16 = 256 KiB, stays in L2).
const MC: usize = 256;
/// 32-wide k steps per k-block (a 32-column B panel of one k-block is 32 KiB and stays in L1).
const KC: usize = 16;
/// Below this many flops a multiply runs on the calling thread whatever `threads` says: a
/// rayon fork-join costs tens of microseconds when the pool is asleep. (Tests split every
/// multiply, to exercise the parallel paths on small shapes.)
const MIN_SPLIT_FLOPS: f64 = if cfg!(test) { 0.0 } else { 64e6 };
/// Largest bf16 A (bytes) that is read in place (unpacked) when row-major with `k % 32 == 0`.
const IN_PLACE_MAX_BYTES: usize = 1 << 20;
/// Largest slice of a B k-block (bytes) for which a task packs A one 32-row block at a time.
const FUSE_B_BYTES: usize = 512 << 10;

/// B packed once into AMX tile layout (bf16), for weights reused across many multiplies.
///
/// Layout: 32-column panels; within a panel, for each 32-wide k step, one or two (the last
/// panel may have one) 1 KiB tiles of 16 k-pairs x 16 columns, where tile row `r` holds
/// `(b[2r][j], b[2r+1][j])` for each column `j`. Zero padding fills k to a multiple of 32 and
/// n to a multiple of 16.
pub(crate) struct PackedB {
    k: usize,
    n: usize,
    data: Vec<Line>,
}

impl PackedB {
    /// Packs `b[k x n]` on the calling thread. Panics if `b` is out of bounds or AMX is
    /// unavailable.
    pub(crate) fn pack(k: usize, n: usize, b: MatRef<'_, f32>) -> Self {
        Self::pack_parallel(k, n, b, 1)
    }

    /// Like [`PackedB::pack`], splitting the panels across the current rayon pool when
    /// `threads > 1`.
    pub(crate) fn pack_parallel(k: usize, n: usize, b: MatRef<'_, f32>, threads: usize) -> Self {
        b.check(k, n, "b");
        let mut packed = PackedB {
            k,
            n,
            data: Vec::new(),
        };
        if k > 0 && n > 0 {
            require_available();
            #[cfg(target_arch = "x86_64")]
            x86::pack_b(&mut packed, b, threads);
        }
        packed
    }
}

/// `dst[m x n] (row-major) = (accumulate ? dst : 0) + a[m x k] * b[k x n]` in bf16 on AMX
/// with fp32 accumulation; see the module documentation for precision and determinism.
///
/// `a` and `b` may have any strides; row-major and transposed (`row_stride == 1`) operands
/// take vectorised packing paths, others a scalar one. `threads <= 1` runs on the calling
/// thread; more splits the output blocks across the current rayon pool (results do not depend
/// on it). Panics if an operand is out of bounds or AMX is unavailable ([`available`]).
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, destination, two operands
pub(crate) fn matmul_bf16(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    threads: usize,
) {
    b.check(k, n, "b");
    if !prologue(m, n, k, dst, accumulate, &a) {
        return;
    }
    require_available();
    #[cfg(target_arch = "x86_64")]
    x86::matmul_unpacked(m, n, k, dst, accumulate, a, b, threads);
}

/// [`matmul_bf16`] with B already packed ([`PackedB`]); `b.k()` and `b.n()` must equal `k`
/// and `n`.
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, destination, two operands
#[cfg(test)]
pub(crate) fn matmul_bf16_packed(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: MatRef<'_, f32>,
    b: &PackedB,
    threads: usize,
) {
    check_packed(k, n, b);
    if !prologue(m, n, k, dst, accumulate, &a) {
        return;
    }
    require_available();
    #[cfg(target_arch = "x86_64")]
    x86::matmul_packed(m, n, k, dst, accumulate, a, b, threads);
}

/// `matmul_bf16_packed` (tests only) with A already in bf16 (`u16` bit patterns, e.g. from
/// [`convert_to_bf16`]), any strides. Bit-identical to the f32 version on the same values.
#[allow(clippy::too_many_arguments)] // the BLAS shape: sizes, destination, two operands
pub(crate) fn matmul_bf16_a16(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: MatRef<'_, u16>,
    b: &PackedB,
    threads: usize,
) {
    check_packed(k, n, b);
    if !prologue(m, n, k, dst, accumulate, &a) {
        return;
    }
    require_available();
    #[cfg(target_arch = "x86_64")]
    x86::matmul_packed(m, n, k, dst, accumulate, a, b, threads);
}

fn check_packed(k: usize, n: usize, b: &PackedB) {
    assert!(
        b.k == k && b.n == n,
        "amx matmul: packed b is {} x {}, expected {k} x {n}",
        b.k,
        b.n
    );
}

/// Checks `dst` and `a`, handles the empty cases, and returns whether there is work left.
fn prologue<T>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &MatRef<'_, T>,
) -> bool {
    let len = m.checked_mul(n);
    assert!(
        matches!(len, Some(l) if l <= dst.len()),
        "amx matmul: destination of {} elements is smaller than {m} x {n}",
        dst.len()
    );
    a.check(m, k, "a");
    if m == 0 || n == 0 {
        return false;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return false;
    }
    true
}

/// One 64-byte tile row (32 bf16), aligned so no tile row straddles two cache lines.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u16; 32]);

const ZERO_LINE: Line = Line([0; 32]);
/// Lines per tile (16 rows of 64 bytes).
const TL: usize = 16;

// ---------------------------------------------------------------------------------------------
// The x86_64 implementation (`x86/`) and the tests
// ---------------------------------------------------------------------------------------------

#[cfg(target_arch = "x86_64")]
mod x86;

#[cfg(test)]
mod tests;
