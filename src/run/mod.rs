//! Run directories: the one place that knows their layout. Every run directory holds
//! `run.json` (argv, version, seed, threads, status), the resolved `config.toml` and
//! `metrics.csv`, plus its stage's own files, named here. `report`, `eval` and the pipeline read
//! them through the typed readers below, never by JSON key.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::io::atomic::write_text;
pub use crate::io::host::{host_name, now_unix};

pub mod driver;
pub mod records;
pub mod signals;

pub(crate) const RUN_JSON: &str = "run.json";
pub(crate) const CONFIG_TOML: &str = "config.toml";
pub(crate) const METRICS_CSV: &str = "metrics.csv";
pub(crate) const CHECKPOINT: &str = "checkpoint.h5";
/// A train-model run's ensemble.
pub(crate) const MODEL_FILE: &str = "model.h5";
/// A train-model run's training summary ([`ModelRunSummary`]).
pub(crate) const SUMMARY_JSON: &str = "summary.json";
/// A train-policy run's inputs ([`PolicyInputs`]), needed again on resume.
pub(crate) const INPUTS_JSON: &str = "inputs.json";
/// A train-policy run's penalty-vs-true-error samples.
pub(crate) const ERRORS_CSV: &str = "penalty_error.csv";
/// A policy snapshot's actor (train-demo and train-policy).
pub const POLICY_FILE: &str = "policy.h5";
/// A train-policy run's model as prepared on its D_env (the model the policy was trained on).
pub(crate) const PREPARED_MODEL_FILE: &str = "model.prepared.h5";
/// What a train-policy run did to its model before the first rollout.
pub(crate) const MODEL_PREP_JSON: &str = "model_prep.json";

/// Where a run stands. Serialised lowercase in run.json.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunStatus {
    #[default]
    Running,
    Completed,
    /// Training became non-finite: a result of the run, not an error of the tool.
    Diverged,
    Failed,
    /// Stopped by a signal after writing a checkpoint: `--resume` continues it.
    Interrupted,
}

impl RunStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Running => "running",
            RunStatus::Completed => "completed",
            RunStatus::Diverged => "diverged",
            RunStatus::Failed => "failed",
            RunStatus::Interrupted => "interrupted",
        }
    }

    /// Finished: nothing more will be written (a diverged run is finished too).
    pub fn is_final(self) -> bool {
        matches!(self, RunStatus::Completed | RunStatus::Diverged)
    }
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for RunStatus {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// |mean Q| beyond `max_abs_q`: when it first happened and how far it went.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct QBlowup {
    pub first_step: u64,
    pub extreme_q: f32,
}

