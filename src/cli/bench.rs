use clap::Subcommand;

use crate::bench::dynamics::{EnsembleBenchPlan, bench_ensemble};
use crate::bench::env::bench_env;
use crate::bench::policy::{bench_mopo_epoch, bench_sac_update};
use crate::nn::backend::Backend;

/// What a benchmark ran on: the CPU, the kernel levels dispatched to, and the core's practical
/// peak (a large single-thread SGEMM, measured in the same run).
#[derive(Debug, serde::Serialize)]
struct Machine {
    cpu: String,
    cores: usize,
    /// Level of the element-wise kernels (capped by MOPO_REX_ISA).
    elementwise_isa: &'static str,
    /// Level of the GEMM kernels (capped by MOPO_REX_ISA; see `nn::gemm::isa`).
    gemm_isa: &'static str,
    isa_cap: Option<String>,
    sgemm_n: usize,
    sgemm_peak_gflops: f64,
    /// The FMA ceiling of the GEMM's kernel level (`bench::peak::fma_peak_gflops`).
    fma_peak_gflops: f64,
    /// Threads of the benchmark.
    threads: usize,
    /// With more than one thread: the FMA ceiling of that many threads at once, right before
    /// and right after the timed part (`bench::peak::fma_peak_gflops_on`).
    fma_together_gflops: Vec<f64>,
    /// Whether either of those read less than 3/4 of `threads` × the 1-thread ceiling: some of
    /// the threads were hardware threads of one physical core (a VM's virtual CPUs can be,
    /// at times), so that the run had fewer cores' FMA units than threads.
    shared_cores: Option<bool>,
}

impl Machine {
    fn measure(threads: usize) -> Machine {
        let n = 1024;
        let mut m = Machine {
            cpu: crate::bench::cpu_model(),
            cores: crate::config::default_threads(),
            elementwise_isa: crate::nn::simd::isa().name(),
            gemm_isa: crate::nn::gemm::isa().name(),
            isa_cap: std::env::var(crate::nn::simd::ISA_ENV).ok(),
            sgemm_n: n,
            sgemm_peak_gflops: crate::bench::peak::sgemm_peak_gflops(n, 5),
            fma_peak_gflops: crate::bench::peak::fma_peak_gflops(),
            threads,
            fma_together_gflops: Vec::new(),
            shared_cores: None,
        };
        m.measure_together();
        m
    }

    /// Adds a reading of the threads' FMA ceiling together (`measure` takes the one before the
    /// timed part; the command, the one after).
    fn measure_together(&mut self) {
        if self.threads < 2 {
            return;
        }
        let g = crate::bench::peak::fma_peak_gflops_on(self.threads);
        self.fma_together_gflops.push(g);
        let floor = 0.75 * self.threads as f64 * self.fma_peak_gflops;
        self.shared_cores = Some(self.fma_together_gflops.iter().any(|&g| g < floor));
    }

    /// The line on the threads' FMA ceiling together, where there is more than one.
    fn print_together(&self) {
        if self.fma_together_gflops.is_empty() {
            return;
        }
        let each: Vec<String> = self
            .fma_together_gflops
            .iter()
            .map(|g| format!("{g:.1} ({:.2}×)", g / self.fma_peak_gflops))
            .collect();
        println!(
            "FMA ceiling of the {} threads at once, before / after: {} GFLOP/s (× the 1-thread ceiling){}",
            self.threads,
            each.join(" / "),
            if self.shared_cores == Some(true) {
                ": some threads shared a physical core"
            } else {
                ""
            }
        );
    }

    fn print(&self) {
        println!(
            "machine: {} ({} cores); kernels: element-wise {}, GEMM {}{}",
            self.cpu,
            self.cores,
            self.elementwise_isa,
            self.gemm_isa,
            self.isa_cap
                .as_ref()
                .map(|c| format!(" ({}={c})", crate::nn::simd::ISA_ENV))
                .unwrap_or_default()
        );
        println!(
            "peak:    SGEMM {n}×{n}×{n}, 1 thread: {:.1} GFLOP/s; FMA ceiling (register-only loop) {:.1} GFLOP/s",
            self.sgemm_peak_gflops,
            self.fma_peak_gflops,
            n = self.sgemm_n
        );
        self.print_together();
    }

