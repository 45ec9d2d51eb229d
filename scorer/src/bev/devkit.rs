//! BEV labels rasterized the way nuscenes-devkit's `NuScenesMapExplorer.get_map_mask` does
//! (`python-sdk/nuscenes/map_expansion/map_api.py`: `_polygon_geom_to_mask`,
//! `_line_geom_to_mask`, `mask_for_polygons`, `mask_for_lines`), which is how every BEV
//! segmentation codebase in the field makes its map labels, so published mIoU figures are
//! measured against these cells (FACTS.md section 2).
//!
//! The devkit clips each geometry to the patch, moves it onto the canvas (canvas pixel `i` sits
//! at canvas coordinate `i`: here the continuous cell coordinates of [`BevGrid::continuous`],
//! the patch being `[0, size]` on both axes) and then
//! - polygons: rounds the vertex coordinates (numpy: half to even) and fills the exterior with
//!   `cv2.fillPoly(mask, exteriors, 1)`, then the holes with `cv2.fillPoly(mask, holes, 0)`,
//!   polygon record by polygon record, one mask per layer;
//! - lines: truncates the coordinates to integers and draws `cv2.polylines(mask, [pts], False,
//!   1, thickness=2)`.
//!
//! The OpenCV rules are reproduced in integer (16.16 fixed-point) arithmetic, as OpenCV does
//! them: `fillPoly` draws every edge as an 8-connected Bresenham line and fills each scanline
//! from the first pixel at or right of the left crossing to the last at or left of the right
//! one (boundary pixels come from the outline); a 2-pixel `polylines` segment is a convex quadrilateral 1 pixel either
//! side of the segment, filled with rounding on both ends of every scanline, plus a radius-1
//! disc (a plus sign) on the vertices. OpenCV's `x` is the canvas column of the devkit mask,
//! which the LSS labels transpose into the grid row (ego x), so here `x` is the grid row and
//! `y` the grid column.
//!
//! Clipping is a per-ring Sutherland-Hodgman clip instead of shapely's intersection. Where one
//! ring leaves and re-enters the patch, that clip joins the pieces with edges that run along the
//! patch border twice; the collinear edges on each border line are replaced by the parts they
//! cover an odd number of times, which is the border of shapely's intersection.

use nalgebra::{Point2, Vector2};

use super::map::{MapGeometry, MapPolygon, PolygonLayer};
use super::raster::polygon_class;
use super::vector::clip_square;
use super::{BevClass, BevGrid, BevLabels, LabelSettings};
use crate::geometry::GroundPose;

/// OpenCV's fixed-point shift (`XY_SHIFT`).
const SHIFT: u32 = 16;
/// One pixel in fixed point (`XY_ONE`).
const ONE: i64 = 1 << SHIFT;
/// Half a pixel in fixed point.
const HALF: i64 = ONE >> 1;

/// Integer canvas point `(x, y)`: OpenCV's `x` and `y` (the grid row and column of the devkit's
/// transposed mask).
pub(super) type Px = (i64, i64);

/// One layer's mask: `size x size` bytes, 0 or 1, stored in the label grid's layout
/// (`x * size + y`), with the bounding box of what was set so that merging it is cheap.
pub(super) struct Canvas {
    size: usize,
    px: Vec<u8>,
    dirty: Option<(usize, usize, usize, usize)>,
}

impl Canvas {
    pub(super) fn new(size: usize) -> Self {
        Canvas { size, px: vec![0; size * size], dirty: None }
    }

    fn inside(&self, x: i64, y: i64) -> bool {
        x >= 0 && y >= 0 && (x as usize) < self.size && (y as usize) < self.size
    }

    fn touch(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) {
        self.dirty = Some(match self.dirty {
            None => (x0, x1, y0, y1),
            Some((a, b, c, d)) => (a.min(x0), b.max(x1), c.min(y0), d.max(y1)),
        });
    }

