//! The training loop: opens the data, builds the networks and the optimiser (or restores them
//! from a checkpoint), and runs one [`crate::step::step`] per iteration of `I`, then the
//! teacher's EMA step ([`crate::teacher`]), the log row ([`crate::log`]) and the checkpoints
//! ([`crate::checkpoint`]).
//!
//! What each step computes is in [`crate::step`] (the forward passes and the gradient step) and
//! [`crate::objective`] (every term of the loss, its weight and its log name); which view each
//! network sees in [`crate::data::views`]; what defines a run in [`crate::settings`]
//! ([`Recipe`] picks the paper's or the release's constants as a whole, `docs/training.md`
//! lists which source each default follows). `supervised` has no target frames and no teacher.
//!
//! Streaming: each slot of the batch is a stream; the student keeps the fused BEV features of
//! every slot (source and target) between iterations, the teacher its own for the
//! target slots ([`crate::model::temporal::StreamMemory`]). The memory is not checkpointed: a
//! resumed streaming run starts its streams afresh (one reset per slot).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use nrseg_schemas::splits::SplitsFile;
use pgcm::reference::Reference;
use serde::Serialize;
use tch::nn::VarStore;
use tch::{Device, Tensor};

pub use crate::error::TrainError;
pub use crate::settings::{
    DiceMode, LAMBDA_EVIDENTIAL_PAPER, LAMBDA_EVIDENTIAL_RELEASED, MIN_LR_PAPER, RANDOM_EPOCHS, Recipe, TrainSettings,
};

use crate::checkpoint::{self, CheckpointError, CheckpointMeta};
use crate::data::lidar::DepthTargetSettings;
use crate::data::loader::Loader;
use crate::data::manifest::Dropped;
use crate::data::rng::Rng;
use crate::data::sampler::{Phased, Planner, TrainSampler};
use crate::data::splits::{Overlap, SceneLists, accept_overlap};
use crate::data::stream::{StreamSampler, source_runs};
use crate::data::{DataError, Dataset};
use crate::log::{Progress, TrainLog};
use crate::loss::KlAnnealing;
use crate::model::pretrained::{PretrainedReport, load_pretrained};
use crate::model::{Lss, ModelConfig, ModelError, parameter_count};
use crate::objective::{Objective, StepSchedule};
use crate::optim::AdamW;
use crate::step::{Memories, StepNetworks, iteration_log, step};
use crate::teacher::{ema_update, init_teacher};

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

fn open_data(settings: &TrainSettings) -> Result<RunData, TrainError> {
    let reference = Reference::open(&settings.dataroot, &settings.version, settings.reference_settings())
        .map_err(DataError::from)?;
    let splits = SplitsFile::for_dataset(&settings.dataroot, settings.splits_file.as_deref())?;
    let lists = SceneLists::new(&splits, &reference.index)?;
    let frames = lists.task_frames(&settings.task, settings.seed)?;
    let unlisted = lists.unlisted().into_iter().map(str::to_owned).collect();
    let synthetic = settings.synthetic_pool(&reference.index)?;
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
        let s = StreamSampler::with_split(
            settings.seed,
            (settings.batch, target_batch),
            &reference.index,
            &frames.source,
            &synthetic,
            &frames.target,
            settings.stream_split,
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
        views: settings.views(),
        camera_pose: settings.camera_pose,
        depth: (settings.depth_loss > 0.0).then_some(DepthTargetSettings {
            sweeps: settings.lidar_sweeps,
            bins: settings.model.depth,
            stride: settings.model.downsample as u32,
        }),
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

/// Runs (or resumes) training; see the module docs for the loop.
pub fn train(
    settings: &TrainSettings,
    options: &RunOptions,
    resume: Option<&Path>,
) -> Result<TrainSummary, TrainError> {
    let started = Instant::now();
    settings.validate().map_err(TrainError::Setting)?;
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

    let objective = Objective::new(settings)?;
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
        let networks = StepNetworks { student: &nets.student, teacher: nets.teacher.as_ref().map(|(_, t)| t) };
        let out = step(settings, &networks, &mut optimizer, &objective, &mut memory, &batch, &schedule, device)?;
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
