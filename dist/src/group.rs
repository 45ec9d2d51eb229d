//! A c10d process group: the `env://` rendezvous over a TCPStore, then Gloo or NCCL, and the
//! collectives `all_reduce`, `broadcast` and `barrier` on tch tensors, in place.
//!
//! Rank 0 hosts the `c10d::TCPStore` on `MASTER_ADDR:MASTER_PORT` (torchrun's agent does, when
//! it says so) and waits until every other rank connected; the backend then meets its peers
//! through the store (keys under `nrseg/<restart>/gloo` or `.../nccl`). Both steps give up after
//! the timeout, so a rank that never starts ends the others with [`DistError::PeerTimeout`]
//! instead of a hang.
//!
//! When a collective fails, Gloo names the peer's socket address, not its rank. The rank is
//! found by a roll call through the store: every rank whose collective failed writes
//! `nrseg/<restart>/failed/<rank>` and waits up to [`ROLL_CALL`] (at most the timeout) for the others'
//! keys; the ranks whose key never appears are the ones that died or hang. If the store itself
//! is gone, so is its host: rank 0, or torchrun's agent on the first node. NCCL's own watchdog ends a process whose collective
//! timed out (with a message naming the rank and the collective) before this code sees it.

use std::fmt;
use std::str::FromStr;
use std::thread;
use std::time::{Duration, Instant};

use tch::{Device, Tensor};

use crate::env::DistEnv;
use crate::error::DistError;
use crate::ffi::{self, Failure, Status};

/// torch.distributed's default timeout (`default_pg_timeout`, 30 minutes).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_mins(30);

/// How long a rank whose collective failed waits for the other ranks to report theirs.
pub const ROLL_CALL: Duration = Duration::from_secs(3);

/// How often the roll call looks at the store.
const ROLL_CALL_POLL: Duration = Duration::from_millis(50);

/// The collective communication library.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Gloo: CPU tensors (and CUDA tensors through host copies), over TCP.
    Gloo,
    /// NCCL: CUDA tensors, over NVLink, InfiniBand or TCP; needs the `nccl` feature.
    Nccl,
}

impl Backend {
    /// What torch.distributed picks for a device: NCCL for CUDA, Gloo otherwise.
    pub fn for_device(device: Device) -> Self {
        if device.is_cuda() { Backend::Nccl } else { Backend::Gloo }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Backend::Gloo => "gloo",
            Backend::Nccl => "nccl",
        })
    }
}

impl FromStr for Backend {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "gloo" => Ok(Backend::Gloo),
            "nccl" => Ok(Backend::Nccl),
            _ => Err(format!("`{s}` is not a backend: gloo or nccl")),
        }
    }
}

/// How a collective combines the ranks' tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReduceOp {
    /// The sum.
    Sum,
    /// The sum divided by the world size (floating-point tensors only).
    Average,
    /// The element-wise minimum.
    Min,
    /// The element-wise maximum.
    Max,
}

impl ReduceOp {
    /// The c10d `RedOpType` the shim is given (averages are sums, divided here).
    fn c10d(self) -> i32 {
        match self {
            ReduceOp::Sum | ReduceOp::Average => 0,
            ReduceOp::Min => 3,
            ReduceOp::Max => 4,
        }
    }
}

/// A process group of the whole job (the default group of torch.distributed).
///
/// ```no_run
/// use nrseg_dist::{Backend, DistEnv, ProcessGroup, ReduceOp, DEFAULT_TIMEOUT};
/// // Under torchrun or srun: every rank runs this.
/// let env = DistEnv::from_env()?.expect("started by torchrun or srun");
/// let group = ProcessGroup::init(&env, Backend::Gloo, DEFAULT_TIMEOUT)?;
/// let mut t = tch::Tensor::from_slice(&[group.rank() as f32]);
/// group.all_reduce(&mut t, ReduceOp::Sum)?;
/// let n = group.world_size() as f32;
/// assert_eq!(t.double_value(&[0]) as f32, n * (n - 1.0) / 2.0);
/// # Ok::<(), nrseg_dist::DistError>(())
/// ```
pub struct ProcessGroup {
    // Declared before the store so it is dropped first (it holds its own reference too).
    group: ffi::Group,
    store: ffi::Store,
    /// Where this attempt's keys live in the store.
    prefix: String,
    env: DistEnv,
    backend: Backend,
    timeout: Duration,
    cuda_device: Option<usize>,
}

