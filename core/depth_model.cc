#include "sm4depth/depth_model.h"

#include <ATen/Context.h>
#include <ATen/Parallel.h>
#include <malloc.h>
#include <c10/core/InferenceMode.h>
#include <torch/cuda.h>

#include <cpuid.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <thread>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "device_execution.h"
#include "infer_config.h"
#include "sm4depth_net.h"
#include "state_dict.h"

namespace sm4depth {

const char* PrecisionName(Precision p) {
  switch (p) {
    case Precision::kFloat32: return "fp32";
    case Precision::kFloat16: return "fp16";
    case Precision::kBFloat16: return "bf16";
  }
  return "?";
}

absl::StatusOr<Precision> ParsePrecision(absl::string_view name) {
  if (name == "fp32") return Precision::kFloat32;
  if (name == "fp16") return Precision::kFloat16;
  if (name == "bf16") return Precision::kBFloat16;
  return absl::InvalidArgumentError(
      absl::StrCat("unknown precision '", name, "' (known: fp32, fp16, bf16)"));
}

bool CpuSupportsBf16() {
  // Test hook: behave as a CPU without bf16 instructions would.
  if (const char* off = std::getenv("SM4DEPTH_DISABLE_CPU_BF16"); off && *off && *off != '0') {
    return false;
  }
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return false;
  const unsigned max_subleaf = a;
  const bool amx_bf16 = d & (1u << 22);
  const bool avx512f = b & (1u << 16);
  bool avx512_bf16 = false;
  if (max_subleaf >= 1 && __get_cpuid_count(7, 1, &a, &b, &c, &d)) avx512_bf16 = a & (1u << 5);
  // The OS must save the AVX-512 state (XCR0 bits 5-7) for the instructions to be usable.
  unsigned a1 = 0, b1 = 0, c1 = 0, d1 = 0;
  if (!__get_cpuid(1, &a1, &b1, &c1, &d1) || !(c1 & (1u << 27))) return false;  // OSXSAVE
  unsigned lo = 0, hi = 0;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  const bool os_avx512 = (lo & 0xe6) == 0xe6;
  return os_avx512 && ((avx512f && avx512_bf16) || amx_bf16);
}

std::vector<double> RangeDomainUpperBounds(int k, double z_min, double z_max) {
  std::vector<double> bounds;
  double sum = 0;
  for (int i = 1; i <= k; ++i) {
    sum += 2.0 * i * (z_max - z_min) / (k * (1.0 + k));
    bounds.push_back(z_min + sum);
  }
  return bounds;
}

namespace {

// The network's input of a mirrored image from the input of the image: each row of each plane
// reversed (the same values NormalizeToChw(aligned, mirror = true) computes).
void MirrorChw(const float* in, int h, int w, float* out) {
  for (int row = 0; row < 3 * h; ++row) {
    const float* src = in + static_cast<size_t>(row) * w;
    std::reverse_copy(src, src + w, out + static_cast<size_t>(row) * w);
  }
}

}  // namespace

cv::Mat FuseFlipTta(const cv::Mat& d, const cv::Mat& back) {
  const int w = d.cols;
  // m(x) = 1 - clamp(20 (x - 0.05), 0, 1) for x = linspace(0, 1, W); m_hat = fliplr(m).
  std::vector<float> m(w);
  for (int x = 0; x < w; ++x) {
    const double t = w > 1 ? static_cast<double>(x) / (w - 1) : 0.0;
    m[x] = static_cast<float>(1.0 - std::clamp(20.0 * (t - 0.05), 0.0, 1.0));
  }
  cv::Mat out(d.rows, w, CV_32F);
  for (int y = 0; y < d.rows; ++y) {
    const float* a = d.ptr<float>(y);
    const float* b = back.ptr<float>(y);
    float* o = out.ptr<float>(y);
    for (int x = 0; x < w; ++x) {
      const float mx = m[x], mh = m[w - 1 - x];
      o[x] = mh * a[x] + mx * b[x] + (1.0f - mx - mh) * (a[x] + b[x]) * 0.5f;
    }
  }
  return out;
}

struct DepthModel::Impl {
  ModelInfo info;
  torch::Device device{torch::kCPU};
  Sm4DepthNet net{nullptr};
  std::unique_ptr<DeviceExecution> execution;  // the stream, copies back, CUDA graphs
  std::unique_ptr<InputPool> inputs;
  // The batch tensor of the largest batch so far that needed gathering (inputs that do not lie
  // side by side, or mirrors): smaller batches use its first rows. Predict runs on one thread
  // at a time.
  torch::Tensor gathered;
  std::atomic<int64_t> gathered_batches{0};
};

DepthModel::DepthModel(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {
  InputPool::Allocator allocator;
  if (impl_->device.is_cuda()) {
    // Page-locked host memory from LibTorch's host allocator, so that the copy to the device
    // is one asynchronous DMA. The pool holds each tensor for good: a buffer is reused only
    // after the Predict that read it has returned (it waits for its results), so no copy is
    // still in flight. Not run here: no CUDA LibTorch on these machines (docs/PERFORMANCE.md).
    allocator = [](size_t bytes) {
      auto t = torch::empty({static_cast<int64_t>((bytes + 3) / 4)},
                            torch::TensorOptions().dtype(torch::kFloat32).pinned_memory(true));
      auto owner = std::make_shared<torch::Tensor>(t);
      return InputPool::Memory{owner->data_ptr<float>(), owner};
    };
  }
  impl_->inputs = std::make_unique<InputPool>(impl_->info.input_width, impl_->info.input_height,
                                              std::move(allocator));
}
DepthModel::~DepthModel() = default;
const ModelInfo& DepthModel::info() const { return impl_->info; }
int DepthModel::captured_cuda_graphs() const { return impl_->execution->captured_graphs(); }
std::string DepthModel::cuda_graph_error() const { return impl_->execution->graph_error(); }
InputPool& DepthModel::inputs() { return *impl_->inputs; }
int64_t DepthModel::gathered_batches() const { return impl_->gathered_batches.load(); }

namespace {

// Device, precision and threads, checked before the network is built.
absl::StatusOr<torch::Device> ResolveDevice(const ModelOptions& options) {
  torch::Device device(torch::kCPU);
  try {
    device = torch::Device(options.device);
  } catch (const std::exception&) {
    return absl::InvalidArgumentError(
        absl::StrCat("unknown device '", options.device, "' (use cpu, cuda or cuda:N)"));
  }
  if (device.is_cuda()) {
    if (!torch::cuda::is_available()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "device ", options.device, " requested but this LibTorch build has no usable CUDA"));
    }
    if (device.has_index() &&
        device.index() >= static_cast<int>(torch::cuda::device_count())) {
      return absl::InvalidArgumentError(absl::StrCat("device ", options.device, " does not exist (",
                                                     torch::cuda::device_count(),
                                                     " CUDA devices)"));
    }
  } else if (!device.is_cpu()) {
    return absl::InvalidArgumentError(
        absl::StrCat("unsupported device '", options.device, "' (use cpu, cuda or cuda:N)"));
  }
  if (options.cuda_graphs && !device.is_cuda()) {
    return absl::InvalidArgumentError("CUDA graphs need a CUDA device (--device cuda)");
  }
  if (options.cuda_graphs && !BuiltWithCudaPaths()) {
    return absl::FailedPreconditionError(
        "CUDA graphs need sm4depth built against a CUDA LibTorch (Torch_DIR); this build has "
        "no CUDA code paths");
  }
  if (device.is_cpu() && options.precision == Precision::kFloat16) {
    return absl::InvalidArgumentError(
        "precision fp16 runs on CUDA only; on the CPU use bf16 (AVX512-BF16 or AMX) or fp32");
  }
  if (device.is_cpu() && options.precision == Precision::kBFloat16 && !CpuSupportsBf16()) {
    return absl::FailedPreconditionError(
        "precision bf16 needs a CPU with AVX512-BF16 or AMX, and this one has neither; use fp32");
  }
  if (options.threads < 0) return absl::InvalidArgumentError("threads must be >= 0");
  return device;
}

c10::ScalarType LowType(Precision p) {
  return p == Precision::kFloat16 ? torch::kHalf : torch::kBFloat16;
}

}  // namespace

