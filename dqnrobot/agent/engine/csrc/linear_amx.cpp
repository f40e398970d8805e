// The network's two fully connected layers on AMX: the three matrix products of their forward and
// backward (loaded with fast_path.cpp by dqnrobot/agent/engine/kernels.py, used by the update by hand, engine/cpu.py):
//
//   linear_fwd(x (M, K), W (N, K), bias (N,)) -> (M, N)  the bits of torch.addmm(bias, x, W.t())
//   mm_tn(g (M, N), h (M, K))                 -> (N, K)  the bits of g.t().mm(h)  (weight gradient)
//   mm_nn(g (M, N), W (N, K))                 -> (M, K)  the bits of g.mm(W)      (input gradient)
//
// all bf16. Why: ATen runs each as a oneDNN matmul (brg_matmul:avx10_1_512_amx) whose per-call
// setup, not its arithmetic, is most of the time for these sizes: 21-44 us a call against 2-19 us
// here at batch 32 (docs/choices/speed.md).
//
// Same bits: bf16 x bf16 products are exact in fp32, so only the order and grouping of the fp32
// sums matters. oneDNN's (found by experiment: dqnrobot bench orders): the fp32 accumulator tiles start at
// zero, the reduction runs in ascending chunks of 32 bf16, one TDPBF16PS per chunk, the last chunk
// zero-padded to 32; linear_fwd then adds float(bias) (ATen's addmm hands oneDNN the bias as the
// "sum" post-op over the bf16 output); one RNE rounding to bf16. Chunks of 16 or 8, descending
// chunks, or the bias as the accumulators' start value each differ in a few elements per thousand
// tests. Tested bit for bit in tests/test_kernels.py (every shape the network uses, batch 1 to 128,
// odd shapes, ReLU-sparse operands).
#include <torch/types.h>  // not torch/extension.h, a third of its compile time: fast_path.cpp binds

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "amx.h"

