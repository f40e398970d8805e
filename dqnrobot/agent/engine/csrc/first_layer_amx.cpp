// The network's first layer in one AMX pass (loaded with fast_path.cpp by dqnrobot/agent/engine/kernels.py):
//
//   first_layer_fwd(pixels uint8 (B, 2, 30, 50), weight bf16 (32, 2, 8, 8), bias bf16 (32,))
//     = pool_relu_fwd(conv2d(pixels.to(bf16) * (1/255), weight, bias)), the same bits: the pooled
//       bf16 (B, 32, 11, 21) channels-last output and the one-byte argmax of pool_relu_fwd.
//   first_layer_wgrad(pixels, grad_pooled bf16 (B, 32, 11, 21), argmax)
//     = the weight and bias gradients (bf16) that pool_relu_bwd + kernels.first_conv_weight_grad
//       (oneDNN's brgconv_bwd_w over the row-unfolded pixels) give, the same bits; see its comment.
//
// Why: the separate path writes the 2 MB (B = 32) conv activation, then reads it back to pool it;
// an update's working set no longer fits the 2 MB L2 (docs/choices/speed.md). Here each 16 x 16 fp32
// accumulator tile goes to a 1 KB L1 buffer and is pooled from there; the 23 x 43 activation never
// reaches memory.
//
// Same bits as oneDNN's brg_conv_fwd:avx10_1_512_amx: the bf16 x bf16 products are exact in fp32,
// so only the order of the fp32 sums matters. oneDNN runs K in the order (ky, kx, c), 16 K values
// per tile op, and adds the bias to the finished sum; so does this kernel (32 K values per op, or
// the bias first, differ in ~1e-5 of the outputs by one bf16 step: measured, tests/test_kernels.py).
//
// Layout: per image, Pb[y][x] = bf16(p0[y][x] / 255) | bf16(p1[y][x] / 255) << 16 (30 x 64 uint32,
// 7.5 KB, the 2 channels interleaved). For kernel row ky, the 16 K values (kx, c) of output (y, x)
// are Pb[y + ky][x .. x + 7]: 32 contiguous bytes, and those of 16 consecutive output columns lie 4
// bytes apart, so an A tile loads straight from Pb with a 4-byte stride (overlapping rows): no
// im2col buffer. Tiles: tmm0..3 accumulate output rows y, y + 1 x 16 columns x 2 halves of 16
// channels, tmm4/5 = A for rows y, y + 1, tmm6/7 = the weights' two 16-channel halves (VNNI pairs).
// Column blocks 0 and 16 take 16 rows, block 32 takes 10 (a second tile config): output columns
// 0..41 and rows 0..21 are pooled (column 42 and row 22 fall off the floor pool, as in max_pool2d).
// A block is pooled one row per ky step of the next block, so that the pooling runs while the
// tile unit multiplies (accumulators double-buffered in 2 x 4 KB).
#include <torch/types.h>  // not torch/extension.h, a third of its compile time: fast_path.cpp binds

#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "amx.h"

#ifdef DQNROBOT_AMX
namespace {
using namespace dqnrobot_amx;
constexpr int C = 2, H = 30, W = 50, K = 8, O = 32, PH = 11, PW = 21;

TileConfig make_config(int rows) {
  TileConfig c;
  for (int t = 0; t < 4; ++t) { c.rows[t] = rows; c.colsb[t] = 64; }  // fp32 accumulators
  for (int t = 4; t < 6; ++t) { c.rows[t] = rows; c.colsb[t] = 32; }  // A: 16 bf16 K values
  for (int t = 6; t < 8; ++t) { c.rows[t] = 8; c.colsb[t] = 64; }     // B: 8 K pairs x 16 ch
  return c;
}

// Pb of one image, from its uint8 pixels: bf16(float(p) * float(1/255)), what
// ``pixels.to(bf16) * (1/255)`` computes (tests compare all 256 values through the layer).
inline void interleave_pixels(const uint8_t* img, uint32_t (*Pb)[64]) {
  const __m512 scale = _mm512_set1_ps((float)(1.0 / 255.0));
  alignas(64) static const uint16_t order[32] = {0, 16, 1, 17, 2,  18, 3,  19, 4,  20, 5,  21, 6,  22, 7,  23,
                                                 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31};
  const __m512i perm = _mm512_load_si512(order);
  for (int y = 0; y < H; ++y) {
    const uint8_t* r0 = img + y * W;
    const uint8_t* r1 = img + (H + y) * W;
    for (int x0 = 0; x0 < 64; x0 += 16) {  // columns 50..63 are zeros no tile row reaches
      const __mmask16 m = x0 + 16 <= W ? 0xffff : (__mmask16)((1u << (W - x0)) - 1);
      __m512 f0 = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(m, r0 + x0))), scale);
      __m512 f1 = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(m, r1 + x0))), scale);
      __m512i h = (__m512i)_mm512_cvtne2ps_pbh(f1, f0);  // lanes 0..15 channel 0, 16..31 channel 1
      _mm512_store_si512((__m512i*)&Pb[y][x0], _mm512_permutexvar_epi16(perm, h));
    }
  }
}

