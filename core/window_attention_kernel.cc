#include "window_attention_kernel.h"

#include "avx512_kernels.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/record_function.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#ifdef SM4DEPTH_HAVE_SGEMM
// The Fortran BLAS entry LibTorch itself uses (Debian: libblas.so.3 from libopenblas0-openmp).
// Called inside at::parallel_for, OpenBLAS's OpenMP build runs each call on the calling thread.
extern "C" void sgemm_(const char* transa, const char* transb, const int* m, const int* n,
                       const int* k, const float* alpha, const float* a, const int* lda,
                       const float* b, const int* ldb, const float* beta, float* c,
                       const int* ldc);
#endif

namespace sm4depth {

bool FusedWindowAttentionUsesBlas() {
#ifdef SM4DEPTH_HAVE_SGEMM
  return true;
#else
  return false;
#endif
}

namespace {

// ATen ops, any device and type. For bf16/fp16 windows (reduced precision) both products run
// in the low type through ATen's batched matmul (oneDNN on the CPU: 0.8 ms for stage 1's 1144
// (49 x 32) x (32 x 49) products, against 42 ms for ATen's fp32 bmm loop), and the bias and
// softmax in fp32 (WindowBiasSoftmax). In reduced precision the scale is folded into the q
// rows of the qkv weights already (scale 1 here).
at::Tensor AtenWindowAttention(const at::Tensor& qkv, const at::Tensor& bias, int heads,
                               double scale) {
  const int64_t bw = qkv.size(0), n = qkv.size(1), c = qkv.size(2) / 3;
  // q, k and v head by head in one copy: matmul would otherwise copy each of them (k
  // transposed) in ATen's slow strided loop (21 ms a bf16 frame with the products; 17 ms so).
  auto parts = qkv.view({bw, n, 3, heads, c / heads}).permute({2, 0, 3, 1, 4}).contiguous();
  auto q = scale != 1.0 ? parts[0] * scale : parts[0];
  auto attn = WindowBiasSoftmax(at::matmul(q, parts[1].transpose(-2, -1)), bias);
  return at::matmul(attn, parts[2]).transpose(1, 2).reshape({bw, n, c});
}

}  // namespace

bool WindowBiasSoftmaxIsFused(const at::Tensor& scores) {
  return scores.device().is_cpu() &&
         (scores.scalar_type() == at::kFloat || scores.scalar_type() == at::kBFloat16) &&
         internal::BiasSoftmaxRowsAvx512Fits(static_cast<int>(scores.size(-1))) &&
         internal::CpuRunsAvx512Kernels();
}

namespace {

// in_place: scores is a float32 temporary of the caller's, and may hold the result.
at::Tensor BiasSoftmax(const at::Tensor& scores, const at::Tensor& bias, bool fused,
                       bool in_place) {
  TORCH_CHECK(scores.dim() == 4 && bias.dim() == 4 && scores.size(0) % bias.size(0) == 0 &&
                  bias.size(1) == scores.size(1) && bias.size(2) == scores.size(2) &&
                  bias.size(3) == scores.size(3) && scores.size(2) == scores.size(3),
              "scores must be (Bw, heads, N, N) and bias (G, heads, N, N) with Bw % G == 0");
  const int64_t bw = scores.size(0), heads = scores.size(1), n = scores.size(2);
  const int64_t groups = bias.size(0);
  in_place = in_place && scores.scalar_type() == at::kFloat && scores.is_contiguous();
  if (!fused || !WindowBiasSoftmaxIsFused(scores) || bias.scalar_type() != at::kFloat) {
    auto grouped = scores.view({bw / groups, groups, heads, n, n});
    if (in_place) return at::softmax(grouped.add_(bias.unsqueeze(0)), -1).view({bw, heads, n, n});
    // TRAP: ATen's bf16 softmax over these 49-wide rows converts element by element, 5x
    // slower than fp32: low type + fp32 bias is fp32, softmax, then back.
    return (grouped + bias.unsqueeze(0)).softmax(-1).to(scores.scalar_type())
        .view({bw, heads, n, n});
  }
  const at::Tensor b = bias.contiguous();
  const float* b_base = b.data_ptr<float>();
  const int64_t rows = bw * heads * n, bias_rows = groups * heads * n;
  const int in_n = static_cast<int>(n);
  // About 0.1 us per 49-wide row: chunks of 1024 rows.
  constexpr int64_t kGrain = 1024;
  if (scores.scalar_type() == at::kFloat) {
    at::Tensor out = in_place ? scores : scores.clone(at::MemoryFormat::Contiguous);
    float* o = out.data_ptr<float>();
    at::parallel_for(0, rows, kGrain, [&](int64_t begin, int64_t end) {
      internal::BiasSoftmaxRowsFloatAvx512(o, b_base, begin, end - begin, in_n, bias_rows);
    });
    return out;
  }
  const at::Tensor in = scores.contiguous();
  at::Tensor out = at::empty_like(in);
  const auto* s = reinterpret_cast<const uint16_t*>(in.data_ptr<at::BFloat16>());
  auto* o = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
  at::parallel_for(0, rows, kGrain, [&](int64_t begin, int64_t end) {
    internal::BiasSoftmaxRowsBf16Avx512(s, b_base, o, begin, end - begin, in_n, bias_rows);
  });
  return out;
}

}  // namespace

at::Tensor WindowBiasSoftmax(const at::Tensor& scores, const at::Tensor& bias, bool fused) {
  return BiasSoftmax(scores, bias, fused, /*in_place=*/false);
}

at::Tensor FusedWindowAttention(const at::Tensor& qkv, const at::Tensor& bias, int heads,
                                double scale) {
  // Named in profiles (LibTorch's profiler lists it beside the aten ops).
  RECORD_FUNCTION("sm4depth::fused_window_attention", std::vector<c10::IValue>());
#ifndef SM4DEPTH_HAVE_SGEMM
  return AtenWindowAttention(qkv, bias, heads, scale);
#else
  if (!qkv.device().is_cpu() || qkv.scalar_type() != at::kFloat) {
    return AtenWindowAttention(qkv, bias, heads, scale);
  }
  TORCH_CHECK(qkv.dim() == 3 && qkv.is_contiguous(), "qkv must be contiguous (Bw, N, 3C)");
  const at::Tensor b = bias.contiguous();
  const int64_t bw = qkv.size(0), n = qkv.size(1), c3 = qkv.size(2), c = c3 / 3;
  const int64_t hd = c / heads, groups = b.size(0);
  TORCH_CHECK(bw % groups == 0 && b.size(1) == heads && b.size(2) == n && b.size(3) == n,
              "bias must be (G, heads, N, N)");
  const float* q_base = qkv.data_ptr<float>();
  const int in = static_cast<int>(n), ihd = static_cast<int>(hd), ld_qkv = static_cast<int>(c3),
            ld_out = static_cast<int>(c);
  const float alpha = static_cast<float>(scale), one = 1.0f, zero = 0.0f;
  // 1. Scores: one small GEMM per (window, head), straight from the qkv layout.
  at::Tensor attn = at::empty({bw, heads, n, n}, qkv.options());
  float* attn_base = attn.data_ptr<float>();
  at::parallel_for(0, bw * heads, 16, [&](int64_t begin, int64_t end) {
    for (int64_t job = begin; job < end; ++job) {
      const int64_t w = job / heads, h = job % heads;
      const float* q = q_base + w * n * c3 + h * hd;
      // Row-major S = scale * Q K^T (column-major: S^T = K Q^T).
      sgemm_("T", "N", &in, &in, &ihd, &alpha, q + c, &ld_qkv, q, &ld_qkv, &zero,
             attn_base + job * n * n, &in);
    }
  });
  // 2. Bias (and shift mask), softmax, in place: vectorised (a scalar exp here cost more than
  //    all the products together), one pass on AVX-512 (WindowBiasSoftmax).
  attn = BiasSoftmax(attn, b, /*fused=*/true, /*in_place=*/true);
  const float* p_base = attn.data_ptr<float>();
  // 3. Output: O = P V per (window, head), written at its head's columns.
  at::Tensor out = at::empty({bw, n, c}, qkv.options());
  float* out_base = out.data_ptr<float>();
  at::parallel_for(0, bw * heads, 16, [&](int64_t begin, int64_t end) {
    for (int64_t job = begin; job < end; ++job) {
      const int64_t w = job / heads, h = job % heads;
      const float* v = q_base + w * n * c3 + 2 * c + h * hd;
      // Row-major O = P V (column-major: O^T = V^T P^T).
      sgemm_("N", "N", &ihd, &in, &in, &one, v, &ld_qkv, p_base + job * n * n, &in, &zero,
             out_base + w * n * c + h * hd, &ld_out);
    }
  });
  return out;
#endif
}

}  // namespace sm4depth