impl QBlowup {
    /// Records an update's mean Q at `step` when it exceeds `max_abs_q`. A non-finite mean
    /// is divergence, recorded as such by the caller, not a value here (JSON has no NaN or
    /// infinity: run.json would no longer read back).
    pub fn record(slot: &mut Option<QBlowup>, step: u64, q_mean: f32, max_abs_q: f32) {
        if !q_mean.is_finite() || q_mean.abs() <= max_abs_q {
            return;
        }
        match slot {
            None => {
                *slot = Some(QBlowup {
                    first_step: step,
                    extreme_q: q_mean,
                })
            }
            Some(b) if q_mean.abs() > b.extreme_q.abs() => b.extreme_q = q_mean,
            Some(_) => {}
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// "train-demo", "train-model", "train-policy", …
    pub kind: String,
    pub argv: Vec<String>,
    pub version: String,
    pub seed: u64,
    pub threads: usize,
    pub status: RunStatus,
    /// Step (or epoch) reached.
    pub step: u64,
    pub message: String,
    pub started_unix: u64,
    pub finished_unix: Option<u64>,
    pub wall_s: f64,
    /// A policy run whose Q values ran away (recorded; the run went on).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_blowup: Option<QBlowup>,
    /// The process that writes this run, and where: a `running` run whose process is gone was
    /// interrupted.
    #[serde(default)]
    pub pid: u32,
    #[serde(default)]
    pub host: String,
    /// Last time the run wrote run.json (every checkpoint).
    #[serde(default)]
    pub heartbeat_unix: u64,
    /// Peak resident memory of the process (MiB), recorded when the run ends.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_rss_mib: Option<f64>,
    /// A policy run's model preparation (as in its model_prep.json).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_prep: Option<serde_json::Value>,
    /// The writing process's start time (clock ticks after boot): with `pid` it names one
    /// process, where a pid alone may have been reused since.
    #[serde(default)]
    pub pid_start: u64,
    /// Each `--resume` of this run, oldest first. `argv` and `started_unix` above stay those of
    /// the command that started the run, and `wall_s` is the wall time of every attempt
    /// together.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumes: Vec<Resumed>,
    /// The folder this was read from (for its heartbeat file); not saved.
    #[serde(skip)]
    pub dir: Option<PathBuf>,
    /// Wall time of the attempts before this one; not saved (it is `wall_s` when read).
    #[serde(skip)]
    wall_before: f64,
}

/// One `--resume` of a training run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Resumed {
    pub argv: Vec<String>,
    pub started_unix: u64,
    /// The step (or epoch) the resume continued from.
    pub from_step: u64,
    /// Wall time of this attempt.
    pub wall_s: f64,
}

/// A training run's heartbeat: rewritten every [`HEARTBEAT_EVERY_S`] seconds while its process
/// lives, so that a host that cannot see the process (a cluster node) can tell it is gone.
pub(crate) const HEARTBEAT_FILE: &str = "heartbeat";
pub(crate) const HEARTBEAT_EVERY_S: u64 = 30;
/// A `running` run on another host whose heartbeat is older than this is taken as interrupted.
pub(crate) const HEARTBEAT_STALE_S: u64 = 120;

/// Starts the thread that keeps `dir`'s heartbeat fresh for as long as this process lives.
pub(crate) fn start_heartbeat(dir: &Path) {
    let file = dir.join(HEARTBEAT_FILE);
    let beat = move || write_text(&file, &format!("{}\n", now_unix()));
    let _ = beat();
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(std::time::Duration::from_secs(HEARTBEAT_EVERY_S));
            let _ = beat();
        }
    });
}

/// The last heartbeat of the run in `dir` (unix seconds), from its heartbeat file.
fn heartbeat_of(dir: &Path) -> Option<u64> {
    std::fs::read_to_string(dir.join(HEARTBEAT_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()
}

/// Process `pid`'s start time in clock ticks after boot (`/proc/PID/stat`, field 22).
pub(crate) fn process_start(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Field 2, the command name, may hold spaces and parentheses: count after the last ')'.
    let rest = stat.get(stat.rfind(')')? + 1..)?;
    rest.split_whitespace().nth(19)?.parse().ok()
}

/// Whether process `pid` on `host` is alive, as far as this machine can tell: on another host
/// it is assumed alive (a cluster job may be running there).
pub(crate) fn process_alive(pid: u32, host: &str) -> bool {
    if pid == 0 {
        return false;
    }
    if !host.is_empty() && host != host_name() {
        return true;
    }
    crate::io::atomic::pid_alive(pid)
}

/// Where a run stands as seen from outside: its recorded status, or `Interrupted` when it
/// says running but its process is gone.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Observed {
    Recorded(RunStatus),
    Interrupted,
}

impl std::fmt::Display for Observed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Observed::Recorded(s) => s.fmt(f),
            Observed::Interrupted => f.write_str("interrupted"),
        }
    }
}

/// How a training run ended, as every `train-*` command reports it.
#[derive(Clone, Debug, PartialEq)]
pub enum Ending {
    Completed,
    Diverged {
        step: u64,
        reason: String,
    },
    /// A signal asked the run to stop; the checkpoint at `step` has been written.
    Interrupted {
        step: u64,
        signal: i32,
    },
}

impl RunInfo {
    pub fn new(kind: &str, seed: u64, threads: usize) -> RunInfo {
        RunInfo {
            kind: kind.into(),
            argv: std::env::args_os()
                .map(|a| a.to_string_lossy().into_owned())
                .collect(),
            version: env!("CARGO_PKG_VERSION").into(),
            seed,
            threads,
            status: RunStatus::Running,
            started_unix: now_unix(),
            heartbeat_unix: now_unix(),
            pid: std::process::id(),
            pid_start: process_start(std::process::id()).unwrap_or(0),
            host: host_name(),
            ..RunInfo::default()
        }
    }

