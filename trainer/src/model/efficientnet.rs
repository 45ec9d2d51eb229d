//! EfficientNet (Tan and Le 2019) as LSS's image trunk: a stem and MBConv blocks with squeeze
//! and excitation, scaled by a width and a depth multiplier (B0 = 1.0 / 1.0).
//!
//! Variable names follow `efficientnet_pytorch` (the package LSS builds on): `_conv_stem`,
//! `_bn0`, `_blocks.<i>._expand_conv`, `._bn0`, `._depthwise_conv`, `._bn1`, `._se_reduce`,
//! `._se_expand`, `._project_conv`, `._bn2`. A `state_dict` of that package saved as
//! safetensors therefore loads by name (see [`crate::model::pretrained`]); its `_conv_head`,
//! `_bn1`, `_fc` and `num_batches_tracked` entries are reported as unused.
//!
//! **Padding.** The package pads like TensorFlow's "same": a stride-2 `k x k` convolution of an
//! even-sized input pads `k - 2` in total, `(k - 2) / 2` before and the rest after (0 / 1 for
//! `k = 3`, 1 / 2 for `k = 5`), stride 1 pads `k / 2` on both sides. This trunk does the same
//! ([`same_padding`]); [`crate::model::ModelConfig::validate`] requires input sides that are
//! multiples of 32, so every stride-2 input is even and the package's static padding for its
//! 224 x 224 `image_size` is the padding of our inputs too. Loaded ImageNet weights therefore
//! see the pixels they were trained on.
//!
//! **Drop-connect.** In training, the residual branch of block `i` of `n` is dropped per sample
//! with probability `p_i = p i / n` (`p = 0.2` for B0) and rescaled by `1 / (1 - p_i)`
//! (`efficientnet_pytorch.utils.drop_connect`); evaluation is deterministic. The trainer seeds
//! libtorch's generator per iteration (and per rank of a data-parallel run), so a resumed run
//! draws the same masks. A frozen-BatchNorm model ([`crate::model::ModelConfig::frozen_bn`])
//! keeps drop-connect in training ([`EfficientNet::endpoints_with`]).
//!
//! Per block (`x` in, `e` the expansion ratio):
//!
//! ```text
//! h = SiLU(BN(conv1x1(x)))          (only if e != 1: expand to e * c_in channels)
//! h = SiLU(BN(dwconv_kxk,s(h)))     (depthwise)
//! h = h * sigmoid(conv1x1(SiLU(conv1x1(avgpool(h)))))   (squeeze to max(1, c_in / 4))
//! y = BN(conv1x1(h))                (project to c_out)
//! y = drop_connect(y, p_i) + x       (if s = 1 and c_in = c_out)
//! ```

use crate::model::Bn;
use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn;

use super::{BnInit, batch_norm_with};

/// EfficientNet's BatchNorm momentum (1 - 0.99) and epsilon.
const BN_MOMENTUM: f64 = 0.01;
const BN_EPS: f64 = 1e-3;

/// One stage of B0: (expansion, kernel, stride, input channels, output channels, repeats).
const B0_STAGES: [(i64, i64, i64, i64, i64, i64); 7] = [
    (1, 3, 1, 32, 16, 1),
    (6, 3, 2, 16, 24, 2),
    (6, 5, 2, 24, 40, 2),
    (6, 3, 2, 40, 80, 3),
    (6, 5, 1, 80, 112, 3),
    (6, 5, 2, 112, 192, 4),
    (6, 3, 1, 192, 320, 1),
];

/// Width and depth multipliers, and the drop-connect rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EfficientNetConfig {
    /// Channel multiplier; channels are rounded to multiples of 8 ([`round_filters`]).
    pub width: f64,
    /// Repeat multiplier: each stage has `ceil(depth * repeats)` blocks.
    pub depth: f64,
    /// Drop-connect rate `p` of the last block (0.2 in `efficientnet_pytorch`; checkpoints from
    /// before the setting: 0).
    #[serde(default)]
    pub drop_connect: f64,
}

impl EfficientNetConfig {
    /// EfficientNet-B0 as `efficientnet_pytorch` builds it.
    pub const B0: EfficientNetConfig = EfficientNetConfig { width: 1.0, depth: 1.0, drop_connect: 0.2 };
}

