//! Perspective labels `L_v` for the perspective-view head, per camera as the network sees it
//! (after the augmentation), at the camera feature stride `d`: feature cell `(i, j)` stands for
//! the input pixel `((j + 1/2) d, (i + 1/2) d)`, the frustum's convention.
//!
//! Two sources, per camera:
//! - **Projected BEV labels** (labelled frames, real or synthetic): each class's BEV labels
//!   projected through the ground plane with the scorer's exact per-pixel projection
//!   (`pgcm::masks::road_raster`), minus the pixels the annotated boxes cover (M_r per class).
//!   Every class is a label.
//! - **Mask2Former masks** (`--pv-masks TEMPLATE`, real images, labelled or not): precomputed
//!   Cityscapes trainId PNGs of the real camera images, looked up nearest at each cell. Only
//!   `drivable` (trainId 0, road: crossings and stop lines are painted road) and `walkway`
//!   (trainId 1, sidewalk) have a Cityscapes counterpart; the other classes are not labels
//!   there (`valid = 0`) and take no part in the loss. Where a mask exists it wins, since it
//!   shows what the image shows (occlusions included).
//!
//! A camera with neither (an unlabelled frame without a mask) has no valid class.

use std::path::{Path, PathBuf};

use glam::{DMat3, DVec3};
use pgcm::bev::{BevClass, BevLabels};
use pgcm::frame::FrameGeometry;

use super::DataError;
use super::augment::Affine2;

/// The Cityscapes trainIds of the classes a Mask2Former mask labels.
const MASK_CLASSES: [(BevClass, u8); 2] = [(BevClass::Drivable, 0), (BevClass::Walkway, 1)];

/// A frame's perspective labels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PvLabels {
    /// 0/1, `[cameras, classes, H/d, W/d]`, classes in [`BevClass::ALL`] order.
    pub labels: Vec<u8>,
    /// 0/1 per `[camera, class]`: whether that channel is a label at all.
    pub valid: Vec<u8>,
}

/// What [`frame_labels`] needs of one camera.
#[derive(Debug, Clone, Copy)]
pub struct CameraPv<'a> {
    /// The camera's packed input intrinsics, rotation and translation (`CameraInput::packed`).
    pub packed: &'a [f32; 21],
    /// Real-image pixels to input pixels (the view the student sees).
    pub affine: &'a Affine2,
    /// The real image's file, relative to the dataroot, when the frame's images are real.
    pub real_image: Option<&'a str>,
}

/// The mask file of a real image: `{dataroot}`, `{camera}` and `{basename}` (the image's
/// file stem) replaced.
///
/// ```
/// use std::path::Path;
/// let p = nrseg::data::perspective::mask_path(
///     "{dataroot}/masks/{camera}/{basename}.png",
///     Path::new("/data/nuscenes"),
///     "samples/CAM_FRONT/n008__CAM_FRONT__1533151603512404.jpg",
/// );
/// assert_eq!(p, Path::new("/data/nuscenes/masks/CAM_FRONT/n008__CAM_FRONT__1533151603512404.png"));
/// ```
pub fn mask_path(template: &str, dataroot: &Path, filename: &str) -> PathBuf {
    let camera = Path::new(filename).parent().and_then(Path::file_name).and_then(|s| s.to_str()).unwrap_or("");
    let basename = nrseg_schemas::nuscenes::index::file_stem(filename);
    PathBuf::from(
        template
            .replace("{dataroot}", &dataroot.display().to_string())
            .replace("{camera}", camera)
            .replace("{basename}", basename),
    )
}

