//! AVX-512 versions of the few loops that are neither gemm nor memcpy, for f32.
//!
//! Our crate is built at opt-level 1, where LLVM does not vectorise loops, so the scalar
//! pooling in [`super`] runs at ~4 ns per output (branchy on random data) and the first
//! convolution (3 input channels: im2col rows of 27 values, a gemm with k = 27) at a fifth of
//! the rate of the others. Explicit intrinsics compile to the same vector code at any
//! optimisation level. Every function here has a scalar twin that it is tested against, and is
//! only called after [`available`] has confirmed the CPU supports AVX-512F at run time.
//!
//! Conventions are those of [`super`]: NHWC rows, argmax codes `dy * 2 + dx` or
//! [`NO_GRAD`], first maximum wins, ReLU gradient 0 at 0.

use super::NO_GRAD;

/// Whether the AVX-512 kernels can run on this CPU (checked once, cached by std).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

// The AVX-512 intrinsics are stable since Rust 1.89, Cargo.toml's `rust-version`; the attribute
// keeps clippy's MSRV lint pointed at that floor if the package's is ever lowered.
#[cfg(target_arch = "x86_64")]
#[clippy::msrv = "1.89"]
mod imp {
    use super::NO_GRAD;
    use std::arch::x86_64::*;

    // Loads, stores and broadcasts written so that they carry no debug-build UB checks: our
    // crate is built with debug assertions, under which `_mm512_loadu_ps` (a `read_unaligned`)
    // gets an overlap check and a stack round trip per call. The masked forms are plain LLVM
    // intrinsics, and an aligned `f32` read only gets a cheap alignment/null test.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn ld(p: *const f32) -> __m512 {
        _mm512_maskz_loadu_ps(0xFFFF, p)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn st(p: *mut f32, v: __m512) {
        _mm512_mask_storeu_ps(p, 0xFFFF, v)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn bc(p: *const f32) -> __m512 {
        _mm512_set1_ps(*p)
    }

    /// Max of four vectors with the first-maximum code, then ReLU: (value, code as i32 lanes).
    #[target_feature(enable = "avx512f")]
    unsafe fn max4(a: __m512, b: __m512, d: __m512, e: __m512) -> (__m512, __m512i) {
        let mut m = a;
        let mut code = _mm512_setzero_si512();
        let k = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(b, m);
        m = _mm512_mask_blend_ps(k, m, b);
        code = _mm512_mask_blend_epi32(k, code, _mm512_set1_epi32(1));
        let k = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(d, m);
        m = _mm512_mask_blend_ps(k, m, d);
        code = _mm512_mask_blend_epi32(k, code, _mm512_set1_epi32(2));
        let k = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(e, m);
        m = _mm512_mask_blend_ps(k, m, e);
        code = _mm512_mask_blend_epi32(k, code, _mm512_set1_epi32(3));
        let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, _mm512_setzero_ps());
        (
            _mm512_maskz_mov_ps(pos, m),
            _mm512_mask_blend_epi32(pos, _mm512_set1_epi32(NO_GRAD as i32), code),
        )
    }

    /// Stores the pooled value and (if `codes` is non-null) its 16 code bytes.
    #[target_feature(enable = "avx512f")]
    unsafe fn store_pooled(out: *mut f32, codes: *mut u8, v: __m512, code: __m512i) {
        st(out, v);
        if !codes.is_null() {
            _mm_storeu_si128(codes as *mut __m128i, _mm512_cvtepi32_epi8(code));
        }
    }

