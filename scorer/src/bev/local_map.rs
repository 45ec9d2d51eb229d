//! BEV labels rasterized as the NRSeg release makes them ([`crate::bev::RasterRule::Release`]):
//! LSS's `get_local_map` (lift-splat-shoot `src/tools.py`) and the release's drawing of its
//! output (`data/Stream_nus_seg.py`, `get_static` and `get_divider`).
//!
//! `get_local_map(nmap, center = (x, y, cos yaw, sin yaw), 50, layers, lines)`:
//! - polygons: the records of each layer whose geometry intersects the axis-aligned box
//!   `[x - 50, x + 50] x [y - 50, y + 50]` (the devkit's `get_records_in_patch(..., 'intersect')`;
//!   the rotated label square reaches beyond that box at its corners), each as its **exterior
//!   ring only** (`polygon.exterior.xy`: holes are filled);
//! - lines: **every** `road_divider` and `lane_divider` record of the map (OpenCV clips them);
//! - every vertex moved into the ego frame as `(p - c) @ get_rot(yaw).T`, where `get_rot`
//!   returns a float32 torch tensor, so the rotation's entries are float32-rounded.
//!
//! Then each layer is drawn into its class (road_segment and lane both into drivable): vertex
//! `v` (metres, ego frame) goes to `np.round((v - bx + dx / 2) / dx)` (half to even; `bx` the
//! centre of cell 0 and `dx` the cell size, float32 as `gen_dx_bx` makes them), the two
//! coordinates swapped so that OpenCV's `x` is the grid column (ego y) and its `y` the grid row
//! (ego x), then `cv2.fillPoly(img, [pts], 1)` per polygon and `cv2.polylines(img, [pts],
//! False, 1, thickness=2)` per divider. The OpenCV rules are [`crate::bev::devkit`]'s, in
//! integer arithmetic as OpenCV does them; only the scanline direction differs from the
//! devkit's mask (whose OpenCV `x` is the grid row).
//!
//! Against the devkit's cells (`get_map_mask`), over the fixture world's samples: the polygon
//! classes agree except where the rotated grid reaches beyond the axis-aligned patch (pooled IoU
//! 0.96-0.995); carparks differ where a polygon has a hole (filled here, 0.86), dividers by the
//! rounding (the devkit truncates line vertices) and the scanline direction (0.65).

use nalgebra::{Point2, Vector2};

// The release's `get_local_map` draws the devkit's layers in the devkit's order.
use super::devkit::{Canvas, POLYGON_LAYERS, Px, fill_poly, polyline2};
use super::map::{MapGeometry, MapPolygon};
use super::raster::polygon_class;
use super::{BevClass, BevGrid, BevLabels, LabelSettings};
use crate::geometry::GroundPose;

/// The half-width of `get_local_map`'s patch as the release calls it (`stretch = 50`), metres.
pub const STRETCH: f64 = 50.0;

/// The release's vertex transform: global x-y to the integer OpenCV point `(x, y)` =
/// `(column, row)` of the grid (module docs).
struct ToPixel {
    origin: Point2<f64>,
    cos: f64,
    sin: f64,
    bx: f64,
    half: f64,
    dx: f64,
}

impl ToPixel {
    fn new(frame: &GroundPose, grid: &BevGrid) -> Self {
        // get_rot(h) is a float32 torch tensor; gen_dx_bx's bx and dx are float32 too.
        let f32_round = |v: f64| f64::from(v as f32);
        let (s, c) = frame.yaw.sin_cos();
        let dx = f32_round(grid.resolution);
        ToPixel {
            origin: frame.origin,
            cos: f32_round(c),
            sin: f32_round(s),
            bx: f32_round(grid.lo + grid.resolution / 2.0),
            half: f64::from((grid.resolution as f32) / 2.0),
            dx,
        }
    }

    fn apply(&self, p: &Point2<f64>) -> Px {
        let (dx, dy) = (p.x - self.origin.x, p.y - self.origin.y);
        // (p - c) @ [[cos, -sin], [sin, cos]]
        let local = (dx * self.cos + dy * self.sin, dx * -self.sin + dy * self.cos);
        let index = |v: f64| ((v - self.bx + self.half) / self.dx).round_ties_even() as i64;
        (index(local.1), index(local.0))
    }
}

