//! Where a sample's BEV labels come from: rasterized from the map expansion (the default), or
//! read from a directory of precomputed rasters for teams whose pipeline already caches them.
//! The scorer projects these labels; the trainer supervises with them.

use std::path::PathBuf;
use std::sync::Arc;

use crate::bev::map::{MapError, MapStore};
use crate::bev::precomputed::{self, PrecomputedError};
use crate::bev::raster::rasterize_labels;
use crate::bev::vector::RoadPolygons;
use crate::bev::{BevClass, BevGrid, BevLabels, LabelSettings};
use crate::drift::{Offset, moved_labels};
use crate::frame::FrameGeometry;
use crate::masks::RoadLabels;

/// Errors producing a sample's labels.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The map could not be loaded.
    #[error(transparent)]
    Map(#[from] Arc<MapError>),
    /// The cached raster could not be read.
    #[error(transparent)]
    Precomputed(#[from] PrecomputedError),
}

/// A source of BEV labels.
#[derive(Debug)]
pub enum LabelSource {
    /// Rasterize from `<dataroot>/maps/expansion/<location>.json`.
    Map {
        /// Loaded maps.
        maps: MapStore,
        /// Grid and class definitions.
        settings: LabelSettings,
    },
    /// Read `<dir>/<sample_token>.npy` or `.png` (layout in [`precomputed`]).
    Precomputed {
        /// The directory.
        dir: PathBuf,
        /// The grid the files are on.
        grid: BevGrid,
    },
}

impl LabelSource {
    /// The grid this source produces.
    pub fn grid(&self) -> BevGrid {
        match self {
            LabelSource::Map { settings, .. } => settings.grid,
            LabelSource::Precomputed { grid, .. } => *grid,
        }
    }

    /// The labels of a sample.
    pub fn labels(&self, frame: &FrameGeometry) -> Result<BevLabels, LabelError> {
        match self {
            LabelSource::Map { maps, settings } => {
                let map = maps.get(&frame.location)?;
                Ok(rasterize_labels(&map, &frame.bev, settings))
            }
            LabelSource::Precomputed { dir, grid } => Ok(precomputed::read(dir, &frame.sample.to_string(), *grid)?),
        }
    }

    /// The labels of a sample whose map a world model drew moved by `offset` (`nrseg-train
    /// --realign`): rasterised from the map in the moved frame, or a precomputed raster
    /// resampled by nearest cell.
    pub fn labels_moved(&self, frame: &FrameGeometry, offset: &Offset) -> Result<BevLabels, LabelError> {
        match self {
            LabelSource::Map { maps, settings } => {
                let map = maps.get(&frame.location)?;
                Ok(rasterize_labels(&map, &offset.moved_frame(&frame.bev), settings))
            }
            LabelSource::Precomputed { .. } => Ok(moved_labels(&self.labels(frame)?, offset)),
        }
    }

    /// What M_o is computed from: the exact road polygons when the map is the source (clipped
    /// to the label range), the raster otherwise.
    pub fn road(&self, frame: &FrameGeometry, classes: &[BevClass]) -> Result<RoadLabels, LabelError> {
        match self {
            LabelSource::Map { maps, settings } => {
                let map = maps.get(&frame.location)?;
                let width = settings.divider_width_cells * settings.grid.resolution;
                Ok(RoadLabels::Vector(RoadPolygons::from_map(
                    &map,
                    &frame.bev,
                    &settings.grid,
                    classes,
                    settings.drivable,
                    width,
                )))
            }
            LabelSource::Precomputed { .. } => {
                let road_bits = classes.iter().fold(0, |b, c| b | c.bit());
                Ok(RoadLabels::Raster { labels: self.labels(frame)?, road_bits })
            }
        }
    }
}
