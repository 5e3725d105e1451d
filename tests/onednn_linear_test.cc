// The linear through oneDNN (core/onednn_linear.h), bf16 against ATen's bf16 path it replaces
// (RunLinear without a packed copy): every epilogue (none, GELU, residual, fp32 out), with and
// without a bias, inputs of two and three dimensions, the row counts of the base07 stages and
// odd ones, one object used for several row counts. Outputs agree within bf16 rounding (the
// packed path rounds once, after the bias and the GELU, where ATen rounds after the product
// and again after the GELU); fp32 results of the residual path within fp32 rounding of the
// same bf16 product.
#include <gtest/gtest.h>

#include <ATen/ATen.h>
#include <torch/torch.h>

#include <cstdlib>

#include "onednn_linear.h"
#include "reduced_precision.h"
#include "sm4depth/depth_model.h"

namespace sm4depth {
namespace {

double MeanRelative(const at::Tensor& got, const at::Tensor& want) {
  auto g = got.to(at::kFloat), w = want.to(at::kFloat);
  return ((g - w).abs().sum() / w.abs().sum()).item<double>();
}

double MaxAbs(const at::Tensor& got, const at::Tensor& want) {
  return (got.to(at::kFloat) - want.to(at::kFloat)).abs().max().item<double>();
}

bool Packs() {
  auto probe = PackedLinear::Create(at::randn({16, 16}), at::Tensor());
  return probe != nullptr;
}

TEST(OnednnLinear, EveryEpilogueAgreesWithAtensBf16Linear) {
  if (!CpuSupportsBf16()) GTEST_SKIP() << "this CPU has neither AVX512-BF16 nor AMX";
  ASSERT_TRUE(Packs()) << "a CPU with bf16 instructions and a build with oneDNN (libdnnl-dev) "
                          "should pack bf16 linears";
  c10::InferenceMode guard;
  at::manual_seed(3);
  struct Case {
    int64_t in, out;
    bool bias;
  };
  for (const Case& c : {Case{512, 2048, true}, Case{2048, 512, true}, Case{128, 384, true},
                        Case{1024, 512, false}, Case{40, 24, true}}) {
    torch::nn::Linear linear(torch::nn::LinearOptions(c.in, c.out).bias(c.bias));
    linear->weight.data().mul_(0.5);
    LowLinear packed = MakeLowLinear(linear, torch::kBFloat16);
    ASSERT_NE(packed.packed, nullptr);
    EXPECT_FALSE(packed.weight.defined());
    EXPECT_EQ(packed.type, torch::kBFloat16);
    // ATen's path: the same copy without packing.
    LowLinear aten;
    aten.type = torch::kBFloat16;
    aten.weight = linear->weight.detach().to(torch::kBFloat16).contiguous();
    if (c.bias) aten.bias = linear->bias.detach().to(torch::kBFloat16);
    // The same object for several row counts (one primitive each), 2-D and 3-D inputs.
    for (const std::vector<int64_t>& shape : std::vector<std::vector<int64_t>>{
             {972, c.in}, {1, 972, c.in}, {2, 49, c.in}, {1, c.in}, {37, c.in}, {972, c.in}}) {
      const std::string where = std::to_string(c.in) + "->" + std::to_string(c.out) + " rows " +
                                std::to_string(at::ones(shape).numel() / c.in);
      auto x = at::randn(shape).to(torch::kBFloat16);
      auto out_shape = shape;
      out_shape.back() = c.out;
      auto residual = at::randn(out_shape);

      auto plain = RunLinear(linear, packed, x);
      auto want = RunLinear(linear, aten, x);
      EXPECT_EQ(plain.scalar_type(), torch::kBFloat16) << where;
      EXPECT_EQ(plain.sizes(), want.sizes()) << where;
      EXPECT_LE(MeanRelative(plain, want), 3e-3) << where;

      LinearEpilogue gelu;
      gelu.gelu = true;
      auto g = RunLinear(linear, packed, x, gelu);
      EXPECT_EQ(g.scalar_type(), torch::kBFloat16) << where;
      EXPECT_LE(MeanRelative(g, RunLinear(linear, aten, x, gelu)), 5e-3) << where;
      // The GELU of the packed path is computed before rounding: closer to fp32 GELU.
      auto exact = at::gelu(at::linear(x.to(at::kFloat), aten.weight.to(at::kFloat),
                                       c.bias ? aten.bias.to(at::kFloat) : at::Tensor()));
      EXPECT_LE(MeanRelative(g, exact), 4e-3) << where;

      LinearEpilogue plus;
      plus.residual = residual;
      auto r = RunLinear(linear, packed, x, plus);
      EXPECT_EQ(r.scalar_type(), torch::kFloat) << where;
      EXPECT_EQ(r.sizes(), residual.sizes()) << where;
      auto want_r = residual + at::linear(x.to(at::kFloat), aten.weight.to(at::kFloat),
                                          c.bias ? linear->bias.detach() : at::Tensor());
      EXPECT_LE(MaxAbs(r, want_r), 1e-3 * (1 + want_r.abs().max().item<double>())) << where;

      LinearEpilogue to_float;
      to_float.float_out = true;
      auto f = RunLinear(linear, packed, x, to_float);
      EXPECT_EQ(f.scalar_type(), torch::kFloat) << where;
      EXPECT_LE(MeanRelative(f, want_r - residual), 1e-5) << where;
      // fp32 input: converted to bf16 first, as ATen's path does.
      EXPECT_TRUE(at::equal(RunLinear(linear, packed, x.to(at::kFloat)), plain)) << where;
    }
  }
}

// fp32 (the backbone's linears in fp32 on the CPU): oneDNN over the layer's own weights,
// within fp32 rounding of ATen's fp32 linear, GELU and residual add.
TEST(OnednnLinear, Fp32AgreesWithAtensFp32Linear) {
  c10::InferenceMode guard;
  at::manual_seed(5);
  if (PackedLinear::Create(at::randn({16, 16}), at::Tensor(), at::kFloat) == nullptr) {
    GTEST_SKIP() << "no oneDNN in this build";
  }
  for (bool bias : {true, false}) {
    torch::nn::Linear linear(torch::nn::LinearOptions(512, 2048).bias(bias));
    LowLinear packed = MakeLowLinear(linear, torch::kFloat32);
    ASSERT_NE(packed.packed, nullptr);
    EXPECT_FALSE(packed.weight.defined());  // no copy of the weights
    for (const std::vector<int64_t>& shape :
         std::vector<std::vector<int64_t>>{{972, 512}, {2, 49, 512}, {3, 512}}) {
      auto x = at::randn(shape);
      auto out_shape = shape;
      out_shape.back() = 2048;
      auto residual = at::randn(out_shape);
      auto want = linear->forward(x);
      auto got = RunLinear(linear, packed, x);
      EXPECT_EQ(got.scalar_type(), torch::kFloat);
      EXPECT_LE(MeanRelative(got, want), 1e-6);
      EXPECT_LE(MaxAbs(got, want), 1e-4);
      LinearEpilogue gelu;
      gelu.gelu = true;
      EXPECT_LE(MeanRelative(RunLinear(linear, packed, x, gelu), at::gelu(want)), 1e-6);
      LinearEpilogue plus;
      plus.residual = residual;
      EXPECT_LE(MaxAbs(RunLinear(linear, packed, x, plus), residual + want), 1e-4);
    }
  }
  // Without packing, the fp32 "copy" is the module itself: nothing is made.
  ::setenv("SM4DEPTH_DISABLE_ONEDNN_LINEAR", "1", 1);
  torch::nn::Linear small(4, 4);
  LowLinear plain = MakeLowLinear(small, torch::kFloat32);
  ::unsetenv("SM4DEPTH_DISABLE_ONEDNN_LINEAR");
  EXPECT_EQ(plain.packed, nullptr);
  EXPECT_FALSE(plain.weight.defined());
  auto x = at::randn({3, 4});
  EXPECT_TRUE(at::equal(RunLinear(small, plain, x), small->forward(x)));
}

TEST(OnednnLinear, RefusesAnInputOfTheWrongWidthAndCanBeTurnedOff) {
  if (!CpuSupportsBf16() || !Packs()) GTEST_SKIP() << "no bf16 packing on this CPU or build";
  c10::InferenceMode guard;
  auto packed = PackedLinear::Create(at::randn({8, 16}), at::randn({8}));
  ASSERT_NE(packed, nullptr);
  try {
    packed->Forward(at::randn({4, 15}), false, at::Tensor());
    ADD_FAILURE() << "a 15-wide input to a 16-wide layer was accepted";
  } catch (const c10::Error& e) {
    EXPECT_NE(std::string(e.what()).find("last dimension is 15, the layer's 16"), std::string::npos)
        << e.what();
  }
  ::setenv("SM4DEPTH_DISABLE_ONEDNN_LINEAR", "1", 1);
  EXPECT_EQ(PackedLinear::Create(at::randn({8, 16}), at::Tensor()), nullptr);
  torch::nn::Linear linear(4, 4);
  LowLinear aten = MakeLowLinear(linear, torch::kBFloat16);
  EXPECT_EQ(aten.packed, nullptr);
  EXPECT_TRUE(aten.weight.defined());
  ::unsetenv("SM4DEPTH_DISABLE_ONEDNN_LINEAR");
  // fp32 and other devices' copies are never packed.
  EXPECT_EQ(MakeLowLinear(linear, torch::kFloat16).packed, nullptr);
}

}  // namespace
}  // namespace sm4depth
