//! Synthetic training frames from `pgcm-score` manifests (`docs/manifest.md`).
//!
//! Every `--manifest` (a Parquet file or a directory of shards) is one world model's output:
//! its `pgcm.world` metadata is the `pgcm::world::World` that was scored (several, one per
//! variant, for a `pgcm-score --variant all` run; each row names its own), whose image geometry
//! says how the stored images relate to the real camera. A row with `status = ok` and a score
//! `r` becomes a labelled frame: the six images named in the row, the BEV labels of its real
//! sample, and its `R`. Rows under `--min-r` are dropped; failed rows and rows without a score
//! are counted and skipped, and a manifest that gives no frame at all is warned about.
//!
//! The manifests are read through the shared validation pass (`nrseg_schemas::validate`: an R
//! of NaN or 1.5 is refused, or dropped with `--allow-invalid`). Image paths are found under
//! each world's recorded root (`nrseg_schemas::roots`): by its canonical form, never by a
//! relative path resolved against this working directory, where a directory of the same name
//! may hold other images; `--rebase OLD=NEW` says where a moved root is now. A manifest whose
//! `pgcm.*` metadata another writer dropped reads with each world's preset geometry (a custom
//! world's geometry is then unknown, an error) and absolute image paths only.
//!
//! Synthetic sets are **additive**, as in the release's `train_UDA.py` (one dataset per world
//! model, scene names prefixed by the world, concatenated): every (world, variant) is its own
//! set, and a sample rendered by two worlds is two frames. [`SyntheticSet::with_mix`] adds the
//! release's Mix set: one more frame per rendered sample whose world is drawn uniformly at each
//! draw ("randomly selects each frame from any available world model"), so PerLDiff +
//! MagicDrive + Mix over the same samples is three times the frames.
//! [`SyntheticSet::subsample`] keeps a seeded random `N` of the pool (the paper's SSL 1/8 used
//! 2,000 synthetic frames).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use nrseg_schemas::Token;
use nrseg_schemas::manifest::{self as schema, STATUS_OK};
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use nrseg_schemas::roots::{PATHS_KEY, Rebase, RecordedPaths, rebased, relocate, resolve_dir};
use pgcm::drift::Offset;
use pgcm::world::{ImageGeometry, World, worlds_from_metadata};
use serde::Serialize;

use super::DataError;
use super::rng::Rng;

/// The random stream of [`SyntheticSet::subsample`].
const SUBSAMPLE_STREAM: u64 = 21;

/// One world (model and variant) that frames come from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyntheticWorld {
    /// The world model's name.
    pub name: String,
    /// Its variant (`night`, ...), empty for the default generation.
    pub variant: String,
    /// How its images relate to the real camera.
    pub geometry: ImageGeometry,
    /// The manifest(s) it was read from.
    pub manifests: Vec<PathBuf>,
}

impl SyntheticWorld {
    /// `name` or `name-variant`, for logs.
    pub fn label(&self) -> String {
        if self.variant.is_empty() { self.name.clone() } else { format!("{}-{}", self.name, self.variant) }
    }
}

/// One world's rendering of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticChoice {
    /// Index into [`SyntheticSet::worlds`].
    pub world: usize,
    /// Its PGCM score `R`.
    pub r: f64,
    /// The six images, in `CAMERAS` order.
    pub images: Vec<PathBuf>,
    /// `--realign`: the estimated drift its labels are moved by; `None` for the labels as
    /// annotated.
    pub realign: Option<Offset>,
}

/// A synthetic frame: one world's rendering of a sample, or a Mix frame whose world is drawn
/// among its `choices` at each draw.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticFrame {
    /// The nuScenes sample.
    pub sample: Token,
    /// Its scene's name (for the leakage guard).
    pub scene: String,
    /// Index into [`SyntheticSet::sets`].
    pub set: usize,
    /// The renderings to draw from: one for a world's set, every world's for the Mix set.
    pub choices: Vec<SyntheticChoice>,
}

