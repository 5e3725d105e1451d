// The HSC decoder (MODEL.md): skip convolutions, four refine stages that each predict a depth
// map from the fused bin centres, and the final refine module. Names equal the checkpoint's
// keys under "decoder.".
#ifndef SM4DEPTH_CORE_HSC_DECODER_H_
#define SM4DEPTH_CORE_HSC_DECODER_H_

#include <torch/nn/module.h>
#include <torch/nn/modules/batchnorm.h>
#include <torch/nn/modules/container/modulelist.h>
#include <torch/nn/modules/conv.h>

#include <array>
#include <vector>

#include "reduced_precision.h"
#include "sm4depth/network_config.h"

namespace sm4depth {

// Residual conv unit. TRAP: the skip adds the pre-activation input, and the activation is
// nn.LeakyReLU(False), i.e. slope 0: a ReLU.
class ResidualConvUnitImpl : public torch::nn::Module {
 public:
  explicit ResidualConvUnitImpl(int channels);
  torch::Tensor forward(const torch::Tensor& x);
  void UseLowPrecision(c10::ScalarType type);

 private:
  torch::nn::Conv2d conv1_{nullptr}, conv2_{nullptr};
  torch::nn::BatchNorm2d bn1_{nullptr}, bn2_{nullptr};
  LowConv conv1_low_, conv2_low_;  // BatchNorms folded in
};
TORCH_MODULE(ResidualConvUnit);

// Refine module: concatenates the depth map (resized to the features' grid) and predicts bin
// logits through a residual conv stack.
class ResRefineModuleImpl : public torch::nn::Module {
 public:
  ResRefineModuleImpl(int in_channels, int hidden, int bins);
  torch::Tensor forward(const torch::Tensor& features, const torch::Tensor& depth);
  void UseLowPrecision(c10::ScalarType type);

 private:
  torch::nn::Conv2d conv_out_{nullptr};
  torch::nn::Conv2d rrm0_{nullptr}, rrm3_{nullptr}, rrm6_{nullptr};
  torch::nn::BatchNorm2d rrm1_{nullptr}, rrm4_{nullptr};
  LowConv conv_out_low_, rrm0_low_, rrm3_low_, rrm6_low_;
};
TORCH_MODULE(ResRefineModule);

class RefineStageImpl : public torch::nn::Module {
 public:
  RefineStageImpl(int channels, int refine_hidden, int out_channels, int conv_f_in, int bins);
  // The deepest stage: depth from conv_f. Returns {upsampled + conv_out features, depth}.
  std::array<torch::Tensor, 2> ForwardFirst(const torch::Tensor& x, const torch::Tensor& centers,
                                            std::array<int64_t, 2> next_grid);
  // The other stages: fuse the skip, refine the previous depth.
  std::array<torch::Tensor, 2> ForwardRefine(const torch::Tensor& x, const torch::Tensor& skip,
                                             const torch::Tensor& previous_depth,
                                             const torch::Tensor& centers,
                                             std::array<int64_t, 2> next_grid);
  void UseLowPrecision(c10::ScalarType type);

 private:
  ResidualConvUnit rcu1_{nullptr}, rcu2_{nullptr};
  ResRefineModule rrm_{nullptr};
  torch::nn::Conv2d conv_out_{nullptr}, conv_f_{nullptr};
  LowConv conv_out_low_, conv_f_low_;
};
TORCH_MODULE(RefineStage);

struct DecoderOutput {
  torch::Tensor depth;                 // (B, 1, H, W) at the input size
  std::array<torch::Tensor, 4> stage;  // r4, r3, r2, r1
};

class HscDecoderImpl : public torch::nn::Module {
 public:
  explicit HscDecoderImpl(const NetworkConfig& config);
  // f1..f3 from the backbone, f4' from the scene transformer, centres (B, N).
  DecoderOutput forward(const std::array<torch::Tensor, 4>& features, const torch::Tensor& centers,
                        std::array<int64_t, 2> input_size);
  // Runs every convolution in type (bf16, fp16) with its BatchNorm folded in; the bins'
  // softmax and the depth maps stay fp32 (reduced_precision.h).
  void UseLowPrecision(c10::ScalarType type);

 private:
  std::array<torch::nn::Conv2d, 4> skip_{nullptr, nullptr, nullptr, nullptr};  // conv1..conv4
  std::array<LowConv, 4> skip_low_;
  std::array<RefineStage, 4> refine_{nullptr, nullptr, nullptr, nullptr};      // refinenet1..4
  ResRefineModule refine_out_{nullptr};
};
TORCH_MODULE(HscDecoder);

// sum_n softmax_n(logits) * c_n over the N channels: (B, N, h, w) x (B, N) -> (B, 1, h, w).
// The softmax runs in fp32 whatever the logits' type; the depth is fp32. fused: for fp32 or bf16
// channels-last logits on an AVX-512 CPU, one pass per pixel (avx512_kernels.h), else (or with
// fused = false) ATen's softmax and batched product; tests/avx512_kernels_test.cc compares them.
torch::Tensor PredictHead(const torch::Tensor& logits, const torch::Tensor& centers,
                          bool fused = true);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_HSC_DECODER_H_
