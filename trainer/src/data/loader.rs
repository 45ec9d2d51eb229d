//! The parallel loader: `W` worker threads prepare batches ahead of the training loop.
//!
//! Worker `w` prepares batches `start + w, start + w + W, ...` and sends each into its own
//! bounded channel (capacity `prefetch`); the consumer reads the channels round-robin, so
//! batches arrive in iteration order whatever order the workers finish in, and at most
//! `W x prefetch` batches wait in memory. Batches are plain vectors ([`HostBatch`]); the
//! consumer turns them into tensors on its device ([`HostBatch::source_cameras`], ...), so the
//! workers hold no libtorch state.

use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam_channel::{Receiver, bounded};
use tch::{Device, Kind, TchError, Tensor};

use super::sample::{HostFrame, prepare};
use super::sampler::Planner;
use super::{BatchPlan, DataError, Dataset};
use crate::model::CameraBatch;
use crate::model::temporal::StreamFrame;

/// A prepared batch.
#[derive(Debug)]
pub struct HostBatch {
    /// What it holds.
    pub plan: BatchPlan,
    /// The labelled frames, in plan order.
    pub source: Vec<HostFrame>,
    /// The unlabelled frames (with their teacher view), in plan order.
    pub target: Vec<HostFrame>,
    /// Seconds a worker spent preparing it.
    pub prepare_seconds: f64,
}

/// Prepares every frame of a plan.
pub fn load(dataset: &Dataset, plan: BatchPlan) -> Result<HostBatch, DataError> {
    let t0 = Instant::now();
    let source = plan.source.iter().map(|f| prepare(dataset, f)).collect::<Result<Vec<_>, _>>()?;
    let target = plan.target.iter().map(|f| prepare(dataset, f)).collect::<Result<Vec<_>, _>>()?;
    Ok(HostBatch { plan, source, target, prepare_seconds: t0.elapsed().as_secs_f64() })
}

/// Images `[B, 6, 3, H, W]` and cameras of frames, on `device`.
fn camera_batch<'a>(
    frames: impl Iterator<Item = (&'a [f32], &'a [[f32; 21]])>,
    input: (u32, u32),
    device: Device,
) -> Result<CameraBatch, TchError> {
    let (mut images, mut cameras, mut b): (Vec<f32>, Vec<f32>, i64) = (Vec::new(), Vec::new(), 0);
    for (img, cams) in frames {
        images.extend_from_slice(img);
        cameras.extend(cams.iter().flatten());
        b += 1;
    }
    let n = if b == 0 { 0 } else { (cameras.len() / 21) as i64 / b };
    let (w, h) = (i64::from(input.0), i64::from(input.1));
    let images = Tensor::from_slice(&images).f_view([b, n, 3, h, w])?.to_device(device);
    let cameras = Tensor::from_slice(&cameras).f_view([b, n, 21])?.to_device(device);
    Ok(CameraBatch {
        images,
        intrinsics: cameras.f_narrow(2, 0, 9)?.f_reshape([b, n, 3, 3])?,
        rotation: cameras.f_narrow(2, 9, 9)?.f_reshape([b, n, 3, 3])?,
        translation: cameras.f_narrow(2, 18, 3)?.contiguous(),
    })
}

impl HostBatch {
    /// The labelled frames' cameras.
    pub fn source_cameras(&self, input: (u32, u32), device: Device) -> Result<CameraBatch, TchError> {
        camera_batch(self.source.iter().map(|f| (f.images.as_slice(), f.cameras.as_slice())), input, device)
    }

    /// The unlabelled frames' student (augmented) and teacher ([`super::views::Views::teacher`])
    /// cameras.
    pub fn target_cameras(&self, input: (u32, u32), device: Device) -> Result<(CameraBatch, CameraBatch), TchError> {
        let student =
            camera_batch(self.target.iter().map(|f| (f.images.as_slice(), f.cameras.as_slice())), input, device)?;
        let teacher = camera_batch(
            self.target.iter().map(|f| {
                let (images, cameras) = f.teacher.as_ref().expect("target frames carry a teacher view");
                (images.as_slice(), cameras.as_slice())
            }),
            input,
            device,
        )?;
        Ok((student, teacher))
    }

    /// The labelled frames' labels `[B, 6, X, X]` as f32 0/1, on `device`.
    pub fn labels(&self, grid_size: usize, device: Device) -> Result<Tensor, TchError> {
        let mut labels = Vec::new();
        for f in &self.source {
            labels.extend_from_slice(f.labels.as_ref().expect("source frames are labelled"));
        }
        let (b, n) = (self.source.len() as i64, grid_size as i64);
        Ok(Tensor::from_slice(&labels).f_view([b, 6, n, n])?.to_device(device).to_kind(Kind::Float))
    }

