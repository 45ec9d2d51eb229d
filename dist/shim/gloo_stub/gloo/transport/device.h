// Stand-in for gloo/transport/device.h (see ../../README.md). ProcessGroupGloo.hpp holds
// devices as std::shared_ptr<gloo::transport::Device> and unbound buffers as
// std::unique_ptr<gloo::transport::UnboundBuffer>: incomplete types are enough.
#pragma once

namespace gloo {
namespace transport {
class Device;
class UnboundBuffer;
} // namespace transport
} // namespace gloo
