//! `pgcm-score masks`: writes one sample's labels and reference masks as images, so a person
//! can see that the geometry is right (and check a new model export or world layout).
//!
//! Files written to the output directory:
//! - `bev_<class>.png` for the six classes: the training grid (200 x 200), 255 = labelled,
//!   PNG row r = grid row r (ego x; the front is the bottom row), column c = ego y;
//! - per camera `<CAM>_mo.png`, `<CAM>_mc.png`, `<CAM>_mr.png` (255 = in the mask) at the
//!   image's resolution, and `<CAM>_overlay.png` (M_r outlined green over the image, boxes red);
//! - with a segmentation model, also `<CAM>_trainid.png` (the Cityscapes trainId map of the
//!   image at its resolution) and `<CAM>_ms.png` (M_s: the road trainIds), and the overlay adds
//!   M_s outlined in blue with the disagreement with M_r filled magenta;
//! - `masks.json`: settings, image paths, pixel counts and, with a model, IoU(M_r, M_s) at the
//!   image's resolution (`iou`) and at the scoring size (`score_iou`, the figure the manifest
//!   holds: both masks made at that size, as `pgcm-score` makes them).
//!
//! A world's padding (MagicDrive's top 4 rows) is in no mask, as when scoring.
//!
//! `--bev-only` writes the label images alone ([`write_bev_labels`]).

use std::path::{Path, PathBuf};

use nrseg_schemas::Token;

use crate::bev::BevClass;
use crate::frame::FrameGeometry;
use crate::io::{write_atomic, write_png_atomic};
use crate::masks::Mask;
use crate::overlay::overlay;
use crate::reference::{Reference, ReferenceError, ReferenceSettings};
use crate::score::{Counts, EmptyRule};
use crate::segment::{Postprocess, Preprocess, Segmenter, semantic_map};
use crate::world::{ImageGeometry, World};

/// Errors writing a sample's masks.
#[derive(Debug, thiserror::Error)]
pub enum InspectError {
    /// The reference could not be built.
    #[error(transparent)]
    Reference(#[from] ReferenceError),
    /// An image could not be read.
    #[error("cannot read image {path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// An output could not be written.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What was written for one camera.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CameraReport {
    /// Channel.
    pub channel: String,
    /// The image the masks were drawn on.
    pub image: PathBuf,
    /// Mask size.
    pub width: u32,
    /// Mask size.
    pub height: u32,
    /// Pixels in M_o.
    pub mo_pixels: u64,
    /// Pixels in M_c.
    pub mc_pixels: u64,
    /// Pixels in M_r.
    pub mr_pixels: u64,
    /// Pixels in M_s, with a model.
    pub ms_pixels: Option<u64>,
    /// IoU(M_r, M_s) at the image's resolution, with a model.
    pub iou: Option<f64>,
    /// IoU(M_r, M_s) at the scoring size (the manifest's figure), with a model.
    pub score_iou: Option<f64>,
}

/// What `write_masks` wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MasksReport {
    /// The sample.
    pub sample: String,
    /// World model, if a synthetic image was used.
    pub world: Option<String>,
    /// Settings in force.
    pub settings: ReferenceSettings,
    /// Per camera.
    pub cameras: Vec<CameraReport>,
}

fn write_png(path: PathBuf, img: &image::DynamicImage) -> Result<(), InspectError> {
    write_png_atomic(&path, img).map_err(|source| InspectError::Write { path, source })
}

/// Reads an image as RGB (JPEGs as Pillow decodes them: [`crate::jpeg`]).
pub fn read_rgb(path: &Path) -> Result<image::RgbImage, InspectError> {
    crate::jpeg::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|e| InspectError::Image { path: path.to_path_buf(), reason: e.to_string() })
}

/// A model, how it is fed and read, and the trainIds that count as road, for M_s.
pub struct Segmentation<'a> {
    /// The model.
    pub segmenter: &'a mut Segmenter,
    /// Image -> network input.
    pub preprocess: Preprocess,
    /// Query logits -> trainIds.
    pub postprocess: Postprocess,
    /// Road trainIds.
    pub road_ids: &'a [u8],
    /// The scoring size (width, height) the manifest's IoU is computed at.
    pub score_size: (u32, u32),
    /// The scorer's `--min-mask-area`, which the manifest's IoU is computed under.
    pub min_mask_area: f64,
}

