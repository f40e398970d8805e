// The fast path's hand-written CPU kernels (loaded by dqnrobot/agent/engine/kernels.py with
// torch.utils.cpp_extension, compiled on first use). All give the PyTorch operators' numbers bit
// for bit (tests/test_kernels.py); they only skip work and memory traffic.
//
// 1. pool_relu_fwd / pool_relu_bwd: fused 2x2 max-pool (stride 2, floor) + ReLU on channels-last
//    tensors. ATen's max-pool of the 32x23x43 first-conv activation, its backward (a zero fill
//    plus a scatter through int64 indices) and the separate ReLU and its backward cost ~2.5 ms of
//    an ~11 ms update (docs/choices/speed.md). Here one pass reads a window's four inputs and
//    writes relu(max) and a one-byte argmax; the backward writes every input gradient once.
//    relu(maxpool(x)) == maxpool(relu(x)); the first of equal maxima in the order (0,0), (0,1),
//    (1,0), (1,1) takes the gradient, as in ATen, and relu'(0) = 0, as in threshold_backward.
//
// 2. unfold_rows: the first convolution's input (2 channels of uint8 pixels) unfolded along the
//    width, so that its weight gradient can run as an 8x1 convolution over 16 channels, which
//    oneDNN computes 2x faster than the 8x8 one over 2 channels, with the same sums.
//
// 3. first_layer_fwd / first_layer_wgrad (first_layer_amx.cpp, built into the same extension): the
//    first convolution, its pool and its ReLU in one AMX pass, and its weight gradient straight
//    from the pooled gradient and the argmax, on CPUs with AMX-BF16.
//
// 4. second_layer_fwd, second_conv_input_grad, second_conv_weight_grad (second_conv_amx.cpp): the
//    second convolution with its pool and ReLU, and its gradients, AMX.
//
// 5. rmsprop_step (rmsprop.cpp): torch.optim.RMSprop's step over the flat parameters in one pass.
//
// 6. linear_fwd, mm_tn, mm_nn (linear_amx.cpp): the fully connected layers' matrix products, AMX.
//
// 7. pooled_conv_grads (pooled_grads.cpp): a conv + pool + ReLU layer's float32 gradients, taken
//    only where the pool and the ReLU let the gradient through (the fp32 engine, any ISA).
// torch/types.h and torch/python.h (the tensor type casters), not torch/extension.h: that adds
// the whole C++ frontend and doubles the compile time of the first build
#include <torch/python.h>
#include <torch/types.h>
#include <cstdint>
#include <cstring>
#include <vector>
#include <cmath>

static inline float bf2f(uint16_t v) { uint32_t u = (uint32_t)v << 16; float f; std::memcpy(&f, &u, 4); return f; }

template <typename T> static inline float tof(T v);
template <> inline float tof<float>(float v) { return v; }
template <> inline float tof<uint16_t>(uint16_t v) { return bf2f(v); }

// x: (B, H, W, C) contiguous (an NHWC tensor's memory); y: (B, Ho, Wo, C); idx: same as y (kIdx).
// __restrict pointers and the argmax as a template switch (not a null test in the loop) let the
// compiler turn the comparisons into vector selects: measured 0.18 ms against 5.5 ms for a
// (32, 32, 23, 43) float32 input on an AVX2 core, whose branches on random-signed activations
// are mispredicted half the time.
template <typename T, bool kIdx>
static void fwd_kernel(const T* __restrict x, T* __restrict y, uint8_t* __restrict idx, int64_t B,
                       int64_t H, int64_t W, int64_t C) {
  const int64_t Ho = H / 2, Wo = W / 2;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t oh = 0; oh < Ho; ++oh)
      for (int64_t ow = 0; ow < Wo; ++ow) {
        const T* __restrict p00 = x + ((b * H + 2 * oh) * W + 2 * ow) * C;
        const T* __restrict p01 = p00 + C;
        const T* __restrict p10 = p00 + W * C;
        const T* __restrict p11 = p10 + C;
        T* __restrict out = y + ((b * Ho + oh) * Wo + ow) * C;
        uint8_t* __restrict io = kIdx ? idx + ((b * Ho + oh) * Wo + ow) * C : nullptr;
        for (int64_t c = 0; c < C; ++c) {
          float v0 = tof<T>(p00[c]), v1 = tof<T>(p01[c]), v2 = tof<T>(p10[c]), v3 = tof<T>(p11[c]);
          float m = v0; uint8_t k = 0; T mv = p00[c];
          // As ATen: a NaN wins the window and ReLU passes it on, but it takes no gradient.
          if (v1 > m || std::isnan(v1)) { m = v1; k = 1; mv = p01[c]; }
          if (v2 > m || std::isnan(v2)) { m = v2; k = 2; mv = p10[c]; }
          if (v3 > m || std::isnan(v3)) { m = v3; k = 3; mv = p11[c]; }
          bool pos = m > 0.f;
          out[c] = (pos || std::isnan(m)) ? mv : T(0);
          if constexpr (kIdx) io[c] = pos ? k : 4;   // 4: the ReLU cut it, no gradient
        }
      }
}

