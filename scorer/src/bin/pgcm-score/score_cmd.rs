//! The default command: score a world model's output into a Parquet manifest.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use clap::Args;
use nrseg_schemas::roots::{PATHS_KEY, RecordedDir, RecordedPaths};
use nrseg_schemas::splits::SplitsFile;
use pgcm::bars::GeometryCheck;
use pgcm::drift::{BoxMotion, DriftSettings};
use pgcm::objects::{DEFAULT_MIN_OBJECT_AREA, DEFAULT_MIN_VISIBILITY};
use pgcm::pipeline::jobs::{self, Shard};
use pgcm::pipeline::journal::JournalError;
use pgcm::pipeline::lock::LockError;
use pgcm::pipeline::resume::{ResumeError, ResumePolicy};
use pgcm::pipeline::stages::{DEFAULT_SCORE_SIZE, ObjectSettings, ReferenceMode, ScoreSettings, SegmentationSource};
use pgcm::pipeline::{PipelineError, RunOptions, RunSummary};
use pgcm::real_cache::{CacheKey, DatasetIdentity, RealCache};
use pgcm::reference::Reference;
use pgcm::score::{DEFAULT_MIN_MASK_AREA, EmptyRule, check_area_fraction};
use pgcm::segment::{Device, SegmentationRecord, Segmenter};
use pgcm::world::World;
use sha2::Digest;

use crate::args::{DatasetArgs, ReferenceArgs, SegmentationArgs, WorldArgs};
use crate::{Failure, parse_size};

/// Scene names of a split missing from the table version that are named in the warning.
const MISSING_SCENES_SHOWN: usize = 5;

