//! The per-frame work of a scoring run, split at the inference boundary: [`prepare`] (decode,
//! geometry, preprocessing; runs on worker threads) and [`finish`] (post-processing, IoU, the
//! row; worker threads too). Inference runs in between on one thread.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use nrseg_schemas::Token;
use nrseg_schemas::manifest::{CameraScore, Drift, ManifestRow, STATUS_ERROR, STATUS_OK};
use nrseg_schemas::nuscenes::CAMERAS;
use nrseg_schemas::nuscenes::index::{NuScenesIndex, file_stem};

use crate::bars::GeometryCheck;
use crate::bev::BevClass;
use crate::consistency::{CameraConsistency, ConsistencyReference, MinPixels};
use crate::drift::{DriftCamera, DriftSettings};
use crate::frame::FrameGeometry;
use crate::geometry::camera::{Camera, ImageTransform};
use crate::masks::{Mask, MaskSettings, Region, RoadLabels, region_contains};
use crate::objects::{DEFAULT_MIN_OBJECT_AREA, DEFAULT_MIN_VISIBILITY};
use crate::real_cache::RealCache;
use crate::reference::Reference;
use crate::score::{Counts, EmptyRule, frame_score, min_pixels};
use crate::segment::{Postprocess, Preprocess, QueryLogits, SegmentationRecord, semantic_map};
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
    /// Precomputed trainId maps (PNG, or JPEG as NRSeg's MagicDrive masks); the template takes
    /// {root} (the world root), {camera}, {basename}, {gen}.
    Masks {
        /// File template.
        template: String,
    },
}

impl SegmentationSource {
    /// Whether M_s is read from JPEG label maps, whose lossy compression corrupts label values
    /// near edges (they are still read as labels: nearest, never smoothed).
    ///
    /// ```
    /// use pgcm::pipeline::stages::SegmentationSource;
    /// assert!(SegmentationSource::Masks { template: "{root}/m/{camera}/{basename}_gen_0.JPG".into() }.reads_jpeg());
    /// use pgcm::segment::{Postprocess, Preprocess};
    /// assert!(!SegmentationSource::Model { preprocess: Preprocess::Nrseg, postprocess: Postprocess::Detectron2 }.reads_jpeg());
    /// ```
    pub fn reads_jpeg(&self) -> bool {
        match self {
            SegmentationSource::Masks { template } => Path::new(template)
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg")),
            SegmentationSource::Model { .. } => false,
        }
    }
}

/// What the synthetic mask is compared with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum ReferenceMode {
    /// M_r: the projected BEV labels minus the projected boxes (the paper's PGCM).
    #[default]
    Projected,
    /// The road of the real image segmented by the same model (the paper's
    /// Mask2Former/Mask2Former ablation).
    Real,
}

/// The default scoring size, as `--score-size` spells it: NRSeg's 384x256 (the size its masks
/// are compared at, `mask2former_demo/demo_pre.py`).
pub const DEFAULT_SCORE_SIZE: &str = "384x256";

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
    /// `--save-trainids DIR`: where the model's trainId maps go (see [`trainid_path`]). It
    /// shapes no row, so it is neither recorded in the manifest nor compared on `--resume`.
    #[serde(skip)]
    pub save_trainids: Option<PathBuf>,
    /// `--drift`: estimate each frame's layout offset ([`crate::drift`]). Absent from the
    /// recorded settings when off, so runs without it resume as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftSettings>,
    /// `--geometry-check`: what a frame whose bars disagree with the geometry becomes
    /// ([`crate::bars`]). Absent from the recorded settings at its default (`error`).
    #[serde(default, skip_serializing_if = "GeometryCheck::is_default")]
    pub geometry_check: GeometryCheck,
    /// `--min-mask-area`: a mask under this fraction of a camera's scored pixels counts as
    /// empty, for M_r and M_s alike (and for the object and walkway masks): [`crate::score`].
    #[serde(default)]
    pub min_mask_area: f64,
    /// How the object consistency counts objects.
    #[serde(default)]
    pub objects: ObjectSettings,
    /// With a model: how M_s is produced (network input, resize filters, post-processing
    /// order), recorded for provenance; it follows from `segmentation` and `score_size`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmentation_record: Option<SegmentationRecord>,
    /// `--real-cache`: score the reference on the real images too (`r_real`), their trainId
    /// maps kept in this cache. Recorded as the cache's key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real: Option<RealCache>,
}

/// `--min-visibility` and `--min-object-area`: which boxes the object consistency compares and
/// which regions it counts ([`crate::objects`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectSettings {
    /// Boxes whose visibility token is under this are left out (1-4).
    pub min_visibility: u8,
    /// Regions under this fraction of the scored pixels are not counted missing or extra.
    pub min_area: f64,
}

impl Default for ObjectSettings {
    fn default() -> Self {
        ObjectSettings { min_visibility: DEFAULT_MIN_VISIBILITY, min_area: DEFAULT_MIN_OBJECT_AREA }
    }
}

impl ScoreSettings {
    /// The smallest masks and regions counted in a camera whose scored region is `region`.
    pub fn min_pixels(&self, region: Region) -> MinPixels {
        let (u0, u1, v0, v1) = region;
        let scored = u64::from(u1.saturating_sub(u0)) * u64::from(v1.saturating_sub(v0));
        MinPixels { mask: min_pixels(self.min_mask_area, scored), object: min_pixels(self.objects.min_area, scored) }
    }
}

