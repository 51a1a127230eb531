use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;

use crate::config;
use crate::data::Dataset;
use crate::dynamics::{ModelConfig, Objective, TrainData, train_ensemble};
use crate::eval::model_eval::score;
use crate::eval::table::{Table, num};
use crate::run_dir::write_text;

#[derive(Debug, Args)]
pub struct SelectBetaArgs {
    /// Training dataset(s) with at least two domains.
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
}

/// Leave-one-domain-out cross-validation over β: for each β and each domain, train on the
/// other domains and score the held-out one (log-likelihood); pick the β with the best mean,
/// then retrain on all domains with it.
pub fn run(a: SelectBetaArgs) -> anyhow::Result<()> {
    let mut cfg: ModelConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => ModelConfig::default(),
    };
    cfg = config::apply_overrides(&cfg, &a.set)?;
    if cfg.rex.objective == Objective::Erm {
        cfg.rex.objective = Objective::Vrex;
    }
    let (sets, names) = super::train_model::load_training_sets(&a.data)?;
    let mut all = Dataset::empty(Default::default());
    all.metadata.domain_names = names.clone();
    for s in &sets {
        all.append(s);
    }
    let domains = all.domain_ids();
    if domains.len() < 2 {
        bail!(
            "leave-one-domain-out needs at least two domains; the data has {}",
            domains.len()
        );
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut hdr: Vec<String> = vec!["β".into()];
    hdr.extend(domains.iter().map(|d| {
        format!(
            "held-out {}",
            names.get(d).cloned().unwrap_or_else(|| d.to_string())
        )
    }));
    hdr.push("mean log-lik".into());
    hdr.push("mean MSE".into());
    let mut table = Table {
        headers: hdr,
        rows: Vec::new(),
    };
    let mut best = (f64::NEG_INFINITY, f64::NAN);
    for &beta in &a.betas {
        let mut c = cfg.clone();
        c.rex.beta = beta;
        let mut row = vec![beta.to_string()];
        let (mut ll_sum, mut mse_sum) = (0.0, 0.0);
        for &held in &domains {
            let train = all.filter_domains(|d| d != held);
            let test = all.filter_domains(|d| d == held);
            let td = TrainData::from_datasets(&[&train]);
            let (model, _) =
                train_ensemble(&td, &c, train.metadata.domain_names.clone(), &mut |_| {})
                    .with_context(|| format!("β = {beta}, held-out domain {held}"))?;
            let (mse, ll, _) = score(&model, &test);
            println!(
                "select-beta: β = {beta}, held-out domain {held}: log-lik {ll:.2}, MSE {mse:.4}"
            );
            row.push(num(ll));
            ll_sum += ll;
            mse_sum += mse;
        }
        let n = domains.len() as f64;
        row.push(num(ll_sum / n));
        row.push(num(mse_sum / n));
        table.push(row);
        if ll_sum / n > best.0 {
            best = (ll_sum / n, beta);
        }
    }
    table.write_csv(&a.out.join("selection.csv"))?;
    let md = format!(
        "{}\nSelected β = {} (highest mean held-out log-likelihood).\n",
        table.to_markdown(),
        best.1
    );
    write_text(&a.out.join("selection.md"), &md)?;
    println!("{md}");
    let mut final_sets = a.set.clone();
    final_sets.push(format!("rex.beta={}", best.1));
    final_sets.push(format!(
        "rex.objective=\"{}\"",
        format!("{:?}", cfg.rex.objective).to_lowercase()
    ));
    super::train_model::run(super::train_model::TrainModelArgs {
        data: a.data.clone(),
        out: a.out.join("final"),
        config: a.config.clone(),
        objective: None,
        beta: None,
        tau: None,
        rex_epochs_multiplier: None,
        lambda_min: None,
        eta: None,
        stratified: false,
        max_epochs: None,
        seed: None,
        set: final_sets,
    })
}
