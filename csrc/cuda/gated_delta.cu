// CUDA kernels of the chunked gated delta rule with channel-wise decay (kernels.md §2):
//
//   S'_t = diag(exp(g_t)) S_{t-1},   u_t = β_t (v_t − S'_tᵀ k_t),   S_t = S'_t + k_t u_tᵀ,
//   o_t = scale · S_tᵀ q_t
//
// Chunk form (as csrc/cpu/gated_delta_chunk.cpp; reference/gated_delta.py is the ground
// truth). In a chunk of L ≤ 64 tokens with entering state S and b = the cumulative log gate
// from the chunk start (so no exponent grows with the sequence):
//
//   M_ij = Σ_c k_ic k_jc e^{b_ic − b_jc} (j < i),  A_ij = Σ_c scale·q_ic k_jc e^{b_ic − b_jc} (j ≤ i)
//   Tinv = (I + diag(β) M)⁻¹,  W = Tinv diag(β) (K ⊙ e^b),  U = Tinv diag(β) V
//   new_v = U − W S,   O = (scale·Q ⊙ e^b) S + A new_v,
//   S_out = diag(e^{b_L}) S + (K ⊙ e^{b_L − b})ᵀ new_v
//
// Forward kernels:
//   1. gd_prep_kernel    per (chunk, head), chunk-parallel: b, M and A on the tensor cores,
//                        Tinv by blocked forward substitution, W and U; the gated operands
//                        qe = scale·q ⊙ e^b and kdec = k ⊙ e^{b_L − b}, and γ = e^{b_L}.
//   2. gd_state_kernel   per (sequence, head, 64- or 16-wide V tile), sequential over chunks:
//                        the K×64 state in shared memory; new_v = U − W S (written over U),
//                        the entering states S_c, S ← γ S + kdecᵀ new_v.
//   3. gd_output_kernel  per (chunk, head, V tile), chunk-parallel: O = qe S_c + A new_v.
// The delta rule's state update depends on the state (new_v needs W S), so unlike GLA the
// state pass cannot be a scan of precomputed increments: step 2 carries two 64×K×64 GEMMs
// per chunk on its serial path, everything else is chunk-parallel.
//
// Backward (the adjoint of the above, see the CPU file for the derivation of each term):
//   1–2 again (keeping M, Tinv, K ⊙ e^b), then
//   4. gd_bwd_pre_kernel per (chunk, head, V tile): G = Aᵀ dO, C = qeᵀ dO.
//   5. gd_dstate_kernel  reverse over the chunks: dU = G + kdec dS', dS ← γ dS' + C − Wᵀ dU
//                        (the exact mirror of step 2), keeping every dS'.
//   6. gd_grad_kernel    per (chunk, head): dR = Tinvᵀ dU, dv = β dR, dβ, dM = −β dR new_vᵀ,
//                        dA = dO new_vᵀ, the adjoints of the pair products, dq, dk, dg.
//
// Decay factorisation of the pair products (M, A and their adjoints). exp(b_i − b_j) is
// split as exp(b_i − r)·exp(r − b_j) with one reference r per 16-row block of i: r = b at
// the token before the block (0 for the first block). For gates ≤ 0 the row factor is ≤ 1
// and, for columns before the block, the column factor too, so only the 16×16 diagonal
// blocks can grow (to e^{span of 16 tokens}). A chunk's 64-channel tile whose factors would
// leave e^{60} (strong decay inside 16 tokens, large positive gates, NaN) takes the exact
// pairwise path (an exp per pair and channel) instead. Weak and moderate decays, including
// the release's A_log/dt_bias gates, stay on the tensor cores.
//
// Numerics: cumulative gates in fp64 (fp32 in the compact prep layout, auto's for fp32 inputs;
// gates clamped at −200, below which exp is 0 in fp32 anyway, so −inf resets stay finite); fp32
// state, accumulation and intermediates; for fp32 and fp16 inputs tensor-core products on split
// operands, hi + lo (3 products: 3×TF32, or bf16x3 in the split state passes and, for fp32, the
// compact transform's W and U and the output kernel), one bf16 product for bf16 inputs. No
// atomics: results are deterministic.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <array>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <initializer_list>
#include <optional>
#include <sstream>
#include <string>
#include <type_traits>

#include "cuda/chunk_plan.h"
#include "cuda/env_choice.h"
#include "cuda/gated_delta_prep16.cuh"
#include "cuda/gated_delta_state16.cuh"
#include "cuda/gated_delta_tiles.cuh"
#include "cuda/tile_stage.cuh"

namespace horizonstream::cuda::gd {
namespace {

constexpr double kMaxFactorExp = 60.0;  // e^60 ≈ 1e26: factors × q, k stay far from overflow
constexpr double kGateFloor = -200.0;
constexpr int kMaxDim = 256;            // K, V ≤ 256 (state tiles of the sequential passes)
constexpr int kTileBytes = kTF * sizeof(float);

template <typename T>
constexpr bool kPreciseFor = !std::is_same<T, at::BFloat16>::value;

// Chunk table row: {sequence, first token (row of the B·T axis), length, chunk in sequence}.
struct ChunkRow {
  int64_t seq, t0, len;
};
__device__ __forceinline__ ChunkRow chunk_row(const int64_t* chunks, int64_t c) {
  return {chunks[c * 4], chunks[c * 4 + 1], chunks[c * 4 + 2]};
}

static_assert(kThreads == kStageThreads && kC == kStageEdge, "tiles are staged by tile_stage.cuh");

// dst[i][j] = mul · src[token t0+i, head h, channel d0+j] for i < L, d0+j < D; else 0 (an
// exact 0 whatever mul is: an inf scale must not put NaN into the padding).
template <typename T>
__device__ void load_input(const T* __restrict__ src, int64_t t0, int L, int H, int h, int D,
                           int d0, float* dst, float mul = 1.f) {
  stage_tile<kLd>(dst, [&](int i, int j) {
    return (i < L && d0 + j < D) ? mul * static_cast<float>(src[((t0 + i) * H + h) * D + d0 + j]) : 0.f;
  });
}

// dst[i][j] = (row_mul ? row_mul[i] : 1) · src[i·ld + d0 + j] for d0 + j < D (64 rows).
// Plain loads (no read-only path): several sources are written earlier by the same block.
__device__ void load_scratch(const float* src, int ld, int d0, int D, float* dst,
                             const float* row_mul = nullptr) {
  stage_tile<kLd>(dst, [&](int i, int j) {
    const float x = d0 + j < D ? src[static_cast<int64_t>(i) * ld + d0 + j] : 0.f;
    return row_mul ? x * row_mul[i] : x;
  });
}

// The 64×64 tile at rows r0.., columns c0.. of a rows×cols row-major matrix (zero outside).
__device__ void load_block(const float* src, int rows, int cols, int r0, int c0, float* dst) {
  stage_tile<kLd>(dst, [&](int i, int j) {
    return (r0 + i < rows && c0 + j < cols) ? src[static_cast<int64_t>(r0 + i) * cols + c0 + j] : 0.f;
  });
}

__device__ __forceinline__ bool aligned16(const void* p) { return (reinterpret_cast<uintptr_t>(p) & 15) == 0; }

// The first kCols columns of a 64-row tile into rows r0.., columns c0.. of a rows×cols
// row-major matrix (within it); kCols = 16: a narrow state tile (gd_state_kernel). With
// 16-byte aligned rows (cols and c0 multiples of 4, dst aligned) as float4 stores: the
// state passes store every chunk's entering state on their serial path, and one vector
// store replaces four. No element → thread mapping is promised (callers sync before).
template <int kCols = kC>
__device__ void store_block(const float* tile, int rows, int cols, int r0, int c0, float* dst) {
  if ((cols & 3) == 0 && (c0 & 3) == 0 && aligned16(dst)) {
    constexpr int kVec = kCols / 4;
#pragma unroll 1
    for (int idx = threadIdx.x; idx < kC * kVec; idx += kThreads) {
      const int i = idx / kVec, j = (idx % kVec) * 4;
      if (r0 + i < rows && c0 + j < cols)  // the whole vector: cols − c0 − j is a multiple of 4
        *reinterpret_cast<float4*>(dst + static_cast<int64_t>(r0 + i) * cols + c0 + j) =
            *reinterpret_cast<const float4*>(tile + i * kLd + j);
    }
    return;
  }
  for (int idx = threadIdx.x; idx < kC * kCols; idx += kThreads) {
    const int i = idx / kCols, j = idx % kCols;
    if (r0 + i < rows && c0 + j < cols)
      dst[static_cast<int64_t>(r0 + i) * cols + c0 + j] = tile[i * kLd + j];
  }
}

// b[i][j] = Σ_{s ≤ i} max(g_s, floor) (Bt: fp64, or fp32 for the compact layout, auto's for fp32
// inputs) for channels k0.. of the chunk; rows ≥ L repeat b_{L−1}, channels ≥ K are 0. All
// inputs are staged first (loads in flight together), then each column is scanned in 4
// segments of 16 rows by 4 × 64 threads. Ends with a barrier.
// (HORIZONSTREAM_GD_COMPACT_LOADS=async: the compact transform's fp32 inputs by cp.async, then
// scan_gate_columns, prep_body.)
template <typename Bt>
__device__ void scan_gate_columns(Bt* b);

// dst[i][j] ← src[i·ld + j] for i < rows, j < cols, else 0 (a 64×64 fp32 tile, row stride kLd), by
// 4-byte cp.async (16 a thread; the caller commits and waits): the compact transform's loads where
// 16-byte pieces do not apply (a row stride or start off 16 bytes).
__device__ __forceinline__ void stage_tile4(float* dst, const float* src, int64_t ld, int rows, int cols) {
#pragma unroll
  for (int r = 0; r < kStagePerThread; ++r) {
    const int i = static_cast<int>(threadIdx.x) / kC + r * kStageRowStep, j = static_cast<int>(threadIdx.x) % kC;
    const bool ok = i < rows && j < cols;
    mma16::cp_async4(dst + i * kLd + j, ok ? src + i * ld + j : src, ok);
  }
}

// The in-op gate's log decay of one raw gate value x at channel index hc = h·K + c, as
// gated_delta_prepare computes it: neg_a · softplus(x + dt_bias[hc]) (neg_a = −exp(A_log[h]);
// no bias where dt_bias is nullptr).
__device__ __forceinline__ float raw_gate_decay(float x, float neg_a, const float* __restrict__ dt_bias, int hc) {
  if (dt_bias != nullptr) x += dt_bias[hc];
  return neg_a * gdprep16::softplus_as_prepare(x);
}

// The log decay floored at kGateFloor, in Bt (NaN passes).
template <typename Bt>
__device__ __forceinline__ Bt floor_gate(float x) {
  return x < static_cast<float>(kGateFloor) ? static_cast<Bt>(kGateFloor) : static_cast<Bt>(x);
}

// kGate (the compact transform's in-op preparation, prep_body's kPrepared, with the staged loads):
// g is the raw gate, turned into the log decay as gated_delta_prepare does (when `gate`:
// −exp(A_log[h]) · softplus(g + dt_bias[h, c]), neg_a = −exp(A_log[h])) before the floor and the scan.
template <typename Bt, bool kGate = false>
__device__ void gate_cumsum(const float* __restrict__ g, int64_t t0, int L, int H, int h, int K,
                            int k0, Bt* b, bool gate = false, float neg_a = 0.f,
                            const float* __restrict__ dt_bias = nullptr) {
  stage_tile<kLd>(
      b,
      [&](int i, int jj) {
        if (!(i < L && k0 + jj < K)) return 0.f;
        const float x = g[((t0 + i) * H + h) * K + k0 + jj];
        if constexpr (kGate) {
          if (gate) return raw_gate_decay(x, neg_a, dt_bias, h * K + k0 + jj);
        }
        return x;
      },
      [](float x) { return floor_gate<Bt>(x); });
  __syncthreads();
  scan_gate_columns(b);
}

// The scan of gate_cumsum on a staged (floored) tile b: each column in 4 segments of 16 rows by
// 4 × 64 threads, then the segment offsets. Starts after a barrier, ends with one.
template <typename Bt>
__device__ void scan_gate_columns(Bt* b) {
  const int j = threadIdx.x % kC, seg = threadIdx.x / kC, first = seg * 16;
  Bt run = 0;
  for (int i = first; i < first + 16; ++i) {
    run += b[i * kLd + j];
    b[i * kLd + j] = run;
  }
  __syncthreads();
  Bt offset = 0;
  for (int s = 0; s < seg; ++s) offset += b[(s * 16 + 15) * kLd + j];
  __syncthreads();  // all segment totals read before any row moves
  if (seg > 0)
    for (int i = first; i < first + 16; ++i) b[i * kLd + j] += offset;
  __syncthreads();
}

// rref[blk·64 + c] = reference of row block blk (see the file comment). Ends with a barrier.
template <typename Bt>
__device__ void make_refs(const Bt* b, Bt* rref) {
  for (int idx = threadIdx.x; idx < 4 * kC; idx += kThreads) {
    const int blk = idx / kC, c = idx % kC;
    rref[idx] = blk == 0 ? Bt(0) : b[(16 * blk - 1) * kLd + c];
  }
  __syncthreads();
}

// Whether some factor of the blocked factorisation leaves e^{±60} (or is NaN): row factors
// exp(b_i − r_blk(i)) and, for every block blk ≥ blk(j), column factors exp(r_blk − b_j).
// Block-wide (a barrier).
template <typename Bt>
__device__ bool needs_exact(const Bt* b, const Bt* rref) {
  bool bad = false;
  for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) {
    const int i = idx / kC, c = idx % kC, blk = i / 16;
    const Bt x = b[i * kLd + c];
    if (!(x - rref[blk * kC + c] <= kMaxFactorExp)) bad = true;
    for (int r = blk; r < 4; ++r)
      if (!(rref[r * kC + c] - x <= kMaxFactorExp)) bad = true;
  }
  return __syncthreads_or(bad) != 0;
}

__device__ __forceinline__ float fexp(double x) { return __expf(static_cast<float>(x)); }
__device__ __forceinline__ float fexp(float x) { return __expf(x); }

// Forward pair products on the tensor cores: am += Σ_c xk_ic y_jc e^{b_ic − b_jc}, aa the
// same with xq, where xk, xq already carry the row factor exp(b_i − r_blk(i)) and the column
// factor exp(r_blk − b_j) of this warp's row block is applied to y while forming the B
// fragments. n-tiles entirely right of the warp's diagonal block are skipped (their
// factors are unchecked and the results masked anyway).
template <bool kP, typename Bt>
__device__ void pair_fwd_mma(Acc& am, Acc& aa, const float* xk, const float* xq, const float* y,
                             const Bt* b, const Bt* rref) {
  const Frag f = frag();
  const int blk = f.warp >> 1, last = 16 * blk + 15;
  const Bt* r = rref + blk * kC;
  for (int p = 0; p < kC; p += 8) {
    const int p0 = p + f.tig, p1 = p + f.tig + 4;
    const float fk[4] = {xk[(f.r0 + f.grp) * kLd + p0], xk[(f.r0 + f.grp + 8) * kLd + p0],
                         xk[(f.r0 + f.grp) * kLd + p1], xk[(f.r0 + f.grp + 8) * kLd + p1]};
    const float fq[4] = {xq[(f.r0 + f.grp) * kLd + p0], xq[(f.r0 + f.grp + 8) * kLd + p0],
                         xq[(f.r0 + f.grp) * kLd + p1], xq[(f.r0 + f.grp + 8) * kLd + p1]};
#pragma unroll
    for (int n = 0; n < 4; ++n) {
      if (f.c0 + 8 * n > last) continue;  // warp-uniform
      const int j = f.c0 + 8 * n + f.grp;
      const float bf[2] = {y[j * kLd + p0] * fexp(r[p0] - b[j * kLd + p0]),
                           y[j * kLd + p1] * fexp(r[p1] - b[j * kLd + p1])};
      mma_split<kP>(am[n], fk, bf);
      mma_split<kP>(aa[n], fq, bf);
    }
  }
}

// Exact pairwise version (one exp per pair and channel, exponent formed in Bt: fp64, or fp32 in
// the compact prep layout).
template <typename Bt>
__device__ void pair_fwd_exact(Acc& am, Acc& aa, const float* k, const float* qs, const Bt* b) {
  const Frag f = frag();
  #pragma unroll
  for (int n = 0; n < 4; ++n)
    #pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int i = acc_row(f, r), j = acc_col(f, n, r);
      if (j > i) continue;
      float sm = 0.f, sa = 0.f;
      for (int c = 0; c < kC; ++c) {
        const float kj = k[j * kLd + c] * fexp(b[i * kLd + c] - b[j * kLd + c]);
        sm += k[i * kLd + c] * kj;
        sa += qs[i * kLd + c] * kj;
      }
      if (j < i) am[n][r] += sm;
      aa[n][r] += sa;
    }
}

// The compact transform's W and U products in bf16x3 (HORIZONSTREAM_GD_COMPACT_WU=bf16x3, fp32
// inputs): each operand as a bf16 pair hi = RN(x), lo = RN(x − hi) in [64][kLd16] tiles (the lo
// tile kC·kLd16 elements after the hi one), each product as lo·hi + hi·lo + hi·hi on mma.sync
// m16n8k16 with ldmatrix fragments, instead of 3×TF32 on m16n8k8 from scalar shared loads with
// two TF32 conversions per element and use (mma_tile). The split walk's precision class
// (gated_delta_state16.cuh: a product within ~2⁻¹⁵ relative, median ~2⁻¹⁸·⁶), for W and U,
// which only the state pass and the output read.
constexpr int kLd16 = kC + 8;  // 144-byte rows: a ldmatrix phase's 8 rows on distinct banks
constexpr size_t kSplitTileBytes = 2 * kC * kLd16 * sizeof(__nv_bfloat16);  // hi + lo
using E16 = __nv_bfloat16;

// dst (hi, then lo) ← the split of the fp32 tile src [64][kLd], rows times row_mul[i] when given
// (the product rounded once, then split). No barrier.
__device__ __forceinline__ void split_tile16(const float* src, E16* dst, const float* row_mul = nullptr) {
  for (int idx = threadIdx.x; idx < kC * kC / 2; idx += kThreads) {
    const int i = idx / (kC / 2), j = 2 * (idx % (kC / 2));
    float a = src[i * kLd + j], b = src[i * kLd + j + 1];
    if (row_mul != nullptr) {
      a *= row_mul[i];
      b *= row_mul[i];
    }
    uint32_t hi, lo;
    gd16::pack_split<true>(a, b, hi, lo);  // (the split walk's split: lo = RN(x − hi), exact x − hi)
    *reinterpret_cast<uint32_t*>(dst + i * kLd16 + j) = hi;
    *reinterpret_cast<uint32_t*>(dst + kC * kLd16 + i * kLd16 + j) = lo;
  }
}

// acc += A · B in bf16x3 from split tiles, A [64][kLd16] row-major (kLower: A lower triangular,
// the k-steps past the warp's row block are zero and skipped; else every k-step), B in [k][n]
// storage; acc in the 64×64 layout of gated_delta_tiles.cuh (warp w: rows 16·(w/2)…, columns
// 32·(w%2)…; acc[n][r] its n-tile n in the m16n8 C order, which is the m16n8k16 one). The three
// products go into acc small terms first, as mma_pre does.
template <bool kLower>
__device__ __forceinline__ void mma16x3(Acc& acc, const E16* A, const E16* B) {
  const int warp = static_cast<int>(threadIdx.x) >> 5, lane = static_cast<int>(threadIdx.x) & 31;
  const int r0 = (warp >> 1) * 16, c0 = (warp & 1) * 32;
  const int a_row = r0 + (lane & 15), a_col = (lane >> 4) << 3;
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;
  for (int ks = 0; ks <= (kLower ? (warp >> 1) : kC / 16 - 1); ++ks) {  // (warp-uniform)
    uint32_t ah[4], al[4];
    mma16::ldsm_x4(ah, A + a_row * kLd16 + ks * 16 + a_col);
    mma16::ldsm_x4(al, A + kC * kLd16 + a_row * kLd16 + ks * 16 + a_col);
#pragma unroll
    for (int np = 0; np < 2; ++np) {  // n-tiles 2 np and 2 np + 1
      uint32_t bh[4], bl[4];
      const E16* b = B + (ks * 16 + b_row) * kLd16 + c0 + 16 * np + b_col;
      mma16::ldsm_x4_trans(bh, b);
      mma16::ldsm_x4_trans(bl, b + kC * kLd16);
      mma16::mma<E16>(acc[2 * np], al, bh[0], bh[1]);
      mma16::mma<E16>(acc[2 * np + 1], al, bh[2], bh[3]);
      mma16::mma<E16>(acc[2 * np], ah, bl[0], bl[1]);
      mma16::mma<E16>(acc[2 * np + 1], ah, bl[2], bl[3]);
      mma16::mma<E16>(acc[2 * np], ah, bh[0], bh[1]);
      mma16::mma<E16>(acc[2 * np + 1], ah, bh[2], bh[3]);
    }
  }
}

// ---------------------------------------------------------------------------------------
// 1. Per-chunk preparation. Scratch layout per (chunk c, head h), ch = c·H + h:
//   qe, kdec, w: [ch][64][K]; u: [ch][64][V]; A, M, Tinv: [ch][64][64]; gamma: [ch][K].
// Rows ≥ L of every scratch matrix are 0 (or e_i for Tinv), so the later kernels need no
// masks on the token axis. `w` first receives K ⊙ e^b, then W in place. M, Tinv and ke are
// written only when given (the backward).
//
// Bt = double (gd_prep_kernel, the default: 104 KB of shared memory, 2 blocks per SM) or float
// (gd_prep_compact_kernel, opt-in, HORIZONSTREAM_GD_PREP=fp32, any input dtype: the cumulative
// gates in fp32 and Tinv over the k tile, which is free once the pair products are done;
// 69 KB, 3 blocks per SM). Why: run 6's profile has this kernel at 1.57 ms of the release forward,
// ~34 waves of 8,880 blocks at 2 per SM with little work per block (latency-bound), so a
// third block per SM hides more of it. fp32 b: the factors' exponents are differences of
// cumulative gates, each with an error of up to ~16 ulp(|b|) (16-row running sums, then the
// segment offsets): ~1e-5 for the benchmark's gates (|b| ≲ 100), up to ~3e-4 where clamped
// resets push |b| towards 64·200 (where the factors that matter are e^{small difference}).
// The emulation (benchmarks/emulate_gd_state_rounding.py) puts o at 2.7e-7 from it at the
// release length (1.6e-5 with 5% resets), against the bf16 bound of 1.5e-2; chunks whose factors leave e^{±60} still
// take the exact path.
//
// Each row of the fp32 tile s ([64][kLd], 64 channels) L2-normalised in place, then multiplied by
// mul: gated_delta_prepare.cu's normalize_row (each lane's channels c, c + 32 by fma, the xor
// butterfly 16 … 1, x · rsqrt(Σ + 1e-6)), whose fp32 q̂ the transform then scales (mul · q̂, as
// load_input). Warp w of 8 takes rows w, w + 8, ….
__device__ __forceinline__ void normalize_rows32(float* s, float mul, int L) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
  for (int i = warp; i < L; i += kThreads / 32) {  // (rows ≥ L stay exact zeros, whatever mul is)
    float* row = s + i * kLd;
    const float x0 = row[lane], x1 = row[lane + 32];
    float ss = fmaf(x0, x0, 0.f);
    ss = fmaf(x1, x1, ss);
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) ss += __shfl_xor_sync(0xffffffffu, ss, o);
    const float r = rsqrtf(ss + 1e-6f);
    row[lane] = mul * (x0 * r);
    row[lane + 32] = mul * (x1 * r);
  }
}

