//! Hierarchical Local Semantic Exclusion (HLSE): the clusters of mutually exclusive classes a
//! Dirichlet is built over, and the per-class probability and uncertainty maps read from them.
//!
//! BEV classes overlap (a divider lies on drivable area), so one Dirichlet over all classes
//! would force their probabilities to compete. HLSE builds one Dirichlet per cluster `G_m` of
//! classes that are (nearly) mutually exclusive. Within a cluster of `K` classes:
//!
//! ```text
//! α_j = ReLU(D_d[j]) + 1 for j in G_m (plus α_none = 1 with NoneRule::ImplicitNone)
//! S   = sum of the cluster's α        n = number of categories (K, or K + 1 with a none state)
//! p_j = α_j / S                       u = n / S
//! ```
//!
//! A cell that carries none of the cluster's classes follows the cluster's [`NoneRule`].
//!
//! **Nesting.** A cluster may name a top-level `parent` cluster: its losses then count only on
//! the cells where a class of the parent is labelled (the release's `get_inv_gt` nests the
//! markings inside the ground region `drivable ∪ walkway`). Classes that overlap each other
//! (a divider crossing a crossing) must not share a cluster, or their type-II terms conflict.

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::error::{LossError, expect_bchw, expect_shape};
use crate::loss::dirichlet_alpha;

/// The uncertainty below which the evaluation reads the Dirichlet head as reliable.
pub const RELIABLE_UNCERTAINTY: f64 = 0.45;

/// What a cell that carries no class of a cluster is, for that cluster's Dirichlet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoneRule {
    /// The Dirichlet has one more category, "none of the cluster", whose evidence is fixed at 0
    /// (`α_none = 1`, no extra head channel) and which is the cell's target when no member is
    /// labelled (`y_none = 1 - max_j y_j`). So `S = 1 + sum_{j in G} α_j`, `n = K + 1`, and a
    /// background cell is supervised by the type-II loss `log S` from the first iteration.
    /// This is the default; `docs/losses.md` gives the reasoning.
    ImplicitNone,
    /// Algorithm 1 as written: the Dirichlet covers the members only (`n = K`); a cell with no
    /// member labelled has `y = 0`, so its type-II term vanishes and only the (annealed) KL term
    /// on `α̃ = α` pulls its evidence to 0. Needs `K >= 2`.
    KlOnly,
}

/// One cluster `G_m` of mutually exclusive classes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cluster {
    /// A name for reports and logs.
    pub name: String,
    /// The member classes, as channel indices of the Dirichlet head and the labels.
    pub classes: Vec<usize>,
    /// How a cell with no member class is treated.
    pub none: NoneRule,
    /// The top-level cluster whose labelled cells this one is restricted to (`None`: all cells).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parent: Option<String>,
}

impl Cluster {
    /// The number of Dirichlet categories `n`: `K`, plus 1 for [`NoneRule::ImplicitNone`].
    pub fn categories(&self) -> usize {
        self.classes.len() + usize::from(self.none == NoneRule::ImplicitNone)
    }

    /// The cluster's Dirichlet parameters `[B, n, H, W]` from the head's `α` `[B, C, H, W]`: the
    /// member channels in `classes` order, then `α_none = 1` for [`NoneRule::ImplicitNone`].
    pub fn alpha(&self, alpha: &Tensor) -> Tensor {
        let members = self.members(alpha);
        match self.none {
            NoneRule::KlOnly => members,
            NoneRule::ImplicitNone => {
                let none = members.narrow(1, 0, 1).ones_like();
                Tensor::cat(&[members, none], 1)
            }
        }
    }

    /// The cluster's targets `[B, n, H, W]` from 0/1 labels `[B, C, H, W]`: the member
    /// channels, then `y_none = 1 - max_{j in G} y_j` for [`NoneRule::ImplicitNone`].
    pub fn targets(&self, labels: &Tensor) -> Tensor {
        let members = self.members(labels);
        match self.none {
            NoneRule::KlOnly => members,
            NoneRule::ImplicitNone => {
                let none = 1.0 - members.amax(1, true);
                Tensor::cat(&[members, none], 1)
            }
        }
    }

    fn members(&self, t: &Tensor) -> Tensor {
        let index: Vec<i64> = self.classes.iter().map(|&c| c as i64).collect();
        t.index_select(1, &Tensor::from_slice(&index).to_device(t.device()))
    }
}

