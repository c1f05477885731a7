// CUDA kernels of gated linear attention with channel-wise decay (kernels.md §1).
//
// Same chunked algebra as csrc/cpu/gla.cpp (see its header comment), arranged so that a
// single long sequence fills the GPU — a chunk-parallel state pass:
//
//   forward   1. chunk_outer_kernel    per (chunk, head, K×V tile): ΔS_c = Σ_j k̂_j v_jᵀ,
//                                      and per chunk exp(b_L) and "can factorise?"
//             2. state_scan_kernel     per (sequence, head, state element): S_c in order
//             3. chunk_output_kernel   per (chunk, head, V tile): o from S_c and the chunk
//   backward  1–2 again (states), then the mirror image for dS (reverse scan), then
//             chunk_grad_kernel per (chunk, head) for dq, dk, dv and the in-chunk part of
//             dg, and two small passes that add the suffix sums of later chunks to dg.
//
// Only step 2 and the dg suffix pass walk chunks sequentially, over K·V (resp. K) threads
// per (sequence, head) with one read and one write per element and chunk.
//
// Numerics: fp32 accumulation and state; cumulative gates in fp64 with gates clamped at
// kGateFloor (as on the CPU); a chunk whose cumulative gate leaves [-60, 60] takes the
// exact pairwise path inside the chunk instead of the factorised product. No atomics: the
// backward is deterministic.
//
// Tiles: 64×64 fp32 in shared memory, multiplied on the tensor cores with mma.sync TF32
// (m16n8k8, fp32 accumulate): one TF32 product for bf16/fp16 inputs, three (hi/lo split)
// for fp32 inputs, which keeps fp32 results at fp32-level error (see tile_mma).
//
// bf16 inputs take the kernels of gla_mma16.cuh instead for steps 1 and 3 of the forward
// (bf16 tiles, ldmatrix + m16n8k16, fp32 gate scan; HORIZONSTREAM_GLA_BF16) and, for K,
// V ≤ 64, for the chunk gradient kernel (HORIZONSTREAM_GLA_BWD16).
#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <type_traits>

#include "cuda/chunk_plan.h"
#include "cuda/env_choice.h"
#include "cuda/gla_mma16.cuh"
#include "cuda/tile_stage.cuh"

namespace horizonstream::cuda {
namespace {

constexpr int kChunk = 64;    // tokens per chunk
constexpr int kTile = 64;     // K and V tile edge
// Padded shared-memory row stride: with 68 = 4 (mod 32) the eight row groups of an mma
// fragment read (4·group + lane-in-group) → 32 distinct banks for row-major operands.
constexpr int kLd = kTile + 4;
constexpr int kThreads = 256;   // 8 warps; warp w owns rows 16·(w/2)… and columns 32·(w%2)…
constexpr float kMaxFactorExp = 60.f;
constexpr double kGateFloor = -200.0;  // exp(-200) is 0 in fp32: clamping loses nothing
constexpr int kTileFloats = kChunk * kLd;

static_assert(kChunk == kTile, "tile helpers assume square 64×64 tiles");

__device__ __forceinline__ double clamp_gate(float g) {
  return g < kGateFloor ? kGateFloor : static_cast<double>(g);  // NaN passes through
}

static_assert(kThreads == kStageThreads && kTile == kStageEdge, "tiles are staged by tile_stage.cuh");

// dst[i][j] = mul · src[token t0+i, head h, channel d0+j] for i < L, d0+j < D; else 0 (an
// exact 0 whatever mul is: an inf scale must not put NaN into the padding).
template <typename T>
__device__ void load_tile(const T* __restrict__ src, int64_t t0, int L, int H, int h, int D,
                          int d0, float* dst, float mul = 1.f) {
  stage_tile<kLd>(dst, [&](int i, int j) {
    return (i < L && d0 + j < D) ? mul * static_cast<float>(src[((t0 + i) * H + h) * D + d0 + j]) : 0.f;
  });
}

// dst[r][c] = state[k0 + r][v0 + c] of one K×V matrix (row stride V); zero outside.
__device__ void load_state_tile(const float* __restrict__ state, int K, int V, int k0, int v0,
                                float* dst) {
  stage_tile<kLd>(dst, [&](int r, int c) {
    return (k0 + r < K && v0 + c < V) ? state[static_cast<int64_t>(k0 + r) * V + v0 + c] : 0.f;
  });
}

// b[i][j] = Σ_{s ≤ i} max(g_s, floor) for channels k0..k0+63 (fp64). Rows i ≥ L repeat b_L,
// columns past K are 0. All threads first stage the tile (coalesced loads, all in flight at
// once), then scan it in shared memory: each of the 4 × 64 threads walks 16 rows of one
// column, and adds the totals of the segments above it. Scanning straight from global
// memory put 64 dependent loads on the critical path of every tile (measured on an H200:
// it dominated the first version); 64 threads × 64 serial steps would still leave three
// quarters of the block idle. Must be called by all kThreads threads of the block.
template <typename G>
__device__ void gate_cumsum_tile(const G* __restrict__ g, int64_t t0, int L, int H, int h,
                                 int K, int k0, double* b) {
  constexpr int kSegments = kThreads / kTile, kSegRows = kChunk / kSegments;
  static_assert(kSegments * kTile == kThreads && kSegRows * kSegments == kChunk,
                "the scan splits the 64 rows evenly over the block");
  stage_tile<kLd>(
      b,
      [&](int i, int jj) {
        return (i < L && k0 + jj < K) ? static_cast<float>(g[((t0 + i) * H + h) * K + k0 + jj]) : 0.f;
      },
      [](float x) { return clamp_gate(x); });
  __syncthreads();
  const int j = static_cast<int>(threadIdx.x) % kTile, seg = static_cast<int>(threadIdx.x) / kTile;
  const int first = seg * kSegRows;
  double acc = 0.0;
  for (int i = first; i < first + kSegRows; ++i) {
    acc += b[i * kLd + j];
    b[i * kLd + j] = acc;
  }
  __syncthreads();
  double offset = 0.0;
  for (int s = 0; s < seg; ++s) offset += b[(s * kSegRows + kSegRows - 1) * kLd + j];
  __syncthreads();  // every segment's total is read before any row is shifted
  if (seg > 0)
    for (int i = first; i < first + kSegRows; ++i) b[i * kLd + j] += offset;
}

// Ownership of a 64×64 accumulator tile: the 8 warps split it into 16×32 strips, each strip
// is four m16n8 mma tiles. acc[i][j] of a thread is element (row(i, j), col(i, j)): i picks
// the 8-column mma tile, j the accumulator register (PTX m16n8 layout: c0/c1 at row
// group, c2/c3 at group + 8, columns 2·lane_in_group + (j & 1)).
struct TileCoord {
  int r0, c0;  // first row / column of this warp's strip, offset by the lane's group
  __device__ __forceinline__ int row(int /*i*/, int j) const { return r0 + ((j >> 1) << 3); }
  __device__ __forceinline__ int col(int i, int j) const { return c0 + 8 * i + (j & 1); }
};

__device__ __forceinline__ TileCoord my_block() {
  const int warp = static_cast<int>(threadIdx.x) >> 5, lane = static_cast<int>(threadIdx.x) & 31;
  return {(warp >> 1) * 16 + (lane >> 2), (warp & 1) * 32 + 2 * (lane & 3)};
}

__device__ __forceinline__ uint32_t to_tf32(float x) {
  uint32_t r;
  asm("cvt.rna.tf32.f32 %0, %1;" : "=r"(r) : "f"(x));
  return r;
}

// d += a·b on one m16n8k8 TF32 tile (fp32 accumulate).
__device__ __forceinline__ void mma_tf32(float (&d)[4], const uint32_t (&a)[4],
                                         const uint32_t (&b)[2]) {
  asm volatile(
      "mma.sync.aligned.m16n8k8.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
}

// acc += op(A) · op(B) over `depth` (a multiple of 8) with 64×64 fp32 shared tiles on the
// tensor cores; op(A)[r][p] is A[r][p] or (TA) A[p][r], op(B)[p][c] is B[p][c] or (TB)
// B[c][p]. Operands are rounded to TF32 (10-bit mantissa). kPrecise (fp32 inputs) splits
// each operand into hi + lo TF32 parts and adds the three significant products, which
// gives about fp32 accuracy (the lo·lo term is below fp32 rounding); bf16/fp16 inputs carry
// fewer mantissa bits than TF32 already, so one product suffices there.
template <bool TA, bool TB, bool kPrecise>
__device__ __forceinline__ void tile_mma(float (&acc)[4][4], const float* A, const float* B,
                                         int depth = kTile) {
  const int warp = static_cast<int>(threadIdx.x) >> 5, lane = static_cast<int>(threadIdx.x) & 31;
  const int grp = lane >> 2, tig = lane & 3;
  const int r0 = (warp >> 1) * 16, c0 = (warp & 1) * 32;
  auto opA = [&](int r, int p) { return TA ? A[p * kLd + r] : A[r * kLd + p]; };
  auto opB = [&](int p, int c) { return TB ? B[c * kLd + p] : B[p * kLd + c]; };
#pragma unroll 2
  for (int p = 0; p < depth; p += 8) {
    const float af[4] = {opA(r0 + grp, p + tig), opA(r0 + grp + 8, p + tig),
                         opA(r0 + grp, p + tig + 4), opA(r0 + grp + 8, p + tig + 4)};
    uint32_t a_hi[4], a_lo[4];
#pragma unroll
    for (int x = 0; x < 4; ++x) {
      a_hi[x] = to_tf32(af[x]);
      if (kPrecise) a_lo[x] = to_tf32(af[x] - __uint_as_float(a_hi[x]));
    }
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const float bf[2] = {opB(p + tig, c0 + 8 * i + grp), opB(p + tig + 4, c0 + 8 * i + grp)};
      uint32_t b_hi[2] = {to_tf32(bf[0]), to_tf32(bf[1])};
      if (kPrecise) {
        const uint32_t b_lo[2] = {to_tf32(bf[0] - __uint_as_float(b_hi[0])),
                                  to_tf32(bf[1] - __uint_as_float(b_hi[1]))};
        mma_tf32(acc[i], a_lo, b_hi);  // small terms first
        mma_tf32(acc[i], a_hi, b_lo);
      }
      mma_tf32(acc[i], a_hi, b_hi);
    }
  }
}

// fp32 and fp16 inputs get the split-precision products, bf16 plain TF32 (see tile_mma).
// fp16 carries as many mantissa bits as TF32, so one TF32 rounding of the gated operands
// doubled its error: the H100 run put dg at (2048, 64, mild gate) at 5.1e-3 against the
// 5e-3 bound; bf16's 8-bit mantissa leaves TF32's rounding well below its own.
template <typename T>
constexpr bool kPreciseFor = std::is_same<T, float>::value || std::is_same<T, at::Half>::value;

__device__ __forceinline__ void zero(float (&acc)[4][4]) {
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) acc[i][j] = 0.f;
}

__device__ __forceinline__ void store_block(const float (&acc)[4][4], float* dst) {
  const TileCoord tc = my_block();
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) dst[tc.row(i, j) * kLd + tc.col(i, j)] = acc[i][j];
}

// Keeps the causal part (column ≤ row) of a 64×64 block.
__device__ __forceinline__ void mask_causal(float (&acc)[4][4]) {
  const TileCoord tc = my_block();
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j)
      if (tc.col(i, j) > tc.row(i, j)) acc[i][j] = 0.f;
}

// Exact intra-chunk attention for one 64-channel slice: acc[i][j] += Σ_c qs_ic k_jc
// exp(b_ic − b_jc), j ≤ i, with the exponent formed in fp64 (used when factorising would
// overflow).
__device__ void pairwise_attention(float (&acc)[4][4], const float* qs, const float* k,
                                   const double* b) {
  const TileCoord tc = my_block();
  // i, j unrolled so that acc stays in registers (a dynamically indexed acc lives in local
  // memory for the whole kernel, fast path included); the channel loop stays rolled, which
  // keeps the 16 copies small.
#pragma unroll
  for (int i = 0; i < 4; ++i) {
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int row = tc.row(i, j), col = tc.col(i, j);
      if (col > row) continue;
      float s = 0.f;
#pragma unroll 1
      for (int c = 0; c < kTile; ++c)
        s += qs[row * kLd + c] * k[col * kLd + c] *
             __expf(static_cast<float>(b[row * kLd + c] - b[col * kLd + c]));
      acc[i][j] += s;
    }
  }
}

