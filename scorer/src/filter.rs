//! `pgcm-score filter`: the manifest a training run should use, keeping the frames a world model
//! drew consistently with the geometry (R >= a threshold) and recording the filter in the
//! output's metadata, so a trained model can be traced back to the frames it saw.
//!
//! A row is kept when its status is `ok`, its R is at least `min_r` and its scene is not
//! excluded. Rows that failed (`status = error`) and rows without an R (no camera could be
//! scored) are dropped: neither says the frame is consistent. Excluded scenes are how a team
//! keeps synthetic frames of evaluation scenes out of training (`nrseg-train`'s leakage guard
//! names them). The counts of each are recorded under `pgcm.filter`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, Duplicates, ManifestError, ManifestRow, STATUS_OK};

/// Metadata key of the filter record.
pub const FILTER_KEY: &str = "pgcm.filter";

/// Errors filtering manifests.
#[derive(Debug, thiserror::Error)]
pub enum FilterError {
    /// A manifest could not be read or the output written.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// The threshold is not a number in [0, 1].
    #[error("--min-r {0} is not a number in [0, 1]")]
    Threshold(f64),
    /// A filter record already in the input is not JSON.
    #[error("{path}: metadata `{FILTER_KEY}` is not JSON: {reason}")]
    PreviousFilter {
        /// The input.
        path: PathBuf,
        /// The parser's message.
        reason: String,
    },
}

/// What `pgcm.filter` records (JSON).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FilterRecord {
    /// Rows with R below this were dropped.
    pub min_r: f64,
    /// Rows of these scenes were dropped.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exclude_scenes: Vec<String>,
    /// The manifests (files or shard directories) the rows were read from.
    pub sources: Vec<PathBuf>,
    /// Rows written.
    pub kept: usize,
    /// Rows dropped, all reasons.
    pub dropped: usize,
    /// Of those, rows with status `ok` and R below `min_r`.
    pub dropped_below: usize,
    /// Of those, rows with status `error`.
    pub dropped_failed: usize,
    /// Of those, rows with status `ok` but no R (no camera could be scored).
    pub dropped_without_r: usize,
    /// Of those, rows of an excluded scene.
    #[serde(default)]
    pub dropped_excluded: usize,
    /// The filter record of the input, when it was itself a filtered manifest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub previous: Option<serde_json::Value>,
}

/// Whether a row passes the filter: status `ok` and R >= `min_r`.
///
/// ```
/// use nrseg_schemas::manifest::ManifestRow;
/// let row = |status: &str, r| ManifestRow { status: status.into(), r, ..ManifestRow::default() };
/// assert!(pgcm::filter::keeps(&row("ok", Some(0.6)), 0.6));
/// assert!(!pgcm::filter::keeps(&row("ok", Some(0.59)), 0.6));
/// assert!(!pgcm::filter::keeps(&row("ok", None), 0.0));
/// assert!(!pgcm::filter::keeps(&row("error", Some(0.9)), 0.6));
/// ```
pub fn keeps(row: &ManifestRow, min_r: f64) -> bool {
    row.status == STATUS_OK && row.r.is_some_and(|r| r >= min_r)
}

/// The rows of `rows` that pass, in their order, and the counts of the record (`sources` empty).
/// A row of an excluded scene counts as excluded whatever else is wrong with it.
pub fn filter_rows(rows: Vec<ManifestRow>, min_r: f64, exclude_scenes: &[String]) -> (Vec<ManifestRow>, FilterRecord) {
    let mut exclude: Vec<String> = exclude_scenes.to_vec();
    exclude.sort();
    exclude.dedup();
    let mut record = FilterRecord {
        min_r,
        exclude_scenes: exclude,
        sources: Vec::new(),
        kept: 0,
        dropped: 0,
        dropped_below: 0,
        dropped_failed: 0,
        dropped_without_r: 0,
        dropped_excluded: 0,
        previous: None,
    };
    let mut kept = Vec::new();
    for row in rows {
        let excluded = record.exclude_scenes.binary_search(&row.scene_name).is_ok();
        if !excluded && keeps(&row, min_r) {
            kept.push(row);
            continue;
        }
        record.dropped += 1;
        match (excluded, row.status == STATUS_OK, row.r) {
            (true, _, _) => record.dropped_excluded += 1,
            (false, false, _) => record.dropped_failed += 1,
            (false, true, None) => record.dropped_without_r += 1,
            (false, true, Some(_)) => record.dropped_below += 1,
        }
    }
    record.kept = kept.len();
    (kept, record)
}

/// [`filter_with`] refusing repeated frames: a training manifest must hold each frame once.
pub fn filter(
    inputs: &[PathBuf],
    min_r: f64,
    exclude_scenes: &[String],
    out: &Path,
) -> Result<FilterRecord, FilterError> {
    filter_with(inputs, min_r, exclude_scenes, out, Duplicates::Refuse)
}

