//! What defines a training run: [`TrainSettings`], stored in every checkpoint (so `--resume`
//! needs nothing else), the two recipes it starts from ([`Recipe`]: the paper's constants or the
//! released `train_UDA.py`'s, `docs/training.md` lists each with its source) and the constants
//! the command line's defaults read.
//!
//! This module depends on no part of the training loop: the checkpoint, the log, the
//! evaluation and the binary read the settings from here, and the loop
//! ([`crate::train`]) reads them too.
//!
//! ```
//! use std::path::PathBuf;
//! use nrseg::data::splits::Task;
//! use nrseg::settings::{Recipe, TrainSettings};
//! let task = Task::Uda { source: "day".into(), target: "night".into() };
//! let s = TrainSettings::for_recipe(Recipe::Released, PathBuf::from("/d"), "v1.0-mini".into(), task);
//! // The release weighs a day -> night synthetic frame 1 above R = 0.9 (`SemanticNuscData_Day`).
//! assert_eq!(s.released_threshold, 0.9);
//! assert_eq!((s.depth_loss, s.feature_consistency), (0.1, 0.1));
//! s.validate().unwrap();
//! ```

use std::path::PathBuf;

use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::bev::{DrivableSource, LabelSettings, RasterRule};
use pgcm::reference::ReferenceSettings;
use serde::{Deserialize, Serialize};

use crate::LossError;
use crate::data::DataError;
use crate::data::augment::AugmentSettings;
use crate::data::manifest::{LoadOptions, REALIGN_MAX_SIGMA, SyntheticSet};
use crate::data::perspective::PvLabelSource;
use crate::data::sample::CameraPose;
use crate::data::splits::{Protocol, Task};
use crate::data::views::{EvalView, TeacherView, Views};
use crate::hlse::ClusterConfig;
use crate::loss::{DiceLoss, DiceReduction, DiceWeighting, EdlReduction};
use crate::model::temporal::{StreamAlign, TemporalLoss};
use crate::model::{GruInit, ModelConfig, PvDecoder};
use crate::objective::PvDice;
use crate::optim::AdamWConfig;
use crate::schedule::{ConsistencySchedule, EmaSchedule, PolyLr};

/// How `R` enters the losses (`--dice`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DiceMode {
    /// The release (the default): `w(R)` times plain Dice and times the evidential loss,
    /// `w = 1 if R > threshold else R`, so `R = 0` weighs 0.
    Released,
    /// The paper's `1 - D / R`; the evidential loss is not weighted. Its gradient is the plain
    /// Dice gradient times `1 / R`: noisy frames are pushed harder (`docs/losses.md`).
    Paper,
    /// `max(0, 1 - D / R)` per sample: the paper's stated optimum `D = R` as a hinge.
    PaperHinge,
    /// Ablation M1.
    M1,
    /// Ablation M2.
    M2,
    /// Plain Dice, `R` ignored.
    Plain,
}

/// Which source a run's constants follow as a whole (`--recipe`); single flags override them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Recipe {
    /// The paper: PolyLR to 1e-5, `β` to 0.1 by half-way, EMA momentum 0.99, `λ3 = 1` (with
    /// the released Dice weighting, see [`DiceMode`]).
    #[default]
    Paper,
    /// The released `train_UDA.py`, term for term where the release's code is published
    /// (`docs/training.md`, "The release, term for term").
    Released,
}

