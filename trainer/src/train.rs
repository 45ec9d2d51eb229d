//! The training loop (the paper's "The Overall Loss"), per iteration `it` of `I`:
//!
//! ```text
//! Loss_s = Loss_gt(P_m, L; R) + λ1 Loss_pv^s + λ2 Loss_tr^s + λ3 Loss_e^s(D_d, L; λ_k)   labelled frames
//! Loss_t = β(it) (Loss_pl + λ3 Loss_e^t) + λ1 Loss_pv^t + λ2 Loss_tr^t                   unlabelled target frames
//! Loss_pl  = mean (σ(D_m^student) - σ(D_m^teacher))^2               over [B, C, X, Y]
//! Loss_e^t = mean (p_e^student - p_e^teacher)^2,  p_e = α_j / S_m   per HLSE cluster, in class order
//! ```
//!
//! `Loss_gt` is [`crate::loss::DiceLoss`] with `--dice` (released by default), `Loss_e` is
//! [`crate::loss::HlseLoss`] (with the released synthetic weight `w(R)` on each sample under
//! `--dice released`). [`Recipe`] picks the paper's or the release's constants as a whole
//! (`docs/training.md` lists which source each default follows). The student sees the
//! augmented images of both; the teacher, an EMA of the student ([`crate::teacher`]), sees
//! the target frames' evaluation view in evaluation mode and gives no gradient. Source and
//! target frames go through the student in two forward passes, as in the release's
//! `train_UDA.py` (each domain's BatchNorm batch statistics are its own). Then: backward,
//! gradient-norm clipping, AdamW at
//! the PolyLR rate, the teacher's EMA step. `supervised` has no target frames and no teacher.
//!
//! Every term can be switched off, and a term that is off is `null` in the log:
//! - `Loss_pv` (Dice of the perspective head, `λ1 = 0.5`) needs `--pv`. Its labels are the
//!   projected BEV labels of labelled frames, or Mask2Former masks of real images where
//!   `--pv-masks` finds them ([`crate::data::perspective`]). `Loss_pv^t` needs the masks: the
//!   target frames' BEV labels are not used, so without a mask a target camera has no label.
//! - `Loss_tr` (the masked L1 alignment loss of [`crate::model::temporal`] between the aligned
//!   previous fused feature and the current splat, `λ2 = 0.1`) needs
//!   `--stream` (streaming fusion; batches from [`crate::data::stream`]); `λ2 = 0` drops it.
//! - `Loss_e` (and `Loss_e^t`) with `λ3 = 0` (`--no-bidpp`): the Dirichlet head is not trained.
//!
//! Streaming: each slot of the batch is a stream; the student keeps the fused BEV features of
//! every slot (source and target) between iterations, the teacher its own for the
//! target slots ([`crate::model::temporal::StreamMemory`]). The memory is not checkpointed: a
//! resumed streaming run starts its streams afresh (one reset per slot).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use nrseg_schemas::nuscenes::index::NuScenesIndex;
use nrseg_schemas::splits::SplitsFile;
use pgcm::bev::{DrivableSource, LabelSettings, RasterRule};
use pgcm::reference::{Reference, ReferenceSettings};
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::LossError;
use crate::checkpoint::{self, CheckpointError, CheckpointMeta};
use crate::data::augment::AugmentSettings;
use crate::data::loader::{HostBatch, Loader};
use crate::data::manifest::{Dropped, LoadOptions, REALIGN_MAX_SIGMA, SyntheticSet};

/// The serde default of [`TrainSettings::realign_max_sigma`] (settings saved before it).
fn realign_max_sigma() -> (f64, f64) {
    REALIGN_MAX_SIGMA
}
use crate::data::rng::Rng;
use crate::data::sampler::{Phased, Planner, TrainSampler};
use crate::data::splits::{Overlap, Protocol, SceneLists, Task, accept_overlap};
use crate::data::stream::{StreamSampler, source_runs};
use crate::data::{DataError, Dataset, ImageChoice};
use crate::hlse::ClusterConfig;
use crate::log::{IterationLog, Progress, SourceFrameLog, TrainLog};
use crate::loss::{DiceLoss, DiceReduction, DiceWeighting, EdlReduction, HlseLoss, KlAnnealing};
use crate::model::pretrained::{PretrainedReport, load_pretrained};
use crate::model::temporal::{StreamFrame, StreamMemory, alignment_loss};
use crate::model::{CameraBatch, Lss, ModelConfig, ModelError, parameter_count};
use crate::optim::{AdamW, AdamWConfig, OptimStateError};
use crate::schedule::{ConsistencySchedule, EmaSchedule, PolyLr};
use crate::teacher::{TeacherMismatch, ema_update, init_teacher};

