//! The reference masks of PGCM (paper, section "Perspective-Geometry Consistency Metric"):
//! M_o, the BEV road labels projected into a camera; M_c, the 3D boxes projected; and
//! M_r = M_o AND NOT M_c.
//!
//! M_o is computed exactly per pixel: the ray through the pixel centre is intersected with the
//! ground plane z = 0 (global frame, where the map lies) and the point is looked up in the
//! labels, so there are no holes or aliasing from splatting cells forward. Pixels whose ray
//! does not reach the ground (above the horizon) or lands outside the label grid are not road.

use glam::{DMat3, DVec2, DVec3};

use crate::bev::raster::fill_polygon;
use crate::bev::{BevClass, BevLabels};
use crate::frame::Box3;
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;

/// A binary image mask, one byte (0 or 1) per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// 0/1 per pixel.
    pub data: Vec<u8>,
}

impl Mask {
    /// An all-zero mask.
    pub fn empty(width: u32, height: u32) -> Self {
        Mask { width, height, data: vec![0; width as usize * height as usize] }
    }

    /// Number of set pixels.
    pub fn count(&self) -> u64 {
        self.data.iter().map(|&b| u64::from(b)).sum()
    }

    /// The mask as a grey image, 255 where set.
    pub fn to_image(&self) -> image::GrayImage {
        image::GrayImage::from_raw(self.width, self.height, self.data.iter().map(|&b| b * 255).collect())
            .expect("mask size")
    }
}

/// Which pixels of the camera image show the real frame; pixels outside (padding) are in no
/// mask. `(u0, u1, v0, v1)`, half-open.
pub type Region = (u32, u32, u32, u32);

/// The three reference masks of one camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraMasks {
    /// Projected road labels.
    pub mo: Mask,
    /// Projected boxes.
    pub mc: Mask,
    /// `M_o AND NOT M_c`.
    pub mr: Mask,
}

/// Settings of the reference masks, recorded with every output.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaskSettings {
    /// BEV classes that count as road in M_o (default: drivable).
    pub road_classes: Vec<BevClass>,
    /// Box corners closer to the image plane than this (metres of depth) are clipped.
    pub near_m: f64,
}

impl Default for MaskSettings {
    fn default() -> Self {
        MaskSettings { road_classes: vec![BevClass::Drivable], near_m: 0.1 }
    }
}

impl MaskSettings {
    /// The label bits of the road classes.
    pub fn road_bits(&self) -> u8 {
        self.road_classes.iter().fold(0, |b, c| b | c.bit())
    }
}

/// M_o: pixel (u, v) is road when the ground point seen through its centre (u + 0.5, v + 0.5)
/// falls in a labelled cell of one of `road_bits`.
///
/// The ray direction in the BEV frame is affine in u along a row, so per pixel the work is one
/// division and a table lookup; out-of-grid and above-horizon pixels index a zero sentinel
/// cell instead of branching.
pub fn road_mask(camera: &Camera, bev: &GroundPose, labels: &BevLabels, road_bits: u8, region: Region) -> Mask {
    let mut mask = Mask::empty(camera.width, camera.height);
    let (u0, u1, v0, v1) = region;
    let grid = labels.grid;
    let n = grid.size;
    let cells = labels.with_sentinel();
    let sentinel = n * n;

    // Camera in the BEV frame: centre c, pixel-to-direction matrix m = R K^-1.
    let to_bev = bev.global_to_local_rotation();
    let origin = DVec3::new(bev.origin.x, bev.origin.y, 0.0);
    let c = to_bev * (camera.to_global.translation - origin);
    let m: DMat3 = to_bev * camera.to_global.rotation * camera.k.inverse();
    if c.z <= 0.0 {
        return mask;
    }
    let inv_res = 1.0 / grid.resolution;
    // q = (c_xy - lo) / res + 0.5 + t d_xy / res, t = -c_z / d_z; cell = floor(q).
    let ox = ((c.x - grid.lo) * inv_res + 0.5) as f32;
    let oy = ((c.y - grid.lo) * inv_res + 0.5) as f32;
    let cz = c.z as f32;
    let ax = m.x_axis * inv_res;
    let nf = n as f32;
    let width = camera.width as usize;
    let mut idx = vec![0usize; width];
    for v in v0..v1 {
        let vc = f64::from(v) + 0.5;
        // Direction at u = 0 (pixel centre 0.5) and its change per pixel.
        let d0 = m.x_axis * 0.5 + m.y_axis * vc + m.z_axis;
        let (dz0, dzu) = (d0.z as f32, m.x_axis.z as f32);
        if dz0 >= 0.0 && dz0 + dzu * (u1 as f32) >= 0.0 {
            continue; // the whole row looks at or above the horizon
        }
        let d0s = DVec2::new(d0.x * inv_res, d0.y * inv_res);
        let (dx0, dxu, dy0, dyu) = (d0s.x as f32, ax.x as f32, d0s.y as f32, ax.y as f32);
        for u in u0..u1 {
            let uf = u as f32;
            let dz = dz0 + dzu * uf;
            let t = -cz / dz;
            let qx = ox + t * (dx0 + dxu * uf);
            let qy = oy + t * (dy0 + dyu * uf);
            let inside = dz < 0.0 && qx >= 0.0 && qx < nf && qy >= 0.0 && qy < nf;
            idx[u as usize] = if inside { qx as usize * n + qy as usize } else { sentinel };
        }
        let row = &mut mask.data[v as usize * width..(v as usize + 1) * width];
        for u in u0 as usize..u1 as usize {
            row[u] = u8::from(cells[idx[u]] & road_bits != 0);
        }
    }
    mask
}

