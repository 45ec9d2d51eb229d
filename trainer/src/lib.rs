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

pub mod device;
mod error;
pub mod heads;
pub mod hlse;
pub mod label_stats;
pub mod loss;

pub use error::LossError;

/// The 6 BEV classes of NRSeg / LSS on nuScenes, in channel order (FACTS.md section 2).
pub const BEV_CLASSES: [&str; 6] = ["drivable", "ped_crossing", "walkway", "stop_line", "carpark", "divider"];
