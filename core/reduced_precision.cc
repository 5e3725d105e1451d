#include "reduced_precision.h"

#include <ATen/ATen.h>
#include <c10/core/GradMode.h>

namespace sm4depth {

LowLinear MakeLowLinear(const torch::Tensor& weight, const torch::Tensor& bias,
                        c10::ScalarType type) {
  torch::NoGradGuard no_grad;
  LowLinear low;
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
                        const torch::Tensor& x) {
  if (!low.weight.defined()) return linear.ptr()->forward(x);
  return at::linear(x.to(low.weight.scalar_type()), low.weight, low.bias);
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

}  // namespace sm4depth
