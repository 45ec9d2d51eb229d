//! `pgcm-score report`: turns manifests into a self-contained static HTML report, because data
//! teams judge a world model's output by looking at it.
//!
//! The report folder holds `index.html` (per world and variant: statistics side by side, the R
//! histogram, per-camera IoU, R along each scene, failed frames, and a gallery of the worst
//! frames and of a random sample; for manifests scored with `--drift`, the drift histograms and
//! a gallery of the largest drift), one detail page per gallery frame under `frames/`, the plots
//! (SVG) under `plots/`, the gallery images under `img/`, and `report.json` with every number
//! shown. Everything is referenced by relative paths and nothing is fetched from elsewhere, so
//! the folder opens from disk and can be copied or archived whole. Layout: `docs/report.md`.
//!
//! The report is built in a hidden staging folder inside `--out` and moved into place at the
//! end, so a failed run leaves the previous report intact. `--out` must be new, empty, or a
//! report folder this tool wrote: it recognises its own by the marker [`MARKER`], which lists
//! every file the report wrote, and removes only those ([`nrseg_schemas::output::OwnedDir`]);
//! any other folder is refused, never emptied.

pub mod drift;
pub mod gallery;
pub mod html;
pub mod pages;
pub mod plots;
pub mod sources;

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use nrseg_schemas::Token;
use nrseg_schemas::manifest::{Duplicates, ManifestError, ManifestRow, RowKeys, STATUS_OK};
use nrseg_schemas::nuscenes::CAMERAS;

use crate::io::write_atomic;
use crate::pipeline::stages::SegmentationSource;
use crate::reference::{Reference, ReferenceError};
use crate::runtime::{Runtime, RuntimeError};
use crate::segment::{Preprocess, SegmentError, Segmenter, SegmenterOptions};
use crate::summary::{self, SceneSeries, WorldStats};
use drift::{DriftPlots, DriftSection};
use gallery::{DrawnFrame, Job};
use plots::{Histogram, PlotError};
use sources::{DrawSettings, Source};

/// Bins of the R histograms over [0, 1].
pub const HISTOGRAM_BINS: usize = 20;

/// The marker a report folder holds: the run id and every file the report wrote.
pub const MARKER: &str = ".pgcm-report.json";

