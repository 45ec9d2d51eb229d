//! `pgcm-score inspect-world --world-root DIR`: the file layout, image sizes and padding bars of
//! a world model's output, and the preset or `--layout` / `--geometry` that scores it
//! (`pgcm::world_inspect`). Exit 0 with the report, 2 when the directory holds no camera images.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;

use crate::Failure;

/// Flags of `inspect-world`.
#[derive(Debug, Args)]
pub struct InspectWorldArgs {
    /// The world model's output directory (what `--world-root` takes).
    #[arg(long, value_name = "DIR")]
    pub world_root: PathBuf,
    /// Images decoded per camera for their size and bars.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub images: usize,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs `inspect-world`.
pub fn run(args: &InspectWorldArgs) -> Result<ExitCode, Failure> {
    let report = pgcm::world_inspect::inspect(&args.world_root, args.images).map_err(|e| Failure::Usage(e.into()))?;
    if args.json {
        crate::print_stdout(&format!("{}\n", serde_json::to_string_pretty(&report).expect("serializable")));
    } else {
        crate::print_stdout(&report.render());
    }
    Ok(ExitCode::SUCCESS)
}
