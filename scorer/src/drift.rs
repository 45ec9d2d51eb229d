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
//! The confidence says how peaked the IoU surface is: 1 - (best IoU of the coarse grid at least
//! two grid steps from the best on some axis) / (best IoU). A straight road seen side-on leaves
//! a shift along it unobservable: such frames get a confidence near 0, and their offset along
//! the road is arbitrary.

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
        Ok(())
    }
}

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

/// What the search found.
#[derive(Debug, Clone, PartialEq)]
pub struct DriftEstimate {
    /// The offset of the best alignment.
    pub offset: Offset,
    /// How peaked the IoU surface is at it, in [0, 1].
    pub confidence: f64,
    /// The pooled IoU there.
    pub pooled_iou: f64,
    /// Per camera of the search (in the order given): its counts at the best offset.
    pub counts: Vec<Counts>,
    /// Offsets evaluated, all levels.
    pub evaluations: usize,
}

impl DriftEstimate {
    /// R at the best offset: the cameras' IoUs there under `rule`, averaged as R is.
    pub fn r_aligned(&self, rule: EmptyRule) -> Option<f64> {
        frame_score(&self.counts.iter().map(|c| c.iou(rule)).collect::<Vec<_>>())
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
    let (coarse_m, coarse_deg) = (
        (4.0 * settings.step_m).min(settings.range_m.max(settings.step_m)),
        (3.0 * settings.step_deg).min(settings.range_deg.max(settings.step_deg)),
    );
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
    let far = |o: &Offset| {
        (o.x_m - best.x_m).abs() > 1.5 * coarse_m
            || (o.y_m - best.y_m).abs() > 1.5 * coarse_m
            || (o.yaw_deg - best.yaw_deg).abs() > 1.5 * coarse_deg
    };
    let runner_up = grid.iter().filter(|(o, _)| far(o)).map(|g| g.1).fold(0.0, f64::max);
    let confidence = (1.0 - runner_up / best_iou).clamp(0.0, 1.0);

    // Levels 1 and 2: neighbourhoods at half the size and twice the finest steps, then at the
    // scoring size and the finest steps until the best stays put.
    let clamp = |o: Offset| Offset {
        x_m: o.x_m.clamp(-settings.range_m, settings.range_m),
        y_m: o.y_m.clamp(-settings.range_m, settings.range_m),
        yaw_deg: o.yaw_deg.clamp(-settings.range_deg, settings.range_deg),
    };
    let mut best_iou = 0.0;
    for (factor, step_m, step_deg, rounds) in
        [(2, 2.0 * settings.step_m, settings.step_deg, 2), (1, settings.step_m, settings.step_deg, 8)]
    {
        let level = Level::new(&search, cameras, factor);
        best_iou = level.pooled(&search, &best);
        evaluations += 1;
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
                        let iou = level.pooled(&search, &o);
                        evaluations += 1;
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
    let counts = Level::new(&search, cameras, 1).counts(&search, &best);
    Some(DriftEstimate { offset: best, confidence, pooled_iou: best_iou, counts, evaluations })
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
