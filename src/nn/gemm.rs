//! The one matrix product everything else is built on: a register-tiled GEMM written for the
//! shapes of these networks (a few hundred rows, widths of 6 to 256), with AVX-512 and AVX2/FMA
//! kernels picked at run time and a scalar path. Bias and activation are fused: the
//! accumulators start from the bias, and each finished block of rows goes through a caller's
//! epilogue while it is still in L1.
//!
//! Every output element is one fused multiply-add chain over the inner index in order, starting
//! from its initial value, on every path; so results are the same bits on AVX-512, AVX2 and
//! the scalar code, and do not depend on how work is split over threads. The `gemm` crate
//! takes the shapes where its packed panels measure faster (see [`gemm_into`]).
#![allow(unsafe_code)]

use std::cell::RefCell;
use std::sync::OnceLock;

use super::simd::Isa;

/// The kernel level of [`gemm_into`]: AVX-512 when built with the `avx512` feature and the CPU
/// has AVX-512F, else AVX2 + FMA where present, else scalar — capped by `MOPO_REX_ISA` like the
/// element-wise kernels.
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let cap = super::simd::requested_isa()
            .ok()
            .flatten()
            .unwrap_or(Isa::Avx512);
        #[cfg(target_arch = "x86_64")]
        {
            if cfg!(feature = "avx512")
                && cap >= Isa::Avx512
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx512;
            }
            if cap >= Isa::Avx2
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        let _ = cap;
        Isa::Scalar
    })
}

/// FLOPs of the matrix products of one pass through an `EnsembleMlp` of widths `sizes`: the
/// forward (2·B·in·out per layer and member), plus in the backward the weight gradients when
/// `weight_grads` and the input gradients of every layer but the first, and of the first too
/// when `input_grad`.
pub fn mlp_flops(
    sizes: &[usize],
    members: usize,
    batch: usize,
    forward: bool,
    backward: Option<(bool, bool)>,
) -> f64 {
    let per = |w: &[usize]| 2.0 * (batch * members * w[0] * w[1]) as f64;
    let mut f = 0.0;
    for (l, w) in sizes.windows(2).enumerate() {
        if forward {
            f += per(w);
        }
        if let Some((weight_grads, input_grad)) = backward {
            if weight_grads {
                f += per(w);
            }
            if l > 0 || input_grad {
                f += per(w);
            }
        }
    }
    f
}

/// How the accumulators of a product start.
#[derive(Clone, Copy, Debug)]
pub enum Init<'a> {
    /// dst = A·B.
    Zero,
    /// dst += A·B.
    Dst,
    /// dst = bias + A·B, `bias` of length n added to every row.
    Bias(&'a [f32]),
}

/// `dst (m×n, row-major) = init + A·B`, where A's element (i, p) is `a[i·a_rs + p·a_cs]` (any
/// strides: A may be a transposed view) and `b` is row-major k×n. `epi(i0, rows)` is called on
/// each finished block of rows, first row i0, in order.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into(
    dst: &mut [f32],
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
    init: Init,
    epi: &mut dyn FnMut(usize, &mut [f32]),
) {
    if crate_is_faster(n, k) && isa() != Isa::Scalar {
        return crate_gemm(dst, a, a_rs, a_cs, b, m, n, k, init, epi);
    }
    gemm_with(isa(), dst, a, a_rs, a_cs, b, m, n, k, init, epi)
}

/// Shapes where the `gemm` crate's packed panels measure faster than [`gemm_with`]'s kernels
/// (SAC's 256 × 256 layers, whose right operand no longer fits L1 in a column tile, and
/// outputs narrower than a vector, such as a critic's Q). Its results are deterministic too,
/// though not the bits of the scalar chain.
fn crate_is_faster(n: usize, k: usize) -> bool {
    n < 8 || (n >= 256 && k >= 256)
}

