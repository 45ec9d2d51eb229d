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
//!
//! Data parallel ([`crate::parallel`]): under torchrun, Slurm or `nrseg-train launch` with
//! several ranks, every rank plans the global batch (`world_size x batch`) and loads its block
//! of it, the model, the teacher (and on `--resume` the optimiser's moments) are broadcast from
//! rank 0 before the first step, the gradients are averaged in [`crate::step`], the student's
//! BatchNorm statistics are averaged after each step (so the teacher's EMA, which averages
//! them too, is the same everywhere), and rank 0 alone writes into the run directory.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use nrseg_dist::{BufferAverager, DEFAULT_BUCKET_BYTES, GradAverager, Shard, broadcast_tensors, broadcast_variables};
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
use crate::parallel::{DistOptions, Parallel, ShardedPlanner};
use crate::run_dir::Reuse;
use crate::settings::MAX_ITERATIONS;
use crate::step::{GradSync, Memories, StepNetworks, iteration_log, step};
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
    /// What the run may do with an earlier run in `out` (rank 0 checks it before anything
    /// runs, [`crate::run_dir::prepare`]).
    pub reuse: Reuse,
    /// How a rank of a data-parallel run joins the others.
    pub dist: DistOptions,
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
    /// Data-parallel ranks of this process's run (1: a single process).
    pub world_size: usize,
    /// Their collective backend (`gloo`, `nccl`; `null` for a single process).
    pub backend: Option<String>,
    /// Labelled frames per rank and step.
    pub batch_per_rank: usize,
    /// Labelled frames per step over all ranks, `world_size x batch_per_rank`: the batch the
    /// gradient is the mean over.
    pub global_batch: usize,
    /// Target frames per step over all ranks (0 without a teacher).
    pub global_target_batch: usize,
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

