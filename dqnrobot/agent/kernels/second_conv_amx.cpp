// The input gradient of the network's second convolution (conv 32@8x8 over 32 channels, 11 x 21
// -> 4 x 14) on AMX (loaded with fast_path.cpp by dqnrobot/agent/fused.py):
//
//   second_conv_input_grad(grad_out bf16 (B, 32, 4, 14), weight bf16 (32, 32, 8, 8))
//     -> grad_in bf16 (B, 32, 11, 21) channels-last, the bits of
//        aten::convolution_backward(..., output_mask = [True, False, False])[0], which oneDNN runs
//        as brg_conv_bwd:avx10_1_512_amx+brg_conv_fwd:avx10_1_512_amx (backward_data).
//
// Why: oneDNN takes ~0.7-0.9 ms for it at B = 32, the largest single item of an update after the
// first layer's kernels (docs/choices/speed.md); this kernel ~0.23 ms.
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
#include <torch/extension.h>

#include <algorithm>
#include <cstdint>
#include <cstring>

#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#define DQNROBOT_AMX 1
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

#ifdef DQNROBOT_AMX
namespace {
constexpr int C = 32, K = 8, OH = 4, OW = 14, IH = 11, IW = 21;
constexpr int QN = IH * IW, NT = (QN + 15) / 16;  // 231 outputs, 15 tiles
constexpr int PBASE = 128, PSLOTS = 128;          // padded positions [128, 256) are kept
constexpr int GROUP = 5;                          // images sharing a weight tile

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

bool tile_permission() {  // Linux hands out the AMX tile state only on request, once per process
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0;
  return ok;
}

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
