use std::path::PathBuf;

use clap::Args;

use crate::config::{self, Validate};
use crate::dynamics::ModelConfig;
use crate::dynamics::select_beta::select_beta;

#[derive(Debug, Args)]
pub struct SelectBetaArgs {
    /// Training dataset(s) with at least three domains (each held-out fold trains on two).
    #[arg(long = "data", required = true)]
    pub data: Vec<PathBuf>,
    /// Candidate β values, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,0.1,1,5,10")]
    pub betas: Vec<f64>,
    /// TOML config for the models ([ensemble], [train], [rex]); --set overrides apply on top.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override any model config field.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output directory: selection.csv/.md, and final/ (the model retrained on all domains).
    #[arg(long)]
    pub out: PathBuf,
    /// Run again on an --out that holds an earlier selection: the old folder is kept as
    /// OUT.replaced-<unix time>, never deleted.
    #[arg(long)]
    pub overwrite: bool,
    /// Worker threads of every model's train step, as train-model's (the models are the same
    /// for any count).
    #[arg(long, default_value_t = crate::config::default_threads(), value_parser = super::thread_count)]
    pub threads: usize,
}

/// Leave-one-domain-out cross-validation over β, then a retrained model (see
/// [`crate::dynamics::select_beta`]).
pub fn run(a: SelectBetaArgs) -> anyhow::Result<()> {
    let cfg = resolve(&a)?;
    select_beta(&a.data, &a.betas, &cfg, &a.out, a.threads, a.overwrite)
}

/// The validated model config, every candidate β checked as `rex.beta` would be.
pub(super) fn resolve(a: &SelectBetaArgs) -> anyhow::Result<ModelConfig> {
    let cfg: ModelConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => ModelConfig::default(),
    };
    let cfg = config::apply_overrides(&cfg, &a.set)?;
    cfg.validate()?;
    config::check(!a.betas.is_empty(), "--betas", "[]", "a non-empty list")?;
    for (i, &b) in a.betas.iter().enumerate() {
        config::non_negative(&format!("--betas[{i}]"), b)?;
        config::check(
            !a.betas[..i].contains(&b),
            &format!("--betas[{i}]"),
            b,
            "different from the β values before it",
        )?;
    }
    Ok(cfg)
}
