//! Checkpoints: `<dir>/ckpt-<iter>.safetensors` with every tensor of the run (student and
//! teacher variables, BatchNorm statistics included, and AdamW's moments) and
//! `<dir>/ckpt-<iter>.json` with the settings, the iteration, the optimiser's step count and the
//! data cursor. Both are written to a temporary name, synced and renamed, the JSON last: a
//! checkpoint exists once its JSON does, and a crash leaves either the previous state or the
//! complete new one.
//!
//! Tensor names: `student.<variable>`, `teacher.<variable>`, `adamw.m.<variable>`,
//! `adamw.v.<variable>` (variables as `VarStore::variables` names them).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::VarStore;

use crate::settings::TrainSettings;

/// The checkpoint layout version.
pub const FORMAT: u32 = 1;

/// Errors reading or writing checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The content is not a checkpoint of this model.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A checkpoint that names files outside its run directory, or a directory mixing runs.
    #[error("{path}: {reason}")]
    Refused {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Largest checkpoint tensor file read: 4 GiB (student, teacher and AdamW's two moments of B4
/// in float32 are under 1.5 GB).
pub const MAX_TENSOR_BYTES: u64 = 4 << 30;

/// Reads the tensors of a safetensors file of at most `max` bytes, counting the bytes read
/// ([`nrseg_schemas::limits::read_bounded`]): tch's own reader reads the whole file whatever
/// its size, and a kernel pseudo-file that records 0 bytes without end.
pub fn read_tensors(path: &Path, max: u64) -> Result<Vec<(String, Tensor)>, String> {
    read_tensors_bounded(path, max).map_err(|e| e.to_string())
}

/// [`read_tensors`], telling a refused file ([`nrseg_schemas::limits::InputError`]) from one
/// that is no safetensors file.
fn read_tensors_bounded(path: &Path, max: u64) -> Result<Vec<(String, Tensor)>, TensorReadError> {
    let bytes = nrseg_schemas::limits::read_bounded(path, max).map_err(TensorReadError::Input)?;
    parse_tensors(&bytes).map_err(TensorReadError::Content)
}

/// Why [`read_tensors_bounded`] failed.
#[derive(Debug, thiserror::Error)]
enum TensorReadError {
    #[error(transparent)]
    Input(nrseg_schemas::limits::InputError),
    #[error("{0}")]
    Content(String),
}

/// The tensors of a safetensors file's bytes.
fn parse_tensors(bytes: &[u8]) -> Result<Vec<(String, Tensor)>, String> {
    let file = safetensors::SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
    file.tensors()
        .into_iter()
        .map(|(name, view)| Tensor::try_from(view).map(|t| (name, t)).map_err(|e| e.to_string()))
        .collect()
}

fn one() -> usize {
    1
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

/// The JSON half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// [`FORMAT`].
    pub format: u32,
    /// Iterations completed.
    pub iteration: u64,
    /// The data-parallel ranks of the process that wrote it (1: a single process; checkpoints
    /// from before data-parallel training: 1). A resume may use another world size that splits
    /// the run's global batch (`TrainSettings::per_rank_batches`).
    #[serde(default = "one")]
    pub world_size: usize,
    /// The run's total iterations (the schedules' `I`).
    pub total_iterations: u64,
    /// AdamW steps taken.
    pub optimizer_steps: u64,
    /// The next batch to load: batches are a function of `(seed, iteration)`, so this and the
    /// seed are the whole data-loader state.
    pub data_cursor: u64,
    /// The seed of the data streams and of libtorch's initialisation.
    pub seed: u64,
    /// Whether the tensors include a teacher.
    pub teacher: bool,
    /// The tensor file, relative to the JSON.
    pub tensors: String,
    /// Everything the run was started with.
    pub settings: TrainSettings,
}

/// Writes `bytes` to `path` atomically: a temporary sibling, `fsync`, rename, with the
/// permissions a new file gets under the umask (as the safetensors beside it); something other
/// than a regular file at `path` (a FIFO, `/dev/full`) is refused, never replaced
/// ([`nrseg_schemas::output`]).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    nrseg_schemas::output::write_atomic(path, bytes).map_err(|e| match e {
        nrseg_schemas::output::OutputError::Refused { path, reason } => CheckpointError::Refused { path, reason },
        nrseg_schemas::output::OutputError::Io { path, source } => CheckpointError::Io { path, source },
    })
}

