//! The reference side of PGCM for a whole dataset: the nuScenes index, the label sources and
//! the mask settings, producing each sample's geometry, labels and reference masks.

use std::path::{Path, PathBuf};

use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::{IndexError, NuScenesIndex};

use crate::bev::map::MapStore;
use crate::bev::{BevClass, BevLabels, LabelSettings};
use crate::drift::Offset;
use crate::frame::{CategoryFilter, FrameError, FrameGeometry};
use crate::geometry::camera::ImageTransform;
use crate::label_source::{LabelError, LabelSource};
use crate::masks::{CameraMasks, MaskSettings, Region, RoadLabels, camera_masks};

/// Errors opening the reference or building a sample's reference.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceError {
    /// The dataset could not be indexed (boxed: the index's errors are far larger than the
    /// others, and every `Result` carrying this one would pay for them).
    #[error(transparent)]
    Index(Box<IndexError>),
    /// The sample's geometry is incomplete.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// The sample's labels could not be produced.
    #[error(transparent)]
    Labels(#[from] LabelError),
    /// The precomputed label directory does not exist.
    #[error("precomputed label directory {0} does not exist")]
    MissingLabels(PathBuf),
}

impl From<IndexError> for ReferenceError {
    fn from(e: IndexError) -> Self {
        ReferenceError::Index(Box::new(e))
    }
}

/// Everything that defines the reference masks; recorded with every output.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceSettings {
    /// The BEV label grid (LSS: 200 x 200 at 0.5 m): written out, used for training, and its
    /// extent bounds M_o.
    pub bev: LabelSettings,
    /// Road classes and near plane.
    pub masks: MaskSettings,
    /// Which boxes occlude.
    pub boxes: CategoryFilter,
    /// Precomputed labels used for both grids instead of the map, if given.
    pub labels_dir: Option<PathBuf>,
}

impl ReferenceSettings {
    /// Checks settings read back from a file (`pgcm.reference_settings` of a manifest, a
    /// checkpoint's) against the bounds the flags that set them have, so a hand-edited grid of
    /// 1e9 cells or a cell size of 0 is refused before anything is allocated.
    ///
    /// ```
    /// use pgcm::reference::ReferenceSettings;
    /// let mut s = ReferenceSettings::default();
    /// assert!(s.check().is_ok());
    /// s.bev.grid.size = 1_000_000_000;
    /// assert!(s.check().unwrap_err().contains("cells a side"));
    /// ```
    pub fn check(&self) -> Result<(), String> {
        self.bev.check()?;
        self.masks.check()
    }
}

/// A dataset opened for reference masks.
#[derive(Debug)]
pub struct Reference {
    /// The nuScenes index.
    pub index: NuScenesIndex,
    /// Settings in force.
    pub settings: ReferenceSettings,
    labels: LabelSource,
}

impl Reference {
    /// Indexes `<dataroot>/<version>` and prepares the label sources.
    pub fn open(dataroot: &Path, version: &str, settings: ReferenceSettings) -> Result<Self, ReferenceError> {
        let index = NuScenesIndex::load(dataroot, version)?;
        let labels = match &settings.labels_dir {
            Some(dir) => {
                if !dir.is_dir() {
                    return Err(ReferenceError::MissingLabels(dir.clone()));
                }
                LabelSource::Precomputed { dir: dir.clone(), grid: settings.bev.grid }
            }
            None => LabelSource::Map { maps: MapStore::new(dataroot), settings: settings.bev },
        };
        Ok(Reference { index, settings, labels })
    }

    /// A sample's geometry.
    pub fn frame(&self, sample: Token) -> Result<FrameGeometry, ReferenceError> {
        Ok(FrameGeometry::from_index(&self.index, sample, &self.settings.boxes)?)
    }

    /// The sample's labels on the training grid.
    pub fn bev_labels(&self, frame: &FrameGeometry) -> Result<BevLabels, ReferenceError> {
        Ok(self.labels.labels(frame)?)
    }

    /// The sample's labels with the map moved by `offset` (a synthetic frame's estimated drift).
    pub fn bev_labels_moved(&self, frame: &FrameGeometry, offset: &Offset) -> Result<BevLabels, ReferenceError> {
        Ok(self.labels.labels_moved(frame, offset)?)
    }

    /// The sample's road, as M_o is computed from it.
    pub fn road_labels(&self, frame: &FrameGeometry) -> Result<RoadLabels, ReferenceError> {
        self.class_labels(frame, &self.settings.masks.road_classes)
    }

    /// The sample's labels of `classes`, in the form M_o is computed from (exact polygons from
    /// the map, the raster for precomputed labels): the walkway of the object consistency is
    /// projected by the same machinery as the road.
    pub fn class_labels(&self, frame: &FrameGeometry, classes: &[BevClass]) -> Result<RoadLabels, ReferenceError> {
        Ok(self.labels.road(frame, classes)?)
    }

    /// M_o, M_c, M_r of camera `cam` of `frame`, for an image whose pixels relate to the real
    /// camera's by `transform`.
    pub fn masks(
        &self,
        frame: &FrameGeometry,
        road: &RoadLabels,
        cam: usize,
        transform: &ImageTransform,
    ) -> CameraMasks {
        let view = &frame.cameras[cam];
        self.masks_in(frame, road, cam, transform, transform.valid_region(view.camera.width, view.camera.height))
    }

    /// [`masks`](Self::masks) with every pixel outside `region` in no mask (a world's padding
    /// band: `world_geometry::ImageGeometry::region`).
    pub fn masks_in(
        &self,
        frame: &FrameGeometry,
        road: &RoadLabels,
        cam: usize,
        transform: &ImageTransform,
        region: Region,
    ) -> CameraMasks {
        let camera = frame.cameras[cam].camera.transformed(transform);
        camera_masks(&camera, &frame.bev, road, &frame.boxes, &self.settings.masks, region)
    }
}