/// TensorFlow "same" padding `[left, right, top, bottom]` of a `kernel x kernel` convolution
/// with `stride` 1 or 2 on an even-sized input: `k - s` in total, the smaller half first.
///
/// ```
/// use nrseg::model::efficientnet::same_padding;
/// assert_eq!(same_padding(3, 2), [0, 1, 0, 1]);
/// assert_eq!(same_padding(5, 2), [1, 2, 1, 2]);
/// assert_eq!(same_padding(5, 1), [2, 2, 2, 2]);
/// ```
pub fn same_padding(kernel: i64, stride: i64) -> [i64; 4] {
    let total = (kernel - stride).max(0);
    let (before, after) = (total / 2, total - total / 2);
    [before, after, before, after]
}

/// A bias-free convolution with "same" padding ([`same_padding`]), applied before it.
#[derive(Debug)]
struct SameConv {
    conv: nn::Conv2D,
    pad: [i64; 4],
}

impl SameConv {
    fn new(vs: nn::Path, c_in: i64, c_out: i64, kernel: i64, stride: i64, groups: i64) -> Self {
        let config = nn::ConvConfig { stride, groups, bias: false, ..Default::default() };
        SameConv { conv: nn::conv2d(vs, c_in, c_out, kernel, config), pad: same_padding(kernel, stride) }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        if self.pad == [0; 4] { x.apply(&self.conv) } else { x.constant_pad_nd(self.pad).apply(&self.conv) }
    }
}

/// `efficientnet_pytorch`'s channel rounding: `max(8, floor(c w + 4) / 8 * 8)`, plus 8 if that
/// is below `0.9 c w`.
///
/// ```
/// use nrseg::model::efficientnet::round_filters;
/// assert_eq!(round_filters(32, 1.0), 32);
/// assert_eq!(round_filters(40, 0.25), 16); // 10 -> 8, below 9 -> 16
/// assert_eq!(round_filters(320, 0.25), 80);
/// ```
pub fn round_filters(channels: i64, width: f64) -> i64 {
    let scaled = channels as f64 * width;
    let mut rounded = (((scaled + 4.0) as i64) / 8 * 8).max(8);
    if (rounded as f64) < 0.9 * scaled {
        rounded += 8;
    }
    rounded
}

/// `ceil(depth * repeats)`.
fn round_repeats(repeats: i64, depth: f64) -> i64 {
    (depth * repeats as f64).ceil() as i64
}

#[derive(Debug)]
struct MbConv {
    expand: Option<(nn::Conv2D, Bn)>,
    depthwise: SameConv,
    bn1: Bn,
    se_reduce: nn::Conv2D,
    se_expand: nn::Conv2D,
    project: nn::Conv2D,
    bn2: Bn,
    residual: bool,
    /// Drop-connect probability of the residual branch in training.
    drop: f64,
}

impl MbConv {
    fn new(vs: &nn::Path, expansion: i64, kernel: i64, stride: i64, c_in: i64, c_out: i64, drop: f64) -> Self {
        let hidden = c_in * expansion;
        let no_bias = nn::ConvConfig { bias: false, ..Default::default() };
        let bn = |name: &str, c: i64| batch_norm_with(&(vs / name), c, BnInit::One, BN_MOMENTUM, BN_EPS);
        let expand =
            (expansion != 1).then(|| (nn::conv2d(vs / "_expand_conv", c_in, hidden, 1, no_bias), bn("_bn0", hidden)));
        let depthwise = SameConv::new(vs / "_depthwise_conv", hidden, hidden, kernel, stride, hidden);
        let squeezed = (c_in / 4).max(1);
        MbConv {
            expand,
            depthwise,
            bn1: bn("_bn1", hidden),
            se_reduce: nn::conv2d(vs / "_se_reduce", hidden, squeezed, 1, nn::ConvConfig::default()),
            se_expand: nn::conv2d(vs / "_se_expand", squeezed, hidden, 1, nn::ConvConfig::default()),
            project: nn::conv2d(vs / "_project_conv", hidden, c_out, 1, no_bias),
            bn2: bn("_bn2", c_out),
            residual: stride == 1 && c_in == c_out,
            drop,
        }
    }