// Chunk table row: {sequence, first token (row of the B·T axis), length, chunk in sequence}.
struct ChunkRow {
  int64_t seq, t0, len, index;
};

__device__ __forceinline__ ChunkRow chunk_row(const int64_t* chunks, int64_t c) {
  return {chunks[c * 4], chunks[c * 4 + 1], chunks[c * 4 + 2], chunks[c * 4 + 3]};
}

// ---------------------------------------------------------------------------------------
// Forward / state kernels

// Whether any K tile of chunk c, head h flagged a cumulative gate outside [-60, 60].
__device__ __forceinline__ bool chunk_is_unsafe(const uint8_t* unsafe, int64_t c, int H, int h,
                                                int K) {
  const int n_kt = (K + kTile - 1) / kTile;
  bool bad = false;
  for (int t = 0; t < n_kt; ++t) bad |= unsafe[(c * H + h) * n_kt + t] != 0;
  return bad;
}

// One 64×64 tile of a chunk's outer product Σ_i (x_i ⊙ f_i)[k] y_i[v], x ∈ {k, scale·q}:
//   forward  ΔS_c  with x = k,       f_i = exp(b_L − b_i), y = v   (kDecayToEnd)
//   backward ΔdS_c with x = scale·q, f_i = exp(b_i),       y = do
// In the forward, the tiles of the first V tile (v0 = 0) also write the chunk's decay
// exp(b_L) for their 64 channels and the flag unsafe[c, h, k-tile] — set when some
// cumulative gate of the tile leaves [-60, 60] (or is NaN), i.e. when the factorised
// products of the output/gradient kernels could overflow and the chunk must take the exact
// pairwise path. (This was a separate kernel that read g once more.)
template <typename T, typename G, bool kDecayToEnd>
__global__ void chunk_outer_kernel(const T* __restrict__ x, const T* __restrict__ y,
                                   const G* __restrict__ g, const int64_t* __restrict__ chunks,
                                   int H, int K, int V, float x_scale, float* __restrict__ out_all,
                                   float* __restrict__ decay, uint8_t* __restrict__ unsafe) {
  extern __shared__ unsigned char smem_raw[];
  double* sb = reinterpret_cast<double*>(smem_raw);
  float* sx = reinterpret_cast<float*>(sb + kTileFloats);
  float* sy = sx + kTileFloats;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int n_vt = (V + kTile - 1) / kTile;
  const int k0 = (blockIdx.z / n_vt) * kTile, v0 = (blockIdx.z % n_vt) * kTile;
  const ChunkRow row = chunk_row(chunks, c);
  const int L = static_cast<int>(row.len);
  load_tile(x, row.t0, L, H, h, K, k0, sx, x_scale);
  load_tile(y, row.t0, L, H, h, V, v0, sy);
  gate_cumsum_tile(g, row.t0, L, H, h, K, k0, sb);
  __syncthreads();
  if (kDecayToEnd && v0 == 0) {
    bool bad = false;
    for (int idx = threadIdx.x; idx < L * kTile; idx += blockDim.x) {
      if (!(fabs(sb[idx / kTile * kLd + idx % kTile]) <= kMaxFactorExp)) bad = true;  // NaN too
    }
    bad = __syncthreads_or(bad);
    if (threadIdx.x < kTile && k0 + static_cast<int>(threadIdx.x) < K)
      decay[(c * H + h) * K + k0 + threadIdx.x] = expf(static_cast<float>(sb[(L - 1) * kLd + threadIdx.x]));
    const int n_kt = (K + kTile - 1) / kTile;
    if (threadIdx.x == 0) unsafe[(c * H + h) * n_kt + k0 / kTile] = bad ? 1 : 0;
  }
  for (int idx = threadIdx.x; idx < kChunk * kTile; idx += blockDim.x) {
    const int i = idx / kTile, j = idx % kTile;
    const double e = kDecayToEnd ? sb[(L - 1) * kLd + j] - sb[i * kLd + j] : sb[i * kLd + j];
    sx[i * kLd + j] *= __expf(static_cast<float>(e));
  }
  __syncthreads();
  float acc[4][4];
  zero(acc);
  tile_mma<true, false, kPreciseFor<T>>(acc, sx, sy);
  const TileCoord tc = my_block();
  float* out = out_all + (c * H + h) * static_cast<int64_t>(K) * V;
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int r = k0 + tc.row(i, j), col = v0 + tc.col(i, j);
      if (r < K && col < V) out[r * V + col] = acc[i][j];
    }
}

// Walks the chunks of one (sequence, head) for each state element. Forward: on entry
// states[c] holds ΔS_c, on exit the state entering chunk c; `running` starts at the initial
// state and ends at the final one. Reverse: on entry ΔdS_c = (scale·q ⊙ e^b)ᵀ do, on exit
// the gradient of the state leaving chunk c; `running` starts at d final and ends at
// d initial.
// With `entering` set (the bf16 forward), the states entering the chunks go there, rounded
// to bf16 (the operand type of the output product), and `states` keeps ΔS.
// kAhead: the chunks whose ΔS_c and decay loads are in flight together (HORIZONSTREAM_GLA_SCAN,
// below). At T = 28854 and 16 heads the walk has 256 blocks of 256 threads and 451 chunks
// each: ~57 rounds at kAhead = 8, each about a DRAM round trip, and 177 MB moved in ~90 µs
// (~2 TB/s, run 4's profile on an H200); 16 or 32 put more bytes in flight per thread where
// the (sequence, head) pairs are few.
// The launch bound keeps 2 blocks of 256 threads per SM at kAhead ≥ 16 (≤ 128 registers;
// ptxas: 115 at 16, 128 with ~190 B of spills at 32): unbounded, the 64-bit addresses of the
// loads in flight took it to 148–200 registers, one block per SM and a second wave at
// T = 28854 (256 blocks). kAhead = 8 keeps its 72–80 registers (the bound, which tells NVVM
// the block size, changes some of its index arithmetic in the PTX).
template <bool kReverse, int kAhead = 8>
__global__ void __launch_bounds__(kThreads, kAhead > 8 ? 2 : 1)
    state_scan_kernel(float* __restrict__ states, const float* __restrict__ decay,
                                  const int64_t* __restrict__ seqs, int H, int K, int V,
                                  const float* __restrict__ start, float* __restrict__ finish,
                                  __nv_bfloat16* __restrict__ entering = nullptr) {
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int64_t e = static_cast<int64_t>(blockIdx.y) * blockDim.x + threadIdx.x;
  const int64_t KV = static_cast<int64_t>(K) * V;
  if (e >= KV) return;
  const int kk = static_cast<int>(e / V);
  const int64_t first = seqs[n * 2], count = seqs[n * 2 + 1];
  float s = start ? start[nh * KV + e] : 0.f;
  // The walk is serial in s only: the ΔS_c and decay loads of the next kAhead chunks do not
  // depend on it, so they are issued together before the FMAs. One dependent load per chunk
  // (~0.6 µs of DRAM latency × 451 chunks at T = 28854) was the first version's cost.
  for (int64_t i0 = 0; i0 < count; i0 += kAhead) {
    float delta[kAhead], dec[kAhead];
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      const int64_t i = i0 + u;
      const int64_t c = kReverse ? first + count - 1 - i : first + i;
      const bool live = i < count;
      delta[u] = live ? states[(c * H + h) * KV + e] : 0.f;
      dec[u] = live ? decay[(c * H + h) * K + kk] : 1.f;
    }
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      const int64_t i = i0 + u;
      if (i < count) {
        const int64_t c = kReverse ? first + count - 1 - i : first + i;
        if (entering != nullptr) {
          entering[(c * H + h) * KV + e] = __float2bfloat16_rn(s);
        } else {
          states[(c * H + h) * KV + e] = s;
        }
        s = fmaf(dec[u], s, delta[u]);
      }
    }
  }
  finish[nh * KV + e] = s;
}

// o = (scale·q ⊙ e^b) S_c + A v for one 64-wide V tile of one chunk. Two blocks per SM
// (its shared memory allows two): the launch bound caps the registers at 128, which the
// staged tile loads would otherwise take past (139).
template <typename T, typename G>
__global__ void __launch_bounds__(kThreads, 2) chunk_output_kernel(const T* __restrict__ q, const T* __restrict__ k,
                                    const T* __restrict__ v, const G* __restrict__ g,
                                    const int64_t* __restrict__ chunks,
                                    const uint8_t* __restrict__ unsafe,
                                    const float* __restrict__ states, int H, int K, int V,
                                    float scale, T* __restrict__ o) {
  extern __shared__ unsigned char smem_raw[];
  double* sb = reinterpret_cast<double*>(smem_raw);
  float* sq = reinterpret_cast<float*>(sb + kTileFloats);
  float* sk = sq + kTileFloats;
  float* sS = sk + kTileFloats;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int v0 = blockIdx.z * kTile;
  const ChunkRow row = chunk_row(chunks, c);
  const int L = static_cast<int>(row.len);
  const bool exact = chunk_is_unsafe(unsafe, c, H, h, K);
  const float* S = states + (c * H + h) * static_cast<int64_t>(K) * V;
  float acc_o[4][4], acc_a[4][4];
  zero(acc_o);
  zero(acc_a);
  for (int k0 = 0; k0 < K; k0 += kTile) {
    load_tile(q, row.t0, L, H, h, K, k0, sq, scale);
    load_tile(k, row.t0, L, H, h, K, k0, sk);
    gate_cumsum_tile(g, row.t0, L, H, h, K, k0, sb);
    load_state_tile(S, K, V, k0, v0, sS);
    __syncthreads();
    if (exact) pairwise_attention(acc_a, sq, sk, sb);
    __syncthreads();
    for (int idx = threadIdx.x; idx < kChunk * kTile; idx += blockDim.x) {
      const int i = idx / kTile, j = idx % kTile;
      const float bij = static_cast<float>(sb[i * kLd + j]);
      sq[i * kLd + j] *= __expf(bij);
      if (!exact) sk[i * kLd + j] *= __expf(-bij);
    }
    __syncthreads();
    tile_mma<false, false, kPreciseFor<T>>(acc_o, sq, sS);
    if (!exact) tile_mma<false, true, kPreciseFor<T>>(acc_a, sq, sk);
    __syncthreads();
  }
  mask_causal(acc_a);
  store_block(acc_a, sk);
  load_tile(v, row.t0, L, H, h, V, v0, sq);
  __syncthreads();
  tile_mma<false, false, kPreciseFor<T>>(acc_o, sk, sq);
  const TileCoord tc = my_block();
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int t = tc.row(i, j), col = v0 + tc.col(i, j);
      if (t < L && col < V) o[((row.t0 + t) * H + h) * V + col] = static_cast<T>(acc_o[i][j]);
    }
}