// prep_body is the body of both kernels (they differ only in Bt and their launch bounds).
// ready (HORIZONSTREAM_GD_OVERLAP32, the compact kernel): as gd_prep16_kernel's
// (gated_delta_prep16.cuh): a 1-D grid of C·H blocks in chunk-major order, and each block sets
// its byte flag ready[h][c] (release, after all its stores) for the split state pass that
// follows on another stream. kFlags: compiled in (the default kernels are without it, as before:
// the compact kernel's 80 registers leave no room to spare).
// kPrepared (HORIZONSTREAM_GD_FUSED_PREPARE32, chunk_gated_delta_prepared_fwd; fp32 inputs, K =
// 64): q, k and g are the raw inputs, L2-normalised here when l2norm and the gate turned into the
// log decay here when gate (A_log [H], dt_bias [H·64] or nullptr), with gated_delta_prepare's
// arithmetic operation for operation (as gd_prep16's kPrepared: normalize_rows32, the gate's
// transform in gate_cumsum<…, kGate>'s staging, or after the cp.async under kAsync), so the
// scratch is the two ops' bit for bit.
// kAsync (HORIZONSTREAM_GD_COMPACT_LOADS=async; the compact kernel, fp32 inputs, with kWU16): k, q
// and g by cp.async, in 16-byte pieces where rows16, else 4-byte ones.
// kTrace (HORIZONSTREAM_GD_TRACE, a diagnostic; the compact kernel at K = 64 only, separate
// instantiations so that the default ones hold no more registers): trace [C·H][9] as
// gd_prep16_kernel's (the SM with bit 32 for the tiled solve, the global ns timer at the start
// and the end, the SM cycle counter at the start and after each phase: the loads with the gate
// scan and the element-wise outputs, the pair products, the solve, W and U, the flag).
// kWU16 (HORIZONSTREAM_GD_COMPACT_WU=bf16x3; the compact kernel, fp32 inputs): W and U by
// mma16x3<true> on split tiles (tinv_times_staged below says where they live).
template <typename T, bool kP, typename Bt, bool kFlags = false, bool kPrepared = false, bool kTrace = false,
          bool kWU16 = false, bool kAsync = false>
__device__ __forceinline__ void prep_body(
    const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
    const float* __restrict__ g, const float* __restrict__ beta, const int64_t* __restrict__ chunks,
    int H, int K, int V, float scale, float* qe, float* kdec, float* w, float* u, float* A_out,
    float* gamma, float* M_out, float* Tinv_out, float* ke_out, bool tiled_solve,
    unsigned char* __restrict__ ready = nullptr, int ready_ld = 0, const float* __restrict__ A_log = nullptr,
    const float* __restrict__ dt_bias = nullptr, bool l2norm = false, bool gate = false,
    unsigned long long* __restrict__ trace = nullptr, bool rows16 = false) {
  extern __shared__ __align__(16) unsigned char smem[];
  constexpr bool kCompact = std::is_same<Bt, float>::value;
  Bt* sb = reinterpret_cast<Bt*>(smem);
  Bt* rref = sb + kTF;
  float* sx = reinterpret_cast<float*>(rref + 4 * kC);
  float* sy = sx + kTF;
  float* sxr = sy + kTF;
  float* sT = kCompact ? sy : sxr + kTF;  // compact: sy (k) is last read by the pair products
  float* sbeta = sxr + (kCompact ? 1 : 2) * kTF;
  const int64_t c = kFlags ? blockIdx.x / H : blockIdx.x;
  const int h = kFlags ? static_cast<int>(blockIdx.x % H) : static_cast<int>(blockIdx.y);
  const int64_t ch = c * H + h;
  // (each value stored when taken: no register held across the kernel but the pointer)
  auto stamp = [&](int at) {
    if constexpr (kTrace) {
      if (threadIdx.x == 0) trace[9 * ch + at] = clock64();
    }
  };
  if constexpr (kTrace) {
    if (threadIdx.x == 0) trace[9 * ch + 1] = mma16::global_ns();
  }
  stamp(3);
  const ChunkRow row = chunk_row(chunks, c);
  const int L = static_cast<int>(row.len);
  const Frag f = frag();
  if (threadIdx.x < kC)
    sbeta[threadIdx.x] = threadIdx.x < L ? beta[(row.t0 + threadIdx.x) * H + h] : 0.f;
  float* qe_c = qe + ch * kC * K;
  float* kdec_c = kdec + ch * kC * K;
  float* w_c = w + ch * kC * K;
  Acc am, aa;
  zero(am);
  zero(aa);
  for (int k0 = 0; k0 < K; k0 += kC) {
    if constexpr (kAsync) {
      static_assert(kCompact && std::is_same<T, float>::value, "cp.async loads: the compact kernel, fp32 inputs");
      // (HORIZONSTREAM_GD_COMPACT_LOADS=async) fp32 inputs: k, q and g by cp.async, all three
      // tiles in flight together and through no register (the staged loads below hold 16
      // values a thread beside the pair products' accumulators at the 80-register bound),
      // zero-filled outside the chunk's rows and K: in 16-byte pieces where rows16 (the host's
      // test: K a multiple of 4, q, k and g 16-byte aligned), else in 4-byte ones. Then in
      // place, element by element, what load_input and gate_cumsum's staging do on the way in
      // (q times its multiplier; with kPrepared the raw gate's raw_gate_decay; floor_gate), so
      // the tiles hold the same values bit for bit.
      const int64_t at = (row.t0 * H + h) * K + k0, ld = static_cast<int64_t>(H) * K;
      const int cols = K - k0 < kC ? K - k0 : kC;
      if (rows16) {
        gla16::stage_tile16<float, kThreads>(sy, kLd, k + at, ld, L, cols);
        gla16::stage_tile16<float, kThreads>(sx, kLd, q + at, ld, L, cols);
        gla16::stage_tile16<float, kThreads>(sb, kLd, g + at, ld, L, cols);
      } else {
        stage_tile4(sy, k + at, ld, L, cols);
        stage_tile4(sx, q + at, ld, L, cols);
        stage_tile4(sb, g + at, ld, L, cols);
      }
      mma16::cp_async_commit();
      mma16::cp_async_wait<0>();
      __syncthreads();
      const bool scale_q = !(kPrepared && l2norm);  // (with the in-op norm, the scale comes with it)
      const float neg_a = kPrepared && gate ? -expf(A_log[h]) : 0.f;
      for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) {
        const int i = idx / kC, j = idx % kC;
        if (!(i < L && k0 + j < K)) continue;  // (zeros, as staged: the floor keeps them)
        if (scale_q) sx[i * kLd + j] = scale * sx[i * kLd + j];
        float x = sb[i * kLd + j];
        if constexpr (kPrepared) {
          if (gate) x = raw_gate_decay(x, neg_a, dt_bias, h * K + k0 + j);
        }
        sb[i * kLd + j] = floor_gate<Bt>(x);
      }
      __syncthreads();
      scan_gate_columns(sb);
      if constexpr (kPrepared) {
        // (K = 64, the host's test: one tile holds the whole rows the norm sums over; make_refs'
        // barrier orders these writes before the element-wise pass reads them)
        if (l2norm) {
          normalize_rows32(sy, 1.f, L);
          normalize_rows32(sx, scale, L);
        }
      }
    } else if constexpr (kPrepared) {
      // (K = 64, the host's test: one tile holds the whole rows the norm sums over)
      load_input(k, row.t0, L, H, h, K, k0, sy);
      load_input(q, row.t0, L, H, h, K, k0, sx, l2norm ? 1.f : scale);
      gate_cumsum<Bt, true>(g, row.t0, L, H, h, K, k0, sb, gate, gate ? -expf(A_log[h]) : 0.f, dt_bias);
      if (l2norm) {  // (the tiles are complete: gate_cumsum's barriers; make_refs' orders these writes)
        normalize_rows32(sy, 1.f, L);
        normalize_rows32(sx, scale, L);
      }
    } else {
      load_input(k, row.t0, L, H, h, K, k0, sy);
      load_input(q, row.t0, L, H, h, K, k0, sx, scale);
      gate_cumsum(g, row.t0, L, H, h, K, k0, sb);
    }
    make_refs(sb, rref);
    const bool exact = needs_exact(sb, rref);
    for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) {
      const int i = idx / kC, j = idx % kC;
      if (k0 + j >= K) {
        // channels past K: the staged k and q are 0, and the scaled copy must be too (the
        // tile is read whole by the products; shared memory holds whatever was there)
        sxr[i * kLd + j] = 0.f;
        continue;
      }
      const Bt bij = sb[i * kLd + j], bl = sb[(L - 1) * kLd + j];
      const float e = fexp(bij), kv = sy[i * kLd + j];
      qe_c[i * K + k0 + j] = sx[i * kLd + j] * e;
      w_c[i * K + k0 + j] = kv * e;
      if (ke_out) ke_out[ch * kC * K + i * K + k0 + j] = kv * e;
      kdec_c[i * K + k0 + j] = kv * fexp(bl - bij);
      if (i == 0) gamma[ch * K + k0 + j] = fexp(bl);
      if (!exact) {
        const float fr = fexp(bij - rref[(i / 16) * kC + j]);
        sxr[i * kLd + j] = kv * fr;
        sx[i * kLd + j] *= fr;
      }
    }
    __syncthreads();
    stamp(4);  // (K = 64 under kTrace: one pass of this loop)
    if (exact) {
      pair_fwd_exact(am, aa, sy, sx, sb);
    } else {
      pair_fwd_mma<kP>(am, aa, sxr, sx, sy, sb, rref);
    }
    __syncthreads();
    stamp(5);
  }
  mask_lower(am, true);
  mask_lower(aa, false);
  #pragma unroll
  for (int n = 0; n < 4; ++n)
    #pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int i = acc_row(f, r), j = acc_col(f, n, r);
      A_out[ch * kC * kC + i * kC + j] = aa[n][r];
      if (M_out) M_out[ch * kC * kC + i * kC + j] = am[n][r];
      sxr[i * kLd + j] = sbeta[i] * am[n][r];  // P − I = diag(β) M (strict lower)
    }
  // Tinv = (I + P')⁻¹ by 16×16 blocks (the order of fla's solve_tril). One forward
  // substitution over all 64 rows was 63 dependent steps per column, each up to 16 shared
  // loads deep, on the critical path of every chunk; by blocks it is 15 short steps and three
  // barrier-separated block-row updates:
  //   1. the four diagonal blocks, Tinv_bb = (I + P'_bb)⁻¹, by forward substitution in
  //      parallel: column c by 4 lanes (m split mod 4, summed by shuffles), rows inside c's block;
  //   2. block rows bi = 1, 2, 3 in turn, for every column c < 16·bi:
  //      X[r][c] = Σ_{m < 16 bi} P'[r][m] Tinv[m][c], then Tinv[r][c] = −Σ_m Tinv_bi,bi[r][m] X[m][c]
  //      (T's block row bi times Tinv's column is 0 below the diagonal block).
  // Tinv's upper part stays 0 from the initialisation, so the sums run over whole blocks.
  for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) {
    const int i = idx / kC, j = idx % kC;
    sT[i * kLd + j] = i == j ? 1.f : 0.f;
  }
  __syncthreads();
  {
    // a warp's 8 columns lie in one diagonal block: the loop over i is uniform across the
    // warp, so that the shuffles see every lane
    const int j = threadIdx.x >> 2, part = threadIdx.x & 3, blk0 = j & ~15;
    for (int i = blk0 + 1; i < blk0 + 16; ++i) {
      float s = 0.f;
      if (i > j)
        for (int m = j + part; m < i; m += 4) s += sxr[i * kLd + m] * sT[m * kLd + j];
      s += __shfl_xor_sync(0xffffffffu, s, 1);
      s += __shfl_xor_sync(0xffffffffu, s, 2);
      if (i > j && part == 0) sT[i * kLd + j] = -s;
      __syncwarp();
    }
  }
  __syncthreads();
  // (tiled_solve, HORIZONSTREAM_GD_SOLVE=tiled: the block rows by register tiles, the same
  // values; block_row_tiled, gated_delta_tiles.cuh; X in sx's rows of the block row)
  if (tiled_solve) {
    block_row_tiled<1, kThreads>(sxr, sT, sx + 16 * kLd);
    block_row_tiled<2, kThreads>(sxr, sT, sx + 32 * kLd);
    block_row_tiled<3, kThreads>(sxr, sT, sx + 48 * kLd);
  }
  for (int bi = 1; bi < 4 && !tiled_solve; ++bi) {
    const int r0 = 16 * bi;  // rows r0…r0+15, columns 0…r0−1; sx holds X (free until W below)
    for (int e = threadIdx.x; e < 16 * r0; e += kThreads) {
      const int r = r0 + e / r0, c = e % r0;
      float x = 0.f;
      for (int m = 0; m < r0; ++m) x += sxr[r * kLd + m] * sT[m * kLd + c];
      sx[r * kLd + c] = x;
    }
    __syncthreads();
    for (int e = threadIdx.x; e < 16 * r0; e += kThreads) {
      const int r = r0 + e / r0, c = e % r0;
      float t = 0.f;
      for (int m = r0; m < r0 + 16; ++m) t += sT[r * kLd + m] * sx[m * kLd + c];
      sT[r * kLd + c] = -t;
    }
    __syncthreads();
  }
  if (Tinv_out)
    for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads)
      Tinv_out[ch * kC * kC + idx] = sT[(idx / kC) * kLd + idx % kC];
  stamp(6);
  // kWU16: Tinv's split tiles where b and the references were (dead after the pair products),
  // each staged operand's over Tinv's fp32 tile and the first bytes of P''s (dead once Tinv is
  // split)
  E16* t16 = reinterpret_cast<E16*>(sb);
  E16* x16 = reinterpret_cast<E16*>(sy);
  if constexpr (kWU16) {
    static_assert(kCompact && (kTF + 4 * kC) * sizeof(float) == kSplitTileBytes &&
                      kSplitTileBytes <= 2 * kTileBytes,
                  "the split tiles fit where b, the references, Tinv and P' were");
    split_tile16(sT, t16);
  }
  // acc = Tinv · X for the tile X staged in sx (a barrier passed since), its rows times β first
  // with beta_rows (std::true_type): 3×TF32 from the fp32 tiles, or kWU16 from the split ones
  auto tinv_times_staged = [&](Acc& acc, auto beta_rows) {
    constexpr bool kBeta = decltype(beta_rows)::value;
    zero(acc);
    if constexpr (kWU16) {
      split_tile16(sx, x16, kBeta ? sbeta : nullptr);  // (after Tinv's fp32 tile was last read)
      __syncthreads();
      mma16x3<true>(acc, t16, x16);
    } else {
      if constexpr (kBeta) {
        for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) sx[(idx / kC) * kLd + idx % kC] *= sbeta[idx / kC];
        __syncthreads();
      }
      mma_tile<false, false, kP>(acc, sT, sx);
    }
  };
  // dst[i·ld + c0 + j] = acc[i][j] for c0 + j < cols
  auto store_cols = [&](const Acc& acc, float* dst, int ld, int c0, int cols) {
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), j = acc_col(f, n, r);
        if (c0 + j < cols) dst[i * ld + c0 + j] = acc[n][r];
      }
  };
  // W = Tinv · diag(β) (K ⊙ e^b), in place over the staged K ⊙ e^b
  for (int k0 = 0; k0 < K; k0 += kC) {
    load_scratch(w_c, K, k0, K, sx, sbeta);
    __syncthreads();
    Acc acc;
    tinv_times_staged(acc, std::false_type{});  // (β is applied by the staging)
    store_cols(acc, w_c, K, k0, K);
    __syncthreads();
  }
  // U = Tinv · diag(β) V
  float* u_c = u + ch * kC * V;
  for (int v0 = 0; v0 < V; v0 += kC) {
    load_input(v, row.t0, L, H, h, V, v0, sx);
    __syncthreads();
    Acc acc;
    tinv_times_staged(acc, std::true_type{});
    store_cols(acc, u_c, V, v0, V);
    __syncthreads();
  }
  stamp(7);
  if constexpr (kFlags) {
    // every thread's stores ordered before the flag at GPU scope (each thread's fence, the
    // barrier, one release by thread 0), as in gd_prep16_kernel
    __threadfence();
    __syncthreads();
    if (threadIdx.x == 0) mma16::set_flag_byte_release_gpu(ready + static_cast<int64_t>(h) * ready_ld + c);
  }
  stamp(8);
  if constexpr (kTrace) {
    if (threadIdx.x == 0) {
      trace[9 * ch] = mma16::sm_id() | (tiled_solve ? 1ull << 32 : 0ull);
      trace[9 * ch + 2] = mma16::global_ns();
    }
  }
}

template <typename T, bool kP>
__global__ void __launch_bounds__(kThreads) gd_prep_kernel(
    const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
    const float* __restrict__ g, const float* __restrict__ beta, const int64_t* __restrict__ chunks,
    int H, int K, int V, float scale, float* qe, float* kdec, float* w, float* u, float* A_out,
    float* gamma, float* M_out, float* Tinv_out, float* ke_out, bool tiled_solve,
    unsigned char* __restrict__ ready = nullptr, int ready_ld = 0, const float* __restrict__ A_log = nullptr,
    const float* __restrict__ dt_bias = nullptr, bool l2norm = false, bool gate = false,
    unsigned long long* __restrict__ trace = nullptr, bool rows16 = false) {
  // (ready … rows16: unused, the compact kernel's; one launch helper serves both)
  prep_body<T, kP, double>(q, k, v, g, beta, chunks, H, K, V, scale, qe, kdec, w, u, A_out, gamma, M_out,
                           Tinv_out, ke_out, tiled_solve);
}

// The compact layout (HORIZONSTREAM_GD_PREP=fp32): at most 80 registers, so that 3 blocks fit
// an SM (ptxas: 80 registers and ~120 B of spills, against 128 registers for the default).
template <typename T, bool kP, bool kFlags = false, bool kPrepared = false, bool kTrace = false, bool kWU16 = false,
          bool kAsync = false>
__global__ void __launch_bounds__(kThreads, 3) gd_prep_compact_kernel(
    const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
    const float* __restrict__ g, const float* __restrict__ beta, const int64_t* __restrict__ chunks,
    int H, int K, int V, float scale, float* qe, float* kdec, float* w, float* u, float* A_out,
    float* gamma, float* M_out, float* Tinv_out, float* ke_out, bool tiled_solve,
    unsigned char* __restrict__ ready = nullptr, int ready_ld = 0, const float* __restrict__ A_log = nullptr,
    const float* __restrict__ dt_bias = nullptr, bool l2norm = false, bool gate = false,
    unsigned long long* __restrict__ trace = nullptr, bool rows16 = false) {
  prep_body<T, kP, float, kFlags, kPrepared, kTrace, kWU16, kAsync>(q, k, v, g, beta, chunks, H, K, V, scale, qe, kdec,
                                                            w, u, A_out, gamma, M_out, Tinv_out, ke_out,
                                                            tiled_solve, ready, ready_ld, A_log, dt_bias, l2norm,
                                                            gate, trace, rows16);
}

// ---------------------------------------------------------------------------------------
// 2 / 5. Sequential passes over the chunks of one (sequence, head), one 64- (or 16-) wide V tile per
// block, the K×64 state in shared memory (K/64 tiles).
//
// Forward (kReverse = false): P = W, Q = kdec, X = U (out: new_v), Y unused:
//   states[c] = S;  X ← X − P S;  S ← γ S + Qᵀ X.
// Reverse (kReverse = true): P = kdec, Q = W, X = G (out: dU), Y = C = qeᵀ dO:
//   dstates[c] = dS;  X ← X + P dS;  dS ← γ dS + Y − Qᵀ X.
//
// This pass is the serial critical path (one sequence × 16 heads = 16 blocks walk 555
// chunks at the release shape), so what bounds it is latency, not bandwidth: a chunk's
// inputs (P, Q, X, γ and Y: 3–4 tiles) are copied into shared memory with cp.async one
// chunk ahead (stages = 2), while the current chunk's two products run. Where two stages
// do not fit (K > 128, or K = 128 in reverse) or the grid has enough blocks to hide the
// latency by occupancy, one stage is used (copy, wait, compute).
struct StateLayout {
  int n_kt, stages, tiles_per_stage;
  size_t bytes;
};

__host__ __device__ constexpr StateLayout state_layout(int K, bool reverse, int stages) {
  StateLayout l{};
  l.n_kt = (K + kC - 1) / kC;
  l.stages = stages;
  // P, Q tiles, X, and in reverse with two stages the Y tiles (one stage reads Y from global
  // memory: staged, K = 256 would need 296 KB)
  l.tiles_per_stage = 2 * l.n_kt + 1 + (reverse && stages == 2 ? l.n_kt : 0);
  l.bytes = static_cast<size_t>(l.n_kt + stages * l.tiles_per_stage) * kTileBytes +
            static_cast<size_t>(stages) * l.n_kt * kC * sizeof(float);  // + γ
  return l;
}

__device__ __forceinline__ uint32_t smem_u32(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}
// 4-byte asynchronous copy; `valid` false writes a zero (the source is not read).
__device__ __forceinline__ void cp_async4(float* dst, const float* src, bool valid) {
  asm volatile("cp.async.ca.shared.global [%0], [%1], 4, %2;\n" ::"r"(smem_u32(dst)), "l"(src),
               "r"(valid ? 4 : 0)
               : "memory");
}
// 16-byte asynchronous copy of the first `bytes` (0…16) bytes at src, the rest of the 16
// zero-filled (src is not read for bytes = 0); both addresses 16-byte aligned.
__device__ __forceinline__ void cp_async16(float* dst, const float* src, int bytes) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(smem_u32(dst)), "l"(src), "r"(bytes)
               : "memory");
}
// "memory" clobbers: the compiler must not move shared-memory accesses across these.
__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
template <int N>
__device__ __forceinline__ void cp_async_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N) : "memory");
}

