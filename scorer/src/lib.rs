//! PGCM: the Perspective-Geometry Consistency Metric of NRSeg.
//!
//! Projects nuScenes BEV labels and 3D boxes into each camera, segments world-model images with
//! Mask2Former through ONNX Runtime and scores each frame with R = mean over cameras of
//! IoU(M_r, M_s). The geometry modules are shared with the trainer; nothing here links libtorch.

pub mod bars;
pub mod bev;
pub mod consistency;
pub mod drift;
pub mod filter;
pub mod frame;
pub mod geometry;
pub mod inspect;
pub mod io;
pub mod jpeg;
pub mod label_source;
pub mod masks;
pub mod objects;
pub mod overlay;
pub mod pipeline;
pub mod real_cache;
pub mod reference;
pub mod report;
pub mod runtime;
pub mod score;
pub mod segment;
pub mod summary;
pub mod world;
pub mod world_geometry;
pub mod world_inspect;
