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
pub(crate) fn isa() -> Isa {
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
pub(crate) fn mlp_flops(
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

/// The operands of `dst (m×n, row-major) = init + A·B`: A's element (i, p) is
/// `a[i·a_rs + p·a_cs]` (any strides: A may be a transposed view) and `b` is row-major k×n.
#[derive(Clone, Copy, Debug)]
pub struct Operands<'a> {
    pub a: &'a [f32],
    pub a_rs: usize,
    pub a_cs: usize,
    pub b: &'a [f32],
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub init: Init<'a>,
}

/// `dst (m×n, row-major) = init + A·B` of `op`. `epi(i0, rows)` is called on each finished
/// block of rows, first row i0, in order.
pub fn gemm_into(dst: &mut [f32], op: &Operands, epi: &mut dyn FnMut(usize, &mut [f32])) {
    if crate_is_faster(op.n, op.k) && isa() != Isa::Scalar {
        return crate_gemm(dst, op, epi);
    }
    gemm_with(isa(), dst, op, epi)
}

/// Shapes where the `gemm` crate's packed panels measure faster than [`gemm_with`]'s kernels
/// (SAC's 256 × 256 layers, whose right operand no longer fits L1 in a column tile, and
/// outputs narrower than a vector, such as a critic's Q). Its results are deterministic too,
/// though not the bits of the scalar chain.
fn crate_is_faster(n: usize, k: usize) -> bool {
    n < 8 || (n >= 256 && k >= 256)
}

/// Panics unless `dst`, `b`, A's strides and a bias fit the shape of `op`.
fn check(dst: &[f32], op: &Operands) {
    let Operands {
        a,
        a_rs,
        a_cs,
        b,
        m,
        n,
        k,
        init,
    } = *op;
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
}

/// [`gemm_into`] through the `gemm` crate, the epilogue on all rows at the end.
fn crate_gemm(dst: &mut [f32], op: &Operands, epi: &mut dyn FnMut(usize, &mut [f32])) {
    check(dst, op);
    let Operands {
        a,
        a_rs,
        a_cs,
        b,
        m,
        n,
        k,
        init,
    } = *op;
    if m == 0 || n == 0 {
        return;
    }
    let accumulate = match init {
        Init::Zero => false,
        Init::Dst => true,
        Init::Bias(bias) => {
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
        // SAFETY: `check` bounds every index the strides describe inside the three slices;
        // dst does not alias a or b (it is a distinct &mut).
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
fn gemm_with(isa: Isa, dst: &mut [f32], op: &Operands, epi: &mut dyn FnMut(usize, &mut [f32])) {
    check(dst, op);
    let Operands {
        a, a_rs, m, n, k, ..
    } = *op;
    if m == 0 || n == 0 {
        return;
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
        // The block's rows of A, as a product of its own.
        let op = Operands {
            a: if k == 0 { &a[..0] } else { &a[i0 * a_rs..] },
            m: rows,
            ..*op
        };
        match isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                // SAFETY: isa() found AVX-512F and FMA on this CPU; `check` bounds every
                // index the kernel reads (A rows i0..i0+rows, all of B and bias) and writes
                // (this block of dst).
                unsafe { x86::rows512(block, &op) }
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                // SAFETY: as above, with AVX2 and FMA found.
                unsafe { x86::rows256(block, &op) }
            }
            _ => rows_scalar(block, &op),
        }
        epi(i0, block);
        i0 += rows;
    }
}

/// The reference every kernel reproduces bit for bit: one `mul_add` chain per element.
fn rows_scalar(c: &mut [f32], op: &Operands) {
    let Operands {
        a,
        a_rs,
        a_cs,
        b,
        m: rows,
        n,
        k,
        init,
    } = *op;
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
mod x86;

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

/// The operands of [`matmul_epi`]: `op(a)` is m×k, `a` stored m×k, or k×m when `a_t`;
/// `op(b)` is k×n, `b` stored k×n, or n×k when `b_t`; `accumulate` adds to dst.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatMul<'a> {
    pub a: &'a [f32],
    pub a_t: bool,
    pub b: &'a [f32],
    pub b_t: bool,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub accumulate: bool,
}

/// `dst (m×n) = [dst +] op(a) · op(b)`, all row-major. `op(a)` is m×k: `a` is stored m×k, or
/// k×m when `a_t`. `op(b)` is k×n: `b` is stored k×n, or n×k when `b_t` (then it is transposed
/// into a scratch buffer first, as the kernels want B's rows contiguous).
#[allow(clippy::too_many_arguments)] // BLAS's sgemm shape, which the tests and callers read as such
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
    let op = MatMul {
        a,
        a_t,
        b,
        b_t,
        m,
        n,
        k,
        accumulate,
    };
    matmul_epi(dst, &op, &mut |_, _| {})
}

/// [`matmul`] with an epilogue on each finished block of rows (see [`gemm_into`]).
pub(crate) fn matmul_epi(dst: &mut [f32], op: &MatMul, epi: &mut dyn FnMut(usize, &mut [f32])) {
    let MatMul {
        a,
        a_t,
        b,
        b_t,
        m,
        n,
        k,
        accumulate,
    } = *op;
    assert_eq!(a.len(), m * k, "matmul: a is not {m}×{k}");
    assert_eq!(b.len(), k * n, "matmul: b is not {k}×{n}");
    let (a_rs, a_cs) = if a_t { (1, m) } else { (k, 1) };
    let init = if accumulate { Init::Dst } else { Init::Zero };
    let op = Operands {
        a,
        a_rs,
        a_cs,
        b,
        m,
        n,
        k,
        init,
    };
    if b_t {
        TRANSPOSED.with(|t| {
            let mut t = t.borrow_mut();
            t.resize(k * n, 0.0);
            transpose(b, n, k, &mut t);
            gemm_into(dst, &Operands { b: &t, ..op }, epi);
        });
    } else {
        gemm_into(dst, &op, epi);
    }
}

#[cfg(test)]
mod tests;
