//! `pgcm-score`: scores world-model outputs against nuScenes geometry.
//!
//! `pgcm-score [FLAGS]` scores (see `pgcm-score --help`); `pgcm-score masks ...` writes one
//! sample's masks as images; `pgcm-score model FILE` describes a segmentation export and
//! checks it against the scorer's contract; `pgcm-score inspect-world --world-root DIR` names
//! the preset or geometry a world model's output fits.
//!
//! Exit codes: 0 every frame scored; 1 the run finished but some frames failed (their rows say
//! why); 2 usage error (bad flags, missing dataroot, unknown world, split or sample, files whose
//! padding bars disagree with the world's geometry in most of the frames checked first, a broken
//! table or duplicate token, an output path that is not a regular file or not writable, a report
//! `--out` that is neither new, empty nor an earlier report, another run holding the output's
//! lock, repeated frames in the manifests combined, a manifest row with a value no scorer writes
//! (without `--allow-invalid`) or an unknown schema version, a recorded world root that is gone
//! (without `--rebase`), a count or size beyond its bound; a `--resume` of a run with another
//! model, settings, world or split; a `--real-cache` built for another dataset, model or
//! segmentation; with `--strict-split`, a split naming scenes the table
//! version lacks); 3 runtime initialisation failed (ONNX Runtime missing, bad
//! model, a model that is not a 19-class Cityscapes export or whose fixed input size is not what
//! the scorer feeds, unusable device); 4 the run was aborted (the output became unwritable during
//! the run, inference failed for a whole batch, a stage failed unexpectedly: the journal is kept
//! for `--resume`). Writing to a closed stdout (`| head`) ends quietly.

mod args;
mod inspect_world_cmd;
mod model_cmd;
mod score_cmd;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use args::{DatasetArgs, ReferenceArgs, SegmentationArgs, WorldArgs};

/// Scores world-model images with the Perspective-Geometry Consistency Metric and writes a
/// Parquet manifest with R per frame and IoU per camera.
#[derive(Debug, Parser)]
#[command(
    name = "pgcm-score",
    version,
    about,
    disable_version_flag = true,
    after_help = "Other commands:\n  pgcm-score masks --help     write one sample's BEV labels and reference masks as images\n\
                  \x20 pgcm-score summary --help   per-world statistics of manifests\n\
                  \x20 pgcm-score report --help    static HTML audit report of manifests (plots, worst-frame gallery)\n\
                  \x20 pgcm-score filter --help    keep the frames with R >= a threshold, for training\n\
                  \x20 pgcm-score model --help     describe a segmentation export and check it against the contract\n\
                  \x20 pgcm-score inspect-world --help   a world directory's layout, sizes, bars and fitting preset\n\n\
                  Exit codes: 0 all scored, 1 some frames failed, 2 usage, 3 runtime init, 4 aborted."
)]
struct ScoreCli {
    /// Print the tool version (`--version` names the nuScenes table version).
    #[arg(short = 'V', long = "tool-version", action = clap::ArgAction::Version)]
    tool_version: (),
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, then the environment pgcm-score is
    /// installed in, then an active or nearby .venv).
    #[arg(long, value_name = "FILE")]
    ort_lib: Option<PathBuf>,
    #[command(flatten)]
    score: score_cmd::ScoreArgs,
}

