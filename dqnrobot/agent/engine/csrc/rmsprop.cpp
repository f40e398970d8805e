// RMSProp's step over one flat fp32 tensor in one pass (loaded with fast_path.cpp by
// dqnrobot/agent/engine/kernels.py; used by the CPU engine, engine/cpu.py), the bits of
// torch.optim.RMSprop's _single_tensor_rmsprop (CPU, fp32, no momentum, not centered, no weight
// decay):
//   square_avg.mul_(alpha).addcmul_(grad, grad, value=1-alpha)
//   avg = square_avg.sqrt().add_(eps)
//   param.addcdiv_(grad, avg, value=-lr)
// Why: those five passes over 0.74 MB arrays that no longer sit in L2 cost ~0.6 ms of a ~5 ms
// update; one pass ~0.1-0.2 ms (docs/choices/speed.md).
// What ATen computes per element (float32, AVX-512 build), found from its source and by experiment:
//   mul_      : t  = round(sa * alpha_f)
//   addcmul_  : sa = fma(round(v_f * g), g, t)        (v_f = float(1 - alpha) in double)
//                    (ATen's `self + v*t1*t2` gets FMA-contracted by GCC)
//   sqrt/add_ : a  = vmsSqrt_HA(sa) + eps_f            (ATen's sqrt = MKL VML vmsSqrt, HA mode:
//                    NOT correctly rounded; replicated inline as x*rsqrt14 + one FMA Newton
//                    correction, with MKL itself for lanes outside [2^-100, FLT_MAX])
//   addcdiv_  : p  = p + round(round(s_f * g) / a)    (s_f = float(-lr); IEEE div, no FMA)
// Everything is written with explicit intrinsics, so no compiler contraction changes an operation.
// vmsSqrt is a weak symbol: a torch without MKL leaves it null and rmsprop_ready() false.
#include <torch/types.h>  // not torch/extension.h, a third of its compile time: fast_path.cpp binds
#include <algorithm>
#include <cmath>
#include <cstring>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

// MKL VML (statically linked into libtorch_cpu, symbols exported). ATen's CPU sqrt for
// fp32 is at::vml::vsqrt -> vmsSqrt(n, in, out, VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE),
// which is NOT correctly rounded (differs from IEEE sqrt by 1 ulp in ~0.6% of elements).
extern "C" void vmsSqrt(int n, const float* a, float* r, long long mode) __attribute__((weak));
static constexpr long long kVML_HA = 0x00000002LL;
static constexpr long long kVML_FTZDAZ_OFF = 0x00140000LL;
static constexpr long long kVML_ERRMODE_IGNORE = 0x00000100LL;
static constexpr long long kMode = kVML_HA | kVML_FTZDAZ_OFF | kVML_ERRMODE_IGNORE;
static constexpr int64_t kBlock = 1024;  // 4 KB per array: block stays in L1 between sub-passes

#if defined(__AVX512F__)
// Inline replica of MKL's AVX-512 HA vmsSqrt: y = x*rsqrt14(x); y += (x - y*y) * (0.5*rsqrt14(x)).
// Verified bit-identical to vmsSqrt for EVERY normal float in [2^-102, FLT_MAX] on this CPU
// (differs below that, for denormals, 0 and inf -> those lanes go to vmsSqrt itself).
static inline __m512 sqrt_like_mkl(__m512 x) {
  const __m512 h = _mm512_rsqrt14_ps(x);
  const __m512 y = _mm512_mul_ps(x, h);
  const __m512 e = _mm512_fnmadd_ps(y, y, x);
  return _mm512_fmadd_ps(e, _mm512_mul_ps(h, _mm512_set1_ps(0.5f)), y);
}
static constexpr float kInlineLo = 0x1p-100f;  // safe margin above 2^-102
static constexpr float kInlineHi = 3.4028234663852886e38f;  // FLT_MAX

