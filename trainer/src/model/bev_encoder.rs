//! LSS's BEV encoder: a ResNet-18 trunk (first three stages) on the splatted features, fused back
//! to full resolution. With width `w` (LSS: 64):
//!
//! ```text
//! x1 = layer1(ReLU(BN(conv7x7,s2(F))))     [w,  X/2, Y/2]
//! x3 = layer3(layer2(x1))                  [4w, X/8, Y/8]
//! F_b = upsample_x2(Up(x3 -> x1))          [4w, X,   Y]
//! ```
//!
//! LSS's last block (`conv3x3(4w -> 2w) -> BN -> ReLU -> conv1x1(2w -> classes)`) is the BiDPP
//! head, once per distribution ([`crate::heads::BiDppHead`] with `hidden_channels = 2w`).
//! Names follow torchvision and LSS (`conv1`, `bn1`, `layer1.0.conv1`, `layer2.0.downsample.0`,
//! `up1.conv.0`, ...).

use crate::model::Bn;
use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::{self, ModuleT};

use super::{BnInit, Up, batch_norm};

/// The BEV encoder's width.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BevEncoderConfig {
    /// Channels of the first stage `w`; the stages have `w, 2w, 4w`.
    pub width: i64,
}

/// A ResNet basic block: `ReLU(BN(conv3x3(ReLU(BN(conv3x3,s(x))))) + shortcut(x))`, the
/// shortcut a strided 1x1 convolution and BatchNorm where the shape changes.
#[derive(Debug)]
struct BasicBlock {
    conv1: nn::Conv2D,
    bn1: Bn,
    conv2: nn::Conv2D,
    bn2: Bn,
    downsample: Option<(nn::Conv2D, Bn)>,
}

impl BasicBlock {
    fn new(vs: &nn::Path, c_in: i64, c_out: i64, stride: i64) -> Self {
        let conv3 = |s| nn::ConvConfig { stride: s, padding: 1, bias: false, ..Default::default() };
        let downsample = (stride != 1 || c_in != c_out).then(|| {
            let ds = vs / "downsample";
            let cfg = nn::ConvConfig { stride, bias: false, ..Default::default() };
            (nn::conv2d(&ds / "0", c_in, c_out, 1, cfg), batch_norm(&(&ds / "1"), c_out, BnInit::One))
        });
        BasicBlock {
            conv1: nn::conv2d(vs / "conv1", c_in, c_out, 3, conv3(stride)),
            bn1: batch_norm(&(vs / "bn1"), c_out, BnInit::One),
            conv2: nn::conv2d(vs / "conv2", c_out, c_out, 3, conv3(1)),
            bn2: batch_norm(&(vs / "bn2"), c_out, BnInit::Zero),
            downsample,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x.apply(&self.conv1).apply_t(&self.bn1, train).relu().apply(&self.conv2).apply_t(&self.bn2, train);
        let shortcut = match &self.downsample {
            Some((conv, bn)) => x.apply(conv).apply_t(bn, train),
            None => x.shallow_clone(),
        };
        (y + shortcut).relu()
    }
}

/// The BEV encoder; its output `F_b` feeds both BiDPP heads.
#[derive(Debug)]
pub struct BevEncoder {
    conv1: nn::Conv2D,
    bn1: Bn,
    layers: Vec<Vec<BasicBlock>>,
    up1: Up,
    width: i64,
}

impl BevEncoder {
    /// The encoder for `in_channels` splatted channels.
    pub fn new(vs: &nn::Path, in_channels: i64, config: BevEncoderConfig) -> Self {
        let w = config.width;
        let conv1 = nn::conv2d(
            vs / "conv1",
            in_channels,
            w,
            7,
            nn::ConvConfig { stride: 2, padding: 3, bias: false, ..Default::default() },
        );
        let layers = [(w, w, 1), (w, 2 * w, 2), (2 * w, 4 * w, 2)]
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out, stride))| {
                let layer = vs / format!("layer{}", i + 1);
                vec![
                    BasicBlock::new(&(&layer / "0"), c_in, c_out, stride),
                    BasicBlock::new(&(&layer / "1"), c_out, c_out, 1),
                ]
            })
            .collect();
        BevEncoder {
            conv1,
            bn1: batch_norm(&(vs / "bn1"), w, BnInit::One),
            layers,
            up1: Up::new(&(vs / "up1"), w + 4 * w, 4 * w),
            width: w,
        }
    }

    /// Channels of `F_b`, `4w`.
    pub fn out_channels(&self) -> i64 {
        4 * self.width
    }

    /// Hidden channels of each BiDPP head, `2w` (LSS's last block).
    pub fn head_hidden_channels(&self) -> i64 {
        2 * self.width
    }
}

impl ModuleT for BevEncoder {
    /// Splatted features `[B, C, X, Y]` to `F_b`, `[B, 4w, X, Y]`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let size = xs.size();
        let run = |x: Tensor, layer: &[BasicBlock]| layer.iter().fold(x, |x, block| block.forward_t(&x, train));
        let x = xs.apply(&self.conv1).apply_t(&self.bn1, train).relu();
        let x1 = run(x, &self.layers[0]);
        let x3 = run(run(x1.shallow_clone(), &self.layers[1]), &self.layers[2]);
        self.up1.forward_t(&x3, &x1, train).upsample_bilinear2d([size[2], size[3]], true, None, None)
    }
}
