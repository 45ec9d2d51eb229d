//! The PGCM score manifest: one Parquet row per (world, variant, sample), written by
//! `pgcm-score`, filtered by `pgcm-score filter`, read by `nrseg-train` and the report.
//!
//! Per-camera values are plain columns (`cam_front_iou`, `cam_back_left_union`, ...) rather than
//! nested lists, so `SELECT sample_token, r FROM 'scores.parquet' WHERE cam_front_iou < 0.5`
//! works as-is in DuckDB, polars and pyarrow. Provenance (tool version, model hash, execution
//! provider, settings, command line) is stored as Parquet key-value metadata under `pgcm.*`
//! keys. Column-by-column documentation: `docs/manifest.md`.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt8Array, UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::nuscenes::CAMERAS;

/// Version of this layout, stored as `pgcm.schema_version`.
pub const SCHEMA_VERSION: &str = "1";

/// Row status of a scored frame.
pub const STATUS_OK: &str = "ok";
/// Row status of a frame that could not be scored; `error` says why.
pub const STATUS_ERROR: &str = "error";

/// Errors reading or writing a manifest.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// The file could not be opened or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Parquet or Arrow refused the data.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The library's message.
        reason: String,
    },
    /// Something other than a regular file is at the output path.
    #[error("{path}: {reason}")]
    Output {
        /// The output path.
        path: PathBuf,
        /// What is there instead, and why it is not replaced.
        reason: String,
    },
    /// The same (world, variant, sample) appears in two rows.
    #[error(
        "sample {sample} of world `{world}` variant `{variant}` is in {first} and again in {second} \
         (the same manifest given twice, or shards of different runs?)"
    )]
    Duplicate {
        /// World.
        world: String,
        /// Variant.
        variant: String,
        /// Sample token.
        sample: String,
        /// The file of its first row.
        first: PathBuf,
        /// The file of the repeated row.
        second: PathBuf,
    },
    /// One file was given twice (directly, through a directory or a different spelling).
    #[error("{path} is given twice (also as {again})")]
    SameFile {
        /// The first spelling.
        path: PathBuf,
        /// The second.
        again: PathBuf,
    },
    /// A row holds a value no scorer writes (`crate::validate`).
    #[error(transparent)]
    Invalid(Box<InvalidRow>),
    /// The metadata names a layout this build does not read.
    #[error("{path}: {reason}")]
    Version {
        /// The file.
        path: PathBuf,
        /// What it names.
        reason: String,
    },
    /// A column is missing or has the wrong type.
    #[error("{path}: not a PGCM manifest: {reason}")]
    Schema {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The first row of a file that breaks a rule of [`crate::validate`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{path}: row {row} (sample `{sample}`): column `{column}` is {value}, expected {expected} ({count} such row(s) in \
     the file; --allow-invalid drops them)"
)]
pub struct InvalidRow {
    /// The file.
    pub path: PathBuf,
    /// The first bad row, counted from 0 in the file.
    pub row: usize,
    /// Its sample token (as text, possibly empty).
    pub sample: String,
    /// The column.
    pub column: String,
    /// The value found.
    pub value: String,
    /// What the column must hold.
    pub expected: String,
    /// Bad rows in the file.
    pub count: usize,
}

/// One camera's score within a frame.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraScore {
    /// Key-frame sample_data token of the real image.
    pub sample_data_token: String,
    /// Path of the synthetic image that was scored.
    pub image: String,
    /// IoU(M_r, M_s); `None` when the camera was not scored (empty union under the skip rule,
    /// or an error).
    pub iou: Option<f64>,
    /// |M_r ∩ M_s| in pixels at the scoring resolution.
    pub intersection: u64,
    /// |M_r ∪ M_s|.
    pub union: u64,
    /// |M_r|.
    pub reference_pixels: u64,
    /// |M_s|.
    pub segmented_pixels: u64,
    /// `--drift`: IoU(M_r, M_s) with the layout moved by the frame's estimated drift; `None`
    /// without an estimate or when the camera is skipped there.
    #[serde(default)]
    pub iou_aligned: Option<f64>,
    /// IoU of the projected vehicle and pedestrian boxes with the segmenter's vehicle and
    /// person classes, pooled over the two kinds; `None` where neither mask has an object, with
    /// `--reference-mode real` (no projected reference), or when the camera failed.
    #[serde(default)]
    pub iou_objects: Option<f64>,
    /// IoU of the projected walkway (minus the road and the boxes) with the segmenter's
    /// sidewalk; `None` where neither has any, with `--reference-mode real`, or when the camera
    /// failed.
    #[serde(default)]
    pub iou_walkway: Option<f64>,
    /// `--real-cache`: IoU of the same reference (M_r at the real image's geometry) with the
    /// road the same model finds in the real nuScenes image of this camera, in [0, 1]; `None`
    /// without `--real-cache`, where the camera is skipped (both masks empty) or failed.
    #[serde(default)]
    pub iou_real: Option<f64>,
    /// Annotated vehicle and pedestrian boxes (at least `--min-visibility`, visible region at
    /// least `--min-object-area`) whose visible region holds less than a quarter of their class
    /// in M_s's trainId map, 0 or more; `None` where `iou_objects` has no reference to compare
    /// with (`--reference-mode real`, a failed camera).
    #[serde(default)]
    pub objects_missing: Option<u32>,
    /// Connected vehicle or person regions of M_s's trainId map of at least `--min-object-area`
    /// that lie mostly (at least half) outside every annotated box, 0 or more; `None` as for
    /// `objects_missing`.
    #[serde(default)]
    pub objects_extra: Option<u32>,
}

