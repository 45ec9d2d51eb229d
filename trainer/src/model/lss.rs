//! Lift and splat: the camera encoder's depth distribution, the frustum of every feature cell
//! and depth bin, its position in the BEV frame, and voxel pooling onto the BEV grid.
//!
//! **Frustum.** Feature cell `(i, j)` of a stride-`d` feature map covers input pixels
//! `[j d, (j + 1) d) x [i d, (i + 1) d)`; it is placed at the centre of that block,
//! `(u, v) = ((j + 1/2) d, (i + 1/2) d)`, in the continuous pixel convention of the scorer
//! (`pgcm::geometry::camera`: pixel `(c, r)` is the square `[c, c + 1) x [r, r + 1)`). LSS's
//! `linspace(0, W - 1, W / d)` puts it up to `d` pixels off; this is the exact centre.
//!
//! **Lift.** A frustum point at depth bin `z` (metres along the optical axis) is
//! `p_cam = K'^-1 [u z, v z, z]`, and in the BEV frame `p = R p_cam + t`.
//!
//! **Splat.** Each point goes to the cell the labels use for it (FACTS.md section 2,
//! `pgcm::bev::BevGrid::cell`): `row = round((p_x - lo) / res)`, `col = round((p_y - lo) / res)`
//! with `round(q) = floor(q + 1/2)`; rows are ego x, columns ego y. Points outside the grid or
//! outside `z_min <= p_z < z_max` are dropped. Features of the points that share a cell are
//! summed (LSS's sum pooling), as a scatter-add (`index_add`) on the flattened index
//! `b X Y + row Y + col`, which is differentiable in the features and deterministic on the CPU.
//!
//! `trainer/tests/lss_reference.rs` checks the whole forward pass, this module included, against
//! a PyTorch implementation of the NRSeg release (`scripts/lss_reference.py`) in float64.

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};

use super::efficientnet::EfficientNet;
use super::{ModelConfig, Up};

/// The depth bins of the lift: `min, min + step, ...` below `max`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthBins {
    /// First bin, metres.
    pub min: f64,
    /// Bins stop below this, metres.
    pub max: f64,
    /// Spacing, metres.
    pub step: f64,
}

impl DepthBins {
    /// LSS (and the NRSeg release): 4 .. 45 m by 1 m, 41 bins.
    pub const LSS: DepthBins = DepthBins { min: 4.0, max: 45.0, step: 1.0 };

    /// The number of bins, `ceil((max - min) / step)` (as `arange(min, max, step)`).
    ///
    /// ```
    /// assert_eq!(nrseg::model::lss::DepthBins::LSS.count(), 41);
    /// ```
    pub fn count(&self) -> i64 {
        if self.step > 0.0 && self.max > self.min {
            ((self.max - self.min) / self.step - 1e-9).ceil() as i64
        } else {
            0
        }
    }

    /// The bin depths, metres.
    pub fn values(&self) -> Vec<f64> {
        (0..self.count()).map(|k| self.min + k as f64 * self.step).collect()
    }
}

/// The splat's grid: the BEV label grid in x, y and one height bin `[z_min, z_max)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VoxelGrid {
    /// The label grid (200 x 200 at 0.5 m, cell `k` centred at `-50 + 0.5 k`).
    pub grid: pgcm::bev::BevGrid,
    /// Lowest kept height, metres.
    pub z_min: f64,
    /// Heights at or above this are dropped, metres.
    pub z_max: f64,
}

impl Default for VoxelGrid {
    /// LSS: x, y in [-50, 50) at 0.5 m, z in [-10, 10).
    fn default() -> Self {
        VoxelGrid { grid: pgcm::bev::BevGrid::default(), z_min: -10.0, z_max: 10.0 }
    }
}

/// The frustum `(u, v, z)` of every feature cell and depth bin, `[D, fH, fW, 3]`.
#[derive(Debug)]
pub struct Frustum {
    uvz: Tensor,
}

