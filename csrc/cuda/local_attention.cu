// CUDA operators of geometric local attention and 3D RoPE (kernels.md §3–§4).
//
// One call of local_attention_fwd is three small launches and the attention kernel:
//   1. plan_kernel   per query block, the key range [lo, hi) its rows can see (binary search
//                    over the sorted frame ids, on the device: no host round trip).
//   2. prep_kernel   q and k rotated by their positions, fp32 split into bf16 hi/lo planes,
//                    rows padded to 64/128 channels, laid out [parts, B, H, N, Dpad]. Skipped
//                    for an operand that needs none of it (bf16/fp16 v, D ∈ {64, 128}): the
//                    kernel then reads the caller's tensor.
//   3. fwd_kernel    (local_attention_kernels.cuh).
//
// Where the rotation happens (the issue asks for "tiles rotated as they are loaded"): a key
// tile is loaded by every query block that sees it — W·P/BM ≈ 107 blocks at F=21, P=1374,
// W=10 — and rotating it there recomputes 64 × D/2 sincos per visit. The cos/sin work per
// tile (2 MUFU ops per pair) would add ~50% to the exp2 work of the softmax, which already
// bounds this kernel at D = 64. So k is rotated once per call by prep_kernel (one read and
// one write of k: ~1% of the attention time at the training shapes), and q with it (its
// single load would allow rotation in the kernel, but one code path for all operands keeps
// every tile a plain cp.async copy). No cos/sin table is ever stored: angles come from
// the integer positions in both places. Streaming callers pass the cached keys unrotated
// with their positions (local_attention's docstring); they are rotated by the same pass.
//
// Backward: prep (q, k rotated; dO' = gate·dO with delta = rowsum(dO ⊙ o) from the same
// pass), plan (key ranges per query block and query ranges per key block), then dkdv_kernel
// and dq_kernel; dq and dk are rotated back in their epilogues.
#include <ATen/ATen.h>
#include <ATen/Context.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <optional>
#include <type_traits>

#include "cuda/local_attention.cuh"
#include "cuda/env_choice.h"