/// `--drift`: the rigid offset of the map (and of the boxes with `--drift-boxes move`) that
/// best explains a frame's road, in the sample's BEV frame (x forward, y left; rotation about
/// the LIDAR_TOP ego position, then translation), and R there.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Drift {
    /// Forward translation, metres.
    pub x_m: f64,
    /// Leftward translation, metres.
    pub y_m: f64,
    /// Counter-clockwise rotation seen from above, degrees.
    pub yaw_deg: f64,
    /// R with the layout moved by the offset.
    pub r_aligned: Option<f64>,
    /// How determined the offset is, in [0, 1]: the mean over the three axes (along the road,
    /// across it, yaw) of `1 - sigma / range` (0 for an axis the search range does not
    /// determine, 1 for one pinned to a point); so an undetermined along-road axis costs a
    /// third, not the whole (docs/scoring.md).
    pub confidence: f64,
    /// The along-road axis the offset is split on: its direction in the BEV frame, degrees
    /// counter-clockwise from x (forward: the ego's heading), in [-45, 45] (the ego's road);
    /// `None` in manifests of pgcm-score 0.1.
    #[serde(default)]
    pub axis_deg: Option<f64>,
    /// The translation's component along the road (along `axis_deg`), metres.
    #[serde(default)]
    pub along_m: Option<f64>,
    /// Its component across the road (`axis_deg` + 90 degrees, to the left), metres.
    #[serde(default)]
    pub across_m: Option<f64>,
    /// Half-width of the interval of along-road offsets whose pooled IoU is within 1 % of the
    /// best, metres, in [0, range]: equal to the search range when the landscape does not
    /// determine the axis (a straight road seen side-on).
    #[serde(default)]
    pub sigma_along_m: Option<f64>,
    /// The same across the road, metres, in [0, range].
    #[serde(default)]
    pub sigma_across_m: Option<f64>,
    /// The same for the rotation, degrees, in [0, range].
    #[serde(default)]
    pub sigma_yaw_deg: Option<f64>,
    /// R with each camera scored at the offset estimated from the other cameras (leave one
    /// camera out), in [0, 1]: unlike `r_aligned`, not raised by fitting a camera's own noise.
    #[serde(default)]
    pub r_aligned_cv: Option<f64>,
}

/// One row: a frame of one world (and variant).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ManifestRow {
    /// World model name.
    pub world: String,
    /// Variant, empty for the default generation.
    pub variant: String,
    /// nuScenes sample token.
    pub sample_token: String,
    /// Its scene.
    pub scene_token: String,
    /// `scene.name`.
    pub scene_name: String,
    /// `log.location`.
    pub location: String,
    /// Sample timestamp, microseconds.
    pub timestamp: i64,
    /// The six cameras in [`CAMERAS`] order.
    pub cameras: Vec<CameraScore>,
    /// The frame score R = mean IoU over the scored cameras, in [0, 1]; `None` when no camera
    /// could be scored or the frame failed.
    pub r: Option<f64>,
    /// How many cameras entered R.
    pub cameras_scored: u8,
    /// [`STATUS_OK`] or [`STATUS_ERROR`].
    pub status: String,
    /// Why the frame failed, if it did.
    pub error: Option<String>,
    /// The estimated drift (`--drift`); `None` without it, for failed frames and for frames
    /// with no road to align.
    #[serde(default)]
    pub drift: Option<Drift>,
    /// The mean of the cameras' `iou_objects` that are present; `None` when none is or the
    /// frame failed.
    #[serde(default)]
    pub r_objects: Option<f64>,
    /// The mean of the cameras' `iou_walkway` that are present; `None` when none is or the
    /// frame failed.
    #[serde(default)]
    pub r_walkway: Option<f64>,
    /// `--real-cache`: R of the same reference scored on the real nuScenes images of the
    /// sample with the same model and settings (the mean of the cameras' `iou_real`), in
    /// [0, 1]; the level R reaches on a real frame, whatever the segmenter.
    #[serde(default)]
    pub r_real: Option<f64>,
    /// `r / r_real`, 0 or more (above 1 when the synthetic frame agrees with the map better
    /// than the real one); `None` where either is missing or `r_real` is 0.
    #[serde(default)]
    pub r_rel: Option<f64>,
    /// The cameras' `objects_missing`, summed; `None` where no camera has it.
    #[serde(default)]
    pub objects_missing: Option<u32>,
    /// The cameras' `objects_extra`, summed; `None` where no camera has it.
    #[serde(default)]
    pub objects_extra: Option<u32>,
}

/// Columns of later schema revisions, with their types: files written before them read as null.
const OPTIONAL_COLUMNS: [(&str, DataType); 18] = [
    ("drift_x_m", DataType::Float64),
    ("drift_y_m", DataType::Float64),
    ("drift_yaw_deg", DataType::Float64),
    ("r_aligned", DataType::Float64),
    ("drift_confidence", DataType::Float64),
    ("r_objects", DataType::Float64),
    ("r_walkway", DataType::Float64),
    ("drift_axis_deg", DataType::Float64),
    ("drift_along_m", DataType::Float64),
    ("drift_across_m", DataType::Float64),
    ("drift_sigma_along_m", DataType::Float64),
    ("drift_sigma_across_m", DataType::Float64),
    ("drift_sigma_yaw_deg", DataType::Float64),
    ("r_aligned_cv", DataType::Float64),
    ("r_real", DataType::Float64),
    ("r_rel", DataType::Float64),
    ("objects_missing", DataType::UInt32),
    ("objects_extra", DataType::UInt32),
];

