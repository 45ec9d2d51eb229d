//! The one validation pass of a manifest, run by every reader (`pgcm-score summary`, `filter`,
//! `report`, `nrseg-train`) on every batch it reads ([`crate::manifest::read_with`]), so a
//! value no scorer writes is refused before it is counted, filtered on or trained with.
//!
//! What a row must satisfy, beyond the column types (checked as the batch is cast to the
//! manifest's schema): every column the schema declares non-nullable holds no null (a null
//! `world` would make an unnamed world), and every column of [`RULES`] holds values in its
//! range (an R of 1.5, -0.3, infinity or NaN; an IoU of 7). A new column gets a range by adding
//! one line to [`RULES`]. The file's metadata must not name a schema version this build does
//! not read ([`check_metadata`]).
//!
//! A reader refuses a file with a bad row, naming the column, the first bad row (counted from
//! 0, as pyarrow and pandas number rows) and its sample; with `--allow-invalid` it drops the bad
//! rows and says how many ([`crate::manifest::InvalidRows::Drop`]).

use std::collections::BTreeMap;

use arrow_array::RecordBatch;
use arrow_array::{Array, ArrayRef, Float64Array, Int64Array, StringArray, UInt8Array, UInt32Array, UInt64Array};

use crate::manifest::{SCHEMA_VERSION, STATUS_ERROR, STATUS_OK, camera_prefix, schema};
use crate::nuscenes::CAMERAS;

/// The columns a rule covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Columns {
    /// One column.
    Named(&'static str),
    /// The column `<cam><suffix>` of every camera (`_iou` is `cam_front_iou`, ...).
    PerCamera(&'static str),
}

/// What a column's non-null values must be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// A finite number in `[lo, hi]`.
    Range(f64, f64),
    /// One of these strings.
    OneOf(&'static [&'static str]),
    /// A string that is not empty.
    NonEmpty,
    /// A world or variant name ([`crate::output::check_set_name`]) of at most
    /// [`MAX_PATH_BYTES`]; empty only if `empty`.
    Name {
        /// Whether the empty name passes (a variant's: the default generation).
        empty: bool,
    },
    /// A file path the scorer could have opened: at most [`MAX_PATH_BYTES`], no NUL.
    Path,
}

/// IoUs, R and its relatives, confidences: `[0, 1]`.
const UNIT: Rule = Rule::Range(0.0, 1.0);

/// Widths and ratios: finite and `>= 0`.
const NON_NEGATIVE: Rule = Rule::Range(0.0, f64::MAX);

/// Most pixels a camera is scored at (1600x900, the real cameras' resolution; the scorer's
/// `--score-size` bound): no pixel count of a camera exceeds it.
pub const MAX_CAMERA_PIXELS: u64 = 1600 * 900;

/// Pixel counts of one camera: `[0, MAX_CAMERA_PIXELS]`.
const PIXELS: Rule = Rule::Range(0.0, MAX_CAMERA_PIXELS as f64);

/// Counts summed over a frame's six cameras.
const FRAME_PIXELS: Rule = Rule::Range(0.0, 6.0 * MAX_CAMERA_PIXELS as f64);

/// Longest image path, world or variant name a row may hold, in bytes (Linux's `PATH_MAX`).
pub const MAX_PATH_BYTES: usize = 4096;

/// A drift estimate in metres: the search covers at most ±50 m on each axis (`--drift-range`),
/// so no component, on the grid's axes or the road's, reaches 100 m.
const DRIFT_METRES: Rule = Rule::Range(-100.0, 100.0);

