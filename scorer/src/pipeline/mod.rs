//! The batch scoring pipeline of `pgcm-score`.
//!
//! Frames stream through three stages connected by bounded channels, so memory stays bounded
//! however long the run: worker threads [`stages::prepare`] frames (decode, geometry,
//! preprocessing), one thread runs inference, worker threads [`stages::finish`] them
//! (post-processing, IoU). The calling thread appends each row to the [`journal`] and reports
//! [`progress`]; at the end the manifest is written atomically, rows in selection order, so an
//! interrupted run resumed with `--resume` produces the same file as an uninterrupted one. The
//! whole run holds the output's [`lock`], and a stage thread that panics ends the run with an
//! error that names the stage, keeping the journal for `--resume`. When most of a world's first
//! [`GEOMETRY_CHECK_FRAMES`] rows are `geometry_mismatch` errors ([`crate::bars`]), no further
//! frame is started: the rows finished are written and the run ends with
//! [`PipelineError::GeometryMismatch`].

pub mod jobs;
pub mod journal;
pub mod lock;
pub mod progress;
pub mod resume;
pub mod stages;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use crossbeam_channel::bounded;
use nrseg_schemas::manifest::{self, ManifestError, ManifestRow, STATUS_OK};

use crate::bars::GeometryCheck;
use crate::reference::Reference;
use crate::segment::{SegmentError, Segmenter};
use crate::world::World;
use jobs::FrameJob;
use journal::{Journal, JournalError};
use lock::{LockError, RunLock};
use progress::Progress;
use resume::{ResumeError, ResumePolicy};
use stages::{ScoreSettings, StageTimes, finish, prepare};

/// Errors that stop a run (frame-level problems become error rows instead).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The journal failed.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// The manifest could not be written.
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    /// Inference failed for a whole batch (the model or the device broke).
    #[error(transparent)]
    Segment(#[from] SegmentError),
    /// Another run writes the same output.
    #[error(transparent)]
    Lock(#[from] LockError),
    /// A stage thread panicked (a bug); the rows finished before it are in the journal.
    #[error(
        "the {stage} stage failed unexpectedly ({message}); the rows finished so far are kept in {journal}, rerun with --resume"
    )]
    Panicked {
        /// `preparation`, `inference` or `scoring`.
        stage: &'static str,
        /// The panic message.
        message: String,
        /// The journal holding the finished rows.
        journal: PathBuf,
    },
    /// `--resume` found rows it must not keep.
    #[error(transparent)]
    Resume(#[from] ResumeError),
    /// Most of a world's first frames have padding bars its geometry does not state
    /// (`--geometry-check error`): the run stopped; the rows finished are in the manifest.
    #[error(
        "world {world}: {mismatched} of its first {checked} frames have padding bars that disagree with its geometry, \
         e.g. {example}; stopped after {written} frames (their rows are in {output}); `pgcm-score inspect-world \
         --world-root {root}` describes the files, --geometry-check warn scores them anyway"
    )]
    GeometryMismatch {
        /// The world (and variant) as `name` or `name-variant`.
        world: String,
        /// Its root.
        root: PathBuf,
        /// Frames of it finished when the check was made.
        checked: usize,
        /// Of those, frames whose bars disagree.
        mismatched: usize,
        /// One of their errors.
        example: String,
        /// Rows written.
        written: usize,
        /// The manifest.
        output: PathBuf,
    },
}

/// Frames of a world finished before the early stop decides whether its geometry is wrong.
pub const GEOMETRY_CHECK_FRAMES: usize = 6;

/// Watches each world's first [`GEOMETRY_CHECK_FRAMES`] rows (all of them, for a world with
/// fewer): when most are `geometry_mismatch` errors, the run stops.
struct EarlyStop {
    /// Per world index: frames to see before deciding, frames seen, mismatches, an example.
    worlds: Vec<(usize, usize, usize, Option<String>)>,
}

impl EarlyStop {
    fn new(worlds: &[World], todo: &[FrameJob]) -> Self {
        let worlds = (0..worlds.len())
            .map(|w| (todo.iter().filter(|j| j.world == w).count().min(GEOMETRY_CHECK_FRAMES), 0, 0, None))
            .collect();
        EarlyStop { worlds }
    }

