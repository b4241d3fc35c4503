//! The AMX multiply against f64 references of the bf16-rounded operands, on every path (layouts,
//! packing strategies, task splits, edge blocks); each test skips where AMX is unavailable.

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
