//! `pgcm-score`: scores world-model outputs against nuScenes geometry.
//!
//! Exit codes: 0 all frames scored, 1 some frames failed, 2 usage error (bad flags, missing
//! dataroot, unknown world or sample), 3 runtime initialisation failed (ONNX Runtime missing,
//! bad model, unusable device).

mod args;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use args::{DatasetArgs, ReferenceArgs, WorldArgs};

/// Scores world-model images with the Perspective-Geometry Consistency Metric.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, then the project's .venv).
    #[arg(long, global = true, value_name = "FILE")]
    ort_lib: Option<PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write one sample's BEV labels and reference masks (M_o, M_c, M_r) as images.
    Masks {
        #[command(flatten)]
        dataset: DatasetArgs,
        #[command(flatten)]
        reference: ReferenceArgs,
        #[command(flatten)]
        world: WorldArgs,
        /// Sample token.
        #[arg(long)]
        sample: String,
        /// Output directory.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
}

/// Exit code for a usage error (flags, paths, names).
const EXIT_USAGE: u8 = 2;
/// Exit code for a failed runtime initialisation.
const EXIT_RUNTIME: u8 = 3;

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match cli.command {
        Some(Command::Masks { dataset, reference, world, sample, out }) => {
            match masks(&dataset, &reference, &world, &sample, &out) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::from(EXIT_USAGE)
                }
            }
        }
        None => match pgcm::runtime::load(cli.ort_lib.as_deref()) {
            Ok(rt) => {
                tracing::info!(library = %rt.library.display(), source = ?rt.source, "ONNX Runtime ready");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::from(EXIT_RUNTIME)
            }
        },
    }
}

fn masks(
    dataset: &DatasetArgs,
    reference: &ReferenceArgs,
    world: &WorldArgs,
    sample: &str,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let token = sample.parse()?;
    let world = world.world(&dataset.dataroot)?;
    let r = pgcm::reference::Reference::open(&dataset.dataroot, &dataset.version, reference.settings())?;
    let report = pgcm::inspect::write_masks(&r, token, world.as_ref(), out)?;
    for c in &report.cameras {
        println!(
            "{:<16} M_o {:>9}  M_c {:>9}  M_r {:>9}  ({}x{})",
            c.channel, c.mo_pixels, c.mc_pixels, c.mr_pixels, c.width, c.height
        );
    }
    println!("wrote {}", out.display());
    Ok(())
}
