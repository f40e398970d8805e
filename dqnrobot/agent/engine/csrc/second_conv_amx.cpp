// The network's second convolution (with its pool and ReLU) and its gradients (conv 32@8x8 over 32 channels, 11 x 21
// -> 4 x 14) on AMX (loaded with fast_path.cpp by dqnrobot/agent/engine/kernels.py):
//
//   second_layer_fwd(x bf16 (B, 32, 11, 21), weight, bias, want_argmax)
//     = pool_relu_fwd(conv2d(x, weight, bias)), the same bits (pooled bf16 (B, 32, 2, 7) + argmax);
//   second_conv_input_grad(grad_out bf16 (B, 32, 4, 14), weight bf16 (32, 32, 8, 8))
//     -> grad_in bf16 (B, 32, 11, 21) channels-last, the bits of
//        aten::convolution_backward(..., output_mask = [True, False, False])[0], which oneDNN runs
//        as brg_conv_bwd:avx10_1_512_amx+brg_conv_fwd:avx10_1_512_amx (backward_data);
//   second_conv_weight_grad(x bf16 (B, 32, 11, 21), grad_out) -> (grad_weight bf16 (32, 32, 8, 8)
//        channels-last, grad_bias bf16 (32,)), the bits of output_mask = [False, True, True]
//        (brgconv_bwd_w:avx10_1_512_amx); see the comment above its code.
//
// Why: oneDNN takes ~0.7-0.9 ms for each at B = 32, the largest items of an update after the
// first layer's kernels (docs/choices/speed.md); these kernels ~0.23 and ~0.3 ms.
//
// Same bits: oneDNN computes the data gradient as a forward convolution of the 7-padded dY with
// the flipped kernel. bf16 x bf16 products are exact in fp32, so only the fp32 summation order
// matters: taps (ky, kx) both descending, ky outer, all 32 output channels of a tap in one tile op
// (K = 32, in ascending order), then one rounding to bf16. Taps whose dY rows are all padding may
// be skipped (adding zeros changes no bit). Other orders, or two ops of 16 channels, differ in
// 1e-5 to 1.5e-4 of the values (measured).
//
// Layout: dX flattened over (iy, ix): q = iy * 21 + ix, 231 outputs = 15 tiles of 16 rows (the
// last has 7 real rows). dY zero-padded by 7 and flattened with row width 21 (= 14 + 7: the right
// padding of a row is the left padding of the next), so for tap (ky, kx) the A rows of outputs
// q0 .. q0 + 15 are 16 consecutive positions, q0 + (7 - ky) * 21 + (7 - kx): one tile load, no
// im2col. Five images share each weight tile (B, from L2): accumulators tmm0..4, A in tmm5/6, B in
// tmm7; one 16-channel half of dX at a time.
#include <torch/types.h>  // not torch/extension.h, a third of its compile time: fast_path.cpp binds

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "amx.h"

