//! A sample's road as polygons in its BEV frame: the exact form of the labels that M_o is
//! computed from when the map is available. A raster, however fine, turns every road edge into
//! a staircase, which near the camera is tens of pixels wide; the polygons have no such error.

use nalgebra::{Point2, Vector2};

use super::map::MapGeometry;
use super::raster::polygon_class;
use super::{BevClass, BevGrid, DrivableSource};
use crate::geometry::GroundPose;

/// Polygons (exterior first, then holes; even-odd within a polygon, union across polygons) in
/// the BEV frame, metres, clipped to the label range.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RoadPolygons {
    /// Each polygon's rings.
    pub polygons: Vec<Vec<Vec<Point2<f64>>>>,
}

/// Sutherland-Hodgman clip of a ring against the half-plane `keep(p) >= 0` with the boundary
/// point given by `cut`. Clipping each ring keeps the even-odd parity of every point inside.
fn clip(ring: &[Point2<f64>], keep: impl Fn(Point2<f64>) -> f64) -> Vec<Point2<f64>> {
    let mut out = Vec::with_capacity(ring.len() + 4);
    for (i, &a) in ring.iter().enumerate() {
        let b = ring[(i + 1) % ring.len()];
        let (ka, kb) = (keep(a), keep(b));
        if ka >= 0.0 {
            out.push(a);
        }
        if (ka >= 0.0) != (kb >= 0.0) {
            out.push(a + (b - a) * (ka / (ka - kb)));
        }
    }
    out
}

/// Clips a ring to the square `[lo, hi]²`.
pub(crate) fn clip_square(ring: &[Point2<f64>], lo: f64, hi: f64) -> Vec<Point2<f64>> {
    let r = clip(ring, |p| p.x - lo);
    let r = clip(&r, |p| hi - p.x);
    let r = clip(&r, |p| p.y - lo);
    clip(&r, |p| hi - p.y)
}

impl RoadPolygons {
    /// The polygons of the layers that make up `classes` near `frame`, in its coordinates,
    /// clipped to the nominal label range of `grid` ([`BevGrid::range`]).
    /// Divider lines among the classes become rectangles `line_width_m` wide per segment.
    pub fn from_map(
        map: &MapGeometry,
        frame: &GroundPose,
        grid: &BevGrid,
        classes: &[BevClass],
        drivable: DrivableSource,
        line_width_m: f64,
    ) -> Self {
        let reach = grid.reach() + line_width_m;
        let (min, max) = (frame.origin - Vector2::repeat(reach), frame.origin + Vector2::repeat(reach));
        let (lo, hi) = grid.range();
        let mut polygons = Vec::new();
        let mut push = |rings: Vec<Vec<Point2<f64>>>| {
            let rings: Vec<Vec<Point2<f64>>> =
                rings.iter().map(|r| clip_square(r, lo, hi)).filter(|r| r.len() >= 3).collect();
            if !rings.is_empty() {
                polygons.push(rings);
            }
        };
        for p in map.polygons_near(min, max) {
            let wanted = polygon_class(p.layer, drivable).is_some_and(|c| classes.contains(&c));
            if wanted {
                push(p.rings.iter().map(|r| r.iter().map(|&q| frame.to_local(q)).collect()).collect());
            }
        }
        if classes.contains(&BevClass::Divider) {
            let half = 0.5 * line_width_m;
            for l in map.lines_near(min, max) {
                for w in l.points.windows(2) {
                    let (a, b) = (frame.to_local(w[0]), frame.to_local(w[1]));
                    // The segment's left normal (zero for a degenerate segment), half a width long.
                    let d = (b - a).try_normalize(0.0).unwrap_or_else(Vector2::zeros);
                    let n = Vector2::new(-d.y, d.x) * half;
                    push(vec![vec![a + n, b + n, b - n, a - n]]);
                }
            }
        }
        RoadPolygons { polygons }
    }

    /// Whether `p` is inside any polygon (even-odd within each).
    pub fn contains(&self, p: Point2<f64>) -> bool {
        self.polygons.iter().any(|rings| inside(rings, p))
    }
}

/// Even-odd point-in-polygon over all rings (half-open crossing rule).
pub fn inside(rings: &[Vec<Point2<f64>>], p: Point2<f64>) -> bool {
    let mut odd = false;
    for ring in rings {
        for (i, &a) in ring.iter().enumerate() {
            let b = ring[(i + 1) % ring.len()];
            if (a.y > p.y) != (b.y > p.y) && p.x < a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y) {
                odd = !odd;
            }
        }
    }
    odd
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_keeps_the_inside_and_the_hole() {
        let sq =
            |lo: f64, hi: f64| vec![Point2::new(lo, lo), Point2::new(hi, lo), Point2::new(hi, hi), Point2::new(lo, hi)];
        let rings = vec![clip_square(&sq(-10.0, 10.0), -5.0, 5.0), clip_square(&sq(-1.0, 1.0), -5.0, 5.0)];
        assert!(inside(&rings, Point2::new(4.0, 4.0)));
        assert!(!inside(&rings, Point2::new(0.0, 0.0)));
        assert!(!inside(&rings, Point2::new(6.0, 0.0)));
    }
}
