//! The per-frame work of a scoring run, split at the inference boundary: [`prepare`] (decode,
//! geometry, preprocessing; runs on worker threads) and [`finish`] (post-processing, IoU, the
//! row; worker threads too). Inference runs in between on one thread.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use nrseg_schemas::Token;
use nrseg_schemas::manifest::{CameraScore, ManifestRow, STATUS_ERROR, STATUS_OK};
use nrseg_schemas::nuscenes::index::file_stem;

use crate::masks::Mask;
use crate::reference::Reference;
use crate::score::{Counts, EmptyRule, frame_score};
use crate::segment::{Postprocess, Preprocess, QueryLogits, semantic_map};
use crate::world::World;

/// Where M_s comes from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SegmentationSource {
    /// The Mask2Former model.
    Model {
        /// Image -> network input.
        preprocess: Preprocess,
        /// Query logits -> trainIds.
        postprocess: Postprocess,
    },
    /// Precomputed trainId PNGs; the template takes {root} (the world root), {camera},
    /// {basename}, {gen}.
    Masks {
        /// File template.
        template: String,
    },
}

/// What the synthetic mask is compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceMode {
    /// M_r: the projected BEV labels minus the projected boxes (the paper's PGCM).
    #[default]
    Projected,
    /// The road of the real image segmented by the same model (the paper's
    /// Mask2Former/Mask2Former ablation).
    Real,
}

/// Settings of a scoring run that shape every row.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoreSettings {
    /// Resolution (width, height) M_r and M_s are compared at.
    pub score_size: (u32, u32),
    /// Cityscapes trainIds that count as road in M_s (default: 0, road).
    pub road_train_ids: Vec<u8>,
    /// How cameras with an empty union count.
    pub empty_rule: EmptyRule,
    /// The reference side.
    pub reference: ReferenceMode,
    /// The segmentation side.
    pub segmentation: SegmentationSource,
}

/// Seconds spent per stage, summed over worker threads (nanoseconds internally).
#[derive(Debug, Default)]
pub struct StageTimes {
    /// Image and mask decoding.
    pub decode: AtomicU64,
    /// Resize and normalisation for the model.
    pub preprocess: AtomicU64,
    /// ONNX Runtime.
    pub inference: AtomicU64,
    /// Semantic maps and IoU.
    pub postprocess: AtomicU64,
    /// Index lookups, BEV labels, M_r.
    pub geometry: AtomicU64,
    /// Journal and manifest output.
    pub write: AtomicU64,
}

impl StageTimes {
    /// Runs `f`, adding its wall time to `slot`.
    pub fn time<T>(slot: &AtomicU64, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let out = f();
        slot.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
        out
    }