/// [`gemm_into`] through the `gemm` crate, the epilogue on all rows at the end.
#[allow(clippy::too_many_arguments)]
fn crate_gemm(
    dst: &mut [f32],
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
    init: Init,
    epi: &mut dyn FnMut(usize, &mut [f32]),
) {
    assert_eq!(dst.len(), m * n, "gemm: dst is not {m}×{n}");
    assert_eq!(b.len(), k * n, "gemm: b is not {k}×{n}");
    if m == 0 || n == 0 {
        return;
    }
    let accumulate = match init {
        Init::Zero => false,
        Init::Dst => true,
        Init::Bias(bias) => {
            assert_eq!(bias.len(), n, "gemm: bias is not of length {n}");
            for row in dst.chunks_exact_mut(n) {
                row.copy_from_slice(bias);
            }
            true
        }
    };
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
    } else {
        let last = (m - 1) * a_rs + (k - 1) * a_cs;
        assert!(
            last < a.len(),
            "gemm: a ({}) is too short for {m}×{k}",
            a.len()
        );
        // SAFETY: the asserts bound every index the strides describe inside the three
        // slices; dst does not alias a or b (it is a distinct &mut).
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                dst.as_mut_ptr(),
                1,
                n as isize,
                accumulate,
                a.as_ptr(),
                a_cs as isize,
                a_rs as isize,
                b.as_ptr(),
                1,
                n as isize,
                if accumulate { 1.0 } else { 0.0 },
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
    epi(0, dst);
}

/// [`gemm_into`] on a given kernel level (which the caller knows the CPU has).
#[allow(clippy::too_many_arguments)]
fn gemm_with(
    isa: Isa,
    dst: &mut [f32],
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
    init: Init,
    epi: &mut dyn FnMut(usize, &mut [f32]),
) {
    assert_eq!(dst.len(), m * n, "gemm: dst is not {m}×{n}");
    assert_eq!(b.len(), k * n, "gemm: b is not {k}×{n}");
    if m == 0 || n == 0 {
        return;
    }
    if k > 0 {
        let last = (m - 1) * a_rs + (k - 1) * a_cs;
        assert!(
            last < a.len(),
            "gemm: a ({}) is too short for {m}×{k}",
            a.len()
        );
    }
    if let Init::Bias(bias) = init {
        assert_eq!(bias.len(), n, "gemm: bias is not of length {n}");
    }
    let mr = match isa {
        Isa::Avx512 => 14,
        Isa::Avx2 => 6,
        Isa::Scalar => 4,
    };
    // Blocks of as even a size as mr allows (256 rows: 9 of 14 and 10 of 13, not 18 of 14 and
    // one of 4, which would stream all of B for little work).
    let blocks = m.div_ceil(mr);
    let mut i0 = 0;
    for blk in 0..blocks {
        let rows = m * (blk + 1) / blocks - i0;
        let block = &mut dst[i0 * n..(i0 + rows) * n];
        let a0 = if k == 0 { &a[..0] } else { &a[i0 * a_rs..] };
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                // SAFETY: isa() found AVX-512F and FMA on this CPU; the asserts above bound
                // every index the kernel reads (A rows i0..i0+rows, all of B and bias) and
                // writes (this block of dst).
                unsafe { x86::rows512(block, rows, n, k, a0, a_rs, a_cs, b, init) }
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                // SAFETY: as above, with AVX2 and FMA found.
                unsafe { x86::rows256(block, rows, n, k, a0, a_rs, a_cs, b, init) }
            }
            _ => rows_scalar(block, rows, n, k, a0, a_rs, a_cs, b, init),
        }
        epi(i0, block);
        i0 += rows;
    }
}