/// `λ3` of the paper.
pub const LAMBDA_EVIDENTIAL_PAPER: f64 = 1.0;
/// The released trainer's evidential weight (`loss_e * 0.5`).
pub const LAMBDA_EVIDENTIAL_RELEASED: f64 = 0.5;
/// The released trainer's weight of the target evidential consistency inside `w1 (...)`
/// (`w_edl = 1` in `train_UDA.py`).
pub const LAMBDA_EVIDENTIAL_TARGET_RELEASED: f64 = 1.0;
/// The paper's final PolyLR rate.
pub const MIN_LR_PAPER: f64 = 1e-5;
/// `λ1`, the perspective-view loss weight (`wp = 0.5` in the release too).
pub const LAMBDA_PV: f64 = 0.5;
/// `λ2`, the temporal alignment loss weight (`0.1 * trans_loss` in the release too).
pub const LAMBDA_TEMPORAL: f64 = 0.1;
/// The released weight of the LiDAR depth loss (`loss_d = 0.1 * loss_depth(...)`).
pub const DEPTH_LOSS_RELEASED: f64 = 0.1;
/// The released weight of the BEV feature consistency inside `w1 (...)`
/// (`0.1 * w1 * mean((x_bev_un - x_bev_un_ori)^2)`).
pub const FEATURE_CONSISTENCY_RELEASED: f64 = 0.1;
/// LiDAR sweeps aggregated into a key frame's depth targets (`nsweeps=3` in `train_UDA.py`).
pub const LIDAR_SWEEPS: usize = 3;
/// Sub-sequences each scene is split into by the release's sampler (`seq_split_num=2`).
pub const STREAM_SPLIT_RELEASED: usize = 2;
/// Epochs of random sampling before streaming starts (`train_UDA.py`'s `num_iters_to_seq`; the
/// release sets 2 for dry -> rain).
pub const RANDOM_EPOCHS: u64 = 1;
/// The most sub-sequences a run may be split into.
pub const MAX_STREAM_SPLIT: usize = 64;
/// The most LiDAR sweeps a key frame may aggregate.
pub const MAX_LIDAR_SWEEPS: usize = 20;

/// Most frames `--batch` or `--target-batch` may ask for per rank: far past what a GPU holds at
/// any image size (the paper trains 4 per GPU), while 100000 was accepted and asked the loader
/// for that many decoded frames at once.
pub const MAX_BATCH: usize = 1024;

/// Largest weight a loss term, `β` or a consistency may have: the release's are 1 at most; a
/// weight of 1e300 trained to non-finite parameters that were saved, and the run exited 0.
pub const MAX_LOSS_WEIGHT: f64 = 1000.0;
/// Largest learning rate (AdamW diverges far below it; the paper uses 3e-3).
pub const MAX_LR: f64 = 1.0;
/// Largest PolyLR exponent (the paper's is 0.9).
pub const MAX_LR_POWER: f64 = 10.0;
/// Most training iterations a run may ask for (the paper's longest run is 20 epochs of
/// nuScenes, about 1.4e5 iterations at batch 4).
pub const MAX_ITERATIONS: u64 = 100_000_000;