/// The subcommands.
#[derive(Debug, Parser)]
#[command(name = "pgcm-score", version, disable_version_flag = true)]
struct SubCli {
    /// Print the tool version (`--version` names the nuScenes table version).
    #[arg(short = 'V', long = "tool-version", action = clap::ArgAction::Version)]
    tool_version: (),
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, then the environment pgcm-score is
    /// installed in, then an active or nearby .venv).
    #[arg(long, global = true, value_name = "FILE")]
    ort_lib: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

// Parsed once per process: the size of the largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Command {
    /// Write one sample's BEV labels and reference masks (M_o, M_c, M_r) as images.
    Masks {
        #[command(flatten)]
        dataset: DatasetArgs,
        #[command(flatten)]
        reference: ReferenceArgs,
        #[command(flatten)]
        world: Box<WorldArgs>,
        /// Sample token.
        #[arg(long)]
        sample: String,
        /// Output directory.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Also segment each image with this Mask2Former ONNX model (writes trainIds and M_s).
        #[arg(long, value_name = "FILE")]
        model: Option<PathBuf>,
        /// Write only the six BEV label images (no camera masks).
        #[arg(long, conflicts_with_all = ["model", "world"])]
        bev_only: bool,
        /// Resolution the printed IoU is computed at (the scorer's --score-size), WIDTHxHEIGHT.
        #[arg(long, default_value = pgcm::pipeline::stages::DEFAULT_SCORE_SIZE, value_parser = parse_size)]
        score_size: (u32, u32),
        /// The scorer's --min-mask-area, which the printed IoU is computed under.
        #[arg(long, value_name = "F", default_value_t = pgcm::score::DEFAULT_MIN_MASK_AREA)]
        min_mask_area: f64,
        #[command(flatten)]
        segmentation: SegmentationArgs,
    },
    /// Describe a segmentation export (inputs, outputs, sizes, K, Q, what the scorer feeds it)
    /// and check it against the scorer's contract (exit 3 when scoring would refuse it).
    Model(model_cmd::ModelArgs),
    /// Describe a world model's output directory (file layout, image sizes, padding bars) and
    /// name the preset, or the --layout and --geometry, that scores it.
    InspectWorld(inspect_world_cmd::InspectWorldArgs),
    /// Print per-world statistics of one or more manifests (files or shard directories).
    Summary {
        /// Manifests.
        #[arg(required = true)]
        manifests: Vec<PathBuf>,
        /// R below this counts as low (default: NRSeg's weight threshold, below which a
        /// synthetic frame's loss is scaled by R).
        #[arg(long, default_value_t = pgcm::summary::DEFAULT_THRESHOLD, value_parser = unit_interval)]
        threshold: f64,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// A frame (world, variant, sample) in several rows, or a file given twice: keep the
        /// first instead of refusing.
        #[arg(long)]
        dedupe: bool,
        #[command(flatten)]
        invalid: InvalidArgs,
    },
    /// Write a static HTML report of manifests: statistics side by side, R histograms, per-camera
    /// IoU, R along each scene, and a gallery of the worst frames with mask overlays.
    Report {
        /// Manifests (files or shard directories); rows are grouped by world and variant.
        #[arg(required = true)]
        manifests: Vec<PathBuf>,
        #[command(flatten)]
        dataset: DatasetArgs,
        /// Report folder: new, empty, or an earlier report (only the files it wrote are
        /// replaced; any other folder is refused).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Mask2Former ONNX model to redraw M_s with (default: the one each manifest records).
        #[arg(long, value_name = "FILE")]
        model: Option<PathBuf>,
        /// R below this counts as low (default: NRSeg's weight threshold, below which a
        /// synthetic frame's loss is scaled by R).
        #[arg(long, default_value_t = pgcm::summary::DEFAULT_THRESHOLD, value_parser = unit_interval)]
        threshold: f64,
        /// Gallery: the lowest-R frames shown per world.
        #[arg(long, default_value_t = 12, value_name = "K")]
        worst: usize,
        /// Gallery: randomly sampled other frames shown per world, for comparison.
        #[arg(long, default_value_t = 6, value_name = "N")]
        random: usize,
        /// Seed of the random sample.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A frame (world, variant, sample) in several rows: keep the first instead of refusing.
        #[arg(long)]
        dedupe: bool,
        #[command(flatten)]
        invalid: InvalidArgs,
        /// A world root (or model) recorded under OLD is read under NEW: where a dataset moved
        /// (repeat for several).
        #[arg(long, value_name = "OLD=NEW")]
        rebase: Vec<nrseg_schemas::roots::Rebase>,
    },
    /// Write the manifest a training run should use: rows with status ok and R >= --min-r (failed
    /// rows and rows without R are dropped; with --max-drift, rows drifted further too), the
    /// filter recorded as `pgcm.filter`.
    Filter {
        /// Manifests (files or shard directories).
        #[arg(required = true)]
        manifests: Vec<PathBuf>,
        /// Keep rows with R at least this.
        #[arg(long, value_name = "R")]
        min_r: f64,
        /// Drop every row of this scene (repeat, or separate names by commas): e.g. the
        /// evaluation scenes `nrseg-train`'s leakage guard names.
        #[arg(long = "exclude-scene", value_name = "NAME", value_delimiter = ',')]
        exclude_scenes: Vec<String>,
        /// Keep rows whose estimated drift (`pgcm-score --drift`) shows a translation of at most
        /// M metres on its determined axes (each axis' |estimate| - sigma); rows without an
        /// estimate are dropped.
        #[arg(long, value_name = "M")]
        max_drift: Option<f64>,
        /// Keep rows whose determined drift rotation (|yaw| - sigma) is at most DEG degrees; rows
        /// without an estimate are dropped.
        #[arg(long, value_name = "DEG")]
        max_drift_yaw: Option<f64>,
        /// Keep rows whose r_rel (R over the real frame's R, `pgcm-score --real-cache`) is at
        /// least this; rows without one are dropped.
        #[arg(long, value_name = "R")]
        min_r_rel: Option<f64>,
        /// Output manifest.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// A frame (world, variant, sample) in several rows, or a file given twice: keep the
        /// first instead of refusing.
        #[arg(long)]
        dedupe: bool,
        #[command(flatten)]
        invalid: InvalidArgs,
    },
}

