//! One writer per output: a command that writes an `--out` holds an exclusive flock(2) on
//! `.NAME.lock` beside it for its whole run, and a second writer of the same output is refused
//! with the holder's pid and host. The kernel drops the lock when the process ends, however it
//! ends, so a lock is never stale; the small file stays (removing it would race a new holder).
use std::io::{Read, Seek, Write};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub(crate) enum OutLockError {
    #[error(
        "{out} is being written by another mopo-rex ({holder}); wait for it to finish, or choose \
         another --out"
    )]
    Held { out: PathBuf, holder: String },
    #[error("locking {path}: {problem}")]
    Io { path: PathBuf, problem: String },
}

/// Held for as long as the output is being written; released when dropped (or at exit).
#[derive(Debug)]
pub(crate) struct OutLock {
    _file: std::fs::File,
}

/// The lock file of `out`: `.NAME.lock` in its folder.
pub(crate) fn lock_path(out: &Path) -> Option<PathBuf> {
    let name = out.file_name()?.to_string_lossy().into_owned();
    let dir = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Some(dir.join(format!(
        ".{}.lock",
        crate::io::atomic::sibling_stem(&name, 6)
    )))
}

/// Takes the lock of `out`. `Ok(None)` where there is nothing to lock beside (no file name, or
/// a folder that does not exist yet: the command reports that itself).
pub(crate) fn lock_output(out: &Path) -> Result<Option<OutLock>, OutLockError> {
    let Some(path) = lock_path(out) else {
        return Ok(None);
    };
    if !path.parent().is_some_and(|p| p.is_dir()) {
        return Ok(None);
    }
    let io = |e: std::io::Error| OutLockError::Io {
        path: path.clone(),
        problem: e.to_string(),
    };
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    // SAFETY: flock(2) on a descriptor this function owns.
    #[allow(unsafe_code)]
    let got = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0;
    if !got {
        let err = std::io::Error::last_os_error();
        let code = err.raw_os_error();
        // A file system without locks (Lustre `noflock`, NFS `nolock`): go on unlocked.
        if [libc::ENOSYS, libc::ENOLCK, libc::EOPNOTSUPP, libc::EINVAL]
            .iter()
            .any(|&c| code == Some(c))
        {
            eprintln!(
                "warning: {} cannot be locked ({err}); a second writer of {} would not be \
                 refused",
                path.display(),
                out.display()
            );
            return Ok(None);
        }
        if code != Some(libc::EWOULDBLOCK) {
            return Err(io(err));
        }
        let mut holder = String::new();
        let _ = f.read_to_string(&mut holder);
        let holder = holder.trim();
        return Err(OutLockError::Held {
            out: out.to_path_buf(),
            holder: if holder.is_empty() {
                "a process that is starting".into()
            } else {
                holder.to_string()
            },
        });
    }
    f.set_len(0).map_err(io)?;
    f.rewind().map_err(io)?;
    writeln!(
        f,
        "pid {} on {}, since unix time {}",
        std::process::id(),
        super::host::host_name(),
        super::host::now_unix()
    )
    .map_err(io)?;
    Ok(Some(OutLock { _file: f }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_writer_is_refused_until_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("x.h5");
        let first = lock_output(&out).unwrap().unwrap();
        // flock locks belong to the open file: a second open in this process conflicts too.
        let e = lock_output(&out).unwrap_err().to_string();
        assert!(
            e.contains("x.h5 is being written by") && e.contains("pid"),
            "{e}"
        );
        drop(first);
        assert!(lock_output(&out).unwrap().is_some());
        // A folder that does not exist has nothing to lock beside.
        assert!(
            lock_output(&dir.path().join("no/such/x.h5"))
                .unwrap()
                .is_none()
        );
    }
}