/// A cluster configuration that does not describe a partition of the classes.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    /// No classes at all.
    #[error("a cluster configuration needs at least one class")]
    NoClasses,
    /// A cluster with no member.
    #[error("cluster `{0}` has no classes")]
    Empty(String),
    /// A single-class cluster under [`NoneRule::KlOnly`]: its Dirichlet would have one category
    /// and `p = 1` everywhere.
    #[error("cluster `{0}` has one class and no none state: its Dirichlet would be constant")]
    Degenerate(String),
    /// A class index `>= num_classes`.
    #[error("cluster `{cluster}` names class {class}, but there are only {num_classes}")]
    OutOfRange {
        /// The cluster.
        cluster: String,
        /// The offending index.
        class: usize,
        /// The number of classes.
        num_classes: usize,
    },
    /// A class in two clusters (or twice in one).
    #[error("class {0} is in more than one cluster")]
    Duplicate(usize),
    /// A class in no cluster: it would get no evidential supervision and no probability map.
    #[error("class {0} is in no cluster")]
    Uncovered(usize),
    /// A `parent` that names no cluster, the cluster itself, or a nested cluster.
    #[error("cluster `{cluster}` names parent `{parent}`, which is not another top-level cluster")]
    Parent {
        /// The nested cluster.
        cluster: String,
        /// The parent it names.
        parent: String,
    },
}

/// The HLSE clusters: a partition of the `num_classes` classes into clusters of mutually
/// exclusive classes. Deserialising validates like [`ClusterConfig::new`].
///
/// ```
/// use nrseg::hlse::{Cluster, ClusterConfig, NoneRule};
/// let config: ClusterConfig = serde_json::from_str(
///     r#"{"num_classes": 3, "clusters": [
///         {"name": "a", "classes": [0, 2], "none": "implicit_none"},
///         {"name": "b", "classes": [1], "none": "implicit_none", "parent": "a"}]}"#,
/// ).unwrap();
/// assert_eq!(config.clusters()[0].categories(), 3);
/// assert_eq!(config.parent(1), Some(0));
/// assert!(serde_json::from_str::<ClusterConfig>(r#"{"num_classes": 3, "clusters": []}"#).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "ClusterSpec")]
pub struct ClusterConfig {
    num_classes: usize,
    clusters: Vec<Cluster>,
    /// Each cluster's parent, as an index into `clusters`.
    #[serde(skip_serializing)]
    parents: Vec<Option<usize>>,
}

#[derive(Deserialize)]
struct ClusterSpec {
    num_classes: usize,
    clusters: Vec<Cluster>,
}

impl TryFrom<ClusterSpec> for ClusterConfig {
    type Error = ClusterError;
    fn try_from(spec: ClusterSpec) -> Result<Self, ClusterError> {
        Self::new(spec.num_classes, spec.clusters)
    }
}