/// Errors of a training or evaluation run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Data, splits, manifests, leakage.
    #[error(transparent)]
    Data(#[from] DataError),
    /// The model could not be built or initialised.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A loss refused its inputs.
    #[error(transparent)]
    Loss(#[from] LossError),
    /// Checkpoint or log files.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// Teacher and student do not match.
    #[error(transparent)]
    Teacher(#[from] TeacherMismatch),
    /// The optimiser state does not fit.
    #[error(transparent)]
    Optim(#[from] OptimStateError),
    /// The splits file could not be read.
    #[error(transparent)]
    Splits(#[from] nrseg_schemas::splits::SplitsError),
    /// A setting that cannot be used.
    #[error("{0}")]
    Setting(String),
    /// libtorch refused an operation on the batch's tensors.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The loss became NaN or infinite.
    #[error("the loss is not finite at iteration {iteration}: {loss}")]
    NonFinite {
        /// The iteration.
        iteration: u64,
        /// The value.
        loss: f64,
    },
}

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
    /// The released `train_UDA.py`: PolyLR to 0, the released `β` ramp over 0.7 x the labelled
    /// samples, EMA `min(1 - 1 / (it + 1), 0.999)`, the evidential loss times 0.5.
    Released,
}

/// `λ3` of the paper.
pub const LAMBDA_EVIDENTIAL_PAPER: f64 = 1.0;
/// The released trainer's evidential weight (`loss_e * 0.5`).
pub const LAMBDA_EVIDENTIAL_RELEASED: f64 = 0.5;
/// The paper's final PolyLR rate.
pub const MIN_LR_PAPER: f64 = 1e-5;

/// Everything that defines a run; stored in every checkpoint, so `--resume` needs nothing else.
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
    /// `λ1`, the perspective-view loss weight (0.5), used when the model has its head.
    #[serde(default = "default_lambda_pv")]
    pub lambda_pv: f64,
    /// Template of precomputed Mask2Former trainId maps (`crate::data::perspective`): of the
    /// real images under `projected` perspective labels, of every image under `masks`.
    #[serde(default)]
    pub pv_masks: Option<String>,
    /// The perspective head's label set (`--pv-labels`).
    #[serde(default)]
    pub pv_labels: crate::data::perspective::PvLabelSource,
    /// `λ2`, the temporal alignment loss weight (0.1), used by streaming models.
    #[serde(default = "default_lambda_temporal")]
    pub lambda_temporal: f64,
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
    /// Labelled frames per batch.
    pub batch: usize,
    /// Unlabelled target frames per batch (mean-teacher tasks).
    pub target_batch: usize,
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
}

fn centre_rule() -> RasterRule {
    RasterRule::Centre
}

/// Epochs of random sampling before streaming starts (`train_UDA.py`'s `num_iters_to_seq`; the
/// release sets 2 for dry -> rain).
pub const RANDOM_EPOCHS: u64 = 1;
fn legacy_dice_reduction() -> DiceReduction {
    DiceReduction::Pooled
}

fn default_lambda_pv() -> f64 {
    0.5
}

fn default_lambda_temporal() -> f64 {
    0.1
}

impl TrainSettings {
    /// The paper's settings for a task (batch 12, EfficientNet-B0, 128 x 352, lr 3e-3 PolyLR to
    /// 1e-5, momentum 0.99, `β` to 0.1 by half-way, `λ3 = 1`, 30 epochs, the released
    /// augmentation).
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
            drivable: DrivableSource::default(),
            raster: RasterRule::default(),
            dice: DiceMode::Released,
            dice_reduction: DiceReduction::default(),
            edl_reduction: EdlReduction::default(),
            released_threshold: crate::loss::RELEASED_THRESHOLD,
            r_min: crate::loss::DEFAULT_R_MIN,
            lambda_evidential: LAMBDA_EVIDENTIAL_PAPER,
            lambda_pv: default_lambda_pv(),
            pv_masks: None,
            pv_labels: crate::data::perspective::PvLabelSource::default(),
            lambda_temporal: default_lambda_temporal(),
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
            seed: 0,
            lr: PolyLr { lr: 3e-3, min_lr: MIN_LR_PAPER, power: 0.9 },
            adamw: AdamWConfig::default(),
            grad_clip: 5.0,
            ema: EmaSchedule::Fixed,
            ema_momentum: 0.99,
            consistency: ConsistencySchedule::Paper,
            beta_max: 0.1,
            checkpoint_every: 0,
        }
    }

    /// The release's settings for a task: [`TrainSettings::paper`] with the released schedules
    /// and weights of [`Recipe::Released`].
    pub fn released(dataroot: PathBuf, version: String, task: Task) -> Self {
        let paper = Self::paper(dataroot, version, task);
        TrainSettings {
            lambda_evidential: LAMBDA_EVIDENTIAL_RELEASED,
            lr: PolyLr { min_lr: 0.0, ..paper.lr },
            ema: EmaSchedule::Released,
            consistency: ConsistencySchedule::Released,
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

    fn dice_loss(&self) -> Result<DiceLoss, LossError> {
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

    /// The perspective labels' stride (the camera feature stride) when the model has a
    /// perspective head.
    pub fn pv_stride(&self) -> Option<u32> {
        self.model.pv_head.then_some(self.model.downsample as u32)
    }

    /// The network input size `(W, H)`.
    pub fn input_size(&self) -> (u32, u32) {
        (self.model.image_size.1 as u32, self.model.image_size.0 as u32)
    }
}

/// How a run executes; not part of its definition (a resumed run may change these).
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Where the model runs.
    pub device: Device,
    /// The run directory (checkpoints, `train.jsonl`, `run.json`, `summary.json`).
    pub out: PathBuf,
    /// Loader worker threads.
    pub workers: usize,
    /// Batches each worker prepares ahead.
    pub prefetch: usize,
    /// Stop (with a checkpoint) after this many iterations, keeping the full run's schedules.
    pub stop_at: Option<u64>,
    /// No progress output.
    pub quiet: bool,
}

/// What a run did, written to `<run>/summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The first iteration of this process (0, or the resumed checkpoint's).
    pub start_iteration: u64,
    /// Iterations completed at the end of this process.
    pub end_iteration: u64,
    /// The run's total iterations.
    pub total_iterations: u64,
    /// Iterations per epoch of the labelled pool.
    pub iterations_per_epoch: u64,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// Labelled real frames.
    pub real_frames: usize,
    /// Synthetic frames, all sets together.
    pub synthetic_frames: usize,
    /// The worlds, in manifest order.
    pub worlds: Vec<String>,
    /// Frames and streams of each set: `real`, each world's, `mix`.
    pub sets: Vec<SetSummary>,
    /// Iterations of random sampling before streaming starts (`--random-epochs`).
    pub random_iterations: u64,
    /// Manifest rows not used.
    pub synthetic_dropped: Dropped,
    /// `--realign`: synthetic renderings on labels moved by their drift estimate (the others
    /// had none); `None` without `--realign`.
    pub synthetic_realigned: Option<usize>,
    /// Unlabelled target frames.
    pub target_frames: usize,
    /// The evaluation split.
    pub eval_split: String,
    /// Scenes assigned by the rule-based fallback.
    pub unlisted_scenes: Vec<String>,
    /// Evaluation scenes that synthetic frames come from (`--protocol paper` or
    /// `--allow-leakage`).
    pub leaked_scenes: Vec<String>,
    /// How many synthetic frames come from them.
    pub synthetic_frames_from_eval_scenes: usize,
    /// The pretrained weights' report.
    pub pretrained: Option<PretrainedReport>,
    /// Trainable parameters of the student.
    pub parameters: i64,
    /// The loss of the first and the last iteration of this process.
    pub first_loss: Option<f64>,
    /// See `first_loss`.
    pub last_loss: Option<f64>,
    /// Mean seconds per iteration waiting for data.
    pub data_seconds_per_iteration: f64,
    /// Mean seconds per iteration a worker spent preparing a batch.
    pub prepare_seconds_per_iteration: f64,
    /// Mean seconds per iteration of compute.
    pub compute_seconds_per_iteration: f64,
    /// Wall-clock seconds of this process's run.
    pub seconds: f64,
}

/// The student and, for mean-teacher tasks, the teacher.
struct Networks {
    student_vs: VarStore,
    student: Lss,
    teacher: Option<(VarStore, Lss)>,
}

impl Networks {
    fn new(config: &ModelConfig, device: Device, with_teacher: bool) -> Result<Self, ModelError> {
        let student_vs = VarStore::new(device);
        let student = Lss::new(&student_vs.root(), config)?;
        let teacher = if with_teacher {
            let vs = VarStore::new(device);
            let net = Lss::new(&vs.root(), config)?;
            Some((vs, net))
        } else {
            None
        };
        Ok(Networks { student_vs, student, teacher })
    }

    fn tensors(&self, optimizer: &AdamW) -> Vec<(String, Tensor)> {
        let mut out = checkpoint::named(&self.student_vs, "student");
        if let Some((vs, _)) = &self.teacher {
            out.extend(checkpoint::named(vs, "teacher"));
        }
        out.extend(optimizer.state());
        out
    }
}

/// The dataset side of a run: reference, synthetic frames, task frames, the sampler.
struct RunData {
    dataset: Arc<Dataset>,
    sampler: Arc<dyn Planner>,
    per_epoch: u64,
    /// Iterations of random sampling before the streams start.
    random_iterations: u64,
    /// Labelled training samples (real and synthetic frames), the released `β` ramp's unit.
    labelled: u64,
    real_frames: usize,
    target_frames: usize,
    eval_split: String,
    unlisted: Vec<String>,
    overlap: Overlap,
    sets: Vec<SetSummary>,
}

/// Frames and streams (runs of consecutive samples) of one training set.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SetSummary {
    /// `real`, a world's label or `mix`.
    pub name: String,
    /// Labelled frames.
    pub frames: usize,
    /// Runs of consecutive samples, the streams of a streaming run.
    pub streams: usize,
}

