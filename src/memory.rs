//! The process's memory: its peak resident set, for stage manifests (the report's provenance),
//! the machine's physical memory, for validation's check of a train stage's frames, and the
//! allocator the binary installs ([`HugePageAlloc`]).
//!
//! Linux keeps the high-water mark of the resident set (`VmHWM` in `/proc/self/status`);
//! writing `5` to `/proc/self/clear_refs` resets it to the current size. The engine resets it
//! when a stage starts and the stage's manifest records it when the stage ends, so the figure is
//! the process's peak while that stage ran (shared with any stage running alongside it). On
//! other systems, or where `/proc` is not writable, there is no figure (`None`), never a guess.

/// Resets the peak to the current resident size; false where that is not possible.
pub(crate) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", b"5").is_ok()
}

/// The peak resident set size since the last reset (or the process start), bytes.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

/// This machine's physical memory (`MemTotal` in `/proc/meminfo`), bytes; `None` where it
/// cannot be read, never a guess.
pub(crate) fn physical_memory_bytes() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    kb_field(&meminfo, "MemTotal:")
}

/// `VmHWM:  123456 kB` -> bytes.
fn parse_vm_hwm(status: &str) -> Option<u64> {
    kb_field(status, "VmHWM:")
}

/// The value of the `/proc` line `<key>  <n> kB`, in bytes.
fn kb_field(text: &str, key: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(key))?;
    let mut parts = line[key.len()..].split_whitespace();
    let value: u64 = parts.next()?.parse().ok()?;
    match parts.next() {
        Some("kB") => value.checked_mul(1024),
        _ => None,
    }
}

/// The process's allocator: the system allocator, except that large blocks (4 MiB and more)
/// are backed by transparent huge pages and, when freed, kept for the next request of the same
/// rounded size instead of being returned to the kernel.
///
/// Why: a DQN training step allocates a few hundred MB of fresh tensors (activations, argmax
/// codes, gradients, im2col bands, packed operands) and frees them again, with the same sizes
/// every step. glibc serves such blocks with `mmap` and returns them with `munmap`, so every
/// step faulted every page in anew and the kernel zeroed it: measured with `perf` on a bf16
/// training step of the paper's network, 28% of the time was the 4 KiB page-fault path, and
/// with huge pages alone still 22% was the kernel zeroing them. Reusing the blocks removes
/// both.
///
/// Blocks are kept only while a training loop holds a [`ReuseLargeBlocks`], and the cache is
/// emptied when the last one ends; it holds at most [`CACHE_BYTES`] in [`CACHE_SLOTS`] blocks.
/// Elsewhere a kept block is rarely asked for again: a Parquet writer's row-group buffers
/// differ in size every time, and keeping them all took rendering 102,000 frames at 128 px to
/// 2.0 GB of peak resident memory (0.48 GB without the cache).
pub struct HugePageAlloc;

/// How many [`ReuseLargeBlocks`] are alive.
static REUSERS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Held by a loop that frees and asks again for the same large blocks (a training loop): while
/// one is alive, [`HugePageAlloc`] keeps freed large blocks for reuse. When the last one is
/// dropped, the kept blocks go back to the kernel.
pub(crate) struct ReuseLargeBlocks(());

impl ReuseLargeBlocks {
    pub(crate) fn start() -> Self {
        REUSERS.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        ReuseLargeBlocks(())
    }
}

impl Drop for ReuseLargeBlocks {
    fn drop(&mut self) {
        if REUSERS.fetch_sub(1, std::sync::atomic::Ordering::SeqCst) == 1 {
            HugePageAlloc::release_all();
        }
    }
}

/// Blocks at least this large are rounded up to whole huge pages, hinted and cached.
const LARGE: usize = 4 << 20;
const HUGE_PAGE: usize = 2 << 20;
/// At most this many freed blocks, and bytes, are kept for reuse.
pub(crate) const CACHE_SLOTS: usize = 64;
pub(crate) const CACHE_BYTES: usize = 2 << 30;

/// Freed large blocks by rounded size; `(0, null)` is an empty slot. A fixed array, because the
/// allocator cannot allocate its own bookkeeping.
struct Cache {
    blocks: [(usize, usize); CACHE_SLOTS],
    bytes: usize,
}

static CACHE: std::sync::Mutex<Cache> = std::sync::Mutex::new(Cache {
    blocks: [(0, 0); CACHE_SLOTS],
    bytes: 0,
});

/// The layout large blocks are really allocated with: whole huge pages, huge-page aligned.
fn large_layout(layout: std::alloc::Layout) -> Option<std::alloc::Layout> {
    if layout.size() < LARGE || layout.align() > HUGE_PAGE {
        return None;
    }
    let size = layout.size().checked_next_multiple_of(HUGE_PAGE)?;
    std::alloc::Layout::from_size_align(size, HUGE_PAGE).ok()
}

impl HugePageAlloc {
    /// A cached block of exactly `size` bytes, if one is free.
    fn take(size: usize) -> Option<*mut u8> {
        let mut c = CACHE.lock().ok()?;
        let slot = c.blocks.iter().position(|&(s, _)| s == size)?;
        let (_, p) = std::mem::take(&mut c.blocks[slot]);
        c.bytes -= size;
        Some(p as *mut u8)
    }

    /// Gives every kept block back to the kernel.
    fn release_all() {
        let blocks = match CACHE.lock() {
            Ok(mut c) => {
                c.bytes = 0;
                std::mem::replace(&mut c.blocks, [(0, 0); CACHE_SLOTS])
            }
            Err(_) => return,
        };
        for (size, p) in blocks {
            if size == 0 {
                continue;
            }
            if let Ok(layout) = std::alloc::Layout::from_size_align(size, HUGE_PAGE) {
                use std::alloc::GlobalAlloc;
                // SAFETY: each block was allocated by `System` with this layout (`large_layout`
                // of its request) and, taken out of the cache under the lock, is no one's.
                unsafe { std::alloc::System.dealloc(p as *mut u8, layout) };
            }
        }
    }

