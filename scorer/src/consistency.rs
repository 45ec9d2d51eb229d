//! Beyond the road: whether a synthetic frame's objects are where the annotated boxes are, and
//! its sidewalks where the map's walkways are (the `iou_objects`, `iou_walkway`, `r_objects`,
//! `r_walkway`, `objects_missing` and `objects_extra` columns).
//!
//! Per camera, at the scoring size, from the segmenter's trainId map (Cityscapes trainIds):
//!
//! - **objects**: the regions of the annotated boxes of each [`ObjectKind`] (projected cuboid
//!   faces with depth: a box owns the pixels where it is the nearest box, `crate::objects`)
//!   against the classes of that kind: vehicles (`vehicle.*`) against car, truck, bus, train,
//!   motorcycle and bicycle (13-18), pedestrians (`human.pedestrian.*`) against person and rider
//!   (11, 12). Boxes whose visibility token is under `--min-visibility` (default 3, 60-80 %:
//!   objects mostly hidden by something no reference knows of) are left out: their pixels count
//!   on neither side. The two kinds are **pooled**:
//!   IoU = (|B_v ∩ S_v| + |B_p ∩ S_p|) / (|B_v ∪ S_v| + |B_p ∪ S_p|), so each kind weighs by
//!   its area (a distant pedestrian a few pixels wide, whose IoU is mostly edge, does not count
//!   as much as a car), a box drawn as the wrong kind is a miss, and a frame with only one kind
//!   is scored on it alone. Beside the IoU, the camera's objects are counted as objects
//!   ([`ObjectCounts`]): annotated boxes not drawn, drawn objects no box explains.
//! - **walkway**: the walkway BEV class projected exactly as M_o is, minus the road of M_o and
//!   minus M_c, against sidewalk (1). The segmenter gives a pixel one class, so a pixel the road
//!   reference claims is not also claimed as walkway (where map layers overlap, the drivable
//!   surface is the one drawn), and the boxes hide the walkway as they hide the road.
//!
//! **Empty masks.** A mask under the minimum area counts as empty: the walkway's under
//! `--min-mask-area` of the scored pixels, as M_r and M_s (`crate::score`), the objects' under
//! `--min-object-area` (a pedestrian 15 m away covers a few hundred pixels at 384x256, under the
//! road's area but well worth scoring). A camera whose reference and segmented masks are both
//! empty has nothing to say and is skipped (`None`: no objects in view, no walkway in view),
//! whatever `--empty-camera` says for R: most cameras of most frames see no pedestrian, and
//! counting them as perfect would drown the few that do. Any other camera has an IoU, so an
//! empty side scores 0: objects the segmenter sees where no box is (a car the world model
//! added, in a camera without annotated objects) give IoU 0, and boxes with nothing drawn in
//! them (a car it left out) give 0 as well. Where annotated objects are also in view, an added
//! car lowers the IoU by its share of the union and a missing one by its share of the boxes, so
//! an object drift shows in proportion to the object's size in the image, and in the counts.
//!
//! The frame values are the means of the cameras' values that are present, as R is
//! ([`crate::score::frame_score`]); the counts are summed.

use crate::frame::Box3;
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;
use crate::masks::{CameraMasks, Mask, Region, RoadLabels, road_mask, without};
use crate::objects::{ObjectCounts, ObjectReference};
use crate::score::{Counts, EmptyRule};

/// The Cityscapes trainId of sidewalk, the walkway's class.
pub const SIDEWALK_TRAIN_IDS: [u8; 1] = [1];

/// The kinds of annotated objects compared with the segmenter's classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    /// Boxes of `vehicle.*` against car, truck, bus, train, motorcycle and bicycle.
    Vehicle,
    /// Boxes of `human.pedestrian.*` against person and rider.
    Pedestrian,
}

impl ObjectKind {
    /// Both kinds, in the order of [`ConsistencyReference::objects`].
    pub const ALL: [ObjectKind; 2] = [ObjectKind::Vehicle, ObjectKind::Pedestrian];

