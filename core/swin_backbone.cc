#include "swin_backbone.h"

#include <ATen/ATen.h>
#include <torch/nn/functional/padding.h>

#include <cmath>

#include "window_attention_kernel.h"

namespace sm4depth {
namespace F = torch::nn::functional;

namespace {

torch::nn::LayerNorm MakeLayerNorm(int64_t dim) {
  // All LayerNorms of the network use eps 1e-5 (TRAP: 1e-6 moves the output).
  return torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(1e-5));
}

// (B, Hp, Wp, C) -> (B * Hp/w * Wp/w, w*w, C)
torch::Tensor WindowPartition(const torch::Tensor& x, int w) {
  const int64_t b = x.size(0), h = x.size(1), wd = x.size(2), c = x.size(3);
  return x.view({b, h / w, w, wd / w, w, c}).permute({0, 1, 3, 2, 4, 5}).reshape({-1, w * w, c});
}

}  // namespace

WindowAttentionImpl::WindowAttentionImpl(int dim, int heads, int window)
    : heads_(heads), window_(window), scale_(std::pow(static_cast<double>(dim / heads), -0.5)) {
  const int n = window * window;
  relative_position_bias_table_ = register_parameter(
      "relative_position_bias_table", torch::zeros({(2 * window - 1) * (2 * window - 1), heads}));
  // Built as the authors build it; the checkpoint's stored copy replaces it on load.
  auto coords = torch::stack(torch::meshgrid({torch::arange(window), torch::arange(window)},
                                             "ij"))
                    .flatten(1);                                           // 2, n
  auto rel = (coords.unsqueeze(2) - coords.unsqueeze(1)).permute({1, 2, 0}).contiguous();  // n, n, 2
  rel.select(2, 0).add_(window - 1).mul_(2 * window - 1);
  rel.select(2, 1).add_(window - 1);
  relative_position_index_ = register_buffer("relative_position_index", rel.sum(-1).view({n, n}));
  qkv_ = register_module("qkv", torch::nn::Linear(dim, dim * 3));
  proj_ = register_module("proj", torch::nn::Linear(dim, dim));
}

torch::Tensor WindowAttentionImpl::RelativePositionBias() const {
  const int64_t n = window_ * window_;
  return relative_position_bias_table_.index_select(0, relative_position_index_.view({-1}))
      .view({n, n, heads_})
      .permute({2, 0, 1})
      .contiguous();
}

torch::Tensor WindowAttentionImpl::forward(const torch::Tensor& windows, const torch::Tensor& bias) {
  // q * scale @ k^T + relative position bias (+ shift mask), softmax, @ v: fused per window.
  // With low-precision copies, windows arrive in the low type and so does the result.
  auto qkv = RunLinear(qkv_, qkv_low_, windows).contiguous();
  // The low copy of qkv has the scale folded into its q rows.
  const double scale = qkv_low_.type != torch::kFloat32 ? 1.0 : scale_;
  return RunLinear(proj_, proj_low_, FusedWindowAttention(qkv, bias, heads_, scale));
}

void WindowAttentionImpl::UseLowPrecision(c10::ScalarType type) {
  torch::NoGradGuard no_grad;
  if (type == torch::kFloat32) {
    // fp32 through oneDNN: the weights as they are, the scale applied to q as before (folding
    // it into the weights would round them differently).
    qkv_low_ = MakeLowLinear(qkv_, type);
    proj_low_ = MakeLowLinear(proj_, type);
    return;
  }
  // q * scale folded into the weights (in fp32, before rounding): no pass over the scores.
  const int64_t c = proj_->weight.size(0);
  auto scale = torch::ones({3 * c}, qkv_->weight.options());
  scale.slice(0, 0, c).fill_(scale_);
  qkv_low_ = MakeLowLinear(qkv_->weight * scale.unsqueeze(1), qkv_->bias * scale, type);
  proj_low_ = MakeLowLinear(proj_, type);
}

void SwinBlockImpl::UseLowPrecision(c10::ScalarType type) {
  low_type_ = type;
  attn_->UseLowPrecision(type);
  fc1_low_ = MakeLowLinear(fc1_, type);
  fc2_low_ = MakeLowLinear(fc2_, type);
}

