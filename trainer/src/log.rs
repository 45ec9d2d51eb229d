//! Training logs: one JSON object per iteration in `<run>/train.jsonl`, and progress on the
//! terminal (an indicatif bar) or as `tracing` lines every 10 seconds otherwise.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::checkpoint::{CheckpointError, atomic_write};

/// One source (labelled) frame of an iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SourceFrameLog {
    /// The sample token.
    pub sample: String,
    /// The world its images come from (`perldiff`, `perldiff-night`, ...), `null` if real.
    pub world: Option<String>,
    /// Its score `R` (1 for real frames).
    pub r: f64,
}

/// Everything logged for one iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationLog {
    /// The 0-based iteration.
    pub iteration: u64,
    /// The total loss that was back-propagated.
    pub loss: f64,
    /// `Loss_gt`, the (PGCM) Dice loss of the source frames.
    pub dice: f64,
    /// The type-II ML term of the source evidential loss (`null` with `λ3 = 0`).
    pub evidential_ml: Option<f64>,
    /// The KL term of the source evidential loss, before its weight.
    pub evidential_kl: Option<f64>,
    /// The LiDAR depth loss of the source frames (`null` without `--depth-loss`, or when no
    /// feature cell has a LiDAR point).
    #[serde(default)]
    pub depth: Option<f64>,
    /// `Loss_pl`: L2 between student and teacher sigmoid probabilities on target frames.
    pub pl: Option<f64>,
    /// `Loss_e^t`: L2 between student and teacher Dirichlet probabilities on target frames.
    pub e_t: Option<f64>,
    /// The L2 distance of the student's and the teacher's fused BEV features on the target
    /// frames (`null` without `--feature-consistency`).
    #[serde(default)]
    pub feature_consistency: Option<f64>,
    /// `Loss_pv^s`, the perspective head's Dice on the source frames (`null` without `--pv`).
    pub pv: Option<f64>,
    /// `Loss_pv^t`, the same on the target frames (`null` without Mask2Former masks of them).
    pub pv_target: Option<f64>,
    /// `Loss_tr^s`, the temporal alignment loss of the source streams (`null` unless streaming).
    pub temporal: Option<f64>,
    /// `Loss_tr^t`, the same on the target streams.
    pub temporal_target: Option<f64>,
    /// Each term's multiplier in `loss` at this step, by the term's name (`dice`,
    /// `evidential`, `depth`, `pv`, `pv_target`, `temporal`, `temporal_target`, `pl`, `e_t`,
    /// `feature_consistency`): `loss = sum weight * term` (`evidential` is `ml + kl_weight kl`).
    #[serde(default)]
    pub weights: BTreeMap<String, f64>,
    /// Stream slots (student and teacher) that started without history at this step.
    pub stream_resets: usize,
    /// `λ1`.
    pub lambda_pv: f64,
    /// `λ2`.
    pub lambda_temporal: f64,
    /// Learning rate of this step.
    pub lr: f64,
    /// `β` of this step.
    pub beta: f64,
    /// KL annealing weight `λ_k`.
    pub kl_weight: f64,
    /// `λ_3`, the evidential loss weight.
    pub lambda_evidential: f64,
    /// The teacher's EMA momentum after this step (`null` without a teacher).
    pub ema_momentum: Option<f64>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Synthetic source frames in the batch.
    pub synthetic_frames: usize,
    /// Real source frames.
    pub real_frames: usize,
    /// Unlabelled target frames.
    pub target_frames: usize,
    /// Mean `R` of the synthetic frames (`null` if none).
    pub mean_synthetic_r: Option<f64>,
    /// The source frames.
    pub source: Vec<SourceFrameLog>,
    /// Seconds the loop waited for the batch (0 when prefetched).
    pub data_seconds: f64,
    /// Seconds a worker spent preparing the batch (in parallel with training).
    pub prepare_seconds: f64,
    /// Seconds of forward, backward, optimiser and EMA.
    pub compute_seconds: f64,
    /// Seconds of `compute_seconds` rank 0 spent in the gradient average of a data-parallel
    /// run, waiting for the slowest rank included (`null` for a single process).
    #[serde(default)]
    pub sync_seconds: Option<f64>,
}

