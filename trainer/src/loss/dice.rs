//! Dice loss over the BEV classes, weighted per sample by the PGCM consistency score `R`.
//!
//! For sample `b` of a batch of probabilities `P` and labels `L`, both `[B, C, H, W]`, the loss
//! uses three sums (the paper's `sum_k sum_h sum_w`), per sample and, under
//! [`DiceReduction::ClassMean`], per class `k`:
//!
//! ```text
//! I = sum P * L        (= P+, the probability mass on labelled cells)
//! Π = sum P            (= P+ + P-, all predicted mass)
//! Λ = sum L            (= N+, the number of labelled cells)
//! ```
//!
//! **Reduction.** [`DiceReduction::ClassMean`] (the default) takes the Dice coefficient of each
//! class, `D_k = (2 I_k + σ) / (Π_k + Λ_k + σ)`, applies the variant per class and averages over
//! the `C` classes: the authors' convention (HierDAMap `tools.py`, `Dice_Loss`: a Dice per
//! class, `1 - mean_k`), which gives small classes (stop line, crossing, carpark) the weight of
//! large ones. σ is in the numerator too: a class absent from a sample then costs
//! `Π_k / (Π_k + σ)` and its false positives are still penalised (with σ only below, an absent
//! class would cost 1 whatever is predicted, with no gradient). [`DiceReduction::Pooled`] is the
//! paper's equation as written: one ratio over all classes and cells,
//! `D = 2 I / (Π + Λ + σ)`, σ below only, so an empty label with an empty prediction costs 1.
//! [`DiceReduction::Batch`] is HierDAMap's `Dice_Loss` exactly: the sums run over the whole
//! batch per class, `D_k = 2 I_k / (Π_k + Λ_k + 1e-5)`, the loss is `1 - mean_k D_k` (one
//! value for the batch; under the released weighting each sample's sums are weighted by
//! `w(R)`, an extension: HierDAMap has no per-sample weight).
//!
//! The smooth term `σ` is added **once per sample** (and class), not once per cell: the paper
//! writes it inside the sum over cells, which for 6 x 200 x 200 cells and `σ = 1` would add
//! 240 000 to a denominator of a few thousand and flatten the loss.
//!
//! Every variant reduces to plain Dice `1 - D` exactly when `R = 1`, so real samples (`R = 1`)
//! and synthetic ones can share a batch. The paper's variants clamp `R` to `[r_min, 1]` (they
//! divide by it); the released weighting clamps it to `[0, 1]`, so a frame with `R = 0` weighs 0.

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
/// (FACTS.md section 7).
pub const RELEASED_THRESHOLD: f64 = 0.85;

/// The released code's threshold for night targets (`R > 0.9` weighs 1).
pub const RELEASED_THRESHOLD_NIGHT: f64 = 0.9;

/// The released code's threshold for rain targets: always `R` (no score is above 1; `R = 1`
/// weighs `R = 1` anyway).
pub const RELEASED_THRESHOLD_RAIN: f64 = 1.0;

/// The released thresholds by name: `default` (0.85), `night` (0.9), `rain` (1, always `R`).
///
/// ```
/// use nrseg::loss::released_threshold_named;
/// assert_eq!(released_threshold_named("night"), Some(0.9));
/// assert_eq!(released_threshold_named("fog"), None);
/// ```
pub fn released_threshold_named(name: &str) -> Option<f64> {
    match name {
        "default" | "day" => Some(RELEASED_THRESHOLD),
        "night" => Some(RELEASED_THRESHOLD_NIGHT),
        "rain" => Some(RELEASED_THRESHOLD_RAIN),
        _ => None,
    }
}