/// Writes the six `bev_<class>.png` label images of `frame` into `out` (see the module docs).
pub fn write_bev_labels(reference: &Reference, frame: &FrameGeometry, out: &Path) -> Result<(), InspectError> {
    std::fs::create_dir_all(out).map_err(|source| InspectError::Write { path: out.to_path_buf(), source })?;
    let bev = reference.bev_labels(frame)?;
    let n = bev.grid.size as u32;
    for c in BevClass::ALL {
        let px = bev.channel(c).into_iter().map(|b| b * 255).collect();
        let img = image::GrayImage::from_raw(n, n, px).expect("square grid");
        write_png(out.join(format!("bev_{}.png", c.name())), &img.into())?;
    }
    Ok(())
}

/// Writes the labels and masks of `sample` into `out` (see the module docs for the files).
pub fn write_masks(
    reference: &Reference,
    sample: Token,
    world: Option<&World>,
    mut segmentation: Option<Segmentation<'_>>,
    out: &Path,
) -> Result<MasksReport, InspectError> {
    let frame = reference.frame(sample)?;
    write_bev_labels(reference, &frame, out)?;
    let road = reference.road_labels(&frame)?;
    let mut cameras = Vec::new();
    for (i, view) in frame.cameras.iter().enumerate() {
        let real = reference.index.dataroot().join(&view.filename);
        let path = match world {
            Some(w) => w.image_path(view.channel, nrseg_schemas::nuscenes::index::file_stem(&view.filename)),
            None => real,
        };
        let img = read_rgb(&path)?;
        let geometry = world.map_or(ImageGeometry::FULL, |w| w.geometry);
        let transform = geometry.check(img.width(), img.height()).map_err(|e| InspectError::Image {
            path: path.clone(),
            reason: format!("{e} ({} world)", world.map_or("real", |w| w.name.as_str())),
        })?;
        let m = reference.masks_in(&frame, &road, i, &transform, geometry.region(&transform));
        let ch = view.channel;
        write_png(out.join(format!("{ch}_mo.png")), &m.mo.to_image().into())?;
        write_png(out.join(format!("{ch}_mc.png")), &m.mc.to_image().into())?;
        write_png(out.join(format!("{ch}_mr.png")), &m.mr.to_image().into())?;
        let (ms, score_iou) = match segmentation.as_mut() {
            Some(seg) => {
                let input = seg.preprocess.run(&img);
                let q = seg
                    .segmenter
                    .infer(&[input.as_slice()])
                    .map_err(|e| InspectError::Image { path: path.clone(), reason: e.to_string() })?;
                let input_size = seg.preprocess.network_size();
                let ids = semantic_map(&q[0], seg.postprocess, input_size, img.width(), img.height());
                let ms = Mask::from_train_ids(img.width(), img.height(), &ids, seg.road_ids)
                    .clipped(geometry.region(&transform));
                let ids = image::GrayImage::from_raw(img.width(), img.height(), ids).expect("image size");
                write_png(out.join(format!("{ch}_trainid.png")), &ids.into())?;
                write_png(out.join(format!("{ch}_ms.png")), &ms.to_image().into())?;
                // The manifest's figure: both masks made at the scoring size.
                let (sw, sh) = seg.score_size;
                let small = transform.then_resize(sw, sh);
                let region = geometry.region(&small);
                let mr = reference.masks_in(&frame, &road, i, &small, region).mr;
                let ms_small = Mask::from_train_ids(
                    sw,
                    sh,
                    &semantic_map(&q[0], seg.postprocess, input_size, sw, sh),
                    seg.road_ids,
                )
                .clipped(region);
                let (u0, u1, v0, v1) = region;
                let min = crate::score::min_pixels(seg.min_mask_area, u64::from(u1 - u0) * u64::from(v1 - v0));
                (Some(ms), Counts::of(&mr, &ms_small).iou_min(EmptyRule::Skip, min))
            }
            None => (None, None),
        };
        write_png(out.join(format!("{ch}_overlay.png")), &overlay(&img, &m.mr, Some(&m.mc), ms.as_ref()).into())?;
        cameras.push(CameraReport {
            ms_pixels: ms.as_ref().map(Mask::count),
            iou: ms.as_ref().and_then(|ms| Counts::of(&m.mr, ms).iou(EmptyRule::Skip)),
            score_iou,
            channel: ch.to_owned(),
            image: path,
            width: m.mr.width,
            height: m.mr.height,
            mo_pixels: m.mo.count(),
            mc_pixels: m.mc.count(),
            mr_pixels: m.mr.count(),
        });
    }
    let report = MasksReport {
        sample: sample.to_string(),
        world: world.map(|w| w.name.clone()),
        settings: reference.settings.clone(),
        cameras,
    };
    let json = out.join("masks.json");
    write_atomic(&json, &serde_json::to_vec_pretty(&report).expect("serializable"))
        .map_err(|source| InspectError::Write { path: json, source })?;
    Ok(report)
}
