//! Loading pretrained image-trunk weights from a safetensors file by tensor name.
//!
//! A file tensor named `n` is copied into the model variable `n` if there is one, else into
//! `camencode.trunk.n`: a whole-model file and an `efficientnet_pytorch` state dict
//! (`_conv_stem.weight`, `_blocks.0._depthwise_conv.weight`, ...) both load. Convert a PyTorch
//! checkpoint with `safetensors.torch.save_file(model.state_dict(), "b0.safetensors")`.
//! Nothing is silently skipped: the report lists the trunk variables the file did not provide,
//! the file tensors nothing used, and the names whose shapes disagree (those are not copied).

use std::path::{Path, PathBuf};

use serde::Serialize;
use tch::{Tensor, nn};

use super::ModelError;

/// The name prefix of the image trunk's variables.
pub const TRUNK_PREFIX: &str = "camencode.trunk.";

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
    let tensors = Tensor::read_safetensors(path)
        .map_err(|e| ModelError::Pretrained { path: path.to_path_buf(), reason: e.to_string() })?;
    let variables = vs.variables();
    let mut report = PretrainedReport {
        file: path.to_path_buf(),
        loaded: 0,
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
    report.missing =
        variables.keys().filter(|n| n.starts_with(TRUNK_PREFIX) && !provided.contains(*n)).cloned().collect();
    report.missing.sort();
    report.unused.sort();
    report.mismatched.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(report)
}