// Runtime self-test (MKL may take a different code path on another CPU): compare the inline
// replica with vmsSqrt on ~1M floats spread over the whole range it is used for.
static bool inline_sqrt_ok() {
  constexpr int B = 4096;
  alignas(64) float in[B], ref[B];
  uint32_t lo, hi; std::memcpy(&lo, &kInlineLo, 4); std::memcpy(&hi, &kInlineHi, 4);
  uint64_t stride = (uint64_t(hi) - lo) / (256ull * B) | 1ull, u = lo;
  for (int blk = 0; blk < 256; ++blk) {
    for (int i = 0; i < B; ++i, u += stride) {
      uint32_t v = uint32_t(std::min<uint64_t>(u, hi)); std::memcpy(&in[i], &v, 4);
    }
    vmsSqrt(B, in, ref, kMode);
    for (int i = 0; i < B; i += 16) {
      __m512 r = sqrt_like_mkl(_mm512_load_ps(in + i));
      if (_mm512_cmpneq_epi32_mask(_mm512_castps_si512(r), _mm512_load_si512(ref + i))) return false;
    }
  }
  return true;
}
static const bool g_inline_ok = vmsSqrt != nullptr && inline_sqrt_ok();
#else
static const bool g_inline_ok = false;
#endif

static void check_args(const torch::Tensor& param, const torch::Tensor& grad, const torch::Tensor& square_avg) {
  TORCH_CHECK(param.dtype() == torch::kFloat32 && grad.dtype() == torch::kFloat32 &&
              square_avg.dtype() == torch::kFloat32, "fp32 only");
  TORCH_CHECK(param.is_contiguous() && grad.is_contiguous() && square_avg.is_contiguous(),
              "contiguous only");
  TORCH_CHECK(param.numel() == grad.numel() && param.numel() == square_avg.numel(), "size mismatch");
  TORCH_CHECK(param.device().is_cpu() && grad.device().is_cpu() && square_avg.device().is_cpu(), "cpu only");
}

// Portable path: blocks of kBlock, MKL vmsSqrt on each block (block is L1-resident).
static void step_mkl_blocks(float* __restrict p, const float* __restrict g, float* __restrict sa, int64_t n,
                            float alpha_f, float v_f, float eps_f, float s_f) {
  alignas(64) float rt[kBlock];
  for (int64_t b0 = 0; b0 < n; b0 += kBlock) {
    const int64_t m = std::min<int64_t>(kBlock, n - b0);
    float* __restrict pb = p + b0;
    const float* __restrict gb = g + b0;
    float* __restrict sb = sa + b0;
    for (int64_t i = 0; i < m; ++i) sb[i] = std::fma(v_f * gb[i], gb[i], sb[i] * alpha_f);
    vmsSqrt(static_cast<int>(m), sb, rt, kMode);
    for (int64_t i = 0; i < m; ++i) pb[i] = pb[i] + (s_f * gb[i]) / (rt[i] + eps_f);
  }
}

