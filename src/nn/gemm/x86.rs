//! The x86 kernels of [`gemm_with`](super::gemm_with): one tile body over [`Simd`], which
//! AVX-512 and AVX2 implement with their own intrinsics, compiled into a `#[target_feature]`
//! function per ISA so that every intrinsic is inlined there.
use super::{Init, Operands};
use std::arch::x86_64::*;

/// How many k-rows ahead the kernels prefetch B (and a transposed A).
const PF: usize = 16;

/// What the tiles need of a vector ISA. Every method is an intrinsic or two, inlined into the
/// `#[target_feature]` function of that ISA that runs the tile.
trait Simd {
    type V: Copy;
    type M: Copy;
    /// f32 lanes of a vector.
    const LANES: usize;
    /// # Safety
    /// The CPU has the ISA.
    unsafe fn zero() -> Self::V;
    /// The first `cols` lanes (all where `cols` ≥ LANES).
    /// # Safety
    /// The CPU has the ISA.
    unsafe fn mask(cols: usize) -> Self::M;
    /// # Safety
    /// LANES values at `p` are readable.
    unsafe fn load(p: *const f32) -> Self::V;
    /// Masked-off lanes are zero and not read.
    /// # Safety
    /// The lanes of `m` at `p` are readable.
    unsafe fn load_masked(p: *const f32, m: Self::M) -> Self::V;
    /// # Safety
    /// LANES values at `p` are writable.
    unsafe fn store(p: *mut f32, v: Self::V);
    /// # Safety
    /// The lanes of `m` at `p` are writable.
    unsafe fn store_masked(p: *mut f32, m: Self::M, v: Self::V);
    /// # Safety
    /// `*p` is readable.
    unsafe fn splat(p: *const f32) -> Self::V;
    /// `a·b + c`, one rounding.
    /// # Safety
    /// The CPU has the ISA.
    unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
}

/// An impl of [`Simd`] from one ISA's intrinsics, each method a safe wrapper's worth of code
/// whose preconditions are the trait's.
macro_rules! simd_impl {
    ($isa:ident, $v:ty, $m:ty, $lanes:expr,
     zero: $zero:expr, mask: |$cols:ident| $mask:expr,
     load: |$lp:ident| $load:expr, load_masked: |$mp:ident, $mm:ident| $load_masked:expr,
     store: |$sp:ident, $sv:ident| $store:expr,
     store_masked: |$tp:ident, $tm:ident, $tv:ident| $store_masked:expr,
     splat: |$xp:ident| $splat:expr, fma: |$fa:ident, $fb:ident, $fc:ident| $fma:expr) => {
        struct $isa;

        impl Simd for $isa {
            type V = $v;
            type M = $m;
            const LANES: usize = $lanes;
            #[inline(always)]
            unsafe fn zero() -> $v {
                // SAFETY: the caller's.
                unsafe { $zero }
            }
            #[inline(always)]
            unsafe fn mask($cols: usize) -> $m {
                $mask
            }
            #[inline(always)]
            unsafe fn load($lp: *const f32) -> $v {
                // SAFETY: the caller's.
                unsafe { $load }
            }
            #[inline(always)]
            unsafe fn load_masked($mp: *const f32, $mm: $m) -> $v {
                // SAFETY: the caller's.
                unsafe { $load_masked }
            }
            #[inline(always)]
            unsafe fn store($sp: *mut f32, $sv: $v) {
                // SAFETY: the caller's.
                unsafe { $store }
            }
            #[inline(always)]
            unsafe fn store_masked($tp: *mut f32, $tm: $m, $tv: $v) {
                // SAFETY: the caller's.
                unsafe { $store_masked }
            }
            #[inline(always)]
            unsafe fn splat($xp: *const f32) -> $v {
                // SAFETY: the caller's.
                unsafe { $splat }
            }
            #[inline(always)]
            unsafe fn fma($fa: $v, $fb: $v, $fc: $v) -> $v {
                // SAFETY: the caller's.
                unsafe { $fma }
            }
        }
    };
}

simd_impl!(Avx512, __m512, __mmask16, 16,
    zero: _mm512_setzero_ps(),
    mask: |cols| mask16(cols),
    load: |p| _mm512_loadu_ps(p),
    load_masked: |p, m| _mm512_maskz_loadu_ps(m, p),
    store: |p, v| _mm512_storeu_ps(p, v),
    store_masked: |p, m, v| _mm512_mask_storeu_ps(p, m, v),
    splat: |p| _mm512_set1_ps(*p),
    fma: |a, b, c| _mm512_fmadd_ps(a, b, c)
);

