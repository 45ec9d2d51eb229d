//! Objects counted as objects: which annotated box each pixel of a camera shows, and per camera
//! how many annotated vehicles and pedestrians the segmenter does not show (`objects_missing`)
//! and how many segmented vehicles or people no box explains (`objects_extra`).
//!
//! **Regions are projected cuboid faces, with depth.** Each pixel's ray (through its centre) is
//! intersected with every annotated box (the slab test in the box's own frame); the pixel
//! belongs to the box whose faces it meets first, in front of the near plane. One box alone
//! covers the convex hull of its projected corners (`masks::boxes::box_mask`, M_c), but a car
//! behind another, or a pedestrian in front of a car, now owns only the pixels where it is
//! seen: a box's region is what the camera can show of it.
//!
//! **Counts** (per camera, at the scoring size; [`ObjectCounts`]):
//! - *missing*: a `vehicle.*` or `human.pedestrian.*` box with visibility at least
//!   `--min-visibility` whose region is at least `--min-object-area` of the scored pixels and
//!   holds less than [`MISSING_SHARE`] of its kind's classes (vehicles 13-18, person and rider 11,
//!   12). A car fills most of its cuboid's silhouette, a partly occluded one (the visibility
//!   filter admits 60-80 %) still about half of it; a car the world model left out, next to
//!   none, unless another car behind it shows through where it stood (semantic classes tell no
//!   instances apart). An object seen by two cameras is counted in each.
//! - *extra*: a 4-connected region of vehicle or person pixels of at least `--min-object-area`
//!   of which at least [`EXTRA_SHARE`] lies outside every object box's region (any visibility:
//!   a partly hidden car's visible part is explained by its box). A segmented car spills a
//!   little beyond its box; a hallucinated one lies mostly where no box is. A hallucinated car
//!   touching a larger annotated one in the image merges with it and is not counted: the
//!   objects IoU still falls by its area.

use nalgebra::{Matrix3, Vector3};

use crate::consistency::ObjectKind;
use crate::frame::Box3;
use crate::geometry::camera::Camera;
use crate::masks::Region;
use crate::masks::boxes::projected_outline;

/// The default `--min-visibility`: the nuScenes visibility token 3 (60-80 % of the object
/// visible over the six cameras). Tokens 1 and 2 are objects mostly hidden by something no
/// reference knows of (a building, a tree, an unannotated truck), which would count as missing
/// in full.
pub const DEFAULT_MIN_VISIBILITY: u8 = 3;

/// The default `--min-object-area`: a region must cover 0.2 % of the scored pixels (197 pixels
/// at 384x256, a car about 45 m away in a front camera) to be counted missing or extra.
pub const DEFAULT_MIN_OBJECT_AREA: f64 = 0.002;

/// A box is missing when less than this share of its region shows its kind. A real car fills
/// about 70 % of its cuboid's silhouette (rounded corners, a roof narrower than the box), one
/// the visibility filter admits (60-80 % visible) about half of it; on the fixture every drawn
/// box's region holds at least 71 % of its kind, a removed car's none, or 28 % in the one camera
/// where parked cars behind it show through.
pub const MISSING_SHARE: f64 = 0.35;

/// A segmented region is extra when at least this share of it lies outside every object box.
pub const EXTRA_SHARE: f64 = 0.5;

/// The most boxes a camera's regions tell apart (the owner map holds 16 bits per pixel); boxes
/// beyond it own no pixels. A nuScenes sample has a few hundred annotations at most.
pub const MAX_BOXES: usize = u16::MAX as usize - 1;

/// Which box each pixel of a camera shows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BoxRegions {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Per pixel, row-major: 0 where no box is seen, else 1 + the index of the nearest box.
    pub owner: Vec<u16>,
}