/// Per-camera columns of later schema revisions, by suffix, with their types: files written
/// before them read as null.
const OPTIONAL_CAMERA_COLUMNS: [(&str, DataType); 6] = [
    ("_iou_aligned", DataType::Float64),
    ("_iou_objects", DataType::Float64),
    ("_iou_walkway", DataType::Float64),
    ("_iou_real", DataType::Float64),
    ("_objects_missing", DataType::UInt32),
    ("_objects_extra", DataType::UInt32),
];

/// Whether `name` is a column older manifests may lack ([`OPTIONAL_COLUMNS`] and every camera's
/// [`OPTIONAL_CAMERA_COLUMNS`]).
fn optional_column(name: &str) -> bool {
    OPTIONAL_COLUMNS.iter().any(|(c, _)| *c == name) || OPTIONAL_CAMERA_COLUMNS.iter().any(|(s, _)| name.ends_with(s))
}

/// Column-name prefix of a camera: `CAM_FRONT_LEFT` -> `cam_front_left`.
pub fn camera_prefix(channel: &str) -> String {
    channel.to_ascii_lowercase()
}

/// The manifest's Arrow schema.
pub fn schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("world", DataType::Utf8, false),
        Field::new("variant", DataType::Utf8, false),
        Field::new("sample_token", DataType::Utf8, false),
        Field::new("scene_token", DataType::Utf8, false),
        Field::new("scene_name", DataType::Utf8, false),
        Field::new("location", DataType::Utf8, false),
        Field::new("timestamp", DataType::Int64, false),
    ];
    for cam in CAMERAS {
        let p = camera_prefix(cam);
        fields.extend([
            Field::new(format!("{p}_sample_data_token"), DataType::Utf8, false),
            Field::new(format!("{p}_image"), DataType::Utf8, false),
            Field::new(format!("{p}_iou"), DataType::Float64, true),
            Field::new(format!("{p}_intersection"), DataType::UInt64, false),
            Field::new(format!("{p}_union"), DataType::UInt64, false),
            Field::new(format!("{p}_reference_pixels"), DataType::UInt64, false),
            Field::new(format!("{p}_segmented_pixels"), DataType::UInt64, false),
        ]);
        fields.extend(OPTIONAL_CAMERA_COLUMNS.map(|(suffix, t)| Field::new(format!("{p}{suffix}"), t, true)));
    }
    fields.extend([
        Field::new("r", DataType::Float64, true),
        Field::new("cameras_scored", DataType::UInt8, false),
        Field::new("status", DataType::Utf8, false),
        Field::new("error", DataType::Utf8, true),
    ]);
    fields.extend(OPTIONAL_COLUMNS.map(|(name, t)| Field::new(name, t, true)));
    Arc::new(Schema::new(fields))
}

fn strings<'a>(rows: &'a [ManifestRow], f: impl Fn(&'a ManifestRow) -> &'a str) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
}

fn camera(row: &ManifestRow, i: usize) -> &CameraScore {
    &row.cameras[i]
}

/// The rows as one Arrow record batch (every row must hold six cameras).
pub fn to_batch(rows: &[ManifestRow]) -> RecordBatch {
    assert!(rows.iter().all(|r| r.cameras.len() == CAMERAS.len()), "every manifest row holds six cameras");
    let mut cols: Vec<ArrayRef> = vec![
        strings(rows, |r| &r.world),
        strings(rows, |r| &r.variant),
        strings(rows, |r| &r.sample_token),
        strings(rows, |r| &r.scene_token),
        strings(rows, |r| &r.scene_name),
        strings(rows, |r| &r.location),
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.timestamp))),
    ];
    for i in 0..CAMERAS.len() {
        let u64s = |f: fn(&CameraScore) -> u64| -> ArrayRef {
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| f(camera(r, i)))))
        };
        let f64s = |f: fn(&CameraScore) -> Option<f64>| -> ArrayRef {
            Arc::new(rows.iter().map(|r| f(camera(r, i))).collect::<Float64Array>())
        };
        let u32s = |f: fn(&CameraScore) -> Option<u32>| -> ArrayRef {
            Arc::new(rows.iter().map(|r| f(camera(r, i))).collect::<UInt32Array>())
        };
        cols.extend([
            strings(rows, move |r| &camera(r, i).sample_data_token),
            strings(rows, move |r| &camera(r, i).image),
            f64s(|c| c.iou),
            u64s(|c| c.intersection),
            u64s(|c| c.union),
            u64s(|c| c.reference_pixels),
            u64s(|c| c.segmented_pixels),
            f64s(|c| c.iou_aligned),
            f64s(|c| c.iou_objects),
            f64s(|c| c.iou_walkway),
            f64s(|c| c.iou_real),
            u32s(|c| c.objects_missing),
            u32s(|c| c.objects_extra),
        ]);
    }
    cols.extend([
        Arc::new(rows.iter().map(|r| r.r).collect::<Float64Array>()) as ArrayRef,
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.cameras_scored))),
        strings(rows, |r| &r.status),
        Arc::new(rows.iter().map(|r| r.error.as_deref()).collect::<StringArray>()),
    ]);
    let drift = |f: fn(&Drift) -> Option<f64>| -> ArrayRef {
        Arc::new(rows.iter().map(|r| r.drift.as_ref().and_then(f)).collect::<Float64Array>())
    };
    cols.extend([
        drift(|d| Some(d.x_m)),
        drift(|d| Some(d.y_m)),
        drift(|d| Some(d.yaw_deg)),
        drift(|d| d.r_aligned),
        drift(|d| Some(d.confidence)),
        Arc::new(rows.iter().map(|r| r.r_objects).collect::<Float64Array>()),
        Arc::new(rows.iter().map(|r| r.r_walkway).collect::<Float64Array>()),
        drift(|d| d.axis_deg),
        drift(|d| d.along_m),
        drift(|d| d.across_m),
        drift(|d| d.sigma_along_m),
        drift(|d| d.sigma_across_m),
        drift(|d| d.sigma_yaw_deg),
        drift(|d| d.r_aligned_cv),
        Arc::new(rows.iter().map(|r| r.r_real).collect::<Float64Array>()),
        Arc::new(rows.iter().map(|r| r.r_rel).collect::<Float64Array>()),
        Arc::new(rows.iter().map(|r| r.objects_missing).collect::<UInt32Array>()),
        Arc::new(rows.iter().map(|r| r.objects_extra).collect::<UInt32Array>()),
    ]);
    RecordBatch::try_new(schema(), cols).expect("columns match the schema")
}

