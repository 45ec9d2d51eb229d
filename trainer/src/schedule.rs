//! The schedules of a run, as functions of the 0-based iteration `it` (the number of
//! optimiser steps done before this one) and the run's total `I` iterations.
//!
//! | what | paper (default) | released code (option) |
//! |---|---|---|
//! | learning rate | PolyLR: `(lr0 - lr_min) (1 - it / I)^0.9 + lr_min`, `lr_min = 1e-5` | same, `lr_min = 0` |
//! | `β`, target-loss weight | `0.1 r(it, I / 2)` | `min(0.002 + 0.1 r(it, floor(0.7 N)), 0.1)` |
//! | EMA momentum | `0.99` | `min(1 - 1 / (it + 1), 0.999)`, `it` 0-based |
//! | KL weight `λ_k` | `min(1, it / I)` ([`crate::loss::KlAnnealing`]) | same |
//!
//! `r(t, T) = exp(-5 (1 - min(t, T) / T)^2)` is the sigmoid-shaped ramp-up of Laine and Aila
//! (2017): `e^-5 ≈ 0.0067` at `t = 0`, 1 from `t = T` on. The paper's `β` "starts at 0 and
//! increases to 0.1 when the training round is halfway through": `T = I / 2`, starting at
//! `0.1 e^-5 ≈ 6.7e-4`.
//!
//! The released `train_UDA.py` ramps over `uplr = int(0.7 datalen)`, where `datalen` is the
//! number of labelled training **samples** `N` (not iterations: at batch 12 the ramp spans
//! 8.4 epochs), and updates the teacher after the optimiser step of iteration `it` with
//! `alpha = min(1 - 1 / (it + 1), 0.999)`, so the first update (`it = 0`, `alpha = 0`) copies
//! the student. Its PolyLR (`tools.py` `max(lr0 (1 - it / I)^0.9, min_lr)`, called with
//! `min_lr = 0`) is mmcv's form above with `lr_min = 0`.

use serde::{Deserialize, Serialize};

/// `r(t, T) = exp(-5 (1 - min(t, T) / T)^2)`; 1 when `T <= 0`.
///
/// ```
/// use nrseg::schedule::sigmoid_rampup;
/// assert_eq!(sigmoid_rampup(50.0, 50.0), 1.0);
/// assert!((sigmoid_rampup(0.0, 50.0) - (-5.0_f64).exp()).abs() < 1e-15);
/// ```
pub fn sigmoid_rampup(t: f64, length: f64) -> f64 {
    if length <= 0.0 {
        return 1.0;
    }
    let phase = 1.0 - t.clamp(0.0, length) / length;
    (-5.0 * phase * phase).exp()
}

/// PolyLR: `(lr0 - lr_min) (1 - it / I)^power + lr_min` (mmcv's form, reaching `lr_min` at
/// `it = I`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PolyLr {
    /// Initial learning rate.
    pub lr: f64,
    /// Final learning rate.
    pub min_lr: f64,
    /// Exponent.
    pub power: f64,
}

impl PolyLr {
    /// The learning rate at iteration `it` of `total`.
    ///
    /// ```
    /// let s = nrseg::schedule::PolyLr { lr: 3e-3, min_lr: 1e-5, power: 0.9 };
    /// assert_eq!(s.at(0, 100), 3e-3);
    /// assert_eq!(s.at(100, 100), 1e-5);
    /// ```
    pub fn at(&self, it: u64, total: u64) -> f64 {
        let progress = if total == 0 { 1.0 } else { (it as f64 / total as f64).min(1.0) };
        (self.lr - self.min_lr) * (1.0 - progress).powf(self.power) + self.min_lr
    }
}

/// How `β`, the weight of the target-domain losses, ramps up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ConsistencySchedule {
    /// `β = β_max r(it, I / 2)`, `β_max = 0.1` (the paper).
    Paper,
    /// `β = min(0.002 + 0.1 r(it, floor(0.7 N)), 0.1)` (the release; `N` labelled training
    /// samples).
    Released,
}

impl ConsistencySchedule {
    /// `β` at iteration `it` of `total`, with `labelled` labelled training samples (`N`, the
    /// released ramp's unit) and the paper's maximum `beta_max`.
    ///
    /// ```
    /// use nrseg::schedule::ConsistencySchedule;
    /// // 1000 labelled samples: the released ramp ends at iteration 700.
    /// assert_eq!(ConsistencySchedule::Released.beta(700, 100, 1000, 0.1), 0.1);
    /// assert_eq!(ConsistencySchedule::Paper.beta(50, 100, 1000, 0.1), 0.1);
    /// ```
    pub fn beta(&self, it: u64, total: u64, labelled: u64, beta_max: f64) -> f64 {
        match self {
            ConsistencySchedule::Paper => beta_max * sigmoid_rampup(it as f64, total as f64 / 2.0),
            ConsistencySchedule::Released => {
                let length = (0.7 * labelled as f64).floor();
                (0.002 + 0.1 * sigmoid_rampup(it as f64, length)).min(0.1)
            }
        }
    }
}

/// The teacher's EMA momentum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EmaSchedule {
    /// A constant momentum (`--ema-momentum`, 0.99 in the paper).
    Fixed,
    /// `min(1 - 1 / (it + 1), 0.999)` after the step of the 0-based iteration `it` (the
    /// release): the first update copies the student, then the teacher averages all steps so
    /// far until the momentum reaches 0.999.
    Released,
}

impl EmaSchedule {
    /// The momentum of the update after the optimiser step of the 0-based iteration `it`.
    ///
    /// ```
    /// use nrseg::schedule::EmaSchedule;
    /// assert_eq!(EmaSchedule::Released.momentum(0, 0.99), 0.0);
    /// assert_eq!(EmaSchedule::Released.momentum(1, 0.99), 0.5);
    /// assert_eq!(EmaSchedule::Released.momentum(100_000, 0.99), 0.999);
    /// assert_eq!(EmaSchedule::Fixed.momentum(0, 0.99), 0.99);
    /// ```
    pub fn momentum(&self, it: u64, fixed: f64) -> f64 {
        match self {
            EmaSchedule::Fixed => fixed,
            EmaSchedule::Released => (1.0 - 1.0 / (it as f64 + 1.0)).min(0.999),
        }
    }
}
