// The C++ side of nrseg-dist: c10d's TCPStore, ProcessGroupGloo and (with NRSEG_DIST_NCCL)
// ProcessGroupNCCL behind the C interface of c10d_shim.h.
//
// Nothing here throws across the boundary: each entry point runs its body in `guarded`, which
// turns every exception into a status and a message. The Gloo header compiles against the
// stand-in gloo headers of gloo_stub/ (their README says why that is sound); the parts of the
// ProcessGroupGloo layout this file relies on are checked against the library in
// check_gloo_layout.

#include "c10d_shim.h"

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <utility>
#include <vector>

#include <torch/version.h>

#if TORCH_VERSION_MAJOR != 2 || TORCH_VERSION_MINOR != 15
#error "nrseg-dist's shim and its gloo stand-ins were written against torch 2.15's c10d headers"
#endif

#include <torch/csrc/distributed/c10d/Backend.hpp>
#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#include <torch/csrc/distributed/c10d/Work.hpp>
#include <torch/csrc/distributed/c10d/exception.h>

#include <torch/csrc/autograd/custom_function.h>

#define USE_C10D_GLOO
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>

#ifdef NRSEG_DIST_NCCL
#define USE_C10D_NCCL
#include <c10/cuda/CUDAFunctions.h>
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>
#endif

struct nrseg_dist_store {
  c10::intrusive_ptr<c10d::TCPStore> store;
};

struct nrseg_dist_group {
  c10::intrusive_ptr<c10d::Backend> backend;
  // Set for Gloo groups, which the layout check looks into.
  c10::intrusive_ptr<c10d::ProcessGroupGloo> gloo;
  c10::intrusive_ptr<c10d::Store> gloo_store;
};

struct nrseg_dist_work {
  c10::intrusive_ptr<c10d::Work> work;
};