    /// The record of a resumed run in `dir`: [`RunInfo::new`] for this process, keeping the
    /// first command's argv and start, the earlier resumes and their wall time, with this
    /// attempt added to `resumes`. A folder whose run.json cannot be read starts afresh.
    pub fn resumed(dir: &Path, kind: &str, seed: u64, threads: usize) -> RunInfo {
        let mut info = RunInfo::new(kind, seed, threads);
        let Ok(old) = RunInfo::read(dir) else {
            return info;
        };
        if old.kind != kind {
            return info;
        }
        info.resumes = old.resumes;
        info.resumes.push(Resumed {
            argv: std::mem::take(&mut info.argv),
            started_unix: info.started_unix,
            from_step: old.step,
            wall_s: 0.0,
        });
        info.argv = old.argv;
        info.started_unix = old.started_unix;
        info.wall_before = old.wall_s;
        info.wall_s = old.wall_s;
        info
    }

    /// Sets the wall times from this attempt's `elapsed` seconds.
    fn set_wall(&mut self, elapsed: f64) {
        self.wall_s = self.wall_before + elapsed;
        if let Some(r) = self.resumes.last_mut() {
            r.wall_s = elapsed;
        }
    }

    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        write_text(&dir.join(RUN_JSON), &text)
    }

    /// Records progress at a checkpoint: the step reached, wall time so far, a heartbeat.
    pub fn checkpointed(
        &mut self,
        dir: &Path,
        step: u64,
        started: std::time::Instant,
    ) -> std::io::Result<()> {
        self.step = step;
        self.set_wall(started.elapsed().as_secs_f64());
        self.heartbeat_unix = now_unix();
        self.write(dir)
    }

    /// The status as seen from outside (a dead `running` run is interrupted).
    pub fn observed(&self) -> Observed {
        if self.status == RunStatus::Interrupted
            || self.status == RunStatus::Running && !self.writer_alive()
        {
            Observed::Interrupted
        } else {
            Observed::Recorded(self.status)
        }
    }

    /// Records how a training run ended (wall time since `started`, step reached) and prints
    /// the line a sweep looks for on divergence. Every `train-*` command ends through here.
    pub fn finish(
        &mut self,
        dir: &Path,
        ending: &Ending,
        step: u64,
        started: std::time::Instant,
    ) -> std::io::Result<()> {
        self.finished_unix = Some(now_unix());
        self.set_wall(started.elapsed().as_secs_f64());
        self.step = step;
        self.peak_rss_mib = crate::io::memory::peak_rss_bytes().map(crate::io::memory::mib);
        match ending {
            Ending::Completed => self.status = RunStatus::Completed,
            Ending::Diverged { step, reason } => {
                self.status = RunStatus::Diverged;
                self.step = *step;
                self.message = reason.clone();
            }
            Ending::Interrupted { step, signal } => {
                signals::mark_stopped();
                self.status = RunStatus::Interrupted;
                self.step = *step;
                self.finished_unix = None;
                self.message = format!("interrupted by {} at step {step}", signals::name(*signal));
            }
        }
        self.write(dir)?;
        if let Ending::Interrupted { step, signal } = ending {
            crate::io::progress::say(format_args!(
                "{}: {} at step {step}: checkpoint written; continue with `mopo-rex {} --resume {}`",
                self.kind,
                signals::name(*signal),
                self.kind,
                dir.display()
            ));
        }
        if let Ending::Diverged { step, reason } = ending {
            crate::io::progress::say(format_args!(
                "{}: diverged at step {step}: {reason} (recorded in {})",
                self.kind,
                dir.join(RUN_JSON).display()
            ));
        }
        Ok(())
    }

    /// Starts an output directory of an `eval` command: created, with a running run.json. Its
    /// files are derived and cheap to remake, so an earlier output of the same kind is replaced;
    /// another run's folder is refused.
    pub fn begin_output(out: &Path, kind: &str) -> std::io::Result<RunInfo> {
        if let Ok(info) = RunInfo::read(out) {
            if info.kind != kind {
                return Err(std::io::Error::other(ClaimError::Foreign {
                    dir: out.to_path_buf(),
                    found: info.kind,
                    wanted: kind.to_string(),
                }));
            }
            if info.observed() == Observed::Recorded(RunStatus::Running) {
                return Err(std::io::Error::other(ClaimError::Live {
                    heartbeat_age: info.heartbeat_age(),
                    dir: out.to_path_buf(),
                    pid: info.pid,
                    host: info.host,
                }));
            }
        }
        std::fs::create_dir_all(out)?;
        let info = RunInfo::new(kind, 0, 1);
        info.write(out)?;
        Ok(info)
    }

    /// Marks an `eval` output directory completed.
    pub fn complete_output(mut self, out: &Path) -> std::io::Result<()> {
        self.status = RunStatus::Completed;
        let now = now_unix();
        self.finished_unix = Some(now);
        // Whole seconds: what the start time was recorded in.
        self.wall_s = now.saturating_sub(self.started_unix) as f64;
        self.write(out)
    }

    /// Records a failure; the caller returns the error.
    pub fn record_failed(&mut self, dir: &Path, message: &str) -> std::io::Result<()> {
        self.status = RunStatus::Failed;
        self.finished_unix = Some(now_unix());
        self.message = message.to_string();
        self.write(dir)
    }

    pub fn read(dir: &Path) -> Result<RunInfo, String> {
        let mut info: RunInfo = read_json(&dir.join(RUN_JSON))?;
        info.dir = Some(dir.to_path_buf());
        Ok(info)
    }

    /// Whether the process that writes this run still does. On this host: its pid is alive and
    /// is the same process (its start time matches). On another host, where the process cannot
    /// be seen: its heartbeat (the heartbeat file, or run.json's) is under
    /// [`HEARTBEAT_STALE_S`] old.
    pub fn writer_alive(&self) -> bool {
        if self.pid == 0 {
            return false;
        }
        if self.host.is_empty() || self.host == host_name() {
            return crate::io::atomic::pid_alive(self.pid)
                && (self.pid_start == 0 || process_start(self.pid) == Some(self.pid_start));
        }
        self.heartbeat_age()
            .is_some_and(|age| age < HEARTBEAT_STALE_S)
    }

    /// Seconds since the run's last heartbeat (its heartbeat file, or run.json's), where it
    /// has one.
    pub fn heartbeat_age(&self) -> Option<u64> {
        let beat = self
            .dir
            .as_deref()
            .and_then(heartbeat_of)
            .unwrap_or(0)
            .max(self.heartbeat_unix);
        (beat > 0).then(|| now_unix().saturating_sub(beat))
    }
}