/// What a synthetic set holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SetKind {
    /// The renderings of one world (index into [`SyntheticSet::worlds`]).
    World(usize),
    /// Every rendered sample once, its world drawn at random per draw.
    Mix,
}

/// The label of the Mix set in logs and summaries.
pub const MIX_LABEL: &str = "mix";

/// Rows that did not become frames, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Dropped {
    /// `status = error`.
    pub failed: usize,
    /// `ok` but `r` is null (no camera could be scored).
    pub unscored: usize,
    /// The frame's score (`r`, or `r_aligned_cv` for a realigned frame) is under `min_r`.
    pub below_min_r: usize,
}

/// The default `--realign-max-sigma`: a drift component moves the labels when its interval
/// (`drift_sigma_*`, `pgcm-score --drift`) is at most 0.5 m (along or across the road) or 1
/// degree (rotation): a lane divider's width, and a rotation that moves a point 50 m ahead by
/// under a metre.
pub const REALIGN_MAX_SIGMA: (f64, f64) = (0.5, 1.0);

/// Which synthetic rows become frames, and with which labels and score.
///
/// ```
/// use nrseg::data::manifest::LoadOptions;
/// assert_eq!(LoadOptions::min_r(0.5), LoadOptions { min_r: 0.5, ..LoadOptions::default() });
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// Frames scoring under this are dropped.
    pub min_r: f64,
    /// Moves each frame's labels by its estimated drift (`pgcm-score --drift`) along its
    /// determined axes and scores it by `r_aligned_cv`; a manifest without drift estimates is an
    /// error.
    pub realign: bool,
    /// Drops rows with values no scorer writes instead of refusing the manifest.
    pub allow_invalid: bool,
    /// Where moved world roots are now.
    pub rebase: Vec<Rebase>,
    /// `--realign-max-sigma`: (metres, degrees) under which a drift component is determined
    /// ([`pgcm::drift::Offset::determined`]).
    pub max_sigma: (f64, f64),
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            min_r: 0.0,
            realign: false,
            max_sigma: REALIGN_MAX_SIGMA,
            allow_invalid: false,
            rebase: Vec::new(),
        }
    }
}

impl LoadOptions {
    /// Drops frames under `min_r`; no realignment.
    pub fn min_r(min_r: f64) -> Self {
        LoadOptions { min_r, ..LoadOptions::default() }
    }
}

/// Where one world's images are: its recorded root as given and where it is now.
#[derive(Debug, Clone)]
struct ImageRoot {
    given: PathBuf,
    resolved: PathBuf,
}

/// The root of each world of a manifest, resolved ([`nrseg_schemas::roots::resolve_dir`]);
/// `None` for a world whose root is unknown (metadata lost).
fn image_roots(
    worlds: &[World],
    metadata: &std::collections::BTreeMap<String, String>,
    rebase: &[Rebase],
) -> Result<Vec<Option<ImageRoot>>, String> {
    let paths = metadata
        .get(PATHS_KEY)
        .map(|v| RecordedPaths::parse(v).map_err(|e| format!("`{PATHS_KEY}`: {e}")))
        .transpose()?;
    worlds
        .iter()
        .map(|w| {
            if w.root.as_os_str().is_empty() {
                return Ok(None);
            }
            let canonical = paths.as_ref().and_then(|p| p.world(&w.name, &w.variant)?.canonical.clone());
            let what = format!("world root of `{}`", w.name);
            let resolved = resolve_dir(&what, &w.root, canonical.as_deref(), rebase).map_err(|e| e.to_string())?;
            Ok(Some(ImageRoot { given: w.root.clone(), resolved }))
        })
        .collect()
}

