// The gradients of one "conv -> 2x2 max-pool -> ReLU" layer in float32, taken only where the
// gradient is not zero (loaded with fast_path.cpp by dqnrobot/agent/engine/kernels.py; used by the
// fp32 engine's layers, engine/ops.py).
//
// Why: a 2x2 max-pool passes its output's gradient to one input of each window, and the ReLU cuts
// it where the maximum is <= 0, so at most 1/4 of the convolution output's gradient is non-zero.
// The operators (pool backward, then oneDNN's dense convolution backward) multiply the other 3/4
// by zero: on an AVX2 core that is ~17 ms of a ~50 ms update (docs/choices/speed.md). Here each
// pooled output that passed the ReLU adds its gradient times its input patch to the weight
// gradient (and its gradient times the weights to the input's), and nothing else is computed.
//
// The sums are the same sums in another order, so the bits are float32's, not oneDNN's; the
// self-check (engine/checks.py, "pooled_grads") holds them to float32's rounding bound against a
// float64 reference. The order is fixed (batch element, filter, window), so the same inputs give
// the same bits every time. Plain loops over contiguous rows: the compiler vectorises them for
// the host's ISA (-O3 -march=native: AVX2 + FMA, AVX-512, NEON).
//
// Layout (channels-last memory of the logical NCHW tensors):
//   x       (B, H, W, C)        the layer's input
//   weight  (O, K, K, C)        the convolution's weights
//   grad    (B, Ho, Wo, O)      the gradient of the pooled, ReLU'd output, Ho = (H - K + 1) / 2
//   argmax  (B, Ho, Wo, O)      pool_relu_fwd's code: 0..3 the window's (dy, dx) = (k / 2, k % 2)
//                               that took the maximum, 4 the ReLU cut it (no gradient)
#include <torch/types.h>  // not torch/extension.h, a third of its compile time: fast_path.cpp binds
#include <algorithm>
#include <cstdint>
#include <vector>

