//! Mask2Former semantic segmentation through ONNX Runtime (M_s of PGCM).
//!
//! The model contract is the Hugging Face Mask2Former export (FACTS.md section 5): input
//! `pixel_values` f32 `[B, 3, H, W]` (ImageNet-normalised RGB), outputs `class_queries_logits`
//! `[B, Q, K + 1]` (the last class is "no object") and `masks_queries_logits`
//! `[B, Q, H/4, W/4]`. Extra outputs are ignored; a batch fixed at 1 is run image by image.
//! The three stages are separate so a pipeline can run pre- and post-processing on worker
//! threads around a single inference thread: [`preprocess`] (image -> network input, NRSeg's
//! resizes by default), [`Segmenter::infer`], [`postprocess`] (logits -> trainIds, detectron2's
//! order by default).
//!
//! The contract is checked when the model is opened, so a wrong export fails at start-up
//! instead of scoring every frame with a meaningless R: the class count must be the 19
//! Cityscapes trainIds (or what [`SegmenterOptions::classes`] says), and a fixed spatial size
//! must be the size the pipeline feeds.

use std::path::{Path, PathBuf};

use ndarray::{Array4, ArrayViewD, Axis};
use ort::session::Session;
use ort::value::{Tensor, TensorElementType, ValueType};

use crate::runtime::Runtime;

pub mod postprocess;
pub mod preprocess;

pub use postprocess::{Postprocess, semantic_map};
pub use preprocess::{IMAGENET_MEAN, IMAGENET_STD, Preprocess};

/// The Cityscapes trainIds M_s is defined on (FACTS.md section 4): 0 road ... 18 bicycle.
pub const CITYSCAPES_CLASSES: usize = 19;
/// The trainIds NRSeg's road mask is made of: Cityscapes road only.
pub const CITYSCAPES_ROAD_IDS: [u8; 1] = [0];

/// How M_s was produced, step by step, as `pgcm.score_settings` and the real-image cache's key
/// record it: R's level depends on every one of these, so two runs are comparable only when
/// they agree.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SegmentationRecord {
    /// The network input (width, height).
    pub network_input: (u32, u32),
    /// The resizes from the stored image to the network input, in order, with their filters.
    pub resizes: Vec<String>,
    /// The normalisation of the network input.
    pub normalisation: String,
    /// The post-processing from the query logits to the trainId map, in order.
    pub postprocess_order: Vec<String>,
    /// The trainId map's size (width, height): the scoring size.
    pub output: (u32, u32),
}

impl SegmentationRecord {
    /// The record of `preprocess` and `postprocess` producing trainIds at `output`.
    ///
    /// ```
    /// use pgcm::segment::{Postprocess, Preprocess, SegmentationRecord};
    /// let r = SegmentationRecord::of(Preprocess::Nrseg, Postprocess::Detectron2, (384, 256));
    /// assert_eq!(r.network_input, (1536, 1024));
    /// assert!(r.resizes[0].contains("BICUBIC") && r.postprocess_order[0].contains("1536x1024"));
    /// ```
    pub fn of(preprocess: Preprocess, postprocess: Postprocess, output: (u32, u32)) -> Self {
        let (nw, nh) = preprocess.network_size();
        let resizes = match preprocess {
            Preprocess::Nrseg => {
                let (iw, ih) = preprocess::NRSEG_IMAGE_SIZE;
                vec![
                    format!("image -> {iw}x{ih}: Pillow BICUBIC (horizontal pass first, uint8 rounding)"),
                    format!(
                        "{iw}x{ih} -> {nw}x{nh}: Pillow BILINEAR (detectron2 ResizeShortestEdge {}, max {})",
                        preprocess::CITYSCAPES_MIN_SIZE_TEST,
                        preprocess::CITYSCAPES_MAX_SIZE_TEST
                    ),
                ]
            }
            Preprocess::Direct { .. } => vec![format!("image -> {nw}x{nh}: Pillow BILINEAR")],
        };
        let (uw, uh) = postprocess.upsampled_size((nw, nh));
        let (ow, oh) = output;
        let postprocess_order = vec![
            format!("mask logits ({}x{}) -> {uw}x{uh}: bilinear, align_corners=false", nw / 4, nh / 4),
            "sigmoid".to_owned(),
            "class scores: sum over queries of softmax(class logits) without no-object times the mask".to_owned(),
            format!("class scores -> {ow}x{oh}: bilinear, align_corners=false"),
            "argmax (the lowest class wins ties)".to_owned(),
        ];
        SegmentationRecord {
            network_input: (nw, nh),
            resizes,
            normalisation: "RGB / 255, ImageNet mean (0.485, 0.456, 0.406) and std (0.229, 0.224, 0.225)".to_owned(),
            postprocess_order,
            output,
        }
    }
}

