//! Dice loss over the BEV classes, weighted per sample by the PGCM consistency score `R`.
//!
//! For sample `b` of a batch of probabilities `P` and labels `L`, both `[B, C, H, W]`, the loss
//! uses three sums over classes and cells (the paper's `sum_k sum_h sum_w`):
//!
//! ```text
//! I_b = sum_{k,h,w} P * L        (= P+, the probability mass on labelled cells)
//! Π_b = sum_{k,h,w} P            (= P+ + P-, all predicted mass)
//! Λ_b = sum_{k,h,w} L            (= N+, the number of labelled cells)
//! ```
//!
//! The smooth term `σ` is added **once per sample** to the denominator, not once per cell: the
//! paper writes it inside the sum over cells, which for 6 x 200 x 200 cells and `σ = 1` would add
//! 240 000 to a denominator of a few thousand and flatten the loss; the released LSS-style code
//! adds one smooth constant per sample, and so does this crate. `σ` is not added to the
//! numerator, as in the paper, so an empty label with an empty prediction costs 1, not 0.
//!
//! Every variant reduces to plain Dice `1 - 2 I / (Π + Λ + σ)` exactly when `R = 1`, so real
//! samples (`R = 1`) and synthetic ones can share a batch. `R` is clamped to `[r_min, 1]` first.

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::error::{LossError, expect_bchw, expect_shape};

/// Default smooth term `σ`, added once per sample to the Dice denominator.
pub const DEFAULT_SIGMA: f64 = 1.0;

/// Default lower clamp `r_min` of the consistency score: `R` is used as `clamp(R, r_min, 1)`.
///
/// With the paper's form the loss then lies in `[1 - 1/r_min, 1] = [-9, 1]` and its gradient is
/// at most `1/r_min = 10` times the plain Dice gradient; a frame whose PGCM score is 0 (nothing
/// of the road matched) would otherwise divide by zero.
pub const DEFAULT_R_MIN: f64 = 0.1;

/// The released code's threshold: a synthetic sample with `R > 0.85` is weighted 1, else `R`
/// (FACTS.md section 7; the release uses 0.9 for night frames and always `R` for rain).
pub const RELEASED_THRESHOLD: f64 = 0.85;

/// How the consistency score `R` enters the Dice loss (`I`, `Π`, `Λ` and `σ` as in the module
/// docs; `R` already clamped to `[r_min, 1]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum DiceWeighting {
    /// The paper's PGCM Dice (its Eq. for `Loss_gt` with `R`): `1 - 2 I / (R (Π + Λ + σ))`.
    ///
    /// `R` only rescales the ratio, so the loss reaches the paper's optimality condition
    /// `2 P+ = R (P+ + P- + N+ + σ)` (loss 0) with `P- > 0` when `R < 1`, while its gradient is
    /// the plain Dice gradient times `1/R`; see `docs/losses.md`.
    Paper,
    /// The released code: `w(R) (1 - 2 I / (Π + Λ + σ))` with `w(R) = 1` if `R > threshold`
    /// else `R` (see [`released_weight`]).
    Released {
        /// Scores strictly above this weigh 1; [`RELEASED_THRESHOLD`] in the release.
        threshold: f64,
    },
    /// Ablation M1 ("Structure of PGCM"): `1 - 2 R I / (R Π + Λ + σ)`, the paper's
    /// `1 - R 2 P+ / (R (P+ + P-) + N+ + σ)`: `R` scales the prediction terms only.
    M1,
    /// Ablation M2: M1 with `2 - R` in place of `R`:
    /// `1 - 2 (2 - R) I / ((2 - R) Π + Λ + σ)`.
    M2,
    /// Plain Dice, `R` ignored: `1 - 2 I / (Π + Λ + σ)`.
    Plain,
}

/// The Dice loss with a per-sample consistency score.
///
/// ```
/// use nrseg::loss::{DiceLoss, DiceWeighting};
/// use tch::Tensor;
///
/// // One sample, one class, 2 x 2 cells: P = [1, 0, 0.5, 0], L = [1, 0, 1, 0].
/// let p = Tensor::from_slice(&[1.0_f64, 0.0, 0.5, 0.0]).view([1, 1, 2, 2]);
/// let l = Tensor::from_slice(&[1.0_f64, 0.0, 1.0, 0.0]).view([1, 1, 2, 2]);
/// let r = Tensor::from_slice(&[0.5_f64]);
/// // I = 1.5, Π = 1.5, Λ = 2, σ = 1: paper loss = 1 - 3 / (0.5 * 4.5) = -1/3.
/// let dice = DiceLoss::new(DiceWeighting::Paper).unwrap();
/// let loss = dice.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
/// assert!((loss - (1.0 - 3.0 / 2.25)).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiceLoss {
    weighting: DiceWeighting,
    sigma: f64,
    r_min: f64,
}

