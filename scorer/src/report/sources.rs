//! The manifests a report is built from, with the settings each was scored under: the world's
//! layout (where its images are), the reference settings (how M_r was built) and the score
//! settings (scoring size, where M_s came from), all read back from the `pgcm.*` metadata.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, ManifestRow};

use super::ReportError;
use super::drift::Searched;
use crate::drift::DriftSettings;
use crate::pipeline::stages::ScoreSettings;
use crate::reference::ReferenceSettings;
use crate::world::{World, worlds_from_metadata};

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
    /// The worlds (one per variant the run scored), roots checked (or relocated under the
    /// dataroot).
    pub worlds: Vec<World>,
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

impl DrawSettings {
    /// The world a row of this manifest was scored from.
    pub fn world_of(&self, row: &ManifestRow) -> Option<&World> {
        self.worlds.iter().find(|w| w.name == row.world && w.variant == row.variant)
    }
}

impl Source {
    fn json<T>(&self, key: &str, parse: impl FnOnce(&str) -> serde_json::Result<T>) -> Result<T, ReportError> {
        let meta = |reason: String| ReportError::Metadata { path: self.path.clone(), key: key.to_owned(), reason };
        let value = self.metadata.get(key).ok_or_else(|| meta("is missing (was it written by pgcm-score?)".into()))?;
        parse(value).map_err(|e| meta(format!("is not what pgcm-score writes: {e}")))
    }

    /// The drift search range its run recorded in `pgcm.score_settings` (`--drift`), if any.
    /// Read on its own and leniently: the drift histograms only need the range, and a manifest
    /// whose other settings no longer parse still has its histograms (binned over the values).
    pub fn searched(&self) -> Option<Searched> {
        #[derive(serde::Deserialize)]
        struct Recorded {
            drift: Option<DriftSettings>,
        }
        let recorded: Recorded = serde_json::from_str(self.metadata.get("pgcm.score_settings")?).ok()?;
        recorded.drift.map(|d| Searched { metres: d.range_m, degrees: d.range_deg })
    }

    /// The settings its frames are redrawn with. A world root recorded at scoring time that no
    /// longer exists (the dataset moved) is looked for at its default place under `dataroot`.
    pub fn draw_settings(&self, dataroot: &Path) -> Result<DrawSettings, ReportError> {
        let mut worlds = self.json("pgcm.world", worlds_from_metadata)?;
        for world in &mut worlds {
            if !world.root.is_dir() {
                let moved = World::default_root(dataroot, &world.name, &world.variant);
                if !moved.is_dir() {
                    let recorded = world.root.clone();
                    return Err(ReportError::WorldRoot { path: self.path.clone(), recorded, tried: moved });
                }
                world.root = moved;
            }
        }
        let mut score: ScoreSettings = self.json("pgcm.score_settings", |v| serde_json::from_str(v))?;
        // The gallery redraws the synthetic side only; r_real stays the manifest's.
        score.real = None;
        Ok(DrawSettings {
            worlds,
            reference: self.json("pgcm.reference_settings", |v| serde_json::from_str(v))?,
            score,
            model: self.metadata.get("pgcm.model").map(PathBuf::from),
        })
    }
}
