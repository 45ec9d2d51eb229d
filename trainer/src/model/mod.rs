//! Lift-Splat-Shoot (Philion and Fidler 2020) with BiDPP heads, on `tch`.
//!
//! ```text
//! images [B, N, 3, H, W] --EfficientNet + Up2--> [B N, D + C, H/d, W/d]
//!   depth  = softmax over the D depth bins          (lift: a distribution per pixel)
//!   x      = depth ⊗ context  [B, N, D, H/d, W/d, C]
//!   points = R K'^-1 [u z, v z, z] + t              (each frustum cell in the BEV frame)
//!   F      = voxel pooling of x at points            [B, C, X, Y]   (splat)
//!   F'     = ConvGRU(Align(F'_{t-1}), F)             (streaming, `temporal`; else F' = F)
//!   F_b    = BEV encoder (ResNet-18 trunk + 2 Up)    [B, 4 w, X, Y]
//!   D_m, D_d = BiDPP(F_b)                            [B, 6, X, Y] each (shoot)
//! ```
//!
//! `K'` is the intrinsic matrix of the image as the network sees it (after the world model's
//! geometry and the augmentation, see [`crate::data::augment`]); `R, t` map the camera frame to
//! the BEV frame (the yaw-only LIDAR_TOP ego frame the labels are in). Module by module:
//! [`efficientnet`] (the image trunk), [`lss`] (depth bins, frustum, lift, voxel pooling),
//! [`temporal`] (alignment, overlap, ConvGRU), [`bev_encoder`], and the perspective-view
//! auxiliary head (`pv_head`): [`PvHead`] on the camera features at the feature stride, or the
//! release's ERFNet decoder on the context channels up to the input resolution ([`erfnet`],
//! `pv_decoder`).

pub mod bev_encoder;
pub mod efficientnet;
pub mod erfnet;
pub mod lss;
pub mod pretrained;
pub mod sync_bn;
pub mod temporal;

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::{self, ModuleT};

use crate::heads::{BiDppConfig, BiDppHead, BiDppOutput};
use bev_encoder::{BevEncoder, BevEncoderConfig};
use efficientnet::EfficientNetConfig;
use erfnet::ErfnetHead;
use lss::{CamEncoder, DepthBins, Frustum, VoxelGrid};
pub use sync_bn::{Bn, SyncScope};

/// The perspective head's network (`--pv-head`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PvDecoder {
    /// [`PvHead`]: 3 x 3 conv, BatchNorm, ReLU, 1 x 1 conv on the camera encoder's `Up`
    /// features, at the feature stride (the default).
    #[default]
    Conv,
    /// The release's `conc` + ERFNet `Decoder(6)` on the lifted context channels, up to the
    /// input resolution ([`erfnet`]).
    Erfnet,
}

/// How the ConvGRU's convolutions start (`--gru-init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum GruInit {
    /// Xavier uniform, `±sqrt(6 / (fan_in + fan_out))` (the default).
    #[default]
    Xavier,
    /// mmcv's `kaiming_init` as StreamMapNet's `ConvGRU.init_weights` calls it (the release):
    /// normal, `std = sqrt(2 / fan_out)`, `fan_out` = output channels (1 x 1 kernels).
    Kaiming,
}

fn default_pv_base_channels() -> i64 {
    16
}

/// A model configuration that cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A setting outside what the architecture supports.
    #[error("model setting {name}: {reason}")]
    Setting {
        /// The setting.
        name: &'static str,
        /// Why it is refused.
        reason: String,
    },
    /// A pretrained weight file could not be read.
    #[error("pretrained weights {path}: {reason}")]
    Pretrained {
        /// The file.
        path: std::path::PathBuf,
        /// What went wrong.
        reason: String,
    },
}

/// Named model sizes: the paper's and a small one for tests and CPU runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EncoderPreset {
    /// EfficientNet-B0 (width 1.0, depth 1.0), Up to 512 channels, 64 camera channels, BEV
    /// trunk widths 64/128/256: LSS as released, the paper's configuration.
    B0,
    /// Width 0.25, depth 0.25 (one block per stage), Up to 32 channels, 16 camera channels,
    /// BEV trunk widths 8/16/32, ERFNet perspective widths 4/16/32: trains in seconds per
    /// iteration on a CPU.
    Tiny,
}

