#include "reduced_precision.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <c10/core/GradMode.h>

#include "avx512_kernels.h"
#include "onednn_linear.h"

namespace sm4depth {

namespace internal {

bool CpuRunsAvx512Kernels() {
#ifdef SM4DEPTH_HAVE_AVX512_KERNELS
  // libgcc's checks include the OS's saving of the AVX-512 state (XCR0).
  static const bool runs = __builtin_cpu_supports("avx512f") &&
                           __builtin_cpu_supports("avx512bw") &&
                           __builtin_cpu_supports("avx512vl");
  return runs;
#else
  return false;
#endif
}

#ifndef SM4DEPTH_HAVE_AVX512_KERNELS
bool BiasSoftmaxRowsAvx512Fits(int) { return false; }
void BiasSoftmaxRowsBf16Avx512(const uint16_t*, const float*, uint16_t*, int64_t, int64_t, int,
                               int64_t) {}
void BiasSoftmaxRowsFloatAvx512(float*, const float*, int64_t, int64_t, int, int64_t) {}
void LayerNormRowsBf16Avx512(const float*, const float*, const float*, uint16_t*, int64_t,
                             int64_t, int, float) {}
void SoftmaxDotRowsBf16Avx512(const uint16_t*, const float*, float*, int64_t, int64_t, int,
                              int64_t) {}
void SoftmaxDotRowsFloatAvx512(const float*, const float*, float*, int64_t, int64_t, int,
                               int64_t) {}
#endif

}  // namespace internal

LowLinear MakeLowLinear(const torch::Tensor& weight, const torch::Tensor& bias,
                        c10::ScalarType type) {
  torch::NoGradGuard no_grad;
  LowLinear low;
  low.type = type;
  if ((type == torch::kBFloat16 || type == torch::kFloat32) && weight.device().is_cpu()) {
    low.packed = PackedLinear::Create(weight.detach().to(torch::kFloat32),
                                      bias.defined() ? bias.detach().to(torch::kFloat32) : bias,
                                      type);
    if (low.packed) return low;
  }
  if (type == torch::kFloat32) return low;  // the module itself
  low.weight = weight.detach().to(type).contiguous();
  if (bias.defined()) low.bias = bias.detach().to(type);
  return low;
}

LowLinear MakeLowLinear(const torch::nn::Linear& linear, c10::ScalarType type) {
  return MakeLowLinear(linear->weight, linear->bias, type);
}

LowConv MakeLowConv(const torch::nn::Conv2d& conv, const torch::nn::BatchNorm2d* bn,
                    c10::ScalarType type) {
  torch::NoGradGuard no_grad;
  auto w = conv->weight.detach().to(torch::kFloat32);
  auto b = conv->bias.defined() ? conv->bias.detach().to(torch::kFloat32)
                                : torch::zeros({w.size(0)}, w.options());
  if (bn) {
    const auto& m = *bn;
    auto scale = m->weight.detach() / (m->running_var.detach() + m->options.eps()).sqrt();
    w = w * scale.view({-1, 1, 1, 1});
    b = (b - m->running_mean.detach()) * scale + m->bias.detach();
  }
  LowConv low;
  // Channels-last weights: the layout oneDNN's bf16 kernels take for channels-last inputs.
  low.weight = w.to(type).contiguous(torch::MemoryFormat::ChannelsLast);
  low.bias = b.to(type);
  return low;
}

torch::Tensor RunLinear(const torch::nn::Linear& linear, const LowLinear& low,
                        const torch::Tensor& x, const LinearEpilogue& epilogue) {
  if (low.packed) {
    if (epilogue.gelu && epilogue.residual.defined()) {
      return epilogue.residual + low.packed->Forward(x, /*gelu=*/true, torch::Tensor());
    }
    return low.packed->Forward(x, epilogue.gelu, epilogue.residual, epilogue.float_out);
  }
  torch::Tensor y = low.weight.defined()
                        ? at::linear(x.to(low.weight.scalar_type()), low.weight, low.bias)
                        : linear.ptr()->forward(x);
  if (epilogue.gelu) y = torch::gelu(y);
  if (epilogue.residual.defined()) return epilogue.residual + y;
  return epilogue.float_out ? y.to(torch::kFloat32) : y;
}

torch::Tensor RunConv(const torch::nn::Conv2d& conv, const torch::nn::BatchNorm2d* bn,
                      const LowConv& low, const torch::Tensor& x) {
  if (!low.weight.defined()) {
    auto y = conv.ptr()->forward(x);
    return bn ? bn->ptr()->forward(y) : y;
  }
  const auto& o = conv->options;
  return at::conv2d(x.to(low.weight.scalar_type()), low.weight, low.bias, *o.stride(),
                    *c10::get<torch::ExpandingArray<2>>(o.padding()),
                    *o.dilation(), o.groups());
}

bool LayerNormToLowIsFused(const torch::Tensor& x, c10::ScalarType type) {
  return type == torch::kBFloat16 && x.device().is_cpu() && x.scalar_type() == torch::kFloat32 &&
         internal::CpuRunsAvx512Kernels();
}

torch::Tensor LayerNormToLow(const torch::nn::LayerNorm& norm, const torch::Tensor& x,
                             c10::ScalarType type, bool fused) {
  const auto& o = norm->options;
  if (!fused || !LayerNormToLowIsFused(x, type) || o.normalized_shape().size() != 1 ||
      !o.elementwise_affine() || x.size(-1) != o.normalized_shape()[0]) {
    return norm.ptr()->forward(x).to(type);
  }
  const torch::Tensor in = x.contiguous();
  const torch::Tensor gamma = norm->weight.contiguous(), beta = norm->bias.contiguous();
  const int c = static_cast<int>(in.size(-1));
  const int64_t rows = in.numel() / c;
  torch::Tensor out = torch::empty(in.sizes(), in.options().dtype(torch::kBFloat16));
  const float *px = in.data_ptr<float>(), *pg = gamma.data_ptr<float>(),
              *pb = beta.data_ptr<float>();
  auto* po = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
  const float eps = static_cast<float>(o.eps());
  // About 0.2 us per 512-wide row: chunks of at least 64 rows.
  at::parallel_for(0, rows, 64, [&](int64_t begin, int64_t end) {
    internal::LayerNormRowsBf16Avx512(px, pg, pb, po, begin, end - begin, c, eps);
  });
  return out;
}

}  // namespace sm4depth
