// The whole SM4Depth network: Swin backbone, pyramid scene transformer, bin fusion and the HSC
// decoder. Its registered names are the checkpoint's keys, so loading is a one-to-one match.
#ifndef SM4DEPTH_CORE_SM4DEPTH_NET_H_
#define SM4DEPTH_CORE_SM4DEPTH_NET_H_

#include <torch/nn/module.h>

#include <array>
#include <cstdint>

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

class Sm4DepthNetImpl : public torch::nn::Module {
 public:
  explicit Sm4DepthNetImpl(const NetworkConfig& config);
  // images: (B, 3, H, W), ImageNet-normalised RGB.
  NetworkOutput forward(const torch::Tensor& images);
  // Precomputes what depends only on the input size (attention biases and shift masks).
  void PrepareForInput(int height, int width);
  // Reduced precision (bf16, fp16): low-type copies of the backbone's linears and the
  // decoder's convolutions (BatchNorms folded), made once from the loaded fp32 weights; what
  // stays fp32 is listed in reduced_precision.h. Call after loading and moving to the device.
  void UseLowPrecision(c10::ScalarType type);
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