/// Errors that stop a report (a gallery frame that cannot be drawn only shows why).
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A manifest could not be read.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// The manifests hold no rows.
    #[error("{0}: no rows to report")]
    Empty(String),
    /// The threshold is not in [0, 1].
    #[error("--threshold {0} is not a number in [0, 1]")]
    Threshold(f64),
    /// Metadata needed to draw the gallery is missing or malformed.
    #[error("{path}: metadata `{key}` {reason}")]
    Metadata {
        /// The manifest.
        path: PathBuf,
        /// The key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A world root or the model is not where the manifest recorded it ([`nrseg_schemas::roots`]).
    #[error("{path}: {source}")]
    RecordedPath {
        /// The manifest.
        path: PathBuf,
        /// Why the recorded root cannot be used.
        source: nrseg_schemas::roots::RootError,
    },
    /// The dataset could not be opened.
    #[error("dataset {dataroot}: {source}")]
    Reference {
        /// The dataroot.
        dataroot: PathBuf,
        /// Why.
        source: Box<ReferenceError>,
    },
    /// The run used a model but none can be found to redraw M_s.
    #[error("{path} was scored with the model {model}, which does not exist here; pass --model FILE to draw M_s")]
    ModelMissing {
        /// The manifest.
        path: PathBuf,
        /// The model looked for.
        model: PathBuf,
    },
    /// The run used a model but the manifest does not name it.
    #[error("{0} was scored with a model it does not name (no `pgcm.model`); pass --model FILE to draw M_s")]
    NoModel(PathBuf),
    /// ONNX Runtime could not be loaded.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The model could not be opened.
    #[error(transparent)]
    Segmenter(#[from] SegmentError),
    /// A plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// `--out` is not a folder this tool may write the report into, or a file in it would
    /// replace something the earlier report did not write.
    #[error(transparent)]
    Out(nrseg_schemas::output::OutputError),
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What to report and where.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Manifests (files or shard directories); rows are grouped by (world, variant) across them.
    pub manifests: Vec<PathBuf>,
    /// nuScenes dataroot the manifests were scored on (for the gallery's images and labels).
    pub dataroot: PathBuf,
    /// Table directory under the dataroot.
    pub version: String,
    /// The report folder: new, empty, or an earlier report (only its files are replaced).
    pub out: PathBuf,
    /// Model to redraw M_s with instead of the `pgcm.model` each manifest records.
    pub model: Option<PathBuf>,
    /// ONNX Runtime library (as for scoring).
    pub ort_lib: Option<PathBuf>,
    /// R below this counts as low.
    pub threshold: f64,
    /// Gallery frames per world: the lowest R.
    pub worst: usize,
    /// Gallery frames per world: a random sample of the others.
    pub random: usize,
    /// Seed of the random sample.
    pub seed: u64,
    /// A frame (world, variant, sample) in several rows: keep the first instead of refusing.
    pub dedupe: bool,
    /// Drop rows with values no scorer writes instead of refusing the manifest.
    pub allow_invalid: bool,
    /// `--rebase OLD=NEW`: recorded world roots under OLD are read under NEW.
    pub rebase: Vec<nrseg_schemas::roots::Rebase>,
}

/// One manifest as the report names it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InputInfo {
    /// The path given.
    pub path: PathBuf,
    /// Its rows.
    pub rows: usize,
    /// Its `pgcm.*` metadata.
    pub metadata: BTreeMap<String, String>,
}

/// A frame that could not be scored.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FailedFrame {
    /// The sample.
    pub sample_token: String,
    /// Its scene.
    pub scene_name: String,
    /// Why, as the manifest says.
    pub error: Option<String>,
}

/// The relative paths of a world's plots.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PlotFiles {
    /// R histogram.
    pub histogram: String,
    /// Mean IoU per camera.
    pub cameras: String,
    /// R along each scene.
    pub scenes: String,
}

/// One frame of a gallery.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GalleryEntry {
    /// The manifest row.
    pub row: ManifestRow,
    /// The manifest it came from.
    pub manifest: PathBuf,
    /// Its detail page, relative to the report root (absent when the token is no sample token).
    pub page: Option<String>,
    /// Its images.
    pub drawn: Option<DrawnFrame>,
    /// Why it could not be drawn.
    pub draw_error: Option<String>,
}

/// One (world, variant) of the report.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WorldSection {
    /// Folder-safe name, unique in the report: `<world>[-<variant>]`.
    pub key: String,
    /// Statistics (shared with `pgcm-score summary`).
    pub stats: WorldStats,
    /// Frames per R bin ([`HISTOGRAM_BINS`] equal bins of [0, 1]), as plotted.
    pub histogram: Vec<usize>,
    /// R along each scene.
    pub scenes: Vec<SceneSeries>,
    /// Frames that could not be scored.
    pub failed: Vec<FailedFrame>,
    /// The lowest-R frames, lowest first.
    pub worst: Vec<GalleryEntry>,
    /// A random sample of the other frames.
    pub random: Vec<GalleryEntry>,
    /// Its plots.
    pub plots: PlotFiles,
    /// Its drift estimates and the largest-drift gallery (`pgcm-score --drift`); `None` when no
    /// row holds an estimate.
    pub drift: Option<DriftSection>,
}

impl WorldSection {
    /// Its galleries, in page order: the lowest R, the random sample, the largest drift (empty
    /// without drift estimates).
    pub fn galleries(&self) -> [&[GalleryEntry]; 3] {
        [&self.worst, &self.random, self.drift.as_ref().map_or(&[][..], |d| &d.gallery)]
    }

