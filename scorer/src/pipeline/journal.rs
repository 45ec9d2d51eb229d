//! Crash-safe progress for long runs.
//!
//! Every finished row is appended as one JSON line to `.<output>.journal.jsonl` (hidden, so that
//! pyarrow and Spark skip it in a shard directory) and flushed, so a
//! run killed at any moment (even SIGKILL) has lost at most the line being written. `--resume`
//! reads the rows of the existing output and the journal, scores only the rest, and the final
//! manifest is written atomically when the run ends; the journal is then removed. Floats are
//! written and read back bit-exactly (serde_json's `float_roundtrip`), so resumed rows equal the
//! rows an uninterrupted run produces.
//!
//! The first line of a journal is a header holding the run's manifest metadata
//! (`{"metadata": {...}}`), so `--resume` can tell whether the rows it would keep were made by
//! the same model, settings, world and split ([`super::resume`]).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{self, ManifestError, ManifestRow};

/// Errors of the journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// The journal could not be read or written.
    #[error("journal {path}: {source}")]
    Io {
        /// The journal file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Something other than a regular file is at the journal path (a link, a FIFO).
    #[error("journal: {0}")]
    Refused(nrseg_schemas::output::OutputError),
    /// A run without `--resume` found the rows of an interrupted run in the journal: starting
    /// over would throw away work no manifest holds.
    #[error(
        "journal {path} holds {rows} row(s) of an interrupted run that no manifest holds: pass --resume to keep them \
         and score the rest, or remove the journal to start over"
    )]
    Interrupted {
        /// The journal.
        path: PathBuf,
        /// Rows in it.
        rows: usize,
    },
    /// The existing output could not be read for `--resume`.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
}

/// The journal path of an output file: `.<name>.journal.jsonl` beside it.
///
/// ```
/// use pgcm::pipeline::journal::journal_path;
/// assert_eq!(journal_path("runs/s.parquet".as_ref()), std::path::Path::new("runs/.s.parquet.journal.jsonl"));
/// ```
pub fn journal_path(output: &Path) -> PathBuf {
    let mut name = std::ffi::OsString::from(".");
    name.push(output.file_name().unwrap_or_default());
    name.push(".journal.jsonl");
    output.with_file_name(name)
}

/// Where pgcm-score 0.1 kept the journal: `<name>.journal.jsonl` beside the output. That name
/// broke `pyarrow.parquet.read_table(dir)` on shard directories (pyarrow skips only names that
/// start with `.` or `_`), so journals moved to [`journal_path`]; a journal left under the old
/// name by an interrupted run is still resumed from, and removed when the run finishes.
///
/// ```
/// use pgcm::pipeline::journal::legacy_journal_path;
/// assert_eq!(legacy_journal_path("runs/s.parquet".as_ref()), std::path::Path::new("runs/s.parquet.journal.jsonl"));
/// ```
pub fn legacy_journal_path(output: &Path) -> PathBuf {
    let mut name = output.file_name().unwrap_or_default().to_os_string();
    name.push(".journal.jsonl");
    output.with_file_name(name)
}

/// The journal's first line.
#[derive(serde::Serialize, serde::Deserialize)]
struct Header {
    metadata: BTreeMap<String, String>,
}

/// What an earlier run left: its rows and the metadata of the files they came from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Done {
    /// Rows of `output` and of its journal, one per frame (world, variant, sample), later ones
    /// winning.
    pub rows: Vec<ManifestRow>,
    /// Where the rows came from, with the metadata recorded there (`None`: a journal written
    /// before journals had a header).
    pub sources: Vec<(PathBuf, Option<BTreeMap<String, String>>)>,
}

/// Rows already done: those of `output` (if it exists) and of its journal, later ones winning.
/// A torn last journal line (the process died mid-write) is ignored.
pub fn done_rows(output: &Path) -> Result<Vec<ManifestRow>, JournalError> {
    Ok(done(output)?.rows)
}

/// [`done_rows`] with the metadata of the manifest and the journal they came from.
pub fn done(output: &Path) -> Result<Done, JournalError> {
    let mut rows = Vec::new();
    let mut sources = Vec::new();
    if output.is_file() {
        let m = manifest::read(output)?;
        rows = m.rows;
        sources.push((output.to_path_buf(), Some(m.metadata)));
    }
    for path in [legacy_journal_path(output), journal_path(output)] {
        if std::fs::symlink_metadata(&path).is_err() {
            continue;
        }
        let file = open_journal(&path, OpenOptions::new().read(true))?;
        let mut header = None;
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|source| JournalError::Io { path: path.clone(), source })?;
            if i == 0
                && let Ok(h) = serde_json::from_str::<Header>(&line)
            {
                header = Some(h.metadata);
                continue;
            }
            match serde_json::from_str::<ManifestRow>(&line) {
                Ok(row) => rows.push(row),
                Err(e) => tracing::warn!(journal = %path.display(), "ignoring an incomplete journal line: {e}"),
            }
        }
        sources.push((path, header));
    }
    let mut seen = std::collections::HashSet::new();
    let mut unique: Vec<ManifestRow> = rows
        .into_iter()
        .rev()
        .filter(|r| seen.insert((r.world.clone(), r.variant.clone(), r.sample_token.clone())))
        .collect();
    unique.reverse();
    Ok(Done { rows: unique, sources })
}