    /// The block; `batch_stats`: BatchNorm normalises by the batch (training) rather than by
    /// its running statistics; `drop`: drop-connect is on (training).
    fn forward_with(&self, x: &Tensor, batch_stats: bool, drop: bool) -> Tensor {
        let h = match &self.expand {
            Some((conv, bn)) => x.apply(conv).apply_t(bn, batch_stats).silu(),
            None => x.shallow_clone(),
        };
        let h = self.depthwise.forward(&h).apply_t(&self.bn1, batch_stats).silu();
        let squeeze = h.adaptive_avg_pool2d([1, 1]).apply(&self.se_reduce).silu().apply(&self.se_expand);
        let y = (h * squeeze.sigmoid()).apply(&self.project).apply_t(&self.bn2, batch_stats);
        if !self.residual {
            return y;
        }
        if drop && self.drop > 0.0 {
            // keep = floor(1 - p + U[0, 1)) per sample: 1 with probability 1 - p.
            let keep = 1.0 - self.drop;
            let mask = (Tensor::rand([y.size()[0], 1, 1, 1], (y.kind(), y.device())) + keep).floor();
            y / keep * mask + x
        } else {
            y + x
        }
    }
}

/// The EfficientNet trunk without its classification head.
#[derive(Debug)]
pub struct EfficientNet {
    stem: SameConv,
    bn0: Bn,
    blocks: Vec<MbConv>,
    /// Index of the block whose output is each reduction endpoint.
    endpoints: Vec<usize>,
    channels: Vec<i64>,
}

impl EfficientNet {
    /// The trunk under `vs` (`vs` is LSS's `camencode.trunk`).
    pub fn new(vs: &nn::Path, config: EfficientNetConfig) -> Self {
        let stem_channels = round_filters(32, config.width);
        let stem = SameConv::new(vs / "_conv_stem", 3, stem_channels, 3, 2, 1);
        let bn0 = batch_norm_with(&(vs / "_bn0"), stem_channels, BnInit::One, BN_MOMENTUM, BN_EPS);
        let blocks_vs = vs / "_blocks";
        let (mut blocks, mut strides, mut outs) = (Vec::new(), Vec::new(), Vec::new());
        let count: i64 = B0_STAGES.iter().map(|stage| round_repeats(stage.5, config.depth)).sum();
        for (expansion, kernel, stride, c_in, c_out, repeats) in B0_STAGES {
            let (c_in, c_out) = (round_filters(c_in, config.width), round_filters(c_out, config.width));
            for r in 0..round_repeats(repeats, config.depth) {
                let (s, i) = if r == 0 { (stride, c_in) } else { (1, c_out) };
                let drop = config.drop_connect * blocks.len() as f64 / count as f64;
                blocks.push(MbConv::new(&(&blocks_vs / blocks.len()), expansion, kernel, s, i, c_out, drop));
                strides.push(s);
                outs.push(c_out);
            }
        }
        // An endpoint is the last feature map before the resolution halves, and the final one.
        let mut endpoints: Vec<usize> = (0..blocks.len() - 1).filter(|&i| strides[i + 1] == 2).collect();
        endpoints.push(blocks.len() - 1);
        let channels = endpoints.iter().map(|&i| outs[i]).collect();
        EfficientNet { stem, bn0, blocks, endpoints, channels }
    }

    /// Channels of each reduction endpoint (`reduction_1` .. `reduction_5`, strides 2 .. 32).
    pub fn endpoint_channels(&self) -> &[i64] {
        &self.channels
    }

    /// The reduction endpoints for images `[B, 3, H, W]`: `reduction_k` has stride `2^k`.
    pub fn endpoints(&self, images: &Tensor, train: bool) -> Vec<Tensor> {
        self.endpoints_with(images, train, train)
    }

    /// [`EfficientNet::endpoints`] with BatchNorm's batch statistics and drop-connect chosen
    /// apart (a frozen-BatchNorm run trains with `batch_stats = false`).
    pub fn endpoints_with(&self, images: &Tensor, batch_stats: bool, drop: bool) -> Vec<Tensor> {
        let mut x = self.stem.forward(images).apply_t(&self.bn0, batch_stats).silu();
        let mut out = Vec::with_capacity(self.endpoints.len());
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward_with(&x, batch_stats, drop);
            if self.endpoints.contains(&i) {
                out.push(x.shallow_clone());
            }
        }
        out
    }
}
