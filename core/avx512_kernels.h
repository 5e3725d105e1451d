// Row kernels on AVX-512 for the passes ATen makes in several steps (each one measured here,
// LibTorch 1.13's CPU kernels, 2 threads):
// - the window attention's bias add and softmax, in fp32 (in place) or from bf16 scores to bf16
//   probabilities, with SLEEF's vector exp (Debian's libsleef, the library ATen's own
//   vectorised softmax calls): ATen's add, softmax and conversion took 38 ms of a bf16 frame,
//   this 17 ms;
// - the depth head's softmax over the bins and its expectation over the bin centres, per pixel
//   (ATen: a softmax written out in fp32, 61 MB at the final scale, then a batched product
//   reading it back: 17.8 ms of a bf16 frame);
// - LayerNorm of fp32 rows written straight as bf16 (the input of the next bf16 linear):
//   ATen's fp32 LayerNorm and the conversion after it are two passes and a full-size temporary.
// Raw rows only; the tensor-level entries are WindowBiasSoftmax (window_attention_kernel.h),
// PredictHead (hsc_decoder.h) and LayerNormToLow (reduced_precision.h), which fall back to
// ATen's ops elsewhere.
#ifndef SM4DEPTH_CORE_AVX512_KERNELS_H_
#define SM4DEPTH_CORE_AVX512_KERNELS_H_

#include <cstdint>

namespace sm4depth {
namespace internal {

// Whether this build has the kernels and this CPU and OS run them (AVX512F, BW and VL);
// checked once.
bool CpuRunsAvx512Kernels();

// Whether softmax rows of n fit the kernel (n <= 256: windows up to 16 x 16).
bool BiasSoftmaxRowsAvx512Fits(int n);

// Rows [first_row, first_row + rows) of n each: out[r] = softmax(scores[r] + bias[r % bias_rows])
// in fp32, written as bf16 (round to nearest even, as c10::BFloat16). bf16 as raw uint16.
void BiasSoftmaxRowsBf16Avx512(const uint16_t* scores, const float* bias, uint16_t* out,
                               int64_t first_row, int64_t rows, int n, int64_t bias_rows);

// The same in fp32, in place.
void BiasSoftmaxRowsFloatAvx512(float* scores, const float* bias, int64_t first_row,
                                int64_t rows, int n, int64_t bias_rows);

// The bins' expectation: rows [first_row, first_row + rows) of n logits each (n fits as for
// the softmax): out[r] = sum_i softmax(logits[r])_i * centers[r / rows_per_item][i], in fp32.
void SoftmaxDotRowsBf16Avx512(const uint16_t* logits, const float* centers, float* out,
                              int64_t first_row, int64_t rows, int n, int64_t rows_per_item);
void SoftmaxDotRowsFloatAvx512(const float* logits, const float* centers, float* out,
                               int64_t first_row, int64_t rows, int n, int64_t rows_per_item);

// Rows [first_row, first_row + rows) of c each: LayerNorm over the row (biased variance, eps
// inside the square root, as torch.nn.LayerNorm) with gamma and beta, written as bf16.
void LayerNormRowsBf16Avx512(const float* x, const float* gamma, const float* beta, uint16_t* out,
                             int64_t first_row, int64_t rows, int c, float eps);

}  // namespace internal
}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_AVX512_KERNELS_H_
