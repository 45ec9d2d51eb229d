//! Beyond the road: whether a synthetic frame's objects are where the annotated boxes are, and
//! its sidewalks where the map's walkways are (the `iou_objects`, `iou_walkway`, `r_objects` and
//! `r_walkway` columns).
//!
//! Per camera, at the scoring size, from the segmenter's trainId map (Cityscapes trainIds):
//!
//! - **objects**: the projected boxes of each [`ObjectKind`] (M_c's silhouettes, one mask per
//!   kind) against the classes of that kind: vehicles (`vehicle.*`) against car, truck, bus,
//!   train, motorcycle and bicycle (13-18), pedestrians (`human.pedestrian.*`) against person
//!   and rider (11, 12). The two kinds are **pooled**:
//!   IoU = (|B_v ∩ S_v| + |B_p ∩ S_p|) / (|B_v ∪ S_v| + |B_p ∪ S_p|), so each kind weighs by
//!   its area (a distant pedestrian a few pixels wide, whose IoU is mostly edge, does not count
//!   as much as a car), a box drawn as the wrong kind is a miss, and a frame with only one kind
//!   is scored on it alone.
//! - **walkway**: the walkway BEV class projected exactly as M_o is, minus the road of M_o and
//!   minus M_c, against sidewalk (1). The segmenter gives a pixel one class, so a pixel the road
//!   reference claims is not also claimed as walkway (where map layers overlap, the drivable
//!   surface is the one drawn), and the boxes hide the walkway as they hide the road.
//!
//! **Empty masks.** A camera whose reference and segmented masks are both empty has nothing to
//! say and is skipped (`None`: no objects in view, no walkway in view), whatever
//! `--empty-camera` says for R: most cameras of most frames see no pedestrian, and counting
//! them as perfect would drown the few that do. Any other camera has an IoU, so an empty side
//! scores 0: objects the segmenter sees where no box is (a car the world model added, in a
//! camera without annotated objects) give IoU 0, and boxes with nothing drawn in them (a car it
//! left out) give 0 as well. Where annotated objects are also in view, an added car lowers the
//! IoU by its share of the union and a missing one by its share of the boxes, so an object drift
//! shows in proportion to the object's size in the image. No area threshold guards the empty
//! side: a segmenter's speckle of "car" pixels in an object-free camera scores 0 like a real
//! hallucination, and the per-camera columns show it.
//!
//! The frame values are the means of the cameras' values that are present, as R is
//! ([`crate::score::frame_score`]).

use crate::frame::Box3;
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;
use crate::masks::boxes::box_mask;
use crate::masks::{CameraMasks, Mask, Region, RoadLabels, road_mask, without};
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
    /// Both kinds, in the order of [`ObjectBoxes`] and [`ConsistencyReference::objects`].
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

/// A frame's annotated boxes by kind ([`ObjectKind::ALL`] order); boxes of other categories
/// (barriers, cones, animals) are in neither.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObjectBoxes(pub [Vec<Box3>; 2]);

impl ObjectBoxes {
    /// Sorts `annotations` (every box of the sample, `FrameGeometry::annotations`) by kind.
    pub fn of(annotations: &[Box3]) -> Self {
        ObjectBoxes(ObjectKind::ALL.map(|k| annotations.iter().filter(|b| k.includes(&b.category)).cloned().collect()))
    }
}

/// What one camera should show besides the road, at the scoring size.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConsistencyReference {
    /// Per [`ObjectKind::ALL`]: the silhouettes of that kind's boxes.
    pub objects: [Mask; 2],
    /// The walkway: projected walkway minus the road of M_o and minus M_c.
    pub walkway: Mask,
}

impl ConsistencyReference {
    /// The reference of `camera` (at the scoring size) of the sample whose BEV frame is `bev`:
    /// `road` is the camera's M_o / M_c / M_r, `walkway` the walkway labels, `near` the boxes'
    /// near plane, and pixels outside `region` are in no mask.
    pub fn new(
        camera: &Camera,
        bev: &GroundPose,
        objects: &ObjectBoxes,
        walkway: &RoadLabels,
        road: &CameraMasks,
        near: f64,
        region: Region,
    ) -> Self {
        let objects = [0, 1].map(|k| box_mask(camera, &objects.0[k], near, region));
        let walkway = without(&without(&road_mask(camera, bev, walkway, region), &road.mo), &road.mc);
        ConsistencyReference { objects, walkway }
    }
}

/// One camera's consistency values; `None` where the camera is skipped (both masks empty).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraConsistency {
    /// Objects IoU, pooled over the kinds.
    pub objects: Option<f64>,
    /// Walkway IoU.
    pub walkway: Option<f64>,
}

