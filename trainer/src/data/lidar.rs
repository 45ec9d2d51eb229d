//! LiDAR depth targets for the camera encoder's depth distribution, as the NRSeg release builds
//! them (`data/tools.py`, `get_lidar_data_to_img`, called with `nsweeps=3, min_distance=2.2`
//! from `data/Stream_nus_seg.py`):
//!
//! 1. **Points.** The key frame's LIDAR_TOP sweep and up to `sweeps - 1` sweeps before it (the
//!    `prev` chain of LIDAR_TOP sample_data), each read from its nuScenes `.pcd.bin` (float32
//!    `x, y, z, intensity, ring` per point, in the sensor frame), without the points with
//!    `|x| < 2.2 and |y| < 2.2` (the devkit's `remove_close`: a square, not a circle), moved into
//!    the key frame's ego frame: `p = E_key^-1 E_sweep C_sweep q`.
//! 2. **Projection.** Into each camera through its own ego pose and calibration,
//!    `p_cam = C_cam^-1 E_cam^-1 E_key p`, `(u, v) = (K p_cam)_xy / z`, depth `d = z`, then
//!    through the view the network sees: `(u', v') = A (u, v)` (the crop, flip and rotation of
//!    the image, [`crate::data::augment`]).
//! 3. **Binning.** A point counts when `min - step/2 < d < max - step/2`, `u' > 0`, `v' > 0`
//!    and its feature cell `(floor(v') // s, floor(u') // s)` is inside the `fH x fW` map
//!    (stride `s`); its bin is `rint((d - min) / step)` (numpy's `rint`: half to even).
//!
//! The target of a cell is **occupancy**: 1 in every bin some point falls in, 0 elsewhere.
//! That is what the release's `points_imgs[cam, bin, row, col] += 1` computes: numpy's
//! buffered fancy-index increment adds 1 once per distinct index, however many points share
//! it. The depth loss ([`crate::loss::DepthLoss`]) normalises each cell's targets to sum to 1.

use std::path::Path;

use nalgebra::{Point2, Point3};
use nrseg_schemas::Token;
use nrseg_schemas::nuscenes::LIDAR_TOP;
use nrseg_schemas::nuscenes::index::NuScenesIndex;
use pgcm::frame::CameraView;
use pgcm::geometry::{Pose, pose_from_record};

use super::DataError;
use super::augment::Affine2;
use crate::model::lss::DepthBins;

/// The release's `min_distance`: points with `|x|` and `|y|` below it (sensor frame) are dropped.
pub const MIN_DISTANCE: f64 = 2.2;

/// The largest `.pcd.bin` read (a real nuScenes sweep is about 1.7 MB).
pub const MAX_POINT_FILE_BYTES: u64 = 64 << 20;

/// Bytes of one point: five float32.
const POINT_BYTES: usize = 20;

/// What the depth targets are made with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthTargetSettings {
    /// LiDAR sweeps aggregated (the key frame's and the ones before it).
    pub sweeps: usize,
    /// The lift's depth bins.
    pub bins: DepthBins,
    /// The camera feature stride.
    pub stride: u32,
}