/// Most pixels each side of `--image-size` may have.
pub const MAX_IMAGE_SIDE: i64 = 2048;

/// Everything that fixes the network's shape; stored in every checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// The image trunk's width and depth multipliers.
    pub efficientnet: EfficientNetConfig,
    /// Channels of the camera encoder's Up block(s) (LSS: 512).
    pub up_channels: i64,
    /// Context channels `C` lifted per depth bin (LSS: 64).
    pub camera_channels: i64,
    /// Feature stride `d` of the camera features: 8 (the NRSeg release's `Up2`: reductions
    /// 5 + 4 + 3 in one block, the default) or 16 (LSS: reductions 5 + 4).
    pub downsample: i64,
    /// Depth bins of the lift (4..45 m by 1 m: 41 bins).
    pub depth: DepthBins,
    /// The BEV grid and height range of the splat.
    pub voxels: VoxelGrid,
    /// BEV encoder widths.
    pub bev: BevEncoderConfig,
    /// Output classes of each head (6).
    pub classes: i64,
    /// Network input size `(H, W)` (128 x 352 in the paper).
    pub image_size: (i64, i64),
    /// Streaming temporal fusion of the splatted features ([`temporal`]).
    #[serde(default)]
    pub temporal: bool,
    /// The perspective-view auxiliary head.
    #[serde(default)]
    pub pv_head: bool,
    /// The perspective head's network.
    #[serde(default)]
    pub pv_decoder: PvDecoder,
    /// The ERFNet decoder's base width `c` (widths `c`, `4 c`, `8 c`; the release: 16).
    #[serde(default = "default_pv_base_channels")]
    pub pv_base_channels: i64,
    /// How the ConvGRU's convolutions start.
    #[serde(default)]
    pub gru_init: GruInit,
    /// Frozen BatchNorm: in training too, every BatchNorm normalises by its running statistics
    /// and leaves them as they are (detectron2's `FrozenBatchNorm2d`), instead of normalising
    /// by the statistics of the batch (of each rank's share, in a data-parallel run).
    #[serde(default)]
    pub frozen_bn: bool,
}

impl ModelConfig {
    /// A preset at the given input size, with the LSS depth bins and the 200 x 200 grid.
    pub fn preset(preset: EncoderPreset, image_size: (i64, i64)) -> Self {
        let (efficientnet, up_channels, camera_channels, bev, pv_base_channels) = match preset {
            EncoderPreset::B0 => (EfficientNetConfig::B0, 512, 64, BevEncoderConfig { width: 64 }, 16),
            EncoderPreset::Tiny => (
                EfficientNetConfig { width: 0.25, depth: 0.25, ..EfficientNetConfig::B0 },
                32,
                16,
                BevEncoderConfig { width: 8 },
                4,
            ),
        };
        ModelConfig {
            efficientnet,
            up_channels,
            camera_channels,
            downsample: 8,
            depth: DepthBins::LSS,
            voxels: VoxelGrid::default(),
            bev,
            classes: pgcm::bev::BevClass::ALL.len() as i64,
            image_size,
            temporal: false,
            pv_head: false,
            pv_decoder: PvDecoder::Conv,
            pv_base_channels,
            gru_init: GruInit::Xavier,
            frozen_bn: false,
        }
    }

    /// The stride of the perspective head's logits against the input: the feature stride for
    /// the convolutional head, 1 for the ERFNet decoder (it upsamples by 8, so it needs
    /// stride 8).
    pub fn pv_output_stride(&self) -> i64 {
        match self.pv_decoder {
            PvDecoder::Conv => self.downsample,
            PvDecoder::Erfnet => 1,
        }
    }

