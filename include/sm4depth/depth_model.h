// The SM4Depth network behind a plain interface: load a checkpoint (or seeded random weights),
// run batches of FOV-aligned images, get metric depth, bin centres and range-domain
// probabilities. No LibTorch types here; the implementation lives in core/.
#ifndef SM4DEPTH_DEPTH_MODEL_H_
#define SM4DEPTH_DEPTH_MODEL_H_

#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/model_input.h"
#include "sm4depth/network_config.h"
#include "sm4depth/video_stabilizer.h"

namespace sm4depth {

enum class Precision { kFloat32, kFloat16, kBFloat16 };
const char* PrecisionName(Precision p);  // fp32, fp16, bf16
absl::StatusOr<Precision> ParsePrecision(absl::string_view name);

// Whether this CPU (and OS) can run bf16: AVX512-BF16 or AMX-BF16. SM4DEPTH_DISABLE_CPU_BF16=1
// makes it answer no (to see the error a user of an older CPU gets).
bool CpuSupportsBf16();

// glibc heap settings for a process that runs the network: no per-allocation mmap, no trimming,
// one arena for every thread (see core/depth_model.cc). Creating a model calls it; programs
// call it first thing in main, before they start threads, because the arena limit only binds
// threads that have not allocated yet.
void RetainFreedMemory();

struct ModelOptions {
  std::string device = "cpu";  // cpu, cuda, cuda:N
  // fp32; bf16 on CPUs with AVX512-BF16 or AMX and on CUDA; fp16 on CUDA. Reduced precision
  // runs the Swin linears, attention products and decoder convolutions in the low type, the
  // rest in fp32 (core/reduced_precision.h).
  Precision precision = Precision::kFloat32;
  int threads = 0;  // intra-op threads, 0..kMaxThreads; 0: one per core
  int input_height = kAlignedHeight;
  int input_width = kAlignedWidth;
  // CUDA only: capture the plain forward of each batch size as a CUDA graph the first time it
  // runs (Warmup captures 1..max) and replay it after: one launch instead of hundreds of
  // kernels. Stabilised batches run eagerly; a size whose capture fails runs eagerly for good
  // (cuda_graph_error says why). Needs a build against a CUDA LibTorch.
  bool cuda_graphs = false;
  // Keep freed memory in the process heap instead of returning it to the OS (glibc mallopt,
  // process-wide: RetainFreedMemory). TRAP: with glibc's defaults every large tensor is a
  // fresh mmap, and the page faults of first touch made matrix products 3x slower here (55 vs
  // 175 GFLOP/s).
  bool retain_freed_memory = true;
};

// The checks Load and CreateRandom make before building anything: the device exists, the
// precision runs on it (bf16 on this CPU needs AVX512-BF16 or AMX; fp16 needs CUDA), CUDA
// graphs only on CUDA, threads.
absl::Status CheckModelOptions(const ModelOptions& options);
// The most intra-op threads a model takes (ModelOptions::threads). TRAP: LibTorch starts the
// pool it is told at the first forward: 100000 threads ran for 14 minutes without serving a
// frame and ignored SIGTERM.
inline constexpr int kMaxThreads = 1024;

struct ModelInfo {
  std::string variant;     // base07, large07, tiny, custom
  NetworkConfig config;
  int64_t parameters = 0;  // floating elements in the checkpoint (unused modules included)
  std::string source;      // checkpoint path, or "random:<variant>:<seed>"
  std::string format;      // torch-zip, safetensors, random
  bool random_weights = false;
  std::string device;
  Precision precision = Precision::kFloat32;
  int input_height = kAlignedHeight;
  int input_width = kAlignedWidth;
  int threads = 1;
  bool cuda_graphs = false;
  std::vector<double> range_domain_upper_bounds_m;
};

struct PredictOptions {
  bool flip_tta = false;      // MODEL.md's flip test-time augmentation
  bool stage_depths = false;  // also return r4..r1
  // Video stabilisation (video_stabilizer.h): the image's stream's stabiliser, or null. Between
  // the scene transformer and the decoder, Predict gives it the raw centres and decodes with
  // the centres it returns (the flip-TTA pass too); after the decoder it filters the depth
  // (in place). Its motion and histogram tests look at the grey of the network's input
  // (GreyFromInput, into the stabiliser's reused buffers): the aligned image, not kept.
  // Images of one stream must come in stream order, within a batch and across calls; the
  // stabiliser is used on the calling thread only.
  VideoStabilizer* stabilizer = nullptr;
  int64_t timestamp_us = 0;  // for the stabiliser's gap test (<= 0: unknown)
};

struct DepthPrediction {
  cv::Mat depth;                      // CV_32F, input size, metres (flip-fused when asked)
  std::array<cv::Mat, 4> stage_depths;  // r4, r3, r2, r1 of the unflipped pass, when asked
  std::vector<float> bin_centers;       // N, metres: the centres the decoder used
  std::vector<float> range_domain_probabilities;  // K, sums to 1
  std::optional<StabilizerReport> stabilization;  // with a stabiliser: what it did
};

// Thread-compatible: Predict may be called from one thread at a time (the service's device
// worker). The intra-op thread count is process-wide in LibTorch; creating a model sets it.
class DepthModel {
 public:
  // Loads a torch.save zip or safetensors checkpoint; the variant is read from its shapes.
  static absl::StatusOr<std::unique_ptr<DepthModel>> Load(const std::string& checkpoint,
                                                          const ModelOptions& options);
  // "VARIANT[:SEED]" (base07, large07, tiny; seed 0 by default): an explicitly labelled,
  // deterministic randomly initialised network.
  static absl::StatusOr<std::unique_ptr<DepthModel>> CreateRandom(absl::string_view spec,
                                                                  const ModelOptions& options);
  // CreateRandom's checks of the spec alone (a known variant, a whole-number seed), without
  // building anything: for a server to refuse "tiny:abc" before it listens.
  static absl::Status CheckRandomSpec(absl::string_view spec);
  ~DepthModel();
  DepthModel(const DepthModel&) = delete;
  DepthModel& operator=(const DepthModel&) = delete;

