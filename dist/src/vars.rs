//! Collectives over a model's variables: the gradient average of data-parallel training and the
//! broadcast of parameters and buffers from rank 0.
//!
//! Variables are taken in name order (the same on every rank, whatever order the model
//! registered them in), grouped by device and dtype, and packed into flat buckets of at most
//! `bucket_bytes` (one variable larger than that gets a bucket of its own). A gradient average
//! copies each bucket's gradients into its flat buffer, starts every bucket's all-reduce at
//! once (so they are in flight together: Gloo works on two per device at a time, NCCL queues
//! them on its stream), then divides by the world size and copies back. tch exposes no autograd
//! hooks, so the buckets go out after the backward pass, not during it as PyTorch's DDP does.
//!
//! A variable without a gradient on every rank stays without one (the optimizer skips it, as
//! PyTorch's does); one with a gradient on some ranks only is an error, because averaging it
//! would silently shrink it. Before the first collective, every rank compares a fingerprint of
//! its variables' names, shapes and dtypes with the others', so ranks running different models
//! fail with [`DistError::ModelMismatch`] on every rank instead of exchanging garbage.

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::error::DistError;
use crate::group::{ProcessGroup, ReduceOp};

/// PyTorch DDP's default bucket size (`bucket_cap_mb = 25`).
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

/// A flat buffer holding a run of variables of one device and dtype.
struct Bucket {
    /// Indices into the variable list.
    members: Vec<usize>,
    /// `[sum of numels]`.
    flat: Tensor,
    /// Each member's `(offset, numel)` in `flat`.
    spans: Vec<(i64, i64)>,
}

/// Named variables in name order, packed into buckets.
struct Packed {
    vars: Vec<(String, Tensor)>,
    buckets: Vec<Bucket>,
}

impl Packed {
    fn new(mut vars: Vec<(String, Tensor)>, bucket_bytes: usize) -> Self {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let mut buckets: Vec<(Device, Kind, Vec<usize>, usize)> = Vec::new();
        for (i, (_, t)) in vars.iter().enumerate() {
            let (device, kind) = (t.device(), t.kind());
            let bytes = t.numel() * kind.elt_size_in_bytes();
            let open = buckets
                .iter_mut()
                .rev()
                .find(|(d, k, _, _)| *d == device && *k == kind)
                .filter(|(_, _, members, size)| members.is_empty() || size + bytes <= bucket_bytes);
            match open {
                Some((_, _, members, size)) => {
                    members.push(i);
                    *size += bytes;
                }
                None => buckets.push((device, kind, vec![i], bytes)),
            }
        }
        let buckets = buckets
            .into_iter()
            .map(|(device, kind, members, _)| {
                let mut spans = Vec::with_capacity(members.len());
                let mut offset = 0i64;
                for &m in &members {
                    let n = vars[m].1.numel() as i64;
                    spans.push((offset, n));
                    offset += n;
                }
                Bucket { members, flat: Tensor::zeros([offset], (kind, device)), spans }
            })
            .collect();
        Packed { vars, buckets }
    }

    /// FNV-1a over the names, shapes and dtypes, as one i64 per rank.
    fn fingerprint(&self) -> i64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (name, t) in &self.vars {
            eat(name.as_bytes());
            eat(format!("{:?}{:?};", t.size(), t.kind()).as_bytes());
        }
        h as i64
    }

    /// Fails on every rank when any two ranks' fingerprints differ.
    fn check_same_everywhere(&self, group: &ProcessGroup) -> Result<(), DistError> {
        let mine = self.fingerprint();
        let mut lo = Tensor::from_slice(&[mine]);
        let mut hi = Tensor::from_slice(&[mine]);
        group.all_reduce(&mut lo, ReduceOp::Min)?;
        group.all_reduce(&mut hi, ReduceOp::Max)?;
        if lo.int64_value(&[0]) != hi.int64_value(&[0]) {
            let bytes: usize = self.vars.iter().map(|(_, t)| t.numel() * t.kind().elt_size_in_bytes()).sum();
            return Err(DistError::ModelMismatch {
                rank: group.rank(),
                detail: format!("{} variables, {bytes} bytes, fingerprint {mine:#018x}", self.vars.len()),
            });
        }
        Ok(())
    }
}

/// Averages the gradients of a VarStore's trainable variables over all ranks, bucketed.
///
/// ```no_run
/// # fn step(vs: &tch::nn::VarStore, group: &nrseg_dist::ProcessGroup, loss: tch::Tensor) -> Result<(), nrseg_dist::DistError> {
/// use nrseg_dist::{GradAverager, DEFAULT_BUCKET_BYTES};
/// let mut averager = GradAverager::new(vs, group, DEFAULT_BUCKET_BYTES)?;
/// loss.backward();
/// averager.average(group)?; // every rank now holds the mean gradient; clip and step as usual
/// # Ok(()) }
/// ```
pub struct GradAverager {
    packed: Packed,
}

