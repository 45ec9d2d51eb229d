//! The manifests a report is built from, with the settings each was scored under: the world's
//! layout (where its images are), the reference settings (how M_r was built) and the score
//! settings (scoring size, where M_s came from), all read back from the `pgcm.*` metadata.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, ManifestRow};
use nrseg_schemas::roots::{PATHS_KEY, Rebase, RecordedPaths, resolve_dir, resolve_file};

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
    /// The ONNX model recorded in `pgcm.model`, if the run used one, found as the world roots
    /// are (or why it cannot be).
    pub model: Option<Result<PathBuf, nrseg_schemas::roots::RootError>>,
}

/// Reads one manifest; returns its rows separately so all sources' rows can be concatenated.
/// `dedupe` keeps the first of repeated frames inside it instead of refusing them;
/// `allow_invalid` drops rows with values no scorer writes instead of refusing the manifest.
pub fn read(path: &Path, dedupe: bool, allow_invalid: bool) -> Result<(Source, Vec<ManifestRow>), ReportError> {
    let options = manifest::ReadOptions {
        duplicates: if dedupe { manifest::Duplicates::KeepFirst } else { manifest::Duplicates::Refuse },
        invalid: if allow_invalid { manifest::InvalidRows::Drop } else { manifest::InvalidRows::Refuse },
    };
    let m = manifest::read_many(&[path.to_path_buf()], &options)?;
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

    /// Whether another writer re-saved it without its `pgcm.*` metadata.
    pub fn metadata_lost(&self) -> bool {
        !manifest::has_pgcm_metadata(&self.metadata)
    }

    /// The settings its frames are redrawn with. Each world root is the one recorded at scoring
    /// time, found by its canonical form (`pgcm.paths`), never by a relative form resolved
    /// against this working directory; `rebase` says where a moved root is now
    /// ([`nrseg_schemas::roots::resolve_dir`]).
    pub fn draw_settings(&self, rebase: &[Rebase]) -> Result<DrawSettings, ReportError> {
        let mut worlds = self.json("pgcm.world", worlds_from_metadata)?;
        let paths = match self.metadata.get(PATHS_KEY) {
            Some(_) => Some(self.json(PATHS_KEY, RecordedPaths::parse)?),
            None => None,
        };
        for world in &mut worlds {
            world.check_recorded().map_err(|e| ReportError::Metadata {
                path: self.path.clone(),
                key: "pgcm.world".to_owned(),
                reason: e.to_string(),
            })?;
            let canonical = paths.as_ref().and_then(|p| p.world(&world.name, &world.variant)?.canonical.clone());
            let what = format!("world root of `{}`", world.name);
            world.root = resolve_dir(&what, &world.root, canonical.as_deref(), rebase)
                .map_err(|source| ReportError::RecordedPath { path: self.path.clone(), source })?;
        }
        let mut score: ScoreSettings = self.json("pgcm.score_settings", |v| serde_json::from_str(v))?;
        score.check_recorded().map_err(|reason| ReportError::Metadata {
            path: self.path.clone(),
            key: "pgcm.score_settings".to_owned(),
            reason,
        })?;
        // The gallery redraws the synthetic side only; r_real stays the manifest's.
        score.real = None;
        let mut reference: ReferenceSettings = self.json("pgcm.reference_settings", |v| serde_json::from_str(v))?;
        reference.check().map_err(|reason| ReportError::Metadata {
            path: self.path.clone(),
            key: "pgcm.reference_settings".to_owned(),
            reason,
        })?;
        // Precomputed labels are found as the world roots are: never by a relative name
        // resolved against this working directory.
        if let Some(dir) = &mut reference.labels_dir {
            let canonical = paths.as_ref().and_then(|p| p.labels.as_ref()?.canonical.clone());
            *dir = resolve_dir("precomputed BEV labels (--labels)", dir, canonical.as_deref(), rebase)
                .map_err(|source| ReportError::RecordedPath { path: self.path.clone(), source })?;
        }
        Ok(DrawSettings {
            worlds,
            reference,
            score,
            model: self.metadata.get("pgcm.model").map(|given| {
                let canonical = paths.as_ref().and_then(|p| p.model.as_ref()?.canonical.clone());
                resolve_file("segmentation model", Path::new(given), canonical.as_deref(), rebase)
            }),
        })
    }
}