namespace {

char* copy_string(const std::string& s) {
  char* out = static_cast<char*>(std::malloc(s.size() + 1));
  if (out != nullptr) {
    std::memcpy(out, s.data(), s.size());
    out[s.size()] = '\0';
  }
  return out;
}

// A failure of the shim's own checks.
struct ShimError : std::exception {
  std::string message;
  explicit ShimError(std::string m) : message(std::move(m)) {}
  const char* what() const noexcept override {
    return message.c_str();
  }
};

// c10::Error::what() appends a C++ backtrace; the message without it is what a user can read.
std::string c10_message(const c10::Error& e) {
  return e.what_without_backtrace();
}

template <typename F>
int guarded(char** err, F&& body) {
  try {
    body();
    return NRSEG_DIST_OK;
  } catch (const c10d::TimeoutError& e) {
    *err = copy_string(c10_message(e));
    return NRSEG_DIST_TIMEOUT;
  } catch (const c10::DistNetworkError& e) {
    *err = copy_string(c10_message(e));
    return NRSEG_DIST_NETWORK;
  } catch (const c10::DistStoreError& e) {
    *err = copy_string(c10_message(e));
    return NRSEG_DIST_STORE;
  } catch (const c10::DistBackendError& e) {
    *err = copy_string(c10_message(e));
    return NRSEG_DIST_BACKEND;
  } catch (const c10::Error& e) {
    *err = copy_string(c10_message(e));
    return NRSEG_DIST_TORCH;
  } catch (const ShimError& e) {
    *err = copy_string(e.message);
    return NRSEG_DIST_SHIM;
  } catch (const std::exception& e) {
    *err = copy_string(e.what());
    return NRSEG_DIST_OTHER;
  } catch (...) {
    *err = copy_string("unknown C++ exception");
    return NRSEG_DIST_OTHER;
  }
}

// One tensor as c10d's tensor list. A list of several would mean one tensor per device of this
// rank (replicas reduced together), never several buffers, so the interface takes one.
std::vector<at::Tensor> tensor_list(nrseg_dist_tensor* tensor) {
  if (tensor == nullptr) {
    throw ShimError("null tensor handle");
  }
  // A copy of the handle: it shares the storage, so the collective writes into the caller's
  // tensor, and keeps it alive while the work is in flight.
  return {*static_cast<at::Tensor*>(tensor)};
}

// Reaches the protected members of ProcessGroupGloo through member pointers (no object of this
// type is ever made).
struct GlooProbe : c10d::ProcessGroupGloo {
  static auto options() {
    return &GlooProbe::options_;
  }
  static auto c10d_store() {
    return &GlooProbe::c10dStore_;
  }
  static auto contexts() {
    return &GlooProbe::contexts_;
  }
  static auto threads() {
    return &GlooProbe::threads_;
  }
  static auto seq() {
    return &GlooProbe::seq_;
  }
  static auto default_ranks() {
    return &GlooProbe::defaultRanks_;
  }
  static auto pg_status() {
    return &GlooProbe::pgStatus_;
  }
};

template <typename M>
size_t offset_of(const c10d::ProcessGroupGloo* pg, M member) {
  return static_cast<size_t>(
      reinterpret_cast<const char*>(&(pg->*member)) - reinterpret_cast<const char*>(pg));
}

void expect(bool ok, const std::string& what) {
  if (!ok) {
    throw ShimError(
        "libtorch's ProcessGroupGloo does not match the c10d headers nrseg-dist was built with (" + what +
        "): rebuild against the torch whose library is loaded");
  }
}

// Compares what the header (as compiled here) says about a live ProcessGroupGloo with what the
// library's own out-of-line code wrote or returns. A torch whose class differs from the headers
// (another version, another build) fails one of these instead of corrupting memory silently.
void check_gloo_layout(
    const c10d::ProcessGroupGloo* pg,
    const c10d::ProcessGroupGloo::Options* options,
    const c10d::Store* store) {
  auto* mutable_pg = const_cast<c10d::ProcessGroupGloo*>(pg);
  // options_ and the Options layout: the library's create_default sets threads = 2 x devices.
  expect((pg->*GlooProbe::options()).get() == options, "options_");
  expect(!options->devices.empty(), "Options::devices");
  expect(options->threads == static_cast<int>(2 * options->devices.size()), "Options::threads");
  expect(mutable_pg->getNumThreads() == options->threads, "getNumThreads");
  // The constructor keeps the store it was given and makes one context per device and the
  // worker threads the options ask for.
  expect((pg->*GlooProbe::c10d_store()).get() == store, "c10dStore_");
  expect((pg->*GlooProbe::contexts()).size() == options->devices.size(), "contexts_");
  for (const auto& context : pg->*GlooProbe::contexts()) {
    expect(context != nullptr, "contexts_ entries");
  }
  expect((pg->*GlooProbe::threads()).size() == static_cast<size_t>(options->threads), "threads_");
  expect(pg->_getStore() != nullptr, "store_");
  // seq_ as the library's getSequenceNumberForGroup reads it.
  expect(pg->*GlooProbe::seq() == mutable_pg->getSequenceNumberForGroup(), "seq_");
  // defaultRanks_ as the library's groupRanks returns it (rank list of the default group).
  expect(&pg->groupRanks() == &(pg->*GlooProbe::default_ranks()), "defaultRanks_");
  expect(pg->groupRanks().size() == static_cast<size_t>(pg->getSize()), "groupRanks size");
  // pgStatus_, the last member, so the object's size as allocated here ends where the
  // library's does.
  const auto& status = pg->*GlooProbe::pg_status();
  expect(status != nullptr, "pgStatus_");
  expect(status->lastEnqueuedSeq <= static_cast<int64_t>(pg->*GlooProbe::seq()), "pgStatus_ sequence");
  expect(
      offset_of(pg, GlooProbe::pg_status()) + sizeof(status) == sizeof(c10d::ProcessGroupGloo),
      "sizeof(ProcessGroupGloo)");
}

std::chrono::milliseconds millis(int64_t ms) {
  return std::chrono::milliseconds(ms);
}

} // namespace