/// Where `--save-trainids DIR` writes the trainId map (at the scoring size, one byte per pixel,
/// PNG) of a segmented image: `DIR/<world>[-<variant>]/<CAM>/<basename>.png` for a world
/// model's image and `DIR/real/<CAM>/<basename>.png` for a real one (`--reference-mode real`),
/// `basename` being the real image's file stem, so a template such as
/// `DIR/perldiff/{camera}/{basename}.png` finds them.
///
/// ```
/// use std::path::Path;
/// use pgcm::pipeline::stages::trainid_path;
/// let p = trainid_path(Path::new("ids"), Some(("perldiff", "night")), "CAM_FRONT", "n008__CAM_FRONT__1");
/// assert_eq!(p, Path::new("ids/perldiff-night/CAM_FRONT/n008__CAM_FRONT__1.png"));
/// assert_eq!(trainid_path(Path::new("ids"), None, "CAM_BACK", "b"), Path::new("ids/real/CAM_BACK/b.png"));
/// ```
///
/// The set's name comes from flags (`--world`, `--variant`) and is one sanitised path component
/// ([`nrseg_schemas::output::component`]), so no name writes outside `DIR`; the camera and the
/// stem are kept where they are plain file names:
///
/// ```
/// # use std::path::Path;
/// # use pgcm::pipeline::stages::trainid_path;
/// let p = trainid_path(Path::new("ids"), Some(("perldiff", "x/../../../e")), "CAM_FRONT", "b");
/// let plain = |c: std::path::Component| matches!(c, std::path::Component::Normal(_));
/// assert!(p.starts_with("ids") && p.components().count() == 4 && p.components().all(plain), "{p:?}");
/// let abs = trainid_path(Path::new("ids"), Some(("/abs/path", "")), "CAM_FRONT", "b");
/// assert!(abs.to_str().unwrap().starts_with("ids/_abs_path-") && abs.components().count() == 4, "{abs:?}");
/// ```
pub fn trainid_path(dir: &Path, world: Option<(&str, &str)>, camera: &str, basename: &str) -> PathBuf {
    use nrseg_schemas::output::{component, plain_component};
    let set = match world {
        Some((name, "")) => name.to_owned(),
        Some((name, variant)) => format!("{name}-{variant}"),
        None => "real".to_owned(),
    };
    // The camera and the file stem come from the dataset's tables and keep their names where
    // they are plain file names (`+` and all), so `{camera}/{basename}.png` templates find them.
    let plain = |name: String| if plain_component(&name) { name } else { component(&name) };
    dir.join(component(&set)).join(plain(camera.to_owned())).join(plain(format!("{basename}.png")))
}

/// Most pixels `--score-size` may have: 1600x900, the real cameras' resolution. Both masks
/// carry no detail beyond it (M_s comes from a synthetic image no larger than the real one, and
/// post-processing holds 19 four-byte class scores per pixel and camera in memory, 110 MB per
/// camera at this bound), while 100000x100000 asked for tens of gigabytes and was killed.
pub const MAX_SCORE_PIXELS: u64 = nrseg_schemas::validate::MAX_CAMERA_PIXELS;

/// Fewest pixels each side of `--score-size` may have. At 2x2 both masks of almost every camera
/// are all road and R is 1.0; at 1x1 every camera is skipped and R is null: neither says
/// anything. 64 keeps the drift search's quarter-size level 16 pixels high.
pub const MIN_SCORE_SIDE: u32 = 64;

/// Most pixels each side of `--score-size` or `--input-size` may have: the network input of
/// NRSeg is 1536x1024 and the real cameras' images 1600x900, while `--input-size 60000x60000`
/// asked for 43 GB and aborted.
pub const MAX_SIDE: u32 = 4096;

impl ScoreSettings {
    /// Checks `--input-size` (of `--preprocess direct`): each side 1 to [`MAX_SIDE`].
    ///
    /// ```
    /// use pgcm::pipeline::stages::ScoreSettings;
    /// assert!(ScoreSettings::check_input_size((1536, 1024)).is_ok());
    /// assert!(ScoreSettings::check_input_size((60_000, 60_000)).is_err());
    /// ```
    pub fn check_input_size((w, h): (u32, u32)) -> Result<(), String> {
        if w.min(h) == 0 || w.max(h) > MAX_SIDE {
            return Err(format!(
                "--input-size {w}x{h}: each side 1 to {MAX_SIDE} pixels (NRSeg feeds the network 1536x1024)"
            ));
        }
        Ok(())
    }