// Everything of the backward that lives inside one chunk, for one head: dq, dk, dv and
// dg_local (the reverse cumulative sum of q⊙dq − k⊙dk inside the chunk; its total per
// channel goes to dg_total for the suffix pass). S = state entering the chunk, dH =
// gradient of the state leaving it.
template <typename T, typename G>
__global__ void chunk_grad_kernel(const T* __restrict__ q, const T* __restrict__ k,
                                  const T* __restrict__ v, const G* __restrict__ g,
                                  const T* __restrict__ dout, const int64_t* __restrict__ chunks,
                                  const uint8_t* __restrict__ unsafe,
                                  const float* __restrict__ states,
                                  const float* __restrict__ dstates, int H, int K, int V,
                                  float scale, T* __restrict__ dq, T* __restrict__ dk,
                                  T* __restrict__ dv, float* __restrict__ dg_local,
                                  float* __restrict__ dg_total) {
  extern __shared__ unsigned char smem_raw[];
  double* sb = reinterpret_cast<double*>(smem_raw);
  float* sA = reinterpret_cast<float*>(sb + kTileFloats);
  float* sdA = sA + kTileFloats;
  float* t1 = sdA + kTileFloats;
  float* t2 = t1 + kTileFloats;
  float* t3 = t2 + kTileFloats;
  float* t4 = t3 + kTileFloats;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const ChunkRow row = chunk_row(chunks, c);
  const int L = static_cast<int>(row.len);
  const bool exact = chunk_is_unsafe(unsafe, c, H, h, K);
  const int64_t KV = static_cast<int64_t>(K) * V;
  const float* S = states + (c * H + h) * KV;
  const float* dH = dstates + (c * H + h) * KV;
  const TileCoord tc = my_block();
  float acc[4][4], acc2[4][4];

  // dA = causal(do vᵀ)
  zero(acc);
  for (int v0 = 0; v0 < V; v0 += kTile) {
    load_tile(dout, row.t0, L, H, h, V, v0, t1);
    load_tile(v, row.t0, L, H, h, V, v0, t2);
    __syncthreads();
    tile_mma<false, true, kPreciseFor<T>>(acc, t1, t2);
    __syncthreads();
  }
  mask_causal(acc);
  store_block(acc, sdA);

  // A = causal(scale·q kᵀ ⊙ decay), as in the forward
  zero(acc);
  for (int k0 = 0; k0 < K; k0 += kTile) {
    load_tile(q, row.t0, L, H, h, K, k0, t1, scale);
    load_tile(k, row.t0, L, H, h, K, k0, t2);
    gate_cumsum_tile(g, row.t0, L, H, h, K, k0, sb);
    __syncthreads();
    if (exact) {
      pairwise_attention(acc, t1, t2, sb);
    } else {
      for (int idx = threadIdx.x; idx < kChunk * kTile; idx += blockDim.x) {
        const int i = idx / kTile, j = idx % kTile;
        const float bij = static_cast<float>(sb[i * kLd + j]);
        t1[i * kLd + j] *= __expf(bij);
        t2[i * kLd + j] *= __expf(-bij);
      }
      __syncthreads();
      tile_mma<false, true, kPreciseFor<T>>(acc, t1, t2);
    }
    __syncthreads();
  }
  mask_causal(acc);
  store_block(acc, sA);
  __syncthreads();

  // dq, dk and dg_local, one 64-channel slice of K at a time
  for (int k0 = 0; k0 < K; k0 += kTile) {
    // inter-chunk parts: do Sᵀ and v dHᵀ, summed over V
    zero(acc);
    zero(acc2);
    for (int v0 = 0; v0 < V; v0 += kTile) {
      load_tile(dout, row.t0, L, H, h, V, v0, t3);
      load_state_tile(S, K, V, k0, v0, t4);
      __syncthreads();
      tile_mma<false, true, kPreciseFor<T>>(acc, t3, t4);
      __syncthreads();
      load_tile(v, row.t0, L, H, h, V, v0, t3);
      load_state_tile(dH, K, V, k0, v0, t4);
      __syncthreads();
      tile_mma<false, true, kPreciseFor<T>>(acc2, t3, t4);
      __syncthreads();
    }
    load_tile(q, row.t0, L, H, h, K, k0, t1, scale);  // scale·q
    load_tile(k, row.t0, L, H, h, K, k0, t2);
    gate_cumsum_tile(g, row.t0, L, H, h, K, k0, sb);
    __syncthreads();
    float dqs[4][4], dkk[4][4];
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = tc.row(i, j), cc = tc.col(i, j);
        const double b = sb[r * kLd + cc];
        dqs[i][j] = acc[i][j] * __expf(static_cast<float>(b));
        dkk[i][j] = acc2[i][j] * __expf(static_cast<float>(sb[(L - 1) * kLd + cc] - b));
      }
    if (exact) {  // i, j unrolled, token loops rolled (see pairwise_attention)
#pragma unroll
      for (int i = 0; i < 4; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          const int r = tc.row(i, j), cc = tc.col(i, j);
          float sq_ = 0.f, sk_ = 0.f;
#pragma unroll 1
          for (int s = 0; s <= r; ++s)  // dq: keys s ≤ r
            sq_ += sdA[r * kLd + s] * t2[s * kLd + cc] *
                   __expf(static_cast<float>(sb[r * kLd + cc] - sb[s * kLd + cc]));
#pragma unroll 1
          for (int s = r; s < kChunk; ++s)  // dk: queries s ≥ r
            sk_ += sdA[s * kLd + r] * t1[s * kLd + cc] *
                   __expf(static_cast<float>(sb[s * kLd + cc] - sb[r * kLd + cc]));
          dqs[i][j] += sq_;
          dkk[i][j] += sk_;
        }
    } else {
      // K̃ = k e^{-b} into t3, Q̃ = scale·q e^{b} into t4
      for (int idx = threadIdx.x; idx < kChunk * kTile; idx += blockDim.x) {
        const int i = idx / kTile, j = idx % kTile;
        const float bij = static_cast<float>(sb[i * kLd + j]);
        t3[i * kLd + j] = t2[i * kLd + j] * __expf(-bij);
        t4[i * kLd + j] = t1[i * kLd + j] * __expf(bij);
      }
      __syncthreads();
      zero(acc);
      zero(acc2);
      tile_mma<false, false, kPreciseFor<T>>(acc, sdA, t3);  // dA K̃
      tile_mma<true, false, kPreciseFor<T>>(acc2, sdA, t4);  // dAᵀ Q̃
#pragma unroll
      for (int i = 0; i < 4; ++i)
#pragma unroll
        for (int j = 0; j < 4; ++j) {
          const float bij = static_cast<float>(sb[tc.row(i, j) * kLd + tc.col(i, j)]);
          dqs[i][j] += acc[i][j] * __expf(bij);
          dkk[i][j] += acc2[i][j] * __expf(-bij);
        }
    }
    __syncthreads();
    // q⊙dq − k⊙dk = (scale·q)⊙d(scale·q) − k⊙dk, then its suffix sum over the chunk's rows
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = tc.row(i, j), cc = tc.col(i, j);
        t3[r * kLd + cc] = t1[r * kLd + cc] * dqs[i][j] - t2[r * kLd + cc] * dkk[i][j];
        if (r < L && k0 + cc < K) {
          const int64_t off = ((row.t0 + r) * H + h) * K + k0 + cc;
          dq[off] = static_cast<T>(scale * dqs[i][j]);
          dk[off] = static_cast<T>(dkk[i][j]);
        }
      }
    __syncthreads();
    if (threadIdx.x < kTile && k0 + static_cast<int>(threadIdx.x) < K) {
      const int cc = threadIdx.x;
      float run = 0.f;
      for (int r = L - 1; r >= 0; --r) {
        run += t3[r * kLd + cc];
        dg_local[((row.t0 + r) * H + h) * K + k0 + cc] = run;
      }
      dg_total[(c * H + h) * K + k0 + cc] = run;
    }
    __syncthreads();
  }

  // dv = Aᵀ do + k̂ dH, one 64-wide slice of V at a time
  for (int v0 = 0; v0 < V; v0 += kTile) {
    zero(acc);
    load_tile(dout, row.t0, L, H, h, V, v0, t1);
    __syncthreads();
    tile_mma<true, false, kPreciseFor<T>>(acc, sA, t1);
    __syncthreads();
    for (int k0 = 0; k0 < K; k0 += kTile) {
      load_tile(k, row.t0, L, H, h, K, k0, t2);
      gate_cumsum_tile(g, row.t0, L, H, h, K, k0, sb);
      load_state_tile(dH, K, V, k0, v0, t3);
      __syncthreads();
      for (int idx = threadIdx.x; idx < kChunk * kTile; idx += blockDim.x) {
        const int i = idx / kTile, j = idx % kTile;
        t2[i * kLd + j] *= __expf(static_cast<float>(sb[(L - 1) * kLd + j] - sb[i * kLd + j]));
      }
      __syncthreads();
      tile_mma<false, false, kPreciseFor<T>>(acc, t2, t3);
      __syncthreads();
    }
#pragma unroll
    for (int i = 0; i < 4; ++i)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = tc.row(i, j), col = v0 + tc.col(i, j);
        if (r < L && col < V) dv[((row.t0 + r) * H + h) * V + col] = static_cast<T>(acc[i][j]);
      }
  }
}

// dg offsets: for each (sequence, head, channel), the suffix sum of the chunk totals of
// later chunks plus Σ_v dS_T ⊙ S_T (the final-state term).
__global__ void dg_offset_kernel(const float* __restrict__ dg_total, const int64_t* __restrict__ seqs,
                                 const float* __restrict__ dht, const float* __restrict__ final_state,
                                 int H, int K, int V, float* __restrict__ offsets) {
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int kk = blockIdx.y * blockDim.x + threadIdx.x;
  if (kk >= K) return;
  float run = 0.f;
  if (dht) {
    const int64_t base = (static_cast<int64_t>(nh) * K + kk) * V;
    for (int j = 0; j < V; ++j) run += dht[base + j] * final_state[base + j];
  }
  const int64_t first = seqs[n * 2], count = seqs[n * 2 + 1];
  // Serial in `run` only: the totals of the next kAhead chunks are loaded together (as in
  // state_scan_kernel), not one dependent load per chunk (451 chunks at T = 28854).
  constexpr int kAhead = 8;
  for (int64_t i0 = count - 1; i0 >= 0; i0 -= kAhead) {
    float total[kAhead];
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      const int64_t i = i0 - u;
      total[u] = i >= 0 ? dg_total[((first + i) * H + h) * K + kk] : 0.f;
    }
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      const int64_t i = i0 - u;
      if (i >= 0) {
        offsets[((first + i) * H + h) * K + kk] = run;
        run += total[u];
      }
    }
  }
}

// dg = dg_local + the chunk's offset, written in the gate's dtype (Out; in place when fp32),
// so that no separate conversion pass reads and writes dg again.
template <typename Out>
__global__ void dg_finish_kernel(const float* dg_local, const float* __restrict__ offsets,
                                 const int64_t* __restrict__ chunks, int H, int K, Out* dg) {  // may alias
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const ChunkRow row = chunk_row(chunks, c);
  for (int64_t idx = threadIdx.x; idx < row.len * K; idx += blockDim.x) {
    const int64_t i = idx / K;
    const int kk = static_cast<int>(idx % K);
    const int64_t at = ((row.t0 + i) * H + h) * K + kk;
    dg[at] = static_cast<Out>(dg_local[at] + offsets[(c * H + h) * K + kk]);
  }
}

// Token-by-token recurrence (fused_recurrent_gla, gla_step). Block = 32 value columns × 8 (or 4)
// key groups; each thread keeps S[k][v] for its column and k ≡ group (mod groups) in
// registers (K ≤ 256), so the state is read and written once per call.
constexpr int kRecCols = 32, kRecGroups = 8, kRecMaxK = 256;

// kPer state entries per thread: K ≤ kGroups·kPer. Sizing it to K keeps registers (and so
// occupancy) where K is small: the H200 run showed 128 registers/thread for K = 64 with a
// single size for K ≤ 256, and gla_step at 17% of the copy bandwidth.
// G is the gate's storage type (T, or fp32 when g's dtype differs from q's). seq_bounds
// [N, 2] = {first token, length} per sequence, or nullptr for N sequences of uniform_len
// tokens each (gla_step: no bounds tensor to build, so one kernel launch per call).
// kGroups: key groups per block (blockDim.y), 8 by default; 4 (HORIZONSTREAM_GLA_REC_GROUPS=4,
// K ≤ 64) halves the blocks and doubles the state entries each thread has in flight. Why:
// run 5 (H100) had gla_step at (64, 1, 16, 64, 64) at 49.6% of the copy bandwidth; its 2,048
// blocks of 256 threads run in two waves, each paying the load → compute → store latency.
template <typename T, typename G, int kPer, int kGroups = kRecGroups>
__global__ void recurrent_kernel(const T* __restrict__ q, const T* __restrict__ k,
                                 const T* __restrict__ v, const G* __restrict__ g,
                                 const int64_t* __restrict__ seq_bounds, int64_t uniform_len,
                                 int H, int K, int V, float scale, float* __restrict__ state,
                                 T* __restrict__ o) {
  __shared__ float sq[kRecMaxK], sk[kRecMaxK], sdecay[kRecMaxK], sv[kRecCols];
  __shared__ float partial[kGroups][kRecCols];
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int tx = threadIdx.x, ty = threadIdx.y;
  const int tid = ty * kRecCols + tx;
  const int col = blockIdx.y * kRecCols + tx;
  const int64_t bos = seq_bounds ? seq_bounds[n * 2] : n * uniform_len;
  const int64_t len = seq_bounds ? seq_bounds[n * 2 + 1] : uniform_len;
  float* S = state + static_cast<int64_t>(nh) * K * V;
  float s[kPer];
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kGroups + ty;
    s[m] = (kk < K && col < V) ? S[kk * V + col] : 0.f;
  }
  for (int64_t t = bos; t < bos + len; ++t) {
    const int64_t row = t * H + h;
    for (int i = tid; i < K; i += kRecCols * kGroups) {
      sq[i] = scale * static_cast<float>(q[row * K + i]);
      sk[i] = static_cast<float>(k[row * K + i]);
      sdecay[i] = __expf(static_cast<float>(g[row * K + i]));
    }
    if (ty == 0) sv[tx] = col < V ? static_cast<float>(v[row * V + col]) : 0.f;
    __syncthreads();
    float acc = 0.f;
#pragma unroll
    for (int m = 0; m < kPer; ++m) {
      const int kk = m * kGroups + ty;
      if (kk < K) {
        s[m] = fmaf(sdecay[kk], s[m], sk[kk] * sv[tx]);
        acc = fmaf(sq[kk], s[m], acc);
      }
    }
    partial[ty][tx] = acc;
    __syncthreads();
    if (ty == 0 && col < V) {
      float total = 0.f;
#pragma unroll
      for (int r = 0; r < kGroups; ++r) total += partial[r][tx];
      o[row * V + col] = static_cast<T>(total);
    }
    __syncthreads();
  }
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kGroups + ty;
    if (kk < K && col < V) S[kk * V + col] = s[m];
  }
}