// dst[i][j] = src[i·ld + j] for i < rows and j < cols, else 0, over 64 rows × kCols columns
// of a padded tile (asynchronous). Rows that start 16-byte aligned (ld a multiple of 4, src
// aligned) go as 16-byte copies, zero-filled past `cols`: the serial state passes issue these
// copies for every chunk, and 4-byte copies made them ~50 instructions per thread per chunk.
template <int kCols = kC>
__device__ __forceinline__ void async_rows(const float* src, int64_t ld, int rows, int cols, float* dst) {
  if ((ld & 3) == 0 && aligned16(src)) {
    constexpr int kVec = kCols / 4;
#pragma unroll 1
    for (int idx = threadIdx.x; idx < kC * kVec; idx += kThreads) {
      const int i = idx / kVec, j = (idx % kVec) * 4;
      const int n = i < rows ? min(4, cols - j) : 0;  // floats of this vector inside the matrix
      cp_async16(dst + i * kLd + j, n > 0 ? src + i * ld + j : src, n > 0 ? 4 * n : 0);
    }
    return;
  }
  for (int idx = threadIdx.x; idx < kC * kCols; idx += kThreads) {
    const int i = idx / kCols, j = idx % kCols;
    const bool ok = i < rows && j < cols;
    cp_async4(dst + i * kLd + j, ok ? src + i * ld + j : src, ok);
  }
}

// dst[i][j] = src[i·ld + d0 + j] for 64 rows, j < kCols and d0 + j < D, else 0 (asynchronous).
template <int kCols = kC>
__device__ __forceinline__ void async_tile(const float* src, int64_t ld, int d0, int D, float* dst) {
  async_rows<kCols>(src + d0, ld, kC, D - d0, dst);
}

// load_block for the first kCols columns of a narrow state tile (zero outside the matrix).
template <int kCols>
__device__ void load_cols(const float* src, int rows, int cols, int r0, int c0, float* dst) {
  for (int idx = threadIdx.x; idx < kC * kCols; idx += kThreads) {
    const int i = idx / kCols, j = idx % kCols;
    dst[i * kLd + j] = (r0 + i < rows && c0 + j < cols) ? src[static_cast<int64_t>(r0 + i) * cols + c0 + j] : 0.f;
  }
}

// kVW: V columns per block, 64 or 16 (by_state_cols: 16 for few (sequence, head) pairs; four
// times the blocks on this serial pass, each with a quarter of the products per chunk; the
// release shape has 16 (sequence, head) pairs for 132 SMs). A narrow block keeps the 64-wide
// tile layout in shared memory and uses its first 16 columns.
template <bool kReverse, bool kP, int kVW = kC>
__global__ void __launch_bounds__(kThreads) gd_state_kernel(
    const float* P, const float* Qm, float* X, const float* Y, const float* gamma,
    const int64_t* __restrict__ seqs, int H, int K, int V, int stages, const float* start,
    float* saved, float* finish) {
  extern __shared__ __align__(16) unsigned char smem[];
  const StateLayout lay = state_layout(K, kReverse, stages);
  const int n_kt = lay.n_kt;
  float* sS = reinterpret_cast<float*>(smem);
  float* stage_base = sS + n_kt * kTF;
  float* gamma_base = stage_base + stages * lay.tiles_per_stage * kTF;
  // stage st: P tiles [0, n_kt), Q tiles [n_kt, 2 n_kt), X tile 2 n_kt, Y tiles after it
  auto stage_tile = [&](int st, int t) { return stage_base + (st * lay.tiles_per_stage + t) * kTF; };
  auto stage_gamma = [&](int st) { return gamma_base + st * n_kt * kC; };
  constexpr int kN = kVW / 16;  // n-tiles per warp
  static_assert(kVW == kC || kVW == 16, "64- or 16-column state tiles");
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int v0 = blockIdx.y * kVW;
  const int64_t KV = static_cast<int64_t>(K) * V;
  const Frag f = frag<kN>();
  const int64_t first = seqs[2 * n], count = seqs[2 * n + 1];
  auto save_state = [&](float* dst) {
    for (int kt = 0; kt < n_kt; ++kt) store_block<kVW>(sS + kt * kTF, K, V, kt * kC, v0, dst);
  };
  auto chunk_of = [&](int64_t it) { return kReverse ? first + count - 1 - it : first + it; };
  // Issues the copies of one chunk's inputs into stage st (one commit group).
  auto prefetch = [&](int64_t it, int st) {
    const int64_t ch = chunk_of(it) * H + h;
    for (int kt = 0; kt < n_kt; ++kt) {
      async_tile(P + ch * kC * K, K, kt * kC, K, stage_tile(st, kt));
      async_tile(Qm + ch * kC * K, K, kt * kC, K, stage_tile(st, n_kt + kt));
      if (kReverse && stages == 2)  // Y tile kt: rows kt·64.. of the K×V matrix, columns v0..
        async_rows<kVW>(Y + ch * KV + static_cast<int64_t>(kt) * kC * V + v0, V, K - kt * kC, V - v0,
                        stage_tile(st, 2 * n_kt + 1 + kt));
    }
    async_tile<kVW>(X + ch * kC * V, V, v0, V, stage_tile(st, 2 * n_kt));
    for (int c = threadIdx.x; c < n_kt * kC; c += kThreads)
      cp_async4(stage_gamma(st) + c, c < K ? gamma + ch * K + c : gamma, c < K);
    cp_async_commit();
  };
  for (int kt = 0; kt < n_kt; ++kt) {
    if (start) {
      if constexpr (kVW == kC) {
        load_block(start + nh * KV, K, V, kt * kC, v0, sS + kt * kTF);
      } else {
        load_cols<kVW>(start + nh * KV, K, V, kt * kC, v0, sS + kt * kTF);
      }
    } else {
      for (int idx = threadIdx.x; idx < kC * kVW; idx += kThreads) sS[kt * kTF + (idx / kVW) * kLd + idx % kVW] = 0.f;
    }
  }
  // the state complete before anyone stores it: an empty sequence goes straight to the final
  // store, whose element → thread mapping is not this one
  __syncthreads();
  if (count > 0) prefetch(0, 0);
  for (int64_t it = 0; it < count; ++it) {
    int cur = 0;
    if (stages == 2) {
      cur = static_cast<int>(it & 1);
      if (it + 1 < count) {
        // Stage cur ^ 1 was last read in iteration it − 1, which ended with a barrier.
        prefetch(it + 1, cur ^ 1);
        cp_async_wait<1>();  // this chunk's group is complete; the next one stays in flight
      } else {
        cp_async_wait<0>();
      }
    } else {
      if (it > 0) prefetch(it, 0);  // the one stage was freed by the last iteration's barrier
      cp_async_wait<0>();
    }
    __syncthreads();  // this chunk's tiles (and the state of the last chunk) visible to all
    const int64_t ch = chunk_of(it) * H + h;
    save_state(saved + ch * KV);
    AccN<kN> acc;
    zero(acc);
    for (int kt = 0; kt < n_kt; ++kt) mma_tile<false, false, kP>(acc, stage_tile(cur, kt), sS + kt * kTF);
    float* Xc = X + ch * kC * V;
    float* sX = stage_tile(cur, 2 * n_kt);  // X in; new_v (or −dU) written over it, per element
    #pragma unroll
    for (int nn = 0; nn < kN; ++nn)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), j = acc_col(f, nn, r);
        float x = 0.f;
        if (v0 + j < V) {
          x = kReverse ? sX[i * kLd + j] + acc[nn][r] : sX[i * kLd + j] - acc[nn][r];
          Xc[i * V + v0 + j] = x;
        }
        sX[i * kLd + j] = kReverse ? -x : x;
      }
    __syncthreads();  // sX complete, and every read of S by the first product done
    const float* sg = stage_gamma(cur);
    for (int kt = 0; kt < n_kt; ++kt) {
      float* St = sS + kt * kTF;
      const float* sY = kReverse && stages == 2 ? stage_tile(cur, 2 * n_kt + 1 + kt) : nullptr;
      AccN<kN> a2;
      #pragma unroll
      for (int nn = 0; nn < kN; ++nn)
        #pragma unroll
        for (int r = 0; r < 4; ++r) {
          const int i = acc_row(f, r), j = acc_col(f, nn, r);
          float s = sg[kt * kC + i] * St[i * kLd + j];
          if (kReverse && sY) {
            s += sY[i * kLd + j];  // zero outside K × V
          } else if (kReverse && kt * kC + i < K && v0 + j < V) {
            s += Y[ch * KV + static_cast<int64_t>(kt * kC + i) * V + v0 + j];
          }
          a2[nn][r] = s;
        }
      mma_tile<true, false, kP>(a2, stage_tile(cur, n_kt + kt), sX);  // (kdec or W)ᵀ · (new_v or −dU)
      store_acc(a2, St);  // only this thread reads / writes these elements of S
    }
    __syncthreads();  // S final for this chunk; stage cur free for the copies of chunk it + 2
  }
  save_state(finish + nh * KV);
}

// o's rows t0 … t0 + len − 1 (head h, columns v0 …, those < V) ← the 64×64 tile acc
template <typename T>
__device__ __forceinline__ void store_output_tile(const Acc& acc, const ChunkRow& row, int H, int h, int V, int v0,
                                                  T* __restrict__ o) {
  const Frag f = frag();
  #pragma unroll
  for (int n = 0; n < 4; ++n)
    #pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int i = acc_row(f, r), j = acc_col(f, n, r);
      if (i < row.len && v0 + j < V) o[((row.t0 + i) * H + h) * V + v0 + j] = static_cast<T>(acc[n][r]);
    }
}

// 3. O = qe S_c + A new_v for one V tile of one chunk.
template <typename T, bool kP>
__global__ void __launch_bounds__(kThreads) gd_output_kernel(
    const float* __restrict__ qe, const float* __restrict__ A, const float* __restrict__ nv,
    const float* __restrict__ states, const int64_t* __restrict__ chunks, int H, int K, int V,
    T* __restrict__ o) {
  extern __shared__ __align__(16) unsigned char smem[];
  float* sX = reinterpret_cast<float*>(smem);
  float* sY = sX + kTF;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int v0 = blockIdx.z * kC;
  const int64_t ch = c * H + h;
  const ChunkRow row = chunk_row(chunks, c);
  const Frag f = frag();
  Acc acc;
  zero(acc);
  for (int k0 = 0; k0 < K; k0 += kC) {
    load_scratch(qe + ch * kC * K, K, k0, K, sX);
    load_block(states + ch * K * V, K, V, k0, v0, sY);
    __syncthreads();
    mma_tile<false, false, kP>(acc, sX, sY);
    __syncthreads();
  }
  load_scratch(A + ch * kC * kC, kC, 0, kC, sX);
  load_scratch(nv + ch * kC * V, V, v0, V, sY);
  __syncthreads();
  mma_tile<false, false, kP>(acc, sX, sY);
  store_output_tile(acc, row, H, h, V, v0, o);
}

// 3'. The same for fp32 inputs at K = 64 (HORIZONSTREAM_GD_OUTPUT32=bf16x3, the host's test: also
// V a multiple of 4): the four fp32 tiles (qe, S_c's 64 columns, A, new_v's) by float4 loads, two
// tiles in flight at a time, each split into a bf16 pair (hi = RN(x), lo = RN(x − hi), as
// split_tile16) on its way into shared memory, and both products in bf16x3 by ldmatrix fragments
// (mma16x3; A·new_v over A's lower block triangle only, A being causal) instead of 3×TF32 on
// m16n8k8 from scalar shared loads with two TF32 conversions per element and use (per block 1,536
// m16n8k8 mma against 624 m16n8k16; at the release shape's 8,880 blocks the 3×TF32 mma alone are
// ~0.06 ms of the kernel's ~0.25 at one m16n8k8 an SM a cycle, the scalar fragment loads and
// conversions more; run 39 measured the whole step at −0.127 ms). O is then in the split walk's
// precision class (a product within ~2⁻¹⁵ relative), as GD_FUSED_OUTPUT32's is; nothing else
// reads these products. 73.7 KB of shared memory: 3 blocks an SM.
constexpr size_t kOutput16x3Smem = 4 * kSplitTileBytes;

// dst (hi) and dst + kC·kLd16 (lo) ← the bf16 pairs of v's four values (8-byte aligned), split
// as split_tile16 does
__device__ __forceinline__ void split4_16(const float4 v, E16* dst) {
  uint32_t h0, l0, h1, l1;
  gd16::pack_split<true>(v.x, v.y, h0, l0);
  gd16::pack_split<true>(v.z, v.w, h1, l1);
  *reinterpret_cast<uint2*>(dst) = make_uint2(h0, h1);
  *reinterpret_cast<uint2*>(dst + kC * kLd16) = make_uint2(l0, l1);
}

template <typename T>
__global__ void __launch_bounds__(kThreads, 3) gd_output_kernel16x3(
    const float* __restrict__ qe, const float* __restrict__ A, const float* __restrict__ nv,
    const float* __restrict__ states, const int64_t* __restrict__ chunks, int H, int V, T* __restrict__ o) {
  extern __shared__ __align__(16) unsigned char smem[];
  E16* sq = reinterpret_cast<E16*>(smem);
  E16* ss = sq + 2 * kC * kLd16;
  E16* sa = ss + 2 * kC * kLd16;
  E16* sn = sa + 2 * kC * kLd16;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int v0 = blockIdx.z * kC;
  const int64_t ch = c * H + h;
  const int cols = V - v0 < kC ? V - v0 : kC;  // (a multiple of 4: V is)
  // the split tiles dx, dy of the [64][64] fp32 tiles x, y (rows ldx, ldy floats apart; columns ≥
  // cx, cy as 0): 4 float4 of each a thread, all 8 loads in flight before the first split
  auto split_two = [&](const float* x, int64_t ldx, int cx, E16* dx, const float* y, int64_t ldy, int cy,
                       E16* dy) {
    float4 a[4], b[4];
    #pragma unroll
    for (int it = 0; it < 4; ++it) {
      const int idx = static_cast<int>(threadIdx.x) + it * kThreads, i = idx >> 4, j = (idx & 15) << 2;
      a[it] = j < cx ? *reinterpret_cast<const float4*>(x + i * ldx + j) : make_float4(0.f, 0.f, 0.f, 0.f);
      b[it] = j < cy ? *reinterpret_cast<const float4*>(y + i * ldy + j) : make_float4(0.f, 0.f, 0.f, 0.f);
    }
    #pragma unroll
    for (int it = 0; it < 4; ++it) {
      const int idx = static_cast<int>(threadIdx.x) + it * kThreads, i = idx >> 4, j = (idx & 15) << 2;
      split4_16(a[it], dx + i * kLd16 + j);
      split4_16(b[it], dy + i * kLd16 + j);
    }
  };
  split_two(qe + ch * kC * kC, kC, kC, sq, states + ch * kC * V + v0, V, cols, ss);
  split_two(A + ch * kC * kC, kC, kC, sa, nv + ch * kC * V + v0, V, cols, sn);
  __syncthreads();
  Acc acc;
  zero(acc);
  mma16x3<false>(acc, sq, ss);
  mma16x3<true>(acc, sa, sn);
  store_output_tile(acc, chunk_row(chunks, c), H, h, V, v0, o);
}

// 4. G = Aᵀ dO ([ch][64][V]) and C = qeᵀ dO ([ch][K][V]) for one V tile of one chunk.
template <typename T, bool kP>
__global__ void __launch_bounds__(kThreads) gd_bwd_pre_kernel(
    const T* __restrict__ dout, const float* __restrict__ A, const float* __restrict__ qe,
    const int64_t* __restrict__ chunks, int H, int K, int V, float* __restrict__ G,
    float* __restrict__ Cq) {
  extern __shared__ __align__(16) unsigned char smem[];
  float* sX = reinterpret_cast<float*>(smem);
  float* sY = sX + kTF;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int v0 = blockIdx.z * kC;
  const int64_t ch = c * H + h;
  const ChunkRow row = chunk_row(chunks, c);
  const Frag f = frag();
  load_input(dout, row.t0, static_cast<int>(row.len), H, h, V, v0, sY);
  load_scratch(A + ch * kC * kC, kC, 0, kC, sX);
  __syncthreads();
  Acc acc;
  zero(acc);
  mma_tile<true, false, kP>(acc, sX, sY);
  #pragma unroll
  for (int n = 0; n < 4; ++n)
    #pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int i = acc_row(f, r), j = acc_col(f, n, r);
      if (v0 + j < V) G[ch * kC * V + i * V + v0 + j] = acc[n][r];
    }
  __syncthreads();
  for (int k0 = 0; k0 < K; k0 += kC) {
    load_scratch(qe + ch * kC * K, K, k0, K, sX);
    __syncthreads();
    zero(acc);
    mma_tile<true, false, kP>(acc, sX, sY);
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), j = acc_col(f, n, r);
        if (k0 + i < K && v0 + j < V) Cq[ch * K * V + (k0 + i) * V + v0 + j] = acc[n][r];
      }
    __syncthreads();
  }
}

// Row-side adjoint of the factorised pair products: dk_i += Σ_j dM_ij k_j e^{r − b_j},
// dq_i += Σ_j dA_ij k_j e^{r − b_j} (r of row i's block; the row factor e^{b_i − r} is applied
// by the caller). Only columns j < 16·(blk + 1) can be non-zero (dM, dA are lower).
template <bool kP>
__device__ void pair_bwd_rows(Acc& dk, Acc& dq, const float* dM, const float* dA, const float* y,
                              const double* b, const double* rref) {
  const Frag f = frag();
  const int blk = f.warp >> 1, depth = 16 * (blk + 1);
  const double* r = rref + blk * kC;
  for (int p = 0; p < depth; p += 8) {
    const int p0 = p + f.tig, p1 = p + f.tig + 4;
    const float fm[4] = {dM[(f.r0 + f.grp) * kLd + p0], dM[(f.r0 + f.grp + 8) * kLd + p0],
                         dM[(f.r0 + f.grp) * kLd + p1], dM[(f.r0 + f.grp + 8) * kLd + p1]};
    const float fa[4] = {dA[(f.r0 + f.grp) * kLd + p0], dA[(f.r0 + f.grp + 8) * kLd + p0],
                         dA[(f.r0 + f.grp) * kLd + p1], dA[(f.r0 + f.grp + 8) * kLd + p1]};
#pragma unroll
    for (int n = 0; n < 4; ++n) {
      const int c = f.c0 + 8 * n + f.grp;  // channel
      const float bf[2] = {y[p0 * kLd + c] * fexp(r[c] - b[p0 * kLd + c]),
                           y[p1 * kLd + c] * fexp(r[c] - b[p1 * kLd + c])};
      mma_split<kP>(dk[n], fm, bf);
      mma_split<kP>(dq[n], fa, bf);
    }
  }
}

// Column-side adjoint: dk_j += Σ_blk e^{r_blk − b_j} Σ_{i ∈ blk} (dM_ij xk_i + dA_ij xq_i), xk, xq
// carrying the row factors. Blocks before j's own contribute nothing (i < j there).
template <bool kP>
__device__ void pair_bwd_cols(Acc& dk, const float* dM, const float* dA, const float* xk,
                              const float* xq, const double* b, const double* rref) {
  const Frag f = frag();
  for (int blk = f.warp >> 1; blk < 4; ++blk) {
    Acc t;
    zero(t);
    mma_tile<true, false, kP>(t, dM + 16 * blk * kLd, xk + 16 * blk * kLd, 16);
    mma_tile<true, false, kP>(t, dA + 16 * blk * kLd, xq + 16 * blk * kLd, 16);
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int j = acc_row(f, r), c = acc_col(f, n, r);
        dk[n][r] += t[n][r] * fexp(rref[blk * kC + c] - b[j * kLd + c]);
      }
  }
}

// Exact pairwise adjoints (tiles that need_exact).
__device__ void pair_bwd_exact(Acc& dkr, Acc& dqr, Acc& dkc, const float* dM, const float* dA,
                               const float* k, const float* qs, const double* b) {
  const Frag f = frag();
  #pragma unroll
  for (int n = 0; n < 4; ++n)
    #pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int i = acc_row(f, r), c = acc_col(f, n, r);
      const double bi = b[i * kLd + c];
      float sk = 0.f, sq = 0.f, sc = 0.f;
      for (int j = 0; j < i; ++j) {
        const float kj = k[j * kLd + c] * fexp(bi - b[j * kLd + c]);
        sk += dM[i * kLd + j] * kj;
        sq += dA[i * kLd + j] * kj;
      }
      for (int s = i + 1; s < kC; ++s)
        sc += (dM[s * kLd + i] * k[s * kLd + c] + dA[s * kLd + i] * qs[s * kLd + c]) *
              fexp(b[s * kLd + c] - bi);
      dkr[n][r] += sk;
      dqr[n][r] += sq;
      dkc[n][r] += sc;
    }
}

