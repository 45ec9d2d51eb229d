//! The data-parallel hooks of `train` and `eval`: what a run does when torchrun, Slurm or
//! `nrseg-train launch` started it as one rank of several (`nrseg-dist` holds the process
//! groups and the collectives; docs/training.md, "Several GPUs and nodes").
//!
//! - [`Parallel::join`]: the process group from the launch environment, when its world has
//!   more than one rank (one process keeps the single-process path: no group at all).
//! - [`ShardedPlanner`]: every rank plans the global batch of `N x B` slots and loads its
//!   contiguous block of them ([`Shard::batch`]), whatever the sampler.
//! - [`Parallel::agree`]: a step that may fail on some ranks (opening the data, the run
//!   directory on rank 0) ends on every rank, the others naming the ranks that failed.
//! - [`Parallel::reduce_step`]: the logged loss and terms are the means over the ranks, and a
//!   non-finite loss on any rank stops every rank.
//! - [`Parallel::sum`]: the evaluation's confusion counts, summed.

use std::sync::Arc;
use std::time::Duration;

use nrseg_dist::{Backend, DEFAULT_TIMEOUT, DistEnv, DistError, ProcessGroup, ReduceOp, Shard};
use tch::{Device, Kind, Tensor};

use crate::TrainError;
use crate::data::BatchPlan;
use crate::data::sampler::Planner;
use crate::step::StepOutput;

/// How a rank joins the others (`--dist-backend`, `--dist-timeout`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DistOptions {
    /// The backend (`None`: NCCL for CUDA devices, Gloo for the CPU).
    pub backend: Option<Backend>,
    /// How long the rendezvous and every collective wait for the other ranks.
    pub timeout: Duration,
}

impl Default for DistOptions {
    /// torch.distributed's choices: the device's backend, 30 minutes.
    fn default() -> Self {
        DistOptions { backend: None, timeout: DEFAULT_TIMEOUT }
    }
}

/// The largest `--dist-timeout`, in seconds (a week).
pub const MAX_TIMEOUT_SECONDS: u64 = 7 * 24 * 3600;

/// The world size the launch environment gives this process (1 when it was started alone).
pub fn world_size() -> Result<usize, TrainError> {
    Ok(DistEnv::from_env().map_err(DistError::from)?.map_or(1, |env| env.world_size))
}

/// This process's rank in the launch environment (0 when it was started alone).
pub fn rank() -> Result<usize, TrainError> {
    Ok(DistEnv::from_env().map_err(DistError::from)?.map_or(0, |env| env.rank))
}

/// `--device cuda` for this process: `cuda:LOCAL_RANK` when a launcher started it as one of
/// several, or the one device it sees (a launcher that gave each rank its own GPU); `cuda:0`
/// when it runs alone.
pub fn cuda_device_for_rank() -> Result<Device, TrainError> {
    let visible = tch::Cuda::device_count();
    match DistEnv::from_env().map_err(DistError::from)? {
        Some(env) if env.world_size > 1 => nrseg_dist::group::cuda_device(&env, visible)
            .map(Device::Cuda)
            .map_err(|reason| TrainError::Setting(format!("--device cuda on rank {}: {reason}", env.rank))),
        _ => Ok(Device::Cuda(0)),
    }
}

/// One rank of a data-parallel run.
#[derive(Debug)]
pub struct Parallel {
    /// Shared with the BatchNorm layers' [`crate::model::SyncScope`] under `--sync-bn`.
    group: std::rc::Rc<ProcessGroup>,
    shard: Shard,
}

