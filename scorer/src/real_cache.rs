//! The real images' trainId maps, kept once per dataset and model (`pgcm-score --real-cache
//! DIR`): what `r_real` scores the reference on.
//!
//! The real frames' M_s do not depend on the world being scored, so segmenting them again for
//! every world (and every resume) would double the cost of scoring for nothing. A cache
//! directory holds one [`CacheKey`] (`DIR/pgcm-real-cache.json`: the dataset's identity, the
//! model's SHA-256, how M_s is produced and at which size) and one 8-bit trainId PNG per real
//! image at the scoring size, `DIR/<CAM>/<basename>.png`. A run whose key differs is refused
//! with both keys named, field by field; a directory holding other files but no key is refused
//! too, so the tool never writes into a directory it did not make a cache.
//!
//! Every file is written to a temporary sibling and renamed into place, the key without
//! replacing one another run wrote first, so runs sharing a cache never see a half-written map
//! and the last of two identical writes wins. Reads are bounded ([`MAX_KEY_BYTES`],
//! [`max_map_bytes`]) and checked (8-bit grey, the scoring size); a map that fails is segmented
//! again and replaced, with a warning.

use std::io::Read;
use std::path::{Path, PathBuf};

use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use sha2::Digest;

use crate::segment::SegmentationRecord;

/// The key file's name inside the cache directory.
pub const KEY_FILE: &str = "pgcm-real-cache.json";
/// The layout version of a cache directory.
pub const FORMAT: u32 = 1;
/// The largest key file read, bytes.
pub const MAX_KEY_BYTES: u64 = 64 * 1024;

/// The largest trainId map file read for `(width, height)`, bytes: one byte per pixel (an
/// uncompressed PNG) plus room for its headers.
pub fn max_map_bytes((w, h): (u32, u32)) -> u64 {
    u64::from(w) * u64::from(h) + u64::from(h) * 8 + 64 * 1024
}

/// Errors opening a cache.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The directory or its key could not be read or written.
    #[error("--real-cache {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The key file is not a cache key.
    #[error("--real-cache {path}: not a pgcm real-image cache key ({reason})")]
    BadKey {
        /// The key file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The cache was built with other settings.
    #[error(
        "--real-cache {dir} was built for another key and is not reused (give another directory, or rebuild it \
         by removing it): {differences}"
    )]
    OtherKey {
        /// The cache directory.
        dir: PathBuf,
        /// Each field that differs, with the cache's value and this run's.
        differences: String,
    },
    /// The directory holds files but no key: not a cache this tool made.
    #[error("--real-cache {0} is not empty and holds no {KEY_FILE}: give a new or empty directory")]
    NotACache(PathBuf),
}

/// What the real images were segmented from and with: a cache is reused only by runs that agree
/// on every field.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CacheKey {
    /// [`FORMAT`].
    pub format: u32,
    /// Which dataset's images.
    pub dataset: DatasetIdentity,
    /// SHA-256 of the ONNX model.
    pub model_sha256: String,
    /// How M_s is produced, at which size.
    pub segmentation: SegmentationRecord,
}

/// A dataset's identity: its table version and a digest of its camera key frames.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DatasetIdentity {
    /// The table directory (`v1.0-trainval`, ...).
    pub version: String,
    /// Camera key frames in the tables.
    pub camera_images: usize,
    /// SHA-256 over the sorted lines `<sample_data token> <filename>` of those key frames: two
    /// datasets whose images share a file name (a regenerated fixture world, another copy of
    /// the tables) differ here.
    pub fingerprint: String,
}

impl DatasetIdentity {
    /// The identity of the dataset `index` holds.
    pub fn of(index: &NuScenesIndex) -> Self {
        let mut lines: Vec<String> = index
            .samples()
            .iter()
            .flat_map(|s| CAMERAS.iter().filter_map(move |c| index.key_frame(s.token, c).ok()))
            .map(|sd| format!("{} {}\n", sd.token, sd.filename))
            .collect();
        lines.sort_unstable();
        let mut h = sha2::Sha256::new();
        for l in &lines {
            h.update(l.as_bytes());
        }
        let fingerprint = h.finalize().iter().fold(String::with_capacity(64), |mut s, b| {
            use std::fmt::Write;
            let _ = write!(s, "{b:02x}");
            s
        });
        DatasetIdentity { version: index.version().to_owned(), camera_images: lines.len(), fingerprint }
    }
}

impl CacheKey {
    /// The fields of `self` and `other` that differ, as `field: cache <a>, this run <b>`.
    fn differences(&self, other: &CacheKey) -> Vec<String> {
        let (a, b) =
            (serde_json::to_value(self).expect("a key serializes"), serde_json::to_value(other).expect("same"));
        let mut out = Vec::new();
        diff("", &a, &b, &mut out);
        out
    }
}

