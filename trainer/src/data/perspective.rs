//! Perspective labels `L_v` for the perspective-view head, per camera as the network sees it
//! (after the augmentation), at the camera feature stride `d`: feature cell `(i, j)` stands for
//! the input pixel `((j + 1/2) d, (i + 1/2) d)`, the frustum's convention.
//!
//! Two label sets ([`PvLabelSource`], `--pv-labels`):
//! - **`projected`** (the default): the six BEV classes. Labelled frames (real or synthetic) get
//!   each class's BEV labels projected through the ground plane with the scorer's exact
//!   per-pixel projection (`pgcm::masks::road_raster`), minus the pixels the annotated boxes
//!   cover (M_r per class); every class is a label. With `--pv-masks TEMPLATE`, a real image
//!   whose Mask2Former trainId map exists takes `drivable` (trainId 0, road: crossings and stop
//!   lines are painted road) and `walkway` (trainId 1, sidewalk) from it instead (the other
//!   classes have no Cityscapes counterpart there: `valid = 0`). A camera with neither has no
//!   valid class.
//! - **`masks`**: the NRSeg release's six perspective classes ([`PV_CLASSES`]) from the
//!   Mask2Former trainId map of every image, real, synthetic and unlabelled target alike (the
//!   release's `pv_mask_path = 'mask2former'` mode, `data/Stream_nus_seg.py`
//!   `get_label_mask2former`). Every image needs its map under `--pv-masks`; a missing one is
//!   an error naming the file. `pgcm-score --save-trainids DIR` writes them all in one scoring
//!   run, as `DIR/{set}/{camera}/{basename}.png`.
//! - **`san`**: the same six classes from SAN's maps (open-vocabulary segmentation with the
//!   171-class COCO-Stuff vocabulary), what the published release trains on
//!   (`pv_mask_path = 'san'`, `get_label`; [`san_class`]).
//!
//! Maps are read nearest at each label cell's centre, through the stored image's geometry
//! (a world's crop and padding) to the map's size. (The release resizes the map with PIL's
//! default filter, bicubic for 8-bit images, before it maps the ids to classes; a bicubic
//! resize of class ids makes ids that are no class at their borders, so nearest is kept here.)

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use pgcm::bev::{BevClass, BevLabels};
use pgcm::frame::FrameGeometry;

use super::DataError;
use super::augment::Affine2;

/// The Cityscapes trainIds of the BEV classes a Mask2Former mask labels (`projected` labels).
const MASK_CLASSES: [(BevClass, u8); 2] = [(BevClass::Drivable, 0), (BevClass::Walkway, 1)];

/// The NRSeg release's perspective classes, in channel order.
pub const PV_CLASSES: [&str; 6] = ["background", "road", "vehicle", "building", "traffic", "person"];

// The perspective head has one output per BEV class; the release's PV classes use the same six.
const _: () = assert!(PV_CLASSES.len() == BevClass::ALL.len());

/// The [`PV_CLASSES`] channel of a Cityscapes trainId, as the release maps them
/// (`get_label_mask2former`, on trainId + 1): road 0 -> road; building 2 -> building; traffic
/// light 6 and sign 7 -> traffic; person 11 -> person; car 13 ... bicycle 18 -> vehicle; the
/// rest (sidewalk, wall, fence, pole, vegetation, terrain, sky, rider) -> background. One
/// deliberate difference: the release's `mask > 14` on trainId + 1 leaves car (13) in the
/// background, an off-by-one that drops the most common vehicle; car is a vehicle here.
///
/// ```
/// use nrseg::data::perspective::{pv_class, PV_CLASSES};
/// assert_eq!(PV_CLASSES[pv_class(0)], "road");
/// assert_eq!(PV_CLASSES[pv_class(13)], "vehicle");
/// assert_eq!(PV_CLASSES[pv_class(1)], "background"); // sidewalk
/// assert_eq!(PV_CLASSES[pv_class(255)], "background");
/// ```
pub fn pv_class(train_id: u8) -> usize {
    match train_id {
        0 => 1,
        13..=18 => 2,
        2 => 3,
        6 | 7 => 4,
        11 => 5,
        _ => 0,
    }
}