struct Columns<'a> {
    batch: &'a RecordBatch,
    path: &'a Path,
}

impl<'a> Columns<'a> {
    fn get<T: 'static>(&self, name: &str) -> Result<&'a T, ManifestError> {
        self.batch.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<T>()).ok_or_else(|| {
            ManifestError::Schema {
                path: self.path.to_path_buf(),
                reason: format!("column `{name}` is missing or has the wrong type"),
            }
        })
    }
}

fn opt_f64(a: &Float64Array, i: usize) -> Option<f64> {
    a.is_valid(i).then(|| a.value(i))
}

fn opt_u32(a: &UInt32Array, i: usize) -> Option<u32> {
    a.is_valid(i).then(|| a.value(i))
}

/// `batch`'s manifest columns cast to the manifest's own types. Other writers store the same
/// values under other types: pandas 3 writes its strings as `large_string`, Spark may widen the
/// unsigned counts. Extra columns (a pandas index) are left out.
fn normalised(batch: &RecordBatch, path: &Path) -> Result<RecordBatch, ManifestError> {
    let want = schema();
    let schema_error = |reason: String| ManifestError::Schema { path: path.to_path_buf(), reason };
    let mut fields = Vec::with_capacity(want.fields().len());
    let mut columns = Vec::with_capacity(want.fields().len());
    for field in want.fields() {
        let name = field.name();
        let column = match batch.column_by_name(name) {
            Some(c) => c,
            None if optional_column(name) => {
                fields.push(field.as_ref().clone().with_nullable(true));
                columns.push(arrow_array::new_null_array(field.data_type(), batch.num_rows()));
                continue;
            }
            None => return Err(schema_error(format!("column `{name}` is missing"))),
        };
        let column = if column.data_type() == field.data_type() {
            Arc::clone(column)
        } else {
            let mismatch = |why: String| {
                schema_error(format!(
                    "column `{name}` is {} where {} is expected{why}",
                    column.data_type(),
                    field.data_type()
                ))
            };
            // Another writer may store a string as large_string or a count as int64, but a
            // string where a number belongs (or a number where a string does: an int32
            // `status` would read as "0" and "1", every row failed) is no manifest.
            if !same_kind(column.data_type(), field.data_type()) {
                return Err(mismatch(String::new()));
            }
            let cast = arrow_cast::cast(column, field.data_type()).map_err(|e| mismatch(format!(": {e}")))?;
            if let Some(i) = lossy_row(column, &cast) {
                let value = arrow_cast::display::array_value_to_string(column, i).unwrap_or_default();
                return Err(mismatch(format!(": row {i} holds {value}, which {} cannot hold", field.data_type())));
            }
            cast
        };
        fields.push(field.as_ref().clone().with_nullable(true));
        columns.push(column);
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns).map_err(|e| schema_error(e.to_string()))
}

/// Whether a column of type `found` may be cast to `want` without changing what it means:
/// strings to strings, numbers to numbers, and an all-null column (pyarrow's `null` type) to
/// anything.
fn same_kind(found: &DataType, want: &DataType) -> bool {
    fn string(t: &DataType) -> bool {
        match t {
            DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View => true,
            DataType::Dictionary(_, v) => string(v),
            _ => false,
        }
    }
    *found == DataType::Null || (string(found) && string(want)) || (found.is_numeric() && want.is_numeric())
}

/// The first row whose value the cast lost: made null (out of range, e.g. a negative count), or
/// a fractional number cut to an integer.
fn lossy_row(before: &ArrayRef, after: &ArrayRef) -> Option<usize> {
    let lost = (0..before.len()).find(|&i| before.is_valid(i) && after.is_null(i));
    if lost.is_some() || !before.data_type().is_floating() || after.data_type().is_floating() {
        return lost;
    }
    let (b, a) =
        (arrow_cast::cast(before, &DataType::Float64).ok()?, arrow_cast::cast(after, &DataType::Float64).ok()?);
    let (b, a) = (b.as_any().downcast_ref::<Float64Array>()?, a.as_any().downcast_ref::<Float64Array>()?);
    (0..b.len()).find(|&i| b.is_valid(i) && b.value(i) != a.value(i))
}