#ifdef DQNROBOT_AMX
namespace {
using namespace dqnrobot_amx;
constexpr int C = 32, K = 8, OH = 4, OW = 14, IH = 11, IW = 21;
constexpr int QN = IH * IW, NT = (QN + 15) / 16;  // 231 outputs, 15 tiles
constexpr int PBASE = 128, PSLOTS = 128;          // padded positions [128, 256) are kept
constexpr int GROUP = 5;                          // images sharing a weight tile

// B tiles: Wt[ky][kx][half][kp][n][e] = W[oc = 2 kp + e][ic = half * 16 + n][ky][kx], from the
// channels-last weight (oc, ky, kx, ic).
void pack_weights(const uint16_t* wcl, uint16_t* Wt) {
  alignas(64) static const uint16_t lo[32] = {0, 32, 1, 33, 2,  34, 3,  35, 4,  36, 5,  37, 6,  38, 7,  39,
                                              8, 40, 9, 41, 10, 42, 11, 43, 12, 44, 13, 45, 14, 46, 15, 47};
  const __m512i ilo = _mm512_load_si512(lo);
  const __m512i ihi = _mm512_add_epi16(ilo, _mm512_set1_epi16(16));
  for (int t = 0; t < K * K; ++t)
    for (int kp = 0; kp < 16; ++kp) {
      __m512i a = _mm512_loadu_si512((const __m512i*)(wcl + ((2 * kp) * K * K + t) * C));
      __m512i b = _mm512_loadu_si512((const __m512i*)(wcl + ((2 * kp + 1) * K * K + t) * C));
      _mm512_store_si512((__m512i*)(Wt + ((t * 2 + 0) * 16 + kp) * 32), _mm512_permutex2var_epi16(a, ilo, b));
      _mm512_store_si512((__m512i*)(Wt + ((t * 2 + 1) * 16 + kp) * 32), _mm512_permutex2var_epi16(a, ihi, b));
    }
}

// For each output tile, the taps that touch a real dY value, in oneDNN's order.
struct TapList {
  int n[NT];
  int16_t a_slot[NT][K * K], tap[NT][K * K];
};

TapList make_taps() {
  TapList L{};
  for (int t = 0; t < NT; ++t) {
    L.n[t] = 0;
    for (int ky = K - 1; ky >= 0; --ky)
      for (int kx = K - 1; kx >= 0; --kx) {
        const int start = t * 16 + (K - 1 - ky) * IW + (K - 1 - kx);
        bool any = false;
        for (int r = 0; r < 16; ++r) {
          const int p = start + r, pr = p / IW, pc = p % IW;
          any |= pr >= K - 1 && pr < K - 1 + OH && pc >= K - 1;
        }
        if (!any) continue;
        TORCH_CHECK(start >= PBASE && start + 16 <= PBASE + PSLOTS, "padding window too small");
        L.a_slot[t][L.n[t]] = start - PBASE;
        L.tap[t][L.n[t]] = ky * K + kx;
        ++L.n[t];
      }
  }
  return L;
}

const TapList& taps() {
  static const TapList L = make_taps();
  return L;
}

inline void fill_slots(const uint16_t* dy, uint16_t (*S)[C]) {
  for (int r = 0; r < OH; ++r) std::memcpy(S[(K - 1 + r) * IW + K - 1 - PBASE], dy + r * OW * C, OW * C * 2);
}

#define DG_STEP(i, a)                              \
  if constexpr (G > i) {                           \
    _tile_loadd(a, S[i] + L.a_slot[t][k] * C, 64); \
    _tile_dpbf16ps(i, a, 7);                       \
  }
#define DG_DO(i, what) \
  if constexpr (G > i) { what(i); }

template <int G>
void run_group(const uint16_t* const* S, const uint16_t* Wt, uint16_t* const* out, float (*scratch)[16][16]) {
  const TapList& L = taps();
  for (int t = 0; t < NT; ++t) {
    const int rows = std::min(16, QN - t * 16);
    for (int h = 0; h < 2; ++h) {
#define ZERO(i) _tile_zero(i)
      DG_DO(0, ZERO) DG_DO(1, ZERO) DG_DO(2, ZERO) DG_DO(3, ZERO) DG_DO(4, ZERO)
#undef ZERO
      const int n = L.n[t];
      for (int k = 0; k < n; ++k) {
        _tile_loadd(7, Wt + (L.tap[t][k] * 2 + h) * 512, 64);
        DG_STEP(0, 6) DG_STEP(1, 5) DG_STEP(2, 6) DG_STEP(3, 5) DG_STEP(4, 6)
      }
#define STORE(i) _tile_stored(i, scratch[i], 64)
      DG_DO(0, STORE) DG_DO(1, STORE) DG_DO(2, STORE) DG_DO(3, STORE) DG_DO(4, STORE)
#undef STORE
      for (int i = 0; i < G; ++i) {
        uint16_t* o = out[i] + t * 16 * C + h * 16;
        for (int r = 0; r < rows; ++r)
          _mm256_storeu_si256((__m256i*)(o + r * C), (__m256i)_mm512_cvtneps_pbh(_mm512_load_ps(scratch[i][r])));
      }
    }
  }
}
#undef DG_STEP
#undef DG_DO

void run(const uint16_t* dy, const uint16_t* Wt, uint16_t* dx, int64_t B) {
  TileConfig cfg;
  for (int i = 0; i < 8; ++i) {
    cfg.rows[i] = 16;
    cfg.colsb[i] = 64;
  }
  _tile_loadconfig(&cfg);
  alignas(64) uint16_t slots[GROUP][PSLOTS][C];
  std::memset(slots, 0, sizeof(slots));
  alignas(64) float scratch[GROUP][16][16];
  for (int64_t b0 = 0; b0 < B; b0 += GROUP) {
    const int g = (int)std::min<int64_t>(GROUP, B - b0);
    const uint16_t* S[GROUP];
    uint16_t* out[GROUP];
    for (int i = 0; i < g; ++i) {
      fill_slots(dy + (b0 + i) * OH * OW * C, slots[i]);
      S[i] = &slots[i][0][0];
      out[i] = dx + (b0 + i) * QN * C;
    }
    switch (g) {
      case 5: run_group<5>(S, Wt, out, scratch); break;
      case 4: run_group<4>(S, Wt, out, scratch); break;
      case 3: run_group<3>(S, Wt, out, scratch); break;
      case 2: run_group<2>(S, Wt, out, scratch); break;
      default: run_group<1>(S, Wt, out, scratch); break;
    }
  }
  _tile_release();
}

// ------------------------------------------------------------------------------- weight gradient
// oneDNN's brgconv_bwd_w for this shape (jit_brgemm_conv_bwd_w.cpp, compute_diff_weights_2d): for
// each image and each kernel tap (kh, kw), one brgemm call whose batch runs over the 4 output rows
// and whose reduction runs over the 14 output columns in VNNI pairs: per (image, row) one tile op
// of 7 pairs into fp32 accumulators that carry over from image to image; one rounding to bf16 at
// the end. The bias gradient is one running fp32 sum over (image, row, column pair); oneDNN adds a
// pair's odd column first, this kernel the even one: the same sum for a pooled gradient, where one
// of the two is zero (on a dense gradient they can differ). Zeroing the tiles per image
// and adding leaves 1-26 of the 32,768 weights one bf16 step off (measured; dqnrobot bench orders).
//
// Here: M = 16 output channels (A = grad_out transposed, rows oc, K = ow), N = 16 input channels
// (B = x rows in VNNI pairs along iw, starting at iw = kw: an even and an odd-shifted copy), so the
// C tiles come out as [oc][ic], the channels-last weight layout (oc, kh, kw, ic). Taps outermost,
// then images, then rows: the same sequence of tile ops per accumulator as oneDNN's, with the four
// accumulators kept in tiles for the whole batch.
namespace weights {
constexpr int H = IH, W = IW, NP = OW / 2;  // 7 column pairs
constexpr int NQ = 11;  // iw pairs kept per row: q = 0..10 covers iw = s + 2q, s + 2q + 1 (s = 0, 1)

// Per image prepared operands.
struct alignas(64) Img {
  uint16_t A[OH][C][16];                // grad_out transposed: [oh][oc][ow] (ow 14, 15 = 0)
  uint32_t Bv[2][H][NQ][C];             // x pairs: [shift s][ih][q][ic] = x[ih][s+2q] | x[ih][s+2q+1] << 16
};
std::vector<torch::Tensor> weight_grad(torch::Tensor x, torch::Tensor g) {
  TORCH_CHECK(x.scalar_type() == torch::kBFloat16 && x.dim() == 4 && x.size(1) == C && x.size(2) == H &&
                  x.size(3) == W, "x must be bf16 (B,32,11,21)");
  const int64_t B = x.size(0);
  TORCH_CHECK(g.scalar_type() == torch::kBFloat16 && g.sizes() == torch::IntArrayRef({B, C, OH, OW}),
              "grad_out must be bf16 (B,32,4,14)");
  auto xc = x.contiguous(at::MemoryFormat::ChannelsLast);  // [b][ih][iw][ic]
  auto gc = g.contiguous(at::MemoryFormat::ChannelsLast);  // [b][oh][ow][oc]
  const uint16_t* xp = (const uint16_t*)xc.data_ptr();
  const uint16_t* gp = (const uint16_t*)gc.data_ptr();

  // One work area per thread, grown as needed, never cleared: every cell a tile reads is written.
  static thread_local std::vector<Img> work_buf;
  if ((int64_t)work_buf.size() < B) work_buf.resize(B);
  Img* work = work_buf.data();
  const __m512i lo_idx = _mm512_set_epi16(47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6,
                                          37, 5, 36, 4, 35, 3, 34, 2, 33, 1, 32, 0);
  const __m512i hi_idx = _mm512_add_epi16(lo_idx, _mm512_set1_epi16(16));
  // gather index for A rows oc, oc + 1: lane j -> pair (j & 7) of channel oc + (j >> 3); pair 7 = zeros
  alignas(64) uint32_t P[8][C];  // grad_out pairs [p][oc] = g[2p][oc] | g[2p + 1][oc] << 16, row 7 zero
  std::memset(P[7], 0, sizeof(P[7]));
  alignas(64) int32_t gidx_arr[16];
  for (int j = 0; j < 16; ++j) gidx_arr[j] = (j & 7) * C + (j >> 3);
  const __m512i gidx = _mm512_load_si512(gidx_arr);
  // bias: one running fp32 sum over (b, oh, ow)
  __m512 bias0 = _mm512_setzero_ps(), bias1 = _mm512_setzero_ps();
  for (int64_t b = 0; b < B; ++b) {
    Img& im = work[b];
    const uint16_t* gb = gp + b * OH * OW * C;
    for (int oh = 0; oh < OH; ++oh) {
      for (int p = 0; p < NP; ++p) {
        const __m512i a = _mm512_loadu_si512((const void*)(gb + (oh * OW + 2 * p) * C));
        const __m512i c = _mm512_loadu_si512((const void*)(gb + (oh * OW + 2 * p + 1) * C));
        bias0 = _mm512_add_ps(bias0, _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(a)), 16)));
        bias1 = _mm512_add_ps(bias1, _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(a, 1)), 16)));
        bias0 = _mm512_add_ps(bias0, _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_castsi512_si256(c)), 16)));
        bias1 = _mm512_add_ps(bias1, _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64(c, 1)), 16)));
        _mm512_store_si512((void*)&P[p][0], _mm512_permutex2var_epi16(a, lo_idx, c));
        _mm512_store_si512((void*)&P[p][16], _mm512_permutex2var_epi16(a, hi_idx, c));
      }
      uint32_t* dst = (uint32_t*)&im.A[oh][0][0];  // 8 uint32 per oc row
      for (int oc = 0; oc < C; oc += 2)
        _mm512_store_si512((void*)(dst + oc * 8), _mm512_i32gather_epi32(_mm512_add_epi32(gidx, _mm512_set1_epi32(oc)), (const void*)&P[0][0], 4));
    }
    const uint16_t* xb = xp + b * H * W * C;
    for (int ih = 0; ih < H; ++ih) {
      const uint16_t* row = xb + ih * W * C;
      for (int s = 0; s < 2; ++s)
        for (int q = 0; q < NQ; ++q) {
          const int i0 = s + 2 * q, i1 = i0 + 1;
          const __m512i a = i0 < W ? _mm512_loadu_si512((const void*)(row + i0 * C)) : _mm512_setzero_si512();
          const __m512i c = i1 < W ? _mm512_loadu_si512((const void*)(row + i1 * C)) : _mm512_setzero_si512();
          _mm512_store_si512((void*)&im.Bv[s][ih][q][0], _mm512_permutex2var_epi16(a, lo_idx, c));
          _mm512_store_si512((void*)&im.Bv[s][ih][q][16], _mm512_permutex2var_epi16(a, hi_idx, c));
        }
    }
  }

  TileConfig cfg;
  for (int t = 0; t < 4; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }   // C: 16 oc x 16 ic fp32
  for (int t = 4; t < 6; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 28; }   // A: 16 oc x 14 ow
  for (int t = 6; t < 8; ++t) { cfg.rows[t] = NP; cfg.colsb[t] = 64; }   // B: 7 pairs x 16 ic
  _tile_loadconfig(&cfg);

  auto grad_weight = torch::empty({C, C, K, K}, torch::dtype(torch::kBFloat16).memory_format(at::MemoryFormat::ChannelsLast));
  uint16_t* gwp = (uint16_t*)grad_weight.data_ptr();  // memory order (oc, kh, kw, ic)
  alignas(64) float acc[4][16][16];
  for (int kh = 0; kh < K; ++kh)
    for (int kw = 0; kw < K; ++kw) {
      const int s = kw & 1, q0 = kw >> 1;
      _tile_zero(0);
      _tile_zero(1);
      _tile_zero(2);
      _tile_zero(3);
      for (int64_t b = 0; b < B; ++b) {
        const Img& im = work[b];
#pragma GCC unroll 4
        for (int oh = 0; oh < OH; ++oh) {
          _tile_loadd(4, &im.A[oh][0][0], 32);
          _tile_loadd(5, &im.A[oh][16][0], 32);
          _tile_loadd(6, &im.Bv[s][oh + kh][q0][0], C * 4);
          _tile_loadd(7, &im.Bv[s][oh + kh][q0][16], C * 4);
          _tile_dpbf16ps(0, 4, 6);
          _tile_dpbf16ps(1, 4, 7);
          _tile_dpbf16ps(2, 5, 6);
          _tile_dpbf16ps(3, 5, 7);
        }
      }
      _tile_stored(0, acc[0], 64);  // [oc 0..15][ic 0..15]
      _tile_stored(1, acc[1], 64);  // [oc 0..15][ic 16..31]
      _tile_stored(2, acc[2], 64);  // [oc 16..31][ic 0..15]
      _tile_stored(3, acc[3], 64);
      for (int h = 0; h < 2; ++h)
        for (int r = 0; r < 16; ++r) {
          uint16_t* o = gwp + (((h * 16 + r) * K + kh) * K + kw) * C;
          _mm512_storeu_si512((void*)o, (__m512i)_mm512_cvtne2ps_pbh(_mm512_load_ps(acc[2 * h + 1][r]), _mm512_load_ps(acc[2 * h][r])));
        }
    }
  _tile_release();
  auto grad_bias = torch::empty({C}, torch::kBFloat16);
  _mm512_storeu_si512(grad_bias.data_ptr(), (__m512i)_mm512_cvtne2ps_pbh(bias1, bias0));
  return {grad_weight, grad_bias};
}

}  // namespace weights

