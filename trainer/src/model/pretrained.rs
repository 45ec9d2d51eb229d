//! Loading pretrained image-trunk weights from a safetensors file by tensor name.
//!
//! A file tensor named `n` is copied into the model variable `n` if there is one, else into
//! `camencode.trunk.n`: a whole-model file and an `efficientnet_pytorch` state dict
//! (`_conv_stem.weight`, `_blocks.0._depthwise_conv.weight`, ...) both load. Convert a PyTorch
//! checkpoint with `safetensors.torch.save_file(model.state_dict(), "b0.safetensors")`.
//! Nothing is silently skipped: the report lists the trunk variables the file did not provide,
//! the file tensors nothing used, and the names whose shapes disagree (those are not copied).
//!
//! The file must be a regular file of at most [`MAX_PRETRAINED_BYTES`] (it is read whole: a
//! `/dev/zero` was read until memory ran out, a FIFO blocked), and a run refuses a file that
//! provides fewer than [`MIN_TRUNK_SHARE`] of the trunk's variables unless told
//! `--pretrained-partial` ([`PretrainedReport::check`]): a file of foreign names, other shapes
//! or an nrseg checkpoint (`student.*` names) loaded nothing and trained from random weights.

use std::path::{Path, PathBuf};

use serde::Serialize;
use tch::nn;

use super::ModelError;

/// The name prefix of the image trunk's variables.
pub const TRUNK_PREFIX: &str = "camencode.trunk.";

/// Largest `--pretrained` file read: 2 GiB, twenty times the largest EfficientNet LSS uses
/// (B4, about 75 MB in float32) and room for a whole-model file.
pub const MAX_PRETRAINED_BYTES: u64 = 2 << 30;

/// Share of the trunk's variables a `--pretrained` file must provide, unless
/// `--pretrained-partial`.
pub const MIN_TRUNK_SHARE: f64 = 0.9;

/// A name present in both with different shapes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ShapeMismatch {
    /// The model variable.
    pub name: String,
    /// Its shape in the file.
    pub file: Vec<i64>,
    /// Its shape in the model.
    pub model: Vec<i64>,
}

/// What a pretrained file provided.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PretrainedReport {
    /// The file.
    pub file: PathBuf,
    /// Variables copied from the file.
    pub loaded: usize,
    /// Trunk variables (`camencode.trunk.*`) of the model.
    pub trunk_expected: usize,
    /// Of those, how many the file provided.
    pub trunk_loaded: usize,
    /// Trunk variables (`camencode.trunk.*`) the file did not provide; they keep their random
    /// initialisation.
    pub missing: Vec<String>,
    /// File tensors that match no variable.
    pub unused: Vec<String>,
    /// Matching names with different shapes (not copied).
    pub mismatched: Vec<ShapeMismatch>,
}

/// Copies the tensors of `path` into `vs` by name; see the module docs for the matching rule.
pub fn load_pretrained(vs: &nn::VarStore, path: &Path) -> Result<PretrainedReport, ModelError> {
    check_file(path)?;
    let tensors = crate::checkpoint::read_tensors(path, MAX_PRETRAINED_BYTES)
        .map_err(|reason| ModelError::Pretrained { path: path.to_path_buf(), reason })?;
    let variables = vs.variables();
    let mut report = PretrainedReport {
        file: path.to_path_buf(),
        loaded: 0,
        trunk_expected: variables.keys().filter(|n| n.starts_with(TRUNK_PREFIX)).count(),
        trunk_loaded: 0,
        missing: Vec::new(),
        unused: Vec::new(),
        mismatched: Vec::new(),
    };
    let mut provided = std::collections::HashSet::new();
    for (name, tensor) in tensors {
        let target =
            if variables.contains_key(&name) { Some(name.clone()) } else { Some(format!("{TRUNK_PREFIX}{name}")) }
                .filter(|n| variables.contains_key(n));
        let Some(target) = target else {
            report.unused.push(name);
            continue;
        };
        let mut variable = variables[&target].shallow_clone();
        if variable.size() != tensor.size() {
            report.mismatched.push(ShapeMismatch { name: target, file: tensor.size(), model: variable.size() });
            continue;
        }
        tch::no_grad(|| variable.copy_(&tensor.to_kind(variable.kind()).to_device(variable.device())));
        provided.insert(target);
        report.loaded += 1;
    }
    report.trunk_loaded = provided.iter().filter(|n| n.starts_with(TRUNK_PREFIX)).count();
    report.missing =
        variables.keys().filter(|n| n.starts_with(TRUNK_PREFIX) && !provided.contains(*n)).cloned().collect();
    report.missing.sort();
    report.unused.sort();
    report.mismatched.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(report)
}

/// Checks, without opening it (a FIFO would block), that `path` is a regular file of at most
/// [`MAX_PRETRAINED_BYTES`].
pub fn check_file(path: &Path) -> Result<(), ModelError> {
    nrseg_schemas::limits::check_input_file(path, MAX_PRETRAINED_BYTES)
        .map(drop)
        .map_err(|e| ModelError::Pretrained { path: path.to_path_buf(), reason: e.to_string() })
}

impl PretrainedReport {
    /// Logs what was loaded and refuses a file that provided fewer than [`MIN_TRUNK_SHARE`] of
    /// the trunk's variables, unless `partial` (then a file that provided none gets the
    /// random-weights warning).
    pub fn check(&self, partial: bool) -> Result<(), ModelError> {
        tracing::info!(
            "pretrained {}: {} of {} trunk tensors loaded ({} tensors in all), {} file tensors unused, {} shape \
             mismatches",
            self.file.display(),
            self.trunk_loaded,
            self.trunk_expected,
            self.loaded,
            self.unused.len(),
            self.mismatched.len()
        );
        let share = if self.trunk_expected == 0 { 1.0 } else { self.trunk_loaded as f64 / self.trunk_expected as f64 };
        if share >= MIN_TRUNK_SHARE {
            return Ok(());
        }
        if partial {
            if self.trunk_loaded == 0 {
                tracing::warn!(
                    "--pretrained {} provided no trunk tensor: the image trunk starts from random weights",
                    self.file.display()
                );
            }
            return Ok(());
        }
        let hint = if self.unused.iter().any(|n| n.starts_with("student.")) {
            "; it looks like an nrseg checkpoint (`student.*` names): continue that run with --resume"
        } else if !self.mismatched.is_empty() {
            "; the shapes of the names that match disagree (another model size?)"
        } else {
            ""
        };
        let mismatched = self.mismatched.first().map_or_else(String::new, |m| {
            format!(" (e.g. `{}`: {:?} in the file, {:?} in the model)", m.name, m.file, m.model)
        });
        Err(ModelError::Pretrained {
            path: self.file.clone(),
            reason: format!(
                "provides {} of the trunk's {} tensors, fewer than {:.0} %: {} file tensors match no variable, {} have \
                 another shape{mismatched}{hint}; --pretrained-partial trains anyway",
                self.trunk_loaded,
                self.trunk_expected,
                100.0 * MIN_TRUNK_SHARE,
                self.unused.len(),
                self.mismatched.len()
            ),
        })
    }
}