    /// Checks the sizes of settings read back from a manifest (`pgcm.score_settings`) as the
    /// flags that set them are checked: a hand-edited 60000x60000 or 0x0 must not reach the
    /// allocator or the post-processing.
    pub fn check_recorded(&self) -> Result<(), String> {
        Self::check_score_size(self.score_size)?;
        if let SegmentationSource::Model { preprocess: Preprocess::Direct { input_size }, .. } = &self.segmentation {
            Self::check_input_size(*input_size)?;
        }
        if let Some(drift) = &self.drift {
            drift.check()?;
        }
        crate::score::check_area_fraction("--min-mask-area", self.min_mask_area)?;
        crate::score::check_area_fraction("--min-object-area", self.objects.min_area)?;
        if !(1..=4).contains(&self.objects.min_visibility) {
            return Err(format!("--min-visibility {}: a visibility token, 1 to 4", self.objects.min_visibility));
        }
        // The class count (`--num-classes`) is not recorded, so the ids are not bounded by it.
        if self.road_train_ids.is_empty() {
            return Err("no road trainId: M_s would be empty".to_owned());
        }
        Ok(())
    }

    /// Checks a scoring size against [`MIN_SCORE_SIDE`], [`MAX_SIDE`] and [`MAX_SCORE_PIXELS`].
    ///
    /// ```
    /// use pgcm::pipeline::stages::ScoreSettings;
    /// assert!(ScoreSettings::check_score_size((384, 256)).is_ok());
    /// assert!(ScoreSettings::check_score_size((100_000, 100_000)).is_err());
    /// assert!(ScoreSettings::check_score_size((2, 2)).is_err());
    /// ```
    pub fn check_score_size((w, h): (u32, u32)) -> Result<(), String> {
        if w.min(h) < MIN_SCORE_SIDE {
            return Err(format!(
                "--score-size {w}x{h}: each side at least {MIN_SCORE_SIDE} pixels (smaller masks hold too few pixels for \
                 an IoU to mean anything; NRSeg's is 384x256)"
            ));
        }
        let pixels = u64::from(w) * u64::from(h);
        if pixels > MAX_SCORE_PIXELS {
            return Err(format!(
                "--score-size {w}x{h} has {pixels} pixels; at most {MAX_SCORE_PIXELS} (1600x900, the real cameras' \
                 resolution: a larger size adds no detail to either mask, only memory)"
            ));
        }
        if w.max(h) > MAX_SIDE {
            return Err(format!("--score-size {w}x{h}: each side at most {MAX_SIDE} pixels"));
        }
        Ok(())
    }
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
    /// The drift search (`--drift`).
    pub drift: AtomicU64,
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
    /// geometry, drift, write.
    pub fn seconds(&self) -> [(&'static str, f64); 7] {
        let s = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64 * 1e-9;
        [
            ("decode", s(&self.decode)),
            ("preprocess", s(&self.preprocess)),
            ("inference", s(&self.inference)),
            ("postprocess", s(&self.postprocess)),
            ("geometry", s(&self.geometry)),
            ("drift", s(&self.drift)),
            ("write", s(&self.write)),
        ]
    }
}

/// The real image of a camera, for `r_real`: its trainId map from the cache, or a model input to
/// segment (and cache), or the synthetic side's own input when the world is the real images.
#[derive(Debug)]
enum RealInput {
    Cached(Vec<u8>),
    Tensor(Vec<f32>),
    SameAsSegmented,
}

/// The real image's side of a camera (`--real-cache`).
#[derive(Debug)]
struct RealPrep {
    /// M_r at the real image's geometry (the whole frame at the scoring size).
    reference: Mask,
    input: Result<RealInput, String>,
    /// The pixels of the real frame at the scoring size (all of them).
    region: Region,
}

/// A camera's input to segmentation.
#[derive(Debug)]
enum SegInput {
    /// A preprocessed model input.
    Tensor(Vec<f32>),
    /// A precomputed trainId map at the scoring size.
    TrainIds(Vec<u8>),
}

/// One camera after preparation.
#[derive(Debug)]
struct CameraPrep {
    /// The camera's channel and the real image's file stem (names the saved trainIds).
    channel: &'static str,
    stem: String,
    reference: Result<RefInput, String>,
    segmented: Result<SegInput, String>,
    /// The pixels at the scoring size that show the real frame (not padding); both masks are
    /// zero outside.
    region: Option<Region>,
    /// With `--drift`: the camera at the scoring size, through the world's image transform.
    scoring_camera: Option<Camera>,
    /// With projected references: what the camera should show besides the road
    /// ([`crate::consistency`]).
    consistency: Option<ConsistencyReference>,
    /// With `--real-cache`: the real image's side.
    real: Option<RealPrep>,
}

/// What the drift search of a frame needs beyond its masks.
#[derive(Debug)]
struct Layout {
    frame: FrameGeometry,
    road: RoadLabels,
    masks: MaskSettings,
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
    /// With `--drift` and projected references.
    layout: Option<Layout>,
    /// With `--geometry-check warn`: how the frame's bars disagree with the geometry.
    geometry_warning: Option<String>,
}

impl Prepared {
    /// The model inputs of this frame, in camera order: synthetic first, then real references,
    /// then the real images `r_real` is scored on that the cache does not hold.
    pub fn tensors(&self) -> Vec<&[f32]> {
        let seg = self.cameras.iter().filter_map(|c| match &c.segmented {
            Ok(SegInput::Tensor(t)) => Some(t.as_slice()),
            _ => None,
        });
        let reference = self.cameras.iter().filter_map(|c| match &c.reference {
            Ok(RefInput::Tensor(t)) => Some(t.as_slice()),
            _ => None,
        });
        let real = self.cameras.iter().filter_map(|c| match c.real.as_ref().map(|r| &r.input) {
            Some(Ok(RealInput::Tensor(t))) => Some(t.as_slice()),
            _ => None,
        });
        seg.chain(reference).chain(real).collect()
    }