    /// Checks the settings the layers cannot adapt to, and bounds the image size
    /// ([`MAX_IMAGE_SIDE`]).
    pub fn validate(&self) -> Result<(), ModelError> {
        let (h, w) = self.image_size;
        if ![8, 16].contains(&self.downsample) {
            return Err(ModelError::Setting {
                name: "downsample",
                reason: format!("{} (expected 8 or 16)", self.downsample),
            });
        }
        if h.max(w) > MAX_IMAGE_SIDE {
            return Err(ModelError::Setting {
                name: "image_size",
                reason: format!(
                    "{h}x{w}: each side at most {MAX_IMAGE_SIDE} pixels (the paper trains at 256x704; 32000x32000 \
                     asked for tens of gigabytes per frame)"
                ),
            });
        }
        if h % 32 != 0 || w % 32 != 0 || h <= 0 || w <= 0 {
            return Err(ModelError::Setting {
                name: "image_size",
                reason: format!("{h}x{w}: both sides must be positive multiples of 32 (the trunk's stride)"),
            });
        }
        if self.depth.count() == 0 {
            return Err(ModelError::Setting { name: "depth", reason: format!("{:?} has no bins", self.depth) });
        }
        if self.pv_head && self.pv_decoder == PvDecoder::Erfnet && self.downsample != 8 {
            return Err(ModelError::Setting {
                name: "pv_decoder",
                reason: format!(
                    "the ERFNet decoder upsamples by 8 to the input resolution: it needs stride 8, not {}",
                    self.downsample
                ),
            });
        }
        if self.pv_base_channels <= 0 {
            return Err(ModelError::Setting {
                name: "pv_base_channels",
                reason: format!("{} (must be positive)", self.pv_base_channels),
            });
        }
        self.check_sizes()
    }

    /// Bounds on every size a checkpoint's settings give the network, so that a hand-edited one
    /// is refused before its variables are allocated (a depth step of 1e-9 asked for 164 GB).
    fn check_sizes(&self) -> Result<(), ModelError> {
        let bad = |name: &'static str, reason: String| Err(ModelError::Setting { name, reason });
        for (name, v, max) in [
            ("up_channels", self.up_channels, MAX_CHANNELS),
            ("camera_channels", self.camera_channels, MAX_CHANNELS),
            ("bev.width", self.bev.width, MAX_CHANNELS / 4),
            ("pv_base_channels", self.pv_base_channels, MAX_CHANNELS / 8),
            ("classes", self.classes, MAX_CLASSES),
        ] {
            if !(1..=max).contains(&v) {
                return bad(name, format!("{v} (1 to {max})"));
            }
        }
        let e = &self.efficientnet;
        for (name, v) in [("efficientnet.width", e.width), ("efficientnet.depth", e.depth)] {
            if !(v > 0.0 && v <= MAX_MULTIPLIER) {
                return bad(name, format!("{v} (more than 0, at most {MAX_MULTIPLIER}; B0 is 1)"));
            }
        }
        if !(0.0..1.0).contains(&e.drop_connect) {
            return bad("efficientnet.drop_connect", format!("{} (0 to under 1)", e.drop_connect));
        }
        let d = &self.depth;
        let bins = d.count();
        if !(d.min.is_finite() && d.min >= 0.0 && bins <= MAX_DEPTH_BINS) {
            return bad(
                "depth",
                format!("{d:?}: {bins} bins from {} m (at most {MAX_DEPTH_BINS}, from 0 m on)", d.min),
            );
        }
        let (lo, hi) = (self.voxels.z_min, self.voxels.z_max);
        if !(lo.is_finite() && hi.is_finite() && lo < hi && lo.abs().max(hi.abs()) <= MAX_HEIGHT_M) {
            return bad("voxels", format!("heights {lo} to {hi} m (a range within ±{MAX_HEIGHT_M} m)"));
        }
        Ok(())
    }
}

/// Most channels of any layer a model's settings may ask for (LSS's widest is 512).
pub const MAX_CHANNELS: i64 = 4096;
/// Most output classes per head (NRSeg: 6).
pub const MAX_CLASSES: i64 = 256;
/// Largest EfficientNet width or depth multiplier (B7 is 2.0 and 3.1).
pub const MAX_MULTIPLIER: f64 = 8.0;
/// Most depth bins of the lift (LSS: 41).
pub const MAX_DEPTH_BINS: i64 = 1024;
/// Largest height of the splat's range, metres (LSS: ±10).
pub const MAX_HEIGHT_M: f64 = 100.0;

/// One batch of camera inputs, all on the model's device, `N` cameras per sample.
#[derive(Debug)]
pub struct CameraBatch {
    /// Normalised images `[B, N, 3, H, W]`, f32.
    pub images: Tensor,
    /// Intrinsics of the images as given, `[B, N, 3, 3]` (any invertible 2D affine of a pinhole
    /// matrix: flips and rotations included).
    pub intrinsics: Tensor,
    /// Camera-to-BEV rotations `[B, N, 3, 3]`.
    pub rotation: Tensor,
    /// Camera-to-BEV translations `[B, N, 3]`, metres.
    pub translation: Tensor,
}

