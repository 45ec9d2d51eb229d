// The C interface between Rust (dist/src/ffi.rs) and libtorch's c10d.
//
// Every function catches every C++ exception: it returns NRSEG_DIST_OK or the class of the
// exception, and writes the exception's message into *err (allocated here; the caller frees it
// with nrseg_dist_free_string). Handles are owned by the caller and freed exactly once with their
// *_free function. Tensors are tch's `at::Tensor*` (torch-sys's C_tensor).
#pragma once

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

// The class of a failure, from the C++ exception type.
enum nrseg_dist_status {
  NRSEG_DIST_OK = 0,
  // c10d::TimeoutError (a socket connect or read that ran out of time).
  NRSEG_DIST_TIMEOUT = 1,
  // c10::DistNetworkError (connection refused, reset, closed).
  NRSEG_DIST_NETWORK = 2,
  // c10::DistStoreError (a store wait that timed out, a missing key).
  NRSEG_DIST_STORE = 3,
  // c10::DistBackendError (a collective failed inside a backend).
  NRSEG_DIST_BACKEND = 4,
  // Any other c10::Error (a bad argument, a tensor on the wrong device).
  NRSEG_DIST_TORCH = 5,
  // Any other std::exception (gloo's IoException among them) or an unknown exception.
  NRSEG_DIST_OTHER = 6,
  // The shim's own checks: a layout mismatch with the library, a backend not built in.
  NRSEG_DIST_SHIM = 7,
};

typedef struct nrseg_dist_store nrseg_dist_store;
typedef struct nrseg_dist_group nrseg_dist_group;
typedef struct nrseg_dist_work nrseg_dist_work;
// tch's tensor handle (torch-sys `C_tensor`), an `at::Tensor*`.
typedef void nrseg_dist_tensor;

void nrseg_dist_free_string(char* s);

// A c10d::TCPStore: rank 0 hosts it (is_server), the others connect (under torchrun's agent
// store every rank connects). The server waits until world_size - 1 clients joined; both sides
// give up after timeout_ms.
int nrseg_dist_store_tcp(
    const char* host,
    uint16_t port,
    uint32_t world_size,
    int is_server,
    int64_t timeout_ms,
    nrseg_dist_store** out,
    char** err);
int nrseg_dist_store_set(nrseg_dist_store* store, const char* key, const uint8_t* value, size_t len, char** err);
// *present = 1 when the key exists, without waiting.
int nrseg_dist_store_check(nrseg_dist_store* store, const char* key, int* present, char** err);
// The value of a key that exists (check first); *value is allocated here, freed with
// nrseg_dist_free_string.
int nrseg_dist_store_get(nrseg_dist_store* store, const char* key, char** value, size_t* len, char** err);
void nrseg_dist_store_free(nrseg_dist_store* store);

// A Gloo process group over the store (its keys under `prefix`), its devices as
// torch.distributed makes them (GLOO_SOCKET_IFNAME, else this host's name, else loopback).
// Checks the shim's view of ProcessGroupGloo against the library before returning.
int nrseg_dist_group_gloo(
    nrseg_dist_store* store,
    const char* prefix,
    int rank,
    int world_size,
    int64_t timeout_ms,
    nrseg_dist_group** out,
    char** err);
// A NCCL process group bound to CUDA device `device_index` (keys under `prefix`);
// NRSEG_DIST_SHIM when the shim was
// built without NCCL (the `nccl` feature).
int nrseg_dist_group_nccl(
    nrseg_dist_store* store,
    const char* prefix,
    int rank,
    int world_size,
    int64_t timeout_ms,
    int device_index,
    nrseg_dist_group** out,
    char** err);
void nrseg_dist_group_free(nrseg_dist_group* group);

// Reduce ops (c10d::ReduceOp::RedOpType values).
enum nrseg_dist_reduce { NRSEG_DIST_SUM = 0, NRSEG_DIST_MIN = 3, NRSEG_DIST_MAX = 4 };

// Collectives start asynchronously and return a work handle; the tensor is reduced or
// overwritten in place once nrseg_dist_work_wait returned NRSEG_DIST_OK. One tensor per call
// (c10d reads a list of several as replicas on several devices of this rank).
int nrseg_dist_allreduce(
    nrseg_dist_group* group,
    nrseg_dist_tensor* tensor,
    int op,
    nrseg_dist_work** out,
    char** err);
int nrseg_dist_broadcast(
    nrseg_dist_group* group,
    nrseg_dist_tensor* tensor,
    int root,
    nrseg_dist_work** out,
    char** err);
int nrseg_dist_barrier(nrseg_dist_group* group, nrseg_dist_work** out, char** err);
// The sum of `input` over the ranks as a new tensor (*out, an `at::Tensor*` that tch owns) that
// autograd differentiates: its backward pass sums the incoming gradient over the ranks too, as
// every rank's loss depends on every rank's input (SyncBatchNorm's statistics). Blocks until the
// forward sum is done; the group must outlive the backward pass.
int nrseg_dist_allreduce_sum_autograd(
    nrseg_dist_group* group,
    nrseg_dist_tensor* input,
    nrseg_dist_tensor** out,
    char** err);
// Blocks until the work finished (Gloo) or is ordered before later work on the current CUDA
// stream (NCCL); the backend's timeout bounds it.
int nrseg_dist_work_wait(nrseg_dist_work* work, char** err);
void nrseg_dist_work_free(nrseg_dist_work* work);

// Checks the shim's view of a Gloo group's ProcessGroupGloo against the library again (the
// sequence counters then reflect the collectives run so far); NRSEG_DIST_SHIM on a mismatch,
// NRSEG_DIST_OK for a NCCL group (nothing to check).
int nrseg_dist_group_layout_check(nrseg_dist_group* group, char** err);

#ifdef __cplusplus
}
#endif
