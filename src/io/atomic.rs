//! Atomic writes: every file the tool produces is written to a temporary name in the same
//! directory and renamed into place, so an interrupted run never leaves a half-written file
//! where a complete one is expected, and never clobbers a good file with a broken one.
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// `name` as the first part of a sibling file's name that adds `room` bytes to it: all of it
/// when the whole fits the file system's 255-byte limit, else a prefix and a 64-bit hash of the
/// whole name (FNV-1a, so every build and every process derives the same one), which keeps
/// siblings of two long names apart.
pub(crate) fn sibling_stem(name: &str, room: usize) -> std::borrow::Cow<'_, str> {
    const MAX: usize = 255;
    if name.len() + room <= MAX {
        return name.into();
    }
    let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let mut end = MAX.saturating_sub(room + 17);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}~{hash:016x}", &name[..end]).into()
}

/// The most a temporary name adds: `.`, `.tmp.`, a pid and a counter.
const TEMP_ROOM: usize = 1 + 5 + 10 + 1 + 20;

fn temp_stem(name: &str) -> std::borrow::Cow<'_, str> {
    sibling_stem(name, TEMP_ROOM)
}

/// A temporary path beside `path` (same directory, so the rename stays on one file system).
pub(crate) fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(
        ".{}.tmp.{}.{n}",
        temp_stem(&name),
        std::process::id()
    ))
}

/// Whether process `pid` of this machine is alive.
pub(crate) fn pid_alive(pid: u32) -> bool {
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
pub(crate) fn remove_stale_temps(dir: &Path, only: Option<&str>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some((target, pid)) = temp_owner(&name) else {
            continue;
        };
        if only.is_some_and(|o| *temp_stem(o) != *target) || pid_alive(pid) {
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
pub(crate) fn write_atomically<E, F>(path: &Path, write: F) -> Result<(), E>
where
    E: From<io::Error>,
    F: FnOnce(&Path) -> Result<(), E>,
{
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| naming(e, dir))?;
        if let Some(name) = path.file_name() {
            remove_stale_temps(dir, Some(&name.to_string_lossy()));
        }
    }
    let tmp = temp_path_for(path);
    match write(&tmp) {
        Ok(()) => {
            std::fs::rename(&tmp, path)
                .inspect_err(|_| {
                    let _ = std::fs::remove_file(&tmp);
                })
                .map_err(|e| naming(e, path))?;
            Ok(())
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// `e` with the path it happened on in its message (a full disk, say, then names the file);
/// the kind is kept.
pub fn naming(e: io::Error, path: &Path) -> io::Error {
    io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

/// Writes bytes atomically; an error names `path`.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomically(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| naming(e, path))
    })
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
    fn a_name_at_the_file_systems_limit_still_writes() {
        let dir = tempfile::tempdir().unwrap();
        // 255 bytes is the most a Linux file name may have; é is two bytes, cut mid-way.
        let name = format!("{}é{}.h5", "a".repeat(200), "b".repeat(50));
        assert_eq!(name.len(), 255);
        let p = dir.path().join(&name);
        write_bytes(&p, b"one").unwrap();
        write_bytes(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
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
