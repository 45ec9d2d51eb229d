//! The evidential (Dirichlet) loss of BiDPP: the type-II maximum-likelihood loss plus the
//! annealed KL term, computed per HLSE cluster and summed over clusters (the paper's
//! Algorithm 1). A nested cluster ([`crate::hlse::Cluster::parent`]) contributes only on the
//! cells where its parent cluster has a labelled member.

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::error::{LossError, expect_shape};
use crate::hlse::ClusterConfig;
use crate::loss::kl::{kl_to_uniform, remove_true_evidence};

/// Evidence `e = ReLU(D_d)`.
pub fn evidence(dirichlet_logits: &Tensor) -> Tensor {
    dirichlet_logits.relu()
}

/// Dirichlet parameters `α = ReLU(D_d) + 1`.
///
/// ```
/// use tch::Tensor;
/// let alpha = nrseg::loss::dirichlet_alpha(&Tensor::from_slice(&[-2.0_f64, 0.5]));
/// assert_eq!(Vec::<f64>::try_from(&alpha).unwrap(), [1.0, 1.5]);
/// ```
pub fn dirichlet_alpha(dirichlet_logits: &Tensor) -> Tensor {
    evidence(dirichlet_logits) + 1.0
}

/// The type-II maximum-likelihood loss over the `n` categories of dimension 1 (the paper's
/// `Loss_e^{G_m}` at one cell): `sum_j y_j (log S - log α_j)`, `S = sum_j α_j`. Dimension 1 is
/// removed from the output.
///
/// ```
/// use tch::Tensor;
/// // α = [3, 1], y = [1, 0]: S = 4, loss = log(4 / 3).
/// let alpha = Tensor::from_slice(&[3.0_f64, 1.0]).view([1, 2]);
/// let y = Tensor::from_slice(&[1.0_f64, 0.0]).view([1, 2]);
/// let loss = nrseg::loss::type2_ml_loss(&alpha, &y).double_value(&[0]);
/// assert!((loss - (4.0_f64 / 3.0).ln()).abs() < 1e-12);
/// ```
pub fn type2_ml_loss(alpha: &Tensor, targets: &Tensor) -> Tensor {
    let kind = alpha.kind();
    let log_strength = alpha.sum_dim_intlist(1, true, kind).log();
    (targets * (log_strength - alpha.log())).sum_dim_intlist(1, false, kind)
}

/// The two parts of the evidential loss and their annealed sum, each a scalar.
#[derive(Debug)]
pub struct EvidentialLoss {
    /// The type-II term, reduced as in [`HlseLoss::forward`].
    pub ml: Tensor,
    /// The KL term before the annealing weight, reduced the same way.
    pub kl: Tensor,
    /// `ml + λ_k kl`.
    pub total: Tensor,
}

/// How the per-cell evidential terms are reduced over the `H x W` cells of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EdlReduction {
    /// `(1/(H W)) sum_{h,w}`: O(1) per cell like the Dice loss, so `λ3` balances the heads at
    /// any grid size (the default).
    #[default]
    Mean,
    /// `sum_{h,w}`, Algorithm 1 as written (40 000 times `Mean` on a 200 x 200 grid).
    Sum,
}

/// HLSE evidential loss over a [`ClusterConfig`].
///
/// ```
/// use nrseg::{hlse::ClusterConfig, loss::HlseLoss};
/// use tch::{Device, Kind, Tensor};
///
/// let hlse = HlseLoss::new(ClusterConfig::nuscenes_default());
/// let logits = Tensor::zeros([2, 6, 4, 4], (Kind::Float, Device::Cpu));
/// let labels = Tensor::zeros([2, 6, 4, 4], (Kind::Float, Device::Cpu));
/// // No evidence anywhere and nothing labelled: every cell is "none" of the top-level
/// // clusters, costing log S = log 3 (ground) + log 2 (carpark); the nested markings count
/// // only on ground cells, of which there are none. α̃ = 1, so KL = 0.
/// let loss = hlse.forward(&logits, &labels, 1.0, None).unwrap();
/// assert!((loss.total.double_value(&[]) - 6.0_f64.ln()).abs() < 1e-6);
/// assert_eq!(loss.kl.double_value(&[]), 0.0);
/// ```
#[derive(Debug, Clone)]
pub struct HlseLoss {
    clusters: ClusterConfig,
    reduction: EdlReduction,
}