/// Every value rule, one line per column (or per-camera column).
pub const RULES: &[(Columns, Rule)] = &[
    (Columns::Named("world"), Rule::Name { empty: false }),
    (Columns::Named("variant"), Rule::Name { empty: true }),
    (Columns::Named("sample_token"), Rule::NonEmpty),
    (Columns::Named("timestamp"), NON_NEGATIVE),
    (Columns::Named("status"), Rule::OneOf(&[STATUS_OK, STATUS_ERROR])),
    (Columns::Named("r"), UNIT),
    (Columns::Named("cameras_scored"), Rule::Range(0.0, 6.0)),
    (Columns::Named("r_aligned"), UNIT),
    (Columns::Named("r_objects"), UNIT),
    (Columns::Named("r_walkway"), UNIT),
    (Columns::Named("drift_confidence"), UNIT),
    (Columns::Named("drift_x_m"), DRIFT_METRES),
    (Columns::Named("drift_y_m"), DRIFT_METRES),
    (Columns::Named("drift_yaw_deg"), Rule::Range(-180.0, 180.0)),
    (Columns::Named("objects_missing"), FRAME_PIXELS),
    (Columns::Named("objects_extra"), FRAME_PIXELS),
    (Columns::PerCamera("_image"), Rule::Path),
    (Columns::PerCamera("_iou"), UNIT),
    (Columns::PerCamera("_intersection"), PIXELS),
    (Columns::PerCamera("_union"), PIXELS),
    (Columns::PerCamera("_reference_pixels"), PIXELS),
    (Columns::PerCamera("_segmented_pixels"), PIXELS),
    // Regions of at least one pixel each (`--min-object-area 0` counts every speckle).
    (Columns::PerCamera("_objects_missing"), PIXELS),
    (Columns::PerCamera("_objects_extra"), PIXELS),
    (Columns::PerCamera("_iou_aligned"), UNIT),
    (Columns::PerCamera("_iou_objects"), UNIT),
    (Columns::PerCamera("_iou_walkway"), UNIT),
    (Columns::PerCamera("_iou_real"), UNIT),
    (Columns::Named("r_aligned_cv"), UNIT),
    (Columns::Named("r_real"), UNIT),
    (Columns::Named("r_rel"), NON_NEGATIVE),
    (Columns::Named("drift_axis_deg"), Rule::Range(-45.0, 45.0)),
    (Columns::Named("drift_along_m"), DRIFT_METRES),
    (Columns::Named("drift_across_m"), DRIFT_METRES),
    (Columns::Named("drift_sigma_along_m"), NON_NEGATIVE),
    (Columns::Named("drift_sigma_across_m"), NON_NEGATIVE),
    (Columns::Named("drift_sigma_yaw_deg"), NON_NEGATIVE),
];

impl Rule {
    fn describe(&self) -> String {
        match self {
            Rule::Range(lo, hi) => format!("a finite number in [{lo}, {hi}]"),
            Rule::OneOf(v) => format!("one of {}", v.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ")),
            Rule::NonEmpty => "a non-empty string".to_owned(),
            Rule::Name { empty: false } => {
                format!(
                    "a plain directory name (no `/`, `.`, `..` or control character; at most {MAX_PATH_BYTES} bytes)"
                )
            }
            Rule::Name { empty: true } => format!(
                "empty or a plain directory name (no `/`, `.`, `..` or control character; at most {MAX_PATH_BYTES} bytes)"
            ),
            Rule::Path => format!("a path of at most {MAX_PATH_BYTES} bytes without NUL"),
        }
    }

    fn number_ok(&self, v: f64) -> bool {
        match *self {
            Rule::Range(lo, hi) => v.is_finite() && (lo..=hi).contains(&v),
            Rule::OneOf(_) | Rule::NonEmpty | Rule::Name { .. } | Rule::Path => false,
        }
    }

    fn text_ok(&self, v: &str) -> bool {
        match self {
            Rule::OneOf(allowed) => allowed.contains(&v),
            Rule::NonEmpty => !v.is_empty(),
            Rule::Name { empty } => {
                (*empty || !v.is_empty()) && v.len() <= MAX_PATH_BYTES && crate::output::check_set_name(v).is_ok()
            }
            Rule::Path => v.len() <= MAX_PATH_BYTES && !v.contains('\0'),
            Rule::Range(..) => false,
        }
    }
}

/// The column names a rule covers.
fn names(columns: Columns) -> Vec<String> {
    match columns {
        Columns::Named(n) => vec![n.to_owned()],
        Columns::PerCamera(suffix) => CAMERAS.iter().map(|c| format!("{}{suffix}", camera_prefix(c))).collect(),
    }
}

/// The first problem of one row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Violation {
    /// The row, counted from 0 within the batch checked.
    pub row: usize,
    /// The column.
    pub column: String,
    /// The value found, as text (`null`, `NaN`, `inf`, `1.5`, `"x"`).
    pub value: String,
    /// What the column must hold.
    pub expected: String,
}

/// The outcome of checking one batch.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Check {
    /// Per row, whether it breaks a rule.
    pub bad: Vec<bool>,
    /// The problem of the first bad row (its first column in schema order).
    pub first: Option<Violation>,
    /// How many rows are bad.
    pub count: usize,
}

/// A column's value at `i` as a number, if it is a numeric column.
fn number(column: &ArrayRef, i: usize) -> Option<f64> {
    let any = column.as_any();
    any.downcast_ref::<Float64Array>()
        .map(|a| a.value(i))
        .or_else(|| any.downcast_ref::<UInt8Array>().map(|a| f64::from(a.value(i))))
        .or_else(|| any.downcast_ref::<UInt32Array>().map(|a| f64::from(a.value(i))))
        .or_else(|| any.downcast_ref::<UInt64Array>().map(|a| a.value(i) as f64))
        .or_else(|| any.downcast_ref::<Int64Array>().map(|a| a.value(i) as f64))
}

