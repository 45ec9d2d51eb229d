//! Evaluation (FACTS.md section 7): per-class IoU and mIoU over a split, for each reading of the
//! two heads. Every frame of the split is seen once, in the run's evaluation view (`--eval-view`,
//! [`crate::data::views::EvalView`]; no augmentation),
//! by the checkpoint's teacher (mean-teacher runs, as the release evaluates) or student
//! (`--weights`), in evaluation mode. Per class `c`, summed over all cells of all frames of the
//! split:
//!
//! ```text
//! tp_c = #{pred ∧ label}   fp_c = #{pred ∧ ¬label}   fn_c = #{¬pred ∧ label}
//! IoU_c = tp_c / (tp_c + fp_c + fn_c)
//! miou = mean of IoU_c over the 6 classes, a class with tp + fp + fn = 0 counting 0 (the release)
//! miou_present = mean over the classes with tp + fp + fn > 0
//! ```
//!
//! | report | `pred` | cells counted |
//! |---|---|---|
//! | `sigmoid` | `σ(D_m) > 0.5`, the multinomial head | all |
//! | `dirichlet` | `p_e > 0.5`, `p_e = α_j / S_m`, the Dirichlet head | all |
//! | `fused` | `P_fused > 0.5`, `P_fused = p_e where u < 0.45 else σ(D_m)` ([`crate::hlse::HlseMaps::fuse`]) | all |
//! | `reliable` | `p_e > 0.5` | only cells where the class's cluster has `u < 0.45` |
//!
//! `sigmoid` and `dirichlet` are the two heads' own readouts; `fused` and `reliable` are extra
//! readouts of this implementation, not the paper's table. `reliable` also reports each
//! class's coverage, the share of cells that are reliable. The report also says how many of
//! the run's synthetic frames come from the evaluated scenes
//! (`synthetic_frames_from_eval_scenes`, `null` when the manifests cannot be read).
//!
//! Started as several ranks ([`crate::parallel`]), each rank evaluates a contiguous block of
//! the split's scenes ([`nrseg_dist::Shard::block`]; whole scenes, so a streaming model sees
//! each scene from its start as one process does) and the counts are summed over the ranks
//! before the IoUs are taken: the report is one process's. Each rank writes the `--png` images
//! of its own frames; the report is rank 0's to write.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use nrseg_schemas::splits::SplitsFile;
use pgcm::bev::BevClass;
use pgcm::reference::Reference;
use serde::Serialize;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::TrainError;
use crate::checkpoint::{self, CheckpointError};
use crate::data::loader::Loader;
use crate::data::manifest::SyntheticSet;
use crate::data::sampler::{EvalPlanner, Planner};
use crate::data::splits::SceneLists;
use crate::data::{DataError, Dataset};
use crate::hlse::RELIABLE_UNCERTAINTY;
use crate::model::Lss;
use crate::model::temporal::{StreamFrame, StreamMemory};
use crate::parallel::{DistOptions, Parallel};

/// The probability threshold of every prediction.
pub const THRESHOLD: f64 = 0.5;

/// Which network of a checkpoint to evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Weights {
    /// The trained network.
    Student,
    /// The mean teacher (mean-teacher tasks only).
    Teacher,
}

/// What to evaluate and where.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// The checkpoint (run directory, `.json` or `.safetensors`).
    pub checkpoint: PathBuf,
    /// The split key (`val`, `singapore_val`, `train`, `all`, ...); default: the task's.
    pub split: Option<String>,
    /// Student or teacher (`None`: the teacher when the checkpoint has one).
    pub weights: Option<Weights>,
    /// Overrides the checkpoint's dataroot.
    pub dataroot: Option<PathBuf>,
    /// Overrides the checkpoint's version.
    pub version: Option<String>,
    /// Overrides the checkpoint's splits file.
    pub splits_file: Option<PathBuf>,
    /// Frames per forward pass.
    pub batch: usize,
    /// Loader threads.
    pub workers: usize,
    /// Where the model runs.
    pub device: Device,
    /// Writes per-sample prediction and uncertainty images here.
    pub png: Option<PathBuf>,
    /// How a rank of a data-parallel evaluation joins the others.
    pub dist: DistOptions,
}

