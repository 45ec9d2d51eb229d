//! One run per directory: `nrseg-train train --out DIR` refuses a directory that holds another
//! run (its `run.json` or checkpoints), because the two would mix: new and old checkpoints side
//! by side, and `eval --checkpoint DIR` or `--resume DIR` would pick the old run's later one.
//! `--resume` continues the run a directory holds (its settings must be the resumed
//! checkpoint's), `--overwrite` removes the earlier run's files (only the files a run writes:
//! `ckpt-<iter>.json`, `ckpt-<iter>.safetensors`, `run.json`, `summary.json`, `train.jsonl`)
//! and starts over. Files of a run that left no settings behind (a `train.jsonl` or
//! `summary.json` alone) count as another run too.
//!
//! A run holds a lock on `DIR/.run.lock` ([`nrseg_schemas::run_lock`]) for its whole duration,
//! taken before the directory is looked at: a second `train` (or an `--overwrite`) into a
//! directory in use is refused, naming the holder's pid, instead of removing or mixing with the
//! files of the run going on. The temporaries a killed run of this tool left behind are removed:
//! checkpoint tensors being written (`.ckpt-<iter>.safetensors.tmp-<pid>`) and atomic-write
//! siblings (`.nrseg-tmp-<pid>-XXXXXX`, [`nrseg_schemas::atomic`]), each only when its pid no
//! longer runs (and, for the siblings, when it is older than [`MIN_TEMP_AGE`]: their writer may
//! be on another host); every other temporary file (another tool's `.tmpXXXXXX`) is left alone.
//!
//! Where a run reads its manifests' images from (`rebase`) does not define the run and is left
//! out of every comparison.

use std::path::{Path, PathBuf};

use crate::checkpoint;
use crate::train::TrainSettings;

/// Largest `run.json` or checkpoint JSON read back (they hold settings, not tensors).
pub const MAX_SETTINGS_BYTES: u64 = 64 << 20;

/// Errors preparing a run directory.
#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    /// The directory holds another run (or is no directory).
    #[error("{dir}: {reason}")]
    Refused {
        /// The run directory.
        dir: PathBuf,
        /// Why, and what to do.
        reason: String,
    },
    /// Another run holds the directory, or its lock file cannot be taken.
    #[error(transparent)]
    Locked(#[from] nrseg_schemas::run_lock::LockError),
    /// A file could not be read or removed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What a run may do with a directory that holds an earlier run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reuse {
    /// Nothing: an earlier run there is refused.
    Refuse,
    /// Continue it (`--resume`): its settings must be this run's.
    Resume,
    /// Remove its files and start over (`--overwrite`).
    Overwrite,
}

/// The settings of a run as compared: read as [`TrainSettings`] (so a file written before a
/// setting existed compares with its default) and written back, without `rebase`.
pub fn comparable(settings: &serde_json::Value) -> serde_json::Value {
    let mut v = serde_json::from_value::<TrainSettings>(settings.clone())
        .ok()
        .and_then(|s| serde_json::to_value(s).ok())
        .unwrap_or_else(|| settings.clone());
    if let Some(map) = v.as_object_mut() {
        map.remove("rebase");
    }
    v
}

/// The top-level settings that differ between two runs, with both values (at most five).
pub fn differences(earlier: &serde_json::Value, now: &serde_json::Value) -> Vec<String> {
    let (Some(a), Some(b)) = (earlier.as_object(), now.as_object()) else { return vec!["settings".to_owned()] };
    let short = |v: Option<&serde_json::Value>| {
        let s = v.map_or_else(|| "absent".to_owned(), ToString::to_string);
        if s.len() > 60 { format!("{}…", &s[..s.char_indices().nth(59).map_or(s.len(), |(i, _)| i)]) } else { s }
    };
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .take(5)
        .map(|k| format!("{k} {} here, {} now", short(a.get(k)), short(b.get(k))))
        .collect()
}

/// The file names a run writes into its directory, by kind: checkpoints, and the run's own
/// files.
fn run_file(name: &str) -> bool {
    let checkpoint = name
        .strip_prefix("ckpt-")
        .and_then(|r| r.strip_suffix(".json").or_else(|| r.strip_suffix(".safetensors")))
        .is_some_and(|n| n.parse::<u64>().is_ok());
    checkpoint || ["run.json", "summary.json", "train.jsonl"].contains(&name)
}

