//! What `--resume` keeps of an earlier run, and when it refuses.
//!
//! A resumed manifest must read as if one run had made it, so kept rows must come from the
//! same model, reference and score settings, world and split as this run: the manifest's
//! metadata is rewritten from this run, and mixed rows would be mislabelled. The earlier run's
//! metadata is in its manifest's footer and in its journal's header ([`super::journal`]); if any
//! [`COMPATIBILITY_KEYS`] value differs from this run's, the resume is refused with the keys and
//! both values. Of the compatible rows, error rows are scored again (unless `--keep-errors`),
//! since their cause (a missing or corrupt file) may have been fixed, and rows of samples outside
//! this run's split are dropped and counted.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use nrseg_schemas::manifest::{ManifestRow, STATUS_OK};

use super::journal::{self, JournalError};

/// Metadata keys that must be equal for rows to be kept: the model's hash, the reference and
/// score settings, the world (name, variant, root, layout, geometry), the split and the shard.
pub const COMPATIBILITY_KEYS: [&str; 6] =
    ["pgcm.model_sha256", "pgcm.reference_settings", "pgcm.score_settings", "pgcm.world", "pgcm.split", "pgcm.shard"];

/// One key whose value differs between the earlier run and this one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Difference {
    /// The metadata key.
    pub key: &'static str,
    /// Where the earlier value is recorded.
    pub file: PathBuf,
    /// The earlier value (`None`: not recorded).
    pub kept: Option<String>,
    /// This run's value (`None`: not set in this run).
    pub now: Option<String>,
}

/// Errors deciding what to keep.
#[derive(Debug, thiserror::Error)]
pub enum ResumeError {
    /// The earlier rows were made by a different run.
    #[error(
        "--resume: the rows in {output} (or its journal) were made with other settings; score into a new --out or \
         rerun without --resume. Differences:\n{}",
        differences.iter().map(describe).collect::<Vec<_>>().join("\n")
    )]
    Incompatible {
        /// The manifest being resumed.
        output: PathBuf,
        /// What differs.
        differences: Vec<Difference>,
    },
    /// The earlier output or journal could not be read.
    #[error(transparent)]
    Journal(#[from] JournalError),
}

fn describe(d: &Difference) -> String {
    let v = |s: &Option<String>| s.clone().unwrap_or_else(|| "(not recorded)".to_owned());
    format!("  {} in {}: {}\n    this run: {}", d.key, d.file.display(), v(&d.kept), v(&d.now))
}

/// How a resume treats the earlier rows.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ResumePolicy {
    /// Keep error rows instead of scoring them again (`--keep-errors`).
    pub keep_errors: bool,
    /// The samples of this run's split (before `--limit`); `None` keeps rows of any sample.
    pub split: Option<HashSet<String>>,
}

/// The rows a resume keeps, and what it left out.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Kept {
    /// Rows kept, in their earlier order.
    pub rows: Vec<ManifestRow>,
    /// Error rows left out to be scored again.
    pub retried: usize,
    /// Rows of samples outside this run's split, dropped.
    pub outside_split: usize,
}

/// The differences between the metadata of `sources` and `now` over [`COMPATIBILITY_KEYS`].
///
/// ```
/// use std::collections::BTreeMap;
/// use pgcm::pipeline::resume::differences;
/// let then = BTreeMap::from([("pgcm.split".to_owned(), "val".to_owned())]);
/// let now = BTreeMap::from([("pgcm.split".to_owned(), "mini_val".to_owned())]);
/// let d = differences(&[("m.parquet".into(), Some(then))], &now);
/// assert_eq!((d[0].key, d[0].kept.as_deref(), d[0].now.as_deref()), ("pgcm.split", Some("val"), Some("mini_val")));
/// ```
pub fn differences(
    sources: &[(PathBuf, Option<BTreeMap<String, String>>)],
    now: &BTreeMap<String, String>,
) -> Vec<Difference> {
    let mut out = Vec::new();
    for (file, metadata) in sources {
        for key in COMPATIBILITY_KEYS {
            let kept = metadata.as_ref().and_then(|m| m.get(key).cloned());
            let this = now.get(key).cloned();
            // A journal without a header (an older pgcm-score) records nothing: refuse too.
            if kept != this || metadata.is_none() {
                out.push(Difference { key, file: file.clone(), kept, now: this });
            }
        }
    }
    out
}

/// The rows of `output` and its journal that this run (with metadata `now`) may keep.
pub fn kept_rows(output: &Path, now: &BTreeMap<String, String>, policy: &ResumePolicy) -> Result<Kept, ResumeError> {
    let done = journal::done(output)?;
    if done.rows.is_empty() {
        return Ok(Kept::default());
    }
    let differences = differences(&done.sources, now);
    if !differences.is_empty() {
        return Err(ResumeError::Incompatible { output: output.to_path_buf(), differences });
    }
    let mut kept = Kept::default();
    for row in done.rows {
        if policy.split.as_ref().is_some_and(|s| !s.contains(&row.sample_token)) {
            kept.outside_split += 1;
        } else if row.status != STATUS_OK && !policy.keep_errors {
            kept.retried += 1;
        } else {
            kept.rows.push(row);
        }
    }
    Ok(kept)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::journal::Journal;

    fn meta(split: &str) -> BTreeMap<String, String> {
        COMPATIBILITY_KEYS
            .iter()
            .map(|k| ((*k).to_owned(), if *k == "pgcm.split" { split } else { "x" }.to_owned()))
            .collect()
    }

    fn row(token: &str, status: &str) -> ManifestRow {
        ManifestRow { sample_token: token.into(), status: status.into(), ..ManifestRow::default() }
    }

    #[test]
    fn errors_are_retried_and_rows_outside_the_split_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let mut j = Journal::open(&out, true, &meta("val")).unwrap();
        for r in [row("a", "ok"), row("b", "error"), row("c", "ok")] {
            j.append(&r).unwrap();
        }
        drop(j);
        let split = Some(["a", "b"].map(str::to_owned).into_iter().collect());
        let kept = kept_rows(&out, &meta("val"), &ResumePolicy { keep_errors: false, split: split.clone() }).unwrap();
        assert_eq!((kept.rows.len(), kept.retried, kept.outside_split), (1, 1, 1));
        assert_eq!(kept.rows[0].sample_token, "a");
        let kept = kept_rows(&out, &meta("val"), &ResumePolicy { keep_errors: true, split }).unwrap();
        assert_eq!((kept.rows.len(), kept.retried), (2, 0));
    }

    #[test]
    fn another_split_is_refused_naming_the_key_and_both_values() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m.parquet");
        let mut j = Journal::open(&out, true, &meta("val")).unwrap();
        j.append(&row("a", "ok")).unwrap();
        drop(j);
        let e = kept_rows(&out, &meta("mini_val"), &ResumePolicy::default()).unwrap_err().to_string();
        assert!(e.contains("pgcm.split") && e.contains(": val") && e.contains("this run: mini_val"), "{e}");
        assert!(!e.contains("pgcm.world"), "{e}");
    }
}
