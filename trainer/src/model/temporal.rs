//! Streaming temporal fusion (paper, "Framework of the NRSeg Model"):
//!
//! ```text
//! F_b^t'  = TFu(Align(F_b^{t-1'}), F_b^t)                  TFu: a ConvGRU, state = the fused feature
//! m_c     = Align(1_{X x Y})                                the overlap of the two fields of view
//! Loss_tr = |m_c * (Align(F_b^{t-1'}) - F_b^t)|             mean over the overlap's cells and channels
//! ```
//!
//! As released (`update_bev_feature` in `LSS_stream_model.py`): `Loss_tr` compares the aligned
//! previous **fused** feature (what the memory holds) with the current splat, and a stream's
//! first frame is fused with itself, `TFu(F_b^t, F_b^t)` (the state detached), not with zeros.
//!
//! **Align.** Both BEV frames are the yaw-only LIDAR_TOP ego frames of their samples
//! ([`GroundPose`]). A cell of the current grid at metric `p` (rows ego x, columns ego y, cell
//! `k` centred at `lo + k res`, as the labels) is the point `q = R(yaw_c - yaw_p) p +
//! R(-yaw_p)(o_c - o_p)` of the previous frame; `Align` samples the previous feature there
//! bilinearly (`grid_sample`, zero outside, `align_corners = false`, whose normalised
//! coordinate of index `i` of `N` is `(2 i + 1) / N - 1`). A motion by whole cells moves
//! features exactly, and `m_c` is then exactly 1 on the overlap and 0 elsewhere.
//!
//! The state is reset (zero, `m_c = 0`) at the first frame of a stream and whenever the previous
//! frame of the stream is not the sample's predecessor in its scene.
//!
//! **The release's form** ([`StreamAlign::Released`], [`TemporalLoss::Released`]), from
//! `update_bev_feature`: the translation is turned into whole cells,
//! `(Δx, Δy) = floor(R(-yaw_c) (o_c - o_p) / 0.5)`, and the previous feature is moved by
//! torchvision's `affine(prev, angle = yaw_c - yaw_p (degrees), translate = [-Δy, -Δx],
//! bilinear, fill = 0)`: a rotation about the grid's centre and a shift by whole cells, the
//! sample then multiplied by the sampled mask of ones (torchvision's fill), which is what `m_c`
//! is here. `Loss_tr` is `nn.L1Loss` of the moved feature and the current splat, a mean over
//! all channels and cells of each sample, summed over the samples with a predecessor and
//! divided by the batch size (every slot, reset or not).

use nrseg_schemas::Token;
use pgcm::bev::BevGrid;
use pgcm::geometry::GroundPose;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::GruInit;

/// How the previous BEV feature is moved into the current frame (`--stream-align`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum StreamAlign {
    /// The exact ego motion, resampled bilinearly in cell coordinates (the default).
    #[default]
    Exact,
    /// The release's: the rotation about the grid centre and the translation in whole cells
    /// (module docs).
    Released,
}

/// The form of `Loss_tr` (`--temporal-loss`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum TemporalLoss {
    /// The L1 difference over the overlap `m_c` only (the default, [`alignment_loss`]).
    #[default]
    Masked,
    /// The release's unmasked L1 mean per sample, over the samples with a predecessor, divided
    /// by the batch size ([`released_alignment_loss`]).
    Released,
}

/// The `affine_grid` matrix `[[a, b, c], [d, e, f]]` (row-major) that maps the normalised
/// `(column, row)` coordinates of the current grid to those of the previous one.
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::BevGrid;
/// use pgcm::geometry::GroundPose;
/// // No motion: the identity.
/// let p = GroundPose { yaw: 0.4, origin: Point2::new(3.0, 1.0) };
/// let t = nrseg::model::temporal::ego_motion_theta(&p, &p, &BevGrid::default());
/// let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
/// assert!(t.iter().zip(id).all(|(a, b)| (a - b).abs() < 1e-12));
/// ```
pub fn ego_motion_theta(previous: &GroundPose, current: &GroundPose, grid: &BevGrid) -> [f64; 6] {
    let n = grid.size as f64;
    // Metric coordinate of normalised coordinate u on either axis: a u + b.
    let (a, b) = (grid.resolution * n / 2.0, grid.lo + grid.resolution * (n - 1.0) / 2.0);
    let dyaw = current.yaw - previous.yaw;
    let (s, c) = dyaw.sin_cos();
    let d = current.origin - previous.origin;
    let (sp, cp) = (-previous.yaw).sin_cos();
    let t = [cp * d.x - sp * d.y, sp * d.x + cp * d.y];
    // q = Rd p + t with p = (x, y) = (a u_row + b, a u_col + b); the grid's first coordinate is
    // the column (y), the second the row (x).
    let qx0 = c * b - s * b + t[0];
    let qy0 = s * b + c * b + t[1];
    // u_col' = (q_y - b) / a = s u_row + c u_col + (qy0 - b) / a; u_row' = c u_row - s u_col + ...
    [c, s, (qy0 - b) / a, -s, c, (qx0 - b) / a]
}

