//! One run per output: the shared lock of `nrseg_schemas::run_lock`, taken beside the manifest.

pub use nrseg_schemas::run_lock::{LockError, RunLock, lock_path};
