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

use arrow::array::{Array, ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt8Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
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
    /// A column is missing or has the wrong type.
    #[error("{path}: not a PGCM manifest: {reason}")]
    Schema {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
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
    }
    fields.extend([
        Field::new("r", DataType::Float64, true),
        Field::new("cameras_scored", DataType::UInt8, false),
        Field::new("status", DataType::Utf8, false),
        Field::new("error", DataType::Utf8, true),
    ]);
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
        cols.extend([
            strings(rows, move |r| &camera(r, i).sample_data_token),
            strings(rows, move |r| &camera(r, i).image),
            Arc::new(rows.iter().map(|r| camera(r, i).iou).collect::<Float64Array>()) as ArrayRef,
            u64s(|c| c.intersection),
            u64s(|c| c.union),
            u64s(|c| c.reference_pixels),
            u64s(|c| c.segmented_pixels),
        ]);
    }
    cols.extend([
        Arc::new(rows.iter().map(|r| r.r).collect::<Float64Array>()) as ArrayRef,
        Arc::new(UInt8Array::from_iter_values(rows.iter().map(|r| r.cameras_scored))),
        strings(rows, |r| &r.status),
        Arc::new(rows.iter().map(|r| r.error.as_deref()).collect::<StringArray>()),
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

/// The rows of a record batch read from `path` (named in errors).
pub fn from_batch(batch: &RecordBatch, path: &Path) -> Result<Vec<ManifestRow>, ManifestError> {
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
        ));
    }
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
                .map(|(sd, img, iou, inter, uni, rp, sp)| CameraScore {
                    sample_data_token: sd.value(i).to_owned(),
                    image: img.value(i).to_owned(),
                    iou: opt_f64(iou, i),
                    intersection: inter.value(i),
                    union: uni.value(i),
                    reference_pixels: rp.value(i),
                    segmented_pixels: sp.value(i),
                })
                .collect(),
            r: opt_f64(r, i),
            cameras_scored: scored.value(i),
            status: status.value(i).to_owned(),
            error: error.is_valid(i).then(|| error.value(i).to_owned()),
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
}

/// Reads one manifest file.
pub fn read(path: &Path) -> Result<Manifest, ManifestError> {
    let fmt = |e: &dyn std::fmt::Display| ManifestError::Format { path: path.to_path_buf(), reason: e.to_string() };
    let file = File::open(path).map_err(|source| ManifestError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| fmt(&e))?;
    let metadata = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| kv.iter().map(|e| (e.key.clone(), e.value.clone().unwrap_or_default())).collect())
        .unwrap_or_default();
    let mut rows = Vec::new();
    for batch in builder.build().map_err(|e| fmt(&e))? {
        rows.extend(from_batch(&batch.map_err(|e| fmt(&e))?, path)?);
    }
    Ok(Manifest { rows, metadata })
}

/// Reads manifests from files and directories (every `*.parquet` inside, sorted by name: the
/// shards of one run), concatenating their rows; metadata is taken from the first file.
pub fn read_all(paths: &[PathBuf]) -> Result<Manifest, ManifestError> {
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
    let mut out = Manifest::default();
    for (i, f) in files.iter().enumerate() {
        let m = read(f)?;
        if i == 0 {
            out.metadata = m.metadata;
        }
        out.rows.extend(m.rows);
    }
    Ok(out)
}

/// Writes `rows` with `metadata` to `path` atomically (temporary sibling, then rename), zstd
/// compressed, in row groups of 4096 rows.
pub fn write(path: &Path, rows: &[ManifestRow], metadata: &BTreeMap<String, String>) -> Result<(), ManifestError> {
    let fmt = |e: &dyn std::fmt::Display| ManifestError::Format { path: path.to_path_buf(), reason: e.to_string() };
    let io = |source: std::io::Error| ManifestError::Io { path: path.to_path_buf(), source };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(io)?;
    let tmp = tempfile::NamedTempFile::new_in(dir).map_err(io)?;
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
