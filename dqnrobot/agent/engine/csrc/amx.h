// What the AMX kernels share (first_layer_amx.cpp, second_conv_amx.cpp): the tile configuration,
// the OS permission for the tile state, bf16 helpers and the fused 2x2 max-pool + ReLU + argmax of
// 32 channels that both layers' forwards end with (the bits and argmax bytes of pool_relu_fwd in
// fast_path.cpp). Defines DQNROBOT_AMX where the compiler targets AMX-BF16 (-march=native on such
// a CPU); elsewhere the kernels compile to stubs that say so.
#pragma once

#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#define DQNROBOT_AMX 1
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstring>

namespace dqnrobot_amx {

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

// Linux hands out the AMX tile state only on request, once per process.
inline bool tile_permission() {
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0;
  return ok;
}

inline float bf16_to_float(uint16_t v) {
  uint32_t u = (uint32_t)v << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

inline __m512 widen(__m256i v) { return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(v), 16)); }

// One pooled position, 32 channels, by pool_relu_fwd's float rules, NaNs included (a NaN wins the
// window and takes no gradient). s[k][h]: the 16 fp32 sums of window element k = dy * 2 + dx,
// channels h * 16 .. h * 16 + 15.
inline void pool32_floats(const float* const s[4][2], __m512 bias0, __m512 bias1, uint16_t* out, uint8_t* arg) {
  for (int half = 0; half < 2; ++half) {
    const __m512 bias = half ? bias1 : bias0;
    __m512 f[4];
    __m256i h[4];
    for (int k = 0; k < 4; ++k) {
      h[k] = (__m256i)_mm512_cvtneps_pbh(_mm512_add_ps(_mm512_load_ps(s[k][half]), bias));
      f[k] = widen(h[k]);
    }
    __m512 m = f[0];
    __m256i mh = h[0];
    __m128i which = _mm_setzero_si128();
    for (int k = 1; k < 4; ++k) {
      __mmask16 g = _mm512_cmp_ps_mask(f[k], m, _CMP_GT_OQ) | _mm512_cmp_ps_mask(f[k], f[k], _CMP_UNORD_Q);
      m = _mm512_mask_mov_ps(m, g, f[k]);
      mh = _mm256_mask_mov_epi16(mh, g, h[k]);
      which = _mm_mask_mov_epi8(which, g, _mm_set1_epi8(k));
    }
    __mmask16 pos = _mm512_cmp_ps_mask(m, _mm512_setzero_ps(), _CMP_GT_OQ);
    __mmask16 keep = pos | _mm512_cmp_ps_mask(m, m, _CMP_UNORD_Q);
    _mm256_storeu_si256((__m256i*)(out + half * 16), _mm256_maskz_mov_epi16(keep, mh));
    if (arg) _mm_storeu_si128((__m128i*)(arg + half * 16), _mm_mask_mov_epi8(_mm_set1_epi8(4), pos, which));
  }
}

// The same result, faster: bf16 bit patterns compared as signed int16 order every value > 0 as
// floats do (+inf included) and put every value <= 0 (-0 too) below +0, where the ReLU cuts it,
// so without NaNs the order among the cut values never matters. A window with a NaN sum is
// handed to pool32_floats.
inline void pool32(const float* const s[4][2], __m512 bias0, __m512 bias1, uint16_t* out, uint8_t* arg) {
  __m512i h[4];
  for (int k = 0; k < 4; ++k)
    h[k] = (__m512i)_mm512_cvtne2ps_pbh(_mm512_add_ps(_mm512_load_ps(s[k][1]), bias1),
                                        _mm512_add_ps(_mm512_load_ps(s[k][0]), bias0));
  const __m512i absmask = _mm512_set1_epi16(0x7fff), inf = _mm512_set1_epi16(0x7f80);
  const __mmask32 nan = _mm512_cmpgt_epi16_mask(_mm512_and_si512(h[0], absmask), inf) |
                        _mm512_cmpgt_epi16_mask(_mm512_and_si512(h[1], absmask), inf) |
                        _mm512_cmpgt_epi16_mask(_mm512_and_si512(h[2], absmask), inf) |
                        _mm512_cmpgt_epi16_mask(_mm512_and_si512(h[3], absmask), inf);
  if (__builtin_expect(nan != 0, 0)) {
    pool32_floats(s, bias0, bias1, out, arg);
    return;
  }
  __m512i m = h[0];
  __m256i which = _mm256_setzero_si256();
  for (int k = 1; k < 4; ++k) {  // strictly greater: the first of equal maxima wins, as in ATen
    __mmask32 g = _mm512_cmpgt_epi16_mask(h[k], m);
    m = _mm512_max_epi16(m, h[k]);
    which = _mm256_mask_mov_epi8(which, g, _mm256_set1_epi8(k));
  }
  __mmask32 pos = _mm512_cmpgt_epi16_mask(m, _mm512_setzero_si512());
  _mm512_storeu_si512((__m512i*)out, _mm512_maskz_mov_epi16(pos, m));
  if (arg) _mm256_storeu_si256((__m256i*)arg, _mm256_mask_mov_epi8(_mm256_set1_epi8(4), pos, which));
}

}  // namespace dqnrobot_amx
#endif
