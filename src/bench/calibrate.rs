//! The plan's rates measured on the machine at hand: a few seconds of the workloads the plan
//! multiplies (SAC updates on one and two threads, ensemble train steps and inference, env steps
//! with an actor forward), cached per CPU so that `pipeline --dry-run` measures once per machine
//! kind. `pipeline --calibrate` measures again.
use std::path::PathBuf;
use std::time::Instant;

use crate::env::Task;
use crate::nn::backend::Backend;
use crate::pipeline::plan::Rates;
use crate::policy::actor::{Actor, ActorConfig};
use crate::rng::Rng;

/// What identifies a machine kind's rates: the CPU's name, family and model, the ISA the kernels
/// use, and the core count (the two-thread factor needs two cores).
pub fn cpu_key() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_default()
    };
    let raw = format!(
        "{} f{} m{} {} {}c",
        field("model name"),
        field("cpu family"),
        field("model"),
        crate::nn::simd::isa().name(),
        crate::config::default_threads()
    );
    raw.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect::<String>()
        .split('-')
        .filter(|s| !s.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// The folder of cached rates: `$MOPO_REX_CACHE_DIR`, else `$XDG_CACHE_HOME/mopo-rex`, else
/// `~/.cache/mopo-rex`.
pub fn cache_dir() -> Option<PathBuf> {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    var("MOPO_REX_CACHE_DIR")
        .or_else(|| var("XDG_CACHE_HOME").map(|d| d.join("mopo-rex")))
        .or_else(|| var("HOME").map(|d| d.join(".cache/mopo-rex")))
}

/// The cache file of this machine kind's rates.
pub fn cache_file() -> Option<PathBuf> {
    cache_dir().map(|d| d.join(format!("rates-{}.json", cpu_key())))
}

/// This machine kind's cached rates, if any were measured (and still parse).
pub fn cached() -> Option<Rates> {
    let text = std::fs::read_to_string(cache_file()?).ok()?;
    serde_json::from_str(&text).ok()
}

/// Measures the rates (a few seconds) and caches them; a cache that cannot be written is only
/// a note, the rates are returned all the same.
pub fn calibrate() -> Rates {
    let r = measure();
    if let Some(f) = cache_file() {
        let text = serde_json::to_string_pretty(&r).unwrap_or_default();
        let written = f
            .parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|()| crate::io::write_text(&f, &text));
        if let Err(e) = written {
            eprintln!(
                "note: the measured rates were not cached ({}: {e})",
                f.display()
            );
        }
    }
    r
}

/// The measurement itself: medians, so that a disturbed moment does not set a rate.
pub fn measure() -> Rates {
    let one = super::policy::bench_sac_update(40, 5, 1, Backend::Native)
        .map(|b| b.median_ms / 1e3)
        .unwrap_or(Rates::reference().sac_update_s);
    let two_thread_factor = if crate::config::default_threads() >= 2 {
        super::policy::bench_sac_update(40, 5, 2, Backend::Native)
            .map(|b| (b.median_ms / 1e3 / one).clamp(0.3, 1.0))
            .unwrap_or(1.0)
    } else {
        1.0
    };
    let plan = super::dynamics::EnsembleBenchPlan {
        steps: 30,
        warmup: 5,
        passes: 2,
        pass_warmup: 1,
        rows: 50_000,
    };
    let (train_row, infer_row) = super::dynamics::bench_ensemble(plan, 1, Backend::Native)
        .map(|b| {
            (
                b.train_step_median_ms / 1e3 / 256.0,
                b.inference_50k_median_s / 50_000.0,
            )
        })
        .unwrap_or((
            Rates::reference().model_train_row_s,
            Rates::reference().model_row_s,
        ));
    let env_step = super::env::bench_env(Task::HalfCheetah, 20_000, 1)
        .map(|b| 1.0 / b.env_steps_per_s)
        .unwrap_or(Rates::reference().eval_step_s);
    let act = actor_forward_s();
    Rates {
        demo_step_s: one + env_step + act,
        sac_update_s: one,
        model_row_s: infer_row,
        model_train_row_s: train_row,
        collect_row_s: env_step + act,
        eval_step_s: env_step + act,
        two_thread_factor,
        source: super::cpu_model(),
    }
}

/// One deterministic actor forward on one observation (256×256, HalfCheetah's sizes).
fn actor_forward_s() -> f64 {
    let mut rng = Rng::new(0);
    let actor = Actor::new(
        ActorConfig {
            obs_dim: 17,
            act_dim: 6,
            hidden: vec![256, 256],
            log_std_min: -20.0,
            log_std_max: 2.0,
        },
        &mut rng,
    );
    let obs: Vec<f32> = (0..17).map(|_| rng.normal() as f32).collect();
    let mut cache = crate::nn::Cache::default();
    let n = 2000;
    let t = Instant::now();
    for _ in 0..n {
        std::hint::black_box(actor.act_deterministic(&obs, &mut cache));
    }
    t.elapsed().as_secs_f64() / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_key_is_a_file_name() {
        let k = cpu_key();
        assert!(!k.is_empty());
        assert!(
            k.chars().all(|c| c.is_ascii_alphanumeric() || c == '-'),
            "{k}"
        );
    }
}