/// The run's synthetic frames: the manifests' sets, the Mix set with `--mix`, then
/// `--synthetic-frames` of them.
pub fn synthetic_pool(settings: &TrainSettings, index: &NuScenesIndex) -> Result<SyntheticSet, DataError> {
    let options = LoadOptions {
        min_r: settings.min_r,
        realign: settings.realign,
        max_sigma: settings.realign_max_sigma,
        allow_invalid: settings.allow_invalid,
        rebase: settings.rebase.clone(),
    };
    let mut synthetic = SyntheticSet::load(&settings.manifests, &options, index)?;
    if settings.realign {
        let moved = synthetic.realigned_renderings();
        tracing::info!(
            "--realign: {moved} of {} synthetic frames train on labels moved along the determined axes of their \
             drift estimate (sigma at most {} m, {} deg), weighted by r_aligned_cv; the rest (no estimate, or none \
             determined) on their labels as annotated",
            synthetic.frames.len(),
            settings.realign_max_sigma.0,
            settings.realign_max_sigma.1
        );
    }
    if settings.mix {
        synthetic = synthetic.with_mix();
    }
    if let Some(n) = settings.synthetic_frames {
        synthetic = synthetic.subsample(n, settings.seed)?;
    }
    Ok(synthetic)
}

fn open_data(settings: &TrainSettings) -> Result<RunData, TrainError> {
    let reference = Reference::open(&settings.dataroot, &settings.version, settings.reference_settings())
        .map_err(DataError::from)?;
    let splits = SplitsFile::for_dataset(&settings.dataroot, settings.splits_file.as_deref())?;
    let lists = SceneLists::new(&splits, &reference.index)?;
    let frames = lists.task_frames(&settings.task, settings.seed)?;
    let unlisted = lists.unlisted().into_iter().map(str::to_owned).collect();
    let synthetic = synthetic_pool(settings, &reference.index)?;
    let val_scenes = lists.scenes("val").unwrap_or_default();
    let eval = (frames.eval_split.as_str(), frames.eval_scenes.as_slice());
    let overlap = accept_overlap(&synthetic, settings.protocol, settings.allow_leakage, eval, &val_scenes)?;
    if overlap.frames > 0 {
        tracing::warn!(
            "{} synthetic frames come from evaluation scenes {} ({:?} protocol)",
            overlap.frames,
            overlap.scenes.join(", "),
            settings.protocol
        );
    }
    let (_, streams) = source_runs(&reference.index, &frames.source, &synthetic)?;
    let mut sets = vec![SetSummary { name: "real".to_owned(), frames: frames.source.len(), streams: streams[0] }];
    for (set, &n) in streams.iter().skip(1).enumerate() {
        sets.push(SetSummary { name: synthetic.set_label(set), frames: synthetic.set_frames(set).count(), streams: n });
    }
    let labelled = (frames.source.len() + synthetic.frames.len()) as u64;
    let target_batch = if settings.task.uses_teacher() { settings.target_batch } else { 0 };
    let augment = settings.augment.is_some();
    let random =
        TrainSampler::new(settings.seed, settings.batch, target_batch, &frames.source, &synthetic, &frames.target)?
            .with_augmentation(augment);
    let (sampler, per_epoch, random_iterations): (Arc<dyn Planner>, u64, u64) = if settings.model.temporal {
        let s = StreamSampler::new(
            settings.seed,
            (settings.batch, target_batch),
            &reference.index,
            &frames.source,
            &synthetic,
            &frames.target,
        )?
        .with_augmentation(augment);
        let per_epoch = s.steps_per_epoch();
        let switch = settings.random_epochs * random.steps_per_epoch();
        (Arc::new(Phased::new(Arc::new(random), Arc::new(s), switch)), per_epoch, switch)
    } else {
        let per_epoch = random.steps_per_epoch();
        (Arc::new(random), per_epoch, 0)
    };
    let dataset = Arc::new(Dataset {
        reference,
        synthetic,
        input_size: settings.input_size(),
        pv_stride: settings.pv_stride(),
        pv_masks: settings.pv_masks.clone(),
        pv_labels: settings.pv_labels,
        augment: settings.augment.unwrap_or_default(),
    });
    Ok(RunData {
        dataset,
        sampler,
        per_epoch,
        random_iterations,
        labelled,
        real_frames: frames.source.len(),
        target_frames: frames.target.len(),
        eval_split: frames.eval_split,
        unlisted,
        overlap,
        sets,
    })
}