/// Where a member's final weights come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WeightSource {
    pub phase: u8,
    /// The epoch (counted from 0 over both phases) whose weights the member keeps.
    pub epoch: usize,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub phase1_epochs: usize,
    pub phase2_epochs: usize,
    /// Pooled holdout MSE of every member's final weights.
    pub holdout_mse: Vec<f64>,
    /// The final selection metric of every member (what the elites were chosen on).
    #[serde(default)]
    pub holdout_metric: Vec<f64>,
    pub elites: Vec<usize>,
    /// Mean pooled holdout MSE of the elites.
    pub elite_holdout_mse: f64,
    /// Per member: the phase and epoch of its final weights.
    #[serde(default)]
    pub weight_source: Vec<WeightSource>,
    pub train_rows: usize,
    pub holdout_rows: usize,
}

/// The study's skipped parts, written by `pipeline` beside the runs for `report`.
pub const SKIPPED_CSV: &str = "skipped.csv";

/// Why the D4RL stages of a study without `[d4rl] dir` do not run.
pub const NEEDS_D4RL: &str = "needs D4RL files";

/// A part of the study that does not run, and why: one line per stage spec (or per start set
/// or evaluation set left out of a spec that runs).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Skip {
    pub stage: String,
    pub what: String,
    pub feeds: String,
    pub why: String,
}

/// What a train-model run writes beside its model: the trainer's summary, the domain names
/// of its training data and the data files.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(crate) struct ModelRunSummary {
    pub summary: TrainSummary,
    pub domains: BTreeMap<i32, String>,
    pub data: Vec<String>,
}

impl ModelRunSummary {
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        write_text(&dir.join(SUMMARY_JSON), &text)
    }
    pub fn read(dir: &Path) -> Result<ModelRunSummary, String> {
        read_json(&dir.join(SUMMARY_JSON))
    }
}

/// The files a train-policy run was given, as absolute paths (runs of older versions may hold
/// them as typed), and the fingerprint of each when the run started ([`file_fingerprint`]; empty
/// in runs of older versions).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyInputs {
    pub model: PathBuf,
    /// D_env: the real transitions of every SAC batch.
    pub data: PathBuf,
    /// Rollout start states.
    pub start_data: PathBuf,
    /// `model` (its model.h5), `data`, `start_data` → fingerprint.
    #[serde(default)]
    pub fingerprints: BTreeMap<String, String>,
}