impl GradAverager {
    /// Packs `vs`'s trainable variables into buckets of at most `bucket_bytes` (at least one
    /// variable each) and checks that every rank of `group` has the same ones.
    pub fn new(vs: &VarStore, group: &ProcessGroup, bucket_bytes: usize) -> Result<Self, DistError> {
        let vars = vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
        let packed = Packed::new(vars, bucket_bytes);
        packed.check_same_everywhere(group)?;
        Ok(GradAverager { packed })
    }

    /// The number of buckets (one all-reduce each per step).
    pub fn buckets(&self) -> usize {
        self.packed.buckets.len()
    }

    /// Replaces every gradient by its mean over the ranks.
    pub fn average(&mut self, group: &ProcessGroup) -> Result<(), DistError> {
        let vars = &self.packed.vars;
        let grads: Vec<Tensor> = vars.iter().map(|(_, t)| t.grad()).collect();
        // How many ranks have a gradient for each variable, reduced beside the buckets.
        let defined: Vec<f32> = grads.iter().map(|g| if g.defined() { 1.0 } else { 0.0 }).collect();
        let mut counts = Tensor::from_slice(&defined);
        tch::no_grad(|| -> Result<(), DistError> {
            for bucket in &mut self.packed.buckets {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    let mut slot = bucket.flat.narrow(0, offset, n);
                    if grads[m].defined() {
                        slot.f_copy_(&grads[m].f_reshape([-1])?)?;
                    } else {
                        let _ = slot.f_zero_()?;
                    }
                }
            }
            let counts_work = group.all_reduce_async(&mut counts, ReduceOp::Sum)?;
            let mut works = Vec::with_capacity(self.packed.buckets.len());
            for bucket in &mut self.packed.buckets {
                works.push(group.all_reduce_async(&mut bucket.flat, ReduceOp::Average)?);
            }
            counts_work.wait()?;
            for work in works {
                work.wait()?;
            }
            let world = group.world_size();
            for bucket in &self.packed.buckets {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    let with = counts.double_value(&[m as i64]).round() as usize;
                    if with == 0 {
                        continue;
                    }
                    if with != world {
                        return Err(DistError::PartialGradient { name: vars[m].0.clone(), with, world_size: world });
                    }
                    let mut g = grads[m].shallow_clone();
                    g.f_copy_(&bucket.flat.narrow(0, offset, n).f_view_as(&g)?)?;
                }
            }
            Ok(())
        })
    }
}

/// Averages a VarStore's floating-point buffers (the variables without gradients: BatchNorm's
/// running means and variances) over all ranks, bucketed.
///
/// Each rank normalises its own share of the batch, so its running statistics drift from the
/// others'; averaging them after every step keeps one set on every rank (what a mean teacher
/// that averages the student's buffers needs). For equal per-rank batches the average of the
/// running means is exactly the running mean of the global batch means; the average of the
/// running variances leaves out the spread of the ranks' means.
pub struct BufferAverager {
    packed: Packed,
}

impl BufferAverager {
    /// Packs `vs`'s floating-point variables that take no gradient and checks that every rank
    /// of `group` has the same ones.
    pub fn new(vs: &VarStore, group: &ProcessGroup, bucket_bytes: usize) -> Result<Self, DistError> {
        let vars = vs.variables().into_iter().filter(|(_, t)| !t.requires_grad() && t.is_floating_point()).collect();
        let packed = Packed::new(vars, bucket_bytes);
        packed.check_same_everywhere(group)?;
        Ok(BufferAverager { packed })
    }

    /// The number of buffers averaged.
    pub fn len(&self) -> usize {
        self.packed.vars.len()
    }

    /// Whether there is nothing to average.
    pub fn is_empty(&self) -> bool {
        self.packed.vars.is_empty()
    }

    /// Replaces every buffer by its mean over the ranks.
    pub fn average(&mut self, group: &ProcessGroup) -> Result<(), DistError> {
        let Packed { vars, buckets } = &mut self.packed;
        tch::no_grad(|| -> Result<(), DistError> {
            for bucket in buckets.iter_mut() {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    bucket.flat.narrow(0, offset, n).f_copy_(&vars[m].1.f_reshape([-1])?)?;
                }
            }
            let mut works = Vec::with_capacity(buckets.len());
            for bucket in buckets.iter_mut() {
                works.push(group.all_reduce_async(&mut bucket.flat, ReduceOp::Average)?);
            }
            for work in works {
                work.wait()?;
            }
            for bucket in buckets.iter() {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    let mut v = vars[m].1.shallow_clone();
                    v.f_copy_(&bucket.flat.narrow(0, offset, n).f_view_as(&v)?)?;
                }
            }
            Ok(())
        })
    }
}

