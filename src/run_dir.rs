//! What every run directory holds besides its stage's own files: `run.json` (argv, version,
//! seed, threads, status), the resolved `config.toml`, and `metrics.csv`.
use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::fsutil::write_bytes;

pub const RUN_JSON: &str = "run.json";
pub const CONFIG_TOML: &str = "config.toml";
pub const METRICS_CSV: &str = "metrics.csv";
pub const CHECKPOINT: &str = "checkpoint.h5";

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// "train-demo", "train-model", "train-policy", …
    pub kind: String,
    pub argv: Vec<String>,
    pub version: String,
    pub seed: u64,
    pub threads: usize,
    /// "running", "completed", "diverged" or "failed".
    pub status: String,
    /// Step (or epoch) reached.
    pub step: u64,
    pub message: String,
    pub started_unix: u64,
    pub finished_unix: Option<u64>,
    pub wall_s: f64,
}

pub fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

impl RunInfo {
    pub fn new(kind: &str, seed: u64, threads: usize) -> RunInfo {
        RunInfo {
            kind: kind.into(),
            argv: std::env::args().collect(),
            version: env!("CARGO_PKG_VERSION").into(),
            seed,
            threads,
            status: "running".into(),
            started_unix: now_unix(),
            ..RunInfo::default()
        }
    }

    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        write_bytes(
            &dir.join(RUN_JSON),
            serde_json::to_string_pretty(self).expect("json").as_bytes(),
        )
    }

    /// Records a divergence — a result of the run, not an error — and prints the line a sweep
    /// looks for.
    pub fn record_diverged(&mut self, dir: &Path, step: u64, reason: &str) -> std::io::Result<()> {
        self.status = "diverged".into();
        self.step = step;
        self.message = reason.to_string();
        self.write(dir)?;
        println!(
            "{}: diverged at step {step}: {reason} (recorded in {})",
            self.kind,
            dir.join(RUN_JSON).display()
        );
        Ok(())
    }

    /// Records a failure; the caller returns the error.
    pub fn record_failed(&mut self, dir: &Path, message: &str) -> std::io::Result<()> {
        self.status = "failed".into();
        self.message = message.to_string();
        self.write(dir)
    }

    pub fn read(dir: &Path) -> Result<RunInfo, String> {
        let p = dir.join(RUN_JSON);
        let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))
    }
}

/// Appends serialisable rows to a CSV file, writing the header once.
pub struct CsvLog {
    path: PathBuf,
}

impl CsvLog {
    pub fn new(path: PathBuf) -> CsvLog {
        CsvLog { path }
    }

    pub fn append<T: Serialize>(&self, row: &T) -> Result<(), csv::Error> {
        let fresh = !self.path.exists()
            || std::fs::metadata(&self.path)
                .map(|m| m.len() == 0)
                .unwrap_or(true);
        let f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)?;
        let mut w = csv::WriterBuilder::new().has_headers(fresh).from_writer(f);
        w.serialize(row)?;
        w.flush()?;
        Ok(())
    }

    /// Keeps only rows whose first column (the step) is ≤ `step`: a resumed run drops what was
    /// logged after its checkpoint. Rewritten atomically.
    pub fn truncate_after(&self, step: u64) -> std::io::Result<()> {
        let Ok(text) = std::fs::read_to_string(&self.path) else {
            return Ok(());
        };
        let mut out = String::new();
        for (i, line) in text.lines().enumerate() {
            let keep = i == 0
                || line
                    .split(',')
                    .next()
                    .and_then(|s| s.parse::<u64>().ok())
                    .is_some_and(|s| s <= step);
            if keep {
                out.push_str(line);
                out.push('\n');
            }
        }
        write_bytes(&self.path, out.as_bytes())
    }
}

/// Writes text atomically.
pub fn write_text(path: &Path, text: &str) -> std::io::Result<()> {
    write_bytes(path, text.as_bytes())
}

/// Flushes stdout (status lines a sweep may parse).
pub fn flush() {
    let _ = std::io::stdout().flush();
}