    /// Sets pixel `(x, y)` to `v` if it is on the canvas.
    fn put(&mut self, x: i64, y: i64, v: u8) {
        if self.inside(x, y) {
            let (x, y) = (x as usize, y as usize);
            self.px[x * self.size + y] = v;
            if v != 0 {
                self.touch(x, x, y, y);
            }
        }
    }

    /// Sets pixels `x0..=x1` of row `y` to `v`, clipped to the canvas.
    fn hline(&mut self, x0: i64, x1: i64, y: i64, v: u8) {
        let n = self.size as i64;
        if y < 0 || y >= n || x1 < 0 || x0 >= n {
            return;
        }
        let (x0, x1, y) = (x0.max(0) as usize, x1.min(n - 1) as usize, y as usize);
        if x1 < x0 {
            return;
        }
        for x in x0..=x1 {
            self.px[x * self.size + y] = v;
        }
        if v != 0 {
            self.touch(x0, x1, y, y);
        }
    }

    /// ORs `bit` into `cells` (the label grid, row-major) at `(y, x)` wherever this canvas is set
    /// at `(x, y)` (a canvas whose OpenCV `x` is the grid column), and clears it.
    pub(super) fn merge_transposed_into(&mut self, cells: &mut [u8], bit: u8) {
        let Some((x0, x1, y0, y1)) = self.dirty.take() else { return };
        let n = self.size;
        for x in x0..=x1 {
            for y in y0..=y1 {
                let p = &mut self.px[x * n + y];
                if *p != 0 {
                    cells[y * n + x] |= bit;
                    *p = 0;
                }
            }
        }
    }

    /// ORs `bit` into `cells` (the label grid) wherever this canvas is set, and clears it.
    fn merge_into(&mut self, cells: &mut [u8], bit: u8) {
        let Some((x0, x1, y0, y1)) = self.dirty.take() else { return };
        for x in x0..=x1 {
            let row = &mut self.px[x * self.size + y0..=x * self.size + y1];
            let out = &mut cells[x * self.size + y0..=x * self.size + y1];
            for (o, p) in out.iter_mut().zip(row.iter_mut()) {
                if *p != 0 {
                    *o |= bit;
                    *p = 0;
                }
            }
        }
    }
}

/// OpenCV's `clipLine` on a `w x h` image: clips the segment `a`-`b` to `[0, w-1] x [0, h-1]`
/// in integer arithmetic; false when it misses the image.
fn clip_line(w: i64, h: i64, a: &mut Px, b: &mut Px) -> bool {
    let (right, bottom) = (w - 1, h - 1);
    let code =
        |p: &Px| i32::from(p.0 < 0) + i32::from(p.0 > right) * 2 + i32::from(p.1 < 0) * 4 + i32::from(p.1 > bottom) * 8;
    let (mut c1, mut c2) = (code(a), code(b));
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 0b1100 != 0 {
            let t = if c1 < 8 { 0 } else { bottom };
            a.0 += (t - a.1) * (b.0 - a.0) / (b.1 - a.1);
            a.1 = t;
            c1 = i32::from(a.0 < 0) + i32::from(a.0 > right) * 2;
        }
        if c2 & 0b1100 != 0 {
            let t = if c2 < 8 { 0 } else { bottom };
            b.0 += (t - b.1) * (b.0 - a.0) / (b.1 - a.1);
            b.1 = t;
            c2 = i32::from(b.0 < 0) + i32::from(b.0 > right) * 2;
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let t = if c1 == 1 { 0 } else { right };
                a.1 += (t - a.0) * (b.1 - a.1) / (b.0 - a.0);
                a.0 = t;
                c1 = 0;
            }
            if c2 != 0 {
                let t = if c2 == 1 { 0 } else { right };
                b.1 += (t - b.0) * (b.1 - a.1) / (b.0 - a.0);
                b.0 = t;
                c2 = 0;
            }
        }
    }
    (c1 | c2) == 0
}