/// The `Rng::derive` stream of libtorch's per-iteration seed (drop-connect masks).
const TORCH_STREAM: u64 = 21;

/// The losses of one step, as scalars.
struct StepOutput {
    loss: f64,
    dice: f64,
    ml: Option<f64>,
    kl: Option<f64>,
    pl: Option<f64>,
    e_t: Option<f64>,
    pv: Option<f64>,
    pv_target: Option<f64>,
    temporal: Option<f64>,
    temporal_target: Option<f64>,
    resets: usize,
    grad_norm: f64,
}

/// The schedules' values at one iteration.
struct StepSchedule {
    lr: f64,
    kl_weight: f64,
    beta: f64,
    /// Whether `Loss_tr` is on (off during the random epochs before streaming).
    temporal: bool,
}

/// Runs (or resumes) training; see the module docs for the loop.
pub fn train(
    settings: &TrainSettings,
    options: &RunOptions,
    resume: Option<&Path>,
) -> Result<TrainSummary, TrainError> {
    let started = Instant::now();
    settings.model.validate()?;
    tch::manual_seed(settings.seed as i64);
    let data = open_data(settings)?;
    let per_epoch = data.per_epoch;
    let total = settings.iterations.unwrap_or(settings.epochs * per_epoch);
    let device = options.device;
    let mut nets = Networks::new(&settings.model, device, settings.task.uses_teacher())?;
    let pretrained = match (&settings.pretrained, resume) {
        (Some(path), None) => {
            let report = load_pretrained(&nets.student_vs, path)?;
            report.check(settings.pretrained_partial)?;
            Some(report)
        }
        (None, None) => {
            tracing::warn!(
                "no --pretrained: the image trunk starts from random weights, not ImageNet as in LSS and the \
                 paper; convert efficientnet_pytorch's B0 checkpoint with scripts/convert_efficientnet.py (README)"
            );
            None
        }
        (_, Some(_)) => None,
    };
    if let Some((vs, _)) = &mut nets.teacher {
        init_teacher(vs, &nets.student_vs)?;
    }
    let mut optimizer = AdamW::new(&nets.student_vs, settings.adamw);
    let start = match resume {
        None => 0,
        Some(path) => {
            let (meta, tensors) = checkpoint::load(path)?;
            checkpoint::restore(&nets.student_vs, &tensors, "student", path)?;
            if let Some((vs, _)) = &nets.teacher {
                checkpoint::restore(vs, &tensors, "teacher", path)?;
            }
            optimizer.load_state(&tensors, meta.optimizer_steps)?;
            meta.iteration
        }
    };
    let stop = options.stop_at.map_or(total, |s| s.min(total)).max(start);
    std::fs::create_dir_all(&options.out)
        .map_err(|source| CheckpointError::Io { path: options.out.clone(), source })?;
    let mut log = TrainLog::open(&options.out, start)?;
    let mut summary = TrainSummary {
        run_dir: options.out.clone(),
        start_iteration: start,
        end_iteration: start,
        total_iterations: total,
        iterations_per_epoch: per_epoch,
        checkpoint: None,
        real_frames: data.real_frames,
        synthetic_frames: data.dataset.synthetic.frames.len(),
        worlds: data.dataset.synthetic.worlds.iter().map(crate::data::manifest::SyntheticWorld::label).collect(),
        sets: data.sets.clone(),
        random_iterations: data.random_iterations,
        synthetic_dropped: data.dataset.synthetic.dropped,
        synthetic_realigned: settings.realign.then(|| data.dataset.synthetic.realigned_renderings()),
        target_frames: data.target_frames,
        eval_split: data.eval_split.clone(),
        unlisted_scenes: data.unlisted.clone(),
        leaked_scenes: data.overlap.scenes.clone(),
        synthetic_frames_from_eval_scenes: data.overlap.frames,
        pretrained,
        parameters: parameter_count(&nets.student_vs),
        first_loss: None,
        last_loss: None,
        data_seconds_per_iteration: 0.0,
        prepare_seconds_per_iteration: 0.0,
        compute_seconds_per_iteration: 0.0,
        seconds: 0.0,
    };
    let run_json = serde_json::json!({ "settings": settings, "summary_at_start": &summary });
    checkpoint::atomic_write(
        &options.out.join("run.json"),
        &serde_json::to_vec_pretty(&run_json).expect("serialisable"),
    )?;

    let losses = Losses {
        dice: settings.dice_loss()?,
        hlse: HlseLoss::new(settings.clusters.clone()).with_reduction(settings.edl_reduction),
        // The BEV Dice's weighting of R (a real frame, R = 1, gets plain Dice from each),
        // pooled over a camera's classes.
        pv: settings.dice_loss()?.with_reduction(DiceReduction::Pooled),
    };
    let anneal = KlAnnealing::new(settings.kl_anneal_iterations.unwrap_or(total));
    let dataset = Arc::clone(&data.dataset);
    let loader = Loader::start(&data.dataset, &data.sampler, start..stop, options.workers, options.prefetch)?;
    let mut memory = Memories::default();
    let mut progress = Progress::new(options.quiet, start, total);
    let (mut data_s, mut prepare_s, mut compute_s) = (0.0, 0.0, 0.0);
    let mut wait = Instant::now();
    for (it, batch) in (start..stop).zip(loader) {
        let batch = batch?;
        let waited = wait.elapsed().as_secs_f64();
        let t0 = Instant::now();
        // libtorch's generator (drop-connect) is seeded per iteration, so a resumed run draws
        // the same masks as an uninterrupted one.
        tch::manual_seed(Rng::derive(settings.seed, &[TORCH_STREAM, it]).next_u64() as i64);
        let schedule = StepSchedule {
            lr: settings.lr.at(it, total),
            kl_weight: anneal.weight(it),
            beta: settings.consistency.beta(it, total, data.labelled, settings.beta_max),
            temporal: it >= data.random_iterations,
        };
        let out = step(settings, &mut nets, &mut optimizer, &losses, &mut memory, &batch, &schedule, device)?;
        if !out.loss.is_finite() {
            return Err(TrainError::NonFinite { iteration: it, loss: out.loss });
        }
        let momentum = nets.teacher.as_ref().map(|_| settings.ema.momentum(it, settings.ema_momentum));
        if let (Some((vs, _)), Some(m)) = (&nets.teacher, momentum) {
            ema_update(vs, &nets.student_vs, m)?;
        }
        let computed = t0.elapsed().as_secs_f64();
        let entry = iteration_log(it, &out, &schedule, settings, momentum, &batch, &dataset, [waited, computed]);
        log.write(&entry)?;
        progress.update(&entry);
        summary.first_loss.get_or_insert(out.loss);
        summary.last_loss = Some(out.loss);
        summary.end_iteration = it + 1;
        (data_s, prepare_s, compute_s) = (data_s + waited, prepare_s + batch.prepare_seconds, compute_s + computed);
        let done = it + 1;
        if done == stop || (settings.checkpoint_every > 0 && done % settings.checkpoint_every == 0) {
            summary.checkpoint = Some(save(settings, &options.out, &nets, &optimizer, done, total)?);
        }
        wait = Instant::now();
    }
    progress.finish();
    if stop == start {
        summary.checkpoint = Some(save(settings, &options.out, &nets, &optimizer, start, total)?);
    }
    let n = (summary.end_iteration - start).max(1) as f64;
    summary.data_seconds_per_iteration = data_s / n;
    summary.prepare_seconds_per_iteration = prepare_s / n;
    summary.compute_seconds_per_iteration = compute_s / n;
    summary.seconds = started.elapsed().as_secs_f64();
    checkpoint::atomic_write(
        &options.out.join("summary.json"),
        &serde_json::to_vec_pretty(&summary).expect("serialisable"),
    )?;
    Ok(summary)
}