/// The rows of a record batch read from `path` (named in errors).
pub fn from_batch(batch: &RecordBatch, path: &Path) -> Result<Vec<ManifestRow>, ManifestError> {
    let batch = &normalised(batch, path)?;
    let c = Columns { batch, path };
    let s = |n: &str| c.get::<StringArray>(n);
    let (world, variant, sample, scene, scene_name, location) =
        (s("world")?, s("variant")?, s("sample_token")?, s("scene_token")?, s("scene_name")?, s("location")?);
    let timestamp = c.get::<Int64Array>("timestamp")?;
    let r = c.get::<Float64Array>("r")?;
    let scored = c.get::<UInt8Array>("cameras_scored")?;
    let (status, error) = (s("status")?, s("error")?);
    let mut cams = Vec::new();
    for cam in CAMERAS {
        let p = camera_prefix(cam);
        let u = |n: &str| c.get::<UInt64Array>(&format!("{p}_{n}"));
        cams.push((
            s(&format!("{p}_sample_data_token"))?,
            s(&format!("{p}_image"))?,
            c.get::<Float64Array>(&format!("{p}_iou"))?,
            u("intersection")?,
            u("union")?,
            u("reference_pixels")?,
            u("segmented_pixels")?,
            c.get::<Float64Array>(&format!("{p}_iou_aligned"))?,
            c.get::<Float64Array>(&format!("{p}_iou_objects"))?,
            c.get::<Float64Array>(&format!("{p}_iou_walkway"))?,
            c.get::<Float64Array>(&format!("{p}_iou_real"))?,
            c.get::<UInt32Array>(&format!("{p}_objects_missing"))?,
            c.get::<UInt32Array>(&format!("{p}_objects_extra"))?,
        ));
    }
    let f = |n: &str| c.get::<Float64Array>(n);
    let (dx, dy, dyaw, r_aligned, confidence) =
        (f("drift_x_m")?, f("drift_y_m")?, f("drift_yaw_deg")?, f("r_aligned")?, f("drift_confidence")?);
    let (r_objects, r_walkway) = (f("r_objects")?, f("r_walkway")?);
    let (axis, along, across) = (f("drift_axis_deg")?, f("drift_along_m")?, f("drift_across_m")?);
    let (s_along, s_across, s_yaw) = (f("drift_sigma_along_m")?, f("drift_sigma_across_m")?, f("drift_sigma_yaw_deg")?);
    let (r_aligned_cv, r_real, r_rel) = (f("r_aligned_cv")?, f("r_real")?, f("r_rel")?);
    let (missing, extra) = (c.get::<UInt32Array>("objects_missing")?, c.get::<UInt32Array>("objects_extra")?);
    Ok((0..batch.num_rows())
        .map(|i| ManifestRow {
            world: world.value(i).to_owned(),
            variant: variant.value(i).to_owned(),
            sample_token: sample.value(i).to_owned(),
            scene_token: scene.value(i).to_owned(),
            scene_name: scene_name.value(i).to_owned(),
            location: location.value(i).to_owned(),
            timestamp: timestamp.value(i),
            cameras: cams
                .iter()
                .map(|(sd, img, iou, inter, uni, rp, sp, aligned, objects, walkway, real, cam_missing, cam_extra)| {
                    CameraScore {
                        sample_data_token: sd.value(i).to_owned(),
                        image: img.value(i).to_owned(),
                        iou: opt_f64(iou, i),
                        intersection: inter.value(i),
                        union: uni.value(i),
                        reference_pixels: rp.value(i),
                        segmented_pixels: sp.value(i),
                        iou_aligned: opt_f64(aligned, i),
                        iou_objects: opt_f64(objects, i),
                        iou_walkway: opt_f64(walkway, i),
                        iou_real: opt_f64(real, i),
                        objects_missing: opt_u32(cam_missing, i),
                        objects_extra: opt_u32(cam_extra, i),
                    }
                })
                .collect(),
            r: opt_f64(r, i),
            cameras_scored: scored.value(i),
            status: status.value(i).to_owned(),
            error: error.is_valid(i).then(|| error.value(i).to_owned()),
            drift: dx.is_valid(i).then(|| Drift {
                x_m: dx.value(i),
                y_m: opt_f64(dy, i).unwrap_or_default(),
                yaw_deg: opt_f64(dyaw, i).unwrap_or_default(),
                r_aligned: opt_f64(r_aligned, i),
                confidence: opt_f64(confidence, i).unwrap_or_default(),
                axis_deg: opt_f64(axis, i),
                along_m: opt_f64(along, i),
                across_m: opt_f64(across, i),
                sigma_along_m: opt_f64(s_along, i),
                sigma_across_m: opt_f64(s_across, i),
                sigma_yaw_deg: opt_f64(s_yaw, i),
                r_aligned_cv: opt_f64(r_aligned_cv, i),
            }),
            r_objects: opt_f64(r_objects, i),
            r_walkway: opt_f64(r_walkway, i),
            r_real: opt_f64(r_real, i),
            r_rel: opt_f64(r_rel, i),
            objects_missing: opt_u32(missing, i),
            objects_extra: opt_u32(extra, i),
        })
        .collect())
}

