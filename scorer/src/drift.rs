//! How far off a synthetic frame's layout is: the rigid BEV offset of the map and the boxes that
//! best explains the road the segmenter sees (`pgcm-score --drift`).
//!
//! An offset moves the map in the sample's BEV frame (x forward, y left, origin at the
//! LIDAR_TOP ego position): first a rotation by `yaw_deg` about the origin, then a translation
//! by (`x_m`, `y_m`). A world model that drew the map moved by an offset G shows the true map
//! as a camera moved by G⁻¹ would see it (the motion keeps the ground plane), so M_o at an
//! offset is M_o of the moved cameras: the exact vector M_o serves every candidate without
//! re-rasterising anything.
//!
//! The boxes stay where they are annotated by default ([`BoxMotion::Stay`]): world models
//! condition on each box and draw its object there far more faithfully than they follow the
//! map, so the synthetic image's occluders are the annotated boxes, and M_c is computed once per
//! camera and level. Moving the boxes with the map ([`BoxMotion::Move`], `--drift-boxes move`)
//! models a frame whose whole layout is displaced, as a wrong camera pose would give. On the
//! fixture world (map drifted, objects in place) moving them costs more IoU beside each box than
//! the road edges gain, and the estimate of a 1 m drift lands near zero.
//!
//! The search maximises the pooled IoU of M_r against M_s over the cameras (Σ|M_r ∩ M_s| /
//! Σ|M_r ∪ M_s|, so a camera counts by its road area, not as a sixth of the frame), coarse to
//! fine: every offset of a grid four translation steps and two rotation steps apart over the
//! whole range at a quarter of the scoring size, then the 27 neighbours of the best at twice
//! the finest steps at half the size, then at the finest steps at the scoring size until the
//! best is no neighbour's. M_s is reduced by block majority, the cameras by scaling their
//! intrinsics, so a reduced pixel is the block of scoring pixels it covers.
//!
//! **Per axis.** The offset is then read on the road's own axes: the along-road direction is
//! that of the road the ego drives on, the dominant direction of the road's edges within
//! [`AXIS_RADIUS_M`] of the ego among those within 45 degrees of its heading ([`road_axis`]:
//! the map decides it, not the noisy landscape), the across-road direction its left normal. Along each axis (and for the
//! rotation) the scoring-size landscape is walked out from the best offset until the pooled
//! IoU falls [`SIGMA_DROP`] below the best; the half-width of that interval is the axis'
//! sigma, equal to the search range when the landscape never falls that far (a straight road
//! seen side-on leaves a shift along it unobservable, and its along-road component is then a
//! near-tie between noisy IoUs, not an estimate).
//!
//! **Leave one camera out.** R at the offset (`r_aligned`) is a maximum over a few hundred
//! candidates scored on the same M_s, so it is at least R by construction. Every offset
//! evaluated at the scoring size keeps its per-camera counts (the landscape), and each camera
//! is also scored at the offset that is best for the *other* cameras there
//! ([`DriftEstimate::cv_counts`]): an estimate that does not see the camera's own noise. It
//! reuses the landscape, so it costs no evaluation beyond the search's.

use nalgebra::Point2;

use crate::bev::BevLabels;
use crate::frame::FrameGeometry;

use crate::geometry::GroundPose;
use crate::geometry::camera::{Camera, ImageTransform};
use crate::masks::boxes::box_mask;
use crate::masks::{Mask, MaskSettings, Region, RoadLabels, road_mask, without};

use crate::score::{Counts, EmptyRule, frame_score};

/// Whether the boxes move with the map in the drift search.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum BoxMotion {
    /// The boxes stay where they are annotated; only the map moves.
    #[default]
    Stay,
    /// The boxes move with the map (the whole layout is displaced).
    Move,
}

/// The search range and finest steps of `--drift`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DriftSettings {
    /// Largest translation searched along each BEV axis, metres.
    pub range_m: f64,
    /// Largest rotation searched, degrees.
    pub range_deg: f64,
    /// Finest translation step, metres.
    pub step_m: f64,
    /// Finest rotation step, degrees.
    pub step_deg: f64,
    /// Whether the boxes move with the map.
    pub boxes: BoxMotion,
}

impl Default for DriftSettings {
    /// ±3 m at 0.25 m and ±3° at 0.5°: a layout off by more than a lane width is a gross error
    /// rather than a drift.
    fn default() -> Self {
        DriftSettings { range_m: 3.0, range_deg: 3.0, step_m: 0.25, step_deg: 0.5, boxes: BoxMotion::Stay }
    }
}

impl DriftSettings {
    /// Checks that the range and steps make a search.
    ///
    /// ```
    /// use pgcm::drift::DriftSettings;
    /// assert!(DriftSettings::default().check().is_ok());
    /// assert!(DriftSettings { step_m: 0.0, ..DriftSettings::default() }.check().is_err());
    /// ```
    pub fn check(&self) -> Result<(), String> {
        let DriftSettings { range_m, range_deg, step_m, step_deg, .. } = *self;
        if !(step_m > 0.0 && step_deg > 0.0 && step_m.is_finite() && step_deg.is_finite()) {
            return Err(format!("--drift-step {step_m},{step_deg}: both steps must be positive"));
        }
        if !(range_m >= 0.0 && range_deg >= 0.0 && range_m <= 50.0 && range_deg <= 180.0) {
            return Err(format!("--drift-range {range_m},{range_deg}: 0-50 m and 0-180 degrees"));
        }
        if range_m / step_m > 400.0 || range_deg / step_deg > 400.0 {
            return Err(format!(
                "--drift-range {range_m},{range_deg} at --drift-step {step_m},{step_deg}: more than 400 steps per axis"
            ));
        }
        let grid = self.coarse_candidates();
        if grid > MAX_DRIFT_CANDIDATES {
            return Err(format!(
                "--drift-range {range_m},{range_deg} at --drift-step {step_m},{step_deg}: {grid} offsets on the coarse \
                 grid, at most {MAX_DRIFT_CANDIDATES} (each is a pass over the frame's six cameras; the default \
                 searches {})",
                DriftSettings::default().coarse_candidates()
            ));
        }
        Ok(())
    }