/// Whether the closed segment `a`-`b` meets the closed box `[min, max]` (Liang-Barsky).
fn segment_meets_box(a: Point2<f64>, b: Point2<f64>, min: Point2<f64>, max: Point2<f64>) -> bool {
    let d = b - a;
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [(-d.x, a.x - min.x), (d.x, max.x - a.x), (-d.y, a.y - min.y), (d.y, max.y - a.y)] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    t0 <= t1
}

/// Even-odd point-in-ring test.
fn in_ring(ring: &[Point2<f64>], p: Point2<f64>) -> bool {
    let mut inside = false;
    for i in 0..ring.len() {
        let (a, b) = (ring[i], ring[(i + 1) % ring.len()]);
        if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y) {
            inside = !inside;
        }
    }
    inside
}

/// Shapely's `polygon.intersects(box(min, max))` for a polygon with holes: a boundary meets the
/// box, or the box lies inside the polygon's area (a corner inside the exterior and no hole),
/// or the polygon inside the box.
fn intersects_box(poly: &MapPolygon, min: Point2<f64>, max: Point2<f64>) -> bool {
    let boundary = poly
        .rings
        .iter()
        .any(|ring| (0..ring.len()).any(|i| segment_meets_box(ring[i], ring[(i + 1) % ring.len()], min, max)));
    if boundary {
        return true;
    }
    let exterior = &poly.rings[0];
    let vertex_inside = exterior.iter().any(|p| p.x >= min.x && p.x <= max.x && p.y >= min.y && p.y <= max.y);
    let corner = min;
    vertex_inside || (in_ring(exterior, corner) && !poly.rings[1..].iter().any(|h| in_ring(h, corner)))
}