/// Overwrites every variable of `vs` (parameters and buffers such as BatchNorm's running
/// statistics) with rank `root`'s, bucketed; fails on every rank when the ranks' variables
/// differ.
pub fn broadcast_variables(
    vs: &VarStore,
    group: &ProcessGroup,
    root: usize,
    bucket_bytes: usize,
) -> Result<(), DistError> {
    broadcast_tensors(vs.variables().into_iter().collect(), group, root, bucket_bytes)
}

/// Overwrites each named tensor (in place, so shallow clones of a model's or an optimiser's
/// state will do) with rank `root`'s tensor of that name, bucketed; fails on every rank when
/// the ranks' names, shapes or dtypes differ.
pub fn broadcast_tensors(
    named: Vec<(String, Tensor)>,
    group: &ProcessGroup,
    root: usize,
    bucket_bytes: usize,
) -> Result<(), DistError> {
    let mut packed = Packed::new(named, bucket_bytes);
    packed.check_same_everywhere(group)?;
    let is_root = group.rank() == root;
    tch::no_grad(|| -> Result<(), DistError> {
        let Packed { vars, buckets } = &mut packed;
        if is_root {
            for bucket in buckets.iter_mut() {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    bucket.flat.narrow(0, offset, n).f_copy_(&vars[m].1.f_reshape([-1])?)?;
                }
            }
        }
        let mut works = Vec::with_capacity(buckets.len());
        for bucket in buckets.iter_mut() {
            works.push(group.broadcast_async(&mut bucket.flat, root)?);
        }
        for work in works {
            work.wait()?;
        }
        if !is_root {
            for bucket in buckets.iter() {
                for (&m, &(offset, n)) in bucket.members.iter().zip(&bucket.spans) {
                    let mut v = vars[m].1.shallow_clone();
                    v.f_copy_(&bucket.flat.narrow(0, offset, n).f_view_as(&v)?)?;
                }
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn var(name: &str, numel: i64, kind: Kind) -> (String, Tensor) {
        (name.to_owned(), Tensor::zeros([numel], (kind, Device::Cpu)))
    }

    fn layout(p: &Packed) -> Vec<Vec<&str>> {
        p.buckets.iter().map(|b| b.members.iter().map(|&m| p.vars[m].0.as_str()).collect()).collect()
    }

    #[test]
    fn buckets_follow_name_order_and_the_size_bound() {
        // 4-byte floats: a, b and c are 40 bytes each, d 100 (over the 64-byte bound).
        let vars = vec![
            var("c", 10, Kind::Float),
            var("a", 10, Kind::Float),
            var("d", 25, Kind::Float),
            var("b", 10, Kind::Float),
        ];
        let p = Packed::new(vars, 64);
        assert_eq!(layout(&p), [vec!["a"], vec!["b"], vec!["c"], vec!["d"]]);
        let p = Packed::new(p.vars, 80);
        assert_eq!(layout(&p), [vec!["a", "b"], vec!["c"], vec!["d"]]);
        assert_eq!(p.buckets[0].spans, [(0, 10), (10, 10)]);
        assert_eq!(p.buckets[0].flat.size(), [20]);
    }

    #[test]
    fn each_dtype_gets_its_own_buckets() {
        let vars = vec![var("a", 4, Kind::Float), var("b", 4, Kind::Int64), var("c", 4, Kind::Float)];
        let p = Packed::new(vars, 1 << 20);
        assert_eq!(layout(&p), [vec!["a", "c"], vec!["b"]]);
        assert_eq!(p.buckets[1].flat.kind(), Kind::Int64);
    }

    #[test]
    fn the_fingerprint_sees_names_shapes_and_dtypes_not_values() {
        let base = || vec![var("a", 4, Kind::Float), var("b", 2, Kind::Float)];
        let f = Packed::new(base(), 64).fingerprint();
        let mut filled = base();
        let _ = filled[0].1.fill_(3.0);
        assert_eq!(Packed::new(filled, 64).fingerprint(), f);
        assert_ne!(Packed::new(vec![var("a", 4, Kind::Float), var("c", 2, Kind::Float)], 64).fingerprint(), f);
        assert_ne!(Packed::new(vec![var("a", 4, Kind::Float), var("b", 3, Kind::Float)], 64).fingerprint(), f);
        assert_ne!(Packed::new(vec![var("a", 4, Kind::Float), var("b", 2, Kind::Double)], 64).fingerprint(), f);
    }
}