/// The size and a 64-bit hash of a file's bytes, `"<bytes> bytes, <hash>"`: what a resumed run
/// or an evaluation compares to tell whether an input was replaced since a run started.
pub(crate) fn file_fingerprint(path: &Path) -> std::io::Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut buf = vec![0u8; 1 << 20];
    let (mut h, mut len) = (0x243f_6a88_85a3_08d3u64, 0u64);
    loop {
        // Whole buffers whatever the reads return, so that the words are the same.
        let mut n = 0;
        while n < buf.len() {
            match f.read(&mut buf[n..])? {
                0 => break,
                k => n += k,
            }
        }
        let mut words = buf[..n].chunks_exact(8);
        for w in &mut words {
            h = (h ^ u64::from_le_bytes(w.try_into().expect("8 bytes")))
                .wrapping_mul(0x9e37_79b9_7f4a_7c15);
            h ^= h >> 29;
        }
        for &b in words.remainder() {
            h = (h ^ b as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        }
        len += n as u64;
        if n < buf.len() {
            break;
        }
    }
    Ok(format!("{len} bytes, {h:016x}"))
}

/// An input path as a run records it: absolute, so that a resume or an evaluation from another
/// directory finds it (the path itself when the working directory cannot be read).
pub fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

/// The model file a model path names (a train-model run directory or its model.h5).
pub(crate) fn model_file(p: &Path) -> PathBuf {
    if p.is_dir() {
        p.join(MODEL_FILE)
    } else {
        p.to_path_buf()
    }
}

/// Checks that each input of a run is the file it was when the run started: `recorded` holds
/// `(what, path, fingerprint)`; a missing or different file is an error that names the run,
/// the input and what differs (the caller says what follows).
pub(crate) fn check_unchanged(
    run: &Path,
    recorded: &[(String, PathBuf, String)],
) -> Result<(), String> {
    // A file named twice (the data as the start set too) is read once.
    let mut seen: Vec<(&Path, String)> = Vec::new();
    for (what, path, was) in recorded {
        let now = match seen.iter().find(|(p, _)| p == path) {
            Some((_, f)) => f.clone(),
            None => file_fingerprint(path).map_err(|e| {
                format!(
                    "{}: its {what} {} cannot be read ({e}); the run needs the file it started with",
                    run.display(),
                    path.display()
                )
            })?,
        };
        seen.push((path, now.clone()));
        if &now != was {
            return Err(format!(
                "{}: its {what} {} changed since the run started ({was} then, {now} now)",
                run.display(),
                path.display()
            ));
        }
    }
    Ok(())
}

/// [`check_unchanged`] for a resume, whose error says what to do.
pub(crate) fn check_resumable(
    run: &Path,
    recorded: &[(String, PathBuf, String)],
) -> Result<(), String> {
    check_unchanged(run, recorded).map_err(|e| {
        format!(
            "resuming {e}: a resumed run continues on the files it started with (restore the \
             file, or start a new run)"
        )
    })
}

impl PolicyInputs {
    /// The inputs with absolute paths and the fingerprints of the files as they are now.
    pub fn recorded(model: &Path, data: &Path, start_data: &Path) -> std::io::Result<Self> {
        let (model, data, start_data) = (absolute(model), absolute(data), absolute(start_data));
        let mut fingerprints = BTreeMap::new();
        fingerprints.insert("model".into(), file_fingerprint(&model_file(&model))?);
        let data_print = file_fingerprint(&data)?;
        // The start set is the data itself unless --start-data named another file.
        let start_print = if start_data == data {
            data_print.clone()
        } else {
            file_fingerprint(&start_data)?
        };
        fingerprints.insert("data".into(), data_print);
        fingerprints.insert("start_data".into(), start_print);
        Ok(PolicyInputs {
            model,
            data,
            start_data,
            fingerprints,
        })
    }