/// An 8-connected line between integer pixels, as OpenCV's `LineIterator` walks it (left to
/// right, one step along the major axis per pixel, a minor step whenever the error term is
/// negative).
fn line8(canvas: &mut Canvas, a: Px, b: Px, v: u8) {
    let (mut a, mut b) = (a, b);
    let n = canvas.size as i64;
    let on_canvas = canvas.inside(a.0, a.1) && canvas.inside(b.0, b.1);
    if !(on_canvas || clip_line(n, n, &mut a, &mut b)) {
        return;
    }
    if b.0 < a.0 {
        std::mem::swap(&mut a, &mut b);
    }
    let dx = b.0 - a.0;
    let dy = (b.1 - a.1).abs();
    let sy = if b.1 < a.1 { -1 } else { 1 };
    let vertical = dy > dx;
    let (major, minor) = if vertical { (dy, dx) } else { (dx, dy) };
    let mut err = major - 2 * minor;
    let (mut x, mut y) = a;
    for _ in 0..=major {
        canvas.put(x, y, v);
        let step_minor = err < 0;
        if step_minor {
            err += 2 * major;
        }
        err -= 2 * minor;
        if vertical {
            y += sy;
            if step_minor {
                x += 1;
            }
        } else {
            x += 1;
            if step_minor {
                y += sy;
            }
        }
    }
}