/// Where an image a row names is read: under its world's resolved root, or (root unknown) as
/// an absolute path or through a rebase; a relative path is never resolved against this
/// working directory.
fn image_path(recorded: &str, root: Option<&ImageRoot>, rebase: &[Rebase]) -> Result<PathBuf, String> {
    let p = Path::new(recorded);
    if let Some(r) = root
        && let Some(moved) = relocate(p, &r.given, &r.resolved)
    {
        return Ok(moved);
    }
    if let Some(moved) = rebased(p, rebase) {
        return Ok(moved);
    }
    if p.is_absolute() {
        return Ok(p.to_path_buf());
    }
    Err(format!(
        "image `{recorded}` is relative to the scorer's working directory, which the manifest does not record; \
         pass --rebase {recorded_dir}=DIR to say where it is",
        recorded_dir = p.parent().map_or_else(String::new, |d| d.display().to_string())
    ))
}

/// The worlds of a manifest whose `pgcm.*` metadata is gone: each (world, variant) of its rows
/// with its preset's geometry and no known root.
fn worlds_from_rows(rows: &[schema::ManifestRow]) -> Result<Vec<World>, String> {
    let mut worlds: Vec<World> = Vec::new();
    for row in rows {
        if worlds.iter().any(|w| w.name == row.world && w.variant == row.variant) {
            continue;
        }
        let w = World::new(&row.world, &row.variant, PathBuf::new(), None, None).map_err(|_| {
            format!(
                "no pgcm.* metadata (re-saved by another writer?) and world `{}` is no preset, so its image geometry \
                 is unknown; restore the metadata or score it again",
                row.world
            )
        })?;
        worlds.push(w);
    }
    Ok(worlds)
}

/// What a realigned rendering trains on: the labels moved by the determined part of its drift
/// estimate, weighted by `r_aligned_cv` (each camera scored at the offset the *other* cameras
/// give, so not raised by the maximum over candidates that makes `r_aligned >= R` by
/// construction; R for a manifest that predates it, never the biased `r_aligned`). `None` when
/// no component is determined: the labels stay as annotated, weighted by R.
fn realigned(drift: &schema::Drift, r: f64, (max_m, max_deg): (f64, f64)) -> Option<(f64, Offset)> {
    let offset = Offset::determined(drift, max_m, max_deg);
    (offset != Offset::default()).then(|| (drift.r_aligned_cv.unwrap_or(r), offset))
}

/// All synthetic frames of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SyntheticSet {
    /// The worlds, in the order their manifests were given.
    pub worlds: Vec<SyntheticWorld>,
    /// The sets: one per world (in world order), then the Mix set when added.
    pub sets: Vec<SetKind>,
    /// The frames, set by set, each set in the order of its manifest rows.
    pub frames: Vec<SyntheticFrame>,
    /// Rows skipped.
    pub dropped: Dropped,
}

