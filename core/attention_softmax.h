// The window attention's bias add and softmax as one pass over each row of scores, on
// AVX-512 with SLEEF's vector exp (Debian's libsleef, the library ATen's own vectorised
// softmax calls). ATen's ops take three passes and two full-size temporaries for the same
// thing (add, softmax, and in bf16 the conversion back): 47 ms of a 0.6 s bf16 frame here.
// Raw rows only; the tensor-level entry is WindowBiasSoftmax (window_attention_kernel.h).
#ifndef SM4DEPTH_CORE_ATTENTION_SOFTMAX_H_
#define SM4DEPTH_CORE_ATTENTION_SOFTMAX_H_

#include <cstdint>

namespace sm4depth {
namespace internal {

// Whether this CPU and OS run the AVX-512 rows (AVX512F, BW and VL); checked once.
bool CpuRunsAvx512Softmax();

// Whether rows of n fit the kernel (n <= 256: windows up to 16 x 16).
bool BiasSoftmaxRowsAvx512Fits(int n);

// Rows [first_row, first_row + rows) of n each: out[r] = softmax(scores[r] + bias[r % bias_rows])
// in fp32, written as bf16 (round to nearest even, as c10::BFloat16). bf16 as raw uint16.
void BiasSoftmaxRowsBf16Avx512(const uint16_t* scores, const float* bias, uint16_t* out,
                               int64_t first_row, int64_t rows, int n, int64_t bias_rows);

// The same in fp32, in place.
void BiasSoftmaxRowsFloatAvx512(float* scores, const float* bias, int64_t first_row,
                                int64_t rows, int n, int64_t bias_rows);

}  // namespace internal
}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_ATTENTION_SOFTMAX_H_