void RetainFreedMemory() {
  static const bool done = [] {
    // Serve every allocation from the heap (no per-allocation mmap) and never trim it, so the
    // steady state of repeated forwards touches no fresh pages.
    mallopt(M_MMAP_MAX, 0);
    mallopt(M_TRIM_THRESHOLD, 1 << 30);
    // TRAP: one heap for every thread. glibc gives other threads their own arenas, whose heaps
    // are given back to the OS as they shrink whatever the trim threshold; the service runs the
    // network on its device thread, and with a second frame in flight the base07 bf16 forward
    // took 770 ms there instead of 604 (fresh pages again). With one arena: 642 ms.
    mallopt(M_ARENA_MAX, 1);
    return true;
  }();
  (void)done;
}

namespace {

int ApplyThreads(int requested) {
  // LibTorch's intra-op pool defaults to one thread on these machines (SPEED.md): set it.
  int n = requested > 0 ? requested : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  at::set_num_threads(n);
  return n;
}

absl::StatusOr<std::unique_ptr<DepthModel::Impl>> BuildImpl(const NetworkConfig& config,
                                                            const ModelOptions& options) {
  if (absl::Status st = CheckModelOptions(options); !st.ok()) return st;
  auto device = ResolveDevice(options);
  if (!device.ok()) return device.status();
  if (absl::Status st = CheckInputSize(config, options.input_height, options.input_width);
      !st.ok()) {
    return st;
  }
  auto impl = std::make_unique<DepthModel::Impl>();
  impl->device = *device;
  impl->info.config = config;
  impl->info.variant = VariantName(config);
  impl->info.device = options.device;
  impl->info.precision = options.precision;
  impl->info.input_height = options.input_height;
  impl->info.input_width = options.input_width;
  impl->info.threads = ApplyThreads(options.threads);
  impl->info.cuda_graphs = options.cuda_graphs;
  auto execution = DeviceExecution::Create(*device, options.cuda_graphs);
  if (!execution.ok()) return execution.status();
  impl->execution = std::move(*execution);
  if (device->is_cuda() && options.precision == Precision::kFloat32) {
    // fp32 means fp32: cuDNN's convolutions would otherwise run in TF32 (10 mantissa bits) by
    // default, and fp32 parity with the authors' network would be lost. Process-wide.
    at::globalContext().setAllowTF32CuDNN(false);
    at::globalContext().setAllowTF32CuBLAS(false);
  }
  if (options.retain_freed_memory) RetainFreedMemory();
  impl->info.range_domain_upper_bounds_m = RangeDomainUpperBounds(config.range_domains);
  try {
    impl->net = Sm4DepthNet(config);
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("building the network failed: ", e.what()));
  }
  return impl;
}