/// The reference every kernel reproduces bit for bit: one `mul_add` chain per element.
#[allow(clippy::too_many_arguments)]
fn rows_scalar(
    c: &mut [f32],
    rows: usize,
    n: usize,
    k: usize,
    a: &[f32],
    a_rs: usize,
    a_cs: usize,
    b: &[f32],
    init: Init,
) {
    for r in 0..rows {
        let row = &mut c[r * n..(r + 1) * n];
        match init {
            Init::Zero => row.fill(0.0),
            Init::Dst => {}
            Init::Bias(bias) => row.copy_from_slice(bias),
        }
        for p in 0..k {
            let x = a[r * a_rs + p * a_cs];
            for (y, &w) in row.iter_mut().zip(&b[p * n..(p + 1) * n]) {
                *y = x.mul_add(w, *y);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Init;
    use std::arch::x86_64::*;

    /// How many k-rows ahead the kernels prefetch B (and a transposed A).
    const PF: usize = 16;

    /// Picks the const-generic tile for a runtime row count (1..=MAX rows).
    macro_rules! by_rows {
        ($rows:expr, $f:ident, [$($g:tt),*], $($arg:expr),*) => {
            match $rows {
                14 => $f::<14, $($g),*>($($arg),*),
                13 => $f::<13, $($g),*>($($arg),*),
                12 => $f::<12, $($g),*>($($arg),*),
                11 => $f::<11, $($g),*>($($arg),*),
                10 => $f::<10, $($g),*>($($arg),*),
                9 => $f::<9, $($g),*>($($arg),*),
                8 => $f::<8, $($g),*>($($arg),*),
                7 => $f::<7, $($g),*>($($arg),*),
                6 => $f::<6, $($g),*>($($arg),*),
                5 => $f::<5, $($g),*>($($arg),*),
                4 => $f::<4, $($g),*>($($arg),*),
                3 => $f::<3, $($g),*>($($arg),*),
                2 => $f::<2, $($g),*>($($arg),*),
                _ => $f::<1, $($g),*>($($arg),*),
            }
        };
    }

    /// Runs the const-generic tile for a runtime row count, width (`wide`: two vectors) and A
    /// layout (`unit`: A's rows adjacent, a transposed operand, so that the broadcasts take
    /// fixed offsets from one pointer instead of an address add each).
    macro_rules! run_tile {
        ($by_rows:ident, $tile:ident, $rows:expr, $wide:expr, $unit:expr, $($arg:expr),*) => {
            match ($wide, $unit) {
                (true, true) => $by_rows!($rows, $tile, [2, true], $($arg),*),
                (true, false) => $by_rows!($rows, $tile, [2, false], $($arg),*),
                (false, true) => $by_rows!($rows, $tile, [1, true], $($arg),*),
                (false, false) => $by_rows!($rows, $tile, [1, false], $($arg),*),
            }
        };
    }

    /// [`run_tile`] for the AVX-512 tile, which also takes whether the tile's columns are all
    /// valid (`full`: plain loads of B, which measure faster in the train step than masked
    /// loads with every lane set).
    macro_rules! run_tile512 {
        ($rows:expr, $wide:expr, $unit:expr, $full:expr, $($arg:expr),*) => {
            match ($wide, $unit, $full) {
                (true, true, true) => by_rows!($rows, tile512, [2, true, true], $($arg),*),
                (true, false, true) => by_rows!($rows, tile512, [2, false, true], $($arg),*),
                (false, true, true) => by_rows!($rows, tile512, [1, true, true], $($arg),*),
                (false, false, true) => by_rows!($rows, tile512, [1, false, true], $($arg),*),
                (true, true, false) => by_rows!($rows, tile512, [2, true, false], $($arg),*),
                (true, false, false) => by_rows!($rows, tile512, [2, false, false], $($arg),*),
                (false, true, false) => by_rows!($rows, tile512, [1, true, false], $($arg),*),
                (false, false, false) => by_rows!($rows, tile512, [1, false, false], $($arg),*),
            }
        };
    }

    /// Picks the const-generic column count (1..=8) of [`tail_t512`].
    macro_rules! by_cols {
        ($nc:expr, $f:ident, $($arg:expr),*) => {
            match $nc {
                8 => $f::<8>($($arg),*),
                7 => $f::<7>($($arg),*),
                6 => $f::<6>($($arg),*),
                5 => $f::<5>($($arg),*),
                4 => $f::<4>($($arg),*),
                3 => $f::<3>($($arg),*),
                2 => $f::<2>($($arg),*),
                _ => $f::<1>($($arg),*),
            }
        };
    }

    /// One block of `rows` ≤ 14 rows, all n columns, in tiles of 32 columns (2 zmm) and a last
    /// one of 16 where at most 16 columns are left ([`tail_t512`] where at most 8 are and A's
    /// rows are adjacent).
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn rows512(
        c: &mut [f32],
        rows: usize,
        n: usize,
        k: usize,
        a: &[f32],
        a_rs: usize,
        a_cs: usize,
        b: &[f32],
        init: Init,
    ) {
        let (cp, ap, bp) = (c.as_mut_ptr(), a.as_ptr(), b.as_ptr());
        let mut j0 = 0;
        while j0 < n {
            let nc = (n - j0).min(32);
            let bias = match init {
                Init::Bias(v) => v.as_ptr().wrapping_add(j0),
                _ => std::ptr::null(),
            };
            if a_rs == 1 && nc <= 8 {
                // SAFETY: the last nc ≤ 8 columns of the rows the caller checked, A's rows
                // adjacent (a_rs = 1).
                unsafe {
                    by_cols!(
                        nc,
                        tail_t512,
                        cp.add(j0),
                        n,
                        rows,
                        ap,
                        a_cs,
                        bp.add(j0),
                        k,
                        init,
                        bias
                    )
                }
                break;
            }
            // SAFETY (both arms): columns j0..j0+nc of the rows the caller checked.
            unsafe {
                run_tile512!(
                    rows,
                    nc > 16,
                    a_rs == 1,
                    nc == 16 || nc == 32,
                    cp.add(j0),
                    n,
                    ap,
                    a_rs,
                    a_cs,
                    bp.add(j0),
                    k,
                    nc,
                    init,
                    bias
                )
            }
            j0 += nc;
        }
    }

    /// The last NC ≤ 8 columns of a block of `rows` ≤ 14 rows when A's rows are adjacent (a
    /// transposed operand, as in the weight gradients): the rows go across one vector and each
    /// column has an accumulator, so a k step is one load of A and NC broadcasts of B for NC
    /// FMAs on whole rows, where the row-wise tile spends 14 broadcasts on FMAs of NC of 16
    /// lanes (measured faster on the weight gradients' shapes).
    /// Each element is still one chain of FMAs over k in order: the same bits.
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tail_t512<const NC: usize>(
        c: *mut f32,
        ldc: usize,
        rows: usize,
        a: *const f32,
        a_cs: usize,
        b: *const f32,
        k: usize,
        init: Init,
        bias: *const f32,
    ) {
        let ldb = ldc;
        let rm = mask16(rows);
        let mut acc = [_mm512_setzero_ps(); NC];
        // SAFETY: rows < 16 of columns 0..NC of C and B, of A's columns 0..k, and NC bias
        // values, all inside what the caller checked; masked-off lanes are not read.
        unsafe {
            match init {
                Init::Zero => {}
                Init::Dst => {
                    for (j, acc) in acc.iter_mut().enumerate() {
                        let mut col = [0.0f32; 16];
                        for (r, x) in col.iter_mut().enumerate().take(rows) {
                            *x = *c.add(r * ldc + j);
                        }
                        *acc = _mm512_loadu_ps(col.as_ptr());
                    }
                }
                Init::Bias(_) => {
                    for (j, acc) in acc.iter_mut().enumerate() {
                        *acc = _mm512_set1_ps(*bias.add(j));
                    }
                }
            }
            for p in 0..k {
                let brow = b.add(p * ldb);
                _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PF) * a_cs) as *const i8);
                let x = _mm512_maskz_loadu_ps(rm, a.add(p * a_cs));
                for (j, acc) in acc.iter_mut().enumerate() {
                    *acc = _mm512_fmadd_ps(x, _mm512_set1_ps(*brow.add(j)), *acc);
                }
            }
            for (j, acc) in acc.iter().enumerate() {
                let mut col = [0.0f32; 16];
                _mm512_storeu_ps(col.as_mut_ptr(), *acc);
                for (r, &x) in col.iter().enumerate().take(rows) {
                    *c.add(r * ldc + j) = x;
                }
            }
        }
    }

    #[inline(always)]
    fn mask16(cols: usize) -> __mmask16 {
        if cols >= 16 {
            0xffff
        } else {
            ((1u32 << cols) - 1) as __mmask16
        }
    }

    /// MR rows × NV·16 columns (the first `nc` valid), accumulated over all k in registers;
    /// `UNIT`: A's rows are adjacent (`a_rs` = 1); `FULL`: all NV·16 columns are valid.
    #[target_feature(enable = "avx512f,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile512<const MR: usize, const NV: usize, const UNIT: bool, const FULL: bool>(
        c: *mut f32,
        ldc: usize,
        a: *const f32,
        a_rs: usize,
        a_cs: usize,
        b: *const f32,
        k: usize,
        nc: usize,
        init: Init,
        bias: *const f32,
    ) {
        let ldb = ldc;
        let masks = [mask16(nc), mask16(nc.saturating_sub(16))];
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        // SAFETY: every pointer below stays inside the rows and columns the caller checked;
        // masked-off lanes are neither read nor written.
        unsafe {
            match init {
                Init::Zero => {}
                Init::Dst => {
                    for (r, acc) in acc.iter_mut().enumerate() {
                        for (v, acc) in acc.iter_mut().enumerate() {
                            *acc = _mm512_maskz_loadu_ps(masks[v], c.add(r * ldc + 16 * v));
                        }
                    }
                }
                Init::Bias(_) => {
                    for v in 0..NV {
                        let bv = _mm512_maskz_loadu_ps(masks[v], bias.add(16 * v));
                        for acc in acc.iter_mut() {
                            acc[v] = bv;
                        }
                    }
                }
            }
            for p in 0..k {
                let brow = b.add(p * ldb);
                // B's rows (and a transposed A's) are a stride apart, which the hardware
                // prefetchers follow poorly when they come from L3 (a member's weights, the
                // activations kept since the forward): fetch PF rows ahead.
                _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb) as *const i8);
                if NV == 2 {
                    _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb + 16) as *const i8);
                }
                if UNIT {
                    _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PF) * a_cs) as *const i8);
                }
                let mut bv = [_mm512_setzero_ps(); NV];
                for (v, bv) in bv.iter_mut().enumerate() {
                    *bv = if FULL {
                        _mm512_loadu_ps(brow.add(16 * v))
                    } else {
                        _mm512_maskz_loadu_ps(masks[v], brow.add(16 * v))
                    };
                }
                let acol = a.add(p * a_cs);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*acol.add(if UNIT { r } else { r * a_rs }));
                    for v in 0..NV {
                        acc[v] = _mm512_fmadd_ps(x, bv[v], acc[v]);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for (v, acc) in acc.iter().enumerate() {
                    _mm512_mask_storeu_ps(c.add(r * ldc + 16 * v), masks[v], *acc);
                }
            }
        }
    }

    /// The 8 × 8 blocks of `dst = src^T` (src rows × cols) that lie wholly inside it, each
    /// through eight AVX registers (unpack, shuffle, lane permute); the strips left over are
    /// the caller's. Returns the XOR of the bits of the elements it moved. A column strip of
    /// blocks at a time, so that each row of dst is written in order (a row of blocks at a
    /// time measures slower).
    #[target_feature(enable = "avx")]
    pub unsafe fn transpose_blocks8(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) -> u32 {
        let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr());
        let mut bits = _mm256_setzero_ps();
        for c0 in (0..cols - cols % 8).step_by(8) {
            for r0 in (0..rows - rows % 8).step_by(8) {
                // SAFETY: rows r0..r0+8 and columns c0..c0+8 lie inside src (rows × cols),
                // and their images inside dst (cols × rows), whose lengths the caller checked.
                unsafe {
                    let r: [__m256; 8] =
                        std::array::from_fn(|i| _mm256_loadu_ps(sp.add((r0 + i) * cols + c0)));
                    bits = r.iter().fold(bits, |b, &x| _mm256_xor_ps(b, x));
                    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
                    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
                    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
                    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
                    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
                    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
                    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
                    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
                    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                    let c = [
                        _mm256_permute2f128_ps::<0x20>(u0, u4),
                        _mm256_permute2f128_ps::<0x20>(u1, u5),
                        _mm256_permute2f128_ps::<0x20>(u2, u6),
                        _mm256_permute2f128_ps::<0x20>(u3, u7),
                        _mm256_permute2f128_ps::<0x31>(u0, u4),
                        _mm256_permute2f128_ps::<0x31>(u1, u5),
                        _mm256_permute2f128_ps::<0x31>(u2, u6),
                        _mm256_permute2f128_ps::<0x31>(u3, u7),
                    ];
                    for (i, c) in c.iter().enumerate() {
                        _mm256_storeu_ps(dp.add((c0 + i) * rows + r0), *c);
                    }
                }
            }
        }
        let mut lanes = [0u32; 8];
        // SAFETY: lanes holds eight 32-bit values.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr().cast(), bits) };
        lanes.iter().fold(0, |a, &b| a ^ b)
    }

    macro_rules! by_rows6 {
        ($rows:expr, $f:ident, [$($g:tt),*], $($arg:expr),*) => {
            match $rows {
                6 => $f::<6, $($g),*>($($arg),*),
                5 => $f::<5, $($g),*>($($arg),*),
                4 => $f::<4, $($g),*>($($arg),*),
                3 => $f::<3, $($g),*>($($arg),*),
                2 => $f::<2, $($g),*>($($arg),*),
                _ => $f::<1, $($g),*>($($arg),*),
            }
        };
    }

    /// One block of `rows` ≤ 6 rows in tiles of 16 columns (2 ymm) and a last one of 8.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn rows256(
        c: &mut [f32],
        rows: usize,
        n: usize,
        k: usize,
        a: &[f32],
        a_rs: usize,
        a_cs: usize,
        b: &[f32],
        init: Init,
    ) {
        let (cp, ap, bp) = (c.as_mut_ptr(), a.as_ptr(), b.as_ptr());
        let mut j0 = 0;
        while j0 < n {
            let nc = (n - j0).min(16);
            let bias = match init {
                Init::Bias(v) => v.as_ptr().wrapping_add(j0),
                _ => std::ptr::null(),
            };
            // SAFETY (both arms): columns j0..j0+nc of the rows the caller checked.
            unsafe {
                run_tile!(
                    by_rows6,
                    tile256,
                    rows,
                    nc > 8,
                    a_rs == 1,
                    cp.add(j0),
                    n,
                    ap,
                    a_rs,
                    a_cs,
                    bp.add(j0),
                    k,
                    nc,
                    init,
                    bias
                )
            }
            j0 += nc;
        }
    }

    /// Lane masks for `_mm256_maskload_ps`: the first `cols` lanes of a vector.
    static MASK_SRC: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

    #[target_feature(enable = "avx2,fma")]
    fn mask8(cols: usize) -> __m256i {
        let cols = cols.min(8);
        // SAFETY: 8 − cols + 8 ≤ 16 elements of a 16-element array.
        unsafe { _mm256_loadu_si256(MASK_SRC.as_ptr().add(8 - cols) as *const __m256i) }
    }

    /// MR rows × NV·8 columns (the first `nc` valid). Full tiles use plain loads. `UNIT`: A's
    /// rows are adjacent (`a_rs` = 1).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile256<const MR: usize, const NV: usize, const UNIT: bool>(
        c: *mut f32,
        ldc: usize,
        a: *const f32,
        a_rs: usize,
        a_cs: usize,
        b: *const f32,
        k: usize,
        nc: usize,
        init: Init,
        bias: *const f32,
    ) {
        let ldb = ldc;
        let full = nc == 8 * NV;
        let masks = [mask8(nc), mask8(nc.saturating_sub(8))];
        let mut acc = [[_mm256_setzero_ps(); NV]; MR];
        // SAFETY: as in tile512; masked loads and stores touch only the first nc columns.
        unsafe {
            let load = |p: *const f32, v: usize| {
                if full {
                    _mm256_loadu_ps(p)
                } else {
                    _mm256_maskload_ps(p, masks[v])
                }
            };
            match init {
                Init::Zero => {}
                Init::Dst => {
                    for (r, acc) in acc.iter_mut().enumerate() {
                        for (v, acc) in acc.iter_mut().enumerate() {
                            *acc = load(c.add(r * ldc + 8 * v), v);
                        }
                    }
                }
                Init::Bias(_) => {
                    for v in 0..NV {
                        let bv = load(bias.add(8 * v), v);
                        for acc in acc.iter_mut() {
                            acc[v] = bv;
                        }
                    }
                }
            }
            for p in 0..k {
                let brow = b.add(p * ldb);
                // As in tile512.
                _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb) as *const i8);
                if UNIT {
                    _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PF) * a_cs) as *const i8);
                }
                let mut bv = [_mm256_setzero_ps(); NV];
                for (v, bv) in bv.iter_mut().enumerate() {
                    *bv = load(brow.add(8 * v), v);
                }
                let acol = a.add(p * a_cs);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let x = _mm256_broadcast_ss(&*acol.add(if UNIT { r } else { r * a_rs }));
                    for v in 0..NV {
                        acc[v] = _mm256_fmadd_ps(x, bv[v], acc[v]);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for (v, acc) in acc.iter().enumerate() {
                    let p = c.add(r * ldc + 8 * v);
                    if full {
                        _mm256_storeu_ps(p, *acc);
                    } else {
                        _mm256_maskstore_ps(p, masks[v], *acc);
                    }
                }
            }
        }
    }
}