    /// Keeps a freed block for reuse; false when no training loop is running or the cache is
    /// full (the caller frees it).
    fn keep(p: *mut u8, size: usize) -> bool {
        if REUSERS.load(std::sync::atomic::Ordering::SeqCst) == 0 {
            return false;
        }
        let Ok(mut c) = CACHE.lock() else {
            return false;
        };
        if c.bytes + size > CACHE_BYTES {
            return false;
        }
        match c.blocks.iter().position(|&(s, _)| s == 0) {
            Some(slot) => {
                c.blocks[slot] = (size, p as usize);
                c.bytes += size;
                true
            }
            None => false,
        }
    }

    fn alloc_large(layout: std::alloc::Layout, zeroed: bool) -> *mut u8 {
        use std::alloc::GlobalAlloc;
        let Some(big) = large_layout(layout) else {
            // SAFETY: forwarded with the caller's guarantees (a non-zero size).
            return unsafe {
                if zeroed {
                    std::alloc::System.alloc_zeroed(layout)
                } else {
                    std::alloc::System.alloc(layout)
                }
            };
        };
        if let Some(p) = Self::take(big.size()) {
            if zeroed {
                // SAFETY: the block holds `big.size() >= layout.size()` bytes and is ours.
                unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
            }
            return p;
        }
        // SAFETY: `big` has a non-zero size; a fresh mapping is zeroed by the kernel anyway.
        let p = unsafe { std::alloc::System.alloc_zeroed(big) };
        advise_huge(p, big.size());
        p
    }
}

// SAFETY: small blocks are forwarded to `System` unchanged. A large block is allocated by
// `System` with `large_layout` (at least the requested size and alignment), handed out once,
// and on `dealloc` either kept in the cache (never handed out twice: `take` empties its slot
// under the lock) or freed with that same layout.
unsafe impl std::alloc::GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        Self::alloc_large(layout, false)
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        Self::alloc_large(layout, true)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        match large_layout(layout) {
            Some(big) if Self::keep(ptr, big.size()) => {}
            // SAFETY: allocated above with exactly this layout.
            Some(big) => unsafe { std::alloc::System.dealloc(ptr, big) },
            // SAFETY: forwarded with the caller's guarantees.
            None => unsafe { std::alloc::System.dealloc(ptr, layout) },
        }
    }
}

/// Asks the kernel to back the whole 2 MiB pages inside `[p, p + len)` with huge pages.
fn advise_huge(p: *mut u8, len: usize) {
    #[cfg(target_os = "linux")]
    if !p.is_null() {
        let start = (p as usize).next_multiple_of(HUGE_PAGE);
        let end = (p as usize + len) & !(HUGE_PAGE - 1);
        if end > start {
            // SAFETY: the range lies inside a block the allocator just returned and that the
            // caller owns; MADV_HUGEPAGE changes no contents and no permissions, and its
            // failure (THP disabled) leaves the block as it was.
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (p, len);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_blocks_are_rounded_to_huge_pages_and_reused() {
        use std::alloc::{GlobalAlloc, Layout};
        let a = HugePageAlloc;
        let l = Layout::from_size_align(5 << 20, 64).unwrap();
        assert_eq!(large_layout(l).map(|b| b.size()), Some(6 << 20));
        assert_eq!(
            large_layout(Layout::from_size_align(1 << 20, 8).unwrap()),
            None
        );
        let cached = |size: usize| CACHE.lock().unwrap().blocks.iter().any(|&(s, _)| s == size);
        let reuse = ReuseLargeBlocks::start();
        // SAFETY: a non-zero layout; the block is written within its size and freed once.
        unsafe {
            let p = a.alloc(l);
            assert!(!p.is_null() && (p as usize).is_multiple_of(64));
            p.write_bytes(7, l.size());
            a.dealloc(p, l);
            // The same rounded size comes back zeroed when asked zeroed.
            let q = a.alloc_zeroed(Layout::from_size_align(6 << 20, 64).unwrap());
            assert!(std::slice::from_raw_parts(q, 6 << 20)
                .iter()
                .all(|&b| b == 0));
            a.dealloc(q, Layout::from_size_align(6 << 20, 64).unwrap());
            assert!(cached(6 << 20), "kept while a training loop runs");
        }
        drop(reuse);
        // The last loop's end gives the kept blocks back; afterwards none are kept.
        assert!(!cached(6 << 20));
        // SAFETY: as above.
        unsafe {
            let p = a.alloc(l);
            a.dealloc(p, l);
        }
        assert!(!cached(6 << 20), "kept with no training loop running");
    }

    #[test]
    fn parses_the_high_water_mark() {
        let status = "Name:\tfovea\nVmPeak:\t  999 kB\nVmHWM:\t    2048 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(parse_vm_hwm(status), Some(2048 * 1024));
        assert_eq!(parse_vm_hwm("VmRSS: 1 kB"), None);
    }

    #[test]
    fn peak_grows_with_a_large_allocation() {
        if peak_rss_bytes().is_none() {
            return; // not Linux: nothing is recorded, which the manifest says with None
        }
        reset_peak_rss();
        let before = peak_rss_bytes().unwrap_or(0);
        let big = vec![1u8; 64 << 20];
        std::hint::black_box(&big);
        let after = peak_rss_bytes().unwrap_or(0);
        assert!(after >= before + (32 << 20), "{before} -> {after}");
    }
}