/// Checks a batch already cast to the manifest's column types (every column of
/// [`crate::manifest::schema`] present, nullable).
pub fn check(batch: &RecordBatch) -> Check {
    let n = batch.num_rows();
    let mut found: Vec<Option<(usize, Violation)>> = vec![None; n];
    let mut note = |i: usize, order: usize, column: &str, value: String, expected: String| {
        if found[i].as_ref().is_none_or(|(o, _)| order < *o) {
            found[i] = Some((order, Violation { row: i, column: column.to_owned(), value, expected }));
        }
    };
    let order: BTreeMap<String, usize> =
        schema().fields().iter().enumerate().map(|(k, f)| (f.name().clone(), k)).collect();
    for field in schema().fields().iter().filter(|f| !f.is_nullable()) {
        let Some(column) = batch.column_by_name(field.name()) else { continue };
        if column.null_count() == 0 {
            continue;
        }
        for i in (0..n).filter(|&i| column.is_null(i)) {
            note(
                i,
                order[field.name()],
                field.name(),
                "null".to_owned(),
                "a value (the column is not nullable)".to_owned(),
            );
        }
    }
    for (columns, rule) in RULES {
        for name in names(*columns) {
            let Some(column) = batch.column_by_name(&name) else { continue };
            let at = order.get(&name).copied().unwrap_or(usize::MAX);
            if let Some(text) = column.as_any().downcast_ref::<StringArray>() {
                for i in (0..n).filter(|&i| text.is_valid(i) && !rule.text_ok(text.value(i))) {
                    note(i, at, &name, format!("{:?}", text.value(i)), rule.describe());
                }
            } else {
                for i in (0..n).filter(|&i| column.is_valid(i)) {
                    if let Some(v) = number(column, i).filter(|&v| !rule.number_ok(v)) {
                        note(i, at, &name, v.to_string(), rule.describe());
                    }
                }
            }
        }
    }
    // Rules between columns: a camera's intersection is part of its union, and a failed row has
    // no R (the scorer writes none: a mean over the cameras that did not fail is another R).
    for cam in CAMERAS {
        let p = camera_prefix(cam);
        let (ni, nu) = (format!("{p}_intersection"), format!("{p}_union"));
        let (Some(inter), Some(union)) = (batch.column_by_name(&ni), batch.column_by_name(&nu)) else { continue };
        let at = order.get(&ni).copied().unwrap_or(usize::MAX);
        for i in (0..n).filter(|&i| inter.is_valid(i) && union.is_valid(i)) {
            if let (Some(a), Some(b)) = (number(inter, i), number(union, i))
                && a > b
            {
                note(i, at, &ni, a.to_string(), format!("at most {nu} ({b})"));
            }
        }
    }
    if let (Some(status), Some(r)) = (
        batch.column_by_name("status").and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned()),
        batch.column_by_name("r"),
    ) {
        let at = order.get("r").copied().unwrap_or(usize::MAX);
        for i in (0..n).filter(|&i| status.is_valid(i) && status.value(i) == STATUS_ERROR && r.is_valid(i)) {
            let v = number(r, i).map_or_else(|| "a value".to_owned(), |v| v.to_string());
            note(i, at, "r", v, "null on a row whose status is `error`".to_owned());
        }
    }
    let bad: Vec<bool> = found.iter().map(Option::is_some).collect();
    let count = bad.iter().filter(|&&b| b).count();
    let first = found.into_iter().flatten().next().map(|(_, v)| v);
    Check { bad, first, count }
}

/// What a file's key-value metadata says about how to read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metadata {
    /// `pgcm.*` keys are present (and the schema version, if stated, is known).
    Present,
    /// No `pgcm.*` key at all: another writer (pyarrow, polars, pandas with their defaults)
    /// re-saved the table and dropped them; only the row columns are known.
    Lost,
}

/// Whether `metadata` holds `pgcm.*` keys, refusing a schema version this build does not read.
///
/// ```
/// use std::collections::BTreeMap;
/// use nrseg_schemas::validate::{Metadata, check_metadata};
/// let m = |k: &str, v: &str| BTreeMap::from([(k.to_owned(), v.to_owned())]);
/// assert_eq!(check_metadata(&m("pgcm.schema_version", "1")), Ok(Metadata::Present));
/// assert_eq!(check_metadata(&m("pandas", "{}")), Ok(Metadata::Lost));
/// assert!(check_metadata(&m("pgcm.schema_version", "99")).is_err());
/// ```
pub fn check_metadata(metadata: &BTreeMap<String, String>) -> Result<Metadata, String> {
    if let Some(v) = metadata.get("pgcm.schema_version")
        && v != SCHEMA_VERSION
    {
        return Err(format!(
            "`pgcm.schema_version` is `{v}`, and this build reads version {SCHEMA_VERSION} (written by a newer \
             pgcm-score?)"
        ));
    }
    Ok(if metadata.keys().any(|k| k.starts_with("pgcm.")) { Metadata::Present } else { Metadata::Lost })
}