// The same recurrence with 16-byte state accesses (HORIZONSTREAM_GLA_REC, see rec_vec4; V a
// multiple of 4, the state 16-byte aligned). Block = 16 column quads (64 value columns) × 16 key groups;
// thread (quad cq, group ty) keeps S[k][4cq…4cq+3] for k ≡ ty (mod 16) as kPer float4s
// (K ≤ 16·kPer). Why: run 6 (H100) had gla_step at (64, 1, 16, 64, 64) at 51.6% of the copy
// bandwidth (bar 60%) with 4-byte accesses, and halving its blocks (4 key groups) gained only
// 5%. Here a warp reads 2 state rows of 256 contiguous bytes with one 16-byte access per lane,
// a quarter of the load/store instructions; (64, 1, 16, 64, 64) is 1,024 blocks (at 64
// registers, 4 blocks per SM: two waves on 132 SMs). The state is read and written with the streaming hints (__ldcs / __stcs: touched
// once, so it need not stay in L2 ahead of q, k, v, g). Run 7 (H100): 62% of the copy
// bandwidth at (64, 1, 16, 64, 64) (scalar: 51%), gla_step's default (see rec_vec4).
constexpr int kVecQuads = 16, kVecGroups = 16, kVecCols = 4 * kVecQuads;

template <typename T, typename G, int kPer>
__global__ void __launch_bounds__(kVecQuads * kVecGroups) recurrent_vec4_kernel(
    const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v, const G* __restrict__ g,
    const int64_t* __restrict__ seq_bounds, int64_t uniform_len, int H, int K, int V, float scale,
    float* __restrict__ state, T* __restrict__ o) {
  __shared__ float sq[kRecMaxK], sk[kRecMaxK], sdecay[kRecMaxK];
  __shared__ __align__(16) float sv[kVecCols];  // read as float4s
  __shared__ float4 partial[kVecGroups][kVecQuads];
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int tid = threadIdx.x, cq = tid % kVecQuads, ty = tid / kVecQuads;
  const int c0 = blockIdx.y * kVecCols;
  const int col = c0 + 4 * cq;  // first of this thread's 4 columns; all 4 are < V or none (V % 4 == 0)
  const int64_t bos = seq_bounds ? seq_bounds[n * 2] : n * uniform_len;
  const int64_t len = seq_bounds ? seq_bounds[n * 2 + 1] : uniform_len;
  float4* S = reinterpret_cast<float4*>(state + static_cast<int64_t>(nh) * K * V);
  const int V4 = V / 4;
  float4 s[kPer];
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kVecGroups + ty;
    s[m] = (kk < K && col < V) ? __ldcs(S + kk * V4 + col / 4) : make_float4(0.f, 0.f, 0.f, 0.f);
  }
  for (int64_t t = bos; t < bos + len; ++t) {
    const int64_t row = t * H + h;
    for (int i = tid; i < K; i += kVecQuads * kVecGroups) {
      sq[i] = scale * static_cast<float>(q[row * K + i]);
      sk[i] = static_cast<float>(k[row * K + i]);
      sdecay[i] = __expf(static_cast<float>(g[row * K + i]));
    }
    if (tid < kVecCols) sv[tid] = c0 + tid < V ? static_cast<float>(v[row * V + c0 + tid]) : 0.f;
    __syncthreads();
    const float4 vv = reinterpret_cast<const float4*>(sv)[cq];
    float4 acc = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll
    for (int m = 0; m < kPer; ++m) {
      const int kk = m * kVecGroups + ty;
      if (kk < K) {
        const float d = sdecay[kk], kv = sk[kk], qv = sq[kk];
        s[m].x = fmaf(d, s[m].x, kv * vv.x);
        s[m].y = fmaf(d, s[m].y, kv * vv.y);
        s[m].z = fmaf(d, s[m].z, kv * vv.z);
        s[m].w = fmaf(d, s[m].w, kv * vv.w);
        acc.x = fmaf(qv, s[m].x, acc.x);
        acc.y = fmaf(qv, s[m].y, acc.y);
        acc.z = fmaf(qv, s[m].z, acc.z);
        acc.w = fmaf(qv, s[m].w, acc.w);
      }
    }
    partial[ty][cq] = acc;
    __syncthreads();
    if (tid < kVecCols && c0 + tid < V) {
      // column c0 + tid: component tid % 4 of quad tid / 4, summed over the 16 key groups
      const float* p = reinterpret_cast<const float*>(&partial[0][0]) + tid;
      float total = 0.f;
#pragma unroll
      for (int r = 0; r < kVecGroups; ++r) total += p[r * kVecCols];
      o[row * V + c0 + tid] = static_cast<T>(total);
    }
    __syncthreads();  // sq, sk, sdecay, sv and partial are rewritten for the next token
  }
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kVecGroups + ty;
    if (kk < K && col < V) __stcs(S + kk * V4 + col / 4, s[m]);
  }
}

// ---------------------------------------------------------------------------------------
// Host side

constexpr size_t tile_bytes(int n_double, int n_float) {
  return sizeof(double) * kTileFloats * n_double + sizeof(float) * kTileFloats * n_float;
}

struct GlaShapes {
  int64_t B, T, H, K, V;
};

GlaShapes check_inputs(const char* op, const at::Tensor& q, const at::Tensor& k,
                       const at::Tensor& v, const at::Tensor& g) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && v.dim() == 4 && g.dim() == 4, op,
              ": q, k, v, g must be 4-D");
  const GlaShapes s{q.size(0), q.size(1), q.size(2), q.size(3), v.size(3)};
  TORCH_CHECK(k.sizes() == q.sizes() && g.sizes() == q.sizes(), op, ": k, g must match q");
  TORCH_CHECK(v.size(0) == s.B && v.size(1) == s.T && v.size(2) == s.H, op, ": v must match q");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(), op,
              ": q, k, v must share a dtype");
  TORCH_CHECK(q.scalar_type() != at::kDouble, op,
              ": fp64 is not supported by the CUDA kernels (use the CPU or backend='reference')");
  TORCH_CHECK(s.K <= 256 && s.V <= 256, op, ": the CUDA kernels support K, V <= 256, got K=",
              s.K, ", V=", s.V);
  return s;
}

at::Tensor state_or_zeros(const std::optional<at::Tensor>& st, int64_t N, const GlaShapes& s,
                          const at::TensorOptions& opts) {
  if (st.has_value() && st->defined()) {
    TORCH_CHECK(st->dim() == 4 && st->size(0) == N && st->size(1) == s.H &&
                    st->size(2) == s.K && st->size(3) == s.V,
                "state must be [N, H, K, V]");
    return st->to(at::kFloat).contiguous().clone();
  }
  return at::zeros({N, s.H, s.K, s.V}, opts.dtype(at::kFloat));
}

// Steps 1–3: decay/flags, states entering every chunk, final state (in `running`). The bf16
// forward (gla_mma16.cuh) leaves the entering states in `entering16`, and ΔS in `states` with
// fp32 increments (HORIZONSTREAM_GLA_FWD_DELTAS=fp32); with bf16 increments and in the fused
// walk, `states` stays undefined (the output kernel reads only `entering16` and `unsafe`).
struct StatePass {
  at::Tensor decay, unsafe, states, entering16;
};

// HORIZONSTREAM_GLA_BF16 = mma16 (default) | tf32: the kernels of chunk_gla's forward for
// bf16 inputs (gla_mma16.cuh, or the TF32 kernels here), read at every call so that one
// process can time both (benchmarks) and the tests can run both. Anything else is an
// error, not a silent default.
bool want_mma16() { return env_choice("chunk_gla", "HORIZONSTREAM_GLA_BF16", {"mma16", "tf32"}) == 0; }

bool aligned16(const at::Tensor& t) { return reinterpret_cast<uintptr_t>(t.data_ptr()) % 16 == 0; }

// Whether the forward takes the bf16 tensor-core kernels: bf16 q/k/v, head dims in whole
// 16-byte pieces (cp.async copies rows in 16-byte pieces), 16-byte aligned data, and the
// choice above (`wanted`, read once per call). fp16 keeps the TF32 kernels: k ⊙ e^{−b} would
// overflow fp16's range.
bool use_mma16(bool wanted, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
               const at::Tensor& g, const GlaShapes& s) {
  return wanted && q.scalar_type() == at::kBFloat16 && s.K % 8 == 0 && s.V % 8 == 0 && aligned16(q) &&
         aligned16(k) && aligned16(v) && aligned16(g);
}

// HORIZONSTREAM_GLA_BWD16 = mma16w (default) | mma16 | tf32: the chunk gradient kernel of
// the backward for bf16 inputs with K, V ≤ 64: gla_mma16.cuh's chunk_grad16w_kernel (8 warps,
// a 16 × 32 quadrant of every product each), chunk_grad16_kernel (4 warps, the same products;
// dq, dk, dv bit for bit the same), or the TF32 kernel here. Run 5 (H100): fwd+bwd at (8,
// 2048, 16, 64, 64) 1.489 ms with mma16 against 2.509 ms with tf32; run 14 (H100): 1.383 →
// 1.348 ms with mma16w, and 2.395 → 2.341 ms at (1, 28854, 16, 64, 64). Checked at every
// call, like HORIZONSTREAM_GLA_BF16.
enum class Grad16 { kMma16Wide, kMma16, kTf32 };
Grad16 want_mma16_grad() {
  return static_cast<Grad16>(env_choice("chunk_gla", "HORIZONSTREAM_GLA_BWD16", {"mma16w", "mma16", "tf32"}));
}

bool use_mma16_grad(Grad16 wanted, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                    const at::Tensor& g, const at::Tensor& dout, const GlaShapes& s) {
  return wanted != Grad16::kTf32 && q.scalar_type() == at::kBFloat16 && s.K <= 64 && s.V <= 64 && s.K % 8 == 0 &&
         s.V % 8 == 0 && aligned16(q) && aligned16(k) && aligned16(v) && aligned16(g) && aligned16(dout);
}

// HORIZONSTREAM_GLA_SCAN = 8 (default) | 16 | 32: the kAhead of state_scan_kernel and
// gla16::state_scan16_kernel, for every state scan of chunk_gla (the forward's, the
// backward's recomputed one and its reverse dH walk; the fused walks have none); read at
// every call for A/B timing (run 14: 16 was 5–19% slower in every forward). Returns the
// index of the choice.
int scan_lookahead_choice() { return env_choice("chunk_gla", "HORIZONSTREAM_GLA_SCAN", {"8", "16", "32"}); }