namespace {

struct Geometry {
  int64_t B, C, H, W, O, K, Ho, Wo;
  int64_t row() const { return W * C; }      // floats from one input row to the next
  int64_t patch_row() const { return K * C; }  // contiguous floats of one patch row
  int64_t filter() const { return K * K * C; }
};

// dst[j] += sum_i g[i] * src_i[j] over j < n, four sources per pass (one load and store of dst
// per four products), the rest one at a time.
inline void axpy_rows(float* __restrict dst, const float* const* src, const float* g, int64_t count,
                      int64_t n) {
  int64_t i = 0;
  for (; i + 4 <= count; i += 4) {
    const float* __restrict s0 = src[i];
    const float* __restrict s1 = src[i + 1];
    const float* __restrict s2 = src[i + 2];
    const float* __restrict s3 = src[i + 3];
    const float g0 = g[i], g1 = g[i + 1], g2 = g[i + 2], g3 = g[i + 3];
    for (int64_t j = 0; j < n; ++j) dst[j] += (g0 * s0[j] + g1 * s1[j]) + (g2 * s2[j] + g3 * s3[j]);
  }
  for (; i < count; ++i) {
    const float* __restrict s = src[i];
    const float gi = g[i];
    for (int64_t j = 0; j < n; ++j) dst[j] += gi * s[j];
  }
}

// The passed windows of batch element b, per filter: offset[o * windows + i] is the i-th one's
// patch offset in x[b], g[o * windows + i] its gradient, count[o] how many; their gradients are
// summed in window order, and that sum is added to gb[o]. One pass over the (window, filter) codes as they lie in memory,
// without a branch (each entry is written, the count moves only for a passed one): whether a
// window passed is a coin flip, and a mispredicted branch per window cost more than the products.
struct Passed {
  std::vector<int64_t> offset, count;
  std::vector<float> g, bias;
  Passed(const Geometry& s)
      : offset(s.O * s.Ho * s.Wo), count(s.O), g(s.O * s.Ho * s.Wo), bias(s.O) {}
  const int64_t* offsets(const Geometry& s, int64_t o) const { return offset.data() + o * s.Ho * s.Wo; }
  const float* grads(const Geometry& s, int64_t o) const { return g.data() + o * s.Ho * s.Wo; }
};

void passed_windows(const Geometry& s, int64_t b, const float* grad, const uint8_t* argmax,
                    Passed& p, float* gb) {
  const int64_t windows = s.Ho * s.Wo;
  std::fill(p.count.begin(), p.count.end(), 0);
  std::fill(p.bias.begin(), p.bias.end(), 0.0f);
  for (int64_t oh = 0; oh < s.Ho; ++oh)
    for (int64_t ow = 0; ow < s.Wo; ++ow) {
      const int64_t at = ((b * s.Ho + oh) * s.Wo + ow) * s.O;
      for (int64_t o = 0; o < s.O; ++o) {
        const int64_t k = argmax[at + o];
        const bool passed = k < 4;
        const int64_t slot = o * windows + p.count[o];
        p.offset[slot] = ((2 * oh + (k >> 1)) * s.W + 2 * ow + (k & 1)) * s.C;
        p.g[slot] = grad[at + o];
        p.bias[o] += passed ? grad[at + o] : 0.0f;
        p.count[o] += passed;
      }
    }
  for (int64_t o = 0; o < s.O; ++o) gb[o] += p.bias[o];
}

// gw[o] += sum over the windows of each batch element whose maximum passed: g * patch; gb[o] +=
// g. Per (b, o) the filter's gradient (K*K*C floats) stays in L1 while its windows are summed, and
// that sum is added to gw[o]: every weight and bias gradient is a sum over batch elements of
// sums over one element's windows, whatever the path, which is what bounds its rounding
// (engine/checks.py, pooled_grads_outside_bound).
void weight_grads(const Geometry& s, const float* x, const float* grad, const uint8_t* argmax,
                  float* gw, float* gb) {
  Passed passed(s);
  std::vector<const float*> src(s.Ho * s.Wo);
  std::vector<float> partial(s.filter());
  for (int64_t b = 0; b < s.B; ++b) {
    const float* xb = x + b * s.H * s.row();
    passed_windows(s, b, grad, argmax, passed, gb);
    for (int64_t o = 0; o < s.O; ++o) {
      const int64_t n = passed.count[o];
      const int64_t* offset = passed.offsets(s, o);
      std::fill(partial.begin(), partial.end(), 0.0f);
      for (int64_t kh = 0; kh < s.K; ++kh) {
        for (int64_t i = 0; i < n; ++i) src[i] = xb + offset[i] + kh * s.row();
        axpy_rows(partial.data() + kh * s.patch_row(), src.data(), passed.grads(s, o), n,
                  s.patch_row());
      }
      float* __restrict filter = gw + o * s.filter();
      for (int64_t j = 0; j < s.filter(); ++j) filter[j] += partial[j];
    }
  }
}

// weight_grads for a filter of a few patch rows of KC floats each (the first layer's: 8 rows of
// 8 x 2 channels): four rows at a time are summed over all windows in a local accumulator the
// compiler keeps in vector registers, then added to the filter once. Measured 2.5x the generic
// loop's speed at this shape (rows of 16 floats leave it mostly loop overhead).
template <int64_t K, int64_t KC>
void weight_grads_short_rows(const Geometry& s, const float* x, const float* grad,
                             const uint8_t* argmax, float* gw, float* gb) {
  constexpr int64_t kRows = 4;
  static_assert(K % kRows == 0, "whole blocks of rows only: a partial one spills the accumulator");
  const int64_t row = s.row();
  Passed passed(s);
  for (int64_t b = 0; b < s.B; ++b) {
    const float* xb = x + b * s.H * row;
    passed_windows(s, b, grad, argmax, passed, gb);
    for (int64_t o = 0; o < s.O; ++o) {
      const int64_t n = passed.count[o];
      const int64_t* offset = passed.offsets(s, o);
      const float* g = passed.grads(s, o);
      for (int64_t kh0 = 0; kh0 < K; kh0 += kRows) {
        float acc[kRows * KC] = {};
        for (int64_t i = 0; i < n; ++i) {
          const float* __restrict p = xb + offset[i] + kh0 * row;
          const float gi = g[i];
          for (int64_t r = 0; r < kRows; ++r)
            for (int64_t j = 0; j < KC; ++j) acc[r * KC + j] += gi * p[r * row + j];
        }
        float* __restrict filter = gw + o * s.filter() + kh0 * KC;
        for (int64_t j = 0; j < kRows * KC; ++j) filter[j] += acc[j];
      }
    }
  }
}

// gx[b, h + kh, w + kw, :] += g * weight[o, kh, kw, :] for each window's passed maximum at (h, w):
// the filters that chose the same input position are added to its rows four at a time.
void input_grads(const Geometry& s, const float* weight, const float* grad, const uint8_t* argmax,
                 float* gx) {
  const int64_t windows = s.Ho * s.Wo;
  std::vector<float> g(s.O);
  std::vector<int64_t> filters(s.O);
  std::vector<const float*> src(s.O);
  for (int64_t b = 0; b < s.B; ++b) {
    float* gxb = gx + b * s.H * s.row();
    for (int64_t win = 0; win < windows; ++win) {
      const int64_t at = (b * windows + win) * s.O;
      for (uint8_t k = 0; k < 4; ++k) {
        int64_t n = 0;
        for (int64_t o = 0; o < s.O; ++o) {  // branch-free, as passed_windows
          filters[n] = o;
          g[n] = grad[at + o];
          n += argmax[at + o] == k;
        }
        if (n == 0) continue;
        const int64_t h = 2 * (win / s.Wo) + (k >> 1), w = 2 * (win % s.Wo) + (k & 1);
        for (int64_t kh = 0; kh < s.K; ++kh) {
          for (int64_t i = 0; i < n; ++i) src[i] = weight + filters[i] * s.filter() + kh * s.patch_row();
          axpy_rows(gxb + ((h + kh) * s.W + w) * s.C, src.data(), g.data(), n, s.patch_row());
        }
      }
    }
  }
}

}  // namespace