impl SyntheticSet {
    /// Reads the manifests, keeps `ok` rows scoring at least `options.min_r`, and checks each
    /// row against `index` (its sample and the six key-frame sample_data tokens must be this
    /// dataset's).
    pub fn load(paths: &[PathBuf], options: &LoadOptions, index: &NuScenesIndex) -> Result<Self, DataError> {
        let mut set = SyntheticSet::default();
        let mut by_world: Vec<Vec<SyntheticFrame>> = Vec::new();
        let mut seen: HashSet<(usize, Token)> = HashSet::new();
        let read = schema::ReadOptions {
            invalid: if options.allow_invalid { schema::InvalidRows::Drop } else { schema::InvalidRows::Refuse },
            ..schema::ReadOptions::default()
        };
        for path in paths {
            let err = |reason: String| DataError::Manifest { path: path.clone(), reason };
            let manifest = schema::read_many(std::slice::from_ref(path), &read).map_err(|e| err(e.to_string()))?;
            let worlds = match manifest.metadata.get("pgcm.world") {
                Some(json) => {
                    let worlds = worlds_from_metadata(json).map_err(|e| err(format!("`pgcm.world`: {e}")))?;
                    // As `report` does: a hand-edited geometry or template must not reach the
                    // image transform.
                    for w in &worlds {
                        w.check_recorded().map_err(|e| err(format!("`pgcm.world`: {e}")))?;
                    }
                    worlds
                }
                None if !schema::has_pgcm_metadata(&manifest.metadata) => {
                    worlds_from_rows(&manifest.rows).map_err(err)?
                }
                None => return Err(err("no `pgcm.world` metadata (manifests come from pgcm-score)".to_owned())),
            };
            let roots = image_roots(&worlds, &manifest.metadata, &options.rebase).map_err(err)?;
            let (frames_before, dropped_before) = (by_world.iter().map(Vec::len).sum::<usize>(), set.dropped);
            if options.realign && manifest.rows.iter().all(|r| r.drift.is_none()) {
                return Err(err(
                    "--realign: no row holds a drift estimate (score the world with `pgcm-score --drift`)".to_owned(),
                ));
            }
            let indices =
                worlds.iter().map(|w| set.world_index(w, path)).collect::<Result<Vec<_>, _>>().map_err(err)?;
            by_world.resize_with(set.worlds.len(), Vec::new);
            for row in &manifest.rows {
                let Some(w) = worlds.iter().position(|w| w.name == row.world && w.variant == row.variant) else {
                    let listed: Vec<String> = worlds.iter().map(|w| format!("`{}` `{}`", w.name, w.variant)).collect();
                    return Err(err(format!(
                        "row of sample {} is world `{}` variant `{}`, but the manifest's metadata lists {}",
                        row.sample_token,
                        row.world,
                        row.variant,
                        listed.join(", ")
                    )));
                };
                let world_of_row = w;
                let w = indices[w];
                let r = match (row.status.as_str(), row.r) {
                    (STATUS_OK, Some(r)) => r,
                    (STATUS_OK, None) => {
                        set.dropped.unscored += 1;
                        continue;
                    }
                    _ => {
                        set.dropped.failed += 1;
                        continue;
                    }
                };
                let moved = row.drift.filter(|_| options.realign).and_then(|d| realigned(&d, r, options.max_sigma));
                let (r, realign) = match moved {
                    Some((weight, offset)) => (weight, Some(offset)),
                    None => (r, None),
                };
                if r < options.min_r {
                    set.dropped.below_min_r += 1;
                    continue;
                }
                let sample: Token = row.sample_token.parse().map_err(|e| err(format!("{e}")))?;
                let s = index.sample(sample).map_err(|e| err(format!("{e} (is the manifest from this dataset?)")))?;
                let scene = index.scene(s.scene_token).map_err(|e| err(e.to_string()))?.name.clone();
                if row.cameras.len() != CAMERAS.len() {
                    return Err(err(format!("sample {sample}: {} cameras, expected 6", row.cameras.len())));
                }
                for (channel, cam) in CAMERAS.iter().zip(&row.cameras) {
                    let sd = index.key_frame(sample, channel).map_err(|e| err(e.to_string()))?;
                    if cam.sample_data_token != sd.token.to_string() {
                        return Err(err(format!(
                            "sample {sample} {channel}: the row's sample_data {} is not the key frame {}",
                            cam.sample_data_token, sd.token
                        )));
                    }
                }
                let images = row
                    .cameras
                    .iter()
                    .map(|c| image_path(&c.image, roots[world_of_row].as_ref(), &options.rebase))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(err)?;
                let choice = SyntheticChoice { world: w, r, images, realign };
                if !seen.insert((w, sample)) {
                    return Err(err(format!(
                        "sample {sample} is scored twice for world `{}` (is a manifest given twice?)",
                        set.worlds[w].label()
                    )));
                }
                by_world[w].push(SyntheticFrame { sample, scene, set: w, choices: vec![choice] });
            }
            if by_world.iter().map(Vec::len).sum::<usize>() == frames_before {
                let d = set.dropped;
                tracing::warn!(
                    "manifest {} gives no synthetic frame: {} rows ({} failed, {} without R, {} under --min-r {})",
                    path.display(),
                    manifest.rows.len(),
                    d.failed - dropped_before.failed,
                    d.unscored - dropped_before.unscored,
                    d.below_min_r - dropped_before.below_min_r,
                    options.min_r
                );
            }
        }
        set.sets = (0..set.worlds.len()).map(SetKind::World).collect();
        set.frames = by_world.into_iter().flatten().collect();
        Ok(set)
    }