template <typename T>
static void fwd(const T* x, T* y, uint8_t* idx, int64_t B, int64_t H, int64_t W, int64_t C) {
  if (idx) fwd_kernel<T, true>(x, y, idx, B, H, W, C);
  else fwd_kernel<T, false>(x, y, nullptr, B, H, W, C);
}

static void check_input(const torch::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(x.dim() == 4, name, " must be (B, C, H, W)");
  TORCH_CHECK(x.scalar_type() == torch::kBFloat16 || x.scalar_type() == torch::kFloat,
              name, " must be bfloat16 or float32");
  TORCH_CHECK(x.is_contiguous(at::MemoryFormat::ChannelsLast), name, " must be channels-last");
}

std::vector<torch::Tensor> pool_relu_fwd(torch::Tensor x, bool want_idx) {
  // x logical (B, C, H, W) in channels_last memory
  check_input(x, "x");
  TORCH_CHECK(x.size(2) >= 2 && x.size(3) >= 2, "x must be at least 2x2");
  auto B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  auto y = torch::empty({B, C, H / 2, W / 2}, x.options().memory_format(at::MemoryFormat::ChannelsLast));
  torch::Tensor idx;
  if (want_idx) idx = torch::empty({B, H / 2, W / 2, C}, x.options().dtype(torch::kUInt8));
  if (x.scalar_type() == torch::kBFloat16)
    fwd<uint16_t>((const uint16_t*)x.data_ptr(), (uint16_t*)y.data_ptr(), want_idx ? idx.data_ptr<uint8_t>() : nullptr, B, H, W, C);
  else
    fwd<float>(x.data_ptr<float>(), y.data_ptr<float>(), want_idx ? idx.data_ptr<uint8_t>() : nullptr, B, H, W, C);
  return {y, idx};
}

template <typename T>
static void bwd_kernel(const T* __restrict gy, const uint8_t* __restrict idx, T* __restrict gx, int64_t B, int64_t H, int64_t W, int64_t C) {
  const int64_t Ho = H / 2, Wo = W / 2;
  for (int64_t b = 0; b < B; ++b)
    for (int64_t h = 0; h < H; ++h) {
      T* row = gx + (b * H + h) * W * C;
      if (h >= 2 * Ho) { std::memset(row, 0, W * C * sizeof(T)); continue; }
      const int64_t oh = h / 2, dy = h % 2;
      for (int64_t w = 0; w < W; ++w) {
        T* o = row + w * C;
        if (w >= 2 * Wo) { std::memset(o, 0, C * sizeof(T)); continue; }
        const int64_t ow = w / 2, k = dy * 2 + (w % 2);
        const T* g = gy + ((b * Ho + oh) * Wo + ow) * C;
        const uint8_t* ix = idx + ((b * Ho + oh) * Wo + ow) * C;
        for (int64_t c = 0; c < C; ++c) o[c] = (ix[c] == k) ? g[c] : T(0);
      }
    }
}

