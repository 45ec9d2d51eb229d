//! Rasterizing map geometry into a sample's BEV label grid.
//!
//! [`rasterize_labels`] follows the settings' [`RasterRule`]: the devkit's cells
//! ([`crate::bev::devkit`], the default), the NRSeg release's ([`crate::bev::local_map`]) or
//! the centre rule implemented here. Under the centre
//! rule a cell belongs to a polygon when its centre lies inside (even-odd rule over the exterior and
//! its holes, exact vertex coordinates, no rounding); a cell belongs to a polyline when its
//! centre lies within half the line width of it. Coordinates here are continuous cell
//! coordinates (cell centres at the integers, see [`BevGrid::continuous`]).

use nalgebra::{Point2, Vector2};

use super::map::{LineLayer, MapGeometry, PolygonLayer};
use super::{BevClass, BevGrid, BevLabels, DrivableSource, LabelSettings, RasterRule};
use crate::geometry::GroundPose;

/// Sets `bit` in every cell of the `rows` x `cols` row-major grid whose centre is inside the
/// polygon `rings` (exterior first, then holes), by scanlines over rows with an active edge
/// list. The first coordinate of a point is the row. Image masks use it too, with pixel
/// centres shifted onto the integers.
///
/// ```
/// use nalgebra::Point2;
/// let mut cells = vec![0u8; 16];
/// // A square from 0.5 to 2.5 on both axes covers the centres 1 and 2.
/// let sq = vec![Point2::new(0.5, 0.5), Point2::new(2.5, 0.5), Point2::new(2.5, 2.5), Point2::new(0.5, 2.5)];
/// pgcm::bev::raster::fill_polygon(&mut cells, 4, 4, &[sq], 1);
/// assert_eq!(cells, [0,0,0,0, 0,1,1,0, 0,1,1,0, 0,0,0,0]);
/// ```
pub fn fill_polygon(cells: &mut [u8], rows: usize, cols: usize, rings: &[Vec<Point2<f64>>], bit: u8) {
    // Edges as (first row, last row, col at first row, dcol per row), for rows r with
    // min(r0, r1) <= r < max(r0, r1) (half-open, so shared vertices count once).
    let mut edges: Vec<(i64, i64, f64, f64)> = Vec::new();
    for ring in rings {
        for (i, &a) in ring.iter().enumerate() {
            let b = ring[(i + 1) % ring.len()];
            if a.x == b.x {
                continue;
            }
            let (p, q) = if a.x < b.x { (a, b) } else { (b, a) };
            let first = p.x.ceil() as i64;
            let last = q.x.ceil() as i64 - 1;
            if last < first || last < 0 || first >= rows as i64 {
                continue;
            }
            let slope = (q.y - p.y) / (q.x - p.x);
            edges.push((first, last, p.y + (first as f64 - p.x) * slope, slope));
        }
    }
    if edges.is_empty() {
        return;
    }
    edges.sort_by_key(|e| e.0);
    let lo = edges[0].0.max(0);
    let hi = edges.iter().map(|e| e.1).max().unwrap_or(-1).min(rows as i64 - 1);
    let mut next = 0;
    let mut active: Vec<(i64, i64, f64, f64)> = Vec::new();
    let mut xs: Vec<f64> = Vec::new();
    for row in lo..=hi {
        while next < edges.len() && edges[next].0 <= row {
            active.push(edges[next]);
            next += 1;
        }
        active.retain(|e| e.1 >= row);
        xs.clear();
        xs.extend(active.iter().map(|e| e.2 + (row - e.0) as f64 * e.3));
        xs.sort_by(f64::total_cmp);
        let line = &mut cells[row as usize * cols..(row as usize + 1) * cols];
        for pair in xs.chunks_exact(2) {
            let c0 = (pair[0].ceil().max(0.0) as usize).min(cols);
            let c1 = (pair[1].ceil().max(0.0) as usize).min(cols);
            for c in &mut line[c0..c1.max(c0)] {
                *c |= bit;
            }
        }
    }
}

