#include "scene_transformer.h"

#include <ATen/ATen.h>
#include <torch/nn/functional/padding.h>
#include <torch/nn/functional/upsampling.h>

#include <cmath>

namespace sm4depth {
namespace F = torch::nn::functional;

EncoderLayerImpl::EncoderLayerImpl(int dim, int heads, int feedforward) : heads_(heads) {
  auto attn = register_module("self_attn", std::make_shared<torch::nn::Module>());
  in_proj_weight_ = attn->register_parameter("in_proj_weight", torch::zeros({3 * dim, dim}));
  in_proj_bias_ = attn->register_parameter("in_proj_bias", torch::zeros({3 * dim}));
  out_proj_ = attn->register_module("out_proj", torch::nn::Linear(dim, dim));
  linear1_ = register_module("linear1", torch::nn::Linear(dim, feedforward));
  linear2_ = register_module("linear2", torch::nn::Linear(feedforward, dim));
  norm1_ = register_module("norm1",
                           torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(1e-5)));
  norm2_ = register_module("norm2",
                           torch::nn::LayerNorm(torch::nn::LayerNormOptions({dim}).eps(1e-5)));
}

torch::Tensor EncoderLayerImpl::forward(const torch::Tensor& x) {
  const int64_t len = x.size(0), b = x.size(1), e = x.size(2), hd = e / heads_;
  auto qkv = torch::linear(x, in_proj_weight_, in_proj_bias_).chunk(3, -1);
  // (L, B, E) -> (B*heads, L, hd), as nn.MultiheadAttention arranges it.
  auto q = qkv[0].contiguous().view({len, b * heads_, hd}).transpose(0, 1);
  auto k = qkv[1].contiguous().view({len, b * heads_, hd}).transpose(0, 1);
  auto v = qkv[2].contiguous().view({len, b * heads_, hd}).transpose(0, 1);
  q = q / std::sqrt(static_cast<double>(hd));
  auto attn = torch::bmm(q, k.transpose(1, 2)).softmax(-1);
  auto out = torch::bmm(attn, v).transpose(0, 1).contiguous().view({len * b, e});
  out = out_proj_(out).view({len, b, e});
  auto y = norm1_(x + out);
  return norm2_(y + linear2_(torch::relu(linear1_(y))));
}

PstStageImpl::PstStageImpl(const NetworkConfig& config, int patch_size)
    : prefix_tokens_(config.range_domains + 1) {
  auto encoder = register_module("transformer_encoder", std::make_shared<torch::nn::Module>());
  auto layers = encoder->register_module("layers", torch::nn::ModuleList());
  for (int i = 0; i < config.pst_layers; ++i) {
    layers_.push_back(EncoderLayer(config.pst_dim, config.pst_heads, config.pst_ff));
    layers->push_back(layers_.back());
  }
  // No padding: the authors' padding (h % 2, w % 2) is (0, 0) at their 14 x 18 grid, and
  // MODEL.md defines the stage without it.
  embedding_ = register_module(
      "embedding_convPxP",
      torch::nn::Conv2d(torch::nn::Conv2dOptions(8 * config.embed_dim, config.pst_dim, patch_size)
                            .stride(patch_size)));
  positional_encodings_ = register_parameter(
      "positional_encodings", torch::zeros({config.pst_max_tokens, config.pst_dim}));
}

torch::Tensor PstStageImpl::forward(const torch::Tensor& f4) {
  auto emb = embedding_(f4).flatten(2);  // B, E, n
  // K + 1 zero tokens in front: K bin queries and the domain query.
  emb = F::pad(emb, F::PadFuncOptions({prefix_tokens_, 0}));
  const int64_t len = emb.size(2);
  emb = emb + positional_encodings_.slice(0, 0, len).t().unsqueeze(0);
  auto x = emb.permute({2, 0, 1});  // L, B, E
  for (auto& layer : layers_) x = layer->forward(x);
  return x;
}

SceneTransformerImpl::SceneTransformerImpl(const NetworkConfig& config) : config_(config) {
  auto stages = register_module("stages", torch::nn::ModuleList());
  for (int p : config.pst_patch_sizes) {
    stages_.push_back(PstStage(config, p));
    auto wrapper = torch::nn::ModuleList();  // nn.Sequential(stage) in the authors' code
    wrapper->push_back(stages_.back());
    stages->push_back(wrapper);
  }
  const int c8 = 8 * config.embed_dim;
  auto bottleneck = register_module("bottleneck", torch::nn::ModuleList());
  bottleneck_conv_ = torch::nn::Conv2d(
      torch::nn::Conv2dOptions(config.pst_dim * static_cast<int>(config.pst_patch_sizes.size()),
                               c8, 3)
          .padding(1)
          .bias(false));
  bottleneck_bn_ = torch::nn::BatchNorm2d(torch::nn::BatchNormOptions(c8).eps(1e-5));
  bottleneck->push_back(bottleneck_conv_);
  bottleneck->push_back(bottleneck_bn_);
  auto regressor = register_module("regressor", std::make_shared<torch::nn::Module>());
  reg0_ = regressor->register_module("0", torch::nn::Linear(config.pst_dim, config.reg_mid));
  reg2_ = regressor->register_module("2", torch::nn::Linear(config.reg_mid, config.reg_mid));
  reg4_ = regressor->register_module("4", torch::nn::Linear(config.reg_mid, config.bins));
  head_ = register_module("head", torch::nn::Linear(config.pst_dim, config.range_domains));
}

SceneTransformerOutput SceneTransformerImpl::forward(const torch::Tensor& f4) {
  const int64_t b = f4.size(0), h = f4.size(2), w = f4.size(3);
  const int k = config_.range_domains;
  std::vector<torch::Tensor> priors;
  torch::Tensor queries, domain_query;
  for (size_t s = 0; s < stages_.size(); ++s) {
    auto out = stages_[s]->forward(f4);  // L, B, E
    if (s == 0) {
      // Only the 1x1 stage's leading outputs are used as queries.
      queries = out.slice(0, 0, k);
      domain_query = out[k];
    }
    const int p = config_.pst_patch_sizes[s];
    const int64_t rows = (h + p - 1) / p;
    // TRAP: reshape to (ceil(h/P), -1), not to the true token grid; at 14 x 18 the 4x4 stage's
    // 3 x 4 tokens become 4 x 3. Reproduced on purpose (CheckInputSize refuses sizes where the
    // reshape does not exist).
    auto grid = out.slice(0, k + 1).permute({1, 2, 0}).reshape({b, config_.pst_dim, rows, -1});
    priors.push_back(F::interpolate(
        grid, F::InterpolateFuncOptions().size(std::vector<int64_t>{h, w}).mode(torch::kNearest)));
  }
  SceneTransformerOutput result;
  result.features = torch::leaky_relu(bottleneck_bn_(bottleneck_conv_(torch::cat(priors, 1))), 0.01);
  auto r = torch::leaky_relu(reg0_(queries), 0.01);
  r = torch::leaky_relu(reg2_(r), 0.01);
  // No ReLU on the widths: variation-based bins may be negative (MODEL.md).
  result.bin_widths = reg4_(r) + 0.1;
  result.domain_logits = head_(domain_query);
  return result;
}

}  // namespace sm4depth