SwinBlockImpl::SwinBlockImpl(int dim, int heads, int window, int shift)
    : window_(window), shift_(shift) {
  norm1_ = register_module("norm1", MakeLayerNorm(dim));
  attn_ = register_module("attn", WindowAttention(dim, heads, window));
  norm2_ = register_module("norm2", MakeLayerNorm(dim));
  auto mlp = register_module("mlp", std::make_shared<torch::nn::Module>());
  fc1_ = mlp->register_module("fc1", torch::nn::Linear(dim, 4 * dim));
  fc2_ = mlp->register_module("fc2", torch::nn::Linear(4 * dim, dim));
}

WindowLayout MakeWindowLayout(int height, int width, int w, int shift,
                              const torch::Device& device) {
  const int hp = (height + w - 1) / w * w, wp = (width + w - 1) / w * w;
  const int64_t slots = static_cast<int64_t>(hp) * wp;
  std::vector<int64_t> gather(static_cast<size_t>(slots)), padding;
  std::vector<int64_t> scatter(static_cast<size_t>(height) * width);
  int64_t slot = 0;
  for (int wy = 0; wy < hp / w; ++wy) {
    for (int wx = 0; wx < wp / w; ++wx) {
      for (int iy = 0; iy < w; ++iy) {
        for (int ix = 0; ix < w; ++ix, ++slot) {
          // The rolled padded grid at (y', x') holds the padded grid at (y' + s, x' + s).
          const int y = (wy * w + iy + shift) % hp, x = (wx * w + ix + shift) % wp;
          if (y < height && x < width) {
            gather[slot] = static_cast<int64_t>(y) * width + x;
            scatter[gather[slot]] = slot;
          } else {
            gather[slot] = 0;
            padding.push_back(slot);
          }
        }
      }
    }
  }
  auto to_tensor = [&](const std::vector<int64_t>& v) {
    return torch::tensor(v, torch::kInt64).to(device);
  };
  WindowLayout layout;
  layout.gather = to_tensor(gather);
  layout.padding = to_tensor(padding);
  layout.scatter = to_tensor(scatter);
  layout.slots = slots;
  return layout;
}

namespace {

// Row indices of a layout for a batch: batch item i's rows are offset by i * rows_per_item.
torch::Tensor Batched(const torch::Tensor& index, int64_t batch, int64_t rows_per_item) {
  if (batch == 1) return index;
  auto offsets = torch::arange(batch, index.options()).mul_(rows_per_item).unsqueeze(1);
  return (index.unsqueeze(0) + offsets).reshape({-1});
}

}  // namespace

torch::Tensor SwinBlockImpl::forward(const torch::Tensor& x, int height, int width,
                                     const torch::Tensor& bias, const WindowLayout& layout) {
  const int64_t b = x.size(0), c = x.size(2), tokens = static_cast<int64_t>(height) * width;
  // TRAP: zero padding comes after norm1, and the padded zero tokens take part in attention
  // unmasked; masking them changes the output. Here: pad, roll and partition as one gather.
  // In reduced precision the windows are gathered already converted (half the bytes moved).
  auto windows = LayerNormToLow(norm1_, x, low_type_)
                     .reshape({b * tokens, c})
                     .index_select(0, Batched(layout.gather, b, tokens));
  if (layout.padding.numel() > 0) {
    windows.index_fill_(0, Batched(layout.padding, b, layout.slots), 0.0);
  }
  auto out = attn_(windows.view({-1, window_ * window_, c}), bias);
  // Reverse, roll back and crop as one gather.
  auto h = out.reshape({b * layout.slots, c}).index_select(0, Batched(layout.scatter, b, layout.slots));
  // fp32 + low type is fp32: the residual stream stays fp32 in reduced precision.
  auto y = x + h.view({b, tokens, c});
  // Exact (erf) GELU: the tanh approximation moves the output (TRAP).
  // In bf16 on the CPU, fc1 applies the GELU and fc2 adds the residual as they write their
  // outputs (onednn_linear.h).
  LinearEpilogue gelu, residual;
  gelu.gelu = true;
  residual.residual = y;
  auto hidden = RunLinear(fc1_, fc1_low_, LayerNormToLow(norm2_, y, low_type_), gelu);
  return RunLinear(fc2_, fc2_low_, hidden, residual);
}