/// OpenCV's subpixel line (`Line2`) between 16.16 fixed-point points, used for the outline of
/// a thick segment.
fn line_subpixel(canvas: &mut Canvas, a: Px, b: Px, v: u8) {
    let (mut a, mut b) = (a, b);
    let n = (canvas.size as i64) << SHIFT;
    if !clip_line(n, n, &mut a, &mut b) {
        return;
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let x_major = dx.abs() > dy.abs();
    if (x_major && dx < 0) || (!x_major && dy < 0) {
        std::mem::swap(&mut a, &mut b);
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    canvas.put((b.0 + HALF) >> SHIFT, (b.1 + HALF) >> SHIFT, v);
    let (mut x, mut y) = (a.0 + HALF, a.1 + HALF);
    if x_major {
        let y_step = (dy << SHIFT) / (dx | 1);
        x >>= SHIFT;
        for _ in 0..=((b.0 - a.0) >> SHIFT) {
            canvas.put(x, y >> SHIFT, v);
            x += 1;
            y += y_step;
        }
    } else {
        let x_step = (dx << SHIFT) / (dy | 1);
        y >>= SHIFT;
        for _ in 0..=((b.1 - a.1) >> SHIFT) {
            canvas.put(x >> SHIFT, y, v);
            x += x_step;
            y += 1;
        }
    }
}

/// A scanline edge: rows `y0 <= y < y1`, fixed-point `x` at row `y0`, `dx` per row.
#[derive(Clone, Copy)]
struct Edge {
    y0: i64,
    y1: i64,
    x: i64,
    dx: i64,
}

/// The scanline edge of the integer segment `a`-`b` as OpenCV's `CollectPolyEdges` builds it
/// (from the clipped segment when it leaves the canvas); `None` for a horizontal segment.
fn poly_edge(n: i64, a: Px, b: Px) -> Option<Edge> {
    if a.1 == b.1 {
        return None;
    }
    let inside = |p: Px| p.0 >= 0 && p.1 >= 0 && p.0 < n && p.1 < n;
    let (mut ac, mut bc) = ((a.0 << SHIFT, a.1), (b.0 << SHIFT, b.1));
    if !(inside(a) && inside(b)) {
        let (mut t0, mut t1) = (a, b);
        clip_line(n, n, &mut t0, &mut t1);
        ac.0 = t0.0 << SHIFT;
        bc.0 = t1.0 << SHIFT;
        if t0.1 != t1.1 {
            ac.1 = t0.1;
            bc.1 = t1.1;
        }
    }
    let dx = (bc.0 - ac.0) / (bc.1 - ac.1);
    Some(if a.1 < b.1 {
        Edge { y0: a.1, y1: b.1, x: ac.0 + (a.1 - ac.1) * dx, dx }
    } else {
        Edge { y0: b.1, y1: a.1, x: bc.0 + (b.1 - bc.1) * dx, dx }
    })
}

/// The edges of `rings` (canvas coordinates) with their vertices rounded as numpy does (half to
/// even). Edges lying on a patch border line (`x` or `y` equal to 0 or `n`, as the clip puts
/// them) are first replaced by the parts of that line they cover an odd number of times (see
/// the module docs).
fn ring_segments(rings: &[Vec<Point2<f64>>], n: f64) -> Vec<(Px, Px)> {
    let round = |p: Point2<f64>| (p.x.round_ties_even() as i64, p.y.round_ties_even() as i64);
    let on = |v: f64, c: f64| (v - c).abs() < 1e-9;
    let mut segments = Vec::new();
    let mut on_line: [Vec<f64>; 4] = Default::default();
    for r in rings {
        for i in 0..r.len() {
            let (a, b) = (r[if i == 0 { r.len() - 1 } else { i - 1 }], r[i]);
            let line = [(0.0, 0usize), (n, 1)]
                .into_iter()
                .find_map(|(c, k)| (on(a.x, c) && on(b.x, c)).then_some((k, a.y, b.y)))
                .or_else(|| {
                    [(0.0, 2usize), (n, 3)]
                        .into_iter()
                        .find_map(|(c, k)| (on(a.y, c) && on(b.y, c)).then_some((k, a.x, b.x)))
                });
            match line {
                Some((k, s, t)) => on_line[k].extend([s, t]),
                None => segments.push((round(a), round(b))),
            }
        }
    }
    for (k, ends) in on_line.iter_mut().enumerate() {
        ends.sort_by(f64::total_cmp);
        let c = if k % 2 == 0 { 0.0 } else { n };
        for pair in ends.chunks_exact(2).filter(|p| p[0] != p[1]) {
            let (s, t) = if k < 2 {
                (Point2::new(c, pair[0]), Point2::new(c, pair[1]))
            } else {
                (Point2::new(pair[0], c), Point2::new(pair[1], c))
            };
            segments.push((round(s), round(t)));
        }
    }
    segments
}

/// `cv2.fillPoly(mask, rings, v)`: all `segments` (integer edges of the rings, one call: even-odd
/// between them) outlined, then filled scanline by scanline.
pub(super) fn fill_poly(canvas: &mut Canvas, segments: &[(Px, Px)], v: u8) {
    let n = canvas.size as i64;
    for &(a, b) in segments {
        line8(canvas, a, b, v);
    }
    let mut edges: Vec<Edge> = segments.iter().filter_map(|&(a, b)| poly_edge(n, a, b)).collect();
    if edges.len() < 2 {
        return;
    }
    edges.sort_by_key(|e| e.y0);
    let y_end = edges.iter().map(|e| e.y1).max().unwrap_or(0).min(n);
    let mut next = 0;
    let mut active: Vec<Edge> = Vec::new();
    let mut xs: Vec<i64> = Vec::new();
    let mut y = edges[0].y0;
    while y < y_end {
        while next < edges.len() && edges[next].y0 <= y {
            active.push(edges[next]);
            next += 1;
        }
        active.retain(|e| e.y1 > y);
        if y >= 0 {
            xs.clear();
            xs.extend(active.iter().map(|e| e.x + (y - e.y0) * e.dx));
            xs.sort_unstable();
            for pair in xs.chunks_exact(2) {
                canvas.hline((pair[0] + ONE - 1) >> SHIFT, pair[1] >> SHIFT, y, v);
            }
        }
        y += 1;
        if active.is_empty() && next < edges.len() {
            y = y.max(edges[next].y0);
        }
    }
}

/// OpenCV's `FillConvexPoly` for 16.16 fixed-point vertices (outline by subpixel lines, rows
/// from the rounded top to the rounded bottom, both ends of each row rounded).
fn fill_convex(canvas: &mut Canvas, v: &[Px], value: u8) {
    let npts = v.len();
    let mut p0 = v[npts - 1];
    for &p in v {
        line_subpixel(canvas, p0, p, value);
        p0 = p;
    }
    let n = canvas.size as i64;
    let round = |q: i64| (q + HALF) >> SHIFT;
    let mut imin = 0;
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (v[0].0, v[0].0, v[0].1, v[0].1);
    for (i, p) in v.iter().enumerate() {
        if p.1 < ymin {
            ymin = p.1;
            imin = i;
        }
        ymax = ymax.max(p.1);
        xmax = xmax.max(p.0);
        xmin = xmin.min(p.0);
    }
    let (xmin, xmax, ymin, ymax) = (round(xmin), round(xmax), round(ymin), round(ymax));
    if npts < 3 || xmax < 0 || ymax < 0 || xmin >= n || ymin >= n {
        return;
    }
    let ymax = ymax.min(n - 1);
    // (vertex index, walking direction, x, dx, row where the edge ends)
    let mut edge = [(imin, 1, -ONE, 0i64, ymin), (imin, npts - 1, -ONE, 0i64, ymin)];
    let mut left = npts as i64;
    let mut y = ymin;
    loop {
        for e in &mut edge {
            if y >= e.4 {
                let (mut idx0, di) = (e.0, e.1);
                let mut idx = (idx0 + di) % npts;
                loop {
                    let more = left > 0;
                    left -= 1;
                    if !more {
                        break;
                    }
                    let ty = round(v[idx].1);
                    if ty > y {
                        let (xs, xe) = (v[idx0].0, v[idx].0);
                        *e = (idx, di, xs, ((xe - xs) * 2 + (ty - y)) / (2 * (ty - y)), ty);
                        break;
                    }
                    idx0 = idx;
                    idx = (idx + di) % npts;
                }
            }
        }
        if left < 0 {
            break;
        }
        if y >= 0 {
            let (l, r) = if edge[0].2 > edge[1].2 { (edge[1].2, edge[0].2) } else { (edge[0].2, edge[1].2) };
            canvas.hline(round(l), round(r), y, value);
        }
        edge[0].2 += edge[0].3;
        edge[1].2 += edge[1].3;
        y += 1;
        if y > ymax {
            break;
        }
    }
}

/// The pixels of OpenCV's filled circle of radius 1 (`cv2.circle(..., 1, thickness=-1)`): a plus.
fn cap(canvas: &mut Canvas, c: Px, v: u8) {
    canvas.hline(c.0 - 1, c.0 + 1, c.1, v);
    canvas.put(c.0, c.1 - 1, v);
    canvas.put(c.0, c.1 + 1, v);
}

/// `cv2.polylines(mask, [points], False, v, thickness=2)` for integer points.
pub(super) fn polyline2(canvas: &mut Canvas, points: &[Px], v: u8) {
    for (i, w) in points.windows(2).enumerate() {
        let (a, b) = ((w[0].0 << SHIFT, w[0].1 << SHIFT), (w[1].0 << SHIFT, w[1].1 << SHIFT));
        let dx = (w[0].0 - w[1].0) as f64;
        let dy = (w[1].1 - w[0].1) as f64;
        let r2 = dx * dx + dy * dy;
        if r2 > f64::EPSILON {
            let r = ONE as f64 / r2.sqrt();
            let dp = ((dy * r).round_ties_even() as i64, (dx * r).round_ties_even() as i64);
            let quad = [
                (a.0 + dp.0, a.1 + dp.1),
                (a.0 - dp.0, a.1 - dp.1),
                (b.0 - dp.0, b.1 - dp.1),
                (b.0 + dp.0, b.1 + dp.1),
            ];
            fill_convex(canvas, &quad, v);
        }
        if i == 0 {
            cap(canvas, w[0], v);
        }
        cap(canvas, w[1], v);
    }
}

/// Clips a polyline to the square `[0, n]²` (Liang-Barsky per segment), returning the pieces
/// inside, as shapely's intersection with the patch does.
fn clip_polyline(points: &[Point2<f64>], n: f64) -> Vec<Vec<Point2<f64>>> {
    let mut pieces: Vec<Vec<Point2<f64>>> = Vec::new();
    let mut current: Vec<Point2<f64>> = Vec::new();
    let inside = |p: Point2<f64>| (0.0..=n).contains(&p.x) && (0.0..=n).contains(&p.y);
    if points.len() == 1 && inside(points[0]) {
        return vec![points.to_vec()];
    }
    for w in points.windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = b - a;
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        let mut visible = true;
        for (p, q) in [(-d.x, a.x), (d.x, n - a.x), (-d.y, a.y), (d.y, n - a.y)] {
            if p == 0.0 {
                if q < 0.0 {
                    visible = false;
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
        if !visible || t0 > t1 {
            if !current.is_empty() {
                pieces.push(std::mem::take(&mut current));
            }
            continue;
        }
        let (s, e) = (a + d * t0, a + d * t1);
        if current.is_empty() || t0 > 0.0 {
            if !current.is_empty() {
                pieces.push(std::mem::take(&mut current));
            }
            current.push(s);
        }
        current.push(e);
        if t1 < 1.0 {
            pieces.push(std::mem::take(&mut current));
        }
    }
    if !current.is_empty() {
        pieces.push(current);
    }
    pieces
}

/// One polygon record (`mask_for_polygons` after the patch clip): exterior filled with 1, then
/// its holes with 0. A hole the patch border cuts is no hole of the clipped polygon but a notch
/// in its exterior, so it joins the exterior's fill (even-odd leaves it empty, its edges are
/// outlined with 1). `rings` are in canvas coordinates.
fn draw_polygon(canvas: &mut Canvas, rings: &[Vec<Point2<f64>>]) {
    let n = canvas.size as f64;
    let exterior = clip_square(&rings[0], 0.0, n);
    if exterior.len() < 3 {
        return;
    }
    let mut outer = vec![exterior];
    let mut holes = Vec::new();
    for ring in &rings[1..] {
        let cut = ring.iter().any(|p| p.x < 0.0 || p.y < 0.0 || p.x > n || p.y > n);
        let clipped = clip_square(ring, 0.0, n);
        if clipped.len() >= 3 {
            if cut { outer.push(clipped) } else { holes.push(clipped) }
        }
    }
    fill_poly(canvas, &ring_segments(&outer, n), 1);
    if !holes.is_empty() {
        fill_poly(canvas, &ring_segments(&holes, n), 0);
    }
}

/// One line record (`mask_for_lines` after the patch clip); `points` in canvas coordinates.
fn draw_line(canvas: &mut Canvas, points: &[Point2<f64>]) {
    for piece in clip_polyline(points, canvas.size as f64) {
        let px: Vec<Px> = piece.iter().map(|p| (p.x as i64, p.y as i64)).collect();
        polyline2(canvas, &px, 1);
    }
}

/// The polygon layers in the order the devkit draws them (each into its own mask); the release's
/// `get_local_map` draws the same ones in the same order.
pub(crate) const POLYGON_LAYERS: [PolygonLayer; 7] = [
    PolygonLayer::RoadSegment,
    PolygonLayer::Lane,
    PolygonLayer::DrivableArea,
    PolygonLayer::PedCrossing,
    PolygonLayer::Walkway,
    PolygonLayer::StopLine,
    PolygonLayer::CarparkArea,
];

/// Rasterizes a sample's six label channels as `get_map_mask` does for the patch of `grid`
/// around `frame` (patch angle = its yaw, canvas = `grid.size` square), each layer's mask
/// transposed into rows = ego x and OR-ed into its class.
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::map::{MapGeometry, MapPolygon, PolygonLayer};
/// use pgcm::bev::{BevClass, LabelSettings};
/// use pgcm::geometry::GroundPose;
/// // A 4 m square lane 8..12 m ahead, -2..2 m across: its edges pass through cell centres
/// // (which sit at -50 + 0.5 k), and the devkit keeps the boundary pixels: 9 x 9 cells.
/// let sq = [(-2.0, 8.0), (2.0, 8.0), (2.0, 12.0), (-2.0, 12.0)].map(|(x, y)| Point2::new(x, y));
/// let map = MapGeometry::new("x", vec![MapPolygon { layer: PolygonLayer::Lane, rings: vec![sq.to_vec()] }], vec![]);
/// let frame = GroundPose { yaw: std::f64::consts::FRAC_PI_2, origin: Point2::origin() };
/// let labels = pgcm::bev::devkit::rasterize(&map, &frame, &LabelSettings::default());
/// assert_eq!(labels.count(BevClass::Drivable), 81);
/// assert!(labels.get(116, 96, BevClass::Drivable)); // the corner 8 m ahead, 2 m right
/// ```
pub fn rasterize(map: &MapGeometry, frame: &GroundPose, settings: &LabelSettings) -> BevLabels {
    let grid: BevGrid = settings.grid;
    let mut labels = BevLabels::empty(grid);
    let reach = grid.reach() + grid.resolution;
    let (min, max) = (frame.origin - Vector2::repeat(reach), frame.origin + Vector2::repeat(reach));
    let to_canvas = |p: &Point2<f64>| grid.continuous(frame.to_local(*p));
    let mut canvas = Canvas::new(grid.size);
    let polygons: Vec<&MapPolygon> = map.polygons_near(min, max).collect();
    let mut rings: Vec<Vec<Point2<f64>>> = Vec::new();
    for layer in POLYGON_LAYERS {
        let Some(class) = polygon_class(layer, settings.drivable) else { continue };
        for poly in polygons.iter().filter(|p| p.layer == layer) {
            rings.clear();
            rings.extend(poly.rings.iter().map(|r| r.iter().map(to_canvas).collect()));
            draw_polygon(&mut canvas, &rings);
        }
        canvas.merge_into(labels.packed_mut(), class.bit());
    }
    for line in map.lines_near(min, max) {
        let pts: Vec<Point2<f64>> = line.points.iter().map(to_canvas).collect();
        draw_line(&mut canvas, &pts);
    }
    canvas.merge_into(labels.packed_mut(), BevClass::Divider.bit());
    labels
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `cv2.fillPoly` of integer rings.
    fn fill_rings(canvas: &mut Canvas, rings: &[Vec<Px>], v: u8) {
        let rings: Vec<Vec<Point2<f64>>> =
            rings.iter().map(|r| r.iter().map(|&(x, y)| Point2::new(x as f64, y as f64)).collect()).collect();
        fill_poly(canvas, &ring_segments(&rings, canvas.size as f64), v);
    }

    /// The canvas as OpenCV prints it: image row `y`, column `x`.
    fn image(canvas: &Canvas) -> String {
        let n = canvas.size;
        (0..n)
            .map(|y| (0..n).map(|x| if canvas.px[x * n + y] != 0 { '#' } else { '.' }).collect::<String>() + "\n")
            .collect()
    }

    // The expected images are OpenCV 4.11's (opencv-python-headless 4.11.0.86), e.g.
    //   m = np.zeros((10, 10), np.uint8)
    //   cv2.fillPoly(m, [np.array([[1, 1], [8, 2], [3, 6]], np.int32)], 1)

    #[test]
    fn fill_poly_matches_opencv_on_a_triangle() {
        let mut c = Canvas::new(10);
        fill_rings(&mut c, &[vec![(1, 1), (8, 2), (3, 6)]], 1);
        let cv2 = "..........\n.####.....\n.########.\n..######..\n..#####...\n...##.....\n...#......\n..........\n..........\n..........\n";
        assert_eq!(image(&c), cv2);
    }

    #[test]
    fn fill_poly_matches_opencv_on_a_concave_polygon() {
        // cv2.fillPoly(m, [np.array([[2, 1], [10, 3], [9, 10], [5, 6], [1, 9]], np.int32)], 1)
        let mut c = Canvas::new(12);
        fill_rings(&mut c, &[vec![(2, 1), (10, 3), (9, 10), (5, 6), (1, 9)]], 1);
        let cv2 = "............\n..###.......\n..#######...\n..#########.\n..#########.\n.##########.\n\
                   .##########.\n.####.####..\n.###...###..\n.#......##..\n.........#..\n............\n";
        assert_eq!(image(&c), cv2);
    }

    #[test]
    fn a_hole_clears_its_boundary_too() {
        // fillPoly(m, [square 0..7], 1) then fillPoly(m, [square 2..5], 0).
        let sq = |lo: i64, hi: i64| vec![(lo, lo), (hi, lo), (hi, hi), (lo, hi)];
        let mut c = Canvas::new(8);
        fill_rings(&mut c, &[sq(0, 7)], 1);
        fill_rings(&mut c, &[sq(2, 5)], 0);
        assert_eq!(image(&c), "########\n########\n##....##\n##....##\n##....##\n##....##\n########\n########\n");
    }

    #[test]
    fn two_pixel_polylines_match_opencv() {
        // cv2.polylines(m, [np.array([[1, 1], [9, 6], [10, 9]], np.int32)], False, 1, 2)
        let mut c = Canvas::new(12);
        polyline2(&mut c, &[(1, 1), (9, 6), (10, 9)], 1);
        let cv2 = ".##.........\n#####.......\n######......\n..######....\n...######...\n.....######.\n\
                   ......#####.\n........###.\n.........###\n.........###\n..........#.\n............\n";
        assert_eq!(image(&c), cv2);
        // A segment from outside the canvas: cv2.polylines(m, [[[-3, 2], [8, 4]]], False, 1, 2).
        let mut c = Canvas::new(6);
        polyline2(&mut c, &[(-3, 2), (8, 4)], 1);
        assert_eq!(image(&c), "......\n......\n######\n######\n######\n......\n");
    }

    #[test]
    fn border_edges_bridging_two_pieces_are_dropped() {
        // A U whose base lies beyond x = 0: the patch cuts it into two legs, y 1..3 and 5..7.
        // The per-ring clip joins them along x = 0 from y = 3 to y = 5; that bridge is not part
        // of the intersection and must not be drawn.
        let u = [(4.0, 1.0), (-3.0, 1.0), (-3.0, 7.0), (4.0, 7.0), (4.0, 5.0), (-2.0, 5.0), (-2.0, 3.0), (4.0, 3.0)]
            .map(|(x, y)| Point2::new(x, y));
        let mut c = Canvas::new(8);
        draw_polygon(&mut c, &[u.to_vec()]);
        let at = |x: usize, y: usize| c.px[x * 8 + y];
        assert_eq!((at(0, 2), at(0, 4), at(0, 6)), (1, 0, 1));
        assert_eq!((at(1, 4), at(4, 4)), (0, 0));
    }

    #[test]
    fn polylines_are_clipped_into_pieces() {
        let pts = [Point2::new(1.0, 1.0), Point2::new(1.0, 12.0), Point2::new(3.0, 12.0), Point2::new(3.0, 2.0)];
        let pieces = clip_polyline(&pts, 10.0);
        assert_eq!(
            pieces,
            vec![
                vec![Point2::new(1.0, 1.0), Point2::new(1.0, 10.0)],
                vec![Point2::new(3.0, 10.0), Point2::new(3.0, 2.0)]
            ]
        );
    }

    #[test]
    fn a_vertex_on_a_cell_centre_fills_the_cell_the_grid_and_the_splat_assign_it() {
        // The devkit's canvas pixels are the grid's cells: a point the LSS splat sends to cell
        // (r, c) = BevGrid::cell(p) is labelled in that cell when a polygon corner sits on it.
        let grid = BevGrid::default();
        let p = Point2::new(12.5, -3.0);
        let (r, c) = grid.cell(p).unwrap();
        let sq = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].map(|(dx, dy)| p + Vector2::new(dx, dy));
        let map = MapGeometry::new(
            "x",
            vec![MapPolygon { layer: PolygonLayer::PedCrossing, rings: vec![sq.to_vec()] }],
            vec![],
        );
        let frame = GroundPose { yaw: 0.0, origin: Point2::origin() };
        let labels = rasterize(&map, &frame, &LabelSettings::default());
        assert!(labels.get(r, c, BevClass::PedCrossing));
        assert!(!labels.get(r - 1, c, BevClass::PedCrossing));
        assert_eq!(labels.count(BevClass::PedCrossing), 9);
    }
}
