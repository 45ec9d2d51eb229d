//! M_o from road polygons, exact per pixel: pixel (u, v) is road when the ground point seen
//! through its centre lies inside a road polygon.
//!
//! Instead of testing every pixel, each image row is handled as a whole. The rays of a row span
//! a plane through the camera centre, which meets the ground in a line; a polygon edge crosses
//! that line where its endpoints lie on opposite sides of the plane, and the crossing projects
//! to a column. The inside state is decided once per row (even-odd test of the first visible
//! pixel's ground point) and toggles at each crossing, so the cost is a few operations per
//! polygon vertex and row, and the answer is the per-pixel answer without sampling error.

use nalgebra::{Matrix3, Point2, Point3, Vector3};

use super::{Mask, Region};
use crate::bev::vector::{RoadPolygons, inside};
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;

/// Per camera: a polygon vertex's homogeneous pixel coordinates `q = M⁻¹ (X - C)`.
struct Projected {
    rings: Vec<Vec<Vector3<f64>>>,
    /// The rows y whose plane the polygon can straddle, `[min, max)` of the vertices' `q.y /
    /// q.z` when every vertex is in front of the camera (the side `q.y - y q.z` of a vertex is
    /// positive exactly for y below its `q.y / q.z`); unbounded otherwise.
    rows: (f64, f64),
}

impl Projected {
    fn new(rings: Vec<Vec<Vector3<f64>>>) -> Self {
        let in_front = rings.iter().flatten().all(|q| q.z > 0.0);
        let rows = if in_front {
            rings.iter().flatten().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
                let y = q.y / q.z;
                (lo.min(y), hi.max(y))
            })
        } else {
            (f64::NEG_INFINITY, f64::INFINITY)
        };
        Projected { rings, rows }
    }
}

/// M_o of `camera` for the road `polygons` of the sample whose BEV frame is `bev`.
pub fn road_mask_vector(camera: &Camera, bev: &GroundPose, road: &RoadPolygons, region: Region) -> Mask {
    let mut mask = Mask::empty(camera.width, camera.height);
    let (u0, u1, v0, v1) = region;
    if u0 >= u1 || v0 >= v1 {
        return mask;
    }
    let to_bev = bev.global_to_local_rotation();
    // The camera centre in the BEV frame.
    let c =
        Point3::from(to_bev * (camera.to_global.translation.vector - Vector3::new(bev.origin.x, bev.origin.y, 0.0)));
    if c.z <= 0.0 {
        return mask;
    }
    // m maps continuous pixel coordinates (x, y, 1), pixel centres at +0.5, to ray directions.
    // A singular K (which no calibration record passes: `FrameGeometry` rejects it) sees no
    // ground.
    let Some(k_inv) = camera.k.try_inverse() else {
        return mask;
    };
    let m: Matrix3<f64> = (to_bev * camera.to_global.rotation.to_rotation_matrix()).into_inner() * k_inv;
    let Some(minv) = m.try_inverse() else {
        return mask;
    };
    // Polygons entirely behind the camera cannot be seen (a polygon lies in its vertices' hull).
    let projected: Vec<(&Vec<Vec<Point2<f64>>>, Projected)> = road
        .polygons
        .iter()
        .map(|rings| {
            let p = Projected::new(
                rings.iter().map(|r| r.iter().map(|a| minv * (Point3::new(a.x, a.y, 0.0) - c)).collect()).collect(),
            );
            (rings, p)
        })
        .filter(|(_, p)| p.rings.iter().flatten().any(|q| q.z > 0.0))
        .collect();
    let width = camera.width as usize;
    let (xa_min, xb_max) = (f64::from(u0) + 0.5, f64::from(u1) - 0.5);
    let mut crossings: Vec<f64> = Vec::new();
    for v in v0..v1 {
        let y = f64::from(v) + 0.5;
        // Ray z-component along the row (m's bottom row, `m3j`): dz(x) = dz0 + x * dzx; ground
        // is hit where dz < 0.
        let (dz0, dzx) = (m.m33 + m.m32 * y, m.m31);
        // The visible part of the row as pixel centres [xa, xb] (centres sit at k + 0.5).
        let (mut xa, mut xb) = (xa_min, xb_max);
        if dzx == 0.0 {
            if dz0 >= 0.0 {
                continue;
            }
        } else {
            let xh = -dz0 / dzx; // where the row meets the horizon
            if dzx > 0.0 {
                xb = xb.min((xh - 0.5).ceil() - 0.5); // last centre left of the horizon
            } else {
                xa = xa.max((xh - 0.5).floor() + 1.5); // first centre right of it
            }
        }
        if xa > xb {
            continue;
        }
        let ground = |x: f64| {
            let d = m * Vector3::new(x, y, 1.0);
            let t = -c.z / d.z;
            Point2::new(c.x + t * d.x, c.y + t * d.y)
        };
        let row = &mut mask.data[v as usize * width..(v as usize + 1) * width];
        let pa = ground(xa);
        for (rings, p) in &projected {
            // Every vertex on one side of the row's plane (see `straddles` below), known without
            // looking at them.
            if y < p.rows.0 || y >= p.rows.1 {
                continue;
            }
            crossings.clear();
            let mut straddles = false;
            for ring in &p.rings {
                for (i, &qa) in ring.iter().enumerate() {
                    let qb = ring[(i + 1) % ring.len()];
                    // Side of the row plane: s = q.y - y q.z.
                    let (sa, sb) = (qa.y - y * qa.z, qb.y - y * qb.z);
                    if (sa > 0.0) != (sb > 0.0) {
                        straddles = true;
                        let q = qa + (qb - qa) * (sa / (sa - sb));
                        if q.z > 0.0 {
                            let x = q.x / q.z;
                            if x > xa && x <= xb {
                                crossings.push(x);
                            }
                        }
                    }
                }
            }
            // A polygon with every vertex on one side of the row's plane lies on one side of
            // the row's ground line: nothing of the row is inside it, and the even-odd test
            // (as costly as the loop above) can be skipped.
            if !straddles {
                continue;
            }
            let mut state = inside(rings, pa);
            if !state && crossings.is_empty() {
                continue;
            }
            crossings.sort_by(f64::total_cmp);
            // Walk the row: [start, next crossing) has `state`.
            let mut start = xa;
            for &x in crossings.iter().chain(std::iter::once(&(xb + 1.0))) {
                if state {
                    // Pixel centres in [start, x): columns ceil(start - 0.5) .. ceil(x - 0.5).
                    let c0 = ((start - 0.5).ceil().max(0.0) as usize).min(width);
                    let c1 = ((x - 0.5).ceil().max(0.0) as usize).min(width);
                    for px in &mut row[c0..c1.max(c0)] {
                        *px = 1;
                    }
                }
                state = !state;
                start = x;
            }
        }
    }
    mask
}