/// `--allow-invalid`, shared by the commands that read manifests.
#[derive(Debug, clap::Args)]
struct InvalidArgs {
    /// Drop rows holding values no scorer writes (an R outside [0, 1], NaN, a null world, an
    /// unknown status) and say how many, instead of refusing the manifest (exit 2).
    #[arg(long)]
    allow_invalid: bool,
}

impl InvalidArgs {
    /// The read options with `dedupe`.
    fn options(&self, dedupe: bool) -> nrseg_schemas::manifest::ReadOptions {
        use nrseg_schemas::manifest::InvalidRows;
        nrseg_schemas::manifest::ReadOptions {
            duplicates: duplicates(dedupe),
            invalid: if self.allow_invalid { InvalidRows::Drop } else { InvalidRows::Refuse },
        }
    }
}

const SUBCOMMANDS: [&str; 6] = ["masks", "summary", "report", "filter", "model", "inspect-world"];

/// Why a command failed, which fixes the exit code.
#[derive(Debug)]
pub enum Failure {
    /// Exit 2.
    Usage(anyhow::Error),
    /// Exit 3.
    Runtime(anyhow::Error),
    /// Exit 4.
    Aborted(anyhow::Error),
}

impl Failure {
    fn report(self) -> ExitCode {
        let (code, e) = match self {
            Failure::Usage(e) => (2, e),
            Failure::Runtime(e) => (3, e),
            Failure::Aborted(e) => (4, e),
        };
        eprintln!("error: {}", nrseg_schemas::error_text::chain(e.as_ref()));
        ExitCode::from(code)
    }
}

/// Writes `text` to stdout; a reader that went away (`| head`) is no error.
fn print_stdout(text: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_all(text.as_bytes()).and_then(|()| out.flush())
        && e.kind() != std::io::ErrorKind::BrokenPipe
    {
        eprintln!("error: cannot write to stdout: {e}");
    }
}

/// `--dedupe` as the manifest reader takes it.
fn duplicates(dedupe: bool) -> nrseg_schemas::manifest::Duplicates {
    if dedupe { nrseg_schemas::manifest::Duplicates::KeepFirst } else { nrseg_schemas::manifest::Duplicates::Refuse }
}