/// Flags of the scoring command.
#[derive(Debug, Args)]
pub struct ScoreArgs {
    #[command(flatten)]
    pub dataset: DatasetArgs,
    #[command(flatten)]
    pub reference: ReferenceArgs,
    #[command(flatten)]
    pub world: WorldArgs,
    /// Output manifest (a directory when --shard is given: one file per shard inside).
    #[arg(long, value_name = "PATH")]
    pub out: PathBuf,
    /// Mask2Former ONNX model producing M_s (ignored when it comes from PGCM_MODEL and --masks
    /// is given).
    #[arg(long, value_name = "FILE", env = "PGCM_MODEL")]
    pub model: Option<PathBuf>,
    /// Read M_s from precomputed trainId maps instead: a template ({root}, {camera},
    /// {basename}, {gen}) or `nrseg` for the world's directory in NRSeg's release.
    #[arg(long, value_name = "TEMPLATE")]
    pub masks: Option<String>,
    /// Also write the model's trainId map of every segmented image (the real ones too with
    /// `--reference-mode real`) under DIR: `<world>[-<variant>]/<CAM>/<basename>.png` and
    /// `real/<CAM>/<basename>.png`, at the scoring size (e.g. perspective labels for
    /// `nrseg-train --pv-masks`).
    #[arg(long, value_name = "DIR", conflicts_with = "masks")]
    pub save_trainids: Option<PathBuf>,
    /// Compare against the projected BEV labels (projected) or the real image's segmentation (real).
    #[arg(long, value_enum, default_value_t = ReferenceMode::Projected)]
    pub reference_mode: ReferenceMode,
    /// Resolution M_r and M_s are compared at, WIDTHxHEIGHT.
    #[arg(long, default_value = DEFAULT_SCORE_SIZE, value_parser = parse_size)]
    pub score_size: (u32, u32),
    #[command(flatten)]
    pub segmentation: SegmentationArgs,
    /// Also estimate each frame's drift: the rigid offset of the map and boxes (BEV x, y in
    /// metres, yaw in degrees) that best aligns M_r with M_s, and R there (docs/scoring.md).
    #[arg(long)]
    pub drift: bool,
    /// Drift search range: METRES,DEGREES (each axis from -range to +range).
    #[arg(long, value_name = "M,DEG", default_value = "3,3", requires = "drift", value_parser = parse_pair)]
    pub drift_range: (f64, f64),
    /// Finest drift search steps: METRES,DEGREES.
    #[arg(long, value_name = "M,DEG", default_value = "0.25,0.5", requires = "drift", value_parser = parse_pair)]
    pub drift_step: (f64, f64),
    /// In the drift search, the boxes stay where annotated (only the map moves) or move with it.
    #[arg(long, value_enum, default_value_t = BoxMotion::Stay, requires = "drift")]
    pub drift_boxes: BoxMotion,
    /// Check each image's padding bars against the world's geometry: `error` (a frame whose bars
    /// disagree is an error row `geometry_mismatch`, and a run whose first frames mostly
    /// disagree stops with exit 2), `warn` (score it anyway, with a warning) or `off`.
    #[arg(long, value_enum, default_value_t = GeometryCheck::default())]
    pub geometry_check: GeometryCheck,
    /// Cameras where both masks are empty: skip them (R over the rest) or count IoU = 1.
    #[arg(long, value_enum, default_value_t = EmptyRule::Skip)]
    pub empty_camera: EmptyRule,
    /// A mask (M_r, M_s, and the object and walkway masks) under this fraction of a camera's
    /// scored pixels counts as empty (docs/scoring.md).
    #[arg(long, value_name = "F", default_value_t = DEFAULT_MIN_MASK_AREA)]
    pub min_mask_area: f64,
    /// Boxes whose nuScenes visibility token is under this (1: 0-40 %, 2: 40-60 %, 3: 60-80 %,
    /// 4: 80-100 %) are left out of the object consistency.
    #[arg(long, value_name = "TOKEN", default_value_t = DEFAULT_MIN_VISIBILITY,
          value_parser = clap::value_parser!(u8).range(1..=4))]
    pub min_visibility: u8,
    /// A box region or segmented object region under this fraction of the scored pixels is not
    /// counted in objects_missing / objects_extra.
    #[arg(long, value_name = "F", default_value_t = DEFAULT_MIN_OBJECT_AREA)]
    pub min_object_area: f64,
    /// Also score the reference on the real nuScenes image of every sample with the same model
    /// (r_real, r_rel), keeping the real images' trainId maps in DIR: reused by every world and
    /// by --resume, refused when built with another dataset, model or segmentation.
    #[arg(long, value_name = "DIR", conflicts_with = "masks")]
    pub real_cache: Option<PathBuf>,
    /// Scene list to score: a key of the splits file (val, mini_val, singapore_val, ...) or `all`.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Splits file (default: `<dataroot>/splits.json`, else the published NRSeg lists).
    #[arg(long, value_name = "FILE")]
    pub splits_file: Option<PathBuf>,
    /// Refuse (exit 2) a split naming scenes the table version lacks, instead of warning.
    #[arg(long)]
    pub strict_split: bool,
    /// Score one shard: K/N, `slurm` (array task variables) or k8s/N (JOB_COMPLETION_INDEX).
    #[arg(long, value_name = "SPEC")]
    pub shard: Option<String>,
    /// Score at most this many samples (each in every variant with --variant all; at least 1).
    #[arg(long, value_parser = parse_limit)]
    pub limit: Option<usize>,
    /// Keep frames already in the output (or its journal) and score the rest; error rows are
    /// scored again, rows outside the split dropped, and a run with another model, settings,
    /// world or split is refused (exit 2).
    #[arg(long)]
    pub resume: bool,
    /// With --resume, keep the earlier run's error rows instead of scoring them again.
    #[arg(long, requires = "resume")]
    pub keep_errors: bool,
    /// Inference device: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: Device,
    /// ONNX Runtime intra-op threads (0: its default; at most 256).
    #[arg(long, default_value_t = 0, value_parser = nrseg_schemas::limits::threads)]
    pub threads: usize,
    /// Threads for decoding, geometry and post-processing (default: all cores; 1 to 256).
    #[arg(long, value_parser = nrseg_schemas::limits::workers)]
    pub workers: Option<usize>,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress bar or progress lines.
    #[arg(long)]
    pub quiet: bool,
}

/// `--limit N`, N at least 1 (`--limit 0` would select nothing and blame the split).
fn parse_limit(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("--limit 0 scores nothing; give at least 1 (or leave --limit out)".to_owned()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("`{s}` is not a count")),
    }
}

/// `A,B` as two numbers.
fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("`{s}`: expected METRES,DEGREES, e.g. 3,3"))?;
    let num = |v: &str| v.trim().parse::<f64>().map_err(|_| format!("`{v}` in `{s}` is not a number"));
    Ok((num(a)?, num(b)?))
}

fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().fold(String::with_capacity(64), |mut s, b| {
        use std::fmt::Write;
        let _ = write!(s, "{b:02x}");
        s
    }))
}