fn save(
    settings: &TrainSettings,
    dir: &Path,
    nets: &Networks,
    optimizer: &AdamW,
    iteration: u64,
    total: u64,
) -> Result<PathBuf, TrainError> {
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT,
        iteration,
        total_iterations: total,
        optimizer_steps: optimizer.steps(),
        data_cursor: iteration,
        seed: settings.seed,
        teacher: nets.teacher.is_some(),
        tensors: checkpoint::tensor_name(iteration),
        settings: settings.clone(),
    };
    Ok(checkpoint::save(dir, &meta, &nets.tensors(optimizer))?)
}

/// Mean squared difference, a scalar.
fn mse(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).square().mean(Kind::Float)
}

/// The streaming memories of the student's source and target slots and of the teacher's.
#[derive(Debug, Default)]
struct Memories {
    student: StreamMemory,
    student_target: StreamMemory,
    teacher: StreamMemory,
}

/// The losses a run uses.
struct Losses {
    dice: DiceLoss,
    hlse: HlseLoss,
    /// The perspective head's Dice: the BEV Dice's weighting, pooled over classes.
    pv: DiceLoss,
}

/// `Loss_pv`: Dice of the perspective probabilities against the labels (`[B, N, C, h, w]`) per
/// camera, pooled over the camera's valid classes (`valid` `[B, N, C]`; an invalid class is
/// masked out of prediction and label), averaged over the cameras with any valid class; each
/// camera weighted by its frame's `R` (`scores` `[B]`, `None`: all real) as the BEV Dice
/// weighs it. `None` when no camera has a valid class.
fn pv_loss(
    dice: &DiceLoss,
    logits: &Tensor,
    labels: &Tensor,
    valid: &Tensor,
    scores: Option<&Tensor>,
) -> Result<Option<Tensor>, LossError> {
    let s = logits.size();
    let v = valid.view([s[0] * s[1], s[2], 1, 1]);
    let flat = |t: &Tensor| t.reshape([s[0] * s[1], s[2], s[3], s[4]]) * &v;
    let per_camera_r = scores.map(|r| r.repeat_interleave_self_int(s[1], 0, None));
    let per_camera = dice.per_sample(&flat(&logits.sigmoid()), &flat(labels), per_camera_r.as_ref())?;
    let cameras = v.amax([1_i64, 2, 3].as_slice(), false);
    let n = cameras.sum(Kind::Float);
    if n.double_value(&[]) == 0.0 {
        return Ok(None);
    }
    Ok(Some((per_camera * cameras).sum(Kind::Float) / n))
}