/// Lane masks for `_mm256_maskload_ps`: the first `cols` lanes of a vector.
static MASK_SRC: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];

simd_impl!(Avx2, __m256, __m256i, 8,
    zero: _mm256_setzero_ps(),
    // SAFETY: 8 − cols + 8 ≤ 16 elements of a 16-element array.
    mask: |cols| unsafe {
        _mm256_loadu_si256(MASK_SRC.as_ptr().add(8 - cols.min(8)) as *const __m256i)
    },
    load: |p| _mm256_loadu_ps(p),
    load_masked: |p, m| _mm256_maskload_ps(p, m),
    store: |p, v| _mm256_storeu_ps(p, v),
    store_masked: |p, m, v| _mm256_maskstore_ps(p, m, v),
    splat: |p| _mm256_broadcast_ss(&*p),
    fma: |a, b, c| _mm256_fmadd_ps(a, b, c)
);

/// A tile's operands, as pointers to its first element of C, A and B: C's rows (and B's) are
/// `ldc` apart, A's element (r, p) is at `r·a_rs + p·a_cs`; `nc` of its columns are valid;
/// `bias` points at its columns' bias where `init` has one.
struct Tile<'a> {
    c: *mut f32,
    ldc: usize,
    rows: usize,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    k: usize,
    nc: usize,
    init: Init<'a>,
    bias: *const f32,
}

/// Picks the const-generic tile `$f::<rows, $g…>` for a runtime row count, from the row
/// counts listed (any other count runs the 1-row tile).
macro_rules! by_rows_of {
    ($rows:expr, $f:ident, $g:tt, $args:tt, [$($n:literal)*]) => {
        match $rows {
            $($n => by_rows_of!(@call $f, $n, $g, $args),)*
            _ => by_rows_of!(@call $f, 1, $g, $args),
        }
    };
    (@call $f:ident, $n:literal, [$($g:tt),*], ($($arg:expr),*)) => {
        $f::<$n, $($g),*>($($arg),*)
    };
}

/// [`by_rows_of`] for AVX-512's tiles of 1..=14 rows.
macro_rules! by_rows {
    ($rows:expr, $f:ident, $g:tt, $($arg:expr),*) => {
        by_rows_of!($rows, $f, $g, ($($arg),*), [14 13 12 11 10 9 8 7 6 5 4 3 2])
    };
}

/// [`by_rows_of`] for AVX2's tiles of at most 6 rows.
macro_rules! by_rows6 {
    ($rows:expr, $f:ident, $g:tt, $($arg:expr),*) => {
        by_rows_of!($rows, $f, $g, ($($arg),*), [6 5 4 3 2])
    };
}

/// Runs the const-generic tile for a runtime row count, width (`wide`: two vectors), A
/// layout (`unit`: A's rows adjacent, a transposed operand, so that the broadcasts take fixed
/// offsets from one pointer instead of an address add each) and whether the tile's columns
/// are all valid (`full`: plain loads of B, which measure faster in the train step than
/// masked loads with every lane set).
macro_rules! run_tile {
    ($by_rows:ident, $tile:ident, $rows:expr, $wide:expr, $unit:expr, $full:expr, $t:expr) => {
        match ($wide, $unit, $full) {
            (true, true, true) => $by_rows!($rows, $tile, [2, true, true], $t),
            (true, false, true) => $by_rows!($rows, $tile, [2, false, true], $t),
            (false, true, true) => $by_rows!($rows, $tile, [1, true, true], $t),
            (false, false, true) => $by_rows!($rows, $tile, [1, false, true], $t),
            (true, true, false) => $by_rows!($rows, $tile, [2, true, false], $t),
            (true, false, false) => $by_rows!($rows, $tile, [2, false, false], $t),
            (false, true, false) => $by_rows!($rows, $tile, [1, true, false], $t),
            (false, false, false) => $by_rows!($rows, $tile, [1, false, false], $t),
        }
    };
}

/// Picks the const-generic column count (1..=8) of [`tail_t512`].
macro_rules! by_cols {
    ($nc:expr, $f:ident, $t:expr) => {
        match $nc {
            8 => $f::<8>($t),
            7 => $f::<7>($t),
            6 => $f::<6>($t),
            5 => $f::<5>($t),
            4 => $f::<4>($t),
            3 => $f::<3>($t),
            2 => $f::<2>($t),
            _ => $f::<1>($t),
        }
    };
}