/// A manifest read from disk: its rows and its `pgcm.*` metadata.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Manifest {
    /// Rows in file order.
    pub rows: Vec<ManifestRow>,
    /// Key-value metadata of the Parquet footer.
    pub metadata: BTreeMap<String, String>,
    /// Rows dropped because they broke a rule of [`crate::validate`] ([`InvalidRows::Drop`]).
    pub dropped_invalid: usize,
}

/// What a reader does with a row that breaks a rule of [`crate::validate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum InvalidRows {
    /// An error naming the column and the first bad row ([`ManifestError::Invalid`]).
    #[default]
    Refuse,
    /// Drop the bad rows, count them and warn once per file (`--allow-invalid`).
    Drop,
}

/// How manifests are read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReadOptions {
    /// Repeated (world, variant, sample) keys.
    pub duplicates: Duplicates,
    /// Rows with values no scorer writes.
    pub invalid: InvalidRows,
}

/// Reads one manifest file, refusing invalid rows.
pub fn read(path: &Path) -> Result<Manifest, ManifestError> {
    read_with(path, InvalidRows::Refuse)
}

/// Largest manifest file read (a Parquet file of millions of rows is a few GB).
pub const MAX_MANIFEST_BYTES: u64 = 64 << 30;

/// Reads one manifest file through the validation pass ([`crate::validate`]): a schema version
/// this build does not read is refused, and rows breaking a rule are refused or dropped as
/// `invalid` says; `pgcm.*` metadata without a schema version is read as this version with a
/// warning.
pub fn read_with(path: &Path, invalid: InvalidRows) -> Result<Manifest, ManifestError> {
    let fmt = |e: &dyn std::fmt::Display| ManifestError::Format { path: path.to_path_buf(), reason: e.to_string() };
    // A regular file (a FIFO would block the open, a device never end); Parquet's footer, and
    // so the metadata read, is bounded by the file's size.
    crate::limits::check_input_file(path, MAX_MANIFEST_BYTES).map_err(|e| match e {
        crate::limits::InputError::Io { path, source } => ManifestError::Io { path, source },
        other => fmt(&other),
    })?;
    let file = File::open(path).map_err(|source| ManifestError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| fmt(&e))?;
    let metadata: BTreeMap<String, String> = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| kv.iter().map(|e| (e.key.clone(), e.value.clone().unwrap_or_default())).collect())
        .unwrap_or_default();
    crate::validate::check_metadata(&metadata)
        .map_err(|reason| ManifestError::Version { path: path.to_path_buf(), reason })?;
    if metadata.keys().any(|k| k.starts_with("pgcm.")) && !metadata.contains_key("pgcm.schema_version") {
        tracing::warn!(
            manifest = %path.display(),
            "has pgcm.* metadata but no pgcm.schema_version (edited by hand, or written before versions were \
             recorded): read as version {SCHEMA_VERSION}"
        );
    }
    let (mut rows, mut offset, mut dropped) = (Vec::new(), 0, 0);
    let mut first_dropped = None;
    for batch in builder.build().map_err(|e| fmt(&e))? {
        let batch = normalised(&batch.map_err(|e| fmt(&e))?, path)?;
        let check = crate::validate::check(&batch);
        let batch = match (&check.first, invalid) {
            (None, _) => batch,
            (Some(v), InvalidRows::Refuse) => {
                let sample = batch
                    .column_by_name("sample_token")
                    .and_then(|c| c.as_any().downcast_ref::<StringArray>())
                    .filter(|c| c.is_valid(v.row))
                    .map_or_else(String::new, |c| c.value(v.row).to_owned());
                return Err(ManifestError::Invalid(Box::new(InvalidRow {
                    path: path.to_path_buf(),
                    row: offset + v.row,
                    sample,
                    column: v.column.clone(),
                    value: v.value.clone(),
                    expected: v.expected.clone(),
                    count: check.count,
                })));
            }
            (Some(v), InvalidRows::Drop) => {
                first_dropped.get_or_insert_with(|| (offset + v.row, v.column.clone(), v.value.clone()));
                dropped += check.count;
                let keep: arrow_array::BooleanArray = check.bad.iter().map(|&b| Some(!b)).collect();
                arrow_select::filter::filter_record_batch(&batch, &keep).map_err(|e| fmt(&e))?
            }
        };
        offset += check.bad.len();
        rows.extend(from_batch(&batch, path)?);
    }
    if let Some((row, column, value)) = first_dropped {
        tracing::warn!(
            "{}: dropped {dropped} invalid row(s) (--allow-invalid; the first, row {row}, has `{column}` = {value})",
            path.display()
        );
    }
    Ok(Manifest { rows, metadata, dropped_invalid: dropped })
}

/// What [`read_all_with`] does with a (world, variant, sample) that appears more than once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Duplicates {
    /// An error naming both files ([`ManifestError::Duplicate`], [`ManifestError::SameFile`]).
    #[default]
    Refuse,
    /// Keep the first row (in the order the paths are given) and warn about the rest.
    KeepFirst,
}

