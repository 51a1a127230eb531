//! One runner per runs directory: `RUNS/.pipeline.lock` holds the runner's pid and host. A
//! second runner on the same directory is refused while the first lives; a lock whose process
//! is gone is stale, reported and taken over.
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::run::{host_name, now_unix, process_alive};

pub(crate) const LOCK_FILE: &str = ".pipeline.lock";

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct LockInfo {
    pub pid: u32,
    pub host: String,
    pub started_unix: u64,
}

#[derive(Debug, thiserror::Error)]
pub(crate) enum LockError {
    #[error(
        "{path}: another pipeline runner (pid {pid} on {host}) is using this runs directory; \
         wait for it or stop it"
    )]
    Held {
        path: PathBuf,
        pid: u32,
        host: String,
    },
    #[error("{path}: {problem}")]
    Io { path: PathBuf, problem: String },
}

/// Held while a runner works; removed when dropped.
#[derive(Debug)]
pub(crate) struct RunnerLock {
    path: PathBuf,
}

impl RunnerLock {
    pub fn acquire(runs_dir: &Path) -> Result<RunnerLock, LockError> {
        let path = runs_dir.join(LOCK_FILE);
        let io = |e: std::io::Error| LockError::Io {
            path: path.clone(),
            problem: e.to_string(),
        };
        std::fs::create_dir_all(runs_dir).map_err(io)?;
        let me = LockInfo {
            pid: std::process::id(),
            host: host_name(),
            started_unix: now_unix(),
        };
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    let text = serde_json::to_string(&me).map_err(std::io::Error::other);
                    f.write_all(text.map_err(io)?.as_bytes()).map_err(io)?;
                    return Ok(RunnerLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let held: Option<LockInfo> = std::fs::read_to_string(&path)
                        .ok()
                        .and_then(|t| serde_json::from_str(&t).ok());
                    match held {
                        Some(h) if process_alive(h.pid, &h.host) => {
                            return Err(LockError::Held {
                                path,
                                pid: h.pid,
                                host: h.host,
                            });
                        }
                        stale => {
                            eprintln!(
                                "note: {}: removing a stale lock ({})",
                                path.display(),
                                stale.map_or("unreadable".to_string(), |h| format!(
                                    "pid {} on {} is gone",
                                    h.pid, h.host
                                ))
                            );
                            std::fs::remove_file(&path).map_err(io)?;
                        }
                    }
                }
                Err(e) => return Err(io(e)),
            }
        }
        Err(LockError::Io {
            path,
            problem: "could not take the lock".into(),
        })
    }
}

impl Drop for RunnerLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_lock_refuses_and_a_stale_one_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunnerLock::acquire(dir.path()).unwrap();
        // This process is alive: a second runner is refused.
        let e = RunnerLock::acquire(dir.path()).unwrap_err();
        assert!(e.to_string().contains("another pipeline runner"), "{e}");
        drop(first);
        assert!(!dir.path().join(LOCK_FILE).exists());
        // A lock left by a dead process (pid 0 never lives) is stale.
        let stale = LockInfo {
            pid: 0,
            host: host_name(),
            started_unix: 0,
        };
        std::fs::write(
            dir.path().join(LOCK_FILE),
            serde_json::to_string(&stale).unwrap(),
        )
        .unwrap();
        let _l = RunnerLock::acquire(dir.path()).unwrap();
    }
}