/// torchvision's `_get_inverse_affine_matrix(center = [0, 0], angle, translate, scale = 1,
/// shear = [0, 0])` (`transforms/functional.py`): the map from output to input pixel
/// coordinates centred on the image, `[a, b, c, d, e, f]` for `x_in = a x + b y + c`,
/// `y_in = d x + e y + f`.
fn torchvision_inverse_affine(angle_deg: f64, translate: [f64; 2]) -> [f64; 6] {
    let rot = angle_deg.to_radians();
    // shear = 0: a = cos, b = -sin, c = sin, d = cos; the inverse is [d, -b, 0, -c, a, 0].
    let (a, b, c, d) = (rot.cos(), -rot.sin(), rot.sin(), rot.cos());
    let mut m = [d, -b, 0.0, -c, a, 0.0];
    let (tx, ty) = (translate[0], translate[1]);
    m[2] += m[0] * -tx + m[1] * -ty;
    m[5] += m[3] * -tx + m[4] * -ty;
    m
}

/// The `affine_grid` matrix of the release's whole-cell alignment (module docs): torchvision's
/// inverse affine of the rotation by the yaw change about the grid's centre and the shift by
/// whole cells, in the normalised coordinates of `affine_grid` (align_corners = false) on a
/// square `grid`.
///
/// ```
/// use nalgebra::Point2;
/// use pgcm::bev::BevGrid;
/// use pgcm::geometry::GroundPose;
/// // Facing +x, moved 1.2 m ahead: floor(1.2 / 0.5) = 2 cells; torchvision translates by
/// // [-Δy, -Δx] = [0, -2] pixels, so output row i reads input row i + 2.
/// let p = GroundPose { yaw: 0.0, origin: Point2::new(0.0, 0.0) };
/// let c = GroundPose { yaw: 0.0, origin: Point2::new(1.2, 0.0) };
/// let t = nrseg::model::temporal::released_motion_theta(&p, &c, &BevGrid::default());
/// let expected = [1.0, 0.0, 0.0, 0.0, 1.0, 2.0 / 100.0];
/// assert!(t.iter().zip(expected).all(|(a, b)| (a - b).abs() < 1e-12), "{t:?}");
/// ```
pub fn released_motion_theta(previous: &GroundPose, current: &GroundPose, grid: &BevGrid) -> [f64; 6] {
    let d = current.origin - previous.origin;
    let (s, c) = (-current.yaw).sin_cos();
    let local = [c * d.x - s * d.y, s * d.x + c * d.y];
    let cells = local.map(|v| (v / grid.resolution).floor());
    let angle = (current.yaw - previous.yaw).to_degrees();
    let m = torchvision_inverse_affine(angle, [-cells[1], -cells[0]]);
    // torchvision's `_gen_affine_grid`: normalised input = M (pixel, centred) / (n / 2), with
    // pixel = normalised * n / 2 on a square grid.
    let half = grid.size as f64 / 2.0;
    [m[0], m[1], m[2] / half, m[3], m[4], m[5] / half]
}

/// Samples `previous` `[B, C, X, Y]` at the cells `theta` `[B, 2, 3]` maps the current grid to,
/// and the overlap mask `m_c` `[B, 1, X, Y]` (`Align` of ones).
pub fn align(previous: &Tensor, theta: &Tensor) -> (Tensor, Tensor) {
    let size = previous.size();
    let grid = Tensor::affine_grid_generator(theta, &size, false);
    let aligned = previous.grid_sampler(&grid, 0, 0, false);
    let ones = Tensor::ones([size[0], 1, size[2], size[3]], (previous.kind(), previous.device()));
    let mask = ones.grid_sampler(&grid, 0, 0, false);
    (aligned, mask)
}

/// `Loss_tr`: the L1 difference of the aligned previous feature and the current one over the
/// overlap, `sum(m_c |A - F|) / (C sum(m_c))` (0 without overlap).
pub fn alignment_loss(aligned_previous: &Tensor, current: &Tensor, mask: &Tensor) -> Tensor {
    let channels = current.size()[1] as f64;
    let num = (mask * (aligned_previous - current).abs()).sum(current.kind());
    num / (mask.sum(current.kind()) * channels).clamp_min(1.0)
}

