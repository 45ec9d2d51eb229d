//! The crate's only unsafe code: the declarations of `shim/c10d_shim.h`, owning wrappers that
//! free each handle once, and the parent-death signal of launched processes.
//!
//! Unsafe is allowed here and nowhere else in the crate (the workspace forbids it; this crate
//! denies it): calling C++ has no safe form. The wrappers keep the invariants the shim needs:
//! a handle is non-null from creation to drop and freed exactly once, strings are
//! NUL-terminated, and a tensor handle comes from a live `tch::Tensor` that the caller keeps
//! alive until the work on it finished (the shim also holds a reference of its own).
#![allow(unsafe_code)]

use std::ffi::{CStr, CString, c_char, c_int, c_void};
use std::ptr;

use tch::Tensor;

#[repr(C)]
struct RawStore {
    _opaque: [u8; 0],
}
#[repr(C)]
struct RawGroup {
    _opaque: [u8; 0],
}
#[repr(C)]
struct RawWork {
    _opaque: [u8; 0],
}

unsafe extern "C" {
    fn nrseg_dist_free_string(s: *mut c_char);
    fn nrseg_dist_store_tcp(
        host: *const c_char,
        port: u16,
        world_size: u32,
        is_server: c_int,
        timeout_ms: i64,
        out: *mut *mut RawStore,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_store_set(
        store: *mut RawStore,
        key: *const c_char,
        value: *const u8,
        len: usize,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_store_check(
        store: *mut RawStore,
        key: *const c_char,
        present: *mut c_int,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_store_get(
        store: *mut RawStore,
        key: *const c_char,
        value: *mut *mut c_char,
        len: *mut usize,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_store_free(store: *mut RawStore);
    fn nrseg_dist_group_gloo(
        store: *mut RawStore,
        prefix: *const c_char,
        rank: c_int,
        world_size: c_int,
        timeout_ms: i64,
        out: *mut *mut RawGroup,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_group_nccl(
        store: *mut RawStore,
        prefix: *const c_char,
        rank: c_int,
        world_size: c_int,
        timeout_ms: i64,
        device_index: c_int,
        out: *mut *mut RawGroup,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_group_free(group: *mut RawGroup);
    fn nrseg_dist_group_layout_check(group: *mut RawGroup, err: *mut *mut c_char) -> c_int;
    fn nrseg_dist_allreduce(
        group: *mut RawGroup,
        tensor: *mut c_void,
        op: c_int,
        out: *mut *mut RawWork,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_broadcast(
        group: *mut RawGroup,
        tensor: *mut c_void,
        root: c_int,
        out: *mut *mut RawWork,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_barrier(group: *mut RawGroup, out: *mut *mut RawWork, err: *mut *mut c_char) -> c_int;
    fn nrseg_dist_allreduce_sum_autograd(
        group: *mut RawGroup,
        input: *mut c_void,
        out: *mut *mut c_void,
        err: *mut *mut c_char,
    ) -> c_int;
    fn nrseg_dist_work_wait(work: *mut RawWork, err: *mut *mut c_char) -> c_int;
    fn nrseg_dist_work_free(work: *mut RawWork);
}

/// The class of a failure, from the type of the C++ exception (`nrseg_dist_status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Status {
    /// `c10d::TimeoutError`.
    Timeout,
    /// `c10::DistNetworkError`.
    Network,
    /// `c10::DistStoreError`.
    Store,
    /// `c10::DistBackendError`.
    Backend,
    /// Any other `c10::Error`: a bad argument, a tensor on the wrong device.
    Torch,
    /// Any other exception (gloo's `IoException` among them).
    Other,
    /// The shim's own checks.
    Shim,
}

/// A failed shim call: the class and the C++ message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Failure {
    pub status: Status,
    pub message: String,
}

/// Turns a shim status and its message into a result, freeing the message.
fn check(code: c_int, err: *mut c_char) -> Result<(), Failure> {
    if code == 0 {
        return Ok(());
    }
    let message = if err.is_null() {
        "(no message)".to_owned()
    } else {
        // SAFETY: a non-null `err` is a NUL-terminated string the shim allocated with malloc
        // for this call; it is read once and freed once, here.
        unsafe {
            let text = CStr::from_ptr(err).to_string_lossy().into_owned();
            nrseg_dist_free_string(err);
            text
        }
    };
    let status = match code {
        1 => Status::Timeout,
        2 => Status::Network,
        3 => Status::Store,
        4 => Status::Backend,
        5 => Status::Torch,
        7 => Status::Shim,
        _ => Status::Other,
    };
    Err(Failure { status, message })
}

fn c_string(s: &str) -> Result<CString, Failure> {
    CString::new(s).map_err(|_| Failure { status: Status::Shim, message: format!("{s:?} contains a NUL byte") })
}

/// A `c10d::TCPStore` client (and, on the host rank, its server).
pub(crate) struct Store(*mut RawStore);

// SAFETY: c10d::TCPStore serialises its client operations with a mutex of its own
// (`activeOpLock_`), so the handle can be used from any thread.
unsafe impl Send for Store {}
// SAFETY: as above, concurrent calls are serialised inside TCPStore.
unsafe impl Sync for Store {}

impl Store {
    /// Connects to (or, with `is_server`, hosts) the store at `host:port`.
    pub fn tcp(host: &str, port: u16, world_size: u32, is_server: bool, timeout_ms: i64) -> Result<Self, Failure> {
        let host = c_string(host)?;
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: `host` is NUL-terminated and outlives the call; `out` and `err` are valid
        // out-pointers the shim writes at most once.
        let code = unsafe {
            nrseg_dist_store_tcp(
                host.as_ptr(),
                port,
                world_size,
                c_int::from(is_server),
                timeout_ms,
                &raw mut out,
                &raw mut err,
            )
        };
        check(code, err)?;
        Ok(Store(out))
    }

    /// Sets `key` to `value`.
    pub fn set(&self, key: &str, value: &[u8]) -> Result<(), Failure> {
        let key = c_string(key)?;
        let mut err = ptr::null_mut();
        // SAFETY: `self.0` is a live store handle; `key` is NUL-terminated; `value` is valid for
        // `value.len()` bytes during the call (the shim copies it).
        let code = unsafe { nrseg_dist_store_set(self.0, key.as_ptr(), value.as_ptr(), value.len(), &raw mut err) };
        check(code, err)
    }

    /// Whether `key` exists, without waiting.
    pub fn check(&self, key: &str) -> Result<bool, Failure> {
        let key = c_string(key)?;
        let mut present: c_int = 0;
        let mut err = ptr::null_mut();
        // SAFETY: live handle, NUL-terminated key, valid out-pointers.
        let code = unsafe { nrseg_dist_store_check(self.0, key.as_ptr(), &raw mut present, &raw mut err) };
        check(code, err)?;
        Ok(present != 0)
    }

    /// The value of an existing `key`.
    pub fn get(&self, key: &str) -> Result<Vec<u8>, Failure> {
        let key = c_string(key)?;
        let mut value = ptr::null_mut();
        let mut len = 0usize;
        let mut err = ptr::null_mut();
        // SAFETY: live handle, NUL-terminated key, valid out-pointers.
        let code = unsafe { nrseg_dist_store_get(self.0, key.as_ptr(), &raw mut value, &raw mut len, &raw mut err) };
        check(code, err)?;
        // SAFETY: on success the shim wrote a malloc'ed buffer of `len` bytes (plus a NUL) to
        // `value`; it is copied once and freed once.
        let bytes = unsafe {
            let bytes = std::slice::from_raw_parts(value.cast::<u8>(), len).to_vec();
            nrseg_dist_free_string(value);
            bytes
        };
        Ok(bytes)
    }
}

impl Drop for Store {
    fn drop(&mut self) {
        // SAFETY: the handle came from nrseg_dist_store_tcp and is freed only here.
        unsafe { nrseg_dist_store_free(self.0) }
    }
}

/// A c10d backend (`ProcessGroupGloo` or `ProcessGroupNCCL`).
pub(crate) struct Group(*mut RawGroup);

// SAFETY: c10d backends are made to be called from any thread (PyTorch calls them from the
// autograd engine's threads); this crate never calls one group from two threads at once
// (`ProcessGroup` methods take `&self` but every collective is issued in program order by
// its single owner).
unsafe impl Send for Group {}

impl Group {
    /// A Gloo group of `world_size` ranks over `store`, its keys under `prefix`.
    pub fn gloo(store: &Store, prefix: &str, rank: i32, world_size: i32, timeout_ms: i64) -> Result<Self, Failure> {
        let prefix = c_string(prefix)?;
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: `store.0` is live for the call (the shim takes its own reference to the
        // store); `prefix` is NUL-terminated; `out` and `err` are valid out-pointers.
        let code = unsafe {
            nrseg_dist_group_gloo(store.0, prefix.as_ptr(), rank, world_size, timeout_ms, &raw mut out, &raw mut err)
        };
        check(code, err)?;
        Ok(Group(out))
    }

    /// A NCCL group bound to CUDA device `device_index`, its keys under `prefix`.
    pub fn nccl(
        store: &Store,
        prefix: &str,
        rank: i32,
        world_size: i32,
        timeout_ms: i64,
        device_index: i32,
    ) -> Result<Self, Failure> {
        let prefix = c_string(prefix)?;
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: as in `gloo`.
        let code = unsafe {
            nrseg_dist_group_nccl(
                store.0,
                prefix.as_ptr(),
                rank,
                world_size,
                timeout_ms,
                device_index,
                &raw mut out,
                &raw mut err,
            )
        };
        check(code, err)?;
        Ok(Group(out))
    }

    /// Checks the shim's view of the Gloo group against the library again.
    pub fn layout_check(&self) -> Result<(), Failure> {
        let mut err = ptr::null_mut();
        // SAFETY: live handle, valid out-pointer.
        let code = unsafe { nrseg_dist_group_layout_check(self.0, &raw mut err) };
        check(code, err)
    }

    /// Starts an all-reduce of `tensor` in place (`op`: 0 sum, 3 min, 4 max).
    pub fn all_reduce(&self, tensor: &mut Tensor, op: i32) -> Result<Work, Failure> {
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: live group; the tensor pointer is tch's live `at::Tensor*`, which the shim
        // copies (a new reference to the same storage) before returning.
        let code = unsafe { nrseg_dist_allreduce(self.0, tensor.as_mut_ptr().cast(), op, &raw mut out, &raw mut err) };
        check(code, err)?;
        Ok(Work(out))
    }

    /// Starts a broadcast of `tensor` from `root`, in place.
    pub fn broadcast(&self, tensor: &mut Tensor, root: i32) -> Result<Work, Failure> {
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: as in `all_reduce`.
        let code =
            unsafe { nrseg_dist_broadcast(self.0, tensor.as_mut_ptr().cast(), root, &raw mut out, &raw mut err) };
        check(code, err)?;
        Ok(Work(out))
    }

    /// The sum of `tensor` over the ranks, differentiable: the backward pass sums the gradient
    /// over the ranks too. Blocks until the forward sum is done.
    pub fn sum_differentiable(&self, tensor: &Tensor) -> Result<Tensor, Failure> {
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: live group; the input is tch's live `at::Tensor*`, only read during the call
        // (the shim's autograd node keeps what it needs). The group outlives every backward
        // pass: it belongs to the process group, which lives as long as the run.
        let code = unsafe {
            nrseg_dist_allreduce_sum_autograd(self.0, tensor.as_ptr().cast_mut().cast(), &raw mut out, &raw mut err)
        };
        check(code, err)?;
        // SAFETY: on success `out` is a new `at::Tensor*` allocated with `new`, which tch frees
        // with `delete` when the Tensor drops.
        Ok(unsafe { Tensor::from_ptr(out.cast()) })
    }

    /// Starts a barrier.
    pub fn barrier(&self) -> Result<Work, Failure> {
        let mut out = ptr::null_mut();
        let mut err = ptr::null_mut();
        // SAFETY: live group, valid out-pointers.
        let code = unsafe { nrseg_dist_barrier(self.0, &raw mut out, &raw mut err) };
        check(code, err)?;
        Ok(Work(out))
    }
}

impl Drop for Group {
    fn drop(&mut self) {
        // SAFETY: the handle came from nrseg_dist_group_* and is freed only here.
        unsafe { nrseg_dist_group_free(self.0) }
    }
}

/// A collective in flight (`c10d::Work`). It holds references to its tensor inside c10d, so
/// dropping it without waiting leaves the collective to finish on its own.
pub(crate) struct Work(*mut RawWork);

// SAFETY: c10d::Work is waited on from other threads than the one that started it throughout
// PyTorch (its state is guarded by its own mutex).
unsafe impl Send for Work {}

impl Work {
    /// Blocks until the collective finished (Gloo) or is ordered on the current CUDA stream
    /// (NCCL).
    pub fn wait(&self) -> Result<(), Failure> {
        let mut err = ptr::null_mut();
        // SAFETY: live handle, valid out-pointer.
        let code = unsafe { nrseg_dist_work_wait(self.0, &raw mut err) };
        check(code, err)
    }
}

impl Drop for Work {
    fn drop(&mut self) {
        // SAFETY: the handle came from a collective call and is freed only here.
        unsafe { nrseg_dist_work_free(self.0) }
    }
}

/// Makes a child process receive SIGTERM when the process that started it dies, so a killed
/// launcher leaves no ranks behind.
pub(crate) fn terminate_with_parent(command: &mut std::process::Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs in the forked child before exec; it only calls prctl(2)
    // (async-signal-safe) and allocates nothing, so it cannot deadlock on a lock held by
    // another thread of the parent at fork time.
    unsafe {
        command.pre_exec(|| {
            nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM).map_err(std::io::Error::from)
        });
    }
}
