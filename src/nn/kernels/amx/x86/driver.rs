//! The driver: partitions the output into tasks and runs each over its row chunks, k-blocks
//! and panels.

use super::*;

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
pub(crate) fn matmul_unpacked(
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
pub(crate) fn matmul_packed<T: Elem>(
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
pub(crate) fn kernel_throughput(kbs: usize, a_blocks: usize, load_c: bool) -> f64 {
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
pub(crate) fn transpose_check() -> bool {
    let mut m = [[0u32; 16]; 16];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (i * 16 + j) as u32;
        }
    }
    // SAFETY: only called when AVX-512F is present; the arrays are 64-byte rows.
    unsafe {
        let r: Block = std::array::from_fn(|i| _mm512_loadu_si512(m[i].as_ptr() as *const __m512i));
        let t = transpose16(&r);
        let mut out = [[0u32; 16]; 16];
        for (o, v) in out.iter_mut().zip(&t) {
            _mm512_storeu_si512(o.as_mut_ptr() as *mut __m512i, *v);
        }
        (0..16).all(|i| (0..16).all(|j| out[i][j] == m[j][i]))
    }
}
