//! A `train-model` run directory: the resolved config, run.json, metrics.csv streamed epoch by
//! epoch, and at the end model.h5 and summary.json (or a divergence recorded in run.json).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use super::ensemble::{GaussianEnsemble, select_elites};
use super::trainer::{
    Counters, EpochMetrics, EpochSink, TrainError, TrainSummary, Trainer, train_ensemble_resumable,
};
use super::{ModelConfig, Objective, TrainData};
use crate::data::{Dataset, load_training_sets};
use crate::io::progress::ProgressSpec;
use crate::io::store::{StoreReader, StoreWriter};
use crate::run::driver::{self, Claim, Cut, Logs, Opening, Run};
use crate::run::{
    CHECKPOINT, Ending, METRICS_CSV, MODEL_FILE, ModelRunSummary, absolute, check_resumable,
    file_fingerprint,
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
    v.push(elite_mse(m, &el).to_string());
    h.push("epoch_s".into());
    v.push(m.epoch_s.to_string());
    (h, v)
}

/// The mean holdout MSE of the members `elites`.
fn elite_mse(m: &EpochMetrics, elites: &[usize]) -> f64 {
    elites.iter().map(|&e| m.holdout_mse[e]).sum::<f64>() / elites.len().max(1) as f64
}

/// Resolves `rex.objective = "auto"` for `domains` training domains, and warns where the
/// objective cannot do what it says.
pub(crate) fn resolve_objective(cfg: &ModelConfig, domains: usize) -> ModelConfig {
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

/// Trains a model on `data` with `cfg` into the run directory `out` on `threads` workers.
pub(crate) fn train_model_run(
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

/// A model run as `start` asks for it, read and checked before its directory is touched.
struct Begun {
    data: Vec<PathBuf>,
    out: PathBuf,
    cfg: ModelConfig,
    /// A resume's checkpoint and the epoch it continues from.
    resume: Option<(StoreReader, usize)>,
    /// The data's fingerprints, where a resume has just checked them against its checkpoint's.
    checked: Option<Vec<String>>,
}

/// Claims the run directory; a resume reads its checkpoint and checks that the data are the
/// files the run started with.
fn begin(start: ModelStart) -> anyhow::Result<Begun> {
    let (data, out, cfg, overwrite) = match start {
        ModelStart::Fresh {
            data,
            out,
            cfg,
            overwrite,
        } => (data, out, cfg, overwrite),
        ModelStart::Resume { dir } => return resume(dir),
    };
    driver::claim(&out, KIND, Claim::Fresh { overwrite })?;
    Ok(Begun {
        data,
        out,
        cfg: *cfg,
        resume: None,
        checked: None,
    })
}

fn resume(dir: PathBuf) -> anyhow::Result<Begun> {
    driver::claim(&dir, KIND, Claim::Resume { extends: false })?;
    let r = StoreReader::open(&dir.join(CHECKPOINT)).with_context(|| {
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
    let epoch = r.json::<Counters>("trainer/counters")?.2;
    Ok(Begun {
        data,
        out: dir,
        cfg,
        resume: Some((r, epoch)),
        checked,
    })
}

const KIND: &str = "train-model";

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
    let Begun {
        data,
        out,
        cfg,
        resume,
        checked,
    } = begin(start)?;
    let (sets, names) = load_training_sets(&data)?;
    // Absolute paths and the files' fingerprints, taken once they have been read: a resume
    // from any directory finds them and checks that they are the files the run started with.
    let data: Vec<PathBuf> = data.iter().map(|p| absolute(p)).collect();
    // A resume has just checked them against the checkpoint's: not read twice.
    let fingerprints = match checked {
        Some(f) => f,
        None => fingerprint_all(&data)?,
    };
    let rows = training_rows(&sets, &data)?;
    let cfg = &resolve_objective(&cfg, names.len());
    let resume_epoch = resume.as_ref().map_or(0, |(_, e)| *e);
    let mut run = Run::open(Opening {
        kind: KIND,
        dir: &out,
        seed: cfg.train.seed,
        threads,
        step: 0,
        config: crate::config::to_toml(cfg),
        resumed: resume.as_ref().map(|_| Cut {
            column: 1,
            below: resume_epoch as u64,
        }),
        logs: &[METRICS_CSV],
        stale: &[],
    })?;
    let logs = run.logs(tensorboard, PROGRESS, resume_epoch as u64)?;
    logs.create_metrics()?;
    announce(&rows, &names, cfg);
    if let Some(p) = logs.scalars.path() {
        logs.progress
            .log(format!("train-model: TensorBoard {}", p.display()));
    }
    let mut sink = FileSink {
        run,
        logs,
        cfg,
        names: &names,
        data: &data,
        fingerprints: &fingerprints,
        last_phase: None,
        io_err: None,
    };
    let resume = resume.as_ref().map(|(r, _)| r);
    let result = train_ensemble_resumable(&rows, cfg, names.clone(), resume, threads, &mut sink);
    let FileSink {
        run, logs, io_err, ..
    } = sink;
    logs.progress.finish();
    if let Some(e) = io_err {
        return Err(e.context(format!("writing {}", logs.metrics_path().display())));
    }
    conclude(run, result, cfg, names, &data)
}

const PROGRESS: ProgressSpec = ProgressSpec {
    label: "train-model",
    noun: "epoch",
    total: None,
    rate: Some("epochs/s"),
    every_n: 10,
    template: "train-model {spinner} epoch {pos}  {msg}  {elapsed}",
};

/// The rows of `sets` (read from `data`) to train on.
fn training_rows(sets: &[Dataset], data: &[PathBuf]) -> anyhow::Result<TrainData> {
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
    Ok(rows)
}

fn announce(rows: &TrainData, names: &BTreeMap<i32, String>, cfg: &ModelConfig) {
    crate::io::progress::say(format_args!(
        "train-model: {} rows, {} domain{} ({}), objective {:?}, β = {}",
        rows.len(),
        names.len(),
        if names.len() == 1 { "" } else { "s" },
        names.values().cloned().collect::<Vec<_>>().join(", "),
        cfg.rex.objective,
        cfg.rex.beta
    ));
}

/// The fingerprint of each data file ([`file_fingerprint`]).
fn fingerprint_all(data: &[PathBuf]) -> anyhow::Result<Vec<String>> {
    data.iter()
        .map(|p| file_fingerprint(p).with_context(|| format!("fingerprinting {}", p.display())))
        .collect()
}

/// Ends the run: a trained model is saved with its summary, a divergence or an interruption
/// recorded, an error recorded and returned.
fn conclude(
    run: Run,
    result: Result<(GaussianEnsemble, TrainSummary), TrainError>,
    cfg: &ModelConfig,
    names: BTreeMap<i32, String>,
    data: &[PathBuf],
) -> anyhow::Result<()> {
    let out = run.dir.clone();
    let (outcome, done) = match result {
        Ok(done) => (Ok(Ending::Completed), Some(done)),
        Err(TrainError::Diverged {
            phase,
            epoch,
            reason,
        }) => {
            let reason = format!("phase {phase}: {reason}");
            let step = epoch as u64;
            (Ok(Ending::Diverged { step, reason }), None)
        }
        Err(TrainError::Interrupted { epoch, signal }) => {
            let step = epoch as u64;
            (Ok(Ending::Interrupted { step, signal }), None)
        }
        Err(e) => (Err(e), None),
    };
    let epochs = done
        .as_ref()
        .map_or(0, |(_, s)| (s.phase1_epochs + s.phase2_epochs) as u64);
    let complete = || -> anyhow::Result<()> {
        if let Some((model, summary)) = &done {
            model.save(&out.join(MODEL_FILE), &serde_json::to_value(cfg)?)?;
            ModelRunSummary {
                summary: summary.clone(),
                domains: names,
                data: data.iter().map(|p| p.display().to_string()).collect(),
            }
            .write(&out)?;
        }
        Ok(())
    };
    let info = run.conclude(outcome, epochs, complete, anyhow::Error::from)?;
    let (Some(info), Some((_, summary))) = (info, &done) else {
        return Ok(());
    };
    // model.h5 holds the result; a finished model cannot be continued.
    let _ = std::fs::remove_file(out.join(CHECKPOINT));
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

/// The run directory a model trains into: metrics.csv, the TensorBoard scalars, the progress
/// line and the checkpoints.
struct FileSink<'a> {
    run: Run,
    logs: Logs,
    cfg: &'a ModelConfig,
    names: &'a BTreeMap<i32, String>,
    /// What a checkpoint keeps beside the trainer, for a resume.
    data: &'a Vec<PathBuf>,
    fingerprints: &'a Vec<String>,
    last_phase: Option<u8>,
    /// The first failure to write metrics.csv: the training goes on, and fails at its end.
    io_err: Option<anyhow::Error>,
}

impl EpochSink for FileSink<'_> {
    fn epoch(&mut self, m: &EpochMetrics) {
        let (h, v) = csv_row(m, self.names, self.cfg.ensemble.elites);
        if let Err(e) = self.logs.append_record(&h, &v) {
            self.io_err.get_or_insert(e.into());
        }
        let best = m.holdout_mse.iter().cloned().fold(f64::INFINITY, f64::min);
        let elite_mse = elite_mse(
            m,
            &select_elites(&m.holdout_metric, self.cfg.ensemble.elites),
        );
        self.announce_phase(m);
        let mut tags: Vec<(String, Option<f64>)> = vec![
            ("losses/train_loss".into(), Some(m.loss)),
            ("losses/sum_risks".into(), Some(m.sum_risks)),
            ("losses/var_risks".into(), Some(m.var_risks)),
            ("charts/holdout_mse".into(), Some(elite_mse)),
            ("charts/best_holdout_mse".into(), Some(best)),
            ("charts/strength".into(), Some(m.strength)),
            ("charts/phase".into(), Some(m.phase as f64)),
        ];
        for (id, name) in self.names {
            tags.push((format!("losses/risk_{name}"), m.risks.get(id).copied()));
        }
        let refs: Vec<(&str, Option<f64>)> = tags.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        self.logs.scalars.write(m.epoch as u64, &refs);
        self.logs.progress.set_message(format!(
            "phase {} loss {:.3} sum risks {:.3} var risks {:.4} holdout MSE elites {elite_mse:.4} best {best:.4}",
            m.phase, m.loss, m.sum_risks, m.var_risks
        ));
        self.logs.progress.set_position(m.epoch as u64 + 1);
    }

    fn checkpoint(&mut self, t: &Trainer) -> Result<(), String> {
        let mut w = StoreWriter::new();
        w.json("run/config", self.cfg)
            .json("run/data", self.data)
            .json("run/data_fingerprints", self.fingerprints);
        t.save_state(&mut w);
        w.write(&self.run.dir.join(CHECKPOINT))
            .map_err(|e| e.to_string())?;
        self.run
            .checkpointed(t.epoch as u64)
            .map_err(|e| e.to_string())?;
        self.logs.progress.log(format!(
            "train-model checkpoint at epoch {} (phase {})",
            t.epoch, t.phase
        ));
        Ok(())
    }
}

impl FileSink<'_> {
    /// Says which phase begins, at the first epoch of each.
    fn announce_phase(&mut self, m: &EpochMetrics) {
        if self.last_phase == Some(m.phase) {
            return;
        }
        let rex = &self.cfg.rex;
        let what = if m.phase == 1 {
            "phase 1 (maximum likelihood, early stopping)".to_string()
        } else {
            format!(
                "phase 2 ({}, β = {}, {} × the phase-1 epochs)",
                rex.objective.name(),
                rex.beta,
                rex.rex_epochs_multiplier
            )
        };
        self.logs
            .progress
            .event(format!("train-model: {what} from epoch {}", m.epoch));
        self.last_phase = Some(m.phase);
    }
}
