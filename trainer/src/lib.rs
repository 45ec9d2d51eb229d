//! NRSeg: noise-resilient BEV semantic segmentation on libtorch (`tch`).
//!
//! The losses and heads are a library for any BEV model; `nrseg-train` trains Lift-Splat-Shoot
//! with them on nuScenes plus world-model frames weighted by their PGCM score.

pub mod device;
