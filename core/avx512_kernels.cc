// The AVX-512 row kernels of avx512_kernels.h (this file alone is compiled with -mavx512f
// -mavx512bw -mavx512vl; callers check the CPU first: CpuRunsAvx512Kernels). TRAP: keep this
// file free of the standard library and of any inline function that other files also
// instantiate: the linker would keep one copy of it, possibly this file's AVX-512 one, and run
// it on CPUs without AVX-512.
#include <immintrin.h>
#include <sleef.h>

#include <cstdint>

#include "avx512_kernels.h"

namespace sm4depth {
namespace internal {
namespace {

// bf16 -> fp32 is exact: the bf16 bits are the float's upper half.
inline __m512 LoadBf16(const uint16_t* p, __mmask16 m) {
  const __m256i h = _mm256_maskz_loadu_epi16(m, p);
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}

// fp32 -> bf16 rounded to nearest even, NaN kept a quiet NaN: c10::BFloat16's rounding, so
// the result is what ATen's .to(kBFloat16) of the same float gives.
inline void StoreBf16(uint16_t* p, __m512 v, __mmask16 m) {
  const __m512i u = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1));
  __m512i r = _mm512_add_epi32(u, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
  r = _mm512_srli_epi32(r, 16);
  const __mmask16 nan = _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q);
  r = _mm512_mask_mov_epi32(r, nan, _mm512_set1_epi32(0x7fc0));
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(r));
}

inline __mmask16 TailMask(int left) {
  return left >= 16 ? static_cast<__mmask16>(0xffff)
                    : static_cast<__mmask16>((1u << left) - 1u);
}

// One row: x = scores + bias in the row's 16-wide chunks (at most kMaxChunks), softmax.
constexpr int kMaxChunks = 16;  // rows of up to 256 (windows up to 16 x 16)

template <typename Load, typename Store>
inline void SoftmaxRow(int n, const float* bias, Load load, Store store) {
  __m512 x[kMaxChunks];
  const int chunks = (n + 15) / 16;
  __m512 vmax = _mm512_set1_ps(-__builtin_inff());
  for (int k = 0; k < chunks; ++k) {
    const __mmask16 m = TailMask(n - 16 * k);
    x[k] = _mm512_add_ps(load(k, m), _mm512_maskz_loadu_ps(m, bias + 16 * k));
    vmax = _mm512_mask_max_ps(vmax, m, vmax, x[k]);
  }
  const __m512 max = _mm512_set1_ps(_mm512_reduce_max_ps(vmax));
  __m512 vsum = _mm512_setzero_ps();
  for (int k = 0; k < chunks; ++k) {
    const __mmask16 m = TailMask(n - 16 * k);
    x[k] = Sleef_expf16_u10avx512f(_mm512_sub_ps(x[k], max));
    vsum = _mm512_mask_add_ps(vsum, m, vsum, x[k]);
  }
  const __m512 scale = _mm512_set1_ps(1.0f / _mm512_reduce_add_ps(vsum));
  for (int k = 0; k < chunks; ++k) store(k, TailMask(n - 16 * k), _mm512_mul_ps(x[k], scale));
}

}  // namespace

bool BiasSoftmaxRowsAvx512Fits(int n) { return n > 0 && n <= 16 * kMaxChunks; }

void BiasSoftmaxRowsBf16Avx512(const uint16_t* scores, const float* bias, uint16_t* out,
                               int64_t first_row, int64_t rows, int n, int64_t bias_rows) {
  for (int64_t r = first_row; r < first_row + rows; ++r) {
    const uint16_t* in = scores + r * n;
    uint16_t* o = out + r * n;
    SoftmaxRow(
        n, bias + (r % bias_rows) * n,
        [in](int k, __mmask16 m) { return LoadBf16(in + 16 * k, m); },
        [o](int k, __mmask16 m, __m512 v) { StoreBf16(o + 16 * k, v, m); });
  }
}

void BiasSoftmaxRowsFloatAvx512(float* scores, const float* bias, int64_t first_row,
                                int64_t rows, int n, int64_t bias_rows) {
  for (int64_t r = first_row; r < first_row + rows; ++r) {
    float* row = scores + r * n;
    SoftmaxRow(
        n, bias + (r % bias_rows) * n,
        [row](int k, __mmask16 m) { return _mm512_maskz_loadu_ps(m, row + 16 * k); },
        [row](int k, __mmask16 m, __m512 v) { _mm512_mask_storeu_ps(row + 16 * k, m, v); });
  }
}

