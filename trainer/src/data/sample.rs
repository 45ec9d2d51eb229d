//! One frame as plain vectors: six augmented images, each camera's input intrinsics and its
//! camera-to-BEV pose, and the BEV labels. Workers build these without any libtorch state; the
//! consumer turns them into tensors ([`crate::data::loader::HostBatch`]).
//!
//! The BEV frame is the sample's yaw-only LIDAR_TOP ego frame (`pgcm::frame::FrameGeometry::bev`,
//! the frame the labels are in). As a 3D pose `G` it rotates by the yaw about z and translates
//! by `(x, y, 0)`, so a global point keeps its height; a camera's pose in it is
//! `G^-1 ∘ camera.to_global` (the camera's ego pose at its own timestamp ∘ its calibration)
//! under [`CameraPose::Ego`], or its calibration alone under [`CameraPose::Calibration`] (the
//! release's `rots` / `trans`: the camera's ego frame taken for the LIDAR_TOP one, the ego's
//! motion between the two timestamps and its pitch and roll ignored).

use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use pgcm::bev::{BevClass, BevLabels};
use pgcm::frame::CameraView;
use pgcm::geometry::camera::ImageTransform;
use pgcm::geometry::{GroundPose, Pose, pose_from_record};
use serde::{Deserialize, Serialize};

use super::augment::{self, Affine2, View};
use super::lidar;
use super::perspective::{self, CameraPv, PvLabels, PvSources};
use super::rng::Rng;
use super::{Augment, DataError, Dataset, FramePlan, ImageChoice};

/// Which pose places a camera in the BEV frame (`--camera-pose`, module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CameraPose {
    /// The camera's ego pose at its own timestamp and its calibration, relative to the
    /// LIDAR_TOP key frame's yaw-only ego frame (the default).
    #[default]
    Ego,
    /// The calibration only (`calibrated_sensor`), as the release's data set passes `rots` and
    /// `trans` (`data/Stream_nus_seg.py`, `get_image_data`).
    Calibration,
}

/// The BEV frame as a 3D pose: `p_global = Rz(yaw) p + (x, y, 0)`.
///
/// ```
/// use nalgebra::{Point2, Point3};
/// use pgcm::geometry::GroundPose;
/// let g = GroundPose { yaw: 0.3, origin: Point2::new(5.0, -2.0) };
/// let p = Point3::new(7.0, 1.0, 1.5);
/// let local = nrseg::data::sample::bev_pose(&g).inverse() * p;
/// assert!((local.xy() - g.to_local(p.xy())).norm() < 1e-12);
/// assert_eq!(local.z, 1.5);
/// ```
pub fn bev_pose(bev: &GroundPose) -> Pose {
    Pose::from_parts(
        Translation3::new(bev.origin.x, bev.origin.y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), bev.yaw),
    )
}

/// One camera's input intrinsics `K' = A K` and camera-to-BEV pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraInput {
    /// `K'`, the intrinsics of the network's input image.
    pub intrinsics: Matrix3<f64>,
    /// Camera-to-BEV rotation (a matrix, as the network takes it).
    pub rotation: Rotation3<f64>,
    /// Camera-to-BEV translation, metres.
    pub translation: Vector3<f64>,
}

impl CameraInput {
    /// A camera seen through `view` (real image pixels to input pixels), in the BEV frame `bev`
    /// (the [`CameraPose::Ego`] placement).
    pub fn new(camera: &CameraView, bev: &GroundPose, view: &Affine2) -> Self {
        Self::placed(camera, &(bev_pose(bev).inverse() * camera.camera.to_global), view)
    }

    /// A camera seen through `view` whose camera-to-BEV pose is `to_bev`.
    pub fn placed(camera: &CameraView, to_bev: &Pose, view: &Affine2) -> Self {
        CameraInput {
            intrinsics: view.matrix() * camera.camera.k,
            rotation: to_bev.rotation.to_rotation_matrix(),
            translation: to_bev.translation.vector,
        }
    }
}