/// The run's data, with the samplers of the global batch and, in a data-parallel run, this
/// rank's share of it.
fn open_data(settings: &TrainSettings, shard: Shard) -> Result<RunData, TrainError> {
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
    // Every rank plans the global batch (nrseg_dist::shard).
    let batch = settings.global_batch();
    let target_batch = if settings.task.uses_teacher() { settings.global_target_batch() } else { 0 };
    let augment = settings.augment.is_some();
    let random = TrainSampler::new(settings.seed, batch, target_batch, &frames.source, &synthetic, &frames.target)?
        .with_augmentation(augment);
    let (sampler, per_epoch, random_iterations): (Arc<dyn Planner>, u64, u64) = if settings.model.temporal {
        let s = StreamSampler::with_split(
            settings.seed,
            (batch, target_batch),
            &reference.index,
            &frames.source,
            &synthetic,
            &frames.target,
            settings.stream_split,
        )?
        .with_augmentation(augment);
        let per_epoch = s.steps_per_epoch();
        let switch = settings.random_epochs.saturating_mul(random.steps_per_epoch());
        (Arc::new(Phased::new(Arc::new(random), Arc::new(s), switch)), per_epoch, switch)
    } else {
        let per_epoch = random.steps_per_epoch();
        (Arc::new(random), per_epoch, 0)
    };
    let sampler: Arc<dyn Planner> =
        if shard.world_size() > 1 { Arc::new(ShardedPlanner::new(sampler, shard)) } else { sampler };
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

/// libtorch's seed at iteration `it` (drop-connect masks): one per iteration, so a resumed run
/// draws what an uninterrupted one does, and one per rank of a data-parallel run, so the ranks'
/// frames are not dropped alike.
fn torch_seed(seed: u64, it: u64, shard: Shard) -> i64 {
    let mut rng = if shard.world_size() > 1 {
        Rng::derive(seed, &[TORCH_STREAM, it, shard.rank() as u64])
    } else {
        Rng::derive(seed, &[TORCH_STREAM, it])
    };
    rng.next_u64() as i64
}

/// Runs (or resumes) training; see the module docs for the loop.
pub fn train(
    settings: &TrainSettings,
    options: &RunOptions,
    resume: Option<&Path>,
) -> Result<TrainSummary, TrainError> {
    let started = Instant::now();
    settings.validate().map_err(TrainError::Setting)?;
    settings.model.validate()?;
    // Refused alike on every rank, before any rank waits for the others.
    let (batch, _) = settings.per_rank_batches(crate::parallel::world_size()?).map_err(TrainError::Setting)?;
    let parallel = Parallel::join(&options.dist, options.device)?;
    let shard = parallel.as_ref().map_or(Shard::single(), Parallel::shard);
    let root = shard.rank() == 0;
    // A step that may fail on some ranks only ends every rank when it fails on one.
    // Rank 0 holds the directory's lock until the run ends.
    let prepared = if root {
        crate::run_dir::prepare(&options.out, settings, options.reuse).map(Some).map_err(Into::into)
    } else {
        Ok(None)
    };
    let _lock = agreed(parallel.as_ref(), prepared, "checking the run directory")?;
    tch::manual_seed(settings.seed as i64);
    let data = agreed(parallel.as_ref(), open_data(settings, shard), "opening the data")?;
    let per_epoch = data.per_epoch;
    let total = settings.iterations.unwrap_or(settings.epochs.saturating_mul(per_epoch));
    if total > MAX_ITERATIONS {
        return Err(TrainError::Setting(format!(
            "--epochs {} of {per_epoch} iterations is {total} iterations, more than {MAX_ITERATIONS}",
            settings.epochs
        )));
    }
    let device = options.device;
    let mut nets = Networks::new(&settings.model, device, settings.task.uses_teacher())?;
    // Rank 0 loads the trunk's weights; the broadcast below gives them to the others.
    let pretrained = match (&settings.pretrained, resume) {
        (Some(path), None) => {
            let report = if root {
                load_pretrained(&nets.student_vs, path)
                    .map_err(TrainError::from)
                    .and_then(|r| r.check(settings.pretrained_partial).map(|()| Some(r)).map_err(TrainError::from))
            } else {
                Ok(None)
            };
            agreed(parallel.as_ref(), report, "loading --pretrained")?
        }
        (None, None) => {
            if root {
                tracing::warn!(
                    "no --pretrained: the image trunk starts from random weights, not ImageNet as in LSS and the \
                     paper; convert efficientnet_pytorch's B0 checkpoint with scripts/convert_efficientnet.py (README)"
                );
            }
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
            let iteration = agreed(parallel.as_ref(), restore(path, &nets, &mut optimizer), "reading the checkpoint")?;
            if let Some(p) = &parallel {
                p.check_same(iteration as i64, "the resumed checkpoint's iteration")?;
            }
            iteration
        }
    };
    // Every rank starts from rank 0's variables (and, resumed, its optimiser state).
    let mut averagers = None;
    if let Some(p) = &parallel {
        broadcast_variables(&nets.student_vs, p.group(), 0, DEFAULT_BUCKET_BYTES)?;
        if let Some((vs, _)) = &nets.teacher {
            broadcast_variables(vs, p.group(), 0, DEFAULT_BUCKET_BYTES)?;
        }
        if resume.is_some() {
            broadcast_tensors(optimizer.state(), p.group(), 0, DEFAULT_BUCKET_BYTES)?;
        }
        averagers = Some((
            GradAverager::new(&nets.student_vs, p.group(), DEFAULT_BUCKET_BYTES)?,
            BufferAverager::new(&nets.student_vs, p.group(), DEFAULT_BUCKET_BYTES)?,
        ));
    }
    let stop = options.stop_at.map_or(total, |s| s.min(total)).max(start);
    let mut log = if root {
        std::fs::create_dir_all(&options.out)
            .map_err(|source| CheckpointError::Io { path: options.out.clone(), source })?;
        Some(TrainLog::open(&options.out, start)?)
    } else {
        None
    };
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
        world_size: shard.world_size(),
        backend: parallel.as_ref().map(|p| p.group().backend().to_string()),
        batch_per_rank: batch,
        global_batch: settings.global_batch(),
        global_target_batch: if settings.task.uses_teacher() { settings.global_target_batch() } else { 0 },
    };
    let written = if root {
        let run_json = serde_json::json!({ "settings": settings, "summary_at_start": &summary });
        let bytes = serde_json::to_vec_pretty(&run_json).expect("serialisable");
        checkpoint::atomic_write(&options.out.join("run.json"), &bytes).map_err(Into::into)
    } else {
        Ok(())
    };
    agreed(parallel.as_ref(), written, "writing run.json")?;

    let objective = Objective::new(settings)?;
    let anneal = KlAnnealing::new(settings.kl_anneal_iterations.unwrap_or(total));
    let dataset = Arc::clone(&data.dataset);
    let loader = Loader::start(&data.dataset, &data.sampler, start..stop, options.workers, options.prefetch)?;
    let mut memory = Memories::default();
    let mut progress = Progress::new(options.quiet || !root, start, total);
    let (mut data_s, mut prepare_s, mut compute_s) = (0.0, 0.0, 0.0);
    let mut wait = Instant::now();
    for (it, batch) in (start..stop).zip(loader) {
        let batch = batch?;
        let waited = wait.elapsed().as_secs_f64();
        let t0 = Instant::now();
        tch::manual_seed(torch_seed(settings.seed, it, shard));
        let schedule = StepSchedule {
            lr: settings.lr.at(it, total),
            kl_weight: anneal.weight(it),
            beta: settings.consistency.beta(it, total, data.labelled, settings.beta_max),
            temporal: it >= data.random_iterations,
        };
        let networks = StepNetworks { student: &nets.student, teacher: nets.teacher.as_ref().map(|(_, t)| t) };
        let sync = match (&parallel, &mut averagers) {
            (Some(p), Some((grads, _))) => Some(GradSync { averager: grads, group: p.group() }),
            _ => None,
        };
        // `--sync-bn`: BatchNorm normalises over the global batch during the step's passes.
        let sync_bn = parallel.as_ref().filter(|_| settings.sync_bn).map(Parallel::sync_bn);
        let out = step(settings, &networks, &mut optimizer, &objective, &mut memory, &batch, &schedule, device, sync);
        if let Some(scope) = sync_bn {
            scope.finish()?;
        }
        let mut out = out?;
        // The loss and the terms logged are the means over the ranks; a non-finite loss on any
        // rank stops them all.
        let non_finite = match &parallel {
            Some(p) => p.reduce_step(&mut out)?,
            None => usize::from(!out.loss.is_finite()),
        };
        if non_finite > 0 {
            let ranks = if parallel.is_some() { non_finite } else { 0 };
            return Err(TrainError::NonFinite { iteration: it, loss: out.loss, ranks });
        }
        if let (Some(p), Some((_, buffers))) = (&parallel, &mut averagers) {
            buffers.average(p.group())?;
        }
        let momentum = nets.teacher.as_ref().map(|_| settings.ema.momentum(it, settings.ema_momentum));
        if let (Some((vs, _)), Some(m)) = (&nets.teacher, momentum) {
            ema_update(vs, &nets.student_vs, m)?;
        }
        let computed = t0.elapsed().as_secs_f64();
        let entry = iteration_log(it, &out, &schedule, settings, momentum, &batch, &dataset, [waited, computed]);
        if let Some(log) = &mut log {
            log.write(&entry)?;
        }
        progress.update(&entry);
        summary.first_loss.get_or_insert(out.loss);
        summary.last_loss = Some(out.loss);
        summary.end_iteration = it + 1;
        (data_s, prepare_s, compute_s) = (data_s + waited, prepare_s + batch.prepare_seconds, compute_s + computed);
        let done = it + 1;
        if done == stop || (settings.checkpoint_every > 0 && done % settings.checkpoint_every == 0) {
            let saved = if root {
                save(settings, &options.out, &nets, &optimizer, done, total, shard).map(Some)
            } else {
                Ok(None)
            };
            summary.checkpoint = agreed(parallel.as_ref(), saved, "writing a checkpoint")?.or(summary.checkpoint);
        }
        wait = Instant::now();
    }
    progress.finish();
    if stop == start {
        let saved = if root {
            save(settings, &options.out, &nets, &optimizer, start, total, shard).map(Some)
        } else {
            Ok(None)
        };
        summary.checkpoint = agreed(parallel.as_ref(), saved, "writing a checkpoint")?;
    }
    let n = (summary.end_iteration - start).max(1) as f64;
    summary.data_seconds_per_iteration = data_s / n;
    summary.prepare_seconds_per_iteration = prepare_s / n;
    summary.compute_seconds_per_iteration = compute_s / n;
    summary.seconds = started.elapsed().as_secs_f64();
    let written = if root {
        checkpoint::atomic_write(
            &options.out.join("summary.json"),
            &serde_json::to_vec_pretty(&summary).expect("serialisable"),
        )
        .map_err(Into::into)
    } else {
        Ok(())
    };
    agreed(parallel.as_ref(), written, "writing summary.json")?;
    Ok(summary)
}