/// Rasterizes a sample's six label channels as the release does (module docs) around `frame`,
/// the sample's yaw-only LIDAR_TOP ego pose.
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::map::{MapGeometry, MapPolygon, PolygonLayer};
/// use pgcm::bev::{BevClass, LabelSettings, RasterRule};
/// use pgcm::geometry::GroundPose;
/// // A carpark 8..12 m ahead, -2..2 m across, with a 1 m hole: the release fills the hole.
/// let ring = |a: f64, b: f64, c: f64, d: f64| vec![Point2::new(a, c), Point2::new(b, c), Point2::new(b, d), Point2::new(a, d)];
/// let map = MapGeometry::new(
///     "x",
///     vec![MapPolygon { layer: PolygonLayer::CarparkArea, rings: vec![ring(8.0, 12.0, -2.0, 2.0), ring(9.5, 10.5, -0.5, 0.5)] }],
///     vec![],
/// );
/// let frame = GroundPose { yaw: 0.0, origin: Point2::origin() };
/// let settings = LabelSettings { raster: RasterRule::Release, ..LabelSettings::default() };
/// let labels = pgcm::bev::local_map::rasterize(&map, &frame, &settings);
/// assert_eq!(labels.count(BevClass::Carpark), 81);
/// assert!(labels.get(120, 100, BevClass::Carpark)); // the hole's centre, 10 m ahead
/// ```
pub fn rasterize(map: &MapGeometry, frame: &GroundPose, settings: &LabelSettings) -> BevLabels {
    let grid: BevGrid = settings.grid;
    let mut labels = BevLabels::empty(grid);
    let to_px = ToPixel::new(frame, &grid);
    let patch = Vector2::repeat(STRETCH);
    let (box_min, box_max) = (frame.origin - patch, frame.origin + patch);
    let mut canvas = Canvas::new(grid.size);
    let mut segments: Vec<(Px, Px)> = Vec::new();
    for layer in POLYGON_LAYERS {
        let Some(class) = polygon_class(layer, settings.drivable) else { continue };
        for poly in map.polygons_near(box_min, box_max).filter(|p| p.layer == layer) {
            if !intersects_box(poly, box_min, box_max) {
                continue;
            }
            let pts: Vec<Px> = poly.rings[0].iter().map(|p| to_px.apply(p)).collect();
            segments.clear();
            segments.extend((0..pts.len()).map(|i| (pts[if i == 0 { pts.len() - 1 } else { i - 1 }], pts[i])));
            fill_poly(&mut canvas, &segments, 1);
        }
        canvas.merge_transposed_into(labels.packed_mut(), class.bit());
    }
    // Every divider of the map is drawn; those whose 2-pixel lines cannot reach the grid are
    // skipped without drawing (the rotated grid lies within `reach` of the ego).
    let reach = Vector2::repeat(grid.reach() + 2.0 * grid.resolution);
    for line in map.lines_near(frame.origin - reach, frame.origin + reach) {
        let pts: Vec<Px> = line.points.iter().map(|p| to_px.apply(p)).collect();
        polyline2(&mut canvas, &pts, 1);
    }
    canvas.merge_transposed_into(labels.packed_mut(), BevClass::Divider.bit());
    labels
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bev::map::{LineLayer, MapLine, PolygonLayer};

    #[test]
    fn a_polygon_outside_the_axis_aligned_patch_is_not_drawn_even_where_the_rotated_grid_reaches_it() {
        // Yaw 45 degrees: the grid's corner ahead-left reaches 70.7 m north of the ego; a walkway
        // 55..57 m north is inside the grid there, but outside the +-50 m box of the release.
        let ring =
            vec![Point2::new(-1.0, 55.0), Point2::new(1.0, 55.0), Point2::new(1.0, 57.0), Point2::new(-1.0, 57.0)];
        let map = MapGeometry::new("x", vec![MapPolygon { layer: PolygonLayer::Walkway, rings: vec![ring] }], vec![]);
        let frame = GroundPose { yaw: std::f64::consts::FRAC_PI_4, origin: Point2::origin() };
        let settings = LabelSettings { raster: crate::bev::RasterRule::Release, ..LabelSettings::default() };
        assert_eq!(rasterize(&map, &frame, &settings).count(BevClass::Walkway), 0);
        let devkit = crate::bev::devkit::rasterize(&map, &frame, &LabelSettings::default());
        assert!(devkit.count(BevClass::Walkway) > 0, "the devkit clips to the rotated patch instead");
    }

    #[test]
    fn a_box_inside_a_hole_does_not_intersect_the_polygon() {
        let sq = |h: f64| vec![Point2::new(-h, -h), Point2::new(h, -h), Point2::new(h, h), Point2::new(-h, h)];
        let ring = MapPolygon { layer: PolygonLayer::CarparkArea, rings: vec![sq(100.0), sq(80.0)] };
        assert!(!intersects_box(&ring, Point2::new(-50.0, -50.0), Point2::new(50.0, 50.0)));
        assert!(intersects_box(&ring, Point2::new(-50.0, -50.0), Point2::new(85.0, 50.0)));
        let solid = MapPolygon { layer: PolygonLayer::CarparkArea, rings: vec![sq(100.0)] };
        assert!(intersects_box(&solid, Point2::new(-50.0, -50.0), Point2::new(50.0, 50.0)));
    }

    #[test]
    fn dividers_are_rounded_not_truncated() {
        // A divider along ego x at y = 0.2 m: round((0.2 + 50) / 0.5) = 100 (the devkit's
        // truncation also gives 100); at y = 0.4 m: round(100.8) = 101, truncated 100.
        let line =
            |y: f64| MapLine { layer: LineLayer::LaneDivider, points: vec![Point2::new(5.0, y), Point2::new(15.0, y)] };
        let frame = GroundPose { yaw: 0.0, origin: Point2::origin() };
        let settings = LabelSettings { raster: crate::bev::RasterRule::Release, ..LabelSettings::default() };
        let labels = rasterize(&MapGeometry::new("x", vec![], vec![line(0.4)]), &frame, &settings);
        assert!(labels.get(120, 101, BevClass::Divider));
        assert!(labels.get(120, 102, BevClass::Divider), "2 px thick");
        assert!(!labels.get(120, 99, BevClass::Divider));
    }
}