thread_local! {
    /// Scratch for the transposed right operand of [`matmul`] (one per thread).
    static TRANSPOSED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `dst = src^T` for `src` rows × cols: 8 × 8 blocks through AVX registers where the CPU has
/// them, the strips left over (and everything on the scalar path) element by element.
/// `dst` (cols × rows) = the transpose of `src` (rows × cols), both row-major. Returns the
/// XOR of the bits of all elements ([`simd::bits_xor`](super::simd::bits_xor) of `src`),
/// a fingerprint of what was transposed.
pub(crate) fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) -> u32 {
    assert!(src.len() == rows * cols && dst.len() == rows * cols);
    let (full_r, full_c, mut bits) = match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx2 => {
            // SAFETY: isa() found AVX2 (so AVX) on this CPU; the lengths are checked above.
            let bits = unsafe { x86::transpose_blocks8(src, rows, cols, dst) };
            (rows - rows % 8, cols - cols % 8, bits)
        }
        _ => (0, 0, 0),
    };
    let mut scalar = |r0: usize, r1: usize, c0: usize, c1: usize| {
        for r in r0..r1 {
            for c in c0..c1 {
                dst[c * rows + r] = src[r * cols + c];
                bits ^= src[r * cols + c].to_bits();
            }
        }
    };
    scalar(0, full_r, full_c, cols);
    scalar(full_r, rows, 0, cols);
    bits
}

