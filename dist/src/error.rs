//! The errors of process groups and of the collectives over a model's variables.

use std::time::Duration;

use thiserror::Error;

use crate::env::EnvError;
use crate::group::Backend;

/// A process group that could not be made, or a collective that failed.
#[derive(Debug, Error)]
pub enum DistError {
    /// The launch environment is incomplete or wrong.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The backend cannot run here.
    #[error("--dist-backend {backend}: {reason}")]
    Backend {
        /// The backend asked for.
        backend: Backend,
        /// Why it cannot run.
        reason: String,
    },
    /// Not every rank arrived at the rendezvous within the timeout.
    #[error(
        "rank {rank} of {world_size}: not every rank arrived at the rendezvous on {master} within {}s ({detail})",
        timeout.as_secs_f64()
    )]
    PeerTimeout {
        /// This process's rank.
        rank: usize,
        /// The world size the job was started with.
        world_size: usize,
        /// The rendezvous store's address.
        master: String,
        /// The timeout that ran out.
        timeout: Duration,
        /// c10d's message.
        detail: String,
    },
    /// The rendezvous failed for another reason (an address that does not resolve, a port in use).
    #[error("rank {rank} of {world_size}: the rendezvous on {master} failed: {detail}")]
    Rendezvous {
        /// This process's rank.
        rank: usize,
        /// The world size.
        world_size: usize,
        /// The rendezvous store's address.
        master: String,
        /// c10d's message.
        detail: String,
    },
    /// A collective failed because other ranks failed or are gone.
    #[error("rank {rank} of {world_size}: {op} failed: {culprit} (c10d: {detail})")]
    Collective {
        /// This process's rank.
        rank: usize,
        /// The world size.
        world_size: usize,
        /// The collective.
        op: &'static str,
        /// Who is to blame, as far as the roll call after the failure found out.
        culprit: String,
        /// The ranks that did not answer the roll call (dead, killed or hung).
        missing: Vec<usize>,
        /// c10d's message.
        detail: String,
    },
    /// A collective refused this rank's arguments (a tensor on the wrong device, a dtype the
    /// backend cannot reduce); the other ranks are told through the store.
    #[error("rank {rank}: {op} refused its input: {detail}")]
    Refused {
        /// This process's rank.
        rank: usize,
        /// The collective.
        op: &'static str,
        /// c10d's message.
        detail: String,
    },
    /// The ranks' models differ, so their variables cannot be averaged or broadcast.
    #[error("rank {rank}: the model's variables differ from rank 0's ({detail})")]
    ModelMismatch {
        /// This process's rank.
        rank: usize,
        /// What this rank has.
        detail: String,
    },
    /// A variable has a gradient on some ranks and none on others.
    #[error(
        "variable {name} has a gradient on {with} of {world_size} ranks only: every rank must use it in each step, or none"
    )]
    PartialGradient {
        /// The variable's name in the VarStore.
        name: String,
        /// On how many ranks it had a gradient.
        with: usize,
        /// The world size.
        world_size: usize,
    },
    /// The c10d library does not match the headers the shim was built with.
    #[error("nrseg-dist's c10d shim: {0}")]
    Shim(String),
    /// A tensor operation around a collective failed.
    #[error(transparent)]
    Tensor(#[from] tch::TchError),
}
