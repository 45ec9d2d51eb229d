//! M_c: the 3D boxes projected into a camera.

use nalgebra::{Point2, Point3};

use super::{Mask, Region};
use crate::bev::raster::fill_polygon;
use crate::frame::Box3;
use crate::geometry::camera::Camera;

/// M_c: the silhouettes of `boxes`. Each box is clipped against the plane `depth = near`, so a
/// box partly behind the camera still masks what it covers, and the convex hull of its
/// projected vertices (the union of its projected faces) is filled.
pub fn box_mask(camera: &Camera, boxes: &[Box3], near: f64, region: Region) -> Mask {
    let (u0, u1, v0, v1) = region;
    if u0 >= u1 || v0 >= v1 {
        return Mask::empty(camera.width, camera.height);
    }
    let (w, h) = ((u1 - u0) as usize, (v1 - v0) as usize);
    let mut sub = vec![0u8; w * h];
    for b in boxes {
        // Image points as (row, col) with pixel centres on the integers of the sub-region.
        let projected: Vec<Point2<f64>> = projected_outline(camera, b, near)
            .iter()
            .map(|p| Point2::new(p.y - 0.5 - f64::from(v0), p.x - 0.5 - f64::from(u0)))
            .collect();
        let hull = convex_hull(projected);
        if hull.len() >= 3 {
            fill_polygon(&mut sub, h, w, &[hull], 1);
        }
    }
    // The usual region is the whole image: the filled buffer is the mask (no second 1.4 MB
    // buffer and copy per camera at 1600x900).
    if (u0, v0, u1, v1) == (0, 0, camera.width, camera.height) {
        return Mask { width: camera.width, height: camera.height, data: sub };
    }
    let mut mask = Mask::empty(camera.width, camera.height);
    for (r, line) in sub.chunks_exact(w).enumerate() {
        let start = (v0 as usize + r) * camera.width as usize + u0 as usize;
        mask.data[start..start + w].copy_from_slice(line);
    }
    mask
}

/// The image points (continuous pixel coordinates, x = column) of `b`'s corners in front of
/// the plane `depth = near` and of its edges' crossings of that plane: the projection of the box
/// clipped at the near plane is their convex hull. Empty when the whole box is behind it.
pub fn projected_outline(camera: &Camera, b: &Box3, near: f64) -> Vec<Point2<f64>> {
    let to_cam = camera.to_global.inverse();
    let corners = b.corners().map(|p| to_cam * p);
    if corners.iter().all(|p| p.z <= near) {
        return Vec::new();
    }
    let mut pts: Vec<Point3<f64>> = corners.iter().filter(|p| p.z > near).copied().collect();
    for (i, j) in BOX_EDGES {
        let (a, bb) = (corners[i], corners[j]);
        if (a.z > near) != (bb.z > near) {
            let t = (near - a.z) / (bb.z - a.z);
            pts.push(a + (bb - a) * t);
        }
    }
    pts.iter()
        .map(|p| {
            let q = camera.k * p.coords;
            Point2::new(q.x / q.z, q.y / q.z)
        })
        .collect()
}

/// The 12 edges of a box in the devkit's corner order.
const BOX_EDGES: [(usize, usize); 12] =
    [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)];

/// Andrew's monotone chain; returns the hull counter-clockwise without repeating the start.
fn convex_hull(mut p: Vec<Point2<f64>>) -> Vec<Point2<f64>> {
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: Point2<f64>, a: Point2<f64>, b: Point2<f64>| (a - o).perp(&(b - o));
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Point2<f64>>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_with_interior_points() {
        let pts = [(0., 0.), (2., 0.), (1., 1.), (2., 2.), (0., 2.), (1., 0.)].map(|(x, y)| Point2::new(x, y));
        let hull = convex_hull(pts.to_vec());
        assert_eq!(hull, [(0., 0.), (2., 0.), (2., 2.), (0., 2.)].map(|(x, y)| Point2::new(x, y)));
    }
}