fn command_line() -> String {
    std::env::args()
        .map(|a| {
            if a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,".contains(c)) {
                a
            } else {
                format!("'{}'", a.replace('\'', r"'\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Runs the scoring command.
pub fn run(args: &ScoreArgs, ort_lib: Option<&Path>) -> Result<RunSummary, Failure> {
    // Everything a user can get wrong is checked before any work starts.
    let usage = Failure::Usage;
    let model = model_choice(args).map_err(usage)?;
    if model.is_none() && args.masks.is_none() {
        return Err(usage(anyhow::anyhow!(
            "give --model FILE (a Mask2Former ONNX export; or set PGCM_MODEL) or --masks TEMPLATE"
        )));
    }
    if args.reference_mode == ReferenceMode::Real && model.is_none() {
        return Err(usage(anyhow::anyhow!("--reference-mode real segments the real images and needs --model")));
    }
    if args.save_trainids.is_some() && model.is_none() {
        return Err(usage(anyhow::anyhow!("--save-trainids writes the model's trainIds and needs --model")));
    }
    if let Some(dir) = &args.save_trainids {
        // A directory the user named (or a new one), never a file or a link elsewhere.
        nrseg_schemas::output::check_dir(dir).map_err(|e| usage(e.into()))?;
    }
    ScoreSettings::check_score_size(args.score_size).map_err(|e| usage(anyhow::anyhow!(e)))?;
    check_area_fraction("--min-mask-area", args.min_mask_area).map_err(|e| usage(anyhow::anyhow!(e)))?;
    check_area_fraction("--min-object-area", args.min_object_area).map_err(|e| usage(anyhow::anyhow!(e)))?;
    if args.real_cache.is_some() && model.is_none() {
        return Err(usage(anyhow::anyhow!("--real-cache segments the real images and needs --model")));
    }
    if args.real_cache.is_some() && args.reference_mode == ReferenceMode::Real {
        return Err(usage(anyhow::anyhow!(
            "--real-cache scores the projected reference on the real images; with --reference-mode real the \
             reference is the real image already"
        )));
    }
    let drift = args.drift.then_some(DriftSettings {
        range_m: args.drift_range.0,
        range_deg: args.drift_range.1,
        step_m: args.drift_step.0,
        step_deg: args.drift_step.1,
        boxes: args.drift_boxes,
    });
    if let Some(d) = &drift {
        d.check().map_err(|e| usage(anyhow::anyhow!(e)))?;
        if args.reference_mode == ReferenceMode::Real {
            return Err(usage(anyhow::anyhow!(
                "--drift aligns the projected layout with M_s and needs --reference-mode projected"
            )));
        }
    }
    let seg_settings = args.segmentation.resolve().map_err(usage)?;
    // The runtime first: without it nothing else is worth checking.
    let runtime = match (&model, &args.masks) {
        (Some(_), None) => Some(pgcm::runtime::load(ort_lib).map_err(|e| Failure::Runtime(e.into()))?),
        _ => None,
    };
    let worlds = args.world.worlds(&args.dataset.dataroot).map_err(usage)?.ok_or_else(|| {
        usage(anyhow::anyhow!("give --world {} (or a name with --layout)", pgcm::world::preset_names()))
    })?;
    // Variants of one world: one name, one preset or --geometry, one masks directory.
    let world = &worlds[0];
    let shard = args
        .shard
        .as_deref()
        .map(|s| Shard::parse(s, |k| std::env::var(k).ok()))
        .transpose()
        .map_err(|e| usage(anyhow::anyhow!(e)))?;
    let output = match shard {
        Some(sh) => {
            if args.out.exists() && !args.out.is_dir() {
                return Err(usage(anyhow::anyhow!(
                    "--out {} is not a directory; with --shard it names the directory the shard files go to",
                    args.out.display()
                )));
            }
            args.out.join(sh.file_name())
        }
        None => args.out.clone(),
    };
    // Found now, not after the whole run: a directory, a device or a FIFO at the path, or a
    // directory that takes no new file.
    nrseg_schemas::manifest::check_output(&output).map_err(|e| usage(e.into()))?;
    let reference = Reference::open(&args.dataset.dataroot, &args.dataset.version, args.reference.settings())
        .map_err(|e| usage(e.into()))?;
    let scenes = if args.split == "all" {
        None
    } else {
        let splits = SplitsFile::for_dataset(&args.dataset.dataroot, args.splits_file.as_deref())
            .map_err(|e| usage(e.into()))?;
        let list = splits
            .splits
            .get(&args.split)
            .ok_or_else(|| usage(anyhow::anyhow!("no split `{}` in the splits file", args.split)))?;
        check_split_scenes(&reference, args, list).map_err(usage)?;
        Some(list.to_vec())
    };
    let samples = jobs::select(&reference.index, scenes.as_deref(), shard, args.limit);
    let selection = jobs::select(&reference.index, scenes.as_deref(), shard, None);
    if samples.is_empty() {
        return Err(usage(anyhow::anyhow!(
            "split `{}` selects no sample of {} (use --split all?)",
            args.split,
            args.dataset.version
        )));
    }

    let segmentation = match (&model, &args.masks) {
        (_, Some(t)) if t == "nrseg" => SegmentationSource::Masks {
            template: world
                .nrseg_masks()
                .ok_or_else(|| {
                    usage(anyhow::anyhow!(
                        "--masks nrseg: NRSeg's release has masks for perldiff, magicdrive and bevcontrol only, not \
                         `{}`; give a --masks TEMPLATE",
                        world.name
                    ))
                })?
                .to_owned(),
        },
        (_, Some(t)) => SegmentationSource::Masks { template: t.clone() },
        (Some(_), None) => {
            SegmentationSource::Model { preprocess: seg_settings.preprocess, postprocess: seg_settings.postprocess }
        }
        (None, None) => unreachable!("checked above"),
    };
    for w in &worlds {
        if let Some(layout) = w.layout_source() {
            tracing::info!(world = %w.name, variant = %w.variant, root = %w.root.display(), "reading {layout}");
        }
    }
    let mut metadata = BTreeMap::from([
        ("pgcm.schema_version".to_owned(), nrseg_schemas::manifest::SCHEMA_VERSION.to_owned()),
        ("pgcm.tool_version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ("pgcm.command_line".to_owned(), command_line()),
        ("pgcm.world".to_owned(), pgcm::world::worlds_metadata(&worlds)),
        ("pgcm.reference_settings".to_owned(), serde_json::to_string(&reference.settings).expect("serializable")),
        ("pgcm.split".to_owned(), args.split.clone()),
        ("pgcm.geometry".to_owned(), world.geometry.spec()),
    ]);
    // The roots as given (often relative to this working directory) and canonical, so that a
    // reader elsewhere finds these files and not others with the same relative names.
    let mut paths = RecordedPaths::record(
        &args.dataset.dataroot,
        worlds.iter().map(|w| (w.name.as_str(), w.variant.as_str(), w.root.as_path())),
        model.as_deref(),
    );
    paths.labels = reference.settings.labels_dir.as_deref().map(RecordedDir::record);
    metadata.insert(PATHS_KEY.to_owned(), serde_json::to_string(&paths).expect("serializable"));
    // Each distinct layout once (MagicDrive's roots may differ in their `samples/` level).
    let mut layouts: Vec<&str> = Vec::new();
    for layout in worlds.iter().filter_map(World::layout_source) {
        if !layouts.contains(&layout) {
            layouts.push(layout);
        }
    }
    if !layouts.is_empty() {
        metadata.insert("pgcm.world_layout".to_owned(), layouts.join("; "));
    }
    let segmenter = match (&model, &runtime) {
        (Some(model), Some(rt)) => {
            let options = seg_settings.options(args.device, args.threads);
            let seg = Segmenter::open(rt, model, &options).map_err(|e| Failure::Runtime(e.into()))?;
            let sha = sha256_file(model).map_err(|e| Failure::Runtime(anyhow::anyhow!("{}: {e}", model.display())))?;
            metadata.insert("pgcm.model".to_owned(), model.display().to_string());
            metadata.insert("pgcm.model_sha256".to_owned(), sha);
            metadata.insert("pgcm.execution_provider".to_owned(), seg.provider.to_owned());
            metadata.insert("pgcm.ort_library".to_owned(), rt.library.display().to_string());
            tracing::info!(
                model = %model.display(),
                preprocess = %seg_settings.preprocess.describe(),
                postprocess = ?seg_settings.postprocess,
                "segmentation"
            );
            Some(seg)
        }
        _ => None,
    };
    let segmentation_record = match &segmentation {
        SegmentationSource::Model { preprocess, postprocess } => {
            Some(SegmentationRecord::of(*preprocess, *postprocess, args.score_size))
        }
        SegmentationSource::Masks { .. } => None,
    };
    let real = match (&args.real_cache, &segmentation_record, metadata.get("pgcm.model_sha256")) {
        (Some(dir), Some(record), Some(sha)) => {
            let key = CacheKey {
                format: pgcm::real_cache::FORMAT,
                dataset: DatasetIdentity::of(&reference.index),
                model_sha256: sha.clone(),
                segmentation: record.clone(),
            };
            let cache = RealCache::open(dir, key).map_err(|e| usage(e.into()))?;
            let images = samples.iter().flat_map(|&s| {
                let index = &reference.index;
                nrseg_schemas::nuscenes::CAMERAS.iter().filter_map(move |&ch| Some((ch, index.key_frame(s, ch).ok()?)))
            });
            let (total, cached) = images.fold((0usize, 0usize), |(t, c), (ch, sd)| {
                let stem = nrseg_schemas::nuscenes::index::file_stem(&sd.filename);
                (t + 1, c + usize::from(cache.contains(ch, stem)))
            });
            tracing::info!(
                "--real-cache {}: {cached} of the {total} real images of this run cached (not segmented again)",
                dir.display()
            );
            Some(cache)
        }
        _ => None,
    };
    let settings = ScoreSettings {
        score_size: args.score_size,
        road_train_ids: seg_settings.road_ids.clone(),
        empty_rule: args.empty_camera,
        reference: args.reference_mode,
        segmentation,
        save_trainids: args.save_trainids.clone(),
        drift,
        geometry_check: args.geometry_check,
        min_mask_area: args.min_mask_area,
        objects: ObjectSettings { min_visibility: args.min_visibility, min_area: args.min_object_area },
        segmentation_record,
        real,
    };
    metadata.insert("pgcm.score_settings".to_owned(), serde_json::to_string(&settings).expect("serializable"));
    if let Some(sh) = shard {
        metadata.insert("pgcm.shard".to_owned(), format!("{}/{}", sh.index, sh.count));
    }
    let options = RunOptions {
        output,
        resume: args.resume,
        resume_policy: ResumePolicy {
            keep_errors: args.keep_errors,
            split: Some(selection.iter().map(ToString::to_string).collect()),
        },
        workers: args.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from)),
        quiet: args.quiet,
        metadata,
    };
    let jobs = jobs::frames(worlds.len(), &samples);
    let variants: Vec<&str> =
        worlds.iter().map(|w| if w.variant.is_empty() { "(default)" } else { &w.variant }).collect();
    tracing::info!(
        frames = jobs.len(),
        world = %world.name,
        variants = %variants.join(","),
        output = %options.output.display(),
        "scoring"
    );
    pgcm::pipeline::run(&reference, &worlds, segmenter, &settings, &jobs, &options).map_err(|e| match e {
        // Another run on the same output is the user's to sort out (exit 2), like a bad flag.
        // So is a link or a FIFO where the lock or the journal goes.
        PipelineError::Lock(LockError::Held { .. } | LockError::Refused { .. })
        | PipelineError::Journal(JournalError::Refused(_) | JournalError::Interrupted { .. })
        | PipelineError::Resume(ResumeError::Journal(JournalError::Refused(_))) => usage(e.into()),
        // A resume that would mix runs is the user's to fix, like any other flag; so is a world
        // whose files are not what its geometry says.
        PipelineError::Resume(ResumeError::Incompatible { .. }) | PipelineError::GeometryMismatch { .. } => {
            Failure::Usage(e.into())
        }
        _ => Failure::Aborted(e.into()),
    })
}

/// The model to segment with: `--model` (or PGCM_MODEL); a model that only comes from
/// PGCM_MODEL gives way to `--masks`, while `--model` and `--masks` together are refused.
fn model_choice(args: &ScoreArgs) -> anyhow::Result<Option<PathBuf>> {
    match (&args.model, &args.masks) {
        (Some(m), Some(_)) => {
            if std::env::var_os("PGCM_MODEL").is_some_and(|e| Path::new(&e) == m) {
                tracing::info!(model = %m.display(), "--masks given: not using the model of PGCM_MODEL");
                Ok(None)
            } else {
                anyhow::bail!("give either --model or --masks, not both")
            }
        }
        (m, _) => Ok(m.clone()),
    }
}

/// Warns about (or with --strict-split refuses) split scenes that the table version lacks:
/// a split of the full dataset run on a smaller version scores fewer frames than it names.
fn check_split_scenes(reference: &Reference, args: &ScoreArgs, list: &[String]) -> anyhow::Result<()> {
    let known: std::collections::HashSet<&str> = reference.index.scenes().iter().map(|s| s.name.as_str()).collect();
    let missing: Vec<&str> = list.iter().map(String::as_str).filter(|n| !known.contains(n)).collect();
    if missing.is_empty() {
        return Ok(());
    }
    let first = missing.iter().take(MISSING_SCENES_SHOWN).copied().collect::<Vec<_>>().join(", ");
    let what = format!(
        "split `{}` names {} of its {} scenes that {} lacks (first: {first})",
        args.split,
        missing.len(),
        list.len(),
        args.dataset.version
    );
    if args.strict_split {
        anyhow::bail!("{what}; --strict-split refuses it");
    }
    tracing::warn!("{what}; scoring the rest (--strict-split to refuse)");
    Ok(())
}
