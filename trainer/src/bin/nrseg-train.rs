//! `nrseg-train`: trains and evaluates NRSeg BEV segmentation models (docs/training.md).
//!
//! Exit codes: 0 success, 1 runtime failure, 2 usage or a refused run (bad flags or devices,
//! unknown split, the leakage guard, a manifest row with a value no scorer writes or a recorded
//! world root that is gone, a `--pretrained` file that is no regular file, too large, or
//! provides too few trunk tensors, an `--out` holding another run, a checkpoint naming files
//! outside its run directory, an output path that is no regular file, an incomplete launch
//! environment, a backend that cannot run, a resumed global batch the world size does not
//! split). `launch` exits with the code of the first rank that failed (128 + the signal when a
//! signal ended it, or ended the launcher).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use nrseg::data::DataError;
use nrseg::data::augment::AugmentSettings;
use nrseg::data::perspective::PvLabelSource;
use nrseg::data::sample::CameraPose;
use nrseg::data::splits::{Fraction, Protocol, Task};
use nrseg::data::views::{EvalView, TeacherView};
use nrseg::eval::{EvalOptions, Weights};
use nrseg::label_stats::{self, LabelStats};
use nrseg::loss::{DiceReduction, EdlReduction};
use nrseg::model::temporal::{StreamAlign, TemporalLoss};
use nrseg::model::{EncoderPreset, GruInit, ModelConfig, PvDecoder};
use nrseg::objective::PvDice;
use nrseg::schedule::{ConsistencySchedule, EmaSchedule};
use nrseg::train::{DiceMode, Recipe, RunOptions, TrainError, TrainSettings};
use pgcm::bev::{BevClass, DrivableSource, LabelSettings, RasterRule};
use pgcm::reference::{Reference, ReferenceSettings};
use tch::Tensor;

/// Trains NRSeg BEV segmentation with PGCM-weighted synthetic data.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, global = true, default_value = "cpu")]
    device: String,
    /// libtorch's CPU threads (0: libtorch's default, one per core). On a machine shared with
    /// other work give it its share: idle OpenMP threads spin, and an oversubscribed CPU ran the
    /// tiny model's iterations 2.6 times slower (docs/training.md).
    #[arg(long, global = true, env = "NRSEG_THREADS", default_value_t = 0, value_name = "N",
        value_parser = nrseg_schemas::limits::threads)]
    threads: usize,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Trains LSS with BiDPP heads (supervised, UDA or SSL).
    Train(Box<TrainArgs>),
    /// Evaluates a checkpoint: per-class IoU and mIoU on a split, as JSON.
    Eval(EvalArgs),
    /// Checks that libtorch loads and the device exists.
    Device,
    /// Measures how often BEV classes overlap in a dataset's labels and reports which groups
    /// of classes are exclusive (candidate HLSE clusters).
    LabelStats(LabelStatsArgs),
    /// Starts N ranks of a command on this machine with torchrun's variables
    /// (`launch --nproc 2 -- train ...`).
    Launch(LaunchArgs),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TaskKind {
    Supervised,
    Uda,
    Ssl,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum AugmentKind {
    /// The NRSeg release's resize, crop, rotation, flip and colour jitter.
    Released,
    /// No colour jitter, geometry as `released`.
    NoColor,
    /// The evaluation view for training too.
    None,
}

/// `--released-threshold`: a number in [0, 1] or `default` (0.85), `night` (0.9), `rain` (1).
fn parse_threshold(s: &str) -> Result<f64, String> {
    nrseg::loss::released_threshold_named(s)
        .or_else(|| s.parse::<f64>().ok().filter(|t| (0.0..=1.0).contains(t)))
        .ok_or_else(|| format!("`{s}` is not a number in [0, 1], `default`, `night` or `rain`"))
}

/// `--prefetch`: 1 to 64 batches per worker.
fn parse_prefetch(s: &str) -> Result<usize, String> {
    let n: usize = s.parse().map_err(|_| format!("`{s}` is not a count"))?;
    nrseg_schemas::limits::bounded("--prefetch", n, 1, 64)
}

/// `--dist-timeout`: whole seconds, 1 to a week.
fn parse_timeout(s: &str) -> Result<std::time::Duration, String> {
    let n: usize = s.parse().map_err(|_| format!("`{s}` is not a number of seconds"))?;
    nrseg_schemas::limits::bounded("--dist-timeout", n, 1, nrseg::parallel::MAX_TIMEOUT_SECONDS as usize)
        .map(|n| std::time::Duration::from_secs(n as u64))
}

/// `--drop-connect`: a probability in [0, 1).
fn parse_drop_connect(s: &str) -> Result<f64, String> {
    s.parse::<f64>()
        .ok()
        .filter(|p| (0.0..1.0).contains(p))
        .ok_or_else(|| format!("`{s}` is not a probability in [0, 1)"))
}

/// How a rank of a data-parallel run joins the others (train and eval, under torchrun, srun
/// or `nrseg-train launch`; a process started alone ignores them).
#[derive(Debug, Args)]
struct DistArgs {
    /// The collective backend between ranks (default: nccl for --device cuda, gloo for cpu).
    #[arg(long, value_name = "BACKEND")]
    dist_backend: Option<nrseg_dist::Backend>,
    /// Seconds a rank waits for the others at the rendezvous and in every collective before it
    /// fails naming them (default: torch.distributed's 1800).
    #[arg(long, value_name = "SECONDS", value_parser = parse_timeout)]
    dist_timeout: Option<std::time::Duration>,
}

impl DistArgs {
    fn options(&self) -> nrseg::parallel::DistOptions {
        let DistArgs { dist_backend, dist_timeout } = self;
        let default = nrseg::parallel::DistOptions::default();
        nrseg::parallel::DistOptions { backend: *dist_backend, timeout: dist_timeout.unwrap_or(default.timeout) }
    }
}

/// `HxW`, e.g. `128x352`.
fn parse_size(s: &str) -> Result<(i64, i64), String> {
    let (h, w) = s.split_once('x').ok_or_else(|| format!("`{s}` is not HxW"))?;
    Ok((h.parse().map_err(|_| format!("`{s}` is not HxW"))?, w.parse().map_err(|_| format!("`{s}` is not HxW"))?))
}

/// `--realign-max-sigma M,DEG`: metres and degrees, both finite and at least 0.
#[derive(Debug, Clone, Copy, PartialEq)]
struct MaxSigma((f64, f64));

impl std::fmt::Display for MaxSigma {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{},{}", self.0.0, self.0.1)
    }
}

