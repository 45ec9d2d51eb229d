//! Bi-Distribution Parallel Prediction (BiDPP) heads: from one shared BEV feature map, a
//! multinomial head (logits `D_m`, probabilities `P_m = sigmoid(D_m)`) and a Dirichlet head
//! (logits `D_d`, evidence `e = ReLU(D_d)`, `α = e + 1`): `D_m, D_d = N(F_b)`.
//!
//! As released (`BevEncode.up2`, `out_1`, `out_2` of `LSS_stream_model.py`), the two heads share
//! one `conv3x3 -> BatchNorm -> ReLU` block and differ only in their 1 x 1 output convolutions:
//!
//! ```text
//! h   = ReLU(BN(conv3x3(F_b)))      [B, hidden, H, W]   (shared; absent with hidden = None)
//! D_m = conv1x1_m(h),  D_d = conv1x1_d(h)                [B, C, H, W] each
//! ```

use crate::model::Bn;
use tch::Tensor;
use tch::nn::{self, ModuleT};

use crate::loss::{dirichlet_alpha, evidence};

/// The shape of a [`BiDppHead`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BiDppConfig {
    /// Channels of the shared BEV feature map.
    pub in_channels: i64,
    /// Output classes `C` of each head.
    pub classes: i64,
    /// With `Some(h)`, a shared `conv3x3(in -> h) -> BatchNorm -> ReLU` (the last block of
    /// LSS's BEV decoder) feeds both `conv1x1(h -> C)`; with `None`, each head is one
    /// `conv1x1(in -> C)` on `F_b`.
    pub hidden_channels: Option<i64>,
}

/// The BiDPP heads. As an [`nn::ModuleT`], `forward_t` maps `[B, in, H, W]` to the two heads'
/// logits concatenated on the channel axis, `[B, 2C, H, W]` (`D_m` first); [`BiDppHead::heads`]
/// returns them apart.
///
/// ```
/// use nrseg::heads::{BiDppConfig, BiDppHead};
/// use tch::{nn, nn::ModuleT, Device, Kind, Tensor};
///
/// let vs = nn::VarStore::new(Device::Cpu);
/// let config = BiDppConfig { in_channels: 8, classes: 6, hidden_channels: Some(16) };
/// let head = BiDppHead::new(&(vs.root() / "bidpp"), config);
/// let features = Tensor::randn([2, 8, 10, 10], (Kind::Float, Device::Cpu));
/// assert_eq!(head.forward_t(&features, false).size(), [2, 12, 10, 10]);
/// let out = head.heads(&features, false);
/// assert_eq!(out.probabilities().size(), [2, 6, 10, 10]);
/// ```
#[derive(Debug)]
pub struct BiDppHead {
    shared: Option<(nn::Conv2D, Bn)>,
    multinomial: nn::Conv2D,
    dirichlet: nn::Conv2D,
    classes: i64,
}

impl BiDppHead {
    /// Creates the shared block under `vs / "shared"` (`conv`, `bn`) and the heads' outputs
    /// under `vs / "multinomial" / "out"` and `vs / "dirichlet" / "out"`.
    pub fn new(vs: &nn::Path, config: BiDppConfig) -> Self {
        let shared = config.hidden_channels.map(|h| {
            let conv = nn::ConvConfig { padding: 1, bias: false, ..Default::default() };
            let shared = vs / "shared";
            (
                nn::conv2d(&shared / "conv", config.in_channels, h, 3, conv),
                crate::model::batch_norm(&(&shared / "bn"), h, crate::model::BnInit::One),
            )
        });
        let out_in = config.hidden_channels.unwrap_or(config.in_channels);
        let out = |name: &str| nn::conv2d(vs / name / "out", out_in, config.classes, 1, nn::ConvConfig::default());
        Self { shared, multinomial: out("multinomial"), dirichlet: out("dirichlet"), classes: config.classes }
    }

    /// Both heads' logits from the shared feature map `F_b`, `[B, in, H, W]`.
    pub fn heads(&self, features: &Tensor, train: bool) -> BiDppOutput {
        let h = match &self.shared {
            Some((conv, bn)) => features.apply(conv).apply_t(bn, train).relu(),
            None => features.shallow_clone(),
        };
        BiDppOutput { multinomial_logits: h.apply(&self.multinomial), dirichlet_logits: h.apply(&self.dirichlet) }
    }

    /// The number of classes `C` of each head.
    pub fn classes(&self) -> i64 {
        self.classes
    }
}

impl ModuleT for BiDppHead {
    /// `cat([D_m, D_d], dim = 1)`, `[B, 2C, H, W]`; split it with [`BiDppOutput::split`].
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let out = self.heads(xs, train);
        Tensor::cat(&[out.multinomial_logits, out.dirichlet_logits], 1)
    }
}

/// The two heads' logits, each `[B, C, H, W]`.
#[derive(Debug)]
pub struct BiDppOutput {
    /// `D_m`, the multinomial head's logits.
    pub multinomial_logits: Tensor,
    /// `D_d`, the Dirichlet head's logits.
    pub dirichlet_logits: Tensor,
}

impl BiDppOutput {
    /// Splits [`BiDppHead`]'s `forward_t` output `[B, 2C, H, W]` into `D_m` (channels `0..C`)
    /// and `D_d` (channels `C..2C`).
    pub fn split(concatenated: &Tensor, classes: i64) -> Self {
        Self {
            multinomial_logits: concatenated.narrow(1, 0, classes),
            dirichlet_logits: concatenated.narrow(1, classes, classes),
        }
    }

    /// `P_m = sigmoid(D_m)`, the multinomial head's per-class probabilities (the Dice loss's
    /// input).
    pub fn probabilities(&self) -> Tensor {
        self.multinomial_logits.sigmoid()
    }

    /// `e = ReLU(D_d)`, the Dirichlet head's evidence.
    pub fn evidence(&self) -> Tensor {
        evidence(&self.dirichlet_logits)
    }

    /// `α = ReLU(D_d) + 1`, the Dirichlet parameters.
    pub fn alpha(&self) -> Tensor {
        dirichlet_alpha(&self.dirichlet_logits)
    }
}
