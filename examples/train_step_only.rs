//! The ensemble's train step alone (7 × 23→200×4→36, batch 256), for profiling it without the
//! inference pass `bench ensemble` also runs:
//!
//!     cargo build --release --example train_step_only
//!     perf record -g target/release/examples/train_step_only 600 1
//!
//! Arguments: steps (default 600), threads (default 1).
use mopo_rex::bench::dynamics::{EnsembleBenchPlan, bench_ensemble};
use mopo_rex::nn::backend::Backend;

mod common;
use common::arg;

fn main() {
    let (steps, threads) = (arg(1, 600), arg(2, 1));
    // Ten untimed steps first; one inference pass of 100 rows (bench_ensemble always runs one).
    let plan = EnsembleBenchPlan {
        steps,
        warmup: 10,
        passes: 1,
        pass_warmup: 0,
        rows: 100,
    };
    let b = bench_ensemble(plan, threads, Backend::Native).expect("native backend");
    println!(
        "train step: median {:.2} ms (p10 {:.2}) over {steps} steps, {threads} thread(s)",
        b.train_step_median_ms, b.train_step_p10_ms
    );
}
