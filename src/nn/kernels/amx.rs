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
// x86_64 implementation
// ---------------------------------------------------------------------------------------------

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{
        Line, MatRef, PackedB, FUSE_B_BYTES, IN_PLACE_MAX_BYTES, KC, MC, MIN_SPLIT_FLOPS, TL,
        ZERO_LINE,
    };
    use rayon::prelude::*;
    use std::arch::asm;
    use std::arch::x86_64::*;
    use std::cell::{Cell, RefCell};
    use std::ops::Range;

    /// Packing buffers are kept per thread and reused (up to this many lines, 64 MiB), so
    /// repeated calls neither page-fault fresh allocations nor re-zero them.
    const KEEP_LINES: usize = 1 << 20;

    thread_local! {
        /// Whether this thread has loaded [`TILE_CONFIG`].
        static CONFIGURED: Cell<bool> = const { Cell::new(false) };
        /// Reusable A block buffer of this thread.
        static A_BUF: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
        /// Reusable packed-B buffer of this thread (for [`matmul_unpacked`]).
        static B_BUF: RefCell<Vec<Line>> = const { RefCell::new(Vec::new()) };
    }

    /// Takes a thread's buffer, leaving an empty one (so a nested call on the same thread,
    /// e.g. a rayon worker stealing another multiply while it waits, allocates its own), and
    /// grows it to at least `lines`.
    fn take_buf(
        key: &'static std::thread::LocalKey<RefCell<Vec<Line>>>,
        lines: usize,
    ) -> Vec<Line> {
        let mut v = key.with(|b| std::mem::take(&mut *b.borrow_mut()));
        if v.len() < lines {
            v.resize(lines, ZERO_LINE);
        }
        v
    }

    fn give_buf(key: &'static std::thread::LocalKey<RefCell<Vec<Line>>>, v: Vec<Line>) {
        if v.len() <= KEEP_LINES {
            key.with(|b| *b.borrow_mut() = v);
        }
    }

    /// The 64-byte tile configuration: palette 1, all eight tiles 16 rows x 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    static TILE_CONFIG: TileConfig = {
        let mut b = [0u8; 64];
        b[0] = 1;
        let mut i = 0;
        while i < 8 {
            b[16 + 2 * i] = 64; // colsb, u16 little-endian
            b[48 + i] = 16; // rows
            i += 1;
        }
        TileConfig(b)
    };

    /// Loads the tile configuration on this thread if it has not done so yet. `ldtilecfg`
    /// also zeroes the tiles, so it is not repeated per call. The flag assumes no other code
    /// on the thread reconfigures or releases the tiles (another AMX library would have to
    /// reset it); the state is never released, so a thread that multiplied keeps its 8 KiB of
    /// tile state in every context switch.
    ///
    /// # Safety
    /// The process must have been granted the tile state (`super::available()`).
    unsafe fn configure_thread() {
        CONFIGURED.with(|c| {
            if !c.get() {
                // SAFETY: the caller guarantees the permission; TILE_CONFIG is a valid
                // 64-byte palette-1 configuration in readable memory.
                unsafe {
                    asm!("ldtilecfg [{}]", in(reg) &TILE_CONFIG, options(nostack, readonly));
                }
                c.set(true);
            }
        });
    }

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
    pub(super) trait Elem: Copy + Send + Sync {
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
            super::to_bf16(self)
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
    pub(super) unsafe fn convert_avx512(src: &[f32], dst: &mut [u16]) {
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
            *d = super::to_bf16(s);
        }
    }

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
    struct Src<'a, T> {
        data: &'a [T],
        rows: usize,
        cols: usize,
        rs: usize,
        cs: usize,
    }

    type Block = [__m512i; 16];

    /// Mask of the first `count` (saturating at 16) of 16 lanes.
    fn mask16(count: usize) -> u16 {
        if count >= 16 {
            0xFFFF
        } else {
            (1u16 << count) - 1
        }
    }

    /// Transposes a 16x16 matrix of 32-bit elements held in 16 registers.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn transpose16(r: &Block) -> Block {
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
    pub(super) fn pack_b(out: &mut PackedB, b: MatRef<'_, f32>, threads: usize) {
        let lines = out.k.div_ceil(32) * out.n.div_ceil(16) * TL;
        let mut data = std::mem::take(&mut out.data);
        data.clear();
        data.resize(lines, ZERO_LINE);
        pack_b_into(&mut data, out.k, out.n, b, threads);
        out.data = data;
    }

    /// Packs B (`k x n`) into `data` (PackedB's layout), panel groups split over `threads`
    /// rayon tasks.
    fn pack_b_into(data: &mut [Line], k: usize, n: usize, b: MatRef<'_, f32>, threads: usize) {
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
    fn pack_a<T: Elem>(src: Src<'_, T>, r0: usize, kbs: Range<usize>, buf: &mut [Line]) {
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
                        _mm_prefetch::<_MM_HINT_T0>(
                            ahead.wrapping_add(src.cs + 16 * tile) as *const i8
                        );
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

    // --- micro-kernels ----------------------------------------------------------------------

    /// Where a kernel reads its A tiles: tile row `r` of the first tile of k step `s` is at
    /// `a0 + s * step + r * stride` bytes, the second (rows 16-31) likewise from `a1`.
    /// Packed A has `stride` 64 and tiles back to back; bf16 row-major A with `k % 32 == 0` is
    /// read in place (`stride` = its row stride in bytes, `step` 64).
    #[derive(Clone, Copy)]
    struct AStream {
        a0: *const u16,
        a1: *const u16,
        stride: usize,
        step: usize,
    }

    /// Defines two functions for an `MT*16 x NT*16` block of C held in tiles `tmm0`
    /// (rows 0-15, cols 0-15), `tmm1` (cols 16-31), `tmm2`, `tmm3` (rows 16-31):
    ///
    /// * `unsafe fn $name(a, b, kbs, c, c_stride, load_c)` loads C from `c` (row stride
    ///   `c_stride` bytes) or zeroes it, then accumulates `kbs` 32-wide k steps from the A
    ///   stream `a` (`tmm4`, `tmm5`) and the packed B stream `b` (`tmm6`, `tmm7`), leaving the
    ///   result in the tiles;
    /// * `unsafe fn $store(c, c_stride)` stores the tiles to `c`.
    ///
    /// # Safety
    /// This thread's tiles are configured (`configure_thread`); `kbs >= 1`; `a` describes
    /// `kbs` readable k steps of `MT` tiles and `b` points to `kbs * NT` readable 1 KiB
    /// tiles; `c` points to `MT*16` rows of `NT*16` f32, `c_stride` bytes apart, readable
    /// (when `load_c`) and writable, and not accessed by anyone else meanwhile; `$store`
    /// follows `$name` on the same thread with no other tile code in between. Compiled Rust
    /// code never touches tile registers (there is no AMX register class and std does not use
    /// AMX), so the tiles keep their contents between the two `asm!` statements.
    macro_rules! tile_kernel {
        ($name:ident, $store:ident, $bstep:literal,
         load: [$($load:literal),*], zero: [$($zero:literal),*],
         body: [$($body:literal),*], store: [$($st:literal),*]) => {
            #[inline]
            unsafe fn $name(
                a: AStream,
                b: *const u16,
                kbs: usize,
                c: *const f32,
                c_stride: usize,
                load_c: bool,
            ) {
                let c10 = c.wrapping_byte_add(16 * c_stride);
                // SAFETY: the caller guarantees the contract above; the asm reads only that
                // memory and writes only tiles.
                unsafe {
                    asm!(
                        "test {load}, {load}",
                        "jz 2f",
                        $($load,)*
                        "jmp 3f",
                        "2:",
                        $($zero,)*
                        "3:",
                        $($body,)*
                        "add {a0}, {astep}",
                        "add {a1}, {astep}",
                        "add {b}, {bstep}",
                        "dec {n}",
                        "jnz 3b",
                        "# operands: {c} {c10} {cs} {a1} {sa} {s64}",
                        a0 = inout(reg) a.a0 => _,
                        a1 = inout(reg) a.a1 => _,
                        sa = in(reg) a.stride,
                        astep = in(reg) a.step,
                        b = inout(reg) b => _,
                        n = inout(reg) kbs => _,
                        c = in(reg) c,
                        c10 = in(reg) c10,
                        cs = in(reg) c_stride,
                        s64 = in(reg) 64usize,
                        load = in(reg) usize::from(load_c),
                        bstep = const $bstep,
                        options(nostack, readonly),
                    );
                }
            }

            #[inline]
            unsafe fn $store(c: *mut f32, c_stride: usize) {
                let c10 = c.wrapping_byte_add(16 * c_stride);
                // SAFETY: as above; the asm writes only the C block.
                unsafe {
                    asm!(
                        $($st,)*
                        "# operands: {c} {c10} {cs}",
                        c = in(reg) c,
                        c10 = in(reg) c10,
                        cs = in(reg) c_stride,
                        options(nostack),
                    );
                }
            }
        };
    }

    // The body interleaves loads and multiplies so each tile load can start as soon as the
    // multiplies reading the tile's previous contents have been issued.
    tile_kernel!(kernel_2x2, store_2x2, 2048,
        load: ["tileloadd tmm0, [{c} + {cs}]", "tileloadd tmm1, [{c} + {cs} + 64]",
               "tileloadd tmm2, [{c10} + {cs}]", "tileloadd tmm3, [{c10} + {cs} + 64]"],
        zero: ["tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3"],
        body: ["tileloadd tmm4, [{a0} + {sa}]", "tileloadd tmm6, [{b} + {s64}]",
               "tdpbf16ps tmm0, tmm4, tmm6",
               "tileloadd tmm7, [{b} + {s64} + 1024]",
               "tdpbf16ps tmm1, tmm4, tmm7",
               "tileloadd tmm5, [{a1} + {sa}]",
               "tdpbf16ps tmm2, tmm5, tmm6", "tdpbf16ps tmm3, tmm5, tmm7"],
        store: ["tilestored [{c} + {cs}], tmm0", "tilestored [{c} + {cs} + 64], tmm1",
                "tilestored [{c10} + {cs}], tmm2", "tilestored [{c10} + {cs} + 64], tmm3"]);

    tile_kernel!(kernel_2x1, store_2x1, 1024,
        load: ["tileloadd tmm0, [{c} + {cs}]", "tileloadd tmm2, [{c10} + {cs}]"],
        zero: ["tilezero tmm0", "tilezero tmm2"],
        body: ["tileloadd tmm4, [{a0} + {sa}]", "tileloadd tmm6, [{b} + {s64}]",
               "tdpbf16ps tmm0, tmm4, tmm6",
               "tileloadd tmm5, [{a1} + {sa}]",
               "tdpbf16ps tmm2, tmm5, tmm6"],
        store: ["tilestored [{c} + {cs}], tmm0", "tilestored [{c10} + {cs}], tmm2"]);

    tile_kernel!(kernel_1x2, store_1x2, 2048,
        load: ["tileloadd tmm0, [{c} + {cs}]", "tileloadd tmm1, [{c} + {cs} + 64]"],
        zero: ["tilezero tmm0", "tilezero tmm1"],
        body: ["tileloadd tmm4, [{a0} + {sa}]", "tileloadd tmm6, [{b} + {s64}]",
               "tdpbf16ps tmm0, tmm4, tmm6",
               "tileloadd tmm7, [{b} + {s64} + 1024]",
               "tdpbf16ps tmm1, tmm4, tmm7"],
        store: ["tilestored [{c} + {cs}], tmm0", "tilestored [{c} + {cs} + 64], tmm1"]);

    tile_kernel!(kernel_1x1, store_1x1, 1024,
        load: ["tileloadd tmm0, [{c} + {cs}]"],
        zero: ["tilezero tmm0"],
        body: ["tileloadd tmm4, [{a0} + {sa}]", "tileloadd tmm6, [{b} + {s64}]",
               "tdpbf16ps tmm0, tmm4, tmm6"],
        store: ["tilestored [{c} + {cs}], tmm0"]);

    /// Runs the kernel for an `mt x nt`-tile block and stores it.
    ///
    /// # Safety
    /// As for the kernels.
    #[inline]
    unsafe fn run_kernel(
        (mt, nt): (usize, usize),
        a: AStream,
        b: *const u16,
        kbs: usize,
        c: *mut f32,
        c_stride: usize,
        load_c: bool,
    ) {
        // SAFETY: forwarded; each store directly follows its kernel.
        unsafe {
            match (mt, nt) {
                (2, 2) => {
                    kernel_2x2(a, b, kbs, c, c_stride, load_c);
                    store_2x2(c, c_stride);
                }
                (2, _) => {
                    kernel_2x1(a, b, kbs, c, c_stride, load_c);
                    store_2x1(c, c_stride);
                }
                (_, 2) => {
                    kernel_1x2(a, b, kbs, c, c_stride, load_c);
                    store_1x2(c, c_stride);
                }
                _ => {
                    kernel_1x1(a, b, kbs, c, c_stride, load_c);
                    store_1x1(c, c_stride);
                }
            }
        }
    }

    // --- driver -----------------------------------------------------------------------------

    /// The destination, shared by tasks that write disjoint rectangles of it.
    #[derive(Clone, Copy)]
    struct Dst(*mut f32);
    // SAFETY: tasks only write disjoint rectangles (distinct row ranges or distinct column
    // panels), and the borrow of `dst` outlives all of them.
    unsafe impl Send for Dst {}
    // SAFETY: as above.
    unsafe impl Sync for Dst {}

    /// A staging block for C blocks that stick out of `dst`.
    #[repr(C, align(64))]
    struct Stage([[f32; 32]; 32]);

    /// Everything a task needs, shared read-only by all tasks.
    struct Job<'a, T> {
        m: usize,
        n: usize,
        k: usize,
        a: MatRef<'a, T>,
        b: &'a PackedB,
        dst: Dst,
        accumulate: bool,
    }

    #[allow(clippy::too_many_arguments)] // the BLAS shape
    pub(super) fn matmul_unpacked(
        m: usize,
        n: usize,
        k: usize,
        dst: &mut [f32],
        accumulate: bool,
        a: MatRef<'_, f32>,
        b: MatRef<'_, f32>,
        threads: usize,
    ) {
        let lines = k.div_ceil(32) * n.div_ceil(16) * TL;
        let mut buf = take_buf(&B_BUF, lines);
        pack_b_into(&mut buf[..lines], k, n, b, threads);
        let mut packed = PackedB { k, n, data: buf };
        // `data` may be longer than `lines` (a reused buffer); panels are addressed from the
        // start, so the tail is simply unused.
        matmul_packed(m, n, k, dst, accumulate, a, &packed, threads);
        give_buf(&B_BUF, std::mem::take(&mut packed.data));
    }

    #[allow(clippy::too_many_arguments)] // the BLAS shape
    pub(super) fn matmul_packed<T: Elem>(
        m: usize,
        n: usize,
        k: usize,
        dst: &mut [f32],
        accumulate: bool,
        a: MatRef<'_, T>,
        b: &PackedB,
        threads: usize,
    ) {
        debug_assert!(m > 0 && n > 0 && k > 0 && dst.len() >= m * n);
        debug_assert!(b.data.len() >= k.div_ceil(32) * n.div_ceil(16) * TL);
        let job = Job {
            m,
            n,
            k,
            a,
            b,
            dst: Dst(dst.as_mut_ptr()),
            accumulate,
        };
        let tasks = partition(m, n, k, std::mem::size_of::<T>(), threads);
        let run = |t: &(Range<usize>, Range<usize>)| {
            // SAFETY: the callers checked `super::available()` (tile permission,
            // AVX-512F/BW/BF16) and the bounds of all operands for these sizes; tasks cover
            // disjoint output rectangles.
            unsafe { run_task(&job, t.0.clone(), t.1.clone()) }
        };
        if tasks.len() == 1 {
            run(&tasks[0]);
        } else {
            tasks.par_iter().for_each(run);
        }
    }

    /// Splits the output into tasks: `p` row ranges (multiples of 32 rows) times `q` ranges of
    /// 32-column panels. Splitting rows re-reads packed B once per extra range; splitting
    /// columns re-packs A once per extra range; the split that moves fewer bytes wins.
    /// Any split gives the same results (see the module documentation).
    fn partition(
        m: usize,
        n: usize,
        k: usize,
        a_elem: usize,
        threads: usize,
    ) -> Vec<(Range<usize>, Range<usize>)> {
        let row_blocks = m.div_ceil(32);
        let panels = n.div_ceil(32);
        let flops = 2.0 * m as f64 * n as f64 * k as f64;
        let threads = if flops < MIN_SPLIT_FLOPS {
            1
        } else {
            threads.max(1)
        };
        let b_bytes = (k.div_ceil(32) * 32 * n.div_ceil(16) * 16 * 2) as f64;
        let a_bytes = (m * k * a_elem) as f64 * 1.5; // read + convert + write
        let mut best = (1, 1, f64::INFINITY);
        for q in 1..=threads.min(panels) {
            let p = threads.div_ceil(q).min(row_blocks);
            let cost = (p - 1) as f64 * b_bytes + (q - 1) as f64 * a_bytes;
            if cost < best.2 {
                best = (p, q, cost);
            }
        }
        let (mut p, q, _) = best;
        if q == 1 && threads > 1 {
            // Row ranges of at least MC rows cost nothing extra (B is re-read per MC block
            // anyway), so use more of them to balance the load.
            p = p.max((4 * threads).min(m / MC));
        }
        let split = |units: usize, parts: usize| -> Vec<Range<usize>> {
            (0..parts)
                .map(|i| units * i / parts..units * (i + 1) / parts)
                .filter(|r| !r.is_empty())
                .collect()
        };
        let rows = split(row_blocks, p);
        let cols = split(panels, q);
        let mut tasks = Vec::with_capacity(rows.len() * cols.len());
        for r in &rows {
            for c in &cols {
                tasks.push((32 * r.start..(32 * r.end).min(m), c.clone()));
            }
        }
        tasks
    }

    /// Computes rows `rows` x panels `panels` of the output.
    ///
    /// Rows go in chunks of `MC` (so their C blocks stay in L2 across k-blocks), k in blocks
    /// of `KC` steps. When A is row-major and the task's slice of one B k-block fits in L2
    /// (`FUSE_B_BYTES`), each 32-row block of A is packed right before it is multiplied with
    /// every panel, so it is still in L1; otherwise the whole chunk of A is packed first (into
    /// L2) and each B panel is reused from L1 across the chunk's row blocks. bf16 row-major A
    /// with `k % 32 == 0` that fits in L2 is not packed at all but read in place.
    ///
    /// # Safety
    /// AMX is available (tile permission, AVX-512F/BW/BF16); the job's operands were
    /// bounds-checked for its sizes; no other task writes this rectangle.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn run_task<T: Elem>(job: &Job<'_, T>, rows: Range<usize>, panels: Range<usize>) {
        // SAFETY: the caller guarantees the tile permission.
        unsafe { configure_thread() };
        let kbt = job.k.div_ceil(32);
        let kc_max = kbt.min(KC);
        let row_major = job.a.col_stride == 1;
        // Pack one 32-row group right before its multiplies when B's k-block slice fits in
        // L2. Transposed A is read along its k-rows, so it packs whole chunks instead: each
        // k-row is then one contiguous run of the chunk's columns, not 128 bytes at a time.
        let fused = row_major && panels.len() * kc_max * 2048 <= FUSE_B_BYTES;
        // In place only when all of A can sit in L2: tile loads straight from DRAM are
        // latency-bound (measured 2x slower than packing, whose row-by-row reads stream).
        let in_place = T::IS_BF16
            && row_major
            && job.k.is_multiple_of(32)
            && job.m * job.k * 2 <= IN_PLACE_MAX_BYTES;
        let pack_rows = if fused {
            32
        } else {
            (rows.end - rows.start).min(MC)
        };
        let group_lines = pack_rows.div_ceil(32) * 2 * kc_max * TL;
        let mut abuf = take_buf(&A_BUF, group_lines);
        let mut stage = Box::new(Stage([[0.0; 32]; 32]));
        let src = |end: usize| Src {
            data: job.a.data,
            rows: end,
            cols: job.k,
            rs: job.a.row_stride,
            cs: job.a.col_stride,
        };
        let mut mc0 = rows.start;
        while mc0 < rows.end {
            let mc1 = (mc0 + MC).min(rows.end);
            let mut kc0 = 0;
            while kc0 < kbt {
                let kc1 = (kc0 + KC).min(kbt);
                let nkb = kc1 - kc0;
                let load_c = job.accumulate || kc0 > 0;
                // Multiplies rows p0..p1 (A packed in `packed`, or in place) with panel p.
                let mut panel = |p: usize, p0: usize, p1: usize, packed: Option<&[Line]>| {
                    let j0 = 32 * p;
                    let nt = (job.n - j0).div_ceil(16).min(2);
                    // Panel p starts after p full (two-tile) panels; k step kc0 after kc0 steps
                    // of this panel's nt tiles.
                    let b_off = (p * kbt * 2 + kc0 * nt) * TL;
                    let bptr = job.b.data[b_off..].as_ptr() as *const u16;
                    let mut r = p0;
                    let mut a_off = 0;
                    while r < p1 {
                        let mt = (p1 - r).div_ceil(16).min(2);
                        let a = match packed {
                            Some(buf) => {
                                let a0 = buf[a_off..].as_ptr() as *const u16;
                                AStream {
                                    a0,
                                    a1: a0.wrapping_add(TL * 32),
                                    stride: 64,
                                    step: mt * 1024,
                                }
                            }
                            None => {
                                // In bounds: row r < m, column 32 * kc0 < k.
                                let a0 = job.a.data[r * job.a.row_stride + 32 * kc0..].as_ptr();
                                AStream {
                                    a0: a0 as *const u16,
                                    a1: a0.wrapping_add(16 * job.a.row_stride) as *const u16,
                                    stride: 2 * job.a.row_stride,
                                    step: 64,
                                }
                            }
                        };
                        // SAFETY: A: packed, the buffer holds this block's nkb * mt tiles at
                        // a_off (pack_a's layout); in place, rows r..r + 16 * mt <= p1 <= m
                        // and columns 32 * kc0..32 * kc1 <= k are in bounds (k % 32 == 0, cs
                        // == 1, bf16). Packed B holds nkb * nt tiles from b_off. The block
                        // lies in this task's rectangle (rows < p1 <= rows.end, panel p's
                        // columns); the tiles were configured above; AVX-512F is available.
                        unsafe {
                            c_block(job, &mut stage, a, bptr, nkb, (r, p1, mt), (j0, nt), load_c)
                        };
                        a_off += nkb * mt * TL;
                        r += 32;
                    }
                };
                let mut p0 = mc0;
                while p0 < mc1 {
                    let p1 = (p0 + pack_rows).min(mc1);
                    // Read A in place when every tile of this group is full.
                    if in_place && (p1 - p0).is_multiple_of(16) {
                        for p in panels.clone() {
                            panel(p, p0, p1, None);
                        }
                    } else {
                        pack_a(src(p1), p0, kc0..kc1, &mut abuf[..group_lines]);
                        for p in panels.clone() {
                            panel(p, p0, p1, Some(&abuf[..group_lines]));
                        }
                    }
                    p0 = p1;
                }
                kc0 = kc1;
            }
            mc0 = mc1;
        }
        give_buf(&A_BUF, abuf);
    }

    /// Runs one C block at `(r0, j0)` (rows cut at `row_end`, columns at `n`): in `dst`
    /// itself when the block lies inside (measured faster than staging it: the AVX-512 copy
    /// out does not overlap the tile multiplies), else through the staging block.
    ///
    /// # Safety
    /// As for the kernels, with the block's part inside `dst` belonging to the calling task;
    /// AVX-512F is available.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn c_block<T>(
        job: &Job<'_, T>,
        stage: &mut Stage,
        a: AStream,
        b: *const u16,
        nkb: usize,
        (r0, row_end, mt): (usize, usize, usize),
        (j0, nt): (usize, usize),
        load_c: bool,
    ) {
        let rows = (row_end - r0).min(16 * mt);
        let cols = (job.n - j0).min(16 * nt);
        // SAFETY: r0 < m and j0 < n, so this is inside dst (len >= m * n).
        let c = unsafe { job.dst.0.add(r0 * job.n + j0) };
        if rows == 16 * mt && cols == 16 * nt {
            // SAFETY: the whole block lies inside dst and belongs to this task.
            unsafe { run_kernel((mt, nt), a, b, nkb, c, job.n * 4, load_c) };
            return;
        }
        let masks = [mask16(cols), mask16(cols.saturating_sub(16))];
        if load_c {
            for (r, line) in stage.0[..rows].iter_mut().enumerate() {
                for (q, &mask) in masks[..nt].iter().enumerate() {
                    // SAFETY: the mask covers columns j0 + 16q.. below n of row r0 + r < m:
                    // inside dst and owned by this task; the stage line holds 32.
                    unsafe {
                        let v = _mm512_maskz_loadu_ps(mask, c.add(r * job.n + 16 * q));
                        _mm512_store_ps(line.as_mut_ptr().add(16 * q), v);
                    }
                }
            }
        }
        // SAFETY: forwarded; the stage is 32 x 32 f32 with a 128-byte row stride.
        unsafe {
            run_kernel(
                (mt, nt),
                a,
                b,
                nkb,
                stage.0.as_mut_ptr() as *mut f32,
                128,
                load_c,
            )
        };
        for (r, line) in stage.0[..rows].iter().enumerate() {
            for (q, &mask) in masks[..nt].iter().enumerate() {
                // SAFETY: as for the loads above.
                unsafe {
                    let v = _mm512_load_ps(line.as_ptr().add(16 * q));
                    _mm512_mask_storeu_ps(c.add(r * job.n + 16 * q), mask, v);
                }
            }
        }
    }

    /// Raw micro-kernel throughput: GFLOP/s of the 2x2 kernel called with `kbs` k steps per
    /// call, B (kbs * 2 KiB) fixed, A cycling through `a_blocks` different blocks (so a large
    /// value streams A from L2), C loaded (`load_c`) or zeroed, and stored each call.
    #[cfg(test)]
    pub(super) fn kernel_throughput(kbs: usize, a_blocks: usize, load_c: bool) -> f64 {
        let a = vec![ZERO_LINE; a_blocks * kbs * 2 * TL];
        let b = vec![ZERO_LINE; kbs * 2 * TL];
        let mut c = Stage([[0.0; 32]; 32]);
        let calls = (1 << 22) / kbs;
        // SAFETY: tests call this only when AMX is available; the buffers hold the tiles
        // each call reads, and c is a 32x32 block with a 128-byte stride.
        unsafe {
            configure_thread();
            let t = std::time::Instant::now();
            for i in 0..calls {
                let a0 = a[(i % a_blocks) * kbs * 2 * TL..].as_ptr() as *const u16;
                let stream = AStream {
                    a0,
                    a1: a0.wrapping_add(TL * 32),
                    stride: 64,
                    step: 2048,
                };
                let cp = c.0.as_mut_ptr() as *mut f32;
                run_kernel(
                    (2, 2),
                    stream,
                    b.as_ptr() as *const u16,
                    kbs,
                    cp,
                    128,
                    load_c,
                );
            }
            let secs = t.elapsed().as_secs_f64();
            (calls * kbs * 4) as f64 * 16384.0 / secs / 1e9
        }
    }

    #[cfg(test)]
    pub(super) fn transpose_check() -> bool {
        let mut m = [[0u32; 16]; 16];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (i * 16 + j) as u32;
            }
        }
        // SAFETY: only called when AVX-512F is present; the arrays are 64-byte rows.
        unsafe {
            let r: Block =
                std::array::from_fn(|i| _mm512_loadu_si512(m[i].as_ptr() as *const __m512i));
            let t = transpose16(&r);
            let mut out = [[0u32; 16]; 16];
            for (o, v) in out.iter_mut().zip(&t) {
                _mm512_storeu_si512(o.as_mut_ptr() as *mut __m512i, *v);
            }
            (0..16).all(|i| (0..16).all(|j| out[i][j] == m[j][i]))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    /// Returns false (after printing why) when AMX is unavailable, so tests can skip.
    fn amx_or_skip(test: &str) -> bool {
        match unavailable_reason() {
            None => true,
            Some(reason) => {
                eprintln!("skipping {test}: {reason}");
                false
            }
        }
    }

    /// Deterministic pseudo-random values in [-1, 1).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
        fn vec(&mut self, len: usize) -> Vec<f32> {
            (0..len).map(|_| self.next()).collect()
        }
    }

    #[test]
    fn bf16_round_to_nearest_even() {
        let cases: &[(u32, u16)] = &[
            (0x3F80_0000, 0x3F80), // 1.0
            (0x3F80_7FFF, 0x3F80), // just below the halfway point: down
            (0x3F80_8000, 0x3F80), // tie, even below: down
            (0x3F80_8001, 0x3F81), // just above halfway: up
            (0x3F81_8000, 0x3F82), // tie, odd below: up to even
            (0xBF81_8000, 0xBF82), // same, negative
            (0x0000_0000, 0x0000), // +0
            (0x8000_0000, 0x8000), // -0
            (0x7F80_0000, 0x7F80), // +inf
            (0xFF80_0000, 0xFF80), // -inf
            (0x7F7F_FFFF, 0x7F80), // f32::MAX rounds to inf
            (0x7F7F_7FFF, 0x7F7F), // largest value that stays finite
            (0x0080_0000, 0x0080), // smallest normal
            (0x0080_8000, 0x0080), // tie at the bottom of the normal range: even
            (0x0081_8000, 0x0082), // tie, odd: up
            (0x0000_0001, 0x0000), // subnormals flush to signed zero, like the hardware
            (0x0001_8000, 0x0000),
            (0x007F_FFFF, 0x0000),
            (0x807F_FFFF, 0x8000),
        ];
        for &(bits, want) in cases {
            let got = to_bf16(f32::from_bits(bits));
            assert_eq!(
                got, want,
                "to_bf16({bits:#010x}) = {got:#06x}, want {want:#06x}"
            );
        }
        for nan in [0x7FC0_0000u32, 0x7F80_0001, 0xFF80_0001, 0x7FFF_FFFF] {
            assert!(from_bf16(to_bf16(f32::from_bits(nan))).is_nan(), "{nan:#x}");
        }
        // Every bf16 value round-trips (NaNs stay NaN, subnormals flush).
        for h in 0..=u16::MAX {
            let x = from_bf16(h);
            if x.is_nan() {
                assert!(from_bf16(to_bf16(x)).is_nan());
            } else if h & 0x7F80 == 0 {
                assert_eq!(to_bf16(x), h & 0x8000);
            } else {
                assert_eq!(to_bf16(x), h);
            }
        }
    }

    #[test]
    fn bf16_slice_conversion_matches_scalar() {
        let mut rng = Rng(7);
        let mut src: Vec<f32> = Vec::new();
        for i in 0..4099u32 {
            // A mix of random bit patterns (NaNs, infs, subnormals included) and values.
            let bits = (i.wrapping_mul(2654435761)) ^ ((rng.next().to_bits()) >> 3);
            src.push(if i % 3 == 0 {
                rng.next() * 1e3
            } else {
                f32::from_bits(bits)
            });
        }
        src.extend([
            f32::NAN,
            f32::INFINITY,
            -f32::INFINITY,
            f32::MAX,
            1e-40,
            -1e-45,
        ]);
        for len in [0, 1, 31, 32, 33, 64, 100, src.len()] {
            let mut dst = vec![0u16; len];
            convert_to_bf16(&src[..len], &mut dst);
            for (i, (&s, &d)) in src.iter().zip(&dst).enumerate() {
                assert_eq!(d, to_bf16(s), "element {i} ({:#x})", s.to_bits());
            }
        }
    }

    #[test]
    fn transpose16_is_a_transpose() {
        if !amx_or_skip("transpose16_is_a_transpose") {
            return;
        }
        assert!(x86::transpose_check());
    }

    /// Prints the micro-kernel's throughput (run with `--ignored --nocapture`).
    #[test]
    #[ignore]
    fn kernel_throughput() {
        if !amx_or_skip("kernel_throughput") {
            return;
        }
        for kbs in [1, 2, 4, 9, 16, 18, 36, 64, 256] {
            let g = x86::kernel_throughput(kbs, 1, true);
            let z = x86::kernel_throughput(kbs, 1, false);
            let blocks = (512 << 10) / (kbs * 2048);
            let l2 = x86::kernel_throughput(kbs, blocks.max(1), true);
            eprintln!(
                "kbs {kbs:>3}: {g:>6.0} GFLOP/s (hot, C loaded), {z:>6.0} (hot, C zeroed), \
                 {l2:>6.0} (A streamed from 512 KiB)"
            );
        }
    }

    #[test]
    fn availability_is_reported() {
        match unavailable_reason() {
            None => assert!(available()),
            Some(r) => {
                assert!(!available());
                eprintln!("AMX unavailable: {r}");
            }
        }
    }

    /// The two operand layouts the product uses, plus two that force the other paths.
    #[derive(Clone, Copy, Debug)]
    enum Layout {
        RowMajor,
        Transposed,
        /// Row-major with a padded row stride.
        Padded,
        /// Neither stride is 1: the scalar packing path.
        Strided,
    }

    /// Stores a `rows x cols` matrix in the given layout: (data, row_stride, col_stride).
    fn store(vals: &[f32], rows: usize, cols: usize, layout: Layout) -> (Vec<f32>, usize, usize) {
        let (len, rs, cs) = match layout {
            Layout::RowMajor => (rows * cols, cols, 1),
            Layout::Transposed => (rows * cols, 1, rows),
            Layout::Padded => (rows * (cols + 3), cols + 3, 1),
            Layout::Strided => (rows * cols * 2, 2 * cols, 2),
        };
        let mut data = vec![f32::NAN; len.max(1)]; // NaN in the gaps catches stray reads
        for i in 0..rows {
            for j in 0..cols {
                data[i * rs + j * cs] = vals[i * cols + j];
            }
        }
        (data, rs, cs)
    }

    /// f64 reference sums per output element, computed once per shape.
    struct Reference {
        k: usize,
        /// sum a * b with the original f32 operands.
        exact: Vec<f64>,
        /// sum a * b with the operands rounded to bf16.
        rounded: Vec<f64>,
        /// sum |a| |b| (original and rounded).
        abs: Vec<f64>,
        abs_rounded: Vec<f64>,
    }

    impl Reference {
        fn new(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Self {
            let r = |x: f32| from_bf16(to_bf16(x)) as f64;
            let mut out = Reference {
                k,
                exact: vec![0.0; m * n],
                rounded: vec![0.0; m * n],
                abs: vec![0.0; m * n],
                abs_rounded: vec![0.0; m * n],
            };
            for i in 0..m {
                for kk in 0..k {
                    let (x, xr) = (a[i * k + kk] as f64, r(a[i * k + kk]));
                    for j in 0..n {
                        let (y, yr) = (b[kk * n + j] as f64, r(b[kk * n + j]));
                        out.exact[i * n + j] += x * y;
                        out.rounded[i * n + j] += xr * yr;
                        out.abs[i * n + j] += (x * y).abs();
                        out.abs_rounded[i * n + j] += (xr * yr).abs();
                    }
                }
            }
            out
        }

        /// Checks `got` (the product plus `c0`, if given) against both bounds and returns the
        /// worst `|err| / sum |a||b|` against the exact product:
        ///
        /// * exact: `|err| <= (2^-7 + 2^-16) S + gamma (|c0| + S)`, the bf16 rounding of both
        ///   operands plus fp32 accumulation (`gamma = (k + 2) 2^-24`);
        /// * against the product of the bf16-rounded operands: `|err| <= gamma (|c0| + S_r)`,
        ///   which pins down the packing (any misplaced element breaks it).
        fn check(&self, got: &[f32], c0: Option<&[f32]>, what: &str) -> f64 {
            let gamma = (self.k as f64 + 2.0) * 2f64.powi(-24);
            let mut worst = 0.0f64;
            for (e, &g) in got[..self.exact.len()].iter().enumerate() {
                let c = c0.map_or(0.0, |c| c[e] as f64);
                let (g, s, sr) = (g as f64, self.abs[e], self.abs_rounded[e]);
                let err = (g - (c + self.exact[e])).abs();
                let bound = (2f64.powi(-7) + 2f64.powi(-16)) * s + gamma * (c.abs() + s) + 1e-30;
                assert!(
                    err <= bound,
                    "{what}: element {e}: got {g}, err {err} > {bound}"
                );
                let err_r = (g - (c + self.rounded[e])).abs();
                let tight = gamma * (c.abs() + sr) + 1e-30;
                assert!(
                    err_r <= tight,
                    "{what}: element {e}: got {g}, err vs bf16 product {err_r} > {tight}"
                );
                if s > 0.0 {
                    worst = worst.max(err / s);
                }
            }
            worst
        }
    }

    /// Runs one shape through all variants and layouts and checks results and determinism.
    fn check_shape(m: usize, n: usize, k: usize, pool: &rayon::ThreadPool) -> f64 {
        let mut rng = Rng((m * 1_000_003 + n * 1009 + k) as u64);
        let a = rng.vec(m * k);
        let b = rng.vec(k * n);
        let c0 = rng.vec(m * n);
        let reference = Reference::new(m, n, k, &a, &b);
        let mut worst = 0.0f64;
        let layouts = [
            (Layout::RowMajor, Layout::RowMajor),
            (Layout::Transposed, Layout::RowMajor),
            (Layout::RowMajor, Layout::Transposed),
            (Layout::Transposed, Layout::Transposed),
            (Layout::Padded, Layout::Strided),
            (Layout::Strided, Layout::Padded),
        ];
        // The first layout's results, which every other layout must reproduce bit for bit.
        let mut first: [Option<Vec<f32>>; 2] = [None, None];
        for (la, lb) in layouts {
            let (ad, ars, acs) = store(&a, m, k, la);
            let (bd, brs, bcs) = store(&b, k, n, lb);
            let am = MatRef {
                data: &ad,
                row_stride: ars,
                col_stride: acs,
            };
            let bm = MatRef {
                data: &bd,
                row_stride: brs,
                col_stride: bcs,
            };
            for accumulate in [false, true] {
                let what = format!("{m}x{n}x{k} a {la:?} b {lb:?} accumulate {accumulate}");
                let init = if accumulate {
                    c0.clone()
                } else {
                    vec![f32::NAN; m * n] // must be overwritten, never read
                };
                let mut d1 = init.clone();
                matmul_bf16(m, n, k, &mut d1, accumulate, am, bm, 1);
                let c = accumulate.then_some(&c0[..]);
                worst = worst.max(reference.check(&d1, c, &what));
                match &first[usize::from(accumulate)] {
                    Some(f) => assert!(bit_equal(&d1, f), "{what}: differs from row-major"),
                    None => first[usize::from(accumulate)] = Some(d1.clone()),
                }
                // Thread count and pool size do not change a single bit.
                for threads in [2, 3] {
                    let mut d = init.clone();
                    pool.install(|| matmul_bf16(m, n, k, &mut d, accumulate, am, bm, threads));
                    assert!(bit_equal(&d, &d1), "{what}: threads {threads} differ");
                }
                // Pre-packed B and bf16 A give the same bits.
                let packed = PackedB::pack_parallel(k, n, bm, 2);
                let mut d = init.clone();
                pool.install(|| matmul_bf16_packed(m, n, k, &mut d, accumulate, am, &packed, 2));
                assert!(bit_equal(&d, &d1), "{what}: packed differs");
                let a16: Vec<u16> = ad.iter().map(|&x| to_bf16(x)).collect();
                let a16m = MatRef {
                    data: &a16,
                    row_stride: ars,
                    col_stride: acs,
                };
                for threads in [1, 3] {
                    let mut d = init.clone();
                    pool.install(|| {
                        matmul_bf16_a16(m, n, k, &mut d, accumulate, a16m, &packed, threads)
                    });
                    assert!(
                        bit_equal(&d, &d1),
                        "{what}: bf16 A, threads {threads} differs"
                    );
                }
            }
        }
        worst
    }

    fn bit_equal(x: &[f32], y: &[f32]) -> bool {
        x.len() == y.len() && x.iter().zip(y).all(|(a, b)| a.to_bits() == b.to_bits())
    }

    fn pool() -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .expect("rayon pool")
    }

    #[test]
    fn matmul_small_and_ragged_shapes() {
        if !amx_or_skip("matmul_small_and_ragged_shapes") {
            return;
        }
        let pool = pool();
        let shapes = [
            (1, 1, 1),
            (1, 5, 27),
            (3, 1, 7),
            (16, 16, 32),
            (17, 33, 1),
            (32, 32, 64),
            (31, 47, 27),
            (33, 15, 33),
            (48, 80, 96),
            (5, 100, 3),
        ];
        let mut worst = 0.0f64;
        for (m, n, k) in shapes {
            worst = worst.max(check_shape(m, n, k, &pool));
        }
        eprintln!(
            "worst |err| / sum|a||b| = {worst:.3e} (2^-8 = {:.3e})",
            2f64.powi(-8)
        );
    }

    #[test]
    fn matmul_product_like_shapes() {
        if !amx_or_skip("matmul_product_like_shapes") {
            return;
        }
        let pool = pool();
        // Scaled-down versions of the network's shapes, large enough to cross the MC (256
        // rows) and KC (512 k) block boundaries and to be split into several tasks.
        let shapes = [
            (300, 64, 288),  // conv2 forward (im2col band)
            (97, 128, 576),  // conv3 forward
            (288, 64, 1100), // conv weight gradient (long k)
            (64, 256, 700),  // dense1 forward
            (520, 256, 64),  // dense1 weight gradient
            (64, 520, 256),  // dense1 input gradient
            (40, 1100, 300), // many panels: A packed per MC chunk, not per 32-row block
            (270, 600, 520), // the same across an MC boundary
        ];
        let mut worst = 0.0f64;
        for (m, n, k) in shapes {
            worst = worst.max(check_shape(m, n, k, &pool));
        }
        eprintln!(
            "worst |err| / sum|a||b| = {worst:.3e} (2^-8 = {:.3e})",
            2f64.powi(-8)
        );
    }

    #[test]
    fn empty_and_k0() {
        let mut d = vec![5.0f32; 6];
        let a = [0.0f32; 0];
        let b = [0.0f32; 0];
        // k == 0 works without AMX: zero or keep.
        matmul_bf16(
            2,
            3,
            0,
            &mut d,
            true,
            MatRef::rows(&a, 0),
            MatRef::rows(&b, 3),
            1,
        );
        assert!(d.iter().all(|&x| x == 5.0));
        matmul_bf16(
            2,
            3,
            0,
            &mut d,
            false,
            MatRef::rows(&a, 0),
            MatRef::rows(&b, 3),
            1,
        );
        assert!(d.iter().all(|&x| x == 0.0));
        matmul_bf16(
            0,
            3,
            4,
            &mut d,
            false,
            MatRef::rows(&a, 4),
            MatRef::rows(&[0.0; 12], 3),
            1,
        );
    }

    #[test]
    #[should_panic(expected = "operand a")]
    fn out_of_bounds_a_panics() {
        let mut d = vec![0.0f32; 4];
        let a = vec![0.0f32; 5]; // 2 x 3 needs 6
        let b = vec![0.0f32; 6];
        matmul_bf16(
            2,
            2,
            3,
            &mut d,
            false,
            MatRef::rows(&a, 3),
            MatRef::rows(&b, 2),
            1,
        );
    }

    #[test]
    #[should_panic(expected = "destination")]
    fn small_destination_panics() {
        let mut d = vec![0.0f32; 3];
        let a = vec![0.0f32; 6];
        let b = vec![0.0f32; 6];
        matmul_bf16(
            2,
            2,
            3,
            &mut d,
            false,
            MatRef::rows(&a, 3),
            MatRef::rows(&b, 2),
            1,
        );
    }

    #[test]
    #[should_panic(expected = "packed b")]
    fn packed_shape_mismatch_panics() {
        let b = vec![0.0f32; 6];
        let packed = PackedB {
            k: 3,
            n: 2,
            data: Vec::new(),
        };
        let _ = &b;
        let mut d = vec![0.0f32; 4];
        let a = vec![0.0f32; 8];
        matmul_bf16_packed(2, 2, 4, &mut d, false, MatRef::rows(&a, 4), &packed, 1);
    }
}