    /// The category-name prefix of the boxes of this kind.
    pub fn category_prefix(self) -> &'static str {
        match self {
            ObjectKind::Vehicle => "vehicle.",
            ObjectKind::Pedestrian => "human.pedestrian.",
        }
    }

    /// The Cityscapes trainIds the segmenter shows this kind as. A cyclist's box is a
    /// `vehicle.bicycle` with a rider on it; riders count with pedestrians, as Cityscapes
    /// separates the person from the vehicle.
    ///
    /// ```
    /// use pgcm::consistency::ObjectKind;
    /// assert_eq!(ObjectKind::Vehicle.train_ids(), &[13, 14, 15, 16, 17, 18]);
    /// assert!(ObjectKind::Pedestrian.includes("human.pedestrian.adult"));
    /// assert!(!ObjectKind::Vehicle.includes("movable_object.barrier"));
    /// ```
    pub fn train_ids(self) -> &'static [u8] {
        match self {
            ObjectKind::Vehicle => &[13, 14, 15, 16, 17, 18],
            ObjectKind::Pedestrian => &[11, 12],
        }
    }

    /// Whether a box of `category` is of this kind.
    pub fn includes(self, category: &str) -> bool {
        category.starts_with(self.category_prefix())
    }
}

/// What one camera should show besides the road, at the scoring size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConsistencyReference {
    /// The annotated boxes' regions, kinds and visibility.
    pub objects: ObjectReference,
    /// The walkway: projected walkway minus the road of M_o and minus M_c.
    pub walkway: Mask,
}

impl ConsistencyReference {
    /// The reference of `camera` (at the scoring size) of the sample whose BEV frame is `bev`:
    /// `annotations` are all its boxes, `road` the camera's M_o / M_c / M_r, `walkway` the
    /// walkway labels, `near` the boxes' near plane, and pixels outside `region` are in no mask;
    /// boxes under `min_visibility` are not compared.
    pub fn new(
        camera: &Camera,
        bev: &GroundPose,
        annotations: &[Box3],
        walkway: &RoadLabels,
        road: &CameraMasks,
        near: f64,
        region: Region,
        min_visibility: u8,
    ) -> Self {
        let objects = ObjectReference::new(camera, annotations, near, region, min_visibility);
        let walkway = without(&without(&road_mask(camera, bev, walkway, region), &road.mo), &road.mc);
        ConsistencyReference { objects, walkway }
    }
}

/// The smallest masks and regions a camera's consistency counts, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MinPixels {
    /// A road or walkway mask under this counts as empty (`--min-mask-area`).
    pub mask: u64,
    /// An object mask under this counts as empty, and a box region or segmented region under it
    /// is not counted missing or extra (`--min-object-area`).
    pub object: u64,
}

/// One camera's consistency values; `None` where the camera is skipped (both masks empty).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraConsistency {
    /// Objects IoU, pooled over the kinds.
    pub objects: Option<f64>,
    /// Walkway IoU.
    pub walkway: Option<f64>,
    /// Objects counted as objects.
    pub counts: ObjectCounts,
}