    /// The perspective labels `[B, N, 6, H/d, W/d]` and their validity `[B, N, 6]`, f32 0/1 on
    /// `device`, of the labelled frames (`target = false`) or the unlabelled ones; `None` when
    /// there are no such frames or the dataset did not prepare their labels.
    pub fn pv_labels(
        &self,
        target: bool,
        input: (u32, u32),
        stride: u32,
        device: Device,
    ) -> Result<Option<(Tensor, Tensor)>, TchError> {
        let frames = if target { &self.target } else { &self.source };
        let (mut labels, mut valid) = (Vec::new(), Vec::new());
        for f in frames {
            let Some(pv) = f.pv_labels.as_ref() else { return Ok(None) };
            labels.extend_from_slice(&pv.labels);
            valid.extend_from_slice(&pv.valid);
        }
        if frames.is_empty() {
            return Ok(None);
        }
        let classes = pgcm::bev::BevClass::ALL.len() as i64;
        let (b, h, w) = (frames.len() as i64, i64::from(input.1 / stride), i64::from(input.0 / stride));
        let n = valid.len() as i64 / (b * classes);
        let tensor = |v: &[u8], shape: &[i64]| -> Result<Tensor, TchError> {
            Ok(Tensor::from_slice(v).f_view(shape)?.to_device(device).to_kind(Kind::Float))
        };
        Ok(Some((tensor(&labels, &[b, n, classes, h, w])?, tensor(&valid, &[b, n, classes])?)))
    }

    /// The labelled frames' LiDAR depth occupancy `[B, N, D, fH, fW]` (f32 0/1, on `device`);
    /// `None` when the dataset prepared none. `depth` is the number of bins, `feature` the
    /// feature map `(fW, fH)`.
    pub fn depth_targets(&self, depth: i64, feature: (u32, u32), device: Device) -> Result<Option<Tensor>, TchError> {
        let mut values = Vec::new();
        for f in &self.source {
            let Some(d) = f.depth.as_ref() else { return Ok(None) };
            values.extend_from_slice(d);
        }
        if self.source.is_empty() {
            return Ok(None);
        }
        let (b, h, w) = (self.source.len() as i64, i64::from(feature.1), i64::from(feature.0));
        let n = values.len() as i64 / (b * depth * h * w);
        Ok(Some(Tensor::from_slice(&values).f_view([b, n, depth, h, w])?.to_device(device).to_kind(Kind::Float)))
    }

    /// The stream frames of the labelled slots, then of the unlabelled ones.
    pub fn stream_frames(&self) -> (Vec<StreamFrame>, Vec<StreamFrame>) {
        let frames = |plans: &[super::FramePlan], frames: &[HostFrame]| -> Vec<StreamFrame> {
            plans
                .iter()
                .zip(frames)
                .map(|(p, f)| StreamFrame { sample: p.sample, previous: p.previous, pose: f.pose })
                .collect()
        };
        (frames(&self.plan.source, &self.source), frames(&self.plan.target, &self.target))
    }

    /// The labelled frames' scores `R`, `[B]` (f64, on the CPU; the losses move them).
    pub fn scores(&self) -> Tensor {
        Tensor::from_slice(&self.source.iter().map(|f| f.r).collect::<Vec<f64>>())
    }
}

/// Batches `range` of a planner, prepared by worker threads, in order.
#[derive(Debug)]
pub struct Loader {
    receivers: Vec<Receiver<Result<HostBatch, DataError>>>,
    next: u64,
    range: Range<u64>,
    stop: Arc<AtomicBool>,
    handles: Vec<JoinHandle<()>>,
}

impl Loader {
    /// Starts `workers` threads (at least 1) with `prefetch` batches of lookahead each.
    pub fn start(
        dataset: &Arc<Dataset>,
        planner: &Arc<dyn Planner>,
        range: Range<u64>,
        workers: usize,
        prefetch: usize,
    ) -> Result<Self, DataError> {
        let workers = workers.max(1);
        let stop = Arc::new(AtomicBool::new(false));
        let (mut receivers, mut handles) = (Vec::new(), Vec::new());
        for w in 0..workers {
            let (tx, rx) = bounded(prefetch.max(1));
            let (dataset, planner, stop) = (Arc::clone(dataset), Arc::clone(planner), Arc::clone(&stop));
            let (start, end) = (range.start + w as u64, range.end);
            let handle = std::thread::Builder::new()
                .name(format!("nrseg-loader-{w}"))
                .spawn(move || {
                    let mut i = start;
                    while i < end && !stop.load(Ordering::Relaxed) {
                        let batch = load(&dataset, planner.plan(i));
                        let failed = batch.is_err();
                        if tx.send(batch).is_err() || failed {
                            break;
                        }
                        i += workers as u64;
                    }
                })
                .map_err(|e| DataError::Loader(format!("cannot start a worker thread: {e}")))?;
            receivers.push(rx);
            handles.push(handle);
        }
        Ok(Loader { receivers, next: range.start, range, stop, handles })
    }
}

impl Iterator for Loader {
    type Item = Result<HostBatch, DataError>;

    /// The next batch in order; waits for its worker.
    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.range.end {
            return None;
        }
        let w = ((self.next - self.range.start) % self.receivers.len() as u64) as usize;
        self.next += 1;
        Some(self.receivers[w].recv().unwrap_or_else(|_| Err(DataError::Loader(format!("worker {w} exited")))))
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receivers unblocks workers waiting to send.
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
