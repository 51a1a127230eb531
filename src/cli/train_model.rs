use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::config::{self, Validate};
use crate::dynamics::train_run::{ModelStart, train_model};
use crate::dynamics::{ModelConfig, Objective};
use crate::nn::backend::Backend;

#[derive(Debug, Args)]
pub struct TrainModelArgs {
    /// Training dataset(s); domains come from each file's `domains` column (a file without one
    /// is one domain). Repeat for several files.
    #[arg(long = "data", required_unless_present_any = ["resume", "print_config"])]
    pub data: Vec<PathBuf>,
    /// Run directory (config.toml, run.json, metrics.csv, model.h5, summary.json; checkpoint.h5
    /// while it trains).
    #[arg(long, required_unless_present_any = ["resume", "print_config"])]
    pub out: Option<PathBuf>,
    /// Continue an interrupted run from DIR/checkpoint.h5, bit-identically.
    #[arg(long, conflicts_with_all = ["data", "out", "config", "objective", "beta", "tau", "rex_epochs_multiplier", "lambda_min", "eta", "stratified", "max_epochs", "seed", "backend", "set", "overwrite", "print_config"])]
    pub resume: Option<PathBuf>,
    /// Replace a finished or foreign run in --out: the old folder is moved aside to
    /// OUT.replaced-<unix time>, never deleted.
    #[arg(long)]
    pub overwrite: bool,
    /// TOML config with [ensemble], [train] and [rex] sections.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Objective: auto (vrex with two or more training domains, erm with one), erm (MOPO), vrex
    /// (the study), mmrex, groupdro (rex.objective) [default: auto].
    #[arg(long, value_enum)]
    pub objective: Option<Objective>,
    /// V-REx penalty weight β (rex.beta) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    pub beta: Option<f64>,
    /// Scale τ of the phase-2 loss (rex.tau) [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub tau: Option<f64>,
    /// Phase-2 epochs as a multiple k of the phase-1 epochs (rex.rex_epochs_multiplier) [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub rex_epochs_multiplier: Option<f64>,
    /// MM-REx λ_min (rex.lambda_min) [default: -1].
    #[arg(long, allow_negative_numbers = true)]
    pub lambda_min: Option<f64>,
    /// Group DRO step size η (rex.eta) [default: 0.01].
    #[arg(long, allow_negative_numbers = true)]
    pub eta: Option<f64>,
    /// Equal rows per domain in every minibatch (rex.stratified).
    #[arg(long)]
    pub stratified: bool,
    /// Cap on phase-1 epochs (train.max_epochs; 0 = early stopping only) [default: 0].
    #[arg(long)]
    pub max_epochs: Option<usize>,
    /// Seed (train.seed) [default: 0].
    #[arg(long, value_parser = super::seed)]
    pub seed: Option<u64>,
    /// Who computes the gradients (train.backend): native (src/nn, the fastest on CPU) or burn
    /// (autodiff; needs a build with `--features burn`). Both write the same model.h5
    /// [default: native].
    #[arg(long, value_enum)]
    pub backend: Option<Backend>,
    /// Also write TensorBoard scalars (loss, Σ and Var of the domain risks, per-domain risks,
    /// holdout MSE) to an event file in DIR (`tensorboard --logdir DIR`).
    #[arg(long, value_name = "DIR")]
    pub tensorboard: Option<PathBuf>,
    /// Worker threads of the train step (ensemble members are split across them; the model is
    /// the same for any count).
    #[arg(long, default_value_t = crate::config::default_threads(), value_parser = super::thread_count)]
    pub threads: usize,
    /// Print the resolved config as TOML and exit without training (rex.objective = "auto"
    /// is resolved from the data's domains when training starts).
    #[arg(long)]
    pub print_config: bool,
    /// Override any config field, e.g. --set ensemble.members=5 --set train.lr=3e-4.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// The validated config of the run, before anything is written.
pub(super) fn resolve(a: &TrainModelArgs) -> anyhow::Result<ModelConfig> {
    let mut c: ModelConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => ModelConfig::default(),
    };
    if let Some(v) = a.objective {
        c.rex.objective = v;
    }
    if let Some(v) = a.beta {
        c.rex.beta = v;
    }
    if let Some(v) = a.tau {
        c.rex.tau = v;
    }
    if let Some(v) = a.rex_epochs_multiplier {
        c.rex.rex_epochs_multiplier = v;
    }
    if let Some(v) = a.lambda_min {
        c.rex.lambda_min = v;
    }
    if let Some(v) = a.eta {
        c.rex.eta = v;
    }
    if a.stratified {
        c.rex.stratified = true;
    }
    if let Some(v) = a.max_epochs {
        c.train.max_epochs = v;
    }
    if let Some(v) = a.seed {
        c.train.seed = v;
    }
    if let Some(v) = a.backend {
        v.require()?;
        c.train.backend = v;
    }
    let c = config::apply_overrides(&c, &a.set)?;
    c.validate()?;
    Ok(c)
}

pub fn run(a: TrainModelArgs) -> anyhow::Result<()> {
    if a.print_config {
        print!("{}", config::to_toml(&resolve(&a)?));
        return Ok(());
    }
    let start = match &a.resume {
        Some(dir) => ModelStart::Resume { dir: dir.clone() },
        None => ModelStart::Fresh {
            data: a.data.clone(),
            out: a
                .out
                .clone()
                .context("--out is required without --resume")?,
            cfg: Box::new(resolve(&a)?),
            overwrite: a.overwrite,
        },
    };
    train_model(start, a.threads, a.tensorboard.as_deref())
}
