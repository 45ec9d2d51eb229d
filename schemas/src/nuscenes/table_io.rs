//! Streaming reads of one nuScenes JSON table.
//!
//! v1.0-trainval's `sample_data.json` and `ego_pose.json` hold millions of records, most of
//! them sweeps that PGCM and the trainer never touch. Records are deserialised one at a time
//! from a buffered reader and a filter decides which to keep, so neither the raw JSON nor the
//! unwanted records are ever held in memory.

use std::fmt;
use std::fs::File;
use std::io::BufReader;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use serde::de::{DeserializeOwned, DeserializeSeed, SeqAccess, Visitor};

/// A table file that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    /// The file is missing or unreadable.
    #[error("cannot read nuScenes table {path}: {source}")]
    Io {
        /// The table file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a JSON array of the expected records.
    #[error("nuScenes table {path} is malformed: {source}")]
    Json {
        /// The table file.
        path: PathBuf,
        /// What serde found, with line and column.
        source: serde_json::Error,
    },
}

/// Reads the JSON array at `path`, keeping the records for which `keep` returns true.
pub fn read_table<T, F>(path: &Path, keep: F) -> Result<Vec<T>, TableError>
where
    T: DeserializeOwned,
    F: FnMut(&T) -> bool,
{
    let file = File::open(path).map_err(|source| TableError::Io { path: path.to_path_buf(), source })?;
    let mut de = serde_json::Deserializer::from_reader(BufReader::with_capacity(1 << 20, file));
    let out = FilteredSeq { keep, _t: PhantomData }
        .deserialize(&mut de)
        .and_then(|v| de.end().map(|()| v))
        .map_err(|source| TableError::Json { path: path.to_path_buf(), source })?;
    Ok(out)
}

struct FilteredSeq<T, F> {
    keep: F,
    _t: PhantomData<T>,
}

impl<'de, T, F> DeserializeSeed<'de> for FilteredSeq<T, F>
where
    T: DeserializeOwned,
    F: FnMut(&T) -> bool,
{
    type Value = Vec<T>;

    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<Vec<T>, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de, T, F> Visitor<'de> for FilteredSeq<T, F>
where
    T: DeserializeOwned,
    F: FnMut(&T) -> bool,
{
    type Value = Vec<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON array of table records")
    }

    fn visit_seq<A: SeqAccess<'de>>(mut self, mut seq: A) -> Result<Vec<T>, A::Error> {
        let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0));
        while let Some(record) = seq.next_element::<T>()? {
            if (self.keep)(&record) {
                out.push(record);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize, Debug, PartialEq)]
    struct R {
        n: u32,
    }

    #[test]
    fn keeps_only_filtered_records() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        std::fs::write(&p, r#"[{"n": 1}, {"n": 2, "extra": [1, 2]}, {"n": 3}]"#).unwrap();
        let v: Vec<R> = read_table(&p, |r: &R| r.n != 2).unwrap();
        assert_eq!(v, vec![R { n: 1 }, R { n: 3 }]);
    }

    #[test]
    fn malformed_json_names_the_file_and_position() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.json");
        std::fs::write(&p, "[{\"n\": 1},\n {\"n\": \"x\"}]").unwrap();
        let err = read_table::<R, _>(&p, |_| true).unwrap_err().to_string();
        assert!(err.contains("bad.json") && err.contains("line 2"), "{err}");
    }
}
