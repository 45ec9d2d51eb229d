//! The default command: score a world model's output into a Parquet manifest.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use clap::Args;
use nrseg_schemas::splits::SplitsFile;
use pgcm::pipeline::jobs::{self, Shard};
use pgcm::pipeline::stages::{ReferenceMode, ScoreSettings, SegmentationSource};
use pgcm::pipeline::{RunOptions, RunSummary};
use pgcm::reference::Reference;
use pgcm::score::EmptyRule;
use pgcm::segment::{Device, Segmenter};
use sha2::Digest;

use crate::args::{DatasetArgs, ReferenceArgs, SegmentationArgs, WorldArgs};
use crate::{Failure, parse_size};

/// NRSeg's layout of precomputed Mask2Former trainId maps.
const NRSEG_MASKS: &str = "{root}/new_nuscenes_semanti_mask_mask2former/{camera}/{basename}.png";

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
    /// Mask2Former ONNX model producing M_s.
    #[arg(long, value_name = "FILE", conflicts_with = "masks")]
    pub model: Option<PathBuf>,
    /// Read M_s from precomputed trainId PNGs instead: a template ({root}, {camera},
    /// {basename}, {gen}) or `nrseg` for NRSeg's layout.
    #[arg(long, value_name = "TEMPLATE")]
    pub masks: Option<String>,
    /// Compare against the projected BEV labels (projected) or the real image's segmentation (real).
    #[arg(long, value_enum, default_value_t = ReferenceMode::Projected)]
    pub reference_mode: ReferenceMode,
    /// Resolution M_r and M_s are compared at, WIDTHxHEIGHT.
    #[arg(long, default_value = "384x256", value_parser = parse_size)]
    pub score_size: (u32, u32),
    #[command(flatten)]
    pub segmentation: SegmentationArgs,
    /// Cameras where both masks are empty: skip them (R over the rest) or count IoU = 1.
    #[arg(long, value_enum, default_value_t = EmptyRule::Skip)]
    pub empty_camera: EmptyRule,
    /// Scene list to score: a key of the splits file (val, mini_val, singapore_val, ...) or `all`.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Splits file (default: <dataroot>/splits.json, else the published NRSeg lists).
    #[arg(long, value_name = "FILE")]
    pub splits_file: Option<PathBuf>,
    /// Score one shard: K/N, `slurm` (array task variables) or k8s/N (JOB_COMPLETION_INDEX).
    #[arg(long, value_name = "SPEC")]
    pub shard: Option<String>,
    /// Score at most this many frames.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Keep frames already in the output (or its journal) and score the rest.
    #[arg(long)]
    pub resume: bool,
    /// Inference device: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: Device,
    /// ONNX Runtime intra-op threads (0: its default).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Threads for decoding, geometry and post-processing (default: all cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Print a machine-readable summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// No progress bar or progress lines.
    #[arg(long)]
    pub quiet: bool,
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
    if args.model.is_none() && args.masks.is_none() {
        return Err(usage(anyhow::anyhow!("give --model FILE (a Mask2Former ONNX export) or --masks TEMPLATE")));
    }
    if args.reference_mode == ReferenceMode::Real && args.model.is_none() {
        return Err(usage(anyhow::anyhow!("--reference-mode real segments the real images and needs --model")));
    }
    let seg_settings = args.segmentation.resolve().map_err(usage)?;
    // The runtime first: without it nothing else is worth checking.
    let runtime = match (&args.model, &args.masks) {
        (Some(_), None) => Some(pgcm::runtime::load(ort_lib).map_err(|e| Failure::Runtime(e.into()))?),
        _ => None,
    };
    let world = args.world.world(&args.dataset.dataroot).map_err(usage)?.ok_or_else(|| {
        usage(anyhow::anyhow!("give --world perldiff|magicdrive|bevcontrol (or a name with --layout)"))
    })?;
    let shard = args
        .shard
        .as_deref()
        .map(|s| Shard::parse(s, |k| std::env::var(k).ok()))
        .transpose()
        .map_err(|e| usage(anyhow::anyhow!(e)))?;
    let output = match shard {
        Some(sh) => args.out.join(sh.file_name()),
        None => args.out.clone(),
    };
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
        Some(list.to_vec())
    };
    let jobs = jobs::select(&reference.index, scenes.as_deref(), shard, args.limit);
    if jobs.is_empty() {
        return Err(usage(anyhow::anyhow!(
            "split `{}` selects no sample of {} (use --split all?)",
            args.split,
            args.dataset.version
        )));
    }

    let segmentation = match (&args.model, &args.masks) {
        (_, Some(t)) => {
            SegmentationSource::Masks { template: if t == "nrseg" { NRSEG_MASKS.to_owned() } else { t.clone() } }
        }
        (Some(_), None) => {
            SegmentationSource::Model { preprocess: seg_settings.preprocess, postprocess: seg_settings.postprocess }
        }
        (None, None) => unreachable!("checked above"),
    };
    let mut metadata = BTreeMap::from([
        ("pgcm.schema_version".to_owned(), nrseg_schemas::manifest::SCHEMA_VERSION.to_owned()),
        ("pgcm.tool_version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        ("pgcm.command_line".to_owned(), command_line()),
        ("pgcm.world".to_owned(), serde_json::to_string(&world).expect("serializable")),
        ("pgcm.reference_settings".to_owned(), serde_json::to_string(&reference.settings).expect("serializable")),
        ("pgcm.split".to_owned(), args.split.clone()),
    ]);
    let segmenter = match (&args.model, &runtime) {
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
    let settings = ScoreSettings {
        score_size: args.score_size,
        road_train_ids: seg_settings.road_ids.clone(),
        empty_rule: args.empty_camera,
        reference: args.reference_mode,
        segmentation,
    };
    metadata.insert("pgcm.score_settings".to_owned(), serde_json::to_string(&settings).expect("serializable"));
    if let Some(sh) = shard {
        metadata.insert("pgcm.shard".to_owned(), format!("{}/{}", sh.index, sh.count));
    }
    let options = RunOptions {
        output,
        resume: args.resume,
        workers: args.workers.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from)),
        quiet: args.quiet,
        metadata,
    };
    tracing::info!(frames = jobs.len(), world = %world.name, output = %options.output.display(), "scoring");
    pgcm::pipeline::run(&reference, &world, segmenter, &settings, &jobs, &options)
        .map_err(|e| Failure::Aborted(e.into()))
}