impl fmt::Debug for ProcessGroup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ProcessGroup")
            .field("rank", &self.env.rank)
            .field("world_size", &self.env.world_size)
            .field("backend", &self.backend)
            .field("master", &self.env.master())
            .finish_non_exhaustive()
    }
}

impl ProcessGroup {
    /// Meets the other ranks and builds the backend; fails with [`DistError::PeerTimeout`]
    /// when not every rank arrived within `timeout`, which also bounds every later collective.
    pub fn init(env: &DistEnv, backend: Backend, timeout: Duration) -> Result<Self, DistError> {
        let timeout_ms = i64::try_from(timeout.as_millis()).unwrap_or(i64::MAX).max(1);
        let cuda_device = match backend {
            Backend::Gloo => None,
            Backend::Nccl => Some(
                cuda_device(env, tch::Cuda::device_count()).map_err(|reason| DistError::Backend { backend, reason })?,
            ),
        };
        let rendezvous = |f: Failure| {
            let lower = f.message.to_ascii_lowercase();
            let timed_out = f.status == Status::Timeout || lower.contains("timed out") || lower.contains("timeout");
            match f.status {
                Status::Shim if f.message.contains("without NCCL") => DistError::Backend { backend, reason: f.message },
                Status::Shim => DistError::Shim(f.message),
                _ if timed_out => DistError::PeerTimeout {
                    rank: env.rank,
                    world_size: env.world_size,
                    master: env.master(),
                    timeout,
                    detail: f.message,
                },
                _ => DistError::Rendezvous {
                    rank: env.rank,
                    world_size: env.world_size,
                    master: env.master(),
                    detail: f.message,
                },
            }
        };
        let world = i32::try_from(env.world_size).expect("world size bounded by MAX_WORLD_SIZE");
        let rank = i32::try_from(env.rank).expect("rank below the world size");
        tracing::debug!(rank = env.rank, world_size = env.world_size, master = %env.master(), %backend, "rendezvous");
        let is_server = env.rank == 0 && !env.agent_store;
        let store = ffi::Store::tcp(&env.master_addr, env.master_port, world as u32, is_server, timeout_ms)
            .map_err(rendezvous)?;
        let prefix = format!("nrseg/{}/", env.restart);
        let group = match (backend, cuda_device) {
            (Backend::Nccl, Some(device)) => ffi::Group::nccl(&store, &prefix, rank, world, timeout_ms, device as i32),
            _ => ffi::Group::gloo(&store, &prefix, rank, world, timeout_ms),
        }
        .map_err(rendezvous)?;
        Ok(ProcessGroup { group, store, prefix, env: env.clone(), backend, timeout, cuda_device })
    }

    /// Builds the group from the launch environment ([`DistEnv::from_env`]); `None` when the
    /// process was started alone.
    pub fn from_env(backend: Backend, timeout: Duration) -> Result<Option<Self>, DistError> {
        match DistEnv::from_env()? {
            Some(env) => Ok(Some(Self::init(&env, backend, timeout)?)),
            None => Ok(None),
        }
    }

    /// This process's rank.
    pub fn rank(&self) -> usize {
        self.env.rank
    }

    /// The number of processes.
    pub fn world_size(&self) -> usize {
        self.env.world_size
    }

    /// The rank among this node's processes.
    pub fn local_rank(&self) -> usize {
        self.env.local_rank
    }

    /// The backend.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The timeout of the rendezvous and of every collective.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The CUDA device a NCCL group is bound to (`None` for Gloo): tensors given to it must
    /// live there.
    pub fn cuda_device(&self) -> Option<usize> {
        self.cuda_device
    }

