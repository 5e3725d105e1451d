// Swin-V1 backbone, the detection/segmentation flavour the authors use (MODEL.md). Module and
// parameter names equal the checkpoint's keys under "backbone.".
#ifndef SM4DEPTH_CORE_SWIN_BACKBONE_H_
#define SM4DEPTH_CORE_SWIN_BACKBONE_H_

#include <torch/nn/module.h>
#include <torch/nn/modules/container/modulelist.h>
#include <torch/nn/modules/conv.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/modules/normalization.h>

#include <array>
#include <map>
#include <utility>

#include "reduced_precision.h"
#include "sm4depth/network_config.h"

namespace sm4depth {

class WindowAttentionImpl : public torch::nn::Module {
 public:
  WindowAttentionImpl(int dim, int heads, int window);
  // windows: (num_windows * B, w*w, C); bias: (1 or num_windows, heads, w*w, w*w), the relative
  // position bias with the shift mask folded in where the block is shifted.
  torch::Tensor forward(const torch::Tensor& windows, const torch::Tensor& bias);
  // The relative position bias gathered from the table: (heads, w*w, w*w).
  torch::Tensor RelativePositionBias() const;
  void UseLowPrecision(c10::ScalarType type);

 private:
  int heads_, window_;
  double scale_;
  torch::nn::Linear qkv_{nullptr}, proj_{nullptr};
  LowLinear qkv_low_, proj_low_;
  torch::Tensor relative_position_bias_table_, relative_position_index_;
};
TORCH_MODULE(WindowAttention);

// Where each token of a block's windows comes from, for one grid and shift: zero padding to a
// multiple of the window, the cyclic shift and the window partition as one gather of rows, and
// the inverse (partition reverse, shift back, crop) as one more. The three copies each way that
// pad/roll/permute make cost about 40 ms per base07 frame.
struct WindowLayout {
  torch::Tensor gather;    // (nW * w*w): raster token feeding each window slot (0 for padding)
  torch::Tensor padding;   // window slots that are zero padding
  torch::Tensor scatter;   // (H * W): window slot holding each raster token
  int64_t slots = 0;       // nW * w*w
};
WindowLayout MakeWindowLayout(int height, int width, int window, int shift,
                              const torch::Device& device);

class SwinBlockImpl : public torch::nn::Module {
 public:
  SwinBlockImpl(int dim, int heads, int window, int shift);
  // x: (B, H*W, C). bias: see WindowAttention; bias and layout are built by SwinStage for this
  // block's grid.
  torch::Tensor forward(const torch::Tensor& x, int height, int width, const torch::Tensor& bias,
                        const WindowLayout& layout);
  int shift() const { return shift_; }
  WindowAttention& attn() { return attn_; }
  void UseLowPrecision(c10::ScalarType type);

 private:
  int window_, shift_;
  c10::ScalarType low_type_ = c10::kFloat;  // the windows' and the MLP's type
  torch::nn::LayerNorm norm1_{nullptr}, norm2_{nullptr};
  WindowAttention attn_{nullptr};
  torch::nn::Linear fc1_{nullptr}, fc2_{nullptr};
  LowLinear fc1_low_, fc2_low_;
};
TORCH_MODULE(SwinBlock);

class PatchMergingImpl : public torch::nn::Module {
 public:
  explicit PatchMergingImpl(int dim);
  torch::Tensor forward(const torch::Tensor& x, int height, int width);
  void UseLowPrecision(c10::ScalarType type);

 private:
  torch::nn::Linear reduction_{nullptr};
  LowLinear reduction_low_;
  torch::nn::LayerNorm norm_{nullptr};
};
TORCH_MODULE(PatchMerging);

class SwinStageImpl : public torch::nn::Module {
 public:
  SwinStageImpl(int dim, int depth, int heads, int window, bool downsample);
  // Returns the stage output (B, H*W, C) before merging.
  torch::Tensor forward(torch::Tensor x, int height, int width);
  torch::Tensor Downsample(const torch::Tensor& x, int height, int width);
  // Precomputes each block's bias (relative position bias plus shift mask) for one grid, so a
  // forward at that grid does no index gathering or mask building.
  void PrepareForGrid(int height, int width);
  void UseLowPrecision(c10::ScalarType type);

 private:
  std::vector<torch::Tensor> BlockBiases(int height, int width);
  // Index 0: unshifted blocks, 1: shifted blocks.
  std::array<WindowLayout, 2> Layouts(int height, int width, const torch::Device& device) const;

  int window_;
  torch::nn::ModuleList blocks_;
  PatchMerging downsample_{nullptr};
  std::pair<int, int> prepared_grid_{-1, -1};
  std::vector<torch::Tensor> prepared_biases_;
  std::array<WindowLayout, 2> prepared_layouts_;
};
TORCH_MODULE(SwinStage);

class SwinBackboneImpl : public torch::nn::Module {
 public:
  explicit SwinBackboneImpl(const NetworkConfig& config);
  // images: (B, 3, H, W) normalised. Returns f_1..f_4 as (B, C_i, H_i, W_i).
  std::array<torch::Tensor, 4> forward(const torch::Tensor& images);
  void PrepareForInput(int height, int width);
  // Runs the linears, attention products and GELU in type (bf16, fp16); LayerNorms and the
  // residual stream stay fp32 (reduced_precision.h).
  void UseLowPrecision(c10::ScalarType type);

 private:
  NetworkConfig config_;
  torch::nn::Conv2d patch_proj_{nullptr};
  torch::nn::LayerNorm patch_norm_{nullptr};
  std::array<SwinStage, 4> stages_{nullptr, nullptr, nullptr, nullptr};
  std::array<torch::nn::LayerNorm, 4> out_norms_{nullptr, nullptr, nullptr, nullptr};
};
TORCH_MODULE(SwinBackbone);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_SWIN_BACKBONE_H_