#ifdef DQNROBOT_AMX
namespace {
using namespace dqnrobot_amx;

template <class T> T* aligned_buf(std::vector<uint8_t>& v, size_t n) {
  v.resize(n * sizeof(T) + 64);
  return (T*)(((uintptr_t)v.data() + 63) & ~(uintptr_t)63);
}

// Bp[nb][kc][p][j] (uint32 = bf16 pair): B[k][n] with k = kc*32 + 2p + e, n = nb*16 + j; zero padded.
// From B stored as (N, K) row-major (B[k][n] = src[n*K + k]).
void pack_B_nk(const uint16_t* src, int64_t N, int64_t K, uint32_t* Bp, int64_t NB, int64_t KC) {
  if (K % 2 == 0) {  // bf16 pairs as uint32: 16x16 transposes of W's (n, pair) blocks
    const uint32_t* s32 = (const uint32_t*)src;
    const int64_t K2 = K / 2;
    for (int64_t nb = 0; nb < NB; ++nb) {
      const int64_t nv = std::min<int64_t>(16, N - nb * 16);
      for (int64_t kc = 0; kc < KC; ++kc) {
        const int64_t qv = std::min<int64_t>(16, K2 - kc * 16);
        const __mmask16 qm = (__mmask16)((1u << qv) - 1);
        __m512i r[16], t[16];
        for (int j = 0; j < 16; ++j)
          r[j] = j < nv ? _mm512_maskz_loadu_epi32(qm, s32 + (nb * 16 + j) * K2 + kc * 16) : _mm512_setzero_si512();
        for (int i = 0; i < 8; ++i) {
          t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
          t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
        }
        for (int i = 0; i < 4; ++i) {
          r[4 * i + 0] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
          r[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
          r[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
          r[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
        }
        uint32_t* d = Bp + (nb * KC + kc) * 256;
        for (int c = 0; c < 4; ++c) {
          const __m512i v = _mm512_shuffle_i32x4(r[c], r[4 + c], 0x88), w = _mm512_shuffle_i32x4(r[c], r[4 + c], 0xDD);
          const __m512i v2 = _mm512_shuffle_i32x4(r[8 + c], r[12 + c], 0x88), w2 = _mm512_shuffle_i32x4(r[8 + c], r[12 + c], 0xDD);
          _mm512_store_si512(d + (c) * 16, _mm512_shuffle_i32x4(v, v2, 0x88));
          _mm512_store_si512(d + (8 + c) * 16, _mm512_shuffle_i32x4(v, v2, 0xDD));
          _mm512_store_si512(d + (4 + c) * 16, _mm512_shuffle_i32x4(w, w2, 0x88));
          _mm512_store_si512(d + (12 + c) * 16, _mm512_shuffle_i32x4(w, w2, 0xDD));
        }
      }
    }
    return;
  }
  for (int64_t nb = 0; nb < NB; ++nb)
    for (int64_t kc = 0; kc < KC; ++kc)
      for (int p = 0; p < 16; ++p)
        for (int j = 0; j < 16; ++j) {
          const int64_t n = nb * 16 + j, k = kc * 32 + 2 * p;
          uint32_t lo = (n < N && k < K) ? src[n * K + k] : 0, hi = (n < N && k + 1 < K) ? src[n * K + k + 1] : 0;
          Bp[((nb * KC + kc) * 16 + p) * 16 + j] = lo | hi << 16;
        }
}

// Same packing from B stored as (K, N) row-major (B[k][n] = src[k*N + n]).
void pack_B_kn(const uint16_t* src, int64_t K, int64_t N, uint32_t* Bp, int64_t NB, int64_t KC) {
  for (int64_t nb = 0; nb < NB; ++nb) {
    const int64_t nv = std::min<int64_t>(16, N - nb * 16);
    const __mmask16 nm = (__mmask16)((1u << nv) - 1);
    for (int64_t kc = 0; kc < KC; ++kc) {
      uint32_t* d = Bp + (nb * KC + kc) * 256;
      for (int p = 0; p < 16; ++p) {
        const int64_t k = kc * 32 + 2 * p;
        __m512i lo = k < K ? _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(nm, src + k * N + nb * 16)) : _mm512_setzero_si512();
        __m512i hi = k + 1 < K ? _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(nm, src + (k + 1) * N + nb * 16)) : _mm512_setzero_si512();
        _mm512_store_si512(d + p * 16, _mm512_or_si512(lo, _mm512_slli_epi32(hi, 16)));
      }
    }
  }
}

// C (M,N) bf16 row-major = A (rows of lda bf16, M x Kp readable, zero beyond K) * B (packed) [+ bias].
// A must have ceil16(M) readable rows of KC*32 elements.
// TR: store the transpose (C^T, row stride M), the bias indexed by the row (m).
template <int MT, int NT, bool TR>
inline void block(const uint16_t* A, int64_t lda, const uint32_t* Bp, int64_t KC, int64_t m0, int64_t nb0,
                  int64_t M, int64_t N, const float* bias, uint16_t* C, float (*scr)[16][16]) {
  _tile_zero(0); if (NT > 1) _tile_zero(1); if (MT > 1) _tile_zero(2); if (MT > 1 && NT > 1) _tile_zero(3);
  const uint16_t* a0 = A + m0 * lda;
  const uint16_t* a1 = a0 + 16 * lda;
  const uint32_t* b0 = Bp + nb0 * KC * 256;
  const uint32_t* b1 = b0 + KC * 256;
  for (int64_t kc = 0; kc < KC; ++kc) {
    _tile_loadd(6, b0 + kc * 256, 64);
    _tile_loadd(4, a0 + kc * 32, lda * 2);
    _tile_dpbf16ps(0, 4, 6);
    if (NT > 1) { _tile_loadd(7, b1 + kc * 256, 64); _tile_dpbf16ps(1, 4, 7); }
    if (MT > 1) {
      _tile_loadd(5, a1 + kc * 32, lda * 2);
      _tile_dpbf16ps(2, 5, 6);
      if (NT > 1) _tile_dpbf16ps(3, 5, 7);
    }
  }
  _tile_stored(0, scr[0], 64); if (NT > 1) _tile_stored(1, scr[1], 64);
  if (MT > 1) _tile_stored(2, scr[2], 64); if (MT > 1 && NT > 1) _tile_stored(3, scr[3], 64);
  for (int mi = 0; mi < MT; ++mi)
    for (int ni = 0; ni < NT; ++ni) {
      const int64_t mm = m0 + mi * 16, n0 = (nb0 + ni) * 16;
      const int rows = (int)std::min<int64_t>(16, M - mm), cols = (int)std::min<int64_t>(16, N - n0);
      const __mmask16 cm = (__mmask16)((1u << cols) - 1);
      if (TR) {
        const __mmask16 rm = (__mmask16)((1u << rows) - 1);
        const __m512 bv = bias ? _mm512_maskz_loadu_ps(rm, bias + mm) : _mm512_setzero_ps();
        const __m512i idx = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0), _mm512_set1_epi32(16));
        const float* s = &scr[mi * 2 + ni][0][0];
        for (int c = 0; c < cols; ++c) {
          __m512 v = _mm512_i32gather_ps(idx, s + c, 4);
          if (bias) v = _mm512_add_ps(v, bv);
          _mm256_mask_storeu_epi16(C + (n0 + c) * M + mm, rm, (__m256i)_mm512_cvtneps_pbh(v));
        }
        continue;
      }
      const __m512 bv = bias ? _mm512_maskz_loadu_ps(cm, bias + n0) : _mm512_setzero_ps();
      const float(*s)[16] = scr[mi * 2 + ni];
      for (int r = 0; r < rows; ++r) {
        __m512 v = _mm512_load_ps(s[r]);
        if (bias) v = _mm512_add_ps(v, bv);
        _mm256_mask_storeu_epi16(C + (mm + r) * N + n0, cm, (__m256i)_mm512_cvtneps_pbh(v));
      }
    }
}

