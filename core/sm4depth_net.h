// The whole SM4Depth network: Swin backbone, pyramid scene transformer, bin fusion and the HSC
// decoder. Its registered names are the checkpoint's keys, so loading is a one-to-one match.
#ifndef SM4DEPTH_CORE_SM4DEPTH_NET_H_
#define SM4DEPTH_CORE_SM4DEPTH_NET_H_

#include <torch/nn/module.h>

#include <array>
#include <cstdint>
#include <vector>

#include "absl/status/status.h"
#include "hsc_decoder.h"
#include "scene_transformer.h"
#include "sm4depth/network_config.h"
#include "state_dict.h"
#include "swin_backbone.h"

namespace sm4depth {

struct NetworkOutput {
  torch::Tensor depth;                 // (B, 1, H, W), metres
  std::array<torch::Tensor, 4> stage;  // r4, r3, r2, r1
  torch::Tensor bin_centers;           // (B, N)
  torch::Tensor domain_probabilities;  // (B, K)
};

// The batch after the backbone and the scene transformer: what the decoder needs besides the
// bin centres (video stabilisation changes the centres in between, video_stabilizer.h).
struct EncodedBatch {
  std::array<torch::Tensor, 4> features;  // f1..f3, f4', in the decoder's type, channels-last
  torch::Tensor bin_centers;              // (B, N), fp32
  torch::Tensor domain_probabilities;     // (B, K)
  std::array<int64_t, 2> input_size{};
  // The encoder's temporaries, kept until the decoder has run, as the one-call forward kept
  // them, so that the plain path frees in the same order as before the split. Open question:
  // with the split, the soak's resident growth over 120 s (tests/soak.cc) measured 6.5-100 MiB
  // in steps (heap high-water marks: one arena, never trimmed, RetainFreedMemory), against
  // 3.6-35 MiB for the code before it; keeping these made no clear difference.
  std::vector<torch::Tensor> held;
};

class Sm4DepthNetImpl : public torch::nn::Module {
 public:
  explicit Sm4DepthNetImpl(const NetworkConfig& config);
  // images: (B, 3, H, W), ImageNet-normalised RGB. forward = Decode(Encode(images), its
  // own centres): the same operations, so the same bits.
  NetworkOutput forward(const torch::Tensor& images);
  EncodedBatch Encode(const torch::Tensor& images);
  // Runs the decoder with `centers` (B, N) in every stage's PredictHead; the output's
  // bin_centers are `centers`.
  NetworkOutput Decode(const EncodedBatch& encoded, const torch::Tensor& centers);
  // Precomputes what depends only on the input size (attention biases and shift masks).
  void PrepareForInput(int height, int width);
  // Reduced precision (bf16, fp16): low-type copies of the backbone's linears and the
  // decoder's convolutions (BatchNorms folded), made once from the loaded fp32 weights; what
  // stays fp32 is listed in reduced_precision.h. Call after loading and moving to the device.
  void UseLowPrecision(c10::ScalarType type);
  // fp32 on the CPU: the backbone's linears through oneDNN on their own weights, with fc1's
  // GELU and fc2's residual fused (onednn_linear.h); the rest unchanged. Layers oneDNN cannot
  // take stay ATen's.
  void UseOnednnLinears();
  const NetworkConfig& config() const { return config_; }

 private:
  NetworkConfig config_;
  c10::ScalarType decoder_type_ = c10::kFloat;
  SwinBackbone backbone_{nullptr};
  SceneTransformer pst_{nullptr};
  HscDecoder decoder_{nullptr};
};
TORCH_MODULE(Sm4DepthNet);

// Copies the state dict into the network's parameters and buffers by name. Every name must be
// present on both sides with the same shape; errors name the first few offenders.
absl::Status LoadStateDict(Sm4DepthNetImpl& net, const StateDict& dict);
// The checks of LoadStateDict (names, shapes, dtype kinds) without copying anything.
absl::Status CheckStateDictMatches(Sm4DepthNetImpl& net, const StateDict& dict);

// Deterministic random weights for a seed (the same on every machine and thread count): a
// network whose outputs are finite and in a plausible range, for tests and set-up checks.
void InitializeRandomWeights(Sm4DepthNetImpl& net, uint64_t seed);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_SM4DEPTH_NET_H_