/// The [`PV_CLASSES`] channel of a SAN (COCO-Stuff-171) class id, as the release's `get_label`
/// maps them (on id + 1): person 0; vehicles 1 ... 8; traffic light 9; road 135, 137;
/// building 84, 146; everything else background.
///
/// ```
/// use nrseg::data::perspective::{san_class, PV_CLASSES};
/// assert_eq!(PV_CLASSES[san_class(137)], "road");
/// assert_eq!(PV_CLASSES[san_class(2)], "vehicle");
/// assert_eq!(PV_CLASSES[san_class(0)], "person");
/// assert_eq!(PV_CLASSES[san_class(9)], "traffic");
/// assert_eq!(PV_CLASSES[san_class(146)], "building");
/// assert_eq!(PV_CLASSES[san_class(10)], "background");
/// ```
pub fn san_class(id: u8) -> usize {
    match id {
        135 | 137 => 1,
        1..=8 => 2,
        84 | 146 => 3,
        9 => 4,
        0 => 5,
        _ => 0,
    }
}

/// Which label set the perspective head learns (`--pv-labels`, module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PvLabelSource {
    /// The six BEV classes projected from the labels (labelled frames), optionally drivable
    /// and walkway from the real images' masks.
    #[default]
    Projected,
    /// The release's six perspective classes from every image's Mask2Former trainIds.
    Masks,
    /// The release's six perspective classes from every image's SAN map (the published
    /// release's labels).
    San,
}

impl PvLabelSource {
    /// Whether every image needs its segmenter map.
    pub fn needs_masks(self) -> bool {
        matches!(self, PvLabelSource::Masks | PvLabelSource::San)
    }

    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            PvLabelSource::Projected => "projected",
            PvLabelSource::Masks => "masks",
            PvLabelSource::San => "san",
        }
    }

    /// The [`PV_CLASSES`] channel of a map value, for the label sets read from maps.
    fn class_of(self, id: u8) -> usize {
        match self {
            PvLabelSource::San => san_class(id),
            _ => pv_class(id),
        }
    }
}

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
    /// Whose image the camera shows: `real`, or the world's `name[-variant]` (the `{set}` of a
    /// mask template).
    pub set: &'a str,
    /// Real-image pixels to stored-image pixels (the identity for a real image) and the stored
    /// image's size: where a trainId map of the stored image is read.
    pub stored: (&'a Affine2, (u32, u32)),
}

/// Where the perspective labels come from: the label set and the trainId map template.
#[derive(Debug, Clone, Copy)]
pub struct PvSources<'a> {
    /// The label set.
    pub source: PvLabelSource,
    /// `--pv-masks`: the map template and the dataroot it may name.
    pub masks: Option<(&'a str, &'a Path)>,
}

/// The trainId map of an image: `{dataroot}`, `{set}` (`real`, or the world's
/// `name[-variant]`), `{camera}` and `{basename}` (the real image's file stem) replaced.
///
/// ```
/// use std::path::Path;
/// let p = nrseg::data::perspective::mask_path(
///     "{dataroot}/masks/{set}/{camera}/{basename}.png",
///     Path::new("/data/nuscenes"),
///     "perldiff",
///     "samples/CAM_FRONT/n008__CAM_FRONT__1533151603512404.jpg",
/// );
/// assert_eq!(p, Path::new("/data/nuscenes/masks/perldiff/CAM_FRONT/n008__CAM_FRONT__1533151603512404.png"));
/// ```
pub fn mask_path(template: &str, dataroot: &Path, set: &str, filename: &str) -> PathBuf {
    let camera = Path::new(filename).parent().and_then(Path::file_name).and_then(|s| s.to_str()).unwrap_or("");
    let basename = nrseg_schemas::nuscenes::index::file_stem(filename);
    PathBuf::from(
        template
            .replace("{dataroot}", &dataroot.display().to_string())
            // The set's folder as `pgcm-score --save-trainids` names it: one sanitised component.
            .replace("{set}", &nrseg_schemas::output::component(set))
            .replace("{camera}", camera)
            .replace("{basename}", basename),
    )
}