/// The file name of shard `index` of `count` in a sharded run's output directory.
///
/// ```
/// use nrseg_schemas::manifest::{parse_shard_file_name, shard_file_name};
/// assert_eq!(shard_file_name(3, 8), "shard-0003-of-0008.parquet");
/// assert_eq!(parse_shard_file_name("shard-0003-of-0008.parquet"), Some((3, 8)));
/// assert_eq!(parse_shard_file_name("scores.parquet"), None);
/// ```
pub fn shard_file_name(index: usize, count: usize) -> String {
    format!("shard-{index:04}-of-{count:04}.parquet")
}

/// The (index, count) a shard file name holds, if it is one a run can have written: `0 <= K <
/// N <=` [`MAX_SHARDS`] (a `shard-0001-of-99999999999.parquet` is read as a plain manifest).
///
/// ```
/// use nrseg_schemas::manifest::parse_shard_file_name;
/// assert_eq!(parse_shard_file_name("shard-0001-of-99999999999.parquet"), None);
/// assert_eq!(parse_shard_file_name("shard-0004-of-0004.parquet"), None);
/// ```
pub fn parse_shard_file_name(name: &str) -> Option<(usize, usize)> {
    let (k, n) = name.strip_prefix("shard-")?.strip_suffix(".parquet")?.split_once("-of-")?;
    let (k, n): (usize, usize) = (k.parse().ok()?, n.parse().ok()?);
    (k < n && n <= MAX_SHARDS).then_some((k, n))
}

/// Most shards a run may have ([`crate::limits::MAX_SHARDS`]).
pub use crate::limits::MAX_SHARDS;

/// Missing shard indices named in the warning about an incomplete shard set.
const MISSING_SHARDS_SHOWN: usize = 10;

/// Warns when the shard files among `files` do not form whole runs: per directory, shards of runs
/// with different N, or an index of 0..N missing (its frames are then not in the statistics).
fn warn_incomplete_shards(files: &[PathBuf]) {
    let mut by_dir: BTreeMap<&Path, BTreeMap<usize, Vec<usize>>> = BTreeMap::new();
    for f in files {
        if let Some((k, n)) = f.file_name().and_then(|n| n.to_str()).and_then(parse_shard_file_name) {
            by_dir.entry(f.parent().unwrap_or(Path::new(""))).or_default().entry(n).or_default().push(k);
        }
    }
    for (dir, runs) in by_dir {
        if runs.len() > 1 {
            let counts: Vec<String> = runs.keys().map(ToString::to_string).collect();
            tracing::warn!("{} holds shards of runs with different N ({})", dir.display(), counts.join(", "));
        }
        for (n, mut present) in runs {
            present.sort_unstable();
            present.dedup();
            let absent = n - present.len();
            if absent > 0 {
                let shown: Vec<String> = (0..n)
                    .filter(|k| present.binary_search(k).is_err())
                    .take(MISSING_SHARDS_SHOWN)
                    .map(|k| k.to_string())
                    .collect();
                let more =
                    if absent > shown.len() { format!(" and {} more", absent - shown.len()) } else { String::new() };
                tracing::warn!(
                    "{} holds {} of {n} shards (missing: {}{more}); the rows of the missing shards are not included",
                    dir.display(),
                    present.len(),
                    shown.join(", ")
                );
            }
        }
    }
}

/// Whether `metadata` holds any `pgcm.*` key (a manifest another writer re-saved has none).
pub fn has_pgcm_metadata(metadata: &BTreeMap<String, String>) -> bool {
    metadata.keys().any(|k| k.starts_with("pgcm."))
}

/// [`read_all_with`] refusing duplicates: what a training run and every combining command
/// want by default.
pub fn read_all(paths: &[PathBuf]) -> Result<Manifest, ManifestError> {
    read_all_with(paths, Duplicates::Refuse)
}

/// Reads manifests from files and directories (every `*.parquet` inside, sorted by name: the
/// shards of one run), concatenating their rows; metadata is taken from the first file. A
/// (world, variant, sample) in more than one row, or a file reached twice, is handled as
/// `duplicates` says; an incomplete set of shard files is warned about.
pub fn read_all_with(paths: &[PathBuf], duplicates: Duplicates) -> Result<Manifest, ManifestError> {
    read_many(paths, &ReadOptions { duplicates, ..ReadOptions::default() })
}

/// [`read_all_with`] under `options`, every file through [`read_with`]. Files whose `pgcm.*`
/// metadata is gone (re-saved by another writer) are named in one warning: their rows read,
/// their provenance and settings are unknown.
pub fn read_many(paths: &[PathBuf], options: &ReadOptions) -> Result<Manifest, ManifestError> {
    let duplicates = options.duplicates;
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let entries = std::fs::read_dir(p).map_err(|source| ManifestError::Io { path: p.clone(), source })?;
            let mut shard: Vec<PathBuf> = entries
                .filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|f| f.extension().is_some_and(|e| e == "parquet"))
                .collect();
            shard.sort();
            files.extend(shard);
        } else {
            files.push(p.clone());
        }
    }
    warn_incomplete_shards(&files);
    let mut canonical: std::collections::HashMap<PathBuf, &Path> = std::collections::HashMap::new();
    let mut keys = RowKeys::new(duplicates);
    let mut out = Manifest::default();
    let mut lost: Vec<&Path> = Vec::new();
    for (i, f) in files.iter().enumerate() {
        let real = f.canonicalize().map_err(|source| ManifestError::Io { path: f.clone(), source })?;
        if let Some(&earlier) = canonical.get(&real) {
            match duplicates {
                Duplicates::Refuse => {
                    return Err(ManifestError::SameFile { path: earlier.to_path_buf(), again: f.clone() });
                }
                Duplicates::KeepFirst => {
                    tracing::warn!("{} is given twice (also as {}); read once", earlier.display(), f.display());
                    continue;
                }
            }
        }
        canonical.insert(real, f);
        let m = read_with(f, options.invalid)?;
        if !has_pgcm_metadata(&m.metadata) {
            lost.push(f.as_path());
        }
        out.dropped_invalid += m.dropped_invalid;
        if i == 0 {
            out.metadata = m.metadata;
        }
        for row in m.rows {
            if keys.admit(&row, f)? {
                out.rows.push(row);
            }
        }
    }
    keys.finish();
    if let Some(first) = lost.first() {
        let more = if lost.len() > 1 { format!(" and {} more file(s)", lost.len() - 1) } else { String::new() };
        tracing::warn!(
            "{}{more}: no pgcm.* metadata (re-saved by pyarrow, polars or pandas with their defaults?); reading the \
             row columns only: world roots, settings and provenance are unknown",
            first.display()
        );
    }
    Ok(out)
}