    /// See [`super::relu_pool`]; `c.is_multiple_of(16)`.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn relu_pool(
        y: &[f32],
        w: usize,
        c: usize,
        out: &mut [f32],
        codes: Option<&mut [u8]>,
    ) {
        let wp = w / 2;
        let prows = out.len() / (wp * c);
        assert!(c.is_multiple_of(16) && y.len() >= 2 * prows * w * c);
        let codes = match codes {
            Some(k) => {
                assert!(k.len() >= out.len());
                k.as_mut_ptr()
            }
            None => std::ptr::null_mut(),
        };
        let (yp, op) = (y.as_ptr(), out.as_mut_ptr());
        for p in 0..prows {
            for q in 0..wp {
                let top = yp.wrapping_add((2 * p * w + 2 * q) * c);
                let bot = yp.wrapping_add(((2 * p + 1) * w + 2 * q) * c);
                let o = (p * wp + q) * c;
                for j in (0..c).step_by(16) {
                    let (v, code) = max4(
                        ld(top.wrapping_add(j)),
                        ld(top.wrapping_add(c + j)),
                        ld(bot.wrapping_add(j)),
                        ld(bot.wrapping_add(c + j)),
                    );
                    let kp = if codes.is_null() {
                        codes
                    } else {
                        codes.wrapping_add(o + j)
                    };
                    store_pooled(op.wrapping_add(o + j), kp, v, code);
                }
            }
        }
    }

    /// See [`super::relu_pool_bwd`]; `c.is_multiple_of(16)`.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn relu_pool_bwd(
        dp: &[f32],
        codes: &[u8],
        w: usize,
        c: usize,
        dy: &mut [f32],
        db: &mut [f32],
    ) {
        let wp = w / 2;
        let prows = dp.len() / (wp * c);
        assert!(
            c.is_multiple_of(16)
                && codes.len() == dp.len()
                && dy.len() >= 2 * prows * w * c
                && db.len() == c
        );
        // Rows and columns that no window covers (odd sizes) get no gradient.
        dy[2 * prows * w * c..].fill(0.0);
        if w % 2 == 1 {
            for r in 0..2 * prows {
                dy[(r * w + w - 1) * c..(r * w + w) * c].fill(0.0);
            }
        }
        let (dpp, kp, dyp) = (dp.as_ptr(), codes.as_ptr(), dy.as_mut_ptr());
        for j in (0..c).step_by(16) {
            let mut sum = ld(db.as_ptr().wrapping_add(j));
            for p in 0..prows {
                for q in 0..wp {
                    let o = (p * wp + q) * c + j;
                    let g = ld(dpp.wrapping_add(o));
                    let k =
                        _mm512_cvtepu8_epi32(_mm_loadu_si128(kp.wrapping_add(o) as *const __m128i));
                    sum = _mm512_add_ps(
                        sum,
                        _mm512_maskz_mov_ps(
                            _mm512_cmplt_epi32_mask(k, _mm512_set1_epi32(NO_GRAD as i32)),
                            g,
                        ),
                    );
                    for code in 0..4usize {
                        let (ry, rx) = (2 * p + code / 2, 2 * q + code % 2);
                        let hit = _mm512_cmpeq_epi32_mask(k, _mm512_set1_epi32(code as i32));
                        st(
                            dyp.wrapping_add((ry * w + rx) * c + j),
                            _mm512_maskz_mov_ps(hit, g),
                        );
                    }
                }
            }
            st(db.as_mut_ptr().wrapping_add(j), sum);
        }
    }

    /// Accumulates a 3x3 convolution for a tile of pixels and 32 output channels:
    /// `x` points at the padded input pixel that is tap (0, 0) of the tile's origin pixel, `rs`
    /// is the padded row length in pixels, `w` points at the kernel `[9 * cin][cout]` offset to the
    /// tile's channel block. Each `$off = (row, col) => lo, hi` names one pixel of the tile
    /// (relative to the origin) and its two accumulators, which start at `$i0`/`$i1`. A macro,
    /// not a function, so the accumulators are plain locals that stay in registers at
    /// opt-level 1.
    macro_rules! conv_acc {
        ($x:expr, $rs:expr, $cin:expr, $w:expr, $cout:expr, $i0:expr, $i1:expr;
         $( $off:ident = ($py:expr, $px:expr) => $lo:ident, $hi:ident );+ $(;)?) => {
            $( let mut $lo = $i0; let mut $hi = $i1; let $off = (($py) * $rs + ($px)) * $cin; )+
            for tap in 0..9 {
                let base = $x.wrapping_add(((tap / 3) * $rs + tap % 3) * $cin);
                let mut wr = $w.wrapping_add(tap * $cin * $cout);
                for ci in 0..$cin {
                    let w0 = ld(wr);
                    let w1 = ld(wr.wrapping_add(16));
                    wr = wr.wrapping_add($cout);
                    let xc = base.wrapping_add(ci);
                    $(
                        let v = bc(xc.wrapping_add($off));
                        $lo = _mm512_fmadd_ps(v, w0, $lo);
                        $hi = _mm512_fmadd_ps(v, w1, $hi);
                    )+
                }
            }
        };
    }

    /// Pools one 2x2 window of accumulators (both channel halves) and stores value and codes at
    /// output offset `$o`.
    macro_rules! pool_window {
        ($out:expr, $codes:expr, $o:expr; $l0:ident $l1:ident $l2:ident $l3:ident; $h0:ident $h1:ident $h2:ident $h3:ident) => {{
            let o = $o;
            let k = |off: usize| {
                if $codes.is_null() {
                    $codes
                } else {
                    $codes.wrapping_add(off)
                }
            };
            let (v, code) = max4($l0, $l1, $l2, $l3);
            store_pooled($out.wrapping_add(o), k(o), v, code);
            let (v, code) = max4($h0, $h1, $h2, $h3);
            store_pooled($out.wrapping_add(o + 16), k(o + 16), v, code);
        }};
    }

    /// 3x3 'same' conv + bias + ReLU + 2x2 max-pool of pooled rows `p0..p1`, straight from the
    /// zero-padded image `xpad` (`(h + 2) x (w + 2) x cin`): tiles of three pooling windows
    /// (2 x 6 pixels) by 32 output channels, 24 accumulators in registers, so neither an im2col
    /// matrix nor the full-resolution output is ever written. `cout.is_multiple_of(32)`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn conv_pool(
        xpad: &[f32],
        w: usize,
        cin: usize,
        cout: usize,
        wk: &[f32],
        bias: &[f32],
        (p0, p1): (usize, usize),
        out: &mut [f32],
        codes: Option<&mut [u8]>,
    ) {
        let (rs, wp) = (w + 2, w / 2);
        assert!(cout.is_multiple_of(32) && wk.len() == 9 * cin * cout && bias.len() == cout);
        assert!(xpad.len() >= (2 * p1 + 2) * rs * cin && out.len() >= (p1 - p0) * wp * cout);
        let codes = match codes {
            Some(k) => {
                assert!(k.len() >= (p1 - p0) * wp * cout);
                k.as_mut_ptr()
            }
            None => std::ptr::null_mut(),
        };
        let (xp, wkp, op) = (xpad.as_ptr(), wk.as_ptr(), out.as_mut_ptr());
        for p in p0..p1 {
            let mut q = 0;
            while q < wp {
                let three = q + 3 <= wp;
                for cb in (0..cout).step_by(32) {
                    let x = xp.wrapping_add((2 * p * rs + 2 * q) * cin);
                    let wc = wkp.wrapping_add(cb);
                    let b0 = ld(bias.as_ptr().wrapping_add(cb));
                    let b1 = ld(bias.as_ptr().wrapping_add(cb + 16));
                    let o = ((p - p0) * wp + q) * cout + cb;
                    if three {
                        conv_acc!(x, rs, cin, wc, cout, b0, b1;
                            o00 = (0, 0) => l00, h00; o01 = (0, 1) => l01, h01;
                            o02 = (0, 2) => l02, h02; o03 = (0, 3) => l03, h03;
                            o04 = (0, 4) => l04, h04; o05 = (0, 5) => l05, h05;
                            o10 = (1, 0) => l10, h10; o11 = (1, 1) => l11, h11;
                            o12 = (1, 2) => l12, h12; o13 = (1, 3) => l13, h13;
                            o14 = (1, 4) => l14, h14; o15 = (1, 5) => l15, h15);
                        pool_window!(op, codes, o; l00 l01 l10 l11; h00 h01 h10 h11);
                        pool_window!(op, codes, o + cout; l02 l03 l12 l13; h02 h03 h12 h13);
                        pool_window!(op, codes, o + 2 * cout; l04 l05 l14 l15; h04 h05 h14 h15);
                    } else {
                        conv_acc!(x, rs, cin, wc, cout, b0, b1;
                            o00 = (0, 0) => l00, h00; o01 = (0, 1) => l01, h01;
                            o10 = (1, 0) => l10, h10; o11 = (1, 1) => l11, h11);
                        pool_window!(op, codes, o; l00 l01 l10 l11; h00 h01 h10 h11);
                    }
                }
                q += if three { 3 } else { 1 };
            }
        }
    }

    /// Adam on 16 parameters at a time with exactly the scalar kernel's operations (no fused
    /// multiply-adds; IEEE `sqrt` and division round the same in both), so the results are
    /// bit-identical to the portable kernel (`nn::optim::adam_kernel`). Updates the first
    /// `n - n % 16` parameters and returns that count; the caller runs the tail.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn adam(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        beta1: f32,
        beta2: f32,
        step_size: f32,
        bias2_sqrt: f32,
        eps: f32,
    ) -> usize {
        let n = p.len();
        assert!(g.len() == n && m.len() == n && v.len() == n);
        let (w1, w2) = (_mm512_set1_ps(1.0 - beta1), _mm512_set1_ps(1.0 - beta2));
        let (b2, step, bs, ep) = (
            _mm512_set1_ps(beta2),
            _mm512_set1_ps(step_size),
            _mm512_set1_ps(bias2_sqrt),
            _mm512_set1_ps(eps),
        );
        let (pp, gp, mp, vp) = (p.as_mut_ptr(), g.as_ptr(), m.as_mut_ptr(), v.as_mut_ptr());
        let body = n - n % 16;
        let mut i = 0;
        while i < body {
            let gi = ld(gp.wrapping_add(i));
            let mi = ld(mp.wrapping_add(i));
            let vi = ld(vp.wrapping_add(i));
            let mi = _mm512_add_ps(mi, _mm512_mul_ps(w1, _mm512_sub_ps(gi, mi)));
            let vi = _mm512_add_ps(
                _mm512_mul_ps(vi, b2),
                _mm512_mul_ps(_mm512_mul_ps(w2, gi), gi),
            );
            let denom = _mm512_add_ps(_mm512_div_ps(_mm512_sqrt_ps(vi), bs), ep);
            let pi = _mm512_sub_ps(
                ld(pp.wrapping_add(i)),
                _mm512_mul_ps(step, _mm512_div_ps(mi, denom)),
            );
            st(mp.wrapping_add(i), mi);
            st(vp.wrapping_add(i), vi);
            st(pp.wrapping_add(i), pi);
            i += 16;
        }
        body
    }

    /// `y[o] += sum over j in rows of x[j] * w[j * fout + o]`: the one-sample dense forward,
    /// streaming the weight rows once with 256 outputs (16 accumulators) in registers.
    /// `fout % 16 == 0`.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn gemv_rows(
        x: &[f32],
        w: &[f32],
        fout: usize,
        rows: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        assert!(
            fout.is_multiple_of(16)
                && rows.end <= x.len()
                && w.len() >= rows.end * fout
                && y.len() == fout
        );
        let (xp, wp, yp) = (x.as_ptr(), w.as_ptr(), y.as_mut_ptr());
        let mut ob = 0;
        while ob + 256 <= fout {
            macro_rules! block {
                ($($k:literal: $a:ident),+) => {{
                    $( let mut $a = ld(yp.wrapping_add(ob + 16 * $k)); )+
                    let mut wr = wp.wrapping_add(rows.start * fout + ob);
                    for j in rows.clone() {
                        let v = bc(xp.wrapping_add(j));
                        $( $a = _mm512_fmadd_ps(v, ld(wr.wrapping_add(16 * $k)), $a); )+
                        wr = wr.wrapping_add(fout);
                    }
                    $( st(yp.wrapping_add(ob + 16 * $k), $a); )+
                }};
            }
            block!(0: a0, 1: a1, 2: a2, 3: a3, 4: a4, 5: a5, 6: a6, 7: a7, 8: a8, 9: a9, 10: a10, 11: a11, 12: a12, 13: a13, 14: a14, 15: a15);
            ob += 256;
        }
        while ob < fout {
            let mut a = ld(yp.wrapping_add(ob));
            let mut wr = wp.wrapping_add(rows.start * fout + ob);
            for j in rows.clone() {
                a = _mm512_fmadd_ps(bc(xp.wrapping_add(j)), ld(wr), a);
                wr = wr.wrapping_add(fout);
            }
            st(yp.wrapping_add(ob), a);
            ob += 16;
        }
    }

    /// Weight and bias gradients of the first-layer block for one image, fused with the pooling
    /// backward: for each pooling window the argmax pixel's patch times the pooled gradient is
    /// added to `dw` (`[27, cout]`, accumulated) and the gradient to `db`. Nine accumulators
    /// (one kernel row: 3 taps x 3 channels) stay in registers per 16-channel block.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn conv3_pool_dw(
        xpad: &[f32],
        w: usize,
        hp: usize,
        cout: usize,
        dp: &[f32],
        codes: &[u8],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        let (wpad, wp) = (w + 2, w / 2);
        assert!(cout.is_multiple_of(16) && dw.len() == 27 * cout && db.len() == cout);
        assert!(
            dp.len() == hp * wp * cout
                && codes.len() == dp.len()
                && xpad.len() >= (2 * hp + 2) * wpad * 3
        );
        let (xp, dpp, kp, dwp) = (xpad.as_ptr(), dp.as_ptr(), codes.as_ptr(), dw.as_mut_ptr());
        for cb in (0..cout).step_by(16) {
            let mut sum = ld(db.as_ptr().wrapping_add(cb));
            for ky in 0..3 {
                let row = |t: usize| dwp.wrapping_add((ky * 9 + t) * cout + cb);
                let (mut s0, mut s1, mut s2) = (ld(row(0)), ld(row(1)), ld(row(2)));
                let (mut s3, mut s4, mut s5) = (ld(row(3)), ld(row(4)), ld(row(5)));
                let (mut s6, mut s7, mut s8) = (ld(row(6)), ld(row(7)), ld(row(8)));
                for p in 0..hp {
                    for q in 0..wp {
                        let o = (p * wp + q) * cout + cb;
                        let g = ld(dpp.wrapping_add(o));
                        let k = _mm512_cvtepu8_epi32(_mm_loadu_si128(
                            kp.wrapping_add(o) as *const __m128i
                        ));
                        if ky == 0 {
                            let valid =
                                _mm512_cmplt_epi32_mask(k, _mm512_set1_epi32(NO_GRAD as i32));
                            sum = _mm512_add_ps(sum, _mm512_maskz_mov_ps(valid, g));
                        }
                        for code in 0..4usize {
                            let hit = _mm512_cmpeq_epi32_mask(k, _mm512_set1_epi32(code as i32));
                            if hit == 0 {
                                continue;
                            }
                            let gy = _mm512_maskz_mov_ps(hit, g);
                            let x = xp.wrapping_add(
                                ((2 * p + code / 2 + ky) * wpad + 2 * q + code % 2) * 3,
                            );
                            s0 = _mm512_fmadd_ps(bc(x), gy, s0);
                            s1 = _mm512_fmadd_ps(bc(x.wrapping_add(1)), gy, s1);
                            s2 = _mm512_fmadd_ps(bc(x.wrapping_add(2)), gy, s2);
                            s3 = _mm512_fmadd_ps(bc(x.wrapping_add(3)), gy, s3);
                            s4 = _mm512_fmadd_ps(bc(x.wrapping_add(4)), gy, s4);
                            s5 = _mm512_fmadd_ps(bc(x.wrapping_add(5)), gy, s5);
                            s6 = _mm512_fmadd_ps(bc(x.wrapping_add(6)), gy, s6);
                            s7 = _mm512_fmadd_ps(bc(x.wrapping_add(7)), gy, s7);
                            s8 = _mm512_fmadd_ps(bc(x.wrapping_add(8)), gy, s8);
                        }
                    }
                }
                for (t, s) in [s0, s1, s2, s3, s4, s5, s6, s7, s8].into_iter().enumerate() {
                    st(row(t), s);
                }
            }
            st(db.as_mut_ptr().wrapping_add(cb), sum);
        }
    }
}