/// Everything that defines a run; stored in every checkpoint, so `--resume` needs nothing else.
///
/// Fields added after the first checkpoints read as the behaviour those runs had when they are
/// absent (`#[serde(default)]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    /// nuScenes dataroot.
    pub dataroot: PathBuf,
    /// Table version directory.
    pub version: String,
    /// Scene lists (default: `<dataroot>/splits.json`, else the published lists).
    pub splits_file: Option<PathBuf>,
    /// The task.
    pub task: Task,
    /// PGCM manifests, one world each.
    pub manifests: Vec<PathBuf>,
    /// Synthetic frames with `R` below this are dropped.
    pub min_r: f64,
    /// Trains each synthetic frame on its labels moved by its estimated drift, scored by
    /// `r_aligned` (manifests from `pgcm-score --drift`).
    #[serde(default)]
    pub realign: bool,
    /// `--realign-max-sigma`: (metres, degrees) under which a drift component is determined and
    /// moves the labels.
    #[serde(default = "realign_max_sigma")]
    pub realign_max_sigma: (f64, f64),
    /// Train even when synthetic frames come from evaluation scenes.
    pub allow_leakage: bool,
    /// Which overlap of synthetic frames with evaluation scenes is accepted.
    #[serde(default)]
    pub protocol: Protocol,
    /// Adds the Mix set (each frame's world drawn at random) to the worlds' sets.
    #[serde(default)]
    pub mix: bool,
    /// Keeps this many synthetic frames, drawn at random from the pool (`None`: all).
    #[serde(default)]
    pub synthetic_frames: Option<usize>,
    /// Streaming runs: epochs of random (non-sequential) sampling with `Loss_tr` off before the
    /// streams start (the release's `num_iters_to_seq`; older checkpoints: 0).
    #[serde(default)]
    pub random_epochs: u64,
    /// Streaming runs: each run of consecutive samples is walked as this many sub-sequences,
    /// cut at random points each time it is drawn (the release's `seq_split_num`; 1: whole runs).
    #[serde(default = "one")]
    pub stream_split: usize,
    /// Definition of the drivable class.
    pub drivable: DrivableSource,
    /// Which cells a map polygon or line fills in the labels, for supervision and evaluation
    /// alike (runs stored before the setting existed used the centre rule).
    #[serde(default = "centre_rule")]
    pub raster: RasterRule,
    /// How `R` enters the losses.
    pub dice: DiceMode,
    /// Over what the Dice ratio is taken (checkpoints from before the setting: pooled).
    #[serde(default = "legacy_dice_reduction")]
    pub dice_reduction: DiceReduction,
    /// How the evidential loss is reduced over cells.
    #[serde(default)]
    pub edl_reduction: EdlReduction,
    /// The released weighting's threshold (0.85).
    pub released_threshold: f64,
    /// The score clamp `r_min` of the Dice loss (0.1).
    pub r_min: f64,
    /// `λ3`, the evidential loss weight (1); 0 switches the Dirichlet head's losses off.
    pub lambda_evidential: f64,
    /// The weight of the target evidential consistency `Loss_e^t` inside `β (...)` (`None`:
    /// `λ3`, the paper's `β (Loss_pl + λ3 Loss_e^t)`; the release: 1).
    #[serde(default)]
    pub lambda_evidential_target: Option<f64>,
    /// `λ1`, the perspective-view loss weight (0.5), used when the model has its head.
    #[serde(default = "default_lambda_pv")]
    pub lambda_pv: f64,
    /// How the perspective head's Dice is taken.
    #[serde(default)]
    pub pv_dice: PvDice,
    /// Template of precomputed segmenter maps (`crate::data::perspective`): of the real images
    /// under `projected` perspective labels, of every image under `masks` and `san`.
    #[serde(default)]
    pub pv_masks: Option<String>,
    /// The perspective head's label set (`--pv-labels`).
    #[serde(default)]
    pub pv_labels: PvLabelSource,
    /// `λ2`, the temporal alignment loss weight (0.1), used by streaming models.
    #[serde(default = "default_lambda_temporal")]
    pub lambda_temporal: f64,
    /// The form of `Loss_tr`.
    #[serde(default)]
    pub temporal_loss: TemporalLoss,
    /// How the previous BEV feature is moved into the current frame.
    #[serde(default)]
    pub stream_align: StreamAlign,
    /// Weight of the LiDAR depth loss on the labelled frames (0: off; the release: 0.1).
    #[serde(default)]
    pub depth_loss: f64,
    /// LiDAR sweeps (the key frame and the ones before it) whose points make the depth targets.
    #[serde(default = "lidar_sweeps")]
    pub lidar_sweeps: usize,
    /// Weight of the student-teacher distance of the fused BEV features inside `β (...)` (0:
    /// off; the release: 0.1).
    #[serde(default)]
    pub feature_consistency: f64,
    /// What the teacher sees of a target frame.
    #[serde(default)]
    pub teacher_view: TeacherView,
    /// The evaluation view (also the student's view without augmentation).
    #[serde(default)]
    pub eval_view: EvalView,
    /// Which pose places the cameras in the BEV frame.
    #[serde(default)]
    pub camera_pose: CameraPose,
    /// The HLSE clusters.
    pub clusters: ClusterConfig,
    /// KL annealing length `I` (`None`: the run's iterations).
    pub kl_anneal_iterations: Option<u64>,
    /// The network.
    pub model: ModelConfig,
    /// Pretrained trunk weights.
    pub pretrained: Option<PathBuf>,
    /// Train even when `pretrained` provides few of the trunk's variables
    /// (`--pretrained-partial`, `crate::model::pretrained::PretrainedReport::check`).
    #[serde(default)]
    pub pretrained_partial: bool,
    /// Drop manifest rows with values no scorer writes instead of refusing (`--allow-invalid`).
    #[serde(default)]
    pub allow_invalid: bool,
    /// `--rebase OLD=NEW`: world roots a manifest recorded under OLD are read under NEW.
    #[serde(default)]
    pub rebase: Vec<nrseg_schemas::roots::Rebase>,
    /// Random augmentation of the student's images (`None`: the evaluation view).
    pub augment: Option<AugmentSettings>,
    /// Training iterations; `None` means `epochs` epochs of the labelled pool.
    pub iterations: Option<u64>,
    /// Epochs when `iterations` is not given.
    pub epochs: u64,
    /// Labelled frames per batch of each rank (of the `world_size` ranks the run started with).
    pub batch: usize,
    /// Unlabelled target frames per batch of each rank (mean-teacher tasks).
    pub target_batch: usize,
    /// The number of data-parallel ranks the run was started with (1: one process). With
    /// `batch` it defines the global batch, which a resumed run keeps whatever its world size
    /// ([`TrainSettings::per_rank_batches`]).
    #[serde(default = "one")]
    pub world_size: usize,
    /// Seed of libtorch's initialisation and of every data stream.
    pub seed: u64,
    /// PolyLR.
    pub lr: PolyLr,
    /// AdamW constants.
    pub adamw: AdamWConfig,
    /// Gradient-norm clip (5).
    pub grad_clip: f64,
    /// EMA momentum schedule.
    pub ema: EmaSchedule,
    /// The fixed EMA momentum (0.99).
    pub ema_momentum: f64,
    /// `β` schedule.
    pub consistency: ConsistencySchedule,
    /// `β`'s maximum under the paper's schedule (0.1).
    pub beta_max: f64,
    /// A checkpoint every this many iterations (0: only at the end).
    pub checkpoint_every: u64,
    /// `--sync-bn`: in a data-parallel run, BatchNorm in training mode normalises with the
    /// global batch's statistics ([`crate::model::sync_bn`]); absent in runs before it.
    #[serde(default)]
    pub sync_bn: bool,
}