impl std::str::FromStr for MaxSigma {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("`{s}` is not M,DEG (two numbers >= 0, e.g. 0.5,1)");
        let (m, d) = s.split_once(',').ok_or_else(bad)?;
        let num = |v: &str| v.trim().parse::<f64>().ok().filter(|x| x.is_finite() && *x >= 0.0).ok_or_else(bad);
        Ok(MaxSigma((num(m)?, num(d)?)))
    }
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// nuScenes dataroot.
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    dataroot: Option<PathBuf>,
    /// Table version directory under the dataroot.
    #[arg(long, default_value = "v1.0-trainval", conflicts_with = "resume")]
    version: String,
    /// Scene lists in the nuscenes_splits.json schema (default: `<dataroot>/splits.json`, else the
    /// published NRSeg lists).
    #[arg(long, conflicts_with = "resume")]
    splits_file: Option<PathBuf>,
    /// The task.
    #[arg(long, value_enum, default_value = "supervised", conflicts_with = "resume")]
    task: TaskKind,
    /// UDA source domain: boston, singapore, day, dry.
    #[arg(long, required_if_eq("task", "uda"), conflicts_with = "resume")]
    source: Option<String>,
    /// UDA target domain: singapore, boston, night, rain.
    #[arg(long, required_if_eq("task", "uda"), conflicts_with = "resume")]
    target: Option<String>,
    /// SSL labelled share of each training scene: 1/8, 1/4, 1/2.
    #[arg(long, required_if_eq("task", "ssl"), conflicts_with = "resume")]
    labelled: Option<Fraction>,
    /// Supervised: the labelled split.
    #[arg(long, default_value = "train", conflicts_with = "resume")]
    train_split: String,
    /// Supervised: the evaluation split (the leakage guard's reference).
    #[arg(long, default_value = "val", conflicts_with = "resume")]
    eval_split: String,
    /// A PGCM manifest (file or shard directory); repeat for several worlds.
    #[arg(long = "manifest", conflicts_with = "resume")]
    manifests: Vec<PathBuf>,
    /// Drop synthetic frames with R below this.
    #[arg(long, default_value_t = 0.0, conflicts_with = "resume")]
    min_r: f64,
    /// Train each synthetic frame on its labels moved by its estimated drift and weight it by
    /// r_aligned (manifests scored with `pgcm-score --drift`; frames without an estimate keep
    /// their labels and R).
    #[arg(long, requires = "manifests", conflicts_with = "resume")]
    realign: bool,
    /// With --realign: a drift component (along the road, across it, yaw) moves the labels only
    /// when its interval is at most M metres / DEG degrees (frames are then weighted by
    /// r_aligned_cv).
    #[arg(long, value_name = "M,DEG", requires = "realign", conflicts_with = "resume",
          default_value_t = MaxSigma(nrseg::data::manifest::REALIGN_MAX_SIGMA))]
    realign_max_sigma: MaxSigma,
    /// Train even though synthetic frames come from scenes of the evaluation split.
    #[arg(long, conflicts_with = "resume")]
    allow_leakage: bool,
    /// `clean`: no synthetic frame from an evaluation scene; `paper`: the paper's overlap (the
    /// world models render the `val` scenes), recorded as synthetic_frames_from_eval_scenes.
    #[arg(long, value_enum, default_value_t = Protocol::default(), conflicts_with = "resume")]
    protocol: Protocol,
    /// Adds the Mix set: every rendered sample once more, its world drawn at random per draw.
    #[arg(long, conflicts_with = "resume")]
    mix: bool,
    /// Keeps N synthetic frames, drawn at random (seeded) from all sets.
    #[arg(long, value_name = "N", conflicts_with = "resume")]
    synthetic_frames: Option<usize>,
    /// With --stream: epochs of random sampling, Loss_tr off, before the streams start.
    #[arg(long, default_value_t = nrseg::train::RANDOM_EPOCHS, conflicts_with = "resume")]
    random_epochs: u64,
    /// Definition of the drivable class.
    #[arg(long, value_enum, default_value = "road-segment-lane", conflicts_with = "resume")]
    drivable: DrivableSource,
    /// Which cells a map polygon or line fills in the labels (supervision and evaluation):
    /// `devkit` = nuscenes-devkit's `get_map_mask`, `release` = LSS's `get_local_map` (the
    /// NRSeg release's labels), `centre` = cells whose centre is inside (default: devkit with
    /// --recipe paper, release with --recipe released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    raster: Option<RasterRule>,
    /// Whose constants the run follows as a whole (docs/training.md); the flags below override.
    #[arg(long, value_enum, default_value_t = Recipe::default(), conflicts_with = "resume")]
    recipe: Recipe,
    /// How R enters the losses (default: released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    dice: Option<DiceMode>,
    /// Dice per class averaged over classes, one ratio pooled over classes (the paper's), or
    /// HierDAMap's one ratio per class over the whole batch (`batch`).
    #[arg(long, value_enum, default_value_t = DiceReduction::default(), conflicts_with = "resume")]
    dice_reduction: DiceReduction,
    /// `--dice released`: frames with R above this weigh 1; a number, or `night` (0.9) and
    /// `rain` (1: always R) as the release uses for those sources (default: 0.85; with
    /// --recipe released the source's: day 0.9, dry rain, else 0.85).
    #[arg(long, value_parser = parse_threshold, conflicts_with = "resume")]
    released_threshold: Option<f64>,
    /// R is clamped to [r_min, 1].
    #[arg(long, default_value_t = nrseg::loss::DEFAULT_R_MIN, conflicts_with = "resume")]
    r_min: f64,
    /// λ3, the evidential loss weight (default: 1 with --recipe paper, 0.5 released).
    #[arg(long, conflicts_with_all = ["resume", "no_bidpp"])]
    lambda_evidential: Option<f64>,
    /// The weight of the target evidential consistency inside β(...) (default: λ3 with --recipe
    /// paper, 1 released).
    #[arg(long, value_name = "WEIGHT", conflicts_with_all = ["resume", "no_bidpp"])]
    lambda_evidential_target: Option<f64>,
    /// The evidential loss over cells: mean (default) or sum (Algorithm 1 as written).
    #[arg(long, value_enum, default_value_t = EdlReduction::default(), conflicts_with = "resume")]
    edl_reduction: EdlReduction,
    /// Train the multinomial head only (λ3 = 0: no evidential losses; the BiDPP ablation's off).
    #[arg(long, conflicts_with = "resume")]
    no_bidpp: bool,
    /// Streaming temporal fusion: ConvGRU over ego-motion-aligned BEV features, batches of
    /// streams through consecutive frames, and the temporal alignment loss.
    #[arg(long, conflicts_with = "resume")]
    stream: bool,
    /// λ2, the temporal alignment loss weight (with --stream; 0 drops the loss).
    #[arg(long, default_value_t = nrseg::settings::LAMBDA_TEMPORAL, conflicts_with = "resume")]
    lambda_temporal: f64,
    /// With --stream: each run of consecutive frames is walked as N sub-sequences cut at random
    /// points (default: 1 with --recipe paper, 2 released).
    #[arg(long, value_name = "N", conflicts_with = "resume")]
    stream_split: Option<usize>,
    /// With --stream: the previous BEV feature moved by the exact ego motion, or the release's
    /// rotation plus whole-cell shift (default: exact with --recipe paper, released released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    stream_align: Option<StreamAlign>,
    /// With --stream: Loss_tr over the overlap (`masked`) or the release's unmasked mean
    /// (default: the recipe's).
    #[arg(long, value_enum, conflicts_with = "resume")]
    temporal_loss: Option<TemporalLoss>,
    /// With --stream: the ConvGRU's initialisation (default: xavier with --recipe paper, mmcv's
    /// kaiming released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    gru_init: Option<GruInit>,
    /// The LiDAR depth loss's weight on the labelled frames (0: off; default: 0 with --recipe
    /// paper, 0.1 released), with the release's 41 bin weights.
    #[arg(long, value_name = "WEIGHT", conflicts_with = "resume")]
    depth_loss: Option<f64>,
    /// LIDAR_TOP sweeps (the key frame and those before it) whose points make the depth
    /// targets.
    #[arg(long, value_name = "N", default_value_t = nrseg::settings::LIDAR_SWEEPS, conflicts_with = "resume")]
    lidar_sweeps: usize,
    /// The weight of the student-teacher distance of the fused BEV features inside β(...)
    /// (0: off; default: 0 with --recipe paper, 0.1 released).
    #[arg(long, value_name = "WEIGHT", conflicts_with = "resume")]
    feature_consistency: Option<f64>,
    /// What the teacher sees of a target frame: the evaluation crop, or the whole frame
    /// squashed to the input size (default: crop with --recipe paper, squashed released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    teacher_view: Option<TeacherView>,
    /// The evaluation view: the crop centred in the bottom-crop range (LSS), or the release's
    /// bottom crop (default: centred with --recipe paper, released released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    eval_view: Option<EvalView>,
    /// Which pose places the cameras in the BEV frame: the camera's ego pose and calibration,
    /// or the calibration only (default: ego with --recipe paper, calibration released).
    #[arg(long, value_enum, conflicts_with = "resume")]
    camera_pose: Option<CameraPose>,
    /// The perspective-view auxiliary head (labels: --pv-labels).
    #[arg(long, conflicts_with = "resume")]
    pv: bool,
    /// The perspective labels: the six BEV classes projected from the labels (`projected`), or
    /// the release's six perspective classes (background, road, vehicle, building, traffic,
    /// person) from every image's Mask2Former trainIds (`masks`) or SAN map (`san`, what the
    /// release trains on), both needing --pv-masks (default: projected with --recipe paper,
    /// san released).
    #[arg(long, value_enum, requires = "pv", conflicts_with = "resume")]
    pv_labels: Option<PvLabelSource>,
    /// The perspective head: a 3x3 conv head at the feature stride, or the release's ERFNet
    /// decoder up to the input resolution (default: conv with --recipe paper, erfnet released).
    #[arg(long, value_enum, requires = "pv", conflicts_with = "resume")]
    pv_head: Option<PvDecoder>,
    /// The perspective Dice: per camera weighted by R (`weighted`), or the release's unweighted
    /// HierDAMap Dice over the batch (`released`) (default: the recipe's).
    #[arg(long, value_enum, requires = "pv", conflicts_with = "resume")]
    pv_dice: Option<PvDice>,
    /// λ1, the perspective-view loss weight (with --pv).
    #[arg(long, default_value_t = nrseg::settings::LAMBDA_PV, conflicts_with = "resume")]
    lambda_pv: f64,
    /// Precomputed Mask2Former trainId PNGs, as a template with {dataroot}, {set} (`real`, or
    /// the world's name[-variant]), {camera} and {basename}, e.g. the directory of
    /// `pgcm-score --save-trainids DIR`: `DIR/{set}/{camera}/{basename}.png`. With `projected`
    /// labels, the real images' drivable and walkway where a file exists; with `masks`, every
    /// image's labels (with --pv).
    #[arg(long, value_name = "TEMPLATE", requires = "pv", conflicts_with = "resume")]
    pv_masks: Option<String>,
    /// HLSE clusters as a ClusterConfig JSON file (default: ground / markings).
    #[arg(long, conflicts_with = "resume")]
    clusters: Option<PathBuf>,
    /// KL annealing length in iterations (default: the run's iterations).
    #[arg(long, conflicts_with = "resume")]
    kl_anneal_iterations: Option<u64>,
    /// Model size.
    #[arg(long, value_enum, default_value = "b0", conflicts_with = "resume")]
    encoder: EncoderPreset,
    /// Network input HxW.
    #[arg(long, value_parser = parse_size, default_value = "128x352", conflicts_with = "resume")]
    image_size: (i64, i64),
    /// Camera feature stride: 8 (the NRSeg release, the default) or 16 (LSS).
    #[arg(long, conflicts_with = "resume")]
    downsample: Option<i64>,
    /// The trunk's drop-connect probability of its last block (earlier blocks in proportion;
    /// default: EfficientNet's 0.2; 0: off).
    #[arg(long, value_name = "P", value_parser = parse_drop_connect, conflicts_with = "resume")]
    drop_connect: Option<f64>,
    /// Frozen BatchNorm: every BatchNorm normalises by its running statistics (the pretrained
    /// ones, or 0 and 1) and keeps them, instead of each rank's batch statistics. For small
    /// per-rank batches, and for runs that must match another world size exactly.
    #[arg(long, conflicts_with = "resume")]
    freeze_bn: bool,
    /// Synchronised BatchNorm: in a data-parallel run, BatchNorm normalises with the statistics
    /// of the global batch (torch.nn.SyncBatchNorm's), all-reduced inside autograd, so N ranks
    /// of batch B train as one process of batch N x B. Without it each rank uses its own share.
    #[arg(long, conflicts_with_all = ["resume", "freeze_bn"])]
    sync_bn: bool,
    /// Pretrained image-trunk weights (safetensors, by tensor name; a regular file of at most
    /// 2 GiB).
    #[arg(long, conflicts_with = "resume")]
    pretrained: Option<PathBuf>,
    /// Train even when --pretrained provides fewer than 90 % of the trunk's tensors (by default
    /// such a file is refused: foreign names or other shapes load nothing).
    #[arg(long, requires = "pretrained", conflicts_with = "resume")]
    pretrained_partial: bool,
    /// Drop manifest rows holding values no scorer writes (an R outside [0, 1], NaN, a null
    /// world) and say how many, instead of refusing the manifest.
    #[arg(long, conflicts_with = "resume")]
    allow_invalid: bool,
    /// A world root a manifest recorded under OLD is read under NEW (repeat for several):
    /// where a dataset moved. Also with --resume.
    #[arg(long, value_name = "OLD=NEW")]
    rebase: Vec<nrseg_schemas::roots::Rebase>,
    /// Student augmentation.
    #[arg(long, value_enum, default_value = "released", conflicts_with = "resume")]
    augment: AugmentKind,
    /// Training iterations (default: --epochs epochs of the labelled frames).
    #[arg(long, conflicts_with = "resume")]
    iterations: Option<u64>,
    /// Epochs when --iterations is not given.
    #[arg(long, default_value_t = 30, conflicts_with = "resume")]
    epochs: u64,
    /// Labelled frames per batch.
    #[arg(long, default_value_t = 12, conflicts_with = "resume")]
    batch: usize,
    /// Unlabelled target frames per batch (default: --batch).
    #[arg(long, conflicts_with = "resume")]
    target_batch: Option<usize>,
    /// Seed of initialisation, data order, world choice and augmentation.
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    seed: u64,
    /// Initial learning rate.
    #[arg(long, default_value_t = 3e-3, conflicts_with = "resume")]
    lr: f64,
    /// Final learning rate of PolyLR (default: 1e-5 with --recipe paper, 0 released).
    #[arg(long, conflicts_with = "resume")]
    min_lr: Option<f64>,
    /// PolyLR exponent.
    #[arg(long, default_value_t = 0.9, conflicts_with = "resume")]
    lr_power: f64,
    /// AdamW decoupled weight decay.
    #[arg(long, default_value_t = 0.01, conflicts_with = "resume")]
    weight_decay: f64,
    /// Gradient-norm clip.
    #[arg(long, default_value_t = 5.0, conflicts_with = "resume")]
    grad_clip: f64,
    /// Teacher EMA schedule (default: fixed with --recipe paper, released otherwise).
    #[arg(long, value_enum, conflicts_with = "resume")]
    ema_schedule: Option<EmaSchedule>,
    /// The fixed EMA momentum.
    #[arg(long, default_value_t = 0.99, conflicts_with = "resume")]
    ema_momentum: f64,
    /// β schedule of the target losses (default: the recipe's).
    #[arg(long, value_enum, conflicts_with = "resume")]
    consistency_schedule: Option<ConsistencySchedule>,
    /// β's maximum (paper schedule).
    #[arg(long, default_value_t = 0.1, conflicts_with = "resume")]
    beta_max: f64,
    /// Also checkpoint every this many iterations (0: only at the end).
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    checkpoint_every: u64,
    /// Continue a run: its directory (latest checkpoint) or a checkpoint file. The run's
    /// settings come from the checkpoint.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Run directory (default: runs/nrseg, or the resumed checkpoint's directory). A directory
    /// holding another run is refused unless --resume continues it or --overwrite replaces it.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Remove the run files (checkpoints, logs, run.json, summary.json) of an earlier run in
    /// --out and start over; nothing else in the directory is touched.
    #[arg(long, conflicts_with = "resume")]
    overwrite: bool,
    /// Stop after this many iterations (with a checkpoint), keeping the full run's schedules.
    #[arg(long)]
    stop_at: Option<u64>,
    /// Data loader worker threads (1 to 256).
    #[arg(long, default_value_t = 4, value_parser = nrseg_schemas::limits::workers)]
    workers: usize,
    /// Batches each worker prepares ahead (1 to 64).
    #[arg(long, default_value_t = 2, value_parser = parse_prefetch)]
    prefetch: usize,
    /// Print the run summary as JSON on stdout (rank 0 of a data-parallel run).
    #[arg(long)]
    json: bool,
    /// No progress output.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    dist: DistArgs,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// A run directory (latest checkpoint), `ckpt-<iter>.json` or `ckpt-<iter>.safetensors`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The split to evaluate (a key of the splits file, or `all`; default: the task's).
    #[arg(long)]
    split: Option<String>,
    /// Which network of the checkpoint (default: the teacher of a mean-teacher run, as the
    /// release evaluates it; else the student).
    #[arg(long, value_enum)]
    weights: Option<Weights>,
    /// Overrides the checkpoint's dataroot.
    #[arg(long)]
    dataroot: Option<PathBuf>,
    /// Overrides the checkpoint's version.
    #[arg(long)]
    version: Option<String>,
    /// Overrides the checkpoint's splits file.
    #[arg(long)]
    splits_file: Option<PathBuf>,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Data loader worker threads (1 to 256).
    #[arg(long, default_value_t = 4, value_parser = nrseg_schemas::limits::workers)]
    workers: usize,
    /// Write the report here as well as to stdout.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write per-sample prediction and uncertainty PNGs into this directory (each rank of a
    /// data-parallel evaluation those of its frames).
    #[arg(long)]
    png: Option<PathBuf>,
    #[command(flatten)]
    dist: DistArgs,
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
    /// With --dataroot: the definition of the drivable class (as `train --drivable`).
    #[arg(long, value_enum, default_value = "road-segment-lane", requires = "dataroot")]
    drivable: DrivableSource,
    /// With --dataroot: which cells a map polygon or line fills (as `train --raster`; default
    /// devkit).
    #[arg(long, value_enum, default_value_t = RasterRule::default(), requires = "dataroot")]
    raster: RasterRule,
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only where a person reads them, not in redirected logs.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    if let Command::Launch(args) = &cli.command {
        return launch_command(args, cli.threads);
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", nrseg_schemas::error_text::chain(e.as_ref()));
            ExitCode::from(if e.chain().any(refused) { 2 } else { 1 })
        }
    }
}

