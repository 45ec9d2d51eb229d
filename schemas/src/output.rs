//! Output paths: the one set of rules by which `pgcm-score` and `nrseg-train` write files and
//! folders (docs/scoring.md, "Output paths").
//!
//! - A file is written atomically into the directory the user named: a temporary sibling,
//!   synced, then renamed over the path ([`write_atomic`], [`persist_atomic`]). Only a new path
//!   or a regular file is replaced: a symbolic link, a directory, a FIFO, a socket or a device
//!   at the path is refused ([`check_file`]), because the rename would put a regular file in
//!   its place (a FIFO a pipeline reads from, `/dev/full` when run as root).
//! - An output directory is a directory or a new path, never a symbolic link or a file
//!   ([`check_dir`], [`ensure_dir`]).
//! - A folder the tool fills and later replaces (a report) is recognised by a marker the tool
//!   wrote inside it, which lists the files it wrote under a run id ([`OwnedDir`]). Only those
//!   files are removed; a folder without a marker is never emptied.
//! - A file or folder name built from a flag or from a table (a world, a variant) is one
//!   sanitised path component ([`component`]): no separator, no `..`, no NUL, bounded length.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{self, Write};
use std::path::{Component, Path, PathBuf};

use sha2::Digest;

use crate::atomic::temp_sibling;

/// Longest name [`component`] returns, in bytes: well under the 255 bytes most file systems
/// take, leaving room for the suffixes callers add (`_drift_translation.svg`).
pub const MAX_COMPONENT_BYTES: usize = 100;

/// Largest marker file [`OwnedDir`] reads back (it lists file names, a few per gallery frame).
const MAX_MARKER_BYTES: u64 = 64 << 20;

/// Errors writing output.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Something is at the path that this tool must not replace or write into.
    #[error("{path}: {reason}")]
    Refused {
        /// The path.
        path: PathBuf,
        /// What is there, and what to do instead.
        reason: String,
    },
    /// The operating system refused.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
}

impl From<OutputError> for io::Error {
    fn from(e: OutputError) -> Self {
        match e {
            OutputError::Io { source, .. } => source,
            refused @ OutputError::Refused { .. } => io::Error::new(io::ErrorKind::InvalidInput, refused.to_string()),
        }
    }
}

fn io_at(path: &Path) -> impl FnOnce(io::Error) -> OutputError + '_ {
    move |source| OutputError::Io { path: path.to_path_buf(), source }
}

fn refuse(path: &Path, reason: impl Into<String>) -> OutputError {
    OutputError::Refused { path: path.to_path_buf(), reason: reason.into() }
}