/// The serde default of [`TrainSettings::realign_max_sigma`] (settings saved before it).
fn realign_max_sigma() -> (f64, f64) {
    REALIGN_MAX_SIGMA
}

fn centre_rule() -> RasterRule {
    RasterRule::Centre
}

fn legacy_dice_reduction() -> DiceReduction {
    DiceReduction::Pooled
}

fn default_lambda_pv() -> f64 {
    LAMBDA_PV
}

fn default_lambda_temporal() -> f64 {
    LAMBDA_TEMPORAL
}

fn one() -> usize {
    1
}

fn lidar_sweeps() -> usize {
    LIDAR_SWEEPS
}

impl TrainSettings {
    /// The paper's settings for a task (batch 12, EfficientNet-B0, 128 x 352, lr 3e-3 PolyLR to
    /// 1e-5, momentum 0.99, `β` to 0.1 by half-way, `λ3 = 1`, 30 epochs, the released
    /// augmentation). The release's extra terms (depth, feature consistency) are off.
    pub fn paper(dataroot: PathBuf, version: String, task: Task) -> Self {
        TrainSettings {
            dataroot,
            version,
            splits_file: None,
            task,
            manifests: Vec::new(),
            min_r: 0.0,
            realign: false,
            realign_max_sigma: REALIGN_MAX_SIGMA,
            allow_leakage: false,
            protocol: Protocol::default(),
            mix: false,
            synthetic_frames: None,
            random_epochs: RANDOM_EPOCHS,
            stream_split: 1,
            drivable: DrivableSource::default(),
            raster: RasterRule::default(),
            dice: DiceMode::Released,
            dice_reduction: DiceReduction::default(),
            edl_reduction: EdlReduction::default(),
            released_threshold: crate::loss::RELEASED_THRESHOLD,
            r_min: crate::loss::DEFAULT_R_MIN,
            lambda_evidential: LAMBDA_EVIDENTIAL_PAPER,
            lambda_evidential_target: None,
            lambda_pv: LAMBDA_PV,
            pv_dice: PvDice::default(),
            pv_masks: None,
            pv_labels: PvLabelSource::default(),
            lambda_temporal: LAMBDA_TEMPORAL,
            temporal_loss: TemporalLoss::default(),
            stream_align: StreamAlign::default(),
            depth_loss: 0.0,
            lidar_sweeps: LIDAR_SWEEPS,
            feature_consistency: 0.0,
            teacher_view: TeacherView::default(),
            eval_view: EvalView::default(),
            camera_pose: CameraPose::default(),
            clusters: ClusterConfig::nuscenes_default(),
            kl_anneal_iterations: None,
            model: ModelConfig::preset(crate::model::EncoderPreset::B0, (128, 352)),
            pretrained: None,
            pretrained_partial: false,
            allow_invalid: false,
            rebase: Vec::new(),
            augment: Some(AugmentSettings::default()),
            iterations: None,
            epochs: 30,
            batch: 12,
            target_batch: 12,
            world_size: 1,
            seed: 0,
            lr: PolyLr { lr: 3e-3, min_lr: MIN_LR_PAPER, power: 0.9 },
            adamw: AdamWConfig::default(),
            grad_clip: 5.0,
            ema: EmaSchedule::Fixed,
            ema_momentum: 0.99,
            consistency: ConsistencySchedule::Paper,
            beta_max: 0.1,
            checkpoint_every: 0,
            sync_bn: false,
        }
    }

