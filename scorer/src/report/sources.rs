//! The manifests a report is built from, with the settings each was scored under: the world's
//! layout (where its images are), the reference settings (how M_r was built) and the score
//! settings (scoring size, where M_s came from), all read back from the `pgcm.*` metadata.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, ManifestRow};

use super::ReportError;
use crate::pipeline::stages::ScoreSettings;
use crate::reference::ReferenceSettings;
use crate::world::World;

/// One manifest (a file or a shard directory) as given on the command line.
#[derive(Debug, Clone)]
pub struct Source {
    /// The path given.
    pub path: PathBuf,
    /// Its `pgcm.*` metadata (of its first file).
    pub metadata: BTreeMap<String, String>,
}

/// What drawing a source's frames needs; read only when the gallery shows one of its frames.
#[derive(Debug, Clone)]
pub struct DrawSettings {
    /// The world, its root checked (or relocated under the dataroot).
    pub world: World,
    /// How M_r was built.
    pub reference: ReferenceSettings,
    /// Scoring size and segmentation source.
    pub score: ScoreSettings,
    /// The ONNX model recorded in `pgcm.model`, if the run used one.
    pub model: Option<PathBuf>,
}

/// Reads one manifest; returns its rows separately so all sources' rows can be concatenated.
/// `dedupe` keeps the first of repeated frames inside it instead of refusing them.
pub fn read(path: &Path, dedupe: bool) -> Result<(Source, Vec<ManifestRow>), ReportError> {
    let duplicates = if dedupe { manifest::Duplicates::KeepFirst } else { manifest::Duplicates::Refuse };
    let m = manifest::read_all_with(&[path.to_path_buf()], duplicates)?;
    Ok((Source { path: path.to_path_buf(), metadata: m.metadata }, m.rows))
}

impl Source {
    fn json<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, ReportError> {
        let meta = |reason: String| ReportError::Metadata { path: self.path.clone(), key: key.to_owned(), reason };
        let value = self.metadata.get(key).ok_or_else(|| meta("is missing (was it written by pgcm-score?)".into()))?;
        serde_json::from_str(value).map_err(|e| meta(format!("is not what pgcm-score writes: {e}")))
    }

    /// The settings its frames are redrawn with. A world root recorded at scoring time that no
    /// longer exists (the dataset moved) is looked for at its default place under `dataroot`.
    pub fn draw_settings(&self, dataroot: &Path) -> Result<DrawSettings, ReportError> {
        let mut world: World = self.json("pgcm.world")?;
        if !world.root.is_dir() {
            let moved = World::default_root(dataroot, &world.name, &world.variant);
            if !moved.is_dir() {
                return Err(ReportError::WorldRoot { path: self.path.clone(), recorded: world.root, tried: moved });
            }
            world.root = moved;
        }
        Ok(DrawSettings {
            world,
            reference: self.json("pgcm.reference_settings")?,
            score: self.json("pgcm.score_settings")?,
            model: self.metadata.get("pgcm.model").map(PathBuf::from),
        })
    }
}
