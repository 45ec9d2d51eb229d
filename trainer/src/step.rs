//! One training step and the log row it produces.
//!
//! ```text
//! student(source, augmented view)                  -> D_m, D_d, depth, P_v, F, F'
//! teacher(target, Views::teacher, eval mode, no grad)  (mean-teacher tasks)
//! student(target, augmented view)                  (a second pass: its own BatchNorm statistics)
//! terms = Objective::terms(...)                    (crate::objective)
//! backward(sum of weight * term) -> gradients -> clip(grad_clip) -> AdamW(lr)
//! ```
//!
//! Source and target frames go through the student in two forward passes, as in the release's
//! `train_UDA.py`, so BatchNorm normalises each domain by its own batch statistics. Streaming
//! models carry each slot's fused feature between steps ([`Memories`]).
//!
//! The gradients are complete, and nothing has read them yet, between `backward` and the
//! clipping in `apply_gradients`: a data-parallel run averages them over the ranks there
//! ([`GradSync`]), so the clipping, the norm it logs and the AdamW step see the mean gradient
//! of the global batch on every rank.

use std::collections::BTreeMap;

use nrseg_dist::{GradAverager, ProcessGroup};
use tch::{Device, Tensor};

use crate::TrainError;
use crate::data::loader::HostBatch;
use crate::data::{Dataset, ImageChoice};
use crate::log::{IterationLog, SourceFrameLog};
use crate::model::temporal::{History, StreamFrame, StreamMemory};
use crate::model::{CameraBatch, Lss, LssOutput};
use crate::objective::{Objective, Pass, StepInputs, StepSchedule, Terms};
use crate::optim::AdamW;
use crate::settings::TrainSettings;

/// The streaming memories of the student's source and target slots and of the teacher's.
#[derive(Debug, Default)]
pub struct Memories {
    /// The student's, on the labelled slots.
    pub student: StreamMemory,
    /// The student's, on the target slots.
    pub student_target: StreamMemory,
    /// The teacher's, on the target slots.
    pub teacher: StreamMemory,
}

/// The networks a step runs: the student and, for mean-teacher tasks, the teacher.
#[derive(Debug)]
pub struct StepNetworks<'a> {
    /// The network being trained.
    pub student: &'a Lss,
    /// The mean teacher.
    pub teacher: Option<&'a Lss>,
}

/// The gradient average of a data-parallel run: the student's bucketed gradients and the
/// group they are averaged over.
pub struct GradSync<'a> {
    /// The student's gradient buckets.
    pub averager: &'a mut GradAverager,
    /// The ranks.
    pub group: &'a ProcessGroup,
}

/// What one step did, as numbers.
#[derive(Debug)]
pub struct StepOutput {
    /// The back-propagated loss.
    pub loss: f64,
    /// Each term's value and weight.
    pub terms: BTreeMap<&'static str, f64>,
    /// Each term's weight in `loss`.
    pub weights: BTreeMap<String, f64>,
    /// The evidential loss's type-II ML and KL parts.
    pub evidential: Option<(f64, f64)>,
    /// Stream slots reset at this step.
    pub resets: usize,
    /// The gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds in the gradient average of a data-parallel run (waiting for the slowest rank
    /// included); `None` for a single process.
    pub sync_seconds: Option<f64>,
}

