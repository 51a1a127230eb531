//! The one matrix product everything else is built on: a checked, row-major wrapper over the
//! `gemm` crate (AVX-512/AVX2/FMA kernels picked at run time). Single-threaded, so results are
//! bit-for-bit reproducible.
#![allow(unsafe_code)]

use super::simd::Isa;

/// The kernel level gemm 0.19 dispatches to: its own run-time choice (AVX-512 when built with
/// the `avx512` feature and the CPU has AVX-512F, else AVX2/FMA when the CPU has FMA, else
/// scalar), which `MOPO_REX_ISA` cannot change — gemm exposes no switch, only its Cargo
/// feature.
pub fn isa() -> Isa {
    if cfg!(feature = "avx512") && std::arch::is_x86_feature_detected!("avx512f") {
        Isa::Avx512
    } else if std::arch::is_x86_feature_detected!("fma") {
        Isa::Avx2
    } else {
        Isa::Scalar
    }
}

/// The core's practical single-thread FMA rate: the best of `reps` n×n×n SGEMMs through
/// [`matmul`], in GFLOP/s (2·n³ FLOP each).
pub fn sgemm_peak_gflops(n: usize, reps: usize) -> f64 {
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i % 97) as f32 - 48.0) / 97.0)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i % 89) as f32 - 44.0) / 89.0)
        .collect();
    let mut c = vec![0.0f32; n * n];
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) + 1 {
        let t = std::time::Instant::now();
        matmul(&mut c, &a, false, &b, false, n, n, n, false);
        std::hint::black_box(&c);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best / 1e9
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

/// `dst (m×n) = [dst +] op(a) · op(b)`, all row-major. `op(a)` is m×k: `a` is stored m×k, or
/// k×m when `a_t`. `op(b)` is k×n: `b` is stored k×n, or n×k when `b_t`.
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
    assert_eq!(dst.len(), m * n, "matmul: dst is not {m}×{n}");
    assert_eq!(a.len(), m * k, "matmul: a is not {m}×{k}");
    assert_eq!(b.len(), k * n, "matmul: b is not {k}×{n}");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    let (a_rs, a_cs) = if a_t {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (b_rs, b_cs) = if b_t {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: the asserts above guarantee that every index the strides describe lies inside
    // the three slices; dst does not alias a or b (it is a distinct &mut).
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
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], a_t: bool, b: &[f32], b_t: bool, m: usize, n: usize, k: usize) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    let x = if a_t { a[p * m + i] } else { a[i * k + p] };
                    let y = if b_t { b[j * k + p] } else { b[p * n + j] };
                    out[i * n + j] += x * y;
                }
            }
        }
        out
    }

    #[test]
    fn all_transposes_match_naive() {
        for (m, n, k) in [
            (7, 5, 9),
            (4, 8, 5),
            (8, 8, 5),
            (5, 8, 8),
            (1, 6, 256),
            (256, 256, 256),
            (33, 17, 65),
        ] {
            let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
            for a_t in [false, true] {
                for b_t in [false, true] {
                    let want = naive(&a, a_t, &b, b_t, m, n, k);
                    let mut got = vec![1.0; m * n];
                    matmul(&mut got, &a, a_t, &b, b_t, m, n, k, false);
                    for (x, y) in got.iter().zip(&want) {
                        assert!(
                            (x - y).abs() < 1e-4 * (1.0 + y.abs()),
                            "{m}x{n}x{k} a_t={a_t} b_t={b_t}: {x} vs {y}"
                        );
                    }
                    let mut acc = vec![1.0; m * n];
                    matmul(&mut acc, &a, a_t, &b, b_t, m, n, k, true);
                    for (x, y) in acc.iter().zip(&want) {
                        assert!(
                            (x - (y + 1.0)).abs() < 1e-4 * (1.0 + y.abs()),
                            "{m}x{n}x{k} a_t={a_t} b_t={b_t}: {x} vs {}",
                            y + 1.0
                        );
                    }
                }
            }
        }
    }
}
