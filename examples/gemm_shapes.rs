//! GFLOP/s of the crate's GEMM on the ensemble's matrix shapes, with the operands in cache
//! (one set) or rotating through `sets` sets (more than L2 holds, as in a train step):
//!
//!     cargo run --release --example gemm_shapes -- 1
//!     cargo run --release --example gemm_shapes -- 16
//!     cargo run --release --example gemm_shapes -- 16 0   # the first shape only
//!
//! Compare with the SGEMM peak that `mopo-rex bench ensemble` prints.
use std::time::Instant;

use mopo_rex::nn::gemm::{Init, Operands, gemm_into};

mod common;
use common::arg;

fn main() {
    let (sets, only) = (arg(1, 1), arg(2, usize::MAX));
    // (m, n, k, A transposed): forward 256×200×200, weight gradient 200×200×256 (Aᵀ), the
    // first and last layers' products.
    let shapes = [
        (256, 200, 200, false),
        (200, 200, 256, true),
        (256, 200, 23, false),
        (256, 36, 200, false),
        (23, 200, 256, true),
        (200, 36, 256, true),
        (256, 200, 36, false),
        // One block of 14 rows × one 32-column tile, all in L1: the kernel's own ceiling.
        (14, 32, 200, false),
    ];
    for (i, (m, n, k, tr)) in shapes.into_iter().enumerate() {
        if only != usize::MAX && i != only {
            continue;
        }
        let fill = |len: usize, s: usize, q: usize| -> Vec<f32> {
            (0..len).map(|i| ((i + s) % q) as f32 * 0.1).collect()
        };
        let a: Vec<Vec<f32>> = (0..sets).map(|s| fill(m * k, s, 7)).collect();
        let b: Vec<Vec<f32>> = (0..sets).map(|s| fill(k * n, s, 5)).collect();
        let mut c = vec![vec![0f32; m * n]; sets];
        let (rs, cs) = if tr { (1, m) } else { (k, 1) };
        let reps = 1000;
        let mut best = f64::MAX;
        for _ in 0..5 {
            let t = Instant::now();
            for r in 0..reps {
                let s = r % sets;
                let op = Operands {
                    a: &a[s],
                    a_rs: rs,
                    a_cs: cs,
                    b: &b[s],
                    m,
                    n,
                    k,
                    init: Init::Zero,
                };
                gemm_into(&mut c[s], &op, &mut |_, _| {});
            }
            best = best.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        let gflops = 2.0 * (m * n * k) as f64 / best / 1e9;
        println!(
            "{m}×{n}×{k}{}: {:.1} µs, {gflops:.1} GFLOP/s ({sets} operand set(s))",
            if tr { " (Aᵀ)" } else { "" },
            best * 1e6
        );
    }
}