// ------------------------------------------------------------------------------- forward
// second_layer_fwd = pool_relu_fwd(conv2d(x, w, b)) in one pass, the same bits as oneDNN's
// brg_conv_fwd:avx10_1_512_amx followed by pool_relu_fwd: taps (ky, kx) ascending, ky outer, all
// 32 input channels of a tap in one tile op (K = 32, ascending), the bias added to the finished
// fp32 sum, one rounding to bf16 (kx outer, or two ops of 16 channels, differ: measured). Pooling as
// in first_layer_amx.cpp (bf16 patterns compared as int16); a window with a NaN sum falls back to
// pool_relu_fwd's float rules. Tiles, per image and 16-channel output half: tmm0..3 = output rows
// 0..3 (14 columns x 16 channels); the A tile of row r, tap (ky, kx) is x[r + ky][kx .. kx + 13],
// read straight from the channels-last input (64-byte rows, no im2col); tmm4/5 A, tmm6/7 B
// (alternating taps). The next image is prefetched into L1 while this one multiplies.
namespace forward {
constexpr int O = 32, PH = 2, PW = 7;
constexpr int IMG = IH * IW * C;  // bf16 elements per image

// Wt[t][h][kp][n][e] = w[h*16+n][c = 2kp+e][ky][kx], t = ky*8+kx (one tile op per tap, K = 32 channels ascending)
void run(const uint16_t* x, const uint16_t* Wt, const float* bias, uint16_t* out, uint8_t* arg, int64_t B) {
  TileConfig cfg;
  for (int t = 0; t < 6; ++t) { cfg.rows[t] = OW; cfg.colsb[t] = 64; }  // 14 output columns x 16 ch / A: 14 x 32 K
  for (int t = 6; t < 8; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }  // B: 16 K pairs x 16 ch
  _tile_loadconfig(&cfg);
  alignas(64) float acc[2][OH][16][16];
  const __m512 bias0 = _mm512_loadu_ps(bias), bias1 = _mm512_loadu_ps(bias + 16);
  for (int64_t b = 0; b < B; ++b) {
    const uint16_t* img = x + b * IMG;
    const uint16_t* next = b + 1 < B ? x + (b + 1) * IMG : nullptr;
    for (int h = 0; h < 2; ++h) {
      _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
      const uint16_t* wh = Wt + h * 16 * 32;
#pragma GCC unroll 2
      for (int t = 0; t < K * K; t += 2) {
        const int ky = t >> 3, kx = t & 7;
        const uint16_t* a = img + (ky * IW + kx) * C;
        if (next) {  // the next image into L1 while this one multiplies: 4 of its 231 lines per step
          const int line = (h * 32 + (t >> 1)) * 4;
          if (line < IH * IW) {
            _mm_prefetch((const char*)(next + line * C), _MM_HINT_T0);
            _mm_prefetch((const char*)(next + (line + 1) * C), _MM_HINT_T0);
            _mm_prefetch((const char*)(next + (line + 2) * C), _MM_HINT_T0);
            _mm_prefetch((const char*)(next + (line + 3) * C), _MM_HINT_T0);
          }
        }
        _tile_loadd(6, wh + (t * 2) * 512, 64);
        _tile_loadd(4, a, 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_loadd(5, a + IW * C, 64);
        _tile_dpbf16ps(1, 5, 6);
        _tile_loadd(4, a + 2 * IW * C, 64);
        _tile_dpbf16ps(2, 4, 6);
        _tile_loadd(5, a + 3 * IW * C, 64);
        _tile_dpbf16ps(3, 5, 6);
        _tile_loadd(7, wh + ((t + 1) * 2) * 512, 64);
        _tile_loadd(4, a + C, 64);
        _tile_dpbf16ps(0, 4, 7);
        _tile_loadd(5, a + C + IW * C, 64);
        _tile_dpbf16ps(1, 5, 7);
        _tile_loadd(4, a + C + 2 * IW * C, 64);
        _tile_dpbf16ps(2, 4, 7);
        _tile_loadd(5, a + C + 3 * IW * C, 64);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, acc[h][0], 64);
      _tile_stored(1, acc[h][1], 64);
      _tile_stored(2, acc[h][2], 64);
      _tile_stored(3, acc[h][3], 64);
    }
    for (int py = 0; py < PH; ++py)
      for (int px = 0; px < PW; ++px) {
        const float* s[4][2];
        for (int k = 0; k < 4; ++k)
          for (int hh = 0; hh < 2; ++hh) s[k][hh] = acc[hh][2 * py + (k >> 1)][2 * px + (k & 1)];
        const int64_t off = ((b * PH + py) * PW + px) * O;
        pool32(s, bias0, bias1, out + off, arg ? arg + off : nullptr);
      }
  }
  _tile_release();
}
}  // namespace forward
}  // namespace
#endif

