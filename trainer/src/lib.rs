//! NRSeg: noise-resilient BEV semantic segmentation on libtorch (`tch`).
//!
//! The losses and heads are a library for any BEV model; `nrseg-train` trains Lift-Splat-Shoot
//! with them on nuScenes plus world-model frames weighted by their PGCM score.
//!
//! - [`loss`]: PGCM-weighted Dice ([`loss::DiceLoss`]) and the HLSE evidential loss
//!   ([`loss::HlseLoss`]) with its KL annealing.
//! - [`heads`]: the BiDPP multinomial and Dirichlet heads on a shared BEV feature map.
//! - [`hlse`]: the clusters of mutually exclusive classes, and the per-class probability,
//!   uncertainty and fused maps the evaluation reads.
//! - [`label_stats`]: how often BEV classes overlap in a dataset, to choose the clusters.
//! - [`model`]: Lift-Splat-Shoot (EfficientNet trunk, lift, voxel pooling, BEV encoder) with
//!   the BiDPP heads.
//! - [`data`]: nuScenes and world-model frames, splits, augmentation, the parallel loader.
//! - [`settings`]: what defines a run ([`settings::TrainSettings`], the paper's and the
//!   release's recipes), read by the loop, the checkpoints, the evaluation and the binary.
//! - [`train`], [`step`], [`objective`]: the training loop, one step (forward passes and the
//!   gradient step), and the loss of a step term by term.
//! - [`teacher`], [`optim`], [`schedule`]: the mean teacher, AdamW with clipping, and the
//!   learning-rate, `β` and EMA schedules.
//! - [`eval`], [`checkpoint`], [`log`]: IoU evaluation, resumable checkpoints, JSON-lines logs.
//! - [`run_dir`]: one run per `--out` directory (`--resume`, `--overwrite`).
//! - [`parallel`]: data-parallel training and evaluation under torchrun, Slurm or
//!   `nrseg-train launch` (the hooks around `nrseg-dist`'s process groups).
//!
//! The BEV classes and their channel order are `pgcm::bev::BevClass::ALL` (drivable,
//! ped_crossing, walkway, stop_line, carpark, divider): the labels come from the scorer, so the
//! order is defined once, there.

pub mod checkpoint;
pub mod data;
pub mod device;
mod error;
pub mod eval;
pub mod heads;
pub mod hlse;
pub mod label_stats;
pub mod log;
pub mod loss;
pub mod model;
pub mod objective;
pub mod optim;
pub mod parallel;
pub mod run_dir;
pub mod schedule;
pub mod settings;
pub mod step;
pub mod teacher;
pub mod train;

pub use error::{LossError, TrainError};