/// Forward, losses, backward, clipping and the AdamW step for one batch.
#[allow(clippy::too_many_arguments)]
fn step(
    settings: &TrainSettings,
    nets: &mut Networks,
    optimizer: &mut AdamW,
    losses: &Losses,
    memory: &mut Memories,
    batch: &HostBatch,
    schedule: &StepSchedule,
    device: Device,
) -> Result<StepOutput, TrainError> {
    let (input, grid) = (settings.input_size(), settings.model.voxels.grid);
    let channels = settings.model.camera_channels;
    let streaming = settings.model.temporal;
    let source = batch.source_cameras(input, device)?;
    let labels = batch.labels(grid.size, device)?;
    let r = batch.scores();
    let (source_frames, target_frames) = batch.stream_frames();
    let mut resets = 0;
    let mut pass = |net: &Lss, memory: &mut StreamMemory, cameras: &CameraBatch, frames: &[StreamFrame], train| {
        let history = streaming.then(|| {
            let (h, n) = memory.history(frames, &grid, channels, device);
            resets += n;
            h
        });
        let out = if train {
            net.forward_full(cameras, history.as_ref(), true)
        } else {
            tch::no_grad(|| net.forward_full(cameras, history.as_ref(), false))
        };
        if let Some(fused) = &out.fused {
            memory.store(frames, fused);
        }
        (out, history)
    };
    let (out, history) = pass(&nets.student, &mut memory.student, &source, &source_frames, true);
    // The teacher sees the target frames' evaluation view; the student sees source and target
    // in two forward passes (the release's `train_UDA.py`), so BatchNorm normalises each
    // domain by its own batch statistics.
    let target = match (&nets.teacher, batch.target.is_empty()) {
        (Some((_, teacher)), false) => {
            let (student_view, teacher_view) = batch.target_cameras(input, device)?;
            let (teacher_out, _) = pass(teacher, &mut memory.teacher, &teacher_view, &target_frames, false);
            let (student_out, history) =
                pass(&nets.student, &mut memory.student_target, &student_view, &target_frames, true);
            Some((student_out, history, teacher_out.heads))
        }
        _ => None,
    };
    let heads = &out.heads;
    let (d_m, d_d) = (&heads.multinomial_logits, &heads.dirichlet_logits);
    let loss_gt = losses.dice.forward(&d_m.sigmoid(), &labels, Some(&r))?;
    // The terms of the loss, summed at the end (an in-place `+=` would also change the term
    // tensor it started from, which `shallow_clone` shares).
    let mut terms = vec![loss_gt.shallow_clone()];
    let evidential = if settings.lambda_evidential > 0.0 {
        let weight = losses.dice.sample_weights(&r);
        let e = losses.hlse.forward(d_d, &labels, schedule.kl_weight, weight.as_ref())?;
        terms.push(settings.lambda_evidential * &e.total);
        Some((e.ml.double_value(&[]), e.kl.double_value(&[])))
    } else {
        None
    };
    let target_out = target.as_ref().map(|(o, h, _)| (o, h));
    let (mut pv, mut pv_target) = (None, None);
    if settings.lambda_pv > 0.0 {
        let stride = settings.model.downsample as u32;
        let parts = [(false, Some(&out), &mut pv), (true, target_out.map(|(o, _)| o), &mut pv_target)];
        for (is_target, part, value) in parts {
            let (Some(logits), Some((pv_labels, valid))) =
                (part.and_then(|o| o.pv_logits.as_ref()), batch.pv_labels(is_target, input, stride, device)?)
            else {
                continue;
            };
            let scores = (!is_target).then_some(&r);
            if let Some(l) = pv_loss(&losses.pv, logits, &pv_labels, &valid, scores)? {
                terms.push(settings.lambda_pv * &l);
                *value = Some(l.double_value(&[]));
            }
        }
    }
    let (mut temporal, mut temporal_target) = (None, None);
    if schedule.temporal && settings.lambda_temporal > 0.0 {
        // `Loss_tr` per pass: the aligned previous fused feature against the current splat.
        let parts = [(Some((&out, &history)), &mut temporal), (target_out, &mut temporal_target)];
        for (part, value) in parts {
            if let Some((o, Some(h))) = part {
                let l = alignment_loss(&h.state, &o.splat, &h.mask);
                terms.push(settings.lambda_temporal * &l);
                *value = Some(l.double_value(&[]));
            }
        }
    }
    let mut target_terms = (None, None);
    if let Some((student_out, _, teacher_heads)) = &target {
        let (t_m, t_d) = (&student_out.heads.multinomial_logits, &student_out.heads.dirichlet_logits);
        let pl = mse(&t_m.sigmoid(), &teacher_heads.multinomial_logits.sigmoid());
        target_terms.0 = Some(pl.double_value(&[]));
        terms.push(schedule.beta * &pl);
        if settings.lambda_evidential > 0.0 {
            let p_student = settings.clusters.maps(t_d)?.probability;
            let p_teacher = settings.clusters.maps(&teacher_heads.dirichlet_logits)?.probability;
            let e_t = mse(&p_student, &p_teacher);
            terms.push((schedule.beta * settings.lambda_evidential) * &e_t);
            target_terms.1 = Some(e_t.double_value(&[]));
        }
    }
    let loss = Tensor::stack(&terms, 0).sum(Kind::Float);
    optimizer.zero_grad();
    loss.backward();
    let grad_norm = optimizer.clip_grad_norm(settings.grad_clip);
    optimizer.step(schedule.lr);
    Ok(StepOutput {
        loss: loss.double_value(&[]),
        dice: loss_gt.double_value(&[]),
        ml: evidential.map(|e| e.0),
        kl: evidential.map(|e| e.1),
        pl: target_terms.0,
        e_t: target_terms.1,
        pv,
        pv_target,
        temporal,
        temporal_target,
        resets,
        grad_norm,
    })
}