// The gradients of relu(max_pool2d(conv2d(x, weight, bias), 2)) for the pooled output's gradient
// ``grad`` and pool_relu_fwd's ``argmax`` of that convolution: [input grad (empty unless
// want_input_grad), weight grad, bias grad], float32, channels-last like x and weight.
std::vector<torch::Tensor> pooled_conv_grads(torch::Tensor x, torch::Tensor weight, torch::Tensor grad,
                                             torch::Tensor argmax, bool want_input_grad) {
  const auto cl = at::MemoryFormat::ChannelsLast;
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == torch::kFloat && x.dim() == 4 &&
              x.is_contiguous(cl), "x must be a float32 channels-last (B, C, H, W) CPU tensor");
  TORCH_CHECK(weight.scalar_type() == torch::kFloat && weight.dim() == 4 && weight.is_contiguous(cl) &&
              weight.size(1) == x.size(1) && weight.size(2) == weight.size(3),
              "weight must be a float32 channels-last (O, C, K, K) tensor over x's channels");
  Geometry s{x.size(0), x.size(1), x.size(2), x.size(3), weight.size(0), weight.size(2), 0, 0};
  TORCH_CHECK(s.H >= s.K + 1 && s.W >= s.K + 1, "x is too small for the convolution and its pool");
  s.Ho = (s.H - s.K + 1) / 2;
  s.Wo = (s.W - s.K + 1) / 2;
  grad = grad.contiguous(cl);
  TORCH_CHECK(grad.scalar_type() == torch::kFloat &&
              grad.sizes() == torch::IntArrayRef({s.B, s.O, s.Ho, s.Wo}),
              "grad must be float32 (B, O, Ho, Wo) for x and weight");
  TORCH_CHECK(argmax.scalar_type() == torch::kUInt8 && argmax.is_contiguous() &&
              argmax.sizes() == torch::IntArrayRef({s.B, s.Ho, s.Wo, s.O}),
              "argmax must be pool_relu_fwd's uint8 (B, Ho, Wo, O)");
  // torch::zeros ignores the options' memory format; empty honours it
  auto gw = torch::empty({s.O, s.C, s.K, s.K}, weight.options().memory_format(cl)).zero_();
  auto gb = torch::zeros({s.O}, weight.options().memory_format(at::MemoryFormat::Contiguous));
  const float* g = grad.data_ptr<float>();
  const uint8_t* am = argmax.data_ptr<uint8_t>();
  if (s.K == 8 && s.patch_row() == 16)  // the first layer's 8x8 filters over 2 frames
    weight_grads_short_rows<8, 16>(s, x.data_ptr<float>(), g, am, gw.data_ptr<float>(), gb.data_ptr<float>());
  else
    weight_grads(s, x.data_ptr<float>(), g, am, gw.data_ptr<float>(), gb.data_ptr<float>());
  torch::Tensor gx;
  if (want_input_grad) {
    gx = torch::empty({s.B, s.C, s.H, s.W}, x.options().memory_format(cl)).zero_();
    input_grads(s, weight.data_ptr<float>(), g, am, gx.data_ptr<float>());
  }
  return {gx, gw, gb};
}