/// One block of `op.m` rows (at most a tile's), all n columns, in tiles of two vectors and a
/// last one of one where at most one vector's columns are left; `tail(t)` takes a tile
/// instead where it returns true, and `tile(t, wide, unit, full)` runs one.
///
/// # Safety
/// The CPU has `I`'s ISA; `op` and `c` hold what [`check`](super::check) asks of them.
#[inline(always)]
unsafe fn rows<I: Simd>(
    c: &mut [f32],
    op: &Operands,
    tail: impl Fn(&Tile) -> bool,
    tile: impl Fn(&Tile, bool, bool, bool),
) {
    let (cp, ap, bp) = (c.as_mut_ptr(), op.a.as_ptr(), op.b.as_ptr());
    let n = op.n;
    let mut j0 = 0;
    while j0 < n {
        let nc = (n - j0).min(2 * I::LANES);
        let bias = match op.init {
            Init::Bias(v) => v.as_ptr().wrapping_add(j0),
            _ => std::ptr::null(),
        };
        let t = Tile {
            c: cp.wrapping_add(j0),
            ldc: n,
            rows: op.m,
            a: ap,
            a_rs: op.a_rs,
            a_cs: op.a_cs,
            b: bp.wrapping_add(j0),
            k: op.k,
            nc,
            init: op.init,
            bias,
        };
        if tail(&t) {
            break;
        }
        tile(
            &t,
            nc > I::LANES,
            op.a_rs == 1,
            nc == I::LANES || nc == 2 * I::LANES,
        );
        j0 += nc;
    }
}

/// One block of at most 14 rows, in tiles of 32 columns (2 zmm) and a last one of 16 where
/// at most 16 columns are left ([`tail_t512`] where at most 8 are and A's rows are adjacent).
///
/// # Safety
/// The CPU has AVX-512F and FMA; `op` and `c` hold what [`check`](super::check) asks.
#[target_feature(enable = "avx512f,fma")]
pub(super) unsafe fn rows512(c: &mut [f32], op: &Operands) {
    // SAFETY (all three): the caller's; each tile covers columns of the rows it checked.
    unsafe {
        rows::<Avx512>(
            c,
            op,
            |t| {
                let go = t.a_rs == 1 && t.nc <= 8;
                if go {
                    by_cols!(t.nc, tail_t512, t);
                }
                go
            },
            |t, wide, unit, full| run_tile!(by_rows, tile512, t.rows, wide, unit, full, t),
        )
    }
}

/// One block of at most 6 rows in tiles of 16 columns (2 ymm) and a last one of 8.
///
/// # Safety
/// The CPU has AVX2 and FMA; `op` and `c` hold what [`check`](super::check) asks.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn rows256(c: &mut [f32], op: &Operands) {
    // SAFETY (both): the caller's; each tile covers columns of the rows it checked.
    unsafe {
        rows::<Avx2>(
            c,
            op,
            |_| false,
            |t, wide, unit, full| run_tile!(by_rows6, tile256, t.rows, wide, unit, full, t),
        )
    }
}

/// [`tile`] on AVX-512.
#[target_feature(enable = "avx512f,fma")]
unsafe fn tile512<const MR: usize, const NV: usize, const UNIT: bool, const FULL: bool>(t: &Tile) {
    // SAFETY: the caller's, with AVX-512F and FMA.
    unsafe { tile::<Avx512, MR, NV, UNIT, FULL>(t) }
}

/// [`tile`] on AVX2.
#[target_feature(enable = "avx2,fma")]
unsafe fn tile256<const MR: usize, const NV: usize, const UNIT: bool, const FULL: bool>(t: &Tile) {
    // SAFETY: the caller's, with AVX2 and FMA.
    unsafe { tile::<Avx2, MR, NV, UNIT, FULL>(t) }
}

