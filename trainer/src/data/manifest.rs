//! Synthetic training frames from `pgcm-score` manifests (`docs/manifest.md`).
//!
//! Every `--manifest` (a Parquet file or a directory of shards) is one world model's output:
//! its `pgcm.world` metadata is the `pgcm::world::World` that was scored, whose image geometry
//! says how the stored images relate to the real camera. A row with `status = ok` and a score
//! `r` becomes a labelled frame: the six images named in the row (paths as written by
//! `pgcm-score`, relative to the working directory when relative), the BEV labels of its real
//! sample, and its `R`. Rows under `--min-r` are dropped; failed rows and rows without a score
//! are counted and skipped.
//!
//! The same sample scored in several worlds is one frame with several alternatives; each time
//! the frame is drawn, one alternative is picked uniformly at random (NRSeg's mixing of world
//! models: "randomly selects each frame from any available world model").

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::Token;
use nrseg_schemas::manifest::{self as schema, STATUS_OK};
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::world::{ImageGeometry, World};
use serde::Serialize;

use super::DataError;

/// One world (model and variant) that frames come from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyntheticWorld {
    /// The world model's name.
    pub name: String,
    /// Its variant (`night`, ...), empty for the default generation.
    pub variant: String,
    /// How its images relate to the real camera.
    pub geometry: ImageGeometry,
    /// The manifest(s) it was read from.
    pub manifests: Vec<PathBuf>,
}

impl SyntheticWorld {
    /// `name` or `name-variant`, for logs.
    pub fn label(&self) -> String {
        if self.variant.is_empty() { self.name.clone() } else { format!("{}-{}", self.name, self.variant) }
    }
}

/// One world's rendering of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticChoice {
    /// Index into [`SyntheticSet::worlds`].
    pub world: usize,
    /// Its PGCM score `R`.
    pub r: f64,
    /// The six images, in `CAMERAS` order.
    pub images: Vec<PathBuf>,
}

/// A sample with at least one synthetic rendering.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticFrame {
    /// The nuScenes sample.
    pub sample: Token,
    /// Its scene's name (for the leakage guard).
    pub scene: String,
    /// The worlds' renderings.
    pub choices: Vec<SyntheticChoice>,
}

/// Rows that did not become frames, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Dropped {
    /// `status = error`.
    pub failed: usize,
    /// `ok` but `r` is null (no camera could be scored).
    pub unscored: usize,
    /// `r < min_r`.
    pub below_min_r: usize,
}

/// All synthetic frames of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SyntheticSet {
    /// The worlds, in the order their manifests were given.
    pub worlds: Vec<SyntheticWorld>,
    /// The frames, in the order of first appearance.
    pub frames: Vec<SyntheticFrame>,
    /// Rows skipped.
    pub dropped: Dropped,
}

impl SyntheticSet {
    /// Reads the manifests, keeps `ok` rows with `r >= min_r`, and checks each row against
    /// `index` (its sample and the six key-frame sample_data tokens must be this dataset's).
    pub fn load(paths: &[PathBuf], min_r: f64, index: &NuScenesIndex) -> Result<Self, DataError> {
        let mut set = SyntheticSet::default();
        let mut frame_of: HashMap<Token, usize> = HashMap::new();
        for path in paths {
            let err = |reason: String| DataError::Manifest { path: path.clone(), reason };
            let manifest = schema::read_all(std::slice::from_ref(path)).map_err(|e| err(e.to_string()))?;
            let world_json = manifest
                .metadata
                .get("pgcm.world")
                .ok_or_else(|| err("no `pgcm.world` metadata (manifests come from pgcm-score)".to_owned()))?;
            let world: World = serde_json::from_str(world_json).map_err(|e| err(format!("`pgcm.world`: {e}")))?;
            let w = set.world_index(&world, path).map_err(err)?;
            for row in &manifest.rows {
                if (row.world.as_str(), row.variant.as_str()) != (world.name.as_str(), world.variant.as_str()) {
                    return Err(err(format!(
                        "row of sample {} is world `{}` variant `{}`, but the manifest's metadata says `{}` `{}`",
                        row.sample_token, row.world, row.variant, world.name, world.variant
                    )));
                }
                let r = match (row.status.as_str(), row.r) {
                    (STATUS_OK, Some(r)) => r,
                    (STATUS_OK, None) => {
                        set.dropped.unscored += 1;
                        continue;
                    }
                    _ => {
                        set.dropped.failed += 1;
                        continue;
                    }
                };
                if r < min_r {
                    set.dropped.below_min_r += 1;
                    continue;
                }
                let sample: Token = row.sample_token.parse().map_err(|e| err(format!("{e}")))?;
                let s = index.sample(sample).map_err(|e| err(format!("{e} (is the manifest from this dataset?)")))?;
                let scene = index.scene(s.scene_token).map_err(|e| err(e.to_string()))?.name.clone();
                if row.cameras.len() != CAMERAS.len() {
                    return Err(err(format!("sample {sample}: {} cameras, expected 6", row.cameras.len())));
                }
                for (channel, cam) in CAMERAS.iter().zip(&row.cameras) {
                    let sd = index.key_frame(sample, channel).map_err(|e| err(e.to_string()))?;
                    if cam.sample_data_token != sd.token.to_string() {
                        return Err(err(format!(
                            "sample {sample} {channel}: the row's sample_data {} is not the key frame {}",
                            cam.sample_data_token, sd.token
                        )));
                    }
                }
                let choice = SyntheticChoice {
                    world: w,
                    r,
                    images: row.cameras.iter().map(|c| PathBuf::from(&c.image)).collect(),
                };
                let f = *frame_of.entry(sample).or_insert_with(|| {
                    set.frames.push(SyntheticFrame { sample, scene, choices: Vec::new() });
                    set.frames.len() - 1
                });
                set.frames[f].choices.push(choice);
            }
        }
        Ok(set)
    }

    /// The index of `world` (by name and variant), adding it on first sight; the same world
    /// from two manifests must have the same geometry.
    fn world_index(&mut self, world: &World, manifest: &Path) -> Result<usize, String> {
        if let Some(i) = self.worlds.iter().position(|w| w.name == world.name && w.variant == world.variant) {
            if self.worlds[i].geometry != world.geometry {
                return Err(format!(
                    "world `{}` has image geometry {:?} here but {:?} in {}",
                    self.worlds[i].label(),
                    world.geometry,
                    self.worlds[i].geometry,
                    self.worlds[i].manifests[0].display()
                ));
            }
            self.worlds[i].manifests.push(manifest.to_path_buf());
            return Ok(i);
        }
        self.worlds.push(SyntheticWorld {
            name: world.name.clone(),
            variant: world.variant.clone(),
            geometry: world.geometry,
            manifests: vec![manifest.to_path_buf()],
        });
        Ok(self.worlds.len() - 1)
    }

    /// The number of (frame, world) renderings.
    pub fn renderings(&self) -> usize {
        self.frames.iter().map(|f| f.choices.len()).sum()
    }
}
