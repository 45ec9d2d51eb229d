//! Training and evaluation data: nuScenes frames (through the scorer's index, geometry and BEV
//! labels), world-model frames from PGCM manifests, the tasks' scene splits, augmentation and
//! the parallel loader.
//!
//! - [`splits`]: supervised / UDA / SSL frame lists and the leakage guard.
//! - [`manifest`]: synthetic frames joined from `pgcm-score` manifests, with their `R`.
//! - [`augment`]: resize, crop, flip, rotation and colour jitter with consistent intrinsics.
//! - [`views`]: which view the student, the teacher and the evaluation see.
//! - [`lidar`]: LiDAR depth targets of a key frame, per camera as the network sees it.
//! - [`sample`]: one frame's images, camera geometry and labels as plain vectors.
//! - [`perspective`]: the perspective head's labels, projected or from Mask2Former masks.
//! - [`loader`]: worker threads and a bounded prefetch queue, batches in iteration order.
//! - [`stream`]: batches of streams through consecutive samples, for temporal fusion.
//! - [`rng`]: the seeded random streams every batch is a function of.

pub mod augment;
pub mod lidar;
pub mod loader;
pub mod manifest;
pub mod perspective;
pub mod rng;
pub mod sample;
pub mod sampler;
pub mod splits;
pub mod stream;
pub mod views;

use std::path::PathBuf;

use nrseg_schemas::Token;
use pgcm::reference::{Reference, ReferenceError};

use lidar::DepthTargetSettings;
use manifest::SyntheticSet;
use sample::CameraPose;
use views::Views;

/// Errors of the data pipeline.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset's geometry or labels could not be produced.
    #[error(transparent)]
    Reference(#[from] ReferenceError),
    /// An image could not be read or decoded.
    #[error("{path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// A manifest could not be used.
    #[error("manifest {path}: {reason}")]
    Manifest {
        /// The file or directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A split or task that cannot be built on this dataset.
    #[error("{0}")]
    Split(String),
    /// Synthetic frames come from scenes of the evaluation split.
    #[error(
        "leakage: {count} synthetic frame(s) come from {} scene(s) of the evaluation split `{split}`: {}; \
         drop them from the manifests (pgcm-score filter --exclude-scene {}), or pass --protocol paper (the \
         paper's overlap with the val scenes) or --allow-leakage",
        scenes.len(),
        scenes.join(", "),
        scenes.join(",")
    )]
    Leakage {
        /// The evaluation split.
        split: String,
        /// The overlapping scene names, sorted.
        scenes: Vec<String>,
        /// Synthetic frames in those scenes.
        count: usize,
    },
    /// Data settings that cannot work together.
    #[error("{0}")]
    Setting(String),
    /// The loader's worker threads stopped.
    #[error("the data loader stopped: {0}")]
    Loader(String),
}

/// Where a frame's six images come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageChoice {
    /// The real nuScenes images (`R = 1`).
    Real,
    /// Synthetic frame `frame` of the [`SyntheticSet`], world alternative `choice`.
    Synthetic {
        /// Index into [`SyntheticSet::frames`].
        frame: usize,
        /// Index into that frame's `choices`.
        choice: usize,
    },
}

/// How a frame is augmented.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Augment {
    /// Random views, drawn from the stream with this seed.
    Train(u64),
    /// The fixed evaluation view.
    Eval,
}

/// One frame of a batch, fully determined: what [`sample::prepare`] turns into tensors' data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FramePlan {
    /// The nuScenes sample.
    pub sample: Token,
    /// Its images.
    pub images: ImageChoice,
    /// Whether its BEV labels are loaded (unlabelled target frames have none).
    pub labelled: bool,
    /// The student's augmentation.
    pub augment: Augment,
    /// Also prepare the teacher's view ([`Views::teacher`]) of the same images.
    pub teacher_view: bool,
    /// Streaming: the sample before this one in its stream (`None`: the stream starts here).
    pub previous: Option<Token>,
}

/// A batch: labelled source frames and, for mean-teacher tasks, unlabelled target frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchPlan {
    /// The iteration (or evaluation batch) this is.
    pub index: u64,
    /// Labelled frames (real or synthetic).
    pub source: Vec<FramePlan>,
    /// Unlabelled frames.
    pub target: Vec<FramePlan>,
}

/// Everything a worker needs to turn a [`FramePlan`] into data; shared between threads.
#[derive(Debug)]
pub struct Dataset {
    /// The nuScenes index, geometry and BEV labels.
    pub reference: Reference,
    /// Synthetic frames from the manifests.
    pub synthetic: SyntheticSet,
    /// The network input size `(W, H)`, pixels.
    pub input_size: (u32, u32),
    /// Feature stride of the perspective labels to prepare (`None`: no perspective head).
    pub pv_stride: Option<u32>,
    /// Template of precomputed Mask2Former trainId maps ([`perspective::mask_path`]): of the
    /// real images under `projected` labels (used where a file exists), of every image under
    /// `masks`.
    pub pv_masks: Option<String>,
    /// The perspective head's label set.
    pub pv_labels: perspective::PvLabelSource,
    /// The training augmentation and the fixed views.
    pub views: Views,
    /// Which pose places the cameras in the BEV frame.
    pub camera_pose: CameraPose,
    /// LiDAR depth targets of the labelled frames (`None`: none are prepared).
    pub depth: Option<DepthTargetSettings>,
}

/// Decodes an image file read under the scorer's bound on image files
/// ([`pgcm::jpeg::MAX_FILE_BYTES`]), counting the bytes read: a link to a kernel pseudo-file
/// (`/proc/self/pagemap` records 0 bytes and never ends) is refused after one byte, and the
/// decoder keeps the `image` crate's default allocation limits.
pub fn decode_image(path: &std::path::Path) -> Result<image::DynamicImage, DataError> {
    let image_error = |reason: String| DataError::Image { path: path.to_path_buf(), reason };
    let bytes = nrseg_schemas::limits::read_bounded(path, pgcm::jpeg::MAX_FILE_BYTES)
        .map_err(|e| image_error(e.to_string()))?;
    image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| image_error(e.to_string()))?
        .decode()
        .map_err(|e| image_error(e.to_string()))
}