    /// Adds the Mix set: one frame per sample any world rendered (in order of first
    /// appearance), drawing among every world's rendering of it.
    pub fn with_mix(mut self) -> Self {
        let mix = self.sets.len();
        let mut frame_of: HashMap<Token, usize> = HashMap::new();
        let mut frames: Vec<SyntheticFrame> = Vec::new();
        for f in &self.frames {
            let i = *frame_of.entry(f.sample).or_insert_with(|| {
                frames.push(SyntheticFrame { sample: f.sample, scene: f.scene.clone(), set: mix, choices: Vec::new() });
                frames.len() - 1
            });
            frames[i].choices.extend(f.choices.iter().cloned());
        }
        self.sets.push(SetKind::Mix);
        self.frames.extend(frames);
        self
    }

    /// Keeps `n` frames of the pool, drawn uniformly without replacement from `seed` (in pool
    /// order); an error when the pool has fewer.
    pub fn subsample(mut self, n: usize, seed: u64) -> Result<Self, DataError> {
        if n > self.frames.len() {
            return Err(DataError::Split(format!(
                "--synthetic-frames {n}: the manifests give only {} synthetic frames",
                self.frames.len()
            )));
        }
        let mut keep = vec![false; self.frames.len()];
        for i in Rng::derive(seed, &[SUBSAMPLE_STREAM]).permutation(self.frames.len()).into_iter().take(n) {
            keep[i] = true;
        }
        let frames = std::mem::take(&mut self.frames);
        self.frames = frames.into_iter().zip(keep).filter_map(|(f, k)| k.then_some(f)).collect();
        Ok(self)
    }

    /// Renderings whose labels are moved by their drift estimate (`--realign`), over every
    /// world's set (a Mix frame's renderings are its worlds' again). Under `--realign` the
    /// others have no estimate (no road to align in the frame) and train on the labels as
    /// annotated with their `r`.
    pub fn realigned_renderings(&self) -> usize {
        self.frames
            .iter()
            .filter(|f| matches!(self.sets[f.set], SetKind::World(_)))
            .filter(|f| f.choices.iter().any(|c| c.realign.is_some()))
            .count()
    }

    /// A set's name: its world's label, or [`MIX_LABEL`].
    pub fn set_label(&self, set: usize) -> String {
        match self.sets[set] {
            SetKind::World(w) => self.worlds[w].label(),
            SetKind::Mix => MIX_LABEL.to_owned(),
        }
    }

    /// The frames of set `set`, with their indices into [`SyntheticSet::frames`].
    pub fn set_frames(&self, set: usize) -> impl Iterator<Item = (usize, &SyntheticFrame)> {
        self.frames.iter().enumerate().filter(move |(_, f)| f.set == set)
    }

    /// The index of `world` (by name and variant), adding it on first sight; the same world
    /// from two manifests must have the same geometry.
    fn world_index(&mut self, world: &World, manifest: &Path) -> Result<usize, String> {
        if let Some(i) = self.worlds.iter().position(|w| w.name == world.name && w.variant == world.variant) {
            if self.worlds[i].geometry != world.geometry {
                return Err(format!(
                    "world `{}` has image geometry {:?} here but {:?} in {}",
                    self.worlds[i].label(),
                    world.geometry,
                    self.worlds[i].geometry,
                    self.worlds[i].manifests[0].display()
                ));
            }
            self.worlds[i].manifests.push(manifest.to_path_buf());
            return Ok(i);
        }
        self.worlds.push(SyntheticWorld {
            name: world.name.clone(),
            variant: world.variant.clone(),
            geometry: world.geometry,
            manifests: vec![manifest.to_path_buf()],
        });
        Ok(self.worlds.len() - 1)
    }
}