torch::Tensor second_conv_input_grad(torch::Tensor grad_out, torch::Tensor weight) {
#ifdef DQNROBOT_AMX
  constexpr int C = 32, K = 8, OH = 4, OW = 14, IH = 11, IW = 21;
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  TORCH_CHECK(grad_out.device().is_cpu() && grad_out.scalar_type() == torch::kBFloat16 && grad_out.dim() == 4 &&
                  grad_out.size(1) == C && grad_out.size(2) == OH && grad_out.size(3) == OW,
              "grad_out must be bf16 (B, 32, 4, 14)");
  TORCH_CHECK(weight.device().is_cpu() && weight.scalar_type() == torch::kBFloat16 &&
                  weight.sizes() == torch::IntArrayRef({C, C, K, K}),
              "weight must be bf16 (32, 32, 8, 8)");
  auto g = grad_out.contiguous(at::MemoryFormat::ChannelsLast);
  auto w = weight.contiguous(at::MemoryFormat::ChannelsLast);
  alignas(64) uint16_t Wt[K * K * 2 * 16 * 16 * 2];
  pack_weights((const uint16_t*)w.data_ptr(), Wt);
  const int64_t B = g.size(0);
  auto dx = torch::empty({B, C, IH, IW}, torch::dtype(torch::kBFloat16).memory_format(at::MemoryFormat::ChannelsLast));
  if (B > 0) run((const uint16_t*)g.data_ptr(), Wt, (uint16_t*)dx.data_ptr(), B);
  return dx;
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

std::vector<torch::Tensor> second_conv_weight_grad(torch::Tensor x, torch::Tensor grad_out) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  TORCH_CHECK(x.device().is_cpu() && grad_out.device().is_cpu(), "x and grad_out must be CPU tensors");
  return weights::weight_grad(x, grad_out);
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

std::vector<torch::Tensor> second_layer_fwd(torch::Tensor x, torch::Tensor weight, torch::Tensor bias,
                                            bool want_argmax) {
#ifdef DQNROBOT_AMX
  using namespace forward;
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  TORCH_CHECK(x.scalar_type() == torch::kBFloat16 && x.dim() == 4 && x.size(1) == C && x.size(2) == IH && x.size(3) == IW,
              "x must be bf16 (B, 32, 11, 21)");
  TORCH_CHECK(weight.scalar_type() == torch::kBFloat16 && weight.sizes() == torch::IntArrayRef({O, C, K, K}), "weight must be bf16 (32, 32, 8, 8)");
  TORCH_CHECK(bias.scalar_type() == torch::kBFloat16 && bias.numel() == O, "bias must be bf16 (32,)");
  x = x.contiguous(at::MemoryFormat::ChannelsLast);
  auto w = weight.contiguous(at::MemoryFormat::ChannelsLast);  // (n, ky, kx, c)
  auto bb = bias.contiguous();
  const uint16_t* wp = (const uint16_t*)w.data_ptr();
  const uint16_t* bp = (const uint16_t*)bb.data_ptr();
  alignas(64) float bias_f[O];
  for (int n = 0; n < O; ++n) bias_f[n] = bf16_to_float(bp[n]);
  static thread_local std::vector<uint16_t> wt_store;
  wt_store.resize(K * K * 2 * 16 * 32 + 32);
  uint16_t* Wt = (uint16_t*)(((uintptr_t)wt_store.data() + 63) & ~(uintptr_t)63);
  {
    // channels-last weight (n, t, c) as uint32 pairs (c = 2kp, 2kp + 1): wcl[(n * 64 + t) * 16 + kp];
    // Wt32[(t * 2 + h) * 16 + kp][n] = wcl[((h * 16 + n) * 64 + t) * 16 + kp]: a gather per B-tile row.
    const int32_t* wcl = (const int32_t*)wp;
    int32_t* Wt32 = (int32_t*)Wt;
    const __m512i idx = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                           _mm512_set1_epi32(K * K * 16));
    for (int t = 0; t < K * K; ++t)
      for (int h = 0; h < 2; ++h)
        for (int kp = 0; kp < 16; ++kp) {
          __m512i v = _mm512_i32gather_epi32(idx, wcl + (h * 16 * K * K + t) * 16 + kp, 4);
          _mm512_store_si512((__m512i*)(Wt32 + ((t * 2 + h) * 16 + kp) * 16), v);
        }
  }
  const int64_t B = x.size(0);
  auto out = torch::empty({B, O, PH, PW}, torch::dtype(torch::kBFloat16).memory_format(at::MemoryFormat::ChannelsLast));
  torch::Tensor arg;
  if (want_argmax) arg = torch::empty({B, PH, PW, O}, torch::dtype(torch::kUInt8));
  if (B > 0)
    run((const uint16_t*)x.data_ptr(), Wt, bias_f, (uint16_t*)out.data_ptr(),
                                    want_argmax ? arg.data_ptr<uint8_t>() : nullptr, B);
  return {out, arg};
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

