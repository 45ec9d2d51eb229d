//! `pgcm-score filter`: the manifest a training run should use, keeping the frames a world model
//! drew consistently with the geometry (R >= a threshold) and recording the filter in the
//! output's metadata, so a trained model can be traced back to the frames it saw.
//!
//! A row is kept when its status is `ok`, its R is at least `min_r`, its scene is not
//! excluded, with `min_r_rel` its `r_rel` (R over the real frame's R, `--real-cache`) is at least
//! that, and with `max_drift_m` / `max_drift_yaw_deg` its **determined** drift
//! ([`determined_drift`]) is at most that many metres / degrees. Rows that failed (`status =
//! error`) and rows without an R (no camera could be scored) are dropped: neither says the frame
//! is consistent. Excluded scenes are how a team keeps synthetic frames of evaluation scenes out
//! of training (`nrseg-train`'s leakage guard names them). The counts of each are recorded under
//! `pgcm.filter`.
//!
//! The drift bound reads each axis of the estimate against its interval (`drift_sigma_*`): the
//! drift a frame *shows* along an axis is `max(0, |d| - sigma)`, the smallest offset the
//! landscape still supports. An exact frame on a straight road, whose along-road estimate is a
//! near-tie between noisy IoUs (large sigma), shows none there and is kept; a frame whose drift
//! is determined shows all of it. Manifests without the intervals (pgcm-score 0.1) are read
//! with sigma 0, the plain magnitude.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, Drift, Duplicates, ManifestError, ManifestRow, ReadOptions, STATUS_OK};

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
    /// The drift bound is not a number >= 0.
    #[error("--max-drift {0} is not a number of metres >= 0")]
    DriftBound(f64),
    /// `--max-drift` or `--max-drift-yaw` on manifests without drift estimates.
    #[error("--max-drift: no row of {0} has a drift estimate; score with `pgcm-score --drift`")]
    NoDrift(PathBuf),
    /// The yaw bound is not a number >= 0.
    #[error("--max-drift-yaw {0} is not a number of degrees >= 0")]
    YawBound(f64),
    /// The `r_rel` bound is not a number >= 0.
    #[error("--min-r-rel {0} is not a number >= 0")]
    RelBound(f64),
    /// `--min-r-rel` on manifests without `r_rel`.
    #[error("--min-r-rel: no row of {0} has r_rel; score with `pgcm-score --real-cache DIR`")]
    NoRealScore(PathBuf),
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
    /// Rows whose drift translation exceeds this (metres), or that have no drift estimate, were
    /// dropped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_drift_m: Option<f64>,
    /// Rows whose determined rotation exceeds this (degrees), or that have no drift estimate,
    /// were dropped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_drift_yaw_deg: Option<f64>,
    /// Rows whose `r_rel` is below this, or missing, were dropped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_r_rel: Option<f64>,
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
    /// Of those, rows with R >= `min_r` whose `r_rel` is below `min_r_rel` or missing.
    #[serde(default)]
    pub dropped_r_rel: usize,
    /// Of those, rows passing the scores whose determined drift exceeds a drift bound or is not
    /// estimated.
    #[serde(default)]
    pub dropped_drift: usize,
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
    row.status == STATUS_OK && row.r.is_some_and(|r| r.is_finite() && r >= min_r)
}

/// What a kept row satisfies.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Criteria {
    /// Least R kept.
    pub min_r: f64,
    /// Largest determined drift translation kept, metres (`None`: not looked at).
    pub max_drift_m: Option<f64>,
    /// Largest determined drift rotation kept, degrees (`None`: not looked at).
    pub max_drift_yaw_deg: Option<f64>,
    /// Least `r_rel` kept (`None`: not looked at).
    pub min_r_rel: Option<f64>,
    /// Scenes whose rows are dropped.
    pub exclude_scenes: Vec<String>,
}

impl Criteria {
    /// Only `R >= min_r`.
    pub fn min_r(min_r: f64) -> Self {
        Criteria { min_r, ..Criteria::default() }
    }
}