absl::Status Finish(DepthModel::Impl& impl) {
  try {
    impl.net->eval();
    impl.net->to(impl.device);
    if (impl.info.precision != Precision::kFloat32) {
      impl.net->UseLowPrecision(LowType(impl.info.precision));
    } else if (impl.device.is_cpu()) {
      impl.net->UseOnednnLinears();
    }
    impl.net->PrepareForInput(impl.info.input_height, impl.info.input_width);
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("moving the network to ", impl.info.device,
                                            " failed: ", e.what()));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status CheckModelOptions(const ModelOptions& options) {
  if (options.threads < 0 || options.threads > kMaxThreads) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "--threads must be in 0..%d (0: one per core), got %d", kMaxThreads, options.threads));
  }
  return ResolveDevice(options).status();
}

absl::StatusOr<std::unique_ptr<DepthModel>> DepthModel::Load(const std::string& checkpoint,
                                                             const ModelOptions& options) {
  if (auto device = ResolveDevice(options); !device.ok()) return device.status();
  auto dict = ReadStateDict(checkpoint);
  if (!dict.ok()) return dict.status();
  auto config = InferNetworkConfig(*dict);
  if (!config.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(checkpoint, ": ", config.status().message()));
  }
  auto impl = BuildImpl(*config, options);
  if (!impl.ok()) return impl.status();
  if (absl::Status st = LoadStateDict(*(*impl)->net, *dict); !st.ok()) return st;
  int64_t params = 0;
  for (const auto& [name, t] : dict->tensors) {
    if (DTypeIsFloating(t.dtype)) params += t.numel();
  }
  (*impl)->info.parameters = params;
  (*impl)->info.source = checkpoint;
  (*impl)->info.format = WeightsFormatName(dict->format);
  if (absl::Status st = Finish(**impl); !st.ok()) return st;
  return std::unique_ptr<DepthModel>(new DepthModel(std::move(*impl)));
}

