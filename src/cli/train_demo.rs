use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::config;
use crate::env::HalfCheetah;
use crate::policy::online::{
    DemoConfig, OnlineMetrics, OnlineSink, OnlineState, Outcome, SinkError, train,
};
use crate::policy::sac::{Flavour, SacConfig};
use crate::policy::snapshot::PolicySnapshot;
use crate::run_dir::{CHECKPOINT, CONFIG_TOML, CsvLog, METRICS_CSV, RunInfo, write_text};

#[derive(Debug, Args)]
pub struct TrainDemoArgs {
    /// Run directory to create (config.toml, run.json, metrics.csv, snapshots/STEP/policy.h5,
    /// checkpoint.h5).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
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
    /// SAC implementation: softlearning (actor every step) or delayed (every 2nd step).
    #[arg(long, value_enum)]
    pub flavour: Option<Flavour>,
    /// Seed (train.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override any config field, e.g. --set sac.actor_lr=1e-3 --set train.eval_every=5000.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

struct FileSink {
    dir: PathBuf,
    metrics: CsvLog,
    bar: ProgressBar,
}

impl OnlineSink for FileSink {
    fn metrics(&mut self, m: &OnlineMetrics) -> Result<(), SinkError> {
        self.metrics.append(m)?;
        Ok(())
    }
    fn snapshot(&mut self, step: u64, s: &PolicySnapshot) -> Result<(), SinkError> {
        let dir = self.dir.join("snapshots").join(step.to_string());
        std::fs::create_dir_all(&dir)?;
        s.save(&dir)?;
        self.bar.println(format!(
            "snapshot {step}: eval return {:.1} ± {:.1}",
            s.meta.eval_return_mean, s.meta.eval_return_std
        ));
        Ok(())
    }
    fn checkpoint(&mut self, state: &OnlineState) -> Result<(), SinkError> {
        state.save(&self.dir.join(CHECKPOINT))?;
        Ok(())
    }
    fn progress(&mut self, step: u64, last_eval: Option<f64>) {
        if step % 100 == 0 {
            self.bar.set_position(step);
            if let Some(e) = last_eval {
                self.bar.set_message(format!("eval {e:.0}"));
            }
        }
    }
}

fn resolve(a: &TrainDemoArgs) -> anyhow::Result<DemoConfig> {
    let mut cfg: DemoConfig = match &a.config {
        Some(p) => config::load(p)?,
        None => DemoConfig {
            sac: SacConfig::for_flavour(a.flavour.unwrap_or(Flavour::Softlearning)),
            ..DemoConfig::default()
        },
    };
    if let Some(f) = a.flavour {
        cfg.train.flavour = f;
        cfg.sac.policy_delay = SacConfig::for_flavour(f).policy_delay;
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
    if cfg.sac.batch_size == 0 || cfg.train.log_every == 0 {
        bail!("sac.batch_size and train.log_every must be positive");
    }
    Ok(cfg)
}

pub fn run(a: TrainDemoArgs) -> anyhow::Result<()> {
    let (dir, mut state) = match &a.resume {
        Some(dir) => {
            let ck = dir.join(CHECKPOINT);
            let mut state = OnlineState::load(&ck)
                .with_context(|| format!("resuming from {}", ck.display()))?;
            if let Some(s) = a.steps {
                state.cfg.train.steps = s;
            }
            CsvLog::new(dir.join(METRICS_CSV)).truncate_after(state.step)?;
            (dir.clone(), state)
        }
        None => {
            let dir = a.out.clone().expect("clap requires --out without --resume");
            if dir.join(CHECKPOINT).exists() {
                bail!(
                    "{} already holds a run; use --resume {} to continue it",
                    dir.display(),
                    dir.display()
                );
            }
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let _ = std::fs::remove_file(dir.join(METRICS_CSV));
            (dir, OnlineState::new(resolve(&a)?))
        }
    };
    write_text(&dir.join(CONFIG_TOML), &config::to_toml(&state.cfg))?;
    let mut info = RunInfo::new("train-demo", state.cfg.train.seed, 1);
    info.step = state.step;
    info.write(&dir)?;

    let model = Arc::new(HalfCheetah::load_model()?);
    let bar = ProgressBar::new(state.cfg.train.steps).with_style(
        ProgressStyle::with_template(
            "train-demo {bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}",
        )
        .expect("static template"),
    );
    bar.set_position(state.step);
    let mut sink = FileSink {
        dir: dir.clone(),
        metrics: CsvLog::new(dir.join(METRICS_CSV)),
        bar: bar.clone(),
    };
    let t0 = std::time::Instant::now();
    let outcome = train(&mut state, &model, &mut sink);
    bar.finish_and_clear();
    info.step = state.step;
    info.finished_unix = Some(crate::run_dir::now_unix());
    info.wall_s = t0.elapsed().as_secs_f64();
    match outcome {
        Ok(Outcome::Completed) => {
            info.status = "completed".into();
            final_policy(&dir, &state)?;
            info.write(&dir)?;
            println!(
                "train-demo: completed {} steps in {:.0} s → {}",
                state.step,
                info.wall_s,
                dir.display()
            );
            Ok(())
        }
        Ok(Outcome::Diverged { step, reason }) => {
            info.record_diverged(&dir, step, &reason)?;
            Ok(())
        }
        Err(e) => {
            info.record_failed(&dir, &e.to_string())?;
            Err(anyhow::anyhow!(e)).context(format!("train-demo in {}", dir.display()))
        }
    }
}

/// The final actor, as `DIR/policy.h5`.
fn final_policy(dir: &Path, state: &OnlineState) -> anyhow::Result<()> {
    let t = &state.cfg.train;
    let snap = PolicySnapshot {
        actor: state.sac.actor.clone(),
        meta: crate::policy::snapshot::PolicyMeta {
            name: format!("sac-{}-s{}-{}", t.flavour.name(), t.seed, state.step),
            algorithm: "SAC".into(),
            flavour: t.flavour.name().into(),
            training_steps: state.step,
            seed: t.seed,
            ..Default::default()
        },
    };
    snap.save(dir)?;
    Ok(())
}
