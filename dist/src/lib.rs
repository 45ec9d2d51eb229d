//! Data-parallel training for tch through PyTorch's own c10d: the process groups that
//! torch.distributed builds (TCPStore rendezvous, Gloo on CPUs, NCCL between GPUs), started the
//! way torchrun and Slurm start PyTorch jobs.
//!
//! - [`DistEnv`]: rank, world size, local rank and the rendezvous address from torchrun's or
//!   Slurm's variables ([`mod@env`]).
//! - [`ProcessGroup`]: `all_reduce`, `broadcast` and `barrier` of tch tensors in place, with
//!   errors that name the variable, the timeout or the rank that is gone ([`group`]).
//! - [`GradAverager`], [`BufferAverager`] and [`broadcast_variables`]: the bucketed averages of
//!   a `VarStore`'s gradients and of its buffers, and the broadcast of its parameters and
//!   buffers from rank 0 ([`vars`]).
//! - [`Shard`]: which slots of the global batch, and which block of a list, a rank reads
//!   ([`shard`]).
//! - [`launch::launch`]: N local processes with torchrun's variables (`nrseg-train launch`).
//!
//! libtorch ships c10d inside `libtorch_cpu` (Gloo, TCPStore) and `libtorch_cuda` (NCCL); a
//! small C++ shim (`shim/c10d_shim.cpp`, built by `build.rs` against the same torch that
//! torch-sys links) puts a C interface in front of it, and `ffi` is the crate's only unsafe
//! code. See docs/architecture.md for why the shim compiles ProcessGroupGloo.hpp against
//! stand-in gloo headers and how that is checked.

pub mod env;
mod error;
mod ffi;
pub mod group;
pub mod launch;
pub mod shard;
pub mod vars;

pub use env::{DistEnv, EnvError, Launcher};
pub use error::DistError;
pub use group::{Backend, DEFAULT_TIMEOUT, ProcessGroup, ReduceOp, Work};
pub use shard::{Shard, ShardError};
pub use vars::{BufferAverager, DEFAULT_BUCKET_BYTES, GradAverager, broadcast_tensors, broadcast_variables};