/// Errors opening or running the segmenter.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    /// ONNX Runtime refused the model or the session options.
    #[error("cannot open segmentation model {path}: {source}")]
    Open {
        /// The model file.
        path: PathBuf,
        /// The ONNX Runtime error.
        source: ort::Error,
    },
    /// The model's inputs or outputs are not a Mask2Former export's.
    #[error("segmentation model {path} is not a Mask2Former export: {problem}")]
    Signature {
        /// The model file.
        path: PathBuf,
        /// What does not match.
        problem: String,
    },
    /// The model's class count is not the one the scorer was told to expect.
    #[error(
        "segmentation model {path} has {found} classes (+1 no-object), not the {expected} {what}; export a \
         Cityscapes semantic checkpoint (scripts/export_mask2former.py), or give --num-classes {found} and \
         --road-ids with the road classes of its label set"
    )]
    Classes {
        /// The model file.
        path: PathBuf,
        /// K found in the model.
        found: usize,
        /// K expected.
        expected: usize,
        /// What the expected classes are.
        what: &'static str,
    },
    /// A fixed-size export whose size differs from what the pipeline feeds.
    #[error(
        "segmentation model {path} was exported for a fixed {}x{} input, but the scorer feeds {}x{} ({feeds}); \
         re-export it at that size (`.venv/bin/python scripts/export_mask2former.py ... --width {} --height {}`) \
         or choose a preprocessing that feeds {}x{} (`--preprocess direct --input-size {}x{}`)",
        .fixed.0, .fixed.1, .fed.0, .fed.1, .fed.0, .fed.1, .fixed.0, .fixed.1, .fixed.0, .fixed.1
    )]
    InputSize {
        /// The model file.
        path: PathBuf,
        /// The export's (width, height).
        fixed: (u32, u32),
        /// What the pipeline feeds (width, height).
        fed: (u32, u32),
        /// How the fed size comes about.
        feeds: String,
    },
    /// The requested execution provider could not be registered.
    #[error("cannot use {device} for {path}: {reason}")]
    Device {
        /// The model file.
        path: PathBuf,
        /// The device asked for.
        device: String,
        /// Why not.
        reason: String,
    },
    /// Inference failed.
    #[error("inference failed: {0}")]
    Run(#[from] ort::Error),
}

/// Where inference runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Device {
    /// ONNX Runtime's CPU provider.
    Cpu,
    /// The CUDA provider on GPU `n`.
    Cuda(u32),
}

impl std::str::FromStr for Device {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Device::Cuda)
                .ok_or_else(|| format!("unknown device `{s}` (expected cpu, cuda or cuda:N)")),
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            Device::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Session options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SegmenterOptions {
    /// Execution provider.
    pub device: Device,
    /// Intra-op threads (0: ONNX Runtime's default).
    pub threads: usize,
    /// What the pipeline feeds the model; an export with a fixed spatial size must have
    /// exactly its [`Preprocess::network_size`].
    pub preprocess: Preprocess,
    /// The number of semantic classes K the model must have (without "no object").
    pub classes: usize,
}

impl Default for SegmenterOptions {
    fn default() -> Self {
        SegmenterOptions {
            device: Device::Cpu,
            threads: 0,
            preprocess: Preprocess::default(),
            classes: CITYSCAPES_CLASSES,
        }
    }
}

