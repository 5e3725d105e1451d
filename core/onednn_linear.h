// A linear layer on the CPU through oneDNN directly (Debian's libdnnl-dev, the oneDNN 2.6 that
// Debian's LibTorch itself runs on), for the Swin backbone's linears: bf16, and fp32 (where
// ATen's fp32 linear goes to OpenBLAS; oneDNN's fp32 matmul with the fused GELU and residual
// took the base07 fp32 forward from 1.35 s to 0.83 s with CI's OpenBLAS kernels).
// What it saves against ATen's bf16 `linear` (measured at the base07 shapes, 2 threads):
//   - the weights are reordered once, at load, into the blocked layout oneDNN's AVX512-BF16
//     matmul reads (ATen hands it the plain layout on every call);
//   - the bias is added by the matmul itself (ATen's addmm first copies it into the output);
//   - fc1's exact (erf) GELU runs on the fp32 accumulators as they are written (ATen: a
//     second pass over the bf16 output), and fc2's residual is added the same way, with the
//     result in fp32 (ATen: a bf16 output, then an fp32 add).
// At stage 3 (972 tokens, 512 channels) fc1 + GELU took 3.05 ms instead of 4.03 and fc2 + the
// residual 2.87 instead of 3.58; docs/PERFORMANCE.md has the whole forward.
// Core-internal: only reduced_precision.cc includes it; it names no oneDNN type.
#ifndef SM4DEPTH_CORE_ONEDNN_LINEAR_H_
#define SM4DEPTH_CORE_ONEDNN_LINEAR_H_

#include <memory>

#include <ATen/core/Tensor.h>
#include <c10/core/ScalarType.h>

namespace sm4depth {

class PackedLinear {
 public:
  // weight (N, K) and bias (N, or undefined) in fp32 on the CPU; type: what the layer runs
  // in, bf16 (weights converted and packed) or fp32 (the weight tensor read in place: it must
  // outlive the layer, as a module's parameter does). Null where this build has no oneDNN,
  // for bf16 where the CPU has no AVX512-BF16/AMX (oneDNN would not pick a bf16 kernel), or
  // with SM4DEPTH_DISABLE_ONEDNN_LINEAR=1 (to compare with ATen's path in one binary).
  static std::shared_ptr<const PackedLinear> Create(const at::Tensor& weight,
                                                    const at::Tensor& bias,
                                                    at::ScalarType type = at::kBFloat16);
  ~PackedLinear();
  PackedLinear(const PackedLinear&) = delete;
  PackedLinear& operator=(const PackedLinear&) = delete;

  // x (..., K), in the layer's type (converted if not); returns (..., N):
  //   residual undefined: in the layer's type, with GELU (erf) applied first when gelu;
  //   residual (..., N) fp32: residual + x W^T + b in fp32 (gelu must be false).
  // float_out (without a residual): the output in fp32 (what an fp32 layer always gives).
  // Thread-safe (the primitives made for each row count are kept under a lock).
  at::Tensor Forward(const at::Tensor& x, bool gelu, const at::Tensor& residual,
                     bool float_out = false) const;

  struct Impl;

 private:
  explicit PackedLinear(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_ONEDNN_LINEAR_H_