    /// Takes a finished row of world `w`; `Some((checked, mismatched, example))` when it is the
    /// last of that world's first frames and most of them mismatched.
    fn observe(&mut self, w: usize, row: &ManifestRow) -> Option<(usize, usize, String)> {
        let (window, seen, mismatched, example) = self.worlds.get_mut(w)?;
        if *seen >= *window {
            return None;
        }
        *seen += 1;
        if let Some(e) = row.error.as_deref().filter(|e| e.contains(crate::bars::MISMATCH_PREFIX)) {
            *mismatched += 1;
            example.get_or_insert_with(|| e.to_owned());
        }
        if *seen < *window || 2 * *mismatched <= *seen {
            return None;
        }
        Some((*seen, *mismatched, example.clone().unwrap_or_default()))
    }
}

/// The message a panic carried.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".to_owned())
}

/// How a run behaves, beyond what shapes its rows.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOptions {
    /// The manifest to write.
    pub output: PathBuf,
    /// Keep rows already in `output` or its journal and score only the rest.
    pub resume: bool,
    /// Which of those rows `resume` keeps.
    pub resume_policy: ResumePolicy,
    /// Threads for preparation and post-processing.
    pub workers: usize,
    /// No progress bar or progress lines.
    pub quiet: bool,
    /// Key-value metadata for the manifest.
    pub metadata: BTreeMap<String, String>,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    /// The manifest written.
    pub output: PathBuf,
    /// Rows in the manifest.
    pub frames: usize,
    /// Rows scored in this run (the rest came from `--resume`).
    pub scored_now: usize,
    /// Rows with status `error`.
    pub failed: usize,
    /// Error rows of the resumed run scored again.
    pub retried_errors: usize,
    /// Rows of the resumed run outside this run's split, dropped.
    pub dropped_outside_split: usize,
    /// M_s read from JPEG label maps (lossy: label values near edges may be wrong).
    pub jpeg_label_maps: usize,
    /// Frames scored now whose bars disagreed with the world's geometry: error rows
    /// (`--geometry-check error`) or scored with a warning (`warn`).
    pub geometry_mismatches: usize,
    /// `--real-cache`: real images whose trainId map came from the cache (not segmented).
    pub real_images_cached: usize,
    /// `--real-cache`: real images segmented in this run (and added to the cache).
    pub real_images_segmented: usize,
    /// Mean R over rows that have one.
    pub mean_r: Option<f64>,
    /// Median R over rows that have one.
    pub median_r: Option<f64>,
    /// Wall time of this run.
    pub seconds: f64,
    /// Frames scored per second in this run.
    pub frames_per_second: f64,
    /// Seconds per stage, summed over threads.
    pub stage_seconds: BTreeMap<String, f64>,
}

/// A frame's identity in a manifest, its journal and a resume: world, variant and sample
/// (one sample appears once per variant of a `--variant all` run).
type FrameKey = (String, String, String);

fn row_key(r: &ManifestRow) -> FrameKey {
    (r.world.clone(), r.variant.clone(), r.sample_token.clone())
}

fn job_key(worlds: &[World], j: &FrameJob) -> FrameKey {
    let w = &worlds[j.world];
    (w.name.clone(), w.variant.clone(), j.sample.to_string())
}