/// Counts of one class.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// True positives.
    pub tp: u64,
    /// False positives.
    pub fp: u64,
    /// False negatives.
    #[serde(rename = "fn")]
    pub fn_: u64,
}

impl Counts {
    /// `tp / (tp + fp + fn)`, `None` when all are 0.
    pub fn iou(&self) -> Option<f64> {
        let d = self.tp + self.fp + self.fn_;
        (d > 0).then(|| self.tp as f64 / d as f64)
    }
}

/// One reading's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeadReport {
    /// IoU per class name (`None`: the class is absent, `tp + fp + fn = 0`).
    pub iou: BTreeMap<String, Option<f64>>,
    /// Mean IoU over all classes, an absent class counting 0 (the release's mIoU).
    pub miou: f64,
    /// Mean IoU over the classes that are present (`None` when none is).
    pub miou_present: Option<f64>,
    /// The counts per class name.
    pub counts: BTreeMap<String, Counts>,
    /// Share of cells counted per class (1 except for `reliable`).
    pub coverage: BTreeMap<String, f64>,
}

impl HeadReport {
    /// The report of per-class `counts` (in [`BevClass::ALL`] order), `covered` cells of
    /// `cells` per class.
    ///
    /// ```
    /// use nrseg::eval::{Counts, HeadReport};
    /// let c = |tp, fp, fn_| Counts { tp, fp, fn_ };
    /// // IoUs 1/2, 1, absent, 0, 1/4, 1/3.
    /// let counts = [c(1, 1, 0), c(2, 0, 0), c(0, 0, 0), c(0, 3, 0), c(1, 2, 1), c(1, 1, 1)];
    /// let r = HeadReport::new(&counts, &[10; 6], 10);
    /// let sum = 0.5 + 1.0 + 0.0 + 0.25 + 1.0 / 3.0;
    /// assert!((r.miou - sum / 6.0).abs() < 1e-12);
    /// assert!((r.miou_present.unwrap() - sum / 5.0).abs() < 1e-12);
    /// assert_eq!(r.iou["walkway"], None);
    /// ```
    pub fn new(counts: &[Counts], covered: &[u64], cells: u64) -> Self {
        let names = BevClass::ALL.map(BevClass::name);
        let ious: Vec<Option<f64>> = counts.iter().map(Counts::iou).collect();
        let defined: Vec<f64> = ious.iter().flatten().copied().collect();
        HeadReport {
            iou: names.iter().zip(&ious).map(|(n, v)| ((*n).to_owned(), *v)).collect(),
            miou: defined.iter().sum::<f64>() / names.len() as f64,
            miou_present: (!defined.is_empty()).then(|| defined.iter().sum::<f64>() / defined.len() as f64),
            counts: names.iter().zip(counts).map(|(n, c)| ((*n).to_owned(), *c)).collect(),
            coverage: names
                .iter()
                .zip(covered)
                .map(|(n, &c)| ((*n).to_owned(), c as f64 / cells.max(1) as f64))
                .collect(),
        }
    }
}

/// The evaluation of a checkpoint on a split.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// The checkpoint JSON.
    pub checkpoint: PathBuf,
    /// Its iteration.
    pub iteration: u64,
    /// The network evaluated.
    pub weights: Weights,
    /// The split key.
    pub split: String,
    /// Its scenes.
    pub scenes: Vec<String>,
    /// Frames evaluated.
    pub samples: usize,
    /// The probability threshold (0.5).
    pub threshold: f64,
    /// The uncertainty below which the Dirichlet head is read (0.45).
    pub uncertainty_threshold: f64,
    /// The view the frames were seen in (the run's `--eval-view`).
    pub eval_view: crate::data::views::EvalView,
    /// The rule the labels were rasterized by (the run's `--raster`).
    pub raster: pgcm::bev::RasterRule,
    /// Synthetic frames of the run (its manifests, Mix and `--synthetic-frames` applied) that
    /// come from the evaluated scenes; `None` when the manifests cannot be read here.
    pub synthetic_frames_from_eval_scenes: Option<usize>,
    /// `σ(D_m) > 0.5`, the multinomial head.
    pub sigmoid: HeadReport,
    /// `α / S > 0.5` over the whole map, the Dirichlet head.
    pub dirichlet: HeadReport,
    /// The fused prediction (an extra readout).
    pub fused: HeadReport,
    /// The Dirichlet head where it is reliable (an extra readout).
    pub reliable: HeadReport,
}