impl BoxRegions {
    /// The regions of `boxes` in `camera`: per pixel of `region` (pixels outside belong to no
    /// box), the box whose faces its ray meets first at a depth beyond `near`.
    ///
    /// ```
    /// use nalgebra::{Matrix3, Point3, UnitQuaternion};
    /// use pgcm::frame::Box3;
    /// use pgcm::geometry::{Pose, camera::Camera};
    /// use pgcm::objects::BoxRegions;
    /// // A camera looking along +z; two 2 m cubes on its axis, 10 m and 20 m away: the near one
    /// // hides the middle of the far one.
    /// let cam = Camera { k: Matrix3::new(100.0, 0.0, 50.0, 0.0, 100.0, 50.0, 0.0, 0.0, 1.0), width: 100, height: 100,
    ///     to_global: Pose::identity() };
    /// let cube = |z: f64| Box3 { center: Point3::new(0.0, 0.0, z), size: [2.0; 3], rotation: UnitQuaternion::identity(),
    ///     category: "vehicle.car".into(), visibility: 4 };
    /// let r = BoxRegions::new(&cam, &[cube(20.0), cube(10.0)], 0.1, (0, 100, 0, 100));
    /// // The near cube's front face (z = 9) spans 100 * 1 / 9 = 11.1 pixels each side of the
    /// // centre: columns 39..=60; the far one's (z = 19) 5.3 pixels, all hidden.
    /// assert_eq!(r.areas(2), vec![0, 22 * 22]);
    /// assert_eq!(r.owner[50 * 100 + 50], 2);
    /// ```
    pub fn new(camera: &Camera, boxes: &[Box3], near: f64, region: Region) -> Self {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut owner = vec![0u16; w * h];
        let mut depth = vec![f64::INFINITY; w * h];
        let (u0, u1, v0, v1) = region;
        let Some(k_inv) = camera.k.try_inverse() else {
            return BoxRegions { width: camera.width, height: camera.height, owner };
        };
        let to_cam = camera.to_global.inverse();
        for (i, b) in boxes.iter().enumerate().take(MAX_BOXES) {
            let outline = projected_outline(camera, b, near);
            if outline.is_empty() {
                continue;
            }
            // Pixels whose centre may fall in the outline: (u + 0.5) in [min x, max x].
            let (lo_x, hi_x, lo_y, hi_y) = outline
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY), |(a, b, c, d), p| {
                    (a.min(p.x), b.max(p.x), c.min(p.y), d.max(p.y))
                });
            let clamp = |x: f64, lo: u32, hi: u32| x.clamp(f64::from(lo), f64::from(hi.max(lo))) as u32;
            let (cu0, cu1) = (clamp((lo_x - 1.5).floor(), u0, u1), clamp((hi_x + 1.5).ceil(), u0, u1));
            let (cv0, cv1) = (clamp((lo_y - 1.5).floor(), v0, v1), clamp((hi_y + 1.5).ceil(), v0, v1));
            // The ray of pixel (u, v) in the box's frame: origin `o`, direction `m (u+.5, v+.5, 1)`
            // with unit depth per unit of its parameter (K's last row is (0, 0, 1)).
            let box_to_cam = to_cam * nalgebra::Isometry3::from_parts(b.center.coords.into(), b.rotation);
            let cam_to_box = box_to_cam.inverse();
            let o = cam_to_box.translation.vector;
            let m: Matrix3<f64> = cam_to_box.rotation.to_rotation_matrix().matrix() * k_inv;
            let [bw, bl, bh] = b.size;
            let half = Vector3::new(bl / 2.0, bw / 2.0, bh / 2.0);
            for v in cv0..cv1 {
                let row = m * Vector3::new(0.0, f64::from(v) + 0.5, 1.0);
                for u in cu0..cu1 {
                    let d = row + m.column(0) * (f64::from(u) + 0.5);
                    let Some(t) = entry_depth(&o, &d, &half, near) else { continue };
                    let px = v as usize * w + u as usize;
                    if t < depth[px] {
                        depth[px] = t;
                        owner[px] = (i + 1) as u16;
                    }
                }
            }
        }
        BoxRegions { width: camera.width, height: camera.height, owner }
    }

    /// The pixel count of each of the first `n` boxes' regions.
    pub fn areas(&self, n: usize) -> Vec<u64> {
        let mut areas = vec![0u64; n];
        for &o in &self.owner {
            if let Some(a) = (o as usize).checked_sub(1).and_then(|i| areas.get_mut(i)) {
                *a += 1;
            }
        }
        areas
    }
}

/// Where the ray `o + t d` (box frame; `t` is the depth) enters the box of half extents `half`,
/// if it meets it beyond `near`: `near` itself when it starts inside or crosses the near plane
/// inside (the slab test).
fn entry_depth(o: &Vector3<f64>, d: &Vector3<f64>, half: &Vector3<f64>, near: f64) -> Option<f64> {
    let (mut enter, mut exit) = (f64::NEG_INFINITY, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a].abs() > half[a] {
                return None;
            }
            continue;
        }
        let (t1, t2) = ((-half[a] - o[a]) / d[a], (half[a] - o[a]) / d[a]);
        enter = enter.max(t1.min(t2));
        exit = exit.min(t1.max(t2));
    }
    (enter <= exit && exit > near).then(|| enter.max(near))
}

/// What a camera's object counts are measured against: its box regions and, per box, its kind
/// and whether it is visible enough to be counted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectReference {
    /// Which box each pixel shows.
    pub regions: BoxRegions,
    /// Per box: its kind, `None` for boxes of other categories (barriers, cones), which hide
    /// objects but are none.
    pub kinds: Vec<Option<ObjectKind>>,
    /// Per box: its visibility token is at least `--min-visibility` (or unknown, 0).
    pub counted: Vec<bool>,
}