/// The drift an estimate shows on its determined axes: (translation, metres; rotation,
/// degrees), each axis' `max(0, |d| - sigma)` (module docs); the plain magnitudes where the
/// manifest has no intervals.
///
/// ```
/// use nrseg_schemas::manifest::Drift;
/// // 2 m along a road that does not determine it (sigma 3 m), 0.1 m across it (sigma 0.05).
/// let d = Drift {
///     x_m: 2.0, y_m: 0.1, yaw_deg: 1.0, axis_deg: Some(0.0), along_m: Some(2.0), across_m: Some(0.1),
///     sigma_along_m: Some(3.0), sigma_across_m: Some(0.05), sigma_yaw_deg: Some(0.25), ..Drift::default()
/// };
/// let (m, deg) = pgcm::filter::determined_drift(&d);
/// assert!((m - 0.05).abs() < 1e-12 && (deg - 0.75).abs() < 1e-12);
/// let old = Drift { x_m: 0.3, y_m: -0.4, ..Drift::default() };
/// assert_eq!(pgcm::filter::determined_drift(&old), (0.5, 0.0));
/// ```
pub fn determined_drift(d: &Drift) -> (f64, f64) {
    let shown = |v: f64, sigma: Option<f64>| (v.abs() - sigma.unwrap_or(0.0)).max(0.0);
    let translation = match (d.along_m, d.across_m) {
        (Some(along), Some(across)) => shown(along, d.sigma_along_m).hypot(shown(across, d.sigma_across_m)),
        _ => d.x_m.hypot(d.y_m),
    };
    (translation, shown(d.yaw_deg, d.sigma_yaw_deg))
}

/// Whether a row's determined drift is within `max_m` metres and `max_deg` degrees (a bound
/// that is `None` is not looked at); a row without an estimate does not pass.
///
/// ```
/// use nrseg_schemas::manifest::{Drift, ManifestRow};
/// let row = |x_m, y_m| ManifestRow { drift: Some(Drift { x_m, y_m, ..Drift::default() }), ..ManifestRow::default() };
/// assert!(pgcm::filter::drift_within(&row(0.3, -0.4), Some(0.5), None));
/// assert!(!pgcm::filter::drift_within(&row(0.3, -0.5), Some(0.5), None));
/// assert!(!pgcm::filter::drift_within(&ManifestRow::default(), Some(3.0), None));
/// ```
pub fn drift_within(row: &ManifestRow, max_m: Option<f64>, max_deg: Option<f64>) -> bool {
    row.drift.is_some_and(|d| {
        let (m, deg) = determined_drift(&d);
        max_m.is_none_or(|b| m <= b) && max_deg.is_none_or(|b| deg <= b)
    })
}

/// The rows of `rows` that pass, in their order, and the counts of the record (`sources` empty).
/// A row of an excluded scene counts as excluded whatever else is wrong with it.
pub fn filter_rows(rows: Vec<ManifestRow>, criteria: &Criteria) -> (Vec<ManifestRow>, FilterRecord) {
    let mut exclude: Vec<String> = criteria.exclude_scenes.clone();
    exclude.sort();
    exclude.dedup();
    let min_r = criteria.min_r;
    let mut record = FilterRecord {
        min_r,
        max_drift_m: criteria.max_drift_m,
        max_drift_yaw_deg: criteria.max_drift_yaw_deg,
        min_r_rel: criteria.min_r_rel,
        exclude_scenes: exclude,
        sources: Vec::new(),
        kept: 0,
        dropped: 0,
        dropped_below: 0,
        dropped_failed: 0,
        dropped_without_r: 0,
        dropped_excluded: 0,
        dropped_r_rel: 0,
        dropped_drift: 0,
        previous: None,
    };
    let bounds_drift = criteria.max_drift_m.is_some() || criteria.max_drift_yaw_deg.is_some();
    let mut kept = Vec::new();
    for row in rows {
        let excluded = record.exclude_scenes.binary_search(&row.scene_name).is_ok();
        let rel_ok = criteria.min_r_rel.is_none_or(|m| row.r_rel.is_some_and(|v| v >= m));
        let drift_ok = !bounds_drift || drift_within(&row, criteria.max_drift_m, criteria.max_drift_yaw_deg);
        if !excluded && keeps(&row, min_r) && rel_ok && drift_ok {
            kept.push(row);
            continue;
        }
        record.dropped += 1;
        match (excluded, row.status == STATUS_OK, row.r) {
            (true, _, _) => record.dropped_excluded += 1,
            (false, false, _) => record.dropped_failed += 1,
            // A NaN R (only with --allow-invalid off the reader's check) has no R either.
            (false, true, None) => record.dropped_without_r += 1,
            (false, true, Some(r)) if r.is_nan() => record.dropped_without_r += 1,
            (false, true, Some(r)) if r < min_r => record.dropped_below += 1,
            (false, true, Some(_)) if !rel_ok => record.dropped_r_rel += 1,
            (false, true, Some(_)) => record.dropped_drift += 1,
        }
    }
    record.kept = kept.len();
    (kept, record)
}