/// One forward pass of `net` over `cameras`, fused with the slots' history when streaming, and
/// its memory updated.
#[allow(clippy::too_many_arguments)]
fn pass(
    settings: &TrainSettings,
    net: &Lss,
    memory: &mut StreamMemory,
    cameras: &CameraBatch,
    frames: &[StreamFrame],
    train: bool,
    device: Device,
    resets: &mut usize,
) -> (LssOutput, Option<History>) {
    let grid = settings.model.voxels.grid;
    let history = settings.model.temporal.then(|| {
        let (h, n) = memory.history(frames, &grid, settings.model.camera_channels, device, settings.stream_align);
        *resets += n;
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
}

/// Forward, losses, backward, clipping and the AdamW step for one batch; returns the terms.
#[allow(clippy::too_many_arguments)]
pub fn step(
    settings: &TrainSettings,
    nets: &StepNetworks<'_>,
    optimizer: &mut AdamW,
    objective: &Objective,
    memory: &mut Memories,
    batch: &HostBatch,
    schedule: &StepSchedule,
    device: Device,
    sync: Option<GradSync<'_>>,
) -> Result<StepOutput, TrainError> {
    let input = settings.input_size();
    let source = batch.source_cameras(input, device)?;
    let labels = batch.labels(settings.model.voxels.grid.size, device)?;
    let scores = batch.scores();
    let (source_frames, target_frames) = batch.stream_frames();
    let mut resets = 0;
    let (out, history) =
        pass(settings, nets.student, &mut memory.student, &source, &source_frames, true, device, &mut resets);
    let target = match (nets.teacher, batch.target.is_empty()) {
        (Some(teacher), false) => {
            let (student_view, teacher_view) = batch.target_cameras(input, device)?;
            let (teacher_out, _) =
                pass(settings, teacher, &mut memory.teacher, &teacher_view, &target_frames, false, device, &mut resets);
            let (student_out, student_history) = pass(
                settings,
                nets.student,
                &mut memory.student_target,
                &student_view,
                &target_frames,
                true,
                device,
                &mut resets,
            );
            Some((student_out, student_history, teacher_out))
        }
        _ => None,
    };
    let pv_labels = match settings.pv_stride() {
        Some(stride) => [batch.pv_labels(false, input, stride, device)?, batch.pv_labels(true, input, stride, device)?],
        None => [None, None],
    };
    let depth = if settings.depth_loss > 0.0 {
        let stride = settings.model.downsample as u32;
        batch.depth_targets(settings.model.depth.count(), (input.0 / stride, input.1 / stride), device)?
    } else {
        None
    };
    let inputs = StepInputs {
        source: Pass { out: &out, history: history.as_ref() },
        target: target.as_ref().map(|(o, h, t)| (Pass { out: o, history: h.as_ref() }, t)),
        labels: &labels,
        scores: &scores,
        pv_labels,
        depth,
    };
    let terms = objective.terms(settings, &inputs, schedule)?;
    let loss = terms.total();
    let (grad_norm, sync_seconds) = apply_gradients(optimizer, &loss, settings.grad_clip, schedule.lr, sync)?;
    Ok(StepOutput { sync_seconds, ..output(&loss, &terms, resets, grad_norm) })
}

/// `backward`, the average over the ranks (data-parallel runs), then the gradient-norm clip and
/// the AdamW step at `lr`; the norm before clipping and the seconds the average took. The one
/// place the step touches gradients (module docs).
fn apply_gradients(
    optimizer: &mut AdamW,
    loss: &Tensor,
    clip: f64,
    lr: f64,
    sync: Option<GradSync<'_>>,
) -> Result<(f64, Option<f64>), TrainError> {
    optimizer.zero_grad();
    loss.f_backward()?;
    let sync_seconds = match sync {
        Some(GradSync { averager, group }) => {
            let started = std::time::Instant::now();
            averager.average(group)?;
            Some(started.elapsed().as_secs_f64())
        }
        None => None,
    };
    let grad_norm = optimizer.clip_grad_norm(clip);
    optimizer.step(lr);
    Ok((grad_norm, sync_seconds))
}

fn output(loss: &Tensor, terms: &Terms, resets: usize, grad_norm: f64) -> StepOutput {
    StepOutput {
        loss: loss.double_value(&[]),
        terms: terms.terms.iter().map(|(n, t)| (*n, t.value.double_value(&[]))).collect(),
        weights: terms.weights(),
        evidential: terms.evidential_parts,
        resets,
        grad_norm,
        sync_seconds: None,
    }
}

/// The log row of a step.
#[allow(clippy::too_many_arguments)]
pub fn iteration_log(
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
    let term = |name: &str| out.terms.get(name).copied();
    IterationLog {
        iteration: it,
        loss: out.loss,
        dice: out.terms["dice"],
        evidential_ml: out.evidential.map(|e| e.0),
        evidential_kl: out.evidential.map(|e| e.1),
        depth: term("depth"),
        pl: term("pl"),
        e_t: term("e_t"),
        feature_consistency: term("feature_consistency"),
        pv: term("pv"),
        pv_target: term("pv_target"),
        temporal: term("temporal"),
        temporal_target: term("temporal_target"),
        weights: out.weights.clone(),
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
        sync_seconds: out.sync_seconds,
    }
}