PatchMergingImpl::PatchMergingImpl(int dim) {
  reduction_ = register_module(
      "reduction", torch::nn::Linear(torch::nn::LinearOptions(4 * dim, 2 * dim).bias(false)));
  norm_ = register_module("norm", MakeLayerNorm(4 * dim));
}

torch::Tensor PatchMergingImpl::forward(const torch::Tensor& x, int height, int width) {
  const int64_t b = x.size(0), c = x.size(2);
  auto h = x.view({b, height, width, c});
  if (height % 2 == 1 || width % 2 == 1) {
    h = F::pad(h, F::PadFuncOptions({0, 0, 0, width % 2, 0, height % 2}));
  }
  // TRAP: the row offset varies first: (0,0), (1,0), (0,1), (1,1).
  auto x0 = h.slice(1, 0, c10::nullopt, 2).slice(2, 0, c10::nullopt, 2);
  auto x1 = h.slice(1, 1, c10::nullopt, 2).slice(2, 0, c10::nullopt, 2);
  auto x2 = h.slice(1, 0, c10::nullopt, 2).slice(2, 1, c10::nullopt, 2);
  auto x3 = h.slice(1, 1, c10::nullopt, 2).slice(2, 1, c10::nullopt, 2);
  h = torch::cat({x0, x1, x2, x3}, -1).view({b, -1, 4 * c});
  LinearEpilogue to_float;
  to_float.float_out = true;
  return RunLinear(reduction_, reduction_low_, LayerNormToLow(norm_, h, reduction_low_.type),
                   to_float);
}

void PatchMergingImpl::UseLowPrecision(c10::ScalarType type) {
  reduction_low_ = MakeLowLinear(reduction_, type);
}

void SwinStageImpl::UseLowPrecision(c10::ScalarType type) {
  for (size_t i = 0; i < blocks_->size(); ++i) blocks_[i]->as<SwinBlockImpl>()->UseLowPrecision(type);
  if (downsample_) downsample_->UseLowPrecision(type);
}

SwinStageImpl::SwinStageImpl(int dim, int depth, int heads, int window, bool downsample)
    : window_(window) {
  blocks_ = register_module("blocks", torch::nn::ModuleList());
  for (int i = 0; i < depth; ++i) {
    blocks_->push_back(SwinBlock(dim, heads, window, i % 2 == 0 ? 0 : window / 2));
  }
  if (downsample) downsample_ = register_module("downsample", PatchMerging(dim));
}

std::vector<torch::Tensor> SwinStageImpl::BlockBiases(int height, int width) {
  const int w = window_, s = window_ / 2;
  const int hp = (height + w - 1) / w * w, wp = (width + w - 1) / w * w;
  // The shift mask, built on the padded grid with the usual three slices per axis.
  auto img = torch::zeros({1, hp, wp, 1});
  const int64_t hs[4] = {0, hp - w, hp - s, hp};
  const int64_t ws[4] = {0, wp - w, wp - s, wp};
  int cnt = 0;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) {
      if (hs[i + 1] > hs[i] && ws[j + 1] > ws[j]) {
        img.slice(1, hs[i], hs[i + 1]).slice(2, ws[j], ws[j + 1]).fill_(cnt);
      }
      ++cnt;
    }
  }
  auto mw = WindowPartition(img, w).view({-1, w * w});                  // nW, n
  auto diff = mw.unsqueeze(1) - mw.unsqueeze(2);                         // nW, n, n
  // -100, not -inf: the authors' value (TRAP).
  auto mask = torch::where(diff != 0, torch::full({}, -100.0f), torch::zeros({}));
  std::vector<torch::Tensor> biases;
  for (size_t i = 0; i < blocks_->size(); ++i) {
    auto& block = blocks_[i]->as<SwinBlockImpl>()->attn();
    torch::Tensor bias = block->RelativePositionBias();  // heads, n, n
    auto device = bias.device();
    if (blocks_[i]->as<SwinBlockImpl>()->shift() > 0) {
      biases.push_back((bias.unsqueeze(0) + mask.to(device).unsqueeze(1)).contiguous());
    } else {
      biases.push_back(bias.unsqueeze(0));
    }
  }
  return biases;
}