    /// Every gallery entry; a frame in two galleries comes twice.
    pub fn entries(&self) -> impl Iterator<Item = &GalleryEntry> {
        self.galleries().into_iter().flatten()
    }

    /// Entry `k` of gallery `list` (as in [`WorldSection::galleries`]).
    fn entry_mut(&mut self, list: usize, k: usize) -> &mut GalleryEntry {
        match list {
            0 => &mut self.worst[k],
            1 => &mut self.random[k],
            _ => &mut self.drift.as_mut().expect("a drift gallery entry has a drift section").gallery[k],
        }
    }
}

/// Everything the report shows; written as `report.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportData {
    /// `pgcm-score` version.
    pub tool_version: &'static str,
    /// R below this counts as low.
    pub threshold: f64,
    /// The manifests.
    pub inputs: Vec<InputInfo>,
    /// Per (world, variant), in name order.
    pub worlds: Vec<WorldSection>,
}

/// What `generate` wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportSummary {
    /// The report's front page.
    pub index: PathBuf,
    /// Worlds (and variants) reported.
    pub worlds: usize,
    /// Rows read.
    pub frames: usize,
    /// Gallery frames drawn (a frame shown in two galleries counts once).
    pub drawn: usize,
    /// Gallery frames that could not be drawn.
    pub not_drawn: usize,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// A folder-safe name for a world and variant: one bounded path component
/// ([`nrseg_schemas::output::component`]).
fn slug(world: &str, variant: &str) -> String {
    let name = if variant.is_empty() { world.to_owned() } else { format!("{world}-{variant}") };
    nrseg_schemas::output::component(&name)
}