/// AVX-512 [`super::relu_pool`] for f32 with `c % 16 == 0`; `false` (nothing done)
/// when the CPU or the shape does not allow it.
pub(crate) fn relu_pool(
    y: &[f32],
    w: usize,
    c: usize,
    out: &mut [f32],
    codes: Option<&mut [u8]>,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if c.is_multiple_of(16) && available() {
        // SAFETY: AVX-512F is present (checked above); the kernel asserts every bound it uses.
        unsafe { imp::relu_pool(y, w, c, out, codes) };
        return true;
    }
    let _ = (y, w, c, out, codes);
    false
}

/// AVX-512 [`super::relu_pool_bwd`] for f32 with `c % 16 == 0`; `false` when not
/// applicable.
pub(crate) fn relu_pool_bwd(
    dp: &[f32],
    codes: &[u8],
    w: usize,
    c: usize,
    dy: &mut [f32],
    db: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if c.is_multiple_of(16) && available() {
        // SAFETY: as in `relu_pool`.
        unsafe { imp::relu_pool_bwd(dp, codes, w, c, dy, db) };
        return true;
    }
    let _ = (dp, codes, w, c, dy, db);
    false
}

/// Whether the direct AVX-512 first-layer kernels apply: 3 input channels (RGB frames),
/// `cout % 32 == 0`, AVX-512F. Wider layers go through im2col + gemm, which is faster for them
/// (k = 9 * c_in is large enough for gemm's packed kernels; with k = 27 it is not).
pub(crate) fn first_layer_applies(cin: usize, cout: usize) -> bool {
    cin == 3 && cout.is_multiple_of(32) && available()
}

