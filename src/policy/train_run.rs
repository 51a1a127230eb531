//! A `train-policy` run directory: MOPO (MBPO at λ = 0) with metrics.csv, the penalty-vs-error
//! samples, a checkpoint to resume from, inputs.json, and the final policy.h5 (or a divergence
//! in run.json).
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};

use super::mopo::{
    ErrorSample, MopoMetrics, MopoOutcome, MopoSink, MopoState, PolicyConfig, SinkError,
    real_buffer, train_mopo,
};
use super::snapshot::{PolicyMeta, PolicySnapshot};
use crate::data::hdf5_io;
use crate::dynamics::load_model;
use crate::dynamics::prep::prepare;
use crate::dynamics::trainer::TrainData;
use crate::env::HalfCheetah;
use crate::io::progress::{Progress, ProgressSpec};
use crate::io::tensorboard::Scalars;
use crate::io::{CsvLog, write_text};
use crate::run::{
    CHECKPOINT, CONFIG_TOML, ERRORS_CSV, INPUTS_JSON, METRICS_CSV, MODEL_PREP_JSON,
    PREPARED_MODEL_FILE, PolicyInputs, RunInfo, check_resumable, claim_run_dir, refuse_if_live,
};

/// A new run or the continuation of an interrupted one.
pub enum PolicyStart {
    Fresh {
        out: PathBuf,
        cfg: Box<PolicyConfig>,
        inputs: PolicyInputs,
        /// Move a finished or foreign run in `out` aside instead of refusing.
        overwrite: bool,
    },
    /// `steps` may extend the run.
    Resume { dir: PathBuf, steps: Option<u64> },
}

struct FileSink {
    dir: PathBuf,
    metrics: CsvLog,
    errors: CsvLog,
    progress: Progress,
    scalars: Scalars,
    info: RunInfo,
    started: std::time::Instant,
    /// "†" where the evaluation episodes are shorter than 1000 steps: D4RL scores are defined
    /// for full episodes.
    score_mark: &'static str,
}

impl MopoSink for FileSink {
    fn epoch(&mut self, m: &MopoMetrics, errors: &[ErrorSample]) -> Result<(), SinkError> {
        self.metrics.append(m)?;
        for e in errors {
            self.errors.append(e)?;
        }
        self.scalars.write(
            m.step,
            &[
                ("charts/eval_return", Some(m.eval_return_mean)),
                ("charts/d4rl_score", Some(m.d4rl_score)),
                ("charts/SPS", Some(m.updates_per_s)),
                ("losses/qf_loss", Some(m.critic_loss)),
                ("losses/actor_loss", Some(m.actor_loss)),
                ("losses/alpha", Some(m.alpha)),
                ("charts/q_mean", Some(m.q_mean)),
                ("charts/q_abs_max", Some(m.q_abs_max)),
                ("charts/penalty_mean", Some(m.penalty_mean)),
                ("charts/model_reward_mean", Some(m.model_reward_mean)),
                (
                    "charts/penalised_reward_mean",
                    Some(m.penalised_reward_mean),
                ),
                ("charts/rollout_s", Some(m.rollout_s)),
            ],
        );
        self.progress.set_message(format!(
            "epoch {} eval {:.1} (d4rl {:.1}{}) q {:.2} penalty {:.4} model reward {:.3} rollout {:.1}s",
            m.epoch,
            m.eval_return_mean,
            m.d4rl_score,
            self.score_mark,
            m.q_mean,
            m.penalty_mean,
            m.model_reward_mean,
            m.rollout_s
        ));
        Ok(())
    }
    fn checkpoint(&mut self, s: &MopoState) -> Result<(), SinkError> {
        s.save(&self.dir.join(CHECKPOINT))?;
        let step = s.epoch * s.cfg.mopo.epoch_length;
        self.info.q_blowup = s.q_blowup;
        self.info.checkpointed(&self.dir, step, self.started)?;
        self.progress.log(format!(
            "train-policy checkpoint at step {step} (epoch {})",
            s.epoch
        ));
        Ok(())
    }
    fn progress(&mut self, step: u64, _last_eval: f64) {
        self.progress.set_position(step);
    }
}

