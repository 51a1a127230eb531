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

/// Every kernel level the CPU has gives the bits of the scalar `mul_add` chain, for every
/// start (zero, dst, bias), odd shapes and a transposed A.
#[test]
fn kernels_match_the_scalar_chain_bit_for_bit() {
    let mut levels = vec![Isa::Scalar];
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            levels.push(Isa::Avx2);
        }
        if cfg!(feature = "avx512") && std::arch::is_x86_feature_detected!("avx512f") {
            levels.push(Isa::Avx512);
        }
    }
    for (m, n, k) in [
        (1, 1, 1),
        (9, 33, 7),
        (23, 200, 256),
        (17, 36, 200),
        (6, 8, 3),
        (13, 47, 0),
        // Every AVX-512 tile kind: two vectors and one, all columns valid or not.
        (14, 48, 9),
        (3, 20, 5),
        // The transposed tail's column counts (A transposed), k = 0 among them.
        (16, 37, 11),
        (5, 40, 0),
        (29, 71, 19),
    ] {
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.01 - 0.2).collect();
        let start: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.05).sin()).collect();
        for a_t in [false, true] {
            let (rs, cs) = if a_t { (1, m) } else { (k, 1) };
            for init in [Init::Zero, Init::Dst, Init::Bias(&bias)] {
                let mut want = start.clone();
                let op = Operands {
                    a: &a,
                    a_rs: rs,
                    a_cs: cs,
                    b: &b,
                    m,
                    n,
                    k,
                    init,
                };
                gemm_with(Isa::Scalar, &mut want, &op, &mut |_, _| {});
                for &isa in &levels {
                    let mut got = start.clone();
                    let mut seen = 0;
                    gemm_with(isa, &mut got, &op, &mut |i0, rows| {
                        assert_eq!(i0 * n, seen);
                        seen += rows.len();
                    });
                    assert_eq!(seen, m * n);
                    assert!(
                        got.iter()
                            .zip(&want)
                            .all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{isa:?} {m}x{n}x{k} a_t={a_t} {init:?}"
                    );
                }
            }
        }
    }
}

/// The blocked transpose and its left-over strips, on shapes with and without whole
/// 8 × 8 blocks.
#[test]
fn transpose_is_exact_on_every_shape() {
    for (rows, cols) in [
        (1, 1),
        (3, 9),
        (8, 8),
        (16, 24),
        (23, 200),
        (200, 36),
        (17, 33),
    ] {
        let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
        let mut dst = vec![-1.0; rows * cols];
        transpose(&src, rows, cols, &mut dst);
        for r in 0..rows {
            for c in 0..cols {
                assert_eq!(
                    dst[c * rows + r],
                    src[r * cols + c],
                    "{rows}×{cols} at {r},{c}"
                );
            }
        }
    }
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