    /// The release's settings for a task: [`TrainSettings::paper`] with everything
    /// `train_UDA.py` and its data set do differently (`docs/training.md` lists each term with
    /// its source): the released schedules and weights, the LiDAR depth loss, the BEV feature
    /// consistency, the teacher's squashed view, the bottom-cropped evaluation view, the
    /// ERFNet perspective decoder on the SAN masks with the unweighted batch Dice, the release's
    /// streams (two sub-sequences per scene, whole-cell alignment, unmasked `Loss_tr`, Kaiming
    /// GRU), the `get_local_map` labels, cameras placed by their calibration only, and the
    /// synthetic weight threshold of the source domain's data set class (`day` 0.9, `dry` always
    /// `R`, else 0.85).
    pub fn released(dataroot: PathBuf, version: String, task: Task) -> Self {
        let paper = Self::paper(dataroot, version, task);
        let released_threshold = match &paper.task {
            Task::Uda { source, .. } if source == "day" => crate::loss::RELEASED_THRESHOLD_NIGHT,
            Task::Uda { source, .. } if source == "dry" => crate::loss::RELEASED_THRESHOLD_RAIN,
            _ => crate::loss::RELEASED_THRESHOLD,
        };
        TrainSettings {
            lambda_evidential: LAMBDA_EVIDENTIAL_RELEASED,
            lambda_evidential_target: Some(LAMBDA_EVIDENTIAL_TARGET_RELEASED),
            released_threshold,
            lr: PolyLr { min_lr: 0.0, ..paper.lr },
            ema: EmaSchedule::Released,
            consistency: ConsistencySchedule::Released,
            stream_split: STREAM_SPLIT_RELEASED,
            raster: RasterRule::Release,
            pv_dice: PvDice::Released,
            pv_labels: PvLabelSource::San,
            temporal_loss: TemporalLoss::Released,
            stream_align: StreamAlign::Released,
            depth_loss: DEPTH_LOSS_RELEASED,
            feature_consistency: FEATURE_CONSISTENCY_RELEASED,
            teacher_view: TeacherView::Squashed,
            eval_view: EvalView::Released,
            camera_pose: CameraPose::Calibration,
            model: ModelConfig { pv_decoder: PvDecoder::Erfnet, gru_init: GruInit::Kaiming, ..paper.model },
            ..paper
        }
    }

