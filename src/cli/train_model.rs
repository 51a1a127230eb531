use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::config;
use crate::data::{Dataset, hdf5_io};
use crate::dynamics::trainer::EpochMetrics;
use crate::dynamics::{GaussianEnsemble, ModelConfig, Objective, TrainData, train_ensemble};
use crate::run_dir::{CONFIG_TOML, METRICS_CSV, RunInfo, write_text};

pub const MODEL_FILE: &str = "model.h5";

#[derive(Debug, Args)]
pub struct TrainModelArgs {
    /// Training dataset(s); domains come from each file's `domains` column (a file without one
    /// is one domain). Repeat for several files.
    #[arg(long = "data", required = true)]
    pub data: Vec<PathBuf>,
    /// Run directory (config.toml, run.json, metrics.csv, model.h5, summary.json).
    #[arg(long)]
    pub out: PathBuf,
    /// TOML config with [ensemble], [train] and [rex] sections.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Objective: erm (MOPO), vrex (the study), mmrex, groupdro.
    #[arg(long, value_enum)]
    pub objective: Option<Objective>,
    /// V-REx penalty weight β (rex.beta).
    #[arg(long)]
    pub beta: Option<f64>,
    /// Scale τ of the phase-2 loss (rex.tau).
    #[arg(long)]
    pub tau: Option<f64>,
    /// Phase-2 epochs as a multiple k of the phase-1 epochs (rex.rex_epochs_multiplier).
    #[arg(long)]
    pub rex_epochs_multiplier: Option<f64>,
    /// MM-REx λ_min (rex.lambda_min).
    #[arg(long)]
    pub lambda_min: Option<f64>,
    /// Group DRO step size η (rex.eta).
    #[arg(long)]
    pub eta: Option<f64>,
    /// Equal rows per domain in every minibatch (rex.stratified).
    #[arg(long)]
    pub stratified: bool,
    /// Cap on phase-1 epochs (train.max_epochs; 0 = early stopping only).
    #[arg(long)]
    pub max_epochs: Option<usize>,
    /// Seed (train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override any config field, e.g. --set ensemble.members=5 --set train.lr=3e-4.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

fn resolve(a: &TrainModelArgs) -> anyhow::Result<ModelConfig> {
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
    Ok(config::apply_overrides(&c, &a.set)?)
}

/// Reads the files and gives colliding domain ids of different demonstrators fresh ids.
pub fn load_training_sets(
    paths: &[PathBuf],
) -> anyhow::Result<(Vec<Dataset>, BTreeMap<i32, String>)> {
    let mut names: BTreeMap<i32, String> = BTreeMap::new();
    let mut sets = Vec::new();
    for p in paths {
        let mut ds = hdf5_io::read(p).with_context(|| format!("reading {}", p.display()))?;
        let mut remap: BTreeMap<i32, i32> = BTreeMap::new();
        for id in ds.domain_ids() {
            let name = ds.domain_name(id);
            let new = match names.get(&id) {
                None => id,
                Some(n) if *n == name => id,
                Some(_) => {
                    let fresh = names.keys().max().copied().unwrap_or(0).max(id) + 1;
                    eprintln!(
                        "note: {}: domain {id} ({name}) collides with another file's; using id {fresh}",
                        p.display()
                    );
                    fresh
                }
            };
            names.insert(new, name);
            remap.insert(id, new);
        }
        for d in ds.domains.iter_mut() {
            *d = remap[d];
        }
        sets.push(ds);
    }
    Ok((sets, names))
}

/// Loads a saved model and checks it against HalfCheetah's dimensions.
pub fn load_model(dir_or_file: &Path) -> anyhow::Result<GaussianEnsemble> {
    let p = if dir_or_file.is_dir() {
        dir_or_file.join(MODEL_FILE)
    } else {
        dir_or_file.to_path_buf()
    };
    let m = GaussianEnsemble::load(&p).with_context(|| format!("loading model {}", p.display()))?;
    if (m.obs_dim, m.act_dim) != (crate::env::OBS_DIM, crate::env::ACT_DIM) {
        bail!(
            "{}: model has obs_dim {} and act_dim {}, the data is HalfCheetah's {} and {}",
            p.display(),
            m.obs_dim,
            m.act_dim,
            crate::env::OBS_DIM,
            crate::env::ACT_DIM
        );
    }
    Ok(m)
}

fn csv_row(
    m: &EpochMetrics,
    names: &BTreeMap<i32, String>,
    elites: usize,
) -> (Vec<String>, Vec<String>) {
    let mut h: Vec<String> = [
        "phase",
        "epoch",
        "strength",
        "loss",
        "sum_risks",
        "var_risks",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut v = vec![
        m.phase.to_string(),
        m.epoch.to_string(),
        m.strength.to_string(),
        m.loss.to_string(),
        m.sum_risks.to_string(),
        m.var_risks.to_string(),
    ];
    for (id, name) in names {
        h.push(format!("risk_{id}_{name}"));
        v.push(m.risks.get(id).map(|r| r.to_string()).unwrap_or_default());
    }
    h.push("decay".into());
    v.push(m.decay.to_string());
    h.push("bound".into());
    v.push(m.bound.to_string());
    for (i, x) in m.holdout_mse.iter().enumerate() {
        h.push(format!("holdout_mse_{i}"));
        v.push(x.to_string());
    }
    let mut order: Vec<usize> = (0..m.holdout_mse.len()).collect();
    order.sort_by(|&a, &b| m.holdout_mse[a].total_cmp(&m.holdout_mse[b]));
    let mut el: Vec<usize> = order[..elites.min(order.len())].to_vec();
    el.sort_unstable();
    h.push("elites".into());
    v.push(
        el.iter()
            .map(|e| e.to_string())
            .collect::<Vec<_>>()
            .join(" "),
    );
    h.push("elite_holdout_mse".into());
    v.push(
        (el.iter().map(|&e| m.holdout_mse[e]).sum::<f64>() / el.len().max(1) as f64).to_string(),
    );
    h.push("epoch_s".into());
    v.push(m.epoch_s.to_string());
    (h, v)
}

pub fn run(a: TrainModelArgs) -> anyhow::Result<()> {
    let cfg = resolve(&a)?;
    let (sets, names) = load_training_sets(&a.data)?;
    let refs: Vec<&Dataset> = sets.iter().collect();
    let data = TrainData::from_datasets(&refs);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    write_text(&a.out.join(CONFIG_TOML), &config::to_toml(&cfg))?;
    let mut info = RunInfo::new("train-model", cfg.train.seed, 1);
    info.write(&a.out)?;

    let metrics_path = a.out.join(METRICS_CSV);
    // Streamed row by row (flushed), so a long run can be watched and a crash keeps its epochs.
    let mut w = csv::Writer::from_path(&metrics_path)
        .with_context(|| format!("writing {}", metrics_path.display()))?;
    let mut wrote_header = false;
    let bar = ProgressBar::new_spinner().with_style(
        ProgressStyle::with_template("train-model {spinner} epoch {pos}  {msg}  {elapsed}")
            .expect("static template"),
    );
    println!(
        "train-model: {} rows, {} domains ({}), objective {:?}, β = {}",
        data.len(),
        names.len(),
        names.values().cloned().collect::<Vec<_>>().join(", "),
        cfg.rex.objective,
        cfg.rex.beta
    );
    let t0 = std::time::Instant::now();
    let mut io_err: Option<anyhow::Error> = None;
    let result = train_ensemble(&data, &cfg, names.clone(), &mut |m| {
        let (h, v) = csv_row(m, &names, cfg.ensemble.elites);
        if !wrote_header {
            if let Err(e) = w.write_record(&h) {
                io_err.get_or_insert(e.into());
            }
            wrote_header = true;
        }
        if let Err(e) = w
            .write_record(&v)
            .and_then(|_| w.flush().map_err(csv::Error::from))
        {
            io_err.get_or_insert(e.into());
        }
        let best = m.holdout_mse.iter().cloned().fold(f64::INFINITY, f64::min);
        bar.set_position(m.epoch as u64 + 1);
        bar.set_message(format!(
            "phase {}  best holdout MSE {best:.4}  loss {:.3}",
            m.phase, m.loss
        ));
    });
    bar.finish_and_clear();
    drop(w);
    if let Some(e) = io_err {
        return Err(e.context(format!("writing {}", metrics_path.display())));
    }
    info.wall_s = t0.elapsed().as_secs_f64();
    info.finished_unix = Some(crate::run_dir::now_unix());
    match result {
        Ok((model, summary)) => {
            let cfg_json = serde_json::to_value(&cfg)?;
            model.save(&a.out.join(MODEL_FILE), &cfg_json)?;
            let sj = serde_json::json!({
                "summary": summary, "domains": names,
                "data": a.data.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            });
            write_text(
                &a.out.join("summary.json"),
                &serde_json::to_string_pretty(&sj)?,
            )?;
            info.status = "completed".into();
            info.step = (summary.phase1_epochs + summary.phase2_epochs) as u64;
            info.write(&a.out)?;
            println!(
                "train-model: {} + {} epochs in {:.0} s; elites {:?}, elite holdout MSE {:.5} → {}",
                summary.phase1_epochs,
                summary.phase2_epochs,
                info.wall_s,
                summary.elites,
                summary.elite_holdout_mse,
                a.out.display()
            );
            Ok(())
        }
        Err(crate::dynamics::trainer::TrainError::Diverged {
            phase,
            epoch,
            reason,
        }) => {
            info.status = "diverged".into();
            info.step = epoch as u64;
            info.message = format!("phase {phase}: {reason}");
            info.write(&a.out)?;
            println!(
                "train-model: diverged in phase {phase} at epoch {epoch}: {reason} (recorded in run.json)"
            );
            Ok(())
        }
        Err(e) => {
            info.status = "failed".into();
            info.message = e.to_string();
            info.write(&a.out)?;
            Err(e.into())
        }
    }
}