impl CameraBatch {
    /// The batch size `B`.
    pub fn len(&self) -> i64 {
        self.images.size()[0]
    }

    /// Whether the batch holds no sample.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Two batches as one (`self` first), for a single forward pass.
    pub fn cat(&self, other: &CameraBatch) -> CameraBatch {
        CameraBatch {
            images: Tensor::cat(&[&self.images, &other.images], 0),
            intrinsics: Tensor::cat(&[&self.intrinsics, &other.intrinsics], 0),
            rotation: Tensor::cat(&[&self.rotation, &other.rotation], 0),
            translation: Tensor::cat(&[&self.translation, &other.translation], 0),
        }
    }
}

/// The perspective-view auxiliary head: `P_v` logits per camera from the camera encoder's
/// features (3 x 3 conv, BatchNorm, ReLU, 1 x 1 conv to the classes), at the feature stride.
#[derive(Debug)]
pub struct PvHead {
    conv: nn::Conv2D,
    bn: Bn,
    out: nn::Conv2D,
}

impl PvHead {
    /// The head under `vs` (`conv`, `bn`, `out`).
    pub fn new(vs: &nn::Path, in_channels: i64, classes: i64) -> Self {
        let c3 = nn::ConvConfig { padding: 1, bias: false, ..Default::default() };
        PvHead {
            conv: nn::conv2d(vs / "conv", in_channels, in_channels, 3, c3),
            bn: batch_norm(&(vs / "bn"), in_channels, BnInit::One),
            out: nn::conv2d(vs / "out", in_channels, classes, 1, nn::ConvConfig::default()),
        }
    }
}

impl ModuleT for PvHead {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        xs.apply(&self.conv).apply_t(&self.bn, train).relu().apply(&self.out)
    }
}

/// Everything one forward pass yields.
#[derive(Debug)]
pub struct LssOutput {
    /// `D_m`, `D_d`.
    pub heads: BiDppOutput,
    /// `F_b^t`, the splatted features `[B, C, X, Y]`.
    pub splat: Tensor,
    /// `F_b^t'`, the fused features (streaming models only).
    pub fused: Option<Tensor>,
    /// `P_v` logits `[B, N, classes, H/s, W/s]`, `s` = [`ModelConfig::pv_output_stride`]
    /// (with the perspective head only).
    pub pv_logits: Option<Tensor>,
    /// The camera encoder's depth distribution `[B, N, D, H/d, W/d]` (the softmax over the bins).
    pub depth: Tensor,
}

/// The perspective head of a model.
#[derive(Debug)]
enum PvBranch {
    Conv(PvHead),
    Erfnet(ErfnetHead),
}

/// The whole network: camera encoder, lift-splat, temporal fusion, BEV encoder, the BiDPP heads
/// and the perspective head.
#[derive(Debug)]
pub struct Lss {
    config: ModelConfig,
    camera: CamEncoder,
    frustum: Frustum,
    fusion: Option<temporal::ConvGru>,
    bev: BevEncoder,
    heads: BiDppHead,
    pv: Option<PvBranch>,
}

impl Lss {
    /// Builds the network under `vs` (`camencode.*`, `temporal.*`, `bevencode.*`, `bidpp.*`,
    /// `pvhead.*`).
    pub fn new(vs: &nn::Path, config: &ModelConfig) -> Result<Self, ModelError> {
        config.validate()?;
        let camera = CamEncoder::new(&(vs / "camencode"), config);
        let frustum = Frustum::new(config.image_size, config.downsample, config.depth, vs.device());
        let bev = BevEncoder::new(&(vs / "bevencode"), config.camera_channels, config.bev);
        let heads = BiDppHead::new(
            &(vs / "bidpp"),
            BiDppConfig {
                in_channels: bev.out_channels(),
                classes: config.classes,
                hidden_channels: Some(bev.head_hidden_channels()),
            },
        );
        let fusion = config
            .temporal
            .then(|| temporal::ConvGru::with_init(&(vs / "temporal"), config.camera_channels, config.gru_init));
        let pv = config.pv_head.then(|| match config.pv_decoder {
            PvDecoder::Conv => PvBranch::Conv(PvHead::new(&(vs / "pvhead"), config.up_channels, config.classes)),
            PvDecoder::Erfnet => PvBranch::Erfnet(ErfnetHead::new(
                &(vs / "pvhead"),
                config.camera_channels,
                config.pv_base_channels,
                config.classes,
            )),
        });
        Ok(Lss { config: config.clone(), camera, frustum, fusion, bev, heads, pv })
    }