/// How the consistency score `R` enters the Dice loss (`D` the Dice coefficient of the module
/// docs, per class or pooled).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum DiceWeighting {
    /// The released code (the default): `w(R) (1 - D)` with `w(R) = 1` if `R > threshold`
    /// else `R` (see [`released_weight`]); `R` clamped to `[0, 1]`, so `R = 0` weighs 0.
    Released {
        /// Scores strictly above this weigh 1; [`RELEASED_THRESHOLD`] in the release
        /// ([`RELEASED_THRESHOLD_NIGHT`], [`RELEASED_THRESHOLD_RAIN`] for those targets).
        threshold: f64,
    },
    /// The paper's PGCM Dice (its Eq. for `Loss_gt` with `R`): `1 - D / R`.
    ///
    /// `R` only rescales the ratio: the gradient is the plain Dice gradient times `1/R`, so a
    /// noisy (low-`R`) frame is pushed *harder* towards its label, and the loss keeps falling
    /// below the paper's optimum 0 (`2 P+ = R (P+ + P- + N+ + σ)`); see `docs/losses.md`.
    Paper,
    /// The paper's stated optimum as a loss: `max(0, 1 - D / R)` per sample. Once a sample's
    /// prediction satisfies `D >= R` it stops contributing (no gradient), so a frame with
    /// `R < 1` is fitted only up to Dice `R`.
    PaperHinge,
    /// Ablation M1 ("Structure of PGCM"): `1 - (2 R I + s) / (R Π + Λ + σ)`, the paper's
    /// `1 - R 2 P+ / (R (P+ + P-) + N+ + σ)`: `R` scales the prediction terms only (`s = σ`
    /// under class-mean, 0 pooled).
    M1,
    /// Ablation M2: M1 with `2 - R` in place of `R`.
    M2,
    /// Plain Dice, `R` ignored: `1 - D`.
    Plain,
}

impl DiceWeighting {
    /// Whether the variant divides by `R` (and so clamps it to `[r_min, 1]`).
    fn divides_by_r(&self) -> bool {
        matches!(self, DiceWeighting::Paper | DiceWeighting::PaperHinge | DiceWeighting::M1 | DiceWeighting::M2)
    }
}

/// Over what the Dice ratio is taken (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DiceReduction {
    /// One Dice per class, `(2 I_k + σ) / (Π_k + Λ_k + σ)`, the variant applied per class and
    /// averaged over classes (HierDAMap `tools.py`'s convention).
    #[default]
    ClassMean,
    /// One ratio over all classes and cells, `2 I / (Π + Λ + σ)` (the paper's equation).
    Pooled,
    /// HierDAMap's `Dice_Loss`: per class, sums over the batch and the cells,
    /// `2 I_k / (Π_k + Λ_k + 1e-5)`, then `1 - mean_k` (plain and released weighting only).
    Batch,
}

/// HierDAMap's `Dice_Loss` denominator term, `union + 1e-5` (no smooth term above).
pub const BATCH_EPSILON: f64 = 1e-5;

/// The Dice loss with a per-sample consistency score.
///
/// ```
/// use nrseg::loss::{DiceLoss, DiceReduction, DiceWeighting};
/// use tch::Tensor;
///
/// // One sample, one class, 2 x 2 cells: P = [1, 0, 0.5, 0], L = [1, 0, 1, 0].
/// let p = Tensor::from_slice(&[1.0_f64, 0.0, 0.5, 0.0]).view([1, 1, 2, 2]);
/// let l = Tensor::from_slice(&[1.0_f64, 0.0, 1.0, 0.0]).view([1, 1, 2, 2]);
/// let r = Tensor::from_slice(&[0.5_f64]);
/// // I = 1.5, Π = 1.5, Λ = 2, σ = 1. Pooled paper loss: 1 - 3 / (0.5 * 4.5) = -1/3.
/// let paper = DiceLoss::new(DiceWeighting::Paper).unwrap().with_reduction(DiceReduction::Pooled);
/// let loss = paper.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
/// assert!((loss - (1.0 - 3.0 / 2.25)).abs() < 1e-12);
/// // Class-mean released loss: w(0.5) = 0.5 times 1 - (3 + 1) / 4.5.
/// let released = DiceLoss::new(DiceWeighting::Released { threshold: 0.85 }).unwrap();
/// let loss = released.forward(&p, &l, Some(&r)).unwrap().double_value(&[]);
/// assert!((loss - 0.5 * (1.0 - 4.0 / 4.5)).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiceLoss {
    weighting: DiceWeighting,
    reduction: DiceReduction,
    sigma: f64,
    r_min: f64,
}

impl DiceLoss {
    /// A Dice loss with [`DEFAULT_SIGMA`], [`DEFAULT_R_MIN`] and [`DiceReduction::ClassMean`];
    /// a `Released` threshold must lie in `[0, 1]`.
    pub fn new(weighting: DiceWeighting) -> Result<Self, LossError> {
        if let DiceWeighting::Released { threshold } = weighting
            && !(0.0..=1.0).contains(&threshold)
        {
            return Err(LossError::Setting { name: "threshold", value: threshold, range: "[0, 1]" });
        }
        Ok(Self { weighting, reduction: DiceReduction::default(), sigma: DEFAULT_SIGMA, r_min: DEFAULT_R_MIN })
    }