/// Direct conv + bias + ReLU + max-pool of pooled rows `rows` from the padded image (see the
/// kernel); call only when [`first_layer_applies`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_pool(
    xpad: &[f32],
    w: usize,
    cin: usize,
    cout: usize,
    wk: &[f32],
    bias: &[f32],
    rows: (usize, usize),
    out: &mut [f32],
    codes: Option<&mut [u8]>,
) {
    assert!(first_layer_applies(cin, cout));
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX-512F is present (asserted above); the kernel asserts every bound it uses.
    unsafe {
        imp::conv_pool(xpad, w, cin, cout, wk, bias, rows, out, codes)
    };
}

/// Direct first-layer weight/bias gradient of one image (see the AVX-512 kernel); call only
/// when [`first_layer_applies`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3_pool_dw(
    xpad: &[f32],
    w: usize,
    hp: usize,
    cout: usize,
    dp: &[f32],
    codes: &[u8],
    dw: &mut [f32],
    db: &mut [f32],
) {
    assert!(first_layer_applies(3, cout));
    #[cfg(target_arch = "x86_64")]
    // SAFETY: as in `conv_pool`.
    unsafe {
        imp::conv3_pool_dw(xpad, w, hp, cout, dp, codes, dw, db)
    };
}

/// AVX-512 Adam update of the first `len - len % 16` parameters (bit-identical to the portable
/// kernel); returns how many it updated (0 when the CPU lacks AVX-512F), the caller does the rest.
#[allow(clippy::too_many_arguments)]
pub(crate) fn adam(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    beta1: f32,
    beta2: f32,
    step_size: f32,
    bias2_sqrt: f32,
    eps: f32,
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX-512F is present (checked above); the kernel asserts equal lengths.
        return unsafe { imp::adam(p, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps) };
    }
    let _ = (p, g, m, v, beta1, beta2, step_size, bias2_sqrt, eps);
    0
}