torch::Tensor pool_relu_bwd(torch::Tensor gy, torch::Tensor idx, int64_t H, int64_t W) {
  gy = gy.contiguous(at::MemoryFormat::ChannelsLast);
  check_input(gy, "grad");
  auto B = gy.size(0), C = gy.size(1);
  TORCH_CHECK(gy.size(2) == H / 2 && gy.size(3) == W / 2, "grad does not fit a 2x2 pool of HxW");
  TORCH_CHECK(idx.scalar_type() == torch::kUInt8 && idx.is_contiguous() &&
              idx.sizes() == torch::IntArrayRef({B, H / 2, W / 2, C}), "idx does not fit grad");
  auto gx = torch::empty({B, C, H, W}, gy.options().memory_format(at::MemoryFormat::ChannelsLast));
  if (gy.scalar_type() == torch::kBFloat16)
    bwd_kernel<uint16_t>((const uint16_t*)gy.data_ptr(), idx.data_ptr<uint8_t>(), (uint16_t*)gx.data_ptr(), B, H, W, C);
  else
    bwd_kernel<float>(gy.data_ptr<float>(), idx.data_ptr<uint8_t>(), gx.data_ptr<float>(), B, H, W, C);
  return gx;
}

// Row unfold of uint8 frames for the first convolution: out[b, h, x, c * k + j] =
// table[x[b, c, h, x + j]] (bf16), i.e. the (B, C * k, H, W - k + 1) channels-last input of an
// equivalent k x 1 convolution. ``table`` maps a pixel 0..255 to its scaled bf16 value; the caller
// builds it with the very torch ops of the operators' path, so the values are the same bits.
torch::Tensor unfold_rows(torch::Tensor x, torch::Tensor table, int64_t k) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == torch::kUInt8 && x.dim() == 4,
              "x must be a (B, C, H, W) uint8 CPU tensor");
  TORCH_CHECK(table.scalar_type() == torch::kBFloat16 && table.numel() == 256 &&
              table.is_contiguous(), "table must be 256 contiguous bf16 values");
  x = x.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3), Wo = W - k + 1;
  TORCH_CHECK(k >= 1 && Wo >= 1, "k must be in [1, W]");
  auto out = torch::empty({B, C * k, H, Wo},
                          table.options().memory_format(at::MemoryFormat::ChannelsLast));
  const uint8_t* src = x.data_ptr<uint8_t>();
  const uint16_t* lut = (const uint16_t*)table.data_ptr();
  uint16_t* dst = (uint16_t*)out.data_ptr();
  const int64_t CK = C * k;
  std::vector<uint16_t> scaled(W);
  for (int64_t b = 0; b < B; ++b)
    for (int64_t h = 0; h < H; ++h) {
      uint16_t* row = dst + (b * H + h) * Wo * CK;
      for (int64_t c = 0; c < C; ++c) {
        // Scale the W pixels of this row once, then copy k of them per output position.
        const uint8_t* in = src + ((b * C + c) * H + h) * W;
        for (int64_t xi = 0; xi < W; ++xi) scaled[xi] = lut[in[xi]];
        for (int64_t xo = 0; xo < Wo; ++xo)
          std::memcpy(row + xo * CK + c * k, scaled.data() + xo, k * sizeof(uint16_t));
      }
    }
  return out;
}

// uint8 frames (B, C, H, W) -> their scaled bf16 values in channels-last memory, in one pass
// (what ``x.to(bf16) * scale`` then ``.contiguous(channels_last)`` do in three).
torch::Tensor scale_pixels(torch::Tensor x, torch::Tensor table) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == torch::kUInt8 && x.dim() == 4,
              "x must be a (B, C, H, W) uint8 CPU tensor");
  TORCH_CHECK(table.scalar_type() == torch::kBFloat16 && table.numel() == 256 &&
              table.is_contiguous(), "table must be 256 contiguous bf16 values");
  x = x.contiguous();
  const int64_t B = x.size(0), C = x.size(1), HW = x.size(2) * x.size(3);
  auto out = torch::empty({B, C, x.size(2), x.size(3)},
                          table.options().memory_format(at::MemoryFormat::ChannelsLast));
  const uint8_t* src = x.data_ptr<uint8_t>();
  const uint16_t* lut = (const uint16_t*)table.data_ptr();
  uint16_t* dst = (uint16_t*)out.data_ptr();
  for (int64_t b = 0; b < B; ++b)
    for (int64_t c = 0; c < C; ++c) {
      const uint8_t* in = src + (b * C + c) * HW;
      uint16_t* o = dst + b * HW * C + c;
      for (int64_t i = 0; i < HW; ++i) o[i * C] = lut[in[i]];
    }
  return out;
}

