//! Atomic writes: every file the tool produces is written to a temporary name in the same
//! directory and renamed into place, so an interrupted run never leaves a half-written file
//! where a complete one is expected, and never clobbers a good file with a broken one.
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A temporary path beside `path` (same directory, so the rename stays on one file system).
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp.{}.{n}", std::process::id()))
}

/// Whether process `pid` of this machine is alive.
pub fn pid_alive(pid: u32) -> bool {
    pid != 0 && Path::new(&format!("/proc/{pid}")).exists()
}

/// The process id in a temporary name written by [`temp_path_for`] (`.NAME.tmp.PID.N`).
fn temp_owner(file_name: &str) -> Option<(String, u32)> {
    let rest = file_name.strip_prefix('.')?;
    let (name, tail) = rest.rsplit_once(".tmp.")?;
    let (pid, n) = tail.split_once('.')?;
    n.parse::<u64>().ok()?;
    Some((name.to_string(), pid.parse().ok()?))
}

/// Removes the temporaries that killed processes left in `dir` (only for the file `only`, when
/// given). What a live process is writing is left alone.
pub fn remove_stale_temps(dir: &Path, only: Option<&str>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((target, pid)) = temp_owner(&name) else {
            continue;
        };
        if only.is_some_and(|o| o != target) || pid_alive(pid) {
            continue;
        }
        let p = e.path();
        let _ = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
    }
}

/// Runs `write` on a temporary path, then renames it to `path`. On error the temporary file is
/// removed and `path` is left as it was; temporaries of the same file left by killed processes
/// are removed first.
pub fn write_atomically<E, F>(path: &Path, write: F) -> Result<(), E>
where
    E: From<io::Error>,
    F: FnOnce(&Path) -> Result<(), E>,
{
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
        if let Some(name) = path.file_name() {
            remove_stale_temps(dir, Some(&name.to_string_lossy()));
        }
    }
    let tmp = temp_path_for(path);
    match write(&tmp) {
        Ok(()) => {
            std::fs::rename(&tmp, path).inspect_err(|_| {
                let _ = std::fs::remove_file(&tmp);
            })?;
            Ok(())
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Writes bytes atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomically(path, |tmp| std::fs::write(tmp, bytes))
}

/// Writes text atomically.
pub fn write_text(path: &Path, text: &str) -> io::Result<()> {
    write_bytes(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_keeps_the_old_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.txt");
        write_bytes(&p, b"good").unwrap();
        let r: Result<(), io::Error> = write_atomically(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(io::Error::other("boom"))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"good");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_killed_writers_temporary_is_removed_by_the_next_write() {
        let dir = tempfile::tempdir().unwrap();
        // pid 0 is never a live writer; a live pid (ours) is left alone.
        let dead = dir.path().join(".x.h5.tmp.0.3");
        let live = dir
            .path()
            .join(format!(".x.h5.tmp.{}.9", std::process::id()));
        let other = dir.path().join(".y.h5.tmp.0.1");
        for p in [&dead, &live, &other] {
            std::fs::write(p, b"half").unwrap();
        }
        write_bytes(&dir.path().join("x.h5"), b"whole").unwrap();
        assert!(!dead.exists() && live.exists() && other.exists());
        remove_stale_temps(dir.path(), None);
        assert!(!other.exists() && live.exists());
    }
}
