// Stand-in for gloo/context.h (see ../README.md). ProcessGroupGloo.hpp holds contexts only as
// std::shared_ptr<gloo::Context>; its inline setTimeout calls Context::setTimeout, so the
// declaration must exist. The shim never calls it (setTimeout is reached, if ever, through the
// library's vtable), so it is declared and never defined.
#pragma once

#include <chrono>

namespace gloo {
class Context {
 public:
  Context() = delete;
  void setTimeout(std::chrono::milliseconds timeout);
};
} // namespace gloo