namespace {

// sum_i softmax(x)_i * c_i over one row of n (at most kMaxChunks * 16).
template <typename Load>
inline float SoftmaxDotRow(int n, const float* centers, Load load) {
  __m512 x[kMaxChunks];
  const int chunks = (n + 15) / 16;
  __m512 vmax = _mm512_set1_ps(-__builtin_inff());
  for (int k = 0; k < chunks; ++k) {
    x[k] = load(k, TailMask(n - 16 * k));
    vmax = _mm512_mask_max_ps(vmax, TailMask(n - 16 * k), vmax, x[k]);
  }
  const __m512 max = _mm512_set1_ps(_mm512_reduce_max_ps(vmax));
  __m512 vsum = _mm512_setzero_ps(), vdot = _mm512_setzero_ps();
  for (int k = 0; k < chunks; ++k) {
    const __mmask16 m = TailMask(n - 16 * k);
    const __m512 e = _mm512_maskz_mov_ps(m, Sleef_expf16_u10avx512f(_mm512_sub_ps(x[k], max)));
    vsum = _mm512_add_ps(vsum, e);
    vdot = _mm512_fmadd_ps(e, _mm512_maskz_loadu_ps(m, centers + 16 * k), vdot);
  }
  return _mm512_reduce_add_ps(vdot) / _mm512_reduce_add_ps(vsum);
}

}  // namespace

void SoftmaxDotRowsBf16Avx512(const uint16_t* logits, const float* centers, float* out,
                              int64_t first_row, int64_t rows, int n, int64_t rows_per_item) {
  for (int64_t r = first_row; r < first_row + rows; ++r) {
    const uint16_t* in = logits + r * n;
    out[r] = SoftmaxDotRow(n, centers + (r / rows_per_item) * n,
                           [in](int k, __mmask16 m) { return LoadBf16(in + 16 * k, m); });
  }
}

void SoftmaxDotRowsFloatAvx512(const float* logits, const float* centers, float* out,
                               int64_t first_row, int64_t rows, int n, int64_t rows_per_item) {
  for (int64_t r = first_row; r < first_row + rows; ++r) {
    const float* in = logits + r * n;
    out[r] = SoftmaxDotRow(n, centers + (r / rows_per_item) * n, [in](int k, __mmask16 m) {
      return _mm512_maskz_loadu_ps(m, in + 16 * k);
    });
  }
}

void LayerNormRowsBf16Avx512(const float* x, const float* gamma, const float* beta, uint16_t* out,
                             int64_t first_row, int64_t rows, int c, float eps) {
  const float inv_c = 1.0f / static_cast<float>(c);
  for (int64_t r = first_row; r < first_row + rows; ++r) {
    const float* in = x + r * c;
    uint16_t* o = out + r * c;
    // Two passes over the row (it stays in L1): the mean, then the variance around it.
    __m512 vsum = _mm512_setzero_ps();
    for (int k = 0; k < c; k += 16) {
      vsum = _mm512_add_ps(vsum, _mm512_maskz_loadu_ps(TailMask(c - k), in + k));
    }
    const float mean = _mm512_reduce_add_ps(vsum) * inv_c;
    const __m512 vmean = _mm512_set1_ps(mean);
    __m512 vsq = _mm512_setzero_ps();
    for (int k = 0; k < c; k += 16) {
      const __mmask16 m = TailMask(c - k);
      const __m512 d = _mm512_maskz_sub_ps(m, _mm512_maskz_loadu_ps(m, in + k), vmean);
      vsq = _mm512_fmadd_ps(d, d, vsq);
    }
    const float rstd = 1.0f / __builtin_sqrtf(_mm512_reduce_add_ps(vsq) * inv_c + eps);
    // ATen's form: (x * rstd + (-rstd * mean)) * gamma + beta.
    const __m512 scale = _mm512_set1_ps(rstd), shift = _mm512_set1_ps(-rstd * mean);
    for (int k = 0; k < c; k += 16) {
      const __mmask16 m = TailMask(c - k);
      const __m512 y = _mm512_fmadd_ps(
          _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, in + k), scale, shift),
          _mm512_maskz_loadu_ps(m, gamma + k), _mm512_maskz_loadu_ps(m, beta + k));
      StoreBf16(o + k, y, m);
    }
  }
}

}  // namespace internal
}  // namespace sm4depth