    /// The settings of `recipe` for a task.
    pub fn for_recipe(recipe: Recipe, dataroot: PathBuf, version: String, task: Task) -> Self {
        match recipe {
            Recipe::Paper => Self::paper(dataroot, version, task),
            Recipe::Released => Self::released(dataroot, version, task),
        }
    }

    /// Checks the settings that do not fit together or lie outside their range, before any
    /// data is opened; the message names the setting.
    pub fn validate(&self) -> Result<(), String> {
        let weight = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(format!("{name} = {v} must be finite and >= 0")) }
        };
        let unit = |name: &str, v: f64| {
            if (0.0..=1.0).contains(&v) { Ok(()) } else { Err(format!("{name} = {v} must lie in [0, 1]")) }
        };
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 { Ok(()) } else { Err(format!("{name} = {v} must be finite and > 0")) }
        };
        let at_most = |name: &str, v: f64, max: f64| {
            if v <= max { Ok(()) } else { Err(format!("{name} = {v} must be at most {max}")) }
        };
        unit("--min-r", self.min_r)?;
        positive("--r-min", self.r_min)?;
        at_most("--r-min", self.r_min, 1.0)?;
        unit("--released-threshold", self.released_threshold)?;
        unit("--ema-momentum", self.ema_momentum)?;
        positive("--lr", self.lr.lr)?;
        at_most("--lr", self.lr.lr, MAX_LR)?;
        weight("--min-lr", self.lr.min_lr)?;
        at_most("--min-lr", self.lr.min_lr, MAX_LR)?;
        // Power 0 is a constant learning rate.
        weight("--lr-power", self.lr.power)?;
        at_most("--lr-power", self.lr.power, MAX_LR_POWER)?;
        unit("--weight-decay", self.adamw.weight_decay)?;
        let crate::optim::AdamWConfig { beta1, beta2, eps, .. } = self.adamw;
        if !((0.0..1.0).contains(&beta1) && (0.0..1.0).contains(&beta2)) {
            return Err(format!("AdamW betas ({beta1}, {beta2}) must lie in [0, 1)"));
        }
        positive("AdamW eps", eps)?;
        at_most("AdamW eps", eps, 1.0)?;
        positive("--grad-clip", self.grad_clip)?;
        for (name, v) in [
            ("--beta-max", self.beta_max),
            ("--depth-loss", self.depth_loss),
            ("--feature-consistency", self.feature_consistency),
            ("--lambda-pv", self.lambda_pv),
            ("--lambda-temporal", self.lambda_temporal),
            ("--lambda-evidential", self.lambda_evidential),
        ]
        .into_iter()
        .chain(self.lambda_evidential_target.map(|w| ("--lambda-evidential-target", w)))
        {
            weight(name, v)?;
            at_most(name, v, MAX_LOSS_WEIGHT)?;
        }
        let (metres, degrees) = self.realign_max_sigma;
        weight("--realign-max-sigma metres", metres)?;
        weight("--realign-max-sigma degrees", degrees)?;
        if let Some(n) = self.iterations.filter(|&n| n > MAX_ITERATIONS) {
            return Err(format!("--iterations {n} must be at most {MAX_ITERATIONS}"));
        }
        // A run of no step would write an untrained checkpoint and call it done.
        if self.iterations == Some(0) || (self.iterations.is_none() && self.epochs == 0) {
            return Err("--iterations 0 (or --epochs 0) trains nothing; for an untrained checkpoint, use --stop-at 0"
                .to_owned());
        }
        for (name, n) in [("--epochs", self.epochs), ("--random-epochs", self.random_epochs)] {
            if n > MAX_ITERATIONS {
                return Err(format!("{name} {n} must be at most {MAX_ITERATIONS}"));
            }
        }
        self.reference_settings().check().map_err(|e| format!("the model's label grid: {e}"))?;
        if let Some(augment) = &self.augment {
            augment.check()?;
        }
        if self.sync_bn && self.model.frozen_bn {
            return Err(
                "--sync-bn with --freeze-bn: frozen BatchNorm uses no batch statistics to synchronise".to_owned()
            );
        }
        if !(1..=MAX_BATCH).contains(&self.batch) {
            return Err(format!("--batch {} must lie in 1..={MAX_BATCH}", self.batch));
        }
        if self.target_batch > MAX_BATCH {
            return Err(format!("--target-batch {} must be at most {MAX_BATCH}", self.target_batch));
        }
        if self.world_size == 0 || self.world_size > nrseg_dist::env::MAX_WORLD_SIZE {
            return Err(format!("world_size {} must lie in 1..={}", self.world_size, nrseg_dist::env::MAX_WORLD_SIZE));
        }
        if !(1..=MAX_STREAM_SPLIT).contains(&self.stream_split) {
            return Err(format!("--stream-split {} must lie in 1..={MAX_STREAM_SPLIT}", self.stream_split));
        }
        if !(1..=MAX_LIDAR_SWEEPS).contains(&self.lidar_sweeps) {
            return Err(format!("--lidar-sweeps {} must lie in 1..={MAX_LIDAR_SWEEPS}", self.lidar_sweeps));
        }
        if self.dice_reduction == DiceReduction::Batch && !matches!(self.dice, DiceMode::Released | DiceMode::Plain) {
            return Err(format!(
                "--dice-reduction batch pools the batch into one ratio per class, so --dice {:?} (a per-sample \
                 ratio divided by R) has nothing to divide; use --dice released or plain",
                self.dice
            ));
        }
        if self.pv_labels.needs_masks() && self.model.pv_head && self.pv_masks.is_none() {
            return Err(format!(
                "--pv-labels {} reads every image's segmenter map: give --pv-masks TEMPLATE",
                self.pv_labels.name()
            ));
        }
        Ok(())
    }

    /// Labelled frames per step over all ranks: `world_size x batch`.
    pub fn global_batch(&self) -> usize {
        self.world_size * self.batch
    }

    /// Target frames per step over all ranks: `world_size x target_batch`.
    pub fn global_target_batch(&self) -> usize {
        self.world_size * self.target_batch
    }

    /// Each rank's labelled and target batch when `world` ranks train the run: the global
    /// batches split evenly, so a run resumed with another world size goes on with the same
    /// global batch, data order and schedules. A global batch that `world` does not divide is
    /// refused, naming the world sizes that would do.
    ///
    /// ```
    /// use std::path::PathBuf;
    /// use nrseg::settings::TrainSettings;
    /// use nrseg::data::splits::Task;
    /// let task = Task::Supervised { train_split: "train".into(), eval_split: "val".into() };
    /// let mut s = TrainSettings::paper(PathBuf::from("/d"), "v1.0-mini".into(), task);
    /// (s.batch, s.target_batch, s.world_size) = (3, 3, 4); // started as 4 ranks x 3 frames
    /// assert_eq!(s.per_rank_batches(4), Ok((3, 3)));
    /// assert_eq!(s.per_rank_batches(2), Ok((6, 6)));
    /// assert!(s.per_rank_batches(8).unwrap_err().contains("1, 2, 3, 4, 6 or 12"));
    /// ```
    pub fn per_rank_batches(&self, world: usize) -> Result<(usize, usize), String> {
        // The target batch counts only where a teacher reads target frames.
        let target = if self.task.uses_teacher() { self.global_target_batch() } else { 0 };
        let global = self.global_batch();
        if world > 0 && global.is_multiple_of(world) && target.is_multiple_of(world) {
            return Ok((global / world, self.global_target_batch() / world));
        }
        let fits: Vec<String> = (1..=global)
            .filter(|&n| global.is_multiple_of(n) && target.is_multiple_of(n))
            .map(|n| n.to_string())
            .collect();
        let fits = match fits.split_last() {
            Some((last, [])) => last.clone(),
            Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
            None => "none".to_owned(),
        };
        let what = if target > 0 {
            format!(
                "{global} labelled and {target} target frames ({} ranks x --batch {}, --target-batch {})",
                self.world_size, self.batch, self.target_batch
            )
        } else {
            format!("{global} frames ({} ranks x --batch {})", self.world_size, self.batch)
        };
        Err(format!("this run's global batch is {what}; {world} ranks cannot split it evenly: run it on {fits} ranks"))
    }

    /// The BEV Dice loss of the settings.
    pub fn dice_loss(&self) -> Result<DiceLoss, LossError> {
        let weighting = match self.dice {
            DiceMode::Paper => DiceWeighting::Paper,
            DiceMode::PaperHinge => DiceWeighting::PaperHinge,
            DiceMode::Released => DiceWeighting::Released { threshold: self.released_threshold },
            DiceMode::M1 => DiceWeighting::M1,
            DiceMode::M2 => DiceWeighting::M2,
            DiceMode::Plain => DiceWeighting::Plain,
        };
        DiceLoss::new(weighting)?.with_reduction(self.dice_reduction).with_r_min(self.r_min)
    }

    /// The weight of `Loss_e^t` inside `β (...)`.
    pub fn target_evidential_weight(&self) -> f64 {
        self.lambda_evidential_target.unwrap_or(self.lambda_evidential)
    }

    /// The reference settings (BEV grid and drivable definition) the labels come from.
    pub fn reference_settings(&self) -> ReferenceSettings {
        ReferenceSettings {
            bev: LabelSettings {
                grid: self.model.voxels.grid,
                drivable: self.drivable,
                raster: self.raster,
                ..LabelSettings::default()
            },
            ..ReferenceSettings::default()
        }
    }

    /// The perspective labels' stride when the model has a perspective head: the camera
    /// feature stride for the convolutional head, 1 (the input resolution) for the ERFNet
    /// decoder.
    pub fn pv_stride(&self) -> Option<u32> {
        self.model.pv_head.then_some(self.model.pv_output_stride() as u32)
    }

    /// The network input size `(W, H)`.
    pub fn input_size(&self) -> (u32, u32) {
        (self.model.image_size.1 as u32, self.model.image_size.0 as u32)
    }

    /// The views of the run's data: its augmentation and its teacher and evaluation views.
    pub fn views(&self) -> Views {
        Views { augment: self.augment.unwrap_or_default(), teacher: self.teacher_view, eval: self.eval_view }
    }

    /// The run's synthetic frames: the manifests' sets, the Mix set with `--mix`, then
    /// `--synthetic-frames` of them.
    pub fn synthetic_pool(&self, index: &NuScenesIndex) -> Result<SyntheticSet, DataError> {
        let options = LoadOptions {
            min_r: self.min_r,
            realign: self.realign,
            max_sigma: self.realign_max_sigma,
            allow_invalid: self.allow_invalid,
            rebase: self.rebase.clone(),
        };
        let mut synthetic = SyntheticSet::load(&self.manifests, &options, index)?;
        if self.realign {
            let moved = synthetic.realigned_renderings();
            tracing::info!(
                "--realign: {moved} of {} synthetic frames train on labels moved along the determined axes of \
                 their drift estimate (sigma at most {} m, {} deg), weighted by r_aligned_cv; the rest (no \
                 estimate, or none determined) on their labels as annotated",
                synthetic.frames.len(),
                self.realign_max_sigma.0,
                self.realign_max_sigma.1
            );
        }
        if self.mix {
            synthetic = synthetic.with_mix();
        }
        if let Some(n) = self.synthetic_frames {
            synthetic = synthetic.subsample(n, self.seed)?;
        }
        Ok(synthetic)
    }
}