impl HlseLoss {
    /// The loss over `clusters`, reduced with [`EdlReduction::Mean`].
    pub fn new(clusters: ClusterConfig) -> Self {
        Self { clusters, reduction: EdlReduction::default() }
    }

    /// Replaces the reduction over cells.
    pub fn with_reduction(self, reduction: EdlReduction) -> Self {
        Self { reduction, ..self }
    }

    /// The clusters.
    pub fn clusters(&self) -> &ClusterConfig {
        &self.clusters
    }

    /// The evidential loss of Dirichlet logits `D_d` against 0/1 labels, both `[B, C, H, W]`,
    /// with KL weight `λ_k` (from [`crate::loss::KlAnnealing::weight`]) and optional per-sample
    /// weights `w`, `[B]` (default 1; the released trainer passes
    /// [`crate::loss::released_weight`]):
    ///
    /// ```text
    /// ml_b(h,w) = sum_m g_m(h,w) sum_{j in G_m} y_j log(S_m / α_j)
    /// kl_b(h,w) = sum_m g_m(h,w) KL(Dir(α̃_m) || Dir(1)),   α̃_m = y + (1 - y) α_m
    /// ml = (1/B) sum_b w_b (1/(H W)) sum_{h,w} ml_b(h,w)      (kl likewise; no 1/(H W) with
    ///                                                           EdlReduction::Sum)
    /// total = ml + λ_k kl
    /// ```
    ///
    /// `g_m = 1` for a top-level cluster; for a nested one, `g_m(h,w) = max_{j in parent} y_j`,
    /// the cells where its parent has a labelled member (the release's `get_inv_gt` restricts
    /// the markings to the ground so). Algorithm 1 sums over cells; the default mean over cells
    /// keeps the term per cell, O(1) like the Dice loss, so `λ_3` balances them at any grid
    /// size. Each cluster's categories include its none state where its
    /// [`crate::hlse::NoneRule`] asks for one.
    pub fn forward(
        &self,
        dirichlet_logits: &Tensor,
        labels: &Tensor,
        kl_weight: f64,
        sample_weight: Option<&Tensor>,
    ) -> Result<EvidentialLoss, LossError> {
        let [batch, ..] = self.clusters.expect_logits(dirichlet_logits)?;
        expect_shape("labels", labels, &dirichlet_logits.size())?;
        let kind = dirichlet_logits.kind();
        let weight = match sample_weight {
            Some(w) => {
                expect_shape("sample weights", w, &[batch])?;
                Some(w.to_device(dirichlet_logits.device()).to_kind(kind))
            }
            None => None,
        };
        let labels = labels.to_kind(kind);
        let alpha = dirichlet_alpha(dirichlet_logits);
        let (mut ml, mut kl) = (Vec::new(), Vec::new());
        for (m, cluster) in self.clusters.clusters().iter().enumerate() {
            let alpha_m = cluster.alpha(&alpha);
            let y_m = cluster.targets(&labels);
            let (ml_m, kl_m) = (type2_ml_loss(&alpha_m, &y_m), kl_to_uniform(&remove_true_evidence(&alpha_m, &y_m)));
            let region = self.clusters.region(m, &labels);
            let restrict = |t: Tensor| if let Some(g) = &region { t * g } else { t };
            ml.push(restrict(ml_m));
            kl.push(restrict(kl_m));
        }
        let reduction = self.reduction;
        let reduce = |terms: Vec<Tensor>| {
            let cells = Tensor::stack(&terms, 0).sum_dim_intlist(0, false, kind);
            let per_sample = match reduction {
                EdlReduction::Mean => cells.mean_dim(&[1_i64, 2][..], false, kind),
                EdlReduction::Sum => cells.sum_dim_intlist(&[1_i64, 2][..], false, kind),
            };
            match &weight {
                Some(w) => (per_sample * w).mean(kind),
                None => per_sample.mean(kind),
            }
        };
        let (ml, kl) = (reduce(ml), reduce(kl));
        let total = &ml + kl_weight * &kl;
        Ok(EvidentialLoss { ml, kl, total })
    }
}
