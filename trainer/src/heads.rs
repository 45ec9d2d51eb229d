//! Bi-Distribution Parallel Prediction (BiDPP) heads: from one shared BEV feature map, a
//! multinomial head (logits `D_m`, probabilities `P_m = sigmoid(D_m)`) and a Dirichlet head
//! (logits `D_d`, evidence `e = ReLU(D_d)`, `α = e + 1`): `D_m, D_d = N(F_b)`.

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
    /// With `Some(h)`, each head is `conv3x3(in -> h) -> BatchNorm -> ReLU -> conv1x1(h -> C)`
    /// (the last block of LSS's BEV decoder, duplicated); with `None`, one `conv1x1(in -> C)`.
    pub hidden_channels: Option<i64>,
}

/// One of the two parallel heads.
#[derive(Debug)]
struct Branch {
    hidden: Option<(nn::Conv2D, nn::BatchNorm)>,
    out: nn::Conv2D,
}

impl Branch {
    fn new(vs: &nn::Path, config: BiDppConfig) -> Self {
        let (hidden, out_in) = match config.hidden_channels {
            Some(h) => {
                let conv = nn::ConvConfig { padding: 1, bias: false, ..Default::default() };
                let layers = (
                    nn::conv2d(vs / "conv", config.in_channels, h, 3, conv),
                    nn::batch_norm2d(vs / "bn", h, nn::BatchNormConfig::default()),
                );
                (Some(layers), h)
            }
            None => (None, config.in_channels),
        };
        let out = nn::conv2d(vs / "out", out_in, config.classes, 1, nn::ConvConfig::default());
        Self { hidden, out }
    }

    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        match &self.hidden {
            Some((conv, bn)) => xs.apply(conv).apply_t(bn, train).relu().apply(&self.out),
            None => xs.apply(&self.out),
        }
    }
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
    multinomial: Branch,
    dirichlet: Branch,
    classes: i64,
}

impl BiDppHead {
    /// Creates both heads under `vs / "multinomial"` and `vs / "dirichlet"`.
    pub fn new(vs: &nn::Path, config: BiDppConfig) -> Self {
        Self {
            multinomial: Branch::new(&(vs / "multinomial"), config),
            dirichlet: Branch::new(&(vs / "dirichlet"), config),
            classes: config.classes,
        }
    }

    /// Both heads' logits from the shared feature map `F_b`, `[B, in, H, W]`.
    pub fn heads(&self, features: &Tensor, train: bool) -> BiDppOutput {
        BiDppOutput {
            multinomial_logits: self.multinomial.forward_t(features, train),
            dirichlet_logits: self.dirichlet.forward_t(features, train),
        }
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
