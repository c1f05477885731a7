// The in-op preparation of the gated delta rule's inputs (kernels.md §2), fused into one
// pass on CUDA: the per-head L2 norm of q and k (use_qk_l2norm_in_kernel) and the decay
// from the raw gate, g ← −exp(A_log[h]) · softplus(g + dt_bias[h, k]).
//
// As PyTorch elementwise ops these are ~10 passes over [B, T, H, K] fp32 tensors (≈ 145 MB
// each at the release's 35,490-token chunk, so ≈ 1 ms on an H100, as much as the
// recurrence itself); here q, k and g are read once and q̂, k̂, g_eff written once.
//
// One warp per (token, head) row; lane l holds channels l, l + 32, … (K ≤ 256), the row sums
// of the norms are warp shuffles. Same arithmetic as the Python path
// (reference.gated_delta.l2_normalize / gate_from_logits): fp32, x · rsqrt(Σx² + 1e-6),
// outputs q̂, k̂ in q's dtype and g_eff in fp32. The backward is PyTorch
// (horizonstream_kernels/gated_delta.py), recomputing from the saved inputs.
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>

namespace horizonstream::cuda::gdp {
namespace {

constexpr int kMaxK = 256;
constexpr int kPerLane = kMaxK / 32;
constexpr int kWarps = 8;
constexpr float kNormEps = 1e-6f;

__device__ __forceinline__ float warp_sum(float x) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) x += __shfl_xor_sync(0xffffffffu, x, o);
  return x;
}

// x̂ = x · rsqrt(Σ x² + eps) of one row, in place in registers (channels ≥ K hold 0).
__device__ __forceinline__ void normalize_row(float (&x)[kPerLane]) {
  float ss = 0.f;
#pragma unroll
  for (int m = 0; m < kPerLane; ++m) ss = fmaf(x[m], x[m], ss);
  const float r = rsqrtf(warp_sum(ss) + kNormEps);
#pragma unroll
  for (int m = 0; m < kPerLane; ++m) x[m] *= r;
}

__device__ __forceinline__ float softplus(float x) {
  // log(1 + e^x), as torch.nn.functional.softplus (threshold 20: x itself above it)
  return x > 20.f ? x : log1pf(expf(x));
}

