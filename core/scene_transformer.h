// Pyramid scene transformer (MODEL.md): three parallel transformer stages over the deepest
// feature map, producing the bin-width queries, the range-domain query and the fused f4'.
// Names equal the checkpoint's keys under "pst.".
#ifndef SM4DEPTH_CORE_SCENE_TRANSFORMER_H_
#define SM4DEPTH_CORE_SCENE_TRANSFORMER_H_

#include <torch/nn/module.h>
#include <torch/nn/modules/batchnorm.h>
#include <torch/nn/modules/container/modulelist.h>
#include <torch/nn/modules/conv.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/modules/normalization.h>

#include <vector>

#include "sm4depth/network_config.h"

namespace sm4depth {

// nn.TransformerEncoderLayer as the authors use it: post-norm, ReLU, sequence-first.
class EncoderLayerImpl : public torch::nn::Module {
 public:
  EncoderLayerImpl(int dim, int heads, int feedforward);
  torch::Tensor forward(const torch::Tensor& x);  // (L, B, E)

 private:
  int heads_;
  torch::Tensor in_proj_weight_, in_proj_bias_;
  torch::nn::Linear out_proj_{nullptr}, linear1_{nullptr}, linear2_{nullptr};
  torch::nn::LayerNorm norm1_{nullptr}, norm2_{nullptr};
};
TORCH_MODULE(EncoderLayer);

class PstStageImpl : public torch::nn::Module {
 public:
  PstStageImpl(const NetworkConfig& config, int patch_size);
  // f4: (B, 8C, h, w). Returns the encoder output (L, B, E), L = K + 1 + tokens.
  torch::Tensor forward(const torch::Tensor& f4);

 private:
  int prefix_tokens_;
  torch::nn::Conv2d embedding_{nullptr};
  torch::Tensor positional_encodings_;
  std::vector<EncoderLayer> layers_;
};
TORCH_MODULE(PstStage);

struct SceneTransformerOutput {
  torch::Tensor bin_widths;      // (K, B, N), may be negative
  torch::Tensor features;        // f4': (B, 8C, h, w)
  torch::Tensor domain_logits;   // (B, K)
};

class SceneTransformerImpl : public torch::nn::Module {
 public:
  explicit SceneTransformerImpl(const NetworkConfig& config);
  SceneTransformerOutput forward(const torch::Tensor& f4);

 private:
  NetworkConfig config_;
  std::vector<PstStage> stages_;
  torch::nn::Conv2d bottleneck_conv_{nullptr};
  torch::nn::BatchNorm2d bottleneck_bn_{nullptr};
  torch::nn::Linear reg0_{nullptr}, reg2_{nullptr}, reg4_{nullptr}, head_{nullptr};
};
TORCH_MODULE(SceneTransformer);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_SCENE_TRANSFORMER_H_
