// Window attention for the Swin blocks: softmax(scale * q k^T + bias) v for every window and
// head, with one small BLAS GEMM per (window, head) run in parallel and ATen's vectorised
// softmax between them. at::bmm on CPU loops over the batch calling BLAS once per matrix
// through select() on the whole batch; on the base07 network that loop alone took about a
// second per frame.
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

// Whether FusedWindowAttention runs on the CPU BLAS (else it falls back to ATen ops).
bool FusedWindowAttentionUsesBlas();

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_WINDOW_ATTENTION_KERNEL_H_