/// Whether an error is the user's to fix (exit 2): a setting, a device, an input refused.
fn refused(e: &(dyn std::error::Error + 'static)) -> bool {
    use nrseg::checkpoint::CheckpointError;
    let checkpoint = |c: Option<&CheckpointError>| matches!(c, Some(CheckpointError::Refused { .. }));
    match e.downcast_ref::<TrainError>() {
        Some(
            TrainError::Data(DataError::Leakage { .. } | DataError::Split(_) | DataError::Manifest { .. })
            | TrainError::Setting(_)
            | TrainError::Splits(_)
            | TrainError::Model(_)
            | TrainError::RunDir(_)
            | TrainError::Dist(nrseg_dist::DistError::Env(_) | nrseg_dist::DistError::Backend { .. }),
        ) => true,
        Some(TrainError::Checkpoint(c)) => checkpoint(Some(c)),
        _ => {
            checkpoint(e.downcast_ref::<CheckpointError>())
                || e.is::<nrseg::device::DeviceError>()
                || e.is::<nrseg::run_dir::RunDirError>()
                || matches!(e.downcast_ref(), Some(nrseg_schemas::output::OutputError::Refused { .. }))
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let mut device = nrseg::device::parse_device(&cli.device)?;
    if cli.device == "cuda" {
        // One of several ranks: its own GPU, cuda:LOCAL_RANK.
        device = nrseg::parallel::cuda_device_for_rank()?;
    }
    if cli.threads > 0 {
        tch::set_num_threads(i32::try_from(cli.threads).context("--threads")?);
    }
    match cli.command {
        Command::Device => println!("libtorch ready on {device:?}"),
        Command::Train(args) => train_command(&args, device)?,
        Command::Eval(args) => eval_command(&args, device)?,
        Command::LabelStats(args) => label_stats_command(&args)?,
        Command::Launch(_) => unreachable!("main runs launch before libtorch is touched"),
    }
    Ok(())
}

fn task(args: &TrainArgs) -> Task {
    match args.task {
        TaskKind::Supervised => {
            Task::Supervised { train_split: args.train_split.clone(), eval_split: args.eval_split.clone() }
        }
        TaskKind::Uda => Task::Uda {
            source: args.source.clone().expect("clap requires --source"),
            target: args.target.clone().expect("clap requires --target"),
        },
        TaskKind::Ssl => Task::Ssl { labelled: args.labelled.expect("clap requires --labelled") },
    }
}

fn settings(args: &TrainArgs) -> anyhow::Result<TrainSettings> {
    let dataroot = args.dataroot.clone().expect("clap requires --dataroot without --resume");
    let mut s = TrainSettings::for_recipe(args.recipe, dataroot, args.version.clone(), task(args));
    let mut model = ModelConfig::preset(args.encoder, args.image_size);
    model.downsample = args.downsample.unwrap_or(model.downsample);
    model.temporal = args.stream;
    model.pv_head = args.pv;
    model.pv_decoder = args.pv_head.unwrap_or(s.model.pv_decoder);
    model.gru_init = args.gru_init.unwrap_or(s.model.gru_init);
    model.efficientnet.drop_connect = args.drop_connect.unwrap_or(model.efficientnet.drop_connect);
    model.frozen_bn = args.freeze_bn;
    s.sync_bn = args.sync_bn;
    let augment = match args.augment {
        AugmentKind::Released => Some(AugmentSettings::default()),
        AugmentKind::NoColor => Some(AugmentSettings { color: None, ..AugmentSettings::default() }),
        AugmentKind::None => None,
    };
    let clusters = match &args.clusters {
        Some(path) => {
            // A small JSON file, read whole: bounded, and never a FIFO or a device.
            let text = nrseg_schemas::limits::read_bounded(path, 1 << 20)
                .map_err(|e| TrainError::Setting(format!("--clusters: {e}")))?;
            serde_json::from_slice(&text).with_context(|| format!("{} is not a ClusterConfig", path.display()))?
        }
        None => s.clusters.clone(),
    };
    s.splits_file.clone_from(&args.splits_file);
    s.manifests.clone_from(&args.manifests);
    s.min_r = args.min_r;
    s.realign = args.realign;
    s.realign_max_sigma = args.realign_max_sigma.0;
    s.allow_leakage = args.allow_leakage;
    s.protocol = args.protocol;
    s.mix = args.mix;
    s.synthetic_frames = args.synthetic_frames;
    s.random_epochs = args.random_epochs;
    s.drivable = args.drivable;
    s.raster = args.raster.unwrap_or(s.raster);
    s.dice = args.dice.unwrap_or(s.dice);
    s.dice_reduction = args.dice_reduction;
    s.released_threshold = args.released_threshold.unwrap_or(s.released_threshold);
    s.r_min = args.r_min;
    s.lambda_evidential = if args.no_bidpp { 0.0 } else { args.lambda_evidential.unwrap_or(s.lambda_evidential) };
    s.lambda_evidential_target = args.lambda_evidential_target.or(s.lambda_evidential_target);
    s.edl_reduction = args.edl_reduction;
    s.lambda_pv = args.lambda_pv;
    s.pv_masks.clone_from(&args.pv_masks);
    s.pv_labels = match (args.pv_labels, args.pv) {
        (Some(labels), _) => labels,
        (None, true) => s.pv_labels,
        (None, false) => PvLabelSource::default(),
    };
    s.pv_dice = args.pv_dice.unwrap_or(s.pv_dice);
    s.lambda_temporal = args.lambda_temporal;
    s.stream_split = args.stream_split.unwrap_or(s.stream_split);
    s.stream_align = args.stream_align.unwrap_or(s.stream_align);
    s.temporal_loss = args.temporal_loss.unwrap_or(s.temporal_loss);
    s.depth_loss = args.depth_loss.unwrap_or(s.depth_loss);
    s.lidar_sweeps = args.lidar_sweeps;
    s.feature_consistency = args.feature_consistency.unwrap_or(s.feature_consistency);
    s.teacher_view = args.teacher_view.unwrap_or(s.teacher_view);
    s.eval_view = args.eval_view.unwrap_or(s.eval_view);
    s.camera_pose = args.camera_pose.unwrap_or(s.camera_pose);
    s.clusters = clusters;
    s.kl_anneal_iterations = args.kl_anneal_iterations;
    s.model = model;
    if let Some(p) = &args.pretrained {
        // Before anything loads: a FIFO would block, /dev/zero never ends.
        nrseg::model::pretrained::check_file(p).map_err(TrainError::Model)?;
    }
    s.pretrained.clone_from(&args.pretrained);
    s.pretrained_partial = args.pretrained_partial;
    s.allow_invalid = args.allow_invalid;
    s.rebase.clone_from(&args.rebase);
    s.augment = augment;
    s.iterations = args.iterations;
    s.epochs = args.epochs;
    s.batch = args.batch;
    s.target_batch = args.target_batch.unwrap_or(args.batch);
    s.world_size = nrseg::parallel::world_size()?;
    s.seed = args.seed;
    s.lr.lr = args.lr;
    s.lr.min_lr = args.min_lr.unwrap_or(s.lr.min_lr);
    s.lr.power = args.lr_power;
    s.adamw.weight_decay = args.weight_decay;
    s.grad_clip = args.grad_clip;
    s.ema = args.ema_schedule.unwrap_or(s.ema);
    s.ema_momentum = args.ema_momentum;
    s.consistency = args.consistency_schedule.unwrap_or(s.consistency);
    s.beta_max = args.beta_max;
    s.checkpoint_every = args.checkpoint_every;
    s.validate().map_err(TrainError::Setting)?;
    Ok(s)
}

fn train_command(args: &TrainArgs, device: tch::Device) -> anyhow::Result<()> {
    let (settings, resume) = match &args.resume {
        Some(path) => {
            let json = nrseg::checkpoint::resolve(path)?;
            let (mut meta, _) = nrseg::checkpoint::load(&json)?;
            if !args.rebase.is_empty() {
                meta.settings.rebase.clone_from(&args.rebase);
            }
            (meta.settings, Some(json))
        }
        None => (settings(args)?, None),
    };
    let out = match (&args.out, &resume) {
        (Some(out), _) => out.clone(),
        (None, Some(json)) => json.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf),
        (None, None) => PathBuf::from("runs/nrseg"),
    };
    let reuse = match (&resume, args.overwrite) {
        (Some(_), _) => nrseg::run_dir::Reuse::Resume,
        (None, true) => nrseg::run_dir::Reuse::Overwrite,
        (None, false) => nrseg::run_dir::Reuse::Refuse,
    };
    let options = RunOptions {
        device,
        out,
        workers: args.workers,
        prefetch: args.prefetch,
        stop_at: args.stop_at,
        quiet: args.quiet || args.json,
        reuse,
        dist: args.dist.options(),
    };
    let summary = nrseg::train::train(&settings, &options, resume.as_deref())?;
    if nrseg::parallel::rank()? != 0 {
        return Ok(());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        tracing::info!(
            "done: iterations {}..{} of {}, data {:.3} s/it, compute {:.3} s/it, checkpoint {}",
            summary.start_iteration,
            summary.end_iteration,
            summary.total_iterations,
            summary.data_seconds_per_iteration,
            summary.compute_seconds_per_iteration,
            summary.checkpoint.as_deref().map_or_else(|| "-".into(), |p| p.display().to_string())
        );
    }
    Ok(())
}

fn eval_command(args: &EvalArgs, device: tch::Device) -> anyhow::Result<()> {
    // Output paths are checked before the evaluation runs: a FIFO or a device at --json is
    // refused, not replaced by a regular file.
    if let Some(path) = &args.json {
        nrseg_schemas::output::check_file(path)?;
    }
    if let Some(dir) = &args.png {
        nrseg_schemas::output::check_dir(dir)?;
    }
    let options = EvalOptions {
        checkpoint: args.checkpoint.clone(),
        split: args.split.clone(),
        weights: args.weights,
        dataroot: args.dataroot.clone(),
        version: args.version.clone(),
        splits_file: args.splits_file.clone(),
        batch: args.batch,
        workers: args.workers,
        device,
        png: args.png.clone(),
        dist: args.dist.options(),
    };
    let report = nrseg::eval::evaluate(&options)?;
    if nrseg::parallel::rank()? != 0 {
        return Ok(());
    }
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(path) = &args.json {
        nrseg::checkpoint::atomic_write(path, json.as_bytes())?;
    }
    println!("{json}");
    Ok(())
}

fn label_stats_command(args: &LabelStatsArgs) -> anyhow::Result<()> {
    if let Some(path) = &args.json {
        nrseg_schemas::output::check_file(path)?;
    }
    let source = match (&args.labels, &args.dataroot) {
        (Some(dir), _) => npy_source(dir)?,
        (None, Some(dataroot)) => {
            let labels = LabelSettings { drivable: args.drivable, raster: args.raster, ..LabelSettings::default() };
            dataroot_source(dataroot, &args.version, labels)?
        }
        (None, None) => unreachable!("clap requires one source"),
    };
    let classes = BevClass::ALL.iter().map(|c| c.name().to_owned()).collect();
    let mut stats = LabelStats::new(classes)?;
    for grid in source {
        stats.add(&grid?)?;
    }
    let report = stats.report(args.max_overlap)?;
    print!("{report}");
    if let Some(path) = &args.json {
        let json = serde_json::to_string_pretty(&report)?;
        nrseg::checkpoint::atomic_write(path, json.as_bytes())?;
    }
    Ok(())
}

/// The label rasters of `--labels DIR`.
fn npy_source(dir: &Path) -> anyhow::Result<LabelSource> {
    let files = label_stats::npy_label_files(dir)?;
    Ok(Box::new(files.into_iter().map(|path| Ok(label_stats::read_label_npy(&path)?))))
}

/// The BEV labels of every sample of a nuScenes dataroot, as the trainer sees them (the
/// scorer's rasterizer on the LSS grid, with the given label settings), in table order.
fn dataroot_source(dataroot: &Path, version: &str, labels: LabelSettings) -> anyhow::Result<LabelSource> {
    let settings = ReferenceSettings { bev: labels, ..ReferenceSettings::default() };
    let reference = Reference::open(dataroot, version, settings)
        .with_context(|| format!("opening {}/{version}", dataroot.display()))?;
    let samples: Vec<_> = reference.index.samples().iter().map(|s| s.token).collect();
    let size = reference.settings.bev.grid.size as i64;
    Ok(Box::new(samples.into_iter().map(move |token| {
        let frame = reference.frame(token)?;
        let labels = reference.bev_labels(&frame)?;
        let channels = nrseg::data::sample::label_channels(&labels);
        Ok(Tensor::from_slice(&channels).view([BevClass::ALL.len() as i64, size, size]))
    })))
}

#[derive(Debug, Args)]
struct LaunchArgs {
    /// Ranks to start on this machine.
    #[arg(long, value_name = "N")]
    nproc: usize,
    /// MASTER_PORT of the rendezvous on 127.0.0.1 (default: a free port).
    #[arg(long, value_name = "PORT")]
    master_port: Option<u16>,
    /// Seconds the other ranks get to exit after SIGTERM (one rank failed, or the launcher was
    /// stopped) before SIGKILL.
    #[arg(long, value_name = "SECONDS", default_value_t = nrseg_dist::launch::DEFAULT_GRACE.as_secs())]
    grace: u64,
    /// The program every rank runs (default: this nrseg-train).
    #[arg(long)]
    program: Option<PathBuf>,
    /// The ranks' arguments, after `--`: e.g. `-- train --dataroot ...`.
    #[arg(last = true, required = true, value_name = "ARGS")]
    command: Vec<std::ffi::OsString>,
}

/// `launch`: the ranks share the machine's cores, so unless `--threads` (`NRSEG_THREADS`) or
/// `OMP_NUM_THREADS` says otherwise each gets `cores / N` libtorch threads, as torchrun limits
/// `OMP_NUM_THREADS`.
fn launch_command(args: &LaunchArgs, threads: usize) -> ExitCode {
    let program = match &args.program {
        Some(p) => p.clone(),
        None => match std::env::current_exe() {
            Ok(exe) => exe,
            Err(e) => {
                eprintln!("error: cannot find this nrseg-train to start: {e}");
                return ExitCode::FAILURE;
            }
        },
    };
    let threads = match threads {
        0 if std::env::var_os("OMP_NUM_THREADS").is_some() => None,
        0 => Some((std::thread::available_parallelism().map_or(1, usize::from) / args.nproc.max(1)).max(1)),
        n => Some(n),
    };
    let options = nrseg_dist::launch::LaunchOptions {
        nproc: args.nproc,
        program,
        args: args.command.clone(),
        master_port: args.master_port,
        env: threads.map(|n| ("NRSEG_THREADS".into(), n.to_string().into())).into_iter().collect(),
        grace: std::time::Duration::from_secs(args.grace),
    };
    match nrseg_dist::launch::launch(&options) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