#if defined(__AVX512F__)
// Fast path: true single pass, sqrt inlined; a vector with any lane outside
// [2^-100, FLT_MAX] (tiny/denormal/zero/inf/NaN square_avg) calls vmsSqrt for its 16 lanes.
static void step_inline(float* __restrict p, const float* __restrict g, float* __restrict sa, int64_t n,
                        float alpha_f, float v_f, float eps_f, float s_f) {
  const __m512 va = _mm512_set1_ps(alpha_f), vv = _mm512_set1_ps(v_f),
               ve = _mm512_set1_ps(eps_f), vs = _mm512_set1_ps(s_f),
               vlo = _mm512_set1_ps(kInlineLo), vhi = _mm512_set1_ps(kInlineHi);
  alignas(64) float rt[16];
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) {
    const __m512 gg = _mm512_loadu_ps(g + i);
    const __m512 t = _mm512_mul_ps(_mm512_loadu_ps(sa + i), va);      // mul_(alpha)
    const __m512 s = _mm512_fmadd_ps(_mm512_mul_ps(vv, gg), gg, t);    // addcmul_
    _mm512_storeu_ps(sa + i, s);
    __m512 r;
    const __mmask16 ok = _mm512_cmp_ps_mask(s, vlo, _CMP_GE_OQ) & _mm512_cmp_ps_mask(s, vhi, _CMP_LE_OQ);
    if (__builtin_expect(ok == 0xFFFF, 1)) {
      r = sqrt_like_mkl(s);                                             // sqrt()
    } else {
      vmsSqrt(16, sa + i, rt, kMode);
      r = _mm512_load_ps(rt);
    }
    const __m512 a = _mm512_add_ps(r, ve);                              // add_(eps)
    const __m512 q = _mm512_div_ps(_mm512_mul_ps(vs, gg), a);           // addcdiv_
    _mm512_storeu_ps(p + i, _mm512_add_ps(_mm512_loadu_ps(p + i), q));
  }
  if (i < n) step_mkl_blocks(p + i, g + i, sa + i, n - i, alpha_f, v_f, eps_f, s_f);
}
#endif

// The step's scalars, converted exactly as ATen's Scalar::to<float>() does (double -> float).
struct StepScalars {
  float alpha, v, eps, s;
  StepScalars(double lr, double alpha_, double eps_)
      : alpha(static_cast<float>(alpha_)), v(static_cast<float>(1.0 - alpha_)),
        eps(static_cast<float>(eps_)), s(static_cast<float>(-lr)) {}
};

// The step over n consecutive values: inline where the replica of MKL's sqrt checked out.
static void step_range(float* p, const float* g, float* sa, int64_t n, const StepScalars& k) {
#if defined(__AVX512F__)
  if (g_inline_ok) { step_inline(p, g, sa, n, k.alpha, k.v, k.eps, k.s); return; }
#endif
  step_mkl_blocks(p, g, sa, n, k.alpha, k.v, k.eps, k.s);
}

// param, grad, square_avg: fp32 contiguous CPU, same numel; param and square_avg updated in place.
// (torch's state["step"] += 1 is left to the caller.) Their version counters are bumped as an
// in-place ATen op would: whoever keeps something derived from the parameters (the CPU engine's
// bf16 copy, FlatParameters.bf16) sees the write.
void rmsprop_step(torch::Tensor param, torch::Tensor grad, torch::Tensor square_avg,
                         double lr, double alpha, double eps) {
  check_args(param, grad, square_avg);
  TORCH_CHECK(vmsSqrt != nullptr, "this torch has no MKL vmsSqrt to reproduce its sqrt");
  TORCH_CHECK(param.numel() < (int64_t(1) << 31), "too large");
  step_range(param.data_ptr<float>(), grad.data_ptr<float>(), square_avg.data_ptr<float>(), param.numel(),
             StepScalars(lr, alpha, eps));
  param.unsafeGetTensorImpl()->bump_version();
  square_avg.unsafeGetTensorImpl()->bump_version();
}

// The update by hand's last step (engine/cpu.py: CpuEngine._step_from_grads): for each parameter's
// bf16 gradient grads[i] (dense, in the memory order of its flat view; back to back, in parameter
// order, they cover the flat tensor), grad = 0 + float(g), what AccumulateGrad leaves in a zeroed .grad (-0
// becomes +0); then rmsprop_step's arithmetic; then the new parameter rounded to bf16 into
// param_bf16 exactly as torch's fp32 -> bf16 copy_ rounds (RNE on the bits, denormals kept, NaN
// -> 0xffff). Block by block, so a block stays in L1 between the three: one pass over memory
// instead of the zero fill, eight adds, the step and the cast.
static void widen_plus_zero(const uint16_t* src, float* dst, int64_t n) {
  int64_t j = 0;
#if defined(__AVX512F__)
  const __m512 zero = _mm512_setzero_ps();
  for (; j + 16 <= n; j += 16) {
    const __m512i w = _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i*)(src + j))), 16);
    _mm512_storeu_ps(dst + j, _mm512_add_ps(zero, _mm512_castsi512_ps(w)));
  }