template <bool TR>
void gemm(const uint16_t* A, int64_t lda, const uint32_t* Bp, int64_t M, int64_t N, int64_t KC, const float* bias, uint16_t* C) {
  TileConfig cfg;
  for (int t = 0; t < 8; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }
  _tile_loadconfig(&cfg);
  alignas(64) float scr[4][16][16];
  const int64_t MTn = (M + 15) / 16, NB = (N + 15) / 16;
  for (int64_t nb = 0; nb < NB; nb += 2) {
    const bool n2 = nb + 1 < NB;
    for (int64_t mt = 0; mt < MTn; mt += 2) {
      const bool m2 = mt + 1 < MTn;
      if (m2 && n2) block<2, 2, TR>(A, lda, Bp, KC, mt * 16, nb, M, N, bias, C, scr);
      else if (m2) block<2, 1, TR>(A, lda, Bp, KC, mt * 16, nb, M, N, bias, C, scr);
      else if (n2) block<1, 2, TR>(A, lda, Bp, KC, mt * 16, nb, M, N, bias, C, scr);
      else block<1, 1, TR>(A, lda, Bp, KC, mt * 16, nb, M, N, bias, C, scr);
    }
  }
  _tile_release();
}

// A row-major (M, K) with row stride lda: direct when tiles can read it as is, else a zero-padded copy.
const uint16_t* prep_A(const uint16_t* src, int64_t M, int64_t K, int64_t KC, std::vector<uint8_t>& buf, int64_t& lda) {
  if (M % 16 == 0 && K % 32 == 0) { lda = K; return src; }
  const int64_t Mp = (M + 15) / 16 * 16, Kp = KC * 32;
  uint16_t* d = aligned_buf<uint16_t>(buf, Mp * Kp);
  for (int64_t m = 0; m < Mp; ++m)
    for (int64_t k = 0; k < Kp; k += 32) {
      const int64_t kv = m < M ? std::max<int64_t>(0, std::min<int64_t>(32, K - k)) : 0;
      const __mmask32 km = kv >= 32 ? ~(__mmask32)0 : (__mmask32)((1u << kv) - 1);
      _mm512_store_si512(d + m * Kp + k, kv ? _mm512_maskz_loadu_epi16(km, src + m * K + k) : _mm512_setzero_si512());
    }
  lda = Kp;
  return d;
}

void check_bf16_2d(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == torch::kBFloat16 && t.dim() == 2, name, " must be a 2-D bf16 CPU tensor");
}
thread_local std::vector<uint8_t> bufA, bufB;
// linear_fwd computes y^T = W x^T (W's rows are then tile loads as they are, only x is packed) up
// to this batch size: faster there, slower at 128 (measured).
constexpr int64_t kSwapMaxM = 64;
}  // namespace
#endif

