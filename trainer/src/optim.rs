//! AdamW (Loshchilov and Hutter 2019) on plain tensors, with gradient-norm clipping, so that its
//! moments can be saved and restored exactly ([`AdamW::state`], [`AdamW::load_state`]).
//!
//! PyTorch's `torch.optim.AdamW`, per parameter `θ` with gradient `g` at step `t` (1-based):
//!
//! ```text
//! θ <- θ (1 - lr λ)                              decoupled weight decay (λ = 0.01, every parameter)
//! m <- β1 m + (1 - β1) g                         β1 = 0.9
//! v <- β2 v + (1 - β2) g²                        β2 = 0.999
//! θ <- θ - (lr / (1 - β1^t)) m / (sqrt(v) / sqrt(1 - β2^t) + ε)      ε = 1e-8
//! ```
//!
//! Clipping (`torch.nn.utils.clip_grad_norm_`): with `n = sqrt(sum over all gradients of g²)`,
//! every gradient is multiplied by `max / (n + 1e-6)` when that is below 1 (the release:
//! `max = 5`). Parameters without a gradient are skipped, as PyTorch does.

use serde::{Deserialize, Serialize};
use tch::Tensor;
use tch::nn::VarStore;

/// AdamW's constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    /// `β1`.
    pub beta1: f64,
    /// `β2`.
    pub beta2: f64,
    /// `ε`.
    pub eps: f64,
    /// Decoupled weight decay `λ`.
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// PyTorch's defaults (`λ = 0.01`).
    fn default() -> Self {
        AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 }
    }
}

/// The optimiser over a store's trainable variables, in name order.
#[derive(Debug)]
pub struct AdamW {
    config: AdamWConfig,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

/// A saved optimiser state does not fit the model.
#[derive(Debug, thiserror::Error)]
#[error("optimizer state: {0}")]
pub struct OptimStateError(pub String);

impl AdamW {
    /// AdamW over the trainable variables of `vs`, moments at 0.
    pub fn new(vs: &VarStore, config: AdamWConfig) -> Self {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        AdamW { config, params, m, v, step: 0 }
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Clears every gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Scales the gradients so their global L2 norm is at most `max`; returns the norm before.
    pub fn clip_grad_norm(&self, max: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|(_, p)| p.grad()).filter(Tensor::defined).collect();
            if grads.is_empty() {
                return 0.0;
            }
            let squares: Vec<Tensor> = grads.iter().map(|g| g.square().sum(tch::Kind::Double)).collect();
            let norm = Tensor::stack(&squares, 0).sum(tch::Kind::Double).sqrt().double_value(&[]);
            let coef = max / (norm + 1e-6);
            if coef < 1.0 {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
            norm
        })
    }

    /// One AdamW step at learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2_sqrt = (1.0 - c.beta2.powi(t)).sqrt();
        tch::no_grad(|| {
            for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = p.g_mul_scalar_(1.0 - lr * c.weight_decay);
                let _ = m.g_mul_scalar_(c.beta1).g_add_(&(&g * (1.0 - c.beta1)));
                let _ = v.g_mul_scalar_(c.beta2).g_add_(&(g.square() * (1.0 - c.beta2)));
                let denom = v.sqrt() / bias2_sqrt + c.eps;
                let _ = p.g_sub_(&(&*m / &denom * (lr / bias1)));
            }
        });
    }

    /// The moments as named tensors (`adamw.m.<name>`, `adamw.v.<name>`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((format!("adamw.m.{name}"), m.shallow_clone()));
            out.push((format!("adamw.v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`] and the step count.
    pub fn load_state(
        &mut self,
        tensors: &std::collections::HashMap<String, Tensor>,
        steps: u64,
    ) -> Result<(), OptimStateError> {
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
            for (prefix, slot) in [("adamw.m", m), ("adamw.v", v)] {
                let key = format!("{prefix}.{name}");
                let saved = tensors.get(&key).ok_or_else(|| OptimStateError(format!("`{key}` is missing")))?;
                if saved.size() != slot.size() {
                    return Err(OptimStateError(format!(
                        "`{key}` has shape {:?}, expected {:?}",
                        saved.size(),
                        slot.size()
                    )));
                }
                tch::no_grad(|| slot.copy_(&saved.to_device(slot.device()).to_kind(slot.kind())));
            }
        }
        self.step = steps;
        Ok(())
    }
}