/// Reads a nuScenes `.pcd.bin`: `x, y, z` of every point (the intensity and ring index are not
/// used), in the sensor frame.
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let path = dir.path().join("p.pcd.bin");
/// let point = [1.0_f32, -2.0, 0.5, 7.0, 3.0];
/// std::fs::write(&path, point.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
/// let points = nrseg::data::lidar::read_points(&path).unwrap();
/// assert_eq!(points, vec![nalgebra::Point3::new(1.0, -2.0, 0.5)]);
/// ```
pub fn read_points(path: &Path) -> Result<Vec<Point3<f64>>, DataError> {
    let bad = |reason: String| DataError::Image { path: path.to_path_buf(), reason };
    let len = std::fs::metadata(path).map_err(|e| bad(e.to_string()))?.len();
    if len > MAX_POINT_FILE_BYTES {
        return Err(bad(format!("{len} bytes: a point cloud larger than {MAX_POINT_FILE_BYTES} bytes is refused")));
    }
    let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    if bytes.len() % POINT_BYTES != 0 {
        return Err(bad(format!(
            "{} bytes is not a whole number of points (5 float32: x, y, z, intensity, ring)",
            bytes.len()
        )));
    }
    let f = |b: &[u8]| f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    let points: Vec<Point3<f64>> =
        bytes.chunks_exact(POINT_BYTES).map(|p| Point3::new(f(&p[0..4]), f(&p[4..8]), f(&p[8..12]))).collect();
    if let Some(p) = points.iter().find(|p| !p.coords.iter().all(|v| v.is_finite())) {
        return Err(bad(format!("a point is not finite: {p:?}")));
    }
    Ok(points)
}

/// The points of a sample's LiDAR sweeps in the ego frame of its LIDAR_TOP key frame, and that
/// ego pose (step 1 of the module docs).
pub fn key_frame_points(
    index: &NuScenesIndex,
    sample: Token,
    sweeps: usize,
) -> Result<(Vec<Point3<f64>>, Pose), DataError> {
    let key = index.key_frame(sample, LIDAR_TOP).map_err(|e| DataError::Split(e.to_string()))?;
    let ego = index.ego_pose(key);
    let key_ego = pose_from_record(ego.rotation, ego.translation);
    let to_key = key_ego.inverse();
    let mut out = Vec::new();
    let mut current = key;
    for _ in 0..sweeps.max(1) {
        let cal = index.calibration(current);
        let ego = index.ego_pose(current);
        let to_ego =
            to_key * pose_from_record(ego.rotation, ego.translation) * pose_from_record(cal.rotation, cal.translation);
        let points = read_points(&index.dataroot().join(&current.filename))?;
        out.extend(
            points.into_iter().filter(|p| !(p.x.abs() < MIN_DISTANCE && p.y.abs() < MIN_DISTANCE)).map(|p| to_ego * p),
        );
        match current.prev {
            Some(prev) => current = index.sample_data(prev).map_err(|e| DataError::Split(e.to_string()))?,
            None => break,
        }
    }
    Ok((out, key_ego))
}

/// Depth occupancy `[D, fH, fW]` (0/1) of `points` (in the key frame's ego frame `key_ego`) in
/// one camera seen through `view` (real pixels to input pixels) at an `input = (W, H)` size
/// (steps 2 and 3 of the module docs).
pub fn camera_targets(
    points: &[Point3<f64>],
    key_ego: &Pose,
    camera: &CameraView,
    view: &Affine2,
    input: (u32, u32),
    settings: &DepthTargetSettings,
) -> Vec<u8> {
    let (fw, fh) = ((input.0 / settings.stride) as usize, (input.1 / settings.stride) as usize);
    let bins = settings.bins;
    let depth = bins.count() as usize;
    let mut out = vec![0_u8; depth * fh * fw];
    let to_camera = camera.camera.to_global.inverse() * key_ego;
    let k = camera.camera.k;
    let (near, far) = (bins.min - bins.step / 2.0, bins.max - bins.step / 2.0);
    let stride = f64::from(settings.stride);
    for p in points {
        let c = to_camera * p;
        let d = c.z;
        if !(d > near && d < far) {
            continue;
        }
        let h = k * c.coords;
        let q = view.apply(Point2::new(h.x / h.z, h.y / h.z));
        if !(q.x > 0.0 && q.y > 0.0) {
            continue;
        }
        let (col, row) = ((q.x.floor() / stride).floor(), (q.y.floor() / stride).floor());
        if col >= fw as f64 || row >= fh as f64 {
            continue;
        }
        let bin = ((d - bins.min) / bins.step).round_ties_even() as usize;
        if bin < depth {
            out[(bin * fh + row as usize) * fw + col as usize] = 1;
        }
    }
    out
}