template <bool kReverse>
void launch_state_scan(dim3 grid, cudaStream_t stream, float* states, const float* decay,
                       const int64_t* seqs, int H, int K, int V, const float* start, float* finish,
                       __nv_bfloat16* entering = nullptr) {
  const int choice = scan_lookahead_choice();
  auto* kernel = choice == 0 ? state_scan_kernel<kReverse, 8>
                 : choice == 1 ? state_scan_kernel<kReverse, 16> : state_scan_kernel<kReverse, 32>;
  kernel<<<grid, kThreads, 0, stream>>>(states, decay, seqs, H, K, V, start, finish, entering);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// HORIZONSTREAM_GLA_WALK = auto (default) | scan | fused: the bf16 forward's state pass as
// the chunk-parallel outer products + state_scan_kernel, or as chunk_walk16_kernel (one block
// per (sequence, head, 64×64 state tile) walking its chunks; no fp32 ΔS through memory).
// auto takes the walk when those triples alone fill the GPU (at least one per SM). Run 14
// (H100, 132 SMs), forward ms, scan → walk: (4, 4096, 16, 128, 128) 256 triples 0.692 →
// 0.556; (8, 2048, 16, 64, 64) 128 triples 0.209 → 0.208; (1, 16384, 8, 128, 128) 32
// triples 0.375 → 1.005; (1, 28854, 16, 64, 64) 16 triples 0.353 → 1.591 (a serial walk per
// block). Read at every call. The backward's recomputed pass is unaffected.
enum class Walk { kAuto, kScan, kFused };
Walk walk_choice() { return static_cast<Walk>(env_choice("chunk_gla", "HORIZONSTREAM_GLA_WALK", {"auto", "scan", "fused"})); }

bool use_fused_walk(Walk choice, int64_t n_seqs, const GlaShapes& s, const at::Device& dev) {
  if (choice != Walk::kAuto) return choice == Walk::kFused;
  const int64_t tiles = ((s.K + kTile - 1) / kTile) * ((s.V + kTile - 1) / kTile);
  return n_seqs * s.H * tiles >= sm_count(dev.index());
}

// HORIZONSTREAM_GLA_BWD_STATES = auto (default) | tf32 | split16 | walk16: the backward's two
// chunk outer products (the recomputed ΔS_c and the ΔdS_c of the reverse walk) on the TF32
// kernel; or, for bf16 inputs (K, V multiples of 8, 16-byte aligned data), on
// chunk_outer16_split_kernel (bf16 tensor cores, the gated operand as hi + lo) followed by the
// two state walks; or each walk fused with its products (chunk_walk16_split_kernel: the same
// products, no fp32 chunk terms through memory, a serial walk per (sequence, head, tile)).
// auto: for bf16 inputs, walk16 when the (sequence, head, 64×64 tile) triples fill at least
// half the SMs, else split16; TF32 for other dtypes. Run 15 (H100, 132 SMs), fwd+bwd ms, tf32 /
// split16 / walk16: (8, 2048, 16, 64, 64), 128 triples: 1.355 / 0.939 / 0.788; (1, 28854, 16,
// 64, 64), 16 triples: 2.339 / 1.628 / 3.899; (4, 4096, 16, 128, 128) as 64-wide blocks, 256
// triples: 6.405 / 4.957 / 4.094; (1, 16384, 8, 128, 128) as blocks, 32 triples: 3.465 /
// 2.673 / 3.610. Read at every call.
enum class BwdStates { kAuto, kTf32, kSplit16, kWalk16 };
BwdStates bwd_states_choice() {
  return static_cast<BwdStates>(
      env_choice("chunk_gla", "HORIZONSTREAM_GLA_BWD_STATES", {"auto", "tf32", "split16", "walk16"}));
}
bool walk_the_split_states(BwdStates choice, int64_t n_seqs, const GlaShapes& s, const at::Device& dev) {
  if (choice != BwdStates::kAuto) return choice == BwdStates::kWalk16;
  const int64_t tiles = ((s.K + kTile - 1) / kTile) * ((s.V + kTile - 1) / kTile);
  return 2 * n_seqs * s.H * tiles >= sm_count(dev.index());
}

template <typename G>
using gate16_t = std::conditional_t<std::is_same<G, float>::value, float, __nv_bfloat16>;

// The backward's split bf16 state kernels (gla_mma16.cuh) on bf16 q/k/v/do and a G16 gate:
// chunk_outer16_split_kernel over every (chunk, head, tile) — fp32 chunk terms into out
// (kQuery false: also decay and the flags) — or chunk_walk16_split_kernel over every
// (sequence, head, tile) — each chunk's state (kReverse: its gradient) into per_chunk.
// key_rows > 0: x and g are key_rows rows read modulo (gla16::key_row; chunk_gla_bwd_by_batch).
template <typename G16, bool kQuery>
void launch_outer_split(const at::Tensor& x, const at::Tensor& y, const at::Tensor& g, const Plan& plan,
                        const GlaShapes& s, float x_scale, float* out, float* decay, uint8_t* unsafe,
                        cudaStream_t stream, int64_t key_rows = 0) {
  const int n_tiles = ((s.K + kTile - 1) / kTile) * ((s.V + kTile - 1) / kTile);
  const size_t smem = gla16::OuterSplitSmem<G16>::kBytes;
  auto launch = [&](auto kernel) {
    allow_smem(kernel, smem);
    kernel<<<dim3(plan.n_chunks, s.H, n_tiles), gla16::kNT, smem, stream>>>(
        reinterpret_cast<const __nv_bfloat16*>(x.data_ptr()), reinterpret_cast<const __nv_bfloat16*>(y.data_ptr()),
        reinterpret_cast<const G16*>(g.data_ptr()), plan.chunks.data_ptr<int64_t>(), s.H, s.K, s.V, x_scale, out,
        decay, unsafe, key_rows);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (key_rows > 0) {
    launch(gla16::chunk_outer16_split_kernel<G16, kQuery, true>);
  } else {
    launch(gla16::chunk_outer16_split_kernel<G16, kQuery, false>);
  }
}

template <typename G16, bool kReverse>
void launch_walk_split(const at::Tensor& x, const at::Tensor& y, const at::Tensor& g, const Plan& plan,
                       const GlaShapes& s, float x_scale, const float* start, float* finish, float* per_chunk,
                       float* decay, uint8_t* unsafe, cudaStream_t stream, int64_t key_rows = 0) {
  const int n_tiles = ((s.K + kTile - 1) / kTile) * ((s.V + kTile - 1) / kTile);
  const size_t smem = gla16::SplitWalkSmem<G16>::kBytes;
  auto launch = [&](auto kernel) {
    allow_smem(kernel, smem);
    kernel<<<dim3(plan.n_seqs, s.H, n_tiles), gla16::kNT, smem, stream>>>(
        reinterpret_cast<const __nv_bfloat16*>(x.data_ptr()), reinterpret_cast<const __nv_bfloat16*>(y.data_ptr()),
        reinterpret_cast<const G16*>(g.data_ptr()), plan.chunks.data_ptr<int64_t>(), plan.seqs.data_ptr<int64_t>(),
        s.H, s.K, s.V, x_scale, start, finish, per_chunk, decay, unsafe, key_rows);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (key_rows > 0) {
    launch(gla16::chunk_walk16_split_kernel<G16, kReverse, true>);
  } else {
    launch(gla16::chunk_walk16_split_kernel<G16, kReverse, false>);
  }
}

// HORIZONSTREAM_GLA_FWD_DELTAS = auto (default: bf16) | fp32 | bf16: the bf16 forward's chunk
// state increments ΔS (chunk_outer16_kernel → the state scan) in fp32, or in bf16 with the scan
// writing the entering states over them in place (gla16::state_scan16_kernel; V even): at
// (1, 28854, 16, 64, 64) the fp32 ΔS is a third of the forward's bytes (benchmarks/NOTES.md).
// The fused walk writes none, and the backward recomputes its own in fp32. Read at every call.
bool want_bf16_deltas() { return env_choice("chunk_gla", "HORIZONSTREAM_GLA_FWD_DELTAS", {"auto", "fp32", "bf16"}) != 1; }

// The bf16 forward's chunk outer products (gla16::chunk_outer16_kernel) over every (chunk, head,
// 64×64 tile): ΔS into out as Out (fp32, or bf16 for state_scan16_kernel), decay and flags.
template <typename G16, typename Out>
void launch_outer16(const at::Tensor& k, const at::Tensor& v, const at::Tensor& g, const Plan& plan,
                    const GlaShapes& s, Out* out, float* decay, uint8_t* unsafe, cudaStream_t stream) {
  const int n_tiles = ((s.K + kTile - 1) / kTile) * ((s.V + kTile - 1) / kTile);
  const size_t smem = gla16::OuterSmem<G16>::kBytes;
  allow_smem(gla16::chunk_outer16_kernel<G16, Out>, smem);
  gla16::chunk_outer16_kernel<G16, Out><<<dim3(plan.n_chunks, s.H, n_tiles), gla16::kNT, smem, stream>>>(
      reinterpret_cast<const __nv_bfloat16*>(k.data_ptr()), reinterpret_cast<const __nv_bfloat16*>(v.data_ptr()),
      reinterpret_cast<const G16*>(g.data_ptr()), plan.chunks.data_ptr<int64_t>(), s.H, s.K, s.V, out, decay,
      unsafe);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// gla16::state_scan16_kernel over the bf16 ΔS in io (entering states written over them), with
// the lookahead of every state scan (HORIZONSTREAM_GLA_SCAN, as launch_state_scan). V even.
void launch_state_scan16(const Plan& plan, const GlaShapes& s, __nv_bfloat16* io, const float* decay,
                         const float* start, float* finish, cudaStream_t stream) {
  const int ahead = scan_lookahead_choice();
  auto* kernel = ahead == 0 ? gla16::state_scan16_kernel<8>
                 : ahead == 1 ? gla16::state_scan16_kernel<16> : gla16::state_scan16_kernel<32>;
  const int64_t pairs = s.K * s.V / 2;
  kernel<<<dim3(plan.n_seqs * s.H, (pairs + gla16::kScanThreads - 1) / gla16::kScanThreads), gla16::kScanThreads, 0,
           stream>>>(io, decay, plan.seqs.data_ptr<int64_t>(), s.H, s.K, s.V, start, finish);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, typename G>
StatePass run_state_pass(const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
                         const Plan& plan, const GlaShapes& s, at::Tensor& running,
                         bool mma16 = false, bool fused_walk = false, bool split16 = false,
                         bool split_walk = false, bool bf16_deltas = false, int64_t key_rows = 0) {
  const auto stream = c10::cuda::getCurrentCUDAStream();
  const auto fopts = k.options().dtype(at::kFloat);
  const int n_kt = (s.K + kTile - 1) / kTile, n_vt = (s.V + kTile - 1) / kTile;
  TORCH_INTERNAL_ASSERT(key_rows == 0 || split16, "chunk_gla: wrapped key rows need the split state kernels");
  StatePass sp;
  sp.unsafe = at::empty({plan.n_chunks, s.H, n_kt}, k.options().dtype(at::kByte));
  if constexpr (std::is_same<T, at::BFloat16>::value) {
    if (mma16 && fused_walk && plan.n_chunks > 0) {
      // one kernel: the walk with the outer products (no ΔS, no decay: the forward's output
      // kernel reads only the bf16 entering states and the flags)
      using G16 = gate16_t<G>;
      sp.entering16 = at::empty({plan.n_chunks, s.H, s.K, s.V}, k.options().dtype(at::kBFloat16));
      const size_t smem = gla16::WalkSmem<G16>::kBytes;
      allow_smem(gla16::chunk_walk16_kernel<G16>, smem);
      const at::Tensor start = running.clone();
      gla16::chunk_walk16_kernel<G16><<<dim3(plan.n_seqs, s.H, n_kt * n_vt), gla16::kNT, smem, stream>>>(
          reinterpret_cast<const __nv_bfloat16*>(k.data_ptr()),
          reinterpret_cast<const __nv_bfloat16*>(v.data_ptr()), reinterpret_cast<const G16*>(g.data_ptr()),
          plan.chunks.data_ptr<int64_t>(), plan.seqs.data_ptr<int64_t>(), s.H, s.K, s.V,
          start.data_ptr<float>(), running.data_ptr<float>(),
          reinterpret_cast<__nv_bfloat16*>(sp.entering16.data_ptr()), sp.unsafe.data_ptr<uint8_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      return sp;
    }
    if (mma16 && bf16_deltas && plan.n_chunks > 0) {  // (mma16: V is a multiple of 8)
      // ΔS in bf16, then the scan writes each chunk's entering state over its ΔS
      sp.decay = at::empty({plan.n_chunks, s.H, s.K}, fopts);
      sp.entering16 = at::empty({plan.n_chunks, s.H, s.K, s.V}, k.options().dtype(at::kBFloat16));
      auto* io = reinterpret_cast<__nv_bfloat16*>(sp.entering16.data_ptr());
      launch_outer16<gate16_t<G>>(k, v, g, plan, s, io, sp.decay.data_ptr<float>(), sp.unsafe.data_ptr<uint8_t>(),
                                  stream);
      const at::Tensor start = running.clone();
      launch_state_scan16(plan, s, io, sp.decay.data_ptr<float>(), start.data_ptr<float>(), running.data_ptr<float>(),
                          stream);
      return sp;
    }
  }
  sp.decay = at::empty({plan.n_chunks, s.H, s.K}, fopts);
  sp.states = at::empty({plan.n_chunks, s.H, s.K, s.V}, fopts);
  if (plan.n_chunks == 0) return sp;
  const dim3 grid_o(plan.n_chunks, s.H, n_kt * n_vt);
  __nv_bfloat16* entering = nullptr;
  if constexpr (std::is_same<T, at::BFloat16>::value) {
    if (split_walk) {
      // the backward's recomputed states by one walking kernel: fp32 S_c, decay, flags, final
      const at::Tensor start = running.clone();
      launch_walk_split<gate16_t<G>, false>(k, v, g, plan, s, 1.f, start.data_ptr<float>(), running.data_ptr<float>(),
                                            sp.states.data_ptr<float>(), sp.decay.data_ptr<float>(),
                                            sp.unsafe.data_ptr<uint8_t>(), stream, key_rows);
      return sp;
    }
    if (split16) {
      // the backward's recomputed states: fp32 out of the scan (no bf16 copy), their chunk
      // products with k̂ as hi + lo
      launch_outer_split<gate16_t<G>, false>(k, v, g, plan, s, 1.f, sp.states.data_ptr<float>(),
                                             sp.decay.data_ptr<float>(), sp.unsafe.data_ptr<uint8_t>(), stream,
                                             key_rows);
    } else if (mma16) {
      sp.entering16 = at::empty({plan.n_chunks, s.H, s.K, s.V}, k.options().dtype(at::kBFloat16));
      entering = reinterpret_cast<__nv_bfloat16*>(sp.entering16.data_ptr());
      launch_outer16<gate16_t<G>>(k, v, g, plan, s, sp.states.data_ptr<float>(), sp.decay.data_ptr<float>(),
                                  sp.unsafe.data_ptr<uint8_t>(), stream);
    }
  } else {
    TORCH_CHECK(!mma16 && !split16, "chunk_gla: the bf16 kernels were asked for ", k.scalar_type(), " inputs");
  }
  if (!mma16 && !split16) {
    const size_t smem = tile_bytes(1, 2);
    allow_smem(chunk_outer_kernel<T, G, true>, smem);
    chunk_outer_kernel<T, G, true><<<grid_o, kThreads, smem, stream>>>(
        k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<G>(), plan.chunks.data_ptr<int64_t>(),
        s.H, s.K, s.V, 1.f, sp.states.data_ptr<float>(), sp.decay.data_ptr<float>(),
        sp.unsafe.data_ptr<uint8_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  const int64_t KV = s.K * s.V;
  const dim3 grid_s(plan.n_seqs * s.H, (KV + kThreads - 1) / kThreads);
  at::Tensor start = running.clone();
  launch_state_scan<false>(grid_s, stream, sp.states.data_ptr<float>(), sp.decay.data_ptr<float>(),
                           plan.seqs.data_ptr<int64_t>(), s.H, s.K, s.V, start.data_ptr<float>(),
                           running.data_ptr<float>(), entering);
  return sp;
}

// Runs f(T{}) for the input dtypes the CUDA kernels are built for (fp32, fp16, bf16).
template <typename F>
void dispatch_inputs(at::ScalarType t, const char* op, F&& f) {
  switch (t) {
    case at::kFloat: f(float{}); break;
    case at::kHalf: f(at::Half{}); break;
    case at::kBFloat16: f(at::BFloat16{}); break;
    default: TORCH_CHECK(false, op, ": unsupported dtype ", t);
  }
}

// Runs f(T{}, G{}) for input dtype T and gate storage G, setting `g`: a gate already in
// q's dtype is read as it is (bf16 gates are half the bytes of fp32 ones, and the chunk
// kernels read g twice), any other gate is converted to fp32 once here.
template <typename F>
void dispatch_inputs_and_gate(const at::Tensor& q, const at::Tensor& g_in, at::Tensor& g,
                              const char* op, F&& f) {
  dispatch_inputs(q.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    if (g_in.scalar_type() == q.scalar_type()) {
      g = g_in.contiguous();
      f(T{}, T{});
    } else {
      g = g_in.to(at::kFloat).contiguous();
      f(T{}, float{});
    }
  });
}

std::tuple<at::Tensor, at::Tensor> chunk_gla_fwd_cuda(const at::Tensor& q_, const at::Tensor& k_,
                                                      const at::Tensor& v_, const at::Tensor& g_,
                                                      double scale,
                                                      const std::optional<at::Tensor>& h0,
                                                      const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_inputs("chunk_gla_fwd", q_, k_, v_, g_);
  const bool mma16_wanted = want_mma16();  // read (and checked) once, for every dtype and length
  const Walk walk = walk_choice();           // likewise (it applies to the bf16 kernels only)
  const bool bf16_deltas = want_bf16_deltas();  // likewise
  const c10::cuda::CUDAGuard guard(q_.device());
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  const Plan plan = make_plan("chunk_gla_fwd", s.B, s.T, cu, q.device(), kChunk);
  at::Tensor state = state_or_zeros(h0, plan.n_seqs, s, q.options());
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  at::Tensor g;
  dispatch_inputs_and_gate(q, g_, g, "chunk_gla_fwd", [&](auto tag, auto gate_tag) {
    using T = decltype(tag);
    using G = decltype(gate_tag);
    if (plan.n_chunks == 0) return;
    const bool mma16 = use_mma16(mma16_wanted, q, k, v, g, s);
    StatePass sp = run_state_pass<T, G>(k, v, g, plan, s, state, mma16, use_fused_walk(walk, plan.n_seqs, s, q.device()),
                                        false, false, bf16_deltas);
    const auto stream = c10::cuda::getCurrentCUDAStream();
    const int n_vt = (s.V + kTile - 1) / kTile;
    if constexpr (std::is_same<T, at::BFloat16>::value) {
      if (mma16) {
        using G16 = gate16_t<G>;
        const size_t smem = gla16::OutputSmem<G16>::kBytes;
        allow_smem(gla16::chunk_output16_kernel<G16>, smem);
        gla16::chunk_output16_kernel<G16><<<dim3(plan.n_chunks, s.H, n_vt), gla16::kNT, smem, stream>>>(
            reinterpret_cast<const __nv_bfloat16*>(q.data_ptr()),
            reinterpret_cast<const __nv_bfloat16*>(k.data_ptr()),
            reinterpret_cast<const __nv_bfloat16*>(v.data_ptr()), reinterpret_cast<const G16*>(g.data_ptr()),
            plan.chunks.data_ptr<int64_t>(), sp.unsafe.data_ptr<uint8_t>(),
            reinterpret_cast<const __nv_bfloat16*>(sp.entering16.data_ptr()), s.H, s.K, s.V,
            static_cast<float>(scale), reinterpret_cast<__nv_bfloat16*>(o.data_ptr()));
        C10_CUDA_KERNEL_LAUNCH_CHECK();
        return;
      }
    }
    const size_t smem = tile_bytes(1, 3);
    allow_smem(chunk_output_kernel<T, G>, smem);
    chunk_output_kernel<T, G><<<dim3(plan.n_chunks, s.H, n_vt), kThreads, smem, stream>>>(
        q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<G>(),
        plan.chunks.data_ptr<int64_t>(), sp.unsafe.data_ptr<uint8_t>(),
        sp.states.data_ptr<float>(), s.H, s.K, s.V, static_cast<float>(scale), o.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {o, state};
}

using GlaGrads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

enum class BlockReads { kAuto, kNative, kCopies, kBatch };
GlaGrads chunk_gla_bwd_by_blocks(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                 const at::Tensor& g, const at::Tensor& dout, const std::optional<at::Tensor>& dht,
                                 double scale, const std::optional<at::Tensor>& h0,
                                 const std::optional<at::Tensor>& cu, const GlaShapes& s, Grad16 grad16_wanted,
                                 BwdStates states_wanted, BlockReads how);

// HORIZONSTREAM_GLA_BWD128 = auto (default) | native | blocks | batch: the backward of bf16
// inputs whose K or V is a multiple of 64 above 64 (128: two tiles) on its own kernels (the
// TF32 chunk gradient kernel: 3.4 of the 7.2 ms fwd+bwd at (4, 4096, 16, 128, 128), run 14), or
// as the K = V = 64 problems of its 64×64 state blocks: `blocks` stacks them as extra heads
// (copies of q, k, g, v and do; chunk_gla_bwd_by_blocks); `batch` stacks them over the batch
// instead (value block vh, batch entry b → block batch vh·B + b; heads (h, kh)), so that q, k
// and g are read in place, as 64-wide heads, modulo B·T rows (gla16::key_row), and only v and
// do are copied. batch needs the split state passes and the 8-warp gradient kernel (the
// defaults); with other choices it takes blocks' copies. auto = batch. H100 fwd+bwd ms: run 15,
// native → blocks, (4, 4096, 16, 128, 128) 7.096 → 6.405 (TF32 states), 4.615 → 4.094 (walk16);
// (1, 16384, 8, 128, 128) 3.709 → 3.465, 2.926 → 2.673 (split16); run 17, blocks → batch with
// the default state passes, 3.768 → 3.281 and 2.435 → 2.161. Read at every call.
BlockReads want_blocks128() {
  return static_cast<BlockReads>(
      env_choice("chunk_gla", "HORIZONSTREAM_GLA_BWD128", {"auto", "native", "blocks", "batch"}));
}

// The backward on shapes s. key_rows > 0: q, k and g hold key_rows rows of the B·T of s and are
// read modulo (the block problems stacked over the batch, chunk_gla_bwd_by_batch); the
// caller has checked that the kernels which can read so are the ones taken here (the bf16
// split state passes and chunk_grad16w_kernel).
GlaGrads chunk_gla_bwd_run(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
                           const at::Tensor& do_, const std::optional<at::Tensor>& dht, double scale,
                           const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu,
                           const GlaShapes& s, Grad16 grad16_wanted, BwdStates states_wanted, int64_t key_rows);

GlaGrads chunk_gla_bwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    const at::Tensor& do_, const std::optional<at::Tensor>& dht, double scale,
    const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_inputs("chunk_gla_bwd", q_, k_, v_, g_);
  TORCH_CHECK(do_.sizes() == v_.sizes(), "chunk_gla_bwd: do must have the shape of v");
  const Grad16 grad16_wanted = want_mma16_grad();  // read (and checked) once, for every dtype and length
  const BwdStates states_wanted = bwd_states_choice();  // likewise
  const BlockReads blocks_wanted = want_blocks128();    // likewise
  if (blocks_wanted != BlockReads::kNative && q_.scalar_type() == at::kBFloat16 && grad16_wanted != Grad16::kTf32 &&
      (s.K > 64 || s.V > 64) && s.K % 64 == 0 && s.V % 64 == 0) {
    return chunk_gla_bwd_by_blocks(q_, k_, v_, g_, do_, dht, scale, h0, cu, s, grad16_wanted, states_wanted,
                                   blocks_wanted);
  }
  return chunk_gla_bwd_run(q_, k_, v_, g_, do_, dht, scale, h0, cu, s, grad16_wanted, states_wanted, 0);
}

GlaGrads chunk_gla_bwd_run(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
                           const at::Tensor& do_, const std::optional<at::Tensor>& dht, double scale,
                           const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu,
                           const GlaShapes& s, Grad16 grad16_wanted, BwdStates states_wanted, int64_t key_rows) {
  const c10::cuda::CUDAGuard guard(q_.device());
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  const at::Tensor dout = do_.to(v.scalar_type()).contiguous();
  const Plan plan = make_plan("chunk_gla_bwd", s.B, s.T, cu, q.device(), kChunk);
  const auto fopts = q.options().dtype(at::kFloat);
  at::Tensor final_state = state_or_zeros(h0, plan.n_seqs, s, q.options());
  at::Tensor dstate = state_or_zeros(dht, plan.n_seqs, s, q.options());
  const bool has_dht = dht.has_value() && dht->defined();
  // No zero fill: the chunks tile every sequence, and the gradient kernels write every
  // element of dq, dk, dv and dg of every chunk (rows < L, columns < K or V). Shapes from s:
  // with key_rows, q and k are shorter than the problem.
  at::Tensor dq = at::empty({s.B, s.T, s.H, s.K}, q.options()), dk = at::empty({s.B, s.T, s.H, s.K}, k.options());
  at::Tensor dv = at::empty_like(v);
  at::Tensor dg = at::empty({s.B, s.T, s.H, s.K}, fopts);
  // the gate's gradient in its own dtype, written by dg_finish_kernel (fp32: dg itself)
  const at::ScalarType g_type = g_.scalar_type();
  const bool dg_native = g_type == at::kFloat || g_type == at::kBFloat16 || g_type == at::kHalf;
  at::Tensor dg_out = g_type == at::kFloat || !dg_native ? dg : at::empty(dg.sizes(), fopts.dtype(g_type));
  at::Tensor g;
  dispatch_inputs_and_gate(q, g_, g, "chunk_gla_bwd", [&](auto tag, auto gate_tag) {
    using T = decltype(tag);
    using G = decltype(gate_tag);
    if (plan.n_chunks == 0) return;
    // The state passes of the backward: TF32 kernels by default, for every dtype (with the
    // forward's plain-bf16 outer products here, dg at (2, 4096, 3, 64, 64) bf16 came out at
    // 2.06e-2 against the 2e-2 bound; H200, 2026-12-13), or for bf16 the hi + lo split
    // kernel, alone or inside the walks (HORIZONSTREAM_GLA_BWD_STATES=split16 | walk16).
    const bool split16 = std::is_same<T, at::BFloat16>::value && states_wanted != BwdStates::kTf32 &&
                         use_mma16(true, q, k, v, g, s) && aligned16(dout);
    const bool split_walk = split16 && walk_the_split_states(states_wanted, plan.n_seqs, s, q.device());
    TORCH_INTERNAL_ASSERT(key_rows == 0 || (split16 && grad16_wanted == Grad16::kMma16Wide &&
                                            use_mma16_grad(grad16_wanted, q, k, v, g, dout, s)),
                          "chunk_gla_bwd: wrapped key rows need the split state passes and the 8-warp gradient kernel");
    StatePass sp = run_state_pass<T, G>(k, v, g, plan, s, final_state, false, false, split16, split_walk, false,
                                        key_rows);
    const auto stream = c10::cuda::getCurrentCUDAStream();
    const int n_kt = (s.K + kTile - 1) / kTile, n_vt = (s.V + kTile - 1) / kTile;
    at::Tensor dstates = at::empty({plan.n_chunks, s.H, s.K, s.V}, fopts);
    const dim3 grid_d(plan.n_chunks, s.H, n_kt * n_vt);
    const int64_t KV = s.K * s.V;
    at::Tensor d_final = dstate.clone();
    // split16 and split_walk are false unless T is bf16
    if constexpr (std::is_same<T, at::BFloat16>::value) {
      if (split_walk) {  // dH_c and d initial by one reverse walking kernel
        launch_walk_split<gate16_t<G>, true>(q, dout, g, plan, s, static_cast<float>(scale),
                                             d_final.data_ptr<float>(), dstate.data_ptr<float>(),
                                             dstates.data_ptr<float>(), nullptr, nullptr, stream, key_rows);
      } else if (split16) {
        launch_outer_split<gate16_t<G>, true>(q, dout, g, plan, s, static_cast<float>(scale),
                                              dstates.data_ptr<float>(), nullptr, nullptr, stream, key_rows);
      }
    }
    if (!split16) {
      const size_t smem_d = tile_bytes(1, 2);
      allow_smem(chunk_outer_kernel<T, G, false>, smem_d);
      chunk_outer_kernel<T, G, false><<<grid_d, kThreads, smem_d, stream>>>(
          q.data_ptr<T>(), dout.data_ptr<T>(), g.data_ptr<G>(), plan.chunks.data_ptr<int64_t>(),
          s.H, s.K, s.V, static_cast<float>(scale), dstates.data_ptr<float>(), nullptr, nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (!split_walk) {
      launch_state_scan<true>(dim3(plan.n_seqs * s.H, (KV + kThreads - 1) / kThreads), stream,
                              dstates.data_ptr<float>(), sp.decay.data_ptr<float>(), plan.seqs.data_ptr<int64_t>(),
                              s.H, s.K, s.V, d_final.data_ptr<float>(), dstate.data_ptr<float>());
    }
    at::Tensor dg_total = at::empty({plan.n_chunks, s.H, s.K}, fopts);
    bool grad16 = false;
    if constexpr (std::is_same<T, at::BFloat16>::value) {
      if (use_mma16_grad(grad16_wanted, q, k, v, g, dout, s)) {
        using G16 = gate16_t<G>;
        using B16 = __nv_bfloat16;
        const bool wide = grad16_wanted == Grad16::kMma16Wide;
        auto launch = [&](auto kernel, size_t smem, int threads, auto... rows) {
          allow_smem(kernel, smem);
          kernel<<<dim3(plan.n_chunks, s.H), threads, smem, stream>>>(
              reinterpret_cast<const B16*>(q.data_ptr()), reinterpret_cast<const B16*>(k.data_ptr()),
              reinterpret_cast<const B16*>(v.data_ptr()), reinterpret_cast<const G16*>(g.data_ptr()),
              reinterpret_cast<const B16*>(dout.data_ptr()), plan.chunks.data_ptr<int64_t>(),
              sp.unsafe.data_ptr<uint8_t>(), sp.states.data_ptr<float>(), dstates.data_ptr<float>(), s.H, s.K,
              s.V, static_cast<float>(scale), reinterpret_cast<B16*>(dq.data_ptr()),
              reinterpret_cast<B16*>(dk.data_ptr()), reinterpret_cast<B16*>(dv.data_ptr()),
              dg.data_ptr<float>(), dg_total.data_ptr<float>(), rows...);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        };
        if (wide && key_rows > 0) {
          launch(gla16::chunk_grad16w_kernel<G16, true>, gla16::Grad8Smem<G16>::kBytes, gla16::kNT8, key_rows);
        } else if (wide) {
          launch(gla16::chunk_grad16w_kernel<G16, false>, gla16::Grad8Smem<G16>::kBytes, gla16::kNT8, int64_t{0});
        } else {
          launch(gla16::chunk_grad16_kernel<G16>, gla16::GradSmem<G16>::kBytes, gla16::kNT);
        }
        grad16 = true;
      }
    }
    if (!grad16) {
      const size_t smem_g = tile_bytes(1, 6);
      allow_smem(chunk_grad_kernel<T, G>, smem_g);
      chunk_grad_kernel<T, G><<<dim3(plan.n_chunks, s.H), kThreads, smem_g, stream>>>(
          q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<G>(), dout.data_ptr<T>(),
          plan.chunks.data_ptr<int64_t>(), sp.unsafe.data_ptr<uint8_t>(), sp.states.data_ptr<float>(),
          dstates.data_ptr<float>(), s.H, s.K, s.V, static_cast<float>(scale), dq.data_ptr<T>(),
          dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<float>(), dg_total.data_ptr<float>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    at::Tensor offsets = at::empty({plan.n_chunks, s.H, s.K}, fopts);
    const at::Tensor dht_f = has_dht ? d_final : at::Tensor();
    dg_offset_kernel<<<dim3(plan.n_seqs * s.H, (s.K + 63) / 64), 64, 0, stream>>>(
        dg_total.data_ptr<float>(), plan.seqs.data_ptr<int64_t>(),
        has_dht ? dht_f.data_ptr<float>() : nullptr, final_state.data_ptr<float>(), s.H, s.K, s.V,
        offsets.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    // fp32 (and fp64 gates) in place: each element is read, then written, by the same thread
    auto finish_into = [&](auto* out) {
      dg_finish_kernel<<<dim3(plan.n_chunks, s.H), kThreads, 0, stream>>>(
          dg.data_ptr<float>(), offsets.data_ptr<float>(), plan.chunks.data_ptr<int64_t>(), s.H, s.K, out);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (g_type == at::kBFloat16) {
      finish_into(dg_out.data_ptr<at::BFloat16>());
    } else if (g_type == at::kHalf) {
      finish_into(dg_out.data_ptr<at::Half>());
    } else {
      finish_into(dg.data_ptr<float>());
    }
  });
  const at::ScalarType state_type =
      h0.has_value() && h0->defined() ? h0->scalar_type() : at::kFloat;
  return {dq, dk, dv, dg_native ? dg_out : dg.to(g_type), dstate.to(state_type)};
}

// The backward of a head with K = nk·64 and V = nv·64 channels as nk·nv heads of 64 × 64:
// GLA's output is linear in the state, whose block (kh, vh) only sees q, k, g of key block
// kh and v of value block vh, so
//     o[:, vh] = Σ_kh GLA(q_kh, k_kh, v_vh, g_kh; S0[kh, vh]),   S_T[kh, vh] = that problem's final state,
// and every gradient is the sum of the block problems': dq_kh, dk_kh, dg_kh over vh, dv_vh
// over kh, dS0[kh, vh] directly (dg too: its terms q ⊙ dq − k ⊙ dk and the final-state term
// are linear in them). The block problems are stacked as heads (h, kh, vh) of one K = V = 64
// call, which takes the bf16 gradient kernel (K, V ≤ 64) and gives the state walks nk·nv
// times the (sequence, head) pairs. Cost: copies of q, k, g (nv times) and v, do (nk times)
// into the stacked layout, the partial gradients rounded to bf16 once before their fp32 sum
// (≈ 2⁻⁹ relative each, inside the 2e-2 bound), and each block problem's intra-chunk
// products A_kh = q̃_kh k̃_khᵀ (nv times) and dA_vh = do_vh v_vhᵀ (nk times) done once per
// block instead of once per head.
GlaGrads chunk_gla_bwd_by_batch(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
                                const at::Tensor& dout, const std::optional<at::Tensor>& dht, double scale,
                                const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu,
                                const GlaShapes& s, Grad16 grad16_wanted, BwdStates states_wanted);

GlaGrads chunk_gla_bwd_by_blocks(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                 const at::Tensor& g, const at::Tensor& dout, const std::optional<at::Tensor>& dht,
                                 double scale, const std::optional<at::Tensor>& h0,
                                 const std::optional<at::Tensor>& cu, const GlaShapes& s, Grad16 grad16_wanted,
                                 BwdStates states_wanted, BlockReads how) {
  // the in-place reads need the kernels that can wrap the key rows, and q, k, g as they are
  // (contiguous, 16-byte aligned); a gate in another dtype than q is converted to fp32 anyway
  const bool in_place = (how == BlockReads::kBatch || how == BlockReads::kAuto) &&
                        grad16_wanted == Grad16::kMma16Wide &&
                        states_wanted != BwdStates::kTf32 && q.is_contiguous() && k.is_contiguous() &&
                        g.is_contiguous() && aligned16(q) && aligned16(k) && aligned16(g);
  if (in_place) return chunk_gla_bwd_by_batch(q, k, v, g, dout, dht, scale, h0, cu, s, grad16_wanted, states_wanted);
  const int64_t nk = s.K / 64, nv = s.V / 64, Hs = s.H * nk * nv;
  auto keys = [&](const at::Tensor& x) {  // [B, T, H, K] → [B, T, (h, kh, vh), 64]
    return x.reshape({s.B, s.T, s.H, nk, 1, 64}).expand({s.B, s.T, s.H, nk, nv, 64}).reshape({s.B, s.T, Hs, 64});
  };
  auto values = [&](const at::Tensor& x) {  // [B, T, H, V] → [B, T, (h, kh, vh), 64]
    return x.reshape({s.B, s.T, s.H, 1, nv, 64}).expand({s.B, s.T, s.H, nk, nv, 64}).reshape({s.B, s.T, Hs, 64});
  };
  auto state_blocks = [&](const std::optional<at::Tensor>& st) -> std::optional<at::Tensor> {
    if (!st.has_value() || !st->defined()) return st;
    TORCH_CHECK(st->dim() == 4 && st->size(1) == s.H && st->size(2) == s.K && st->size(3) == s.V,
                "chunk_gla_bwd: state must be [N, H, K, V]");
    const int64_t N = st->size(0);
    return st->reshape({N, s.H, nk, 64, nv, 64}).permute({0, 1, 2, 4, 3, 5}).reshape({N, Hs, 64, 64});
  };
  const GlaGrads sub = chunk_gla_bwd_cuda(keys(q), keys(k), values(v), keys(g), values(dout), state_blocks(dht),
                                          scale, state_blocks(h0), cu);
  // Σ over vh (keys) or kh (values), in the partial gradients' own dtype, which is already the
  // output's (dq, dk, dv q's, dg the gate's): torch accumulates bf16 and fp16 sums in fp32 and
  // rounds once, the values of an fp32 sum followed by a conversion, in one pass instead of two
  // (at (4, 4096, 16, 128, 128) ~1 GB less traffic over the four gradients; run 16 had the block
  // backward ~1.2 ms over the sum of its block problems).
  auto fold = [&](const at::Tensor& x, int64_t dim, int64_t last) {
    return x.reshape({s.B, s.T, s.H, nk, nv, 64}).sum(dim).reshape({s.B, s.T, s.H, last});
  };
  auto fold_keys = [&](const at::Tensor& x) { return fold(x, 4, s.K); };
  auto fold_values = [&](const at::Tensor& x) { return fold(x, 3, s.V); };
  const at::Tensor& dh0 = std::get<4>(sub);
  const int64_t N = dh0.size(0);
  return {fold_keys(std::get<0>(sub)), fold_keys(std::get<1>(sub)), fold_values(std::get<2>(sub)),
          fold_keys(std::get<3>(sub)),
          dh0.reshape({N, s.H, nk, nv, 64, 64}).permute({0, 1, 2, 4, 3, 5}).reshape({N, s.H, s.K, s.V})};
}

// chunk_gla_bwd_by_blocks with the block problems stacked over the batch (HORIZONSTREAM_GLA_BWD128
// =batch): block problem (vh·B + b, h·nk + kh) is key block kh of head h of batch entry b against
// value block vh. Its q, k, g are the inputs themselves viewed as [B, T, H·nk, 64], read at row
// r mod B·T; v and do are copied into [nv·B, T, H·nk, 64]. Varlen (B = 1): the packed tokens
// repeated nv times, cu_seqlens with them. Then dq, dk, dg are the sums over the leading nv
// blocks of their results (contiguous), dv the sum over kh put back at columns vh·64 + ·, and
// dS0 reassembled from the (vh, n, h, kh) blocks.
GlaGrads chunk_gla_bwd_by_batch(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
                                const at::Tensor& dout, const std::optional<at::Tensor>& dht, double scale,
                                const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu,
                                const GlaShapes& s, Grad16 grad16_wanted, BwdStates states_wanted) {
  const int64_t nk = s.K / 64, nv = s.V / 64, Hk = s.H * nk;
  const bool varlen = cu.has_value() && cu->defined();
  GlaShapes sb = s;
  sb.B = varlen ? s.B : nv * s.B;
  sb.T = varlen ? nv * s.T : s.T;
  sb.H = Hk;
  sb.K = sb.V = 64;
  auto key_view = [&](const at::Tensor& x) { return x.view({s.B, s.T, Hk, 64}); };  // no copy
  auto value_blocks = [&](const at::Tensor& x) {  // [B, T, H, V] → [nv·B, T, (h, kh), 64] (a copy)
    return x.reshape({s.B, s.T, s.H, 1, nv, 64})
        .expand({s.B, s.T, s.H, nk, nv, 64})
        .permute({4, 0, 1, 2, 3, 5})
        .contiguous()
        .view({sb.B, sb.T, Hk, 64});
  };
  auto state_blocks = [&](const std::optional<at::Tensor>& st) -> std::optional<at::Tensor> {
    if (!st.has_value() || !st->defined()) return st;
    TORCH_CHECK(st->dim() == 4 && st->size(1) == s.H && st->size(2) == s.K && st->size(3) == s.V,
                "chunk_gla_bwd: state must be [N, H, K, V]");
    const int64_t N = st->size(0);  // [N, H, K, V] → [(vh, n), (h, kh), 64, 64]
    return st->reshape({N, s.H, nk, 64, nv, 64}).permute({4, 0, 1, 2, 3, 5}).contiguous().view({nv * N, Hk, 64, 64});
  };
  std::optional<at::Tensor> cu_blocks = cu;
  if (varlen) {
    const at::Tensor cu64 = cu->to(at::kLong);  // the offsets reach nv·T: no narrow integer type
    std::vector<at::Tensor> parts{cu64};
    for (int64_t vh = 1; vh < nv; ++vh) parts.push_back(cu64.slice(0, 1) + vh * s.T);
    cu_blocks = at::cat(parts);
  }
  const at::Tensor dout_v = dout.to(v.scalar_type());
  const GlaGrads sub = chunk_gla_bwd_run(key_view(q), key_view(k), value_blocks(v), key_view(g), value_blocks(dout_v),
                                         state_blocks(dht), scale, state_blocks(h0), cu_blocks, sb, grad16_wanted,
                                         states_wanted, s.B * s.T);
  // Σ over the value blocks of the key-side gradients: one reduction over the leading dim, in
  // their own dtype (fp32 accumulation inside torch's sum)
  auto fold_keys = [&](const at::Tensor& x) { return x.view({nv, s.B, s.T, s.H, s.K}).sum(0); };
  const at::Tensor& dv_blocks = std::get<2>(sub);
  at::Tensor dv = at::empty({s.B, s.T, s.H, nv, 64}, dv_blocks.options());
  at::Tensor dv_out = dv.permute({3, 0, 1, 2, 4});  // [nv, B, T, H, 64], a view of dv
  at::sum_out(dv_out, dv_blocks.view({nv, s.B, s.T, s.H, nk, 64}), {4});
  const at::Tensor& dh0 = std::get<4>(sub);
  const int64_t N = dh0.size(0) / nv;
  return {fold_keys(std::get<0>(sub)), fold_keys(std::get<1>(sub)), dv.view({s.B, s.T, s.H, s.V}),
          fold_keys(std::get<3>(sub)),
          dh0.view({nv, N, s.H, nk, 64, 64}).permute({1, 2, 3, 4, 0, 5}).reshape({N, s.H, s.K, s.V})};
}

// HORIZONSTREAM_GLA_REC_GROUPS = 8 (default) | 4: the key groups per block of the token
// recurrence (fused_recurrent_gla, gla_step) for K ≤ 64, read at every call for A/B timing;
// anything else is an error. Run 6 (H100): 4 groups 5% faster at (64, 1, 16, 64, 64), 14%
// slower at (8, 21, 16, 64, 64).
int rec_groups() { return env_choice("gla", "HORIZONSTREAM_GLA_REC_GROUPS", {"8", "4"}) == 0 ? 8 : 4; }
// HORIZONSTREAM_GLA_REC = auto (default) | scalar | vec4: recurrent_kernel or
// recurrent_vec4_kernel (the latter only where it applies: V a multiple of 4 and a 16-byte
// aligned state; else scalar). auto: vec4 for gla_step, scalar for fused_recurrent_gla. Run 7
// (H100): gla_step at (64, 1, 16, 64, 64) 22.3 → 18.4 µs (51% → 62% of the copy bandwidth;
// equal at (8, 21, 16, 64, 64)); fused_recurrent_gla 2–10% slower with vec4 on the four
// chunk_gla shapes (T ≥ 2048; not profiled: per token the vec4 block reduces twice the key
// groups, behind the same three barriers).
bool rec_vec4(bool for_step) {
  const int choice = env_choice("gla", "HORIZONSTREAM_GLA_REC", {"auto", "scalar", "vec4"});
  return choice == 0 ? for_step : choice == 2;
}

// g may stay in q's dtype (read as such by the kernel) or be anything else (then converted
// to fp32 once here). bounds: see recurrent_kernel. for_step: the call is gla_step's (see
// rec_vec4).
template <typename T>
void launch_recurrent(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& g_in, const int64_t* bounds, int64_t uniform_len,
                      int64_t N, const GlaShapes& s, double scale, at::Tensor& state,
                      at::Tensor& o, bool for_step) {
  const bool native_gate = g_in.scalar_type() == q.scalar_type();
  const at::Tensor g = native_gate ? g_in.contiguous() : g_in.to(at::kFloat).contiguous();
  const bool groups4 = rec_groups() == 4;  // both choices read (and checked) at every call
  const bool vec4 =
      rec_vec4(for_step) && s.V % 4 == 0 && reinterpret_cast<uintptr_t>(state.data_ptr()) % 16 == 0;
  const bool four_groups = !vec4 && groups4 && s.K <= 64;
  const int cols = vec4 ? kVecCols : kRecCols;  // value columns per block
  const dim3 grid(N * s.H, (s.V + cols - 1) / cols);
  const dim3 block = vec4 ? dim3(kVecQuads * kVecGroups) : dim3(kRecCols, four_groups ? 4 : kRecGroups);
  auto launch = [&](auto kernel, auto gate_tag) {
    using G = decltype(gate_tag);
    kernel<<<grid, block, 0, c10::cuda::getCurrentCUDAStream()>>>(
        q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<G>(), bounds, uniform_len,
        s.H, s.K, s.V, static_cast<float>(scale), state.data_ptr<float>(), o.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  auto by_k = [&](auto gate_tag) {
    using G = decltype(gate_tag);
    static_assert(kRecMaxK == 16 * kVecGroups && kRecMaxK == 32 * kRecGroups,
                  "the largest instantiations must cover K ≤ 256");
    if (vec4) {
      if (s.K <= 4 * kVecGroups) {
        launch(recurrent_vec4_kernel<T, G, 4>, gate_tag);
      } else if (s.K <= 8 * kVecGroups) {
        launch(recurrent_vec4_kernel<T, G, 8>, gate_tag);
      } else {
        launch(recurrent_vec4_kernel<T, G, 16>, gate_tag);
      }
    } else if (four_groups) {
      launch(recurrent_kernel<T, G, 16, 4>, gate_tag);  // K ≤ 4·16
    } else if (s.K <= 8 * kRecGroups) {
      launch(recurrent_kernel<T, G, 8>, gate_tag);
    } else if (s.K <= 16 * kRecGroups) {
      launch(recurrent_kernel<T, G, 16>, gate_tag);
    } else {
      launch(recurrent_kernel<T, G, 32>, gate_tag);
    }
  };
  if (native_gate) {
    by_k(T{});
  } else {
    by_k(float{});
  }
}

std::tuple<at::Tensor, at::Tensor> fused_recurrent_gla_fwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    double scale, const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_inputs("fused_recurrent_gla_fwd", q_, k_, v_, g_);
  const c10::cuda::CUDAGuard guard(q_.device());
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  const Plan plan = make_plan("fused_recurrent_gla_fwd", s.B, s.T, cu, q.device(), kChunk);
  at::Tensor state = state_or_zeros(h0, plan.n_seqs, s, q.options());
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  dispatch_inputs(q.scalar_type(), "fused_recurrent_gla_fwd", [&](auto tag) {
    launch_recurrent<decltype(tag)>(q, k, v, g_, plan.bounds.data_ptr<int64_t>(), 0,
                                    plan.n_seqs, s, scale, state, o, /*for_step=*/false);
  });
  return {o, state};
}

at::Tensor gla_step_cuda(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                         const at::Tensor& g_, at::Tensor& state, double scale) {
  const GlaShapes s = check_inputs("gla_step_", q_, k_, v_, g_);
  TORCH_CHECK(state.scalar_type() == at::kFloat && state.is_contiguous() && state.dim() == 4 &&
                  state.size(0) == s.B && state.size(1) == s.H && state.size(2) == s.K &&
                  state.size(3) == s.V,
              "gla_step_: state must be a contiguous fp32 [B, H, K, V] tensor");
  const c10::cuda::CUDAGuard guard(q_.device());
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous();
  // Sequence b covers tokens [b·T, b·T + T) (uniform bounds, computed in the kernel).
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  dispatch_inputs(q.scalar_type(), "gla_step_", [&](auto tag) {
    launch_recurrent<decltype(tag)>(q, k, v, g_, nullptr, s.T, s.B, s, scale, state, o, /*for_step=*/true);
  });
  return o;
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CUDA, m) {
  m.impl("chunk_gla_fwd", &chunk_gla_fwd_cuda);
  m.impl("fused_recurrent_gla_fwd", &fused_recurrent_gla_fwd_cuda);
  m.impl("chunk_gla_bwd", &chunk_gla_bwd_cuda);
  m.impl("gla_step_", &gla_step_cuda);
}

}  // namespace horizonstream::cuda