/// Per-class counts of `pred` against `label` where `mask` holds, all bool `[B, C, X, Y]`,
/// summed over the batch and the cells.
pub fn counts(pred: &Tensor, label: &Tensor, mask: Option<&Tensor>) -> Result<Vec<Counts>, tch::TchError> {
    let sum = |t: Tensor| {
        let t = match mask {
            Some(m) => t.f_logical_and(m)?,
            None => t,
        };
        per_class(&t)
    };
    let tp = sum(pred.f_logical_and(label)?)?;
    let fp = sum(pred.f_logical_and(&label.logical_not())?)?;
    let fn_ = sum(pred.logical_not().f_logical_and(label)?)?;
    Ok((0..tp.len()).map(|c| Counts { tp: tp[c] as u64, fp: fp[c] as u64, fn_: fn_[c] as u64 }).collect())
}

/// The number of true cells per class of a bool `[B, C, X, Y]`.
fn per_class(t: &Tensor) -> Result<Vec<i64>, tch::TchError> {
    Vec::<i64>::try_from(t.f_sum_dim_intlist(&[0_i64, 2, 3][..], false, Kind::Int64)?.to_device(Device::Cpu))
}

fn add(into: &mut [Counts], batch: &[Counts]) {
    for (c, b) in into.iter_mut().zip(batch) {
        c.tp += b.tp;
        c.fp += b.fp;
        c.fn_ += b.fn_;
    }
}