    /// Replaces the reduction.
    pub fn with_reduction(self, reduction: DiceReduction) -> Self {
        Self { reduction, ..self }
    }

    /// Replaces the smooth term `σ` (must be finite and `> 0`, so no denominator is 0).
    pub fn with_sigma(self, sigma: f64) -> Result<Self, LossError> {
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(LossError::Setting { name: "sigma", value: sigma, range: "(0, inf)" });
        }
        Ok(Self { sigma, ..self })
    }

    /// Replaces the score clamp `r_min` of the paper's variants (must lie in `(0, 1]`).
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

    /// The reduction.
    pub fn reduction(&self) -> DiceReduction {
        self.reduction
    }

    /// The smooth term `σ`.
    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// The score clamp `r_min`.
    pub fn r_min(&self) -> f64 {
        self.r_min
    }

    /// The score the variant uses: `clamp(R, r_min, 1)` for the variants that divide by `R`,
    /// `clamp(R, 0, 1)` otherwise. A NaN score stays NaN: PGCM scores are IoUs and must be
    /// finite.
    pub fn clamp_scores(&self, scores: &Tensor) -> Tensor {
        let low = if self.weighting.divides_by_r() { self.r_min } else { 0.0 };
        scores.clamp(low, 1.0)
    }

    /// The per-sample weight `w(R)` `[B]` the released trainer also puts on the evidential
    /// loss: `Some` under [`DiceWeighting::Released`] (with its threshold), `None` otherwise.
    pub fn sample_weights(&self, scores: &Tensor) -> Option<Tensor> {
        match self.weighting {
            DiceWeighting::Released { threshold } => Some(released_weight(&self.clamp_scores(scores), threshold)),
            _ => None,
        }
    }

    /// The loss of each sample, `[B]`: `probs` and `labels` are `[B, C, H, W]` (probabilities
    /// and 0/1 labels), `scores` is `R`, `[B]` (moved to `probs`' device and kind); `None` means
    /// every sample is real (`R = 1`). The formula per variant is on [`DiceWeighting`].
    pub fn per_sample(&self, probs: &Tensor, labels: &Tensor, scores: Option<&Tensor>) -> Result<Tensor, LossError> {
        if self.reduction == DiceReduction::Batch {
            return Err(LossError::Combination(
                "the batch Dice reduction gives one loss for the whole batch, not one per sample".into(),
            ));
        }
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
        // Per class: sums over cells, [B, C], and R as [B, 1]; pooled: sums over all, [B].
        let (dims, r, smooth): (&[i64], Tensor, f64) = match self.reduction {
            DiceReduction::ClassMean => (&[2, 3], r.unsqueeze(1), self.sigma),
            DiceReduction::Pooled | DiceReduction::Batch => (&[1, 2, 3], r, 0.0),
        };
        let inter = (probs * &labels).sum_dim_intlist(dims, false, kind);
        let mass = probs.sum_dim_intlist(dims, false, kind);
        let labelled = labels.sum_dim_intlist(dims, false, kind);
        let sigma = self.sigma;
        let coefficient = || (2.0 * &inter + smooth) / (&mass + &labelled + sigma);
        let loss = match self.weighting {
            DiceWeighting::Plain => 1.0 - coefficient(),
            DiceWeighting::Released { threshold } => released_weight(&r, threshold) * (1.0 - coefficient()),
            DiceWeighting::Paper => 1.0 - coefficient() / &r,
            DiceWeighting::PaperHinge => {
                let paper: Tensor = 1.0 - coefficient() / &r;
                paper.relu()
            }
            DiceWeighting::M1 => scaled_prediction(&inter, &mass, &labelled, &r, smooth, sigma),
            DiceWeighting::M2 => scaled_prediction(&inter, &mass, &labelled, &(2.0 - &r), smooth, sigma),
        };
        Ok(match self.reduction {
            DiceReduction::ClassMean => loss.mean_dim(1, false, kind),
            DiceReduction::Pooled | DiceReduction::Batch => loss,
        })
    }

    /// The batch loss: the mean of [`DiceLoss::per_sample`] over the batch,
    /// `(1/B) sum_b loss_b`, or under [`DiceReduction::Batch`] HierDAMap's one ratio per class
    /// over the whole batch.
    pub fn forward(&self, probs: &Tensor, labels: &Tensor, scores: Option<&Tensor>) -> Result<Tensor, LossError> {
        if self.reduction == DiceReduction::Batch {
            return self.batch(probs, labels, scores);
        }
        Ok(self.per_sample(probs, labels, scores)?.mean(probs.kind()))
    }

    /// [`DiceReduction::Batch`]: `1 - mean_k 2 sum_b w_b I_bk / (sum_b w_b (Π_bk + Λ_bk) + 1e-5)`,
    /// `w_b = w(R_b)` under the released weighting, 1 under plain.
    ///
    /// ```
    /// use nrseg::loss::{DiceLoss, DiceReduction, DiceWeighting};
    /// use tch::Tensor;
    /// // Two samples of one class and one cell each: (P, L) = (0.5, 1) and (0.5, 0).
    /// let p = Tensor::from_slice(&[0.5_f64, 0.5]).view([2, 1, 1, 1]);
    /// let l = Tensor::from_slice(&[1.0_f64, 0.0]).view([2, 1, 1, 1]);
    /// let d = DiceLoss::new(DiceWeighting::Plain).unwrap().with_reduction(DiceReduction::Batch);
    /// let loss = d.forward(&p, &l, None).unwrap().double_value(&[]);
    /// assert!((loss - (1.0 - 1.0 / (2.0 + 1e-5))).abs() < 1e-12);
    /// ```
    fn batch(&self, probs: &Tensor, labels: &Tensor, scores: Option<&Tensor>) -> Result<Tensor, LossError> {
        let [batch, ..] = expect_bchw("probabilities", probs)?;
        expect_shape("labels", labels, &probs.size())?;
        let kind = probs.kind();
        let labels = labels.to_kind(kind);
        let weights = match (self.weighting, scores) {
            (DiceWeighting::Plain, _) | (DiceWeighting::Released { .. }, None) => None,
            (DiceWeighting::Released { threshold }, Some(r)) => {
                expect_shape("scores", r, &[batch])?;
                let r = self.clamp_scores(&r.to_device(probs.device()).to_kind(kind));
                Some(released_weight(&r, threshold).view([batch, 1]))
            }
            (w, _) => {
                return Err(LossError::Combination(format!(
                    "the batch Dice reduction takes the plain or the released weighting, not {w:?}"
                )));
            }
        };
        let sums = |t: &Tensor| {
            let per_sample = t.sum_dim_intlist([2_i64, 3].as_slice(), false, kind);
            let weighted = match &weights {
                Some(w) => per_sample * w,
                None => per_sample,
            };
            weighted.sum_dim_intlist([0_i64].as_slice(), false, kind)
        };
        let inter = sums(&(probs * &labels));
        let union = sums(&(probs + &labels));
        let dice: Tensor = 2.0 * inter / (union + BATCH_EPSILON);
        let loss: Tensor = 1.0 - dice.mean(kind);
        Ok(loss)
    }
}

/// `1 - (2 q I + s) / (q Π + Λ + σ)`: M1 with `q = R`, M2 with `q = 2 - R`.
fn scaled_prediction(inter: &Tensor, mass: &Tensor, labelled: &Tensor, q: &Tensor, smooth: f64, sigma: f64) -> Tensor {
    1.0 - (2.0 * q * inter + smooth) / (q * mass + labelled + sigma)
}

/// The released code's synthetic-sample weight `w(R) = 1 if R > threshold else R`, elementwise.
/// The released trainer multiplies both the Dice and the evidential loss by it
/// ([`DiceLoss::sample_weights`] gives it for the evidential loss).
///
/// ```
/// use tch::Tensor;
/// let r = Tensor::from_slice(&[0.9_f64, 0.85, 0.3, 0.0]);
/// let w = nrseg::loss::released_weight(&r, 0.85);
/// assert_eq!(Vec::<f64>::try_from(&w).unwrap(), [1.0, 0.85, 0.3, 0.0]);
/// ```
pub fn released_weight(scores: &Tensor, threshold: f64) -> Tensor {
    scores.where_scalarother(&scores.le(threshold), 1.0)
}