/// Scores `jobs` (frames of `worlds`) and writes the manifest.
pub fn run(
    reference: &Reference,
    worlds: &[World],
    mut segmenter: Option<Segmenter>,
    settings: &ScoreSettings,
    jobs: &[FrameJob],
    options: &RunOptions,
) -> Result<RunSummary, PipelineError> {
    let start = Instant::now();
    let _lock = RunLock::acquire(&options.output)?;
    let times = StageTimes::default();
    let kept = if options.resume {
        resume::kept_rows(&options.output, &options.metadata, &options.resume_policy)?
    } else {
        resume::Kept::default()
    };
    let done = kept.rows;
    let done_keys: HashSet<FrameKey> = done.iter().map(row_key).collect();
    let todo: Vec<FrameJob> = jobs.iter().copied().filter(|j| !done_keys.contains(&job_key(worlds, j))).collect();
    if options.resume {
        tracing::info!(
            kept = done.len(),
            retried_errors = kept.retried,
            dropped_outside_split = kept.outside_split,
            remaining = todo.len(),
            "resuming"
        );
    }
    let jpeg = settings.segmentation.reads_jpeg();
    if jpeg {
        tracing::warn!(
            "M_s comes from JPEG label maps: compression changes label values near edges; they are read as labels \
             (nearest, never smoothed), so those pixels may count as the wrong class"
        );
    }
    let jpeg_label_maps = AtomicUsize::new(0);
    let geometry_warnings = AtomicUsize::new(0);
    let (real_cached, real_segmented) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let mut journal = Journal::open(&options.output, !options.resume, &options.metadata)?;
    let mut progress = Progress::new(todo.len() as u64, options.quiet);
    let workers = options.workers.max(1);
    let cursor = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let mut early = EarlyStop::new(worlds, &todo);
    let mut stopped: Option<(usize, usize, usize, String)> = None;
    let world_index: HashMap<(String, String), usize> =
        worlds.iter().enumerate().map(|(i, w)| ((w.name.clone(), w.variant.clone()), i)).collect();
    let mut fresh = Vec::with_capacity(todo.len());
    let mut failure: Option<PipelineError> = None;
    let panicked = |stage: &'static str, payload: &(dyn std::any::Any + Send)| PipelineError::Panicked {
        stage,
        message: panic_message(payload),
        journal: journal::journal_path(&options.output),
    };

    std::thread::scope(|s| {
        let (prep_tx, prep_rx) = bounded(2 * workers);
        let (post_tx, post_rx) = bounded(2 * workers);
        let (row_tx, row_rx) = bounded(4 * workers);
        let mut stages = Vec::with_capacity(2 * workers);
        for _ in 0..workers {
            let prep_tx = prep_tx.clone();
            let (cursor, todo, times, geometry_warnings, stop) = (&cursor, &todo, &times, &geometry_warnings, &stop);
            stages.push((
                "preparation",
                s.spawn(move || {
                    loop {
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let i = cursor.fetch_add(1, Ordering::Relaxed);
                        let Some(&job) = todo.get(i) else { break };
                        let prepared = prepare(reference, &worlds[job.world], settings, job.sample, times);
                        if let Some(w) = prepared.geometry_warning() {
                            tracing::warn!(sample = %job.sample, "{w} (scored anyway: --geometry-check warn)");
                            geometry_warnings.fetch_add(1, Ordering::Relaxed);
                        }
                        if prep_tx.send(prepared).is_err() {
                            break;
                        }
                    }
                }),
            ));
        }
        drop(prep_tx);
        let (segmenter, times_ref, jpeg_label_maps) = (&mut segmenter, &times, &jpeg_label_maps);
        let (real_cached, real_segmented) = (&real_cached, &real_segmented);
        let infer = s.spawn(move || -> Result<(), SegmentError> {
            for p in prep_rx {
                if jpeg {
                    jpeg_label_maps.fetch_add(p.label_maps_read(), Ordering::Relaxed);
                }
                let (cached, now) = p.real_images();
                real_cached.fetch_add(cached, Ordering::Relaxed);
                real_segmented.fetch_add(now, Ordering::Relaxed);
                let inputs = p.tensors();
                let logits = match (segmenter.as_mut(), inputs.is_empty()) {
                    (Some(seg), false) => StageTimes::time(&times_ref.inference, || seg.infer(&inputs))?,
                    _ => Vec::new(),
                };
                if post_tx.send((p, logits)).is_err() {
                    break;
                }
            }
            Ok(())
        });
        for _ in 0..workers {
            let (post_rx, row_tx, times) = (post_rx.clone(), row_tx.clone(), &times);
            stages.push((
                "scoring",
                s.spawn(move || {
                    for (p, logits) in post_rx {
                        if row_tx.send(finish(p, logits, settings, times)).is_err() {
                            break;
                        }
                    }
                }),
            ));
        }
        drop((post_rx, row_tx));
        for row in row_rx {
            let failed = row.status != STATUS_OK;
            if let Err(e) = StageTimes::time(&times.write, || journal.append(&row)) {
                failure = Some(e.into());
                break;
            }
            let w = world_index.get(&(row.world.clone(), row.variant.clone())).copied().unwrap_or(usize::MAX);
            if settings.geometry_check == GeometryCheck::Error
                && stopped.is_none()
                && let Some((checked, mismatched, example)) = early.observe(w, &row)
            {
                // No new frames; those in flight finish and are kept.
                stop.store(true, Ordering::Relaxed);
                stopped = Some((w, checked, mismatched, example));
            }
            fresh.push(row);
            progress.tick(failed);
        }
        // Joined here, a panicked thread is an error of this run instead of a second panic.
        match infer.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                failure.get_or_insert(e.into());
            }
            Err(payload) => {
                failure.get_or_insert(panicked("inference", payload.as_ref()));
            }
        }
        for (stage, handle) in stages {
            if let Err(payload) = handle.join() {
                failure.get_or_insert(panicked(stage, payload.as_ref()));
            }
        }
    });
    progress.finish();
    if let Some(e) = failure {
        return Err(e);
    }

    let scored_now = fresh.len();
    let geometry_errors = fresh
        .iter()
        .filter(|r| r.error.as_deref().is_some_and(|e| e.starts_with(crate::bars::MISMATCH_PREFIX)))
        .count();
    let rows = StageTimes::time(&times.write, || -> Result<Vec<ManifestRow>, PipelineError> {
        let rows = in_job_order(done, fresh, worlds, jobs);
        manifest::write(&options.output, &rows, &options.metadata)?;
        journal.finish(&options.output)?;
        Ok(rows)
    })?;
    if let Some((w, checked, mismatched, example)) = stopped {
        let world = &worlds[w];
        return Err(PipelineError::GeometryMismatch {
            world: if world.variant.is_empty() {
                world.name.clone()
            } else {
                format!("{}-{}", world.name, world.variant)
            },
            root: world.root.clone(),
            checked,
            mismatched,
            example,
            written: rows.len(),
            output: options.output.clone(),
        });
    }
    let seconds = start.elapsed().as_secs_f64();
    let mut summary = summarize(&options.output, &rows, scored_now, seconds, &times);
    (summary.retried_errors, summary.dropped_outside_split) = (kept.retried, kept.outside_split);
    summary.jpeg_label_maps = jpeg_label_maps.into_inner();
    summary.geometry_mismatches = geometry_warnings.into_inner() + geometry_errors;
    (summary.real_images_cached, summary.real_images_segmented) =
        (real_cached.into_inner(), real_segmented.into_inner());
    if let Some(cache) = &settings.real {
        let (cached, now) = (summary.real_images_cached, summary.real_images_segmented);
        if now == 0 && cached > 0 {
            tracing::info!(
                "real images: all {cached} read from the cache {}, segmentation of real images skipped",
                cache.dir.display()
            );
        } else {
            tracing::info!(
                "real images: {now} segmented and cached, {cached} read from the cache {}",
                cache.dir.display()
            );
        }
    }
    Ok(summary)
}