extern "C" {

void nrseg_dist_free_string(char* s) {
  std::free(s);
}

int nrseg_dist_store_tcp(
    const char* host,
    uint16_t port,
    uint32_t world_size,
    int is_server,
    int64_t timeout_ms,
    nrseg_dist_store** out,
    char** err) {
  return guarded(err, [&] {
    c10d::TCPStoreOptions opts;
    opts.port = port;
    opts.isServer = is_server != 0;
    opts.numWorkers = static_cast<size_t>(world_size);
    opts.waitWorkers = true;
    opts.timeout = millis(timeout_ms);
    auto store = c10::make_intrusive<c10d::TCPStore>(std::string(host), opts);
    *out = new nrseg_dist_store{std::move(store)};
  });
}

int nrseg_dist_store_set(nrseg_dist_store* store, const char* key, const uint8_t* value, size_t len, char** err) {
  return guarded(err, [&] {
    store->store->set(std::string(key), std::vector<uint8_t>(value, value + len));
  });
}

int nrseg_dist_store_check(nrseg_dist_store* store, const char* key, int* present, char** err) {
  return guarded(err, [&] { *present = store->store->check({std::string(key)}) ? 1 : 0; });
}

int nrseg_dist_store_get(nrseg_dist_store* store, const char* key, char** value, size_t* len, char** err) {
  return guarded(err, [&] {
    std::vector<uint8_t> bytes = store->store->get(std::string(key));
    char* buffer = static_cast<char*>(std::malloc(bytes.size() + 1));
    if (buffer == nullptr) {
      throw ShimError("out of memory reading a store value");
    }
    std::memcpy(buffer, bytes.data(), bytes.size());
    buffer[bytes.size()] = '\0';
    *value = buffer;
    *len = bytes.size();
  });
}

void nrseg_dist_store_free(nrseg_dist_store* store) {
  delete store;
}

int nrseg_dist_group_gloo(
    nrseg_dist_store* store,
    const char* prefix,
    int rank,
    int world_size,
    int64_t timeout_ms,
    nrseg_dist_group** out,
    char** err) {
  return guarded(err, [&] {
    auto prefixed = c10::make_intrusive<c10d::PrefixStore>(std::string(prefix) + "gloo", store->store);
    auto options = c10d::ProcessGroupGloo::Options::create_default(millis(timeout_ms));
    auto pg = c10::make_intrusive<c10d::ProcessGroupGloo>(prefixed, rank, world_size, options);
    c10::intrusive_ptr<c10d::Store> as_store = prefixed;
    check_gloo_layout(pg.get(), options.get(), as_store.get());
    c10::intrusive_ptr<c10d::Backend> backend = pg;
    *out = new nrseg_dist_group{std::move(backend), std::move(pg), std::move(as_store)};
  });
}

int nrseg_dist_group_nccl(
    nrseg_dist_store* store,
    const char* prefix,
    int rank,
    int world_size,
    int64_t timeout_ms,
    int device_index,
    nrseg_dist_group** out,
    char** err) {
  return guarded(err, [&] {
#ifdef NRSEG_DIST_NCCL
    c10::cuda::set_device(static_cast<c10::DeviceIndex>(device_index));
    auto prefixed = c10::make_intrusive<c10d::PrefixStore>(std::string(prefix) + "nccl", store->store);
    auto options = c10d::ProcessGroupNCCL::Options::create();
    options->timeout = millis(timeout_ms);
    c10::intrusive_ptr<c10d::Backend> backend =
        c10::make_intrusive<c10d::ProcessGroupNCCL>(prefixed, rank, world_size, options);
    *out = new nrseg_dist_group{std::move(backend), {}, {}};
#else
    (void)store;
    (void)prefix;
    (void)rank;
    (void)world_size;
    (void)timeout_ms;
    (void)device_index;
    (void)out;
    throw ShimError("this nrseg-dist was built without NCCL: rebuild with the `nccl` feature");
#endif
  });
}

void nrseg_dist_group_free(nrseg_dist_group* group) {
  delete group;
}

int nrseg_dist_group_layout_check(nrseg_dist_group* group, char** err) {
  return guarded(err, [&] {
    if (group->gloo) {
      check_gloo_layout(group->gloo.get(), group->gloo->getOptions().get(), group->gloo_store.get());
    }
  });
}

int nrseg_dist_allreduce(
    nrseg_dist_group* group,
    nrseg_dist_tensor* tensor,
    int op,
    nrseg_dist_work** out,
    char** err) {
  return guarded(err, [&] {
    if (op != NRSEG_DIST_SUM && op != NRSEG_DIST_MIN && op != NRSEG_DIST_MAX) {
      throw ShimError("unknown reduce op " + std::to_string(op));
    }
    std::vector<at::Tensor> list = tensor_list(tensor);
    c10d::AllreduceOptions opts;
    opts.reduceOp = c10d::ReduceOp(static_cast<c10d::ReduceOp::RedOpType>(op));
    auto work = group->backend->allreduce(list, opts);
    *out = new nrseg_dist_work{std::move(work)};
  });
}

int nrseg_dist_broadcast(
    nrseg_dist_group* group,
    nrseg_dist_tensor* tensor,
    int root,
    nrseg_dist_work** out,
    char** err) {
  return guarded(err, [&] {
    std::vector<at::Tensor> list = tensor_list(tensor);
    c10d::BroadcastOptions opts;
    opts.rootRank = root;
    auto work = group->backend->broadcast(list, opts);
    *out = new nrseg_dist_work{std::move(work)};
  });
}

namespace {

// Sums a tensor in place over the group and waits for it.
void sum_in_place(c10d::Backend& backend, at::Tensor& tensor) {
  std::vector<at::Tensor> list{tensor};
  c10d::AllreduceOptions opts;
  opts.reduceOp = c10d::ReduceOp(c10d::ReduceOp::SUM);
  backend.allreduce(list, opts)->wait();
}

// y = sum over ranks of x; dL/dx = sum over ranks of dL/dy (every rank's y is the same sum, so
// every rank's loss reaches every rank's x through it). The group travels as its address:
// `saved_data` holds IValues, and the caller keeps the group alive for the whole run.
struct SumOverRanks : public torch::autograd::Function<SumOverRanks> {
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& x, int64_t group) {
    ctx->saved_data["group"] = group;
    at::Tensor y = x.detach().contiguous().clone();
    sum_in_place(*reinterpret_cast<nrseg_dist_group*>(group)->backend, y);
    return y;
  }

  static torch::autograd::variable_list backward(
      torch::autograd::AutogradContext* ctx,
      torch::autograd::variable_list grads) {
    auto* group = reinterpret_cast<nrseg_dist_group*>(ctx->saved_data["group"].toInt());
    at::Tensor g = grads[0].contiguous().clone();
    sum_in_place(*group->backend, g);
    return {g, at::Tensor()};
  }
};

}  // namespace

int nrseg_dist_allreduce_sum_autograd(
    nrseg_dist_group* group,
    nrseg_dist_tensor* input,
    nrseg_dist_tensor** out,
    char** err) {
  return guarded(err, [&] {
    if (group == nullptr || input == nullptr) {
      throw ShimError("null group or tensor handle");
    }
    const at::Tensor& x = *static_cast<at::Tensor*>(input);
    at::Tensor y = SumOverRanks::apply(x, reinterpret_cast<int64_t>(group));
    *out = new at::Tensor(std::move(y));
  });
}

int nrseg_dist_barrier(nrseg_dist_group* group, nrseg_dist_work** out, char** err) {
  return guarded(err, [&] {
    auto work = group->backend->barrier(c10d::BarrierOptions());
    *out = new nrseg_dist_work{std::move(work)};
  });
}

int nrseg_dist_work_wait(nrseg_dist_work* work, char** err) {
  return guarded(err, [&] { work->work->wait(); });
}

void nrseg_dist_work_free(nrseg_dist_work* work) {
  delete work;
}

} // extern "C"
