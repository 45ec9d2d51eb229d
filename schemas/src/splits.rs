//! Scene-name split lists: the published `nuscenes_splits.json` of the NRSeg release and the
//! `splits.json` the fixture generator writes next to its tables, in the same schema.
//!
//! The trainer reads either file through [`SplitsFile`], so an experiment definition (for example
//! "boston -> singapore": train on `boston`, adapt on `singapore_train`, evaluate on
//! `singapore_val`) runs unchanged on the real dataset and on the fixture world. Every list holds
//! `scene.name` values such as `scene-0061`.

use serde::{Deserialize, Serialize};

/// The whole file: a provenance note and the named lists.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitsFile {
    /// Where the lists come from (free text).
    pub source: String,
    /// The lists themselves.
    pub splits: Splits,
}

/// The named scene lists, in the published file's key order.
///
/// Domain lists follow the release's rules: the city comes from `log.location`, a scene is night
/// (rain) when its lower-cased `scene.description` contains `night` (`rain`). `day` and `dry` are
/// the complements of night and rain and have no train/val halves, because the UDA recipes only
/// use them as whole source domains.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Splits {
    /// Official training scenes.
    pub train: Vec<String>,
    /// Official validation scenes (the world models generate from these).
    pub val: Vec<String>,
    /// v1.0-mini training scenes.
    pub mini_train: Vec<String>,
    /// v1.0-mini validation scenes.
    pub mini_val: Vec<String>,
    /// Geographically disjoint training scenes (StreamMapNet's split).
    pub new_train: Vec<String>,
    /// Geographically disjoint validation scenes.
    pub new_val: Vec<String>,
    /// All Boston scenes.
    pub boston: Vec<String>,
    /// Boston scenes a target-domain model trains on.
    pub boston_train: Vec<String>,
    /// Boston scenes a target-domain model is evaluated on.
    pub boston_val: Vec<String>,
    /// All Singapore scenes.
    pub singapore: Vec<String>,
    /// Singapore scenes a target-domain model trains on.
    pub singapore_train: Vec<String>,
    /// Singapore scenes a target-domain model is evaluated on.
    pub singapore_val: Vec<String>,
    /// All scenes that are not night.
    pub day: Vec<String>,
    /// Night scenes a target-domain model trains on.
    pub night_train: Vec<String>,
    /// Night scenes a target-domain model is evaluated on.
    pub night_val: Vec<String>,
    /// All scenes that are not rain.
    pub dry: Vec<String>,
    /// Rain scenes a target-domain model trains on.
    pub rain_train: Vec<String>,
    /// Rain scenes a target-domain model is evaluated on.
    pub rain_val: Vec<String>,
}

impl Splits {
    /// Looks a list up by its key in the file (`"singapore_val"`, `"night_train"`, ...), so that
    /// experiment configs can name lists as strings. `None` for an unknown key.
    pub fn get(&self, key: &str) -> Option<&[String]> {
        let list = match key {
            "train" => &self.train,
            "val" => &self.val,
            "mini_train" => &self.mini_train,
            "mini_val" => &self.mini_val,
            "new_train" => &self.new_train,
            "new_val" => &self.new_val,
            "boston" => &self.boston,
            "boston_train" => &self.boston_train,
            "boston_val" => &self.boston_val,
            "singapore" => &self.singapore,
            "singapore_train" => &self.singapore_train,
            "singapore_val" => &self.singapore_val,
            "day" => &self.day,
            "night_train" => &self.night_train,
            "night_val" => &self.night_val,
            "dry" => &self.dry,
            "rain_train" => &self.rain_train,
            "rain_val" => &self.rain_val,
            _ => return None,
        };
        Some(list)
    }
}

/// Errors reading a splits file.
#[derive(Debug, thiserror::Error)]
pub enum SplitsError {
    /// The file could not be read.
    #[error("cannot read splits file {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not in the `nuscenes_splits.json` schema.
    #[error("splits file {path} is malformed: {source}")]
    Json {
        /// The file.
        path: std::path::PathBuf,
        /// What serde found.
        source: serde_json::Error,
    },
}

/// Largest splits file read.
pub const MAX_SPLITS_BYTES: u64 = 64 << 20;

impl SplitsFile {
    /// The published lists of the NRSeg release, bundled with the crate.
    pub fn published() -> Self {
        serde_json::from_str(include_str!("../data/nuscenes_splits.json")).expect("the bundled splits file parses")
    }

    /// Reads a file in the `nuscenes_splits.json` schema.
    pub fn read(path: &std::path::Path) -> Result<Self, SplitsError> {
        // The published lists are 30 kB: 64 MiB is room for any real one, and the read counts
        // bytes (a pseudo-file such as /proc/self/pagemap records 0 and never ends).
        let text = crate::limits::read_bounded(path, MAX_SPLITS_BYTES).map_err(|e| SplitsError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()),
        })?;
        serde_json::from_slice(&text).map_err(|source| SplitsError::Json { path: path.to_path_buf(), source })
    }

    /// The lists that apply to a dataset: `explicit` if given, else `<dataroot>/splits.json`
    /// (the fixture world writes one), else the published lists.
    pub fn for_dataset(dataroot: &std::path::Path, explicit: Option<&std::path::Path>) -> Result<Self, SplitsError> {
        if let Some(p) = explicit {
            return Self::read(p);
        }
        let local = dataroot.join("splits.json");
        if local.is_file() { Self::read(&local) } else { Ok(Self::published()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The published file's shape, shortened to one scene per list.
    const PUBLISHED_EXCERPT: &str = r#"{
     "source": "scene-name lists of the NRSeg release (data/splits.py)",
     "splits": {
      "train": ["scene-0001"], "val": ["scene-0003"],
      "mini_train": ["scene-0061"], "mini_val": ["scene-0103"],
      "new_train": ["scene-0001"], "new_val": ["scene-0003"],
      "boston": ["scene-0061"], "boston_train": ["scene-0061"], "boston_val": ["scene-0103"],
      "singapore": ["scene-0001"], "singapore_train": ["scene-0001"],
      "singapore_val": ["scene-0003"],
      "day": ["scene-0001"], "night_train": ["scene-1077"], "night_val": ["scene-1094"],
      "dry": ["scene-0001"], "rain_train": ["scene-0389"], "rain_val": ["scene-0625"]
     }
    }"#;

    #[test]
    fn reads_the_published_shape_and_looks_lists_up_by_key() {
        let f: SplitsFile = serde_json::from_str(PUBLISHED_EXCERPT).unwrap();
        assert_eq!(f.splits.get("night_val"), Some(&["scene-1094".to_owned()][..]));
        assert_eq!(f.splits.get("rain_train").unwrap()[0], "scene-0389");
        assert!(f.splits.get("nope").is_none());
    }

    #[test]
    fn writes_the_keys_in_the_published_order() {
        let f: SplitsFile = serde_json::from_str(PUBLISHED_EXCERPT).unwrap();
        let text = serde_json::to_string(&f).unwrap();
        let keys = [
            "\"train\"",
            "\"val\"",
            "\"mini_train\"",
            "\"new_val\"",
            "\"boston_val\"",
            "\"singapore_val\"",
            "\"night_val\"",
            "\"rain_val\"",
        ];
        let positions: Vec<usize> = keys.iter().map(|k| text.find(k).unwrap()).collect();
        assert!(positions.windows(2).all(|w| w[0] < w[1]), "{text}");
    }
}