/// [`filter_with`] refusing repeated frames: a training manifest must hold each frame once.
pub fn filter(inputs: &[PathBuf], criteria: &Criteria, out: &Path) -> Result<FilterRecord, FilterError> {
    filter_with(inputs, criteria, out, &ReadOptions { duplicates: Duplicates::Refuse, ..ReadOptions::default() })
}

/// Reads `inputs` (files or shard directories; a frame in several rows and a row with a value no
/// scorer writes are handled as `options` says), keeps the rows that pass and writes them to `out` with the first input's
/// metadata plus `pgcm.filter`. `pgcm.shard` is removed when the rows come from more than one
/// file's worth of input (several inputs, or a directory): the output is then no longer one
/// shard. `out` is checked before anything is read.
pub fn filter_with(
    inputs: &[PathBuf],
    criteria: &Criteria,
    out: &Path,
    options: &ReadOptions,
) -> Result<FilterRecord, FilterError> {
    if !(0.0..=1.0).contains(&criteria.min_r) {
        return Err(FilterError::Threshold(criteria.min_r));
    }
    let negative = |v: &f64| v.is_nan() || *v < 0.0;
    if let Some(m) = criteria.max_drift_m.filter(negative) {
        return Err(FilterError::DriftBound(m));
    }
    if let Some(m) = criteria.max_drift_yaw_deg.filter(negative) {
        return Err(FilterError::YawBound(m));
    }
    if let Some(m) = criteria.min_r_rel.filter(negative) {
        return Err(FilterError::RelBound(m));
    }
    manifest::check_output_of(out, inputs)?;
    let input = manifest::read_many(inputs, options)?;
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
    let bounds_drift = criteria.max_drift_m.is_some() || criteria.max_drift_yaw_deg.is_some();
    if bounds_drift && input.rows.iter().all(|r| r.drift.is_none()) {
        return Err(FilterError::NoDrift(inputs[0].clone()));
    }
    if criteria.min_r_rel.is_some() && input.rows.iter().all(|r| r.r_rel.is_none()) {
        return Err(FilterError::NoRealScore(inputs[0].clone()));
    }
    let (rows, mut record) = filter_rows(input.rows, criteria);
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
            // A manifest row names its world: readers refuse an unnamed one.
            world: "perldiff".into(),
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
        let (kept, rec) = filter_rows(rows, &Criteria::min_r(0.6));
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
        let (kept, rec) = filter_rows(rows, &Criteria { exclude_scenes: exclude.to_vec(), ..Criteria::min_r(0.5) });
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
        let first = filter(std::slice::from_ref(&a), &Criteria::min_r(0.4), &b).unwrap();
        assert_eq!(first.kept, 2);
        let second = filter(std::slice::from_ref(&b), &Criteria::min_r(0.7), &c).unwrap();
        let written = manifest::read(&c).unwrap();
        assert_eq!(written.rows.len(), 1);
        assert_eq!(written.metadata["pgcm.world"], "{}");
        assert_eq!(written.metadata["pgcm.shard"], "0/2", "a single file stays the shard it was");
        let rec: FilterRecord = serde_json::from_str(&written.metadata[FILTER_KEY]).unwrap();
        assert_eq!(rec, second);
        assert_eq!(rec.previous.unwrap()["min_r"], 0.4);
        assert!(matches!(
            filter(std::slice::from_ref(&a), &Criteria::min_r(f64::NAN), &c),
            Err(FilterError::Threshold(_))
        ));
        let drift = Criteria { max_drift_m: Some(1.0), ..Criteria::min_r(0.0) };
        assert!(matches!(filter(&[a], &drift, &c), Err(FilterError::NoDrift(_))), "no --drift run: refused");
    }

    #[test]
    fn max_drift_keeps_small_drifts_and_drops_the_rest_and_unestimated_rows() {
        let drifted = |token: &str, r, x_m: Option<f64>| ManifestRow {
            drift: x_m.map(|x_m| manifest::Drift { x_m, ..manifest::Drift::default() }),
            ..row(token, "ok", Some(r))
        };
        let rows = vec![
            drifted("a", 0.9, Some(0.5)),
            drifted("b", 0.9, Some(-2.0)),
            drifted("c", 0.9, None),
            drifted("d", 0.1, Some(0.0)),
        ];
        let (kept, rec) = filter_rows(rows, &Criteria { max_drift_m: Some(1.0), ..Criteria::min_r(0.5) });
        assert_eq!(kept.iter().map(|r| r.sample_token.as_str()).collect::<Vec<_>>(), ["a"]);
        assert_eq!((rec.dropped, rec.dropped_drift, rec.dropped_below), (3, 2, 1));
        assert_eq!(rec.max_drift_m, Some(1.0));
    }

    #[test]
    fn drift_bounds_read_the_determined_axes_and_the_yaw() {
        // An exact frame on a straight road: 1.5 m along it, undetermined (sigma 3 m), kept; a
        // frame 1.5 m across its road (sigma 0.1 m) dropped; a rotation of 2 degrees (sigma 0.5)
        // dropped by --max-drift-yaw 1 alone.
        let drifted = |token: &str, along: f64, across: f64, yaw: f64| ManifestRow {
            drift: Some(manifest::Drift {
                x_m: along,
                y_m: across,
                yaw_deg: yaw,
                axis_deg: Some(0.0),
                along_m: Some(along),
                across_m: Some(across),
                sigma_along_m: Some(if along.abs() > 1.0 { 3.0 } else { 0.1 }),
                sigma_across_m: Some(0.1),
                sigma_yaw_deg: Some(0.5),
                ..manifest::Drift::default()
            }),
            ..row(token, "ok", Some(0.9))
        };
        let rows =
            vec![drifted("along", 1.5, 0.0, 0.0), drifted("across", 0.0, 1.5, 0.0), drifted("yaw", 0.0, 0.0, 2.0)];
        let bound = Criteria { max_drift_m: Some(1.0), max_drift_yaw_deg: Some(1.0), ..Criteria::min_r(0.5) };
        let (kept, rec) = filter_rows(rows.clone(), &bound);
        assert_eq!(kept.iter().map(|r| r.sample_token.as_str()).collect::<Vec<_>>(), ["along"]);
        assert_eq!(rec.dropped_drift, 2);
        let translation = Criteria { max_drift_m: Some(1.0), ..Criteria::min_r(0.5) };
        assert_eq!(filter_rows(rows, &translation).0.len(), 2, "without --max-drift-yaw the rotation is not looked at");
    }

    #[test]
    fn min_r_rel_drops_rows_below_it_and_rows_without_it() {
        let rel = |token: &str, r_rel| ManifestRow { r_rel, ..row(token, "ok", Some(0.8)) };
        let rows = vec![rel("a", Some(0.95)), rel("b", Some(0.5)), rel("c", None)];
        let (kept, rec) = filter_rows(rows, &Criteria { min_r_rel: Some(0.9), ..Criteria::min_r(0.5) });
        assert_eq!(kept.iter().map(|r| r.sample_token.as_str()).collect::<Vec<_>>(), ["a"]);
        assert_eq!((rec.dropped_r_rel, rec.min_r_rel), (2, Some(0.9)));
    }
}