/// A temporary file a killed run of this tool left: a checkpoint's tensors being written
/// (`.ckpt-<iter>.safetensors.tmp-<pid>`, `checkpoint::save`) or an atomic write's sibling
/// (`.nrseg-tmp-<pid>-XXXXXX`), by a process no longer running. Anything else, another tool's
/// `.tmpXXXXXX` included, may be a live writer's and is kept.
fn stale_temp(name: &str) -> bool {
    let checkpoint = name
        .strip_prefix(".ckpt-")
        .and_then(|r| r.split_once(".safetensors.tmp-"))
        .filter(|(iter, _)| iter.parse::<u64>().is_ok())
        .and_then(|(_, pid)| pid.parse::<i32>().ok())
        .filter(|&pid| pid > 0);
    checkpoint.or_else(|| nrseg_schemas::atomic::writer_pid(name)).is_some_and(|pid| !running(pid))
}

/// How old an atomic write's temporary (`.nrseg-tmp-<pid>-*`) must be before its dead pid
/// makes it stale: an `eval --json` or `label-stats` writing into the run directory may run on
/// another host sharing the file system, where its pid means nothing here; such a write takes
/// well under a minute.
pub const MIN_TEMP_AGE: std::time::Duration = std::time::Duration::from_mins(10);

/// Whether `name` is an atomic write's temporary younger than [`MIN_TEMP_AGE`] (or of unknown
/// age): kept whatever its pid says.
fn young_atomic_temp(name: &str, entry: &std::fs::DirEntry) -> bool {
    let age = entry.metadata().and_then(|m| m.modified()).ok().and_then(|t| t.elapsed().ok());
    nrseg_schemas::atomic::writer_pid(name).is_some() && age.is_none_or(|a| a < MIN_TEMP_AGE)
}

/// Whether a process `pid` exists (signal 0: `ESRCH` means none; `EPERM` means one of another
/// user's).
fn running(pid: i32) -> bool {
    !matches!(nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None), Err(nix::errno::Errno::ESRCH))
}

/// The settings of the run `dir` holds: its `run.json`'s, else its latest checkpoint's; `None`
/// when it holds no run.
fn earlier_settings(dir: &Path) -> Result<Option<(serde_json::Value, Option<PathBuf>)>, RunDirError> {
    let refused = |reason: String| RunDirError::Refused { dir: dir.to_path_buf(), reason };
    let latest = checkpoint::resolve(dir).ok();
    let run_json = dir.join("run.json");
    let source = if run_json.is_file() {
        run_json
    } else if let Some(ckpt) = &latest {
        ckpt.clone()
    } else {
        return Ok(None);
    };
    let bytes = nrseg_schemas::limits::read_bounded(&source, MAX_SETTINGS_BYTES)
        .map_err(|e| refused(format!("holds a run whose settings cannot be read: {e}")))?;
    let v: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| refused(format!("{} is not a run's settings: {e}", source.display())))?;
    let settings =
        v.get("settings").cloned().ok_or_else(|| refused(format!("{} has no settings", source.display())))?;
    Ok(Some((comparable(&settings), latest)))
}

/// The lock file of a run directory.
pub fn lock_path(dir: &Path) -> PathBuf {
    nrseg_schemas::run_lock::dir_lock_path(dir)
}

