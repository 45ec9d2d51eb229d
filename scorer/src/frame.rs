//! Everything the projection needs about one sample, gathered from the nuScenes index: the BEV
//! frame, the six calibrated cameras at their own timestamps, and the 3D boxes.

use nalgebra::{Matrix3, Point3, UnitQuaternion, Vector3};
use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::index::{IndexError, NuScenesIndex};
use nrseg_schemas::nuscenes::{CAMERAS, LIDAR_TOP};

use crate::geometry::camera::Camera;
use crate::geometry::{GroundPose, pose_from_record, rotation_from_record};

/// Errors gathering a sample's geometry.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// A table lookup failed.
    #[error(transparent)]
    Index(#[from] IndexError),
    /// A camera's calibration has no usable 3x3 intrinsic matrix.
    #[error(
        "{channel} of sample {sample}: calibrated_sensor {calibration} has no valid camera_intrinsic (found {found:?})"
    )]
    NoIntrinsics {
        /// The sample.
        sample: Token,
        /// The camera channel.
        channel: String,
        /// The calibrated_sensor token.
        calibration: Token,
        /// What the record holds.
        found: Vec<Vec<f64>>,
    },
}

/// Which annotation categories count as occluders in M_c: by dotted-name prefix
/// (`vehicle.` matches every vehicle); empty means all categories.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CategoryFilter {
    /// Accepted name prefixes; empty accepts every category.
    pub prefixes: Vec<String>,
}

impl CategoryFilter {
    /// Whether a category name passes.
    ///
    /// ```
    /// use pgcm::frame::CategoryFilter;
    /// let f = CategoryFilter { prefixes: vec!["vehicle.".into()] };
    /// assert!(f.accepts("vehicle.car") && !f.accepts("human.pedestrian.adult"));
    /// assert!(CategoryFilter::default().accepts("movable_object.barrier"));
    /// ```
    pub fn accepts(&self, category: &str) -> bool {
        self.prefixes.is_empty() || self.prefixes.iter().any(|p| category.starts_with(p.as_str()))
    }
}

/// An annotated 3D box in the global frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Box3 {
    /// Centre, metres.
    pub center: Point3<f64>,
    /// `[width, length, height]`, metres.
    pub size: [f64; 3],
    /// Box-to-global rotation.
    pub rotation: UnitQuaternion<f64>,
    /// Category name.
    pub category: String,
    /// The annotation's visibility token (nuScenes `visibility` table: 1 = 0-40 % of the
    /// object visible over the six cameras, 2 = 40-60 %, 3 = 60-80 %, 4 = 80-100 %); 0 when the
    /// token is none of these.
    pub visibility: u8,
}

impl Box3 {
    /// The 8 corners in the devkit's order: x = l/2 [1,1,1,1,-1,-1,-1,-1],
    /// y = w/2 [1,-1,-1,1,1,-1,-1,1], z = h/2 [1,1,-1,-1,1,1,-1,-1]; the first four are the front
    /// face, the bottom corners are [2, 3, 7, 6].
    pub fn corners(&self) -> [Point3<f64>; 8] {
        const X: [f64; 8] = [1., 1., 1., 1., -1., -1., -1., -1.];
        const Y: [f64; 8] = [1., -1., -1., 1., 1., -1., -1., 1.];
        const Z: [f64; 8] = [1., 1., -1., -1., 1., 1., -1., -1.];
        let [w, l, h] = self.size;
        std::array::from_fn(|i| self.center + self.rotation * Vector3::new(l / 2. * X[i], w / 2. * Y[i], h / 2. * Z[i]))
    }
}

/// One camera of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraView {
    /// Channel name, e.g. `CAM_FRONT`.
    pub channel: &'static str,
    /// Its key-frame sample_data token.
    pub sample_data: Token,
    /// The real image, relative to the dataroot.
    pub filename: String,
    /// Calibrated camera at the image's native resolution.
    pub camera: Camera,
}

/// A sample's geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameGeometry {
    /// The sample token.
    pub sample: Token,
    /// Map location of its scene.
    pub location: String,
    /// The BEV frame: yaw-only ego pose of the LIDAR_TOP key frame.
    pub bev: GroundPose,
    /// The six cameras in [`CAMERAS`] order.
    pub cameras: Vec<CameraView>,
    /// The annotated boxes that pass the category filter: the occluders of M_c.
    pub boxes: Vec<Box3>,
    /// Every annotated box, whatever the filter: the object consistency compares each kind of
    /// object with its own classes (`crate::consistency`), so it must not lose the pedestrians
    /// to `--box-categories vehicle.`.
    pub annotations: Vec<Box3>,
}

impl FrameGeometry {
    /// Gathers a sample's geometry; `filter` selects the occluding boxes among the annotations.
    pub fn from_index(index: &NuScenesIndex, sample: Token, filter: &CategoryFilter) -> Result<Self, FrameError> {
        let s = index.sample(sample)?;
        let scene = index.scene(s.scene_token)?;
        let location = index.location(scene)?.to_owned();
        let lidar = index.key_frame(sample, LIDAR_TOP)?;
        let ego = index.ego_pose(lidar);
        let bev = GroundPose::from_pose(&pose_from_record(ego.rotation, ego.translation));
        let cameras = CAMERAS
            .iter()
            .map(|&channel| {
                let sd = index.key_frame(sample, channel)?;
                let cal = index.calibration(sd);
                let k = intrinsics(&cal.camera_intrinsic).ok_or_else(|| FrameError::NoIntrinsics {
                    sample,
                    channel: channel.to_owned(),
                    calibration: cal.token,
                    found: cal.camera_intrinsic.clone(),
                })?;
                let ego = index.ego_pose(sd);
                let to_global =
                    pose_from_record(ego.rotation, ego.translation) * pose_from_record(cal.rotation, cal.translation);
                Ok(CameraView {
                    channel,
                    sample_data: sd.token,
                    filename: sd.filename.clone(),
                    camera: Camera { k, width: sd.width, height: sd.height, to_global },
                })
            })
            .collect::<Result<Vec<_>, FrameError>>()?;
        let annotations: Vec<Box3> = index
            .annotations(sample)?
            .map(|(a, category)| Box3 {
                center: Point3::from(a.translation),
                size: a.size,
                rotation: rotation_from_record(a.rotation),
                category: category.to_owned(),
                visibility: match a.visibility_token.as_str() {
                    t @ ("1" | "2" | "3" | "4") => t.as_bytes()[0] - b'0',
                    _ => 0,
                },
            })
            .collect();
        let boxes = annotations.iter().filter(|b| filter.accepts(&b.category)).cloned().collect();
        Ok(FrameGeometry { sample, location, bev, cameras, boxes, annotations })
    }
}

/// A 3x3 pinhole matrix from a `camera_intrinsic` record (row-major), if it is one.
fn intrinsics(rows: &[Vec<f64>]) -> Option<Matrix3<f64>> {
    if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
        return None;
    }
    let k = Matrix3::from_fn(|r, c| rows[r][c]);
    (k.determinant().abs() > 1e-9 && k.iter().all(|v| v.is_finite())).then_some(k)
}