/// Builds the report described by `opts`.
pub fn generate(opts: &ReportOptions) -> Result<ReportSummary, ReportError> {
    let start = Instant::now();
    if !(0.0..=1.0).contains(&opts.threshold) {
        return Err(ReportError::Threshold(opts.threshold));
    }
    // Refused before any work: a folder holding anything but an earlier report.
    let out =
        nrseg_schemas::output::OwnedDir::prepare(&opts.out, MARKER, "pgcm-score report").map_err(ReportError::Out)?;
    out.protect(&opts.manifests).map_err(ReportError::Out)?;
    let mut sources = Vec::new();
    let mut rows = Vec::new();
    let mut origin = Vec::new();
    let mut keys = RowKeys::new(if opts.dedupe { Duplicates::KeepFirst } else { Duplicates::Refuse });
    for path in &opts.manifests {
        let (source, r) = sources::read(path, opts.dedupe, opts.allow_invalid)?;
        for row in r {
            if keys.admit(&row, path)? {
                origin.push(sources.len());
                rows.push(row);
            }
        }
        sources.push(source);
    }
    keys.finish();
    if rows.is_empty() {
        let names: Vec<String> = opts.manifests.iter().map(|p| p.display().to_string()).collect();
        return Err(ReportError::Empty(names.join(", ")));
    }
    let write_err = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReportError::Write { path, source }
    };
    let root = out.staging();

    tracing::debug!(rows = rows.len(), seconds = start.elapsed().as_secs_f64(), "manifests read");
    let mut worlds = sections(&rows, &origin, &sources, opts);
    tracing::debug!(seconds = start.elapsed().as_secs_f64(), "statistics");
    draw_galleries(&mut worlds, &sources, opts, root)?;
    tracing::debug!(seconds = start.elapsed().as_secs_f64(), "gallery drawn");
    let y_max = plots::shared_y_max(worlds.iter().map(|w| w.histogram.as_slice()));
    let drifts = || worlds.iter().filter_map(|w| w.drift.as_ref());
    let drift_y_max = (
        plots::shared_y_max(drifts().map(|d| d.translation.counts.as_slice())),
        plots::shared_y_max(drifts().map(|d| d.yaw.counts.as_slice())),
    );
    for w in &worlds {
        let title = section_title(&w.stats);
        let r = Histogram { counts: &w.histogram, range: (0.0, 1.0), x_desc: "R", marker: Some(opts.threshold), y_max };
        let mut svgs = vec![
            (&w.plots.histogram, plots::histogram(&title, &r)?),
            (&w.plots.cameras, plots::camera_bars(&title, &CAMERAS, &w.stats.camera_mean_iou)?),
            (&w.plots.scenes, plots::scenes(&title, &w.scenes)?),
        ];
        if let Some(d) = &w.drift {
            let plot = |h: &drift::DriftHistogram, x_desc, y_max| {
                plots::histogram(&title, &Histogram { counts: &h.counts, range: h.range, x_desc, marker: None, y_max })
            };
            svgs.push((
                &d.plots.translation,
                plot(&d.translation, "drift translation √(dx² + dy²), m", drift_y_max.0)?,
            ));
            svgs.push((&d.plots.yaw, plot(&d.yaw, "drift rotation |dyaw|, degrees", drift_y_max.1)?));
        }
        for (file, svg) in svgs {
            let path = root.join(file);
            write_atomic(&path, svg.as_bytes()).map_err(write_err(&path))?;
        }
    }
    let data = ReportData {
        tool_version: env!("CARGO_PKG_VERSION"),
        threshold: opts.threshold,
        inputs: sources
            .iter()
            .enumerate()
            .map(|(i, s)| InputInfo {
                path: s.path.clone(),
                rows: origin.iter().filter(|&&o| o == i).count(),
                metadata: s.metadata.clone(),
            })
            .collect(),
        worlds,
    };
    let mut written = HashSet::new();
    for w in &data.worlds {
        for e in w.entries() {
            // A frame in two galleries has one page: its content depends only on the row.
            if let Some(page) = e.page.as_ref().filter(|p| written.insert(p.as_str())) {
                let path = root.join(page);
                write_atomic(&path, pages::detail(&data, w, e).as_bytes()).map_err(write_err(&path))?;
            }
        }
    }
    let index = root.join("index.html");
    write_atomic(&index, pages::index(&data).as_bytes()).map_err(write_err(&index))?;
    let json = root.join("report.json");
    write_atomic(&json, &serde_json::to_vec_pretty(&data).expect("serializable")).map_err(write_err(&json))?;

    let mut shown = HashSet::new();
    let (mut drawn, mut not_drawn) = (0, 0);
    for w in &data.worlds {
        for e in w.entries().filter(|e| shown.insert((&w.key, &e.row.sample_token))) {
            if e.drawn.is_some() { drawn += 1 } else { not_drawn += 1 }
        }
    }
    out.commit().map_err(|e| match e {
        nrseg_schemas::output::OutputError::Io { path, source } => ReportError::Write { path, source },
        refused @ nrseg_schemas::output::OutputError::Refused { .. } => ReportError::Out(refused),
    })?;
    Ok(ReportSummary {
        index: opts.out.join("index.html"),
        worlds: data.worlds.len(),
        frames: rows.len(),
        drawn,
        not_drawn,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// `world` or `world (variant)`.
pub fn section_title(s: &WorldStats) -> String {
    if s.variant.is_empty() { s.world.clone() } else { format!("{} ({})", s.world, s.variant) }
}

/// The sections with their statistics and chosen (not yet drawn) gallery frames.
fn sections(rows: &[ManifestRow], origin: &[usize], sources: &[Source], opts: &ReportOptions) -> Vec<WorldSection> {
    let mut keys = HashSet::new();
    summary::world_groups(rows)
        .into_iter()
        .map(|((world, variant), idx)| {
            let group: Vec<&ManifestRow> = idx.iter().map(|&i| &rows[i]).collect();
            let mut key = slug(world, variant);
            while !keys.insert(key.clone()) {
                key.push('_');
            }
            let sel = gallery::select(rows, &idx, opts.worst, opts.random, opts.seed);
            let group_sources: BTreeSet<usize> = idx.iter().map(|&i| origin[i]).collect();
            let searched = group_sources.into_iter().filter_map(|s| sources[s].searched()).reduce(drift::Searched::max);
            let drift_plots = DriftPlots {
                translation: format!("plots/{key}_drift_translation.svg"),
                yaw: format!("plots/{key}_drift_yaw.svg"),
            };
            let entry = |i: usize| {
                let row = rows[i].clone();
                let page = row.sample_token.parse::<Token>().ok().map(|t| format!("frames/{key}/{t}.html"));
                GalleryEntry { row, manifest: sources[origin[i]].path.clone(), page, drawn: None, draw_error: None }
            };
            let drift = drift::section(&group, searched, drift_plots).map(|mut d| {
                d.gallery = gallery::select_drift(rows, &idx, opts.worst).into_iter().map(&entry).collect();
                d
            });
            WorldSection {
                stats: summary::group_stats(world, variant, &group, opts.threshold),
                histogram: summary::histogram(&group, HISTOGRAM_BINS),
                scenes: summary::scene_series(&group),
                failed: group
                    .iter()
                    .filter(|r| r.status != STATUS_OK)
                    .map(|r| FailedFrame {
                        sample_token: r.sample_token.clone(),
                        scene_name: r.scene_name.clone(),
                        error: r.error.clone(),
                    })
                    .collect(),
                worst: sel.worst.iter().map(|&i| entry(i)).collect(),
                random: sel.random.iter().map(|&i| entry(i)).collect(),
                plots: PlotFiles {
                    histogram: format!("plots/{key}_histogram.svg"),
                    cameras: format!("plots/{key}_cameras.svg"),
                    scenes: format!("plots/{key}_scenes.svg"),
                },
                drift,
                key,
            }
        })
        .collect()
}

/// What drawing needs of each manifest whose frames the gallery shows: its settings, its
/// dataset (one per distinct reference settings) and its model (one per model and input size).
struct Drawing {
    settings: Vec<Option<DrawSettings>>,
    references: Vec<Reference>,
    source_reference: Vec<usize>,
    segmenters: Vec<Segmenter>,
    source_segmenter: Vec<Option<usize>>,
}

fn open_drawing(needed: &[bool], sources: &[Source], opts: &ReportOptions) -> Result<Drawing, ReportError> {
    let mut d = Drawing {
        settings: Vec::new(),
        references: Vec::new(),
        source_reference: Vec::new(),
        segmenters: Vec::new(),
        source_segmenter: Vec::new(),
    };
    let mut runtime: Option<Runtime> = None;
    let mut models: Vec<(PathBuf, Preprocess)> = Vec::new();
    for (source, &needed) in sources.iter().zip(needed) {
        // A manifest another writer re-saved has lost the settings its masks were built with:
        // its frames are listed, not redrawn with guessed settings.
        if !needed || source.metadata_lost() {
            d.settings.push(None);
            d.source_reference.push(usize::MAX);
            d.source_segmenter.push(None);
            continue;
        }
        let s = source.draw_settings(&opts.rebase)?;
        let r = if let Some(r) = d.references.iter().position(|r| r.settings == s.reference) {
            r
        } else {
            let r = Reference::open(&opts.dataroot, &opts.version, s.reference.clone())
                .map_err(|e| ReportError::Reference { dataroot: opts.dataroot.clone(), source: Box::new(e) })?;
            d.references.push(r);
            d.references.len() - 1
        };
        d.source_reference.push(r);
        let seg = match &s.score.segmentation {
            SegmentationSource::Masks { .. } => None,
            SegmentationSource::Model { preprocess, .. } => {
                let model = match (&opts.model, &s.model) {
                    (Some(m), _) | (None, Some(Ok(m))) => m.clone(),
                    (None, Some(Err(e))) => {
                        return Err(ReportError::RecordedPath { path: source.path.clone(), source: e.clone() });
                    }
                    (None, None) => return Err(ReportError::NoModel(source.path.clone())),
                };
                if !model.is_file() {
                    return Err(ReportError::ModelMissing { path: source.path.clone(), model });
                }
                let key = (model, *preprocess);
                if let Some(i) = models.iter().position(|m| *m == key) {
                    Some(i)
                } else {
                    if runtime.is_none() {
                        runtime = Some(crate::runtime::load(opts.ort_lib.as_deref())?);
                    }
                    let rt = runtime.as_ref().expect("loaded above");
                    let options = SegmenterOptions { preprocess: key.1, ..SegmenterOptions::default() };
                    d.segmenters.push(Segmenter::open(rt, &key.0, &options)?);
                    models.push(key);
                    Some(models.len() - 1)
                }
            }
        };
        d.source_segmenter.push(seg);
        d.settings.push(Some(s));
    }
    Ok(d)
}

/// Draws every gallery frame into `root` and records the outcome in its entry.
fn draw_galleries(
    worlds: &mut [WorldSection],
    sources: &[Source],
    opts: &ReportOptions,
    root: &Path,
) -> Result<(), ReportError> {
    let source_of = |e: &GalleryEntry| sources.iter().position(|s| s.path == e.manifest).expect("entry of a source");
    let mut needed = vec![false; sources.len()];
    for e in worlds.iter().flat_map(WorldSection::entries) {
        needed[source_of(e)] = true;
    }
    if !needed.contains(&true) {
        return Ok(());
    }
    let mut d = open_drawing(&needed, sources, opts)?;
    // Each entry's job; a frame in two galleries of a world is drawn once (same folder).
    let mut slots = Vec::new();
    let mut job_of_dir: HashMap<String, usize> = HashMap::new();
    let mut invalid = Vec::new();
    let mut jobs = Vec::new();
    for (w, world) in worlds.iter().enumerate() {
        for (list, entries) in world.galleries().into_iter().enumerate() {
            for (k, e) in entries.iter().enumerate() {
                let s = source_of(e);
                let Some(settings) = d.settings[s].as_ref() else {
                    let why = format!(
                        "{} has no pgcm.* metadata (re-saved by another writer?): the world root and the settings its \
                         masks were built with are unknown, so its frames are not redrawn",
                        sources[s].path.display()
                    );
                    invalid.push(((w, list, k), why));
                    continue;
                };
                match (e.row.sample_token.parse::<Token>(), settings.world_of(&e.row)) {
                    (Ok(token), Some(row_world)) => {
                        let dir = format!("img/{}/{token}", world.key);
                        let job = *job_of_dir.entry(dir.clone()).or_insert_with(|| {
                            jobs.push(Job {
                                reference: &d.references[d.source_reference[s]],
                                world: row_world,
                                settings: &settings.score,
                                segmenter: d.source_segmenter[s],
                                token,
                                dir,
                            });
                            jobs.len() - 1
                        });
                        slots.push(((w, list, k), job));
                    }
                    (Err(_), _) => {
                        invalid.push(((w, list, k), format!("`{}` is not a sample token", e.row.sample_token)));
                    }
                    (Ok(_), None) => {
                        let why = format!(
                            "world `{}` variant `{}` is not among the worlds of its manifest's `pgcm.world`",
                            e.row.world, e.row.variant
                        );
                        invalid.push(((w, list, k), why));
                    }
                }
            }
        }
    }
    let drawn = gallery::draw_all(&jobs, &mut d.segmenters, root);
    drop(jobs);
    for ((w, list, k), job) in slots {
        let e = worlds[w].entry_mut(list, k);
        match &drawn[job] {
            Ok(f) => e.drawn = Some(f.clone()),
            Err(why) => e.draw_error = Some(why.clone()),
        }
    }
    for ((w, list, k), why) in invalid {
        worlds[w].entry_mut(list, k).draw_error = Some(why);
    }
    Ok(())
}