std::array<WindowLayout, 2> SwinStageImpl::Layouts(int height, int width,
                                                   const torch::Device& device) const {
  return {MakeWindowLayout(height, width, window_, 0, device),
          MakeWindowLayout(height, width, window_, window_ / 2, device)};
}

void SwinStageImpl::PrepareForGrid(int height, int width) {
  torch::NoGradGuard no_grad;
  prepared_biases_ = BlockBiases(height, width);
  prepared_layouts_ = Layouts(height, width, prepared_biases_.front().device());
  prepared_grid_ = {height, width};
}

torch::Tensor SwinStageImpl::forward(torch::Tensor x, int height, int width) {
  std::vector<torch::Tensor> computed;
  std::array<WindowLayout, 2> computed_layouts;
  const std::vector<torch::Tensor>* biases = &prepared_biases_;
  const std::array<WindowLayout, 2>* layouts = &prepared_layouts_;
  if (prepared_grid_ != std::make_pair(height, width)) {
    computed = BlockBiases(height, width);
    computed_layouts = Layouts(height, width, x.device());
    biases = &computed;
    layouts = &computed_layouts;
  }
  for (size_t i = 0; i < blocks_->size(); ++i) {
    auto* block = blocks_[i]->as<SwinBlockImpl>();
    x = block->forward(x, height, width, (*biases)[i], (*layouts)[block->shift() > 0 ? 1 : 0]);
  }
  return x;
}

torch::Tensor SwinStageImpl::Downsample(const torch::Tensor& x, int height, int width) {
  return downsample_->forward(x, height, width);
}

SwinBackboneImpl::SwinBackboneImpl(const NetworkConfig& config) : config_(config) {
  const int c = config.embed_dim;
  auto patch_embed = register_module("patch_embed", std::make_shared<torch::nn::Module>());
  patch_proj_ = patch_embed->register_module(
      "proj", torch::nn::Conv2d(torch::nn::Conv2dOptions(3, c, 4).stride(4)));
  patch_norm_ = patch_embed->register_module("norm", MakeLayerNorm(c));
  auto layers = register_module("layers", torch::nn::ModuleList());
  for (int i = 0; i < 4; ++i) {
    stages_[i] = SwinStage(c << i, config.depths[i], config.heads[i], config.window, i < 3);
    layers->push_back(stages_[i]);
  }
  for (int i = 0; i < 4; ++i) {
    out_norms_[i] = register_module("norm" + std::to_string(i), MakeLayerNorm(c << i));
  }
}

void SwinBackboneImpl::UseLowPrecision(c10::ScalarType type) {
  for (auto& stage : stages_) stage->UseLowPrecision(type);
}

void SwinBackboneImpl::PrepareForInput(int height, int width) {
  StageGrids g = ComputeStageGrids(config_, height, width);
  for (int i = 0; i < 4; ++i) stages_[i]->PrepareForGrid(g.h[i], g.w[i]);
}

std::array<torch::Tensor, 4> SwinBackboneImpl::forward(const torch::Tensor& images) {
  const int64_t b = images.size(0);
  const int in_h = static_cast<int>(images.size(2)), in_w = static_cast<int>(images.size(3));
  auto x = images;
  if (in_w % 4 != 0 || in_h % 4 != 0) {
    x = F::pad(x, F::PadFuncOptions({0, (4 - in_w % 4) % 4, 0, (4 - in_h % 4) % 4}));
  }
  x = patch_proj_(x);  // B, C, H/4, W/4
  int h = static_cast<int>(x.size(2)), w = static_cast<int>(x.size(3));
  x = patch_norm_(x.flatten(2).transpose(1, 2));  // B, h*w, C
  std::array<torch::Tensor, 4> feats;
  for (int i = 0; i < 4; ++i) {
    auto out = stages_[i]->forward(x, h, w);
    const int64_t c = out.size(2);
    feats[i] = out_norms_[i](out).view({b, h, w, c}).permute({0, 3, 1, 2}).contiguous();
    if (i < 3) {
      x = stages_[i]->Downsample(out, h, w);
      h = (h + 1) / 2;
      w = (w + 1) / 2;
    }
  }
  return feats;
}

}  // namespace sm4depth
