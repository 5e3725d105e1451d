// Window attention for the Swin blocks: softmax(scale * q k^T + bias) v for every window and
// head, with one small BLAS GEMM per (window, head) run in parallel and the bias and softmax
// in one vectorised pass between them (WindowBiasSoftmax). at::bmm on CPU loops over the
// batch calling BLAS once per matrix through select() on the whole batch; on the base07
// network that loop alone took about a second per frame.
#ifndef SM4DEPTH_CORE_WINDOW_ATTENTION_KERNEL_H_
#define SM4DEPTH_CORE_WINDOW_ATTENTION_KERNEL_H_

#include <ATen/core/Tensor.h>

namespace sm4depth {

// qkv: (Bw, N, 3C) float32 contiguous, as the qkv linear makes it ([3][heads][head_dim] per
// token). bias: (G, heads, N, N) float32 contiguous with Bw % G == 0; window w uses
// bias[w % G]. Returns (Bw, N, C), heads concatenated per token. bf16/fp16 qkv (reduced
// precision) runs both products in that type and the softmax in fp32, and returns that type.
at::Tensor FusedWindowAttention(const at::Tensor& qkv, const at::Tensor& bias, int heads,
                                double scale);

// softmax(scores + bias[w % G]) over the last dimension, for scores (Bw, heads, N, N) in fp32 or
// any low type and bias (G, heads, N, N) fp32; the softmax in fp32, the result in scores' type.
// fused: one pass per row on AVX-512 where WindowBiasSoftmaxIsFused (else, or with fused =
// false, ATen's add, softmax and conversion). The two agree to an ulp or so of exp (fp32) and
// to one unit of the last bf16 place (bf16): tests/avx512_kernels_test.cc.
at::Tensor WindowBiasSoftmax(const at::Tensor& scores, const at::Tensor& bias, bool fused = true);
bool WindowBiasSoftmaxIsFused(const at::Tensor& scores);

// Whether FusedWindowAttention runs on the CPU BLAS (else it falls back to ATen ops).
bool FusedWindowAttentionUsesBlas();

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_WINDOW_ATTENTION_KERNEL_H_