/// One image's raw model outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryLogits {
    /// Number of queries Q.
    pub queries: usize,
    /// K + 1 (the last is "no object").
    pub classes_with_void: usize,
    /// `[Q, K + 1]`, row-major.
    pub class_logits: Vec<f32>,
    /// Mask height.
    pub mask_height: usize,
    /// Mask width.
    pub mask_width: usize,
    /// `[Q, h, w]`, row-major.
    pub mask_logits: Vec<f32>,
}

/// What a model's ONNX signature says (`None` where an axis is symbolic).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Signature {
    /// Every input: name and shape (-1 for a symbolic axis).
    pub inputs: Vec<(String, Vec<i64>)>,
    /// Every output: name and shape.
    pub outputs: Vec<(String, Vec<i64>)>,
    /// A fixed batch size.
    pub fixed_batch: Option<usize>,
    /// A fixed input (width, height).
    pub fixed_size: Option<(u32, u32)>,
    /// K, the semantic classes without "no object".
    pub classes: Option<usize>,
    /// Q, the queries (`None` unless both outputs fix it).
    pub queries: Option<usize>,
}

impl Signature {
    /// Reads and checks the signature of an opened session (a Mask2Former export's, FACTS.md
    /// section 5).
    fn read(session: &Session, path: &Path) -> Result<Self, SegmentError> {
        let sig = |problem: String| SegmentError::Signature { path: path.to_path_buf(), problem };
        let list = |outlets: &[ort::value::Outlet]| -> Vec<(String, Vec<i64>)> {
            outlets.iter().map(|o| (o.name().to_owned(), tensor_shape(o.dtype()).unwrap_or_default())).collect()
        };
        let (inputs, outputs) = (list(session.inputs()), list(session.outputs()));
        // Element types are checked here, not at the first inference: an int64 or f16 export
        // would otherwise pass start-up and fail every batch.
        for (outlets, name) in [
            (session.inputs(), "pixel_values"),
            (session.outputs(), "class_queries_logits"),
            (session.outputs(), "masks_queries_logits"),
        ] {
            if let Some(o) = outlets.iter().find(|o| o.name() == name)
                && let ValueType::Tensor { ty, .. } = o.dtype()
                && *ty != TensorElementType::Float32
            {
                return Err(sig(format!("`{name}` must be float32, found {ty}")));
            }
        }
        let find =
            |set: &[(String, Vec<i64>)], name: &str, rank: usize, what: &str| -> Result<Vec<i64>, SegmentError> {
                let all = set.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(", ");
                let (_, s) = set
                    .iter()
                    .find(|(n, _)| n == name)
                    .ok_or_else(|| sig(format!("no {what} `{name}` ({what}s: {all})")))?;
                if s.len() == rank {
                    Ok(s.clone())
                } else {
                    Err(sig(format!("`{name}` must have rank {rank}, found {s:?}")))
                }
            };
        let ishape = find(&inputs, "pixel_values", 4, "input")?;
        if ishape[1] != 3 && ishape[1] != -1 {
            return Err(sig(format!("`pixel_values` must be [B, 3, H, W], found {ishape:?}")));
        }
        let cshape = find(&outputs, "class_queries_logits", 3, "output")?;
        let mshape = find(&outputs, "masks_queries_logits", 4, "output")?;
        if cshape[1] > 0 && mshape[1] > 0 && cshape[1] != mshape[1] {
            return Err(sig(format!(
                "`class_queries_logits` has {} queries and `masks_queries_logits` {}: they must agree",
                cshape[1], mshape[1]
            )));
        }
        if cshape[2] != -1 && cshape[2] < 2 {
            return Err(sig(format!("`class_queries_logits` needs K + 1 >= 2 classes, found {cshape:?}")));
        }
        let fixed = |v: i64| (v > 0).then_some(v as usize);
        Ok(Signature {
            fixed_batch: fixed(ishape[0]),
            fixed_size: fixed(ishape[3]).zip(fixed(ishape[2])).map(|(w, h)| (w as u32, h as u32)),
            classes: fixed(cshape[2]).map(|k1| k1 - 1),
            // Known only when both outputs fix it (they agree, checked above).
            queries: fixed(cshape[1]).filter(|_| mshape[1] > 0),
            inputs,
            outputs,
        })
    }