/// MR rows × NV vectors of columns (the first `nc` valid), accumulated over all k in
/// registers; `UNIT`: A's rows are adjacent (`a_rs` = 1); `FULL`: all NV vectors' columns are
/// valid.
///
/// # Safety
/// The CPU has `I`'s ISA; the tile lies inside the rows and columns its block checked.
#[inline(always)]
unsafe fn tile<I: Simd, const MR: usize, const NV: usize, const UNIT: bool, const FULL: bool>(
    t: &Tile,
) {
    let &Tile {
        c,
        ldc,
        a,
        a_rs,
        a_cs,
        b,
        k,
        nc,
        ..
    } = t;
    let ldb = ldc;
    let l = I::LANES;
    // SAFETY: every pointer below stays inside the rows and columns the caller checked;
    // masked-off lanes are neither read nor written.
    unsafe {
        let masks = [I::mask(nc), I::mask(nc.saturating_sub(l))];
        let mut acc = start::<I, MR, NV>(c, ldc, t.init, t.bias, &masks);
        for p in 0..k {
            let brow = b.add(p * ldb);
            // B's rows (and a transposed A's) are a stride apart, which the hardware
            // prefetchers follow poorly when they come from L3 (a member's weights, the
            // activations kept since the forward): fetch PF rows ahead, every cache line of
            // the tile's row of B.
            _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb) as *const i8);
            if NV * l > 16 {
                _mm_prefetch::<_MM_HINT_T0>(brow.wrapping_add(PF * ldb + 16) as *const i8);
            }
            if UNIT {
                _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PF) * a_cs) as *const i8);
            }
            let mut bv = [I::zero(); NV];
            for (v, bv) in bv.iter_mut().enumerate() {
                *bv = if FULL {
                    I::load(brow.add(l * v))
                } else {
                    I::load_masked(brow.add(l * v), masks[v])
                };
            }
            let acol = a.add(p * a_cs);
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = I::splat(acol.add(if UNIT { r } else { r * a_rs }));
                for v in 0..NV {
                    acc[v] = I::fma(x, bv[v], acc[v]);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, acc) in acc.iter().enumerate() {
                let p = c.add(r * ldc + l * v);
                if FULL {
                    I::store(p, *acc);
                } else {
                    I::store_masked(p, masks[v], *acc);
                }
            }
        }
    }
}

/// A tile's accumulators as `init` starts them: zero, C's values (rows `ldc` apart) or the
/// bias at `bias`, the lanes of `masks` per vector.
///
/// # Safety
/// The CPU has `I`'s ISA; the lanes of `masks` at C's MR rows (or at `bias`) are readable.
#[inline(always)]
unsafe fn start<I: Simd, const MR: usize, const NV: usize>(
    c: *const f32,
    ldc: usize,
    init: Init,
    bias: *const f32,
    masks: &[I::M; 2],
) -> [[I::V; NV]; MR] {
    let l = I::LANES;
    // SAFETY: the caller's.
    unsafe {
        let mut acc = [[I::zero(); NV]; MR];
        match init {
            Init::Zero => {}
            Init::Dst => {
                for (r, acc) in acc.iter_mut().enumerate() {
                    for (v, acc) in acc.iter_mut().enumerate() {
                        *acc = I::load_masked(c.add(r * ldc + l * v), masks[v]);
                    }
                }
            }
            Init::Bias(_) => {
                for v in 0..NV {
                    let bv = I::load_masked(bias.add(l * v), masks[v]);
                    for acc in acc.iter_mut() {
                        acc[v] = bv;
                    }
                }
            }
        }
        acc
    }
}

/// The last NC ≤ 8 columns of a block of at most 14 rows when A's rows are adjacent (a
/// transposed operand, as in the weight gradients): the rows go across one vector and each
/// column has an accumulator, so a k step is one load of A and NC broadcasts of B for NC
/// FMAs on whole rows, where the row-wise tile spends 14 broadcasts on FMAs of NC of 16
/// lanes (measured faster on the weight gradients' shapes).
/// Each element is still one chain of FMAs over k in order: the same bits.
#[target_feature(enable = "avx512f,fma")]
unsafe fn tail_t512<const NC: usize>(t: &Tile) {
    let &Tile {
        c,
        ldc,
        rows,
        a,
        a_cs,
        b,
        k,
        init,
        bias,
        ..
    } = t;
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

/// The 8 × 8 blocks of `dst = src^T` (src rows × cols) that lie wholly inside it, each
/// through eight AVX registers (unpack, shuffle, lane permute); the strips left over are
/// the caller's. Returns the XOR of the bits of the elements it moved. A column strip of
/// blocks at a time, so that each row of dst is written in order (a row of blocks at a
/// time measures slower).
#[target_feature(enable = "avx")]
pub(super) unsafe fn transpose_blocks8(
    src: &[f32],
    rows: usize,
    cols: usize,
    dst: &mut [f32],
) -> u32 {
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
