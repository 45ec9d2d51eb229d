//! Where a manifest's paths point. `pgcm-score` records the dataroot and every world root it
//! read twice, as given (often relative to its working directory) and canonical (absolute,
//! symbolic links resolved), under the `pgcm.paths` key; readers in another working directory
//! (`pgcm-score report`, `nrseg-train`) find the files through the canonical form.
//!
//! A reader never resolves a recorded relative path against its own working directory on its
//! own: a `base_world/worlds/perldiff` there may be another copy, a decoy, or another world,
//! and its images would be drawn or trained on beside the IoU of the recorded ones. When the
//! recorded root is gone and only such a match exists, [`resolve_dir`] refuses, naming both;
//! `--rebase OLD=NEW` ([`Rebase`]) says where a moved root is now.

use std::path::{Component, Path, PathBuf};

/// The metadata key of [`RecordedPaths`] (JSON).
pub const PATHS_KEY: &str = "pgcm.paths";

/// A directory (or file) as the run was given it and as it resolved.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RecordedDir {
    /// As given on the command line (or derived from the dataroot).
    pub given: PathBuf,
    /// Absolute, symbolic links resolved, at scoring time; `None` if it did not resolve.
    pub canonical: Option<PathBuf>,
}

impl RecordedDir {
    /// `given` and its canonical form now.
    pub fn record(given: &Path) -> Self {
        RecordedDir { given: given.to_path_buf(), canonical: given.canonicalize().ok() }
    }
}

/// One world root of a run.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RecordedWorld {
    /// World name.
    pub world: String,
    /// Variant (empty for the default generation).
    pub variant: String,
    /// Its root.
    pub root: RecordedDir,
}

/// What `pgcm.paths` holds.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RecordedPaths {
    /// The scorer's working directory, which the relative forms are relative to.
    pub cwd: Option<PathBuf>,
    /// The nuScenes dataroot.
    pub dataroot: RecordedDir,
    /// The world roots, one per variant scored.
    pub worlds: Vec<RecordedWorld>,
    /// The segmentation model, when the run used one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<RecordedDir>,
    /// The precomputed BEV labels (`--labels`), when the run read them instead of the map:
    /// `pgcm.reference_settings` records the directory as given, relative to the scorer's
    /// working directory as often as not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<RecordedDir>,
}

impl RecordedPaths {
    /// The record of a run over `dataroot` and `worlds` (name, variant, root) with `model`,
    /// made now.
    pub fn record<'a>(
        dataroot: &Path,
        worlds: impl IntoIterator<Item = (&'a str, &'a str, &'a Path)>,
        model: Option<&Path>,
    ) -> Self {
        RecordedPaths {
            model: model.map(RecordedDir::record),
            labels: None,
            cwd: std::env::current_dir().ok(),
            dataroot: RecordedDir::record(dataroot),
            worlds: worlds
                .into_iter()
                .map(|(world, variant, root)| RecordedWorld {
                    world: world.to_owned(),
                    variant: variant.to_owned(),
                    root: RecordedDir::record(root),
                })
                .collect(),
        }
    }

    /// Reads the `pgcm.paths` value.
    pub fn parse(value: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(value)
    }

    /// The record of a world's root.
    pub fn world(&self, world: &str, variant: &str) -> Option<&RecordedDir> {
        self.worlds.iter().find(|w| w.world == world && w.variant == variant).map(|w| &w.root)
    }
}

/// `--rebase OLD=NEW`: a recorded path under `OLD` (its canonical or its given form) is read
/// under `NEW`.
///
/// ```
/// use nrseg_schemas::roots::Rebase;
/// let r: Rebase = "/old/data=/new/data".parse().unwrap();
/// assert_eq!(r.apply(std::path::Path::new("/old/data/worlds/perldiff")).unwrap(), std::path::Path::new("/new/data/worlds/perldiff"));
/// assert!(r.apply(std::path::Path::new("/old/database")).is_none());
/// assert!("nothing".parse::<Rebase>().is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Rebase {
    /// The recorded prefix.
    pub old: PathBuf,
    /// Where it is now.
    pub new: PathBuf,
}

impl std::str::FromStr for Rebase {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (old, new) = s.split_once('=').ok_or_else(|| format!("`{s}` is not OLD=NEW"))?;
        if old.is_empty() || new.is_empty() {
            return Err(format!("`{s}`: both OLD and NEW must be paths"));
        }
        Ok(Rebase { old: old.into(), new: new.into() })
    }
}

impl Rebase {
    /// `path` moved from under `old` to under `new`, if it is under `old` (whole components).
    pub fn apply(&self, path: &Path) -> Option<PathBuf> {
        let rest = path.strip_prefix(&self.old).ok()?;
        Some(if rest.as_os_str().is_empty() { self.new.clone() } else { self.new.join(rest) })
    }
}

/// The first rebase that applies to `path`.
pub fn rebased(path: &Path, rebases: &[Rebase]) -> Option<PathBuf> {
    rebases.iter().find_map(|r| r.apply(path))
}

