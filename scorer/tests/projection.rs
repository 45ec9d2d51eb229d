//! Reference masks against hand-computed pinhole geometry.
//!
//! The test camera sits 1.5 m above the ground looking along ego +x with f = 1000 px and
//! principal point (800, 450) on a 1600 x 900 image. A ground point (x, y, 0) in the ego frame
//! then projects to u = 800 - 1000 y / x, v = 450 + 1500 / x, and the pixel centre
//! (u + 0.5, v + 0.5) sees the ground point x = 1500 / (v + 0.5 - 450),
//! y = -(u + 0.5 - 800) x / 1000. These closed forms, not the library, give the expected masks.

use nalgebra::{Matrix3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
use pgcm::bev::map::{MapGeometry, MapPolygon, PolygonLayer};
use pgcm::bev::raster::rasterize_labels;
use pgcm::bev::vector::RoadPolygons;
use pgcm::bev::{BevClass, LabelSettings, RasterRule};
use pgcm::bev::{BevGrid, DrivableSource};
use pgcm::frame::Box3;
use pgcm::geometry::camera::{Camera, ImageTransform};
use pgcm::geometry::{GroundPose, Pose};
use pgcm::masks::boxes::box_mask;
use pgcm::masks::road_raster::road_mask;
use pgcm::masks::road_vector::road_mask_vector;
use pgcm::masks::{MaskSettings, RoadLabels, camera_masks};

const F: f64 = 1000.0;
const CX: f64 = 800.0;
const CY: f64 = 450.0;
const H: f64 = 1.5;

/// Camera-to-ego rotation of a camera looking along ego +x: cam z -> ego x, cam x -> ego -y,
/// cam y -> ego -z.
fn forward_rotation() -> UnitQuaternion<f64> {
    UnitQuaternion::from_basis_unchecked(&[Vector3::new(0.0, -1.0, 0.0), Vector3::new(0.0, 0.0, -1.0), Vector3::x()])
}

/// The test camera on an ego at `origin` with heading `yaw`.
fn camera(origin: Point2<f64>, yaw: f64) -> (Camera, GroundPose) {
    let ego = Pose::from_parts(
        Translation3::new(origin.x, origin.y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    let cal = Pose::from_parts(Translation3::new(0.0, 0.0, H), forward_rotation());
    let k = Matrix3::new(F, 0.0, CX, 0.0, F, CY, 0.0, 0.0, 1.0);
    (Camera { k, width: 1600, height: 900, to_global: ego * cal }, GroundPose { yaw, origin })
}

/// Ego-frame ground point seen through the real-image continuous pixel coordinate (u, v).
fn ground_point(u: f64, v: f64) -> Option<Point2<f64>> {
    (v > CY).then(|| {
        let x = F * H / (v - CY);
        Point2::new(x, -(u - CX) * x / F)
    })
}

/// A lane rectangle [5.25, 44.75] x [-1.75, 1.75] in the ego frame: its edges lie on cell
/// boundaries of the 0.5 m grid (cell k spans lo + 0.5 k +- 0.25), so the label cells cover
/// exactly the rectangle and M_o must match the closed form pixel for pixel.
fn lane_map(frame: &GroundPose) -> MapGeometry {
    let ring = [(5.25, -1.75), (44.75, -1.75), (44.75, 1.75), (5.25, 1.75)]
        .map(|(x, y)| frame.to_global(Point2::new(x, y)))
        .to_vec();
    MapGeometry::new("test", vec![MapPolygon { layer: PolygonLayer::Lane, rings: vec![ring] }], vec![])
}

/// The centre rule: only it fills exactly the cells inside the cell-aligned lane (the devkit
/// rule adds the boundary cells), which is what the raster lookup is checked on here.
fn centre_rule() -> LabelSettings {
    LabelSettings { raster: RasterRule::Centre, ..LabelSettings::default() }
}

fn in_lane(p: Point2<f64>) -> bool {
    p.x > 5.25 && p.x < 44.75 && p.y > -1.75 && p.y < 1.75
}

fn check_road_mask(origin: Point2<f64>, yaw: f64) {
    let (cam, frame) = camera(origin, yaw);
    let labels = rasterize_labels(&lane_map(&frame), &frame, &centre_rule());
    assert_eq!(labels.count(BevClass::Drivable), 79 * 7);
    let mo = road_mask(&cam, &frame, &labels, BevClass::Drivable.bit(), (0, 1600, 0, 900));
    let mut mismatches = 0;
    let mut expected_total = 0;
    for v in 0..900u32 {
        for u in 0..1600u32 {
            let expected = ground_point(f64::from(u) + 0.5, f64::from(v) + 0.5).is_some_and(in_lane);
            expected_total += u64::from(expected);
            mismatches += u32::from(expected != (mo.data[(v * 1600 + u) as usize] == 1));
        }
    }
    // Rows 483 to 749 see x in (5.25, 44.75); a few pixels centred within float rounding of an
    // edge may go either way.
    assert!(expected_total > 40_000, "{expected_total}");
    assert!(mismatches <= 8, "{mismatches} of {expected_total} pixels disagree");
}

#[test]
fn road_mask_matches_the_pinhole_closed_form() {
    check_road_mask(Point2::origin(), 0.0);
}

/// The road polygons of the lane map in the ego frame.
fn lane_polygons(frame: &GroundPose) -> RoadPolygons {
    RoadPolygons::from_map(
        &lane_map(frame),
        frame,
        &BevGrid::default(),
        &[BevClass::Drivable],
        DrivableSource::RoadSegmentLane,
        1.0,
    )
}

#[test]
fn vector_road_mask_is_exact_for_any_polygon() {
    // A lane that is not aligned with the cells (a rotated, off-centre trapezoid): the raster
    // would staircase its edges, the polygons must not. Expected from the closed form.
    let (cam, frame) = camera(Point2::new(-20.0, 7.0), 0.3);
    let ego = [(4.1, -3.3), (47.0, -0.2), (46.0, 4.4), (3.7, 2.9)];
    let ring: Vec<Point2<f64>> = ego.iter().map(|&(x, y)| frame.to_global(Point2::new(x, y))).collect();
    let map = MapGeometry::new("t", vec![MapPolygon { layer: PolygonLayer::RoadSegment, rings: vec![ring] }], vec![]);
    let road = RoadPolygons::from_map(
        &map,
        &frame,
        &BevGrid::default(),
        &[BevClass::Drivable],
        DrivableSource::RoadSegmentLane,
        1.0,
    );
    let mo = road_mask_vector(&cam, &frame, &road, (0, 1600, 0, 900));
    let local: Vec<Point2<f64>> = ego.iter().map(|&(x, y)| Point2::new(x, y)).collect();
    let inside = |p: Point2<f64>| pgcm::bev::vector::inside(std::slice::from_ref(&local), p);
    let (mut mismatches, mut total) = (0, 0);
    for v in 0..900u32 {
        for u in 0..1600u32 {
            let expected = ground_point(f64::from(u) + 0.5, f64::from(v) + 0.5).is_some_and(inside);
            total += u32::from(expected);
            mismatches += u32::from(expected != (mo.data[(v * 1600 + u) as usize] == 1));
        }
    }
    assert!(total > 50_000, "{total}");
    assert!(mismatches <= 4, "{mismatches} of {total} pixels disagree");
}

#[test]
fn vector_and_raster_agree_on_cell_aligned_labels() {
    let (cam, frame) = camera(Point2::new(3.0, 3.0), -1.0);
    let labels = rasterize_labels(&lane_map(&frame), &frame, &centre_rule());
    let raster = road_mask(&cam, &frame, &labels, BevClass::Drivable.bit(), (0, 1600, 0, 900));
    let vector = road_mask_vector(&cam, &frame, &lane_polygons(&frame), (0, 1600, 0, 900));
    let differ = raster.data.iter().zip(&vector.data).filter(|(a, b)| a != b).count();
    assert!(raster.count() > 40_000 && differ <= 8, "{differ} of {} pixels differ", raster.count());
}

#[test]
fn road_mask_is_invariant_to_where_the_ego_stands() {
    check_road_mask(Point2::new(612.3, 1804.9), 2.1);
}

#[test]
fn road_mask_after_resize_and_pad_samples_the_real_geometry() {
    // A resize-and-pad geometry: 1600x900 -> 1600x896, 4 rows of padding on top. Output pixel
    // (u', v') shows the real continuous point (u' + 0.5, (v' + 0.5 - 4) * 900 / 896).
    let (cam, frame) = camera(Point2::origin(), 0.0);
    let labels = rasterize_labels(&lane_map(&frame), &frame, &centre_rule());
    let t = ImageTransform::resize_pad(1600, 900, 1600, 896, 0, 4, 1600, 900);
    let region = t.valid_region(1600, 900);
    assert_eq!(region, (0, 1600, 4, 900));
    let mo = road_mask(&cam.transformed(&t), &frame, &labels, BevClass::Drivable.bit(), region);
    let mut mismatches = 0;
    for v in 0..900u32 {
        for u in 0..1600u32 {
            let real_v = (f64::from(v) + 0.5 - 4.0) * 900.0 / 896.0;
            let expected = v >= 4 && ground_point(f64::from(u) + 0.5, real_v).is_some_and(in_lane);
            mismatches += u32::from(expected != (mo.data[(v * 1600 + u) as usize] == 1));
        }
    }
    assert!(mismatches <= 8, "{mismatches}");
    assert!(mo.data[..4 * 1600].iter().all(|&b| b == 0));
}

#[test]
fn a_box_in_front_masks_its_near_face_rectangle() {
    // Box x in [7.5, 11.5], y in [-0.9, 0.9], z in [0, 2.25]. Its near face (x = 7.5) projects
    // to u in 800 -+ 1000 * 0.9 / 7.5 = [680, 920] and v in [450 - 1000 * 0.75 / 7.5,
    // 450 + 1000 * 1.5 / 7.5] = [350, 650]; the far face (x = 11.5) projects inside it
    // (u 800 -+ 78.3, v [384.8, 580.4]), so the silhouette is that rectangle. Pixel centres
    // u + 0.5 in (680, 920) -> u = 680..=919 (240 columns); v = 350..=649 (300 rows).
    let (cam, _) = camera(Point2::origin(), 0.0);
    let b = Box3 {
        center: Point3::new(9.5, 0.0, 1.125),
        size: [1.8, 4.0, 2.25],
        rotation: UnitQuaternion::identity(),
        category: "vehicle.car".into(),
        visibility: 4,
    };
    let mc = box_mask(&cam, &[b], 0.1, (0, 1600, 0, 900));
    assert_eq!(mc.count(), 240 * 300);
    for (u, v, inside) in
        [(680, 350, true), (919, 649, true), (679, 500, false), (920, 500, false), (800, 349, false), (800, 650, false)]
    {
        assert_eq!(mc.data[v * 1600 + u] == 1, inside, "pixel ({u}, {v})");
    }
}

#[test]
fn a_box_around_the_camera_still_masks_what_it_covers() {
    // The camera (x = 0, z = 1.5) is inside a box spanning x in [-1.5, 2.5]: clipped at the
    // near plane, its front part fills the whole view.
    let (cam, _) = camera(Point2::origin(), 0.0);
    let b = Box3 {
        center: Point3::new(0.5, 0.0, 1.0),
        size: [2.0, 4.0, 2.0],
        rotation: UnitQuaternion::identity(),
        category: "vehicle.bus".into(),
        visibility: 4,
    };
    assert_eq!(box_mask(&cam, &[b], 0.1, (0, 1600, 0, 900)).count(), 1600 * 900);
    let behind = Box3 {
        center: Point3::new(-10.0, 0.0, 1.0),
        size: [2.0, 4.0, 2.0],
        rotation: UnitQuaternion::identity(),
        category: "vehicle.car".into(),
        visibility: 4,
    };
    assert_eq!(box_mask(&cam, &[behind], 0.1, (0, 1600, 0, 900)).count(), 0);
}

#[test]
fn reference_mask_is_road_minus_boxes() {
    let (cam, frame) = camera(Point2::new(30.0, -4.0), 0.7);
    let labels = rasterize_labels(&lane_map(&frame), &frame, &centre_rule());
    let ground = frame.to_global(Point2::new(15.0, 0.0));
    let b = Box3 {
        center: Point3::new(ground.x, ground.y, 0.8),
        size: [1.8, 4.5, 1.6],
        rotation: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        category: "vehicle.car".into(),
        visibility: 4,
    };
    let road = RoadLabels::Raster { labels, road_bits: BevClass::Drivable.bit() };
    let m = camera_masks(&cam, &frame, &road, std::slice::from_ref(&b), &MaskSettings::default(), (0, 1600, 0, 900));
    let overlap = m.mo.data.iter().zip(&m.mc.data).filter(|&(&o, &c)| o == 1 && c == 1).count() as u64;
    assert!(overlap > 1000, "the car stands on the lane: {overlap}");
    assert_eq!(m.mr.count(), m.mo.count() - overlap);
    assert!(m.mr.data.iter().zip(&m.mc.data).all(|(&r, &c)| r + c <= 1));
}