absl::Status DepthModel::CheckRandomSpec(absl::string_view spec) {
  std::vector<std::string> parts = absl::StrSplit(spec, ':');
  uint64_t seed = 0;
  if (parts.size() > 2 || (parts.size() == 2 && !absl::SimpleAtoi(parts[1], &seed))) {
    return absl::InvalidArgumentError(
        absl::StrCat("bad random-weights spec '", spec, "' (use VARIANT[:SEED], e.g. base07:0)"));
  }
  return NamedVariant(parts[0]).status();
}

absl::StatusOr<std::unique_ptr<DepthModel>> DepthModel::CreateRandom(absl::string_view spec,
                                                                     const ModelOptions& options) {
  if (absl::Status st = CheckRandomSpec(spec); !st.ok()) return st;
  std::vector<std::string> parts = absl::StrSplit(spec, ':');
  uint64_t seed = 0;
  if (parts.size() == 2) (void)absl::SimpleAtoi(parts[1], &seed);
  auto config = NamedVariant(parts[0]);
  if (!config.ok()) return config.status();
  auto impl = BuildImpl(*config, options);
  if (!impl.ok()) return impl.status();
  InitializeRandomWeights(*(*impl)->net, seed);
  int64_t params = 0;
  for (const auto& p : (*impl)->net->parameters(true)) params += p.numel();
  for (const auto& b : (*impl)->net->buffers(true)) {
    if (b.is_floating_point()) params += b.numel();
  }
  (*impl)->info.parameters = params;
  (*impl)->info.source = absl::StrCat("random:", parts[0], ":", seed);
  (*impl)->info.format = "random";
  (*impl)->info.random_weights = true;
  if (absl::Status st = Finish(**impl); !st.ok()) return st;
  return std::unique_ptr<DepthModel>(new DepthModel(std::move(*impl)));
}

namespace {

// Lets a cv::Mat own a tensor: OpenCV's way for foreign memory (cv2's NumpyAllocator does the
// same for NumPy arrays), a UMatData whose allocator lets the owner go when the last Mat that
// shares it goes. Mats OpenCV makes from such a Mat (clone, create at another size) take
// OpenCV's own memory.
class TensorOwner final : public cv::MatAllocator {
 public:
  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data, size_t* step,
                         cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    return cv::Mat::getStdAllocator()->allocate(dims, sizes, type, data, step, flags, usage);
  }
  bool allocate(cv::UMatData* u, cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    return cv::Mat::getStdAllocator()->allocate(u, flags, usage);
  }
  void deallocate(cv::UMatData* u) const override {
    if (u == nullptr || u->refcount != 0 || u->urefcount != 0) return;
    delete static_cast<torch::Tensor*>(u->userdata);
    delete u;
  }
};

// A 2-D map as a CV_32F Mat over the tensor's own memory (no copy; a conversion or a gather
// only where the tensor is not already float and contiguous on the CPU): the answer is
// encoded from the network's output as it lies.
cv::Mat ToMat(const torch::Tensor& map2d) {
  static const TensorOwner* const owner = new TensorOwner;  // never destroyed: Mats may outlive
  torch::Tensor t = map2d.to(torch::kCPU, torch::kFloat32).contiguous();
  cv::Mat m(static_cast<int>(t.size(0)), static_cast<int>(t.size(1)), CV_32F,
            t.data_ptr<float>());
  auto* u = new cv::UMatData(owner);
  u->data = u->origdata = m.data;
  u->size = sizeof(float) * static_cast<size_t>(t.numel());
  u->userdata = new torch::Tensor(std::move(t));
  m.u = u;
  m.addref();
  return m;
}

std::vector<float> ToVector(const torch::Tensor& v) {
  auto t = v.to(torch::kCPU, torch::kFloat32).contiguous();
  return std::vector<float>(t.data_ptr<float>(), t.data_ptr<float>() + t.numel());
}

}  // namespace