/// Why a recorded directory cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RootError {
    /// Neither the recorded directory nor a rebased one exists.
    #[error("the recorded {what} {recorded} does not exist (pass --rebase {recorded}=NEW if it moved)")]
    Missing {
        /// What it is (`world root`, ...).
        what: String,
        /// The recorded path.
        recorded: PathBuf,
    },
    /// The recorded directory is gone and only a match relative to this working directory exists.
    #[error(
        "the recorded {what} {recorded} does not exist, and {here} (the recorded `{given}` relative to this \
         working directory) may be another copy; it is not used unless you say so: --rebase {recorded}={here}"
    )]
    OnlyHere {
        /// What it is.
        what: String,
        /// The recorded path (canonical when recorded).
        recorded: PathBuf,
        /// The relative form as recorded.
        given: PathBuf,
        /// Where that form points from here.
        here: PathBuf,
    },
    /// A rebased directory does not exist.
    #[error("the {what} {recorded}, rebased to {rebased}, does not exist")]
    RebasedMissing {
        /// What it is.
        what: String,
        /// The recorded path.
        recorded: PathBuf,
        /// Where the rebase points.
        rebased: PathBuf,
    },
}

/// The directory a recorded `given` / `canonical` pair names now: a `--rebase` of either form
/// first, then the canonical form, then the given form if it is absolute and exists. A relative given form
/// is never resolved against this working directory; if it would match there, the error names
/// both (`what` says what the directory is, e.g. `world root of perldiff`).
///
/// ```
/// use nrseg_schemas::roots::{RootError, resolve_dir};
/// let d = tempfile::tempdir().unwrap();
/// assert_eq!(resolve_dir("w", std::path::Path::new("rel"), Some(d.path()), &[]).unwrap(), d.path());
/// let gone = d.path().join("gone");
/// assert!(matches!(resolve_dir("w", &gone, Some(&gone), &[]), Err(RootError::Missing { .. })));
/// ```
pub fn resolve_dir(
    what: &str,
    given: &Path,
    canonical: Option<&Path>,
    rebases: &[Rebase],
) -> Result<PathBuf, RootError> {
    resolve(what, given, canonical, rebases, Path::is_dir)
}

/// [`resolve_dir`] for a recorded file (a model).
pub fn resolve_file(
    what: &str,
    given: &Path,
    canonical: Option<&Path>,
    rebases: &[Rebase],
) -> Result<PathBuf, RootError> {
    resolve(what, given, canonical, rebases, Path::is_file)
}

fn resolve(
    what: &str,
    given: &Path,
    canonical: Option<&Path>,
    rebases: &[Rebase],
    exists: fn(&Path) -> bool,
) -> Result<PathBuf, RootError> {
    let recorded = canonical.unwrap_or(given);
    if let Some(new) = canonical.and_then(|c| rebased(c, rebases)).or_else(|| rebased(given, rebases)) {
        return if exists(&new) {
            Ok(new)
        } else {
            Err(RootError::RebasedMissing { what: what.to_owned(), recorded: recorded.to_path_buf(), rebased: new })
        };
    }
    if let Some(c) = canonical.filter(|c| exists(c)) {
        return Ok(c.to_path_buf());
    }
    if given.is_absolute() {
        // The same absolute path the run was given (a symbolic link may now lead elsewhere,
        // as when a dataset moved and its old name was linked to the new place).
        if exists(given) {
            return Ok(given.to_path_buf());
        }
    } else if exists(given) {
        let here = std::env::current_dir().map_or_else(|_| given.to_path_buf(), |d| d.join(given));
        return Err(RootError::OnlyHere {
            what: what.to_owned(),
            recorded: recorded.to_path_buf(),
            given: given.to_path_buf(),
            here,
        });
    }
    Err(RootError::Missing { what: what.to_owned(), recorded: recorded.to_path_buf() })
}

/// `path` (recorded under the given root `given_root`) under the resolved root `root`; `None`
/// when `path` is not under `given_root`.
///
/// ```
/// use std::path::Path;
/// use nrseg_schemas::roots::relocate;
/// let p = relocate(Path::new("w/perldiff/samples/CAM_FRONT/a.png"), Path::new("w/perldiff"), Path::new("/abs/perldiff"));
/// assert_eq!(p.unwrap(), Path::new("/abs/perldiff/samples/CAM_FRONT/a.png"));
/// assert!(relocate(Path::new("elsewhere/a.png"), Path::new("w/perldiff"), Path::new("/abs")).is_none());
/// ```
pub fn relocate(path: &Path, given_root: &Path, root: &Path) -> Option<PathBuf> {
    let rest = path.strip_prefix(given_root).ok()?;
    // A recorded path that climbs out of its root (`../`) is not under it.
    rest.components().all(|c| matches!(c, Component::Normal(_))).then(|| root.join(rest))
}