impl Frustum {
    /// The frustum of a `(H, W)` input at feature stride `downsample`.
    pub fn new(image_size: (i64, i64), downsample: i64, bins: DepthBins, device: Device) -> Self {
        let (fh, fw) = (image_size.0 / downsample, image_size.1 / downsample);
        let depths = bins.values();
        let d = downsample as f64;
        let mut uvz = Vec::with_capacity(depths.len() * (fh * fw * 3) as usize);
        for &z in &depths {
            for i in 0..fh {
                for j in 0..fw {
                    uvz.extend([(j as f64 + 0.5) * d, (i as f64 + 0.5) * d, z].map(|x| x as f32));
                }
            }
        }
        let uvz = Tensor::from_slice(&uvz).view([depths.len() as i64, fh, fw, 3]).to_device(device);
        Frustum { uvz }
    }

    /// `[D, fH, fW, 3]`.
    pub fn size(&self) -> Vec<i64> {
        self.uvz.size()
    }

    /// The frustum points in the BEV frame, `[B, N, D, fH, fW, 3]`:
    /// `p = R K^-1 [u z, v z, z] + t` for intrinsics `[B, N, 3, 3]`, rotations `[B, N, 3, 3]`
    /// and translations `[B, N, 3]`, in the intrinsics' kind (f32, or f64 for reference checks).
    pub fn points(&self, intrinsics: &Tensor, rotation: &Tensor, translation: &Tensor) -> Tensor {
        let size = self.uvz.size();
        let uvz = self.uvz.to_kind(intrinsics.kind());
        let z = uvz.narrow(3, 2, 1);
        let scaled = Tensor::cat(&[uvz.narrow(3, 0, 2) * &z, z], 3).view([1, 1, -1, 3]);
        let combine = rotation.matmul(&Tensor::linalg_inv(intrinsics));
        let points = scaled.matmul(&combine.transpose(-1, -2)) + translation.unsqueeze(2);
        let [b, n, ..] = <[i64; 3]>::try_from(&intrinsics.size()[..3]).expect("intrinsics are [B, N, 3, 3]");
        points.view([b, n, size[0], size[1], size[2], 3])
    }
}

/// Sum-pools lifted features `[B, N, D, fH, fW, C]` at their BEV-frame points
/// `[B, N, D, fH, fW, 3]` onto the grid: `[B, C, X, Y]` (rows ego x, columns ego y).
pub fn voxel_pool(features: &Tensor, points: &Tensor, voxels: &VoxelGrid) -> Tensor {
    let size = features.size();
    let (batch, channels) = (size[0], size[5]);
    let per_sample: i64 = size[1..5].iter().product();
    let n = voxels.grid.size as i64;
    let x = features.reshape([-1, channels]);
    let p = points.detach().reshape([-1, 3]).to_kind(Kind::Double);
    let q = ((p.narrow(1, 0, 2) - voxels.grid.lo) / voxels.grid.resolution + 0.5).floor().to_kind(Kind::Int64);
    let (row, col, z) = (q.select(1, 0), q.select(1, 1), p.select(1, 2));
    let keep = row
        .ge(0)
        .logical_and(&row.lt(n))
        .logical_and(&col.ge(0))
        .logical_and(&col.lt(n))
        .logical_and(&z.ge(voxels.z_min))
        .logical_and(&z.lt(voxels.z_max));
    let sample = Tensor::arange(batch, (Kind::Int64, x.device())).repeat_interleave_self_int(per_sample, 0, None);
    let flat = sample * (n * n) + row * n + col;
    let kept = keep.nonzero().squeeze_dim(1);
    let pooled = Tensor::zeros([batch * n * n, channels], (x.kind(), x.device())).index_add(
        0,
        &flat.index_select(0, &kept),
        &x.index_select(0, &kept),
    );
    pooled.view([batch, n, n, channels]).permute([0, 3, 1, 2]).contiguous()
}