/// Every leaf where `a` and `b` differ, with its dotted path.
fn diff(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, v) in x {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                diff(&p, v, y.get(k).unwrap_or(&Value::Null), out);
            }
            for (k, v) in y.iter().filter(|(k, _)| !x.contains_key(*k)) {
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                diff(&p, &Value::Null, v, out);
            }
        }
        _ if a != b => out.push(format!("{path}: cache {a}, this run {b}")),
        _ => {}
    }
}

/// An opened cache directory. Serialized (in `pgcm.score_settings`) as its key alone: where the
/// cache lives shapes no row.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RealCache {
    /// The directory.
    #[serde(skip)]
    pub dir: PathBuf,
    /// Its key.
    pub key: CacheKey,
}

impl RealCache {
    /// Opens `dir` for `key`: creates it with the key when it is new or empty, reuses it when
    /// its key is `key`, refuses it otherwise.
    pub fn open(dir: &Path, key: CacheKey) -> Result<Self, CacheError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CacheError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let key_path = dir.join(KEY_FILE);
        if !key_path.exists() {
            // Another run creating the key leaves its temporary file here for a moment.
            let mut entries = std::fs::read_dir(dir).map_err(io(dir))?;
            let empty = !entries.any(|e| {
                e.is_ok_and(|e| !e.file_name().to_string_lossy().starts_with(nrseg_schemas::atomic::TEMP_PREFIX))
            });
            // A run that made the key just after the check above may have written maps since:
            // the directory is then a cache, and its key decides, below.
            if !empty && !key_path.exists() {
                return Err(CacheError::NotACache(dir.to_path_buf()));
            }
        }
        if !key_path.exists() {
            let mut tmp = nrseg_schemas::atomic::temp_sibling(dir).map_err(io(dir))?;
            let json = serde_json::to_vec_pretty(&key).expect("a key serializes");
            std::io::Write::write_all(&mut tmp, &json).map_err(io(&key_path))?;
            tmp.as_file().sync_data().map_err(io(&key_path))?;
            // Another run may have created the key since: then its key decides, below.
            match tmp.persist_noclobber(&key_path) {
                Ok(_) => return Ok(RealCache { dir: dir.to_path_buf(), key }),
                Err(e) if e.error.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(CacheError::Io { path: key_path, source: e.error }),
            }
        }
        let found = read_key(&key_path)?;
        let differences = found.differences(&key);
        if !differences.is_empty() {
            return Err(CacheError::OtherKey { dir: dir.to_path_buf(), differences: differences.join("; ") });
        }
        Ok(RealCache { dir: dir.to_path_buf(), key })
    }

    /// Where the map of camera `channel`'s real image with file stem `stem` is kept; `None` for
    /// a stem that is not one plain file name (it is never cached).
    pub fn path(&self, channel: &str, stem: &str) -> Option<PathBuf> {
        let plain = |s: &str| !s.is_empty() && s != "." && s != ".." && !s.contains(['/', '\\', '\0']);
        (plain(channel) && plain(stem)).then(|| self.dir.join(channel).join(format!("{stem}.png")))
    }

    /// Whether the map of that image is in the cache.
    pub fn contains(&self, channel: &str, stem: &str) -> bool {
        self.path(channel, stem).is_some_and(|p| p.is_file())
    }

    /// The cached trainId map of that image at the scoring size: `Ok(None)` when it is not
    /// cached, `Err` (why) when the file is there but unusable.
    pub fn get(&self, channel: &str, stem: &str) -> Result<Option<Vec<u8>>, String> {
        let Some(path) = self.path(channel, stem) else { return Ok(None) };
        let size = self.key.segmentation.output;
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(format!("{}: {e}", path.display())),
        };
        let limit = max_map_bytes(size);
        let mut bytes = Vec::new();
        file.take(limit + 1).read_to_end(&mut bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        if bytes.len() as u64 > limit {
            return Err(format!("{} is larger than {limit} bytes", path.display()));
        }
        let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .map_err(|e| format!("{} cannot be decoded: {e}", path.display()))?;
        match img {
            image::DynamicImage::ImageLuma8(ids) if ids.dimensions() == size => Ok(Some(ids.into_raw())),
            other => Err(format!(
                "{} is not an 8-bit grey {}x{} trainId map ({:?}, {}x{})",
                path.display(),
                size.0,
                size.1,
                other.color(),
                other.width(),
                other.height()
            )),
        }
    }

    /// Keeps the trainId map `ids` (at the scoring size) of that image.
    pub fn put(&self, channel: &str, stem: &str, ids: &[u8]) -> Result<(), String> {
        let Some(path) = self.path(channel, stem) else { return Ok(()) };
        let (w, h) = self.key.segmentation.output;
        let img = image::GrayImage::from_raw(w, h, ids.to_vec()).ok_or("a map of another size")?;
        path.parent()
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|()| crate::io::write_png_atomic(&path, &img.into()))
            .map_err(|e| format!("cannot write {}: {e}", path.display()))
    }
}

