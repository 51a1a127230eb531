use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::config;
use crate::data::hdf5_io;
use crate::env::HalfCheetah;
use crate::policy::mopo::{
    ErrorSample, MopoMetrics, MopoOutcome, MopoSink, MopoState, PolicyConfig, SinkError,
    real_buffer, train_mopo,
};
use crate::policy::snapshot::{PolicyMeta, PolicySnapshot};
use crate::run_dir::{CHECKPOINT, CONFIG_TOML, CsvLog, METRICS_CSV, RunInfo, write_text};

pub const ERRORS_CSV: &str = "penalty_error.csv";

#[derive(Debug, Args)]
pub struct TrainPolicyArgs {
    /// Trained dynamics model (a train-model run directory or its model.h5).
    #[arg(long, required_unless_present = "resume")]
    pub model: Option<PathBuf>,
    /// The offline dataset (real transitions, 5 % of each SAC batch).
    #[arg(long, required_unless_present = "resume")]
    pub data: Option<PathBuf>,
    /// Rollout start states (default: --data); any dataset, in- or out-of-distribution.
    #[arg(long)]
    pub start_data: Option<PathBuf>,
    /// Run directory (config.toml, run.json, metrics.csv, penalty_error.csv, policy.h5,
    /// checkpoint.h5).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue an interrupted run from DIR/checkpoint.h5 (--steps may extend it).
    #[arg(long, conflicts_with_all = ["out", "config", "lambda", "horizon", "seed", "set"])]
    pub resume: Option<PathBuf>,
    /// TOML config with [mopo] and [sac] sections.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Penalty coefficient λ (mopo.lambda; 0 = MBPO).
    #[arg(long)]
    pub lambda: Option<f32>,
    /// Rollout length h (mopo.horizon).
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Total SAC updates (mopo.steps).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed (mopo.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Threads for the model rollouts (results do not depend on it; SAC updates use one).
    #[arg(long, default_value_t = super::default_threads())]
    pub threads: usize,
    /// Override any config field, e.g. --set mopo.rollout_batch=10000 --set sac.actor_lr=1e-4.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Paths a run needs again on resume.
#[derive(serde::Serialize, serde::Deserialize)]
struct Inputs {
    model: PathBuf,
    data: PathBuf,
    start_data: PathBuf,
}

struct FileSink {
    dir: PathBuf,
    metrics: CsvLog,
    errors: CsvLog,
    bar: ProgressBar,
}

impl MopoSink for FileSink {
    fn epoch(&mut self, m: &MopoMetrics, errors: &[ErrorSample]) -> Result<(), SinkError> {
        self.metrics.append(m)?;
        for e in errors {
            self.errors.append(e)?;
        }
        Ok(())
    }
    fn checkpoint(&mut self, s: &MopoState) -> Result<(), SinkError> {
        s.save(&self.dir.join(CHECKPOINT))?;
        Ok(())
    }
    fn progress(&mut self, step: u64, last_eval: f64) {
        self.bar.set_position(step);
        self.bar.set_message(format!("eval {last_eval:.0}"));
    }
}

pub fn run(a: TrainPolicyArgs) -> anyhow::Result<()> {
    let (dir, mut state, inputs) = match &a.resume {
        Some(dir) => {
            let ck = dir.join(CHECKPOINT);
            let mut state =
                MopoState::load(&ck).with_context(|| format!("resuming from {}", ck.display()))?;
            if let Some(s) = a.steps {
                state.cfg.mopo.steps = s;
            }
            let inputs: Inputs =
                serde_json::from_str(&std::fs::read_to_string(dir.join("inputs.json"))?)?;
            CsvLog::new(dir.join(METRICS_CSV)).truncate_after(state.epoch)?;
            truncate_errors(&dir.join(ERRORS_CSV), state.epoch)?;
            (dir.clone(), state, inputs)
        }
        None => {
            let dir = a.out.clone().expect("clap: --out");
            if dir.join(CHECKPOINT).exists() {
                bail!(
                    "{} already holds a run; use --resume {} to continue it",
                    dir.display(),
                    dir.display()
                );
            }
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
            if let Some(v) = a.steps {
                cfg.mopo.steps = v;
            }
            if let Some(v) = a.seed {
                cfg.mopo.seed = v;
            }
            let cfg = config::apply_overrides(&cfg, &a.set)?;
            if cfg.mopo.horizon == 0 || cfg.mopo.rollout_batch == 0 || cfg.mopo.epoch_length == 0 {
                bail!("mopo.horizon, mopo.rollout_batch and mopo.epoch_length must be positive");
            }
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for f in [METRICS_CSV, ERRORS_CSV] {
                let _ = std::fs::remove_file(dir.join(f));
            }
            let data = a.data.clone().expect("clap: --data");
            let inputs = Inputs {
                model: a.model.clone().expect("clap: --model"),
                start_data: a.start_data.clone().unwrap_or_else(|| data.clone()),
                data,
            };
            write_text(
                &dir.join("inputs.json"),
                &serde_json::to_string_pretty(&inputs)?,
            )?;
            (dir, MopoState::new(cfg), inputs)
        }
    };
    let mut model = super::train_model::load_model(&inputs.model)?;
    model.threads = a.threads;
    let real = hdf5_io::read(&inputs.data)
        .with_context(|| format!("reading {}", inputs.data.display()))?;
    let starts = hdf5_io::read(&inputs.start_data)
        .with_context(|| format!("reading {}", inputs.start_data.display()))?;
    write_text(&dir.join(CONFIG_TOML), &config::to_toml(&state.cfg))?;
    let mut info = RunInfo::new("train-policy", state.cfg.mopo.seed, a.threads);
    info.step = state.epoch * state.cfg.mopo.epoch_length;
    info.write(&dir)?;

    let sim = Arc::new(HalfCheetah::load_model()?);
    let bar = ProgressBar::new(state.cfg.mopo.steps).with_style(
        ProgressStyle::with_template("train-policy {bar:30} {pos}/{len} updates  eta {eta}  {msg}")
            .expect("static template"),
    );
    let mut sink = FileSink {
        dir: dir.clone(),
        metrics: CsvLog::new(dir.join(METRICS_CSV)),
        errors: CsvLog::new(dir.join(ERRORS_CSV)),
        bar: bar.clone(),
    };
    let t0 = std::time::Instant::now();
    let outcome = train_mopo(
        &mut state,
        &model,
        &real_buffer(&real),
        &starts.observations,
        &sim,
        &mut sink,
    );
    bar.finish_and_clear();
    info.finished_unix = Some(crate::run_dir::now_unix());
    info.wall_s = t0.elapsed().as_secs_f64();
    info.step = state.epoch * state.cfg.mopo.epoch_length;
    match outcome {
        Ok(MopoOutcome::Completed) => {
            let snap = PolicySnapshot {
                actor: state.sac.actor.clone(),
                meta: PolicyMeta {
                    name: dir
                        .file_name()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    algorithm: if state.cfg.mopo.lambda == 0.0 {
                        "MBPO".into()
                    } else {
                        "MOPO".into()
                    },
                    training_steps: info.step,
                    seed: state.cfg.mopo.seed,
                    ..Default::default()
                },
            };
            snap.save(&dir)?;
            info.status = "completed".into();
            info.write(&dir)?;
            println!(
                "train-policy: completed {} updates in {:.0} s → {}",
                info.step,
                info.wall_s,
                dir.display()
            );
            Ok(())
        }
        Ok(MopoOutcome::Diverged { step, reason }) => {
            info.record_diverged(&dir, step, &reason)?;
            Ok(())
        }
        Err(e) => {
            info.record_failed(&dir, &e.to_string())?;
            Err(anyhow::anyhow!(e)).context(format!("train-policy in {}", dir.display()))
        }
    }
}

/// Error samples carry their epoch in the first column, like metrics rows.
fn truncate_errors(path: &std::path::Path, epoch: u64) -> std::io::Result<()> {
    CsvLog::new(path.to_path_buf()).truncate_after(epoch)
}