#endif
  for (; j < n; ++j) {
    uint32_t u = (uint32_t)src[j] << 16;
    float f;
    std::memcpy(&f, &u, 4);
    dst[j] = 0.0f + f;  // not an identity for f = -0, so no compiler folds it (no -ffast-math)
  }
}

static void round_to_bf16(const float* src, uint16_t* dst, int64_t n) {
  int64_t j = 0;
#if defined(__AVX512F__)
  const __m512i one = _mm512_set1_epi32(1), bias = _mm512_set1_epi32(0x7fff), nan = _mm512_set1_epi32(0xffff);
  for (; j + 16 <= n; j += 16) {
    const __m512 x = _mm512_loadu_ps(src + j);
    const __m512i v = _mm512_castps_si512(x);
    __m512i t = _mm512_add_epi32(_mm512_add_epi32(_mm512_and_si512(_mm512_srli_epi32(v, 16), one), bias), v);
    t = _mm512_srli_epi32(t, 16);
    t = _mm512_mask_blend_epi32(_mm512_cmp_ps_mask(x, x, _CMP_ORD_Q), nan, t);
    _mm256_storeu_si256((__m256i*)(dst + j), _mm512_cvtepi32_epi16(t));
  }
#endif
  for (; j < n; ++j) {
    uint32_t u;
    std::memcpy(&u, src + j, 4);
    dst[j] = std::isnan(src[j]) ? uint16_t(0xffff) : uint16_t((u + 0x7fffu + ((u >> 16) & 1u)) >> 16);
  }
}

void rmsprop_step_bf16_grads(torch::Tensor param, torch::Tensor grad, torch::Tensor square_avg,
                             std::vector<torch::Tensor> grads, torch::Tensor param_bf16, double lr,
                             double alpha, double eps) {
  check_args(param, grad, square_avg);
  TORCH_CHECK(vmsSqrt != nullptr, "this torch has no MKL vmsSqrt to reproduce its sqrt");
  const int64_t n = param.numel();
  TORCH_CHECK(param_bf16.scalar_type() == torch::kBFloat16 && param_bf16.is_contiguous() &&
              param_bf16.numel() == n, "param_bf16 must be a contiguous bf16 tensor like param");
  int64_t covered = 0;
  for (const auto& gi : grads) {
    TORCH_CHECK(gi.scalar_type() == torch::kBFloat16 && gi.device().is_cpu() && gi.is_non_overlapping_and_dense(),
                "gradients must be dense bf16 CPU tensors");
    covered += gi.numel();
  }
  TORCH_CHECK(covered == n, "the gradients must cover the flat tensor");
  float* p = param.data_ptr<float>();
  float* g = grad.data_ptr<float>();
  float* sa = square_avg.data_ptr<float>();
  uint16_t* pb = (uint16_t*)param_bf16.data_ptr();
  const StepScalars scalars(lr, alpha, eps);
  int64_t off = 0;  // where this gradient's parameter starts in the flat tensor
  for (const auto& gi : grads) {
    const uint16_t* src = (const uint16_t*)gi.data_ptr();
    const int64_t m = gi.numel();
    for (int64_t b0 = 0; b0 < m; b0 += kBlock) {
      const int64_t k = std::min<int64_t>(kBlock, m - b0), at = off + b0;
      widen_plus_zero(src + b0, g + at, k);
      step_range(p + at, g + at, sa + at, k, scalars);
      round_to_bf16(p + at, pb + at, k);
    }
    off += m;
  }
  for (auto* t : {&param, &grad, &square_avg, &param_bf16}) t->unsafeGetTensorImpl()->bump_version();
}

// True when this build can run rmsprop_step: torch's MKL sqrt is there to reproduce.
bool rmsprop_ready() { return vmsSqrt != nullptr; }

