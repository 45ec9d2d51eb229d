// Stand-in for gloo/rendezvous/store.h (see ../../README.md). ProcessGroupGloo.hpp derives its
// inline GlooStore from gloo::rendezvous::Store and overrides set/get/wait, so those virtuals
// must be declared; the shim never constructs a GlooStore, so no vtable or code built from this
// declaration is ever used. GLOO_STORE_HAS_STORE_V2 stays undefined, which removes the
// extended overrides from GlooStore.
#pragma once

#include <chrono>
#include <string>
#include <vector>

namespace gloo {
namespace rendezvous {
class Store {
 public:

 protected:
  Store() = default;

 public:
  virtual ~Store() = default;
  virtual void set(const std::string& key, const std::vector<char>& data) = 0;
  virtual std::vector<char> get(const std::string& key) = 0;
  virtual void wait(const std::vector<std::string>& keys) = 0;
  virtual void wait(const std::vector<std::string>& keys, const std::chrono::milliseconds& timeout) = 0;
};
} // namespace rendezvous
} // namespace gloo