impl CameraConsistency {
    /// Scores a camera's reference against its trainId map (`train_ids`, one per pixel at the
    /// reference's size; pixels outside the world's region carry no class of interest, e.g.
    /// 255).
    ///
    /// ```
    /// use pgcm::consistency::{CameraConsistency, ConsistencyReference, MinPixels, ObjectKind};
    /// use pgcm::masks::Mask;
    /// use pgcm::objects::{BoxRegions, ObjectReference};
    /// // A car box over two pixels, the segmenter's car (13) over one of them and one beside.
    /// let regions = BoxRegions { width: 4, height: 1, owner: vec![1, 1, 0, 0] };
    /// let objects = ObjectReference { regions, kinds: vec![Some(ObjectKind::Vehicle)], counted: vec![true] };
    /// let reference = ConsistencyReference { objects, walkway: Mask::empty(4, 1) };
    /// let c = CameraConsistency::of(&reference, &[13, 0, 13, 0], MinPixels::default());
    /// assert_eq!(c.objects, Some(1.0 / 3.0));
    /// assert_eq!(c.walkway, None, "no walkway on either side");
    /// ```
    pub fn of(reference: &ConsistencyReference, train_ids: &[u8], min: MinPixels) -> Self {
        let (w, h) = (reference.walkway.width, reference.walkway.height);
        let mut per_kind = [Counts::default(); 2];
        for (px, &id) in train_ids.iter().enumerate() {
            let at = reference.objects.object_at(px);
            if matches!(at, Some((_, false))) {
                continue;
            }
            for (k, c) in ObjectKind::ALL.iter().zip(&mut per_kind) {
                let (r, s) = (at == Some((*k, true)), k.train_ids().contains(&id));
                (c.intersection, c.union) = (c.intersection + u64::from(r && s), c.union + u64::from(r || s));
                (c.reference, c.segmented) = (c.reference + u64::from(r), c.segmented + u64::from(s));
            }
        }
        let objects = per_kind[0] + per_kind[1];
        let walkway = Counts::of(&reference.walkway, &Mask::from_train_ids(w, h, train_ids, &SIDEWALK_TRAIN_IDS));
        CameraConsistency {
            // Objects are smaller than road: their masks count from the object area on.
            objects: objects.iou_min(EmptyRule::Skip, min.object),
            walkway: walkway.iou_min(EmptyRule::Skip, min.mask),
            counts: ObjectCounts::of(&reference.objects, train_ids, min.object),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::BoxRegions;

    /// A 4x2 mask from its eight pixels, row by row.
    fn mask(d: [u8; 8]) -> Mask {
        Mask { width: 4, height: 2, data: d.to_vec() }
    }

    /// A reference with one vehicle box over `vehicles`, one pedestrian box over `pedestrians`
    /// (both counted), and `walkway`.
    fn reference(vehicles: [u8; 8], pedestrians: [u8; 8], walkway: [u8; 8]) -> ConsistencyReference {
        let owner = vehicles.iter().zip(&pedestrians).map(|(&v, &p)| if v == 1 { 1 } else { 2 * u16::from(p) });
        let regions = BoxRegions { width: 4, height: 2, owner: owner.collect() };
        let kinds = vec![Some(ObjectKind::Vehicle), Some(ObjectKind::Pedestrian)];
        ConsistencyReference {
            objects: ObjectReference { regions, kinds, counted: vec![true, true] },
            walkway: mask(walkway),
        }
    }

    const NONE: [u8; 8] = [0; 8];
    const NO_MINIMUM: MinPixels = MinPixels { mask: 0, object: 0 };
    // trainIds: 0 road, 1 sidewalk, 9 terrain, 11 person, 12 rider, 13 car, 14 truck, 18 bicycle.

    #[test]
    fn nothing_on_either_side_skips_the_camera() {
        let c = CameraConsistency::of(&reference(NONE, NONE, NONE), &[0, 0, 9, 9, 0, 0, 9, 9], NO_MINIMUM);
        assert_eq!((c.objects, c.walkway), (None, None));
        assert_eq!(c.counts, ObjectCounts::default());
    }

    #[test]
    fn a_car_where_no_box_is_scores_zero_and_a_box_with_nothing_drawn_too() {
        // Added: no box in view, the segmenter sees a truck (any vehicle class).
        let added = CameraConsistency::of(&reference(NONE, NONE, NONE), &[0, 14, 14, 0, 0, 0, 0, 0], NO_MINIMUM);
        assert_eq!((added.objects, added.counts.extra, added.counts.missing), (Some(0.0), 1, 0));
        // Removed: a box over three pixels, road drawn there.
        let removed = CameraConsistency::of(&reference([0, 1, 1, 1, 0, 0, 0, 0], NONE, NONE), &[0; 8], NO_MINIMUM);
        assert_eq!((removed.objects, removed.counts.missing, removed.counts.extra), (Some(0.0), 1, 0));
    }

    #[test]
    fn a_speckle_under_the_minimum_area_is_no_object() {
        let speckle = [0, 13, 0, 0, 0, 0, 0, 0];
        let r = reference(NONE, NONE, NONE);
        assert_eq!(CameraConsistency::of(&r, &speckle, NO_MINIMUM).objects, Some(0.0));
        let c = CameraConsistency::of(&r, &speckle, MinPixels { mask: 2, object: 2 });
        assert_eq!((c.objects, c.counts.extra), (None, 0));
    }

    #[test]
    fn the_kinds_are_pooled_by_area_and_a_wrong_kind_is_a_miss() {
        // Vehicles: box on 4 pixels, car seen on 2 of them: I 2, U 4. Pedestrians: box on 2
        // pixels, person on one of them and a rider beside it: I 1, U 3. Pooled: 3 / 7.
        let r = reference([1, 1, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1, 0, 0], NONE);
        let c = CameraConsistency::of(&r, &[13, 18, 0, 0, 11, 0, 12, 0], NO_MINIMUM);
        assert_eq!(c.objects, Some(3.0 / 7.0));
        // The pedestrian's box segmented as a car: a pedestrian miss and a vehicle false
        // positive, I 0 of U 2 + 2.
        let r = reference(NONE, [1, 1, 0, 0, 0, 0, 0, 0], NONE);
        assert_eq!(CameraConsistency::of(&r, &[13, 13, 0, 0, 0, 0, 0, 0], NO_MINIMUM).objects, Some(0.0));
    }

    #[test]
    fn boxes_under_the_minimum_visibility_count_on_neither_side() {
        // The pedestrian box (pixels 4, 5) is mostly hidden: its pixels are left out, whatever
        // is drawn there, and it is never missing.
        let mut r = reference([1, 1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1, 0, 0], NONE);
        r.objects.counted[1] = false;
        let c = CameraConsistency::of(&r, &[13, 13, 0, 0, 0, 13, 0, 0], NO_MINIMUM);
        assert_eq!((c.objects, c.counts.missing, c.counts.extra), (Some(1.0), 0, 0));
    }

    #[test]
    fn walkway_is_sidewalk_against_its_reference() {
        // Walkway on 4 pixels, sidewalk on 3 of them and 1 more: I 3, U 5.
        let r = reference(NONE, NONE, [1, 1, 1, 1, 0, 0, 0, 0]);
        let c = CameraConsistency::of(&r, &[1, 1, 1, 0, 1, 0, 0, 0], NO_MINIMUM);
        assert_eq!((c.objects, c.walkway), (None, Some(0.6)));
        // Void pixels (a world's padding, 255) are in no segmented mask.
        assert_eq!(CameraConsistency::of(&r, &[255; 8], NO_MINIMUM).walkway, Some(0.0));
    }

    #[test]
    fn boxes_sort_by_kind_and_other_categories_are_in_neither() {
        let b = |category: &str, visibility: u8| Box3 {
            center: nalgebra::Point3::origin(),
            size: [1.0; 3],
            rotation: nalgebra::UnitQuaternion::identity(),
            category: category.to_owned(),
            visibility,
        };
        let all = [
            b("vehicle.car", 4),
            b("human.pedestrian.adult", 2),
            b("movable_object.barrier", 4),
            b("vehicle.bicycle", 0),
        ];
        let cam = Camera {
            k: nalgebra::Matrix3::identity(),
            width: 1,
            height: 1,
            to_global: crate::geometry::Pose::identity(),
        };
        let r = ObjectReference::new(&cam, &all, 0.1, (0, 1, 0, 1), 3);
        assert_eq!(r.kinds, [Some(ObjectKind::Vehicle), Some(ObjectKind::Pedestrian), None, Some(ObjectKind::Vehicle)]);
        assert_eq!(r.counted, [true, false, true, true], "visibility 2 is under 3; an unknown token counts");
    }
}