/// The directory a file path is in (`.` for a bare name).
pub fn parent_dir(path: &Path) -> &Path {
    path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// What kind of non-regular file `t` is, in words.
pub(crate) fn file_kind(t: std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() || t.is_block_device() {
            return "a device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a directory"
    } else if t.is_symlink() {
        "a symbolic link"
    } else {
        "not a regular file"
    }
}

/// Refuses a path that holds something other than a regular file (the path itself, not what a
/// symbolic link points to). A missing path is fine.
///
/// ```
/// use nrseg_schemas::output::check_replaceable;
/// assert!(check_replaceable(std::path::Path::new("/dev/null")).is_err());
/// assert!(check_replaceable(std::path::Path::new("/no/such/file")).is_ok());
/// ```
pub fn check_replaceable(path: &Path) -> Result<(), OutputError> {
    let Ok(meta) = std::fs::symlink_metadata(path) else { return Ok(()) };
    if meta.file_type().is_file() {
        return Ok(());
    }
    Err(refuse(
        path,
        format!(
            "is {}, not a regular file; this tool writes a file by replacing the one at its path, so give a new path \
             or a regular file",
            file_kind(meta.file_type())
        ),
    ))
}

/// Whether `name` may be used as a file name as it is: one plain path component (no separator,
/// not `.` or `..`, no NUL) of at most 255 bytes. Names from the dataset's own tables (a camera
/// channel, an image's file stem) that pass are kept, so templates find them by name.
///
/// ```
/// use nrseg_schemas::output::plain_component;
/// assert!(plain_component("n015-2018-07-18-11-07-57+0800__CAM_FRONT__1531883530412470.png"));
/// assert!(!plain_component("../x") && !plain_component("..") && !plain_component("a\0b"));
/// ```
pub fn plain_component(name: &str) -> bool {
    let mut parts = Path::new(name).components();
    matches!((parts.next(), parts.next()), (Some(Component::Normal(_)), None))
        && !name.contains(['/', '\0'])
        && name.len() <= 255
}

/// Checks a world or variant name, from `--world` / `--variant` or read back from a manifest:
/// no control character (a newline split the log lines and every table that prints the name)
/// and one directory name (the default root is `<dataroot>/worlds/<world>[-<variant>]`, and
/// `--variant x/../../../e` read a root outside it). Its length is not bounded here: with
/// `--world-root` a long name names no directory, and outputs named after it are cut to
/// [`MAX_COMPONENT_BYTES`] ([`component`]).
///
/// ```
/// use nrseg_schemas::output::check_set_name;
/// assert!(check_set_name("night").is_ok() && check_set_name("").is_ok());
/// assert!(check_set_name("x/../../../e").unwrap_err().contains("no plain directory name"));
/// assert!(check_set_name("night\nrain").is_err() && check_set_name("..").is_err());
/// ```
pub fn check_set_name(name: &str) -> Result<(), String> {
    if name.chars().any(char::is_control) {
        return Err(format!("{name:?} holds a control character (a newline, a tab, ...); give a plain name"));
    }
    if name.contains(['/', '\\']) || name == "." || name == ".." {
        return Err(format!(
            "`{name}` is no plain directory name (a `/`, `\\`, `.` or `..`): it names a directory under worlds/"
        ));
    }
    Ok(())
}

/// Opens a file the tool keeps open beside its output (a lock, a journal) without following a
/// symbolic link at `path` and without blocking on a FIFO (`O_NOFOLLOW | O_NONBLOCK`), then
/// refuses anything that is not a regular file: a link there would have the tool write through
/// it into a file the user never named, and a FIFO would hang the run. A regular file with more
/// than one name (a hard link) is refused too: writing it would change the file under its other
/// names.
///
/// ```
/// use std::fs::OpenOptions;
/// use nrseg_schemas::output::open_regular;
/// let dir = tempfile::tempdir().unwrap();
/// std::os::unix::fs::symlink("/etc/hostname", dir.path().join("l")).unwrap();
/// let mut opts = OpenOptions::new();
/// opts.read(true).write(true).create(true).truncate(false);
/// assert!(open_regular(&dir.path().join("l"), &mut opts).is_err());
/// assert!(open_regular(&dir.path().join("f"), &mut opts).is_ok());
/// std::fs::hard_link(dir.path().join("f"), dir.path().join("h")).unwrap();
/// let e = open_regular(&dir.path().join("h"), &mut opts).unwrap_err().to_string();
/// assert!(e.contains("2 names"), "{e}");
/// ```
pub fn open_regular(path: &Path, opts: &mut std::fs::OpenOptions) -> Result<File, OutputError> {
    // Checked before opening too, so that what is there is named (a link, a FIFO, a device).
    if let Ok(meta) = std::fs::symlink_metadata(path)
        && !meta.file_type().is_file()
    {
        return Err(refuse(path, format!("is {}, not a regular file; remove it", file_kind(meta.file_type()))));
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK);
    }
    let file = opts.open(path).map_err(|e| match e.raw_os_error() {
        // Something other than a regular file took the path since the check.
        #[cfg(unix)]
        Some(libc::ELOOP | libc::ENXIO) => refuse(path, "is not a regular file (a symbolic link or a FIFO); remove it"),
        _ => OutputError::Io { path: path.to_path_buf(), source: e },
    })?;
    let meta = file.metadata().map_err(io_at(path))?;
    if !meta.file_type().is_file() {
        return Err(refuse(path, format!("is {}, not a regular file; remove it", file_kind(meta.file_type()))));
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if meta.nlink() > 1 {
            return Err(refuse(
                path,
                format!(
                    "is a file with {} names (hard links): writing it would change the file under its other names; \
                     remove this one",
                    meta.nlink()
                ),
            ));
        }
    }
    Ok(file)
}