namespace horizonstream::cuda::la {

extern template void launch_forward<float>(const FwdArgs&, int, int, Fwd128, cudaStream_t);
extern template void launch_forward<__nv_bfloat16>(const FwdArgs&, int, int, Fwd128, cudaStream_t);
extern template void launch_forward<__half>(const FwdArgs&, int, int, Fwd128, cudaStream_t);
extern template void launch_backward<float>(const BwdArgs&, int, int, cudaStream_t);
extern template void launch_backward<__nv_bfloat16>(const BwdArgs&, int, int, cudaStream_t);
extern template void launch_backward<__half>(const BwdArgs&, int, int, cudaStream_t);

namespace {

constexpr int kMaxHeadDim = 128;

// ---------------------------------------------------------------------------------------
// Device passes

// First index in a[0..n) with a > v (a sorted).
__device__ int upper_bound(const int32_t* a, int n, int64_t v) {
  int lo = 0, hi = n;
  while (lo < hi) {
    const int mid = (lo + hi) / 2;
    if (static_cast<int64_t>(a[mid]) > v) hi = mid;
    else lo = mid + 1;
  }
  return lo;
}

// First index in a[0..n) with a >= v.
__device__ int lower_bound(const int32_t* a, int n, int64_t v) {
  int lo = 0, hi = n;
  while (lo < hi) {
    const int mid = (lo + hi) / 2;
    if (static_cast<int64_t>(a[mid]) >= v) hi = mid;
    else lo = mid + 1;
  }
  return lo;
}

// Query block [i0, i1) sees keys [lo, hi): lo = first key with kf > qf[i0] − W, hi = first key
// with kf > qf[i1 − 1]. Key block [j0, j1) is seen by queries [lo, hi): lo = first query with
// qf ≥ kf[j0], hi = first query with qf ≥ kf[j1 − 1] + W (query i sees key j iff
// kf[j] ≤ qf[i] < kf[j] + W). Both need the frames non-decreasing (validated by the op).
__global__ void plan_kernel(const int32_t* __restrict__ qf, const int32_t* __restrict__ kf, int Nq,
                            int Nk, int64_t window, int q_block, int n_q, int2* __restrict__ q_ranges,
                            int k_block, int n_k, int2* __restrict__ k_ranges) {
  const int idx = blockIdx.x * blockDim.x + threadIdx.x;
  if (idx < n_q) {
    const int i0 = idx * q_block, i1 = min(Nq, i0 + q_block);
    const int lo = upper_bound(kf, Nk, static_cast<int64_t>(qf[i0]) - window);
    const int hi = upper_bound(kf, Nk, qf[i1 - 1]);
    q_ranges[idx] = make_int2(lo, max(lo, hi));
  } else if (idx - n_q < n_k) {
    const int kb = idx - n_q;
    const int j0 = kb * k_block, j1 = min(Nk, j0 + k_block);
    const int lo = lower_bound(qf, Nq, kf[j0]);
    const int hi = lower_bound(qf, Nq, static_cast<int64_t>(kf[j1 - 1]) + window);
    k_ranges[kb] = make_int2(lo, max(lo, hi));
  }
}

template <typename T>
struct PrepArgs {
  const T* x;  // [B, N, H, D]
  int B, N, H, D, Dpad;
  Rope rope;           // rotation by rope.pos (nullptr: none)
  float mul;           // constant factor (sign(scale) for q)
  const float* gate;   // per-row factor, fp32 [B, H] (mode 1) or [B, N, H] (mode 2); or nullptr
  int gate_mode;
  const T* dot_with;   // [B, N, H, D] or nullptr: dot_out[b, h, n] = Σ_c x · dot_with (raw x)
  float* dot_out;      // [B, H, N]
  typename MmaType<T>::E* out;  // [kParts, B, H, N, Dpad]
  int64_t part_stride;
};

constexpr int kPrepWarps = 8;

// The row passes (prep_kernel, dq_finish_kernel) walk the B·N·H token rows with one warp per
// row, lanes over channels (channel c = lane + 32·s, s < kSlots = Dpad / 32), each warp
// taking kRowsInFlight consecutive rows per step of a grid-stride loop. Why: run 4's profile
// (H200) had the first form — 8 rows per block, one row per warp, every block computing its
// fp64 frequency table behind a barrier — at 0.28 ms per pass at (21, 1374, 16, 64), where
// moving its 118 MB takes ~0.03 ms: block start-up and one 128-byte row in flight per warp
// bounded it. Now each block builds the table once, and every lane issues the loads of
// kRowsInFlight·kSlots channels before it uses any of them.
constexpr int kRowsInFlight = 4;
constexpr int kPassBlocksPerSm = 8;

// Grid of a row pass over `rows` rows: enough blocks to fill the device, no more than the
// rows need.
unsigned row_pass_blocks(int64_t rows, int device) {
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  const int64_t needed = (rows + kPrepWarps * kRowsInFlight - 1) / (kPrepWarps * kRowsInFlight);
  return static_cast<unsigned>(std::max<int64_t>(1, std::min<int64_t>(needed, int64_t{sms} * kPassBlocksPerSm)));
}

// Channel `partner` of the warp's current row, whose channels the lanes hold as v[s] =
// channel lane + 32·s. Every lane of the warp must call it (it shuffles).
template <int kSlots>
__device__ __forceinline__ float row_channel(const float (&v)[kSlots], int partner) {
  float out = 0.f;
#pragma unroll
  for (int s = 0; s < kSlots; ++s) {
    const float got = __shfl_sync(0xffffffffu, v[s], partner & 31);
    if ((partner >> 5) == s) out = got;
  }
  return out;
}

// The first row of this warp's first step of a row pass, and the rows between its steps.
__device__ __forceinline__ int64_t row_pass_first() {
  return (static_cast<int64_t>(blockIdx.x) * kPrepWarps + threadIdx.x / 32) * kRowsInFlight;
}
__device__ __forceinline__ int64_t row_pass_step() {
  return static_cast<int64_t>(gridDim.x) * kPrepWarps * kRowsInFlight;
}

// The rotation rule of the channels a lane holds (c = lane + 32·s), fixed for the kernel.
template <int kSlots>
struct LaneRope {
  ChannelRule rule[kSlots];
  double freq[kSlots];
  // table: the block's shared frequency table (kMaxHeadDim doubles), filled here; a barrier.
  __device__ void init(double* table, const Rope& rope, int D) {
    fill_freq<kPrepWarps * 32>(table, rope, D);
    __syncthreads();
    const int lane = threadIdx.x % 32;
#pragma unroll
    for (int s = 0; s < kSlots; ++s) {
      const int c = lane + 32 * s;
      rule[s] = rope.pos != nullptr && c < D ? channel_rule(c, rope.sections) : ChannelRule{-1, c, 0.f, 0, 0};
      freq[s] = rule[s].axis >= 0 ? table[c] : 0.0;
    }
  }
  // v[s] of token n rotated (direction −1: back); channels that do not rotate pass through.
  __device__ void apply(float (&v)[kSlots], int n, const Rope& rope, float direction) const {
    if (rope.pos == nullptr) return;  // warp-uniform
    float partner[kSlots];
#pragma unroll
    for (int s = 0; s < kSlots; ++s) partner[s] = row_channel<kSlots>(v, rule[s].partner);
#pragma unroll
    for (int s = 0; s < kSlots; ++s) {
      if (rule[s].axis < 0) continue;
      float cs, sn;
      rope_sincos(rope.pos[static_cast<int64_t>(n) * 3 + rule[s].axis], freq[s], direction, cs, sn);
      v[s] = v[s] * cs + rule[s].sign * partner[s] * sn;
    }
  }
};

// x rows (b, n, h) → out[.., b, h, n, :Dpad]: rotated, times mul (and the row's gate), split
// into kParts planes, channels past D written as 0 (they meet zeros in every product); with
// dot_with, dot_out[b, h, n] = Σ_c x · dot_with over the raw rows. kSlots = Dpad / 32.
template <typename T, int kSlots>
__global__ void __launch_bounds__(kPrepWarps * 32) prep_kernel(const PrepArgs<T> a) {
  using E = typename MmaType<T>::E;
  constexpr int kP = MmaType<T>::kParts;
  __shared__ double table[kMaxHeadDim];
  LaneRope<kSlots> lane_rope;
  lane_rope.init(table, a.rope, a.D);
  const int lane = threadIdx.x % 32;
  const int64_t rows = static_cast<int64_t>(a.B) * a.N * a.H;
  for (int64_t first = row_pass_first(); first < rows; first += row_pass_step()) {
    float x[kRowsInFlight][kSlots], o[kRowsInFlight][kSlots];
#pragma unroll
    for (int r = 0; r < kRowsInFlight; ++r)
#pragma unroll
      for (int s = 0; s < kSlots; ++s) {
        const int c = lane + 32 * s;
        const int64_t row = first + r;
        const bool in = row < rows && c < a.D;
        x[r][s] = in ? to_float(a.x[row * a.D + c]) : 0.f;
        o[r][s] = in && a.dot_with != nullptr ? to_float(a.dot_with[row * a.D + c]) : 0.f;
      }
#pragma unroll
    for (int r = 0; r < kRowsInFlight; ++r) {
      const int64_t row = first + r;
      if (row >= rows) break;  // warp-uniform
      const int h = static_cast<int>(row % a.H);
      const int n = static_cast<int>((row / a.H) % a.N);
      const int b = static_cast<int>(row / (static_cast<int64_t>(a.H) * a.N));
      float dot = 0.f;
#pragma unroll
      for (int s = 0; s < kSlots; ++s) dot += x[r][s] * o[r][s];
      lane_rope.apply(x[r], n, a.rope, 1.f);
      float mul = a.mul;
      if (a.gate != nullptr) mul *= a.gate_mode == 1 ? a.gate[b * a.H + h] : a.gate[row];  // [B, N, H] is row order
      E* dst = a.out + ((static_cast<int64_t>(b) * a.H + h) * a.N + n) * a.Dpad;
#pragma unroll
      for (int s = 0; s < kSlots; ++s) {
        const int c = lane + 32 * s;
        const float y = c < a.D ? x[r][s] * mul : 0.f;
        const E hi = from_float<E>(y);
        dst[c] = hi;
        if constexpr (kP == 2) dst[a.part_stride + c] = from_float<E>(y - to_float(hi));
      }
      if (a.dot_out != nullptr) {
#pragma unroll
        for (int off = 16; off > 0; off /= 2) dot += __shfl_xor_sync(0xffffffffu, dot, off);
        if (lane == 0) a.dot_out[(static_cast<int64_t>(b) * a.H + h) * a.N + n] = dot;
      }
    }
  }
}

// dq [B, N, H, D] in T = scale · R(−pos) acc[.., :D], from the fused backward's fp32
// accumulator acc [B, N, H, Dpad]: the rotation as in the two-kernel path's epilogue (fp32
// rope_sincos), one read of acc and one write of dq. kSlots = Dpad / 32.
template <typename T, int kSlots>
__global__ void __launch_bounds__(kPrepWarps * 32) dq_finish_kernel(const float* __restrict__ acc, T* __restrict__ out,
                                                                    int64_t rows, int N, int H, int D, int Dpad,
                                                                    float scale, Rope rope) {
  __shared__ double table[kMaxHeadDim];
  LaneRope<kSlots> lane_rope;
  lane_rope.init(table, rope, D);
  const int lane = threadIdx.x % 32;
  for (int64_t first = row_pass_first(); first < rows; first += row_pass_step()) {
    float x[kRowsInFlight][kSlots];
#pragma unroll
    for (int r = 0; r < kRowsInFlight; ++r)
#pragma unroll
      for (int s = 0; s < kSlots; ++s) {
        const int c = lane + 32 * s;
        const int64_t row = first + r;
        x[r][s] = row < rows && c < D ? acc[row * Dpad + c] : 0.f;
      }
#pragma unroll
    for (int r = 0; r < kRowsInFlight; ++r) {
      const int64_t row = first + r;
      if (row >= rows) break;  // warp-uniform
      lane_rope.apply(x[r], static_cast<int>((row / H) % N), rope, -1.f);
#pragma unroll
      for (int s = 0; s < kSlots; ++s) {
        const int c = lane + 32 * s;
        if (c < D) out[row * D + c] = from_float<T>(x[r][s] * scale);
      }
    }
  }
}

// rope3d: x [B, N, H, D] → rotated (direction −1: back), same dtype. Angles, cos/sin and
// the rotation in fp64 for every dtype (as on the CPU): the standalone op is not on a hot
// path, so it is as exact as the output dtype allows.
constexpr int kRopeTable = 1024;

__device__ __forceinline__ double to_double(double x) { return x; }
__device__ __forceinline__ double to_double(float x) { return x; }
__device__ __forceinline__ double to_double(__nv_bfloat16 x) { return __bfloat162float(x); }
__device__ __forceinline__ double to_double(__half x) { return __half2float(x); }
template <typename T>
__device__ __forceinline__ T from_double(double x) {
  if constexpr (std::is_same_v<T, double>) return x;
  else if constexpr (std::is_same_v<T, float>) return static_cast<float>(x);
  else if constexpr (std::is_same_v<T, __nv_bfloat16>) return __double2bfloat16(x);
  else return __double2half(x);
}

template <typename T>
__global__ void rope3d_kernel(const T* __restrict__ x, T* __restrict__ out, const int32_t* __restrict__ pos,
                              int64_t rows, int N, int H, int D, Rope rope, float direction) {
  __shared__ double freq[kRopeTable];
  const bool table = D <= kRopeTable;
  if (table)
    for (int c = threadIdx.x; c < D; c += blockDim.x) freq[c] = rope_freq(channel_rule(c, rope.sections), rope.base);
  __syncthreads();
  const int64_t total = rows * D;
  for (int64_t e = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x; e < total;
       e += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t row = e / D;
    const int c = static_cast<int>(e % D);
    const ChannelRule rule = channel_rule(c, rope.sections);
    if (rule.axis < 0) {
      out[e] = x[e];
      continue;
    }
    const int n = static_cast<int>((row / H) % N);
    const int p = pos[static_cast<int64_t>(n) * 3 + rule.axis];
    const double f = table ? freq[c] : rope_freq(rule, rope.base);
    double sn, cs;
    sincos(direction * static_cast<double>(p) * f, &sn, &cs);
    const double y = to_double(x[e]) * cs + rule.sign * to_double(x[row * D + rule.partner]) * sn;
    out[e] = from_double<T>(y);
  }
}

// ---------------------------------------------------------------------------------------
// Host side

// A type carried as a value into generic lambdas (std::type_identity is C++20; the GPU
// machine's torch may build with C++17).
template <typename T>
struct Tag {
  using type = T;
};

template <typename F>
void dispatch(at::ScalarType t, const char* op, F&& f) {
  switch (t) {
    case at::kFloat: f(Tag<float>{}); break;
    case at::kBFloat16: f(Tag<__nv_bfloat16>{}); break;
    case at::kHalf: f(Tag<__half>{}); break;
    default:
      TORCH_CHECK(false, op, ": the CUDA kernel takes fp32, bf16 or fp16 inputs, got ", t,
                  " (fp64 runs on the CPU or with backend='reference')");
  }
}

struct Problem {
  int64_t B, Nq, Nk, H, D, Dpad;
  bool rope;
  int gate_mode;  // 0 none, 1 [B, H], 2 [B, Nq, H]
};

void check_index_tensor(const char* op, const char* name, const at::Tensor& x, at::IntArrayRef shape,
                        const at::Tensor& ref) {
  TORCH_CHECK(x.scalar_type() == at::kInt, op, ": ", name, " must be int32, got ", x.scalar_type());
  TORCH_CHECK(x.sizes() == shape, op, ": ", name, " must have shape ", shape, ", got ", x.sizes());
  TORCH_CHECK(x.device() == ref.device(), op, ": ", name, " must be on ", ref.device(), ", got ", x.device());
}

Problem check_problem(const char* op, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& q_frame, const at::Tensor& k_frame, int64_t window,
                      const std::optional<at::Tensor>& q_pos, const std::optional<at::Tensor>& k_pos,
                      c10::IntArrayRef sections, const std::optional<at::Tensor>& head_gate) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && v.dim() == 4, op, ": q, k, v must be 4-D [B, N, H, D]");
  TORCH_CHECK(q.is_cuda(), op, ": q must be a CUDA tensor");
  Problem p{q.size(0), q.size(1), k.size(1), q.size(2), q.size(3), 0, false, 0};
  TORCH_CHECK(k.size(0) == p.B && k.size(2) == p.H && k.size(3) == p.D && v.sizes() == k.sizes(), op,
              ": k and v must be [B, Nk, H, D] = [", p.B, ", Nk, ", p.H, ", ", p.D, "], got ", k.sizes(),
              " and ", v.sizes());
  TORCH_CHECK(k.scalar_type() == q.scalar_type() && v.scalar_type() == q.scalar_type(), op,
              ": q, k, v must share a dtype, got ", q.scalar_type(), ", ", k.scalar_type(), ", ",
              v.scalar_type());
  TORCH_CHECK(k.device() == q.device() && v.device() == q.device(), op, ": q, k, v must be on one device");
  TORCH_CHECK(p.D >= 1 && p.D <= kMaxHeadDim, op, ": the CUDA kernel takes head dimensions 1..",
              kMaxHeadDim, " (64 and 128 are the fast paths), got D = ", p.D);
  TORCH_CHECK(p.Nq < (int64_t{1} << 31) && p.Nk < (int64_t{1} << 31), op, ": Nq and Nk must be < 2^31");
  TORCH_CHECK(p.H <= 65535 && p.B <= 65535, op, ": the CUDA kernel takes B, H <= 65535");
  TORCH_CHECK(window >= 1, op, ": window must be >= 1, got ", window);
  check_index_tensor(op, "q_frame", q_frame, {p.Nq}, q);
  check_index_tensor(op, "k_frame", k_frame, {p.Nk}, q);
  const bool has_q = q_pos.has_value() && q_pos->defined();
  const bool has_k = k_pos.has_value() && k_pos->defined();
  TORCH_CHECK(has_q == has_k, op, ": pass both q_pos and k_pos, or neither");
  p.rope = has_q;
  if (p.rope) {
    check_index_tensor(op, "q_pos", *q_pos, {p.Nq, 3}, q);
    check_index_tensor(op, "k_pos", *k_pos, {p.Nk, 3}, q);
    TORCH_CHECK(sections.size() == 3, op, ": rope sections must be 3 sizes (t, y, x), got ", sections.size());
    TORCH_CHECK(sections[0] >= 0 && sections[1] >= 0 && sections[2] >= 0 &&
                    sections[0] + sections[1] + sections[2] == p.D,
                op, ": rope sections must be >= 0 and sum to D = ", p.D, ", got ", sections);
  }
  if (head_gate.has_value() && head_gate->defined()) {
    const at::Tensor& g = *head_gate;
    TORCH_CHECK(g.device() == q.device(), op, ": head_gate must be on ", q.device());
    TORCH_CHECK(at::isFloatingType(g.scalar_type()), op, ": head_gate must be a float tensor");
    if (g.dim() == 2 && g.size(0) == p.B && g.size(1) == p.H) p.gate_mode = 1;
    else if (g.dim() == 3 && g.size(0) == p.B && g.size(1) == p.Nq && g.size(2) == p.H) p.gate_mode = 2;
    TORCH_CHECK(p.gate_mode != 0, op, ": head_gate must be [B, H] or [B, Nq, H], got ", g.sizes());
  }
  p.Dpad = p.D <= 64 ? 64 : 128;
  return p;
}

