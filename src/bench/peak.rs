//! The core's peaks, which every `bench` figure is set against: the practical single-thread
//! SGEMM rate (a large product through the `gemm` crate's packed panels) and the FMA ceiling of
//! the GEMM's kernel level (chains of register-only fused multiply-adds).
// The FMA chains are AVX-512/AVX2 intrinsics behind run-time feature checks, and the SGEMM is
// the `gemm` crate's raw-pointer entry point: both need `unsafe`, each call with its SAFETY note.
#![allow(unsafe_code)]

use crate::nn::gemm::isa;
use crate::nn::simd::Isa;

/// The core's practical single-thread FMA rate: the best of `reps` n×n×n SGEMMs through the
/// `gemm` crate (packed panels, its widest kernels), in GFLOP/s (2·n³ FLOP each).
pub(crate) fn sgemm_peak_gflops(n: usize, reps: usize) -> f64 {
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
        crate_sgemm(&mut c, &a, &b, n);
        std::hint::black_box(&c);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

/// The core's FMA ceiling on the GEMM's kernel level: sixteen independent chains of vector
/// fused multiply-adds in registers, no memory traffic, the best of six runs, in GFLOP/s.
/// No product can beat it; the SGEMM peak is what a tuned product reaches of it.
pub(crate) fn fma_peak_gflops() -> f64 {
    fma_peak_gflops_on(1)
}

/// [`fma_peak_gflops`] on `threads` threads at once, their total: each run starts them
/// together and ends with the slowest. On a VM whose virtual CPUs are at times two hardware
/// threads of one physical core, two threads read about one core's ceiling then, and twice
/// it when the host puts them on separate cores.
#[allow(unsafe_code)]
pub(crate) fn fma_peak_gflops_on(threads: usize) -> f64 {
    const ITERS: usize = 4_000_000;
    let threads = threads.max(1);
    let (lanes, run): (usize, fn(usize) -> f32) = match isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: isa() is AVX-512 only where the CPU has AVX-512F and FMA.
        Isa::Avx512 => (16, |n| unsafe { x86::fma_chains512(n) }),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: isa() is AVX2 only where the CPU has AVX2 and FMA.
        Isa::Avx2 => (8, |n| unsafe { x86::fma_chains256(n) }),
        _ => (1, fma_chains_scalar),
    };
    // The same FLOPs on every level: the scalar chains' `mul_add` may be a library call.
    let iters = ITERS * lanes / 16;
    const RUNS: usize = 6;
    let start = std::sync::Barrier::new(threads);
    let timed = || -> Vec<f64> {
        (0..RUNS)
            .map(|_| {
                start.wait();
                let t = std::time::Instant::now();
                std::hint::black_box(run(std::hint::black_box(iters)));
                t.elapsed().as_secs_f64()
            })
            .collect()
    };
    let per_thread: Vec<Vec<f64>> = if threads == 1 {
        vec![timed()]
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads).map(|_| s.spawn(timed)).collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("FMA ceiling thread"))
                .collect()
        })
    };
    let best = (0..RUNS)
        .map(|r| per_thread.iter().map(|t| t[r]).fold(0.0, f64::max))
        .fold(f64::INFINITY, f64::min);
    (threads * 16 * lanes * 2 * iters) as f64 / best / 1e9
}

fn fma_chains_scalar(iters: usize) -> f32 {
    let mut acc = [1.0f32; 16];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

/// C = A·B through the `gemm` crate, all n×n row-major (the peak measurement only).
fn crate_sgemm(c: &mut [f32], a: &[f32], b: &[f32], n: usize) {
    assert!(a.len() == n * n && b.len() == n * n && c.len() == n * n);
    // SAFETY: all three are n×n with the strides given; c does not alias a or b.
    unsafe {
        gemm::gemm(
            n,
            n,
            n,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            n as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// Sixteen chains of `iters` AVX-512 FMAs each, in registers ([`super::fma_peak_gflops`]).
    #[target_feature(enable = "avx512f,fma")]
    pub fn fma_chains512(iters: usize) -> f32 {
        let (x, y) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        let mut acc = [_mm512_set1_ps(1.0); 16];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm512_fmadd_ps(*a, x, y);
            }
        }
        let s = acc
            .iter()
            .fold(_mm512_setzero_ps(), |s, &a| _mm512_add_ps(s, a));
        _mm512_reduce_add_ps(s)
    }

    /// As [`fma_chains512`] with AVX2 vectors.
    #[target_feature(enable = "avx2,fma")]
    pub fn fma_chains256(iters: usize) -> f32 {
        let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); 16];
        for _ in 0..iters {
            for a in acc.iter_mut() {
                *a = _mm256_fmadd_ps(*a, x, y);
            }
        }
        let s = acc
            .iter()
            .fold(_mm256_setzero_ps(), |s, &a| _mm256_add_ps(s, a));
        let mut out = [0.0f32; 8];
        // SAFETY: out holds eight floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
        out.iter().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fma_ceiling_runs_on_any_thread_count() {
        // A rate on every count (more threads than cores too); how high is the bench's to say.
        for threads in [1, 2, 3] {
            let g = fma_peak_gflops_on(threads);
            assert!(g.is_finite() && g > 0.0, "{threads} threads: {g}");
        }
    }
}
