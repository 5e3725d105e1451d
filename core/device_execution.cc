#include "device_execution.h"

#include <map>
#include <optional>
#include <set>
#include <utility>

#include "absl/strings/str_cat.h"

#ifdef SM4DEPTH_WITH_CUDA
#include <ATen/cuda/CUDAGraph.h>
#include <c10/cuda/CUDAFunctions.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <cuda_runtime_api.h>
#endif

namespace sm4depth {

namespace {

class HostExecution final : public DeviceExecution {
 public:
  void Run(const std::function<void()>& fn) override { fn(); }
  const NetworkOutput* Replay(Sm4DepthNetImpl&, const torch::Tensor&) override { return nullptr; }
  std::vector<torch::Tensor> ToHost(const std::vector<torch::Tensor>& tensors) override {
    std::vector<torch::Tensor> out;
    out.reserve(tensors.size());
    for (const torch::Tensor& t : tensors) out.push_back(t.defined() ? t.cpu() : t);
    return out;
  }
};

#ifdef SM4DEPTH_WITH_CUDA

class CudaExecution final : public DeviceExecution {
 public:
  CudaExecution(c10::DeviceIndex index, bool graphs)
      : device_(c10::DeviceType::CUDA, index),
        // A stream of the model's own, not the device's default stream: its copies and kernels
        // do not wait on other work on the device (another model, another library), and graph
        // capture needs a stream other than the default one (CUDAGraph::capture_begin refuses
        // the default stream). High priority: the network is this process's latency path.
        stream_(c10::cuda::getStreamFromPool(/*isHighPriority=*/true, index)),
        graphs_(graphs) {}

  void Run(const std::function<void()>& fn) override {
    c10::cuda::CUDAStreamGuard guard(stream_);  // the device too; restored on return or throw
    fn();
  }

  const NetworkOutput* Replay(Sm4DepthNetImpl& net, const torch::Tensor& host_input) override {
    if (!graphs_) return nullptr;
    const int64_t batch = host_input.size(0);
    if (failed_.count(batch) != 0) return nullptr;
    if (auto it = captured_.find(batch); it != captured_.end()) {
      Captured& c = *it->second;
      c.input.copy_(host_input, /*non_blocking=*/true);
      c.graph.replay();
      return &c.output;
    }
    auto c = std::make_unique<Captured>();
    try {
      // The graph reads its input from one device tensor: each replay first copies the batch
      // into it (asynchronous, from page-locked memory, ordered before the replay on the stream).
      c->input = torch::empty(host_input.sizes(), host_input.options().device(device_));
      c->input.copy_(host_input, /*non_blocking=*/true);
      // One eager pass on this stream first: cuBLAS and cuDNN handles, workspaces and the
      // layouts' first-use allocations happen outside the capture, where they are allowed.
      {
        EncodedBatch e = net.Encode(c->input);
        NetworkOutput o = net.Decode(e, e.bin_centers);
      }
      stream_.synchronize();
      // One memory pool for every batch size's graph. Safe here because the graphs never
      // exchange tensors: each reads only its own input (allocated outside the pool) and its
      // outputs stay allocated, and replays run one at a time on one stream, outputs copied
      // out before the next; what a later capture reuses of the pool is an earlier graph's
      // scratch. Without it every size kept its own activations' worth of device memory
      // (sizes 1..16 would hold 136 frames' worth instead of 16).
      if (!pool_) pool_ = at::cuda::graph_pool_handle();
      c->graph.capture_begin(*pool_);
      try {
        EncodedBatch e = net.Encode(c->input);
        c->output = net.Decode(e, e.bin_centers);
        // The temporaries die inside the capture: their memory belongs to the graph's pool.
      } catch (...) {
        EndFailedCapture(c->graph);
        throw;
      }
      c->graph.capture_end();
    } catch (const std::exception& e) {
      // TRAP (not seen yet, no device here): an operation that needs the host in the middle of
      // the forward (a copy from pageable memory, a size read back) cannot be captured. The
      // batch size then runs eagerly for good, with the reason kept for the server's log.
      failed_.insert(batch);
      error_ = absl::StrCat("batch ", batch, ": ", e.what());
      return nullptr;
    }
    // Capturing records the kernels without running them: the first result is a replay too.
    c->graph.replay();
    Captured& kept = *captured_.emplace(batch, std::move(c)).first->second;
    return &kept.output;
  }

