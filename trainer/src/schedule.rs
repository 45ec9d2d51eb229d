//! The schedules of a run, as functions of the 0-based iteration `it` (the number of
//! optimiser steps done before this one) and the run's total `I` iterations.
//!
//! | what | paper (default) | released code (option) |
//! |---|---|---|
//! | learning rate | PolyLR: `(lr0 - lr_min) (1 - it / I)^0.9 + lr_min` | same |
//! | `β`, target-loss weight | `0.1 r(it, I / 2)` | `min(0.002 + 0.1 r(it, 0.7 E), 0.1)` |
//! | EMA momentum | `0.99` | `min(1 - 1 / (s + 1), 0.999)`, `s = it + 1` steps taken |
//! | KL weight `λ_k` | `min(1, it / I)` ([`crate::loss::KlAnnealing`]) | same |
//!
//! `r(t, T) = exp(-5 (1 - min(t, T) / T)^2)` is the sigmoid-shaped ramp-up of Laine and Aila
//! (2017): `e^-5 ≈ 0.0067` at `t = 0`, 1 from `t = T` on. The paper's `β` "starts at 0 and
//! increases to 0.1 when the training round is halfway through": `T = I / 2`, starting at
//! `0.1 e^-5 ≈ 6.7e-4`. `E` is the number of iterations per epoch.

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
    /// `β = min(0.002 + 0.1 r(it, 0.7 E), 0.1)` (the release; `E` iterations per epoch).
    Released,
}

impl ConsistencySchedule {
    /// `β` at iteration `it` of `total`, with `epoch` iterations per epoch and the paper's
    /// maximum `beta_max`.
    pub fn beta(&self, it: u64, total: u64, epoch: u64, beta_max: f64) -> f64 {
        match self {
            ConsistencySchedule::Paper => beta_max * sigmoid_rampup(it as f64, total as f64 / 2.0),
            ConsistencySchedule::Released => (0.002 + 0.1 * sigmoid_rampup(it as f64, 0.7 * epoch as f64)).min(0.1),
        }
    }
}

/// The teacher's EMA momentum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum EmaSchedule {
    /// A constant momentum (`--ema-momentum`, 0.99 in the paper).
    Fixed,
    /// `min(1 - 1 / (s + 1), 0.999)` after `s` steps (the release): the teacher follows the
    /// student closely at first.
    Released,
}

impl EmaSchedule {
    /// The momentum of the update after step `steps` (1 after the first optimiser step).
    ///
    /// ```
    /// use nrseg::schedule::EmaSchedule;
    /// assert_eq!(EmaSchedule::Released.momentum(1, 0.99), 0.5);
    /// assert_eq!(EmaSchedule::Released.momentum(100_000, 0.99), 0.999);
    /// assert_eq!(EmaSchedule::Fixed.momentum(1, 0.99), 0.99);
    /// ```
    pub fn momentum(&self, steps: u64, fixed: f64) -> f64 {
        match self {
            EmaSchedule::Fixed => fixed,
            EmaSchedule::Released => (1.0 - 1.0 / (steps as f64 + 1.0)).min(0.999),
        }
    }
}