impl ObjectReference {
    /// The reference of `camera` for a sample's annotated boxes (all of them: every box hides
    /// what is behind it).
    pub fn new(camera: &Camera, annotations: &[Box3], near: f64, region: Region, min_visibility: u8) -> Self {
        let kinds = annotations.iter().map(|b| ObjectKind::ALL.into_iter().find(|k| k.includes(&b.category))).collect();
        let counted = annotations.iter().map(|b| b.visibility == 0 || b.visibility >= min_visibility).collect();
        ObjectReference { regions: BoxRegions::new(camera, annotations, near, region), kinds, counted }
    }

    /// The kind of the object box a pixel shows and whether that box is counted; `None` where
    /// the pixel shows no object box.
    pub fn object_at(&self, pixel: usize) -> Option<(ObjectKind, bool)> {
        let i = (self.regions.owner[pixel] as usize).checked_sub(1)?;
        Some((self.kinds[i]?, self.counted[i]))
    }
}

/// One camera's object counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ObjectCounts {
    /// Counted boxes whose region holds too little of their kind.
    pub missing: u32,
    /// Segmented vehicle or person regions mostly outside every object box.
    pub extra: u32,
}

impl ObjectCounts {
    /// Counts a camera's objects in its trainId map (`train_ids`, one per pixel at the
    /// reference's size); regions smaller than `min_pixels` are not counted.
    ///
    /// ```
    /// use pgcm::objects::{BoxRegions, ObjectCounts, ObjectReference};
    /// use pgcm::consistency::ObjectKind;
    /// // A 6x1 camera: a car box over pixels 0-2, segmented as road; a car (13) drawn on 4-5.
    /// let regions = BoxRegions { width: 6, height: 1, owner: vec![1, 1, 1, 0, 0, 0] };
    /// let r = ObjectReference { regions, kinds: vec![Some(ObjectKind::Vehicle)], counted: vec![true] };
    /// let c = ObjectCounts::of(&r, &[0, 0, 0, 0, 13, 13], 2);
    /// assert_eq!((c.missing, c.extra), (1, 1));
    /// ```
    pub fn of(reference: &ObjectReference, train_ids: &[u8], min_pixels: u64) -> Self {
        let n = reference.kinds.len();
        let regions = &reference.regions;
        let (mut area, mut shown) = (vec![0u64; n], vec![0u64; n]);
        for (&o, &id) in regions.owner.iter().zip(train_ids) {
            let Some(i) = (o as usize).checked_sub(1) else { continue };
            area[i] += 1;
            if reference.kinds[i].is_some_and(|k| k.train_ids().contains(&id)) {
                shown[i] += 1;
            }
        }
        let min = min_pixels.max(1);
        let missing = (0..n)
            .filter(|&i| reference.kinds[i].is_some() && reference.counted[i] && area[i] >= min)
            .filter(|&i| (shown[i] as f64) < MISSING_SHARE * area[i] as f64)
            .count() as u32;
        let is_object = |id: u8| ObjectKind::ALL.iter().any(|k| k.train_ids().contains(&id));
        let explained = |px: usize| reference.object_at(px).is_some();
        let extra = components(regions.width as usize, regions.height as usize, |px| is_object(train_ids[px]))
            .into_iter()
            .filter(|c| c.len() as u64 >= min)
            .filter(|c| c.iter().filter(|&&px| !explained(px)).count() as f64 >= EXTRA_SHARE * c.len() as f64)
            .count() as u32;
        ObjectCounts { missing, extra }
    }
}