// 6. Per-chunk gradients. dU_buf holds dU on entry and dR = Tinvᵀ dU on exit. dg receives the
// in-chunk part of the log-gate gradient (b restarts at every chunk, so that is all of it).
template <typename T, bool kP>
__global__ void __launch_bounds__(kThreads) gd_grad_kernel(
    const T* __restrict__ q, const T* __restrict__ k, const T* __restrict__ v,
    const float* __restrict__ g, const float* __restrict__ beta, const T* __restrict__ dout,
    const int64_t* __restrict__ chunks, int H, int K, int V, float scale,
    const float* __restrict__ A, const float* __restrict__ M, const float* __restrict__ Tinv,
    const float* __restrict__ ke, const float* __restrict__ nv, float* dU_buf,
    const float* __restrict__ states, const float* __restrict__ dstates, T* __restrict__ dq,
    T* __restrict__ dk, T* __restrict__ dv, float* dg, float* __restrict__ dbeta) {
  extern __shared__ __align__(16) unsigned char smem[];
  double* sb = reinterpret_cast<double*>(smem);
  double* rref = sb + kTF;
  float* tA = reinterpret_cast<float*>(rref + 4 * kC);
  float* tM = tA + kTF;
  float* t1 = tM + kTF;
  float* t2 = t1 + kTF;
  float* t3 = t2 + kTF;
  float* t4 = t3 + kTF;
  float* t5 = t4 + kTF;
  float* sbeta = t5 + kTF;
  float* sdb = sbeta + kC;
  float* sdiag = sdb + kC;
  float* sgam = sdiag + kC;
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int64_t ch = c * H + h;
  const ChunkRow row = chunk_row(chunks, c);
  const int L = static_cast<int>(row.len);
  const int64_t KV = static_cast<int64_t>(K) * V;
  const float* S = states + ch * KV;
  const float* dS = dstates + ch * KV;
  const float* U = nv + ch * kC * V;
  float* dR = dU_buf + ch * kC * V;
  const Frag f = frag();
  if (threadIdx.x < kC) {
    sbeta[threadIdx.x] = threadIdx.x < L ? beta[(row.t0 + threadIdx.x) * H + h] : 0.f;
    sdb[threadIdx.x] = 0.f;
  }
  load_scratch(Tinv + ch * kC * kC, kC, 0, kC, t5);
  // (a) per V tile: dR = Tinvᵀ dU, dv = β dR, dA = dO Uᵀ, G2 = dR Uᵀ, dβ_i += dR_i · (V − ke S)_i
  Acc aA, aG;
  zero(aA);
  zero(aG);
  for (int v0 = 0; v0 < V; v0 += kC) {
    load_scratch(dR, V, v0, V, t1);  // still dU
    load_scratch(U, V, v0, V, t2);
    load_input(dout, row.t0, L, H, h, V, v0, t3);
    __syncthreads();
    Acc aR;
    zero(aR);
    mma_tile<true, false, kP>(aR, t5, t1);
    mma_tile<false, true, kP>(aA, t3, t2);
    __syncthreads();
    store_acc(aR, t1);
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), j = acc_col(f, n, r);
        if (v0 + j < V) {
          dR[i * V + v0 + j] = aR[n][r];
          if (i < L) dv[((row.t0 + i) * H + h) * V + v0 + j] = static_cast<T>(sbeta[i] * aR[n][r]);
        }
      }
    __syncthreads();
    mma_tile<false, true, kP>(aG, t1, t2);
    Acc aW;
    zero(aW);
    for (int k0 = 0; k0 < K; k0 += kC) {
      load_scratch(ke + ch * kC * K, K, k0, K, t3);
      load_block(S, K, V, k0, v0, t4);
      __syncthreads();
      mma_tile<false, false, kP>(aW, t3, t4);
      __syncthreads();
    }
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), j = acc_col(f, n, r);
        const float vv = (i < L && v0 + j < V) ? static_cast<float>(v[((row.t0 + i) * H + h) * V + v0 + j]) : 0.f;
        t4[i * kLd + j] = vv - aW[n][r];
      }
    __syncthreads();
    if (threadIdx.x < kC) {
      float s = 0.f;
      for (int j = 0; j < kC; ++j) s += t1[threadIdx.x * kLd + j] * t4[threadIdx.x * kLd + j];
      sdb[threadIdx.x] += s;
    }
    __syncthreads();
  }
  // dA (lower, its diagonal set aside: the pair (i, i) has no decay and adds nothing to db),
  // dM = −β_i G2_ij (strict lower), dβ_i −= Σ_j M_ij G2_ij.
  mask_lower(aA, false);
  mask_lower(aG, true);
  store_acc(aA, tA);
  store_acc(aG, tM);
  __syncthreads();
  if (threadIdx.x < kC) {
    const int i = threadIdx.x;
    sdiag[i] = tA[i * kLd + i];
    tA[i * kLd + i] = 0.f;
    float s = 0.f;
    for (int j = 0; j < i; ++j) {
      s += M[ch * kC * kC + i * kC + j] * tM[i * kLd + j];
      tM[i * kLd + j] *= -sbeta[i];
    }
    if (i < L) dbeta[(row.t0 + i) * H + h] = sdb[i] - s;
  }
  __syncthreads();
  // (b) per K tile: dqe = dO Sᵀ, dkdec = U dS'ᵀ, dR Sᵀ; the pair adjoints; dq, dk, dg
  for (int k0 = 0; k0 < K; k0 += kC) {
    Acc aQ, aK, aE;
    zero(aQ);
    zero(aK);
    zero(aE);
    if (threadIdx.x < kC) sgam[threadIdx.x] = 0.f;
    for (int v0 = 0; v0 < V; v0 += kC) {
      load_input(dout, row.t0, L, H, h, V, v0, t1);
      load_scratch(U, V, v0, V, t2);
      load_scratch(dR, V, v0, V, t3);
      load_block(S, K, V, k0, v0, t4);
      load_block(dS, K, V, k0, v0, t5);
      __syncthreads();
      mma_tile<false, true, kP>(aQ, t1, t4);
      mma_tile<false, true, kP>(aK, t2, t5);
      mma_tile<false, true, kP>(aE, t3, t4);
      if (threadIdx.x < kC) {
        float s = 0.f;
        for (int j = 0; j < kC; ++j) s += t5[threadIdx.x * kLd + j] * t4[threadIdx.x * kLd + j];
        sgam[threadIdx.x] += s;
      }
      __syncthreads();
    }
    load_input(k, row.t0, L, H, h, K, k0, t1);
    load_input(q, row.t0, L, H, h, K, k0, t2, scale);
    gate_cumsum(g, row.t0, L, H, h, K, k0, sb);
    make_refs(sb, rref);
    const bool exact = needs_exact(sb, rref);
    if (!exact) {
      for (int idx = threadIdx.x; idx < kC * kC; idx += kThreads) {
        const int i = idx / kC, j = idx % kC;
        const float fr = fexp(sb[i * kLd + j] - rref[(i / 16) * kC + j]);
        t3[i * kLd + j] = t1[i * kLd + j] * fr;
        t4[i * kLd + j] = t2[i * kLd + j] * fr;
      }
    }
    __syncthreads();
    Acc dkr, dqr, dkc;
    zero(dkr);
    zero(dqr);
    zero(dkc);
    if (exact) {
      pair_bwd_exact(dkr, dqr, dkc, tM, tA, t1, t2, sb);
    } else {
      pair_bwd_rows<kP>(dkr, dqr, tM, tA, t1, sb, rref);
      #pragma unroll
      for (int n = 0; n < 4; ++n)
        #pragma unroll
        for (int r = 0; r < 4; ++r) {
          const int i = acc_row(f, r), cc = acc_col(f, n, r);
          const float fr = fexp(sb[i * kLd + cc] - rref[(i / 16) * kC + cc]);
          dkr[n][r] *= fr;
          dqr[n][r] *= fr;
        }
      pair_bwd_cols<kP>(dkc, tM, tA, t3, t4, sb, rref);
    }
    float kd[4][4];
    #pragma unroll
    for (int n = 0; n < 4; ++n)
      #pragma unroll
      for (int r = 0; r < 4; ++r) {
        const int i = acc_row(f, r), cc = acc_col(f, n, r);
        const double bi = sb[i * kLd + cc];
        const float e = fexp(bi), fdec = fexp(sb[(L - 1) * kLd + cc] - bi);
        const float kk = t1[i * kLd + cc], qs = t2[i * kLd + cc];
        const float dqs_e = aQ[n][r] * e + dqr[n][r];
        const float dke_e = -sbeta[i] * aE[n][r] * e;
        const float dqs = dqs_e + sdiag[i] * kk;
        const float dkk = dke_e + aK[n][r] * fdec + dkr[n][r] + dkc[n][r] + sdiag[i] * qs;
        // db_i: q carries e^{+b_i}; k carries e^{+b_i} in ke and the row factors, e^{−b_j}
        // in the column factors; kdec's share is added below as a prefix sum
        t5[i * kLd + cc] = qs * dqs_e + kk * (dke_e + dkr[n][r] - dkc[n][r]);
        kd[n][r] = kk * fdec * aK[n][r];
        if (i < L && k0 + cc < K) {
          const int64_t off = ((row.t0 + i) * H + h) * K + k0 + cc;
          dq[off] = static_cast<T>(scale * dqs);
          dk[off] = static_cast<T>(dkk);
        }
      }
    __syncthreads();  // t3 (row operand) is read by other warps' pair_bwd_cols until here
    store_acc(kd, t3);
    __syncthreads();
    // dg_t = Σ_{i ≥ t} db_i + Σ_{j < t} kdec_j ⊙ dkdec_j + e^{b_L} Σ_v dS' ⊙ S, in fp64
    if (threadIdx.x < kC && k0 + static_cast<int>(threadIdx.x) < K) {
      const int cc = threadIdx.x;
      const double tail = static_cast<double>(fexp(sb[(L - 1) * kLd + cc])) * sgam[cc];
      double suffix = 0.0;
      for (int i = L - 1; i >= 0; --i) suffix += t5[i * kLd + cc];
      double prefix = 0.0;
      for (int i = 0; i < L; ++i) {
        dg[((row.t0 + i) * H + h) * K + k0 + cc] = static_cast<float>(suffix + prefix + tail);
        suffix -= t5[i * kLd + cc];
        prefix += t3[i * kLd + cc];
      }
    }
    __syncthreads();
  }
}

// ---------------------------------------------------------------------------------------
// Token-by-token recurrence (fused_recurrent_gated_delta, gated_delta_step): the form for a
// few tokens per call, where the chunk passes' setup would dominate. Block = 32 value
// columns × 8 key groups (GLA's recurrent layout); each thread keeps S[k][v] for its column
// and k ≡ group (mod 8) in registers, so the state is read once and written once per call.
// Per token two reductions over k go through shared memory: the prediction p = S'ᵀk (needed
// before the write u = β(v − p)) and the output o = scale·S_tᵀq.
constexpr int kRecCols = 32, kRecGroups = 8;

// kPer state entries per thread (K ≤ 8·kPer), sized to K to keep registers low for K = 64.
// seq_bounds [N, 2] = {first token, length}, or nullptr for N sequences of uniform_len tokens
// (the step: no bounds tensor to build). state_in may alias state_out (the in-place step):
// each thread reads its entries before the loop and writes the same entries after it.
template <typename T, int kPer>
__global__ void gd_recurrent_kernel(const T* __restrict__ q, const T* __restrict__ k,
                                    const T* __restrict__ v, const float* __restrict__ g,
                                    const float* __restrict__ beta,
                                    const int64_t* __restrict__ seq_bounds, int64_t uniform_len,
                                    int H, int K, int V, float scale, const float* state_in,
                                    float* state_out, T* __restrict__ o) {
  __shared__ float sq[kMaxDim], sk[kMaxDim], sdecay[kMaxDim], sv[kRecCols], su[kRecCols];
  __shared__ float pred_part[kRecGroups][kRecCols], out_part[kRecGroups][kRecCols];
  __shared__ float sbeta;
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int tx = threadIdx.x, ty = threadIdx.y;
  const int tid = ty * kRecCols + tx;
  const int col = blockIdx.y * kRecCols + tx;
  const int64_t bos = seq_bounds ? seq_bounds[n * 2] : n * uniform_len;
  const int64_t len = seq_bounds ? seq_bounds[n * 2 + 1] : uniform_len;
  const int64_t base = static_cast<int64_t>(nh) * K * V;
  float s[kPer];
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kRecGroups + ty;
    s[m] = (state_in && kk < K && col < V) ? state_in[base + kk * V + col] : 0.f;
  }
  for (int64_t t = bos; t < bos + len; ++t) {
    const int64_t row = t * H + h;
    for (int i = tid; i < K; i += kRecCols * kRecGroups) {
      sq[i] = scale * static_cast<float>(q[row * K + i]);
      sk[i] = static_cast<float>(k[row * K + i]);
      sdecay[i] = expf(g[row * K + i]);
    }
    if (ty == 0) sv[tx] = col < V ? static_cast<float>(v[row * V + col]) : 0.f;
    if (tid == 0) sbeta = beta[row];
    __syncthreads();
    float p = 0.f;
#pragma unroll
    for (int m = 0; m < kPer; ++m) {
      const int kk = m * kRecGroups + ty;
      if (kk < K) {
        s[m] *= sdecay[kk];
        p = fmaf(sk[kk], s[m], p);
      }
    }
    pred_part[ty][tx] = p;
    __syncthreads();
    if (ty == 0) {
      float total = 0.f;
#pragma unroll
      for (int r = 0; r < kRecGroups; ++r) total += pred_part[r][tx];
      su[tx] = sbeta * (sv[tx] - total);
    }
    __syncthreads();
    const float u = su[tx];
    float acc = 0.f;
#pragma unroll
    for (int m = 0; m < kPer; ++m) {
      const int kk = m * kRecGroups + ty;
      if (kk < K) {
        s[m] = fmaf(sk[kk], u, s[m]);
        acc = fmaf(sq[kk], s[m], acc);
      }
    }
    out_part[ty][tx] = acc;
    // After this barrier every thread is done with sq/sk/sdecay/su of token t, so the next
    // token's loads may overwrite them; out_part is next written three barriers later.
    __syncthreads();
    if (ty == 0 && col < V) {
      float total = 0.f;
#pragma unroll
      for (int r = 0; r < kRecGroups; ++r) total += out_part[r][tx];
      o[row * V + col] = static_cast<T>(total);
    }
  }
#pragma unroll
  for (int m = 0; m < kPer; ++m) {
    const int kk = m * kRecGroups + ty;
    if (kk < K && col < V) state_out[base + kk * V + col] = s[m];
  }
}

// ---------------------------------------------------------------------------------------
// Host side

struct Shapes {
  int64_t B, T, H, K, V;
};

Shapes check_inputs(const char* op, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                    const at::Tensor& g, const at::Tensor& beta) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && v.dim() == 4 && g.dim() == 4, op,
              ": q, k, v, g must be 4-D [B, T, H, *]");
  const Shapes s{q.size(0), q.size(1), q.size(2), q.size(3), v.size(3)};
  TORCH_CHECK(k.sizes() == q.sizes() && g.sizes() == q.sizes(), op, ": k and g must have the shape of q");
  TORCH_CHECK(v.size(0) == s.B && v.size(1) == s.T && v.size(2) == s.H, op,
              ": v must be [B, T, H, V] matching q");
  TORCH_CHECK(beta.dim() == 3 && beta.size(0) == s.B && beta.size(1) == s.T && beta.size(2) == s.H,
              op, ": beta must be [B, T, H]");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(), op,
              ": q, k, v must share a dtype");
  TORCH_CHECK(q.scalar_type() == at::kFloat || q.scalar_type() == at::kHalf ||
                  q.scalar_type() == at::kBFloat16,
              op, ": the CUDA kernels take float32, float16 or bfloat16 inputs, got ",
              q.scalar_type(), " (fp64 runs on the CPU or with backend='reference')");
  TORCH_CHECK(at::isFloatingType(g.scalar_type()) && at::isFloatingType(beta.scalar_type()), op,
              ": g and beta must be floating point");
  TORCH_CHECK(s.K >= 1 && s.V >= 1 && s.K <= kMaxDim && s.V <= kMaxDim, op,
              ": the CUDA kernels support 1 <= K, V <= 256, got K=", s.K, ", V=", s.V);
  for (const at::Tensor* x : {&k, &v, &g, &beta})
    TORCH_CHECK(x->device() == q.device(), op, ": all inputs must be on ", q.device());
  return s;
}

// The kernels' view of the inputs: q, k, v contiguous in their dtype; g and β contiguous
// fp32 (every kernel here reads them as fp32).
struct Inputs {
  at::Tensor q, k, v, g, beta;
};

Inputs kernel_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                     const at::Tensor& g, const at::Tensor& beta) {
  return {q.contiguous(), k.contiguous(), v.contiguous(), g.to(at::kFloat).contiguous(),
          beta.to(at::kFloat).contiguous()};
}

at::Tensor state_or_zeros(const char* op, const char* what, const std::optional<at::Tensor>& st,
                          int64_t N, const Shapes& s, const at::Tensor& like) {
  if (st.has_value() && st->defined()) {
    TORCH_CHECK(st->dim() == 4 && st->size(0) == N && st->size(1) == s.H && st->size(2) == s.K &&
                    st->size(3) == s.V,
                op, ": ", what, " must be [N, H, K, V] = [", N, ", ", s.H, ", ", s.K, ", ", s.V, "]");
    TORCH_CHECK(st->device() == like.device(), op, ": ", what, " must be on ", like.device());
    return st->to(at::kFloat).contiguous();
  }
  return at::Tensor();
}

constexpr size_t kPrepSmem = (kTF + 4 * kC) * sizeof(double) + 4 * kTileBytes + kC * sizeof(float);
constexpr size_t kPrepSmemCompact = (kTF + 4 * kC) * sizeof(float) + 3 * kTileBytes + kC * sizeof(float);
static_assert(3 * (kPrepSmemCompact + 1024) <= 228 * 1024, "the compact prep layout fits 3 blocks per SM");
// (HORIZONSTREAM_GD_OVERLAP32: a compact block beside a 2-stage split walk block)
static_assert(gd16::smem_bytes<false, 2, true, false, false>() + 1024 + kPrepSmemCompact + 1024 <= 228 * 1024,
              "a compact transform block beside a 2-stage split walk block");
static_assert(gd16::smem_bytes<false, 2, true, false, true>() == gd16::smem_bytes<false, 2, true, false, false>(),
              "the split walk's fused output (GD_FUSED_OUTPUT32) stages nothing more");
static_assert(gd16::smem_bytes<false, 2, true, false, false, true>() + 1024 + 2 * (kPrepSmemCompact + 1024) <=
                      228 * 1024 &&
                  gd16::smem_bytes<false, 2, true, false, true, true>() ==
                      gd16::smem_bytes<false, 2, true, false, false, true>(),
              "two compact transform blocks beside a 2-stage direct split walk block (GD_SPLIT_OPERANDS=direct)");
constexpr size_t kGradSmem = (kTF + 4 * kC) * sizeof(double) + 7 * kTileBytes + 4 * kC * sizeof(float);
constexpr size_t kPairSmem = 2 * kTileBytes;
// Two stages (prefetch) when they fit and the grid is too small to hide the copies' latency
// by occupancy (fewer blocks than 2 per SM), else one.
static_assert(state_layout(kMaxDim, true, 1).bytes <= 227 * 1024 &&
                  state_layout(kMaxDim, false, 1).bytes <= 227 * 1024,
              "the one-stage state pass must fit an H100's shared memory at K = 256");
// HORIZONSTREAM_GD_STATE_COLS = auto (default) | 64 | 16: the V columns per block of the
// serial state passes (gd_state_kernel's kVW), read at every call so that one process can
// time both; anything else is an error. auto takes 16 when the (sequence, head) pairs are
// at most half the SMs: a 64-column pass then leaves most SMs idle on its serial path, and
// four blocks per pair fill them. Run 5 (H100, 132 SMs, bf16): 16 pairs (the release shape)
// forward 5.30 → 3.68 ms, fwd+bwd 17.59 → 13.03 ms with 16 columns; 128 pairs ((8, 2048))
// forward 1.22 (64) against 1.37 ms (16). f(std::integral_constant<int, kVW>{}).
// The auto test of the serial passes' choices (GD_STATE_COLS, GD_STATE, GD_BWD_STATES): the
// (sequence, head) pairs at most half the SMs, so that the walk is the critical path.
bool few_pairs(int64_t pairs, const at::Device& dev) { return 2 * pairs <= sm_count(dev.index()); }

template <typename F>
void by_state_cols(int64_t pairs, const at::Device& dev, F&& f) {
  const int choice = env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_STATE_COLS", {"auto", "64", "16"});
  bool narrow = choice == 2;
  if (choice == 0) {
    narrow = few_pairs(pairs, dev);
  }
  if (narrow) {
    f(std::integral_constant<int, 16>{});
  } else {
    f(std::integral_constant<int, kC>{});
  }
}

StateLayout choose_state_layout(int64_t K, bool reverse, int64_t blocks, const at::Device& dev) {
  const int sms = sm_count(dev.index());
  const size_t limit = max_smem_optin();
  const StateLayout two = state_layout(static_cast<int>(K), reverse, 2);
  if (two.bytes <= limit && blocks < 2 * sms) return two;
  return state_layout(static_cast<int>(K), reverse, 1);  // allow_smem checks it fits
}
static_assert(kGradSmem <= 227 * 1024, "the gradient kernel must fit one SM's shared memory");

template <typename F>
void dispatch(at::ScalarType t, F&& f) {
  switch (t) {
    case at::kFloat: f(float{}); break;
    case at::kHalf: f(at::Half{}); break;
    case at::kBFloat16: f(at::BFloat16{}); break;
    default: TORCH_CHECK(false, "unsupported dtype ", t);
  }
}

// Forward scratch, per (chunk, head) (see gd_prep_kernel).
// With HORIZONSTREAM_GD_W16 (bf16 inputs, the bf16 transform and state passes), W and kdec live
// as bf16 in w16 and kdec16 instead (w and kdec then empty): only the state passes read them.
// With HORIZONSTREAM_GD_FUSED_OUTPUT (the forward op; W16's conditions) qe and A live as bf16
// in qe16 and A16 (qe, A and states then empty): the state pass writes O itself.
// With saving (the forward that keeps its scratch for the backward, chunk_gated_delta_fwd_saving)
// the fp32 qe, kdec, w, u (new_v after the walk), A, γ, states, M, Tinv and ke are all written,
// with `rows` (≥ the plan's chunks: saved_chunk_rows) chunk rows, beside any bf16 copies that the
// fused walk reads.
struct Scratch {
  at::Tensor qe, kdec, w, u, A, gamma, states, M, Tinv, ke;
  at::Tensor w16, kdec16, qe16, A16;
  int64_t rows = 0;
  bool bf16_wk() const { return w16.defined(); }
  bool fused_output() const { return qe16.defined(); }
};