    /// The configuration the network was built from.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The splatted camera features `[B, C, X, Y]` (before the BEV encoder).
    pub fn splat(&self, batch: &CameraBatch, train: bool) -> Tensor {
        self.splat_and_camera_features(batch, train).0
    }

    /// Whether BatchNorm normalises by the batch in a pass with `train`: not when frozen
    /// ([`ModelConfig::frozen_bn`]).
    fn batch_stats(&self, train: bool) -> bool {
        train && !self.config.frozen_bn
    }

    /// The splat and what the camera encoder made it from.
    fn splat_and_camera_features(&self, batch: &CameraBatch, train: bool) -> (Tensor, lss::Lifted) {
        let [b, n, c, h, w] = <[i64; 5]>::try_from(batch.images.size()).expect("images are [B, N, 3, H, W]");
        let lifted = self.camera.lift_with(&batch.images.view([b * n, c, h, w]), self.batch_stats(train), train);
        let points = self.frustum.points(&batch.intrinsics, &batch.rotation, &batch.translation);
        let [d, fh, fw, _] = <[i64; 4]>::try_from(self.frustum.size()).expect("frustum is [D, fH, fW, 3]");
        let channels = self.config.camera_channels;
        let features = lifted.features.view([b, n, channels, d, fh, fw]).permute([0, 1, 3, 4, 5, 2]);
        (lss::voxel_pool(&features, &points, &self.config.voxels), lifted)
    }

    /// Both heads' logits for a batch: `D_m`, `D_d`, each `[B, classes, X, Y]` (a streaming
    /// model fuses each splat with itself, as at the first frame of a scene).
    pub fn forward(&self, batch: &CameraBatch, train: bool) -> BiDppOutput {
        self.forward_full(batch, None, train).heads
    }

    /// The full forward pass; `history` is the aligned state of the batch's streams (`None`: a
    /// reset for every sample). Only a streaming model uses it.
    pub fn forward_full(&self, batch: &CameraBatch, history: Option<&temporal::History>, train: bool) -> LssOutput {
        let (splat, lifted) = self.splat_and_camera_features(batch, train);
        let fused = self.fusion.as_ref().map(|gru| match history {
            Some(h) => gru.step(&h.state_for(&splat), &splat),
            None => gru.first(&splat),
        });
        let batch_stats = self.batch_stats(train);
        let features = self.bev.forward_t(fused.as_ref().unwrap_or(&splat), batch_stats);
        let heads = self.heads.heads(&features, batch_stats);
        let (b, n) = (batch.images.size()[0], batch.images.size()[1]);
        let pv_logits = self.pv.as_ref().map(|pv| {
            let logits = match pv {
                PvBranch::Conv(head) => head.forward_t(&lifted.image, batch_stats),
                PvBranch::Erfnet(head) => head.forward_t(&lifted.context, batch_stats),
            };
            let s = logits.size();
            logits.view([b, n, s[1], s[2], s[3]])
        });
        let s = lifted.depth.size();
        let depth = lifted.depth.view([b, n, s[1], s[2], s[3]]);
        LssOutput { heads, splat, fused, pv_logits, depth }
    }
}

/// `conv(3 x 3, no bias) -> BatchNorm -> ReLU` twice, after upsampling coarser maps to a fine
/// map's size and concatenating `[fine, coarse...]`: LSS's `Up` block (one coarse map, the
/// camera and the BEV encoder) and the NRSeg release's `Up2` (two: reductions 4 and 5 onto 3).
#[derive(Debug)]
pub(crate) struct Up {
    conv1: nn::Conv2D,
    bn1: Bn,
    conv2: nn::Conv2D,
    bn2: Bn,
}

