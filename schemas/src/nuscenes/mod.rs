//! The nuScenes dataset on disk: the 13 JSON tables of `<dataroot>/<version>/` and the camera
//! channel names. See FACTS.md sections 1 and 3 for the conventions these types follow.

pub mod records;

/// The six camera channels in the nuScenes devkit's order.
pub const CAMERAS: [&str; 6] =
    ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"];

/// The channel whose key frame defines the BEV frame of a sample.
pub const LIDAR_TOP: &str = "LIDAR_TOP";

/// The table files every nuScenes version directory holds, without the `.json` extension.
pub const TABLES: [&str; 13] = [
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
];

pub mod checks;
pub mod index;
pub mod table_io;