/// All rows sorted by their frame's position in `jobs`; rows of frames outside `jobs` (kept
/// from an earlier, larger run) come last in their previous order.
fn in_job_order(
    done: Vec<ManifestRow>,
    fresh: Vec<ManifestRow>,
    worlds: &[World],
    jobs: &[FrameJob],
) -> Vec<ManifestRow> {
    let position: HashMap<FrameKey, usize> = jobs.iter().enumerate().map(|(i, j)| (job_key(worlds, j), i)).collect();
    let mut rows: Vec<(usize, usize, ManifestRow)> = done
        .into_iter()
        .chain(fresh)
        .enumerate()
        .map(|(n, r)| (position.get(&row_key(&r)).copied().unwrap_or(usize::MAX), n, r))
        .collect();
    rows.sort_by_key(|(p, n, _)| (*p, *n));
    rows.into_iter().map(|(_, _, r)| r).collect()
}

fn summarize(output: &Path, rows: &[ManifestRow], scored_now: usize, seconds: f64, times: &StageTimes) -> RunSummary {
    let mut rs: Vec<f64> = rows.iter().filter_map(|r| r.r).collect();
    rs.sort_by(f64::total_cmp);
    let median_r = match rs.len() {
        0 => None,
        n if n % 2 == 1 => Some(rs[n / 2]),
        n => Some(0.5 * (rs[n / 2 - 1] + rs[n / 2])),
    };
    RunSummary {
        output: output.to_path_buf(),
        frames: rows.len(),
        scored_now,
        failed: rows.iter().filter(|r| r.status != STATUS_OK).count(),
        retried_errors: 0,
        dropped_outside_split: 0,
        jpeg_label_maps: 0,
        geometry_mismatches: 0,
        real_images_cached: 0,
        real_images_segmented: 0,
        mean_r: (!rs.is_empty()).then(|| rs.iter().sum::<f64>() / rs.len() as f64),
        median_r,
        seconds,
        frames_per_second: scored_now as f64 / seconds.max(1e-9),
        stage_seconds: times.seconds().into_iter().map(|(k, v)| (k.to_owned(), v)).collect(),
    }
}
