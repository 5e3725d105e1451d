// Where DepthModel's work runs: the stream, the copies back to the host, and optional CUDA
// graphs of the plain forward. One mechanism on every device: PredictInputs runs its body
// through Run, tries Replay for the plain forward, and copies its outputs back with ToHost.
//   - CPU: Run calls the function, Replay has nothing, ToHost returns the tensors as they are.
//   - CUDA (device_execution.cc, built with SM4DEPTH_WITH_CUDA where LibTorch has CUDA):
//     a stream of the model's own; the input goes up as an asynchronous copy from page-locked
//     memory on it, the outputs come back as asynchronous copies into page-locked memory and
//     one wait on that stream; with cuda_graphs, the plain forward of each batch size is
//     captured once and replayed after.
// Core-internal (LibTorch types): only core/depth_model.cc includes it. It names no CUDA type,
// so depth_model.cc compiles the same with and without CUDA.
//
// Not run yet: no GPU and no CUDA build of LibTorch on the machines this was written on.
// Where Debian's LibTorch and a CUDA toolkit are both there, the build compiles the CUDA code
// of device_execution.cc (not linked: Debian's LibTorch has no CUDA libraries), so it at least
// compiles against LibTorch 1.13's CUDA headers (core/CMakeLists.txt, cuda_paths_compile).
// tests/gpu/run.sh runs it on a device.
#ifndef SM4DEPTH_CORE_DEVICE_EXECUTION_H_
#define SM4DEPTH_CORE_DEVICE_EXECUTION_H_

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include <c10/core/Device.h>

#include "absl/status/statusor.h"
#include "sm4depth_net.h"

namespace sm4depth {

// Whether this build has the CUDA code paths (LibTorch with CUDA found at configure time).
bool BuiltWithCudaPaths();

class DeviceExecution {
 public:
  // cuda_graphs: capture the plain forward per batch size (CUDA only; the caller checked).
  static absl::StatusOr<std::unique_ptr<DeviceExecution>> Create(const c10::Device& device,
                                                                 bool cuda_graphs);
  virtual ~DeviceExecution() = default;

  // Runs fn with this execution's stream current on the calling thread.
  virtual void Run(const std::function<void()>& fn) = 0;
  // Inside Run: the plain forward (Encode, then Decode with the encoder's own centres) of a
  // host batch through the CUDA graph for its batch size, captured the first time that size
  // comes. The outputs are the graph's own tensors, overwritten by its next replay: copy them
  // out (ToHost) before. Null when graphs are off or that size could not be captured; the
  // caller then runs the forward itself (a failed capture is not tried again).
  virtual const NetworkOutput* Replay(Sm4DepthNetImpl& net, const torch::Tensor& host_input) = 0;
  // Inside Run: host copies of the tensors (undefined ones stay undefined), all complete.
  virtual std::vector<torch::Tensor> ToHost(const std::vector<torch::Tensor>& tensors) = 0;

  // Graphs captured so far, and why the last capture that failed did.
  virtual int captured_graphs() const { return 0; }
  virtual std::string graph_error() const { return {}; }
};

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_DEVICE_EXECUTION_H_
