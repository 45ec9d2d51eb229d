//! The KL regulariser of evidential deep learning and its annealing schedule.
//!
//! All functions treat dimension 1 as the Dirichlet's category dimension, so they work on
//! `[B, n]` as well as on per-cell `[B, n, H, W]` tensors.

use tch::Tensor;

/// Removes the evidence of the labelled categories: `α̃ = y + (1 - y) α` (Sensoy et al. 2018).
/// A labelled category gets `α̃ = 1` (no evidence), so the KL term only penalises evidence for
/// the categories the cell does *not* belong to.
///
/// ```
/// use tch::Tensor;
/// let alpha = Tensor::from_slice(&[3.0_f64, 2.0]).view([1, 2]);
/// let y = Tensor::from_slice(&[1.0_f64, 0.0]).view([1, 2]);
/// let tilde = nrseg::loss::remove_true_evidence(&alpha, &y);
/// assert_eq!(Vec::<f64>::try_from(&tilde.view([2])).unwrap(), [1.0, 2.0]);
/// ```
pub fn remove_true_evidence(alpha: &Tensor, targets: &Tensor) -> Tensor {
    targets + (1.0 - targets) * alpha
}

/// `KL(Dir(α) || Dir(1, ..., 1))` over the `n` categories of dimension 1:
///
/// ```text
/// KL = lgamma(S) - sum_j lgamma(α_j) - lgamma(n) + sum_j (α_j - 1) (digamma(α_j) - digamma(S)),
/// S = sum_j α_j
/// ```
///
/// It is 0 exactly when every `α_j = 1` and positive otherwise. The output has dimension 1
/// removed. Pass `α̃` from [`remove_true_evidence`] for the paper's `Loss_kl`.
///
/// ```
/// use tch::Tensor;
/// let ones = Tensor::ones([1, 3], (tch::Kind::Double, tch::Device::Cpu));
/// assert_eq!(nrseg::loss::kl_to_uniform(&ones).double_value(&[0]), 0.0);
/// ```
pub fn kl_to_uniform(alpha: &Tensor) -> Tensor {
    let kind = alpha.kind();
    let strength = alpha.sum_dim_intlist(1, true, kind);
    let per_category = (alpha - 1.0) * (alpha.digamma() - strength.digamma()) - alpha.lgamma();
    // lgamma(n) through the same kernel as lgamma(S), so KL is exactly 0 when S = n.
    let n = alpha.size()[1] as f64;
    let lgamma_n = Tensor::from(n).to_kind(kind).to_device(alpha.device()).lgamma();
    strength.squeeze_dim(1).lgamma() - lgamma_n + per_category.sum_dim_intlist(1, false, kind)
}

/// The KL term's annealing weight `λ_k = min(1, it / I)` (the paper: current iteration over
/// the number of training iterations).
///
/// ```
/// let anneal = nrseg::loss::KlAnnealing::new(1000);
/// assert_eq!(anneal.weight(0), 0.0);
/// assert_eq!(anneal.weight(250), 0.25);
/// assert_eq!(anneal.weight(5000), 1.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct KlAnnealing {
    total_iterations: u64,
}

impl KlAnnealing {
    /// The schedule over `total_iterations` (`I`). `I = 0` means no annealing: `λ_k = 1` from
    /// the first iteration.
    pub fn new(total_iterations: u64) -> Self {
        Self { total_iterations }
    }

    /// `λ_k = min(1, it / I)` (1 when `I = 0`).
    pub fn weight(&self, iteration: u64) -> f64 {
        if iteration >= self.total_iterations { 1.0 } else { iteration as f64 / self.total_iterations as f64 }
    }
}
