//! The x86_64 implementation: per-thread packing buffers and the tile configuration here;
//! element conversion (`elem.rs`), tile packing (`pack.rs`), the tile micro-kernels
//! (`kernel.rs`) and the driver that splits a multiply into tasks (`driver.rs`).

mod driver;
mod elem;
mod kernel;
mod pack;

#[cfg(test)]
pub(super) use driver::{kernel_throughput, transpose_check};
pub(super) use driver::{matmul_packed, matmul_unpacked};
pub(super) use elem::convert_avx512;
pub(super) use pack::pack_b;

use elem::*;
use kernel::*;
use pack::*;

use super::{
    Line, MatRef, PackedB, FUSE_B_BYTES, IN_PLACE_MAX_BYTES, KC, MC, MIN_SPLIT_FLOPS, TL, ZERO_LINE,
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
fn take_buf(key: &'static std::thread::LocalKey<RefCell<Vec<Line>>>, lines: usize) -> Vec<Line> {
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