/// The variables of `vs` as `(prefix.name, tensor)` on the CPU, sorted by name.
pub fn named(vs: &VarStore, prefix: &str) -> Vec<(String, Tensor)> {
    let mut out: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(name, t)| (format!("{prefix}.{name}"), t.detach().to_device(tch::Device::Cpu).contiguous()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Writes checkpoint `meta.iteration` into `dir`; returns the JSON's path.
pub fn save(dir: &Path, meta: &CheckpointMeta, tensors: &[(String, Tensor)]) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let tensor_path = dir.join(&meta.tensors);
    let tmp = dir.join(format!(".{}.tmp-{}", meta.tensors, std::process::id()));
    let cpu: Vec<(String, Tensor)> =
        tensors.iter().map(|(n, t)| (n.clone(), t.detach().to_device(tch::Device::Cpu).contiguous())).collect();
    Tensor::write_safetensors(&cpu, &tmp)
        .map_err(|e| CheckpointError::Invalid { path: tmp.clone(), reason: e.to_string() })?;
    std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(io(&tmp))?;
    nrseg_schemas::output::check_replaceable(&tensor_path)
        .map_err(|e| CheckpointError::Refused { path: tensor_path.clone(), reason: e.to_string() })?;
    std::fs::rename(&tmp, &tensor_path).map_err(io(&tensor_path))?;
    let json_path = dir.join(json_name(meta.iteration));
    let json = serde_json::to_vec_pretty(meta).expect("checkpoint metadata serialises");
    atomic_write(&json_path, &json)?;
    Ok(json_path)
}

/// `ckpt-<iter>.json`.
pub fn json_name(iteration: u64) -> String {
    format!("ckpt-{iteration}.json")
}

/// `ckpt-<iter>.safetensors`.
pub fn tensor_name(iteration: u64) -> String {
    format!("ckpt-{iteration}.safetensors")
}

/// The checkpoint JSON a `--resume` / `--checkpoint` argument names: a directory (its latest
/// `ckpt-<iter>.json`), a `.json`, or a `.safetensors` (its sibling JSON).
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.is_dir() {
        let entries = std::fs::read_dir(path).map_err(io(path))?;
        let latest = entries
            .filter_map(Result::ok)
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let iter: u64 = name.strip_prefix("ckpt-")?.strip_suffix(".json")?.parse().ok()?;
                Some((iter, e.path()))
            })
            .max_by_key(|(iter, _)| *iter);
        let latest = latest.map(|(_, p)| p).ok_or_else(|| CheckpointError::Invalid {
            path: path.to_path_buf(),
            reason: "no ckpt-<iteration>.json in this directory".to_owned(),
        })?;
        check_one_run(path, &latest)?;
        return Ok(latest);
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("json") => Ok(path.to_path_buf()),
        Some("safetensors") => Ok(path.with_extension("json")),
        _ => Err(CheckpointError::Invalid {
            path: path.to_path_buf(),
            reason: "expected a run directory, a ckpt-<iteration>.json or a ckpt-<iteration>.safetensors".to_owned(),
        }),
    }
}

/// A run directory's latest checkpoint must be of the run its `run.json` describes: a
/// directory two runs wrote into would hand out the other run's later checkpoint.
fn check_one_run(dir: &Path, latest: &Path) -> Result<(), CheckpointError> {
    let run_json = dir.join("run.json");
    if !run_json.is_file() {
        return Ok(());
    }
    let read = |p: &Path| -> Option<serde_json::Value> {
        let bytes = nrseg_schemas::limits::read_bounded(p, crate::run_dir::MAX_SETTINGS_BYTES).ok()?;
        serde_json::from_slice::<serde_json::Value>(&bytes).ok()?.get("settings").cloned()
    };
    let (Some(run), Some(ckpt)) = (read(&run_json), read(latest)) else { return Ok(()) };
    let (run, ckpt) = (crate::run_dir::comparable(&run), crate::run_dir::comparable(&ckpt));
    if run == ckpt {
        return Ok(());
    }
    Err(CheckpointError::Refused {
        path: dir.to_path_buf(),
        reason: format!(
            "holds checkpoints of more than one run: the latest, {}, has other settings than run.json ({}); name the \
             checkpoint file you mean",
            latest.display(),
            crate::run_dir::differences(&run, &ckpt).join("; ")
        ),
    })
}