/// Evaluates a checkpoint; see the module docs for what is counted (and how several ranks
/// share the work).
///
/// A rank that fails ends its process; the others then fail in the sum of the counts, naming
/// it ([`nrseg_dist::DistError::Collective`]).
pub fn evaluate(options: &EvalOptions) -> Result<EvalReport, TrainError> {
    let parallel = Parallel::join(&options.dist, options.device)?;
    let parallel = parallel.as_ref();
    let json = checkpoint::resolve(&options.checkpoint)?;
    let (meta, tensors) = checkpoint::load(&json)?;
    // The settings a checkpoint records are checked as the flags that set them were: a
    // hand-edited grid or rate must not reach the allocator.
    meta.settings.validate().map_err(|e| TrainError::Setting(format!("{}: {e}", json.display())))?;
    let mut settings = meta.settings.clone();
    if let Some(d) = &options.dataroot {
        settings.dataroot.clone_from(d);
    }
    if let Some(v) = &options.version {
        settings.version.clone_from(v);
    }
    if options.splits_file.is_some() {
        settings.splits_file.clone_from(&options.splits_file);
    }
    let weights = options.weights.unwrap_or(if meta.teacher { Weights::Teacher } else { Weights::Student });
    let prefix = match weights {
        Weights::Student => "student",
        Weights::Teacher if meta.teacher => "teacher",
        Weights::Teacher => return Err(TrainError::Setting(format!("{} has no teacher", json.display()))),
    };
    let vs = VarStore::new(options.device);
    let net = Lss::new(&vs.root(), &settings.model)?;
    checkpoint::restore(&vs, &tensors, prefix, &json)?;
    let reference = Reference::open(&settings.dataroot, &settings.version, settings.reference_settings())
        .map_err(DataError::from)?;
    let splits = SplitsFile::for_dataset(&settings.dataroot, settings.splits_file.as_deref())?;
    let split = options.split.clone().unwrap_or_else(|| settings.task.eval_split());
    let (scenes, samples, mine) = {
        let lists = SceneLists::new(&splits, &reference.index)?;
        let scenes = lists.scenes(&split)?;
        let samples = lists.samples(&scenes);
        let block = parallel.map_or(0..scenes.len(), |p| p.shard().block(scenes.len()));
        let mine = lists.samples(&scenes[block]);
        (scenes, samples, mine)
    };
    let from_eval_scenes = match settings.synthetic_pool(&reference.index) {
        Ok(pool) => Some(crate::data::splits::overlap(&pool, &scenes).frames),
        Err(e) => {
            tracing::warn!("cannot count the run's synthetic frames from the evaluated scenes: {e}");
            None
        }
    };
    let dataset = Arc::new(Dataset {
        reference,
        synthetic: SyntheticSet::default(),
        input_size: settings.input_size(),
        pv_stride: None,
        pv_masks: None,
        pv_labels: crate::data::perspective::PvLabelSource::default(),
        views: settings.views(),
        camera_pose: settings.camera_pose,
        depth: None,
    });
    // A streaming model sees each scene's frames in order, one at a time, with its state.
    let streaming = settings.model.temporal;
    let planner = EvalPlanner::new(mine, if streaming { 1 } else { options.batch });
    let mut memory = StreamMemory::default();
    let plan: Arc<dyn Planner> = Arc::new(planner.clone());
    let loader = Loader::start(&dataset, &plan, 0..planner.batches(), options.workers, 2)?;
    let grid_spec = settings.model.voxels.grid;
    let grid = grid_spec.size;
    let classes = BevClass::ALL.len();
    let [mut sigmoid, mut dirichlet, mut fused, mut reliable] =
        std::array::from_fn(|_| vec![Counts::default(); classes]);
    let mut covered = vec![0_u64; classes];
    let mut cells = 0_u64;
    if let Some(dir) = &options.png {
        std::fs::create_dir_all(dir).map_err(|source| CheckpointError::Io { path: dir.clone(), source })?;
    }
    for batch in loader {
        let batch = batch?;
        let cameras = batch.source_cameras(dataset.input_size, options.device)?;
        let labels = batch.labels(grid, options.device)?.gt(0.5);
        let out = if streaming {
            let frames: Vec<StreamFrame> = batch
                .stream_frames()
                .0
                .into_iter()
                .map(|f| StreamFrame {
                    previous: dataset.reference.index.sample(f.sample).ok().and_then(|s| s.prev),
                    ..f
                })
                .collect();
            let (history, _) = memory.history(
                &frames,
                &grid_spec,
                settings.model.camera_channels,
                options.device,
                settings.stream_align,
            );
            let out = tch::no_grad(|| net.forward_full(&cameras, Some(&history), false));
            if let Some(fused) = &out.fused {
                memory.store(&frames, fused);
            }
            out.heads
        } else {
            tch::no_grad(|| net.forward(&cameras, false))
        };
        let p_m = out.probabilities();
        let maps = settings.clusters.maps(&out.dirichlet_logits)?;
        let mask = maps.reliable(RELIABLE_UNCERTAINTY);
        let p_fused = maps.fuse(&p_m, RELIABLE_UNCERTAINTY)?;
        add(&mut sigmoid, &counts(&p_m.gt(THRESHOLD), &labels, None)?);
        add(&mut dirichlet, &counts(&maps.probability.gt(THRESHOLD), &labels, None)?);
        add(&mut fused, &counts(&p_fused.gt(THRESHOLD), &labels, None)?);
        add(&mut reliable, &counts(&maps.probability.gt(THRESHOLD), &labels, Some(&mask))?);
        for (c, n) in covered.iter_mut().zip(per_class(&mask)?) {
            *c += n as u64;
        }
        cells += (labels.size()[0] as usize * grid * grid) as u64;
        if let Some(dir) = &options.png {
            for (i, plan) in batch.plan.source.iter().enumerate() {
                let i = i as i64;
                write_pngs(dir, &plan.sample.to_string(), &p_m.get(i), &p_fused.get(i), &maps.uncertainty.get(i))?;
            }
        }
    }
    if let Some(p) = parallel {
        // Every count in one vector: the four readouts' (tp, fp, fn) per class, the coverage,
        // the cells.
        let mut all: Vec<u64> = Vec::with_capacity(4 * 3 * classes + classes + 1);
        for readout in [&sigmoid, &dirichlet, &fused, &reliable] {
            all.extend(readout.iter().flat_map(|c| [c.tp, c.fp, c.fn_]));
        }
        all.extend(&covered);
        all.push(cells);
        p.sum(&mut all)?;
        let mut at = all.chunks_exact(3);
        for readout in [&mut sigmoid, &mut dirichlet, &mut fused, &mut reliable] {
            for c in readout.iter_mut() {
                let v = at.next().expect("counted above");
                *c = Counts { tp: v[0], fp: v[1], fn_: v[2] };
            }
        }
        covered.copy_from_slice(&all[4 * 3 * classes..4 * 3 * classes + classes]);
        cells = all[all.len() - 1];
    }
    Ok(EvalReport {
        checkpoint: json,
        iteration: meta.iteration,
        weights,
        split,
        scenes,
        samples: samples.len(),
        threshold: THRESHOLD,
        uncertainty_threshold: RELIABLE_UNCERTAINTY,
        eval_view: settings.eval_view,
        raster: settings.raster,
        synthetic_frames_from_eval_scenes: from_eval_scenes,
        sigmoid: HeadReport::new(&sigmoid, &vec![cells; classes], cells),
        dirichlet: HeadReport::new(&dirichlet, &vec![cells; classes], cells),
        fused: HeadReport::new(&fused, &vec![cells; classes], cells),
        reliable: HeadReport::new(&reliable, &covered, cells),
    })
}