/// The release's `Loss_tr` (`update_bev_feature`): `(1 / B) sum over the slots with a
/// predecessor of mean_{C, X, Y} |A_b - F_b|`; `carried` `[B, 1, 1, 1]` is 1 for those slots,
/// 0 for the reset ones.
///
/// ```
/// use tch::Tensor;
/// let a = Tensor::from_slice(&[1.0_f64, 3.0, 0.0, 0.0]).view([2, 1, 1, 2]);
/// let f = Tensor::zeros([2, 1, 1, 2], (tch::Kind::Double, tch::Device::Cpu));
/// let carried = Tensor::from_slice(&[1.0_f64, 0.0]).view([2, 1, 1, 1]);
/// let l = nrseg::model::temporal::released_alignment_loss(&a, &f, &carried).double_value(&[]);
/// assert_eq!(l, 2.0 / 2.0);
/// ```
pub fn released_alignment_loss(aligned_previous: &Tensor, current: &Tensor, carried: &Tensor) -> Tensor {
    let kind = current.kind();
    let per_sample = (aligned_previous - current).abs().mean_dim([1_i64, 2, 3].as_slice(), true, kind);
    (per_sample * carried).sum(kind) / current.size()[0] as f64
}

/// `TFu`: the release's convolutional GRU (StreamMapNet's `ConvGRU`) over BEV features, hidden
/// state = output = `channels` channels, 1 x 1 convolutions without bias (Xavier-uniform):
///
/// ```text
/// z = σ(W_z [h, x]),  r = σ(W_r [h, x]),  q = W_q [r h, x]      (a linear candidate)
/// h' = LayerNorm_C((1 - z) h + z q)                             (over the channels of each cell)
/// ```
#[derive(Debug)]
pub struct ConvGru {
    convz: nn::Conv2D,
    convr: nn::Conv2D,
    convq: nn::Conv2D,
    ln: nn::LayerNorm,
}

impl ConvGru {
    /// A ConvGRU under `vs` (`convz`, `convr`, `convq`, `ln`, the release's names), Xavier
    /// initialised.
    pub fn new(vs: &nn::Path, channels: i64) -> Self {
        Self::with_init(vs, channels, GruInit::Xavier)
    }

    /// A ConvGRU whose convolutions start as `init` says.
    pub fn with_init(vs: &nn::Path, channels: i64, init: GruInit) -> Self {
        let ws_init = match init {
            // Xavier uniform: bound sqrt(6 / (fan_in + fan_out)) = sqrt(6 / (2C + C)).
            GruInit::Xavier => {
                let bound = (6.0 / (3 * channels) as f64).sqrt();
                nn::Init::Uniform { lo: -bound, up: bound }
            }
            // mmcv `kaiming_init(m)`: kaiming_normal_(mode='fan_out', nonlinearity='relu').
            GruInit::Kaiming => nn::Init::Kaiming {
                dist: nn::init::NormalOrUniform::Normal,
                fan: nn::init::FanInOut::FanOut,
                non_linearity: nn::init::NonLinearity::ReLU,
            },
        };
        let cfg = nn::ConvConfig { bias: false, ws_init, ..Default::default() };
        let conv = |name: &str| nn::conv2d(vs / name, 2 * channels, channels, 1, cfg);
        ConvGru {
            convz: conv("convz"),
            convr: conv("convr"),
            convq: conv("convq"),
            ln: nn::layer_norm(vs / "ln", vec![channels], nn::LayerNormConfig::default()),
        }
    }

    /// The new state from the aligned previous state `h` and the current feature `x`, both
    /// `[B, C, X, Y]`.
    pub fn step(&self, h: &Tensor, x: &Tensor) -> Tensor {
        let hx = Tensor::cat(&[h, x], 1);
        let z = hx.apply(&self.convz).sigmoid();
        let r = hx.apply(&self.convr).sigmoid();
        let q = Tensor::cat(&[&(r * h), x], 1).apply(&self.convq);
        let out: Tensor = (1.0 - &z) * h + z * q;
        out.permute([0, 2, 3, 1]).apply(&self.ln).permute([0, 3, 1, 2]).contiguous()
    }

    /// The state after a reset: `x` fused with itself, `step(x.detach(), x)` (the release's first
    /// frame of a stream).
    pub fn first(&self, x: &Tensor) -> Tensor {
        self.step(&x.detach(), x)
    }
}

impl Module for ConvGru {
    /// From a reset ([`ConvGru::first`]).
    fn forward(&self, x: &Tensor) -> Tensor {
        self.first(x)
    }
}

