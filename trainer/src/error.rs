//! The errors the losses, heads and evaluation maps report instead of broadcasting silently
//! ([`LossError`]), and the errors of a training or evaluation run ([`TrainError`]), which wrap
//! those of every part the run uses.

use crate::checkpoint::CheckpointError;
use crate::data::DataError;
use crate::model::ModelError;
use crate::optim::OptimStateError;
use crate::teacher::TeacherMismatch;

/// A tensor or setting the losses cannot use.
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    /// A tensor's shape does not match what the computation needs.
    #[error("{what}: expected shape {expected}, got {actual:?}")]
    Shape {
        /// Which input (`"probabilities"`, `"labels"`, ...).
        what: &'static str,
        /// The expected shape in words, e.g. `[B, C, H, W]` or `[2, 6, 200, 200]`.
        expected: String,
        /// The shape that was passed.
        actual: Vec<i64>,
    },
    /// A numeric setting outside its documented range.
    #[error("{name} = {value} is outside {range}")]
    Setting {
        /// The setting's name.
        name: &'static str,
        /// The value that was passed.
        value: f64,
        /// The allowed range in words.
        range: &'static str,
    },
    /// Two settings of a loss that cannot be used together.
    #[error("{0}")]
    Combination(String),
}

/// Errors of a training or evaluation run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Data, splits, manifests, leakage.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The model could not be built or initialised.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A loss refused its inputs.
    #[error(transparent)]
    Loss(#[from] LossError),
    /// Checkpoint or log files.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Teacher and student do not match.
    #[error(transparent)]
    Teacher(#[from] TeacherMismatch),
    /// The optimiser state does not fit.
    #[error(transparent)]
    Optim(#[from] OptimStateError),
    /// The splits file could not be read.
    #[error(transparent)]
    Splits(#[from] nrseg_schemas::splits::SplitsError),
    /// A setting that cannot be used.
    #[error("{0}")]
    Setting(String),
    /// libtorch refused an operation on the batch's tensors.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The loss became NaN or infinite (on this process, or on one rank of a data-parallel run).
    #[error("the loss is not finite at iteration {iteration}: {loss}{}", on_ranks(*ranks))]
    NonFinite {
        /// The iteration.
        iteration: u64,
        /// The value (the mean over the ranks in a data-parallel run).
        loss: f64,
        /// On how many ranks of a data-parallel run (0 for a single process).
        ranks: usize,
    },
    /// A parameter or optimizer state became NaN or infinite (a learning rate or weight that
    /// the loss survived but the update did not): nothing is saved.
    #[error(
        "`{tensor}` is not finite after iteration {iteration}: no checkpoint is written (lower --lr or the loss \
         weights)"
    )]
    NonFiniteTensor {
        /// The iteration just done.
        iteration: u64,
        /// The first tensor found, by its checkpoint name.
        tensor: String,
    },
    /// The process group or a collective failed (a rank that is gone, the timeout).
    #[error(transparent)]
    Dist(#[from] nrseg_dist::DistError),
    /// Other ranks of a data-parallel run failed at a step this rank got through.
    #[error("rank {rank} of {world_size}: {what} failed on rank{} {}; their own errors say why", if ranks.len() == 1 { "" } else { "s" }, ranks.iter().map(ToString::to_string).collect::<Vec<_>>().join(", "))]
    Peer {
        /// This process's rank.
        rank: usize,
        /// The world size.
        world_size: usize,
        /// The ranks that failed.
        ranks: Vec<usize>,
        /// What they were doing.
        what: &'static str,
    },
    /// The run directory cannot be used.
    #[error(transparent)]
    RunDir(#[from] crate::run_dir::RunDirError),
}

/// `" on N of the ranks"` for a data-parallel run's non-finite loss, nothing otherwise.
fn on_ranks(ranks: usize) -> String {
    if ranks == 0 {
        String::new()
    } else {
        format!(" (non-finite on {ranks} rank{})", if ranks == 1 { "" } else { "s" })
    }
}

/// Checks that `t` has rank 4 (`[B, C, H, W]`) and returns its shape.
pub(crate) fn expect_bchw(what: &'static str, t: &tch::Tensor) -> Result<[i64; 4], LossError> {
    let size = t.size();
    <[i64; 4]>::try_from(size.as_slice()).map_err(|_| LossError::Shape {
        what,
        expected: "[B, C, H, W]".to_owned(),
        actual: size,
    })
}

/// Checks that `t` has exactly the shape `expected`.
pub(crate) fn expect_shape(what: &'static str, t: &tch::Tensor, expected: &[i64]) -> Result<(), LossError> {
    let size = t.size();
    if size == expected {
        Ok(())
    } else {
        Err(LossError::Shape { what, expected: format!("{expected:?}"), actual: size })
    }
}