/// Takes the lock of `dir` (creating it), then checks it before a run writes into it, as `reuse`
/// allows, and removes stale temporary files (and, with [`Reuse::Overwrite`], the earlier run's
/// files). The run keeps the returned lock until it ends.
pub fn prepare(
    dir: &Path,
    settings: &TrainSettings,
    reuse: Reuse,
) -> Result<nrseg_schemas::run_lock::RunLock, RunDirError> {
    let refused = |reason: String| RunDirError::Refused { dir: dir.to_path_buf(), reason };
    nrseg_schemas::output::check_dir(dir).map_err(|e| refused(e.to_string()))?;
    let existed = dir.exists();
    let lock = nrseg_schemas::run_lock::RunLock::acquire_dir(dir)?;
    if !existed {
        return Ok(lock);
    }
    let now = comparable(&serde_json::to_value(settings).expect("settings serialise"));
    let remove_where = |keep: &dyn Fn(&str) -> bool| -> Result<usize, RunDirError> {
        let entries = std::fs::read_dir(dir).map_err(|source| RunDirError::Io { path: dir.to_path_buf(), source })?;
        let mut removed = 0;
        for e in entries.filter_map(Result::ok) {
            let name = e.file_name().to_string_lossy().into_owned();
            if !keep(&name) && e.file_type().is_ok_and(|t| t.is_file()) && !young_atomic_temp(&name, &e) {
                std::fs::remove_file(e.path()).map_err(|source| RunDirError::Io { path: e.path(), source })?;
                removed += 1;
            }
        }
        Ok(removed)
    };
    if let Some((earlier, latest)) = earlier_settings(dir)? {
        let at = latest
            .as_ref()
            .and_then(|p| p.file_name())
            .map_or_else(String::new, |n| format!(" (latest checkpoint {})", n.to_string_lossy()));
        match reuse {
            Reuse::Overwrite => {
                let n = remove_where(&|name| !run_file(name) && !stale_temp(name))?;
                tracing::warn!("--overwrite: removed the {n} files of the earlier run in {}{at}", dir.display());
                return Ok(lock);
            }
            Reuse::Resume if earlier != now => {
                return Err(refused(format!(
                    "holds another run{at}, not the one being resumed ({}); resume a run in its own directory",
                    differences(&earlier, &now).join("; ")
                )));
            }
            Reuse::Resume => {}
            Reuse::Refuse if earlier == now => {
                return Err(refused(format!(
                    "holds an earlier run of the same settings{at}; --resume {} continues it, --overwrite starts it \
                     over, or choose a new --out",
                    dir.display()
                )));
            }
            Reuse::Refuse => {
                return Err(refused(format!(
                    "holds another run{at} with other settings ({}); choose a new --out, --resume {} to continue that \
                     run, or --overwrite to replace it",
                    differences(&earlier, &now).join("; "),
                    dir.display()
                )));
            }
        }
    } else if let Some(name) = ["train.jsonl", "summary.json"].into_iter().find(|n| dir.join(n).exists()) {
        // An earlier run's log or summary without its settings is still another run's output.
        match reuse {
            Reuse::Overwrite => {
                let n = remove_where(&|name| !run_file(name) && !stale_temp(name))?;
                tracing::warn!("--overwrite: removed the {n} files of the earlier run in {}", dir.display());
                return Ok(lock);
            }
            Reuse::Refuse => {
                return Err(refused(format!(
                    "holds {name} of an earlier run whose settings are unknown (no run.json, no checkpoint); choose a \
                     new --out, or --overwrite to replace it"
                )));
            }
            Reuse::Resume => {}
        }
    }
    let n = remove_where(&|name| !stale_temp(name))?;
    if n > 0 {
        tracing::info!("removed {n} temporary files an interrupted run left in {}", dir.display());
    }
    Ok(lock)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_runs_own_files_and_temporaries_are_recognised() {
        for name in ["ckpt-0.json", "ckpt-240.safetensors", "run.json", "summary.json", "train.jsonl"] {
            assert!(run_file(name), "{name}");
        }
        for name in ["ckpt-x.json", "notes.txt", "eval.json", "ckpt-3.json.bak"] {
            assert!(!run_file(name), "{name}");
        }
        // A pid beyond Linux's pid_max (2^22) runs nowhere; this test's own pid runs.
        assert!(stale_temp(".ckpt-6.safetensors.tmp-2000000000"));
        assert!(!stale_temp(&format!(".ckpt-6.safetensors.tmp-{}", std::process::id())));
        assert!(stale_temp(".nrseg-tmp-2000000000-Ab12Cd"));
        assert!(!stale_temp(&format!(".nrseg-tmp-{}-Ab12Cd", std::process::id())));
        for kept in [".tmpAb12Cd", ".tmp", ".tmpdir-of-mine", "tmp123456", ".ckpt-x.safetensors.tmp-99", ".nrseg-tmp-"]
        {
            assert!(!stale_temp(kept), "{kept}");
        }
    }

    #[test]
    fn differences_name_the_keys_and_both_values() {
        let a = serde_json::json!({"seed": 0, "lr": {"lr": 0.003}, "batch": 4});
        let b = serde_json::json!({"seed": 1, "lr": {"lr": 0.003}, "batch": 4});
        assert_eq!(differences(&a, &b), ["seed 0 here, 1 now"]);
        // Not a whole TrainSettings: compared as written, less `rebase`.
        let r = serde_json::json!({"seed": 0, "rebase": [{"old": "/a", "new": "/b"}]});
        assert_eq!(comparable(&r), serde_json::json!({"seed": 0}));
    }
}