/// One-sample dense forward over weight rows `rows`, accumulated into `y` (see the kernel);
/// `false` (nothing done) unless AVX-512F and `fout % 16 == 0`.
pub(crate) fn gemv_rows(
    x: &[f32],
    w: &[f32],
    fout: usize,
    rows: std::ops::Range<usize>,
    y: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if fout.is_multiple_of(16) && available() {
        // SAFETY: AVX-512F is present (checked above); the kernel asserts every bound it uses.
        unsafe { imp::gemv_rows(x, w, fout, rows, y) };
        return true;
    }
    let _ = (x, w, fout, rows, y);
    false
}

/// Zero-pads an `h x w x c` image by one pixel on every side into `out`
/// (`(h + 2) x (w + 2) x c`).
pub(crate) fn pad_image(img: &[f32], h: usize, w: usize, c: usize, out: &mut Vec<f32>) {
    out.clear();
    out.resize((h + 2) * (w + 2) * c, 0.0);
    for r in 0..h {
        let dst = ((r + 1) * (w + 2) + 1) * c;
        out[dst..dst + w * c].copy_from_slice(&img[r * w * c..(r + 1) * w * c]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::kernels::{self, im2col, matmul, MatRef};
    use gemm::Parallelism;

    fn pseudo(n: usize, salt: u64) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let z = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    ^ salt.wrapping_mul(0xD1B5_4A32_D192_ED03);
                ((z >> 17) % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn simd_pooling_matches_scalar() {
        if !available() {
            eprintln!("AVX-512F not available: the SIMD kernels are never called on this CPU");
            return;
        }
        let (h, w, c) = (5usize, 7usize, 32usize); // odd sizes: last row and column dropped
        let y = pseudo(h * w * c, 1);
        let n = (h / 2) * (w / 2) * c;
        let (mut o1, mut o2) = (vec![0.0; n], vec![0.0; n]);
        let (mut k1, mut k2) = (vec![0u8; n], vec![0u8; n]);
        kernels::relu_pool_scalar(&y, w, c, &mut o1, Some(&mut k1));
        assert!(relu_pool(&y, w, c, &mut o2, Some(&mut k2)));
        assert_eq!(o1, o2);
        assert_eq!(k1, k2);
        assert!(k1.contains(&NO_GRAD) && k1.contains(&3));
        let mut o3 = vec![0.0; n];
        assert!(relu_pool(&y, w, c, &mut o3, None));
        assert_eq!(o1, o3);

        let dp = pseudo(n, 2);
        let (mut d1, mut d2) = (vec![7.0; h * w * c], vec![7.0; h * w * c]);
        let (mut b1, mut b2) = (vec![0.5; c], vec![0.5; c]);
        kernels::relu_pool_bwd_scalar(&dp, &k1, w, c, &mut d1, &mut b1);
        assert!(relu_pool_bwd(&dp, &k1, w, c, &mut d2, &mut b2));
        assert_eq!(d1, d2);
        for (a, b) in b1.iter().zip(&b2) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    /// im2col + gemm reference of a 'same' 3x3 convolution (no bias).
    fn conv_ref(img: &[f32], h: usize, w: usize, cin: usize, wk: &[f32], cout: usize) -> Vec<f32> {
        let mut cols = vec![0.0; h * w * 9 * cin];
        im2col(img, h, w, cin, 0, h, &mut cols);
        let mut y = vec![0.0; h * w * cout];
        matmul(
            h * w,
            cout,
            9 * cin,
            &mut y,
            false,
            MatRef::rows(&cols, 9 * cin),
            MatRef::rows(wk, cout),
            Parallelism::None,
        );
        y
    }

    fn close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "element {i}: {x} vs {y}"
            );
        }
    }

    #[test]
    fn direct_first_layer_matches_im2col_gemm() {
        if !first_layer_applies(3, 32) {
            eprintln!("AVX-512F not available: the direct first layer is never used on this CPU");
            return;
        }
        // Odd sizes (last row and column unpooled) and both tile widths (1 and 3 windows).
        for (h, w, cout) in [(7usize, 9usize, 64usize), (6, 16, 32), (4, 14, 32)] {
            let cin = 3;
            let img: Vec<f32> = pseudo(h * w * cin, 3 + h as u64)
                .iter()
                .map(|v| v.abs())
                .collect();
            let wk = pseudo(9 * cin * cout, 4);
            let bias = pseudo(cout, 5);
            let mut y = conv_ref(&img, h, w, cin, &wk, cout);
            for px in y.chunks_mut(cout) {
                px.iter_mut().zip(&bias).for_each(|(v, b)| *v += b);
            }
            let (hp, wp) = (h / 2, w / 2);
            let n = hp * wp * cout;
            let (mut o1, mut k1) = (vec![0.0; n], vec![0u8; n]);
            kernels::relu_pool_scalar(&y, w, cout, &mut o1, Some(&mut k1));
            let mut xpad = Vec::new();
            pad_image(&img, h, w, cin, &mut xpad);
            let (mut o2, mut k2) = (vec![0.0; n], vec![0u8; n]);
            // Two bands, to check the row offsets.
            let split = wp * cout;
            let (oa, ob) = o2.split_at_mut(split);
            let (ka, kb) = k2.split_at_mut(split);
            conv_pool(&xpad, w, cin, cout, &wk, &bias, (0, 1), oa, Some(ka));
            conv_pool(&xpad, w, cin, cout, &wk, &bias, (1, hp), ob, Some(kb));
            close(&o2, &o1, 1e-5);
            assert_eq!(k1, k2);
            let mut o3 = vec![0.0; n];
            conv_pool(&xpad, w, cin, cout, &wk, &bias, (0, hp), &mut o3, None);
            assert_eq!(o3, o2);

            // Gradients: scatter + cols^T dY against the fused kernel (both accumulate).
            let dp = pseudo(n, 6);
            let mut dy = vec![0.0; h * w * cout];
            let mut db1 = vec![0.25; cout];
            kernels::relu_pool_bwd_scalar(&dp, &k1, w, cout, &mut dy, &mut db1);
            let mut cols = vec![0.0; h * w * 9 * cin];
            im2col(&img, h, w, cin, 0, h, &mut cols);
            let mut dw1 = vec![0.5; 9 * cin * cout];
            matmul(
                9 * cin,
                cout,
                h * w,
                &mut dw1,
                true,
                MatRef::transposed(&cols, 9 * cin),
                MatRef::rows(&dy, cout),
                Parallelism::None,
            );
            let (mut dw2, mut db2) = (vec![0.5; 9 * cin * cout], vec![0.25; cout]);
            conv3_pool_dw(&xpad, w, hp, cout, &dp, &k1, &mut dw2, &mut db2);
            close(&dw2, &dw1, 1e-4);
            close(&db2, &db1, 1e-5);
        }
    }

    #[test]
    fn simd_adam_is_bit_identical_to_scalar() {
        if !available() {
            eprintln!("AVX-512F not available: the SIMD Adam is never used on this CPU");
            return;
        }
        let n = 16 * 5 + 7; // a tail too
        let g = pseudo(n, 7);
        let (mut p1, mut m1, mut v1) = (pseudo(n, 8), vec![0.0; n], vec![0.0; n]);
        let (mut p2, mut m2, mut v2) = (p1.clone(), m1.clone(), v1.clone());
        for step in 1..=3 {
            let t = step as f64;
            let (s, b) = (
                (1e-3 / (1.0 - 0.9f64.powf(t))) as f32,
                (1.0 - 0.999f64.powf(t)).sqrt() as f32,
            );
            crate::nn::optim::adam_kernel(&mut p1, &g, &mut m1, &mut v1, 0.9, 0.999, s, b, 1e-8);
            let done = adam(&mut p2, &g, &mut m2, &mut v2, 0.9, 0.999, s, b, 1e-8);
            assert_eq!(done, 16 * 5);
            let (p2t, m2t, v2t) = (&mut p2[done..], &mut m2[done..], &mut v2[done..]);
            crate::nn::optim::adam_kernel(p2t, &g[done..], m2t, v2t, 0.9, 0.999, s, b, 1e-8);
        }
        assert_eq!((p1, m1, v1), (p2, m2, v2));
    }

    #[test]
    fn simd_gemv_matches_gemm() {
        if !available() {
            eprintln!("AVX-512F not available: the SIMD gemv is never used on this CPU");
            return;
        }
        let (fin, fout) = (37usize, 256 + 48); // one full 256 block and three single vectors
        let x = pseudo(fin, 9);
        let w = pseudo(fin * fout, 10);
        let mut want = vec![0.5; fout];
        matmul(
            1,
            fout,
            fin,
            &mut want,
            true,
            MatRef::rows(&x, fin),
            MatRef::rows(&w, fout),
            Parallelism::None,
        );
        let mut got = vec![0.5; fout];
        assert!(gemv_rows(&x, &w, fout, 0..20, &mut got));
        assert!(gemv_rows(&x, &w, fout, 20..fin, &mut got));
        close(&got, &want, 1e-5);
    }
}