fn read_ids(path: &Path) -> Result<image::GrayImage, DataError> {
    Ok(crate::data::decode_image(path)?.to_luma8())
}

/// The perspective labels of a frame's cameras at `stride` of the `input` size (`(W, H)`),
/// from `sources` (module docs).
pub fn frame_labels(
    frame: &FrameGeometry,
    bev: Option<&BevLabels>,
    cameras: &[CameraPv<'_>],
    (input, stride): ((u32, u32), u32),
    sources: PvSources<'_>,
) -> Result<PvLabels, DataError> {
    let (w, h) = (input.0 / stride, input.1 / stride);
    let classes = BevClass::ALL.len();
    let plane = (w * h) as usize;
    let mut out = PvLabels { labels: Vec::with_capacity(cameras.len() * classes * plane), valid: Vec::new() };
    for (view, cam) in frame.cameras.iter().zip(cameras) {
        if sources.source.needs_masks() {
            let Some((template, dataroot)) = sources.masks else {
                return Err(DataError::Setting(format!(
                    "--pv-labels {} needs --pv-masks TEMPLATE",
                    sources.source.name()
                )));
            };
            let path = mask_path(template, dataroot, cam.set, &view.filename);
            if !path.is_file() {
                return Err(DataError::Image {
                    path,
                    reason: format!(
                        "no segmenter map for this image (--pv-labels {} needs one per image; for \
                         Mask2Former trainIds, pgcm-score --save-trainids writes them)",
                        sources.source.name()
                    ),
                });
            }
            let cells = mask_cells(&read_ids(&path)?, cam, (w, h), stride);
            for class in 0..PV_CLASSES.len() {
                out.valid.push(1);
                // Outside the map (an augmented view past the image) is background, as the
                // release's rotation fill is.
                out.labels
                    .extend(cells.iter().map(|&c| u8::from(c.map_or(0, |id| sources.source.class_of(id)) == class)));
            }
            continue;
        }
        let mask = match sources.masks {
            Some((template, dataroot)) if cam.set == "real" => {
                let path = mask_path(template, dataroot, cam.set, &view.filename);
                path.is_file().then_some(path)
            }
            _ => None,
        };
        if let Some(path) = mask {
            let cells = mask_cells(&read_ids(&path)?, cam, (w, h), stride);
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

/// The trainId under each feature cell's centre (`None` outside the map): input pixel -> real
/// pixel -> stored-image pixel -> map pixel.
fn mask_cells(ids: &image::GrayImage, cam: &CameraPv<'_>, (w, h): (u32, u32), stride: u32) -> Vec<Option<u8>> {
    let (to_stored, stored) = cam.stored;
    // Augmentation views (resize, crop, mirror, rotation) are invertible; a singular one would
    // show no cell of the map.
    let Some(input_to_real) = cam.affine.matrix().try_inverse() else {
        return vec![None; (w * h) as usize];
    };
    let to_stored = to_stored.matrix() * input_to_real;
    let (sx, sy) = (f64::from(ids.width()) / f64::from(stored.0), f64::from(ids.height()) / f64::from(stored.1));
    let d = f64::from(stride);
    let mut out = Vec::with_capacity((w * h) as usize);
    for i in 0..h {
        for j in 0..w {
            let p = to_stored * Vector3::new((f64::from(j) + 0.5) * d, (f64::from(i) + 0.5) * d, 1.0);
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
    let scale = Matrix3::from_diagonal(&Vector3::new(1.0 / f64::from(stride), 1.0 / f64::from(stride), 1.0));
    let k_input = Matrix3::from_row_iterator(packed[..9].iter().map(|&v| f64::from(v)));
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