impl ClusterConfig {
    /// Checks that `clusters` partition `0..num_classes`: every class in exactly one cluster,
    /// no empty cluster, no single-class cluster without a none state, and every `parent` a
    /// different top-level cluster.
    pub fn new(num_classes: usize, clusters: Vec<Cluster>) -> Result<Self, ClusterError> {
        if num_classes == 0 {
            return Err(ClusterError::NoClasses);
        }
        let mut seen = vec![false; num_classes];
        for cluster in &clusters {
            if cluster.classes.is_empty() {
                return Err(ClusterError::Empty(cluster.name.clone()));
            }
            if cluster.categories() < 2 {
                return Err(ClusterError::Degenerate(cluster.name.clone()));
            }
            for &class in &cluster.classes {
                let slot = seen.get_mut(class).ok_or_else(|| ClusterError::OutOfRange {
                    cluster: cluster.name.clone(),
                    class,
                    num_classes,
                })?;
                if std::mem::replace(slot, true) {
                    return Err(ClusterError::Duplicate(class));
                }
            }
        }
        if let Some(class) = seen.iter().position(|&s| !s) {
            return Err(ClusterError::Uncovered(class));
        }
        let parents = clusters
            .iter()
            .map(|cluster| {
                let Some(parent) = &cluster.parent else { return Ok(None) };
                let index = clusters.iter().position(|c| &c.name == parent && c.name != cluster.name);
                match index {
                    Some(i) if clusters[i].parent.is_none() => Ok(Some(i)),
                    _ => Err(ClusterError::Parent { cluster: cluster.name.clone(), parent: parent.clone() }),
                }
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { num_classes, clusters, parents })
    }

    /// The parent of cluster `m` (an index into [`ClusterConfig::clusters`]).
    pub fn parent(&self, m: usize) -> Option<usize> {
        self.parents.get(m).copied().flatten()
    }

    /// Where cluster `m`'s losses count, `[B, H, W]` from labels `[B, C, H, W]`: the cells where
    /// a class of its parent is labelled; `None` for a top-level cluster (every cell).
    pub fn region(&self, m: usize, labels: &Tensor) -> Option<Tensor> {
        self.parent(m).map(|p| self.clusters[p].members(labels).amax(1, false))
    }

    /// The default for the 6 nuScenes classes in `pgcm::bev::BevClass::ALL` order (drivable 0,
    /// ped_crossing 1, walkway 2, stop_line 3, carpark 4, divider 5), every cluster with
    /// [`NoneRule::ImplicitNone`]. The rule (`docs/losses.md`): two classes share a cluster only
    /// if `nrseg-train label-stats` finds them exclusive (overlap fraction <= 1 %); a marking
    /// drawn on the road is nested in `ground`, as the release nests its markings.
    ///
    /// - `ground` = {drivable, walkway}: the paper's own example of exclusive classes (a road
    ///   surface is not a pavement); off-ground cells are its none state.
    /// - `ped_crossing`, `stop_line`, `divider`, one cluster each, nested in `ground`: dividers
    ///   cross crossings and run into stop lines; crossings and stop lines are kept apart until
    ///   measured on nuScenes (apart loses nothing if they are exclusive, together conflicts
    ///   where they meet); each is a binary Beta (member or none) on the ground cells.
    /// - `carpark`, top level: carpark areas often lie outside `road_segment ∪ lane ∪ walkway`,
    ///   so nesting them in `ground` would drop their supervision.
    pub fn nuscenes_default() -> Self {
        let cluster = |name: &str, classes: &[usize], parent: Option<&str>| Cluster {
            name: name.to_owned(),
            classes: classes.to_vec(),
            none: NoneRule::ImplicitNone,
            parent: parent.map(str::to_owned),
        };
        let ground = Some("ground");
        Self::new(
            pgcm::bev::BevClass::ALL.len(),
            vec![
                cluster("ground", &[0, 2], None),
                cluster("ped_crossing", &[1], ground),
                cluster("stop_line", &[3], ground),
                cluster("divider", &[5], ground),
                cluster("carpark", &[4], None),
            ],
        )
        .expect("the default clusters partition the 6 classes")
    }

    /// The number of classes `C` the clusters partition.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The clusters, in the order their losses are summed.
    pub fn clusters(&self) -> &[Cluster] {
        &self.clusters
    }

    /// The per-class Dirichlet probability and uncertainty maps from the Dirichlet head's
    /// logits `D_d`, `[B, C, H, W]`: for class `j` of cluster `G_m`, `p_j = α_j / S_m` and
    /// `u_j = n_m / S_m` (every class of a cluster shares its uncertainty).
    pub fn maps(&self, dirichlet_logits: &Tensor) -> Result<HlseMaps, LossError> {
        self.expect_logits(dirichlet_logits)?;
        let alpha = dirichlet_alpha(dirichlet_logits);
        let kind = alpha.kind();
        let (mut probability, mut uncertainty) = (Vec::new(), Vec::new());
        for cluster in &self.clusters {
            let alpha_m = cluster.alpha(&alpha);
            let strength = alpha_m.sum_dim_intlist(1, true, kind);
            let members = cluster.classes.len() as i64;
            probability.push(alpha_m.narrow(1, 0, members) / &strength);
            let u = (cluster.categories() as f64) / strength;
            uncertainty.push(u.expand([-1, members, -1, -1], false));
        }
        let order = Tensor::from_slice(&self.class_positions()).to_device(alpha.device());
        Ok(HlseMaps {
            probability: Tensor::cat(&probability, 1).index_select(1, &order),
            uncertainty: Tensor::cat(&uncertainty, 1).index_select(1, &order),
        })
    }

    /// Checks that Dirichlet logits are `[B, num_classes, H, W]` and returns their shape.
    pub(crate) fn expect_logits(&self, dirichlet_logits: &Tensor) -> Result<[i64; 4], LossError> {
        let shape = expect_bchw("Dirichlet logits", dirichlet_logits)?;
        if shape[1] != self.num_classes as i64 {
            return Err(LossError::Shape {
                what: "Dirichlet logits",
                expected: format!("[B, {}, H, W]", self.num_classes),
                actual: dirichlet_logits.size(),
            });
        }
        Ok(shape)
    }

    /// For each class, its channel in the clusters' concatenated member order.
    fn class_positions(&self) -> Vec<i64> {
        let mut positions = vec![0; self.num_classes];
        let members = self.clusters.iter().flat_map(|c| &c.classes);
        for (position, &class) in members.enumerate() {
            positions[class] = position as i64;
        }
        positions
    }
}

/// The evaluation's view of the Dirichlet head: per-class maps in class order.
#[derive(Debug)]
pub struct HlseMaps {
    /// `p_j = α_j / S_m`, `[B, C, H, W]`.
    pub probability: Tensor,
    /// `u = n_m / S_m` of each class's cluster, `[B, C, H, W]`, in `(0, 1]`.
    pub uncertainty: Tensor,
}

impl HlseMaps {
    /// Where the Dirichlet head is reliable: `u < threshold` (the evaluation uses
    /// [`RELIABLE_UNCERTAINTY`]), a boolean `[B, C, H, W]`.
    pub fn reliable(&self, threshold: f64) -> Tensor {
        self.uncertainty.lt(threshold)
    }

    /// The fused prediction: the Dirichlet probability where it is reliable, the multinomial
    /// head's `sigmoid(D_m)` elsewhere:
    /// `P_fused = p_e if u < threshold else P_m`, `[B, C, H, W]`.
    pub fn fuse(&self, multinomial_probs: &Tensor, threshold: f64) -> Result<Tensor, LossError> {
        expect_shape("multinomial probabilities", multinomial_probs, &self.probability.size())?;
        let p_m = multinomial_probs.to_kind(self.probability.kind());
        Ok(self.probability.where_self(&self.reliable(threshold), &p_m))
    }
}