void run(const uint8_t* x, const uint16_t* Wt, const float* bias, uint16_t* out, uint8_t* arg, int64_t B) {
  const TileConfig cfg16 = make_config(16), cfg10 = make_config(10);
  alignas(64) uint32_t Pb[H][64];
  alignas(64) float acc[2][4][16][16];
  const __m512 bias0 = _mm512_loadu_ps(bias), bias1 = _mm512_loadu_ps(bias + 16);
  int64_t pending_off = -1;
  int pending_rows = 0, pending_buf = 0, cur = 0;
  // Pool row i (output column x0 / 2 + i) of the previous block: row 2i + dx of tile dy * 2 + half
  // holds window element dy * 2 + dx.
  auto pool_row = [&](int i) {
    float(*c)[16][16] = acc[pending_buf];
    const float* s[4][2];
    for (int k = 0; k < 4; ++k)
      for (int half = 0; half < 2; ++half) s[k][half] = c[(k >> 1) * 2 + half][2 * i + (k & 1)];
    const int64_t off = pending_off + i * O;
    pool32(s, bias0, bias1, out + off, arg ? arg + off : nullptr);
  };
  for (int64_t b = 0; b < B; ++b) {
    interleave_pixels(x + b * C * H * W, Pb);
    for (int pass = 0; pass < 2; ++pass) {
      _tile_loadconfig(pass ? &cfg10 : &cfg16);
      for (int yp = 0; yp < PH; ++yp) {
        const int y = 2 * yp;
        for (int x0 = pass ? 32 : 0; x0 < (pass ? 33 : 32); x0 += 16) {
          _tile_zero(0);
          _tile_zero(1);
          _tile_zero(2);
          _tile_zero(3);
#pragma GCC unroll 8
          for (int ky = 0; ky < K; ++ky) {
            _tile_loadd(4, &Pb[y + ky][x0], 4);
            _tile_loadd(5, &Pb[y + 1 + ky][x0], 4);
            _tile_loadd(6, Wt + (ky * 2 + 0) * 8 * 32, 64);
            _tile_loadd(7, Wt + (ky * 2 + 1) * 8 * 32, 64);
            _tile_dpbf16ps(0, 4, 6);
            _tile_dpbf16ps(1, 4, 7);
            _tile_dpbf16ps(2, 5, 6);
            _tile_dpbf16ps(3, 5, 7);
            if (pending_off >= 0 && ky < pending_rows) pool_row(ky);
          }
          _tile_stored(0, acc[cur][0], 64);
          _tile_stored(1, acc[cur][1], 64);
          _tile_stored(2, acc[cur][2], 64);
          _tile_stored(3, acc[cur][3], 64);
          pending_off = ((b * PH + yp) * PW + x0 / 2) * O;
          pending_rows = pass ? 5 : 8;
          pending_buf = cur;
          cur ^= 1;
        }
      }
    }
  }
  if (pending_off >= 0)
    for (int i = 0; i < pending_rows; ++i) pool_row(i);
  _tile_release();
}

