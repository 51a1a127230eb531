//! The ensemble's inference pass alone (50,000 rows × 7 members, with MOPO's sampling and
//! penalty), for profiling it without the train steps `bench ensemble` also runs:
//!
//!     cargo build --release --example inference_only
//!     perf record -g target/release/examples/inference_only 10 1
//!
//! Arguments: passes (default 10), threads (default 1).
use mopo_rex::bench::dynamics::{EnsembleBenchPlan, bench_ensemble};
use mopo_rex::nn::backend::Backend;

mod common;
use common::arg;

fn main() {
    let (passes, threads) = (arg(1, 10), arg(2, 1));
    // No train steps; one untimed pass first.
    let plan = EnsembleBenchPlan {
        steps: 0,
        warmup: 0,
        passes,
        pass_warmup: 1,
        rows: 50_000,
    };
    let b = bench_ensemble(plan, threads, Backend::Native).expect("native backend");
    println!(
        "inference of 50000 rows: median {:.3} s over {passes} passes, {threads} thread(s)",
        b.inference_50k_median_s
    );
}