    /// `(what, file, fingerprint)` of each input with a recorded fingerprint.
    pub fn fingerprinted(&self) -> Vec<(String, PathBuf, String)> {
        let file = |k: &str| match k {
            "model" => Some(model_file(&self.model)),
            "data" => Some(self.data.clone()),
            "start_data" => Some(self.start_data.clone()),
            _ => None,
        };
        self.fingerprints
            .iter()
            .filter_map(|(k, v)| Some((k.replace('_', " "), file(k)?, v.clone())))
            .collect()
    }

    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        write_text(&dir.join(INPUTS_JSON), &text)
    }
    pub fn read(dir: &Path) -> Result<PolicyInputs, String> {
        read_json(&dir.join(INPUTS_JSON))
    }
}

fn read_json<T: serde::de::DeserializeOwned>(p: &Path) -> Result<T, String> {
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))
}

/// Why a directory cannot take a new run.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ClaimError {
    #[error(
        "{dir} holds a finished {kind} run (status {status}); choose another --out, or pass \
         --overwrite to move it aside{more}"
    )]
    Finished {
        dir: PathBuf,
        kind: String,
        status: RunStatus,
        /// How to extend it, where it can be.
        more: String,
    },
    #[error("{dir} holds a {found} run, not a {wanted} run; choose another --out")]
    Foreign {
        dir: PathBuf,
        found: String,
        wanted: String,
    },
    #[error(
        "{dir} is in use by a live run (pid {pid} on {host}{beat}); a run on another host counts \
         as live until its heartbeat is {stale} s old, then it can be resumed",
        beat = match heartbeat_age { Some(a) => format!(", heartbeat {a} s ago"), None => String::new() },
        stale = HEARTBEAT_STALE_S
    )]
    Live {
        dir: PathBuf,
        pid: u32,
        host: String,
        heartbeat_age: Option<u64>,
    },
    #[error(
        "{dir} holds an interrupted {kind} run at step {step}; continue it with --resume {dir}, \
         or pass --overwrite to move it aside"
    )]
    Interrupted {
        dir: PathBuf,
        kind: String,
        step: u64,
    },
    #[error(
        "{dir} exists and is not a run directory ({entries} entries, no run.json); choose a new \
         or empty directory, or pass --overwrite to move it aside"
    )]
    NotARun { dir: PathBuf, entries: usize },
    #[error("{dir}: {problem}")]
    Io { dir: PathBuf, problem: String },
}

/// Where `--overwrite` moves `path` aside: `PATH.replaced-<unix time>`, with `-2`, `-3`, … added
/// when an earlier move in the same second took that name, so nothing moved aside is replaced.
/// A name near the file system's limit keeps a prefix and a hash of itself
/// ([`crate::io::atomic::sibling_stem`]).
pub(crate) fn aside_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // `.replaced-`, ten digits of unix time and room for a `-N` counter.
    let stem = crate::io::atomic::sibling_stem(&name, 10 + 10 + 6);
    let base = format!("{stem}.replaced-{}", now_unix());
    let mut aside = path.with_file_name(&base);
    let mut n = 2;
    while aside.symlink_metadata().is_ok() {
        aside = path.with_file_name(format!("{base}-{n}"));
        n += 1;
    }
    aside
}

/// Checks, before anything else is read, that `dir` holds a run of `kind` that `--resume` can
/// continue: a folder with no run, a run of another kind and a diverged run (a resume would
/// diverge the same way) are refused with what to do instead; so is a finished run unless
/// `extends` (train-demo and train-policy can be resumed with more steps; a model cannot).
pub(crate) fn check_resume(dir: &Path, kind: &str, extends: bool) -> Result<(), String> {
    let d = dir.display();
    let info = match RunInfo::read(dir) {
        Ok(i) => i,
        Err(_) if !dir.exists() => return Err(format!("{d}: no such folder to resume")),
        Err(e) => return Err(format!("{d} holds no run to resume ({e})")),
    };
    if info.kind != kind {
        let how = if info.kind.starts_with("train-") {
            format!(": resume it with `mopo-rex {} --resume {d}`", info.kind)
        } else {
            String::new()
        };
        return Err(format!(
            "{d} holds a {} run, not a {kind} run{how}",
            info.kind
        ));
    }
    match info.status {
        RunStatus::Diverged => Err(format!(
            "{d}: this {kind} run diverged at step {} (run.json); a resume would diverge the \
             same way. Start a new run instead (the same --out with --overwrite keeps this one \
             aside)",
            info.step
        )),
        RunStatus::Completed if !extends => Err(format!(
            "{d}: this {kind} run is already completed, so there is nothing to resume. Start a \
             new run instead (the same --out with --overwrite keeps this one aside)"
        )),
        _ => Ok(()),
    }
}

