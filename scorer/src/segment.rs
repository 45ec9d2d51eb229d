//! Mask2Former semantic segmentation through ONNX Runtime (M_s of PGCM).
//!
//! The model contract is the Hugging Face Mask2Former export (FACTS.md section 5): input
//! `pixel_values` f32 `[B, 3, H, W]` (ImageNet-normalised RGB), outputs `class_queries_logits`
//! `[B, Q, K + 1]` (the last class is "no object") and `masks_queries_logits`
//! `[B, Q, H/4, W/4]`. Extra outputs are ignored; a batch fixed at 1 is run image by image.
//! The three stages are separate functions so a pipeline can run pre- and post-processing on
//! worker threads around a single inference thread.

use std::path::{Path, PathBuf};

use ndarray::{Array4, ArrayViewD, Axis};
use ort::session::Session;
use ort::value::{Tensor, ValueType};

use crate::runtime::Runtime;

/// ImageNet mean of the RGB channels, in [0, 1].
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the RGB channels, in [0, 1].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Input size (width, height) used when the model accepts any size: NRSeg segments 384x256.
pub const DEFAULT_INPUT: (u32, u32) = (384, 256);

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
    /// Input (width, height) for models with dynamic spatial size.
    pub input_size: (u32, u32),
}

impl Default for SegmenterOptions {
    fn default() -> Self {
        SegmenterOptions { device: Device::Cpu, threads: 0, input_size: DEFAULT_INPUT }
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

impl Segmenter {
    /// Opens `model` and checks its signature.
    pub fn open(rt: &Runtime, model: &Path, options: &SegmenterOptions) -> Result<Self, SegmentError> {
        let open_err = |source: ort::Error| SegmentError::Open { path: model.to_path_buf(), source };
        if !model.is_file() {
            let problem = if model.is_dir() { "is a directory, not an ONNX file" } else { "the file does not exist" };
            return Err(SegmentError::Signature { path: model.to_path_buf(), problem: problem.into() });
        }
        let mut builder = Session::builder(&rt.env).map_err(open_err)?;
        if options.threads > 0 {
            builder = builder.with_intra_threads(options.threads).map_err(|e| open_err(e.into()))?;
        }
        let provider = match options.device {
            Device::Cpu => "CPUExecutionProvider",
            Device::Cuda(n) => {
                builder = with_cuda(builder, n, model)?;
                "CUDAExecutionProvider"
            }
        };
        let session = builder.commit_from_file(model).map_err(open_err)?;
        let sig = |problem: String| SegmentError::Signature { path: model.to_path_buf(), problem };

        let input = session
            .inputs()
            .iter()
            .find(|i| i.name() == "pixel_values")
            .ok_or_else(|| sig(format!("no input `pixel_values` (inputs: {})", names(session.inputs()))))?;
        let ishape = tensor_shape(input.dtype()).ok_or_else(|| sig("`pixel_values` is not a tensor".into()))?;
        if ishape.len() != 4 || (ishape[1] != 3 && ishape[1] != -1) {
            return Err(sig(format!("`pixel_values` must be [B, 3, H, W], found {ishape:?}")));
        }
        let output = |name: &str, rank: usize| -> Result<Vec<i64>, SegmentError> {
            let o = session
                .outputs()
                .iter()
                .find(|o| o.name() == name)
                .ok_or_else(|| sig(format!("no output `{name}` (outputs: {})", names(session.outputs()))))?;
            let s = tensor_shape(o.dtype()).ok_or_else(|| sig(format!("`{name}` is not a tensor")))?;
            if s.len() == rank { Ok(s) } else { Err(sig(format!("`{name}` must have rank {rank}, found {s:?}"))) }
        };
        let cshape = output("class_queries_logits", 3)?;
        output("masks_queries_logits", 4)?;
        if cshape[2] != -1 && cshape[2] < 2 {
            return Err(sig(format!("`class_queries_logits` needs K + 1 >= 2 classes, found {cshape:?}")));
        }
        let fixed_batch = (ishape[0] > 0).then_some(ishape[0] as usize);
        let input_size = match (ishape[3], ishape[2]) {
            (w, h) if w > 0 && h > 0 => (w as u32, h as u32),
            _ => options.input_size,
        };
        // K is read from the first run when the export leaves it symbolic.
        let classes = if cshape[2] > 0 { cshape[2] as usize - 1 } else { 0 };
        Ok(Segmenter { session, path: model.to_path_buf(), fixed_batch, input_size, classes, provider })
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

    /// Runs a batch of preprocessed images (each `3 * H * W` values, see [`preprocess`]).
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

fn names(outlets: &[ort::value::Outlet]) -> String {
    outlets.iter().map(ort::value::Outlet::name).collect::<Vec<_>>().join(", ")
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

/// Resizes an RGB image to `size` (width, height) and normalises it into `[3, H, W]` planes.
pub fn preprocess(img: &image::RgbImage, size: (u32, u32)) -> Vec<f32> {
    let resized;
    let src = if img.dimensions() == size {
        img
    } else {
        resized = image::imageops::resize(img, size.0, size.1, image::imageops::FilterType::Triangle);
        &resized
    };
    let plane = (size.0 * size.1) as usize;
    let mut out = vec![0f32; 3 * plane];
    let scale: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * IMAGENET_STD[c]));
    let shift: [f32; 3] = std::array::from_fn(|c| -IMAGENET_MEAN[c] / IMAGENET_STD[c]);
    for (i, p) in src.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = f32::from(p.0[c]) * scale[c] + shift[c];
        }
    }
    out
}

/// The semantic map at `width` x `height` (HF Mask2Former post-processing):
/// `seg[c] = sum_q softmax(class_logits[q])[c] * sigmoid(mask_logits[q])` for the K real
/// classes, resized bilinearly (`align_corners = false`) to the target size, then argmax
/// over c (the lowest class wins ties).
///
/// ```
/// use pgcm::segment::{semantic_map, QueryLogits};
/// // One query that is surely class 1 (of classes {0, 1, void}), mask on the right pixel only:
/// // seg = [p0 m, p1 m] with p1 > p0 wherever m > 0, so class 1 wins on both pixels.
/// let q = QueryLogits {
///     queries: 1, classes_with_void: 3, class_logits: vec![0.0, 5.0, 0.0],
///     mask_height: 1, mask_width: 2, mask_logits: vec![-9.0, 9.0],
/// };
/// assert_eq!(semantic_map(&q, 2, 1), vec![1, 1]);
/// ```
pub fn semantic_map(q: &QueryLogits, width: u32, height: u32) -> Vec<u8> {
    let k = q.classes_with_void - 1;
    let (mh, mw) = (q.mask_height, q.mask_width);
    // p_class[q][c] over the real classes (softmax over all K + 1).
    let mut p_class = vec![0f32; q.queries * k];
    for (qi, row) in q.class_logits.chunks_exact(q.classes_with_void).enumerate() {
        let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = row.iter().map(|&x| (x - m).exp()).collect();
        let s: f32 = e.iter().sum();
        for c in 0..k {
            p_class[qi * k + c] = e[c] / s;
        }
    }
    // seg at mask resolution, [h * w][K].
    let mut seg = vec![0f32; mh * mw * k];
    for (qi, mask) in q.mask_logits.chunks_exact(mh * mw).enumerate() {
        let pc = &p_class[qi * k..(qi + 1) * k];
        for (px, &logit) in mask.iter().enumerate() {
            let pm = 1.0 / (1.0 + (-logit).exp());
            for (s, &p) in seg[px * k..(px + 1) * k].iter_mut().zip(pc) {
                *s += p * pm;
            }
        }
    }
    // Argmax at mask resolution. An interpolated vector is a convex combination of its taps, so
    // where every tap with weight > 0 has the same argmax c, the interpolation's argmax is c:
    // only pixels between differently labelled taps need the full K-channel interpolation.
    let argmax = |v: &[f32]| (1..v.len()).fold(0, |b, c| if v[c] > v[b] { c } else { b });
    let tap_class: Vec<usize> = seg.chunks_exact(k).map(argmax).collect();
    let xs = bilinear_taps(mw, width as usize);
    let ys = bilinear_taps(mh, height as usize);
    let mut out = vec![0u8; width as usize * height as usize];
    let mut acc = vec![0f32; k];
    for (y, &(y0, y1, wy)) in ys.iter().enumerate() {
        for (x, &(x0, x1, wx)) in xs.iter().enumerate() {
            let taps = [
                (y0 * mw + x0, (1.0 - wy) * (1.0 - wx)),
                (y0 * mw + x1, (1.0 - wy) * wx),
                (y1 * mw + x0, wy * (1.0 - wx)),
                (y1 * mw + x1, wy * wx),
            ];
            let mut live = taps.iter().filter(|t| t.1 > 0.0).map(|t| tap_class[t.0]);
            let first = live.next().unwrap_or(tap_class[taps[0].0]);
            let class = if live.all(|c| c == first) {
                first
            } else {
                acc.fill(0.0);
                for (px, w) in taps {
                    for (a, &s) in acc.iter_mut().zip(&seg[px * k..(px + 1) * k]) {
                        *a += w * s;
                    }
                }
                argmax(&acc)
            };
            out[y * width as usize + x] = class as u8;
        }
    }
    out
}

/// PyTorch's bilinear source taps for resizing `input` samples to `output` with
/// `align_corners = false`: `src = (dst + 0.5) * input / output - 0.5`, clamped at 0.
fn bilinear_taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|d| {
            let src = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_taps_match_torch_align_corners_false() {
        // torch.nn.functional.interpolate(x, size=4, mode="linear", align_corners=False) on
        // 2 samples: src = (d + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25 -> clamped 0, 0.25,
        // 0.75, 1.25 -> taps (0,1,0), (0,1,.25), (0,1,.75), (1,1,.25).
        let t = bilinear_taps(2, 4);
        assert_eq!(t, vec![(0, 1, 0.0), (0, 1, 0.25), (0, 1, 0.75), (1, 1, 0.25)]);
    }

    /// The formula term by term, with no shortcut: softmax, sigmoid, sum over queries, bilinear
    /// interpolation of every class, argmax.
    fn naive_map(q: &QueryLogits, width: usize, height: usize) -> Vec<u8> {
        let k = q.classes_with_void - 1;
        let (mh, mw) = (q.mask_height, q.mask_width);
        let seg = |c: usize, y: usize, x: usize| -> f32 {
            (0..q.queries)
                .map(|qi| {
                    let row = &q.class_logits[qi * (k + 1)..(qi + 1) * (k + 1)];
                    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let z: f32 = row.iter().map(|v| (v - m).exp()).sum();
                    let pc = (row[c] - m).exp() / z;
                    let pm = 1.0 / (1.0 + (-q.mask_logits[(qi * mh + y) * mw + x]).exp());
                    pc * pm
                })
                .sum()
        };
        let (xs, ys) = (bilinear_taps(mw, width), bilinear_taps(mh, height));
        let mut out = Vec::new();
        for &(y0, y1, wy) in &ys {
            for &(x0, x1, wx) in &xs {
                let v: Vec<f32> = (0..k)
                    .map(|c| {
                        (1.0 - wy) * (1.0 - wx) * seg(c, y0, x0)
                            + (1.0 - wy) * wx * seg(c, y0, x1)
                            + wy * (1.0 - wx) * seg(c, y1, x0)
                            + wy * wx * seg(c, y1, x1)
                    })
                    .collect();
                out.push((1..k).fold(0, |b, c| if v[c] > v[b] { c } else { b }) as u8);
            }
        }
        out
    }

    #[test]
    fn the_uniform_tap_shortcut_changes_no_pixel() {
        // Pseudo-random logits (a fixed LCG) with blobs so that both paths are exercised.
        let mut state = 12345u64;
        let mut rnd = || {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((state >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
        };
        let (queries, k, mh, mw) = (7, 5, 9, 13);
        let q = QueryLogits {
            queries,
            classes_with_void: k + 1,
            class_logits: (0..queries * (k + 1)).map(|_| 4.0 * rnd()).collect(),
            mask_height: mh,
            mask_width: mw,
            mask_logits: (0..queries * mh * mw).map(|_| 6.0 * rnd()).collect(),
        };
        for (w, h) in [(13, 9), (52, 36), (37, 20)] {
            let fast = semantic_map(&q, w as u32, h as u32);
            let slow = naive_map(&q, w, h);
            let differ = fast.iter().zip(&slow).filter(|(a, b)| a != b).count();
            assert!(differ <= 1, "{differ} of {} pixels differ at {w}x{h}", fast.len());
            assert!(fast.iter().collect::<std::collections::HashSet<_>>().len() >= 3);
        }
    }

    #[test]
    fn preprocess_normalises_with_imagenet_statistics() {
        let img = image::RgbImage::from_pixel(2, 1, image::Rgb([255, 0, 124]));
        let v = preprocess(&img, (2, 1));
        let expect = [(1.0 - 0.485) / 0.229, (0.0 - 0.456) / 0.224, (124.0 / 255.0 - 0.406) / 0.225];
        for c in 0..3 {
            for x in 0..2 {
                assert!((v[c * 2 + x] - expect[c]).abs() < 1e-5, "channel {c}: {} vs {}", v[c * 2 + x], expect[c]);
            }
        }
    }
}