/// The 4-connected components of the pixels where `set` holds, as lists of pixel indices.
fn components(width: usize, height: usize, set: impl Fn(usize) -> bool) -> Vec<Vec<usize>> {
    let mut seen = vec![false; width * height];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..width * height {
        if seen[start] || !set(start) {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let mut component = Vec::new();
        while let Some(px) = stack.pop() {
            component.push(px);
            let (x, y) = (px % width, px / width);
            let neighbours = [
                (x > 0).then(|| px - 1),
                (x + 1 < width).then(|| px + 1),
                (y > 0).then(|| px - width),
                (y + 1 < height).then(|| px + width),
            ];
            for q in neighbours.into_iter().flatten() {
                if !seen[q] && set(q) {
                    seen[q] = true;
                    stack.push(q);
                }
            }
        }
        out.push(component);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::masks::boxes::box_mask;
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    fn camera() -> Camera {
        Camera {
            k: Matrix3::new(200.0, 0.0, 96.0, 0.0, 200.0, 64.0, 0.0, 0.0, 1.0),
            width: 192,
            height: 128,
            to_global: Pose::identity(),
        }
    }

    fn car(x: f64, z: f64, yaw: f64) -> Box3 {
        Box3 {
            center: Point3::new(x, 0.5, z),
            size: [1.9, 4.6, 1.6],
            rotation: UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw),
            category: "vehicle.car".into(),
            visibility: 4,
        }
    }

    #[test]
    fn one_box_alone_owns_its_silhouette() {
        // The union of a lone cuboid's projected faces is the convex hull M_c fills: pixel
        // centres on either side of an edge may differ, nothing else.
        // The last box straddles the near plane: both clip it there.
        for b in [car(0.0, 12.0, 0.4), car(-3.0, 8.0, 1.2), car(2.0, 2.5, 0.1), car(0.0, 0.5, 0.0)] {
            let cam = camera();
            let r = BoxRegions::new(&cam, std::slice::from_ref(&b), 0.1, (0, 192, 0, 128));
            let hull = box_mask(&cam, std::slice::from_ref(&b), 0.1, (0, 192, 0, 128));
            let differ = r.owner.iter().zip(&hull.data).filter(|&(&o, &m)| (o > 0) != (m == 1)).count();
            let area = hull.count() as usize;
            assert!(area > 100 && differ * 50 < area, "{differ} of {area} pixels differ");
        }
    }

    #[test]
    fn the_nearer_box_owns_the_overlap_and_regions_stay_in_the_region() {
        let (far, near) = (car(3.0, 14.0, 0.0), car(0.0, 9.0, 0.3));
        let cam = camera();
        let r = BoxRegions::new(&cam, &[far.clone(), near.clone()], 0.1, (0, 192, 0, 128));
        let alone = |b: &Box3| BoxRegions::new(&cam, std::slice::from_ref(b), 0.1, (0, 192, 0, 128)).areas(1)[0];
        let [a_far, a_near] = r.areas(2)[..] else { unreachable!() };
        assert_eq!(a_near, alone(&near), "nothing hides the near car");
        assert!(a_far < alone(&far) && a_far > 0, "the far car is partly hidden: {a_far} of {}", alone(&far));
        let clipped = BoxRegions::new(&cam, &[far, near], 0.1, (0, 96, 0, 128));
        assert!(clipped.owner.chunks(192).all(|row| row[96..].iter().all(|&o| o == 0)));
    }

    #[test]
    fn counts_follow_the_shares_areas_and_visibility() {
        // Two car boxes: box 1 on pixels 0-3 (row 0), box 2 on pixels 8-11 (row 1) with
        // visibility 2; the width is 8.
        let mut owner = vec![0u16; 24];
        owner[..4].fill(1);
        owner[8..12].fill(2);
        let regions = BoxRegions { width: 8, height: 3, owner };
        let kinds = vec![Some(ObjectKind::Vehicle); 2];
        let r = ObjectReference { regions, kinds, counted: vec![true, false] };
        let mut ids = vec![0u8; 24];
        // Box 1 shows two car pixels of four (a half: not missing), one (a quarter: missing);
        // box 2 none (not counted).
        ids[..2].fill(13);
        assert_eq!(ObjectCounts::of(&r, &ids, 1), ObjectCounts { missing: 0, extra: 0 });
        ids[1] = 0;
        assert_eq!(ObjectCounts::of(&r, &ids, 1), ObjectCounts { missing: 1, extra: 0 });
        ids[0] = 0;
        assert_eq!(ObjectCounts::of(&r, &ids, 1).missing, 1);
        assert_eq!(ObjectCounts::of(&r, &ids, 5).missing, 0, "a region under the area is not counted");
        // A person region of 3 pixels on row 2, outside every box: extra, unless under the area.
        ids[16..19].fill(11);
        assert_eq!(ObjectCounts::of(&r, &ids, 1).extra, 1);
        assert_eq!(ObjectCounts::of(&r, &ids, 4).extra, 0);
        let mut ids = vec![0u8; 24];
        ids[0] = 13;
        // A car region of 4 pixels, 3 inside box 2 (whatever its visibility, a box explains).
        ids[9..13].fill(13);
        assert_eq!(ObjectCounts::of(&r, &ids, 1).extra, 0);
    }

    #[test]
    fn components_are_four_connected() {
        // Row-major 3x3: a diagonal pair and an L of three.
        let set = [1, 0, 1, 0, 1, 1, 0, 0, 0];
        let c = components(3, 3, |px| set[px] == 1);
        let mut sizes: Vec<usize> = c.iter().map(Vec::len).collect();
        sizes.sort_unstable();
        assert_eq!(sizes, [1, 3]);
    }
}
