use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::config;
use crate::policy::mopo::PolicyConfig;
use crate::policy::train_run::{PolicyStart, train_policy_run};
use crate::run::PolicyInputs;

#[derive(Debug, Args)]
#[command(mut_arg("threads", |a| a.help("Worker threads of the model rollouts and the SAC updates (ensemble members, rows and the twin critics are split across them; results do not depend on it)")))]
#[command(mut_arg("tensorboard", |a| a.help("Also write TensorBoard scalars (eval return, losses, α, Q, penalty, model reward, SPS) to an event file in DIR (`tensorboard --logdir DIR`)")))]
#[command(mut_arg("set", |a| a.help("Override any config field, e.g. --set mopo.rollout_batch=10000 --set sac.actor_lr=1e-4")))]
pub struct TrainPolicyArgs {
    /// Trained dynamics model (a train-model run directory or its model.h5).
    #[arg(long, required_unless_present_any = ["resume", "print_config"])]
    pub model: Option<PathBuf>,
    /// D_env (thesis Algorithm 1): the rollout start states and the real 5 % of every SAC
    /// batch; any dataset, in- or out-of-distribution for the model.
    #[arg(long, required_unless_present_any = ["resume", "print_config"])]
    pub data: Option<PathBuf>,
    /// Start rollouts from this set instead of --data (an extra beyond the thesis, where one
    /// set serves both).
    #[arg(long)]
    pub start_data: Option<PathBuf>,
    /// Run directory (config.toml, run.json, metrics.csv, penalty_error.csv, policy.h5,
    /// checkpoint.h5).
    #[arg(long, required_unless_present_any = ["resume", "print_config"])]
    pub out: Option<PathBuf>,
    /// Replace a finished or foreign run in --out: the old folder is moved aside to
    /// OUT.replaced-<unix time>, never deleted.
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// Continue an interrupted run from DIR/checkpoint.h5 (--updates may extend it).
    #[arg(long, conflicts_with_all = ["out", "config", "lambda", "horizon", "seed", "backend", "set", "print_config"])]
    pub resume: Option<PathBuf>,
    /// TOML config with [mopo] and [sac] sections.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Penalty coefficient λ (mopo.lambda; 0 = MBPO) [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub lambda: Option<f32>,
    /// Rollout length h (mopo.horizon) [default: 5].
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Total SAC updates (mopo.steps), rounded up to a multiple of mopo.epoch_length [default:
    /// 500000].
    #[arg(long, conflicts_with = "steps")]
    pub updates: Option<u64>,
    /// Old name of --updates (accepted for one more release, with a notice).
    #[arg(long, hide = true)]
    pub steps: Option<u64>,
    /// Seed (mopo.seed) [default: 0].
    #[arg(long, value_parser = super::seed)]
    pub seed: Option<u64>,
    /// Who computes the SAC gradients (sac.backend): native (src/nn, the fastest on CPU) or
    /// burn (autodiff; needs a build with `--features burn`). Both write the same policy.h5
    /// [default: native].
    #[arg(long, value_enum)]
    pub backend: Option<crate::nn::backend::Backend>,
    #[command(flatten)]
    pub run: super::run_flags::RunFlags,
}

impl TrainPolicyArgs {
    /// --updates, or its deprecated name `--steps`.
    fn updates(&self) -> Option<u64> {
        self.updates.or(self.steps)
    }

    /// The notices of the command line (deprecated flag names).
    pub(super) fn notices(&self) -> Vec<String> {
        super::renamed_notice(self.steps.is_some(), "--steps", "--updates")
            .into_iter()
            .collect()
    }
}

/// The validated config of a fresh run and the notice to print when `--updates` was rounded
/// up.
pub(super) fn resolve(a: &TrainPolicyArgs) -> anyhow::Result<(PolicyConfig, Option<String>)> {
    let mut cfg: PolicyConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => PolicyConfig::default(),
    };
    if let Some(v) = a.lambda {
        cfg.mopo.lambda = v;
    }
    if let Some(v) = a.horizon {
        cfg.mopo.horizon = v;
    }
    if let Some(v) = a.updates() {
        cfg.mopo.steps = v;
    }
    if let Some(v) = a.seed {
        cfg.mopo.seed = v;
    }
    if let Some(v) = a.backend {
        v.require()?;
        cfg.sac.backend = v;
    }
    let cfg = config::apply_overrides(&cfg, &a.run.set)?;
    Ok(cfg.resolved()?)
}

pub fn run(a: TrainPolicyArgs) -> anyhow::Result<()> {
    for n in a.notices() {
        eprintln!("note: {n}");
    }
    if a.run.print_config {
        let (cfg, note) = resolve(&a)?;
        if let Some(n) = note {
            eprintln!("note: {n}");
        }
        print!("{}", config::to_toml(&cfg));
        return Ok(());
    }
    let start = match &a.resume {
        Some(dir) => PolicyStart::Resume {
            dir: dir.clone(),
            steps: a.updates(),
        },
        None => {
            let (cfg, note) = resolve(&a)?;
            if let Some(n) = note {
                eprintln!("note: {n}");
            }
            let data = a
                .data
                .clone()
                .context("--data is required without --resume")?;
            PolicyStart::Fresh {
                out: a
                    .out
                    .clone()
                    .context("--out is required without --resume")?,
                cfg: Box::new(cfg),
                overwrite: a.overwrite,
                inputs: PolicyInputs {
                    model: a
                        .model
                        .clone()
                        .context("--model is required without --resume")?,
                    start_data: a.start_data.clone().unwrap_or_else(|| data.clone()),
                    data,
                    // Recorded by the run once it has read the files.
                    fingerprints: Default::default(),
                },
            }
        }
    };
    train_policy_run(start, a.run.threads, a.run.tensorboard.as_deref())
}
