//! `nrseg-train`: trains NRSeg BEV segmentation models.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use nrseg::label_stats::{self, LabelStats};
use tch::Tensor;

/// Trains NRSeg BEV segmentation with PGCM-weighted synthetic data.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, global = true, default_value = "cpu")]
    device: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Checks that libtorch loads and the device exists.
    Device,
    /// Measures how often BEV classes overlap in a dataset's labels and reports which groups
    /// of classes are exclusive (candidate HLSE clusters).
    LabelStats(LabelStatsArgs),
}

#[derive(Debug, Args)]
#[command(group = clap::ArgGroup::new("source").required(true))]
struct LabelStatsArgs {
    /// A directory of precomputed label rasters, one `<sample_token>.npy` per sample
    /// (uint8 or bool, shape [6, 200, 200], C order; see docs/losses.md).
    #[arg(long, group = "source")]
    labels: Option<PathBuf>,
    /// A nuScenes dataroot, rasterized with the scorer's BEV labels.
    #[arg(long, group = "source")]
    dataroot: Option<PathBuf>,
    /// The nuScenes version directory under the dataroot.
    #[arg(long, default_value = "v1.0-trainval", requires = "dataroot")]
    version: String,
    /// A pair is exclusive when at most this share of the smaller class's cells also carry
    /// the other class.
    #[arg(long, default_value_t = label_stats::DEFAULT_MAX_OVERLAP)]
    max_overlap: f64,
    /// Also write the report as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Where `label-stats` reads its label grids `[C, H, W]` from.
type LabelSource = Box<dyn Iterator<Item = anyhow::Result<Tensor>>>;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let device = nrseg::device::parse_device(&cli.device)?;
    match cli.command {
        Command::Device => println!("libtorch ready on {device:?}"),
        Command::LabelStats(args) => label_stats_command(&args)?,
    }
    Ok(())
}

fn label_stats_command(args: &LabelStatsArgs) -> anyhow::Result<()> {
    let source = match (&args.labels, &args.dataroot) {
        (Some(dir), _) => npy_source(dir)?,
        (None, Some(dataroot)) => dataroot_source(dataroot, &args.version)?,
        (None, None) => unreachable!("clap requires one source"),
    };
    let classes = nrseg::BEV_CLASSES.iter().map(|&c| c.to_owned()).collect();
    let mut stats = LabelStats::new(classes)?;
    for grid in source {
        stats.add(&grid?)?;
    }
    let report = stats.report(args.max_overlap)?;
    print!("{report}");
    if let Some(path) = &args.json {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The label rasters of `--labels DIR`.
fn npy_source(dir: &Path) -> anyhow::Result<LabelSource> {
    let files = label_stats::npy_label_files(dir)?;
    Ok(Box::new(files.into_iter().map(|path| Ok(label_stats::read_label_npy(&path)?))))
}

/// HOOK (dataset labels): the BEV labels of every sample of a nuScenes dataroot.
///
/// This is where the shared nuScenes index (`nrseg-schemas`) and BEV rasterizer (`pgcm`) plug
/// in: open `<dataroot>/<version>`, and map each sample to its `[6, 200, 200]` label grid as a
/// `Tensor` (`Tensor::from_slice(&cells).view([6, 200, 200])`). Until they land, precompute the
/// rasters and pass `--labels DIR`.
fn dataroot_source(dataroot: &Path, version: &str) -> anyhow::Result<LabelSource> {
    anyhow::bail!(
        "label-stats --dataroot {} --version {version}: the nuScenes BEV rasterizer is not wired \
         into nrseg-train yet; write one <sample_token>.npy per sample and pass --labels DIR",
        dataroot.display()
    )
}