impl Up {
    /// Names follow LSS: `conv.0` / `conv.1` / `conv.3` / `conv.4`.
    pub(crate) fn new(vs: &nn::Path, in_channels: i64, out_channels: i64) -> Self {
        let conv = nn::ConvConfig { padding: 1, bias: false, ..Default::default() };
        let vs = vs / "conv";
        Up {
            conv1: nn::conv2d(&vs / "0", in_channels, out_channels, 3, conv),
            bn1: batch_norm(&(&vs / "1"), out_channels, BnInit::One),
            conv2: nn::conv2d(&vs / "3", out_channels, out_channels, 3, conv),
            bn2: batch_norm(&(&vs / "4"), out_channels, BnInit::One),
        }
    }

    /// `x1` (coarse) is upsampled bilinearly (align_corners = true, as LSS) to `x2`'s size.
    pub(crate) fn forward_t(&self, x1: &Tensor, x2: &Tensor, train: bool) -> Tensor {
        self.fuse(x2, &[x1], train)
    }

    /// Each `coarse` map upsampled bilinearly (align_corners = true) to `fine`'s size, then
    /// `cat([fine, coarse...])` through the two convolutions.
    pub(crate) fn fuse(&self, fine: &Tensor, coarse: &[&Tensor], train: bool) -> Tensor {
        let size = fine.size();
        let mut maps = vec![fine.shallow_clone()];
        maps.extend(coarse.iter().map(|c| c.upsample_bilinear2d([size[2], size[3]], true, None, None)));
        Tensor::cat(&maps, 1)
            .apply(&self.conv1)
            .apply_t(&self.bn1, train)
            .relu()
            .apply(&self.conv2)
            .apply_t(&self.bn2, train)
            .relu()
    }
}

/// How a BatchNorm's scale starts.
#[derive(Debug, Clone, Copy)]
pub(crate) enum BnInit {
    /// `γ = 1`, the PyTorch default (tch's default is uniform in [0, 1]).
    One,
    /// `γ = 0`: the last BatchNorm of a residual block (torchvision's `zero_init_residual`,
    /// which LSS's BEV trunk uses), so every block starts as the identity.
    Zero,
}

/// A 2D BatchNorm with PyTorch's defaults (momentum 0.1, eps 1e-5, `β = 0`).
pub(crate) fn batch_norm(vs: &nn::Path, channels: i64, init: BnInit) -> Bn {
    batch_norm_with(vs, channels, init, 0.1, 1e-5)
}

/// A 2D BatchNorm with the given running-average momentum and epsilon.
pub(crate) fn batch_norm_with(vs: &nn::Path, channels: i64, init: BnInit, momentum: f64, eps: f64) -> Bn {
    let gamma = match init {
        BnInit::One => 1.0,
        BnInit::Zero => 0.0,
    };
    let config = nn::BatchNormConfig { ws_init: nn::Init::Const(gamma), momentum, eps, ..Default::default() };
    Bn::new(nn::batch_norm2d(vs, channels, config), momentum, eps)
}

/// ImageNet normalisation of an RGB image in `[0, 1]`: `(x - mean) / std` per channel, the
/// statistics EfficientNet's pretrained weights expect.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`IMAGENET_MEAN`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The number of elements of a variable store's variables, for reports.
pub fn parameter_count(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables().iter().map(Tensor::numel).sum::<usize>() as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    type Edit = fn(&mut ModelConfig);

    #[test]
    fn presets_pass_and_sizes_a_hand_edited_checkpoint_could_give_are_refused() {
        for preset in [EncoderPreset::B0, EncoderPreset::Tiny] {
            ModelConfig::preset(preset, (128, 352)).validate().unwrap();
        }
        let base = ModelConfig::preset(EncoderPreset::Tiny, (128, 352));
        let edits: [(&str, Edit); 8] = [
            ("depth", |m| m.depth.step = 1e-9),
            ("up_channels", |m| m.up_channels = 10_000_000),
            ("camera_channels", |m| m.camera_channels = 0),
            ("bev.width", |m| m.bev.width = 1_000_000),
            ("efficientnet.width", |m| m.efficientnet.width = 1e6),
            ("efficientnet.depth", |m| m.efficientnet.depth = -1.0),
            ("voxels", |m| (m.voxels.z_min, m.voxels.z_max) = (10.0, -10.0)),
            ("pv_base_channels", |m| m.pv_base_channels = 1_000_000),
        ];
        for (name, edit) in edits {
            let mut m = base.clone();
            edit(&mut m);
            match m.validate() {
                Err(ModelError::Setting { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{name}: {other:?}"),
            }
        }
    }
}