    /// The coarse grid's translation and rotation steps: four and three finest steps, at most
    /// the range.
    fn coarse_steps(&self) -> (f64, f64) {
        (
            (4.0 * self.step_m).min(self.range_m.max(self.step_m)),
            (3.0 * self.step_deg).min(self.range_deg.max(self.step_deg)),
        )
    }

    /// How many offsets the first level of the search scores (the later levels add at most
    /// 262 more).
    ///
    /// ```
    /// use pgcm::drift::DriftSettings;
    /// assert_eq!(DriftSettings::default().coarse_candidates(), 7 * 7 * 5);
    /// let wide = DriftSettings { range_m: 50.0, range_deg: 180.0, ..DriftSettings::default() };
    /// assert!(wide.check().unwrap_err().contains("2458441 offsets"));
    /// ```
    pub fn coarse_candidates(&self) -> usize {
        let (m, deg) = self.coarse_steps();
        let (t, r) = (axis(self.range_m, m).len(), axis(self.range_deg, deg).len());
        t * t * r
    }
}

/// Most offsets the coarse level of a drift search may score per frame: about 80 times the
/// default search, whose frame takes a fraction of a second; `--drift-range 50,180` asked for
/// 2.5 million, over 90 s per frame.
pub const MAX_DRIFT_CANDIDATES: usize = 20_000;

/// A rigid motion of the layout in the BEV frame: rotation about the origin, then translation.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Offset {
    /// Forward translation, metres.
    pub x_m: f64,
    /// Leftward translation, metres.
    pub y_m: f64,
    /// Counter-clockwise rotation seen from above, degrees.
    pub yaw_deg: f64,
}

impl Offset {
    /// The camera that sees the true map as `camera` sees the map moved by this offset, for the
    /// sample whose BEV frame is `bev`.
    ///
    /// ```
    /// use nalgebra::{Matrix3, Point2};
    /// use pgcm::drift::Offset;
    /// use pgcm::geometry::{GroundPose, camera::Camera};
    /// let bev = GroundPose { yaw: 0.3, origin: Point2::new(5.0, -2.0) };
    /// let cam = Camera { k: Matrix3::identity(), width: 1, height: 1, to_global: bev.pose() };
    /// // Moving the map 2 m forward is moving the camera 2 m back.
    /// let moved = Offset { x_m: 2.0, y_m: 0.0, yaw_deg: 0.0 }.camera_seeing_moved(&cam, &bev);
    /// let back = bev.pose() * nalgebra::Point3::new(-2.0, 0.0, 0.0);
    /// assert!((moved.to_global.translation.vector - back.coords).norm() < 1e-12);
    /// ```
    pub fn camera_seeing_moved(&self, camera: &Camera, bev: &GroundPose) -> Camera {
        let to_global = self.moved_frame(bev).pose() * bev.pose().inverse() * camera.to_global;
        Camera { to_global, ..camera.clone() }
    }

    /// The frame in which the true map reads as the map moved by this offset reads in `bev`
    /// (`bev ∘ G⁻¹`): the map rasterised in it gives the moved labels on the sample's grid.
    ///
    /// ```
    /// use nalgebra::Point2;
    /// use pgcm::drift::Offset;
    /// use pgcm::geometry::GroundPose;
    /// let bev = GroundPose { yaw: 0.5, origin: Point2::new(10.0, 3.0) };
    /// let offset = Offset { x_m: 1.0, y_m: -2.0, yaw_deg: 30.0 };
    /// // The map point at `p` in the sample's frame shows at `G p`: read in the moved frame, it
    /// // is where it was.
    /// let p = Point2::new(4.0, 1.0);
    /// let (s, c) = 30f64.to_radians().sin_cos();
    /// let moved = Point2::new(c * p.x - s * p.y + 1.0, s * p.x + c * p.y - 2.0);
    /// let g = offset.moved_frame(&bev).to_global(moved);
    /// assert!((g - bev.to_global(p)).norm() < 1e-12);
    /// ```
    pub fn moved_frame(&self, bev: &GroundPose) -> GroundPose {
        GroundPose::from_pose(&(bev.pose() * self.motion().pose().inverse()))
    }

    /// The offset as a rigid motion of the BEV plane: `G p = R(yaw) p + (x, y)`, which
    /// [`GroundPose::to_global`] is.
    pub fn motion(&self) -> GroundPose {
        GroundPose { yaw: self.yaw_deg.to_radians(), origin: Point2::new(self.x_m, self.y_m) }
    }
}

impl From<&nrseg_schemas::manifest::Drift> for Offset {
    /// The offset a manifest row records.
    fn from(d: &nrseg_schemas::manifest::Drift) -> Self {
        Offset { x_m: d.x_m, y_m: d.y_m, yaw_deg: d.yaw_deg }
    }
}