/// The rows a journal holds (0 when there is none): lines other than its header.
fn journal_rows(path: &Path) -> Result<usize, JournalError> {
    if std::fs::symlink_metadata(path).is_err() {
        return Ok(0);
    }
    let file = open_journal(path, OpenOptions::new().read(true))?;
    let mut rows = 0;
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| JournalError::Io { path: path.to_path_buf(), source })?;
        let header = i == 0 && serde_json::from_str::<Header>(&line).is_ok();
        rows += usize::from(!header && !line.trim().is_empty());
    }
    Ok(rows)
}

/// Opens a journal without following a link or blocking on a FIFO at its path
/// ([`nrseg_schemas::output::open_regular`]): the run would write its rows into (and later
/// truncate) whatever a link there names.
fn open_journal(path: &Path, opts: &mut OpenOptions) -> Result<File, JournalError> {
    nrseg_schemas::output::open_regular(path, opts).map_err(|e| match e {
        nrseg_schemas::output::OutputError::Io { path, source } => JournalError::Io { path, source },
        refused @ nrseg_schemas::output::OutputError::Refused { .. } => JournalError::Refused(refused),
    })
}

/// An open journal appending one line per row.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens the journal of `output` for appending (`O_APPEND`: every line lands whole at the
    /// end); `fresh` starts a new one, refusing one that holds an interrupted run's rows
    /// ([`JournalError::Interrupted`], under the old name too, [`legacy_journal_path`]) and
    /// discarding one without rows. A new or empty journal starts with a header holding
    /// `metadata`.
    pub fn open(output: &Path, fresh: bool, metadata: &BTreeMap<String, String>) -> Result<Self, JournalError> {
        let path = journal_path(output);
        let io = |source: std::io::Error| JournalError::Io { path: path.clone(), source };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let legacy = legacy_journal_path(output);
        if fresh {
            for p in [&legacy, &path] {
                let rows = journal_rows(p)?;
                if rows > 0 {
                    return Err(JournalError::Interrupted { path: p.clone(), rows });
                }
            }
        }
        if fresh && std::fs::symlink_metadata(&legacy).is_ok_and(|m| m.is_file()) {
            std::fs::remove_file(&legacy).map_err(|source| JournalError::Io { path: legacy.clone(), source })?;
        }
        let file = open_journal(&path, OpenOptions::new().create(true).append(true))?;
        if fresh {
            file.set_len(0).map_err(io)?;
        }
        let mut journal = Journal { path, file };
        let empty =
            journal.file.metadata().map_err(|source| JournalError::Io { path: journal.path.clone(), source })?;
        if empty.len() == 0 {
            let header = Header { metadata: metadata.clone() };
            let mut line = serde_json::to_vec(&header).expect("metadata serializes");
            line.push(b'\n');
            journal.write(&line)?;
        }
        Ok(journal)
    }

    /// Appends and flushes one row.
    pub fn append(&mut self, row: &ManifestRow) -> Result<(), JournalError> {
        let mut line = serde_json::to_vec(row).expect("rows serialize");
        line.push(b'\n');
        self.write(&line)
    }

    fn write(&mut self, line: &[u8]) -> Result<(), JournalError> {
        self.file.write_all(line).map_err(|source| JournalError::Io { path: self.path.clone(), source })
    }

    /// Removes the journal (and one under the old name) once the manifest is written.
    pub fn finish(self, output: &Path) -> Result<(), JournalError> {
        drop(self.file);
        let legacy = legacy_journal_path(output);
        if std::fs::symlink_metadata(&legacy).is_ok_and(|m| m.is_file()) {
            std::fs::remove_file(&legacy).map_err(|source| JournalError::Io { path: legacy, source })?;
        }
        std::fs::remove_file(&self.path).map_err(|source| JournalError::Io { path: self.path, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_survive_the_journal_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        // Values whose shortest decimal form is 17 digits long parse wrongly without
        // float_roundtrip.
        let r = ManifestRow { r: Some(0.536_814_550_680_002_3), sample_token: "a".into(), ..ManifestRow::default() };
        let tricky: Vec<f64> = (1..200).map(|i| f64::from(i) / 7.0 + 1e-13 * f64::from(i)).collect();
        let mut j = Journal::open(&out, true, &BTreeMap::new()).unwrap();
        j.append(&r).unwrap();
        for (i, &v) in tricky.iter().enumerate() {
            j.append(&ManifestRow { r: Some(v), sample_token: format!("t{i}"), ..ManifestRow::default() }).unwrap();
        }
        drop(j);
        let rows = done_rows(&out).unwrap();
        assert_eq!(rows[0], r);
        for (row, v) in rows[1..].iter().zip(&tricky) {
            assert_eq!(row.r.unwrap().to_bits(), v.to_bits());
        }
    }

    #[test]
    fn a_journal_under_the_old_name_is_resumed_from_and_removed_at_the_end() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let row = |t: &str, r: f64| ManifestRow { sample_token: t.into(), r: Some(r), ..ManifestRow::default() };
        let line = |r: &ManifestRow| format!("{}\n", serde_json::to_string(r).unwrap());
        // An interrupted 0.1 run: no header, the old name.
        std::fs::write(legacy_journal_path(&out), line(&row("a", 0.5)) + &line(&row("b", 0.25))).unwrap();
        assert_eq!(done_rows(&out).unwrap(), vec![row("a", 0.5), row("b", 0.25)]);
        // The resumed run journals under the new name; its rows win.
        let mut j = Journal::open(&out, false, &BTreeMap::new()).unwrap();
        j.append(&row("b", 0.75)).unwrap();
        assert_eq!(done_rows(&out).unwrap(), vec![row("a", 0.5), row("b", 0.75)]);
        j.finish(&out).unwrap();
        assert!(!legacy_journal_path(&out).exists() && !journal_path(&out).exists());
    }

    #[test]
    fn one_sample_of_two_variants_is_two_frames() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let row = |variant: &str, r: f64| ManifestRow {
            world: "perldiff".into(),
            variant: variant.into(),
            sample_token: "a".into(),
            r: Some(r),
            ..ManifestRow::default()
        };
        let mut j = Journal::open(&out, true, &BTreeMap::new()).unwrap();
        for r in [row("", 0.5), row("night", 0.25), row("", 0.75)] {
            j.append(&r).unwrap();
        }
        drop(j);
        // The default variant's later row wins; the night row is its own frame.
        assert_eq!(done_rows(&out).unwrap(), vec![row("night", 0.25), row("", 0.75)]);
    }

    #[test]
    fn a_fresh_run_refuses_a_journal_holding_rows_and_restarts_one_holding_none() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("s.parquet");
        let mut j = Journal::open(&out, true, &BTreeMap::new()).unwrap();
        drop(j);
        // A header alone is no work: a fresh run starts over.
        j = Journal::open(&out, true, &BTreeMap::new()).unwrap();
        j.append(&ManifestRow { sample_token: "a".into(), ..ManifestRow::default() }).unwrap();
        drop(j);
        let before = std::fs::read(journal_path(&out)).unwrap();
        match Journal::open(&out, true, &BTreeMap::new()) {
            Err(JournalError::Interrupted { path, rows: 1 }) => assert_eq!(path, journal_path(&out)),
            other => panic!("{other:?}"),
        }
        assert_eq!(std::fs::read(journal_path(&out)).unwrap(), before);
        // Under the old name too.
        std::fs::rename(journal_path(&out), legacy_journal_path(&out)).unwrap();
        assert!(matches!(Journal::open(&out, true, &BTreeMap::new()), Err(JournalError::Interrupted { .. })));
        assert!(Journal::open(&out, false, &BTreeMap::new()).is_ok(), "--resume keeps them");
    }

    #[test]
    fn a_torn_last_line_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let mut j = Journal::open(&out, true, &BTreeMap::new()).unwrap();
        j.append(&ManifestRow { sample_token: "a".into(), ..ManifestRow::default() }).unwrap();
        drop(j);
        let mut f = OpenOptions::new().append(true).open(journal_path(&out)).unwrap();
        f.write_all(b"{\"world\":\"perl").unwrap();
        assert_eq!(done_rows(&out).unwrap().len(), 1);
    }

    #[test]
    fn the_header_keeps_the_metadata_of_the_run_that_started_the_journal() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let first = BTreeMap::from([("pgcm.split".to_owned(), "val".to_owned())]);
        let mut j = Journal::open(&out, true, &first).unwrap();
        j.append(&ManifestRow { sample_token: "a".into(), ..ManifestRow::default() }).unwrap();
        drop(j);
        // Reopened to resume: no second header.
        let mut j = Journal::open(&out, false, &BTreeMap::new()).unwrap();
        j.append(&ManifestRow { sample_token: "b".into(), ..ManifestRow::default() }).unwrap();
        drop(j);
        let d = done(&out).unwrap();
        assert_eq!(d.rows.len(), 2);
        assert_eq!(d.sources, vec![(journal_path(&out), Some(first))]);
    }
}