/// A frame's data as plain vectors, ready to become tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct HostFrame {
    /// The student's normalised images, planar, `[6, 3, H, W]`.
    pub images: Vec<f32>,
    /// Per camera: `K'` row-major (9), rotation row-major (9), translation (3).
    pub cameras: Vec<[f32; 21]>,
    /// The teacher's view: images and cameras (evaluation view, no colour jitter).
    pub teacher: Option<(Vec<f32>, Vec<[f32; 21]>)>,
    /// Labels `[6, X, Y]` as 0/1, class order [`BevClass::ALL`]; `None` when unlabelled.
    pub labels: Option<Vec<u8>>,
    /// The frame's consistency score `R` (1 for real images).
    pub r: f64,
    /// The world the images come from, `None` for real images.
    pub world: Option<usize>,
    /// The BEV frame (the sample's yaw-only LIDAR_TOP ego pose), for streaming alignment.
    pub pose: GroundPose,
    /// Perspective labels when the dataset asks for them ([`Dataset::pv_stride`]).
    pub pv_labels: Option<PvLabels>,
    /// LiDAR depth occupancy `[6, D, fH, fW]` (0/1) in the student's view, for labelled
    /// frames when the dataset asks for it ([`Dataset::depth`]).
    pub depth: Option<Vec<u8>>,
}

impl CameraInput {
    /// `K'`, `R` row-major and `t`, as f32.
    pub fn packed(&self) -> [f32; 21] {
        let mut out = [0.0_f32; 21];
        // nalgebra stores matrices column by column: a transpose's storage is row-major.
        let (k, r) = (self.intrinsics.transpose(), self.rotation.matrix().transpose());
        for (o, v) in out.iter_mut().zip(k.iter().chain(&r).chain(&self.translation)) {
            *o = *v as f32;
        }
        out
    }
}

/// Labels as 6 planar 0/1 channels in [`BevClass::ALL`] order.
pub fn label_channels(labels: &BevLabels) -> Vec<u8> {
    let packed = labels.packed();
    let mut out = Vec::with_capacity(packed.len() * BevClass::ALL.len());
    for class in BevClass::ALL {
        out.extend(packed.iter().map(|&b| u8::from(b & class.bit() != 0)));
    }
    out
}

/// Decodes an image as RGB.
fn decode(path: &std::path::Path) -> Result<image::RgbImage, DataError> {
    crate::data::decode_image(path).map(|i| i.to_rgb8())
}