impl Parallel {
    /// Meets the other ranks when the launch environment has more than one; `None` for a
    /// process started alone (or as the only rank).
    pub fn join(options: &DistOptions, device: Device) -> Result<Option<Self>, TrainError> {
        let Some(env) = DistEnv::from_env().map_err(DistError::from)? else { return Ok(None) };
        if env.world_size == 1 {
            return Ok(None);
        }
        let backend = options.backend.unwrap_or_else(|| Backend::for_device(device));
        match (backend, device) {
            (Backend::Nccl, d) if !d.is_cuda() => {
                return Err(TrainError::Setting(format!(
                    "--dist-backend nccl reduces CUDA tensors, the model is on {device:?}: use --dist-backend gloo \
                     or --device cuda"
                )));
            }
            (Backend::Nccl, Device::Cuda(d)) => {
                let bound = nrseg_dist::group::cuda_device(&env, tch::Cuda::device_count())
                    .map_err(|reason| DistError::Backend { backend, reason })?;
                if bound != d {
                    return Err(TrainError::Setting(format!(
                        "rank {} runs on cuda:{d}, but its NCCL group would use cuda:{bound} (LOCAL_RANK {}): use \
                         --device cuda",
                        env.rank, env.local_rank
                    )));
                }
            }
            _ => {}
        }
        let group = ProcessGroup::init(&env, backend, options.timeout)?;
        let shard = Shard::new(env.rank, env.world_size).expect("the launch environment checks the rank");
        tracing::info!(
            rank = env.rank,
            world_size = env.world_size,
            %backend,
            "joined the process group on {}",
            env.master()
        );
        Ok(Some(Parallel { group: std::rc::Rc::new(group), shard }))
    }

    /// The process group.
    pub fn group(&self) -> &ProcessGroup {
        &self.group
    }

    /// Synchronises the model's BatchNorm over the ranks until the scope ends (`--sync-bn`).
    pub fn sync_bn(&self) -> crate::model::SyncScope {
        crate::model::SyncScope::enter(std::rc::Rc::clone(&self.group))
    }

    /// This rank's share.
    pub fn shard(&self) -> Shard {
        self.shard
    }

    /// This process's rank.
    pub fn rank(&self) -> usize {
        self.shard.rank()
    }

    /// The number of ranks.
    pub fn world_size(&self) -> usize {
        self.shard.world_size()
    }

    /// Ends every rank when `result` failed on any: this rank's own error where it failed,
    /// [`TrainError::Peer`] naming the ranks that failed on the others. `what` says what was
    /// being done, for the message.
    pub fn agree<T>(&self, result: Result<T, TrainError>, what: &'static str) -> Result<T, TrainError> {
        let mut failed = vec![0_i64; self.world_size()];
        failed[self.rank()] = i64::from(result.is_err());
        let mut flags = Tensor::from_slice(&failed);
        self.group.all_reduce(&mut flags, ReduceOp::Sum)?;
        let failed: Vec<i64> = Vec::try_from(&flags)?;
        let value = result?;
        let ranks: Vec<usize> = failed.iter().enumerate().filter(|(_, f)| **f > 0).map(|(r, _)| r).collect();
        if ranks.is_empty() {
            return Ok(value);
        }
        Err(TrainError::Peer { rank: self.rank(), world_size: self.world_size(), ranks, what })
    }

    /// Replaces the loss and every term of `out` by their means over the ranks (a term off on
    /// some ranks is the mean over the ranks that have it, with its weight); returns how many
    /// ranks had a non-finite loss.
    pub fn reduce_step(&self, out: &mut StepOutput) -> Result<usize, TrainError> {
        // [non-finite, loss, (ml, kl, present), then (value, weight, present) per term name].
        let names: Vec<&'static str> = crate::objective::TERM_NAMES.to_vec();
        let mut values = vec![f64::from(u8::from(!out.loss.is_finite())), out.loss];
        let (ml, kl) = out.evidential.unwrap_or((0.0, 0.0));
        values.extend([ml, kl, f64::from(u8::from(out.evidential.is_some()))]);
        for name in &names {
            match out.terms.get(name) {
                Some(&v) => values.extend([v, out.weights[*name], 1.0]),
                None => values.extend([0.0, 0.0, 0.0]),
            }
        }
        let mut t = Tensor::from_slice(&values);
        self.group.all_reduce(&mut t, ReduceOp::Sum)?;
        let sums: Vec<f64> = Vec::try_from(&t.to_kind(Kind::Double))?;
        out.loss = sums[1] / self.world_size() as f64;
        out.evidential = (sums[4] > 0.0).then(|| (sums[2] / sums[4], sums[3] / sums[4]));
        for (i, name) in names.iter().enumerate() {
            let [value, weight, present] = [sums[5 + 3 * i], sums[6 + 3 * i], sums[7 + 3 * i]];
            if present > 0.0 {
                out.terms.insert(name, value / present);
                out.weights.insert((*name).to_owned(), weight / present);
            } else {
                out.terms.remove(name);
                out.weights.remove(*name);
            }
        }
        Ok(sums[0].round() as usize)
    }