    /// Reduces `tensor` over all ranks, in place (every rank ends with the result).
    pub fn all_reduce(&self, tensor: &mut Tensor, op: ReduceOp) -> Result<(), DistError> {
        self.all_reduce_async(tensor, op)?.wait()
    }

    /// Starts reducing `tensor` over all ranks; the result is in `tensor` once
    /// [`Work::wait`] returned. Several can be in flight (Gloo runs two at a time per device).
    pub fn all_reduce_async(&self, tensor: &mut Tensor, op: ReduceOp) -> Result<Work<'_>, DistError> {
        let average = op == ReduceOp::Average;
        if average && !tensor.is_floating_point() {
            return Err(self.refuse("all_reduce", format!("an average of {:?} values", tensor.kind())));
        }
        let raw = self.group.all_reduce(tensor, op.c10d()).map_err(|f| self.failed("all_reduce", f))?;
        Ok(Work { group: self, raw, op: "all_reduce", average: average.then(|| tensor.shallow_clone()) })
    }

    /// The sum of `tensor` over all ranks as a new tensor that autograd differentiates: its
    /// backward pass sums the gradient over the ranks as well, so each rank's input receives
    /// the gradient of every rank's loss. What synchronised BatchNorm needs of its statistics
    /// (`torch.nn.SyncBatchNorm` does the same in its autograd function). Every rank must call
    /// it in the same order, forward and backward. A failure in the backward pass surfaces as
    /// the backward's error.
    pub fn sum_differentiable(&self, tensor: &Tensor) -> Result<Tensor, DistError> {
        if !tensor.is_floating_point() {
            return Err(self.refuse("all_reduce", format!("a differentiable sum of {:?} values", tensor.kind())));
        }
        self.group.sum_differentiable(tensor).map_err(|f| self.failed("all_reduce", f))
    }

    /// Overwrites `tensor` on every rank with rank `root`'s.
    pub fn broadcast(&self, tensor: &mut Tensor, root: usize) -> Result<(), DistError> {
        self.broadcast_async(tensor, root)?.wait()
    }

    /// Starts a broadcast of `tensor` from rank `root`.
    pub fn broadcast_async(&self, tensor: &mut Tensor, root: usize) -> Result<Work<'_>, DistError> {
        if root >= self.world_size() {
            return Err(self.refuse("broadcast", format!("root {root} is not a rank of {}", self.world_size())));
        }
        let raw = self.group.broadcast(tensor, root as i32).map_err(|f| self.failed("broadcast", f))?;
        Ok(Work { group: self, raw, op: "broadcast", average: None })
    }

    /// Returns once every rank called it.
    pub fn barrier(&self) -> Result<(), DistError> {
        let raw = self.group.barrier().map_err(|f| self.failed("barrier", f))?;
        Work { group: self, raw, op: "barrier", average: None }.wait()
    }

    /// Checks again that the c10d library's ProcessGroupGloo is laid out as the shim was
    /// compiled to expect (done by [`ProcessGroup::init`] too; nothing to check for NCCL).
    pub fn check_shim(&self) -> Result<(), DistError> {
        self.group.layout_check().map_err(|f| DistError::Shim(f.message))
    }

    fn refuse(&self, op: &'static str, detail: String) -> DistError {
        self.report(&format!("{op} refused its input: {detail}"));
        DistError::Refused { rank: self.rank(), op, detail }
    }

    /// Writes this rank's failure into the store, for the other ranks' roll calls.
    fn report(&self, text: &str) {
        let key = self.failure_key(self.rank());
        if let Err(e) = self.store.set(&key, text.as_bytes()) {
            tracing::debug!("could not report the failure to the store: {}", e.message);
        }
    }

    /// The error for a failed collective, after the roll call.
    fn failed(&self, op: &'static str, failure: Failure) -> DistError {
        match failure.status {
            // This rank's own input was refused: nothing to find out about the others.
            Status::Torch | Status::Shim => self.refuse(op, failure.message),
            _ => {
                self.report(&format!("{op} failed: {}", failure.message));
                let roll = self.roll_call();
                DistError::Collective {
                    rank: self.rank(),
                    world_size: self.world_size(),
                    op,
                    culprit: roll.culprit(self.rank()),
                    missing: roll.missing,
                    detail: failure.message,
                }
            }
        }
    }

    /// Which other ranks report a failure of their own within [`ROLL_CALL`].
    fn roll_call(&self) -> RollCall {
        let deadline = Instant::now() + ROLL_CALL.min(self.timeout);
        let others: Vec<usize> = (0..self.world_size()).filter(|&r| r != self.rank()).collect();
        let mut reports: Vec<Option<String>> = vec![None; self.world_size()];
        let mut store_gone = false;
        'poll: loop {
            for &r in &others {
                if reports[r].is_some() {
                    continue;
                }
                match self.store.check(&self.failure_key(r)) {
                    Ok(true) => {
                        let text = self.store.get(&self.failure_key(r)).map_or_else(
                            |e| format!("(report unreadable: {})", e.message),
                            |v| String::from_utf8_lossy(&v).into_owned(),
                        );
                        reports[r] = Some(text);
                    }
                    Ok(false) => {}
                    Err(_) => {
                        store_gone = true;
                        break 'poll;
                    }
                }
            }
            if others.iter().all(|&r| reports[r].is_some()) || Instant::now() >= deadline {
                break;
            }
            thread::sleep(ROLL_CALL_POLL);
        }
        let reached = others.iter().any(|&r| reports[r].is_some());
        RollCall {
            missing: others.iter().copied().filter(|&r| reports[r].is_none()).collect(),
            reports: others.iter().filter_map(|&r| reports[r].clone().map(|t| (r, t))).collect(),
            // If the store was gone before any report could be read, so is its host.
            store_host_gone: (store_gone && !reached && (self.rank() != 0 || self.env.agent_store))
                .then_some(if self.env.agent_store { StoreHost::Agent } else { StoreHost::Rank0 }),
        }
    }

    /// The store key where `rank` reports a failed collective.
    fn failure_key(&self, rank: usize) -> String {
        format!("{}failed/{rank}", self.prefix)
    }
}