  const ModelInfo& info() const;

  // One network pass over the batch (flip-TTA frames add their mirror to the same pass).
  // aligned: RGB CV_32FC3 at the input size, values in [0, 1], as AlignImage makes them.
  // options: one per image, or empty for defaults.
  absl::StatusOr<std::vector<DepthPrediction>> Predict(
      const std::vector<cv::Mat>& aligned, const std::vector<PredictOptions>& options = {});
  // The same over inputs already in the network's layout (AlignImageToInput into buffers from
  // inputs()): without flip-TTA, a batch of one, or of buffers that lie side by side in order
  // (InputPool::AcquireInSequence with consecutive numbers), runs on them as they are; other
  // batches and mirrors are gathered into one batch tensor the model keeps and reuses
  // (counted by gathered_batches). Depth maps share the network's output (no copy).
  absl::StatusOr<std::vector<DepthPrediction>> PredictInputs(
      const std::vector<InputBuffer>& inputs, const std::vector<PredictOptions>& options = {});
  // Buffers of the input size for Predict (page-locked host memory when the model is on CUDA).
  // Thread-safe: the service's preparation pool fills them while the device thread runs.
  InputPool& inputs();
  // PredictInputs batches that were gathered (one copy of each input) since the model loaded.
  int64_t gathered_batches() const;
  // Runs every batch size from 1 to max_batch_size once, so first requests are not slow (and,
  // with cuda_graphs, captures their graphs). `stop`, asked before each batch size, ends it
  // early with CANCELLED (a server told to stop while it warms up: batches 1..64 of base07 take
  // minutes).
  absl::Status Warmup(int max_batch_size, const std::function<bool()>& stop = nullptr);
  // With cuda_graphs: the batch sizes captured so far, and why the last failed capture failed
  // (empty: none failed). 0 and empty otherwise.
  int captured_cuda_graphs() const;
  std::string cuda_graph_error() const;

  struct Impl;  // opaque: defined in core/depth_model.cc

 private:
  explicit DepthModel(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};


// Flip-TTA fusion (MODEL.md): d is the plain pass, d_flipped_back the mirrored pass flipped back.
cv::Mat FuseFlipTta(const cv::Mat& d, const cv::Mat& d_flipped_back);

// Upper bounds of the K nested range domains (the paper's eq. 5): 8, 24, 48, 80 m for K = 4.
std::vector<double> RangeDomainUpperBounds(int k, double z_min = 0.0, double z_max = 80.0);

}  // namespace sm4depth

#endif  // SM4DEPTH_DEPTH_MODEL_H_
