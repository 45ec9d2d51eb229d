//! The NRSeg release's perspective-view branch: a 1 x 1 convolution `conc` from the `C` lifted
//! context channels to `4 c` channels, then ERFNet's `Decoder(6, k=2)` (`model/erfnet.py`, as
//! `CamEncode_2.decoder_pv` calls it on `conc(pv_fea)`), which upsamples the stride-8 camera
//! features to the input resolution:
//!
//! ```text
//! context [BN, C, H/8, W/8] --conc 1x1--> [BN, 4c, H/8, W/8]
//!   Upsampler(4c -> 2c)  ConvTranspose 3x3 stride 2 (padding 1, output padding 1), BN, ReLU
//!   non_bottleneck_1d(2c) x 2
//!   Upsampler(2c -> c)
//!   non_bottleneck_1d(c) x 2
//!   output_conv          ConvTranspose 2x2 stride 2 (bias)           -> [BN, classes, H, W]
//! non_bottleneck_1d(c):  y = ReLU(conv3x1(x)), y = ReLU(BN(conv1x3(y))), y = ReLU(conv3x1(y)),
//!                        y = BN(conv1x3(y)), out = ReLU(y + x)      (dilation 1, no dropout)
//! ```
//!
//! `c = 16` in the release (`chanel=16, k=2`: widths 16, 64, 128); every BatchNorm has
//! `eps = 1e-3`. Variable names follow the release under `pvhead`: `conc`, `decoder.layers.<i>`,
//! `decoder.output_conv`.

use crate::model::Bn;
use tch::Tensor;
use tch::nn::{self, ModuleT};

use super::{BnInit, batch_norm_with};

/// ERFNet's BatchNorm epsilon.
const BN_EPS: f64 = 1e-3;

/// ERFNet's `non_bottleneck_1d` with dilation 1 and no dropout (the decoder's).
#[derive(Debug)]
struct NonBottleneck1d {
    conv3x1_1: nn::Conv<[i64; 2]>,
    conv1x3_1: nn::Conv<[i64; 2]>,
    bn1: Bn,
    conv3x1_2: nn::Conv<[i64; 2]>,
    conv1x3_2: nn::Conv<[i64; 2]>,
    bn2: Bn,
}

fn conv_1d(vs: &nn::Path, channels: i64, kernel: [i64; 2]) -> nn::Conv<[i64; 2]> {
    let padding = [kernel[0] / 2, kernel[1] / 2];
    let config = nn::ConvConfigND::<[i64; 2]> {
        stride: [1, 1],
        padding,
        dilation: [1, 1],
        groups: 1,
        bias: true,
        ws_init: nn::init::DEFAULT_KAIMING_UNIFORM,
        bs_init: nn::Init::Const(0.0),
        padding_mode: nn::PaddingMode::Zeros,
    };
    nn::conv(vs, channels, channels, kernel, config)
}

impl NonBottleneck1d {
    fn new(vs: &nn::Path, channels: i64) -> Self {
        NonBottleneck1d {
            conv3x1_1: conv_1d(&(vs / "conv3x1_1"), channels, [3, 1]),
            conv1x3_1: conv_1d(&(vs / "conv1x3_1"), channels, [1, 3]),
            bn1: batch_norm_with(&(vs / "bn1"), channels, BnInit::One, 0.1, BN_EPS),
            conv3x1_2: conv_1d(&(vs / "conv3x1_2"), channels, [3, 1]),
            conv1x3_2: conv_1d(&(vs / "conv1x3_2"), channels, [1, 3]),
            bn2: batch_norm_with(&(vs / "bn2"), channels, BnInit::One, 0.1, BN_EPS),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x.apply(&self.conv3x1_1).relu().apply(&self.conv1x3_1).apply_t(&self.bn1, train).relu();
        let y = y.apply(&self.conv3x1_2).relu().apply(&self.conv1x3_2).apply_t(&self.bn2, train);
        (y + x).relu()
    }
}

/// ERFNet's `UpsamplerBlock`: a stride-2 3 x 3 transposed convolution, BatchNorm, ReLU.
#[derive(Debug)]
struct Upsampler {
    conv: nn::ConvTranspose2D,
    bn: Bn,
}

impl Upsampler {
    fn new(vs: &nn::Path, c_in: i64, c_out: i64) -> Self {
        let config = nn::ConvTransposeConfig { stride: 2, padding: 1, output_padding: 1, ..Default::default() };
        Upsampler {
            conv: nn::conv_transpose2d(vs / "conv", c_in, c_out, 3, config),
            bn: batch_norm_with(&(vs / "bn"), c_out, BnInit::One, 0.1, BN_EPS),
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        x.apply(&self.conv).apply_t(&self.bn, train).relu()
    }
}

// Six layers built once per model: boxing the larger variant saves nothing worth an indirection.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
enum Layer {
    Up(Upsampler),
    Block(NonBottleneck1d),
}

/// `conc` and ERFNet's `Decoder(classes, chanel=c, k=2)` (module docs).
#[derive(Debug)]
pub struct ErfnetHead {
    conc: nn::Conv2D,
    layers: Vec<Layer>,
    output_conv: nn::ConvTranspose2D,
}

impl ErfnetHead {
    /// The head under `vs` for `in_channels` context channels, base width `c` (16 in the
    /// release) and `classes` outputs.
    pub fn new(vs: &nn::Path, in_channels: i64, c: i64, classes: i64) -> Self {
        let (c1, c2, c3) = (c, 2 * 2 * c, 4 * 2 * c);
        let conc = nn::conv2d(vs / "conc", in_channels, c3, 1, nn::ConvConfig::default());
        let d = vs / "decoder";
        let l = &d / "layers";
        let layers = vec![
            Layer::Up(Upsampler::new(&(&l / "0"), c3, c2)),
            Layer::Block(NonBottleneck1d::new(&(&l / "1"), c2)),
            Layer::Block(NonBottleneck1d::new(&(&l / "2"), c2)),
            Layer::Up(Upsampler::new(&(&l / "3"), c2, c1)),
            Layer::Block(NonBottleneck1d::new(&(&l / "4"), c1)),
            Layer::Block(NonBottleneck1d::new(&(&l / "5"), c1)),
        ];
        let out = nn::ConvTransposeConfig { stride: 2, ..Default::default() };
        let output_conv = nn::conv_transpose2d(&d / "output_conv", c1, classes, 2, out);
        ErfnetHead { conc, layers, output_conv }
    }
}

impl ModuleT for ErfnetHead {
    /// Context channels `[BN, C, h, w]` to logits `[BN, classes, 8 h, 8 w]`.
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let mut x = xs.apply(&self.conc);
        for layer in &self.layers {
            x = match layer {
                Layer::Up(u) => u.forward_t(&x, train),
                Layer::Block(b) => b.forward_t(&x, train),
            };
        }
        x.apply(&self.output_conv)
    }
}