/// The (world, variant, sample) keys of rows combined from several files, and what to do with a
/// key seen twice: [`read_all_with`] and the report, which reads its sources one by one, use it.
#[derive(Debug)]
pub struct RowKeys {
    first: std::collections::HashMap<(String, String, String), PathBuf>,
    duplicates: Duplicates,
    dropped: usize,
}

impl RowKeys {
    /// No keys yet.
    pub fn new(duplicates: Duplicates) -> Self {
        RowKeys { first: std::collections::HashMap::new(), duplicates, dropped: 0 }
    }

    /// Whether `row`, read from `file`, is the first of its key and so to be kept; a repeated key
    /// is dropped ([`Duplicates::KeepFirst`]) or an error naming both files.
    pub fn admit(&mut self, row: &ManifestRow, file: &Path) -> Result<bool, ManifestError> {
        let key = (row.world.clone(), row.variant.clone(), row.sample_token.clone());
        match (self.first.get(&key), self.duplicates) {
            (None, _) => {
                self.first.insert(key, file.to_path_buf());
                Ok(true)
            }
            (Some(_), Duplicates::KeepFirst) => {
                self.dropped += 1;
                Ok(false)
            }
            (Some(first), Duplicates::Refuse) => Err(ManifestError::Duplicate {
                world: key.0,
                variant: key.1,
                sample: key.2,
                first: first.clone(),
                second: file.to_path_buf(),
            }),
        }
    }

    /// Warns how many rows were dropped, if any.
    pub fn finish(self) {
        if self.dropped > 0 {
            tracing::warn!(
                "dropped {} repeated (world, variant, sample) row(s), keeping the first of each",
                self.dropped
            );
        }
    }
}

/// Checks before any work that a manifest can be written at `path`
/// ([`crate::output::check_file`]): nothing but a regular file may be there (a directory, a
/// symlink, a FIFO or a device such as `/dev/null` is refused, because the atomic write replaces
/// whatever is at the path), and its directory (created if missing) must take a new file.
pub fn check_output(path: &Path) -> Result<(), ManifestError> {
    crate::output::check_file(path).map_err(output_error)
}

/// [`check_output`] for a manifest made from `inputs` (`filter`): it must be none of them and
/// lie in no input directory ([`crate::output::check_not_input`]).
pub fn check_output_of(path: &Path, inputs: &[PathBuf]) -> Result<(), ManifestError> {
    check_output(path)?;
    crate::output::check_not_input(path, inputs).map_err(output_error)
}

fn output_error(e: crate::output::OutputError) -> ManifestError {
    match e {
        crate::output::OutputError::Refused { path, reason } => ManifestError::Output { path, reason },
        crate::output::OutputError::Io { path, source } => ManifestError::Io { path, source },
    }
}

/// Writes `rows` with `metadata` to `path` atomically (temporary sibling, then rename, with the
/// permissions a new file gets under the umask), zstd compressed, in row groups of 4096 rows.
/// Something other than a regular file at `path` is refused ([`check_output`]).
pub fn write(path: &Path, rows: &[ManifestRow], metadata: &BTreeMap<String, String>) -> Result<(), ManifestError> {
    let fmt = |e: &dyn std::fmt::Display| ManifestError::Format { path: path.to_path_buf(), reason: e.to_string() };
    let io = |source: std::io::Error| ManifestError::Io { path: path.to_path_buf(), source };
    let dir = crate::output::parent_dir(path);
    crate::output::check_replaceable(path).map_err(output_error)?;
    let tmp = crate::atomic::temp_sibling(dir).map_err(io)?;
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("valid zstd level")))
        .set_max_row_group_row_count(Some(4096))
        .build();
    let mut writer =
        ArrowWriter::try_new(tmp.as_file().try_clone().map_err(io)?, schema(), Some(props)).map_err(|e| fmt(&e))?;
    for chunk in rows.chunks(4096) {
        writer.write(&to_batch(chunk)).map_err(|e| fmt(&e))?;
    }
    for (k, v) in metadata {
        writer.append_key_value_metadata(KeyValue::new(k.clone(), v.clone()));
    }
    writer.close().map_err(|e| fmt(&e))?;
    tmp.as_file().sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}