/// A manifest-reading failure of a combining command (exit 2); a repeated frame or file gets
/// the `--dedupe` hint.
fn combine_failure(e: &nrseg_schemas::manifest::ManifestError) -> Failure {
    use nrseg_schemas::manifest::ManifestError;
    let repeated = matches!(e, ManifestError::Duplicate { .. } | ManifestError::SameFile { .. });
    let hint = if repeated { "; --dedupe keeps the first row of each frame" } else { "" };
    Failure::Usage(anyhow::anyhow!("{e}{hint}"))
}

/// The manifests given, for a message: their paths, joined by `, `.
fn manifests_named(paths: &[PathBuf]) -> String {
    paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
}

/// Parses a share threshold: a finite number in [0, 1] (R and IoUs live there).
fn unit_interval(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("`{s}` is not a number in [0, 1]")),
    }
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once('x').ok_or_else(|| format!("`{s}` is not WIDTHxHEIGHT"))?;
    match (w.parse::<u32>(), h.parse::<u32>()) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(format!("`{s}` is not WIDTHxHEIGHT")),
    }
}

fn init_tracing() {
    use std::io::IsTerminal;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only where a person reads them, not in redirected logs.
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

fn main() -> ExitCode {
    let is_sub = std::env::args().nth(1).is_some_and(|a| SUBCOMMANDS.contains(&a.as_str()));
    if is_sub {
        let cli = SubCli::parse();
        init_tracing();
        match cli.command {
            Command::Masks {
                dataset,
                reference,
                world,
                sample,
                out,
                model,
                bev_only,
                score_size,
                min_mask_area,
                segmentation,
            } => {
                let args = MasksArgs {
                    dataset: &dataset,
                    reference: &reference,
                    world: &world,
                    model: model.as_deref(),
                    bev_only,
                    score_size,
                    min_mask_area,
                    segmentation: &segmentation,
                };
                match masks(&args, cli.ort_lib.as_deref(), &sample, &out) {
                    Ok(()) => ExitCode::SUCCESS,
                    Err(e) => e.report(),
                }
            }
            Command::Model(args) => match model_cmd::run(&args, cli.ort_lib.as_deref()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => e.report(),
            },
            Command::InspectWorld(args) => inspect_world_cmd::run(&args).unwrap_or_else(Failure::report),
            Command::Summary { manifests, threshold, json, dedupe, invalid } => {
                match nrseg_schemas::manifest::read_many(&manifests, &invalid.options(dedupe)) {
                    Ok(m) => {
                        if m.rows.is_empty() {
                            // An empty table and `[]` say nothing of why: a filter that kept
                            // nothing, or a run that wrote no row.
                            eprintln!("warning: {} hold(s) no rows: nothing to summarise", manifests_named(&manifests));
                        }
                        let stats = pgcm::summary::world_stats(&m.rows, threshold);
                        if json {
                            print_stdout(&format!("{}\n", serde_json::to_string_pretty(&stats).expect("serializable")));
                        } else {
                            print_stdout(&pgcm::summary::render_table(&stats, threshold));
                        }
                        ExitCode::SUCCESS
                    }
                    Err(e) => combine_failure(&e).report(),
                }
            }
            Command::Report {
                manifests,
                dataset,
                out,
                model,
                threshold,
                worst,
                random,
                seed,
                dedupe,
                invalid,
                rebase,
            } => {
                let opts = pgcm::report::ReportOptions {
                    manifests,
                    dataroot: dataset.dataroot,
                    version: dataset.version,
                    out,
                    model,
                    ort_lib: cli.ort_lib,
                    threshold,
                    worst,
                    random,
                    seed,
                    dedupe,
                    allow_invalid: invalid.allow_invalid,
                    rebase,
                };
                match report(&opts) {
                    Ok(()) => ExitCode::SUCCESS,
                    Err(e) => e.report(),
                }
            }
            Command::Filter {
                manifests,
                min_r,
                exclude_scenes,
                max_drift,
                max_drift_yaw,
                min_r_rel,
                out,
                dedupe,
                invalid,
            } => {
                let criteria = pgcm::filter::Criteria {
                    min_r,
                    max_drift_m: max_drift,
                    max_drift_yaw_deg: max_drift_yaw,
                    min_r_rel,
                    exclude_scenes,
                };
                match pgcm::filter::filter_with(&manifests, &criteria, &out, &invalid.options(dedupe)) {
                    Ok(r) => {
                        let bounds: Vec<String> =
                            [max_drift.map(|m| format!("{m} m")), max_drift_yaw.map(|d| format!("{d} deg"))]
                                .into_iter()
                                .flatten()
                                .collect();
                        let drift = if bounds.is_empty() {
                            String::new()
                        } else {
                            format!(", {} drifted over {} or not estimated", r.dropped_drift, bounds.join(" / "))
                        };
                        let rel = min_r_rel.map_or_else(String::new, |m| {
                            format!(", {} with r_rel under {m} or none", r.dropped_r_rel)
                        });
                        eprintln!(
                            "kept {} of {} rows with R >= {min_r} ({} below, {} failed, {} without R, {} of excluded \
                         scenes{rel}{drift}); wrote {}",
                            r.kept,
                            r.kept + r.dropped,
                            r.dropped_below,
                            r.dropped_failed,
                            r.dropped_without_r,
                            r.dropped_excluded,
                            out.display()
                        );
                        ExitCode::SUCCESS
                    }
                    // Reading is the user's business (exit 2); failing to write the output aborts (4).
                    Err(e) => match &e {
                        pgcm::filter::FilterError::Manifest(
                            nrseg_schemas::manifest::ManifestError::Io { path, .. }
                            | nrseg_schemas::manifest::ManifestError::Format { path, .. },
                        ) if *path == out => Failure::Aborted(e.into()).report(),
                        pgcm::filter::FilterError::Manifest(m) => combine_failure(m).report(),
                        _ => Failure::Usage(e.into()).report(),
                    },
                }
            }
        }
    } else {
        let cli = ScoreCli::parse();
        init_tracing();
        match score_cmd::run(&cli.score, cli.ort_lib.as_deref()) {
            Ok(summary) => {
                if cli.score.json {
                    print_stdout(&format!("{}\n", serde_json::to_string_pretty(&summary).expect("serializable")));
                } else {
                    print_summary(&summary);
                }
                if summary.failed > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS }
            }
            Err(e) => e.report(),
        }
    }
}

