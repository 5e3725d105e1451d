// Reduced precision (bf16 on CPUs with AVX512-BF16 or AMX, fp16/bf16 on CUDA): copies of the
// weights of the heavy layers in the low type, made once at load beside the fp32 parameters
// (which stay as loaded, so the state-dict checks and fp32 parity are untouched). A layer whose
// copy is undefined runs in fp32 exactly as before: one mechanism, no second pipeline.
//
// What runs in the low type (measured on this CPU with LibTorch 1.13, 2 threads): the Swin
// linears (oneDNN, 2x fp32; bf16 on the CPU calls oneDNN itself with packed weights and the
// GELU and residual fused, onednn_linear.h, another 13 %), the window-attention products (oneDNN batched matmul, 40x ATen's
// fp32 bmm loop), GELU (6x: ATen's fp32 erf GELU is slow), the decoder's 3x3 convolutions
// (2x) with their BatchNorms folded in. What stays fp32: every LayerNorm (ATen's bf16
// LayerNorm is 14x slower than fp32 here: TRAP) and the Swin residual stream, the softmaxes
// (attention scores, the bins), the scene transformer and its heads (range domains, bin
// widths, their cumulative sum), the depth maps.
#ifndef SM4DEPTH_CORE_REDUCED_PRECISION_H_
#define SM4DEPTH_CORE_REDUCED_PRECISION_H_

#include <torch/nn/modules/batchnorm.h>
#include <torch/nn/modules/conv.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/modules/normalization.h>

#include <memory>

namespace sm4depth {

class PackedLinear;  // onednn_linear.h

struct LowLinear {
  // The low-type copy ATen's linear runs on (undefined: fp32, or packed below).
  torch::Tensor weight, bias;
  // bf16 on the CPU, where oneDNN runs it (onednn_linear.h): the weights in oneDNN's layout,
  // the bias, GELU and a residual applied by the matmul itself.
  std::shared_ptr<const PackedLinear> packed;
  c10::ScalarType type = c10::kFloat;  // what the layer runs in
};

// What follows the product, in this order: GELU (erf), then residual + (the result in fp32),
// or the result converted to fp32 (float_out).
struct LinearEpilogue {
  bool gelu = false;
  torch::Tensor residual;
  bool float_out = false;
};

struct LowConv {
  torch::Tensor weight, bias;  // undefined: fp32 (and the BatchNorm runs on its own)
};

// type kFloat32: oneDNN on the CPU over the layer's own weights (onednn_linear.h), else the
// module itself (no copy).
LowLinear MakeLowLinear(const torch::nn::Linear& linear, c10::ScalarType type);
// From fp32 weight (out, in) and bias (out; may be undefined), e.g. with a scale folded in.
LowLinear MakeLowLinear(const torch::Tensor& weight, const torch::Tensor& bias,
                        c10::ScalarType type);
// bn may be null. With a BatchNorm (eval mode), it is folded into the copy in fp32 first:
// w' = w * gamma / sqrt(var + eps), b' = (b - mean) * gamma / sqrt(var + eps) + beta.
LowConv MakeLowConv(const torch::nn::Conv2d& conv, const torch::nn::BatchNorm2d* bn,
                    c10::ScalarType type);

// The layer in its copy's type when there is one (the input is converted; the output is in
// the low type), else the fp32 module as is; then the epilogue. Packed: one oneDNN call for
// all of it.
torch::Tensor RunLinear(const torch::nn::Linear& linear, const LowLinear& low,
                        const torch::Tensor& x, const LinearEpilogue& epilogue = {});
// conv then bn (bn may be null); with a low copy, the folded conv alone.
torch::Tensor RunConv(const torch::nn::Conv2d& conv, const torch::nn::BatchNorm2d* bn,
                      const LowConv& low, const torch::Tensor& x);

// norm(x).to(type): for fp32 x on the CPU and bf16, one pass per row on AVX-512 where the CPU
// has it (LayerNormToLowIsFused), else (or with fused = false) ATen's LayerNorm and then the
// conversion (a no-op for fp32). The two agree to one unit of the last bf16 place
// (tests/avx512_kernels_test.cc).
torch::Tensor LayerNormToLow(const torch::nn::LayerNorm& norm, const torch::Tensor& x,
                             c10::ScalarType type, bool fused = true);
bool LayerNormToLowIsFused(const torch::Tensor& x, c10::ScalarType type);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_REDUCED_PRECISION_H_