/// Sets `bit` in every cell whose centre lies within `width / 2` of the polyline `points`
/// (a capsule around each segment; a single point draws a disc).
pub fn draw_polyline(cells: &mut [u8], size: usize, points: &[Point2<f64>], width: f64, bit: u8) {
    let r = 0.5 * width;
    let r2 = r * r;
    let segments = points.windows(2).map(|w| (w[0], w[1])).chain((points.len() == 1).then(|| (points[0], points[0])));
    for (a, b) in segments {
        let lo = a.inf(&b) - Vector2::repeat(r);
        let hi = a.sup(&b) + Vector2::repeat(r);
        if hi.x < 0.0 || hi.y < 0.0 || lo.x > (size - 1) as f64 || lo.y > (size - 1) as f64 {
            continue;
        }
        let ab = b - a;
        let len2 = ab.norm_squared();
        let (r0, r1) = (lo.x.ceil().max(0.0) as usize, (hi.x.floor() as usize).min(size - 1));
        let (c0, c1) = (lo.y.ceil().max(0.0) as usize, (hi.y.floor() as usize).min(size - 1));
        for row in r0..=r1 {
            for col in c0..=c1 {
                let p = Point2::new(row as f64, col as f64);
                let t = if len2 > 0.0 { ((p - a).dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
                if (a + t * ab - p).norm_squared() <= r2 {
                    cells[row * size + col] |= bit;
                }
            }
        }
    }
}

/// The class a polygon layer draws into, under a drivable definition.
pub(crate) fn polygon_class(layer: PolygonLayer, drivable: DrivableSource) -> Option<BevClass> {
    match (layer, drivable) {
        (PolygonLayer::RoadSegment | PolygonLayer::Lane, DrivableSource::RoadSegmentLane)
        | (PolygonLayer::DrivableArea, DrivableSource::DrivableArea) => Some(BevClass::Drivable),
        (PolygonLayer::RoadSegment | PolygonLayer::Lane | PolygonLayer::DrivableArea, _) => None,
        (PolygonLayer::PedCrossing, _) => Some(BevClass::PedCrossing),
        (PolygonLayer::Walkway, _) => Some(BevClass::Walkway),
        (PolygonLayer::StopLine, _) => Some(BevClass::StopLine),
        (PolygonLayer::CarparkArea, _) => Some(BevClass::Carpark),
    }
}

/// Rasterizes a sample's six label channels from `map` in the BEV frame `frame` (the yaw-only
/// LIDAR_TOP ego pose), by the rule of `settings.raster`: [`crate::bev::devkit::rasterize`],
/// [`crate::bev::local_map::rasterize`] or [`rasterize_centres`].
pub fn rasterize_labels(map: &MapGeometry, frame: &GroundPose, settings: &LabelSettings) -> BevLabels {
    match settings.raster {
        RasterRule::Devkit => super::devkit::rasterize(map, frame, settings),
        RasterRule::Release => super::local_map::rasterize(map, frame, settings),
        RasterRule::Centre => rasterize_centres(map, frame, settings),
    }
}

/// Rasterizes the six label channels by [`RasterRule::Centre`]: a cell is in a polygon when its
/// centre is, in a divider when its centre is within half the divider width.
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::map::{MapGeometry, MapPolygon, PolygonLayer};
/// use pgcm::bev::{BevClass, LabelSettings, RasterRule};
/// use pgcm::geometry::GroundPose;
/// // A 4.5 m square lane centred 10 m north of an ego facing north; its edges lie between
/// // cell centres (which sit at -50 + 0.5 k).
/// let sq = [(-2.25, 7.75), (2.25, 7.75), (2.25, 12.25), (-2.25, 12.25)].map(|(x, y)| Point2::new(x, y));
/// let map = MapGeometry::new("x", vec![MapPolygon { layer: PolygonLayer::Lane, rings: vec![sq.to_vec()] }], vec![]);
/// let frame = GroundPose { yaw: std::f64::consts::FRAC_PI_2, origin: Point2::origin() };
/// let settings = LabelSettings { raster: RasterRule::Centre, ..LabelSettings::default() };
/// let labels = pgcm::bev::raster::rasterize_centres(&map, &frame, &settings);
/// // Centres x in 8.0..=12.0 ahead and y in -2.0..=2.0 across: 9 x 9 cells.
/// assert_eq!(labels.count(BevClass::Drivable), 81);
/// assert!(labels.get(120, 100, BevClass::Drivable)); // 10 m ahead, on the centre line
/// ```
pub fn rasterize_centres(map: &MapGeometry, frame: &GroundPose, settings: &LabelSettings) -> BevLabels {
    let grid: BevGrid = settings.grid;
    let mut labels = BevLabels::empty(grid);
    let reach = grid.reach() + settings.divider_width_cells * grid.resolution;
    let (min, max) = (frame.origin - Vector2::repeat(reach), frame.origin + Vector2::repeat(reach));
    let to_cells = |p: &Point2<f64>| grid.continuous(frame.to_local(*p));
    let size = grid.size;
    let cells = labels.packed_mut();
    let mut rings: Vec<Vec<Point2<f64>>> = Vec::new();
    for poly in map.polygons_near(min, max) {
        let Some(class) = polygon_class(poly.layer, settings.drivable) else {
            continue;
        };
        rings.clear();
        rings.extend(poly.rings.iter().map(|r| r.iter().map(to_cells).collect()));
        fill_polygon(cells, size, size, &rings, class.bit());
    }
    for line in map.lines_near(min, max) {
        debug_assert!(matches!(line.layer, LineLayer::RoadDivider | LineLayer::LaneDivider));
        let pts: Vec<Point2<f64>> = line.points.iter().map(to_cells).collect();
        draw_polyline(cells, size, &pts, settings.divider_width_cells, BevClass::Divider.bit());
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_string(cells: &[u8], size: usize) -> String {
        cells
            .chunks(size)
            .map(|r| r.iter().map(|&b| if b != 0 { '#' } else { '.' }).collect::<String>() + "\n")
            .collect()
    }

    #[test]
    fn a_hole_is_left_empty() {
        let sq =
            |lo: f64, hi: f64| vec![Point2::new(lo, lo), Point2::new(hi, lo), Point2::new(hi, hi), Point2::new(lo, hi)];
        let mut cells = vec![0u8; 36];
        fill_polygon(&mut cells, 6, 6, &[sq(0.5, 4.5), sq(1.5, 3.5)], 1);
        assert_eq!(grid_string(&cells, 6), "......\n.####.\n.#..#.\n.#..#.\n.####.\n......\n");
    }

    #[test]
    fn a_triangle_fills_centres_inside_only() {
        // Right triangle (0,0), (4,0), (0,4) in (row, col): centre (r, c) inside iff r + c < 4
        // (strictly inside or on the half-open edges the scanline rule keeps).
        let tri = vec![Point2::new(-0.01, -0.01), Point2::new(4.0, -0.01), Point2::new(-0.01, 4.0)];
        let mut cells = vec![0u8; 25];
        fill_polygon(&mut cells, 5, 5, &[tri], 1);
        assert_eq!(grid_string(&cells, 5), "####.\n###..\n##...\n#....\n.....\n");
    }

    #[test]
    fn polygons_outside_the_grid_are_clipped() {
        let big = vec![
            Point2::new(-10.0, -10.0),
            Point2::new(10.0, -10.0),
            Point2::new(10.0, 10.0),
            Point2::new(-10.0, 10.0),
        ];
        let mut cells = vec![0u8; 9];
        fill_polygon(&mut cells, 3, 3, &[big], 2);
        assert!(cells.iter().all(|&c| c == 2));
    }

    #[test]
    fn a_two_cell_line_covers_two_cells_across() {
        // A horizontal line along row 2.5 (between rows 2 and 3), width 2: rows 2 and 3 have
        // centres 0.5 away, rows 1 and 4 are 1.5 away.
        let mut cells = vec![0u8; 36];
        draw_polyline(&mut cells, 6, &[Point2::new(2.5, 0.0), Point2::new(2.5, 5.0)], 2.0, 1);
        assert_eq!(grid_string(&cells, 6), "......\n......\n######\n######\n......\n......\n");
    }
}
