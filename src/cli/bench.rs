use clap::Subcommand;

use crate::backend::Backend;
use crate::dynamics::bench::bench_ensemble;
use crate::env::bench::bench_env;
use crate::policy::bench::{bench_mopo_epoch, bench_sac_update};

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// HalfCheetah env steps/s against the raw `mj_step` rate, in one process on one thread.
    Env {
        /// Env steps per repetition (raw loop: 5× as many `mj_step`s).
        #[arg(long, default_value_t = 200_000)]
        steps: usize,
        /// Repetitions; the best rate of each loop is reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Dynamics ensemble: one training step (7 members, batch 256) and 50k-row inference with
    /// MOPO sampling and penalty.
    Ensemble {
        /// Timed training steps.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Timed inference passes.
        #[arg(long, default_value_t = 3)]
        reps: usize,
        /// Rows per inference pass.
        #[arg(long, default_value_t = 50_000)]
        rows: usize,
        /// Inference threads (the train step is single-threaded; burn always uses one).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Network backend: native (src/nn) or burn (needs a build with `--features burn`).
        #[arg(long, value_enum, default_value_t = Backend::Native)]
        backend: Backend,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// One MOPO epoch: a 50,000 × 5 rollout through the ensemble plus 1000 SAC updates.
    MopoEpoch {
        /// Rollouts started per epoch.
        #[arg(long, default_value_t = 50_000)]
        rollout_batch: usize,
        /// Rollout length h.
        #[arg(long, default_value_t = 5)]
        horizon: usize,
        /// SAC updates per epoch.
        #[arg(long, default_value_t = 1000)]
        updates: usize,
        /// Rollout (ensemble inference) threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// One SAC update (critic + actor + α + Polyak, batch 256, 256×256 nets), median ms.
    Sac {
        /// Timed updates.
        #[arg(long, default_value_t = 2000)]
        updates: usize,
        /// Untimed warm-up updates.
        #[arg(long, default_value_t = 200)]
        warmup: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(c: BenchCommand) -> anyhow::Result<()> {
    match c {
        BenchCommand::Env {
            steps,
            repeats,
            json,
        } => {
            let r = bench_env(steps, repeats)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "raw mj_step:     {:>10.0} steps/s  (= {:.0} env-step equivalents/s)",
                    r.raw_mj_steps_per_s,
                    r.raw_mj_steps_per_s / 5.0
                );
                println!("HalfCheetah env: {:>10.0} env steps/s", r.env_steps_per_s);
                println!(
                    "env / raw:       {:>10.3}  (target >= 0.95)",
                    r.env_over_raw
                );
            }
            Ok(())
        }
        BenchCommand::Ensemble {
            steps,
            reps,
            rows,
            threads,
            backend,
            json,
        } => {
            let r = bench_ensemble(steps, reps, rows, threads, backend)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "ensemble train step (7 × 23→200×4→36, batch 256, {}): median {:.2} ms",
                    r.backend, r.train_step_median_ms
                );
                println!(
                    "ensemble inference + sampling + penalty, {} rows × 7: median {:.3} s ({} thread(s))",
                    r.inference_rows, r.inference_50k_median_s, r.inference_threads
                );
            }
            Ok(())
        }
        BenchCommand::MopoEpoch {
            rollout_batch,
            horizon,
            updates,
            threads,
            json,
        } => {
            let r = bench_mopo_epoch(rollout_batch, horizon, updates, threads);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "MOPO epoch: rollout {}×{} {:.2} s + {} SAC updates {:.2} s = {:.2} s ({} rollout thread(s))",
                    r.rollout_batch,
                    r.horizon,
                    r.rollout_s,
                    r.updates,
                    r.updates_s,
                    r.epoch_s,
                    r.rollout_threads
                );
            }
            Ok(())
        }
        BenchCommand::Sac {
            updates,
            warmup,
            json,
        } => {
            let r = bench_sac_update(updates, warmup);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!(
                    "SAC update (batch 256): median {:.2} ms  mean {:.2}  p10 {:.2}  p90 {:.2}  ({} updates, 1 thread)",
                    r.median_ms, r.mean_ms, r.p10_ms, r.p90_ms, r.updates
                );
            }
            Ok(())
        }
    }
}