impl Offset {
    /// The part of a recorded drift estimate on its determined axes: the along-road and
    /// across-road components whose sigma is at most `max_sigma_m`, the rotation if its sigma is
    /// at most `max_sigma_deg`, the rest zero. What `nrseg-train --realign` moves labels by: a
    /// component the landscape does not determine (along a straight road) is a near-tie between
    /// noisy IoUs, and moving crossings and stop lines by it would add the error it claims to
    /// remove. A manifest without the intervals (pgcm-score 0.1) gives the whole estimate.
    ///
    /// ```
    /// use nrseg_schemas::manifest::Drift;
    /// use pgcm::drift::Offset;
    /// // A road along y: 2 m along it (undetermined), 0.3 m across it (to +x: its right).
    /// let d = Drift {
    ///     x_m: -0.3, y_m: 2.0, yaw_deg: 0.5, axis_deg: Some(90.0), along_m: Some(2.0), across_m: Some(0.3),
    ///     sigma_along_m: Some(3.0), sigma_across_m: Some(0.1), sigma_yaw_deg: Some(0.2), ..Drift::default()
    /// };
    /// let o = Offset::determined(&d, 0.5, 1.0);
    /// assert!((o.x_m + 0.3).abs() < 1e-12 && o.y_m.abs() < 1e-12 && o.yaw_deg == 0.5);
    /// ```
    pub fn determined(d: &nrseg_schemas::manifest::Drift, max_sigma_m: f64, max_sigma_deg: f64) -> Offset {
        let (Some(axis), Some(along), Some(across), Some(sa), Some(sc), Some(sy)) =
            (d.axis_deg, d.along_m, d.across_m, d.sigma_along_m, d.sigma_across_m, d.sigma_yaw_deg)
        else {
            return Offset::from(d);
        };
        let keep = |v: f64, sigma: f64, max: f64| if sigma <= max { v } else { 0.0 };
        let (along, across) = (keep(along, sa, max_sigma_m), keep(across, sc, max_sigma_m));
        let (s, c) = axis.to_radians().sin_cos();
        Offset { x_m: c * along - s * across, y_m: s * along + c * across, yaw_deg: keep(d.yaw_deg, sy, max_sigma_deg) }
    }
}

/// `labels` with the map moved by `offset` (a cell shows what lay at `G⁻¹` of its centre,
/// nothing where that is off the grid): how precomputed rasters are realigned, where no map is
/// at hand to rasterise in [`Offset::moved_frame`].
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::{BevClass, BevGrid, BevLabels};
/// use pgcm::drift::{Offset, moved_labels};
/// let grid = BevGrid::default();
/// let mut labels = BevLabels::empty(grid);
/// let (r, c) = grid.cell(Point2::new(10.0, 2.0)).unwrap();
/// labels.packed_mut()[r * grid.size + c] = BevClass::Walkway.bit();
/// // 1 m forward is two rows up the grid.
/// let moved = moved_labels(&labels, &Offset { x_m: 1.0, y_m: 0.0, yaw_deg: 0.0 });
/// assert!(moved.get(r + 2, c, BevClass::Walkway));
/// assert_eq!(moved.count(BevClass::Walkway), 1);
/// ```
pub fn moved_labels(labels: &BevLabels, offset: &Offset) -> BevLabels {
    let grid = labels.grid;
    let motion = offset.motion();
    let mut out = BevLabels::empty(grid);
    let cells = out.packed_mut();
    for row in 0..grid.size {
        for col in 0..grid.size {
            if let Some((r, c)) = grid.cell(motion.to_local(grid.centre(row, col))) {
                cells[row * grid.size + col] = labels.packed()[r * grid.size + c];
            }
        }
    }
    out
}

/// One camera the search aligns: itself at the scoring size, the pixels that show the real
/// frame, and its M_s.
#[derive(Debug, Clone, Copy)]
pub struct DriftCamera<'a> {
    /// Index into the frame's cameras.
    pub index: usize,
    /// The camera at the scoring size (intrinsics through the world's image transform).
    pub camera: &'a Camera,
    /// Pixels showing the real frame at the scoring size.
    pub region: Region,
    /// M_s at the scoring size.
    pub segmented: &'a Mask,
}

/// The relative drop of the pooled IoU below the best that bounds an axis' interval: 1 %.
/// Along a straight road the fixture's landscape ripples by well under this (docs/scoring.md).
pub const SIGMA_DROP: f64 = 0.01;

/// The radius around the ego whose road edges decide the along-road axis, metres: the ground
/// the cameras see at the most pixels.
pub const AXIS_RADIUS_M: f64 = 30.0;

/// The offset's interval per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisIntervals {
    /// The along-road direction in the BEV frame, degrees counter-clockwise from x (the ego's
    /// heading), in [-45, 45] ([`road_axis`]).
    pub axis_deg: f64,
    /// Half-width of the along-road interval, metres (the search range when undetermined).
    pub along_m: f64,
    /// The same across the road, metres.
    pub across_m: f64,
    /// The same for the rotation, degrees.
    pub yaw_deg: f64,
}

impl AxisIntervals {
    /// The offset's components (along, across) on these axes, metres.
    ///
    /// ```
    /// use pgcm::drift::{AxisIntervals, Offset};
    /// let a = AxisIntervals { axis_deg: 90.0, along_m: 3.0, across_m: 0.1, yaw_deg: 0.2 };
    /// // A road along y: a shift to the left is along it; forward is across it, to its right.
    /// let (along, across) = a.components(&Offset { x_m: 1.0, y_m: 2.0, yaw_deg: 0.0 });
    /// assert!((along - 2.0).abs() < 1e-12 && (across + 1.0).abs() < 1e-12);
    /// ```
    pub fn components(&self, o: &Offset) -> (f64, f64) {
        let (s, c) = self.axis_deg.to_radians().sin_cos();
        (c * o.x_m + s * o.y_m, -s * o.x_m + c * o.y_m)
    }

