// Test-only hooks at the points where a cancellation can race a frame: decoding, admission,
// the network's run and the stream's write. The service library the server links has none (the
// macro is empty); the library tests/fault_injection_test.cc links is built again with
// SM4DEPTH_FAULT_INJECTION, and its hook blocks a point until the test has cancelled the call.
#ifndef SM4DEPTH_SERVER_FAULT_INJECTION_H_
#define SM4DEPTH_SERVER_FAULT_INJECTION_H_

#include <cstdint>
#include <functional>

namespace sm4depth::server::fault {

enum class Point {
  kDecode,     // on a worker, before the frame is decoded and aligned
  kAdmission,  // on the stream's gRPC thread, before the scheduler admits the frame
  kRun,        // on the device thread, before the batch runs (once per frame in it)
  kWrite,      // before the stream starts writing an answer
  kInstall,    // on the loader thread, the model loaded and warmed up, before it serves (0)
};

// Called at every point with the frame's stream; may block. Set before traffic, cleared after.
using Hook = std::function<void(Point point, uint64_t stream_id)>;
void SetHook(Hook hook);
void Reached(Point point, uint64_t stream_id);

}  // namespace sm4depth::server::fault

#ifdef SM4DEPTH_FAULT_INJECTION
#define SM4DEPTH_FAULT_POINT(point, stream_id) \
  ::sm4depth::server::fault::Reached(::sm4depth::server::fault::Point::point, (stream_id))
#else
// Nothing runs: sizeof names the argument without evaluating it (no unused-variable warning).
#define SM4DEPTH_FAULT_POINT(point, stream_id) static_cast<void>(sizeof(stream_id))
#endif

#endif  // SM4DEPTH_SERVER_FAULT_INJECTION_H_
