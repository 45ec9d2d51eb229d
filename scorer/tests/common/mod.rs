//! Helpers shared by the fixture-world tests of the scorer.

use nalgebra::Point2;
use nrseg_fixtures::shared_world;
use nrseg_schemas::drift::{DriftFile, DriftFrame};
use pgcm::bev::BevClass;
use pgcm::bev::map::MapGeometry;
use pgcm::bev::vector::RoadPolygons;
use pgcm::geometry::camera::ImageTransform;
use pgcm::masks::RoadLabels;
use pgcm::reference::Reference;
use pgcm::score::{Counts, EmptyRule};

/// The drift truth of a world root (`perldiff`, `magicdrive`, ...).
pub fn drift(world: &str) -> DriftFile {
    let path = shared_world().join("worlds").join(world).join("drift.json");
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

/// What the geometry predicts a rigidly drifted frame scores: per camera, the IoU between the
/// true M_r and the M_r of the map moved by the frame's drift (boxes stay), at `transform`.
/// Cameras where both are empty are left out, as the scorer's default rule does.
pub fn predicted_ious(r: &Reference, f: &DriftFrame, transform: &ImageTransform) -> (Vec<f64>, Vec<(Counts, usize)>) {
    let frame = r.frame(f.sample_token).unwrap();
    let map = MapGeometry::load(shared_world(), &frame.location).unwrap();
    let moved = map.transformed(|p| Point2::from(f.apply([p.x, p.y])));
    let s = &r.settings.bev;
    let road = |m: &MapGeometry| {
        RoadLabels::Vector(RoadPolygons::from_map(m, &frame.bev, &s.grid, &[BevClass::Drivable], s.drivable, 1.0))
    };
    let (truth, drifted) = (road(&map), road(&moved));
    let mut ious = Vec::new();
    let mut counts = Vec::new();
    for cam in 0..frame.cameras.len() {
        let a = r.masks(&frame, &truth, cam, transform).mr;
        let b = r.masks(&frame, &drifted, cam, transform).mr;
        let c = Counts::of(&a, &b);
        if let Some(v) = c.iou(EmptyRule::Skip) {
            ious.push(v);
            counts.push((c, cam));
        }
    }
    (ious, counts)
}

/// The mean of a slice.
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}