    /// How many of this frame's real images (`--real-cache`) were read from the cache, and how
    /// many are segmented now.
    pub fn real_images(&self) -> (usize, usize) {
        self.cameras.iter().filter_map(|c| c.real.as_ref()).fold((0, 0), |(cached, now), r| match &r.input {
            Ok(RealInput::Cached(_)) => (cached + 1, now),
            Ok(RealInput::Tensor(_) | RealInput::SameAsSegmented) => (cached, now + 1),
            Err(_) => (cached, now),
        })
    }

    /// The pixels of camera `camera` at the scoring size that show the real frame, once its
    /// image's geometry is known.
    pub fn scored_region(&self, camera: usize) -> Option<Region> {
        self.cameras.get(camera)?.region
    }

    /// With `--geometry-check warn`, why this frame's bars disagree with the world's geometry.
    pub fn geometry_warning(&self) -> Option<&str> {
        self.geometry_warning.as_deref()
    }

    /// How many of this frame's M_s were read from label-map files.
    pub fn label_maps_read(&self) -> usize {
        self.cameras.iter().filter(|c| matches!(c.segmented, Ok(SegInput::TrainIds(_)))).count()
    }
}

/// A world model's image of one camera: its pixels (when decoded) and its size.
type SyntheticImage = (Option<image::RgbImage>, (u32, u32));

/// Why there is no image file at `path`: missing, or something else in its place.
fn not_a_file(path: &Path) -> Option<String> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => None,
        Ok(m) if m.is_dir() => Some(format!("{} is a directory, not an image file", path.display())),
        Ok(_) => Some(format!("{} is not a regular file", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Some(format!("{} is missing", path.display())),
        Err(e) => Some(format!("{} cannot be read: {e}", path.display())),
    }
}

fn decode(path: &Path) -> Result<image::RgbImage, String> {
    if let Some(e) = not_a_file(path) {
        return Err(e);
    }
    crate::jpeg::open(path).map(|i| i.to_rgb8()).map_err(|e| e.to_string())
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

/// Reads a precomputed trainId map (PNG, or JPEG) at the scoring size; a JPEG's values are taken
/// as they are, nearest-neighbour, never smoothed.
fn read_train_ids(path: &Path, settings: &ScoreSettings) -> Result<Vec<u8>, String> {
    if let Some(e) = not_a_file(path) {
        return Err(e);
    }
    let img = crate::jpeg::open(path).map_err(|e| e.to_string())?;
    let image::DynamicImage::ImageLuma8(ids) = img else {
        return Err(format!("{} is not an 8-bit single-channel trainId map", path.display()));
    };
    let (w, h) = ids.dimensions();
    let (tw, th) = settings.score_size;
    Ok(if (w, h) == (tw, th) { ids.into_raw() } else { resize_nearest(ids.as_raw(), w, h, tw, th) })
}

/// The trainId that marks a pixel as no class (Cityscapes' ignore label).
const VOID: u8 = 255;

/// `train_ids` (at `width`) with every pixel outside `region` void: a world's padding is in no
/// mask derived from them.
fn void_outside(mut train_ids: Vec<u8>, width: u32, region: Option<Region>) -> Vec<u8> {
    if let Some(region) = region {
        for (i, id) in train_ids.iter_mut().enumerate() {
            if !region_contains(region, width, i) {
                *id = VOID;
            }
        }
    }
    train_ids
}

/// Fills every identity column the index knows (timestamp, scene, location, each camera's
/// sample_data token and image path) before anything can fail, so that a frame whose map or
/// calibration is broken still says which frame it is.
fn identify(row: &mut ManifestRow, index: &NuScenesIndex, world: &World, sample: Token) {
    let Ok(s) = index.sample(sample) else { return };
    row.timestamp = s.timestamp;
    if let Ok(scene) = index.scene(s.scene_token) {
        row.scene_token = scene.token.to_string();
        row.scene_name.clone_from(&scene.name);
        if let Ok(location) = index.location(scene) {
            location.clone_into(&mut row.location);
        }
    }
    for (cam, channel) in row.cameras.iter_mut().zip(CAMERAS) {
        if let Ok(sd) = index.key_frame(sample, channel) {
            cam.sample_data_token = sd.token.to_string();
            cam.image = world.image_path(channel, file_stem(&sd.filename)).display().to_string();
        }
    }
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
        cameras: vec![CameraScore::default(); CAMERAS.len()],
        ..ManifestRow::default()
    };
    let fail = |row: ManifestRow, e: String| Prepared {
        row,
        cameras: Vec::new(),
        frame_error: Some(e),
        layout: None,
        geometry_warning: None,
    };
    let index = &reference.index;
    let geometry = StageTimes::time(&times.geometry, || -> Result<_, String> {
        identify(&mut row, index, world, sample);
        let frame = reference.frame(sample).map_err(|e| e.to_string())?;
        // Projected references also give the object consistency its walkway and boxes.
        let labels = match settings.reference {
            ReferenceMode::Projected => {
                let road = reference.road_labels(&frame).map_err(|e| e.to_string())?;
                let walkway = reference.class_labels(&frame, &[BevClass::Walkway]).map_err(|e| e.to_string())?;
                Some((road, walkway))
            }
            ReferenceMode::Real => None,
        };
        Ok((frame, labels))
    });
    let (frame, labels) = match geometry {
        Ok(g) => g,
        Err(e) => return fail(row, e),
    };
    let (sw, sh) = settings.score_size;
    // The world is the real images themselves (`--world real`): the cache holds their M_s.
    let cached_selves: Vec<Option<Vec<u8>>> = frame
        .cameras
        .iter()
        .map(|view| {
            let stem = file_stem(&view.filename);
            match &settings.real {
                Some(cache) if world.image_path(view.channel, stem) == index.dataroot().join(&view.filename) => {
                    cached_map(cache, view.channel, stem)
                }
                _ => None,
            }
        })
        .collect();
    // The synthetic images: their size fixes the geometry; they are decoded for the model and
    // for the geometry check, which looks at all six before anything else is done, and not
    // when their trainId map is cached (`--world real`).
    let with_pixels = matches!(settings.segmentation, SegmentationSource::Model { .. })
        || settings.geometry_check != GeometryCheck::Off;
    let images: Vec<Result<SyntheticImage, String>> = frame
        .cameras
        .iter()
        .zip(&cached_selves)
        .map(|(view, cached_self)| {
            let path = world.image_path(view.channel, file_stem(&view.filename));
            if with_pixels && cached_self.is_none() {
                return StageTimes::time(&times.decode, || decode(&path)).map(|img| {
                    let dims = img.dimensions();
                    (Some(img), dims)
                });
            }
            match not_a_file(&path) {
                Some(e) => Err(e),
                None => image::image_dimensions(&path)
                    .map(|dims| (None, dims))
                    .map_err(|e| format!("{} cannot be read: {e}", path.display())),
            }
        })
        .collect();
    let mut geometry_warning = None;
    if settings.geometry_check != GeometryCheck::Off {
        let mismatch = StageTimes::time(&times.geometry, || {
            let fitting = images.iter().filter_map(|i| match i {
                Ok((Some(img), (w, h))) if world.geometry.check(*w, *h).is_ok() => Some(img),
                _ => None,
            });
            crate::bars::frame_mismatch(world, fitting)
        });
        match (mismatch, settings.geometry_check) {
            (Some(m), GeometryCheck::Error) => return fail(row, m),
            (m, _) => geometry_warning = m,
        }
    }
    let keep_pixels = matches!(settings.segmentation, SegmentationSource::Model { .. });
    let mut cameras = Vec::with_capacity(frame.cameras.len());
    for (((i, view), decoded), cached_self) in frame.cameras.iter().enumerate().zip(images).zip(cached_selves) {
        let stem = file_stem(&view.filename);
        let path = world.image_path(view.channel, stem);
        let real_image = index.dataroot().join(&view.filename);
        let decoded = decoded.map(|(img, dims)| (img.filter(|_| keep_pixels), dims));
        let (image, transform) = match decoded {
            Ok((image, (w, h))) => (
                image,
                world.geometry.check(w, h).map_err(|e| format!("{}: {e} ({} world)", path.display(), world.name)),
            ),
            Err(e) => (None, Err(e)),
        };
        let region = transform.as_ref().ok().map(|t| world.geometry.region(&t.then_resize(sw, sh)));
        let segmented = match (&settings.segmentation, &image, &transform) {
            (_, _, Err(e)) => Err(e.clone()),
            (SegmentationSource::Model { .. }, None, Ok(_)) if cached_self.is_some() => {
                Ok(SegInput::TrainIds(cached_self.clone().expect("checked")))
            }
            (SegmentationSource::Model { preprocess, .. }, Some(img), Ok(_)) => {
                Ok(SegInput::Tensor(StageTimes::time(&times.preprocess, || preprocess.run(img))))
            }
            (SegmentationSource::Masks { template }, _, Ok(_)) => {
                let mask_path = masks_path(world, template, view.channel, stem);
                StageTimes::time(&times.decode, || read_train_ids(&mask_path, settings)).map(SegInput::TrainIds)
            }
            (SegmentationSource::Model { .. }, None, Ok(_)) => unreachable!("the model path always decodes"),
        };
        let mut consistency = None;
        let reference_input = match (settings.reference, &labels, &transform) {
            (_, _, Err(e)) => Err(e.clone()),
            (ReferenceMode::Projected, Some((road, walkway)), Ok(t)) => {
                let t = t.then_resize(sw, sh);
                let region = region.expect("a transform gives a region");
                Ok(RefInput::Mask(StageTimes::time(&times.geometry, || {
                    let masks = reference.masks_in(&frame, road, i, &t, region);
                    let camera = view.camera.transformed(&t);
                    let near = reference.settings.masks.near_m;
                    consistency = Some(ConsistencyReference::new(
                        &camera,
                        &frame.bev,
                        &frame.annotations,
                        walkway,
                        &masks,
                        near,
                        region,
                        settings.objects.min_visibility,
                    ));
                    masks.mr
                })))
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
        let scoring_camera = match (&settings.drift, &transform) {
            (Some(_), Ok(t)) => Some(view.camera.transformed(&t.then_resize(sw, sh))),
            _ => None,
        };
        let real = match (&settings.real, &labels) {
            (Some(cache), Some((road, _))) => {
                let t = ImageTransform::resize(view.camera.width, view.camera.height, sw, sh);
                let real_region = t.valid_region(view.camera.width, view.camera.height);
                let same_geometry = transform.as_ref().is_ok_and(|w| w.then_resize(sw, sh) == t);
                let reference_mask = match (&reference_input, same_geometry && region == Some(real_region)) {
                    (Ok(RefInput::Mask(m)), true) => m.clone(),
                    _ => StageTimes::time(&times.geometry, || reference.masks_in(&frame, road, i, &t, real_region).mr),
                };
                let input = if path == real_image && matches!(segmented, Ok(SegInput::Tensor(_))) {
                    Ok(RealInput::SameAsSegmented)
                } else if let Some(ids) = cached_self.or_else(|| cached_map(cache, view.channel, stem)) {
                    Ok(RealInput::Cached(ids))
                } else {
                    let SegmentationSource::Model { preprocess, .. } = &settings.segmentation else {
                        unreachable!("--real-cache needs the model (checked at start-up)")
                    };
                    StageTimes::time(&times.decode, || decode(&real_image))
                        .map(|img| RealInput::Tensor(StageTimes::time(&times.preprocess, || preprocess.run(&img))))
                };
                Some(RealPrep { reference: reference_mask, input, region: real_region })
            }
            _ => None,
        };
        cameras.push(CameraPrep {
            channel: view.channel,
            stem: stem.to_owned(),
            reference: reference_input,
            segmented,
            region,
            scoring_camera,
            consistency,
            real,
        });
    }
    let layout = match (&settings.drift, labels) {
        (Some(_), Some((road, ..))) => Some(Layout { frame, road, masks: reference.settings.masks.clone() }),
        _ => None,
    };
    Prepared { row, cameras, frame_error: None, layout, geometry_warning }
}

/// The cached trainId map of a real image, if the cache holds a usable one (an unusable one is
/// warned about and segmented again, which replaces it).
fn cached_map(cache: &RealCache, channel: &str, stem: &str) -> Option<Vec<u8>> {
    cache.get(channel, stem).unwrap_or_else(|e| {
        tracing::warn!("--real-cache: {e}; segmenting the image again");
        None
    })
}

fn masks_path(world: &World, template: &str, camera: &str, stem: &str) -> PathBuf {
    World { template: template.to_owned(), ..world.clone() }.image_path(camera, stem)
}

/// One camera's (reference, segmented) masks at the scoring size, or why it has none.
pub type CameraPair = Result<(Mask, Mask), String>;

/// One camera's masks at the scoring size, as scored: the reference, M_s and the trainId map M_s
/// was taken from (void outside the world's region).
#[derive(Debug)]
struct Segmented {
    reference: Mask,
    road: Mask,
    train_ids: Vec<u8>,
    /// With `--real-cache`: the real image's trainId map, or why it has none.
    real: Option<Result<Vec<u8>, String>>,
}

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
    Ok(segment(p, logits, settings)?.into_iter().map(|c| c.map(|c| (c.reference, c.road))).collect())
}

/// [`camera_masks`] with each camera's trainId map, which the object consistency reads.
fn segment(
    p: &Prepared,
    logits: Vec<QueryLogits>,
    settings: &ScoreSettings,
) -> Result<Vec<Result<Segmented, String>>, String> {
    if let Some(e) = &p.frame_error {
        return Err(e.clone());
    }
    let (sw, sh) = settings.score_size;
    let mut logits = logits.into_iter();
    // Non-finite logits (a broken export, an fp16 overflow) would argmax to class 0, road
    // everywhere, and score as a plausible row: they fail the camera instead.
    // `world`: the synthetic image's world and variant, `None` for the real image.
    let mut to_ids = |c: &CameraPrep, world: Option<(&str, &str)>| -> Result<Vec<u8>, String> {
        let q = logits.next().expect("one output per input");
        if !q.class_logits.iter().chain(&q.mask_logits).all(|v| v.is_finite()) {
            return Err("the model's output holds NaN or infinite logits".to_owned());
        }
        let SegmentationSource::Model { preprocess, postprocess } = &settings.segmentation else {
            unreachable!("model outputs come only with a model")
        };
        let ids = semantic_map(&q, *postprocess, preprocess.network_size(), sw, sh);
        if let Some(dir) = &settings.save_trainids {
            let path = trainid_path(dir, world, c.channel, &c.stem);
            let img = image::GrayImage::from_raw(sw, sh, ids.clone()).expect("one id per pixel");
            // Every folder below DIR is checked, so a link inside DIR leads no write out of it.
            nrseg_schemas::output::ensure_dir_below(dir, nrseg_schemas::output::parent_dir(&path))
                .map_err(std::io::Error::from)
                .and_then(|()| crate::io::write_png_atomic(&path, &img.into()))
                .map_err(|e| format!("--save-trainids: cannot write {}: {e}", path.display()))?;
        }
        Ok(ids)
    };
    let world = (p.row.world.as_str(), p.row.variant.as_str());
    // Pixels outside the region (a world's padding) are void, so in no mask and not in the IoU.
    let road_of = |ids: &[u8]| Mask::from_train_ids(sw, sh, ids, &settings.road_train_ids);
    let segmented: Vec<Result<Vec<u8>, String>> = p
        .cameras
        .iter()
        .map(|c| match &c.segmented {
            Ok(SegInput::Tensor(_)) => to_ids(c, Some(world)).map(|ids| void_outside(ids, sw, c.region)),
            Ok(SegInput::TrainIds(ids)) => Ok(void_outside(ids.clone(), sw, c.region)),
            Err(e) => Err(e.clone()),
        })
        .collect();
    let references: Vec<Result<Mask, String>> = p
        .cameras
        .iter()
        .map(|c| match &c.reference {
            Ok(RefInput::Tensor(_)) => to_ids(c, None).map(|ids| road_of(&void_outside(ids, sw, c.region))),
            Ok(RefInput::Mask(m)) => Ok(m.clone()),
            Err(e) => Err(e.clone()),
        })
        .collect();
    // The real images of `--real-cache`: newly segmented maps go into the cache.
    let keep = |c: &CameraPrep, ids: Vec<u8>| {
        if let Some(cache) = &settings.real
            && let Err(e) = cache.put(c.channel, &c.stem, &ids)
        {
            tracing::warn!("--real-cache: {e}; the image is segmented again by the next run");
        }
        ids
    };
    let real: Vec<Option<Result<Vec<u8>, String>>> = p
        .cameras
        .iter()
        .zip(&segmented)
        .map(|(c, seg)| {
            Some(match &c.real.as_ref()?.input {
                Ok(RealInput::Cached(ids)) => Ok(ids.clone()),
                Ok(RealInput::Tensor(_)) => to_ids(c, None).map(|ids| keep(c, ids)),
                Ok(RealInput::SameAsSegmented) => seg.clone().map(|ids| keep(c, ids)),
                Err(e) => Err(e.clone()),
            })
        })
        .collect();
    Ok(references
        .into_iter()
        .zip(segmented)
        .zip(real)
        .map(|((r, s), real)| {
            let (reference, train_ids) = (r?, s?);
            Ok(Segmented { reference, road: road_of(&train_ids), train_ids, real })
        })
        .collect())
}

/// Post-processes a frame's model outputs (`logits` in the order of [`Prepared::tensors`]) and
/// scores it.
pub fn finish(p: Prepared, logits: Vec<QueryLogits>, settings: &ScoreSettings, times: &StageTimes) -> ManifestRow {
    let masks = StageTimes::time(&times.postprocess, || segment(&p, logits, settings));
    let mut row = p.row;
    let cameras = match masks {
        Ok(cameras) => cameras,
        Err(e) => {
            row.status = STATUS_ERROR.into();
            row.error = Some(e);
            return row;
        }
    };
    let (sw, sh) = settings.score_size;
    StageTimes::time(&times.postprocess, || {
        let mut errors = Vec::new();
        let (mut ious, mut objects, mut walkway, mut real) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut missing, mut extra) = (None::<u32>, None::<u32>);
        for (i, masks) in cameras.iter().enumerate() {
            let channel = CAMERAS[i];
            let prep = &p.cameras[i];
            let min = settings.min_pixels(prep.region.unwrap_or((0, sw, 0, sh)));
            match masks {
                Ok(m) => {
                    let c = Counts::of(&m.reference, &m.road);
                    let iou = c.iou_min(settings.empty_rule, min.mask);
                    let cam = &mut row.cameras[i];
                    (cam.iou, cam.intersection, cam.union, cam.reference_pixels, cam.segmented_pixels) =
                        (iou, c.intersection, c.union, c.reference, c.segmented);
                    ious.push(iou);
                    if let Some(reference) = &prep.consistency {
                        let c = CameraConsistency::of(reference, &m.train_ids, min);
                        (cam.iou_objects, cam.iou_walkway) = (c.objects, c.walkway);
                        (cam.objects_missing, cam.objects_extra) = (Some(c.counts.missing), Some(c.counts.extra));
                        objects.push(c.objects);
                        walkway.push(c.walkway);
                        missing = Some(missing.unwrap_or(0) + c.counts.missing);
                        extra = Some(extra.unwrap_or(0) + c.counts.extra);
                    }
                    match (&m.real, &prep.real) {
                        (Some(Ok(ids)), Some(r)) => {
                            let road = Mask::from_train_ids(sw, sh, ids, &settings.road_train_ids);
                            let min = settings.min_pixels(r.region);
                            cam.iou_real = Counts::of(&r.reference, &road).iou_min(settings.empty_rule, min.mask);
                            real.push(Some(cam.iou_real));
                        }
                        (Some(Err(e)), _) => {
                            tracing::warn!(sample = %row.sample_token, "{channel}: the real image has no r_real: {e}");
                            real.push(None);
                        }
                        _ => {}
                    }
                }
                Err(e) => {
                    // M_r comes from the geometry alone: report its size even when M_s failed.
                    if let Some(CameraPrep { reference: Ok(RefInput::Mask(m)), .. }) = p.cameras.get(i) {
                        row.cameras[i].reference_pixels = m.count();
                    }
                    errors.push(format!("{channel}: {e}"));
                }
            }
        }
        row.cameras_scored = ious.iter().flatten().count() as u8;
        if errors.is_empty() {
            row.status = STATUS_OK.into();
            row.r = frame_score(&ious);
            row.r_objects = frame_score(&objects);
            row.r_walkway = frame_score(&walkway);
            (row.objects_missing, row.objects_extra) = (missing, extra);
            // r_real needs every camera's real image: a mean over fewer cameras is another R.
            if !real.is_empty() && real.iter().all(Option::is_some) {
                row.r_real = frame_score(&real.into_iter().flatten().collect::<Vec<_>>());
                row.r_rel = match (row.r, row.r_real) {
                    (Some(r), Some(real)) if real > 0.0 => Some(r / real),
                    _ => None,
                };
            }
        } else {
            row.status = STATUS_ERROR.into();
            row.error = Some(errors.join("; "));
        }
    });
    if let (Some(drift), Some(layout), STATUS_OK) = (&settings.drift, &p.layout, row.status.as_str()) {
        StageTimes::time(&times.drift, || estimate_drift(&mut row, layout, &p.cameras, &cameras, drift, settings));
    }
    row
}

/// Fills the row's drift columns from the search over the cameras that were scored.
fn estimate_drift(
    row: &mut ManifestRow,
    layout: &Layout,
    preps: &[CameraPrep],
    masks: &[Result<Segmented, String>],
    drift: &DriftSettings,
    settings: &ScoreSettings,
) {
    let cameras: Vec<DriftCamera<'_>> = preps
        .iter()
        .zip(masks)
        .enumerate()
        .filter_map(|(index, (prep, pair))| match (&prep.scoring_camera, prep.region, pair) {
            (Some(camera), Some(region), Ok(m)) => Some(DriftCamera { index, camera, region, segmented: &m.road }),
            _ => None,
        })
        .collect();
    let Some(found) = crate::drift::estimate(&layout.frame, &layout.road, &layout.masks, &cameras, drift) else {
        return;
    };
    let min: Vec<u64> = cameras.iter().map(|c| settings.min_pixels(c.region).mask).collect();
    for ((c, counts), &m) in cameras.iter().zip(&found.counts).zip(&min) {
        row.cameras[c.index].iou_aligned = counts.iou_min(settings.empty_rule, m);
    }
    let axes = found.intervals;
    let (along, across) = axes.components(&found.offset);
    row.drift = Some(Drift {
        x_m: found.offset.x_m,
        y_m: found.offset.y_m,
        yaw_deg: found.offset.yaw_deg,
        r_aligned: found.r_aligned(settings.empty_rule, &min, false),
        confidence: axes.confidence(drift),
        axis_deg: Some(axes.axis_deg),
        along_m: Some(along),
        across_m: Some(across),
        sigma_along_m: Some(axes.along_m),
        sigma_across_m: Some(axes.across_m),
        sigma_yaw_deg: Some(axes.yaw_deg),
        r_aligned_cv: found.r_aligned(settings.empty_rule, &min, true),
    });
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

    #[test]
    fn non_finite_logits_fail_their_camera_which_keeps_its_reference_size() {
        let settings = ScoreSettings {
            score_size: (4, 2),
            road_train_ids: vec![0],
            empty_rule: EmptyRule::Skip,
            reference: ReferenceMode::Projected,
            segmentation: SegmentationSource::Model {
                preprocess: crate::segment::Preprocess::Direct { input_size: (4, 2) },
                postprocess: crate::segment::Postprocess::Detectron2,
            },
            save_trainids: None,
            drift: None,
            geometry_check: GeometryCheck::Error,
            min_mask_area: 0.0,
            objects: ObjectSettings::default(),
            segmentation_record: None,
            real: None,
        };
        let reference = Mask { width: 4, height: 2, data: vec![1, 1, 0, 0, 0, 0, 0, 0] };
        let cameras = CAMERAS
            .iter()
            .map(|&channel| CameraPrep {
                channel,
                stem: "x".to_owned(),
                reference: Ok(RefInput::Mask(reference.clone())),
                segmented: Ok(SegInput::Tensor(Vec::new())),
                region: None,
                scoring_camera: None,
                consistency: None,
                real: None,
            })
            .collect();
        let row = ManifestRow { cameras: vec![CameraScore::default(); CAMERAS.len()], ..ManifestRow::default() };
        let p = Prepared { row, cameras, frame_error: None, layout: None, geometry_warning: None };
        // One query, class 0 (road) against void, its mask everywhere.
        let logits = |v: f32| QueryLogits {
            queries: 1,
            classes_with_void: 2,
            class_logits: vec![v, 0.0],
            mask_height: 2,
            mask_width: 4,
            mask_logits: vec![v; 8],
        };
        let mut all: Vec<QueryLogits> = CAMERAS.iter().map(|_| logits(4.0)).collect();
        all[2] = logits(f32::NAN);
        let row = finish(p, all, &settings, &StageTimes::default());
        assert_eq!(row.status, STATUS_ERROR);
        let e = row.error.unwrap();
        assert!(e.starts_with("CAM_FRONT_LEFT: ") && e.contains("NaN") && !e.contains(';'), "{e}");
        assert_eq!(row.cameras[2].reference_pixels, 2, "M_r does not depend on the model");
        assert_eq!(row.cameras[0].iou, Some(0.25));
    }
}