    /// How determined the offset is, in [0, 1]: the mean over the three axes of
    /// `1 - sigma / range` (0 for an axis the search range does not determine).
    ///
    /// ```
    /// use pgcm::drift::{AxisIntervals, DriftSettings};
    /// let a = AxisIntervals { axis_deg: 0.0, along_m: 3.0, across_m: 0.0, yaw_deg: 0.0 };
    /// assert!((a.confidence(&DriftSettings::default()) - 2.0 / 3.0).abs() < 1e-12);
    /// ```
    pub fn confidence(&self, settings: &DriftSettings) -> f64 {
        let share = |sigma: f64, range: f64| if range > 0.0 { 1.0 - (sigma / range).clamp(0.0, 1.0) } else { 1.0 };
        (share(self.along_m, settings.range_m)
            + share(self.across_m, settings.range_m)
            + share(self.yaw_deg, settings.range_deg))
            / 3.0
    }
}

/// What the search found.
#[derive(Debug, Clone, PartialEq)]
pub struct DriftEstimate {
    /// The offset of the best alignment.
    pub offset: Offset,
    /// Its interval per axis.
    pub intervals: AxisIntervals,
    /// The pooled IoU there.
    pub pooled_iou: f64,
    /// Per camera of the search (in the order given): its counts at the best offset.
    pub counts: Vec<Counts>,
    /// Per camera: its counts at the offset of the landscape that is best for the other
    /// cameras (the annotated layout, offset zero, when no other camera has road).
    pub cv_counts: Vec<Counts>,
    /// Offsets evaluated, all levels.
    pub evaluations: usize,
}

impl DriftEstimate {
    /// R at the best offset (`cv`: each camera at its leave-one-out offset instead), each
    /// camera's IoU under `rule` with a mask under `min_pixels[camera]` counting as empty.
    pub fn r_aligned(&self, rule: EmptyRule, min_pixels: &[u64], cv: bool) -> Option<f64> {
        let counts = if cv { &self.cv_counts } else { &self.counts };
        frame_score(&counts.iter().zip(min_pixels).map(|(c, &m)| c.iou_min(rule, m)).collect::<Vec<_>>())
    }
}

/// The direction of the road the ego drives on, degrees counter-clockwise from BEV x (the ego's
/// heading) in [-45, 45]: the dominant direction of the road's edges within [`AXIS_RADIUS_M`]
/// of the ego, among the edges within 45 degrees of the heading. The road indicator `is_road`
/// is sampled on a 1 m grid and differentiated with the Sobel operator; the edge direction is
/// the perpendicular of the gradient's dominant direction (structure tensor Σ ∇f ∇fᵀ), so seams
/// between two road polygons count for nothing, only the road's edges. Restricted to the
/// heading's half of the directions because the ego drives along its road: at a junction the
/// cross street's edges (however long) are not the ego's road, and on a curve the edges nearest
/// the heading are its tangent. 0 (the heading) when no such edge is near.
///
/// ```
/// use pgcm::drift::road_axis;
/// // A road 8 m wide, 20 degrees left of the heading.
/// let (s, c) = 20f64.to_radians().sin_cos();
/// let turned = road_axis(|p| (c * p.y - s * p.x).abs() < 4.0);
/// assert!((turned - 20.0).abs() < 2.0, "{turned}");
/// assert_eq!(road_axis(|_| true), 0.0);
/// ```
pub fn road_axis(is_road: impl Fn(Point2<f64>) -> bool) -> f64 {
    let n = AXIS_RADIUS_M as i64 + 1;
    let side = (2 * n + 1) as usize;
    let f: Vec<f64> = (-n..=n)
        .flat_map(|y| (-n..=n).map(move |x| (x, y)))
        .map(|(x, y)| f64::from(u8::from(is_road(Point2::new(x as f64, y as f64)))))
        .collect();
    let at = |r: usize, c: usize| f[r * side + c];
    let (mut jxx, mut jxy, mut jyy) = (0.0, 0.0, 0.0);
    for r in 1..side - 1 {
        for c in 1..side - 1 {
            let (x, y) = (c as f64 - n as f64, r as f64 - n as f64);
            if x.hypot(y) > AXIS_RADIUS_M {
                continue;
            }
            let gx = (at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1));
            let gy = (at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1));
            // An edge within 45 degrees of the heading has its gradient within 45 of y.
            if gy.abs() >= gx.abs() && gy != 0.0 {
                (jxx, jxy, jyy) = (jxx + gx * gx, jxy + gx * gy, jyy + gy * gy);
            }
        }
    }
    if jxx + jyy == 0.0 {
        return 0.0;
    }
    // The dominant gradient is across the road; the road runs perpendicular to it.
    let across = 0.5 * (2.0 * jxy).atan2(jxx - jyy);
    let along = (across + std::f64::consts::FRAC_PI_2).to_degrees();
    let along = if along > 90.0 { along - 180.0 } else { along };
    along.clamp(-45.0, 45.0)
}