/// Reads and parses a key file, bounded by [`MAX_KEY_BYTES`].
fn read_key(path: &Path) -> Result<CacheKey, CacheError> {
    let bad = |reason: String| CacheError::BadKey { path: path.to_path_buf(), reason };
    let file = std::fs::File::open(path).map_err(|source| CacheError::Io { path: path.to_path_buf(), source })?;
    let mut bytes = Vec::new();
    file.take(MAX_KEY_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|source| CacheError::Io { path: path.to_path_buf(), source })?;
    if bytes.len() as u64 > MAX_KEY_BYTES {
        return Err(bad(format!("larger than {MAX_KEY_BYTES} bytes")));
    }
    serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segment::{Postprocess, Preprocess};

    fn key(model: &str, size: (u32, u32)) -> CacheKey {
        CacheKey {
            format: FORMAT,
            dataset: DatasetIdentity { version: "v1.0-mini".into(), camera_images: 6, fingerprint: "ab".into() },
            model_sha256: model.into(),
            segmentation: SegmentationRecord::of(Preprocess::Nrseg, Postprocess::Detectron2, size),
        }
    }

    #[test]
    fn a_cache_is_reused_by_its_key_and_refused_by_another_naming_the_fields() {
        let dir = tempfile::tempdir().unwrap();
        let c = RealCache::open(dir.path(), key("m1", (4, 2))).unwrap();
        assert_eq!(c.get("CAM_FRONT", "a").unwrap(), None);
        c.put("CAM_FRONT", "a", &[0, 1, 2, 3, 13, 13, 9, 255]).unwrap();
        assert!(c.contains("CAM_FRONT", "a"));
        let again = RealCache::open(dir.path(), key("m1", (4, 2))).unwrap();
        assert_eq!(again.get("CAM_FRONT", "a").unwrap().unwrap(), [0, 1, 2, 3, 13, 13, 9, 255]);
        let e = RealCache::open(dir.path(), key("m2", (8, 4))).unwrap_err().to_string();
        assert!(e.contains("model_sha256: cache \"m1\", this run \"m2\""), "{e}");
        assert!(e.contains("segmentation.output"), "{e}");
    }

    #[test]
    fn runs_opening_a_new_cache_at_once_agree_on_one_key() {
        let dir = tempfile::tempdir().unwrap();
        let cache = dir.path().join("c");
        let results: Vec<Result<RealCache, String>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8)
                .map(|i| {
                    let cache = &cache;
                    s.spawn(move || {
                        // Half the runs with another model.
                        let c = RealCache::open(cache, key(if i % 2 == 0 { "m1" } else { "m2" }, (4, 2)))
                            .map_err(|e| e.to_string())?;
                        c.put("CAM_FRONT", "a", &[i as u8; 8])?;
                        Ok(c)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let opened: Vec<&RealCache> = results.iter().filter_map(|r| r.as_ref().ok()).collect();
        assert_eq!(opened.len(), 4, "{results:?}");
        let model = &opened[0].key.model_sha256;
        assert!(opened.iter().all(|c| &c.key.model_sha256 == model));
        for e in results.iter().filter_map(|r| r.as_ref().err()) {
            assert!(e.contains("model_sha256"), "{e}");
        }
        // The key and the map read back whole.
        let again = RealCache::open(&cache, opened[0].key.clone()).unwrap();
        let map = again.get("CAM_FRONT", "a").unwrap().unwrap();
        assert!(map.iter().all(|&v| v == map[0]));
    }

    #[test]
    fn unusable_maps_are_errors_and_foreign_directories_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let c = RealCache::open(dir.path(), key("m", (4, 2))).unwrap();
        std::fs::create_dir_all(dir.path().join("CAM_BACK")).unwrap();
        std::fs::write(dir.path().join("CAM_BACK/b.png"), b"not a png").unwrap();
        assert!(c.get("CAM_BACK", "b").unwrap_err().contains("cannot be decoded"));
        let other = image::GrayImage::new(3, 3);
        other.save(dir.path().join("CAM_BACK/c.png")).unwrap();
        assert!(c.get("CAM_BACK", "c").unwrap_err().contains("4x2"));
        assert_eq!(c.path("CAM_BACK", "../x"), None);
        let foreign = tempfile::tempdir().unwrap();
        std::fs::write(foreign.path().join("notes.txt"), b"mine").unwrap();
        assert!(matches!(RealCache::open(foreign.path(), key("m", (4, 2))), Err(CacheError::NotACache(_))));
        std::fs::write(dir.path().join(KEY_FILE), b"{").unwrap();
        assert!(matches!(RealCache::open(dir.path(), key("m", (4, 2))), Err(CacheError::BadKey { .. })));
    }
}