    /// The signature of the model file, read with ONNX Runtime's CPU provider (no contract check).
    pub fn of_file(rt: &Runtime, model: &Path) -> Result<Self, SegmentError> {
        let (session, _) = session(rt, model, Device::Cpu, 0)?;
        Signature::read(&session, model)
    }
}

/// A loaded, validated segmentation model.
pub struct Segmenter {
    session: Session,
    path: PathBuf,
    /// Images per run: `None` for a dynamic batch.
    fixed_batch: Option<usize>,
    /// Input (width, height).
    pub input_size: (u32, u32),
    /// Number of semantic classes K.
    pub classes: usize,
    /// The execution provider in use, as ONNX Runtime names it.
    pub provider: &'static str,
}

impl std::fmt::Debug for Segmenter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segmenter")
            .field("path", &self.path)
            .field("fixed_batch", &self.fixed_batch)
            .field("input_size", &self.input_size)
            .field("classes", &self.classes)
            .field("provider", &self.provider)
            .finish_non_exhaustive()
    }
}

fn tensor_shape(t: &ValueType) -> Option<Vec<i64>> {
    match t {
        ValueType::Tensor { shape, .. } => Some(shape.to_vec()),
        _ => None,
    }
}

/// An ONNX Runtime session of `model` on `device`, and the provider's name.
fn session(
    rt: &Runtime,
    model: &Path,
    device: Device,
    threads: usize,
) -> Result<(Session, &'static str), SegmentError> {
    let open_err = |source: ort::Error| SegmentError::Open { path: model.to_path_buf(), source };
    if !model.is_file() {
        let problem = if model.is_dir() { "is a directory, not an ONNX file" } else { "the file does not exist" };
        return Err(SegmentError::Signature { path: model.to_path_buf(), problem: problem.into() });
    }
    let mut builder = Session::builder(&rt.env).map_err(open_err)?;
    if threads > 0 {
        builder = builder.with_intra_threads(threads).map_err(|e| open_err(e.into()))?;
    }
    let provider = match device {
        Device::Cpu => "CPUExecutionProvider",
        Device::Cuda(n) => {
            builder = with_cuda(builder, n, model)?;
            "CUDAExecutionProvider"
        }
    };
    Ok((builder.commit_from_file(model).map_err(open_err)?, provider))
}