/// LSS's camera encoder: the EfficientNet trunk, one `Up` block fusing its last reductions, and
/// `depthnet`, a 1x1 convolution to `D + C` channels. The output is the lifted feature volume
/// `softmax(depth logits) ⊗ context`, `[B N, C, D, fH, fW]`.
///
/// ```text
/// stride 8  (release, `up2`):  Up(cat[r3, up(r4), up(r5)])   320 + 112 + 40 -> 512 for B0
/// stride 16 (LSS, `up1`):      Up(cat[r4, up(r5)])           320 + 112      -> 512
/// ```
#[derive(Debug)]
pub struct CamEncoder {
    trunk: EfficientNet,
    up: Up,
    /// The reductions fused, finest first (`[2, 3, 4]` or `[3, 4]`, 0-based).
    reductions: Vec<usize>,
    depthnet: nn::Conv2D,
    depth_bins: i64,
    channels: i64,
}

impl CamEncoder {
    /// Stride 8 fuses reductions 5, 4 and 3 in one block (the NRSeg release's `Up2`, under
    /// `up2`); stride 16 fuses 5 and 4 (LSS's `Up`, under `up1`).
    pub fn new(vs: &nn::Path, config: &ModelConfig) -> Self {
        let trunk = EfficientNet::new(&(vs / "trunk"), config.efficientnet);
        let c = trunk.endpoint_channels().to_vec();
        let (name, reductions) = if config.downsample == 8 { ("up2", vec![2, 3, 4]) } else { ("up1", vec![3, 4]) };
        let up_channels = config.up_channels;
        let up = Up::new(&(vs / name), reductions.iter().map(|&r| c[r]).sum(), up_channels);
        let depth_bins = config.depth.count();
        let depthnet =
            nn::conv2d(vs / "depthnet", up_channels, depth_bins + config.camera_channels, 1, nn::ConvConfig::default());
        CamEncoder { trunk, up, reductions, depthnet, depth_bins, channels: config.camera_channels }
    }
}

/// What the camera encoder yields for a batch of images `[B N, 3, H, W]`.
#[derive(Debug)]
pub struct Lifted {
    /// `depth ⊗ context`, `[B N, C, D, H/d, W/d]`.
    pub features: Tensor,
    /// The image features before `depthnet`, `[B N, up, H/d, W/d]` (the convolutional
    /// perspective head's input).
    pub image: Tensor,
    /// The depth distribution, the softmax over the bins, `[B N, D, H/d, W/d]` (what the LiDAR
    /// depth loss supervises).
    pub depth: Tensor,
    /// The context channels, `[B N, C, H/d, W/d]` (the ERFNet perspective head's input, the
    /// release's `pv_fea`).
    pub context: Tensor,
}

impl CamEncoder {
    /// Images `[B N, 3, H, W]` to the lifted features and what they are made of.
    pub fn lift(&self, xs: &Tensor, train: bool) -> Lifted {
        self.lift_with(xs, train, train)
    }

    /// [`CamEncoder::lift`] with BatchNorm's batch statistics and the trunk's drop-connect
    /// chosen apart.
    pub fn lift_with(&self, xs: &Tensor, batch_stats: bool, drop: bool) -> Lifted {
        let e = self.trunk.endpoints_with(xs, batch_stats, drop);
        let coarse: Vec<&Tensor> = self.reductions[1..].iter().map(|&r| &e[r]).collect();
        let image = self.up.fuse(&e[self.reductions[0]], &coarse, batch_stats);
        let x = image.apply(&self.depthnet);
        let depth = x.narrow(1, 0, self.depth_bins).softmax(1, x.kind());
        let context = x.narrow(1, self.depth_bins, self.channels);
        Lifted { features: depth.unsqueeze(1) * context.unsqueeze(2), image, depth, context }
    }
}

impl ModuleT for CamEncoder {
    /// Images `[B N, 3, H, W]` to lifted features `[B N, C, D, H/d, W/d]`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        self.lift(xs, train).features
    }
}