torch::Tensor linear_fwd(torch::Tensor x, torch::Tensor W, torch::Tensor bias) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  check_bf16_2d(x, "x"); check_bf16_2d(W, "W");
  const int64_t M = x.size(0), K = x.size(1), N = W.size(0);
  TORCH_CHECK(W.size(1) == K, "W must be (N, K) with K = x.size(1)");
  TORCH_CHECK(bias.device().is_cpu() && bias.scalar_type() == torch::kBFloat16 && bias.dim() == 1 && bias.size(0) == N, "bias must be bf16 (N,)");
  x = x.contiguous(); W = W.contiguous(); bias = bias.contiguous();
  auto y = torch::empty({M, N}, x.options());
  if (M == 0 || N == 0) return y;
  const int64_t KC = (K + 31) / 32, NB = (N + 15) / 16;
  alignas(64) float bstack[256];
  std::vector<float> bheap;
  float* bf = N <= 256 ? bstack : (bheap.resize(N), bheap.data());
  const uint16_t* bp = (const uint16_t*)bias.data_ptr();
  for (int64_t n = 0; n < N; ++n) { uint32_t u = (uint32_t)bp[n] << 16; std::memcpy(bf + n, &u, 4); }
  if (K == 0) {  // y = bias
    for (int64_t m = 0; m < M; ++m) std::memcpy((uint16_t*)y.data_ptr() + m * N, bp, N * 2);
    return y;
  }
  if (N % 16 == 0 && K % 32 == 0 && M <= kSwapMaxM) {
    // small M: y^T = W x^T, so W's rows are read by tile loads as they are and only x is packed
    const int64_t MB = (M + 15) / 16;
    uint32_t* Bp = aligned_buf<uint32_t>(bufB, MB * KC * 256);
    pack_B_nk((const uint16_t*)x.data_ptr(), M, K, Bp, MB, KC);
    gemm<true>((const uint16_t*)W.data_ptr(), K, Bp, N, M, KC, bf, (uint16_t*)y.data_ptr());
    return y;
  }
  uint32_t* Bp = aligned_buf<uint32_t>(bufB, NB * KC * 256);
  pack_B_nk((const uint16_t*)W.data_ptr(), N, K, Bp, NB, KC);
  int64_t lda;
  const uint16_t* A = prep_A((const uint16_t*)x.data_ptr(), M, K, KC, bufA, lda);
  gemm<false>(A, lda, Bp, M, N, KC, bf, (uint16_t*)y.data_ptr());
  return y;
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

// g (M,N), h (M,K) -> g^T h (N,K); reduction over M.
torch::Tensor mm_tn(torch::Tensor g, torch::Tensor h) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  check_bf16_2d(g, "g"); check_bf16_2d(h, "h");
  const int64_t R = g.size(0), Mo = g.size(1), No = h.size(1);
  TORCH_CHECK(h.size(0) == R, "g and h must have the same number of rows");
  g = g.contiguous(); h = h.contiguous();
  auto out = torch::empty({Mo, No}, g.options());
  if (Mo == 0 || No == 0) return out;
  if (R == 0) { out.zero_(); return out; }
  const int64_t KC = (R + 31) / 32, NB = (No + 15) / 16, Mp = (Mo + 15) / 16 * 16, Kp = KC * 32;
  // A = g^T, zero padded to (Mp, Kp)
  uint16_t* A = aligned_buf<uint16_t>(bufA, Mp * Kp);
  std::memset(A, 0, Mp * Kp * 2);
  const uint16_t* gp = (const uint16_t*)g.data_ptr();
  for (int64_t r = 0; r < R; ++r)
    for (int64_t i = 0; i < Mo; ++i) A[i * Kp + r] = gp[r * Mo + i];
  uint32_t* Bp = aligned_buf<uint32_t>(bufB, NB * KC * 256);
  pack_B_kn((const uint16_t*)h.data_ptr(), R, No, Bp, NB, KC);
  gemm<false>(A, Kp, Bp, Mo, No, KC, nullptr, (uint16_t*)out.data_ptr());
  return out;
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

// g (M,N), W (N,K) -> g W (M,K); reduction over N.
torch::Tensor mm_nn(torch::Tensor g, torch::Tensor W) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  check_bf16_2d(g, "g"); check_bf16_2d(W, "W");
  const int64_t M = g.size(0), R = g.size(1), No = W.size(1);
  TORCH_CHECK(W.size(0) == R, "W must be (N, K) with N = g.size(1)");
  g = g.contiguous(); W = W.contiguous();
  auto out = torch::empty({M, No}, g.options());
  if (M == 0 || No == 0) return out;
  if (R == 0) { out.zero_(); return out; }
  const int64_t KC = (R + 31) / 32, NB = (No + 15) / 16;
  uint32_t* Bp = aligned_buf<uint32_t>(bufB, NB * KC * 256);
  pack_B_kn((const uint16_t*)W.data_ptr(), R, No, Bp, NB, KC);
  int64_t lda;
  const uint16_t* A = prep_A((const uint16_t*)g.data_ptr(), M, R, KC, bufA, lda);
  gemm<false>(A, lda, Bp, M, No, KC, nullptr, (uint16_t*)out.data_ptr());
  return out;
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}
