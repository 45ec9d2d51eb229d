//! The training losses: PGCM-weighted Dice on the multinomial head, the HLSE evidential
//! loss (type-II ML plus annealed KL) on the Dirichlet head, and the release's LiDAR depth
//! cross-entropy on the camera encoder's depth distribution. Every function is plain `tch`
//! tensor code: differentiable, batched, and on whatever device its inputs live.
//!
//! The equations, reductions and defaults are collected in `docs/losses.md`.

mod depth;
mod dice;
mod evidential;
mod kl;

pub use depth::{DEPTH_BIN_WEIGHTS, DepthLoss};
pub use dice::{
    BATCH_EPSILON, DEFAULT_R_MIN, DEFAULT_SIGMA, DiceLoss, DiceReduction, DiceWeighting, RELEASED_THRESHOLD,
    RELEASED_THRESHOLD_NIGHT, RELEASED_THRESHOLD_RAIN, released_threshold_named, released_weight,
};
pub use evidential::{EdlReduction, EvidentialLoss, HlseLoss, dirichlet_alpha, evidence, type2_ml_loss};
pub use kl::{KlAnnealing, kl_to_uniform, remove_true_evidence};
