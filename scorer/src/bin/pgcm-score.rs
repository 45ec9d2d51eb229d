//! `pgcm-score`: scores world-model outputs against nuScenes geometry.
//!
//! Exit codes: 0 all frames scored, 1 some frames failed, 2 usage error, 3 runtime
//! initialisation failed (ONNX Runtime missing, bad model, unusable device).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// Scores world-model images with the Perspective-Geometry Consistency Metric.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, then the project's .venv).
    #[arg(long, global = true, value_name = "FILE")]
    ort_lib: Option<PathBuf>,
}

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
    match pgcm::runtime::load(cli.ort_lib.as_deref()) {
        Ok(rt) => {
            tracing::info!(library = %rt.library.display(), source = ?rt.source, "ONNX Runtime ready");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_RUNTIME)
        }
    }
}