/// Whether `p` (BEV frame) is road in `road`.
fn is_road(road: &RoadLabels, p: Point2<f64>) -> bool {
    match road {
        RoadLabels::Vector(polygons) => polygons.contains(p),
        RoadLabels::Raster { labels, road_bits } => {
            labels.grid.cell(p).is_some_and(|(r, c)| labels.packed()[r * labels.grid.size + c] & road_bits != 0)
        }
    }
}

/// One camera at one resolution level: the camera, its region, its M_s and, when the boxes
/// stay, its M_c.
struct LevelCamera {
    camera: Camera,
    region: Region,
    segmented: Mask,
    fixed_boxes: Option<Mask>,
}

/// What every evaluation of one frame shares.
struct Search<'a> {
    frame: &'a FrameGeometry,
    road: &'a RoadLabels,
    masks: &'a MaskSettings,
    boxes: BoxMotion,
}

/// The cameras and masks of one resolution level.
struct Level {
    cameras: Vec<LevelCamera>,
}

impl Level {
    /// The cameras reduced by `factor` (1: the scoring size).
    fn new(search: &Search<'_>, cameras: &[DriftCamera<'_>], factor: u32) -> Self {
        let fixed_boxes = |camera: &Camera, region: Region| {
            (search.boxes == BoxMotion::Stay)
                .then(|| box_mask(camera, &search.frame.boxes, search.masks.near_m, region))
        };
        let cameras = cameras
            .iter()
            .map(|c| {
                if factor == 1 {
                    let fixed_boxes = fixed_boxes(c.camera, c.region);
                    return LevelCamera {
                        camera: c.camera.clone(),
                        region: c.region,
                        segmented: c.segmented.clone(),
                        fixed_boxes,
                    };
                }
                let (w, h) = (c.segmented.width, c.segmented.height);
                let (lw, lh) = ((w / factor).max(1), (h / factor).max(1));
                let t = ImageTransform::resize(w, h, lw, lh);
                let (u0, u1, v0, v1) = c.region;
                let scale = |p: u32, n: u32, ln: u32, up: bool| {
                    let x = f64::from(p) * f64::from(ln) / f64::from(n);
                    (if up { x.ceil() } else { x.floor() }) as u32
                };
                let region =
                    (scale(u0, w, lw, true), scale(u1, w, lw, false), scale(v0, h, lh, true), scale(v1, h, lh, false));
                let camera = c.camera.transformed(&t);
                let fixed_boxes = fixed_boxes(&camera, region);
                LevelCamera { camera, region, segmented: majority(c.segmented, lw, lh).clipped(region), fixed_boxes }
            })
            .collect();
        Level { cameras }
    }

    /// Per camera: M_r of the map (and, if they move, the boxes) moved by `offset` against M_s.
    fn counts(&self, search: &Search<'_>, offset: &Offset) -> Vec<Counts> {
        let bev = &search.frame.bev;
        self.cameras
            .iter()
            .map(|c| {
                let moved = offset.camera_seeing_moved(&c.camera, bev);
                let mo = road_mask(&moved, bev, search.road, c.region);
                let mr = match &c.fixed_boxes {
                    Some(mc) => without(&mo, mc),
                    None => without(&mo, &box_mask(&moved, &search.frame.boxes, search.masks.near_m, c.region)),
                };
                Counts::of(&mr, &c.segmented)
            })
            .collect()
    }

    fn pooled(&self, search: &Search<'_>, offset: &Offset) -> f64 {
        pooled_iou(&self.counts(search, offset))
    }
}

/// Σ intersection / Σ union; 0 with no union.
fn pooled_iou(counts: &[Counts]) -> f64 {
    let (i, u) = counts.iter().fold((0u64, 0u64), |(i, u), c| (i + c.intersection, u + c.union));
    if u == 0 { 0.0 } else { i as f64 / u as f64 }
}

/// `mask` reduced to `lw` x `lh`: a pixel is set when at least half of the block it covers is.
fn majority(mask: &Mask, lw: u32, lh: u32) -> Mask {
    let (w, h) = (mask.width as usize, mask.height as usize);
    let (lw, lh) = (lw as usize, lh as usize);
    let mut out = Mask::empty(lw as u32, lh as u32);
    for y in 0..lh {
        let (y0, y1) = (y * h / lh, ((y + 1) * h / lh).max(y * h / lh + 1));
        for x in 0..lw {
            let (x0, x1) = (x * w / lw, ((x + 1) * w / lw).max(x * w / lw + 1));
            let set: usize = (y0..y1)
                .map(|r| mask.data[r * w + x0..r * w + x1].iter().map(|&b| usize::from(b)).sum::<usize>())
                .sum();
            out.data[y * lw + x] = u8::from(2 * set >= (y1 - y0) * (x1 - x0));
        }
    }
    out
}

/// Values `k * step` for integer k with |k * step| <= range, plus ±range.
fn axis(range: f64, step: f64) -> Vec<f64> {
    let n = (range / step + 1e-9).floor() as i64;
    let mut v: Vec<f64> = (-n..=n).map(|k| k as f64 * step).collect();
    if (n as f64 * step - range).abs() > 1e-9 {
        v.insert(0, -range);
        v.push(range);
    }
    v
}