/// Builds a frame: decodes its six images, draws each camera's view, resamples, jitters and
/// normalises, and rasterises its labels when it is labelled.
pub fn prepare(dataset: &Dataset, plan: &FramePlan) -> Result<HostFrame, DataError> {
    let frame = dataset.reference.frame(plan.sample)?;
    let dataroot = dataset.reference.index.dataroot();
    let (images, r, world) = match plan.images {
        ImageChoice::Real => (None, 1.0, None),
        ImageChoice::Synthetic { frame: f, choice } => {
            let c = &dataset.synthetic.frames[f].choices[choice];
            (Some(c), c.r, Some(c.world))
        }
    };
    let input = dataset.input_size;
    let plane = 3 * input.0 as usize * input.1 as usize;
    let mut student = Vec::with_capacity(6 * plane);
    let mut student_cams = Vec::with_capacity(6);
    let mut teacher = plan.teacher_view.then(|| (Vec::with_capacity(6 * plane), Vec::with_capacity(6)));
    let mut student_affines = Vec::with_capacity(6);
    let index = &dataset.reference.index;
    // Camera-to-BEV poses (module docs).
    let placements = frame
        .cameras
        .iter()
        .map(|view| match dataset.camera_pose {
            CameraPose::Ego => Ok(bev_pose(&frame.bev).inverse() * view.camera.to_global),
            CameraPose::Calibration => {
                let sd = index.sample_data(view.sample_data).map_err(|e| DataError::Split(e.to_string()))?;
                let cal = index.calibration(sd);
                Ok(pose_from_record(cal.rotation, cal.translation))
            }
        })
        .collect::<Result<Vec<Pose>, DataError>>()?;
    // Each camera's real -> stored-image transform and stored size (where a trainId map of the
    // stored image is read, for the perspective labels).
    let mut stored_views = Vec::with_capacity(6);
    for (cam, view) in frame.cameras.iter().enumerate() {
        let real = (view.camera.width, view.camera.height);
        let (path, geometry) = match images {
            None => (dataroot.join(&view.filename), None),
            Some(c) => (c.images[cam].clone(), Some(dataset.synthetic.worlds[c.world].geometry)),
        };
        let stored = decode(&path)?;
        let (sw, sh) = stored.dimensions();
        let real_to_stored = match geometry {
            None => ImageTransform::resize(real.0, real.1, sw, sh),
            Some(g) => g.transform_for(sw, sh).ok_or_else(|| DataError::Image {
                path: path.clone(),
                reason: format!("{sw}x{sh} does not match the world's image geometry {g:?}"),
            })?,
        };
        let real_to_stored = Affine2::from_image_transform(&real_to_stored);
        stored_views.push((real_to_stored, (sw, sh)));
        let render = |v: &View| {
            let mut pixels = augment::warp(&stored, &real_to_stored, &v.affine, input);
            if let Some(color) = v.color {
                color.apply(&mut pixels);
            }
            augment::normalize(&mut pixels);
            (pixels, CameraInput::placed(view, &placements[cam], &v.affine).packed())
        };
        let student_view = match plan.augment {
            Augment::Train(seed) => {
                dataset.views.augment.view(real, input, Some(&mut Rng::derive(seed, &[cam as u64])))
            }
            Augment::Eval => dataset.views.eval(real, input),
        };
        let (pixels, camera) = render(&student_view);
        student.extend(pixels);
        student_cams.push(camera);
        student_affines.push(student_view.affine);
        if let Some((images, cams)) = teacher.as_mut() {
            let (pixels, camera) = render(&dataset.views.teacher(real, input));
            images.extend(pixels);
            cams.push(camera);
        }
    }
    // `--realign`: a synthetic frame trains on the map moved by its estimated drift; the
    // perspective labels are projected from these, so they move with them.
    let bev_labels = match (plan.labelled, images.and_then(|c| c.realign)) {
        (false, _) => None,
        (true, Some(offset)) => Some(dataset.reference.bev_labels_moved(&frame, &offset)?),
        (true, None) => Some(dataset.reference.bev_labels(&frame)?),
    };
    let pv_labels = match dataset.pv_stride {
        Some(stride) => {
            let set = world.map_or_else(|| "real".to_owned(), |w| dataset.synthetic.worlds[w].label());
            let cameras: Vec<CameraPv<'_>> = student_cams
                .iter()
                .zip(&student_affines)
                .zip(&stored_views)
                .map(|((packed, affine), (to_stored, size))| CameraPv {
                    packed,
                    affine,
                    set: &set,
                    stored: (to_stored, *size),
                })
                .collect();
            let sources =
                PvSources { source: dataset.pv_labels, masks: dataset.pv_masks.as_deref().map(|t| (t, dataroot)) };
            Some(perspective::frame_labels(&frame, bev_labels.as_ref(), &cameras, (input, stride), sources)?)
        }
        None => None,
    };
    let depth = match (&dataset.depth, plan.labelled) {
        (Some(settings), true) => {
            let (points, key_ego) = lidar::key_frame_points(index, plan.sample, settings.sweeps)?;
            let mut out = Vec::new();
            for (view, affine) in frame.cameras.iter().zip(&student_affines) {
                out.extend(lidar::camera_targets(&points, &key_ego, view, affine, input, settings));
            }
            Some(out)
        }
        _ => None,
    };
    let labels = bev_labels.as_ref().map(label_channels);
    Ok(HostFrame {
        images: student,
        cameras: student_cams,
        teacher,
        labels,
        r,
        world,
        pose: frame.bev,
        pv_labels,
        depth,
    })
}