// ------------------------------------------------------------------------------- weight gradient
// oneDNN's brgconv_bwd_w of the 8x1 conv over the 16 row-unfolded channels m = c * 8 + j sums, for
// each kernel row kh, into fp32 tile accumulators that carry over from image to image (never
// zeroed per image and added), over the output rows oh of an image, and per row over the 43 output
// columns padded to 44, in VNNI pairs (ow = 2p, 2p + 1), 11 pairs per tile op (22 + 22 columns).
// The sums are rounded to bf16 once at the end. The bias gradient is one running fp32 sum over
// (image, oh, column pair); oneDNN adds a pair's odd column first, this kernel the even one: the
// same sum, as one of the two is zero (they lie in one pool window). Found from its source and by
// experiment (dqnrobot bench orders, dqnrobot/agent/engine/orders/); other splits (16 + 5 or 16 + 16 pairs,
// zero-then-add per image) leave 0-4 of 4,096 weights one bf16 step off. Row 22 and column 42 of
// the conv output take no gradient (the floor pool drops them) and are skipped: that could change
// a bit only where a running sum is denormal (the tile unit flushes those).
//
// The conv output's gradient is never written: a column pair (2 px, 2 px + 1) is exactly pooled
// column px, so the pair's B-tile row is the pooled gradient masked by argmax == dy * 2 (even
// column) and == dy * 2 + 1 (odd column), built straight from grad_pooled and the argmax.
typedef uint32_t PairRow[16];  // 16 output channels x a VNNI pair of columns, bf16
constexpr int OH = 23, SROW = 96;

struct WgradWork {
  alignas(64) uint16_t S[C][H][SROW];  // scaled pixels, zero padded (A rows read up to 31 + 7 + 44)
  alignas(64) PairRow Bb[OH][2][2][16];  // [oh][channel half][column chunk][pair]
  alignas(64) uint16_t T[H][16][48];  // A rows m = c * 8 + j: S[c][y][j .. j + 43]
  alignas(64) float acc[K][2][16][16];  // [kh][channel half][m][channel]
};

inline void scale_rows(const uint8_t* img, uint16_t (*S)[H][SROW]) {
  const __m512 scale = _mm512_set1_ps((float)(1.0 / 255.0));
  for (int c = 0; c < C; ++c)
    for (int y = 0; y < H; ++y) {
      const uint8_t* r = img + (c * H + y) * W;
      for (int x0 = 0; x0 < 64; x0 += 16) {
        const __mmask16 m = x0 + 16 <= W ? 0xffff : (__mmask16)((1u << (W - x0)) - 1);
        __m512 f = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(_mm_maskz_loadu_epi8(m, r + x0))), scale);
        _mm256_storeu_si256((__m256i*)&S[c][y][x0], (__m256i)_mm512_cvtneps_pbh(f));
      }
    }
}

inline __m512 low_bf16(__m512i v) { return _mm512_castsi512_ps(_mm512_slli_epi32(v, 16)); }
inline __m512 high_bf16(__m512i v) {
  return _mm512_castsi512_ps(_mm512_and_si512(v, _mm512_set1_epi32((int)0xffff0000u)));
}

// One image into the accumulators, two kernel rows per pass: tmm0/1 = kh (channel halves),
// tmm2/3 = kh + 1, tmm4/5 = A rows oh + kh / oh + kh + 1, tmm6/7 = B (gradient pairs).
void wgrad_image(WgradWork& w) {
  for (int y = 0; y < H; ++y)
    for (int c = 0; c < C; ++c)
      for (int j = 0; j < K; ++j) {
        const uint16_t* src = &w.S[c][y][j];
        uint16_t* dst = w.T[y][c * 8 + j];
        _mm512_storeu_si512((void*)dst, _mm512_loadu_si512((const void*)src));
        _mm256_storeu_si256((__m256i*)(dst + 32), _mm256_loadu_si256((const __m256i*)(src + 32)));
      }
  for (int kh = 0; kh < K; kh += 2) {
    _tile_loadd(0, w.acc[kh][0], 64);
    _tile_loadd(1, w.acc[kh][1], 64);
    _tile_loadd(2, w.acc[kh + 1][0], 64);
    _tile_loadd(3, w.acc[kh + 1][1], 64);
    for (int oh = 0; oh < OH - 1; ++oh) {
#pragma GCC unroll 2
      for (int chunk = 0; chunk < 2; ++chunk) {
        _tile_loadd(6, w.Bb[oh][0][chunk], 64);
        _tile_loadd(7, w.Bb[oh][1][chunk], 64);
        _tile_loadd(4, &w.T[oh + kh][0][chunk * 22], 96);
        _tile_loadd(5, &w.T[oh + kh + 1][0][chunk * 22], 96);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
    }
    _tile_stored(0, w.acc[kh][0], 64);
    _tile_stored(1, w.acc[kh][1], 64);
    _tile_stored(2, w.acc[kh + 1][0], 64);
    _tile_stored(3, w.acc[kh + 1][1], 64);
  }
}
}  // namespace
#endif