/// M_c: the silhouettes of `boxes`. Each box is clipped against the plane `depth = near`, so a
/// box partly behind the camera still masks what it covers, and the convex hull of its
/// projected vertices (the union of its projected faces) is filled.
pub fn box_mask(camera: &Camera, boxes: &[Box3], near: f64, region: Region) -> Mask {
    let mut mask = Mask::empty(camera.width, camera.height);
    let (u0, u1, v0, v1) = region;
    if u0 >= u1 || v0 >= v1 {
        return mask;
    }
    let to_cam = camera.to_global.inverse();
    let (w, h) = ((u1 - u0) as usize, (v1 - v0) as usize);
    let mut sub = vec![0u8; w * h];
    let mut pts: Vec<DVec3> = Vec::with_capacity(24);
    for b in boxes {
        let corners = b.corners().map(|p| to_cam.apply(p));
        if corners.iter().all(|p| p.z <= near) {
            continue;
        }
        pts.clear();
        pts.extend(corners.iter().filter(|p| p.z > near));
        for (i, j) in BOX_EDGES {
            let (a, bb) = (corners[i], corners[j]);
            if (a.z > near) != (bb.z > near) {
                let t = (near - a.z) / (bb.z - a.z);
                pts.push(a + t * (bb - a));
            }
        }
        // Image points as (row, col) with pixel centres on the integers of the sub-region.
        let projected: Vec<DVec2> = pts
            .iter()
            .map(|p| {
                let q = camera.k * *p;
                DVec2::new(q.y / q.z - 0.5 - f64::from(v0), q.x / q.z - 0.5 - f64::from(u0))
            })
            .collect();
        let hull = convex_hull(projected);
        if hull.len() >= 3 {
            fill_polygon(&mut sub, h, w, &[hull], 1);
        }
    }
    for (r, line) in sub.chunks_exact(w).enumerate() {
        let start = (v0 as usize + r) * camera.width as usize + u0 as usize;
        mask.data[start..start + w].copy_from_slice(line);
    }
    mask
}

/// The 12 edges of a box in the devkit's corner order.
const BOX_EDGES: [(usize, usize); 12] =
    [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)];

/// Andrew's monotone chain; returns the hull counter-clockwise without repeating the start.
fn convex_hull(mut p: Vec<DVec2>) -> Vec<DVec2> {
    p.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let mut hull: Vec<DVec2> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &DVec2>> =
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

/// M_o, M_c and M_r of one camera.
pub fn camera_masks(
    camera: &Camera,
    bev: &GroundPose,
    labels: &BevLabels,
    boxes: &[Box3],
    settings: &MaskSettings,
    region: Region,
) -> CameraMasks {
    let mo = road_mask(camera, bev, labels, settings.road_bits(), region);
    let mc = box_mask(camera, boxes, settings.near_m, region);
    let mr = Mask {
        width: mo.width,
        height: mo.height,
        data: mo.data.iter().zip(&mc.data).map(|(&o, &c)| o & (1 - c)).collect(),
    };
    CameraMasks { mo, mc, mr }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_with_interior_points() {
        let pts = [(0., 0.), (2., 0.), (1., 1.), (2., 2.), (0., 2.), (1., 0.)].map(|(x, y)| DVec2::new(x, y));
        let hull = convex_hull(pts.to_vec());
        assert_eq!(hull, [(0., 0.), (2., 0.), (2., 2.), (0., 2.)].map(|(x, y)| DVec2::new(x, y)));
    }
}