/// `dst (m×n) = [dst +] op(a) · op(b)`, all row-major. `op(a)` is m×k: `a` is stored m×k, or
/// k×m when `a_t`. `op(b)` is k×n: `b` is stored k×n, or n×k when `b_t` (then it is transposed
/// into a scratch buffer first, as the kernels want B's rows contiguous).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    dst: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    matmul_epi(dst, a, a_t, b, b_t, m, n, k, accumulate, &mut |_, _| {})
}

/// [`matmul`] with an epilogue on each finished block of rows (see [`gemm_into`]).
#[allow(clippy::too_many_arguments)]
pub fn matmul_epi(
    dst: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    epi: &mut dyn FnMut(usize, &mut [f32]),
) {
    assert_eq!(a.len(), m * k, "matmul: a is not {m}×{k}");
    assert_eq!(b.len(), k * n, "matmul: b is not {k}×{n}");
    let (a_rs, a_cs) = if a_t { (1, m) } else { (k, 1) };
    let init = if accumulate { Init::Dst } else { Init::Zero };
    if b_t {
        TRANSPOSED.with(|t| {
            let mut t = t.borrow_mut();
            t.resize(k * n, 0.0);
            transpose(b, n, k, &mut t);
            gemm_into(dst, a, a_rs, a_cs, &t, m, n, k, init, epi);
        });
    } else {
        gemm_into(dst, a, a_rs, a_cs, b, m, n, k, init, epi);
    }
}

#[cfg(test)]
mod tests;
