//! EfficientNet (Tan and Le 2019) as LSS's image trunk: a stem and MBConv blocks with squeeze
//! and excitation, scaled by a width and a depth multiplier (B0 = 1.0 / 1.0).
//!
//! Variable names follow `efficientnet_pytorch` (the package LSS builds on): `_conv_stem`,
//! `_bn0`, `_blocks.<i>._expand_conv`, `._bn0`, `._depthwise_conv`, `._bn1`, `._se_reduce`,
//! `._se_expand`, `._project_conv`, `._bn2`. A `state_dict` of that package saved as
//! safetensors therefore loads by name (see [`crate::model::pretrained`]); its `_conv_head`,
//! `_bn1`, `_fc` and `num_batches_tracked` entries are reported as unused.
//!
//! Differences from the package, on purpose: convolutions pad symmetrically (`k / 2`) instead of
//! TensorFlow's "same" padding, and there is no drop-connect, so a forward pass is
//! deterministic (resume is exact).
//!
//! Per block (`x` in, `e` the expansion ratio):
//!
//! ```text
//! h = SiLU(BN(conv1x1(x)))          (only if e != 1: expand to e * c_in channels)
//! h = SiLU(BN(dwconv_kxk,s(h)))     (depthwise)
//! h = h * sigmoid(conv1x1(SiLU(conv1x1(avgpool(h)))))   (squeeze to max(1, c_in / 4))
//! y = BN(conv1x1(h))                (project to c_out)
//! y = y + x                          (if s = 1 and c_in = c_out)
//! ```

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

/// Width and depth multipliers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EfficientNetConfig {
    /// Channel multiplier; channels are rounded to multiples of 8 ([`round_filters`]).
    pub width: f64,
    /// Repeat multiplier: each stage has `ceil(depth * repeats)` blocks.
    pub depth: f64,
}

impl EfficientNetConfig {
    /// EfficientNet-B0.
    pub const B0: EfficientNetConfig = EfficientNetConfig { width: 1.0, depth: 1.0 };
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
    expand: Option<(nn::Conv2D, nn::BatchNorm)>,
    depthwise: nn::Conv2D,
    bn1: nn::BatchNorm,
    se_reduce: nn::Conv2D,
    se_expand: nn::Conv2D,
    project: nn::Conv2D,
    bn2: nn::BatchNorm,
    residual: bool,
}

impl MbConv {
    fn new(vs: &nn::Path, expansion: i64, kernel: i64, stride: i64, c_in: i64, c_out: i64) -> Self {
        let hidden = c_in * expansion;
        let no_bias = nn::ConvConfig { bias: false, ..Default::default() };
        let bn = |name: &str, c: i64| batch_norm_with(&(vs / name), c, BnInit::One, BN_MOMENTUM, BN_EPS);
        let expand =
            (expansion != 1).then(|| (nn::conv2d(vs / "_expand_conv", c_in, hidden, 1, no_bias), bn("_bn0", hidden)));
        let depthwise = nn::conv2d(
            vs / "_depthwise_conv",
            hidden,
            hidden,
            kernel,
            nn::ConvConfig { stride, padding: kernel / 2, groups: hidden, bias: false, ..Default::default() },
        );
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
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let h = match &self.expand {
            Some((conv, bn)) => x.apply(conv).apply_t(bn, train).silu(),
            None => x.shallow_clone(),
        };
        let h = h.apply(&self.depthwise).apply_t(&self.bn1, train).silu();
        let squeeze = h.adaptive_avg_pool2d([1, 1]).apply(&self.se_reduce).silu().apply(&self.se_expand);
        let y = (h * squeeze.sigmoid()).apply(&self.project).apply_t(&self.bn2, train);
        if self.residual { y + x } else { y }
    }
}

/// The EfficientNet trunk without its classification head.
#[derive(Debug)]
pub struct EfficientNet {
    stem: nn::Conv2D,
    bn0: nn::BatchNorm,
    blocks: Vec<MbConv>,
    /// Index of the block whose output is each reduction endpoint.
    endpoints: Vec<usize>,
    channels: Vec<i64>,
}

impl EfficientNet {
    /// The trunk under `vs` (`vs` is LSS's `camencode.trunk`).
    pub fn new(vs: &nn::Path, config: EfficientNetConfig) -> Self {
        let stem_channels = round_filters(32, config.width);
        let stem = nn::conv2d(
            vs / "_conv_stem",
            3,
            stem_channels,
            3,
            nn::ConvConfig { stride: 2, padding: 1, bias: false, ..Default::default() },
        );
        let bn0 = batch_norm_with(&(vs / "_bn0"), stem_channels, BnInit::One, BN_MOMENTUM, BN_EPS);
        let blocks_vs = vs / "_blocks";
        let (mut blocks, mut strides, mut outs) = (Vec::new(), Vec::new(), Vec::new());
        for (expansion, kernel, stride, c_in, c_out, repeats) in B0_STAGES {
            let (c_in, c_out) = (round_filters(c_in, config.width), round_filters(c_out, config.width));
            for r in 0..round_repeats(repeats, config.depth) {
                let (s, i) = if r == 0 { (stride, c_in) } else { (1, c_out) };
                blocks.push(MbConv::new(&(&blocks_vs / blocks.len()), expansion, kernel, s, i, c_out));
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
        let mut x = images.apply(&self.stem).apply_t(&self.bn0, train).silu();
        let mut out = Vec::with_capacity(self.endpoints.len());
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward_t(&x, train);
            if self.endpoints.contains(&i) {
                out.push(x.shallow_clone());
            }
        }
        out
    }
}
