//! One Rust type per nuScenes table record, with the devkit's field names.
//!
//! Quaternions are `[w, x, y, z]`, sizes `[width, length, height]`, translations metres in the
//! global frame (ego poses, annotations) or the ego frame (calibrated sensors). `prev` / `next`
//! links are `""` on disk at the end of a chain and `None` here. The same types serve the fixture
//! generator (writing) and the index (reading): fields a reader does not need are still typed so
//! that what is written is what the devkit expects.

use serde::{Deserialize, Serialize};

use crate::token::{Token, link};

/// `category.json`: annotation class names such as `vehicle.car`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Category {
    /// Record token.
    pub token: Token,
    /// Dotted class name, e.g. `human.pedestrian.adult`.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
}

/// `attribute.json`: properties such as `vehicle.moving`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attribute {
    /// Record token.
    pub token: Token,
    /// Dotted attribute name.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
}

/// `visibility.json`. Its tokens are the strings `"1"` to `"4"`, not hex tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Visibility {
    /// `"1"` (0-40 % visible) to `"4"` (80-100 %).
    pub token: String,
    /// The visible fraction as text, e.g. `v80-100`.
    pub level: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
}

/// `instance.json`: one tracked object across a scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Record token.
    pub token: Token,
    /// The object's category.
    pub category_token: Token,
    /// Number of annotations of this instance.
    pub nbr_annotations: u32,
    /// First annotation in time.
    pub first_annotation_token: Token,
    /// Last annotation in time.
    pub last_annotation_token: Token,
}

/// `sensor.json`: a sensor channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    /// Record token.
    pub token: Token,
    /// Channel name, e.g. `CAM_FRONT`, `LIDAR_TOP`.
    pub channel: String,
    /// `camera`, `lidar` or `radar`.
    pub modality: String,
}

/// `calibrated_sensor.json`: a sensor's pose in the ego frame and, for cameras, its intrinsics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibratedSensor {
    /// Record token.
    pub token: Token,
    /// The sensor this calibration belongs to.
    pub sensor_token: Token,
    /// Sensor origin in the ego frame, metres.
    pub translation: [f64; 3],
    /// Sensor-to-ego rotation quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// 3x3 pinhole matrix for cameras at the image's native resolution; empty for other sensors.
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `ego_pose.json`: the vehicle pose in the global (map) frame at one sensor timestamp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EgoPose {
    /// Record token.
    pub token: Token,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// Ego-to-global rotation quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// Ego origin in the global frame, metres (z is 0 in nuScenes).
    pub translation: [f64; 3],
}

/// `log.json`: one recording drive, which fixes the map location.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Log {
    /// Record token.
    pub token: Token,
    /// Name of the raw log file.
    #[serde(default)]
    pub logfile: String,
    /// Vehicle name.
    #[serde(default)]
    pub vehicle: String,
    /// `YYYY-MM-DD`.
    #[serde(default)]
    pub date_captured: String,
    /// Map location, e.g. `boston-seaport` or `singapore-onenorth`.
    pub location: String,
}

/// `scene.json`: a 20 s sequence of samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Record token.
    pub token: Token,
    /// The drive this scene was cut from.
    pub log_token: Token,
    /// Number of key-frame samples.
    pub nbr_samples: u32,
    /// First sample in time.
    pub first_sample_token: Token,
    /// Last sample in time.
    pub last_sample_token: Token,
    /// `scene-0001` style name, the key of the published split lists.
    pub name: String,
    /// Free text; the domain splits read "night" and "rain" from it.
    #[serde(default)]
    pub description: String,
}

/// `sample.json`: one annotated key frame (2 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Record token.
    pub token: Token,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// Previous sample in the scene.
    #[serde(with = "link")]
    pub prev: Option<Token>,
    /// Next sample in the scene.
    #[serde(with = "link")]
    pub next: Option<Token>,
    /// The scene this sample belongs to.
    pub scene_token: Token,
}

/// `sample_data.json`: one sensor reading (an image file, a point cloud).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleData {
    /// Record token.
    pub token: Token,
    /// The sample this reading is closest to.
    pub sample_token: Token,
    /// Ego pose at this reading's timestamp.
    pub ego_pose_token: Token,
    /// Calibration of the sensor that took it.
    pub calibrated_sensor_token: Token,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// `jpg`, `pcd`, ...
    pub fileformat: String,
    /// Whether this reading is the key frame of its sample.
    pub is_key_frame: bool,
    /// Image height in pixels (0 for non-images).
    pub height: u32,
    /// Image width in pixels (0 for non-images).
    pub width: u32,
    /// Path relative to the dataroot, e.g. `samples/CAM_FRONT/<name>.jpg`.
    pub filename: String,
    /// Previous reading of the same sensor.
    #[serde(with = "link")]
    pub prev: Option<Token>,
    /// Next reading of the same sensor.
    #[serde(with = "link")]
    pub next: Option<Token>,
}

/// `sample_annotation.json`: one 3D box of one instance at one sample, global frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleAnnotation {
    /// Record token.
    pub token: Token,
    /// The sample the box is annotated in.
    pub sample_token: Token,
    /// The tracked object.
    pub instance_token: Token,
    /// `"1"` to `"4"`, see [`Visibility`].
    #[serde(default)]
    pub visibility_token: String,
    /// Attributes such as `vehicle.parked`.
    #[serde(default)]
    pub attribute_tokens: Vec<Token>,
    /// Box centre, global frame, metres.
    pub translation: [f64; 3],
    /// `[width, length, height]`, metres.
    pub size: [f64; 3],
    /// Box-to-global rotation quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// Previous annotation of the instance.
    #[serde(with = "link")]
    pub prev: Option<Token>,
    /// Next annotation of the instance.
    #[serde(with = "link")]
    pub next: Option<Token>,
    /// Lidar points inside the box.
    #[serde(default)]
    pub num_lidar_pts: u32,
    /// Radar points inside the box.
    #[serde(default)]
    pub num_radar_pts: u32,
}

/// `map.json`: the semantic-prior raster of a set of logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Map {
    /// Record token.
    pub token: Token,
    /// The logs recorded on this map.
    pub log_tokens: Vec<Token>,
    /// `semantic_prior`.
    #[serde(default)]
    pub category: String,
    /// `maps/<hash>.png`, relative to the dataroot.
    pub filename: String,
}