/// Who serves the rendezvous store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StoreHost {
    /// Rank 0 (`nrseg-train launch`, Slurm, a hand-set MASTER_ADDR).
    Rank0,
    /// torchrun's elastic agent on the first node.
    Agent,
}

/// What the roll call after a failed collective found.
#[derive(Debug, Clone, PartialEq, Eq)]
struct RollCall {
    /// The other ranks that did not report.
    missing: Vec<usize>,
    /// The other ranks' reports.
    reports: Vec<(usize, String)>,
    /// The store was unreachable from the start: its host is gone.
    store_host_gone: Option<StoreHost>,
}

impl RollCall {
    fn culprit(&self, rank: usize) -> String {
        match self.store_host_gone {
            Some(StoreHost::Rank0) => {
                return "rank 0, which hosts the rendezvous store, is gone (exited, killed or unreachable)".to_owned();
            }
            Some(StoreHost::Agent) => {
                return "the rendezvous store of torchrun's agent is gone (the first node's agent exited or is unreachable)"
                    .to_owned();
            }
            None => {}
        }
        if !self.missing.is_empty() {
            let list = self.missing.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ");
            let (noun, verb) = if self.missing.len() == 1 { ("rank", "is") } else { ("ranks", "are") };
            return format!("{noun} {list} {verb} gone (exited, killed or hung: no answer to the roll call)");
        }
        // Everyone answered: the first report that is not just a consequence tells the story.
        match self.reports.iter().find(|(_, text)| text.contains("refused")).or(self.reports.first()) {
            Some((r, text)) => format!("every rank answered; rank {r} reported {text}"),
            None => format!("rank {rank} is alone"),
        }
    }
}

