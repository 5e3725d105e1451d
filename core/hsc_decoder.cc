#include "hsc_decoder.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/nn/functional/upsampling.h>

#include "avx512_kernels.h"

namespace sm4depth {
namespace F = torch::nn::functional;

namespace {

torch::nn::Conv2d Conv3x3(int in, int out, bool bias) {
  return torch::nn::Conv2d(torch::nn::Conv2dOptions(in, out, 3).padding(1).bias(bias));
}
torch::nn::BatchNorm2d BatchNorm(int channels) {
  return torch::nn::BatchNorm2d(torch::nn::BatchNormOptions(channels).eps(1e-5));
}
// Every bilinear resize of the decoder uses align_corners=True (TRAP).
torch::Tensor Resize(const torch::Tensor& x, int64_t h, int64_t w) {
  if (x.scalar_type() == torch::kBFloat16 || x.scalar_type() == torch::kHalf) {
    // TRAP: LibTorch 1.13's CPU bilinear upsampling of bf16 computes the source coordinates in
    // bf16 (8 mantissa bits: past 256 they step by 2), so it samples the wrong pixels; that
    // alone moved the final depth by 1.5 % on the parity fixture. Resize in fp32.
    return Resize(x.to(torch::kFloat32), h, w).to(x.scalar_type());
  }
  return F::interpolate(x, F::InterpolateFuncOptions()
                               .size(std::vector<int64_t>{h, w})
                               .mode(torch::kBilinear)
                               .align_corners(true));
}

}  // namespace

torch::Tensor PredictHead(const torch::Tensor& logits, const torch::Tensor& centers,
                          bool fused) {
  const int64_t b = logits.size(0), n = logits.size(1), h = logits.size(2), w = logits.size(3);
  // Softmax over the bins as the last dimension: for channels-last logits the permute is free,
  // and ATen's last-dimension softmax is ten times faster than its dim-1 kernel here.
  auto rows = logits.permute({0, 2, 3, 1});
  const bool low = logits.scalar_type() == torch::kBFloat16;
  if (!fused || !logits.device().is_cpu() || !rows.is_contiguous() ||
      !(low || logits.scalar_type() == torch::kFloat32) ||
      !internal::BiasSoftmaxRowsAvx512Fits(static_cast<int>(n)) ||
      !internal::CpuRunsAvx512Kernels()) {
    auto prob = rows.softmax(-1, torch::kFloat32).reshape({b, h * w, n});
    return torch::bmm(prob, centers.view({b, n, 1})).view({b, 1, h, w});
  }
  // One pass per pixel: the expectation without writing the probabilities out.
  const torch::Tensor c = centers.to(torch::kFloat32).contiguous();
  torch::Tensor out = torch::empty({b, 1, h, w}, logits.options().dtype(torch::kFloat32));
  const float* pc = c.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const int in_n = static_cast<int>(n);
  const int64_t per_item = h * w;
  at::parallel_for(0, b * per_item, 256, [&](int64_t begin, int64_t end) {
    if (low) {
      internal::SoftmaxDotRowsBf16Avx512(
          reinterpret_cast<const uint16_t*>(rows.data_ptr<at::BFloat16>()), pc, po, begin,
          end - begin, in_n, per_item);
    } else {
      internal::SoftmaxDotRowsFloatAvx512(rows.data_ptr<float>(), pc, po, begin, end - begin,
                                          in_n, per_item);
    }
  });
  return out;
}

ResidualConvUnitImpl::ResidualConvUnitImpl(int channels) {
  conv1_ = register_module("conv1", Conv3x3(channels, channels, false));
  conv2_ = register_module("conv2", Conv3x3(channels, channels, false));
  bn1_ = register_module("bn1", BatchNorm(channels));
  bn2_ = register_module("bn2", BatchNorm(channels));
}

torch::Tensor ResidualConvUnitImpl::forward(const torch::Tensor& x) {
  auto y = RunConv(conv1_, &bn1_, conv1_low_, torch::relu(x));
  y = RunConv(conv2_, &bn2_, conv2_low_, torch::relu(y));
  return y + x;
}

void ResidualConvUnitImpl::UseLowPrecision(c10::ScalarType type) {
  conv1_low_ = MakeLowConv(conv1_, &bn1_, type);
  conv2_low_ = MakeLowConv(conv2_, &bn2_, type);
}

ResRefineModuleImpl::ResRefineModuleImpl(int in_channels, int hidden, int bins) {
  conv_out_ = register_module("conv_out", Conv3x3(in_channels, bins, true));
  auto rrm = register_module("rrm", std::make_shared<torch::nn::Module>());
  rrm0_ = rrm->register_module("0", Conv3x3(in_channels, hidden, false));
  rrm1_ = rrm->register_module("1", BatchNorm(hidden));
  rrm3_ = rrm->register_module("3", Conv3x3(hidden, hidden, false));
  rrm4_ = rrm->register_module("4", BatchNorm(hidden));
  rrm6_ = rrm->register_module("6", Conv3x3(hidden, in_channels, false));
}

torch::Tensor ResRefineModuleImpl::forward(const torch::Tensor& features,
                                           const torch::Tensor& depth) {
  // TRAP: ATen's cat of a channels-last map and a one-channel map (which reads as NCHW) is NCHW,
  // and the whole refine stack would then run in the slow layout (conv_out 17 -> 256 at
  // 212 x 282: 27 ms instead of 14). Concatenate into a tensor of the features' layout.
  auto z = torch::empty({features.size(0), features.size(1) + 1, features.size(2), features.size(3)},
                        features.options().memory_format(features.suggest_memory_format()));
  torch::cat_out(
      z, {features, Resize(depth, features.size(2), features.size(3)).to(features.scalar_type())},
      1);
  auto y = torch::relu(RunConv(rrm0_, &rrm1_, rrm0_low_, z));
  y = torch::relu(RunConv(rrm3_, &rrm4_, rrm3_low_, y));
  return RunConv(conv_out_, nullptr, conv_out_low_, RunConv(rrm6_, nullptr, rrm6_low_, y) + z);
}

void ResRefineModuleImpl::UseLowPrecision(c10::ScalarType type) {
  conv_out_low_ = MakeLowConv(conv_out_, nullptr, type);
  rrm0_low_ = MakeLowConv(rrm0_, &rrm1_, type);
  rrm3_low_ = MakeLowConv(rrm3_, &rrm4_, type);
  rrm6_low_ = MakeLowConv(rrm6_, nullptr, type);
}

RefineStageImpl::RefineStageImpl(int channels, int refine_hidden, int out_channels,
                                 int conv_f_in, int bins) {
  rcu1_ = register_module("resConfUnit1", ResidualConvUnit(channels));
  rcu2_ = register_module("resConfUnit2", ResidualConvUnit(channels));
  rrm_ = register_module("RRM", ResRefineModule(channels + 1, refine_hidden, bins));
  conv_out_ = register_module("conv_out", Conv3x3(channels, out_channels, true));
  // conv_f exists in every stage but only refinenet4's is used (it takes d4 channels).
  conv_f_ = register_module("conv_f", Conv3x3(conv_f_in, bins, true));
}

std::array<torch::Tensor, 2> RefineStageImpl::ForwardFirst(const torch::Tensor& x,
                                                           const torch::Tensor& centers,
                                                           std::array<int64_t, 2> next_grid) {
  auto y = rcu2_(x);
  auto depth = PredictHead(RunConv(conv_f_, nullptr, conv_f_low_, y), centers);
  return {RunConv(conv_out_, nullptr, conv_out_low_, Resize(y, next_grid[0], next_grid[1])),
          depth};
}

std::array<torch::Tensor, 2> RefineStageImpl::ForwardRefine(const torch::Tensor& x,
                                                            const torch::Tensor& skip,
                                                            const torch::Tensor& previous_depth,
                                                            const torch::Tensor& centers,
                                                            std::array<int64_t, 2> next_grid) {
  auto y = rcu2_(x + rcu1_(skip));
  auto depth = PredictHead(rrm_(y, previous_depth), centers);
  return {RunConv(conv_out_, nullptr, conv_out_low_, Resize(y, next_grid[0], next_grid[1])),
          depth};
}

void RefineStageImpl::UseLowPrecision(c10::ScalarType type) {
  rcu1_->UseLowPrecision(type);
  rcu2_->UseLowPrecision(type);
  rrm_->UseLowPrecision(type);
  conv_out_low_ = MakeLowConv(conv_out_, nullptr, type);
  conv_f_low_ = MakeLowConv(conv_f_, nullptr, type);
}

void HscDecoderImpl::UseLowPrecision(c10::ScalarType type) {
  for (int i = 0; i < 4; ++i) {
    skip_low_[i] = MakeLowConv(skip_[i], nullptr, type);
    refine_[i]->UseLowPrecision(type);
  }
  refine_out_->UseLowPrecision(type);
}

HscDecoderImpl::HscDecoderImpl(const NetworkConfig& config) {
  auto skip = register_module("skip_connect", std::make_shared<torch::nn::Module>());
  for (int i = 0; i < 4; ++i) {
    // conv{i+1} maps backbone stage i (C << i channels; f4' has 8C) to decoder width d_{i+1}.
    const int d = config.decoder[3 - i];
    skip_[i] = skip->register_module("conv" + std::to_string(i + 1),
                                     Conv3x3(config.embed_dim << i, d, true));
  }
  for (int i = 3; i >= 0; --i) {
    const int d = config.decoder[3 - i];
    const int out = i == 0 ? config.decoder_last : config.decoder[4 - i];
    refine_[i] = register_module("refinenet" + std::to_string(i + 1),
                                 RefineStage(d, config.stage_refine_hidden[3 - i], out,
                                             config.decoder[0], config.bins));
  }
  refine_out_ = register_module(
      "refine_out", ResRefineModule(config.decoder_last + 1, config.refine_hidden, config.bins));
}

DecoderOutput HscDecoderImpl::forward(const std::array<torch::Tensor, 4>& f,
                                      const torch::Tensor& centers,
                                      std::array<int64_t, 2> input_size) {
  auto grid = [&](int i) { return std::array<int64_t, 2>{f[i].size(2), f[i].size(3)}; };
  DecoderOutput out;
  // Upsampling targets follow the feature grids (the authors hard-code them for 424 x 564).
  auto skip = [&](int i) { return RunConv(skip_[i], nullptr, skip_low_[i], f[i]); };
  auto [x4, r4] = refine_[3]->ForwardFirst(skip(3), centers, grid(2));
  auto [x3, r3] = refine_[2]->ForwardRefine(x4, skip(2), r4, centers, grid(1));
  auto [x2, r2] = refine_[1]->ForwardRefine(x3, skip(1), r3, centers, grid(0));
  const std::array<int64_t, 2> twice = {2 * f[0].size(2), 2 * f[0].size(3)};
  auto [x1, r1] = refine_[0]->ForwardRefine(x2, skip(0), r2, centers, twice);
  auto depth = PredictHead(refine_out_(x1, r1), centers);
  out.depth = Resize(depth, input_size[0], input_size[1]);
  out.stage = {r4, r3, r2, r1};
  return out;
}

}  // namespace sm4depth