template <typename T, typename G>
__global__ void __launch_bounds__(kWarps * 32) prepare_kernel(
    const T* __restrict__ q, const T* __restrict__ k, const G* __restrict__ g,
    const float* __restrict__ A_log, const float* __restrict__ dt_bias, int64_t rows, int H, int K,
    bool l2norm, bool gate, T* __restrict__ qn, T* __restrict__ kn, float* __restrict__ g_eff) {
  const int lane = static_cast<int>(threadIdx.x) & 31;
  const int64_t row = static_cast<int64_t>(blockIdx.x) * kWarps + (threadIdx.x >> 5);
  if (row >= rows) return;  // whole warps leave together: the shuffles below see all lanes
  const int h = static_cast<int>(row % H);
  const int64_t base = row * K;
  if (l2norm) {
    float xq[kPerLane], xk[kPerLane];
#pragma unroll
    for (int m = 0; m < kPerLane; ++m) {
      const int c = lane + 32 * m;
      xq[m] = c < K ? static_cast<float>(q[base + c]) : 0.f;
      xk[m] = c < K ? static_cast<float>(k[base + c]) : 0.f;
    }
    normalize_row(xq);
    normalize_row(xk);
#pragma unroll
    for (int m = 0; m < kPerLane; ++m) {
      const int c = lane + 32 * m;
      if (c < K) {
        qn[base + c] = static_cast<T>(xq[m]);
        kn[base + c] = static_cast<T>(xk[m]);
      }
    }
  }
  if (gate) {
    const float neg_a = -expf(A_log[h]);
#pragma unroll
    for (int m = 0; m < kPerLane; ++m) {
      const int c = lane + 32 * m;
      if (c < K) {
        float u = static_cast<float>(g[base + c]);
        if (dt_bias) u += dt_bias[h * K + c];
        g_eff[base + c] = neg_a * softplus(u);
      }
    }
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> gated_delta_prepare_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& g_,
    const std::optional<at::Tensor>& A_log_, const std::optional<at::Tensor>& dt_bias_, bool l2norm,
    bool gate) {
  constexpr const char* op = "gated_delta_prepare";
  TORCH_CHECK(q_.dim() == 4 && k_.sizes() == q_.sizes() && g_.sizes() == q_.sizes(), op,
              ": q, k, g must be [B, T, H, K] of one shape");
  TORCH_CHECK(q_.scalar_type() == k_.scalar_type(), op, ": q and k must share a dtype");
  TORCH_CHECK(q_.scalar_type() == at::kFloat || q_.scalar_type() == at::kHalf ||
                  q_.scalar_type() == at::kBFloat16,
              op, ": the CUDA kernel takes float32, float16 or bfloat16 q and k, got ", q_.scalar_type());
  const auto gt = g_.scalar_type();
  TORCH_CHECK(!gate || gt == at::kFloat || gt == at::kHalf || gt == at::kBFloat16, op,
              ": g must be float32, float16 or bfloat16 on CUDA, got ", gt);
  const int64_t H = q_.size(2), K = q_.size(3);
  TORCH_CHECK(K >= 1 && K <= kMaxK, op, ": the CUDA kernel supports 1 <= K <= 256, got K=", K);
  TORCH_CHECK(!gate || (A_log_.has_value() && A_log_->defined()), op, ": the gate needs A_log");
  for (const at::Tensor* x : {&k_, &g_})
    TORCH_CHECK(x->device() == q_.device(), op, ": q, k, g must be on ", q_.device());
  const c10::cuda::CUDAGuard guard(q_.device());
  // q and k are read only for the norm: no copies of them for a gate-only call
  const at::Tensor q = l2norm ? q_.contiguous() : q_, k = l2norm ? k_.contiguous() : k_;
  at::Tensor A_log, dt_bias;
  if (gate) {
    TORCH_CHECK(A_log_->device() == q.device(), op, ": A_log must be on ", q.device());
    A_log = A_log_->to(at::kFloat).contiguous();
    TORCH_CHECK(A_log.numel() == H, op, ": A_log must have H = ", H, " entries");
    if (dt_bias_.has_value() && dt_bias_->defined()) {
      TORCH_CHECK(dt_bias_->device() == q.device(), op, ": dt_bias must be on ", q.device());
      dt_bias = dt_bias_->to(at::kFloat).contiguous();
      TORCH_CHECK(dt_bias.numel() == H * K, op, ": dt_bias must have H·K = ", H * K, " entries");
    }
  }
  // outputs that were not asked for are empty (an op's outputs may not alias its inputs)
  at::Tensor qn = l2norm ? at::empty_like(q) : at::empty({0}, q.options());
  at::Tensor kn = l2norm ? at::empty_like(k) : at::empty({0}, k.options());
  at::Tensor g_eff = gate ? at::empty(q.sizes(), q.options().dtype(at::kFloat))
                          : at::empty({0}, q.options().dtype(at::kFloat));
  const int64_t rows = q.numel() / K;
  if (rows == 0 || (!l2norm && !gate)) return {qn, kn, g_eff};
  // g is read in its own dtype when it is q's, else converted to fp32 once (not at all
  // when the gate is off: the kernel does not read it then)
  const bool native = !gate || g_.scalar_type() == q.scalar_type();
  const at::Tensor g = !gate ? q : (native ? g_.contiguous() : g_.to(at::kFloat).contiguous());
  const dim3 grid(static_cast<unsigned>((rows + kWarps - 1) / kWarps));
  auto launch = [&](auto t_tag, auto g_tag) {
    using T = decltype(t_tag);
    using G = decltype(g_tag);
    prepare_kernel<T, G><<<grid, kWarps * 32, 0, c10::cuda::getCurrentCUDAStream()>>>(
        l2norm ? q.data_ptr<T>() : nullptr, l2norm ? k.data_ptr<T>() : nullptr, g.data_ptr<G>(), gate ? A_log.data_ptr<float>() : nullptr,
        dt_bias.defined() ? dt_bias.data_ptr<float>() : nullptr, rows, static_cast<int>(H),
        static_cast<int>(K), l2norm, gate, l2norm ? qn.data_ptr<T>() : nullptr,
        l2norm ? kn.data_ptr<T>() : nullptr, gate ? g_eff.data_ptr<float>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  auto by_gate = [&](auto t_tag) {
    using T = decltype(t_tag);
    if (native) launch(T{}, T{});
    else launch(T{}, float{});
  };
  switch (q.scalar_type()) {
    case at::kFloat: by_gate(float{}); break;
    case at::kHalf: by_gate(at::Half{}); break;
    default: by_gate(at::BFloat16{}); break;
  }
  return {qn, kn, g_eff};
}

}  // namespace
}  // namespace horizonstream::cuda::gdp

TORCH_LIBRARY_IMPL(horizonstream, CUDA, m) {
  m.impl("gated_delta_prepare", &horizonstream::cuda::gdp::gated_delta_prepare_cuda);
}
