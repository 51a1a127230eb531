//! A `train-model` run directory: the resolved config, run.json, metrics.csv streamed epoch by
//! epoch, and at the end model.h5 and summary.json (or a divergence recorded in run.json).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use super::ensemble::select_elites;
use super::trainer::{EpochMetrics, TrainError, Trainer, train_ensemble_resumable};
use super::{ModelConfig, Objective, TrainData};
use crate::data::{Dataset, load_training_sets};
use crate::io::progress::{Progress, ProgressSpec};
use crate::io::store::{StoreReader, StoreWriter};
use crate::io::tensorboard::Scalars;
use crate::io::write_text;
use crate::run::{
    CHECKPOINT, CONFIG_TOML, Ending, METRICS_CSV, MODEL_FILE, ModelRunSummary, RunInfo, absolute,
    check_resumable, claim_run_dir, file_fingerprint, refuse_if_live,
};

/// One `metrics.csv` row: fixed columns, one risk column per domain, one holdout-MSE column per
/// member, and the elites that MSE would pick.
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
    for (i, x) in m.holdout_metric.iter().enumerate() {
        h.push(format!("holdout_metric_{i}"));
        v.push(x.to_string());
    }
    let el = select_elites(&m.holdout_metric, elites);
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

/// Resolves `rex.objective = "auto"` for `domains` training domains, and warns where the
/// objective cannot do what it says.
pub fn resolve_objective(cfg: &ModelConfig, domains: usize) -> ModelConfig {
    let mut cfg = cfg.clone();
    let asked = cfg.rex.objective;
    cfg.rex.objective = asked.resolve(domains);
    if domains < 2 {
        if asked != Objective::Auto && asked != Objective::Erm {
            eprintln!(
                "warning: objective {} on one training domain: the penalty across domains is \
                 zero, so phase 2 only repeats phase 1",
                asked.name()
            );
        } else if cfg.rex.beta != 0.0 {
            eprintln!(
                "warning: β = {} ignored: one training domain, so the model is trained with ERM",
                cfg.rex.beta
            );
        }
    }
    cfg
}

/// A new train-model run, or the continuation of an interrupted one from its checkpoint.
pub enum ModelStart {
    Fresh {
        data: Vec<PathBuf>,
        out: PathBuf,
        cfg: Box<ModelConfig>,
        /// Move a finished or foreign run in `out` aside instead of refusing.
        overwrite: bool,
    },
    Resume {
        dir: PathBuf,
    },
}

/// Keeps the metrics rows of epochs before `epoch` (the second column): a resumed run logs the
/// rest again.
fn truncate_metrics(path: &Path, epoch: usize) -> std::io::Result<()> {
    crate::io::CsvLog::new(path.to_path_buf()).keep_rows(1, |e| e < epoch as u64)
}

/// Trains a model on `data` with `cfg` into the run directory `out` on `threads` workers.
pub fn train_model_run(
    data: &[PathBuf],
    out: &Path,
    cfg: &ModelConfig,
    threads: usize,
) -> anyhow::Result<()> {
    train_model(
        ModelStart::Fresh {
            data: data.to_vec(),
            out: out.to_path_buf(),
            cfg: Box::new(cfg.clone()),
            overwrite: false,
        },
        threads,
        None,
    )
}