// HORIZONSTREAM_GD_STATE = auto (default) | tf32 | bf16: the forward op's state pass on bf16
// tensor cores (gated_delta_state16.cuh) for bf16 inputs with K = 64 and V a multiple of 16;
// other shapes keep gd_state_kernel, and fp32 / fp16 inputs follow HORIZONSTREAM_GD_STATE32.
// auto takes bf16 where the state pass is the serial critical path, the same test as
// by_state_cols (the (sequence, head) pairs at most half the SMs): run 6 (H100, bf16) at the release shape, 16 pairs, forward 5.02 → 4.07 ms
// with it; at (8, 2048), 128 pairs, 1.83 (TF32, 64 columns) against 1.88 ms, so not there.
// HORIZONSTREAM_GD_BWD_STATES = auto (default) | tf32 | bf16: the backward's two state passes
// (the recomputed forward one and the reverse one) on gd_state16_kernel<false> / <true>, for
// the same inputs. auto = bf16 by the forward's test (the (sequence, head) pairs at most half
// the SMs): run 17 (H100, bf16) fwd+bwd ms, tf32 → bf16: the release shape (1, 35490, 16, 64,
// 64), 16 pairs, 10.404 → 8.799; (8, 2048, 16, 64, 64), 128 pairs, 3.951 → 4.042. The
// backward's recomputation follows this knob, not HORIZONSTREAM_GD_STATE: with bf16 here and a
// TF32 forward, the gradients are those of states rounded differently from the forward's (both
// within the bf16 bounds). Read at every call; anything else is an error.
enum class BwdStates16 { kAuto, kTf32, kBf16 };
BwdStates16 want_bwd_states16() {
  return static_cast<BwdStates16>(
      env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_BWD_STATES", {"auto", "tf32", "bf16"}));
}
bool bwd_states16_for(BwdStates16 choice, int64_t pairs, const at::Device& dev) {
  if (choice != BwdStates16::kAuto) return choice == BwdStates16::kBf16;
  return few_pairs(pairs, dev);
}

// HORIZONSTREAM_GD_STATE32 = auto (default) | tf32 | bf16x3: the state passes of fp32 and fp16
// inputs (forward, the backward's recomputed forward and its reverse pass) on
// gd_state16_kernel's split form (kSplit: bf16 hi + lo operands, three products;
// gated_delta_state16.cuh says why it may stand in for 3×TF32), for K = 64 and V a multiple of
// 16; tf32 keeps gd_state_kernel (3×TF32); auto takes bf16x3 where the (sequence, head) pairs
// are at most half the SMs, as auto does for bf16 inputs; bf16x3 takes it wherever it fits.
// Run 23 (H100, fp32, ms, tf32 → bf16x3): the release shape, 16 pairs, fwd 4.509 → 3.430,
// fwd+bwd 13.564 → 11.254; (8, 2048, 16, 64, 64), 128 pairs, fwd 1.365 → 1.483, fwd+bwd 5.286
// → 5.501. Read at every call; anything else is an error.
bool split_states_for(int64_t pairs, const at::Device& dev) {
  switch (env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_STATE32", {"auto", "tf32", "bf16x3"})) {
    case 1:
      return false;
    case 2:
      return true;
    default:
      return few_pairs(pairs, dev);
  }
}

// HORIZONSTREAM_GD_W16 = off (default) | on: where gd_prep16 runs and every
// state pass that reads W and kdec is gd_state16_kernel's plain form (bf16 inputs, K = 64, the
// bf16 state passes chosen: HORIZONSTREAM_GD_STATE for the forward op, GD_BWD_STATES for the
// backward), the prep writes W and kdec in bf16 and the state passes copy them as they are
// (gated_delta_state16.cuh, kW16, says why): the same states, outputs and gradients bit for
// bit. Elsewhere it changes nothing. Run 23 (H100, bf16, the release shape): forward 1.879 →
// 1.782 ms but fwd+bwd 7.758 → 7.902 (and 7.574 → 7.668 with the fused output), so it stays
// off; the fused output's forward takes bf16 W and kdec anyway. Read at every call; anything
// else is an error.
bool want_bf16_wk() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_W16", {"off", "on"}) == 1;
}

// HORIZONSTREAM_GD_FUSED_OUTPUT = on (default) | off: in the forward op
// (chunk_gated_delta_fwd and the fused-prepare forward; not the backward's recomputation) where
// HORIZONSTREAM_GD_W16=on would apply (bf16 inputs, K = 64, the bf16 transform and the plain
// bf16 state pass), whatever GD_W16 says: W and kdec in bf16 as there, qe and A in bf16 too, and
// the state pass computes O itself (gated_delta_state16.cuh, kOut, says why), so that
// gd_output_kernel and the fp32 states and new_v it read are gone. The final state is the same
// bit for bit; O is rounded differently (bf16 operands, fp32 accumulation, as fla's output
// pass), within the bf16 bounds of the tests. Elsewhere it changes nothing. Run 23 (H100, bf16,
// the release shape): forward 1.879 → 1.719 ms, fwd+bwd 7.758 → 7.574. Read at every forward
// call (not by the backward, which it does not change); anything else is an error.
bool want_fused_output() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_FUSED_OUTPUT", {"on", "off"}) == 0;
}
// HORIZONSTREAM_GD_FUSED_OUTPUT32 = off (default) | on: the same for fp32 inputs where the forward
// op's state pass is the split one (GD_STATE32, K = 64): the split walk computes O itself, in its
// bf16x3 precision (gated_delta_state16.cuh, kOut with kSplit, says why), written in fp32, and
// gd_output_kernel goes, with the fp32 states and new_v it read (they are still written when the
// forward keeps its scratch for the backward, GD_SAVE_SCRATCH). The final state and the saved
// scratch are the same bit for bit; O is rounded differently (bf16x3 products, as
// gd_output_kernel16x3's, in another order and place). Independent of GD_FUSED_OUTPUT (bf16 inputs). Run 34 (H200,
// fp32 release forward, ms): off 2.420, on 2.696 (fwd+bwd 8.444 → 8.792): with the output
// products and the qe / A loads in each step, the walk outlasts the transform it followed (it was
// ~0.6 ms under its pace), so it stays off. Read at every forward call; anything else is an error.
bool want_fused_output32() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_FUSED_OUTPUT32", {"off", "on"}) == 1;
}
// HORIZONSTREAM_GD_SPLIT_OPERANDS = direct (default) | tiles: the split forward walk (fp32 and
// fp16 inputs, GD_STATE32; the forward op, the saving forward and the backward's recomputed
// forward) with its W and kdec fragments built straight from its fp32 stage
// (gated_delta_state16.cuh, kDirect: no bf16 tiles of them, 82.5 KB of shared memory instead of
// 120.5, so that two compact transform blocks fit beside a walk block under GD_OVERLAP32). The
// same values bit for bit (its test passed in runs 35 and 36, H100). Run 36 (H100, fp32 release
// forward, ms, tiles → direct): 2.495 → 2.348, with GD_COMPACT_WU=bf16x3 2.376 → 2.190; fwd+bwd
// 8.845 → 8.815. Read at every forward call; anything else is an error.
// HORIZONSTREAM_GD_COMPACT_WU = bf16x3 (default) | tf32x3: the compact transform's W and U
// products for fp32 inputs (with or without GD_FUSED_PREPARE32's in-op preparation) on bf16 pairs
// with ldmatrix fragments (prep_body's kWU16, mma16x3<true>) instead of 3×TF32 from scalar loads.
// W and U differ by rounding (within the split walk's precision class: its test bounds o and
// every gradient against the fp64 recurrence); everything else is the same. Run 36 (H100, fp32,
// ms, tf32x3 → bf16x3): release forward 2.495 → 2.376 (with the direct operands 2.348 → 2.190),
// fwd+bwd 8.845 → 8.724; (8, 2048) forward 1.221 → 1.172, fwd+bwd 4.091 → 4.057. Read at every
// forward call; anything else is an error.
bool want_compact_wu16() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_COMPACT_WU", {"bf16x3", "tf32x3"}) == 0;
}
bool want_split_direct() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_SPLIT_OPERANDS", {"direct", "tiles"}) == 0;
}
// HORIZONSTREAM_GD_COMPACT_LOADS = async (default) | sync: the compact transform (fp32 inputs,
// with or without the in-op preparation) takes its k, q and g tiles by cp.async (16-byte pieces
// where K is a multiple of 4 and q, k, g are 16-byte aligned, else 4-byte ones), all three in
// flight together and through no register, then scales q and floors the gate (or turns the raw
// gate into the log decay) in place, instead of three register-staged loads in turn (16 values a
// thread held across each, beside the pair products' 32 accumulator registers, at the kernel's
// 80-register bound: ptxas spills 130–210 B a thread). Why: run 37's trace puts ~20 µs of a 52
// µs compact block in its loads and gate scan, and its L2 prefetch of the same rows (the DRAM
// round trips; removed since) moved nothing. Separate instantiations (prep_body's kAsync, with
// GD_COMPACT_WU's bf16x3, traced or not; else the staged loads), so that the staged ones
// compile as before. The same values bit for bit. Run 38 (H200, fp32, ms, sync → async):
// release forward 2.142 → 2.109, with GD_FUSED_PREPARE32 2.157 → 1.975 (fla 2.778); (8, 2048)
// 1.119 → 1.083, with the in-op preparation 1.087 → 1.013; its test passed. The default since.
// (tf32x3 W and U keep the staged loads; since run 38 the trace has async forms too.) Read at
// every call; anything else is an error.
bool want_async_loads() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_COMPACT_LOADS", {"async", "sync"}) == 0;
}
// HORIZONSTREAM_GD_OUTPUT32 = bf16x3 (default) | tf32x3: the output kernel for fp32 inputs at K = 64
// and V a multiple of 4 (gd_output_kernel16x3: its four tiles split into bf16 pairs on the way into
// shared memory, both products in bf16x3 from ldmatrix fragments) or gd_output_kernel's 3×TF32.
// O differs by rounding (the split walk's precision class; its test bounds O and every gradient
// against the fp64 recurrence, and O against tf32x3's); the final state and the saved scratch are
// the same bit for bit (nothing else reads O's products). Run 39 (H100, fp32, ms, tf32x3 →
// bf16x3): release forward 2.004 → 1.877 (fla 3.111: 1.66×), (8, 2048) 1.032 → 0.975; its test
// and the whole gated delta CUDA file passed (245). Read at every forward call whatever the
// inputs (chunked_forward, before any launch); anything else is an error.
bool want_output16x3() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_OUTPUT32", {"bf16x3", "tf32x3"}) == 0;
}

// HORIZONSTREAM_GD_OVERLAP = on (default) | off | force: where the fused output
// runs (above) and the state pass's blocks are fewer than the SMs (the release shape: 64 blocks
// on 132), the state pass is launched first, on a high-priority pool stream, and walks the
// chunks as gd_prep16 completes them (per-(chunk, head) flags, gated_delta_prep16.cuh and
// gated_delta_state16.cuh), instead of after the whole transform. Why: the walk is latency
// bound on a few SMs (0.71 ms on 64 SMs at the release shape, run 18) while the transform
// (0.77 ms) fills the GPU, so one after the other they take their sum; side by side, the
// transform keeps the SMs the walk leaves (and two of its three blocks on the walk's SMs, by
// shared memory) and the walk trails it by a chunk or two. The same
// arithmetic in the same order: the same output and final state bit for bit. The fewer-blocks
// test keeps an SM free of waiting blocks, so the transform always progresses. Never under
// CUDA_LAUNCH_BLOCKING=1, graph capture or an injected CUDA tool (run_forward_passes). Run 23
// (H100, bf16, the release shape): forward 1.719 → 1.377 ms (the transform 0.89 → 1.38 ms of
// its own time beside the walk, which trails it), fwd+bwd 7.574 → 7.460. Run 26's trace (H200,
// HORIZONSTREAM_GD_TRACE): of the transform's slowdown, the chunk-major grid and the flags
// account for 7% (its span 851 → 916 µs with the walk after it), the blocks beside a walk block
// run 29% slower and the others 13%; and the walk's flag reads, one L2 round trip per step on
// its serial path, cost it 155 µs, which the byte flags read 16 at a time took off (run 27:
// 153 → 11 µs of polling per block with the walk after the transform). Read at every forward
// call; anything else is an error.
// (two transform blocks fit beside a 2-stage fused walk block: 228 KB per SM, 1 KB reserved per block)
static_assert(gd16::smem_bytes<false, 2, false, true, true>() + 1024 + 2 * (gdprep16::Smem::kBytes + 1024) <=
                  228 * 1024,
              "two gd_prep16 blocks beside a fused walk block");
static_assert(gd16::smem_bytes<false, 2, false, true, true>() + 1024 + 2 * (gdprep16::SmemSlim::kBytes + 1024) <=
                  228 * 1024,
              "two slim gd_prep16 blocks beside a fused walk block (not three: 80.4 + 3 × 57.6 KB)");
// (HORIZONSTREAM_GD_WALK_COLUMNS=32: one beside a 32-column walk block, and not two)
static_assert(gd16::smem_bytes<false, 2, false, true, true, false, 2>() + 1024 + (gdprep16::Smem::kBytes + 1024) <=
                  228 * 1024,
              "a gd_prep16 block beside a 32-column fused walk block");
// force: also under an injected CUDA tool (for an Nsight Systems timeline of the overlap; never
// under Nsight Compute, which serialises kernels: the walk would trap).
// serial (a diagnostic, HORIZONSTREAM_GD_TRACE's companion): the overlap's transform, with its
// 1-D grid and flags, then the walk after it on the caller's stream.
enum class Overlap { kOn, kOff, kForce, kSerial };
Overlap want_overlap() {
  return static_cast<Overlap>(
      env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_OVERLAP", {"on", "off", "force", "serial"}));
}

// HORIZONSTREAM_GD_SOLVE = auto (default) | tiled | rows | mma: the UT transform's triangular solve
// with each thread's block-row outputs as a register tile (block_row_tiled, gated_delta_tiles.cuh:
// gd_prep16 2 rows × bi columns, 2 + bi shared loads per 2 bi fma; the fp32-gate kernels 1 row ×
// bi columns, 1 + bi loads per bi fma) or along a row (2 loads per fma). The same
// values bit for bit. auto: tiled everywhere. Run 26 (H200, bf16, gd_prep16 rows → tiled):
// release forward 1.362 → 1.328 ms, fwd+bwd 7.425 → 7.271; (8, 2048) 0.843 → 0.809, 3.847 →
// 3.743 (its trace: the solve was 42% of a transform block, 14.3 of 33.9 µs). Run 28 (H200,
// fp32 inputs, the compact transform rows → tiled): release forward 3.081 → 3.001 ms, fwd+bwd
// 10.394 → 10.290; (8, 2048) 1.211 → 1.173, 4.749 → 4.667.
// mma (opt-in, gd_prep16 only: bf16 inputs): the four diagonal blocks as before, the off-diagonal
// ones by doubling on the tensor cores (3xTF32 products; gdprep16::off_diagonal_mma), values
// within fp32 rounding of the others'; the other transforms take the tiled solve under mma. Read
// at every call; anything else is an error.
// HORIZONSTREAM_GD_OVERLAP32 = on (default) | off: GD_OVERLAP's walk beside the transform for
// fp32 inputs: the compact transform (gd_prep_compact_kernel, auto's for fp32) in a 1-D
// chunk-major grid setting byte flags, and the split state pass (bf16x3, GD_STATE32) launched
// first on the high-priority stream, following the flags; the output kernel after it. Where
// GD_OVERLAP is not off and would overlap (fewer walk blocks than SMs, no graph capture, …: the
// same tests). Why: the fp32 release forward is the compact transform (~1.3 ms) and the split
// pass (~1.2 ms) one after the other (runs 23–30). Residency: a split walk block takes 82.5 KB
// of shared memory at 2 copy stages with the direct operands (the default; 120.5 KB with the
// tiled ones), so two compact blocks (69 KB each) fit beside it (one with the tiled operands;
// three elsewhere). The overlap is for 2 copy stages only (with 3 or 4 and the tiled operands
// no compact block would fit; 3 stages with the direct ones are untried). The same values bit
// for bit. Run 31 (H200, fp32, ms, off → on): release forward 2.972 → 2.415 (predicted ~2.5),
// fwd+bwd 8.892 → 8.386; its test passed (the same values bit for bit as off). Read at every
// forward call; anything else is an error.
// HORIZONSTREAM_GD_FUSED_PREPARE32 = on (default) | off: chunk_gated_delta_prepared_fwd (calls
// without gradients, GD_FUSED_PREPARE) for fp32 inputs with K = 64 and an fp32 gate does the in-op
// norm and gate inside the compact transform (prep_body's kPrepared) instead of as
// gated_delta_prepare's pass before it: the same values bit for bit, one pass over q, k and g
// (3 × 145 MB read and written at the release shape) fewer. With the staged loads it was neutral
// (run 37, H200: 2.168 → 2.177 ms; the pass saved, its work moved onto the transform, the
// critical path); with the async loads it gains (run 38, H200, fp32 release forward: 2.109 →
// 1.975 ms; (8, 2048) 1.083 → 1.013): the default since. Read at every such call; anything else
// is an error.
bool want_fused_prepare32() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_FUSED_PREPARE32", {"on", "off"}) == 0;
}

bool want_overlap32() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_OVERLAP32", {"on", "off"}) == 0;
}

enum class Solve { kAuto, kTiled, kRows, kMma };
Solve want_solve() {
  return static_cast<Solve>(
      env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_SOLVE", {"auto", "tiled", "rows", "mma"}));
}
// HORIZONSTREAM_GD_PREP16_BLOCKS = 3 (default) | 4: gd_prep16's instantiation with 74 KB of shared
// memory and ≤ 168 registers (3 blocks per SM), or kSlim's 56.6 KB and ≤ 128 registers (4 blocks;
// 20–28 B of spills), which takes the mma solve (its layout parks the solve's X in Tinv's upper
// triangle): with 4, HORIZONSTREAM_GD_SOLVE must be auto or mma. Why: run 47's trace (H100) had
// the mma solve leave the transform's blocks as long as before (the solve phase 11.5 → 11.2 µs
// of 31), so a block's time is latency that 2.6 resident blocks do not hide. Read at every call;
// anything else is an error.
bool want_prep16_slim() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_PREP16_BLOCKS", {"3", "4"}) == 1;
}
// HORIZONSTREAM_GD_FLAG_FENCE = threads (default) | block: how gd_prep16 orders its scratch
// before its ready flag under the overlap: every thread's __threadfence, the barrier, thread 0's
// release (threads), or the barrier and thread 0's release alone (block: a release is
// cumulative over what the barrier ordered before it, CUTLASS's semaphore pattern). Why: the
// flag phase is 1.4–2.4 µs of a transform block beside the walk (runs 43–49's traces), against
// 0.1 without flags, and the transform sets the H200's bf16 forward. The fp32 compact transform
// keeps its fences. Read at every call; anything else is an error.
bool want_one_flag_fence() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_FLAG_FENCE", {"threads", "block"}) == 1;
}
// gd_prep16_kernel's `solve` for a choice: auto is tiled (runs 26–28)
int prep16_solve(Solve solve) {
  return solve == Solve::kRows ? gdprep16::kSolveRows : solve == Solve::kMma ? gdprep16::kSolveMma : gdprep16::kSolveTiled;
}

// HORIZONSTREAM_GD_CARVEOUT = max (default) | driver: the shared-memory carveout of the two
// overlapped kernels (prefer_carveout, chunk_plan.h). max: both prefer the SM's largest
// shared-memory configuration (228 KB on H100), so that the SMs that hold a walk block keep room
// for the two transform blocks that the static_assert above counts on. driver: the driver's
// default choice, which run 23 had. The guess was that the driver sized the walk's SMs for the
// walk alone (one transform block beside it instead of two), which would have explained the
// transform's 1.55× slowdown beside the walk; run 25 (H100) timed no difference (release
// forward 1.391 ms with max, 1.371 with driver), and run 26's trace found the SMs holding 1.8
// transform blocks beside the walk either way (of 2; 2.6 of 3 elsewhere, the gaps between
// blocks). max stays, as the guarantee the static_assert assumes. Where the kernels are not
// overlapped, both are left at the driver's choice. Read at every forward call; anything else
// is an error.
int overlap_carveout() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_CARVEOUT", {"max", "driver"}) == 0
             ? static_cast<int>(cudaSharedmemCarveoutMaxShared)
             : static_cast<int>(cudaSharedmemCarveoutDefault);
}

// HORIZONSTREAM_GD_BWD_STREAMS = auto (default) | 1 | 2: the backward's reverse state pass on a
// second stream beside the recomputed forward state pass, or after it on one stream. Neither
// pass reads the other's results; each is a serial walk over the chunks with one block per
// (sequence, head, column tile), 64 blocks at the release shape, so on one stream ~half the
// SMs idle through both. The same kernels on the same inputs either way: the gradients are bit
// for bit the same. Run 18 (H100), with gd_bwd_pre on the side stream as well: release fwd+bwd
// 8.715 → 8.260 ms (bf16), 15.848 → 13.854 (fp32); (8, 2048, 16, 64, 64) unchanged. auto = 2.
// Read at every call; anything else is an error.
bool want_bwd_two_streams() {
  return env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_BWD_STREAMS", {"auto", "1", "2"}) != 1;
}

// HORIZONSTREAM_GD_STATE16_STAGES = 2 (default) | 3 | 4: the copy stages of gd_state16_kernel,
// forward and reverse (gated_delta_state16.cuh says why more may pay). The same arithmetic in
// the same order at every value, so the same states bit for bit. Read at every launch;
// anything else is an error.
int state16_stages() {
  return 2 + env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_STATE16_STAGES", {"2", "3", "4"});
}
// HORIZONSTREAM_GD_WALK_COLUMNS = 16 (default) | 32: the value columns of one block of the fused
// bf16 forward walk (gd_state16_kernel<kW16, kOut>'s kGroups): 32 = two groups of 4 warps (256
// threads), each its own 16 columns as the 16-column block does them, sharing the stage (the
// chunk's W, kdec, qe and A tiles, copied once for both). Where V is a multiple of 32; else 16.
// Why 32 may pay: since runs 43–44 the overlapped bf16 release forward is set by the transform
// beside the walk (span 1155 µs on the H200 against 790 alone), and the walk's 64 blocks take 64
// SMs, on each of which the transform runs 1.72 blocks at 41 µs instead of 2.64 at 31: with 32
// blocks the walk takes half the SMs (one transform block beside each: 84 KB + 75 KB of shared
// memory) and copies half the bytes. Each column's arithmetic is the 16-column block's, in the
// same order: the same states and O bit for bit. Run 46 (H100, bf16 release forward): 1.200 →
// 1.806 ms, slower: the transform's span fell as expected (1156 → 1089 µs), but with 8 warps a
// block the walk's step beside it grew to 2.0–2.3 µs a chunk and the walk set the end again.
// Read at every forward call; anything else is an error.
int walk_column_groups() {
  return 1 + env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_WALK_COLUMNS", {"16", "32"});
}
template <typename F>
void with_state16_stages(F&& launch) {
  switch (state16_stages()) {
    case 3:
      launch(std::integral_constant<int, 3>{});
      break;
    case 4:
      launch(std::integral_constant<int, 4>{});
      break;
    default:
      launch(std::integral_constant<int, 2>{});
  }
}