/// What the previous frames of a batch's streams left, aligned to the current frames.
#[derive(Debug)]
pub struct History {
    /// `Align(F_b^{t-1'})`, the aligned previous fused features `[B, C, X, Y]` (zero after a
    /// reset; under [`StreamAlign::Released`] multiplied by `m_c`, as torchvision fills).
    pub state: Tensor,
    /// `m_c` `[B, 1, X, Y]` (zero after a reset).
    pub mask: Tensor,
    /// 1 for the slots that were reset, 0 for those that carry a state, `[B, 1, 1, 1]`.
    pub reset: Tensor,
}

impl History {
    /// `Loss_tr` of this history against the current splat `[B, C, X, Y]`, in the form `loss`
    /// says.
    pub fn loss(&self, splat: &Tensor, loss: TemporalLoss) -> Tensor {
        match loss {
            TemporalLoss::Masked => alignment_loss(&self.state, splat, &self.mask),
            TemporalLoss::Released => released_alignment_loss(&self.state, splat, &(1.0 - &self.reset)),
        }
    }
}

impl History {
    /// The GRU's input state for current features `x` `[B, C, X, Y]`: the aligned previous state,
    /// or `x` itself (detached) where the slot was reset.
    pub fn state_for(&self, x: &Tensor) -> Tensor {
        &self.state * (1.0 - &self.reset) + x.detach() * &self.reset
    }
}

/// One stream slot's last frame.
#[derive(Debug)]
struct SlotState {
    sample: Token,
    pose: GroundPose,
    fused: Tensor,
}

/// A frame of a stream slot as the memory needs it: its sample, the sample before it in its
/// stream (`None` at a stream's start) and its BEV frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamFrame {
    /// The sample.
    pub sample: Token,
    /// Its predecessor in the stream.
    pub previous: Option<Token>,
    /// Its BEV frame.
    pub pose: GroundPose,
}

/// The streaming state of a network over a batch's slots: what each slot's last frame left.
/// A slot's state is used when its new frame's `previous` is the sample it holds, and reset
/// (zero state, zero overlap) otherwise: at a run's start, after a resume, or when the slot's
/// stream moved to another run.
#[derive(Debug, Default)]
pub struct StreamMemory {
    slots: Vec<Option<SlotState>>,
}

impl StreamMemory {
    /// The aligned history of `frames` (one per slot, in slot order) on a `grid` of `channels`,
    /// moved as `align` says, and how many slots were reset.
    pub fn history(
        &self,
        frames: &[StreamFrame],
        grid: &BevGrid,
        channels: i64,
        device: Device,
        align: StreamAlign,
    ) -> (History, usize) {
        let n = grid.size as i64;
        let zeros = || Tensor::zeros([channels, n, n], (Kind::Float, device));
        let (mut states, mut thetas, mut valid) = (Vec::new(), Vec::new(), Vec::new());
        for (k, f) in frames.iter().enumerate() {
            if let Some(s) = self.slots.get(k).and_then(Option::as_ref).filter(|s| f.previous == Some(s.sample)) {
                states.push(s.fused.shallow_clone());
                let theta = match align {
                    StreamAlign::Exact => ego_motion_theta(&s.pose, &f.pose, grid),
                    StreamAlign::Released => released_motion_theta(&s.pose, &f.pose, grid),
                };
                thetas.extend(theta.map(|v| v as f32));
                valid.push(1.0_f32);
            } else {
                states.push(zeros());
                thetas.extend([1.0_f32, 0.0, 0.0, 0.0, 1.0, 0.0]);
                valid.push(0.0);
            }
        }
        let b = frames.len() as i64;
        let theta = Tensor::from_slice(&thetas).view([b, 2, 3]).to_device(device);
        let (state, mask) = self::align(&Tensor::stack(&states, 0), &theta);
        let resets = valid.iter().filter(|&&v| v == 0.0).count();
        let valid = Tensor::from_slice(&valid).view([b, 1, 1, 1]).to_device(device);
        let mask = mask * &valid;
        let state = match align {
            StreamAlign::Exact => state,
            StreamAlign::Released => state * &mask,
        };
        (History { state, mask, reset: 1.0 - valid }, resets)
    }

    /// Keeps each slot's new frame with its fused features (`[B, C, X, Y]`, detached: the
    /// stream's gradient stops at the frame boundary).
    pub fn store(&mut self, frames: &[StreamFrame], fused: &Tensor) {
        self.slots = frames
            .iter()
            .enumerate()
            .map(|(k, f)| {
                let k = k as i64;
                Some(SlotState { sample: f.sample, pose: f.pose, fused: fused.get(k).detach() })
            })
            .collect();
    }
}