    /// Sums `counts` over the ranks, in place.
    pub fn sum(&self, counts: &mut [u64]) -> Result<(), TrainError> {
        let signed: Vec<i64> = counts.iter().map(|&c| i64::try_from(c).unwrap_or(i64::MAX)).collect();
        let mut t = Tensor::from_slice(&signed);
        self.group.all_reduce(&mut t, ReduceOp::Sum)?;
        for (c, s) in counts.iter_mut().zip(Vec::<i64>::try_from(&t)?) {
            *c = s.max(0) as u64;
        }
        Ok(())
    }

    /// Fails on every rank unless every rank gives the same `value` (`what` names it).
    pub fn check_same(&self, value: i64, what: &'static str) -> Result<(), TrainError> {
        let mut lo = Tensor::from_slice(&[value]);
        let mut hi = Tensor::from_slice(&[value]);
        self.group.all_reduce(&mut lo, ReduceOp::Min)?;
        self.group.all_reduce(&mut hi, ReduceOp::Max)?;
        let (lo, hi) = (lo.int64_value(&[0]), hi.int64_value(&[0]));
        if lo != hi {
            return Err(TrainError::Setting(format!(
                "rank {}: the ranks disagree on {what} ({value} here; {lo} to {hi} over the ranks)",
                self.rank()
            )));
        }
        Ok(())
    }
}

/// A rank's share of another planner's batches: the contiguous block of this rank's slots of
/// each global batch, the labelled and the target slots alike ([`nrseg_dist::shard`]).
pub struct ShardedPlanner {
    global: Arc<dyn Planner>,
    shard: Shard,
}

impl ShardedPlanner {
    /// Rank `shard`'s share of the batches `global` plans (with `N` times the per-rank batch).
    pub fn new(global: Arc<dyn Planner>, shard: Shard) -> Self {
        ShardedPlanner { global, shard }
    }
}

impl Planner for ShardedPlanner {
    fn plan(&self, index: u64) -> BatchPlan {
        let BatchPlan { index, source, target } = self.global.plan(index);
        // The samplers are built with N times the per-rank batches, so N divides both.
        let mine = |slots: Vec<crate::data::FramePlan>| {
            let range = self.shard.batch(slots.len()).expect("the global batch is the world size times the batch");
            slots[range].to_vec()
        };
        BatchPlan { index, source: mine(source), target: mine(target) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::sampler::EvalPlanner;
    use nrseg_schemas::Token;

    #[test]
    fn each_rank_plans_its_block_of_the_global_batch() {
        let global: Arc<dyn Planner> = Arc::new(EvalPlanner::new((0..12).map(Token).collect(), 4));
        let tokens = |p: BatchPlan| p.source.iter().map(|f| f.sample.0).collect::<Vec<_>>();
        let shares: Vec<Vec<u128>> = (0..2)
            .map(|r| tokens(ShardedPlanner::new(Arc::clone(&global), Shard::new(r, 2).unwrap()).plan(1)))
            .collect();
        assert_eq!(shares, [vec![4, 5], vec![6, 7]]);
        assert_eq!(ShardedPlanner::new(global, Shard::single()).plan(2).index, 2);
    }
}