fn iteration_log(
    it: u64,
    out: &StepOutput,
    schedule: &StepSchedule,
    settings: &TrainSettings,
    ema_momentum: Option<f64>,
    batch: &HostBatch,
    dataset: &Dataset,
    [data_seconds, compute_seconds]: [f64; 2],
) -> IterationLog {
    let source: Vec<SourceFrameLog> = batch
        .plan
        .source
        .iter()
        .zip(&batch.source)
        .map(|(plan, frame)| SourceFrameLog {
            sample: plan.sample.to_string(),
            world: match plan.images {
                ImageChoice::Real => None,
                ImageChoice::Synthetic { .. } => frame.world.map(|w| dataset.synthetic.worlds[w].label()),
            },
            r: frame.r,
        })
        .collect();
    let synthetic: Vec<f64> = source.iter().filter(|s| s.world.is_some()).map(|s| s.r).collect();
    IterationLog {
        iteration: it,
        loss: out.loss,
        dice: out.dice,
        evidential_ml: out.ml,
        evidential_kl: out.kl,
        pl: out.pl,
        e_t: out.e_t,
        pv: out.pv,
        pv_target: out.pv_target,
        temporal: out.temporal,
        temporal_target: out.temporal_target,
        stream_resets: out.resets,
        lambda_pv: settings.lambda_pv,
        lambda_temporal: settings.lambda_temporal,
        lr: schedule.lr,
        beta: schedule.beta,
        kl_weight: schedule.kl_weight,
        lambda_evidential: settings.lambda_evidential,
        ema_momentum,
        grad_norm: out.grad_norm,
        synthetic_frames: synthetic.len(),
        real_frames: source.len() - synthetic.len(),
        target_frames: batch.target.len(),
        mean_synthetic_r: (!synthetic.is_empty()).then(|| synthetic.iter().sum::<f64>() / synthetic.len() as f64),
        source,
        data_seconds,
        prepare_seconds: batch.prepare_seconds,
        compute_seconds,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One camera whose prediction is 0.5 everywhere on a 2 x 1 map with labels `[1, 0]` in
    /// one class: pooled Dice `D = 2 * 0.5 / (1 + 1) = 0.5` (σ aside).
    fn one_camera(dice: &DiceLoss, r: Option<f64>) -> f64 {
        let logits = Tensor::zeros([1, 1, 1, 1, 2], (Kind::Float, Device::Cpu));
        let labels = Tensor::from_slice(&[1.0_f32, 0.0]).view([1, 1, 1, 1, 2]);
        let valid = Tensor::ones([1, 1, 1], (Kind::Float, Device::Cpu));
        let r = r.map(|r| Tensor::from_slice(&[r]));
        pv_loss(dice, &logits, &labels, &valid, r.as_ref()).unwrap().unwrap().double_value(&[])
    }

    #[test]
    fn the_perspective_dice_weighs_a_synthetic_frame_as_the_bev_dice_does() {
        let released = DiceLoss::new(DiceWeighting::Released { threshold: 0.85 })
            .unwrap()
            .with_reduction(DiceReduction::Pooled)
            .with_sigma(1e-9)
            .unwrap();
        let real = one_camera(&released, None);
        assert!((real - 0.5).abs() < 1e-6, "{real}");
        // w(R) = R below the threshold, 1 above it.
        assert!((one_camera(&released, Some(0.5)) - 0.25).abs() < 1e-6);
        assert!((one_camera(&released, Some(0.9)) - 0.5).abs() < 1e-6);
        // The paper's 1 - D / R.
        let paper = DiceLoss::new(DiceWeighting::Paper)
            .unwrap()
            .with_reduction(DiceReduction::Pooled)
            .with_sigma(1e-9)
            .unwrap();
        assert!((one_camera(&paper, Some(0.625)) - (1.0 - 0.5 / 0.625)).abs() < 1e-6);
    }
}