/// The offset that best aligns the layout of `frame` with the cameras' M_s, or `None` when no
/// camera has road in M_r or M_s at any coarse offset (nothing to align).
pub fn estimate(
    frame: &FrameGeometry,
    road: &RoadLabels,
    masks: &MaskSettings,
    cameras: &[DriftCamera<'_>],
    settings: &DriftSettings,
) -> Option<DriftEstimate> {
    if cameras.is_empty() {
        return None;
    }
    let (coarse_m, coarse_deg) = settings.coarse_steps();
    let search = Search { frame, road, masks, boxes: settings.boxes };
    let mut evaluations = 0;
    // Level 0: the whole range on a coarse grid at a quarter of the size.
    let l0 = Level::new(&search, cameras, 4);
    let mut grid = Vec::new();
    for &x_m in &axis(settings.range_m, coarse_m) {
        for &y_m in &axis(settings.range_m, coarse_m) {
            for &yaw_deg in &axis(settings.range_deg, coarse_deg) {
                let o = Offset { x_m, y_m, yaw_deg };
                grid.push((o, l0.pooled(&search, &o)));
            }
        }
    }
    evaluations += grid.len();
    let &(mut best, best_iou) =
        grid.iter().max_by(|a, b| a.1.total_cmp(&b.1).then_with(|| closer_to_zero(&a.0, &b.0)))?;
    if best_iou <= 0.0 {
        return None;
    }
    // Levels 1 and 2: neighbourhoods at half the size and twice the finest steps, then at the
    // scoring size and the finest steps until the best stays put. Every scoring-size evaluation
    // is kept with its per-camera counts: the landscape the intervals and the leave-one-out
    // scores are read from.
    let clamp = |o: Offset| Offset {
        x_m: o.x_m.clamp(-settings.range_m, settings.range_m),
        y_m: o.y_m.clamp(-settings.range_m, settings.range_m),
        yaw_deg: o.yaw_deg.clamp(-settings.range_deg, settings.range_deg),
    };
    let mut landscape: Vec<(Offset, Vec<Counts>)> = Vec::new();
    let mut best_iou = 0.0;
    let full = Level::new(&search, cameras, 1);
    for (factor, step_m, step_deg, rounds) in
        [(2, 2.0 * settings.step_m, settings.step_deg, 2), (1, settings.step_m, settings.step_deg, 8)]
    {
        let half;
        let level = if factor == 1 {
            &full
        } else {
            half = Level::new(&search, cameras, factor);
            &half
        };
        let mut eval = |o: Offset| {
            evaluations += 1;
            if factor == 1 {
                let counts = level.counts(&search, &o);
                let iou = pooled_iou(&counts);
                landscape.push((o, counts));
                iou
            } else {
                level.pooled(&search, &o)
            }
        };
        best_iou = eval(best);
        for _ in 0..rounds {
            let centre = best;
            for dx in [-1.0, 0.0, 1.0] {
                for dy in [-1.0, 0.0, 1.0] {
                    for dr in [-1.0, 0.0, 1.0] {
                        if (dx, dy, dr) == (0.0, 0.0, 0.0) {
                            continue;
                        }
                        let o = clamp(Offset {
                            x_m: centre.x_m + dx * step_m,
                            y_m: centre.y_m + dy * step_m,
                            yaw_deg: centre.yaw_deg + dr * step_deg,
                        });
                        let iou = eval(o);
                        if iou > best_iou {
                            (best, best_iou) = (o, iou);
                        }
                    }
                }
            }
            if best == centre {
                break;
            }
        }
    }
    let mut eval = |o: Offset| {
        evaluations += 1;
        let counts = full.counts(&search, &o);
        let iou = pooled_iou(&counts);
        landscape.push((o, counts));
        iou
    };
    // The annotated layout itself, so a camera whose others have no road is scored there.
    eval(Offset::default());
    let axis_deg = road_axis(|p| is_road(road, p));
    let (s, c) = axis_deg.to_radians().sin_cos();
    let floor = best_iou * (1.0 - SIGMA_DROP);
    let mut sigma = |direction: (f64, f64, f64), step: f64, range: f64| {
        let (dx, dy, dr) = direction;
        let side = |sign: f64, eval: &mut dyn FnMut(Offset) -> f64| {
            interval_end(step, range, floor, best_iou, |t| {
                eval(Offset {
                    x_m: best.x_m + sign * t * dx,
                    y_m: best.y_m + sign * t * dy,
                    yaw_deg: best.yaw_deg + sign * t * dr,
                })
            })
        };
        0.5 * (side(1.0, &mut eval) + side(-1.0, &mut eval))
    };
    let intervals = AxisIntervals {
        axis_deg,
        along_m: sigma((c, s, 0.0), settings.step_m, settings.range_m),
        across_m: sigma((-s, c, 0.0), settings.step_m, settings.range_m),
        yaw_deg: sigma((0.0, 0.0, 1.0), settings.step_deg, settings.range_deg),
    };
    let counts = full.counts(&search, &best);
    let cv_counts = (0..cameras.len()).map(|k| leave_one_out(&landscape, k)).collect();
    Some(DriftEstimate { offset: best, intervals, pooled_iou: best_iou, counts, cv_counts, evaluations })
}

/// How far from the best (pooled IoU `best`) the landscape stays at or above `floor` in one
/// direction, `iou(t)` being the pooled IoU `t` away: probed at 1, 2, 4, 8, ... `step` up to
/// `range`, the crossing interpolated linearly between the last probe above and the first
/// below; `range` when none falls below.
///
/// ```ignore
/// // A V-shaped landscape 1 - |t| / 10 falls below 0.99 at t = 0.1.
/// ```
fn interval_end(step: f64, range: f64, floor: f64, best: f64, mut iou: impl FnMut(f64) -> f64) -> f64 {
    let (mut t_prev, mut iou_prev) = (0.0, best);
    let mut k = 1.0;
    while t_prev < range {
        let t = (k * step).min(range);
        let v = iou(t);
        if v < floor {
            let share = if iou_prev > v { (iou_prev - floor) / (iou_prev - v) } else { 0.0 };
            return t_prev + share.clamp(0.0, 1.0) * (t - t_prev);
        }
        (t_prev, iou_prev) = (t, v);
        k *= 2.0;
    }
    range
}

/// Camera `k`'s counts at the offset the other cameras give: among the landscape's offsets
/// whose IoU pooled over them is within [`SIGMA_DROP`] of their best (the interval rule of the
/// sigmas), the one nearest the annotated layout, so an axis they do not determine (the
/// along-road axis a front camera alone pins) is not moved by a near-tie; offset zero when they
/// have no road anywhere. It never looks at camera `k`'s own counts.
fn leave_one_out(landscape: &[(Offset, Vec<Counts>)], k: usize) -> Counts {
    let others = |counts: &[Counts]| {
        let (i, u) = counts
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != k)
            .fold((0u64, 0u64), |(i, u), (_, c)| (i + c.intersection, u + c.union));
        if u == 0 { 0.0 } else { i as f64 / u as f64 }
    };
    let scored: Vec<(&Offset, &Vec<Counts>, f64)> = landscape.iter().map(|(o, c)| (o, c, others(c))).collect();
    let best = scored.iter().map(|s| s.2).fold(0.0, f64::max);
    let chosen = if best > 0.0 {
        scored
            .iter()
            .filter(|s| s.2 >= best * (1.0 - SIGMA_DROP))
            .max_by(|a, b| closer_to_zero(a.0, b.0))
            .map(|s| s.1[k])
    } else {
        landscape.iter().find(|(o, _)| *o == Offset::default()).map(|(_, c)| c[k])
    };
    chosen.unwrap_or_default()
}