/// The perspective labels of a frame's cameras at `stride` of the `input` size (`(W, H)`):
/// from the mask under `masks` where one exists, else projected from `bev` when the frame is
/// labelled, else none.
pub fn frame_labels(
    frame: &FrameGeometry,
    bev: Option<&BevLabels>,
    cameras: &[CameraPv<'_>],
    (input, stride): ((u32, u32), u32),
    masks: Option<(&str, &Path)>,
) -> Result<PvLabels, DataError> {
    let (w, h) = (input.0 / stride, input.1 / stride);
    let classes = BevClass::ALL.len();
    let plane = (w * h) as usize;
    let mut out = PvLabels { labels: Vec::with_capacity(cameras.len() * classes * plane), valid: Vec::new() };
    for (view, cam) in frame.cameras.iter().zip(cameras) {
        let mask = match (masks, cam.real_image) {
            (Some((template, dataroot)), Some(file)) => {
                let path = mask_path(template, dataroot, file);
                path.is_file().then_some(path)
            }
            _ => None,
        };
        if let Some(path) = mask {
            let ids = image::open(&path)
                .map_err(|e| DataError::Image { path: path.clone(), reason: e.to_string() })?
                .to_luma8();
            let real = (view.camera.width, view.camera.height);
            let cells = mask_cells(&ids, real, cam.affine, (w, h), stride);
            for class in BevClass::ALL {
                let id = MASK_CLASSES.iter().find(|(c, _)| *c == class).map(|(_, id)| *id);
                out.valid.push(u8::from(id.is_some()));
                out.labels.extend(cells.iter().map(|&c| u8::from(id.is_some_and(|id| c == Some(id)))));
            }
        } else if let Some(bev) = bev {
            out.labels.extend(projected(frame, view, bev, cam.packed, (w, h), stride));
            out.valid.extend(std::iter::repeat_n(1, classes));
        } else {
            out.labels.extend(std::iter::repeat_n(0, classes * plane));
            out.valid.extend(std::iter::repeat_n(0, classes));
        }
    }
    Ok(out)
}

/// The trainId under each feature cell's centre (`None` outside the real image).
fn mask_cells(
    ids: &image::GrayImage,
    real: (u32, u32),
    affine: &Affine2,
    (w, h): (u32, u32),
    stride: u32,
) -> Vec<Option<u8>> {
    let to_real = affine.matrix().inverse();
    let (sx, sy) = (f64::from(ids.width()) / f64::from(real.0), f64::from(ids.height()) / f64::from(real.1));
    let d = f64::from(stride);
    let mut out = Vec::with_capacity((w * h) as usize);
    for i in 0..h {
        for j in 0..w {
            let p = to_real * DVec3::new((f64::from(j) + 0.5) * d, (f64::from(i) + 0.5) * d, 1.0);
            let (x, y) = ((p.x * sx).floor(), (p.y * sy).floor());
            let inside = x >= 0.0 && y >= 0.0 && x < f64::from(ids.width()) && y < f64::from(ids.height());
            out.push(inside.then(|| ids.get_pixel(x as u32, y as u32).0[0]));
        }
    }
    out
}

/// One camera's projected labels `[classes, h, w]`: its input intrinsics scaled to the stride,
/// each class through the ground plane, minus the boxes.
fn projected(
    frame: &FrameGeometry,
    view: &pgcm::frame::CameraView,
    labels: &BevLabels,
    packed: &[f32; 21],
    (w, h): (u32, u32),
    stride: u32,
) -> Vec<u8> {
    let scale = DMat3::from_diagonal(DVec3::new(1.0 / f64::from(stride), 1.0 / f64::from(stride), 1.0));
    let k_input = DMat3::from_cols_array(&std::array::from_fn(|i| f64::from(packed[i]))).transpose();
    let camera = pgcm::geometry::camera::Camera { k: scale * k_input, width: w, height: h, ..view.camera };
    let region = (0, w, 0, h);
    let near = pgcm::masks::MaskSettings::default().near_m;
    let occluded = pgcm::masks::boxes::box_mask(&camera, &frame.boxes, near, region);
    let mut out = Vec::with_capacity(BevClass::ALL.len() * (w * h) as usize);
    for class in BevClass::ALL {
        let ground = pgcm::masks::road_raster::road_mask(&camera, &frame.bev, labels, class.bit(), region);
        out.extend(ground.data.iter().zip(&occluded.data).map(|(&g, &c)| g & (1 - c)));
    }
    out
}
