// Shared declarations of the CUDA local-attention kernels (kernels.md §3–§4).
//
// local_attention.cu holds the operators (validation, planning, the operand-preparation
// pass, rope3d, registration); local_attention_kernels.cuh holds the tensor-core attention
// kernels, instantiated once per input dtype in local_attention_{bf16,fp16,fp32}.cu so that
// the three compile in parallel.
#pragma once

#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <cuda_runtime.h>

#include <cstdint>

namespace horizonstream::cuda::la {

// Tensor-core element type of each input dtype and the number of planes an operand is
// split into. fp32 operands are split x = hi + lo with hi = bf16(x), lo = bf16(x − hi)
// (16 significant bits, |x − hi − lo| ≤ 2^-17 |x|), and every product takes the three
// terms hi·hi + hi·lo + lo·hi on bf16 tensor cores with fp32 accumulation: fp32 inputs get
// ~1e-6 relative error instead of TF32's ~1e-3, at three times the tensor-core work.
template <typename T>
struct MmaType;
template <>
struct MmaType<float> {
  using E = __nv_bfloat16;
  static constexpr int kParts = 2;
};
template <>
struct MmaType<__nv_bfloat16> {
  using E = __nv_bfloat16;
  static constexpr int kParts = 1;
};
template <>
struct MmaType<__half> {
  using E = __half;
  static constexpr int kParts = 1;
};

// One attention operand as the kernels read it: rows of Dpad (64 or 128) elements of the
// tensor-core type, 16-byte aligned, addressed as ptr + b·batch + h·head + n·row + p·part
// (element strides; p < kParts). Either the caller's [B, N, H, D] tensor itself (bf16/fp16,
// D = Dpad, nothing to rotate) or a prepared [kParts, B, H, N, Dpad] buffer.
struct Operand {
  const void* ptr;
  int64_t batch, head, row, part;
};

// The rotary rule: sections (t, y, x) of the head dimension and the base; pos [N, 3] int32
// (nullptr: no rotation).
struct Rope {
  const int32_t* pos;
  int sections[3];
  double base;
};

struct FwdArgs {
  Operand q, k, v;
  const int32_t* q_frame;
  const int32_t* k_frame;
  const int2* ranges;  // per query block: the keys [lo, hi) its rows can see
  int64_t window;
  int B, H, Nq, Nk, D;
  float exp_scale;  // |scale|·log2(e) (at least 1e-30: see local_attention.cu)
  const float* gate;  // fp32 [B, H] (gate_mode 1) or [B, Nq, H] (gate_mode 2), or nullptr
  int gate_mode;
  void* o;     // [B, Nq, H, D] in the input dtype
  float* lse;  // [B, H, Nq], natural log; -inf for rows that see no key
};

struct BwdArgs {
  Operand q, k, v, dout;  // q rotated and multiplied by sign(scale); dout = gate · dO (fused: dO)
  const int32_t* q_frame;
  const int32_t* k_frame;
  const int2* q_ranges;  // per 64-query block: the keys it sees
  const int2* k_ranges;  // per key block (64 keys, or the fused kernel's key_block): the queries that see it
  int64_t window;
  int B, H, Nq, Nk, D;
  float exp_scale;
  float dq_scale;  // scale (dq = scale · dS · K)
  float dk_scale;  // |scale| (dk = scale · dSᵀ · q = |scale| · dSᵀ · (sign(scale) q))
  const float* lse;    // [B, H, Nq]
  const float* delta;  // [B, H, Nq]: rowsum(dO ⊙ o)
  const void* dout_raw;  // [B, Nq, H, D] input dtype, for d head_gate
  float* dgate_rows;     // [B, Nq, H] or nullptr (no gate)
  Rope q_rope, k_rope;   // to rotate dq, dk back (pos nullptr: no rotation)
  void* dq;  // [B, Nq, H, D]
  void* dk;  // [B, Nk, H, D]
  void* dv;  // [B, Nk, H, D]
  // Fused backward (bf16/fp16, not under torch.use_deterministic_algorithms): dq_accum is
  // a zeroed fp32 [B, Nq, H, Dpad] that receives dS·K by atomics (dq is then formed from
  // it on the host side), dout is the raw dO and the gate below is applied in the kernel.
  // nullptr: the deterministic two-kernel backward.
  float* dq_accum;
  const float* gate;  // fp32 [B, H] (gate_mode 1) or [B, Nq, H] (gate_mode 2), or nullptr
  int gate_mode;
};

// Keys per tile; the backward's query and key blocks are 64 rows too.
constexpr int kBlockKeys = 64;
constexpr int kBackwardBlock = 64;

// Query rows per forward block that launch_forward uses (the key ranges are planned per
// block): 128 for bf16/fp16 when asked for two m-tiles, else 64.
inline int forward_block_rows(bool fp32, int m_tiles) {
  return (!fp32 && m_tiles == 2) ? 128 : 64;
}

// The forward kernel at Dpad = 128 (bf16/fp16) when the problem fills 128-row blocks:
// HORIZONSTREAM_LA_FWD128 = m2 (default: 128 rows, 4 warps × 32 rows in 32-key softmax
// steps; 2.495 ms against r64's 2.756 at (16, 1024, 4, 16, 128), H200) | r64 (64-row blocks,
// 4 warps × 16 rows, run 3's kernel) | w8 (128 rows: 8 warps × 16 rows, 2.827 ms), for A/B
// timing in one process.
enum class Fwd128 { kTwoMTiles, kEightWarps, kRows64 };

template <typename T>
void launch_forward(const FwdArgs& args, int head_dim_pad, int m_tiles, Fwd128 fwd128, cudaStream_t stream);
// Keys per block of the fused (bf16/fp16) backward at Dpad = 64: 64 by default; the
// environment variable HORIZONSTREAM_LA_BWD_KEYS (64 | 128) picks 128-key blocks of 8 warps
// (half the dQ atomics, one block per SM by registers) for A/B timing in one process.
template <typename T>
void launch_backward(const BwdArgs& args, int head_dim_pad, int key_block, cudaStream_t stream);

// fp32 ↔ element conversions (round to nearest).
template <typename T>
__device__ __forceinline__ T from_float(float x);
template <>
__device__ __forceinline__ float from_float<float>(float x) { return x; }
template <>
__device__ __forceinline__ double from_float<double>(float x) { return x; }
template <>
__device__ __forceinline__ __nv_bfloat16 from_float<__nv_bfloat16>(float x) { return __float2bfloat16_rn(x); }
template <>
__device__ __forceinline__ __half from_float<__half>(float x) { return __float2half_rn(x); }

__device__ __forceinline__ float to_float(float x) { return x; }
__device__ __forceinline__ float to_float(__nv_bfloat16 x) { return __bfloat162float(x); }
__device__ __forceinline__ float to_float(__half x) { return __half2float(x); }

// ---------------------------------------------------------------------------------------
// RoPE rule per channel (kernels.md §3): in a section of size s starting at `off`, its first
// r = 2⌊s/2⌋ channels rotate; channel off + j (j < r/2) pairs with off + j + r/2 at the angle
// pos · base^(−2j/r): x'_j = x_j cos − x_{j+r/2} sin, x'_{j+r/2} = x_{j+r/2} cos + x_j sin.
struct ChannelRule {
  int axis;     // -1: passes through
  int partner;  // the other channel of the pair
  float sign;   // coefficient of partner · sin
  int j, r;     // frequency index and rotating width of the section
};

__host__ __device__ __forceinline__ ChannelRule channel_rule(int c, const int (&sections)[3]) {
  int off = 0;
#pragma unroll
  for (int a = 0; a < 3; ++a) {
    const int s = sections[a];
    if (c < off + s) {
      const int r = 2 * (s / 2), half = r / 2, j = c - off;
      if (j >= r) return {-1, c, 0.f, 0, 0};
      return j < half ? ChannelRule{a, c + half, -1.f, j, r}
                      : ChannelRule{a, c - half, 1.f, j - half, r};
    }
    off += s;
  }
  return {-1, c, 0.f, 0, 0};  // padding channels past D
}

__device__ __forceinline__ double rope_freq(const ChannelRule& rule, double base) {
  return rule.axis < 0 ? 0.0 : pow(base, -2.0 * rule.j / rule.r);
}

// freq[c] = rope_freq of channel c for c < D, by the kNT threads of a block (nothing when
// there is no rotation); the caller synchronises before reading it.
template <int kNT>
__device__ __forceinline__ void fill_freq(double* freq, const Rope& rope, int D) {
  if (rope.pos == nullptr) return;
  for (int c = threadIdx.x; c < D; c += kNT) freq[c] = rope_freq(channel_rule(c, rope.sections), rope.base);
}

// cos and sin (times `direction`, −1 rotates back) of the angle p·freq in fp32. The angle is
// formed and reduced to [−π, π] in fp64 (positions reach the hundreds: an fp32 product
// would carry ~1e-5 absolute error), then __sincosf, whose absolute error there is
// ≤ 2^-21.4. Position 0 is exactly the identity.
__device__ __forceinline__ void rope_sincos(int p, double freq, float direction, float& c, float& s) {
  if (p == 0 || freq == 0.0) {
    c = 1.f;
    s = 0.f;
    return;
  }
  const double a = static_cast<double>(p) * freq;
  const double turns = rint(a * 0.15915494309189535);  // 1 / (2π)
  const float reduced = static_cast<float>(fma(-turns, 6.283185307179586, a));
  __sincosf(reduced, &s, &c);
  s *= direction;
}

// Channel c of one token's row rotated by that token's position (direction −1: back):
// x_c cos + sign · x_partner sin, or x_c itself where nothing rotates (rope.pos nullptr, or
// a channel outside the rotating pairs). freq: per-channel frequencies (rope_freq), read
// only where a channel rotates. The backward kernels' epilogues rotate dk (and the
// deterministic dq) back with it; the row passes of local_attention.cu (prep, dq's finish)
// hold a row in registers across the warp and use LaneRope, the same formula.
template <typename S>
__device__ __forceinline__ float rope_channel(const S* row, int c, int n, const Rope& rope, const double* freq,
                                              float direction) {
  const float x = to_float(row[c]);
  if (rope.pos == nullptr) return x;
  const ChannelRule rule = channel_rule(c, rope.sections);
  if (rule.axis < 0) return x;
  float cs, sn;
  rope_sincos(rope.pos[static_cast<int64_t>(n) * 3 + rule.axis], freq[c], direction, cs, sn);
  return x * cs + rule.sign * to_float(row[rule.partner]) * sn;
}

}  // namespace horizonstream::cuda::la