fn print_summary(s: &pgcm::pipeline::RunSummary) {
    let fmt = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.4}"));
    eprintln!(
        "{} frames ({} scored now, {} failed) in {:.1} s ({:.2} frames/s); R mean {} median {}; wrote {}",
        s.frames,
        s.scored_now,
        s.failed,
        s.seconds,
        s.frames_per_second,
        fmt(s.mean_r),
        fmt(s.median_r),
        s.output.display()
    );
    if s.retried_errors + s.dropped_outside_split > 0 {
        eprintln!(
            "resumed: {} error rows scored again, {} rows outside the split dropped",
            s.retried_errors, s.dropped_outside_split
        );
    }
    if s.geometry_mismatches > 0 {
        eprintln!(
            "{} frames' padding bars disagree with the world's geometry (geometry_mismatch; `pgcm-score \
             inspect-world` shows what the files hold)",
            s.geometry_mismatches
        );
    }
    if s.jpeg_label_maps > 0 {
        eprintln!("{} M_s read from JPEG label maps (lossy: label values near edges may be wrong)", s.jpeg_label_maps);
    }
}

/// The flags of `masks`.
struct MasksArgs<'a> {
    dataset: &'a DatasetArgs,
    reference: &'a ReferenceArgs,
    world: &'a WorldArgs,
    model: Option<&'a std::path::Path>,
    bev_only: bool,
    score_size: (u32, u32),
    min_mask_area: f64,
    segmentation: &'a SegmentationArgs,
}