/// Reads a checkpoint: its metadata and its tensors by name. The tensor file is the one its
/// `tensors` names in the checkpoint's own directory: a name with a separator or `..`, an
/// absolute path, or a link leading out of the directory is refused.
pub fn load(json_path: &Path) -> Result<(CheckpointMeta, HashMap<String, Tensor>), CheckpointError> {
    let text = nrseg_schemas::limits::read_bounded(json_path, crate::run_dir::MAX_SETTINGS_BYTES)
        .map_err(|e| input(json_path, &e))?;
    let meta: CheckpointMeta = serde_json::from_slice(&text)
        .map_err(|e| CheckpointError::Invalid { path: json_path.to_path_buf(), reason: e.to_string() })?;
    if meta.format != FORMAT {
        return Err(CheckpointError::Invalid {
            path: json_path.to_path_buf(),
            reason: format!("format {} (this build reads {FORMAT})", meta.format),
        });
    }
    let tensor_path = tensor_file(json_path, &meta.tensors)?;
    let tensors = read_tensors_bounded(&tensor_path, MAX_TENSOR_BYTES).map_err(|e| match e {
        TensorReadError::Input(e) => input(&tensor_path, &e),
        TensorReadError::Content(reason) => CheckpointError::Invalid { path: tensor_path.clone(), reason },
    })?;
    Ok((meta, tensors.into_iter().collect()))
}

/// A checkpoint file that could not be read: refused (exit 2) when it is no regular file, over
/// its bound or a pseudo-file ([`nrseg_schemas::limits::InputError::is_refusal`]), else
/// unreadable.
fn input(path: &Path, e: &nrseg_schemas::limits::InputError) -> CheckpointError {
    let (path, reason) = (path.to_path_buf(), e.to_string());
    if e.is_refusal() { CheckpointError::Refused { path, reason } } else { CheckpointError::Invalid { path, reason } }
}

/// The tensor file `name` of the checkpoint `json_path`, inside its directory only.
fn tensor_file(json_path: &Path, name: &str) -> Result<PathBuf, CheckpointError> {
    let refused = |reason: String| CheckpointError::Refused { path: json_path.to_path_buf(), reason };
    let mut parts = Path::new(name).components();
    if !matches!((parts.next(), parts.next()), (Some(std::path::Component::Normal(_)), None)) {
        return Err(refused(format!(
            "`tensors` is `{name}`; a checkpoint names its tensor file in its own directory (ckpt-<iteration>.safetensors)"
        )));
    }
    let path = json_path.with_file_name(name);
    let dir = nrseg_schemas::output::parent_dir(json_path).canonicalize().map_err(io(json_path))?;
    let real = path.canonicalize().map_err(io(&path))?;
    if real.parent() != Some(dir.as_path()) {
        return Err(refused(format!("`tensors` {name} leads out of the run directory, to {}", real.display())));
    }
    nrseg_schemas::limits::check_input_file(&real, MAX_TENSOR_BYTES).map_err(|e| input(&path, &e))?;
    Ok(path)
}

/// Copies `prefix.<name>` of `tensors` into every variable `<name>` of `vs`.
pub fn restore<S: std::hash::BuildHasher>(
    vs: &VarStore,
    tensors: &HashMap<String, Tensor, S>,
    prefix: &str,
    path: &Path,
) -> Result<(), CheckpointError> {
    let invalid = |reason: String| CheckpointError::Invalid { path: path.to_path_buf(), reason };
    for (name, mut var) in vs.variables() {
        let key = format!("{prefix}.{name}");
        let saved = tensors.get(&key).ok_or_else(|| invalid(format!("`{key}` is missing")))?;
        if saved.size() != var.size() {
            return Err(invalid(format!("`{key}` has shape {:?}, the model {:?}", saved.size(), var.size())));
        }
        tch::no_grad(|| var.copy_(&saved.to_device(var.device()).to_kind(var.kind())));
    }
    Ok(())
}