// True when this build has the AMX kernel and the OS lets this process use the tiles.
bool first_layer_ready() {
#ifdef DQNROBOT_AMX
  return tile_permission();
#else
  return false;
#endif
}

std::vector<torch::Tensor> first_layer_fwd(torch::Tensor pixels, torch::Tensor weight, torch::Tensor bias,
                                           bool want_argmax) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  TORCH_CHECK(pixels.device().is_cpu() && pixels.scalar_type() == torch::kUInt8 && pixels.dim() == 4 &&
                  pixels.size(1) == C && pixels.size(2) == H && pixels.size(3) == W,
              "pixels must be a (B, 2, 30, 50) uint8 CPU tensor");
  TORCH_CHECK(weight.scalar_type() == torch::kBFloat16 && weight.sizes() == torch::IntArrayRef({O, C, K, K}),
              "weight must be bf16 (32, 2, 8, 8)");
  TORCH_CHECK(bias.scalar_type() == torch::kBFloat16 && bias.numel() == O, "bias must be bf16 (32,)");
  pixels = pixels.contiguous();
  auto w = weight.contiguous();  // (o, c, ky, kx) in memory, whatever the caller's format
  auto bb = bias.contiguous();
  const uint16_t* wp = (const uint16_t*)w.data_ptr();
  const uint16_t* bp = (const uint16_t*)bb.data_ptr();
  alignas(64) float bias_f[O];
  for (int n = 0; n < O; ++n) bias_f[n] = bf16_to_float(bp[n]);
  // B tiles in VNNI pairs: Wt[ky][half][p][n][e] = w[half * 16 + n][c = e][ky][kx = p], i.e. the
  // K order (kx, c) of the A rows.
  alignas(64) uint16_t Wt[K * 2 * 8 * 16 * 2];
  for (int ky = 0; ky < K; ++ky)
    for (int kx = 0; kx < K; ++kx)
      for (int c = 0; c < C; ++c)
        for (int n = 0; n < O; ++n) {
          Wt[(((ky * 2 + n / 16) * 8 + kx) * 16 + n % 16) * 2 + c] = wp[((n * C + c) * K + ky) * K + kx];
        }
  const int64_t B = pixels.size(0);
  auto out = torch::empty({B, O, PH, PW},
                          torch::dtype(torch::kBFloat16).memory_format(at::MemoryFormat::ChannelsLast));
  torch::Tensor arg;
  if (want_argmax) arg = torch::empty({B, PH, PW, O}, torch::dtype(torch::kUInt8));
  run(pixels.data_ptr<uint8_t>(), Wt, bias_f, (uint16_t*)out.data_ptr(), want_argmax ? arg.data_ptr<uint8_t>() : nullptr, B);
  return {out, arg};
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}