/// The per-iteration log file.
#[derive(Debug)]
pub struct TrainLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl TrainLog {
    /// Opens `<run>/train.jsonl`. When resuming at `start`, keeps the lines of iterations
    /// before `start` (an interrupted run may have logged past its last checkpoint) and appends.
    pub fn open(run_dir: &Path, start: u64) -> Result<Self, CheckpointError> {
        let path = run_dir.join("train.jsonl");
        let io = |source| CheckpointError::Io { path: path.clone(), source };
        let mut kept = Vec::new();
        if start > 0 && path.exists() {
            for line in BufReader::new(File::open(&path).map_err(io)?).lines() {
                let line = line.map_err(io)?;
                let before = serde_json::from_str::<serde_json::Value>(&line)
                    .ok()
                    .and_then(|v| v.get("iteration")?.as_u64())
                    .is_some_and(|it| it < start);
                if before {
                    kept.extend_from_slice(line.as_bytes());
                    kept.push(b'\n');
                }
            }
        }
        atomic_write(&path, &kept)?;
        let file = std::fs::OpenOptions::new().append(true).open(&path).map_err(io)?;
        Ok(TrainLog { out: BufWriter::new(file), path })
    }

    /// Appends one line and flushes it.
    pub fn write(&mut self, entry: &IterationLog) -> Result<(), CheckpointError> {
        let io = |source| CheckpointError::Io { path: self.path.clone(), source };
        serde_json::to_writer(&mut self.out, entry).map_err(|e| io(e.into()))?;
        self.out.write_all(b"\n").map_err(io)?;
        self.out.flush().map_err(io)
    }
}

/// Progress output: a bar on a terminal, a log line every 10 seconds otherwise, or nothing.
#[derive(Debug)]
pub enum Progress {
    /// Nothing.
    Quiet,
    /// An indicatif bar.
    Bar(indicatif::ProgressBar),
    /// `tracing` lines.
    Lines {
        /// When the last line was written.
        last: Instant,
        /// The total iterations.
        total: u64,
    },
}

impl Progress {
    /// The right kind for stderr, starting at `start` of `total`.
    pub fn new(quiet: bool, start: u64, total: u64) -> Self {
        if quiet {
            Progress::Quiet
        } else if std::io::stderr().is_terminal() {
            let bar = indicatif::ProgressBar::new(total).with_position(start);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} it  {per_sec}  eta {eta}  {msg}")
                    .expect("valid template"),
            );
            Progress::Bar(bar)
        } else {
            Progress::Lines { last: Instant::now(), total }
        }
    }

    /// Reports a finished iteration.
    pub fn update(&mut self, entry: &IterationLog) {
        match self {
            Progress::Quiet => {}
            Progress::Bar(bar) => {
                bar.set_position(entry.iteration + 1);
                bar.set_message(format!("loss {:.4}  lr {:.2e}", entry.loss, entry.lr));
            }
            Progress::Lines { last, total } => {
                if last.elapsed() >= Duration::from_secs(10) || entry.iteration + 1 == *total {
                    *last = Instant::now();
                    tracing::info!(
                        "iteration {}/{}: loss {:.4} (dice {:.4}) lr {:.2e} beta {:.4} data {:.3}s compute {:.3}s",
                        entry.iteration + 1,
                        total,
                        entry.loss,
                        entry.dice,
                        entry.lr,
                        entry.beta,
                        entry.data_seconds,
                        entry.compute_seconds
                    );
                }
            }
        }
    }

    /// Ends the bar.
    pub fn finish(&self) {
        if let Progress::Bar(bar) = self {
            bar.finish();
        }
    }
}
