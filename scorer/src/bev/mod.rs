//! BEV labels in the LSS / NRSeg convention (FACTS.md section 2).
//!
//! A sample's labels are rasterized from the map expansion in the yaw-only ego frame of its
//! LIDAR_TOP key frame. Classes overlap (a divider lies on drivable area), so each cell holds a
//! bit per class rather than one class id.

pub mod devkit;
pub mod grid;
pub mod labels;
pub mod local_map;
pub mod map;
pub mod precomputed;
pub mod raster;
pub mod vector;

pub use grid::BevGrid;
pub use labels::{BevClass, BevLabels, DrivableSource, LabelSettings, RasterRule};
