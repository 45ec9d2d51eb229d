//! One run per output: an exclusive lock on a hidden sibling of the output, shared by
//! `pgcm-score` (beside its manifest) and `nrseg-train` (inside its run directory).
//!
//! Two runs writing the same output would interleave their files: two scorers mix their journal
//! lines and the first to finish deletes the journal under the other; two trainers (or a
//! `--overwrite` while a run goes on) mix the checkpoints of two seeds. A run therefore holds an
//! exclusive advisory lock (std's `File::try_lock`, `flock` on Linux) on `.<name>.lock` next to
//! its output for its whole duration, with its pid written inside so that a second run can name
//! the holder. The kernel drops the lock with the process however it ends, so a SIGKILLed run
//! leaves at most a stale file, never a stale lock. The name starts with `.` so that pyarrow and
//! Spark skip it when they read a shard directory. The lock file is opened without following a
//! link and refused unless it is a regular file ([`crate::output::open_regular`]): a link there
//! would have the run write its pid into whatever the link names.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Errors taking the lock.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another run holds it.
    #[error(
        "{output} is being written by another run (pid {pid}, lock file {lock}); wait for it to finish or write elsewhere"
    )]
    Held {
        /// The output both runs write.
        output: PathBuf,
        /// The lock file.
        lock: PathBuf,
        /// The holder's pid as it wrote it (`unknown` if it had not yet).
        pid: String,
    },
    /// Something other than a regular file is at the lock path (a link, a FIFO).
    #[error("cannot lock {output}: {source}")]
    Refused {
        /// The output the lock guards.
        output: PathBuf,
        /// What is at the lock path.
        source: crate::output::OutputError,
    },
    /// The lock file could not be created or locked.
    #[error("cannot lock {path}: {source}")]
    Io {
        /// The lock file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// The lock file of an output: `.<name>.lock` in the same directory.
///
/// ```
/// use nrseg_schemas::run_lock::lock_path;
/// assert_eq!(lock_path("runs/s.parquet".as_ref()), std::path::Path::new("runs/.s.parquet.lock"));
/// ```
pub fn lock_path(output: &Path) -> PathBuf {
    let mut name = std::ffi::OsString::from(".");
    name.push(output.file_name().unwrap_or_default());
    name.push(".lock");
    output.with_file_name(name)
}

/// The lock file of a directory a run fills ([`RunLock::acquire_dir`]): `DIR/.run.lock`.
pub fn dir_lock_path(dir: &Path) -> PathBuf {
    dir.join(".run.lock")
}

/// The held lock; released (and its file removed) when dropped.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
    _file: File,
}

impl RunLock {
    /// Takes the lock of `output` without waiting: [`LockError::Held`] names the holder's pid.
    /// On a file system without locks the run goes ahead unprotected, with a warning.
    pub fn acquire(output: &Path) -> Result<Self, LockError> {
        Self::acquire_at(output, lock_path(output))
    }

    /// Takes the lock of a directory a run fills (a training run's): `DIR/.run.lock`, the
    /// messages naming `dir`.
    ///
    /// ```
    /// use nrseg_schemas::run_lock::RunLock;
    /// let dir = tempfile::tempdir().unwrap();
    /// let held = RunLock::acquire_dir(dir.path()).unwrap();
    /// assert!(dir.path().join(".run.lock").is_file());
    /// let e = RunLock::acquire_dir(dir.path()).unwrap_err().to_string();
    /// assert!(e.starts_with(&format!("{} is being written", dir.path().display())), "{e}");
    /// drop(held);
    /// ```
    pub fn acquire_dir(dir: &Path) -> Result<Self, LockError> {
        Self::acquire_at(dir, dir_lock_path(dir))
    }

    fn acquire_at(output: &Path, path: PathBuf) -> Result<Self, LockError> {
        let io = |source: std::io::Error| LockError::Io { path: path.clone(), source };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        loop {
            let mut file = crate::output::open_regular(
                &path,
                OpenOptions::new().read(true).write(true).create(true).truncate(false),
            )
            .map_err(|e| match e {
                crate::output::OutputError::Io { source, .. } => io(source),
                refused @ crate::output::OutputError::Refused { .. } => {
                    LockError::Refused { output: output.to_path_buf(), source: refused }
                }
            })?;
            match file.try_lock() {
                Ok(()) => {}
                Err(TryLockError::WouldBlock) => {
                    let mut pid = String::new();
                    let _ = file.read_to_string(&mut pid);
                    let pid = if pid.trim().is_empty() { "unknown".to_owned() } else { pid.trim().to_owned() };
                    return Err(LockError::Held { output: output.to_path_buf(), lock: path, pid });
                }
                Err(TryLockError::Error(e)) if e.kind() == std::io::ErrorKind::Unsupported => {
                    tracing::warn!(lock = %path.display(), "this file system has no locks: a concurrent run on the same output would not be detected");
                    return Ok(RunLock { path, _file: file });
                }
                Err(TryLockError::Error(e)) => return Err(io(e)),
            }
            // The previous holder removes the file as it releases it: a lock won on the removed
            // file guards nothing, so take the one at the path again.
            if !is_same_file(&file, &path) {
                continue;
            }
            file.set_len(0).map_err(io)?;
            writeln!(file, "{}", std::process::id()).map_err(io)?;
            return Ok(RunLock { path, _file: file });
        }
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still locked, so no other run can take a lock on the old file unnoticed.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Whether `path` still names the file `file` has open.
fn is_same_file(file: &File, path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (file.metadata(), std::fs::symlink_metadata(path)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (file, path);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_names_the_holder_and_the_lock_is_free_after_drop() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let held = RunLock::acquire(&out).unwrap();
        let e = RunLock::acquire(&out).unwrap_err().to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())) && e.contains("m.parquet"), "{e}");
        drop(held);
        assert!(!lock_path(&out).exists(), "the lock file goes with the lock");
        let _again = RunLock::acquire(&out).unwrap();
    }
}
