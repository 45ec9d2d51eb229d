//! Bounds on the counts and sizes a flag or a file gives, shared by `pgcm-score` and
//! `nrseg-train` so both refuse the same way (exit 2, naming the flag and the bound) before any
//! work starts: thread counts, shard counts, and files that are read whole.
//!
//! A thread count of 100000 made the scorer's pipeline panic when the OS refused the threads
//! (exit 134, its journal and lock left behind) and ONNX Runtime's intra-op pool hang; a shard
//! count of 1e11 made every reader of the shard directory list 1e11 missing shards; a
//! `--pretrained /dev/zero` was read until memory ran out and a FIFO blocked forever.

use std::io::Read;
use std::path::{Path, PathBuf};

/// Most threads any `--workers` or `--threads` flag may ask for.
pub const MAX_THREADS: usize = 256;

/// Most shards a run may be split into: shard files are named with four digits
/// (`shard-KKKK-of-NNNN.parquet`), and a reader lists the missing ones.
pub const MAX_SHARDS: usize = 10_000;

/// `value` of `flag` when it lies in `lo..=hi`, else a message naming both.
///
/// ```
/// use nrseg_schemas::limits::bounded;
/// assert_eq!(bounded("--workers", 4, 1, 256), Ok(4));
/// assert!(bounded("--workers", 100_000, 1, 256).unwrap_err().contains("at most 256"));
/// ```
pub fn bounded(flag: &str, value: usize, lo: usize, hi: usize) -> Result<usize, String> {
    if value < lo {
        Err(format!("{flag} {value}: at least {lo}"))
    } else if value > hi {
        Err(format!("{flag} {value}: at most {hi}"))
    } else {
        Ok(value)
    }
}

fn count(s: &str) -> Result<usize, String> {
    s.trim().parse().map_err(|_| format!("`{s}` is not a count"))
}

/// A clap parser for thread counts where 0 means "the library's default": 0 to [`MAX_THREADS`].
pub fn threads(s: &str) -> Result<usize, String> {
    let n = count(s)?;
    if n > MAX_THREADS { Err(format!("{n} threads: at most {MAX_THREADS}")) } else { Ok(n) }
}

/// A clap parser for worker counts: 1 to [`MAX_THREADS`].
pub fn workers(s: &str) -> Result<usize, String> {
    match count(s)? {
        0 => Err("0 workers: at least 1".to_owned()),
        n if n > MAX_THREADS => Err(format!("{n} workers: at most {MAX_THREADS}")),
        n => Ok(n),
    }
}

/// Errors of an input file that is read whole.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A FIFO, a device, a socket or a directory: reading it could block forever or never end.
    #[error("{path} is {what}, not a regular file")]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it is.
        what: &'static str,
    },
    /// Larger than the reader's bound.
    #[error("{path} has {len} bytes, more than the {max} this file may have")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size.
        len: u64,
        /// The bound.
        max: u64,
    },
    /// Yields more bytes than its recorded size: still growing, or a kernel pseudo-file.
    #[error(
        "{path} yields more than the {recorded} bytes its size records (a file still being written, or a kernel \
         pseudo-file); give a regular file of stable size"
    )]
    Unsized {
        /// The file.
        path: PathBuf,
        /// The size it records.
        recorded: u64,
    },
    /// The OS refused.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

impl InputError {
    /// Whether the file was refused (no regular file, over the bound, a pseudo-file), which is
    /// the user's to fix (exit 2), rather than unreadable (the OS refused, exit 1).
    pub fn is_refusal(&self) -> bool {
        !matches!(self, InputError::Io { .. })
    }
}

/// Checks (without opening it, so a FIFO cannot block) that `path` is a regular file, following
/// symbolic links, of at most `max` bytes; returns its size.
///
/// ```
/// use nrseg_schemas::limits::check_input_file;
/// assert!(check_input_file(std::path::Path::new("/dev/zero"), 1 << 20).is_err());
/// let e = check_input_file(std::path::Path::new("/proc/self/pagemap"), 1 << 20).unwrap_err();
/// assert!(e.is_refusal() && e.to_string().contains("pseudo-file"), "{e}");
/// ```
pub fn check_input_file(path: &Path, max: u64) -> Result<u64, InputError> {
    let meta = std::fs::metadata(path).map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
    if !meta.is_file() {
        return Err(InputError::NotRegular {
            path: path.to_path_buf(),
            what: crate::output::file_kind(meta.file_type()),
        });
    }
    // Kernel pseudo-files look regular; some fail on the first read (`/proc/self/pagemap`
    // takes only 8-byte reads: EINVAL), which would pass for an OS error rather than the
    // user's to fix.
    if path.canonicalize().is_ok_and(|c| c.starts_with("/proc") || c.starts_with("/sys")) {
        return Err(InputError::NotRegular {
            path: path.to_path_buf(),
            what: "a kernel pseudo-file (under /proc or /sys)",
        });
    }
    if meta.len() > max {
        return Err(InputError::TooLarge { path: path.to_path_buf(), len: meta.len(), max });
    }
    Ok(meta.len())
}

/// Reads a regular file of at most `max` bytes whole ([`check_input_file`]), counting the bytes
/// actually read rather than trusting the recorded size: a file that yields more than its
/// recorded size (one still growing, or a kernel pseudo-file such as `/proc/self/pagemap`, which
/// records 0 bytes and never ends) is refused after one byte more, so no read runs past the
/// bound or the size the file claims.
///
/// ```
/// use nrseg_schemas::limits::read_bounded;
/// assert!(read_bounded(std::path::Path::new("/proc/self/pagemap"), 1 << 30).is_err());
/// let f = tempfile::NamedTempFile::new().unwrap();
/// std::fs::write(f.path(), b"abc").unwrap();
/// assert_eq!(read_bounded(f.path(), 3).unwrap(), b"abc");
/// assert!(read_bounded(f.path(), 2).is_err());
/// ```
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>, InputError> {
    let io = |source| InputError::Io { path: path.to_path_buf(), source };
    let len = check_input_file(path, max)?;
    let file = std::fs::File::open(path).map_err(io)?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(len + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > len {
        return Err(InputError::Unsized { path: path.to_path_buf(), recorded: len });
    }
    Ok(bytes)
}