/// Colours of the classes in prediction images, painted in class order over black.
const PALETTE: [[u8; 3]; 6] =
    [[128, 64, 128], [240, 240, 240], [244, 35, 232], [220, 20, 60], [230, 220, 40], [255, 140, 0]];

/// Writes `<token>_multinomial.png` and `<token>_fused.png` (classes over 0.5 painted in class
/// order) and `<token>_uncertainty.png` (the six classes' `u` side by side, white = 1). Rows are
/// grid rows (ego x, the front at the bottom), columns ego y, as `pgcm-score masks` writes BEV.
fn write_pngs(dir: &Path, token: &str, p_m: &Tensor, p_fused: &Tensor, uncertainty: &Tensor) -> Result<(), TrainError> {
    let to_vec =
        |t: &Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1)).expect("f32");
    let size = p_m.size();
    let (c, h, w) = (size[0] as usize, size[1] as usize, size[2] as usize);
    let composite = |p: &[f32]| {
        let mut img = image::RgbImage::new(w as u32, h as u32);
        for (class, colour) in PALETTE.iter().enumerate().take(c) {
            for (i, &v) in p[class * h * w..(class + 1) * h * w].iter().enumerate() {
                if f64::from(v) > THRESHOLD {
                    img.put_pixel((i % w) as u32, (i / w) as u32, image::Rgb(*colour));
                }
            }
        }
        img
    };
    let u = to_vec(uncertainty);
    let mut tiles = image::GrayImage::new((w * c) as u32, h as u32);
    for class in 0..c {
        for (i, &v) in u[class * h * w..(class + 1) * h * w].iter().enumerate() {
            tiles.put_pixel(
                (class * w + i % w) as u32,
                (i / w) as u32,
                image::Luma([(v.clamp(0.0, 1.0) * 255.0).round() as u8]),
            );
        }
    }
    let write = |name: String, img: image::DynamicImage| -> Result<(), TrainError> {
        let path = dir.join(name);
        let mut bytes = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
            .map_err(|e| TrainError::Setting(format!("encoding {}: {e}", path.display())))?;
        Ok(checkpoint::atomic_write(&path, &bytes)?)
    };
    write(format!("{token}_multinomial.png"), composite(&to_vec(p_m)).into())?;
    write(format!("{token}_fused.png"), composite(&to_vec(p_fused)).into())?;
    write(format!("{token}_uncertainty.png"), tiles.into())
}
