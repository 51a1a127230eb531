use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::config::{self, Validate};
use crate::policy::demo_run::{DemoStart, train_demo_run};
use crate::policy::online::DemoConfig;
use crate::policy::sac::Flavour;

#[derive(Debug, Args)]
pub struct TrainDemoArgs {
    /// Run directory to create (config.toml, run.json, metrics.csv, snapshots/STEP/policy.h5,
    /// checkpoint.h5).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Replace a finished or foreign run in --out: the old folder is moved aside to
    /// OUT.replaced-<unix time>, never deleted.
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// Continue an interrupted run from DIR/checkpoint.h5 (same config; --steps may extend it).
    #[arg(long, conflicts_with_all = ["out", "config", "flavour", "seed", "snapshots", "set"])]
    pub resume: Option<PathBuf>,
    /// TOML config with [train] and [sac] sections (defaults: softlearning's SAC).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Total env steps (train.steps).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Snapshot steps, comma-separated (train.snapshots), e.g. 100000,250000.
    #[arg(long, value_delimiter = ',')]
    pub snapshots: Option<Vec<u64>>,
    /// SAC implementation: softlearning (actor every step), delayed (every 2nd step) or d3rlpy
    /// (the author's d3rlpy fork: temperature first, summed critic MSE, policy warm-up).
    #[arg(long, value_enum)]
    pub flavour: Option<Flavour>,
    /// Seed (train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override any config field, e.g. --set sac.actor_lr=1e-3 --set train.eval_every=5000.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// The validated config of a fresh run, before anything is written.
pub(super) fn resolve(a: &TrainDemoArgs) -> anyhow::Result<DemoConfig> {
    let mut cfg: DemoConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => DemoConfig::for_flavour(a.flavour.unwrap_or(Flavour::Softlearning)),
    };
    if let Some(f) = a.flavour {
        cfg.apply_flavour(f);
    }
    if let Some(s) = a.steps {
        cfg.train.steps = s;
    }
    if let Some(s) = &a.snapshots {
        cfg.train.snapshots = s.clone();
    }
    if let Some(s) = a.seed {
        cfg.train.seed = s;
    }
    let cfg = config::apply_overrides(&cfg, &a.set)?;
    cfg.validate()?;
    Ok(cfg)
}

pub fn run(a: TrainDemoArgs) -> anyhow::Result<()> {
    let start = match &a.resume {
        Some(dir) => DemoStart::Resume {
            dir: dir.clone(),
            steps: a.steps,
        },
        None => DemoStart::Fresh {
            out: a
                .out
                .clone()
                .context("--out is required without --resume")?,
            cfg: resolve(&a)?,
            overwrite: a.overwrite,
        },
    };
    train_demo_run(start)
}
