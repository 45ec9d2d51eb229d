//! PGCM: the Perspective-Geometry Consistency Metric of NRSeg.
//!
//! Projects nuScenes BEV labels and 3D boxes into each camera, segments world-model images with
//! Mask2Former through ONNX Runtime and scores each frame with R = mean over cameras of
//! IoU(M_r, M_s). The geometry modules are shared with the trainer; nothing here links libtorch.
//!
//! Features (`Cargo.toml`): without any, the crate is the shared part, geometry, BEV labels,
//! reference masks, scores, world adapters and manifest filtering, which is all the trainer
//! builds; `clap` derives `clap::ValueEnum` on the setting enums; `onnx` adds Mask2Former
//! inference through ONNX Runtime and the scoring pipeline; `report` the HTML report; `cli`
//! (the default) all of it and `pgcm-score`.

pub mod bars;
pub mod bev;
pub mod consistency;
pub mod drift;
pub mod filter;
pub mod frame;
pub mod geometry;
#[cfg(feature = "onnx")]
pub mod inspect;
pub mod io;
pub mod jpeg;
pub mod label_source;
pub mod masks;
pub mod objects;
pub mod overlay;
#[cfg(feature = "onnx")]
pub mod pipeline;
#[cfg(feature = "onnx")]
pub mod real_cache;
pub mod reference;
#[cfg(feature = "report")]
pub mod report;
#[cfg(feature = "onnx")]
pub mod runtime;
pub mod score;
#[cfg(feature = "onnx")]
pub mod segment;
pub mod summary;
pub mod world;
pub mod world_geometry;
pub mod world_inspect;