// gd_state16_kernel<kReverse> over the plan's (sequence, head) pairs and 16-column tiles, with
// the HORIZONSTREAM_GD_STATE16_STAGES copy stages (arguments: gated_delta_state16.cuh); split:
// its bf16x3 form (fp32 and fp16 inputs, HORIZONSTREAM_GD_STATE32).
// P and Qm are bf16 (kW16) when w16, else fp32. fused: the forward pass's kOut form (o given;
// with w16, sc's bf16 qe16 and A16 and a bf16 o; with split, the fp32 qe and A and an fp32 o;
// the plan's chunk table). carveout: the kernel's preferred
// shared-memory carveout (overlap_carveout when overlapped, else the driver's choice). trace:
// HORIZONSTREAM_GD_TRACE's per-block record (gd_state16_kernel), or nullptr. groups: the column
// groups of 16 per block (walk_groups: 2 only for the fused bf16 forward walk, V a multiple of 32).
template <bool kReverse>
void launch_state16(const Plan& plan, int64_t H, int64_t V, cudaStream_t on, const void* P, const void* Qm,
                    float* X, const float* Y, const float* gamma, const float* start, float* saved, float* finish,
                    bool split = false, bool w16 = false, const void* qe_out = nullptr, const void* A_out = nullptr,
                    void* o = nullptr, const unsigned char* ready = nullptr, int ready_ld = 0,
                    int carveout = cudaSharedmemCarveoutDefault, unsigned long long* trace = nullptr,
                    bool direct = false, int groups = 1) {
  TORCH_CHECK(!direct || (split && !kReverse),
              "chunk_gated_delta: internal error: the direct operands are the split forward pass's");
  TORCH_CHECK(!(split && w16), "chunk_gated_delta: internal error: the split state pass takes fp32 W and kdec");
  const bool fused = o != nullptr;
  TORCH_CHECK(!fused || ((w16 || split) && !kReverse && qe_out != nullptr && A_out != nullptr),
              "chunk_gated_delta: internal error: the fused output needs the bf16-W or split forward pass");
  TORCH_CHECK(ready == nullptr || (!kReverse && (fused || split)),
              "chunk_gated_delta: internal error: the overlapped walk is the fused or the split forward one");
  TORCH_CHECK(groups == 1 || (groups == 2 && w16 && fused && !kReverse && V % (2 * gd16::kCols) == 0),
              "chunk_gated_delta: internal error: two column groups are the fused bf16 forward walk's, V a "
              "multiple of 32");
  const dim3 grid(static_cast<unsigned>(plan.n_seqs * H), static_cast<unsigned>(V / (gd16::kCols * groups)));
  auto launch = [&](auto stages, auto split_tag, auto w16_tag, auto out_tag, auto direct_tag, auto groups_tag) {
    constexpr int kS = decltype(stages)::value;
    constexpr bool kSplit = decltype(split_tag)::value, kW16 = decltype(w16_tag)::value;
    constexpr bool kOut = decltype(out_tag)::value && !kReverse;
    constexpr bool kDirect = decltype(direct_tag)::value && kSplit && !kReverse;
    constexpr int kG = decltype(groups_tag)::value;
    constexpr size_t bytes = gd16::smem_bytes<kReverse, kS, kSplit, kW16, kOut, kDirect, kG>();
    allow_smem(gd16::gd_state16_kernel<kReverse, kS, kSplit, kW16, kOut, kDirect, kG>, bytes);
    prefer_carveout(gd16::gd_state16_kernel<kReverse, kS, kSplit, kW16, kOut, kDirect, kG>, carveout);
    gd16::gd_state16_kernel<kReverse, kS, kSplit, kW16, kOut, kDirect, kG><<<grid, gd16::kNT * kG, bytes, on>>>(
        P, Qm, X, Y, gamma, plan.seqs.data_ptr<int64_t>(), static_cast<int>(H), static_cast<int>(V), start, saved,
        finish, qe_out, A_out, kOut ? plan.chunks.data_ptr<int64_t>() : nullptr, o, ready, ready_ld, trace);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  // (the template flags as tags: kYes / kNo; one column group, or two for the fused bf16 walk)
  constexpr std::true_type kYes{};
  constexpr std::false_type kNo{};
  constexpr std::integral_constant<int, 1> kOneGroup{};
  constexpr std::integral_constant<int, 2> kTwoGroups{};
  with_state16_stages([&](auto stages) {
    if (split && fused && direct) {
      if constexpr (!kReverse) launch(stages, kYes, kNo, kYes, kYes, kOneGroup);
    } else if (split && fused) {
      if constexpr (!kReverse) launch(stages, kYes, kNo, kYes, kNo, kOneGroup);
    } else if (split && direct) {
      if constexpr (!kReverse) launch(stages, kYes, kNo, kNo, kYes, kOneGroup);
    } else if (split) {
      launch(stages, kYes, kNo, kNo, kNo, kOneGroup);
    } else if (w16 && fused && groups == 2) {
      if constexpr (!kReverse) launch(stages, kNo, kYes, kYes, kNo, kTwoGroups);
    } else if (w16 && fused) {
      if constexpr (!kReverse) launch(stages, kNo, kYes, kYes, kNo, kOneGroup);
    } else if (w16) {
      launch(stages, kNo, kYes, kNo, kNo, kOneGroup);
    } else {
      launch(stages, kNo, kNo, kNo, kNo, kOneGroup);
    }
  });
}

// A timing-free CUDA event for a fork / join between two streams (cudaEventRecord and
// cudaStreamWaitEvent, which CUDA graph capture records as edges).
class StreamEvent {
 public:
  StreamEvent() { C10_CUDA_CHECK(cudaEventCreateWithFlags(&event_, cudaEventDisableTiming)); }
  ~StreamEvent() { cudaEventDestroy(event_); }  // the work it marks need not be done (CUDA defers)
  StreamEvent(const StreamEvent&) = delete;
  StreamEvent& operator=(const StreamEvent&) = delete;
  void record(cudaStream_t on) const { C10_CUDA_CHECK(cudaEventRecord(event_, on)); }
  void block(cudaStream_t waiter) const { C10_CUDA_CHECK(cudaStreamWaitEvent(waiter, event_, 0)); }
  // record + block without throwing: for a join on the way out of an exception
  void join_quietly(cudaStream_t from, cudaStream_t into) const noexcept {
    if (cudaEventRecord(event_, from) == cudaSuccess) cudaStreamWaitEvent(into, event_, 0);
  }

 private:
  cudaEvent_t event_ = nullptr;
};

// Joins stream `from` back into `into` when it goes out of scope, also when a launch check
// throws in between: a fork left open would invalidate a CUDA graph being captured, and the
// caller's stream could reuse memory the other stream still reads.
// join() is the checked join of the normal path.
class JoinOnExit {
 public:
  JoinOnExit(const StreamEvent& ev, cudaStream_t from, cudaStream_t into) : ev_(ev), from_(from), into_(into) {}
  ~JoinOnExit() {
    if (!joined_) ev_.join_quietly(from_, into_);
  }
  void join() {
    joined_ = true;
    ev_.record(from_);
    ev_.block(into_);
  }
  JoinOnExit(const JoinOnExit&) = delete;
  JoinOnExit& operator=(const JoinOnExit&) = delete;

 private:
  const StreamEvent& ev_;
  cudaStream_t from_, into_;
  bool joined_ = false;
};

// Whether x's data starts at a multiple of `bytes` (an undefined tensor passes).
bool aligned_to(const at::Tensor& x, int bytes) {
  return !x.defined() || reinterpret_cast<uintptr_t>(x.data_ptr()) % bytes == 0;
}

// an fp32 scratch tensor's data, or nullptr where it has no elements (not written: gd_prep16
// writes each of its fp32 outputs only where given)
float* f32_or_null(at::Tensor& x) { return x.defined() && x.numel() > 0 ? x.data_ptr<float>() : nullptr; }

// Whether gd_state16_kernel can run on these inputs (shape, the alignment of its cp.async
// sources and float2 state accesses): the given tensors 16-byte aligned (cp.async sources) or
// 8-byte aligned (state reads and writes); undefined ones pass. Any input dtype: the kernel
// reads the fp32 scratch, or W and kdec in bf16 (HORIZONSTREAM_GD_W16); bf16 inputs take its
// plain form, fp32 and fp16 its split form.
bool state16_fits(int64_t K, int64_t V, std::initializer_list<const at::Tensor*> sources,
                  std::initializer_list<const at::Tensor*> states) {
  if (K != gd16::kC || V % gd16::kCols != 0) return false;
  for (const at::Tensor* x : sources)
    if (!aligned_to(*x, 16)) return false;
  for (const at::Tensor* x : states)
    if (!aligned_to(*x, 8)) return false;
  return true;
}

// Whether the forward state pass takes gd_state16_kernel (plain for bf16 inputs, split for fp32
// and fp16 ones). for_backward: the backward's recomputation, which follows states16 (its
// caller's reading of HORIZONSTREAM_GD_BWD_STATES for bf16 inputs, of HORIZONSTREAM_GD_STATE32
// for the others) instead of HORIZONSTREAM_GD_STATE / GD_STATE32.
template <typename T>
bool use_state16(bool for_backward, bool states16, int64_t K, int64_t V, int64_t pairs, const at::Device& dev,
                 const Scratch& sc, const at::Tensor& h0, const at::Tensor& final_state) {
  // both knobs read (and checked) at every call, whatever the dtype and shape
  const int choice = env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_STATE", {"auto", "tf32", "bf16"});
  const bool split = split_states_for(pairs, dev);
  if (!state16_fits(K, V, {&sc.w, &sc.kdec, &sc.u, &sc.gamma}, {&sc.states, &final_state, &h0})) return false;
  if (for_backward) return states16;
  if constexpr (!std::is_same<T, at::BFloat16>::value) {
    return split;
  } else {
    if (choice == 1) return false;
    if (choice == 2) return true;
    return few_pairs(pairs, dev);
  }
}

// HORIZONSTREAM_GD_PREP = auto (default) | fp64 | fp32 | bf16: the UT transform by
// gd_prep_kernel (cumulative gates in fp64), by gd_prep_compact_kernel (fp32 gates, 3 blocks per
// SM; any input dtype: fp32 ones since 2026-12-14, compiled with its 3×TF32 products at 80
// registers and ~110 B of spills, as for fp16), or by gdprep16::gd_prep16_kernel (bf16 tensor
// cores; bf16 inputs with K = 64, V a multiple of 8 and 16-byte aligned rows). auto = bf16 where it applies, else
// fp32 for fp32 inputs (run 23, H100, fp32 forward ms, fp64 → fp32: the release shape 4.509 →
// 4.201, (8, 2048) 1.365 → 1.259), else fp64. Inputs a choice does not cover take gd_prep_kernel: the choice is a speed knob, every
// kernel computes the same scratch. Run 15 (H100, bf16), forward ms, fp64 / fp32 / bf16: the
// release shape (1, 35490, 16, 64, 64) 2.816 / 2.508 / 2.070; (8, 2048, 16, 64, 64) 1.214 /
// 1.092 / 0.917. Read at every call; anything else is an error.
enum class PrepKernel { kFp64, kCompact, kBf16 };

// The in-op norm and gate done inside gd_prep16 (chunk_gated_delta_prepared_fwd): then q and k
// are the raw inputs and g the raw gate (fp32 or bf16).
struct Prepared {
  const float* A_log;    // [H] fp32, or nullptr without the gate
  const float* dt_bias;  // [H·K] fp32, or nullptr
  bool l2norm, gate;
};
template <typename T>
PrepKernel choose_prep(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t K, int64_t V) {
  const int choice = env_choice("chunk_gated_delta", "HORIZONSTREAM_GD_PREP", {"auto", "fp64", "fp32", "bf16"});
  if (choice == 2) return PrepKernel::kCompact;
  if ((choice == 0 || choice == 3) && std::is_same<T, at::BFloat16>::value && K == gdprep16::kC && V % 8 == 0 &&
      aligned_to(q, 16) && aligned_to(k, 16) && aligned_to(v, 16))
    return PrepKernel::kBf16;
  if (choice == 0 && std::is_same<T, float>::value) return PrepKernel::kCompact;
  return PrepKernel::kFp64;
}

// fused_o (the forward op; HORIZONSTREAM_GD_FUSED_OUTPUT=on for bf16 inputs, GD_FUSED_OUTPUT32=on
// for fp32 ones): where the fused output applies, the state pass writes O into *fused_o and this
// returns true (the caller then launches no output kernel); otherwise, and without fused_o, false.
template <typename T>
bool run_forward_passes(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                        const at::Tensor& g, const at::Tensor& beta, double scale, const Plan& plan,
                        const Shapes& s, const at::Tensor& h0, at::Tensor& final_state,
                        Scratch& sc, bool for_backward, bool states16 = false,
                        const std::function<void()>& after_prep = {}, const Prepared* prepared = nullptr,
                        bool reverse16_fits = true, at::Tensor* fused_o = nullptr, bool saving = false) {
  // reverse16_fits: the backward's reverse pass can take gd_state16_kernel (its own tensors'
  // alignment), which bf16 W and kdec need: no other kernel reads them
  // saving (with for_backward; chunk_gated_delta_fwd_saving): the forward op's passes (its state
  // pass, fused output and overlap, by its knobs; states16 unused), writing as well every fp32
  // tensor the backward reads (Scratch), with sc.rows chunk rows. fused_o as for the forward op.
  TORCH_CHECK(!saving || for_backward, "chunk_gated_delta: internal error: saving is a for_backward forward");
  constexpr bool kP = kPreciseFor<T>;
  const bool bf16_wk_wanted = want_bf16_wk();
  const bool fused_wanted = fused_o != nullptr && want_fused_output();
  const auto stream = c10::cuda::getCurrentCUDAStream();
  const auto fo = q.options().dtype(at::kFloat);
  const int64_t C = plan.n_chunks, H = s.H, K = s.K, V = s.V;
  const int64_t R = saving ? std::max(C, sc.rows) : C;  // chunk rows of the fp32 scratch
  sc.u = at::empty({R, H, kC, V}, fo);
  sc.gamma = at::empty({R, H, K}, fo);
  if (for_backward) {
    sc.M = at::empty({R, H, kC, kC}, fo);
    sc.Tinv = at::empty({R, H, kC, kC}, fo);
    sc.ke = at::empty({R, H, kC, K}, fo);
  }
  // (W, kdec, qe, A and the saved states are allocated below, in one precision or, saving with
  // the fused walk, in both: undefined here,
  // they pass use_state16's alignment test, as the allocator's blocks would)
  const PrepKernel which = choose_prep<T>(q, k, v, K, V);
  const bool use16 =
      use_state16<T>(for_backward && !saving, states16, K, V, plan.n_seqs * H, q.device(), sc, h0, final_state);
  // W and kdec in bf16 (HORIZONSTREAM_GD_W16, or the fused output): the bf16 transform writes
  // them so, and every state pass that reads them is the plain bf16 one; else fp32
  const bool bf16_wk_fits =
      std::is_same<T, at::BFloat16>::value && which == PrepKernel::kBf16 && use16 && reverse16_fits;
  const bool fused = bf16_wk_fits && fused_wanted && (!for_backward || saving);
  // the fused walk's column groups per block (HORIZONSTREAM_GD_WALK_COLUMNS, read at every call)
  const int groups_wanted = walk_column_groups();
  const int walk_groups = fused && V % (2 * gd16::kCols) == 0 ? groups_wanted : 1;
  const int64_t walk_blocks = plan.n_seqs * H * (V / (gd16::kCols * walk_groups));
  // the split walk's fused output (fp32 inputs, HORIZONSTREAM_GD_FUSED_OUTPUT32): qe and A stay
  // fp32 (the walk reads them from L2), no saved states unless saving
  const bool fused32_wanted = fused_o != nullptr && want_fused_output32();
  const bool split_direct_wanted = want_split_direct();
  const bool compact_wu16 = want_compact_wu16() && std::is_same<T, float>::value;
  // (HORIZONSTREAM_GD_COMPACT_LOADS: the compact transform's cp.async loads of fp32 inputs, in
  // 16-byte pieces where the rows are whole and aligned)
  // (separate instantiations, with bf16x3 W and U, so that the staged ones compile as before: a
  // runtime branch in prep_body raised their spills by ~25%)
  const bool async_loads = want_async_loads() && std::is_same<T, float>::value && compact_wu16;
  const bool rows16 = K % 4 == 0 && aligned_to(q, 16) && aligned_to(k, 16) && aligned_to(g, 16);
  const bool fused32 = std::is_same<T, float>::value && use16 && fused32_wanted && (!for_backward || saving);
  const auto bo = q.options().dtype(at::kBFloat16);
  if (bf16_wk_fits && (bf16_wk_wanted || fused)) {
    sc.w16 = at::empty({C, H, kC, K}, bo);
    sc.kdec16 = at::empty({C, H, kC, K}, bo);
    sc.w = at::empty({saving ? R : 0, H, kC, K}, fo);  // (saving: fp32 too, for the backward)
    sc.kdec = at::empty({saving ? R : 0, H, kC, K}, fo);
  } else {
    sc.w = at::empty({R, H, kC, K}, fo);
    sc.kdec = at::empty({R, H, kC, K}, fo);
  }
  // the fused output: qe and A in bf16, no saved states (only gd_output_kernel read them);
  // saving: the fp32 ones too, and the states, for the backward
  if (fused) {
    sc.qe16 = at::empty({C, H, kC, K}, bo);
    sc.A16 = at::empty({C, H, kC, kC}, bo);
    sc.qe = at::empty({saving ? R : 0, H, kC, K}, fo);  // (saving: fp32 too, and the states)
    sc.A = at::empty({saving ? R : 0, H, kC, kC}, fo);
    sc.states = at::empty({saving ? R : 0, H, K, V}, fo);
  } else {
    sc.qe = at::empty({R, H, kC, K}, fo);
    sc.A = at::empty({R, H, kC, kC}, fo);
    sc.states = at::empty({fused32 && !saving ? 0 : R, H, K, V}, fo);
  }
  // HORIZONSTREAM_GD_TRACE=<file> (a diagnostic; README, horizonstream_kernels/gd_trace.py): where
  // the bf16 transform and the bf16 forward state pass run, or for fp32 inputs the compact
  // transform (K = 64, not the in-op preparation's form) and the split one (not the backward's
  // recomputation),
  // each block of both records its SM, its start and end on the global ns timer and its phases
  // (the kernels' `trace`), and the forward writes them to <file> after a synchronisation: a
  // header of 5 int64 (0x48534754, the transform's blocks, the walk's blocks, 1 if overlapped,
  // the SM clock in kHz), then the transform's [C·H][9] and the walk's [blocks][4] records, int64.
  // (under graph capture neither the trace, which is copied to the host at the end of the call,
  // nor the overlap, below)
  auto capturing = [&] {
    cudaStreamCaptureStatus capture = cudaStreamCaptureStatusNone;
    C10_CUDA_CHECK(cudaStreamIsCapturing(stream.stream(), &capture));
    return capture != cudaStreamCaptureStatusNone;
  };
  const char* trace_path = std::getenv("HORIZONSTREAM_GD_TRACE");
  // (fp32 inputs: the compact transform at K = 64 without the in-op preparation, and the split
  // walk)
  const bool traced_kernels =
      (std::is_same<T, at::BFloat16>::value && which == PrepKernel::kBf16) ||
      (std::is_same<T, float>::value && which == PrepKernel::kCompact && K == kC && prepared == nullptr);
  const bool tracing = trace_path != nullptr && *trace_path != '\0' && traced_kernels && use16 &&
                       (!for_backward || saving) && !capturing();
  at::Tensor prep_trace, walk_trace;
  if (tracing) {
    prep_trace = at::zeros({C * H, 9}, q.options().dtype(at::kLong));
    walk_trace = at::zeros({walk_blocks, gd16::kWalkTraceWidth}, q.options().dtype(at::kLong));
  }
  auto trace_ptr = [](at::Tensor& x) {
    return x.defined() ? reinterpret_cast<unsigned long long*>(x.data_ptr<int64_t>()) : nullptr;
  };
  auto write_trace = [&](bool overlapped) {
    if (!tracing) return;
    const at::Tensor pt = prep_trace.cpu(), wt = walk_trace.cpu();  // (the caller's stream: the walk joined it)
    int khz = 0;
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&khz, cudaDevAttrClockRate, q.device().index()));
    std::FILE* f = std::fopen(trace_path, "wb");
    TORCH_CHECK(f != nullptr, "chunk_gated_delta: HORIZONSTREAM_GD_TRACE: cannot write '", trace_path, "'");
    const int64_t header[5] = {0x48534754, pt.size(0), wt.size(0), overlapped ? 1 : 0, khz};
    bool ok = std::fwrite(header, sizeof(int64_t), 5, f) == 5;
    ok = ok && std::fwrite(pt.data_ptr<int64_t>(), sizeof(int64_t), pt.numel(), f) == static_cast<size_t>(pt.numel());
    ok = ok && std::fwrite(wt.data_ptr<int64_t>(), sizeof(int64_t), wt.numel(), f) == static_cast<size_t>(wt.numel());
    ok = std::fclose(f) == 0 && ok;
    TORCH_CHECK(ok, "chunk_gated_delta: HORIZONSTREAM_GD_TRACE: writing '", trace_path, "' failed");
  };
  // the forward state pass (gd_state16_kernel), on `on`, waiting on the transform's flags when
  // given (the overlapped walk)
  auto launch_state16_forward = [&](cudaStream_t on, const unsigned char* ready, int ready_ld, int carveout) {
    using gd16::E;
    auto bf16_ptr = [](at::Tensor& x) { return reinterpret_cast<E*>(x.data_ptr<at::BFloat16>()); };
    launch_state16<false>(plan, H, V, on, sc.bf16_wk() ? sc.w16.data_ptr() : sc.w.data_ptr(),
                          sc.bf16_wk() ? sc.kdec16.data_ptr() : sc.kdec.data_ptr(), sc.u.data_ptr<float>(), nullptr,
                          sc.gamma.data_ptr<float>(), h0.defined() ? h0.data_ptr<float>() : nullptr,
                          (fused || fused32) && !saving ? nullptr : sc.states.data_ptr<float>(),
                          final_state.data_ptr<float>(), !std::is_same<T, at::BFloat16>::value, sc.bf16_wk(),
                          fused ? static_cast<const void*>(bf16_ptr(sc.qe16)) : fused32 ? sc.qe.data_ptr() : nullptr,
                          fused ? static_cast<const void*>(bf16_ptr(sc.A16)) : fused32 ? sc.A.data_ptr() : nullptr,
                          fused || fused32 ? fused_o->data_ptr() : nullptr, ready, ready_ld, carveout,
                          trace_ptr(walk_trace), split_direct_wanted && !std::is_same<T, at::BFloat16>::value,
                          walk_groups);
  };
  // the solve's knobs (read before anything launches, as the others below)
  const Solve solve = want_solve();
  const bool slim16 = want_prep16_slim();
  const bool one_fence16 = want_one_flag_fence();
  TORCH_CHECK(!slim16 || solve == Solve::kAuto || solve == Solve::kMma,
              "chunk_gated_delta: HORIZONSTREAM_GD_PREP16_BLOCKS=4 takes the mma solve; HORIZONSTREAM_GD_SOLVE "
              "must be auto or mma with it");
  const size_t prep16_smem = slim16 ? gdprep16::SmemSlim::kBytes : gdprep16::Smem::kBytes;
  // f(kernel, gate): gd_prep16's instantiation for these inputs (the fp32 log decay, or with
  // `prepared` the raw bf16 or fp32 gate) and its gate pointer (bf16 inputs only)
  auto with_prep16 = [&](auto&& f) {
    using gdprep16::E;
    auto pick = [&](auto slim) {
      constexpr bool kSlim = decltype(slim)::value;
      if (prepared == nullptr) {
        f(gdprep16::gd_prep16_kernel<float, false, kSlim>, g.data_ptr<float>());
      } else if (g.scalar_type() == at::kBFloat16) {
        f(gdprep16::gd_prep16_kernel<E, true, kSlim>, reinterpret_cast<const E*>(g.data_ptr<at::BFloat16>()));
      } else {
        f(gdprep16::gd_prep16_kernel<float, true, kSlim>, g.data_ptr<float>());
      }
    };
    if (slim16) {
      pick(std::true_type{});
    } else {
      pick(std::false_type{});
    }
  };
  // HORIZONSTREAM_GD_OVERLAP: the state pass first, on a high-priority side stream, waiting on
  // per-(chunk, head) flags that the transform sets; blocks fewer than the SMs (see want_overlap)
  // Not where the two kernels might not run at the same time: CUDA_LAUNCH_BLOCKING (the host
  // would wait for the walk), graph capture (a graph's branches need not run concurrently), an
  // injected CUDA tool (CUDA_INJECTION64_PATH, set by the Nsight profilers: Nsight Compute
  // serialises kernels; Nsight Systems is skipped with it), or a pool stream that is the caller's
  // own (the pool hands its streams out in turn). A walk that never gets its flags traps, and the
  // CUDA context is lost; a serialising tool without that variable (compute-sanitizer, cuda-gdb
  // stepping) would do that too (README: turn the knob off there).
  // serial (a diagnostic): the overlap's transform (1-D grid, flags) with the walk after it on
  // the caller's stream, so the grid order and the flags are timed without the concurrency
  const Overlap overlap_choice = fused_o != nullptr ? want_overlap() : Overlap::kOff;
  // the knobs read (and checked) here, before anything is launched: an error between the
  // overlapped walk's launch and the transform's would leave the walk waiting on flags that
  // never come (it traps, and the CUDA context is lost)
  // (solve, slim16, prep16_smem: read with the knobs above, before with_prep16)
  const int carveout_wanted = overlap_carveout();
  const bool serial = overlap_choice == Overlap::kSerial;
  // the split walk beside the compact transform (fp32 inputs, HORIZONSTREAM_GD_OVERLAP32)
  const bool overlap32_wanted = want_overlap32();
  // (fp32 inputs only, and 2 copy stages: with the tiled operands only then does a compact block
  // fit beside a split walk block, the static_asserts above)
  const bool split_overlap = overlap32_wanted && std::is_same<T, float>::value && use16 &&
                             which == PrepKernel::kCompact && !sc.bf16_wk() && state16_stages() == 2;
  bool overlap = overlap_choice != Overlap::kOff && (fused || split_overlap) && C > 0 &&
                 walk_blocks < sm_count(q.device().index()) && after_prep == nullptr;
  if (overlap && !serial) {
    const char* blocking = std::getenv("CUDA_LAUNCH_BLOCKING");
    const char* injected = std::getenv("CUDA_INJECTION64_PATH");
    overlap = (blocking == nullptr || std::strcmp(blocking, "1") != 0) &&
              (injected == nullptr || *injected == 0 || overlap_choice == Overlap::kForce) && !capturing();
  }
  // f(kernel): the compact transform's instantiation for this call (the flags when overlapped;
  // the in-op preparation with `prepared`, fp32 inputs only)
  auto with_compact = [&](auto&& f) {
    if constexpr (std::is_same<T, float>::value) {
      // b as std::true_type / std::false_type to g
      auto as_tag = [](bool b, auto&& g) {
        if (b) {
          g(std::true_type{});
        } else {
          g(std::false_type{});
        }
      };
      // (async_loads implies compact_wu16: the async instantiations have bf16x3 W and U; the
      // in-op preparation's are untraced, `tracing` being false there; GD_COMPACT_WU as without
      // the in-op preparation, so that the two are the same bit for bit)
      as_tag(overlap, [&](auto flags_tag) {
        constexpr bool kF = decltype(flags_tag)::value;
        if (prepared != nullptr) {
          if (async_loads) {
            f(gd_prep_compact_kernel<T, kP, kF, true, false, true, true>);
          } else if (compact_wu16) {
            f(gd_prep_compact_kernel<T, kP, kF, true, false, true>);
          } else {
            f(gd_prep_compact_kernel<T, kP, kF, true, false, false>);
          }
          return;
        }
        as_tag(tracing, [&](auto trace_tag) {
          constexpr bool kTr = decltype(trace_tag)::value;
          if (async_loads) {
            f(gd_prep_compact_kernel<T, kP, kF, false, kTr, true, true>);
          } else if (compact_wu16) {
            f(gd_prep_compact_kernel<T, kP, kF, false, kTr, true>);
          } else {
            f(gd_prep_compact_kernel<T, kP, kF, false, kTr, false>);
          }
        });
      });
      return;
    }
    f(gd_prep_compact_kernel<T, kP>);  // (not overlapped: split_overlap is for fp32 only)
  };
  // internal checks, here: nothing may throw between the overlapped walk's launch and the
  // transform's (the walk would wait on flags that never come)
  TORCH_CHECK(C == 0 || prepared == nullptr || which == PrepKernel::kBf16 ||
                  (which == PrepKernel::kCompact && std::is_same<T, float>::value && K == kC),
              "chunk_gated_delta: internal error: raw inputs given to a transform without the in-op preparation");
  // every one of qe, kdec, W and A has a destination (gd_prep16 writes each where given)
  TORCH_CHECK(C == 0 || which != PrepKernel::kBf16 ||
                  ((f32_or_null(sc.qe) != nullptr || sc.qe16.defined()) &&
                   (f32_or_null(sc.kdec) != nullptr || sc.kdec16.defined()) &&
                   (f32_or_null(sc.w) != nullptr || sc.w16.defined()) &&
                   (f32_or_null(sc.A) != nullptr || sc.A16.defined())),
              "chunk_gated_delta: internal error: a transform output without a destination");
  at::Tensor ready;  // the transform's flags, [H][ready_ld] bytes (gd_prep16_kernel)
  const int ready_ld = static_cast<int>((C + 15) / 16 * 16);
  int carveout = cudaSharedmemCarveoutDefault;  // of the walk and the transform (overlap_carveout)
  std::optional<c10::cuda::CUDAStream> side;
  std::optional<StreamEvent> fork, walked;  // (created only when overlapped)
  std::optional<JoinOnExit> join;
  if (overlap && !serial) {
    side.emplace(c10::cuda::getStreamFromPool(true, q.device().index()));
    if (side->stream() == stream.stream()) side.emplace(c10::cuda::getStreamFromPool(true, q.device().index()));
    overlap = side->stream() != stream.stream();
  }
  if (overlap) {
    // everything that can throw before the transform's launch is done before the walk's (a walk
    // waiting on a transform that never comes would trap)
    // (serial: the driver's carveout, as the walk after the 2-D transform has, so that the
    // diagnostic differs from `off` only by the grid and the flags)
    carveout = serial ? static_cast<int>(cudaSharedmemCarveoutDefault) : carveout_wanted;
    if constexpr (std::is_same<T, at::BFloat16>::value)
      with_prep16([&](auto kernel, const auto*) {
        allow_smem(kernel, prep16_smem);
        prefer_carveout(kernel, carveout);
      });
    if (which == PrepKernel::kCompact)
      with_compact([&](auto kernel) {
        allow_smem(kernel, kPrepSmemCompact);
        prefer_carveout(kernel, carveout);
      });
    ready = at::zeros({H, ready_ld}, q.options().dtype(at::kByte));
    TORCH_CHECK(aligned_to(ready, 16), "chunk_gated_delta: internal error: the flags must be 16-byte aligned");
    if (!serial) {
      fork.emplace();
      walked.emplace();
      fork->record(stream);
      fork->block(*side);
      join.emplace(*walked, side->stream(), stream.stream());
      launch_state16_forward(side->stream(), ready.data_ptr<uint8_t>(), ready_ld, carveout);
    }
  }
  if (C > 0) {
    auto launch_prep = [&](auto kernel, size_t bytes) {
      allow_smem(kernel, bytes);
      // (overlapped: a 1-D grid in chunk-major order, see prep_body's `ready`)
      const dim3 grid = overlap ? dim3(static_cast<unsigned>(C * H)) : dim3(C, H);
      kernel<<<grid, kThreads, bytes, stream>>>(
          q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<float>(),
          beta.data_ptr<float>(), plan.chunks.data_ptr<int64_t>(), H, K, V, static_cast<float>(scale),
          sc.qe.data_ptr<float>(), sc.kdec.data_ptr<float>(), sc.w.data_ptr<float>(),
          sc.u.data_ptr<float>(), sc.A.data_ptr<float>(), sc.gamma.data_ptr<float>(),
          for_backward ? sc.M.data_ptr<float>() : nullptr,
          for_backward ? sc.Tinv.data_ptr<float>() : nullptr,
          for_backward ? sc.ke.data_ptr<float>() : nullptr, solve != Solve::kRows,
          overlap ? ready.data_ptr<uint8_t>() : nullptr, ready_ld, prepared ? prepared->A_log : nullptr,
          prepared ? prepared->dt_bias : nullptr, prepared != nullptr && prepared->l2norm,
          prepared != nullptr && prepared->gate, trace_ptr(prep_trace), rows16);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if constexpr (std::is_same<T, at::BFloat16>::value) {
      if (which == PrepKernel::kBf16) {
        using gdprep16::E;
        // g is contiguous (kernel_inputs; the prepared op's raw gate likewise), so its rows of
        // 64 are 128- or 256-byte aligned
        const int solve16 = prep16_solve(solve);  // (the slim kernel takes mma whatever this says)
        auto launch16 = [&](auto kernel, const auto* gate_in) {
          allow_smem(kernel, prep16_smem);
          prefer_carveout(kernel, carveout);
          // (overlapped: a 1-D grid in chunk-major order, see gd_prep16_kernel's `ready`)
          const dim3 grid = overlap ? dim3(static_cast<unsigned>(C * H)) : dim3(C, H);
          kernel<<<grid, gdprep16::kNT, prep16_smem, stream>>>(
              reinterpret_cast<const E*>(q.data_ptr<T>()), reinterpret_cast<const E*>(k.data_ptr<T>()),
              reinterpret_cast<const E*>(v.data_ptr<T>()), gate_in, beta.data_ptr<float>(),
              plan.chunks.data_ptr<int64_t>(), static_cast<int>(H), static_cast<int>(V), static_cast<float>(scale),
              f32_or_null(sc.qe), f32_or_null(sc.kdec), f32_or_null(sc.w), sc.u.data_ptr<float>(),
              f32_or_null(sc.A), sc.gamma.data_ptr<float>(), for_backward ? sc.M.data_ptr<float>() : nullptr,
              for_backward ? sc.Tinv.data_ptr<float>() : nullptr, for_backward ? sc.ke.data_ptr<float>() : nullptr,
              prepared ? prepared->A_log : nullptr, prepared ? prepared->dt_bias : nullptr,
              prepared != nullptr && prepared->l2norm, prepared != nullptr && prepared->gate,
              sc.bf16_wk() ? reinterpret_cast<E*>(sc.w16.data_ptr<at::BFloat16>()) : nullptr,
              sc.bf16_wk() ? reinterpret_cast<E*>(sc.kdec16.data_ptr<at::BFloat16>()) : nullptr,
              sc.fused_output() ? reinterpret_cast<E*>(sc.qe16.data_ptr<at::BFloat16>()) : nullptr,
              sc.fused_output() ? reinterpret_cast<E*>(sc.A16.data_ptr<at::BFloat16>()) : nullptr,
              overlap ? ready.data_ptr<uint8_t>() : nullptr, ready_ld, trace_ptr(prep_trace), solve16,
              one_fence16);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        };
        with_prep16(launch16);
      }
    }
    if (which == PrepKernel::kCompact) {
      with_compact([&](auto kernel) { launch_prep(kernel, kPrepSmemCompact); });
    } else if (which == PrepKernel::kFp64) {
      launch_prep(gd_prep_kernel<T, kP>, kPrepSmem);
    }
  }
  if (after_prep) after_prep();  // the backward forks its second stream here (chunked_backward)
  if (overlap) {
    if (serial) {
      launch_state16_forward(stream.stream(), ready.data_ptr<uint8_t>(), ready_ld, carveout);  // (every flag set)
    } else {
      join->join();  // the caller's stream waits for the walk
    }
    write_trace(!serial);
    return fused || fused32;  // (the split walk without its fused output: the output kernel follows)
  }
  if (use16) {
    launch_state16_forward(stream.stream(), nullptr, 0, carveout);
    write_trace(false);
    return fused || fused32;
  }
  TORCH_CHECK(!sc.bf16_wk(), "chunk_gated_delta: internal error: bf16 W and kdec for the TF32 state pass");
  by_state_cols(plan.n_seqs * H, q.device(), [&](auto cols) {
    constexpr int kVW = decltype(cols)::value;
    const dim3 grid_s(plan.n_seqs * H, (V + kVW - 1) / kVW);
    const StateLayout lay = choose_state_layout(K, false, grid_s.x * grid_s.y, q.device());
    allow_smem(gd_state_kernel<false, kP, kVW>, lay.bytes);
    gd_state_kernel<false, kP, kVW><<<grid_s, kThreads, lay.bytes, stream>>>(
        sc.w.data_ptr<float>(), sc.kdec.data_ptr<float>(), sc.u.data_ptr<float>(), nullptr,
        sc.gamma.data_ptr<float>(), plan.seqs.data_ptr<int64_t>(), H, K, V, lay.stages,
        h0.defined() ? h0.data_ptr<float>() : nullptr, sc.states.data_ptr<float>(),
        final_state.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return false;
}

// The chunked forward on kernel-ready inputs (q, k, v contiguous; g and β contiguous fp32, or
// with `prepared` the raw q, k and gate of chunk_gated_delta_prepared_fwd): the plan, the
// passes of run_forward_passes, then the output kernel. keep (chunk_gated_delta_fwd_saving):
// the forward that also writes the backward's fp32 scratch into *keep, with keep->rows chunk
// rows (saved_chunk_rows; left unallocated where no pass runs).
template <typename T>
std::tuple<at::Tensor, at::Tensor> chunked_forward(const char* op, const Shapes& s, const at::Tensor& q,
                                                   const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
                                                   const at::Tensor& beta, double scale,
                                                   const std::optional<at::Tensor>& h0_,
                                                   const std::optional<at::Tensor>& cu, const Prepared* prepared,
                                                   Scratch* keep = nullptr) {
  const Plan plan = make_plan(op, s.B, s.T, cu, q.device(), kC);
  TORCH_CHECK(keep == nullptr || plan.n_chunks <= keep->rows, op, ": internal error: ", plan.n_chunks,
              " chunks over the bound ", keep ? keep->rows : 0);
  const at::Tensor h0 = state_or_zeros(op, "initial_state", h0_, plan.n_seqs, s, q);
  at::Tensor final_state = at::empty({plan.n_seqs, s.H, s.K, s.V}, q.options().dtype(at::kFloat));
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  // (read before any launch and on every call, whatever the inputs: a bad value raises)
  [[maybe_unused]] const bool output16x3 = want_output16x3();
  if (plan.n_seqs * s.H == 0) return {o, final_state};
  Scratch local;
  Scratch& sc = keep != nullptr ? *keep : local;
  const bool saving = keep != nullptr;
  const bool o_written = run_forward_passes<T>(q, k, v, g, beta, scale, plan, s, h0, final_state, sc, saving, false,
                                               {}, prepared, true, &o, saving);
  if (plan.n_chunks > 0 && !o_written) {
    const dim3 grid(plan.n_chunks, s.H, (s.V + kC - 1) / kC);
    bool split16x3 = false;  // (HORIZONSTREAM_GD_OUTPUT32: fp32 inputs only)
    if constexpr (std::is_same<T, float>::value) {
      split16x3 = s.K == kC && s.V % 4 == 0 && output16x3;
      if (split16x3) {
        allow_smem(gd_output_kernel16x3<T>, kOutput16x3Smem);
        gd_output_kernel16x3<T><<<grid, kThreads, kOutput16x3Smem, c10::cuda::getCurrentCUDAStream()>>>(
            sc.qe.data_ptr<float>(), sc.A.data_ptr<float>(), sc.u.data_ptr<float>(), sc.states.data_ptr<float>(),
            plan.chunks.data_ptr<int64_t>(), s.H, s.V, o.data_ptr<T>());
      }
    }
    if (!split16x3) {
      gd_output_kernel<T, kPreciseFor<T>><<<grid, kThreads, kPairSmem, c10::cuda::getCurrentCUDAStream()>>>(
          sc.qe.data_ptr<float>(), sc.A.data_ptr<float>(), sc.u.data_ptr<float>(), sc.states.data_ptr<float>(),
          plan.chunks.data_ptr<int64_t>(), s.H, s.K, s.V, o.data_ptr<T>());
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {o, final_state};
}

std::tuple<at::Tensor, at::Tensor> chunk_gated_delta_fwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    const at::Tensor& beta_, double scale, const std::optional<at::Tensor>& h0_,
    const std::optional<at::Tensor>& cu) {
  constexpr const char* op = "chunk_gated_delta_fwd";
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  const c10::cuda::CUDAGuard guard(q_.device());
  const Inputs in = kernel_inputs(q_, k_, v_, g_, beta_);
  std::tuple<at::Tensor, at::Tensor> out;
  dispatch(in.q.scalar_type(), [&](auto tag) {
    out = chunked_forward<decltype(tag)>(op, s, in.q, in.k, in.v, in.g, in.beta, scale, h0_, cu, nullptr);
  });
  return out;
}

// chunk_gated_delta_fwd of gated_delta_prepare's outputs (the in-op L2 norm of q and k, the
// A_log / dt_bias gate), with that preparation done inside gd_prep16 where it runs (bf16 q, k,
// v with K = 64, V a multiple of 8, 16-byte aligned rows, a bf16 or fp32 gate, the bf16 transform
// chosen): then q̂, k̂ and the decay never go through global memory, which saves
// gated_delta_prepare's pass (0.25 of the 2.03 ms release forward, run 18). The in-kernel
// arithmetic is that kernel's, operation for operation, so the results are bit for bit the two
// ops' (as long as both files are compiled with the same nvcc flags: setup.py gives every .cu
// --use_fast_math, under which expf is __expf in both). Elsewhere it is those two ops. Forward
// only (no autograd: chunk_gated_delta takes it for calls that need no gradient, when
// HORIZONSTREAM_GD_FUSED_PREPARE=on, the default).
std::tuple<at::Tensor, at::Tensor> chunk_gated_delta_prepared_fwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    const at::Tensor& beta_, const std::optional<at::Tensor>& A_log_, const std::optional<at::Tensor>& dt_bias_,
    double scale, const std::optional<at::Tensor>& h0_, const std::optional<at::Tensor>& cu, bool l2norm,
    bool gate) {
  constexpr const char* op = "chunk_gated_delta_prepared_fwd";
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  const bool has_A = A_log_.has_value() && A_log_->defined();
  const bool has_dt = dt_bias_.has_value() && dt_bias_->defined();
  TORCH_CHECK(!gate || has_A, op, ": the gate needs A_log");
  TORCH_CHECK(!has_dt || has_A, op, ": dt_bias needs A_log");
  const c10::cuda::CUDAGuard guard(q_.device());
  const at::Tensor q = q_.contiguous(), k = k_.contiguous(), v = v_.contiguous(), g = g_.contiguous();
  const auto gt = g.scalar_type();
  const bool fused = q.scalar_type() == at::kBFloat16 && (gt == at::kBFloat16 || gt == at::kFloat) &&
                     aligned_to(g, 16) && choose_prep<at::BFloat16>(q, k, v, s.K, s.V) == PrepKernel::kBf16;
  // fp32 inputs (HORIZONSTREAM_GD_FUSED_PREPARE32): inside the compact transform, K = 64, an fp32
  // gate (the raw one, or the log decay without the gate)
  const bool fused32 = want_fused_prepare32() && q.scalar_type() == at::kFloat && gt == at::kFloat && s.K == kC &&
                       choose_prep<float>(q, k, v, s.K, s.V) == PrepKernel::kCompact;
  if (!fused && !fused32) {
    static const auto prepare =
        c10::Dispatcher::singleton()
            .findSchemaOrThrow("horizonstream::gated_delta_prepare", "")
            .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor>(
                const at::Tensor&, const at::Tensor&, const at::Tensor&, const std::optional<at::Tensor>&,
                const std::optional<at::Tensor>&, bool, bool)>();
    const auto [qn, kn, g_eff] = prepare.call(q, k, g, A_log_, dt_bias_, l2norm, gate);
    return chunk_gated_delta_fwd_cuda(l2norm ? qn : q, l2norm ? kn : k, v, gate ? g_eff : g, beta_, scale, h0_, cu);
  }
  at::Tensor A_log, dt_bias;
  if (gate) {
    TORCH_CHECK(A_log_->numel() == s.H && A_log_->device() == q.device(), op, ": A_log must be [H] on ", q.device());
    A_log = A_log_->to(at::kFloat).contiguous();
    if (has_dt) {
      TORCH_CHECK(dt_bias_->numel() == s.H * s.K && dt_bias_->device() == q.device(), op,
                  ": dt_bias must be [H·K] on ", q.device());
      dt_bias = dt_bias_->to(at::kFloat).contiguous();
    }
  }
  const Prepared prepared{gate ? A_log.data_ptr<float>() : nullptr,
                          gate && has_dt ? dt_bias.data_ptr<float>() : nullptr, l2norm, gate};
  if (fused32)
    return chunked_forward<float>(op, s, q, k, v, g, beta_.to(at::kFloat).contiguous(), scale, h0_, cu, &prepared);
  return chunked_forward<at::BFloat16>(op, s, q, k, v, g, beta_.to(at::kFloat).contiguous(), scale, h0_, cu,
                                       &prepared);
}

// HORIZONSTREAM_GD_SAVE_SCRATCH (gated_delta.py; default on): a CUDA chunk_gated_delta call that
// needs gradients runs chunk_gated_delta_fwd_saving, which returns beside O and the final state
// the fp32 scratch that the backward reads, and the backward (chunk_gated_delta_bwd_saved) starts
// from it instead of recomputing the UT transform and the forward walk. Why: at the release
// shape the recomputation is the transform (~0.95 ms) and a walk (~0.72 ms) that shares the GPU
// with the reverse pass (run 25's profile, H100, bf16): the backward's whole critical path
// before its reverse pass. The forward then writes M, Tinv, ke, the fp32 qe, kdec, w, A, the
// entering states and new_v as well (the fused walk writes the last two as it goes): nine fp32
// tensors of C·H·64·64 and γ, 1.31 GB at the release shape (555 chunks: 9 × 145.5 MB and γ),
// held until the backward. Runs 29–30 (H200, same process, fwd+bwd ms, recomputing → saving): bf16
// release 7.260 → 6.842, (8, 2048) 3.756 → 3.126; fp32 release 10.376 → 8.982, (8, 2048)
// 4.716 → 3.807.
// The scratch, in this order, [rows, H, ·]: qe, kdec, w [·][64][K]; new_v [·][64][V]; A [·][64][64];
// γ [·][K]; the entering states [·][K][V]; M, Tinv [·][64][64]; ke [·][64][K].
constexpr int kSavedCount = 10;
constexpr const char* kSavedNames[kSavedCount] = {"qe", "kdec", "w", "new_v", "A", "gamma", "states", "M", "Tinv", "ke"};

// the Scratch fields of the saved list, in its order
std::array<at::Tensor*, kSavedCount> saved_fields(Scratch& sc) {
  return {&sc.qe, &sc.kdec, &sc.w, &sc.u, &sc.A, &sc.gamma, &sc.states, &sc.M, &sc.Tinv, &sc.ke};
}

// The scratch's chunk rows: the plan's chunks without cu_seqlens (B·⌈T/64⌉); with them the bound
// ⌊(T_total + 63·N) / 64⌋ ≥ Σ ⌈len_i / 64⌉ (a function of the shapes alone, as the op's fake
// kernel must be: gated_delta.py; the rows past the plan's chunks are never read).
int64_t saved_chunk_rows(const Shapes& s, const std::optional<at::Tensor>& cu) {
  if (!cu.has_value() || !cu->defined()) return s.B * ((s.T + kC - 1) / kC);
  return (s.B * s.T + (kC - 1) * (cu->numel() - 1)) / kC;
}

std::vector<int64_t> saved_shape(int i, int64_t rows, const Shapes& s) {
  switch (i) {
    case 3: return {rows, s.H, kC, s.V};
    case 4: case 7: case 8: return {rows, s.H, kC, kC};
    case 5: return {rows, s.H, s.K};
    case 6: return {rows, s.H, s.K, s.V};
    default: return {rows, s.H, kC, s.K};
  }
}

// The saved list of a saving forward's scratch (allocated where no pass ran: no sequence or
// head, nothing to save but the shapes).
std::vector<at::Tensor> saved_list(Scratch& sc, int64_t rows, const Shapes& s, const at::TensorOptions& fo) {
  const std::array<at::Tensor*, kSavedCount> fields = saved_fields(sc);
  std::vector<at::Tensor> out;
  for (int i = 0; i < kSavedCount; ++i) {
    const std::vector<int64_t> shape = saved_shape(i, rows, s);
    if (!fields[i]->defined()) *fields[i] = at::empty(shape, fo);
    TORCH_CHECK(fields[i]->sizes() == at::IntArrayRef(shape) && fields[i]->scalar_type() == at::kFloat,
                "chunk_gated_delta_fwd_saving: internal error: ", kSavedNames[i], " has shape ", fields[i]->sizes(),
                ", not ", at::IntArrayRef(shape));
    out.push_back(*fields[i]);
  }
  return out;
}

// chunk_gated_delta_fwd, and the scratch for chunk_gated_delta_bwd_saved (above). The passes
// are the forward op's, by its knobs (the state pass, the fused output and the overlap where
// they apply), so O and the final state are chunk_gated_delta_fwd's bit for bit; the backward
// reads the states of that state pass (not those of HORIZONSTREAM_GD_BWD_STATES's choice, which
// then picks only its reverse pass: the recomputing backward's auto makes the same choice).
std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>> chunk_gated_delta_fwd_saving_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    const at::Tensor& beta_, double scale, const std::optional<at::Tensor>& h0_,
    const std::optional<at::Tensor>& cu) {
  constexpr const char* op = "chunk_gated_delta_fwd_saving";
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  const c10::cuda::CUDAGuard guard(q_.device());
  const Inputs in = kernel_inputs(q_, k_, v_, g_, beta_);
  Scratch sc;
  sc.rows = saved_chunk_rows(s, cu);
  std::tuple<at::Tensor, at::Tensor> out;
  dispatch(in.q.scalar_type(), [&](auto tag) {
    out = chunked_forward<decltype(tag)>(op, s, in.q, in.k, in.v, in.g, in.beta, scale, h0_, cu, nullptr, &sc);
  });
  return {std::get<0>(out), std::get<1>(out), saved_list(sc, sc.rows, s, in.q.options().dtype(at::kFloat))};
}

// what check_saved found: shape, dtype, device, contiguity, alignment
std::string describe(const at::Tensor& x) {
  std::ostringstream out;
  out << x.sizes() << " " << x.scalar_type() << " on " << x.device() << (x.is_contiguous() ? ", contiguous" : ", not contiguous")
      << (aligned_to(x, 16) ? ", 16-byte aligned" : ", not 16-byte aligned");
  return out.str();
}

// The saved list as chunk_gated_delta_fwd_saving returns it (a caller may hand anything to the
// op): each tensor fp32, contiguous, 16-byte aligned (the state passes' cp.async) on the inputs'
// device, of its shape.
void check_saved(const char* op, const std::vector<at::Tensor>& saved, int64_t rows, const Shapes& s,
                 const at::Device& dev) {
  TORCH_CHECK(static_cast<int>(saved.size()) == kSavedCount, op, ": saved must be the ", kSavedCount,
              " tensors that chunk_gated_delta_fwd_saving returns, got ", saved.size());
  for (int i = 0; i < kSavedCount; ++i) {
    const at::Tensor& x = saved[i];
    const std::vector<int64_t> shape = saved_shape(i, rows, s);
    TORCH_CHECK(x.defined() && x.scalar_type() == at::kFloat && x.device() == dev && x.is_contiguous() &&
                    x.sizes() == at::IntArrayRef(shape) && aligned_to(x, 16),
                op, ": saved[", i, "] (", kSavedNames[i], ") must be a contiguous, 16-byte aligned fp32 tensor of shape ",
                at::IntArrayRef(shape), " on ", dev, " (as chunk_gated_delta_fwd_saving returns it), got ",
                x.defined() ? describe(x) : std::string("an undefined tensor"));
  }
}

using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

// The chunked backward, for chunk_gated_delta_bwd and gated_delta_bwd (`op` names errors).
Grads chunked_backward(const char* op, const at::Tensor& q_, const at::Tensor& k_,
                       const at::Tensor& v_, const at::Tensor& g_, const at::Tensor& beta_,
                       const at::Tensor& do_, const std::optional<at::Tensor>& dht_, double scale,
                       const std::optional<at::Tensor>& h0_, const std::optional<at::Tensor>& cu,
                       const std::vector<at::Tensor>* saved = nullptr) {
  // saved: chunk_gated_delta_fwd_saving's scratch (chunk_gated_delta_bwd_saved), read instead of
  // recomputing the transform and the forward walk
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  TORCH_CHECK(do_.sizes() == v_.sizes(), op, ": do must have the shape of v");
  TORCH_CHECK(do_.device() == q_.device(), op, ": do must be on ", q_.device());
  const c10::cuda::CUDAGuard guard(q_.device());
  const Inputs in = kernel_inputs(q_, k_, v_, g_, beta_);
  const at::Tensor &q = in.q, &k = in.k, &v = in.v, &g = in.g, &beta = in.beta;
  const at::Tensor dout = do_.to(v.scalar_type()).contiguous();
  const BwdStates16 bwd_states_wanted = want_bwd_states16();  // read (and checked) once, for every dtype and shape
  const Plan plan = make_plan(op, s.B, s.T, cu, q.device(), kC);
  if (saved != nullptr) check_saved(op, *saved, saved_chunk_rows(s, cu), s, q.device());
  const bool bwd_states16 = bwd_states16_for(bwd_states_wanted, plan.n_seqs * s.H, q.device());
  const bool split_states = split_states_for(plan.n_seqs * s.H, q.device());  // fp32 / fp16 inputs
  const bool two_streams = want_bwd_two_streams();  // likewise
  const at::Tensor h0 = state_or_zeros(op, "initial_state", h0_, plan.n_seqs, s, q);
  const at::Tensor dht = state_or_zeros(op, "dht", dht_, plan.n_seqs, s, q);
  const auto fo = q.options().dtype(at::kFloat);
  // Every token belongs to exactly one chunk and every row of a chunk is written.
  at::Tensor dq = at::empty_like(q), dk = at::empty_like(k), dv = at::empty_like(v);
  at::Tensor dg = at::empty({s.B, s.T, s.H, s.K}, fo);
  at::Tensor dbeta = at::empty({s.B, s.T, s.H}, fo);
  at::Tensor dh0 = at::empty({plan.n_seqs, s.H, s.K, s.V}, fo);
  if (plan.n_seqs * s.H > 0) {
    dispatch(q.scalar_type(), [&](auto tag) {
      using T = decltype(tag);
      constexpr bool kP = kPreciseFor<T>;
      const auto stream = c10::cuda::getCurrentCUDAStream();
      const int64_t C = plan.n_chunks, H = s.H, K = s.K, V = s.V;
      const int n_vt = static_cast<int>((V + kC - 1) / kC);
      // the state passes on gd_state16_kernel: plain for bf16 inputs, split for the others
      constexpr bool kSplitStates = !std::is_same<T, at::BFloat16>::value;
      const bool states16 = kSplitStates ? split_states : bwd_states16;
      Scratch sc;
      if (saved != nullptr) {
        const std::array<at::Tensor*, kSavedCount> fields = saved_fields(sc);
        for (int i = 0; i < kSavedCount; ++i) *fields[i] = (*saved)[i];
      }
      at::Tensor final_state = at::empty({plan.n_seqs, H, K, V}, fo);
      at::Tensor G = at::empty({C, H, kC, V}, fo), Cq = at::empty({C, H, K, V}, fo);
      at::Tensor dstates = at::empty({C, H, K, V}, fo);
      // whether the reverse pass's own tensors let it take gd_state16_kernel (the scratch it
      // reads is allocated later, aligned)
      const bool reverse16_fits = state16_fits(K, V, {&G, &Cq}, {&dstates, &dht, &dh0});
      // G, Cq (gd_bwd_pre_kernel) and the reverse state pass read the UT transform's scratch
      // but not the recomputed forward states, so the reverse pass can run on `on` beside the
      // forward state pass.
      auto bwd_pre = [&](cudaStream_t on) {
        if (C > 0) {
          gd_bwd_pre_kernel<T, kP><<<dim3(C, H, n_vt), kThreads, kPairSmem, on>>>(
              dout.data_ptr<T>(), sc.A.data_ptr<float>(), sc.qe.data_ptr<float>(),
              plan.chunks.data_ptr<int64_t>(), H, K, V, G.data_ptr<float>(), Cq.data_ptr<float>());
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        }
      };
      auto reverse_pass = [&](cudaStream_t on) {
        // the reverse pass on bf16 tensor cores (HORIZONSTREAM_GD_BWD_STATES; GD_STATE32)
        if (states16 && state16_fits(K, V, {&sc.kdec, &sc.w, &G, &Cq, &sc.gamma}, {&dstates, &dht, &dh0})) {
          launch_state16<true>(plan, H, V, on, sc.bf16_wk() ? sc.kdec16.data_ptr() : sc.kdec.data_ptr(),
                               sc.bf16_wk() ? sc.w16.data_ptr() : sc.w.data_ptr(), G.data_ptr<float>(),
                               Cq.data_ptr<float>(), sc.gamma.data_ptr<float>(),
                               dht.defined() ? dht.data_ptr<float>() : nullptr, dstates.data_ptr<float>(),
                               dh0.data_ptr<float>(), kSplitStates, sc.bf16_wk());
        } else {
          TORCH_CHECK(!sc.bf16_wk(), "chunk_gated_delta: internal error: bf16 W and kdec for the TF32 reverse pass");
          by_state_cols(plan.n_seqs * H, q.device(), [&](auto cols) {
            constexpr int kVW = decltype(cols)::value;
            const int n_sv = static_cast<int>((V + kVW - 1) / kVW);
            const StateLayout lay = choose_state_layout(K, true, plan.n_seqs * H * n_sv, q.device());
            allow_smem(gd_state_kernel<true, kP, kVW>, lay.bytes);
            gd_state_kernel<true, kP, kVW><<<dim3(plan.n_seqs * H, n_sv), kThreads, lay.bytes, on>>>(
                sc.kdec.data_ptr<float>(), sc.w.data_ptr<float>(), G.data_ptr<float>(), Cq.data_ptr<float>(),
                sc.gamma.data_ptr<float>(), plan.seqs.data_ptr<int64_t>(), H, K, V, lay.stages,
                dht.defined() ? dht.data_ptr<float>() : nullptr, dstates.data_ptr<float>(),
                dh0.data_ptr<float>());
            C10_CUDA_KERNEL_LAUNCH_CHECK();
          });
        }
      };
      if (saved != nullptr) {
        // (the transform and the forward walk ran in the forward: only the reverse pass is serial)
        bwd_pre(stream.stream());
        reverse_pass(stream.stream());
      } else if (two_streams) {
        // Fork after the UT transform and gd_bwd_pre, both on the whole GPU on the caller's
        // stream: then the two serial passes, each a few blocks per (sequence, head), start
        // together, the forward one on the caller's stream and the reverse one on a pool
        // stream, which the caller's stream then waits for. (Run 18 had gd_bwd_pre on the side
        // stream too, squeezed onto the SMs the forward pass left: 0.46 ms of its own became
        // ~0.7 ms ahead of the reverse pass.) Every tensor the side stream touches is
        // allocated before the fork and freed after the join, on the caller's stream, so the
        // caching allocator cannot hand their memory to later work before the side stream is
        // done with it.
        const c10::cuda::CUDAStream side = c10::cuda::getStreamFromPool(false, q.device().index());
        const StreamEvent fork, reversed;
        run_forward_passes<T>(q, k, v, g, beta, scale, plan, s, h0, final_state, sc, true, states16, [&] {
          bwd_pre(stream.stream());
          fork.record(stream);
        }, nullptr, reverse16_fits);
        fork.block(side);
        JoinOnExit join(reversed, side.stream(), stream.stream());
        reverse_pass(side.stream());
        join.join();
      } else {
        run_forward_passes<T>(q, k, v, g, beta, scale, plan, s, h0, final_state, sc, true, states16, {}, nullptr,
                              reverse16_fits);
        bwd_pre(stream.stream());
        reverse_pass(stream.stream());
      }
      if (C > 0) {
        allow_smem(gd_grad_kernel<T, kP>, kGradSmem);
        gd_grad_kernel<T, kP><<<dim3(C, H), kThreads, kGradSmem, stream>>>(
            q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<float>(),
            beta.data_ptr<float>(), dout.data_ptr<T>(), plan.chunks.data_ptr<int64_t>(), H, K, V,
            static_cast<float>(scale), sc.A.data_ptr<float>(), sc.M.data_ptr<float>(),
            sc.Tinv.data_ptr<float>(), sc.ke.data_ptr<float>(), sc.u.data_ptr<float>(),
            G.data_ptr<float>(), sc.states.data_ptr<float>(), dstates.data_ptr<float>(),
            dq.data_ptr<T>(), dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<float>(),
            dbeta.data_ptr<float>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      }
    });
  }
  const at::ScalarType state_type = h0_.has_value() && h0_->defined() ? h0_->scalar_type() : at::kFloat;
  return {dq, dk, dv, dg.to(g_.scalar_type()), dbeta.to(beta_.scalar_type()), dh0.to(state_type)};
}

Grads chunk_gated_delta_bwd_cuda(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                 const at::Tensor& g, const at::Tensor& beta, const at::Tensor& dout,
                                 const std::optional<at::Tensor>& dht, double scale,
                                 const std::optional<at::Tensor>& h0,
                                 const std::optional<at::Tensor>& cu) {
  return chunked_backward("chunk_gated_delta_bwd", q, k, v, g, beta, dout, dht, scale, h0, cu);
}

Grads chunk_gated_delta_bwd_saved_cuda(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                       const at::Tensor& g, const at::Tensor& beta, const at::Tensor& dout,
                                       const std::optional<at::Tensor>& dht, double scale,
                                       const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu,
                                       at::TensorList saved) {
  const std::vector<at::Tensor> list(saved.begin(), saved.end());
  return chunked_backward("chunk_gated_delta_bwd_saved", q, k, v, g, beta, dout, dht, scale, h0, cu, &list);
}

// The token recurrence's backward on CUDA is the chunked one: the same function of the same
// inputs, so the same gradients, at the chunk form's parallelism (a token-serial backward
// would be far slower on a GPU).
Grads gated_delta_bwd_cuda(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                           const at::Tensor& g, const at::Tensor& beta, const at::Tensor& dout,
                           const std::optional<at::Tensor>& dht, double scale,
                           const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  return chunked_backward("gated_delta_bwd", q, k, v, g, beta, dout, dht, scale, h0, cu);
}

// g and beta arrive as fp32 (converted by the caller); state_in may be nullptr (zeros) or
// alias state_out (the in-place step).
template <typename T>
void launch_recurrent(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& g, const at::Tensor& beta, const int64_t* bounds,
                      int64_t uniform_len, int64_t N, const Shapes& s, double scale,
                      const float* state_in, float* state_out, at::Tensor& o) {
  if (N * s.H == 0) return;
  const dim3 grid(N * s.H, (s.V + kRecCols - 1) / kRecCols);
  const dim3 block(kRecCols, kRecGroups);
  auto launch = [&](auto kernel) {
    kernel<<<grid, block, 0, c10::cuda::getCurrentCUDAStream()>>>(
        q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<float>(),
        beta.data_ptr<float>(), bounds, uniform_len, s.H, s.K, s.V, static_cast<float>(scale),
        state_in, state_out, o.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  if (s.K <= 8 * kRecGroups) {
    launch(gd_recurrent_kernel<T, 8>);
  } else if (s.K <= 16 * kRecGroups) {
    launch(gd_recurrent_kernel<T, 16>);
  } else {
    static_assert(kMaxDim == 32 * kRecGroups, "the largest instantiation must cover K ≤ 256");
    launch(gd_recurrent_kernel<T, 32>);
  }
}

std::tuple<at::Tensor, at::Tensor> gated_delta_fwd_cuda(
    const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_, const at::Tensor& g_,
    const at::Tensor& beta_, double scale, const std::optional<at::Tensor>& h0_,
    const std::optional<at::Tensor>& cu) {
  constexpr const char* op = "gated_delta_fwd";
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  const c10::cuda::CUDAGuard guard(q_.device());
  const Inputs in = kernel_inputs(q_, k_, v_, g_, beta_);
  const at::Tensor &q = in.q, &k = in.k, &v = in.v, &g = in.g, &beta = in.beta;
  const Plan plan = make_plan(op, s.B, s.T, cu, q.device(), kC);
  const at::Tensor h0 = state_or_zeros(op, "initial_state", h0_, plan.n_seqs, s, q);
  at::Tensor final_state = at::empty({plan.n_seqs, s.H, s.K, s.V}, q.options().dtype(at::kFloat));
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  dispatch(q.scalar_type(), [&](auto tag) {
    launch_recurrent<decltype(tag)>(q, k, v, g, beta, plan.bounds.data_ptr<int64_t>(), 0,
                                    plan.n_seqs, s, scale,
                                    h0.defined() ? h0.data_ptr<float>() : nullptr,
                                    final_state.data_ptr<float>(), o);
  });
  return {o, final_state};
}

// One streaming step, in place: sequence b is tokens [b·T, (b + 1)·T) of the batch, so the
// bounds are computed in the kernel and the call is one launch (plus dtype conversions of g
// and β when they are not fp32).
at::Tensor gated_delta_step_cuda(const at::Tensor& q_, const at::Tensor& k_, const at::Tensor& v_,
                                 const at::Tensor& g_, const at::Tensor& beta_, at::Tensor& state,
                                 double scale) {
  constexpr const char* op = "gated_delta_step_";
  const Shapes s = check_inputs(op, q_, k_, v_, g_, beta_);
  TORCH_CHECK(state.scalar_type() == at::kFloat && state.is_contiguous() && state.dim() == 4 &&
                  state.size(0) == s.B && state.size(1) == s.H && state.size(2) == s.K &&
                  state.size(3) == s.V,
              op, ": state must be a contiguous fp32 [B, H, K, V] tensor");
  TORCH_CHECK(state.device() == q_.device(), op, ": state must be on ", q_.device());
  const c10::cuda::CUDAGuard guard(q_.device());
  const Inputs in = kernel_inputs(q_, k_, v_, g_, beta_);
  const at::Tensor &q = in.q, &k = in.k, &v = in.v, &g = in.g, &beta = in.beta;
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, v.options());
  dispatch(q.scalar_type(), [&](auto tag) {
    launch_recurrent<decltype(tag)>(q, k, v, g, beta, nullptr, s.T, s.B, s, scale,
                                    state.data_ptr<float>(), state.data_ptr<float>(), o);
  });
  return o;
}

}  // namespace
}  // namespace horizonstream::cuda::gd

TORCH_LIBRARY_IMPL(horizonstream, CUDA, m) {
  m.impl("chunk_gated_delta_fwd", &horizonstream::cuda::gd::chunk_gated_delta_fwd_cuda);
  m.impl("chunk_gated_delta_prepared_fwd", &horizonstream::cuda::gd::chunk_gated_delta_prepared_fwd_cuda);
  m.impl("chunk_gated_delta_bwd", &horizonstream::cuda::gd::chunk_gated_delta_bwd_cuda);
  m.impl("chunk_gated_delta_fwd_saving", &horizonstream::cuda::gd::chunk_gated_delta_fwd_saving_cuda);
  m.impl("chunk_gated_delta_bwd_saved", &horizonstream::cuda::gd::chunk_gated_delta_bwd_saved_cuda);
  m.impl("gated_delta_fwd", &horizonstream::cuda::gd::gated_delta_fwd_cuda);
  m.impl("gated_delta_bwd", &horizonstream::cuda::gd::gated_delta_bwd_cuda);
  m.impl("gated_delta_step_", &horizonstream::cuda::gd::gated_delta_step_cuda);
}