/// Checks before any work that a file can be written at `path`: no trailing `/`, nothing but a
/// regular file there ([`check_replaceable`]), and its directory (created if missing) takes a
/// new file.
pub fn check_file(path: &Path) -> Result<(), OutputError> {
    if path.as_os_str().to_string_lossy().ends_with('/') {
        return Err(refuse(path, "names a directory; give a file name"));
    }
    check_replaceable(path)?;
    let dir = parent_dir(path);
    check_dir(dir)?;
    temp_sibling(dir).map(drop).map_err(|e| refuse(path, format!("cannot write in {}: {e}", dir.display())))
}

/// Refuses an output directory path that holds something other than a directory: a file, a
/// FIFO, a device, or a symbolic link (even to a directory: the tool writes where the user
/// named, not where a link leads). A missing path is fine.
pub fn check_dir(path: &Path) -> Result<(), OutputError> {
    let Ok(meta) = std::fs::symlink_metadata(path) else { return Ok(()) };
    if meta.file_type().is_dir() {
        return Ok(());
    }
    let what = if meta.file_type().is_file() { "a regular file" } else { file_kind(meta.file_type()) };
    Err(refuse(path, format!("is {what}, not a directory; give a directory (or a new path) to write into")))
}

/// [`check_dir`], then creates the directory (and its parents) if missing.
pub fn ensure_dir(path: &Path) -> Result<(), OutputError> {
    check_dir(path)?;
    std::fs::create_dir_all(path).map_err(io_at(path))
}

