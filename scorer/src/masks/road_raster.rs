//! M_o from a label raster: each pixel's ground point is looked up in the grid. Used for
//! precomputed labels, whose only form is the raster.

use nalgebra::{Matrix3, Vector3};

use super::{Mask, Region};
use crate::bev::BevLabels;
use crate::geometry::GroundPose;
use crate::geometry::camera::Camera;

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

    // Camera in the BEV frame: centre c, pixel-to-direction matrix m = R K^-1. A singular K
    // (which no calibration record passes: `FrameGeometry` rejects it) sees no ground.
    let to_bev = bev.global_to_local_rotation();
    let origin = Vector3::new(bev.origin.x, bev.origin.y, 0.0);
    let c = to_bev * (camera.to_global.translation.vector - origin);
    let Some(k_inv) = camera.k.try_inverse() else {
        return mask;
    };
    let m: Matrix3<f64> = (to_bev * camera.to_global.rotation.to_rotation_matrix()).into_inner() * k_inv;
    if c.z <= 0.0 {
        return mask;
    }
    let [mx, my, mz] = [0, 1, 2].map(|j| m.column(j).into_owned());
    let inv_res = 1.0 / grid.resolution;
    // q = (c_xy - lo) / res + 0.5 + t d_xy / res, t = -c_z / d_z; cell = floor(q).
    let ox = ((c.x - grid.lo) * inv_res + 0.5) as f32;
    let oy = ((c.y - grid.lo) * inv_res + 0.5) as f32;
    let cz = c.z as f32;
    let ax = mx * inv_res;
    let nf = n as f32;
    let width = camera.width as usize;
    let mut idx = vec![0usize; width];
    for v in v0..v1 {
        let vc = f64::from(v) + 0.5;
        // Direction at u = 0 (pixel centre 0.5) and its change per pixel.
        let d0 = mx * 0.5 + my * vc + mz;
        let (dz0, dzu) = (d0.z as f32, mx.z as f32);
        if dz0 >= 0.0 && dz0 + dzu * (u1 as f32) >= 0.0 {
            continue; // the whole row looks at or above the horizon
        }
        let (dx0, dxu, dy0, dyu) = ((d0.x * inv_res) as f32, ax.x as f32, (d0.y * inv_res) as f32, ax.y as f32);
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
