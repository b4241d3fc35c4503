//! The tile micro-kernels: a block of C in `tmm0..tmm3`, accumulated over k steps.

use super::*;

// --- micro-kernels ----------------------------------------------------------------------

/// Where a kernel reads its A tiles: tile row `r` of the first tile of k step `s` is at
/// `a0 + s * step + r * stride` bytes, the second (rows 16-31) likewise from `a1`.
/// Packed A has `stride` 64 and tiles back to back; bf16 row-major A with `k % 32 == 0` is
/// read in place (`stride` = its row stride in bytes, `step` 64).
#[derive(Clone, Copy)]
pub(super) struct AStream {
    pub(super) a0: *const u16,
    pub(super) a1: *const u16,
    pub(super) stride: usize,
    pub(super) step: usize,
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
pub(super) unsafe fn run_kernel(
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