  std::vector<torch::Tensor> ToHost(const std::vector<torch::Tensor>& tensors) override {
    std::vector<torch::Tensor> out;
    out.reserve(tensors.size());
    for (const torch::Tensor& t : tensors) {
      if (!t.defined()) {
        out.push_back(t);
        continue;
      }
      // Page-locked (LibTorch's caching host allocator reuses the blocks), so the copy is an
      // asynchronous DMA on this stream; one wait below for all of them.
      torch::Tensor host = torch::empty(
          t.sizes(), t.options().device(torch::kCPU).pinned_memory(true));
      host.copy_(t, /*non_blocking=*/true);
      out.push_back(std::move(host));
    }
    stream_.synchronize();
    return out;
  }

  int captured_graphs() const override { return static_cast<int>(captured_.size()); }
  std::string graph_error() const override { return error_; }

 private:
  struct Captured {
    at::cuda::CUDAGraph graph;
    torch::Tensor input;
    NetworkOutput output;
  };

  // An operation threw while the stream was capturing: end the capture (LibTorch's
  // capture_end also tells its caching allocator that the capture is over, which a plain
  // cudaStreamEndCapture would not) and clear the error CUDA recorded for it.
  void EndFailedCapture(at::cuda::CUDAGraph& graph) {
    try {
      graph.capture_end();
    } catch (const std::exception&) {
      // An invalidated capture makes capture_end throw after it has ended the capture.
    }
    cudaStreamCaptureStatus status = cudaStreamCaptureStatusNone;
    if (cudaStreamIsCapturing(stream_.stream(), &status) == cudaSuccess &&
        status != cudaStreamCaptureStatusNone) {
      cudaGraph_t left = nullptr;
      if (cudaStreamEndCapture(stream_.stream(), &left) == cudaSuccess && left != nullptr) {
        cudaGraphDestroy(left);
      }
    }
    (void)cudaGetLastError();
  }

  c10::Device device_;
  c10::cuda::CUDAStream stream_;
  bool graphs_;
  std::map<int64_t, std::unique_ptr<Captured>> captured_;
  std::set<int64_t> failed_;
  std::optional<c10::cuda::MempoolId_t> pool_;
  std::string error_;
};

#endif  // SM4DEPTH_WITH_CUDA

}  // namespace

bool BuiltWithCudaPaths() {
#ifdef SM4DEPTH_WITH_CUDA
  return true;
#else
  return false;
#endif
}

absl::StatusOr<std::unique_ptr<DeviceExecution>> DeviceExecution::Create(
    const c10::Device& device, bool cuda_graphs) {
  if (!device.is_cuda()) {
    if (cuda_graphs) return absl::InvalidArgumentError("CUDA graphs need a CUDA device");
    return std::unique_ptr<DeviceExecution>(new HostExecution());
  }
#ifdef SM4DEPTH_WITH_CUDA
  try {
    const c10::DeviceIndex index = device.has_index() ? device.index() : c10::cuda::current_device();
    return std::unique_ptr<DeviceExecution>(new CudaExecution(index, cuda_graphs));
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("setting up ", device.str(), " failed: ", e.what()));
  }
#else
  // LibTorch has CUDA but this build was configured without its CUDA libraries: the work runs
  // on the device's default stream, with synchronous copies back.
  if (cuda_graphs) {
    return absl::FailedPreconditionError(
        "CUDA graphs need sm4depth built against a CUDA LibTorch (Torch_DIR); this build has "
        "no CUDA code paths");
  }
  return std::unique_ptr<DeviceExecution>(new HostExecution());
#endif
}

}  // namespace sm4depth