/// Trains a policy into its run directory; model rollouts and SAC updates use `threads`
/// (results do not depend on it). With `tensorboard`, scalars also go to an event file in that directory.
pub fn train_policy_run(
    start: PolicyStart,
    threads: usize,
    tensorboard: Option<&Path>,
) -> anyhow::Result<()> {
    // Everything is read and checked before a run directory is created or touched.
    let (dir, mut state, inputs, fresh) = match start {
        PolicyStart::Resume { dir, steps } => {
            crate::run::check_resume(&dir, "train-policy", true).map_err(anyhow::Error::msg)?;
            refuse_if_live(&dir)?;
            let ck = dir.join(CHECKPOINT);
            let mut state =
                MopoState::load(&ck).with_context(|| format!("resuming from {}", ck.display()))?;
            if let Some(s) = steps {
                state.cfg.mopo.steps = s;
            }
            let (cfg, note) = state.cfg.clone().resolved()?;
            if let Some(n) = note {
                eprintln!("note: {n}");
            }
            state.cfg = cfg;
            let inputs = PolicyInputs::read(&dir).map_err(anyhow::Error::msg)?;
            for p in [&inputs.model, &inputs.data, &inputs.start_data] {
                if p.is_relative() && !p.exists() {
                    bail!(
                        "resuming {}: its {INPUTS_JSON} names `{}`, a path relative to the \
                         directory the run was started from (runs of older versions kept \
                         paths as typed): resume it from there",
                        dir.display(),
                        p.display()
                    );
                }
            }
            check_resumable(&dir, &inputs.fingerprinted()).map_err(anyhow::Error::msg)?;
            (dir, state, inputs, false)
        }
        PolicyStart::Fresh {
            out: dir,
            cfg,
            inputs,
            overwrite,
        } => {
            if cfg.mopo.horizon == 0 || cfg.mopo.rollout_batch == 0 || cfg.mopo.epoch_length == 0 {
                bail!("mopo.horizon, mopo.rollout_batch and mopo.epoch_length must be positive");
            }
            claim_run_dir(&dir, "train-policy", overwrite)?;
            (dir, MopoState::new(*cfg), inputs, true)
        }
    };
    let mut model = load_model(&inputs.model)?;
    model.threads = threads;
    state.sac.threads = threads;
    let real = hdf5_io::read_nonempty(&inputs.data)
        .with_context(|| format!("reading {}", inputs.data.display()))?;
    let starts = hdf5_io::read_nonempty(&inputs.start_data)
        .with_context(|| format!("reading {}", inputs.start_data.display()))?;
    // The model's preparation splits D_env into a holdout and the rest, a row each at least;
    // said before the run folder exists.
    if state.cfg.mopo.model_prep.active() && real.len() < 2 {
        bail!(
            "{}: need at least 2 rows to prepare the model on D_env (mopo.model_prep), got {}",
            inputs.data.display(),
            real.len()
        );
    }
    if fresh {
        // Absolute paths and the files' fingerprints, taken once they have been read: a
        // resume checks them, an evaluation finds the model from any directory.
        let inputs = PolicyInputs::recorded(&inputs.model, &inputs.data, &inputs.start_data)
            .context("fingerprinting the inputs")?;
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        for f in [
            METRICS_CSV,
            ERRORS_CSV,
            MODEL_PREP_JSON,
            PREPARED_MODEL_FILE,
        ] {
            let _ = std::fs::remove_file(dir.join(f));
        }
        inputs.write(&dir)?;
    } else {
        CsvLog::new(dir.join(METRICS_CSV)).truncate_after(state.epoch)?;
        truncate_errors(&dir.join(ERRORS_CSV), state.epoch)?;
    }
    write_text(&dir.join(CONFIG_TOML), &crate::config::to_toml(&state.cfg))?;
    // run.json and the heartbeat before the preparation, which may train: a run stopped during
    // it is a resumable one, not a folder nothing claims.
    let mut info = if fresh {
        RunInfo::new("train-policy", state.cfg.mopo.seed, threads)
    } else {
        RunInfo::resumed(&dir, "train-policy", state.cfg.mopo.seed, threads)
    };
    info.step = state.epoch * state.cfg.mopo.epoch_length;
    info.write(&dir)?;
    crate::run::start_heartbeat(&dir);
    // The same preparation on a resume: its holdout and bootstrap come from the policy's seed
    // and the fingerprinted inputs, so the model is the one the run started with.
    let (model, prep) = prepare(
        model,
        &TrainData::from_datasets(&[&real]),
        &state.cfg.mopo.model_prep,
        state.cfg.mopo.seed,
        threads,
    )
    .with_context(|| format!("preparing the model on D_env {}", inputs.data.display()))?;
    let prep_json = serde_json::to_value(&prep)?;
    write_text(
        &dir.join(MODEL_PREP_JSON),
        &serde_json::to_string_pretty(&prep_json)?,
    )?;
    if prep.config.active() {
        model.save(
            &dir.join(PREPARED_MODEL_FILE),
            &serde_json::json!({ "prepared_for": "train-policy", "model_prep": prep_json }),
        )?;
    }
    info.model_prep = Some(prep_json);
    info.write(&dir)?;

    let sim = Arc::new(HalfCheetah::load_model()?);
    let scalars = Scalars::open(tensorboard).context("creating the TensorBoard event file")?;
    let total = state.cfg.mopo.steps;
    let epochs = total / state.cfg.mopo.epoch_length;
    let progress = Progress::new(
        ProgressSpec {
            label: "train-policy",
            noun: "step",
            total: Some(total),
            rate: Some("updates/s"),
            every_n: ProgressSpec::twentieths(epochs) * state.cfg.mopo.epoch_length,
            template: "train-policy {bar:30} {pos}/{len} updates  eta {eta}  {msg}",
        },
        info.step,
    );
    progress.log(format!(
        "train-policy: λ = {}, h = {}, updates {}..{total} ({} per epoch), {} rollouts per epoch \
         ({}), seed {}, {threads} thread{}, D_env {}, starts {} → {}{}",
        state.cfg.mopo.lambda,
        state.cfg.mopo.horizon,
        info.step,
        state.cfg.mopo.epoch_length,
        state.cfg.mopo.rollouts_per_epoch(),
        state.cfg.mopo.rollout_batch_rule,
        state.cfg.mopo.seed,
        if threads == 1 { "" } else { "s" },
        inputs.data.display(),
        inputs.start_data.display(),
        dir.display(),
        scalars
            .path()
            .map(|p| format!(", TensorBoard {}", p.display()))
            .unwrap_or_default()
    ));
    progress.log(format!(
        "train-policy: model preparation: {}",
        prep.describe()
    ));
    let t0 = std::time::Instant::now();
    let mut sink = FileSink {
        dir: dir.clone(),
        metrics: CsvLog::new(dir.join(METRICS_CSV)),
        errors: CsvLog::new(dir.join(ERRORS_CSV)),
        progress,
        scalars,
        info,
        started: t0,
        score_mark: if state.cfg.mopo.max_episode_steps
            < crate::env::half_cheetah::MAX_EPISODE_STEPS
        {
            "†: episodes shorter than 1000 steps"
        } else {
            ""
        },
    };
    let outcome = train_mopo(
        &mut state,
        &model,
        &real_buffer(&real),
        &starts.observations,
        &sim,
        &mut sink,
    );
    sink.progress.finish();
    let mut info = sink.info;
    let step = state.epoch * state.cfg.mopo.epoch_length;
    info.q_blowup = state.q_blowup;
    if let Some(b) = state.q_blowup {
        crate::io::progress::say(format_args!(
            "train-policy: Q blew up (|mean Q| > {:.0e}) first at update {}, extreme {:.3e}; \
             the run went on (recorded in run.json)",
            state.cfg.mopo.max_abs_q, b.first_step, b.extreme_q
        ));
    }
    match outcome {
        Ok(MopoOutcome::Completed) => {
            // Every epoch ends with an evaluation; metrics.csv has the last, also after a resume.
            let (eval_mean, eval_std) =
                super::snapshot::last_eval(&dir.join(METRICS_CSV)).unwrap_or((0.0, 0.0));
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
                    training_steps: step,
                    seed: state.cfg.mopo.seed,
                    eval_return_mean: eval_mean,
                    eval_return_std: eval_std,
                    ..Default::default()
                },
            };
            snap.save(&dir)?;
            info.finish(&dir, &MopoOutcome::Completed, step, t0)?;
            crate::io::progress::say(format_args!(
                "train-policy: completed {} updates in {:.0} s → {}",
                info.step,
                info.wall_s,
                dir.display()
            ));
            Ok(())
        }
        Ok(ending) => {
            info.finish(&dir, &ending, step, t0)?;
            Ok(())
        }
        Err(e) => {
            info.record_failed(&dir, &e.to_string())?;
            Err(anyhow::anyhow!(e)).context(format!("train-policy in {}", dir.display()))
        }
    }
}

/// Error samples carry their epoch in the first column, like metrics rows.
fn truncate_errors(path: &Path, epoch: u64) -> std::io::Result<()> {
    CsvLog::new(path.to_path_buf()).truncate_after(epoch)
}
