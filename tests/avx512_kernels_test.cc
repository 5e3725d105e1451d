// The AVX-512 row kernels (core/avx512_kernels.h) against ATen's ops:
// - the window attention's one-pass bias + softmax against ATen's add, softmax and conversion:
//   fp32 within 1e-6, bf16 within one unit of the last place, for the shapes the networks use
//   (windows of 7 and 12, shifted and plain biases, the -100 shift mask) and rows with a tail
//   that is not a multiple of 16;
// - the depth head's softmax and expectation over the bins per pixel against ATen's softmax
//   and batched product, fp32 and bf16 logits, two batch items with their own centres;
// - LayerNorm written as bf16 against ATen's fp32 LayerNorm and conversion, for every width
//   the Swin blocks and patch mergings use and odd ones.
#include <gtest/gtest.h>

#include <ATen/ATen.h>
#include <torch/torch.h>

#include <cstdint>
#include <cstring>

#include "hsc_decoder.h"
#include "reduced_precision.h"
#include "window_attention_kernel.h"

namespace sm4depth {
namespace {

struct Shape {
  int64_t windows, heads, groups, n;
};

at::Tensor Bias(const Shape& s, uint64_t seed) {
  at::manual_seed(seed);
  auto bias = at::randn({s.groups, s.heads, s.n, s.n}) * 3.0;
  if (s.groups > 1) {  // the shift mask's -100 on some pairs, as shifted windows have it
    bias = bias + at::where(at::rand({s.groups, 1, s.n, s.n}) < 0.3, -100.0, 0.0);
  }
  return bias.contiguous();
}

// Largest difference in units of the last bf16 place between two bf16 tensors of positives.
int MaxBf16UnitsApart(const at::Tensor& a, const at::Tensor& b) {
  const auto* x = reinterpret_cast<const uint16_t*>(a.contiguous().data_ptr<at::BFloat16>());
  const auto* y = reinterpret_cast<const uint16_t*>(b.contiguous().data_ptr<at::BFloat16>());
  int worst = 0;
  for (int64_t i = 0; i < a.numel(); ++i) {
    const int d = std::abs(static_cast<int>(x[i]) - static_cast<int>(y[i]));
    worst = std::max(worst, d);
  }
  return worst;
}

class AttentionSoftmax : public testing::TestWithParam<Shape> {};

TEST_P(AttentionSoftmax, Bf16MatchesAtenWithinOneUnitOfTheLastPlace) {
  const Shape s = GetParam();
  at::manual_seed(7);
  auto scores = (at::randn({s.windows, s.heads, s.n, s.n}) * 4.0).to(at::kBFloat16);
  auto bias = Bias(s, 11);
  if (!WindowBiasSoftmaxIsFused(scores)) GTEST_SKIP() << "this CPU has no AVX-512";
  auto fused = WindowBiasSoftmax(scores, bias);
  auto aten = WindowBiasSoftmax(scores, bias, /*fused=*/false);
  ASSERT_EQ(fused.scalar_type(), at::kBFloat16);
  ASSERT_EQ(fused.sizes(), scores.sizes());
  EXPECT_LE(MaxBf16UnitsApart(fused, aten), 1);
  // Most elements are bit for bit the same.
  const double same = fused.eq(aten).to(at::kDouble).mean().item<double>();
  EXPECT_GT(same, 0.99) << same;
}

TEST_P(AttentionSoftmax, Fp32MatchesAtenToAFewUlp) {
  const Shape s = GetParam();
  at::manual_seed(8);
  auto scores = at::randn({s.windows, s.heads, s.n, s.n}) * 4.0;
  const auto before = scores.clone();
  auto bias = Bias(s, 12);
  if (!WindowBiasSoftmaxIsFused(scores)) GTEST_SKIP() << "this CPU has no AVX-512";
  auto fused = WindowBiasSoftmax(scores, bias);
  auto aten = WindowBiasSoftmax(scores, bias, /*fused=*/false);
  EXPECT_TRUE(scores.equal(before)) << "the input was written";
  ASSERT_EQ(fused.scalar_type(), at::kFloat);
  const double rel = ((fused - aten).abs() / aten.abs().clamp_min(1e-30)).max().item<double>();
  EXPECT_LT(rel, 1e-6) << rel;
  // Rows sum to one.
  EXPECT_LT((fused.sum(-1) - 1.0).abs().max().item<double>(), 1e-5);
}

INSTANTIATE_TEST_SUITE_P(
    Shapes, AttentionSoftmax,
    testing::Values(Shape{336, 4, 1, 49},    // base07 stage 1, plain windows
                    Shape{24, 16, 24, 49},   // stage 3, shifted: a bias per window
                    Shape{12, 3, 4, 144},    // windows of 12
                    Shape{5, 2, 5, 17},      // a one-element tail
                    Shape{4, 2, 2, 16}),     // no tail
    [](const testing::TestParamInfo<Shape>& info) {
      const Shape& s = info.param;
      return "w" + std::to_string(s.windows) + "h" + std::to_string(s.heads) + "g" +
             std::to_string(s.groups) + "n" + std::to_string(s.n);
    });

TEST(AttentionSoftmaxEdges, MaskedRowsAndHugeScoresStayFinite) {
  // A row whose scores are all masked (-100 on every pair but itself) and scores of +-1e4.
  auto scores = at::zeros({2, 1, 49, 49});
  scores[1].fill_(1e4);
  scores[1][0][0].fill_(-1e4);
  auto bias = at::full({1, 1, 49, 49}, -100.0f);
  if (!WindowBiasSoftmaxIsFused(scores)) GTEST_SKIP() << "this CPU has no AVX-512";
  for (auto type : {at::kFloat, at::kBFloat16}) {
    auto fused = WindowBiasSoftmax(scores.to(type), bias).to(at::kFloat);
    auto aten = WindowBiasSoftmax(scores.to(type), bias, false).to(at::kFloat);
    EXPECT_TRUE(at::isfinite(fused).all().item<bool>());
    EXPECT_TRUE(at::allclose(fused, aten, 1e-2, 1e-6));
  }
}

TEST(AttentionSoftmaxEdges, RefusesMismatchedBias) {
  auto scores = at::zeros({6, 2, 49, 49});
  EXPECT_THROW(WindowBiasSoftmax(scores, at::zeros({4, 2, 49, 49})), c10::Error);
  EXPECT_THROW(WindowBiasSoftmax(scores, at::zeros({1, 3, 49, 49})), c10::Error);
}

TEST(DepthHead, OnePassEqualsSoftmaxThenExpectation) {
  torch::manual_seed(5);
  // Bins 256 (base07) and 64, two batch items, channels-last as the decoder makes them.
  for (int64_t bins : {256, 64, 77}) {
    auto logits = (torch::randn({2, bins, 37, 53}) * 3.0).contiguous(at::MemoryFormat::ChannelsLast);
    auto centers = torch::rand({2, bins}) * 80.0;
    for (auto type : {torch::kFloat32, torch::kBFloat16}) {
      auto l = logits.to(type);
      auto fused = PredictHead(l, centers);
      auto aten = PredictHead(l, centers, /*fused=*/false);
      ASSERT_EQ(fused.sizes(), aten.sizes());
      ASSERT_EQ(fused.scalar_type(), torch::kFloat32);
      const double rel = ((fused - aten).abs() / aten.abs()).max().item<double>();
      EXPECT_LT(rel, 2e-6) << bins << " bins, " << c10::toString(type);
    }
  }
}

class LayerNormBf16 : public testing::TestWithParam<int64_t> {};

TEST_P(LayerNormBf16, MatchesAtenWithinOneUnitOfTheLastPlace) {
  const int64_t c = GetParam();
  torch::manual_seed(21);
  torch::nn::LayerNorm norm(torch::nn::LayerNormOptions({c}).eps(1e-5));
  {
    torch::NoGradGuard no_grad;
    norm->weight.uniform_(0.5, 1.5);
    norm->bias.uniform_(-0.5, 0.5);
  }
  // A residual stream's range: an offset per row and a few large channels.
  auto x = torch::randn({2, 333, c}) * 2.0 + torch::randn({2, 333, 1}) * 5.0;
  x.select(2, 0).mul_(40.0);
  if (!LayerNormToLowIsFused(x, torch::kBFloat16)) GTEST_SKIP() << "this CPU has no AVX-512";
  torch::NoGradGuard no_grad;
  auto fused = LayerNormToLow(norm, x, torch::kBFloat16);
  auto aten = LayerNormToLow(norm, x, torch::kBFloat16, /*fused=*/false);
  ASSERT_EQ(fused.scalar_type(), at::kBFloat16);
  ASSERT_EQ(fused.sizes(), x.sizes());
  // One unit of the last bf16 place apart, where the two fp32 results round differently; near
  // zero (gamma * x_hat cancelling beta) the two fp32 LayerNorms' own rounding shows instead
  // (the moments are summed in another order): 1e-5 absolute there.
  auto a = fused.to(torch::kFloat32), b = aten.to(torch::kFloat32);
  auto spacing = torch::pow(2.0, torch::floor(torch::log2(b.abs().clamp_min(1e-30))) - 7);
  EXPECT_LE(((a - b).abs() - spacing).max().item<double>(), 1e-5);
  const double same = fused.eq(aten).to(at::kDouble).mean().item<double>();
  EXPECT_GT(same, 0.98) << same;
  // fp32 (no low type) is ATen's LayerNorm itself.
  EXPECT_TRUE(LayerNormToLow(norm, x, torch::kFloat32).equal(norm(x)));
}

INSTANTIATE_TEST_SUITE_P(Widths, LayerNormBf16,
                         testing::Values(128, 256, 512, 1024, 2048, 4096, 96, 77));

}  // namespace
}  // namespace sm4depth