/// Refuses to continue a run in `dir` while its process is alive (a resume would race it).
pub(crate) fn refuse_if_live(dir: &Path) -> Result<(), ClaimError> {
    match RunInfo::read(dir) {
        Ok(info) if info.observed() == Observed::Recorded(RunStatus::Running) => {
            Err(ClaimError::Live {
                heartbeat_age: info.heartbeat_age(),
                dir: dir.to_path_buf(),
                pid: info.pid,
                host: info.host,
            })
        }
        _ => Ok(()),
    }
}

/// Checks that `dir` may take a new run of `kind`, before anything is written. A new or empty
/// directory, or one whose earlier run of the same kind failed, may. A finished run, a foreign
/// run or folder, or an interrupted run is refused — unless `overwrite`, which moves it aside to
/// `DIR.replaced-<unix time>` (never deletes it) and says so. A live run is always refused.
pub(crate) fn claim_run_dir(dir: &Path, kind: &str, overwrite: bool) -> Result<(), ClaimError> {
    let io = |e: std::io::Error| ClaimError::Io {
        dir: dir.to_path_buf(),
        problem: e.to_string(),
    };
    if !dir.exists() {
        return Ok(());
    }
    let refusal = match RunInfo::read(dir) {
        Ok(info) => match info.observed() {
            _ if info.kind != kind => Some(ClaimError::Foreign {
                dir: dir.to_path_buf(),
                found: info.kind.clone(),
                wanted: kind.to_string(),
            }),
            Observed::Recorded(RunStatus::Running) => {
                return Err(ClaimError::Live {
                    heartbeat_age: info.heartbeat_age(),
                    dir: dir.to_path_buf(),
                    pid: info.pid,
                    host: info.host,
                });
            }
            Observed::Recorded(RunStatus::Failed) => None,
            Observed::Interrupted if dir.join(CHECKPOINT).exists() => {
                Some(ClaimError::Interrupted {
                    dir: dir.to_path_buf(),
                    kind: info.kind.clone(),
                    step: info.step,
                })
            }
            Observed::Interrupted => None,
            Observed::Recorded(status) => Some(ClaimError::Finished {
                dir: dir.to_path_buf(),
                kind: info.kind.clone(),
                status,
                more: match (dir.join(CHECKPOINT).exists(), info.kind.as_str()) {
                    (true, "train-demo") => format!(
                        "; to train it further: --resume {} --env-steps N",
                        dir.display()
                    ),
                    (true, "train-policy") => format!(
                        "; to train it further: --resume {} --updates N",
                        dir.display()
                    ),
                    _ => String::new(),
                },
            }),
        },
        Err(_) => {
            let entries = std::fs::read_dir(dir)
                .map_err(io)?
                .filter_map(|e| e.ok())
                // Our own leftovers of an interrupted atomic write do not make it foreign.
                .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
                .count();
            (entries > 0).then(|| ClaimError::NotARun {
                dir: dir.to_path_buf(),
                entries,
            })
        }
    };
    match refusal {
        None => {
            crate::io::atomic::remove_stale_temps(dir, None);
            Ok(())
        }
        Some(e) if !overwrite => Err(e),
        Some(_) => {
            let aside = aside_path(dir);
            std::fs::rename(dir, &aside).map_err(io)?;
            eprintln!(
                "note: moved the previous contents of {} to {}",
                dir.display(),
                aside.display()
            );
            Ok(())
        }
    }
}

/// A run's display name: its directory name (for a file, its parent's).
pub(crate) fn run_name(p: &Path) -> String {
    let dir = if p.is_dir() {
        p
    } else {
        p.parent().unwrap_or(p)
    };
    let name = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string());
    // A snapshot (`RUN/snapshots/STEP`) is named after its run too: the step alone would give
    // two demonstrators' snapshots of one step the same name.
    match dir.parent() {
        Some(snaps) if snaps.file_name().is_some_and(|n| n == "snapshots") => {
            match snaps.parent().and_then(|r| r.file_name()) {
                Some(run) => format!("{}@{name}", run.to_string_lossy()),
                None => name,
            }
        }
        _ => name,
    }
}

#[cfg(test)]
mod tests;