    /// The totals in seconds, in a fixed order: decode, preprocess, inference, postprocess,
    /// geometry, write.
    pub fn seconds(&self) -> [(&'static str, f64); 6] {
        let s = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64 * 1e-9;
        [
            ("decode", s(&self.decode)),
            ("preprocess", s(&self.preprocess)),
            ("inference", s(&self.inference)),
            ("postprocess", s(&self.postprocess)),
            ("geometry", s(&self.geometry)),
            ("write", s(&self.write)),
        ]
    }
}

/// A camera's input to segmentation.
#[derive(Debug)]
enum SegInput {
    /// A preprocessed model input.
    Tensor(Vec<f32>),
    /// A ready mask (from precomputed trainIds).
    Mask(Mask),
}

/// One camera after preparation.
#[derive(Debug)]
struct CameraPrep {
    reference: Result<RefInput, String>,
    segmented: Result<SegInput, String>,
}

#[derive(Debug)]
enum RefInput {
    Mask(Mask),
    Tensor(Vec<f32>),
}

/// A frame between preparation and inference.
#[derive(Debug)]
pub struct Prepared {
    row: ManifestRow,
    cameras: Vec<CameraPrep>,
    frame_error: Option<String>,
}

impl Prepared {
    /// The model inputs of this frame, in camera order (synthetic first, then real references).
    pub fn tensors(&self) -> Vec<&[f32]> {
        let seg = self.cameras.iter().filter_map(|c| match &c.segmented {
            Ok(SegInput::Tensor(t)) => Some(t.as_slice()),
            _ => None,
        });
        let real = self.cameras.iter().filter_map(|c| match &c.reference {
            Ok(RefInput::Tensor(t)) => Some(t.as_slice()),
            _ => None,
        });
        seg.chain(real).collect()
    }
}

fn decode(path: &Path) -> Result<image::RgbImage, String> {
    if !path.is_file() {
        return Err(format!("{} is missing", path.display()));
    }
    image::open(path).map(|i| i.to_rgb8()).map_err(|e| format!("{} cannot be decoded: {e}", path.display()))
}

/// Nearest-neighbour resize of a label map by pixel centres.
fn resize_nearest(src: &[u8], w: u32, h: u32, tw: u32, th: u32) -> Vec<u8> {
    let xs: Vec<usize> =
        (0..tw).map(|x| (((f64::from(x) + 0.5) * f64::from(w) / f64::from(tw)) as usize).min(w as usize - 1)).collect();
    let mut out = Vec::with_capacity((tw * th) as usize);
    for y in 0..th {
        let sy = (((f64::from(y) + 0.5) * f64::from(h) / f64::from(th)) as usize).min(h as usize - 1);
        let row = &src[sy * w as usize..(sy + 1) * w as usize];
        out.extend(xs.iter().map(|&x| row[x]));
    }
    out
}

fn road_mask_of(train_ids: &[u8], width: u32, height: u32, road: &[u8]) -> Mask {
    Mask { width, height, data: train_ids.iter().map(|t| u8::from(road.contains(t))).collect() }
}

/// Reads a precomputed trainId PNG and turns it into a road mask at the scoring size.
fn read_train_ids(path: &Path, settings: &ScoreSettings) -> Result<Mask, String> {
    if !path.is_file() {
        return Err(format!("{} is missing", path.display()));
    }
    let img = image::open(path).map_err(|e| format!("{} cannot be decoded: {e}", path.display()))?;
    let image::DynamicImage::ImageLuma8(ids) = img else {
        return Err(format!("{} is not an 8-bit single-channel trainId PNG", path.display()));
    };
    let (w, h) = ids.dimensions();
    let (tw, th) = settings.score_size;
    let ids = if (w, h) == (tw, th) { ids.into_raw() } else { resize_nearest(ids.as_raw(), w, h, tw, th) };
    Ok(road_mask_of(&ids, tw, th, &settings.road_train_ids))
}

/// Decodes, checks and preprocesses one frame; never fails: problems become the row's error.
pub fn prepare(
    reference: &Reference,
    world: &World,
    settings: &ScoreSettings,
    sample: Token,
    times: &StageTimes,
) -> Prepared {
    let mut row = ManifestRow {
        world: world.name.clone(),
        variant: world.variant.clone(),
        sample_token: sample.to_string(),
        cameras: vec![CameraScore::default(); nrseg_schemas::nuscenes::CAMERAS.len()],
        ..ManifestRow::default()
    };
    let fail = |row: ManifestRow, e: String| Prepared { row, cameras: Vec::new(), frame_error: Some(e) };
    let index = &reference.index;
    let geometry = StageTimes::time(&times.geometry, || -> Result<_, String> {
        let s = index.sample(sample).map_err(|e| e.to_string())?;
        let scene = index.scene(s.scene_token).map_err(|e| e.to_string())?;
        let frame = reference.frame(sample).map_err(|e| e.to_string())?;
        let labels = match settings.reference {
            ReferenceMode::Projected => Some(reference.road_labels(&frame).map_err(|e| e.to_string())?),
            ReferenceMode::Real => None,
        };
        Ok((s.timestamp, scene.token, scene.name.clone(), frame, labels))
    });
    let (timestamp, scene_token, scene_name, frame, labels) = match geometry {
        Ok(g) => g,
        Err(e) => return fail(row, e),
    };
    row.timestamp = timestamp;
    row.scene_token = scene_token.to_string();
    row.scene_name = scene_name;
    row.location.clone_from(&frame.location);
    let (sw, sh) = settings.score_size;
    let mut cameras = Vec::with_capacity(frame.cameras.len());
    for (i, view) in frame.cameras.iter().enumerate() {
        let stem = file_stem(&view.filename);
        let path = world.image_path(view.channel, stem);
        row.cameras[i].sample_data_token = view.sample_data.to_string();
        row.cameras[i].image = path.display().to_string();
        // The synthetic image: its size fixes the geometry; it is decoded only for the model.
        let decoded: Result<(Option<image::RgbImage>, (u32, u32)), String> = match &settings.segmentation {
            SegmentationSource::Model { .. } => StageTimes::time(&times.decode, || decode(&path)).map(|img| {
                let dims = img.dimensions();
                (Some(img), dims)
            }),
            SegmentationSource::Masks { .. } => image::image_dimensions(&path)
                .map(|dims| (None, dims))
                .map_err(|e| format!("{} cannot be read: {e}", path.display())),
        };
        let (image, transform) = match decoded {
            Ok((image, (w, h))) => (
                image,
                world.geometry.transform_for(w, h).ok_or_else(|| {
                    format!("{} is {w}x{h}, which does not match the {} image geometry", path.display(), world.name)
                }),
            ),
            Err(e) => (None, Err(e)),
        };
        let segmented = match (&settings.segmentation, &image, &transform) {
            (_, _, Err(e)) => Err(e.clone()),
            (SegmentationSource::Model { preprocess, .. }, Some(img), Ok(_)) => {
                Ok(SegInput::Tensor(StageTimes::time(&times.preprocess, || preprocess.run(img))))
            }
            (SegmentationSource::Masks { template }, _, Ok(_)) => {
                let mask_path = masks_path(world, template, view.channel, stem);
                StageTimes::time(&times.decode, || read_train_ids(&mask_path, settings)).map(SegInput::Mask)
            }
            (SegmentationSource::Model { .. }, None, Ok(_)) => unreachable!("the model path always decodes"),
        };
        let reference_input = match (settings.reference, &labels, &transform) {
            (_, _, Err(e)) => Err(e.clone()),
            (ReferenceMode::Projected, Some(labels), Ok(t)) => {
                let t = t.then_resize(sw, sh);
                Ok(RefInput::Mask(StageTimes::time(&times.geometry, || reference.masks(&frame, labels, i, &t).mr)))
            }
            (ReferenceMode::Real, _, Ok(_)) => {
                let SegmentationSource::Model { preprocess, .. } = &settings.segmentation else {
                    unreachable!("--reference real needs the model (checked at start-up)")
                };
                let real = index.dataroot().join(&view.filename);
                StageTimes::time(&times.decode, || decode(&real))
                    .map(|img| RefInput::Tensor(StageTimes::time(&times.preprocess, || preprocess.run(&img))))
            }
            (ReferenceMode::Projected, None, Ok(_)) => unreachable!("projected mode computes labels"),
        };
        cameras.push(CameraPrep { reference: reference_input, segmented });
    }
    Prepared { row, cameras, frame_error: None }
}

fn masks_path(world: &World, template: &str, camera: &str, stem: &str) -> PathBuf {
    World { template: template.to_owned(), ..world.clone() }.image_path(camera, stem)
}

/// One camera's (reference, segmented) masks at the scoring size, or why it has none.
pub type CameraPair = Result<(Mask, Mask), String>;

/// The two masks each camera of a prepared frame is scored on, at the scoring size: the reference
/// (M_r, or the real image's road with `--reference-mode real`) and the segmented road M_s, or
/// why the camera has none; `Err` when the frame's geometry failed. `logits` are the model
/// outputs in the order of [`Prepared::tensors`]. [`finish`] scores these masks, and the report
/// draws them, so what a person sees is what was scored.
pub fn camera_masks(
    p: &Prepared,
    logits: Vec<QueryLogits>,
    settings: &ScoreSettings,
) -> Result<Vec<CameraPair>, String> {
    if let Some(e) = &p.frame_error {
        return Err(e.clone());
    }
    let (sw, sh) = settings.score_size;
    let mut logits = logits.into_iter();
    let mut to_mask = || {
        let q = logits.next().expect("one output per input");
        let SegmentationSource::Model { preprocess, postprocess } = &settings.segmentation else {
            unreachable!("model outputs come only with a model")
        };
        let ids = semantic_map(&q, *postprocess, preprocess.network_size(), sw, sh);
        road_mask_of(&ids, sw, sh, &settings.road_train_ids)
    };
    let segmented: Vec<Result<Mask, String>> = p
        .cameras
        .iter()
        .map(|c| match &c.segmented {
            Ok(SegInput::Tensor(_)) => Ok(to_mask()),
            Ok(SegInput::Mask(m)) => Ok(m.clone()),
            Err(e) => Err(e.clone()),
        })
        .collect();
    let references = p.cameras.iter().map(|c| match &c.reference {
        Ok(RefInput::Tensor(_)) => Ok(to_mask()),
        Ok(RefInput::Mask(m)) => Ok(m.clone()),
        Err(e) => Err(e.clone()),
    });
    Ok(references.zip(segmented).map(|(r, s)| Ok((r?, s?))).collect())
}

/// Post-processes a frame's model outputs (`logits` in the order of [`Prepared::tensors`]) and
/// scores it.
pub fn finish(p: Prepared, logits: Vec<QueryLogits>, settings: &ScoreSettings, times: &StageTimes) -> ManifestRow {
    let masks = StageTimes::time(&times.postprocess, || camera_masks(&p, logits, settings));
    let mut row = p.row;
    let cameras = match masks {
        Ok(cameras) => cameras,
        Err(e) => {
            row.status = STATUS_ERROR.into();
            row.error = Some(e);
            return row;
        }
    };
    StageTimes::time(&times.postprocess, || {
        let mut errors = Vec::new();
        let mut ious = Vec::new();
        for (i, masks) in cameras.iter().enumerate() {
            let channel = nrseg_schemas::nuscenes::CAMERAS[i];
            match masks {
                Ok((r, s)) => {
                    let c = Counts::of(r, s);
                    let iou = c.iou(settings.empty_rule);
                    let cam = &mut row.cameras[i];
                    (cam.iou, cam.intersection, cam.union, cam.reference_pixels, cam.segmented_pixels) =
                        (iou, c.intersection, c.union, c.reference, c.segmented);
                    ious.push(iou);
                }
                Err(e) => errors.push(format!("{channel}: {e}")),
            }
        }
        row.cameras_scored = ious.iter().flatten().count() as u8;
        if errors.is_empty() {
            row.status = STATUS_OK.into();
            row.r = frame_score(&ious);
        } else {
            row.status = STATUS_ERROR.into();
            row.error = Some(errors.join("; "));
        }
    });
    row
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_resize_samples_pixel_centres() {
        // 4 -> 2 picks source pixels 1 and 3 (centres 0.5 * 2 = 1, 1.5 * 2 = 3).
        assert_eq!(resize_nearest(&[0, 1, 2, 3], 4, 1, 2, 1), vec![1, 3]);
        // 2 -> 4 repeats each pixel twice.
        assert_eq!(resize_nearest(&[5, 9], 2, 1, 4, 1), vec![5, 5, 9, 9]);
    }
}