absl::StatusOr<std::vector<DepthPrediction>> DepthModel::Predict(
    const std::vector<cv::Mat>& aligned, const std::vector<PredictOptions>& options) {
  const ModelInfo& info = impl_->info;
  if (!options.empty() && options.size() != aligned.size()) {
    return absl::InvalidArgumentError("Predict: one PredictOptions per image, or none");
  }
  std::vector<InputBuffer> inputs;
  for (size_t i = 0; i < aligned.size(); ++i) {
    const cv::Mat& a = aligned[i];
    if (a.type() != CV_32FC3 || a.rows != info.input_height || a.cols != info.input_width) {
      return absl::InvalidArgumentError(absl::StrCat(
          "Predict: image ", i, " must be CV_32FC3 ", info.input_width, "x", info.input_height,
          ", got type ", a.type(), " ", a.cols, "x", a.rows));
    }
    inputs.push_back(impl_->inputs->Acquire());
    NormalizeToChw(a, inputs.back().data(), false);
  }
  return PredictInputs(inputs, options);
}

absl::StatusOr<std::vector<DepthPrediction>> DepthModel::PredictInputs(
    const std::vector<InputBuffer>& inputs, const std::vector<PredictOptions>& options) {
  const ModelInfo& info = impl_->info;
  if (inputs.empty()) return std::vector<DepthPrediction>{};
  if (!options.empty() && options.size() != inputs.size()) {
    return absl::InvalidArgumentError("Predict: one PredictOptions per input, or none");
  }
  auto opt = [&](size_t i) { return options.empty() ? PredictOptions{} : options[i]; };
  std::vector<int> mirror_slot(inputs.size(), -1);
  int batch = static_cast<int>(inputs.size());
  for (size_t i = 0; i < inputs.size(); ++i) {
    const InputBuffer& in = inputs[i];
    if (in.empty() || in.width() != info.input_width || in.height() != info.input_height) {
      return absl::InvalidArgumentError(absl::StrCat(
          "Predict: input ", i, " is ", in.width(), "x", in.height(), "; the model's is ",
          info.input_width, "x", info.input_height));
    }
    if (opt(i).flip_tta) mirror_slot[i] = batch++;
  }
  try {
    c10::InferenceMode guard;
    const int64_t h = info.input_height, w = info.input_width;
    const bool cuda = impl_->device.is_cuda();
    torch::Tensor input;
    if (batch == static_cast<int>(inputs.size()) && InputPool::Adjacent(inputs)) {
      // The buffers the images were aligned into are the network's input: one buffer, or
      // neighbours in the pool's ring (InputPool::AcquireInSequence). No copy (on CUDA they
      // are page-locked, and the copy to the device is the DMA below).
      input = torch::from_blob(inputs[0].data(), {batch, 3, h, w}, torch::kFloat32);
    } else {
      impl_->gathered_batches.fetch_add(1, std::memory_order_relaxed);
      // The batch's one gathering copy, into a tensor kept from call to call (pinned on CUDA).
      if (!impl_->gathered.defined() || impl_->gathered.size(0) < batch) {
        impl_->gathered = torch::empty(
            {batch, 3, h, w}, torch::TensorOptions().dtype(torch::kFloat32).pinned_memory(cuda));
      }
      input = impl_->gathered.narrow(0, 0, batch);
      float* base = input.data_ptr<float>();
      const size_t per_image = static_cast<size_t>(3 * h * w);
      for (size_t i = 0; i < inputs.size(); ++i) {
        std::memcpy(base + i * per_image, inputs[i].data(), per_image * sizeof(float));
        if (mirror_slot[i] >= 0) {
          MirrorChw(inputs[i].data(), static_cast<int>(h), static_cast<int>(w),
                    base + mirror_slot[i] * per_image);
        }
      }
    }
    const bool stabilised = std::any_of(options.begin(), options.end(), [](const PredictOptions& o) {
      return o.stabilizer != nullptr;
    });
    const bool stages = std::any_of(options.begin(), options.end(),
                                    [](const PredictOptions& o) { return o.stage_depths; });
    std::vector<DepthPrediction> results(inputs.size());
    std::vector<StabilizerReport> reports(stabilised ? inputs.size() : 0);
    DeviceExecution& execution = *impl_->execution;
    // On CUDA everything below runs on the model's own stream (device_execution.h).
    execution.Run([&] {
      NetworkOutput out;
      // A stabilised batch changes the centres on the host between the encoder and the
      // decoder: never a graph. Otherwise the batch size's graph, where graphs are on.
      if (const NetworkOutput* replayed =
              stabilised ? nullptr : execution.Replay(*impl_->net, input)) {
        out = *replayed;
      } else {
        EncodedBatch encoded = impl_->net->Encode(input.to(impl_->device, /*non_blocking=*/cuda));
        // Only a batch with a stabilised image allocates anything more than the plain forward.
        torch::Tensor used_centers = encoded.bin_centers;
        if (stabilised) {
          // The stabilisers run here, between the scene transformer and the decoder, in batch
          // order (= stream order): no second pass. Rows of other images are copied back as
          // they were, so their bits do not change.
          auto c = encoded.bin_centers.to(torch::kCPU, torch::kFloat32).contiguous().clone();
          auto probs = encoded.domain_probabilities.to(torch::kCPU);
          const int64_t n = c.size(1);
          float* rows = c.data_ptr<float>();
          for (size_t i = 0; i < inputs.size(); ++i) {
            VideoStabilizer* s = opt(i).stabilizer;
            if (s == nullptr) continue;
            std::vector<float> raw(rows + i * n, rows + (i + 1) * n);
            // The stabiliser looks at the frame the network saw: the grey of its input, in a
            // buffer of the stabiliser's that the stream's frames reuse.
            cv::Mat grey = s->GreyBuffer(static_cast<int>(h), static_cast<int>(w));
            GreyFromInput(inputs[i].data(), static_cast<int>(h), static_cast<int>(w), &grey);
            std::vector<float> used = s->StabilizeCentersOnGrey(
                raw, ToVector(probs[i]), grey, opt(i).timestamp_us, &reports[i]);
            if (!reports[i].scale_applied) continue;
            std::copy(used.begin(), used.end(), rows + i * n);
            if (mirror_slot[i] >= 0) std::copy(used.begin(), used.end(), rows + mirror_slot[i] * n);
          }
          used_centers = c.to(impl_->device, encoded.bin_centers.scalar_type());
        }
        out = impl_->net->Decode(encoded, used_centers);
        // Leaving this block frees the features, the batch's largest tensors, before the
        // copies below, as the one-call forward did (held on, they raised the heap's
        // high-water mark).
      }
      const torch::Tensor none;
      std::vector<torch::Tensor> host = execution.ToHost(
          {out.depth, out.bin_centers, out.domain_probabilities, stages ? out.stage[0] : none,
           stages ? out.stage[1] : none, stages ? out.stage[2] : none,
           stages ? out.stage[3] : none});
      out = NetworkOutput{};
      const torch::Tensor depth = host[0].contiguous();
      for (size_t i = 0; i < inputs.size(); ++i) {
        DepthPrediction& r = results[i];
        r.depth = ToMat(depth[i][0]);
        if (mirror_slot[i] >= 0) {
          cv::Mat back = ToMat(depth[mirror_slot[i]][0].flip({1}));
          r.depth = FuseFlipTta(r.depth, back);
        }
        if (opt(i).stage_depths) {
          for (int s = 0; s < 4; ++s) r.stage_depths[s] = ToMat(host[3 + s][i][0]);
        }
        r.bin_centers = ToVector(host[1][i]);
        r.range_domain_probabilities = ToVector(host[2][i]);
        if (VideoStabilizer* s = opt(i).stabilizer) {
          s->FilterDepth(r.depth, &reports[i]);  // in place: the frame's own output
          r.stabilization = reports[i];
        }
      }
    });
    return results;
  } catch (const std::exception& e) {
    for (size_t i = 0; i < inputs.size(); ++i) {
      if (VideoStabilizer* s = opt(i).stabilizer) s->AbandonPending();
    }
    return absl::InternalError(absl::StrCat("network forward failed: ", e.what()));
  }
}

absl::Status DepthModel::Warmup(int max_batch_size, const std::function<bool()>& stop) {
  cv::Mat grey(impl_->info.input_height, impl_->info.input_width, CV_32FC3,
               cv::Scalar(0.5, 0.5, 0.5));
  for (int b = 1; b <= max_batch_size; ++b) {
    if (stop && stop()) {
      return absl::CancelledError(absl::StrFormat("warm-up stopped before batch size %d", b));
    }
    auto r = Predict(std::vector<cv::Mat>(b, grey));
    if (!r.ok()) return r.status();
  }
  return absl::OkStatus();
}

}  // namespace sm4depth