impl DiceLoss {
    /// A Dice loss with [`DEFAULT_SIGMA`] and [`DEFAULT_R_MIN`]; a `Released` threshold must lie
    /// in `[0, 1]`.
    pub fn new(weighting: DiceWeighting) -> Result<Self, LossError> {
        if let DiceWeighting::Released { threshold } = weighting
            && !(0.0..=1.0).contains(&threshold)
        {
            return Err(LossError::Setting { name: "threshold", value: threshold, range: "[0, 1]" });
        }
        Ok(Self { weighting, sigma: DEFAULT_SIGMA, r_min: DEFAULT_R_MIN })
    }

    /// Replaces the smooth term `σ` (must be finite and `> 0`, so no denominator is 0).
    pub fn with_sigma(self, sigma: f64) -> Result<Self, LossError> {
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(LossError::Setting { name: "sigma", value: sigma, range: "(0, inf)" });
        }
        Ok(Self { sigma, ..self })
    }

    /// Replaces the score clamp `r_min` (must lie in `(0, 1]`).
    pub fn with_r_min(self, r_min: f64) -> Result<Self, LossError> {
        if !(r_min > 0.0 && r_min <= 1.0) {
            return Err(LossError::Setting { name: "r_min", value: r_min, range: "(0, 1]" });
        }
        Ok(Self { r_min, ..self })
    }

    /// The weighting variant.
    pub fn weighting(&self) -> DiceWeighting {
        self.weighting
    }

    /// The smooth term `σ`.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// The score clamp `r_min`.
    pub fn r_min(&self) -> f64 {
        self.r_min
    }

    /// `clamp(R, r_min, 1)`, the score every variant uses. A NaN score stays NaN: PGCM scores
    /// are IoUs and must be finite.
    pub fn clamp_scores(&self, scores: &Tensor) -> Tensor {
        scores.clamp(self.r_min, 1.0)
    }

    /// The loss of each sample, `[B]`: `probs` and `labels` are `[B, C, H, W]` (probabilities
    /// and 0/1 labels), `scores` is `R`, `[B]` (moved to `probs`' device and kind); `None` means
    /// every sample is real (`R = 1`). The formula per variant is on [`DiceWeighting`].
    pub fn per_sample(&self, probs: &Tensor, labels: &Tensor, scores: Option<&Tensor>) -> Result<Tensor, LossError> {
        let [batch, ..] = expect_bchw("probabilities", probs)?;
        expect_shape("labels", labels, &probs.size())?;
        let kind = probs.kind();
        let labels = labels.to_kind(kind);
        let r = match scores {
            Some(r) => {
                expect_shape("scores", r, &[batch])?;
                self.clamp_scores(&r.to_device(probs.device()).to_kind(kind))
            }
            None => Tensor::ones([batch], (kind, probs.device())),
        };
        let dims: &[i64] = &[1, 2, 3];
        let inter = (probs * &labels).sum_dim_intlist(dims, false, kind);
        let mass = probs.sum_dim_intlist(dims, false, kind);
        let labelled = labels.sum_dim_intlist(dims, false, kind);
        let sigma = self.sigma;
        let plain = || 1.0 - 2.0 * &inter / (&mass + &labelled + sigma);
        Ok(match self.weighting {
            DiceWeighting::Plain => plain(),
            DiceWeighting::Paper => 1.0 - 2.0 * &inter / (&r * (&mass + &labelled + sigma)),
            DiceWeighting::Released { threshold } => released_weight(&r, threshold) * plain(),
            DiceWeighting::M1 => scaled_prediction(&inter, &mass, &labelled, &r, sigma),
            DiceWeighting::M2 => scaled_prediction(&inter, &mass, &labelled, &(2.0 - &r), sigma),
        })
    }

    /// The batch loss, the mean of [`DiceLoss::per_sample`] over the batch:
    /// `(1/B) sum_b loss_b`.
    pub fn forward(&self, probs: &Tensor, labels: &Tensor, scores: Option<&Tensor>) -> Result<Tensor, LossError> {
        Ok(self.per_sample(probs, labels, scores)?.mean(probs.kind()))
    }
}

/// `1 - 2 q I / (q Π + Λ + σ)`: M1 with `q = R`, M2 with `q = 2 - R`.
fn scaled_prediction(inter: &Tensor, mass: &Tensor, labelled: &Tensor, q: &Tensor, sigma: f64) -> Tensor {
    1.0 - 2.0 * q * inter / (q * mass + labelled + sigma)
}

/// The released code's synthetic-sample weight `w(R) = 1 if R > threshold else R`, elementwise.
/// The released trainer multiplies both the Dice and the evidential loss by it; pass it as the
/// `sample_weight` of [`crate::loss::HlseLoss::forward`] for the same behaviour.
///
/// ```
/// use tch::Tensor;
/// let r = Tensor::from_slice(&[0.9_f64, 0.85, 0.3]);
/// let w = nrseg::loss::released_weight(&r, 0.85);
/// assert_eq!(Vec::<f64>::try_from(&w).unwrap(), [1.0, 0.85, 0.3]);
/// ```
pub fn released_weight(scores: &Tensor, threshold: f64) -> Tensor {
    scores.where_scalarother(&scores.le(threshold), 1.0)
}
