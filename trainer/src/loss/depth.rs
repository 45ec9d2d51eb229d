//! The LiDAR depth loss of the NRSeg release (`train_UDA.py`: `DepthLoss(depth_weights)`, the
//! class of the authors' `tools.py`, published in HierDAMap's), on the camera encoder's depth
//! distribution `p` `[B, N, D, fH, fW]` (the softmax over the `D` bins) and the LiDAR
//! occupancy `o` of the same shape ([`crate::data::lidar`]):
//!
//! ```text
//! cells  = { (b, n, i, j) : sum_d o_d > 0  and  min_d p_d > 0 }      (filter_empty)
//! t_d    = o_d / sum_d o_d                                           (gt_type 'probability')
//! loss   = mean over cells of  sum_d w_d (-t_d log p_d)              (cross_entropy with weights)
//! ```
//!
//! `w` are the release's 41 per-bin weights [`DEPTH_BIN_WEIGHTS`] (2.4 for 4 m, 1.0 near 6 m,
//! rising to 28 for 43-44 m). Without any cell the release's mean is NaN and it skips the term
//! (`if d_isnan: loss_nan_counter += 1 else: loss = loss + loss_d`); here the loss is then
//! `None`.

use tch::Tensor;

use crate::error::{LossError, expect_shape};

/// The release's per-bin weights of the depth cross-entropy, bins 4, 5, ..., 44 m
/// (`train_UDA.py`, `depth_weights`).
pub const DEPTH_BIN_WEIGHTS: [f64; 41] = [
    2.4, 1.2, 1.0, 1.1, 1.2, 1.4, 1.8, 2.3, 2.7, 3.5, 3.6, 3.9, 4.8, 5.8, 5.4, 5.3, 5.0, 5.4, 5.3, 5.9, 6.5, 7.0, 7.5,
    7.5, 8.5, 10.3, 10.9, 9.8, 11.5, 13.1, 15.1, 15.1, 16.3, 16.3, 17.8, 19.6, 21.8, 24.5, 24.5, 28.0, 28.0,
];

/// The weighted depth cross-entropy (module docs).
///
/// ```
/// use nrseg::loss::DepthLoss;
/// use tch::Tensor;
/// // One cell, two bins: p = (0.25, 0.75); points in both bins: t = (1/2, 1/2).
/// let p = Tensor::from_slice(&[0.25_f64, 0.75]).view([1, 1, 2, 1, 1]);
/// let o = Tensor::from_slice(&[1.0_f64, 1.0]).view([1, 1, 2, 1, 1]);
/// let loss = DepthLoss::new(vec![2.0, 1.0]).forward(&p, &o).unwrap().unwrap().double_value(&[]);
/// let expected = 2.0 * -0.5 * 0.25_f64.ln() + 1.0 * -0.5 * 0.75_f64.ln();
/// assert!((loss - expected).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct DepthLoss {
    weights: Vec<f64>,
}

impl Default for DepthLoss {
    /// The release's [`DEPTH_BIN_WEIGHTS`].
    fn default() -> Self {
        DepthLoss::new(DEPTH_BIN_WEIGHTS.to_vec())
    }
}

impl DepthLoss {
    /// A depth loss with one weight per bin.
    pub fn new(weights: Vec<f64>) -> Self {
        DepthLoss { weights }
    }

    /// The per-bin weights.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The loss of depth probabilities `[B, N, D, fH, fW]` against occupancy of the same shape;
    /// `None` when no cell has a point (the release skips the term then).
    pub fn forward(&self, depth: &Tensor, occupancy: &Tensor) -> Result<Option<Tensor>, LossError> {
        let size = depth.size();
        if size.len() != 5 || size[2] != self.weights.len() as i64 {
            return Err(LossError::Shape {
                what: "depth probabilities",
                expected: format!("[B, N, {}, fH, fW]", self.weights.len()),
                actual: size,
            });
        }
        expect_shape("depth occupancy", occupancy, &size)?;
        let bins = size[2];
        let kind = depth.kind();
        let p = depth.permute([0, 1, 3, 4, 2]).reshape([-1, bins]);
        let o = occupancy.to_kind(kind).permute([0, 1, 3, 4, 2]).reshape([-1, bins]);
        let counts = o.sum_dim_intlist([1_i64].as_slice(), false, kind);
        let keep = counts.gt(0.0).logical_and(&p.amin([1_i64].as_slice(), false).gt(0.0));
        let rows = keep.nonzero().squeeze_dim(1);
        if rows.size()[0] == 0 {
            return Ok(None);
        }
        let (p, o) = (p.index_select(0, &rows), o.index_select(0, &rows));
        let t = &o / o.sum_dim_intlist([1_i64].as_slice(), true, kind);
        let w = Tensor::from_slice(&self.weights).to_kind(kind).to_device(depth.device());
        let per_cell = (-(t * p.log())).matmul(&w);
        Ok(Some(per_cell.mean(kind)))
    }
}
