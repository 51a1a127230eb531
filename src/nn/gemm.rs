//! The one matrix product everything else is built on: a checked, row-major wrapper over the
//! `gemm` crate (AVX-512/AVX2/FMA kernels picked at run time). Single-threaded, so results are
//! bit-for-bit reproducible.
#![allow(unsafe_code)]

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