// first_layer_amx.cpp (built into the same extension)
bool first_layer_ready();
std::vector<torch::Tensor> first_layer_fwd(torch::Tensor pixels, torch::Tensor weight, torch::Tensor bias,
                                           bool want_argmax);
std::vector<torch::Tensor> first_layer_wgrad(torch::Tensor pixels, torch::Tensor grad_pooled, torch::Tensor argmax);
// second_conv_amx.cpp
torch::Tensor second_conv_input_grad(torch::Tensor grad_out, torch::Tensor weight);
std::vector<torch::Tensor> second_conv_weight_grad(torch::Tensor x, torch::Tensor grad_out);
std::vector<torch::Tensor> second_layer_fwd(torch::Tensor x, torch::Tensor weight, torch::Tensor bias,
                                            bool want_argmax);
// linear_amx.cpp
torch::Tensor linear_fwd(torch::Tensor x, torch::Tensor W, torch::Tensor bias);
torch::Tensor mm_tn(torch::Tensor g, torch::Tensor h);
torch::Tensor mm_nn(torch::Tensor g, torch::Tensor W);
// pooled_grads.cpp
std::vector<torch::Tensor> pooled_conv_grads(torch::Tensor x, torch::Tensor weight, torch::Tensor grad,
                                             torch::Tensor argmax, bool want_input_grad);
// rmsprop.cpp
bool rmsprop_ready();
void rmsprop_step(torch::Tensor param, torch::Tensor grad, torch::Tensor square_avg, double lr, double alpha,
                  double eps);
void rmsprop_step_bf16_grads(torch::Tensor param, torch::Tensor grad, torch::Tensor square_avg,
                             std::vector<torch::Tensor> grads, torch::Tensor param_bf16, double lr,
                             double alpha, double eps);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("first_layer_ready", &first_layer_ready, "whether first_layer_fwd can run here (AMX)");
  m.def("first_layer_fwd", &first_layer_fwd, "uint8 frames -> pool_relu(conv1) bf16 NHWC + argmax, AMX");
  m.def("first_layer_wgrad", &first_layer_wgrad, "weight and bias gradients of first_layer_fwd, AMX");
  m.def("second_conv_input_grad", &second_conv_input_grad, "input gradient of the second conv, AMX");
  m.def("second_conv_weight_grad", &second_conv_weight_grad, "weight and bias gradients of the second conv, AMX");
  m.def("second_layer_fwd", &second_layer_fwd, "pool_relu(conv2) bf16 NHWC + argmax, AMX");
  m.def("linear_fwd", &linear_fwd, "addmm(bias, x, W.t()) of bf16 (M, K), (N, K), (N,), AMX");
  m.def("mm_tn", &mm_tn, "g.t().mm(h) of bf16 (M, N), (M, K), AMX");
  m.def("mm_nn", &mm_nn, "g.mm(W) of bf16 (M, N), (N, K), AMX");
  m.def("rmsprop_ready", &rmsprop_ready, "whether rmsprop_step can reproduce torch's sqrt here");
  m.def("rmsprop_step", &rmsprop_step, "torch's RMSprop step in one pass, in place");
  m.def("rmsprop_step_bf16_grads", &rmsprop_step_bf16_grads,
        "grad = 0 + bf16 gradients, rmsprop_step, the bf16 copy of the new parameters: one pass");
  m.def("scale_pixels", &scale_pixels, "uint8 frames -> scaled bf16, channels-last");
  m.def("unfold_rows", &unfold_rows, "uint8 frames -> bf16 row-unfolded NHWC conv input");
  m.def("pool_relu_fwd", &pool_relu_fwd, "relu(max_pool2d(x, 2)) and argmax bytes, NHWC");
  m.def("pooled_conv_grads", &pooled_conv_grads,
        "float32 input, weight and bias gradients of pool_relu(conv2d) from the pooled gradient");
  m.def("pool_relu_bwd", &pool_relu_bwd, "gradient of pool_relu_fwd w.r.t. x, NHWC");
}