/// Orders ties towards the smaller offset, so that a flat surface reports no drift.
fn closer_to_zero(a: &Offset, b: &Offset) -> std::cmp::Ordering {
    let size = |o: &Offset| o.x_m.hypot(o.y_m) + o.yaw_deg.abs();
    size(b).total_cmp(&size(a))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_hold_the_grid_and_the_range_ends() {
        assert_eq!(axis(3.0, 1.0), vec![-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]);
        assert_eq!(axis(1.0, 0.75), vec![-1.0, -0.75, 0.0, 0.75, 1.0]);
        assert_eq!(axis(0.0, 0.5), vec![0.0]);
    }

    #[test]
    fn intervals_end_where_the_landscape_falls_below_the_floor() {
        // A V-shaped landscape 1 - |t| / 10 crosses 0.99 at t = 0.1, inside the first step.
        let v = |t: f64| 1.0 - t / 10.0;
        assert!((interval_end(0.25, 3.0, 0.99, 1.0, v) - 0.1).abs() < 1e-12);
        // Falling slowly (1 - t / 200), it crosses 0.99 at 2 m, between the probes at 2 and 3.
        let slow = |t: f64| 1.0 - t / 200.0;
        assert!((interval_end(0.25, 3.0, 0.99, 1.0, slow) - 2.0).abs() < 1e-9);
        // Flat: the range. Probes go 0.25, 0.5, 1, 2, then the range.
        let mut probes = Vec::new();
        assert_eq!(
            interval_end(0.25, 3.0, 0.99, 1.0, |t| {
                probes.push(t);
                1.0
            }),
            3.0
        );
        assert_eq!(probes, [0.25, 0.5, 1.0, 2.0, 3.0]);
    }

    #[test]
    fn the_road_axis_is_the_egos_road_not_a_cross_street() {
        let along_x = road_axis(|p| p.y.abs() < 5.0);
        assert!(along_x.abs() < 1e-9, "{along_x}");
        // At a junction with a wider cross street along y, whose edges are longer: the ego's
        // narrow road along x is the axis.
        let junction = road_axis(|p| p.x.abs() < 7.0 || (p.y.abs() < 3.5 && p.x < 0.0));
        assert!(junction.abs() < 1e-9, "{junction}");
        // Turned 30 degrees right of the heading.
        let (s, c) = (-30f64).to_radians().sin_cos();
        let turned = road_axis(|p| (c * p.y - s * p.x).abs() < 5.0);
        assert!((turned + 30.0).abs() < 2.0, "{turned}");
    }

    #[test]
    fn leave_one_out_scores_each_camera_at_the_best_offset_of_the_others() {
        let c = |i: u64, u: u64| Counts { intersection: i, union: u, reference: u, segmented: u };
        let at = |x_m: f64| Offset { x_m, ..Offset::default() };
        // Camera 0 alone likes +1 m; camera 1 and 2 like 0.
        let landscape =
            vec![(at(0.0), vec![c(5, 10), c(9, 10), c(8, 10)]), (at(1.0), vec![c(9, 10), c(6, 10), c(5, 10)])];
        assert_eq!(leave_one_out(&landscape, 0), c(5, 10));
        assert_eq!(leave_one_out(&landscape, 1), c(6, 10), "0 and 2 pooled: 13/20 at zero, 14/20 at +1 m");
        assert_eq!(leave_one_out(&landscape, 2), c(5, 10));
        // Within 1 % of the others' best, the offset nearest the annotated layout: a near-tie
        // does not move the camera.
        let tie = vec![(at(0.0), vec![c(5, 10), c(990, 1000)]), (at(1.0), vec![c(9, 10), c(995, 1000)])];
        assert_eq!(leave_one_out(&tie, 0), c(5, 10));
        // No other camera has road: the annotated layout.
        let alone = vec![(at(1.0), vec![c(9, 10), c(0, 0)]), (at(0.0), vec![c(4, 10), c(0, 0)])];
        assert_eq!(leave_one_out(&alone, 0), c(4, 10));
    }

    /// A frame with a camera looking along a straight road 12 m wide (BEV x, the ego's heading)
    /// and one looking left, across it, whose M_s show the road moved `shift` metres along it and
    /// `lateral` across it.
    fn straight_road_search(shift: f64, lateral: f64) -> DriftEstimate {
        use crate::bev::vector::RoadPolygons;
        use crate::frame::{CameraView, FrameGeometry};
        use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
        let bev = GroundPose { yaw: 0.4, origin: Point2::new(100.0, -20.0) };
        // Camera axes (columns) in the ego frame, 1.5 m up: the front camera's x is the ego's -y,
        // y its -z, z its x; the left one's x is the ego's x, z its y.
        let mounts = [
            Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0),
            Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0),
        ];
        let cameras: Vec<Camera> = mounts
            .iter()
            .map(|axes| Camera {
                k: Matrix3::new(300.0, 0.0, 192.0, 0.0, 300.0, 128.0, 0.0, 0.0, 1.0),
                width: 384,
                height: 256,
                to_global: bev.pose()
                    * Isometry3::from_parts(
                        Translation3::new(1.5, 0.0, 1.5),
                        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*axes)),
                    ),
            })
            .collect();
        let rect =
            vec![Point2::new(-50.0, -6.0), Point2::new(50.0, -6.0), Point2::new(50.0, 6.0), Point2::new(-50.0, 6.0)];
        let road = RoadLabels::Vector(RoadPolygons { polygons: vec![vec![rect]] });
        let region = (0, 384, 0, 256);
        let drawn = Offset { x_m: shift, y_m: lateral, yaw_deg: 0.0 };
        let segmented: Vec<Mask> =
            cameras.iter().map(|c| road_mask(&drawn.camera_seeing_moved(c, &bev), &bev, &road, region)).collect();
        let views = cameras
            .iter()
            .map(|c| CameraView {
                channel: "CAM",
                sample_data: nrseg_schemas::Token::default(),
                filename: String::new(),
                camera: c.clone(),
            })
            .collect();
        let frame = FrameGeometry {
            sample: nrseg_schemas::Token::default(),
            location: String::new(),
            bev,
            cameras: views,
            boxes: Vec::new(),
            annotations: Vec::new(),
        };
        let search: Vec<DriftCamera<'_>> = (0..2)
            .map(|index| DriftCamera { index, camera: &cameras[index], region, segmented: &segmented[index] })
            .collect();
        estimate(&frame, &road, &MaskSettings::default(), &search, &DriftSettings::default()).unwrap()
    }

    #[test]
    fn along_a_straight_road_the_along_axis_is_undetermined_and_across_it_pinned() {
        // Drawn 1.5 m along the road and 0.5 m across it: no offset along the road explains the
        // images better than another (the interval is the whole range), while across it the
        // offset is pinned to a fraction of a step, and found.
        let e = straight_road_search(1.5, 0.5);
        let a = e.intervals;
        assert!(a.axis_deg.abs() < 1e-9, "the road runs along the heading: {}", a.axis_deg);
        assert!(a.along_m >= 2.5, "along the road: sigma {:.3} m", a.along_m);
        assert!(a.across_m < 0.15, "across the road: sigma {:.3} m", a.across_m);
        let (_, across) = a.components(&e.offset);
        assert!((across - 0.5).abs() < 0.13, "across {across:.3} m");
        assert!((a.confidence(&DriftSettings::default()) - 2.0 / 3.0).abs() < 0.2);
        // Each camera is also scored where the other puts the layout.
        assert_eq!(e.cv_counts.len(), 2);
    }

    #[test]
    fn majority_keeps_blocks_at_least_half_set() {
        let m = Mask { width: 4, height: 2, data: vec![1, 0, 1, 1, 0, 0, 0, 1] };
        assert_eq!(majority(&m, 2, 1).data, vec![0, 1]);
        let m = Mask { width: 4, height: 2, data: vec![1, 1, 0, 0, 0, 0, 0, 0] };
        assert_eq!(majority(&m, 2, 1).data, vec![1, 0]);
    }

    #[test]
    fn moved_labels_rotate_about_the_ego_then_translate() {
        use crate::bev::{BevClass, BevGrid};
        let grid = BevGrid::default();
        let mut labels = BevLabels::empty(grid);
        let at = |x: f64, y: f64| grid.cell(Point2::new(x, y)).unwrap();
        let (r, c) = at(10.0, 0.0);
        labels.packed_mut()[r * grid.size + c] = BevClass::Drivable.bit();
        // 10 m ahead, turned 90 degrees counter-clockwise: 10 m to the left; then 1 m back.
        let moved = moved_labels(&labels, &Offset { x_m: -1.0, y_m: 0.0, yaw_deg: 90.0 });
        let (r, c) = at(-1.0, 10.0);
        assert!(moved.get(r, c, BevClass::Drivable));
        assert_eq!(moved.count(BevClass::Drivable), 1);
        // What moves off the grid is gone; nothing moves in.
        let gone = moved_labels(&labels, &Offset { x_m: 45.0, y_m: 0.0, yaw_deg: 0.0 });
        assert_eq!(gone.count(BevClass::Drivable), 0);
    }
}