/// Reads `inputs` (files or shard directories; a frame in several rows is handled as
/// `duplicates` says), keeps the rows that pass and writes them to `out` with the first input's
/// metadata plus `pgcm.filter`. `pgcm.shard` is removed when the rows come from more than one
/// file's worth of input (several inputs, or a directory): the output is then no longer one
/// shard. `out` is checked before anything is read.
pub fn filter_with(
    inputs: &[PathBuf],
    min_r: f64,
    exclude_scenes: &[String],
    out: &Path,
    duplicates: Duplicates,
) -> Result<FilterRecord, FilterError> {
    if !(0.0..=1.0).contains(&min_r) {
        return Err(FilterError::Threshold(min_r));
    }
    manifest::check_output(out)?;
    let input = manifest::read_all_with(inputs, duplicates)?;
    let mut metadata: BTreeMap<String, String> = input.metadata;
    let previous = metadata
        .remove(FILTER_KEY)
        .map(|json| {
            serde_json::from_str(&json)
                .map_err(|e| FilterError::PreviousFilter { path: inputs[0].clone(), reason: e.to_string() })
        })
        .transpose()?;
    if inputs.len() > 1 || inputs.iter().any(|p| p.is_dir()) {
        metadata.remove("pgcm.shard");
    }
    let (rows, mut record) = filter_rows(input.rows, min_r, exclude_scenes);
    record.sources = inputs.to_vec();
    record.previous = previous;
    metadata.insert(FILTER_KEY.to_owned(), serde_json::to_string(&record).expect("serializable"));
    manifest::write(out, &rows, &metadata)?;
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(token: &str, status: &str, r: Option<f64>) -> ManifestRow {
        ManifestRow {
            sample_token: token.into(),
            status: status.into(),
            r,
            cameras: vec![manifest::CameraScore::default(); 6],
            ..ManifestRow::default()
        }
    }

    #[test]
    fn drops_low_failed_and_unscored_rows_and_records_why() {
        let rows = vec![
            row("a", "ok", Some(0.9)),
            row("b", "ok", Some(0.2)),
            row("c", "error", None),
            row("d", "ok", None),
            row("e", "ok", Some(0.6)),
        ];
        let (kept, rec) = filter_rows(rows, 0.6, &[]);
        assert_eq!(kept.iter().map(|r| r.sample_token.as_str()).collect::<Vec<_>>(), ["a", "e"]);
        assert_eq!(
            (rec.kept, rec.dropped, rec.dropped_below, rec.dropped_failed, rec.dropped_without_r),
            (2, 3, 1, 1, 1)
        );
    }

    #[test]
    fn rows_of_excluded_scenes_are_dropped_and_counted_as_excluded() {
        let in_scene = |token: &str, scene: &str, status: &str, r| ManifestRow {
            scene_name: scene.into(),
            ..row(token, status, r)
        };
        let rows = vec![
            in_scene("a", "scene-0001", "ok", Some(0.9)),
            in_scene("b", "scene-0103", "ok", Some(0.9)),
            in_scene("c", "scene-0103", "error", None),
            in_scene("d", "scene-0002", "ok", Some(0.1)),
        ];
        let exclude = ["scene-0103".to_owned(), "scene-0103".to_owned(), "scene-0916".to_owned()];
        let (kept, rec) = filter_rows(rows, 0.5, &exclude);
        assert_eq!(kept.iter().map(|r| r.sample_token.as_str()).collect::<Vec<_>>(), ["a"]);
        assert_eq!((rec.dropped, rec.dropped_excluded, rec.dropped_failed, rec.dropped_below), (3, 2, 0, 1));
        assert_eq!(rec.exclude_scenes, ["scene-0103", "scene-0916"]);
    }

    #[test]
    fn filtering_twice_keeps_the_first_record() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"), dir.path().join("c.parquet"));
        let meta =
            BTreeMap::from([("pgcm.world".to_owned(), "{}".to_owned()), ("pgcm.shard".to_owned(), "0/2".to_owned())]);
        manifest::write(&a, &[row("a", "ok", Some(0.9)), row("b", "ok", Some(0.5))], &meta).unwrap();
        let first = filter(std::slice::from_ref(&a), 0.4, &[], &b).unwrap();
        assert_eq!(first.kept, 2);
        let second = filter(std::slice::from_ref(&b), 0.7, &[], &c).unwrap();
        let written = manifest::read(&c).unwrap();
        assert_eq!(written.rows.len(), 1);
        assert_eq!(written.metadata["pgcm.world"], "{}");
        assert_eq!(written.metadata["pgcm.shard"], "0/2", "a single file stays the shard it was");
        let rec: FilterRecord = serde_json::from_str(&written.metadata[FILTER_KEY]).unwrap();
        assert_eq!(rec, second);
        assert_eq!(rec.previous.unwrap()["min_r"], 0.4);
        assert!(matches!(filter(&[a], f64::NAN, &[], &c), Err(FilterError::Threshold(_))));
    }
}