    /// "x GFLOP/s = y % of peak" for `flop` in `secs`.
    fn rate(&self, flop: f64, secs: f64) -> String {
        let g = flop / secs / 1e9;
        format!(
            "{g:.1} GFLOP/s = {:.0} % of the 1-thread peak ({:.0} % of the FMA ceiling)",
            100.0 * g / self.sgemm_peak_gflops,
            100.0 * g / self.fma_peak_gflops
        )
    }

    /// `r` as JSON with the machine and the achieved rates (`(key, flop, secs)`) added.
    fn json<T: serde::Serialize>(
        &self,
        r: &T,
        rates: &[(&str, f64, f64)],
    ) -> anyhow::Result<String> {
        let mut v = serde_json::to_value(r)?;
        if let Some(o) = v.as_object_mut() {
            o.insert("machine".into(), serde_json::to_value(self)?);
            for (k, flop, secs) in rates {
                o.insert(format!("{k}_gflops"), (flop / secs / 1e9).into());
            }
        }
        Ok(serde_json::to_string_pretty(&v)?)
    }
}

/// The flags of a benchmark of the networks: threads (each command words their help), backend
/// and output.
#[derive(Debug, clap::Args)]
pub struct NetBench {
    #[arg(long, default_value_t = 1, value_parser = super::thread_count)]
    threads: usize,
    /// Network backend: native (src/nn) or burn (needs a build with `--features burn`).
    #[arg(long, value_enum, default_value_t = Backend::Native)]
    backend: Backend,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// A task's env steps/s against the raw `mj_step` rate, in one process on one thread.
    Env {
        /// Task: halfcheetah, hopper or walker2d.
        #[arg(long = "env", value_name = "TASK", default_value_t = crate::env::Task::HalfCheetah)]
        task: crate::env::Task,
        /// Env steps per repetition (raw loop: frame-skip × as many `mj_step`s).
        #[arg(long, default_value_t = 200_000, value_parser = super::count_in::<1, 100_000_000>)]
        steps: usize,
        /// Repetitions; the best rate of each loop is reported.
        #[arg(long, default_value_t = 3, value_parser = super::count_in::<1, 1000>)]
        repeats: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Dynamics ensemble: one training step (7 members, batch 256) and 50k-row inference with
    /// MOPO sampling and penalty.
    #[command(mut_arg("threads", |a| a.help("Threads of the train step and of inference (the burn backend uses one)")))]
    Ensemble {
        /// Timed training steps (the PyTorch peer times 2000).
        #[arg(long, default_value_t = 2000, value_parser = super::count_in::<1, 100_000_000>)]
        steps: usize,
        /// Untimed training steps before them (the peer's 200).
        #[arg(long, default_value_t = 200, value_parser = super::count_in::<0, 100_000_000>)]
        warmup: usize,
        /// Timed inference passes (the peer's 10; at least one runs).
        #[arg(long, default_value_t = 10, value_parser = super::count_in::<1, 100_000>)]
        reps: usize,
        /// Untimed inference passes before them (the peer's 2).
        #[arg(long, default_value_t = 2, value_parser = super::count_in::<0, 100_000>)]
        warmup_reps: usize,
        /// Rows per inference pass.
        #[arg(long, default_value_t = 50_000, value_parser = super::count_in::<1, 10_000_000>)]
        rows: usize,
        #[command(flatten)]
        net: NetBench,
    },
    /// One MOPO epoch: a 50,000 × 5 rollout through the ensemble plus 1000 SAC updates.
    MopoEpoch {
        /// Rollouts started per epoch.
        #[arg(long, default_value_t = 50_000, value_parser = super::count_in::<1, 10_000_000>)]
        rollout_batch: usize,
        /// Rollout length h.
        #[arg(long, default_value_t = 5, value_parser = super::count_in::<1, 1000>)]
        horizon: usize,
        /// SAC updates per epoch.
        #[arg(long, default_value_t = 1000, value_parser = super::count_in::<1, 100_000_000>)]
        updates: usize,
        /// Threads of the rollout (ensemble inference) and of the SAC updates.
        #[arg(long, default_value_t = 1, value_parser = super::thread_count)]
        threads: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Memory of a loaded dataset file against its arrays' size (e.g. a 1M-row set).
    Memory {
        /// Dataset file (ours or D4RL's).
        #[arg(long)]
        data: std::path::PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The FMA ceiling on one thread and on `threads` at once: whether the threads run on
    /// separate physical cores just now (a VM's virtual CPUs may share one at times).
    Fma {
        /// Threads run at once.
        #[arg(long, default_value_t = 2, value_parser = super::thread_count)]
        threads: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// One SAC update (critic + actor + α + Polyak, batch 256, 256×256 nets), median ms.
    #[command(mut_arg("threads", |a| a.help("Threads of an update (the twin critics run concurrently; the burn backend uses one)")))]
    Sac {
        /// Timed updates.
        #[arg(long, default_value_t = 2000, value_parser = super::count_in::<1, 100_000_000>)]
        updates: usize,
        /// Untimed warm-up updates.
        #[arg(long, default_value_t = 200, value_parser = super::count_in::<0, 100_000_000>)]
        warmup: usize,
        #[command(flatten)]
        net: NetBench,
    },
}

pub fn run(c: BenchCommand) -> anyhow::Result<()> {
    match c {
        BenchCommand::Env {
            task,
            steps,
            repeats,
            json,
        } => env(task, steps, repeats, json),
        BenchCommand::Ensemble {
            steps,
            warmup,
            reps,
            warmup_reps,
            rows,
            net,
        } => {
            let plan = EnsembleBenchPlan {
                steps,
                warmup,
                passes: reps,
                pass_warmup: warmup_reps,
                rows,
            };
            ensemble(plan, &net)
        }
        BenchCommand::MopoEpoch {
            rollout_batch,
            horizon,
            updates,
            threads,
            json,
        } => mopo_epoch(rollout_batch, horizon, updates, threads, json),
        BenchCommand::Fma { threads, json } => {
            let m = Machine::measure(threads);
            if json {
                println!("{}", serde_json::to_string_pretty(&m)?);
            } else {
                m.print();
            }
            Ok(())
        }
        BenchCommand::Memory { data, json } => memory(&data, json),
        BenchCommand::Sac {
            updates,
            warmup,
            net,
        } => sac(updates, warmup, &net),
    }
}

/// A rate's key in the JSON, its FLOP and its seconds.
type Rate = (&'static str, f64, f64);

/// Measures the machine around `bench` (the threads' ceiling before and after it), then
/// prints the result as JSON with its `rates` added, or as the machine's lines and `text`.
fn on_machine<T: serde::Serialize>(
    threads: usize,
    json: bool,
    bench: impl FnOnce() -> anyhow::Result<T>,
    rates: impl FnOnce(&T) -> Vec<Rate>,
    text: impl FnOnce(&Machine, &T, &[Rate]),
) -> anyhow::Result<()> {
    let mut m = Machine::measure(threads);
    let r = bench()?;
    m.measure_together();
    let rates = rates(&r);
    if json {
        println!("{}", m.json(&r, &rates)?);
    } else {
        m.print();
        text(&m, &r, &rates);
    }
    Ok(())
}

fn env(task: crate::env::Task, steps: usize, repeats: usize, json: bool) -> anyhow::Result<()> {
    let r = bench_env(task, steps, repeats)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "raw mj_step:     {:>10.0} steps/s  (= {:.0} env-step equivalents/s)",
            r.raw_mj_steps_per_s,
            r.raw_mj_steps_per_s / task.frame_skip() as f64
        );
        println!(
            "{:<16} {:>10.0} env steps/s",
            format!("{task} env:"),
            r.env_steps_per_s
        );
        println!(
            "env / raw:       {:>10.3}  (target >= 0.95)",
            r.env_over_raw
        );
    }
    Ok(())
}

fn ensemble(plan: EnsembleBenchPlan, net: &NetBench) -> anyhow::Result<()> {
    let (threads, backend, json) = (net.threads, net.backend, net.json);
    on_machine(
        threads,
        json,
        || Ok(bench_ensemble(plan, threads, backend)?),
        |r| {
            vec![
                (
                    "train_step",
                    r.train_step_flop,
                    r.train_step_median_ms / 1e3,
                ),
                ("inference", r.inference_flop, r.inference_50k_median_s),
            ]
        },
        |m, r, rates| {
            println!(
                "ensemble train step (7 × 23→200×4→36, batch 256, {}): median {:.2} ms  mean {:.2}  p10 {:.2}  p90 {:.2}  ({} steps, {} thread(s)); {:.2} GFLOP, {}",
                r.backend,
                r.train_step_median_ms,
                r.train_step_mean_ms,
                r.train_step_p10_ms,
                r.train_step_p90_ms,
                r.steps,
                r.threads,
                r.train_step_flop / 1e9,
                m.rate(rates[0].1, rates[0].2)
            );
            println!(
                "ensemble inference + sampling + penalty, {} rows × 7: median {:.3} s  p10 {:.3}  p90 {:.3}  ({} passes, {} thread(s)); {:.1} GFLOP, {}",
                r.inference_rows,
                r.inference_50k_median_s,
                r.inference_50k_p10_s,
                r.inference_50k_p90_s,
                r.inference_passes,
                r.threads,
                r.inference_flop / 1e9,
                m.rate(rates[1].1, rates[1].2)
            );
        },
    )
}

fn mopo_epoch(
    rollout_batch: usize,
    horizon: usize,
    updates: usize,
    threads: usize,
    json: bool,
) -> anyhow::Result<()> {
    on_machine(
        threads,
        json,
        || Ok(bench_mopo_epoch(rollout_batch, horizon, updates, threads)),
        |r| {
            vec![
                ("rollout", r.rollout_flop, r.rollout_s),
                ("updates", r.updates_flop, r.updates_s),
            ]
        },
        |m, r, rates| {
            println!(
                "MOPO epoch: rollout {}×{} {:.2} s + {} SAC updates {:.2} s = {:.2} s ({} thread(s))",
                r.rollout_batch,
                r.horizon,
                r.rollout_s,
                r.updates,
                r.updates_s,
                r.epoch_s,
                r.threads
            );
            println!(
                "  rollout {}; updates {}",
                m.rate(rates[0].1, rates[0].2),
                m.rate(rates[1].1, rates[1].2)
            );
        },
    )
}

fn memory(data: &std::path::Path, json: bool) -> anyhow::Result<()> {
    // The error names the file.
    let r = crate::bench::data::bench_memory(data)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{}: {} rows, arrays {:.1} MiB; resident after load {:.1} MiB ({:.2}×), peak during load {:.1} MiB ({:.2}×)",
            r.file,
            r.rows,
            r.array_mib,
            r.resident_mib,
            r.resident_over_arrays,
            r.peak_mib,
            r.peak_over_arrays
        );
    }
    Ok(())
}

fn sac(updates: usize, warmup: usize, net: &NetBench) -> anyhow::Result<()> {
    let (threads, backend, json) = (net.threads, net.backend, net.json);
    on_machine(
        threads,
        json,
        || Ok(bench_sac_update(updates, warmup, threads, backend)?),
        |r| vec![("update", r.update_flop, r.median_ms / 1e3)],
        |m, r, rates| {
            println!(
                "SAC update (batch 256, {}): median {:.2} ms  mean {:.2}  p10 {:.2}  p90 {:.2}  ({} updates, {} thread(s)); {:.2} GFLOP, {}",
                r.backend,
                r.median_ms,
                r.mean_ms,
                r.p10_ms,
                r.p90_ms,
                r.updates,
                r.threads,
                r.update_flop / 1e9,
                m.rate(rates[0].1, rates[0].2)
            );
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn machine_reads_the_threads_ceiling_together_before_and_after() {
        let one = Machine::measure(1);
        assert!(one.fma_together_gflops.is_empty() && one.shared_cores.is_none());
        let mut two = Machine::measure(2);
        assert_eq!(two.fma_together_gflops.len(), 1);
        two.measure_together();
        assert_eq!(two.fma_together_gflops.len(), 2);
        let floor = 1.5 * two.fma_peak_gflops;
        let shared = two.fma_together_gflops.iter().any(|&g| g < floor);
        assert_eq!(two.shared_cores, Some(shared));
        let j: serde_json::Value = serde_json::to_value(&two).unwrap();
        assert_eq!(j["threads"], 2);
        assert!(
            j["fma_together_gflops"]
                .as_array()
                .is_some_and(|a| a.len() == 2)
        );
    }
}