std::vector<torch::Tensor> first_layer_wgrad(torch::Tensor pixels, torch::Tensor grad_pooled, torch::Tensor argmax) {
#ifdef DQNROBOT_AMX
  TORCH_CHECK(tile_permission(), "the OS refused this process the AMX tile state");
  TORCH_CHECK(pixels.device().is_cpu() && pixels.scalar_type() == torch::kUInt8 && pixels.dim() == 4 &&
                  pixels.size(1) == C && pixels.size(2) == H && pixels.size(3) == W,
              "pixels must be a (B, 2, 30, 50) uint8 CPU tensor");
  const int64_t B = pixels.size(0);
  TORCH_CHECK(grad_pooled.scalar_type() == torch::kBFloat16 && grad_pooled.sizes() == torch::IntArrayRef({B, O, PH, PW}),
              "grad_pooled must be bf16 (B, 32, 11, 21)");
  TORCH_CHECK(argmax.scalar_type() == torch::kUInt8 && argmax.sizes() == torch::IntArrayRef({B, PH, PW, O}),
              "argmax must be uint8 (B, 11, 21, 32)");
  pixels = pixels.contiguous();
  auto g = grad_pooled.contiguous(at::MemoryFormat::ChannelsLast);
  auto a = argmax.contiguous();
  const uint8_t* pix = pixels.data_ptr<uint8_t>();
  const uint16_t* gp = (const uint16_t*)g.data_ptr();
  const uint8_t* ap = a.data_ptr<uint8_t>();

  TileConfig cfg;
  for (int t = 0; t < 4; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }  // 16 m x 16 channels fp32
  for (int t = 4; t < 6; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 44; }  // A: 22 columns
  for (int t = 6; t < 8; ++t) { cfg.rows[t] = 11; cfg.colsb[t] = 64; }  // B: 11 pairs
  // One ~260 KB work area per thread, zeroed once: the cells no image writes (padding columns,
  // pair 21, row 22) stay zero; the accumulators are cleared per call.
  static thread_local std::unique_ptr<WgradWork> work;
  if (!work) {
    work.reset(new WgradWork);
    std::memset(work.get(), 0, sizeof(WgradWork));
  }
  WgradWork& w = *work;
  std::memset(w.acc, 0, sizeof(w.acc));
  _tile_loadconfig(&cfg);
  __m512 bias0 = _mm512_setzero_ps(), bias1 = _mm512_setzero_ps();
  for (int64_t b = 0; b < B; ++b) {
    scale_rows(pix + b * C * H * W, w.S);
    for (int py = 0; py < PH; ++py)
      for (int dy = 0; dy < 2; ++dy) {
        const int oh = 2 * py + dy;
        const __m256i even = _mm256_set1_epi8(dy * 2), odd = _mm256_set1_epi8(dy * 2 + 1);
        for (int px = 0; px < PW; ++px) {
          const int64_t off = ((b * PH + py) * PW + px) * O;
          const __m512i gv = _mm512_loadu_si512((const void*)(gp + off));
          const __m256i av = _mm256_loadu_si256((const __m256i*)(ap + off));
          const __mmask32 m0 = _mm256_cmpeq_epi8_mask(av, even), m1 = _mm256_cmpeq_epi8_mask(av, odd);
          const int chunk = px < 11 ? 0 : 1, r = px - chunk * 11;
          __m512i e[2], o[2];
          for (int h = 0; h < 2; ++h) {
            const __m512i gh = _mm512_cvtepu16_epi32(h ? _mm512_extracti64x4_epi64(gv, 1) : _mm512_castsi512_si256(gv));
            e[h] = _mm512_maskz_mov_epi32((__mmask16)(m0 >> (16 * h)), gh);
            o[h] = _mm512_maskz_mov_epi32((__mmask16)(m1 >> (16 * h)), _mm512_slli_epi32(gh, 16));
            _mm512_store_si512((__m512i*)w.Bb[oh][h][chunk][r], _mm512_or_si512(e[h], o[h]));
          }
          // the bias: one running fp32 sum over (b, oh, ow), ow = 2 px then 2 px + 1 (oneDNN adds
          // 2 px + 1 first: the same sum, one of the two being zero)
          bias0 = _mm512_add_ps(bias0, low_bf16(e[0]));
          bias1 = _mm512_add_ps(bias1, low_bf16(e[1]));
          bias0 = _mm512_add_ps(bias0, high_bf16(o[0]));
          bias1 = _mm512_add_ps(bias1, high_bf16(o[1]));
        }
      }
    wgrad_image(w);
  }
  _tile_release();
  auto grad_weight = torch::empty({O, C, K, K}, torch::dtype(torch::kBFloat16));
  auto grad_bias = torch::empty({O}, torch::dtype(torch::kBFloat16));
  uint16_t* gw = (uint16_t*)grad_weight.data_ptr();
  alignas(64) uint16_t row[16];
  for (int kh = 0; kh < K; ++kh)
    for (int h = 0; h < 2; ++h)
      for (int m = 0; m < 16; ++m) {
        _mm256_store_si256((__m256i*)row, (__m256i)_mm512_cvtneps_pbh(_mm512_load_ps(w.acc[kh][h][m])));
        const int c = m / 8, j = m % 8;
        for (int n = 0; n < 16; ++n) gw[(((h * 16 + n) * C + c) * K + kh) * K + j] = row[n];
      }
  _mm512_storeu_si512(grad_bias.data_ptr(), (__m512i)_mm512_cvtne2ps_pbh(bias1, bias0));
  return {grad_weight.contiguous(at::MemoryFormat::ChannelsLast), grad_bias};
#else
  TORCH_CHECK(false, "built without AMX (this CPU or compiler lacks AMX-BF16)");
  return {};
#endif
}