/// The CUDA device of a rank on a node with `visible` devices: `cuda:LOCAL_RANK`, or the one
/// device a process sees when the launcher gave each process its own (Slurm
/// `--gpus-per-task=1`, `CUDA_VISIBLE_DEVICES` per rank).
pub fn cuda_device(env: &DistEnv, visible: i64) -> Result<usize, String> {
    match visible {
        v if v <= 0 => Err("no CUDA device is visible to this process".to_owned()),
        1 => Ok(0),
        v if (env.local_rank as i64) < v => Ok(env.local_rank),
        v => Err(format!("local rank {} but only {v} CUDA devices are visible", env.local_rank)),
    }
}

/// A collective in flight. Dropping it without [`Work::wait`] lets it finish unobserved.
#[must_use = "a collective's result is only there after wait()"]
pub struct Work<'g> {
    group: &'g ProcessGroup,
    raw: ffi::Work,
    op: &'static str,
    /// The tensor to divide by the world size once the sum is in.
    average: Option<Tensor>,
}

impl Work<'_> {
    /// Waits for the collective; an error names the ranks that are gone (see the module doc).
    pub fn wait(self) -> Result<(), DistError> {
        self.raw.wait().map_err(|f| self.group.failed(self.op, f))?;
        if let Some(mut t) = self.average {
            let _ = t.f_div_scalar_(self.group.world_size() as f64)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::Launcher;

    fn env(local_rank: usize) -> DistEnv {
        DistEnv {
            rank: local_rank,
            world_size: 8,
            local_rank,
            master_addr: "h".into(),
            master_port: 1,
            launcher: Launcher::Torchrun,
            agent_store: false,
            restart: 0,
        }
    }

    #[test]
    fn backends_parse_and_follow_the_device() {
        assert_eq!("gloo".parse::<Backend>(), Ok(Backend::Gloo));
        assert_eq!("nccl".parse::<Backend>(), Ok(Backend::Nccl));
        assert!("mpi".parse::<Backend>().unwrap_err().contains("gloo or nccl"));
        assert_eq!(Backend::for_device(Device::Cpu), Backend::Gloo);
        assert_eq!(Backend::for_device(Device::Cuda(1)), Backend::Nccl);
    }

    #[test]
    fn a_rank_uses_its_local_gpu_or_the_only_one_it_sees() {
        assert_eq!(cuda_device(&env(3), 8), Ok(3));
        assert_eq!(cuda_device(&env(3), 1), Ok(0));
        assert!(cuda_device(&env(3), 2).unwrap_err().contains("local rank 3"));
        assert!(cuda_device(&env(0), 0).unwrap_err().contains("no CUDA device"));
    }

    #[test]
    fn the_roll_call_names_the_ranks_that_did_not_answer() {
        let roll = RollCall { missing: vec![2], reports: vec![(0, "x".into())], store_host_gone: None };
        assert!(roll.culprit(1).starts_with("rank 2 is gone"), "{}", roll.culprit(1));
        let roll = RollCall { missing: vec![1, 3], reports: vec![], store_host_gone: None };
        assert!(roll.culprit(0).starts_with("ranks 1, 3 are gone"), "{}", roll.culprit(0));
        let roll = RollCall { missing: vec![0], reports: vec![], store_host_gone: Some(StoreHost::Rank0) };
        assert!(roll.culprit(1).starts_with("rank 0, which hosts the rendezvous store, is gone"));
        let roll = RollCall { missing: vec![0], reports: vec![], store_host_gone: Some(StoreHost::Agent) };
        assert!(roll.culprit(1).contains("torchrun's agent is gone"), "{}", roll.culprit(1));
        let roll = RollCall {
            missing: vec![],
            reports: vec![(0, "all_reduce: reset".into()), (2, "all_reduce refused its input".into())],
            store_host_gone: None,
        };
        assert!(roll.culprit(1).contains("rank 2 reported all_reduce refused"), "{}", roll.culprit(1));
    }
}
