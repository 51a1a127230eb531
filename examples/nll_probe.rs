//! The Gaussian NLL kernel alone on one block of the train step's head (16 rows × 18 outputs),
//! for timing it apart from the products around it:
//!
//!     cargo build --release --example nll_probe && target/release/examples/nll_probe
//!
//! Argument: repetitions (default 20000).
use mopo_rex::nn::simd::{NllBlock, gaussian_nll};

mod common;
use common::arg;

fn main() {
    let reps = arg(1, 20_000);
    let n = 16 * 18;
    let wave = |s: f32| {
        (0..n)
            .map(|i| (i as f32 * 0.37 + s).sin())
            .collect::<Vec<f32>>()
    };
    let (mu, raw, target) = (wave(0.1), wave(0.7), wave(1.3));
    let (max, min) = (vec![0.5f32; n], vec![-10f32; n]);
    let mut o: Vec<Vec<f32>> = (0..6).map(|_| vec![0.0; n]).collect();
    let t0 = std::time::Instant::now();
    for _ in 0..reps {
        let [term, d_mu, d_lv, g_raw, g_max, g_min] = &mut o[..] else {
            unreachable!("six outputs")
        };
        let b = NllBlock {
            mu: &mu,
            raw: &raw,
            target: &target,
            max: &max,
            min: &min,
            term,
            d_mu,
            d_lv,
            g_raw,
            g_max,
            g_min,
        };
        gaussian_nll(b, 1.0 / 18.0);
        std::hint::black_box(&o);
    }
    let per = t0.elapsed().as_secs_f64() / reps as f64;
    println!(
        "{:.2} µs per block of {n} ({:.2} ns per element); {:.1} µs per member of 256 rows",
        per * 1e6,
        per * 1e9 / n as f64,
        per * 16e6
    );
}
