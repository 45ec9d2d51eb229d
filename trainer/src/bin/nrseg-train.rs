//! `nrseg-train`: trains NRSeg BEV segmentation models.

use clap::Parser;

/// Trains NRSeg BEV segmentation with PGCM-weighted synthetic data.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let device = nrseg::device::parse_device(&cli.device)?;
    println!("libtorch ready on {device:?}");
    Ok(())
}