impl Segmenter {
    /// Opens `model`, checks its signature and the contract: a fixed input size must be what
    /// `options.preprocess` produces, and K must be `options.classes` (read from a run on a blank image
    /// when the export leaves K symbolic).
    pub fn open(rt: &Runtime, model: &Path, options: &SegmenterOptions) -> Result<Self, SegmentError> {
        let (session, provider) = session(rt, model, options.device, options.threads)?;
        let sig = Signature::read(&session, model)?;
        let input_size = options.preprocess.network_size();
        if let Some(fixed) = sig.fixed_size.filter(|&f| f != input_size) {
            return Err(SegmentError::InputSize {
                path: model.to_path_buf(),
                fixed,
                fed: input_size,
                feeds: options.preprocess.describe(),
            });
        }
        let mut seg = Segmenter {
            session,
            path: model.to_path_buf(),
            fixed_batch: sig.fixed_batch,
            input_size,
            classes: sig.classes.unwrap_or(0),
            provider,
        };
        // A symbolic K or Q is read (and Q's agreement checked) on a blank image, so that a
        // broken export fails here (exit 3) and not at the first batch (exit 4).
        if sig.classes.is_none() || sig.queries.is_none() {
            let (w, h) = input_size;
            seg.infer(&[&vec![0f32; 3 * (w * h) as usize]])?;
        }
        if seg.classes != options.classes {
            let what = if options.classes == CITYSCAPES_CLASSES {
                "Cityscapes trainIds M_s is defined on"
            } else {
                "classes given by --num-classes"
            };
            return Err(SegmentError::Classes {
                path: model.to_path_buf(),
                found: seg.classes,
                expected: options.classes,
                what,
            });
        }
        Ok(seg)
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Images per run when the export fixes the batch (real exports usually fix it at 1);
    /// `None` for a dynamic batch. [`Segmenter::infer`] splits larger batches accordingly.
    pub fn fixed_batch(&self) -> Option<usize> {
        self.fixed_batch
    }

    /// Runs a batch of preprocessed images (each `3 * H * W` values, see [`Preprocess::run`]).
    pub fn infer(&mut self, images: &[&[f32]]) -> Result<Vec<QueryLogits>, SegmentError> {
        let (w, h) = (self.input_size.0 as usize, self.input_size.1 as usize);
        let chunk = self.fixed_batch.unwrap_or(images.len().max(1));
        let mut out = Vec::with_capacity(images.len());
        for group in images.chunks(chunk) {
            let mut batch = Array4::<f32>::zeros((chunk.max(group.len()), 3, h, w));
            for (mut slot, img) in batch.axis_iter_mut(Axis(0)).zip(group) {
                slot.as_slice_mut().expect("contiguous").copy_from_slice(img);
            }
            let outputs = self.session.run(ort::inputs!["pixel_values" => Tensor::from_array(batch)?])?;
            let classes = outputs["class_queries_logits"].try_extract_array::<f32>()?;
            let masks = outputs["masks_queries_logits"].try_extract_array::<f32>()?;
            for b in 0..group.len() {
                out.push(
                    split_logits(&classes, &masks, b)
                        .map_err(|problem| SegmentError::Signature { path: self.path.clone(), problem })?,
                );
            }
        }
        if let Some(first) = out.first() {
            self.classes = first.classes_with_void - 1;
        }
        Ok(out)
    }
}

#[cfg(feature = "cuda")]
fn with_cuda(
    builder: ort::session::builder::SessionBuilder,
    device: u32,
    model: &Path,
) -> Result<ort::session::builder::SessionBuilder, SegmentError> {
    let ep = ort::ep::CUDA::default().with_device_id(device as i32).build().error_on_failure();
    builder.with_execution_providers([ep]).map_err(|e| SegmentError::Device {
        path: model.to_path_buf(),
        device: format!("cuda:{device}"),
        reason: format!("{e} (is onnxruntime-gpu installed, `just setup-gpu`, and is GPU {device} visible?)"),
    })
}

#[cfg(not(feature = "cuda"))]
fn with_cuda(
    _builder: ort::session::builder::SessionBuilder,
    device: u32,
    model: &Path,
) -> Result<ort::session::builder::SessionBuilder, SegmentError> {
    Err(SegmentError::Device {
        path: model.to_path_buf(),
        device: format!("cuda:{device}"),
        reason: "this pgcm-score was built without CUDA support; rebuild with `--features cuda` after `just setup-gpu`"
            .into(),
    })
}

/// Copies image `b` of a batch out of the two output arrays.
fn split_logits(classes: &ArrayViewD<'_, f32>, masks: &ArrayViewD<'_, f32>, b: usize) -> Result<QueryLogits, String> {
    let (cs, ms) = (classes.shape(), masks.shape());
    if cs.len() != 3 || ms.len() != 4 || cs[1] != ms[1] || cs[0] <= b || ms[0] <= b {
        return Err(format!("output shapes {cs:?} and {ms:?} do not agree on [B, Q]"));
    }
    Ok(QueryLogits {
        queries: cs[1],
        classes_with_void: cs[2],
        class_logits: classes.index_axis(Axis(0), b).iter().copied().collect(),
        mask_height: ms[2],
        mask_width: ms[3],
        mask_logits: masks.index_axis(Axis(0), b).iter().copied().collect(),
    })
}
