//! The model's BatchNorm, synchronised over the ranks of a data-parallel run with `--sync-bn`.
//!
//! Per process (the default, as PyTorch's DDP and the single-GPU release have it), each rank
//! normalises with the statistics of its own share of the batch. With `--sync-bn`, while a
//! [`SyncScope`] is active on the training thread, every BatchNorm in training mode normalises
//! with the mean and variance of the global batch, as `torch.nn.SyncBatchNorm` does: two sums
//! over the ranks per layer ([`nrseg_dist::ProcessGroup::sum_differentiable`]), of the
//! channel sums and counts and then of the squared deviations from the global mean, both inside
//! autograd, so that the backward pass sums the statistics' gradients over the ranks too (a
//! forward-only all-reduce would give each rank the wrong gradient). N ranks of batch B then
//! take the step one process of batch N x B takes, BatchNorm in training mode included. The
//! running statistics are updated from the global ones (the variance unbiased, by the global
//! count), so every rank keeps the same. Evaluation mode, `--freeze-bn` and runs of one process
//! use libtorch's BatchNorm unchanged.

use std::cell::RefCell;
use std::rc::Rc;

use nrseg_dist::{DistError, ProcessGroup};
use tch::Tensor;
use tch::nn::{self, ModuleT};

/// A 2D BatchNorm: tch's, whose variables (and so checkpoints and `--pretrained` files) it
/// keeps, with its constants for the synchronised path.
#[derive(Debug)]
pub struct Bn {
    inner: nn::BatchNorm,
    momentum: f64,
    eps: f64,
}

impl Bn {
    /// Wraps `inner`, made with `momentum` and `eps`.
    pub fn new(inner: nn::BatchNorm, momentum: f64, eps: f64) -> Self {
        Bn { inner, momentum, eps }
    }

    /// The global batch's normalisation of `xs` (`[N, C, H, W]`).
    fn synced(&self, xs: &Tensor, group: &ProcessGroup) -> Result<Tensor, DistError> {
        let c = xs.size()[1];
        let dims: &[i64] = &[0, 2, 3];
        let count = xs.numel() as f64 / c as f64;
        let count = Tensor::from_slice(&[count]).to_kind(xs.kind()).to_device(xs.device());
        let sums = group.sum_differentiable(&Tensor::cat(&[xs.sum_dim_intlist(dims, false, xs.kind()), count], 0))?;
        let n = sums.narrow(0, c, 1);
        let mean = sums.narrow(0, 0, c) / &n;
        let centred = xs - mean.view([1, c, 1, 1]);
        let squares = (&centred * &centred).sum_dim_intlist(dims, false, xs.kind());
        let var = group.sum_differentiable(&squares)? / &n;
        tch::no_grad(|| {
            let n = n.double_value(&[0]);
            let m = self.momentum;
            let unbiased = &var * (n / (n - 1.0).max(1.0));
            let mut running_mean = self.inner.running_mean.shallow_clone();
            let mut running_var = self.inner.running_var.shallow_clone();
            running_mean.copy_(&(&running_mean * (1.0 - m) + mean.detach() * m));
            running_var.copy_(&(&running_var * (1.0 - m) + unbiased.detach() * m));
        });
        // Out of place throughout: autograd keeps the intermediate results.
        let ys = centred * (var + self.eps).rsqrt().view([1, c, 1, 1]);
        let ys = match &self.inner.ws {
            Some(w) => ys * w.view([1, c, 1, 1]),
            None => ys,
        };
        Ok(match &self.inner.bs {
            Some(b) => ys + b.view([1, c, 1, 1]),
            None => ys,
        })
    }
}

impl ModuleT for Bn {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        if !train {
            return self.inner.forward_t(xs, false);
        }
        SCOPE.with_borrow_mut(|scope| match scope {
            None => self.inner.forward_t(xs, true),
            // A collective failed earlier in this pass: the others would wait for it again,
            // each for the timeout; the step fails with that error ([`SyncScope::finish`]).
            Some(Scope { failed: Some(_), .. }) => xs.full_like(f64::NAN),
            Some(scope) => self.synced(xs, &scope.group).unwrap_or_else(|e| {
                scope.failed = Some(e);
                xs.full_like(f64::NAN)
            }),
        })
    }
}

struct Scope {
    group: Rc<ProcessGroup>,
    failed: Option<DistError>,
}

thread_local! {
    static SCOPE: RefCell<Option<Scope>> = const { RefCell::new(None) };
}

/// While it lives, every [`Bn`] in training mode on this thread normalises over the ranks of
/// its group. The training loop holds one around each step's forward and backward passes
/// ([`crate::parallel::Parallel::sync_bn`]).
#[must_use = "BatchNorm is synchronised only while the scope lives"]
pub struct SyncScope(());

impl SyncScope {
    /// Starts synchronising over `group`.
    pub fn enter(group: Rc<ProcessGroup>) -> Self {
        SCOPE.set(Some(Scope { group, failed: None }));
        SyncScope(())
    }

    /// Ends the scope: the error of the first collective that failed in it, if one did.
    pub fn finish(self) -> Result<(), DistError> {
        SCOPE.take().and_then(|s| s.failed).map_or(Ok(()), Err)
    }
}

impl Drop for SyncScope {
    fn drop(&mut self) {
        SCOPE.set(None);
    }
}