/// Trains (or continues) a model in its run directory; checkpoints every
/// `train.checkpoint_every` epochs and at the phase switch, on `threads` workers (the model is
/// the same for any count). With `tensorboard`, scalars also go to an event file in that
/// directory.
pub fn train_model(
    start: ModelStart,
    threads: usize,
    tensorboard: Option<&Path>,
) -> anyhow::Result<()> {
    // Everything is read and checked before the run directory is created or touched.
    let (data, out, cfg, resume) = match start {
        ModelStart::Fresh {
            data,
            out,
            cfg,
            overwrite,
        } => {
            claim_run_dir(&out, "train-model", overwrite)?;
            (data, out, *cfg, None)
        }
        ModelStart::Resume { dir } => {
            crate::run::check_resume(&dir, "train-model", false).map_err(anyhow::Error::msg)?;
            refuse_if_live(&dir)?;
            let ck = dir.join(CHECKPOINT);
            let r = StoreReader::open(&ck).with_context(|| {
                format!(
                    "resuming {}: no usable checkpoint (a model run checkpoints every \
                     train.checkpoint_every epochs)",
                    dir.display()
                )
            })?;
            let data: Vec<PathBuf> = r.json("run/data")?;
            let cfg: ModelConfig = r.json("run/config")?;
            // Checkpoints of older versions hold no fingerprints (and the paths as typed).
            let checked = if r.has("run/data_fingerprints") {
                let was: Vec<String> = r.json("run/data_fingerprints")?;
                let recorded: Vec<(String, PathBuf, String)> = data
                    .iter()
                    .zip(was.iter().cloned())
                    .map(|(p, f)| ("training data".to_string(), p.clone(), f))
                    .collect();
                check_resumable(&dir, &recorded).map_err(anyhow::Error::msg)?;
                Some(was)
            } else {
                None
            };
            (data, dir, cfg, Some((r, checked)))
        }
    };
    let (resume, checked) = match resume {
        Some((r, c)) => (Some(r), c),
        None => (None, None),
    };
    let (sets, names) = load_training_sets(&data)?;
    // Absolute paths and the files' fingerprints, taken once they have been read: a resume
    // from any directory finds them and checks that they are the files the run started with.
    let data: Vec<PathBuf> = data.iter().map(|p| absolute(p)).collect();
    // A resume has just checked them against the checkpoint's: not read twice.
    let fingerprints = match checked {
        Some(f) => f,
        None => data
            .iter()
            .map(|p| file_fingerprint(p).with_context(|| format!("fingerprinting {}", p.display())))
            .collect::<anyhow::Result<Vec<String>>>()?,
    };
    let refs: Vec<&Dataset> = sets.iter().collect();
    let rows = TrainData::from_datasets(&refs);
    // The holdout and the training split need a row each; said before the folder exists.
    if rows.len() < 2 {
        bail!(
            "{}: need at least 2 rows to train a model, got {}",
            data.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            rows.len()
        );
    }
    let cfg = &resolve_objective(&cfg, names.len());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let out = out.as_path();
    write_text(&out.join(CONFIG_TOML), &crate::config::to_toml(cfg))?;
    let mut info = if resume.is_some() {
        RunInfo::resumed(out, "train-model", cfg.train.seed, threads)
    } else {
        RunInfo::new("train-model", cfg.train.seed, threads)
    };
    info.write(out)?;
    crate::run::start_heartbeat(out);

    let metrics_path = out.join(METRICS_CSV);
    let resume_epoch = match &resume {
        Some(r) => {
            r.json::<(usize, u8, usize, usize, usize, usize)>("trainer/counters")?
                .2
        }
        None => 0,
    };
    if resume.is_some() {
        truncate_metrics(&metrics_path, resume_epoch)?;
    } else {
        let _ = std::fs::remove_file(&metrics_path);
    }
    // Streamed row by row (flushed), so a long run can be watched and a crash keeps its epochs.
    let metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .with_context(|| format!("writing {}", metrics_path.display()))?;
    let mut wrote_header = metrics_file
        .metadata()
        .map(|m| m.len() > 0)
        .unwrap_or(false);
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(metrics_file);
    let mut scalars = Scalars::open(tensorboard).context("creating the TensorBoard event file")?;
    let progress = Progress::new(
        ProgressSpec {
            label: "train-model",
            noun: "epoch",
            total: None,
            rate: Some("epochs/s"),
            every_n: 10,
            template: "train-model {spinner} epoch {pos}  {msg}  {elapsed}",
        },
        resume_epoch as u64,
    );
    let mut last_phase: Option<u8> = None;
    crate::io::progress::say(format_args!(
        "train-model: {} rows, {} domain{} ({}), objective {:?}, β = {}",
        rows.len(),
        names.len(),
        if names.len() == 1 { "" } else { "s" },
        names.values().cloned().collect::<Vec<_>>().join(", "),
        cfg.rex.objective,
        cfg.rex.beta
    ));
    if let Some(p) = scalars.path() {
        progress.log(format!("train-model: TensorBoard {}", p.display()));
    }
    let t0 = std::time::Instant::now();
    let mut io_err: Option<anyhow::Error> = None;
    let ck_path = out.join(CHECKPOINT);
    let info_cell = std::cell::RefCell::new(&mut info);
    let mut save = |t: &Trainer| -> Result<(), String> {
        let mut w = StoreWriter::new();
        w.json("run/config", cfg)
            .json("run/data", &data)
            .json("run/data_fingerprints", &fingerprints);
        t.save_state(&mut w);
        w.write(&ck_path).map_err(|e| e.to_string())?;
        info_cell
            .borrow_mut()
            .checkpointed(out, t.epoch as u64, t0)
            .map_err(|e| e.to_string())?;
        progress.log(format!(
            "train-model checkpoint at epoch {} (phase {})",
            t.epoch, t.phase
        ));
        Ok(())
    };
    let result = train_ensemble_resumable(
        &rows,
        cfg,
        names.clone(),
        resume.as_ref(),
        threads,
        &mut |m| {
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
            let el = select_elites(&m.holdout_metric, cfg.ensemble.elites);
            let elite_mse =
                el.iter().map(|&e| m.holdout_mse[e]).sum::<f64>() / el.len().max(1) as f64;
            if last_phase != Some(m.phase) {
                let what = if m.phase == 1 {
                    "phase 1 (maximum likelihood, early stopping)".to_string()
                } else {
                    format!(
                        "phase 2 ({}, β = {}, {} × the phase-1 epochs)",
                        cfg.rex.objective.name(),
                        cfg.rex.beta,
                        cfg.rex.rex_epochs_multiplier
                    )
                };
                progress.event(format!("train-model: {what} from epoch {}", m.epoch));
                last_phase = Some(m.phase);
            }
            let mut tags: Vec<(String, Option<f64>)> = vec![
                ("losses/train_loss".into(), Some(m.loss)),
                ("losses/sum_risks".into(), Some(m.sum_risks)),
                ("losses/var_risks".into(), Some(m.var_risks)),
                ("charts/holdout_mse".into(), Some(elite_mse)),
                ("charts/best_holdout_mse".into(), Some(best)),
                ("charts/strength".into(), Some(m.strength)),
                ("charts/phase".into(), Some(m.phase as f64)),
            ];
            for (id, name) in &names {
                tags.push((format!("losses/risk_{name}"), m.risks.get(id).copied()));
            }
            let refs: Vec<(&str, Option<f64>)> =
                tags.iter().map(|(t, v)| (t.as_str(), *v)).collect();
            scalars.write(m.epoch as u64, &refs);
            progress.set_message(format!(
                "phase {} loss {:.3} sum risks {:.3} var risks {:.4} holdout MSE elites {elite_mse:.4} best {best:.4}",
                m.phase, m.loss, m.sum_risks, m.var_risks
            ));
            progress.set_position(m.epoch as u64 + 1);
        },
        &mut save,
    );
    progress.finish();
    drop(w);
    if let Some(e) = io_err {
        return Err(e.context(format!("writing {}", metrics_path.display())));
    }
    match result {
        Ok((model, summary)) => {
            let cfg_json = serde_json::to_value(cfg)?;
            model.save(&out.join(MODEL_FILE), &cfg_json)?;
            ModelRunSummary {
                summary: summary.clone(),
                domains: names,
                data: data.iter().map(|p| p.display().to_string()).collect(),
            }
            .write(out)?;
            let epochs = (summary.phase1_epochs + summary.phase2_epochs) as u64;
            info.finish(out, &Ending::Completed, epochs, t0)?;
            // model.h5 holds the result; a finished model cannot be continued.
            let _ = std::fs::remove_file(&ck_path);
            let kept_phase1 = summary
                .weight_source
                .iter()
                .filter(|s| s.phase == 1)
                .count();
            crate::io::progress::say(format_args!(
                "train-model: {} + {} epochs in {:.0} s; elites {:?}, elite holdout MSE {:.5}; \
                 {kept_phase1} of {} members end on phase-1 weights → {}",
                summary.phase1_epochs,
                summary.phase2_epochs,
                info.wall_s,
                summary.elites,
                summary.elite_holdout_mse,
                summary.weight_source.len(),
                out.display()
            ));
            Ok(())
        }
        Err(TrainError::Diverged {
            phase,
            epoch,
            reason,
        }) => {
            let ending = Ending::Diverged {
                step: epoch as u64,
                reason: format!("phase {phase}: {reason}"),
            };
            info.finish(out, &ending, epoch as u64, t0)?;
            Ok(())
        }
        Err(TrainError::Interrupted { epoch, signal }) => {
            let ending = Ending::Interrupted {
                step: epoch as u64,
                signal,
            };
            info.finish(out, &ending, epoch as u64, t0)?;
            Ok(())
        }
        Err(e) => {
            info.record_failed(out, &e.to_string())?;
            Err(e.into())
        }
    }
}