/// Creates the folders of `dir` below `base` one by one, refusing any that is a symbolic link,
/// a file, a FIFO or a device ([`check_dir`]): a link inside a folder the user named would lead
/// the tool's writes out of it. `base` itself is checked too; `dir` must lie under it.
///
/// ```
/// use nrseg_schemas::output::ensure_dir_below;
/// let base = tempfile::tempdir().unwrap();
/// ensure_dir_below(base.path(), &base.path().join("a/b")).unwrap();
/// std::os::unix::fs::symlink("/tmp", base.path().join("l")).unwrap();
/// assert!(ensure_dir_below(base.path(), &base.path().join("l/b")).is_err());
/// ```
pub fn ensure_dir_below(base: &Path, dir: &Path) -> Result<(), OutputError> {
    let rel = dir.strip_prefix(base).map_err(|_| refuse(dir, format!("is not inside {}", base.display())))?;
    ensure_dir(base)?;
    let mut at = base.to_path_buf();
    for c in rel.components() {
        let Component::Normal(name) = c else { return Err(refuse(dir, "is not a plain path below its folder")) };
        at.push(name);
        check_dir(&at)?;
        match std::fs::create_dir(&at) {
            Ok(()) => {}
            // Made by a concurrent writer since the check: check what it is again.
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => check_dir(&at)?,
            Err(e) => return Err(io_at(&at)(e)),
        }
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically ([`persist_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    persist_atomic(path, |f| f.write_all(bytes))
}

/// Writes a file through `write` into a temporary sibling of `path` (with the permissions a new
/// file gets under the umask), syncs it and renames it over `path`. Something other than a
/// regular file at `path` is refused before anything is written; the parent directory is
/// created if missing.
pub fn persist_atomic(path: &Path, write: impl FnOnce(&mut File) -> io::Result<()>) -> Result<(), OutputError> {
    check_replaceable(path)?;
    let dir = parent_dir(path);
    ensure_dir(dir)?;
    let mut tmp = temp_sibling(dir).map_err(io_at(dir))?;
    write(tmp.as_file_mut()).map_err(io_at(path))?;
    tmp.as_file().sync_all().map_err(io_at(path))?;
    tmp.persist(path).map_err(|e| OutputError::Io { path: path.to_path_buf(), source: e.error })?;
    Ok(())
}

/// `name` as one safe path component: letters, digits, `-`, `_` and `.` are kept, every other
/// character becomes `_`; a name that had to change, that is empty or starts with `.`, or that
/// is longer than [`MAX_COMPONENT_BYTES`] is cut and gets `-` and 16 hex digits of the SHA-256
/// of the original, so two different names never share a folder.
///
/// ```
/// use nrseg_schemas::output::component;
/// assert_eq!(component("perldiff-night"), "perldiff-night");
/// let escaped = component("x/../../../e");
/// assert!(escaped.starts_with("x_.._.._.._e-") && !escaped.contains('/'));
/// assert_ne!(component("a/b"), component("a_b"));
/// assert!(component(&"w".repeat(300)).len() <= nrseg_schemas::output::MAX_COMPONENT_BYTES);
/// assert!(!component("..").starts_with('.'));
/// ```
pub fn component(name: &str) -> String {
    let kept: String =
        name.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    let safe = kept == name && !name.is_empty() && !name.starts_with('.') && name.len() <= MAX_COMPONENT_BYTES;
    if safe {
        return kept;
    }
    let digest = sha2::Sha256::digest(name.as_bytes());
    let hash = digest.iter().take(8).fold(String::with_capacity(16), |mut h, b| {
        use std::fmt::Write as _;
        let _ = write!(h, "{b:02x}");
        h
    });
    // ASCII only from here on, so cutting at a byte count cuts at a character.
    let stem = kept.trim_start_matches('.');
    let stem = &stem[..stem.len().min(MAX_COMPONENT_BYTES - hash.len() - 2)];
    let stem = if stem.is_empty() { "_" } else { stem };
    format!("{stem}-{hash}")
}

/// What a tool-owned folder's marker records: who wrote the folder, under which run id, and
/// every file and folder the run put there (relative paths).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Marker {
    /// The tool and command, e.g. `pgcm-score report`.
    pub tool: String,
    /// The tool's version.
    pub version: String,
    /// Identifies the run that wrote the folder.
    pub run_id: String,
    /// The files written, relative to the folder.
    pub files: BTreeSet<PathBuf>,
    /// The folders created inside it, relative to the folder.
    pub dirs: BTreeSet<PathBuf>,
}

/// Whether `p` is a plain relative path inside a folder: no root, no `..`, no `.`, not empty.
fn inside(p: &Path) -> bool {
    !p.as_os_str().is_empty() && p.components().all(|c| matches!(c, Component::Normal(_)))
}

/// Refuses an output file `out` that is one of `inputs` (a link to it included), or that lies
/// in an input directory (a directory of shards, every file of which a later read takes in):
/// writing it would replace what the run reads, or add to it.
///
/// ```
/// use nrseg_schemas::output::check_not_input;
/// let dir = tempfile::tempdir().unwrap();
/// let input = dir.path().join("scores.parquet");
/// std::fs::write(&input, b"PAR1").unwrap();
/// assert!(check_not_input(&input, &[input.clone()]).is_err());
/// assert!(check_not_input(&dir.path().join("kept.parquet"), &[dir.path().to_path_buf()]).is_err());
/// assert!(check_not_input(&dir.path().join("kept.parquet"), &[input]).is_ok());
/// ```
pub fn check_not_input(out: &Path, inputs: &[PathBuf]) -> Result<(), OutputError> {
    let here = std::fs::metadata(out).ok();
    let parent = std::fs::metadata(parent_dir(out)).ok();
    for input in inputs {
        let Ok(meta) = std::fs::metadata(input) else { continue };
        if here.as_ref().is_some_and(|h| same_file(h, &meta)) {
            return Err(refuse(out, format!("is the input {}: give another output path", input.display())));
        }
        if meta.is_dir() && parent.as_ref().is_some_and(|p| same_file(p, &meta)) {
            return Err(refuse(
                out,
                format!(
                    "lies in the input directory {}, whose every manifest a later read takes in: give a path outside it",
                    input.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Whether two metadata describe one file.
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        a.dev() == b.dev() && a.ino() == b.ino()
    }
    #[cfg(not(unix))]
    {
        let _ = (a, b);
        false
    }
}

/// A run id: the time and the process, which no two runs on one machine share.
fn run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    format!("{nanos:x}-{:x}", std::process::id())
}

/// A folder this tool fills and may later replace (a report): `prepare` checks it is new,
/// empty or the tool's own (a [`Marker`] inside), and opens a staging folder in it; the caller
/// writes the new content into [`OwnedDir::staging`]; `commit` moves it into place, removes
/// the earlier run's files that the new content does not replace (only the files its marker
/// lists, never anything else) and writes the new marker. Dropped without `commit`, the
/// staging folder is removed and a folder `prepare` created is removed again.
#[derive(Debug)]
pub struct OwnedDir {
    out: PathBuf,
    marker_name: &'static str,
    tool: String,
    previous: Option<Marker>,
    created: bool,
    staging: Option<tempfile::TempDir>,
}

impl OwnedDir {
    /// Checks `out` and opens the staging folder. `marker_name` is the marker's file name in
    /// the folder (e.g. `.pgcm-report.json`), `tool` what the marker calls the writer.
    pub fn prepare(out: &Path, marker_name: &'static str, tool: &str) -> Result<Self, OutputError> {
        let marker_path = out.join(marker_name);
        let (previous, created) = match std::fs::symlink_metadata(out) {
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                std::fs::create_dir_all(out).map_err(io_at(out))?;
                (None, true)
            }
            Err(e) => return Err(io_at(out)(e)),
            Ok(meta) if !meta.file_type().is_dir() => {
                return Err(check_dir(out).expect_err("check_dir refuses everything but a directory"));
            }
            Ok(_) => {
                let mut entries = std::fs::read_dir(out).map_err(io_at(out))?;
                if entries.next().is_none() {
                    (None, false)
                } else if std::fs::symlink_metadata(&marker_path).is_ok_and(|m| m.is_file()) {
                    (Some(read_marker(&marker_path, tool)?), false)
                } else {
                    return Err(refuse(
                        out,
                        format!(
                            "is not empty and holds no {marker_name} (the record {tool} keeps of the files it wrote), so \
                             it is not a folder this tool made and nothing in it is removed or replaced; choose another \
                             --out or empty it yourself"
                        ),
                    ));
                }
            }
        };
        let mut builder = tempfile::Builder::new();
        builder.prefix(".staging-");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            // Folders moved out of it get a new folder's permissions (umask), not 0700.
            builder.permissions(std::fs::Permissions::from_mode(0o777));
        }
        let staging = builder.tempdir_in(out).map_err(io_at(out))?;
        Ok(OwnedDir {
            out: out.to_path_buf(),
            marker_name,
            tool: tool.to_owned(),
            previous,
            created,
            staging: Some(staging),
        })
    }

    /// Refuses a run whose inputs include a file the earlier run's marker lists (the same file:
    /// same device and inode, however the path is spelled): [`OwnedDir::commit`] would replace
    /// or remove it, and an input is never this tool's to delete, even where an earlier marker
    /// names it (a user who copied a manifest to `report.json` in the folder).
    ///
    /// ```
    /// use nrseg_schemas::output::OwnedDir;
    /// let dir = tempfile::tempdir().unwrap();
    /// let out = dir.path().join("r");
    /// let first = OwnedDir::prepare(&out, ".m.json", "t").unwrap();
    /// std::fs::write(first.staging().join("a.json"), "{}").unwrap();
    /// first.commit().unwrap();
    /// let second = OwnedDir::prepare(&out, ".m.json", "t").unwrap();
    /// assert!(second.protect(&[out.join("a.json")]).is_err());
    /// assert!(second.protect(&[dir.path().join("elsewhere.parquet")]).is_ok());
    /// ```
    pub fn protect(&self, inputs: &[PathBuf]) -> Result<(), OutputError> {
        let Some(previous) = &self.previous else { return Ok(()) };
        for input in inputs {
            let Ok(a) = std::fs::metadata(input) else { continue };
            for f in &previous.files {
                let Ok(b) = std::fs::symlink_metadata(self.out.join(f)) else { continue };
                if same_file(&a, &b) {
                    return Err(refuse(
                        input,
                        format!(
                            "is an input of this run and is {} of the earlier run in {}, which this run would replace \
                             or remove; move the input out of that folder or choose another --out",
                            f.display(),
                            self.out.display()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Where the new content is written.
    pub fn staging(&self) -> &Path {
        self.staging.as_ref().expect("present until commit").path()
    }

    /// Moves the staged content into the folder, removes what the previous marker lists and the
    /// new content does not hold, and writes the new marker; returns it. Refuses (before
    /// changing anything) when a staged file would replace something the previous run did not
    /// write, or something that is not a regular file.
    pub fn commit(mut self) -> Result<Marker, OutputError> {
        let staging = self.staging.take().expect("present until commit");
        let (files, dirs) = walk(staging.path()).map_err(io_at(staging.path()))?;
        let previous = self.previous.clone();
        let listed = |p: &Path| previous.as_ref().is_some_and(|m| m.files.contains(p));
        for f in &files {
            let target = self.out.join(f);
            if let Ok(meta) = std::fs::symlink_metadata(&target)
                && (!meta.file_type().is_file() || !listed(f))
            {
                return Err(refuse(
                    &target,
                    format!(
                        "is {} that the earlier run did not write; it is not replaced (move it away or choose another \
                         --out)",
                        if meta.file_type().is_file() { "a file" } else { file_kind(meta.file_type()) }
                    ),
                ));
            }
        }
        for d in &dirs {
            check_dir(&self.out.join(d))?;
        }
        let marker_path = self.out.join(self.marker_name);
        let marker = Marker {
            tool: self.tool.clone(),
            version: env!("CARGO_PKG_VERSION").to_owned(),
            run_id: run_id(),
            files: files.iter().cloned().collect(),
            dirs: dirs.iter().cloned().collect(),
        };
        // While files move, the marker lists both runs' files: a run killed half-way leaves a
        // folder the next run still recognises and cleans.
        let mut pending = marker.clone();
        if let Some(p) = &previous {
            pending.files.extend(p.files.iter().cloned());
            pending.dirs.extend(p.dirs.iter().cloned());
        }
        write_marker(&marker_path, &pending)?;
        for d in &dirs {
            std::fs::create_dir_all(self.out.join(d)).map_err(io_at(&self.out.join(d)))?;
        }
        for f in &files {
            let (from, to) = (staging.path().join(f), self.out.join(f));
            std::fs::rename(&from, &to).map_err(io_at(&to))?;
        }
        if let Some(p) = &previous {
            for f in p.files.difference(&marker.files) {
                let path = self.out.join(f);
                // Only a regular file is removed; what the user put in its place stays.
                if std::fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_file()) {
                    std::fs::remove_file(&path).map_err(io_at(&path))?;
                }
            }
            // Deepest first; a folder that still holds something (the user's) stays.
            let stale: Vec<&PathBuf> = p.dirs.difference(&marker.dirs).collect();
            for d in stale.into_iter().rev() {
                let _ = std::fs::remove_dir(self.out.join(d));
            }
        }
        drop(staging);
        write_marker(&marker_path, &marker)?;
        self.created = false;
        Ok(marker)
    }
}

impl Drop for OwnedDir {
    fn drop(&mut self) {
        drop(self.staging.take());
        if self.created {
            // Only if still empty: it was created by `prepare` and nothing was committed.
            let _ = std::fs::remove_dir(&self.out);
        }
    }
}

/// The files and folders under `root`, relative to it, folders parents first.
fn walk(root: &Path) -> io::Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    let (mut files, mut dirs) = (Vec::new(), Vec::new());
    let mut stack = vec![PathBuf::new()];
    while let Some(rel) = stack.pop() {
        for entry in std::fs::read_dir(root.join(&rel))? {
            let entry = entry?;
            let path = rel.join(entry.file_name());
            if entry.file_type()?.is_dir() {
                dirs.push(path.clone());
                stack.push(path);
            } else {
                files.push(path);
            }
        }
    }
    files.sort();
    dirs.sort();
    Ok((files, dirs))
}

fn read_marker(path: &Path, tool: &str) -> Result<Marker, OutputError> {
    let bytes = crate::limits::read_bounded(path, MAX_MARKER_BYTES)
        .map_err(|e| refuse(path, format!("cannot read the marker: {e}")))?;
    let marker: Marker = serde_json::from_slice(&bytes)
        .map_err(|e| refuse(path, format!("is not a marker {tool} wrote ({e}); nothing is removed")))?;
    if let Some(bad) = marker.files.iter().chain(&marker.dirs).find(|p| !inside(p)) {
        return Err(refuse(
            path,
            format!("lists {}, which is not a path inside the folder; nothing is removed", bad.display()),
        ));
    }
    Ok(marker)
}

fn write_marker(path: &Path, marker: &Marker) -> Result<(), OutputError> {
    write_atomic(path, &serde_json::to_vec_pretty(marker).expect("a marker serializes"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_plain_relative_paths_are_inside() {
        assert!(inside(Path::new("img/a/b.jpg")));
        for p in ["", "/etc/passwd", "../x", "a/../../x", "./a"] {
            assert!(!inside(Path::new(p)), "{p}");
        }
    }

    #[test]
    fn a_second_commit_replaces_the_first_runs_files_and_keeps_the_users() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("report");
        let first = OwnedDir::prepare(&out, ".m.json", "t").unwrap();
        std::fs::create_dir_all(first.staging().join("img/a")).unwrap();
        std::fs::write(first.staging().join("img/a/x.jpg"), b"1").unwrap();
        std::fs::write(first.staging().join("index.html"), b"1").unwrap();
        first.commit().unwrap();
        std::fs::write(out.join("notes.txt"), b"mine").unwrap();
        let second = OwnedDir::prepare(&out, ".m.json", "t").unwrap();
        std::fs::write(second.staging().join("index.html"), b"2").unwrap();
        let marker = second.commit().unwrap();
        assert_eq!(std::fs::read(out.join("index.html")).unwrap(), b"2");
        assert!(!out.join("img").exists(), "the first run's folder is gone with its file");
        assert_eq!(std::fs::read(out.join("notes.txt")).unwrap(), b"mine");
        assert_eq!(marker.files, BTreeSet::from([PathBuf::from("index.html")]));
        let names: BTreeSet<String> =
            std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(names, BTreeSet::from([".m.json".into(), "index.html".into(), "notes.txt".into()]));
    }

    #[test]
    fn a_folder_without_a_marker_is_refused_and_a_failed_run_leaves_no_folder() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("keep.txt"), b"x").unwrap();
        assert!(matches!(OwnedDir::prepare(d.path(), ".m.json", "t"), Err(OutputError::Refused { .. })));
        assert!(d.path().join("keep.txt").exists());
        let out = d.path().join("new");
        drop(OwnedDir::prepare(&out, ".m.json", "t").unwrap());
        assert!(!out.exists(), "an abandoned new folder is removed again");
    }
}