/// `result`, once every rank of a data-parallel run got through the step it is of (`what`):
/// [`Parallel::agree`], or `result` itself for a single process.
fn agreed<T>(parallel: Option<&Parallel>, result: Result<T, TrainError>, what: &'static str) -> Result<T, TrainError> {
    match parallel {
        Some(p) => p.agree(result, what),
        None => result,
    }
}

/// Restores the student, the teacher and the optimiser from the checkpoint `path`; its
/// iteration.
fn restore(path: &Path, nets: &Networks, optimizer: &mut AdamW) -> Result<u64, TrainError> {
    let (meta, tensors) = checkpoint::load(path)?;
    checkpoint::restore(&nets.student_vs, &tensors, "student", path)?;
    if let Some((vs, _)) = &nets.teacher {
        checkpoint::restore(vs, &tensors, "teacher", path)?;
    }
    optimizer.load_state(&tensors, meta.optimizer_steps)?;
    Ok(meta.iteration)
}

fn save(
    settings: &TrainSettings,
    dir: &Path,
    nets: &Networks,
    optimizer: &AdamW,
    iteration: u64,
    total: u64,
    shard: Shard,
) -> Result<PathBuf, TrainError> {
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT,
        iteration,
        world_size: shard.world_size(),
        total_iterations: total,
        optimizer_steps: optimizer.steps(),
        data_cursor: iteration,
        seed: settings.seed,
        teacher: nets.teacher.is_some(),
        tensors: checkpoint::tensor_name(iteration),
        settings: settings.clone(),
    };
    let tensors = nets.tensors(optimizer);
    if let Some(name) = first_non_finite(&tensors) {
        return Err(TrainError::NonFiniteTensor { iteration, tensor: name.to_owned() });
    }
    Ok(checkpoint::save(dir, &meta, &tensors)?)
}

/// The name of the first floating-point tensor holding a NaN or an infinity: a checkpoint of
/// it would load and evaluate to garbage.
fn first_non_finite(tensors: &[(String, Tensor)]) -> Option<&str> {
    let non_finite = |t: &Tensor| t.is_floating_point() && t.isfinite().all().int64_value(&[]) == 0;
    tensors.iter().find(|(_, t)| non_finite(t)).map(|(name, _)| name.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_tensor_with_a_nan_or_an_infinity_is_named_and_integer_tensors_pass() {
        let ok = Tensor::from_slice(&[1.0f32, -2.0]);
        let steps = Tensor::from_slice(&[i64::MAX]);
        let named = |v: Vec<(&str, Tensor)>| v.into_iter().map(|(n, t)| (n.to_owned(), t)).collect::<Vec<_>>();
        assert_eq!(first_non_finite(&named(vec![("a", ok.shallow_clone()), ("steps", steps)])), None);
        let inf = Tensor::from_slice(&[0.0f32, f32::INFINITY]);
        let nan = Tensor::from_slice(&[f64::NAN]);
        let tensors = named(vec![("a", ok), ("student.w", inf), ("teacher.w", nan)]);
        assert_eq!(first_non_finite(&tensors), Some("student.w"));
    }
}