fn masks(
    args: &MasksArgs<'_>,
    ort_lib: Option<&std::path::Path>,
    sample: &str,
    out: &std::path::Path,
) -> Result<(), Failure> {
    let token = sample.parse().map_err(|e: nrseg_schemas::token::TokenParseError| Failure::Usage(e.into()))?;
    pgcm::pipeline::stages::ScoreSettings::check_score_size(args.score_size)
        .map_err(|e| Failure::Usage(anyhow::anyhow!(e)))?;
    nrseg_schemas::output::check_dir(out).map_err(|e| Failure::Usage(e.into()))?;
    if args.bev_only {
        let r =
            pgcm::reference::Reference::open(&args.dataset.dataroot, &args.dataset.version, args.reference.settings())
                .map_err(|e| Failure::Usage(e.into()))?;
        let frame = r.frame(token).map_err(|e| Failure::Usage(e.into()))?;
        pgcm::inspect::write_bev_labels(&r, &frame, out).map_err(|e| Failure::Usage(e.into()))?;
        println!("wrote {}", out.display());
        return Ok(());
    }
    let seg_settings = args.segmentation.resolve().map_err(Failure::Usage)?;
    let mut segmenter = match args.model {
        Some(m) => {
            let rt = pgcm::runtime::load(ort_lib).map_err(|e| Failure::Runtime(e.into()))?;
            let options = seg_settings.options(pgcm::segment::Device::Cpu, 0);
            Some(pgcm::segment::Segmenter::open(&rt, m, &options).map_err(|e| Failure::Runtime(e.into()))?)
        }
        None => None,
    };
    let world = args.world.world(&args.dataset.dataroot).map_err(Failure::Usage)?;
    let r = pgcm::reference::Reference::open(&args.dataset.dataroot, &args.dataset.version, args.reference.settings())
        .map_err(|e| Failure::Usage(e.into()))?;
    let seg = segmenter.as_mut().map(|s| pgcm::inspect::Segmentation {
        segmenter: s,
        preprocess: seg_settings.preprocess,
        postprocess: seg_settings.postprocess,
        road_ids: &seg_settings.road_ids,
        score_size: args.score_size,
        min_mask_area: args.min_mask_area,
    });
    let report =
        pgcm::inspect::write_masks(&r, token, world.as_ref(), seg, out).map_err(|e| Failure::Usage(e.into()))?;
    let mut text = String::new();
    for c in &report.cameras {
        use std::fmt::Write;
        // The manifest's figure; masks.json also has the IoU at the image's size.
        let (sw, sh) = args.score_size;
        let iou = c.score_iou.map_or_else(String::new, |v| format!("  IoU {v:.3} at {sw}x{sh}"));
        let _ = writeln!(
            text,
            "{:<16} M_o {:>9}  M_c {:>9}  M_r {:>9}  ({}x{}){iou}",
            c.channel, c.mo_pixels, c.mc_pixels, c.mr_pixels, c.width, c.height
        );
    }
    print_stdout(&format!("{text}wrote {}\n", out.display()));
    Ok(())
}

fn report(opts: &pgcm::report::ReportOptions) -> Result<(), Failure> {
    use pgcm::report::ReportError;
    let s = pgcm::report::generate(opts).map_err(|e| match e {
        ReportError::Runtime(_) | ReportError::Segmenter(_) => Failure::Runtime(e.into()),
        ReportError::Write { .. } => Failure::Aborted(e.into()),
        ReportError::Manifest(m) => combine_failure(&m),
        _ => Failure::Usage(e.into()),
    })?;
    eprintln!(
        "{} frames of {} world(s) in {:.1} s; gallery: {} frames drawn, {} not; open {}",
        s.frames,
        s.worlds,
        s.seconds,
        s.drawn,
        s.not_drawn,
        s.index.display()
    );
    Ok(())
}