Rope make_rope(const std::optional<at::Tensor>& pos, c10::IntArrayRef sections, double base) {
  Rope r{nullptr, {0, 0, 0}, base};
  if (pos.has_value() && pos->defined()) {
    r.pos = pos->data_ptr<int32_t>();
    for (int a = 0; a < 3; ++a) r.sections[a] = static_cast<int>(sections[a]);
  }
  return r;
}

struct Prepared {
  Operand op;
  at::Tensor storage;  // keeps a prepared buffer alive
};

struct PrepOptions {
  Rope rope{nullptr, {0, 0, 0}, 0.0};
  float mul = 1.f;
  const float* gate = nullptr;
  int gate_mode = 0;
  const at::Tensor* dot_with = nullptr;
  float* dot_out = nullptr;
  bool force = false;  // prepare even when the raw tensor could be read directly
};

// x [B, N, H, D] contiguous, dtype T. Returns the operand the attention kernels read.
template <typename T>
Prepared prepare(const at::Tensor& x, int64_t Dpad, const PrepOptions& opt, cudaStream_t stream) {
  using E = typename MmaType<T>::E;
  constexpr int kP = MmaType<T>::kParts;
  const int64_t B = x.size(0), N = x.size(1), H = x.size(2), D = x.size(3);
  const bool raw = !opt.force && kP == 1 && opt.rope.pos == nullptr && opt.mul == 1.f && opt.gate == nullptr &&
                   opt.dot_with == nullptr && D == Dpad && reinterpret_cast<uintptr_t>(x.data_ptr()) % 16 == 0;
  if (raw) return {{x.data_ptr(), N * H * D, D, H * D, 0}, at::Tensor()};
  const at::ScalarType et = std::is_same_v<E, __half> ? at::kHalf : at::kBFloat16;
  at::Tensor out = at::empty({kP, B, H, N, Dpad}, x.options().dtype(et));
  const int64_t rows = B * N * H;
  if (rows > 0) {
    PrepArgs<T> a{static_cast<const T*>(x.data_ptr()),
                  static_cast<int>(B), static_cast<int>(N), static_cast<int>(H), static_cast<int>(D),
                  static_cast<int>(Dpad), opt.rope, opt.mul, opt.gate, opt.gate_mode,
                  opt.dot_with ? static_cast<const T*>(opt.dot_with->data_ptr()) : nullptr, opt.dot_out,
                  static_cast<E*>(out.data_ptr()), B * H * N * Dpad};
    const unsigned blocks = row_pass_blocks(rows, x.get_device());
    if (Dpad == 64) prep_kernel<T, 2><<<blocks, kPrepWarps * 32, 0, stream>>>(a);
    else prep_kernel<T, 4><<<blocks, kPrepWarps * 32, 0, stream>>>(a);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {{out.data_ptr(), H * N * Dpad, N * Dpad, Dpad, B * H * N * Dpad}, out};
}

// Key ranges per query block of q_block rows and (k_block > 0) query ranges per key block.
std::pair<at::Tensor, at::Tensor> plan(const at::Tensor& q_frame, const at::Tensor& k_frame, int64_t window,
                                       int q_block, int k_block, cudaStream_t stream) {
  const int Nq = static_cast<int>(q_frame.numel()), Nk = static_cast<int>(k_frame.numel());
  const int n_q = (Nq + q_block - 1) / q_block;
  const int n_k = k_block > 0 ? (Nk + k_block - 1) / k_block : 0;
  auto opts = q_frame.options().dtype(at::kInt);
  at::Tensor q_ranges = at::empty({n_q, 2}, opts), k_ranges = at::empty({n_k, 2}, opts);
  const int total = n_q + n_k;
  if (total > 0) {
    plan_kernel<<<(total + 127) / 128, 128, 0, stream>>>(
        q_frame.data_ptr<int32_t>(), k_frame.data_ptr<int32_t>(), Nq, Nk, window, q_block, n_q,
        reinterpret_cast<int2*>(q_ranges.data_ptr<int32_t>()), k_block, n_k,
        reinterpret_cast<int2*>(k_ranges.data_ptr<int32_t>()));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {q_ranges, k_ranges};
}

// HORIZONSTREAM_LA_FWD128 (local_attention.cuh), read at every call so that one process can
// time the variants side by side; anything but m2 / w8 / r64 (or unset) is an error.
Fwd128 fwd128_choice() {
  constexpr Fwd128 kChoices[] = {Fwd128::kTwoMTiles, Fwd128::kEightWarps, Fwd128::kRows64};
  return kChoices[env_choice("local_attention", "HORIZONSTREAM_LA_FWD128", {"m2", "w8", "r64"})];
}

// HORIZONSTREAM_LA_BWD_KEYS (local_attention.cuh), read at every call; anything but 64 /
// 128 (or unset) is an error.
int bwd_key_block() { return env_choice("local_attention", "HORIZONSTREAM_LA_BWD_KEYS", {"64", "128"}) == 0 ? 64 : 128; }

// |scale|·log2(e) for the exponent, at least 1e-30: scale = 0 then still gives exactly the
// uniform weights (s·1e-30 rounds exp2 to 1) while masked entries (−inf) stay −inf instead
// of becoming −inf·0 = NaN. A negative scale is carried by q's sign (prep multiplies q by
// sign(scale)), so the kernels only see a positive exponent scale.
float exp_scale(double scale) {
  return std::max(static_cast<float>(std::abs(scale) * 1.4426950408889634), 1e-30f);
}

std::tuple<at::Tensor, at::Tensor> local_attention_fwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& q_frame_,
    const at::Tensor& k_frame_, int64_t window, const std::optional<at::Tensor>& q_pos,
    const std::optional<at::Tensor>& k_pos, c10::IntArrayRef sections, double base,
    const std::optional<at::Tensor>& head_gate, double scale) {
  const char* op = "local_attention_fwd";
  const Problem P = check_problem(op, q_, k_, v_, q_frame_, k_frame_, window, q_pos, k_pos, sections, head_gate);
  const c10::cuda::CUDAGuard guard(q_.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  const at::Tensor q_frame = q_frame_.contiguous(), k_frame = k_frame_.contiguous();
  const std::optional<at::Tensor> qp = P.rope ? std::optional<at::Tensor>(q_pos->contiguous()) : std::nullopt;
  const std::optional<at::Tensor> kp = P.rope ? std::optional<at::Tensor>(k_pos->contiguous()) : std::nullopt;
  at::Tensor o = at::empty_like(q);
  at::Tensor lse = at::empty({P.B, P.H, P.Nq}, q.options().dtype(at::kFloat));
  if (o.numel() == 0) return {o, lse};
  if (P.Nk == 0) {  // no keys: every row is fully masked
    o.zero_();
    lse.fill_(-std::numeric_limits<float>::infinity());
    return {o, lse};
  }
  // 128-row blocks when there are still two of them per SM; the streaming call (one frame
  // of queries) keeps 64-row blocks to fill the GPU.
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, q.get_device()));
  const int64_t blocks128 = (P.Nq + 127) / 128 * P.B * P.H;
  const Fwd128 fwd128 = fwd128_choice();  // validated on every call; used at Dpad = 128 only
  const int m_tiles = blocks128 >= 2 * sms && (P.Dpad != 128 || fwd128 != Fwd128::kRows64) ? 2 : 1;
  const bool fp32 = q.scalar_type() == at::kFloat;
  const int block_rows = forward_block_rows(fp32, m_tiles);
  const at::Tensor ranges = plan(q_frame, k_frame, window, block_rows, 0, stream).first;
  const at::Tensor gate = P.gate_mode ? head_gate->to(at::kFloat).contiguous() : at::Tensor();
  dispatch(q.scalar_type(), op, [&](auto tag) {
    using T = typename decltype(tag)::type;
    PrepOptions qo, ko, vo;
    qo.rope = make_rope(qp, sections, base);
    qo.mul = scale < 0 ? -1.f : 1.f;
    ko.rope = make_rope(kp, sections, base);
    const Prepared pq = prepare<T>(q, P.Dpad, qo, stream);
    const Prepared pk = prepare<T>(k, P.Dpad, ko, stream);
    const Prepared pv = prepare<T>(v, P.Dpad, vo, stream);
    FwdArgs a{};
    a.q = pq.op;
    a.k = pk.op;
    a.v = pv.op;
    a.q_frame = q_frame.data_ptr<int32_t>();
    a.k_frame = k_frame.data_ptr<int32_t>();
    a.ranges = reinterpret_cast<const int2*>(ranges.data_ptr<int32_t>());
    a.window = window;
    a.B = static_cast<int>(P.B);
    a.H = static_cast<int>(P.H);
    a.Nq = static_cast<int>(P.Nq);
    a.Nk = static_cast<int>(P.Nk);
    a.D = static_cast<int>(P.D);
    a.exp_scale = exp_scale(scale);
    a.gate = P.gate_mode ? gate.data_ptr<float>() : nullptr;
    a.gate_mode = P.gate_mode;
    a.o = o.data_ptr();
    a.lse = lse.data_ptr<float>();
    launch_forward<T>(a, static_cast<int>(P.Dpad), m_tiles, fwd128, stream);
  });
  return {o, lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> local_attention_bwd_cuda(
    const at::Tensor& do_, const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
    const at::Tensor& o_, const at::Tensor& lse_, const at::Tensor& q_frame_, const at::Tensor& k_frame_,
    int64_t window, const std::optional<at::Tensor>& q_pos, const std::optional<at::Tensor>& k_pos,
    c10::IntArrayRef sections, double base, const std::optional<at::Tensor>& head_gate, double scale) {
  const char* op = "local_attention_bwd";
  const Problem P = check_problem(op, q_, k_, v_, q_frame_, k_frame_, window, q_pos, k_pos, sections, head_gate);
  TORCH_CHECK(do_.sizes() == q_.sizes() && o_.sizes() == q_.sizes(), op, ": do and o must have q's shape ",
              q_.sizes(), ", got ", do_.sizes(), " and ", o_.sizes());
  TORCH_CHECK(do_.device() == q_.device() && o_.device() == q_.device() && lse_.device() == q_.device(), op,
              ": do, o, lse must be on q's device");
  TORCH_CHECK(lse_.dim() == 3 && lse_.size(0) == P.B && lse_.size(1) == P.H && lse_.size(2) == P.Nq, op,
              ": lse must be [B, H, Nq] = [", P.B, ", ", P.H, ", ", P.Nq, "], got ", lse_.sizes());
  const c10::cuda::CUDAGuard guard(q_.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const at::ScalarType dt = q_.scalar_type();
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  const at::Tensor dout = do_.to(dt).contiguous(), o = o_.to(dt).contiguous();
  const at::Tensor lse = lse_.to(at::kFloat).contiguous();
  const at::Tensor q_frame = q_frame_.contiguous(), k_frame = k_frame_.contiguous();
  const std::optional<at::Tensor> qp = P.rope ? std::optional<at::Tensor>(q_pos->contiguous()) : std::nullopt;
  const std::optional<at::Tensor> kp = P.rope ? std::optional<at::Tensor>(k_pos->contiguous()) : std::nullopt;
  const at::Tensor gate = P.gate_mode ? head_gate->to(at::kFloat).contiguous() : at::Tensor();
  auto make_dgate = [&](const at::Tensor& rows) -> at::Tensor {
    if (!P.gate_mode) return at::empty({0}, q.options());
    const at::Tensor d = P.gate_mode == 1 ? rows.sum(1) : rows;
    return d.to(head_gate->scalar_type());
  };
  if (P.B * P.H == 0 || P.Nq == 0 || P.Nk == 0) {  // nothing attends: all gradients are 0
    return {at::zeros_like(q), at::zeros_like(k), at::zeros_like(v),
            make_dgate(at::zeros({P.B, P.Nq, P.H}, q.options().dtype(at::kFloat)))};
  }
  // The fused (FA2-form) backward sums dQ and d gate by float atomics; under
  // torch.use_deterministic_algorithms(True), and for fp32 inputs (split operands), the two
  // deterministic kernels run instead.
  const bool fused = (dt == at::kBFloat16 || dt == at::kHalf) && !at::globalContext().deterministicAlgorithms();
  at::Tensor dq = fused ? at::Tensor() : at::empty_like(q);
  at::Tensor dk = at::empty_like(k), dv = at::empty_like(v);
  at::Tensor dq_accum = fused ? at::zeros({P.B, P.Nq, P.H, P.Dpad}, q.options().dtype(at::kFloat)) : at::Tensor();
  at::Tensor delta = at::empty({P.B, P.H, P.Nq}, q.options().dtype(at::kFloat));
  at::Tensor dgate_rows;
  if (P.gate_mode) {
    const auto opts = q.options().dtype(at::kFloat);
    dgate_rows = fused ? at::zeros({P.B, P.Nq, P.H}, opts) : at::empty({P.B, P.Nq, P.H}, opts);
  }
  const int asked_key_block = bwd_key_block();  // validated on every call
  const int key_block = fused && P.Dpad == 64 ? asked_key_block : kBackwardBlock;
  const std::pair<at::Tensor, at::Tensor> ranges = plan(q_frame, k_frame, window, kBackwardBlock, key_block, stream);
  const at::Tensor& q_ranges = ranges.first;  // (not a structured binding: lambdas capture it)
  const at::Tensor& k_ranges = ranges.second;
  dispatch(dt, op, [&](auto tag) {
    using T = typename decltype(tag)::type;
    PrepOptions qo, ko, vo, doo;
    qo.rope = make_rope(qp, sections, base);
    qo.mul = scale < 0 ? -1.f : 1.f;
    ko.rope = make_rope(kp, sections, base);
    // the fused kernel applies the gate itself (to P, per query): it needs the raw dO
    doo.gate = P.gate_mode && !fused ? gate.data_ptr<float>() : nullptr;
    doo.gate_mode = P.gate_mode;
    doo.dot_with = &o;
    doo.dot_out = delta.data_ptr<float>();
    doo.force = true;  // delta comes from this pass
    const Prepared pq = prepare<T>(q, P.Dpad, qo, stream);
    const Prepared pk = prepare<T>(k, P.Dpad, ko, stream);
    const Prepared pv = prepare<T>(v, P.Dpad, vo, stream);
    const Prepared pdo = prepare<T>(dout, P.Dpad, doo, stream);
    BwdArgs a{};
    a.q = pq.op;
    a.k = pk.op;
    a.v = pv.op;
    a.dout = pdo.op;
    a.q_frame = q_frame.data_ptr<int32_t>();
    a.k_frame = k_frame.data_ptr<int32_t>();
    a.q_ranges = reinterpret_cast<const int2*>(q_ranges.data_ptr<int32_t>());
    a.k_ranges = reinterpret_cast<const int2*>(k_ranges.data_ptr<int32_t>());
    a.window = window;
    a.B = static_cast<int>(P.B);
    a.H = static_cast<int>(P.H);
    a.Nq = static_cast<int>(P.Nq);
    a.Nk = static_cast<int>(P.Nk);
    a.D = static_cast<int>(P.D);
    a.exp_scale = exp_scale(scale);
    a.dq_scale = static_cast<float>(scale);
    a.dk_scale = static_cast<float>(std::abs(scale));
    a.lse = lse.data_ptr<float>();
    a.delta = delta.data_ptr<float>();
    a.dout_raw = dout.data_ptr();
    a.dgate_rows = P.gate_mode ? dgate_rows.data_ptr<float>() : nullptr;
    a.q_rope = make_rope(qp, sections, base);
    a.k_rope = make_rope(kp, sections, base);
    a.dq = fused ? nullptr : dq.data_ptr();
    a.dk = dk.data_ptr();
    a.dv = dv.data_ptr();
    a.dq_accum = fused ? dq_accum.data_ptr<float>() : nullptr;
    a.gate = fused && P.gate_mode ? gate.data_ptr<float>() : nullptr;
    a.gate_mode = P.gate_mode;
    launch_backward<T>(a, static_cast<int>(P.Dpad), key_block, stream);
    if (fused) {
      // dq = scale · R(−pos) (dS·K): the accumulator holds the product in the rotated frame
      dq = at::empty_like(q);
      const int64_t rows = P.B * P.Nq * P.H;
      const unsigned blocks = row_pass_blocks(rows, q.get_device());
      auto finish = P.Dpad == 64 ? dq_finish_kernel<T, 2> : dq_finish_kernel<T, 4>;
      finish<<<blocks, kPrepWarps * 32, 0, stream>>>(dq_accum.data_ptr<float>(), static_cast<T*>(dq.data_ptr()), rows,
                                                     static_cast<int>(P.Nq), static_cast<int>(P.H),
                                                     static_cast<int>(P.D), static_cast<int>(P.Dpad),
                                                     static_cast<float>(scale), make_rope(qp, sections, base));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {dq, dk, dv, make_dgate(dgate_rows)};
}

at::Tensor rope3d_cuda(const at::Tensor& x_, const at::Tensor& pos_, c10::IntArrayRef sections, double base,
                       bool inverse) {
  const char* op = "rope3d";
  TORCH_CHECK(x_.dim() == 4, op, ": x must be [B, N, H, D], got ", x_.sizes());
  TORCH_CHECK(x_.is_cuda(), op, ": x must be a CUDA tensor");
  check_index_tensor(op, "pos", pos_, {x_.size(1), 3}, x_);
  TORCH_CHECK(sections.size() == 3 && sections[0] >= 0 && sections[1] >= 0 && sections[2] >= 0 &&
                  sections[0] + sections[1] + sections[2] == x_.size(3),
              op, ": sections must be 3 sizes >= 0 summing to D = ", x_.size(3), ", got ", sections);
  TORCH_CHECK(x_.size(3) < (int64_t{1} << 31) && x_.size(1) < (int64_t{1} << 31), op, ": N and D must be < 2^31");
  const c10::cuda::CUDAGuard guard(x_.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const at::Tensor x = x_.contiguous(), pos = pos_.contiguous();
  at::Tensor out = at::empty_like(x);
  if (x.numel() == 0) return out;
  const Rope rope = make_rope(pos, sections, base);
  const int64_t rows = x.size(0) * x.size(1) * x.size(2);
  const int64_t blocks = std::min<int64_t>((x.numel() + 255) / 256, 65536);
  auto launch = [&](auto tag) {
    using T = typename decltype(tag)::type;
    rope3d_kernel<T><<<static_cast<unsigned>(blocks), 256, 0, stream>>>(
        static_cast<const T*>(x.data_ptr()), static_cast<T*>(out.data_ptr()), pos.data_ptr<int32_t>(), rows,
        static_cast<int>(x.size(1)), static_cast<int>(x.size(2)), static_cast<int>(x.size(3)), rope,
        inverse ? -1.f : 1.f);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  switch (x.scalar_type()) {
    case at::kDouble: launch(Tag<double>{}); break;
    case at::kFloat: launch(Tag<float>{}); break;
    case at::kBFloat16: launch(Tag<__nv_bfloat16>{}); break;
    case at::kHalf: launch(Tag<__half>{}); break;
    default: TORCH_CHECK(false, op, ": x must be a float tensor, got ", x.scalar_type());
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CUDA, m) {
  m.impl("local_attention_fwd", &local_attention_fwd_cuda);
  m.impl("local_attention_bwd", &local_attention_bwd_cuda);
  m.impl("rope3d", &rope3d_cuda);
}

}  // namespace horizonstream::cuda::la