impl CameraConsistency {
    /// Scores a camera's reference against its trainId map (`train_ids`, one per pixel at the
    /// reference's size; pixels outside the world's region carry no class of interest, e.g.
    /// 255).
    ///
    /// ```
    /// use pgcm::consistency::{CameraConsistency, ConsistencyReference};
    /// use pgcm::masks::Mask;
    /// let m = |d: [u8; 4]| Mask { width: 4, height: 1, data: d.to_vec() };
    /// // A car box over two pixels, the segmenter's car (13) over one of them and one beside.
    /// let reference = ConsistencyReference { objects: [m([1, 1, 0, 0]), m([0; 4])], walkway: m([0; 4]) };
    /// let c = CameraConsistency::of(&reference, &[13, 0, 13, 0]);
    /// assert_eq!(c.objects, Some(1.0 / 3.0));
    /// assert_eq!(c.walkway, None, "no walkway on either side");
    /// ```
    pub fn of(reference: &ConsistencyReference, train_ids: &[u8]) -> Self {
        let (w, h) = (reference.walkway.width, reference.walkway.height);
        let segmented = |ids: &[u8]| Mask::from_train_ids(w, h, train_ids, ids);
        let objects = ObjectKind::ALL
            .iter()
            .zip(&reference.objects)
            .map(|(k, boxes)| Counts::of(boxes, &segmented(k.train_ids())))
            .fold(Counts::default(), |a, b| a + b);
        let walkway = Counts::of(&reference.walkway, &segmented(&SIDEWALK_TRAIN_IDS));
        CameraConsistency { objects: objects.iou(EmptyRule::Skip), walkway: walkway.iou(EmptyRule::Skip) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4x2 mask from its eight pixels, row by row.
    fn mask(d: [u8; 8]) -> Mask {
        Mask { width: 4, height: 2, data: d.to_vec() }
    }

    fn reference(vehicles: [u8; 8], pedestrians: [u8; 8], walkway: [u8; 8]) -> ConsistencyReference {
        ConsistencyReference { objects: [mask(vehicles), mask(pedestrians)], walkway: mask(walkway) }
    }

    const NONE: [u8; 8] = [0; 8];
    // trainIds: 0 road, 1 sidewalk, 9 terrain, 11 person, 12 rider, 13 car, 14 truck, 18 bicycle.

    #[test]
    fn nothing_on_either_side_skips_the_camera() {
        let c = CameraConsistency::of(&reference(NONE, NONE, NONE), &[0, 0, 9, 9, 0, 0, 9, 9]);
        assert_eq!(c, CameraConsistency { objects: None, walkway: None });
    }

    #[test]
    fn a_car_where_no_box_is_scores_zero_and_a_box_with_nothing_drawn_too() {
        // Added: no box in view, the segmenter sees a truck (any vehicle class).
        let added = CameraConsistency::of(&reference(NONE, NONE, NONE), &[0, 14, 14, 0, 0, 0, 0, 0]);
        assert_eq!(added.objects, Some(0.0));
        // Removed: a box over three pixels, road drawn there.
        let removed = CameraConsistency::of(&reference([0, 1, 1, 1, 0, 0, 0, 0], NONE, NONE), &[0; 8]);
        assert_eq!(removed.objects, Some(0.0));
    }

    #[test]
    fn the_kinds_are_pooled_by_area_and_a_wrong_kind_is_a_miss() {
        // Vehicles: box on 4 pixels, car seen on 2 of them: I 2, U 4. Pedestrians: box on 2
        // pixels, person on one of them and a rider beside it: I 1, U 3. Pooled: 3 / 7.
        let r = reference([1, 1, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1, 0, 0], NONE);
        let c = CameraConsistency::of(&r, &[13, 18, 0, 0, 11, 0, 12, 0]);
        assert_eq!(c.objects, Some(3.0 / 7.0));
        // The pedestrian's box segmented as a car: a pedestrian miss and a vehicle false
        // positive, I 0 of U 2 + 2.
        let r = reference(NONE, [1, 1, 0, 0, 0, 0, 0, 0], NONE);
        assert_eq!(CameraConsistency::of(&r, &[13, 13, 0, 0, 0, 0, 0, 0]).objects, Some(0.0));
    }

    #[test]
    fn walkway_is_sidewalk_against_its_reference() {
        // Walkway on 4 pixels, sidewalk on 3 of them and 1 more: I 3, U 5.
        let r = reference(NONE, NONE, [1, 1, 1, 1, 0, 0, 0, 0]);
        let c = CameraConsistency::of(&r, &[1, 1, 1, 0, 1, 0, 0, 0]);
        assert_eq!((c.objects, c.walkway), (None, Some(0.6)));
        // Void pixels (a world's padding, 255) are in no segmented mask.
        assert_eq!(CameraConsistency::of(&r, &[255; 8]).walkway, Some(0.0));
    }

    #[test]
    fn boxes_sort_by_kind_and_other_categories_are_in_neither() {
        let b = |category: &str| Box3 {
            center: nalgebra::Point3::origin(),
            size: [1.0; 3],
            rotation: nalgebra::UnitQuaternion::identity(),
            category: category.to_owned(),
        };
        let all = [b("vehicle.car"), b("human.pedestrian.adult"), b("movable_object.barrier"), b("vehicle.bicycle")];
        let ObjectBoxes([vehicles, pedestrians]) = ObjectBoxes::of(&all);
        assert_eq!(
            vehicles.iter().map(|b| b.category.as_str()).collect::<Vec<_>>(),
            ["vehicle.car", "vehicle.bicycle"]
        );
        assert_eq!(pedestrians.len(), 1);
    }
}
