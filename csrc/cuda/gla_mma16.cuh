// chunk_gla for bf16 inputs on bf16 tensor cores (mma.sync m16n8k16, fp32 accumulate): the
// two chunk kernels of gla.cu's forward rewritten around 16-bit shared tiles (the default
// for bf16 inputs whose head dims are multiples of 8 and whose pointers are 16-byte
// aligned; HORIZONSTREAM_GLA_BF16=tf32 keeps the TF32 kernels), and the chunk gradient
// kernel of the backward for K, V ≤ 64 (the default; HORIZONSTREAM_GLA_BWD16=tf32 keeps the
// TF32 one; see its section below). The backward's state passes are on the TF32 kernels by default, or
// on chunk_outer16_split_kernel / chunk_walk16_split_kernel (HORIZONSTREAM_GLA_BWD_STATES=
// split16 / walk16; chunk_gla_bwd_cuda).
// Included by gla.cu, and by gated_delta_prep16.cuh for its tile helpers (only its templates
// and inline device functions, so both translation units may include it).
//
// Why a second set of kernels: the first H100 timings put the TF32 forward at 0.36× fla at
// (8, 2048, 16, 64, 64). Those kernels convert every tile to fp32 in shared memory (17 KB
// per 64×64 tile, element-wise staging), scan the gates in fp64, and feed TF32 m16n8k8
// (half the bf16 rate) from scalar shared loads. Here:
// - tiles arrive by 16-byte cp.async in their own dtype (bf16 rows of 72 elements: the
//   16-byte shift per row keeps every ldmatrix phase on 32 distinct banks);
// - the cumulative gate is fp32 and relative to the chunk start, scanned by 4 warps of 16
//   rows with 2 channels per lane;
// - the gated operands q ⊙ e^b and k ⊙ e^{b_L − b} / k ⊙ e^{−b} are rounded to bf16 once
//   (bf16 has fp32's exponent range, so e^{±60} cannot overflow them; fp16 would, which is
//   why fp16 inputs keep the TF32 kernels), as are the intra-chunk scores A and the
//   states S_c entering each chunk (written in bf16 by the state scan);
// - fragments come by ldmatrix (transposed where the product wants the other major).
//
// Chunks whose cumulative gate leaves [−60, 60] (flagged by chunk_outer16_kernel, as in
// gla.cu) take the exact pairwise form of A inside the chunk, with e^{b_i − b_j} formed in
// fp32 from the un-gated q and k.
//
// Block: 4 warps; warp w owns rows 16w…16w+15 of every 64×64 product.
#pragma once

#include <cuda_bf16.h>

#include <cstddef>
#include <cstdint>
#include <type_traits>

#include "cuda/mma16.cuh"

namespace horizonstream::cuda::gla16 {

using namespace horizonstream::cuda::mma16;
using E = __nv_bfloat16;

constexpr int kC = 64;          // tokens per chunk (gla.cu's kChunk)
constexpr int kW = 64;          // K and V tile edge
constexpr int kNT = 128;        // threads per block
constexpr int kNT8 = 256;       // threads of the 8-warp gradient kernel (chunk_grad16w_kernel)
constexpr int kLd = kW + 8;     // bf16 row stride of a shared tile
constexpr int kLdB = kW + 4;    // fp32 row stride of the cumulative-gate tile (272 B rows)
constexpr int kTileE = kC * kLd;
constexpr int kTileB = kC * kLdB;
constexpr float kMaxFactorExp = 60.f;
constexpr float kGateFloor = -200.f;  // exp(-200) is 0 in fp32: clamping loses nothing

// Row stride of the staged gate tile in elements of G: rows of 64 + one 16-byte shift.
template <typename G>
constexpr int kLdG = kW + 16 / static_cast<int>(sizeof(G));

__device__ __forceinline__ float clamp_gate(float g) { return g < kGateFloor ? kGateFloor : g; }  // NaN passes

__device__ __forceinline__ float2 load_pair(const E* p) {
  return unpack2<E>(*reinterpret_cast<const uint32_t*>(p));
}
__device__ __forceinline__ float2 load_pair(const float* p) { return *reinterpret_cast<const float2*>(p); }
__device__ __forceinline__ float to_float_e(E x) { return __bfloat162float(x); }
__device__ __forceinline__ void store_pair(E* p, float x, float y) {
  *reinterpret_cast<uint32_t*>(p) = pack2<E>(x, y);
}

// cp.async of rows [0, rows) and columns [0, cols) of a 64×64 tile of a row-major source
// (row stride ld elements) into shared rows of ldd elements; the rest is zero-filled (a
// product must see zeros there, not stale shared memory, which may hold NaN). cols is a
// multiple of 16 / sizeof(X) (checked on the host), so a 16-byte piece is all in or all out.
// kThreads: the block's threads (kNT, or kNT8 for the 8-warp gradient kernel).
template <typename X, int kThreads = kNT>
__device__ __forceinline__ void stage_tile16(X* dst, int ldd, const X* src, int64_t ld, int rows, int cols) {
  constexpr int kPer = 16 / static_cast<int>(sizeof(X));
  constexpr int kPieces = kC * (kW / kPer);
  static_assert(kPieces % kThreads == 0, "every thread copies the same number of pieces");
#pragma unroll
  for (int it = 0; it < kPieces / kThreads; ++it) {
    const int idx = it * kThreads + static_cast<int>(threadIdx.x);
    const int r = idx / (kW / kPer), c = (idx % (kW / kPer)) * kPer;
    const bool ok = r < rows && c < cols;
    cp_async16(dst + r * ldd + c, ok ? src + r * ld + c : src, ok);
  }
}

// First half of the gate scan: warp w walks rows 16w…16w+15 of its lane's two channels,
// writing the running sums (relative to the segment start) into sb, and the segment totals
// into tot[w][·]. The caller synchronises, then adds segment_offset() while it transforms
// the rows (one pass over them instead of two).
template <typename G>
__device__ __forceinline__ void scan_segments(const G* sg, float* sb, float* tot) {
  const int warp = static_cast<int>(threadIdx.x) / 32, c = 2 * (static_cast<int>(threadIdx.x) % 32);
  float a0 = 0.f, a1 = 0.f;
#pragma unroll
  for (int i = 0; i < 16; ++i) {
    const int r = 16 * warp + i;
    const float2 gg = load_pair(sg + r * kLdG<G> + c);
    a0 += clamp_gate(gg.x);
    a1 += clamp_gate(gg.y);
    *reinterpret_cast<float2*>(sb + r * kLdB + c) = make_float2(a0, a1);
  }
  *reinterpret_cast<float2*>(tot + warp * kW + c) = make_float2(a0, a1);
}

// The gate of the older of two cp.async groups scanned while the other group's tiles land:
// waits for the gate, scan_segments, then waits for the rest; both visible after the barriers.
template <typename G>
__device__ __forceinline__ void scan_while_tiles_land(const G* sg, float* sb, float* tot) {
  cp_async_wait<1>();
  __syncthreads();
  scan_segments(sg, sb, tot);
  cp_async_wait<0>();
  __syncthreads();
}

// Σ of the totals of the segments above `seg` (seg = 4: the chunk's total b_L) for this
// lane's two channels.
__device__ __forceinline__ float2 segment_offset(const float* tot, int seg) {
  const int c = 2 * (static_cast<int>(threadIdx.x) % 32);
  float2 o = make_float2(0.f, 0.f);
  for (int s = 0; s < seg; ++s) {
    o.x += tot[s * kW + c];
    o.y += tot[s * kW + c + 1];
  }
  return o;
}

// acc[nt] += A[16w + ·][0..64) · (B_hi + B_lo)[8nt + ·][0..64)ᵀ over the n-tile pairs
// np ≤ np_last, A and B row-major [·][k]; kSplit false: B_hi alone (b_lo unused). A causal
// product passes np_last = w (columns past the warp's last row are masked later anyway), a
// full one 3.
template <bool kSplit>
__device__ __forceinline__ void mma_abt(float (&acc)[8][4], const E* a, const E* b_hi, const E* b_lo,
                                        int np_last) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
  const int a_row = 16 * warp + (lane & 15), a_col = (lane >> 4) << 3;
  const int b_row = (lane & 7) + ((lane >> 4) << 3), b_col = ((lane >> 3) & 1) << 3;
#pragma unroll
  for (int ks = 0; ks < kW / 16; ++ks) {
    uint32_t af[4];
    ldsm_x4(af, a + a_row * kLd + ks * 16 + a_col);
#pragma unroll
    for (int np = 0; np < 4; ++np) {
      if (np > np_last) break;
      uint32_t bh[4], bl[4];
      ldsm_x4(bh, b_hi + (np * 16 + b_row) * kLd + ks * 16 + b_col);
      if constexpr (kSplit) {
        ldsm_x4(bl, b_lo + (np * 16 + b_row) * kLd + ks * 16 + b_col);
        mma<E>(acc[2 * np], af, bl[0], bl[1]);  // small terms first
        mma<E>(acc[2 * np + 1], af, bl[2], bl[3]);
      }
      mma<E>(acc[2 * np], af, bh[0], bh[1]);
      mma<E>(acc[2 * np + 1], af, bh[2], bh[3]);
    }
  }
}

// acc[nt] += op(A)[16w + ·][0..64) · (B_hi + B_lo)[0..64)[8nt + ·], B row-major [k][n] (read
// transposed by ldmatrix); op(A) = A (row-major [m][k], kTransA false) or Aᵀ (A stored
// [k][m], e.g. ΔS = k̂ᵀ v over the chunk's tokens); b_lo = nullptr: B_hi alone. Only the
// k-steps ks_first … ks_last (of 16) are taken: a causal operand leaves the others 0.
template <bool kTransA>
__device__ __forceinline__ void mma_ab(float (&acc)[8][4], const E* a, const E* b_hi, const E* b_lo,
                                       int ks_first, int ks_last) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
  const int a_row = 16 * warp + (lane & 15), a_col = (lane >> 4) << 3;
  // Aᵀ: matrices (m 0–7, k 0–7), (m 8–15, k 0–7), (m 0–7, k 8–15), (m 8–15, k 8–15), each an
  // 8×8 block of the [k][m] storage read transposed
  const int at_k = (lane & 7) + ((lane >> 4) << 3), at_m = 16 * warp + (((lane >> 3) & 1) << 3);
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;
#pragma unroll
  for (int ks = 0; ks < kW / 16; ++ks) {
    if (ks < ks_first || ks > ks_last) continue;
    uint32_t af[4];
    if (kTransA) {
      ldsm_x4_trans(af, a + (ks * 16 + at_k) * kLd + at_m);
    } else {
      ldsm_x4(af, a + a_row * kLd + ks * 16 + a_col);
    }
#pragma unroll
    for (int np = 0; np < 4; ++np) {
      uint32_t bh[4], bl[4];
      ldsm_x4_trans(bh, b_hi + (ks * 16 + b_row) * kLd + np * 16 + b_col);
      if (b_lo != nullptr) ldsm_x4_trans(bl, b_lo + (ks * 16 + b_row) * kLd + np * 16 + b_col);
      if (b_lo != nullptr) {
        mma<E>(acc[2 * np], af, bl[0], bl[1]);
        mma<E>(acc[2 * np + 1], af, bl[2], bl[3]);
      }
      mma<E>(acc[2 * np], af, bh[0], bh[1]);
      mma<E>(acc[2 * np + 1], af, bh[2], bh[3]);
    }
  }
}

// acc[nt] += P · B[0..64)[8nt + ·] for P = this warp's 16 × 64 fp32 C fragments (rounded to
// bf16: the C layout of two n-tiles is the A layout of one k-step) and B row-major [k][n];
// k-steps past the warp's last row are skipped (P is causal: zero there).
__device__ __forceinline__ void mma_pb_causal(float (&acc)[8][4], const float (&p)[8][4], const E* b) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;
#pragma unroll
  for (int kk = 0; kk < 4; ++kk) {
    if (kk > warp) break;
    const uint32_t af[4] = {pack2<E>(p[2 * kk][0], p[2 * kk][1]), pack2<E>(p[2 * kk][2], p[2 * kk][3]),
                            pack2<E>(p[2 * kk + 1][0], p[2 * kk + 1][1]),
                            pack2<E>(p[2 * kk + 1][2], p[2 * kk + 1][3])};
#pragma unroll
    for (int np = 0; np < 4; ++np) {
      uint32_t bf[4];
      ldsm_x4_trans(bf, b + (kk * 16 + b_row) * kLd + np * 16 + b_col);
      mma<E>(acc[2 * np], af, bf[0], bf[1]);
      mma<E>(acc[2 * np + 1], af, bf[2], bf[3]);
    }
  }
}

__device__ __forceinline__ void zero(float (&acc)[8][4]) {
#pragma unroll
  for (int i = 0; i < 8; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) acc[i][j] = 0.f;
}

// Element (row, col) of C fragment acc[nt][j] of this lane, rows relative to the tile.
__device__ __forceinline__ int frag_row(int j) {
  return 16 * (static_cast<int>(threadIdx.x) / 32) + (static_cast<int>(threadIdx.x) % 32) / 4 + 8 * (j >> 1);
}
__device__ __forceinline__ int frag_col(int nt, int j) {
  return 8 * nt + 2 * (static_cast<int>(threadIdx.x) % 4) + (j & 1);
}

// acc[nt][j] += scale Σ_c q_ic k_jc e^{b_ic − b_jc} for the causal elements (j ≤ i) of this
// lane's C fragments of a 64×64 score tile, from the raw q, k (bf16) and the cumulative gate
// b (fp32) of one chunk: the exact form where the factorised one could overflow (e^{b_i} and
// e^{−b_j} apart); the exponent is formed in fp32 (≤ 0 for non-positive gates).
// kNt n-tiles of this lane, element (nt, j) at (row_of(j), col_of(nt, j)): the 4-warp layout
// (pairwise_scores below) or a quadrant of the 8-warp gradient kernel.
template <int kNt, typename RowOf, typename ColOf>
__device__ __forceinline__ void pairwise_scores_at(float (&acc)[kNt][4], const E* sq, const E* sk, const float* sb,
                                                   float scale, RowOf row_of, ColOf col_of) {
#pragma unroll
  for (int nt = 0; nt < kNt; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int row = row_of(j), col = col_of(nt, j);
      if (col > row) continue;
      float s = 0.f;
#pragma unroll 1
      for (int ch = 0; ch < kW; ch += 2) {
        const float2 qq = load_pair(sq + row * kLd + ch), kk = load_pair(sk + col * kLd + ch);
        const float2 bi = *reinterpret_cast<const float2*>(sb + row * kLdB + ch);
        const float2 bj = *reinterpret_cast<const float2*>(sb + col * kLdB + ch);
        s += qq.x * kk.x * __expf(bi.x - bj.x) + qq.y * kk.y * __expf(bi.y - bj.y);
      }
      acc[nt][j] += scale * s;
    }
}

__device__ __forceinline__ void pairwise_scores(float (&acc)[8][4], const E* sq, const E* sk, const float* sb,
                                                float scale) {
  pairwise_scores_at(acc, sq, sk, sb, scale, [](int j) { return frag_row(j); },
                     [](int nt, int j) { return frag_col(nt, j); });
}

// Chunk table row (as gla.cu's): sequence, first token (row of the B·T axis), length, index.
__device__ __forceinline__ void chunk_span(const int64_t* chunks, int64_t c, int64_t& t0, int& len) {
  t0 = chunks[c * 4 + 1];
  len = static_cast<int>(chunks[c * 4 + 2]);
}

// The lane's C fragments of the 64×64 tile at rows k0…, columns v0… of a row-major K×V fp32
// matrix (a state or its gradient): loaded (zero outside K × V) or stored (fp32, or rounded to
// E). V is even: a fragment's pair is all in or all out.
__device__ __forceinline__ void load_tile_frags(float (&acc)[8][4], const float* __restrict__ src, int k0, int v0,
                                                int K, int V) {
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = k0 + frag_row(2 * half), col = v0 + frag_col(nt, 0);
      const bool in = r < K && col < V;
      const float2 x = in ? *reinterpret_cast<const float2*>(src + static_cast<int64_t>(r) * V + col)
                          : make_float2(0.f, 0.f);
      acc[nt][2 * half] = x.x;
      acc[nt][2 * half + 1] = x.y;
    }
}
template <typename Out>
__device__ __forceinline__ void store_tile_frags(Out* __restrict__ dst, const float (&acc)[8][4], int k0, int v0,
                                                 int K, int V) {
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = k0 + frag_row(2 * half), col = v0 + frag_col(nt, 0);
      if (r < K && col < V) {
        if constexpr (std::is_same<Out, float>::value) {
          *reinterpret_cast<float2*>(dst + static_cast<int64_t>(r) * V + col) =
              make_float2(acc[nt][2 * half], acc[nt][2 * half + 1]);
        } else {
          store_pair(dst + static_cast<int64_t>(r) * V + col, acc[nt][2 * half], acc[nt][2 * half + 1]);
        }
      }
    }
}

// Bytes of the gate buffers: the staged gate (G) and the cumulative gate (fp32). An fp32
// gate is scanned in place (each lane reads and rewrites the same two channels of its
// warp's rows), a bf16 one into a buffer of its own.
template <typename G>
constexpr size_t gate_bytes() {
  return sizeof(float) * kTileB + (std::is_same<G, float>::value ? 0 : sizeof(G) * kC * kLdG<G>);
}
template <typename G>
constexpr size_t cumulative_offset() {  // of the fp32 buffer, from the staged gate's start
  return std::is_same<G, float>::value ? 0 : sizeof(G) * kC * kLdG<G>;
}

static_assert(kLdG<float> == kLdB, "an fp32 gate is scanned in place: same row stride");

// k ← k ⊙ e^{b_L − b} in place for the warp's 16 rows and the lane's channels c2, c2 + 1 (b:
// the segment-relative cumulative gate in sb plus the segment's offset `off`; b_L = `total`,
// both from segment_offset); returns
// whether a row of the chunk (r < L) has a cumulative gate outside [−60, 60] or NaN (the
// exact-path flag). The caller synchronises before the tile is read across warps.
__device__ __forceinline__ bool decay_keys_to_chunk_end(E* sk, const float* sb, int L, float2 off, float2 total,
                                                         int warp, int c2) {
  bool bad = false;
#pragma unroll 4
  for (int i = 0; i < 16; ++i) {
    const int r = 16 * warp + i;
    const float2 part = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
    const float bx = part.x + off.x, by = part.y + off.y;
    if (r < L) bad |= !(fabsf(bx) <= kMaxFactorExp) || !(fabsf(by) <= kMaxFactorExp);  // NaN too
    const float2 kk = load_pair(sk + r * kLd + c2);
    store_pair(sk + r * kLd + c2, kk.x * __expf(total.x - bx), kk.y * __expf(total.y - by));
  }
  return bad;
}

// A barrier in every block; the blocks that `publish` (those of the first V tile) also write
// exp(b_L) of their 64 channels into decay and the flag unsafe[c, h, k-tile] (any thread's
// `bad`). Channels past K are zero-gated: their flags and decays are never read.
__device__ __forceinline__ void publish_decay_and_flag(bool publish, bool bad, float2 total, float* decay,
                                                       uint8_t* unsafe, int64_t c, int H, int h, int K, int k0,
                                                       int warp, int c2) {
  if (publish) {
    bad = __syncthreads_or(bad);
    if (warp == 0) {
      if (k0 + c2 < K) decay[(c * H + h) * K + k0 + c2] = expf(total.x);
      if (k0 + c2 + 1 < K) decay[(c * H + h) * K + k0 + c2 + 1] = expf(total.y);
    }
    const int n_kt = (K + kW - 1) / kW;
    if (threadIdx.x == 0) unsafe[(c * H + h) * n_kt + k0 / kW] = bad ? 1 : 0;
  } else {
    __syncthreads();
  }
}

// Shared memory of the outer kernel: k, v (bf16), the gate buffers, the segment totals.
template <typename G>
struct OuterSmem {
  static constexpr size_t kK = 0, kV = kK + sizeof(E) * kTileE, kG = kV + sizeof(E) * kTileE;
  static constexpr size_t kB = kG + cumulative_offset<G>();
  static constexpr size_t kTot = kG + gate_bytes<G>();
  static constexpr size_t kBytes = kTot + sizeof(float) * 4 * kW;
};

// ΔS_c[k0 + ·][v0 + ·] = Σ_i (k_i ⊙ e^{b_L − b_i}) v_iᵀ for one 64×64 tile of one chunk and
// head; the blocks of the first V tile also write exp(b_L) of their 64 channels into decay
// and the flag unsafe[c, h, k-tile] (a cumulative gate outside [−60, 60], or NaN). Grid:
// (chunks, H, K tiles · V tiles). Outputs are gla.cu's: fp32 ΔS in out_all, read by the scan.
// Out = E (HORIZONSTREAM_GLA_FWD_DELTAS=bf16): ΔS rounded to bf16, for state_scan16_kernel.
template <typename G, typename Out = float>
__global__ void __launch_bounds__(kNT) chunk_outer16_kernel(
    const E* __restrict__ k, const E* __restrict__ v, const G* __restrict__ g,
    const int64_t* __restrict__ chunks, int H, int K, int V, Out* __restrict__ out_all,
    float* __restrict__ decay, uint8_t* __restrict__ unsafe) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = OuterSmem<G>;
  E* sk = reinterpret_cast<E*>(smem + S::kK);
  E* sv = reinterpret_cast<E*>(smem + S::kV);
  G* sg = reinterpret_cast<G*>(smem + S::kG);
  float* sb = reinterpret_cast<float*>(smem + S::kB);
  float* tot = reinterpret_cast<float*>(smem + S::kTot);
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int n_vt = (V + kW - 1) / kW;
  const int k0 = (blockIdx.z / n_vt) * kW, v0 = (blockIdx.z % n_vt) * kW;
  int64_t t0;
  int L;
  chunk_span(chunks, c, t0, L);
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  stage_tile16(sg, kLdG<G>, g + t0 * krow + h * K + k0, krow, L, K - k0);
  cp_async_commit();
  stage_tile16(sk, kLd, k + t0 * krow + h * K + k0, krow, L, K - k0);
  stage_tile16(sv, kLd, v + t0 * vrow + h * V + v0, vrow, L, V - v0);
  cp_async_commit();
  scan_while_tiles_land(sg, sb, tot);  // k and v stay in flight during the scan
  const int warp = static_cast<int>(threadIdx.x) / 32, c2 = 2 * (static_cast<int>(threadIdx.x) % 32);
  const float2 off = segment_offset(tot, warp), total = segment_offset(tot, 4);
  const bool bad = decay_keys_to_chunk_end(sk, sb, L, off, total, warp, c2);
  publish_decay_and_flag(v0 == 0, bad, total, decay, unsafe, c, H, h, K, k0, warp, c2);
  float acc[8][4];
  zero(acc);
  mma_ab<true>(acc, sk, sv, nullptr, 0, kC / 16 - 1);
  store_tile_frags(out_all + (c * H + h) * static_cast<int64_t>(K) * V, acc, k0, v0, K, V);
}

// The forward's state walk over bf16 ΔS (HORIZONSTREAM_GLA_FWD_DELTAS=bf16): state_scan_kernel
// (gla.cu) with the chunk increments read as bf16 from `io` and each chunk's entering state
// written over its increment, in place (both bf16: the output kernel's operand), two
// adjacent state elements per thread. Each thread reads ΔS_c of its pair before it writes
// S_c there, and no other thread touches the pair, so the in-place walk is race-free. The
// state itself is carried in fp32. Grid: (sequences · H, ⌈K·V / (2 · kScanThreads)⌉); V even.
// Why: at (1, 28854, 16, 64, 64) the fp32 ΔS is 118 MB written by chunk_outer16_kernel and read
// back by the scan, a third of the forward's 354 MB; in bf16 it is half of that (run 14's
// profile: outer 0.110 + scan 0.093 of the 0.343 ms). The price is one more bf16 rounding per
// chunk increment (≈ 2⁻⁹ relative), summed in fp32 over the chunks.
constexpr int kScanThreads = 128;
template <int kAhead = 8>
__global__ void __launch_bounds__(kScanThreads) state_scan16_kernel(E* __restrict__ io, const float* __restrict__ decay,
                                                                    const int64_t* __restrict__ seqs, int H, int K,
                                                                    int V, const float* __restrict__ start,
                                                                    float* __restrict__ finish) {
  const int nh = blockIdx.x;
  const int n = nh / H, h = nh % H;
  const int64_t e = 2 * (static_cast<int64_t>(blockIdx.y) * kScanThreads + threadIdx.x);
  const int64_t KV = static_cast<int64_t>(K) * V;
  if (e >= KV) return;
  const int kk = static_cast<int>(e / V);  // e, e + 1 share the row (V even)
  const int64_t first = seqs[n * 2], count = seqs[n * 2 + 1];
  float2 s = start ? *reinterpret_cast<const float2*>(start + nh * KV + e) : make_float2(0.f, 0.f);
  for (int64_t i0 = 0; i0 < count; i0 += kAhead) {
    float2 delta[kAhead];
    float dec[kAhead];
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      const int64_t c = first + i0 + u;
      const bool live = i0 + u < count;
      delta[u] = live ? load_pair(io + (c * H + h) * KV + e) : make_float2(0.f, 0.f);
      dec[u] = live ? decay[(c * H + h) * K + kk] : 1.f;
    }
#pragma unroll
    for (int u = 0; u < kAhead; ++u) {
      if (i0 + u < count) {
        const int64_t c = first + i0 + u;
        store_pair(io + (c * H + h) * KV + e, s.x, s.y);
        s.x = fmaf(dec[u], s.x, delta[u].x);
        s.y = fmaf(dec[u], s.y, delta[u].y);
      }
    }
  }
  *reinterpret_cast<float2*>(finish + nh * KV + e) = s;
}

// The forward's state walk fused with the chunk outer products (opt-in,
// HORIZONSTREAM_GLA_WALK=fused; for many (sequence, head, state tile) triples): one block per
// (sequence, head, 64×64 tile of S) keeps its tile in fp32 registers (the C fragments of
// chunk_outer16_kernel's product) across the sequence's chunks,
//     S_{c+1} = diag(e^{b_L}) S_c + Σ_i (k_i ⊙ e^{b_L − b_i}) v_iᵀ,
// writing each chunk's entering state S_c in bf16 (the output kernel's operand, rounded as
// the scan rounds it) and, in the blocks of the first V tile, the flag unsafe[c, h, k-tile].
// Against chunk_outer16_kernel + state_scan_kernel, no fp32 ΔS goes through memory (at
// (4, 4096, 16, 128, 128): 268 MB written and read again), at the price of a serial walk per
// block: the next chunk's tiles are staged (cp.async, second buffer) while this chunk's are
// used. The sums differ from the scan's only in order (ΔS is accumulated onto the decayed
// state instead of being summed first). Grid: (sequences, H, K tiles · V tiles).
template <typename G>
struct WalkSmem {
  static constexpr size_t kStage = (OuterSmem<G>::kBytes + 15) / 16 * 16;
  static constexpr size_t kDecay = 2 * kStage;  // e^{b_L} of the tile's 64 channels
  static constexpr size_t kBytes = kDecay + sizeof(float) * kW;
};

template <typename G>
__global__ void __launch_bounds__(kNT) chunk_walk16_kernel(
    const E* __restrict__ k, const E* __restrict__ v, const G* __restrict__ g,
    const int64_t* __restrict__ chunks, const int64_t* __restrict__ seqs, int H, int K, int V,
    const float* __restrict__ start, float* __restrict__ finish, E* __restrict__ entering,
    uint8_t* __restrict__ unsafe) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = OuterSmem<G>;
  using W = WalkSmem<G>;
  float* dec = reinterpret_cast<float*>(smem + W::kDecay);
  const int n = blockIdx.x, h = blockIdx.y;
  const int n_vt = (V + kW - 1) / kW, n_kt = (K + kW - 1) / kW;
  const int k0 = (blockIdx.z / n_vt) * kW, v0 = (blockIdx.z % n_vt) * kW;
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const int64_t KV = static_cast<int64_t>(K) * V;
  const int64_t first = seqs[2 * n], count = seqs[2 * n + 1];
  const int warp = static_cast<int>(threadIdx.x) / 32, c2 = 2 * (static_cast<int>(threadIdx.x) % 32);
  auto stage = [&](int buf, int64_t c) {  // chunk c's g, k, v tiles into buffer buf: one group
    unsigned char* base = smem + buf * W::kStage;
    int64_t t0;
    int L;
    chunk_span(chunks, c, t0, L);
    stage_tile16(reinterpret_cast<G*>(base + S::kG), kLdG<G>, g + t0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(reinterpret_cast<E*>(base + S::kK), kLd, k + t0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(reinterpret_cast<E*>(base + S::kV), kLd, v + t0 * vrow + h * V + v0, vrow, L, V - v0);
    cp_async_commit();
  };
  // the tile of S: rows k0 + frag_row, columns v0 + frag_col; zero outside K × V
  float acc[8][4];
  load_tile_frags(acc, start + (static_cast<int64_t>(n) * H + h) * KV, k0, v0, K, V);
  if (count > 0) stage(0, first);
  for (int64_t i = 0; i < count; ++i) {
    const int cur = static_cast<int>(i & 1);
    const int64_t c = first + i;
    if (i + 1 < count) {
      stage(cur ^ 1, c + 1);  // its buffer's last reads ended at the previous iteration's barrier
    } else {
      cp_async_commit();  // an empty group: the wait below always leaves one group pending
    }
    store_tile_frags(entering + (c * H + h) * KV, acc, k0, v0, K, V);  // the state entering chunk c, while its tiles land
    unsigned char* base = smem + cur * W::kStage;
    E* sk = reinterpret_cast<E*>(base + S::kK);
    E* sv = reinterpret_cast<E*>(base + S::kV);
    float* sb = reinterpret_cast<float*>(base + S::kB);
    float* tot = reinterpret_cast<float*>(base + S::kTot);
    cp_async_wait<1>();
    __syncthreads();
    scan_segments(reinterpret_cast<const G*>(base + S::kG), sb, tot);
    __syncthreads();
    int64_t t0;
    int L;
    chunk_span(chunks, c, t0, L);
    const float2 off = segment_offset(tot, warp), total = segment_offset(tot, 4);
    bool bad = decay_keys_to_chunk_end(sk, sb, L, off, total, warp, c2);
    if (warp == 0) {
      dec[c2] = expf(total.x);
      dec[c2 + 1] = expf(total.y);
    }
    if (v0 == 0) {
      bad = __syncthreads_or(bad);
      if (threadIdx.x == 0) unsafe[(c * H + h) * n_kt + k0 / kW] = bad ? 1 : 0;
    } else {
      __syncthreads();
    }
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) acc[nt][j] *= dec[frag_row(j)];
    mma_ab<true>(acc, sk, sv, nullptr, 0, kC / 16 - 1);
    __syncthreads();  // every read of this buffer (and of dec) is done before it is refilled
  }
  store_tile_frags(finish + (static_cast<int64_t>(n) * H + h) * KV, acc, k0, v0, K, V);
}

// Shared memory of the output kernel: q, k (gated in place, or kept raw in exact chunks),
// q ⊙ e^b of exact chunks, the S_c tile, v, the staged gate, the cumulative gate, totals.
template <typename G>
struct OutputSmem {
  static constexpr size_t kQ = 0, kK = kQ + sizeof(E) * kTileE, kQg = kK + sizeof(E) * kTileE;
  static constexpr size_t kS = kQg + sizeof(E) * kTileE, kV = kS + sizeof(E) * kTileE;
  static constexpr size_t kG = kV + sizeof(E) * kTileE;
  static constexpr size_t kB = kG + cumulative_offset<G>();
  static constexpr size_t kTot = kG + gate_bytes<G>();
  static constexpr size_t kBytes = kTot + sizeof(float) * 4 * kW;
};

// o = (scale·q ⊙ e^b) S_c + A v, A = causal((scale·q ⊙ e^b)(k ⊙ e^{−b})ᵀ), for one 64-wide
// V tile of one chunk; S_c (bf16, [chunks, H, K, V]) is the state entering the chunk.
// Grid: (chunks, H, V tiles).
template <typename G>
__global__ void __launch_bounds__(kNT) chunk_output16_kernel(
    const E* __restrict__ q, const E* __restrict__ k, const E* __restrict__ v,
    const G* __restrict__ g, const int64_t* __restrict__ chunks, const uint8_t* __restrict__ unsafe,
    const E* __restrict__ states, int H, int K, int V, float scale, E* __restrict__ o) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = OutputSmem<G>;
  E* sq = reinterpret_cast<E*>(smem + S::kQ);
  E* sk = reinterpret_cast<E*>(smem + S::kK);
  E* sqg = reinterpret_cast<E*>(smem + S::kQg);
  E* ss = reinterpret_cast<E*>(smem + S::kS);
  E* sv = reinterpret_cast<E*>(smem + S::kV);
  G* sg = reinterpret_cast<G*>(smem + S::kG);
  float* sb = reinterpret_cast<float*>(smem + S::kB);
  float* tot = reinterpret_cast<float*>(smem + S::kTot);
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int v0 = blockIdx.z * kW;
  int64_t t0;
  int L;
  chunk_span(chunks, c, t0, L);
  const int n_kt = (K + kW - 1) / kW;
  bool exact = false;
  for (int t = 0; t < n_kt; ++t) exact |= unsafe[(c * H + h) * n_kt + t] != 0;
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const E* S_c = states + (c * H + h) * static_cast<int64_t>(K) * V;
  const int warp = static_cast<int>(threadIdx.x) / 32, c2 = 2 * (static_cast<int>(threadIdx.x) % 32);
  float acc_o[8][4], acc_a[8][4];
  zero(acc_o);
  zero(acc_a);
  for (int k0 = 0; k0 < K; k0 += kW) {
    if (k0 > 0) __syncthreads();  // the previous K tile's products are done with every buffer
    stage_tile16(sg, kLdG<G>, g + t0 * krow + h * K + k0, krow, L, K - k0);
    cp_async_commit();  // the gate alone in the first group: the scan waits for nothing else
    if (k0 == 0) stage_tile16(sv, kLd, v + t0 * vrow + h * V + v0, vrow, L, V - v0);
    stage_tile16(sq, kLd, q + t0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(sk, kLd, k + t0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(ss, kLd, S_c + static_cast<int64_t>(k0) * V + v0, V, K - k0, V - v0);
    cp_async_commit();
    scan_while_tiles_land(sg, sb, tot);
    const float2 off = segment_offset(tot, warp);
#pragma unroll 4
    for (int i = 0; i < 16; ++i) {
      const int r = 16 * warp + i;
      float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
      b.x += off.x;
      b.y += off.y;
      const float2 qq = load_pair(sq + r * kLd + c2);
      const float qx = scale * qq.x * __expf(b.x), qy = scale * qq.y * __expf(b.y);
      if (exact) {
        *reinterpret_cast<float2*>(sb + r * kLdB + c2) = b;  // kept for the pairwise form
        store_pair(sqg + r * kLd + c2, qx, qy);
      } else {
        const float2 kk = load_pair(sk + r * kLd + c2);
        store_pair(sq + r * kLd + c2, qx, qy);
        store_pair(sk + r * kLd + c2, kk.x * __expf(-b.x), kk.y * __expf(-b.y));
      }
    }
    __syncthreads();
    mma_ab<false>(acc_o, exact ? sqg : sq, ss, nullptr, 0, kW / 16 - 1);
    if (!exact) {
      mma_abt<false>(acc_a, sq, sk, nullptr, warp);
    } else {
      pairwise_scores(acc_a, sq, sk, sb, scale);  // raw q, k: the chunk is exact
    }
  }
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j)
      if (frag_col(nt, j) > frag_row(j)) acc_a[nt][j] = 0.f;
  mma_pb_causal(acc_o, acc_a, sv);
  __syncthreads();  // every warp is done with sq before it stages the output
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half)
      store_pair(sq + frag_row(2 * half) * kLd + frag_col(nt, 0), acc_o[nt][2 * half], acc_o[nt][2 * half + 1]);
  __syncthreads();
  // 16-byte stores: rows < L, pieces of 8 channels < V (V is a multiple of 8)
#pragma unroll
  for (int it = 0; it < kC * (kW / 8) / kNT; ++it) {
    const int idx = it * kNT + static_cast<int>(threadIdx.x);
    const int r = idx / (kW / 8), col = (idx % (kW / 8)) * 8;
    if (r < L && v0 + col < V)
      *reinterpret_cast<uint4*>(o + (t0 + r) * vrow + h * V + v0 + col) =
          *reinterpret_cast<const uint4*>(sq + r * kLd + col);
  }
}


// ---------------------------------------------------------------------------------------
// Backward: chunk_grad16_kernel (bf16 with K, V ≤ 64; HORIZONSTREAM_GLA_BWD16=mma16; the
// default is its 8-warp form, chunk_grad16w_kernel, below)
//
// The TF32 chunk gradient kernel of gla.cu on bf16 tiles, for one (chunk, head) whose K and
// V fit one 64-wide tile. Precision budget (benchmarks/emulate_gla_bwd_rounding.py): dg is
// a reverse cumulative sum over the whole sequence, so rounding the states S, dH or the
// gated operands q ⊙ e^b, k ⊙ e^{−b} to bf16 puts dg at T = 4096 past the tests' bound
// (5e-2 against 2e-2), while rounding dA and A costs nothing measurable. Those four enter
// the products as bf16 hi + lo pairs (≈ 16 mantissa bits; two mma per step against an exact
// bf16 operand); do, v, q, k (exact bf16 inputs), dA and A as plain bf16.

// hi + lo bf16 planes of a 64×64 block of a row-major fp32 K×V matrix (rows [0, K), columns
// [0, V); zero outside). Every thread issues its float4 loads (8 in a block of kNT threads)
// before any store.
template <int kThreads = kNT>
__device__ __forceinline__ void split_state_tile(const float* __restrict__ src, int K, int V, E* hi, E* lo) {
  constexpr int kPer = kC * kW / 4 / kThreads;  // float4 pieces per thread
  float4 val[kPer];
#pragma unroll
  for (int it = 0; it < kPer; ++it) {
    const int idx = it * kThreads + static_cast<int>(threadIdx.x);
    const int r = idx / (kW / 4), c = (idx % (kW / 4)) * 4;
    val[it] = (r < K && c < V) ? *reinterpret_cast<const float4*>(src + static_cast<int64_t>(r) * V + c)
                               : make_float4(0.f, 0.f, 0.f, 0.f);
  }
#pragma unroll
  for (int it = 0; it < kPer; ++it) {
    const int idx = it * kThreads + static_cast<int>(threadIdx.x);
    const int r = idx / (kW / 4), c = (idx % (kW / 4)) * 4;
    uint32_t h0, l0, h1, l1;
    h0 = pack2<E>(val[it].x, val[it].y);
    h1 = pack2<E>(val[it].z, val[it].w);
    const float2 u0 = unpack2<E>(h0), u1 = unpack2<E>(h1);
    l0 = pack2<E>(val[it].x - u0.x, val[it].y - u0.y);
    l1 = pack2<E>(val[it].z - u1.x, val[it].w - u1.y);
    *reinterpret_cast<uint2*>(hi + r * kLd + c) = make_uint2(h0, h1);
    *reinterpret_cast<uint2*>(lo + r * kLd + c) = make_uint2(l0, l1);
  }
}

__device__ __forceinline__ void store_hi_lo(E* hi, E* lo, int off, float x, float y) {
  const uint32_t h = pack2<E>(x, y);
  const float2 u = unpack2<E>(h);
  *reinterpret_cast<uint32_t*>(hi + off) = h;
  *reinterpret_cast<uint32_t*>(lo + off) = pack2<E>(x - u.x, y - u.y);
}

__device__ __forceinline__ float2 load_hi_lo(const E* hi, const E* lo, int off) {
  const float2 h = load_pair(hi + off), l = load_pair(lo + off);
  return make_float2(h.x + l.x, h.y + l.y);
}

// As decay_keys_to_chunk_end, for the split kernels: x ← x ⊙ e^{b_L − b} (kToEnd: keys, with
// the exact-path flag) or x_scale · x ⊙ e^{b} (queries; returns false), written as the bf16
// hi (in place) + lo planes.
template <bool kToEnd>
__device__ __forceinline__ bool gate_rows_split(E* sx, E* sxlo, const float* sb, int L, float2 off, float2 total,
                                                float x_scale, int warp, int c2) {
  bool bad = false;
#pragma unroll 4
  for (int i = 0; i < 16; ++i) {
    const int r = 16 * warp + i;
    const float2 part = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
    const float bx = part.x + off.x, by = part.y + off.y;
    if (kToEnd && r < L) bad |= !(fabsf(bx) <= kMaxFactorExp) || !(fabsf(by) <= kMaxFactorExp);  // NaN too
    const float2 xx = load_pair(sx + r * kLd + c2);
    const float fx = kToEnd ? __expf(total.x - bx) : x_scale * __expf(bx);
    const float fy = kToEnd ? __expf(total.y - by) : x_scale * __expf(by);
    store_hi_lo(sx, sxlo, r * kLd + c2, xx.x * fx, xx.y * fy);
  }
  return bad;
}

// The input row of the key-side operands (q, k, g) for token row t0 of the problem. kWrap:
// the 64-wide block problems of chunk_gla_bwd_by_blocks stacked over the batch, whose key-side
// operands are the original tensors viewed as 64-wide heads (no copy): row t0 of block batch
// vh·B + b reads row t0 mod key_rows (key_rows = B·T). Otherwise the row itself.
template <bool kWrap>
__device__ __forceinline__ int64_t key_row(int64_t t0, int64_t key_rows) {
  if constexpr (kWrap) {
    return t0 % key_rows;
  } else {
    return t0;
  }
}

// Shared memory of the split outer kernel: the gated operand as hi + lo planes, the exact
// operand (v or do), the gate buffers, the segment totals.
template <typename G>
struct OuterSplitSmem {
  static constexpr size_t kX = 0, kXlo = sizeof(E) * kTileE, kY = 2 * sizeof(E) * kTileE;
  static constexpr size_t kG = 3 * sizeof(E) * kTileE;
  static constexpr size_t kB = kG + cumulative_offset<G>();
  static constexpr size_t kTot = kG + gate_bytes<G>();
  static constexpr size_t kBytes = kTot + sizeof(float) * 4 * kW;
};

// The backward's two chunk outer products on bf16 tensor cores, with the gated operand as a
// bf16 hi + lo pair (≈ 16 mantissa bits, two mma per step against the exact bf16 y; finer
// than the TF32 kernel's one rounding to 10 bits). One 64×64 tile of one chunk and head:
//   kQuery false: ΔS_c  = Σ_i (k_i ⊙ e^{b_L − b_i}) v_iᵀ  (x = k, y = v; the recomputed
//                 forward states), and in the blocks of the first V tile exp(b_L) into decay
//                 and the flag unsafe[c, h, k-tile], as chunk_outer16_kernel;
//   kQuery true:  ΔdS_c = Σ_i (scale·q_i ⊙ e^{b_i}) do_iᵀ  (x = q, y = do), for the reverse walk.
// Why not chunk_outer16_kernel's plain bf16 k̂: with it in the backward, dg at (2, 4096, 3,
// 64, 64) came out at 2.06e-2 against the 2e-2 bound (H200, 2026-12-13). Why not the TF32
// kernel: run 14 (H100) has it at 0.27 + 0.27 ms of the 1.36 ms fwd+bwd at (8, 2048, 16, 64,
// 64) (fp32 tiles staged element by element, fp64 gate scan), against 0.064 ms for the
// forward's bf16 outer kernel. Both factors are ≤ 1 for non-positive gates (no overflow, no
// exact path). Grid: (chunks, H, K tiles · V tiles); outputs fp32 as gla.cu's.
template <typename G, bool kQuery, bool kWrap = false>
__global__ void __launch_bounds__(kNT) chunk_outer16_split_kernel(
    const E* __restrict__ x, const E* __restrict__ y, const G* __restrict__ g,
    const int64_t* __restrict__ chunks, int H, int K, int V, float x_scale, float* __restrict__ out_all,
    float* __restrict__ decay, uint8_t* __restrict__ unsafe, int64_t key_rows) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = OuterSplitSmem<G>;
  E* sx = reinterpret_cast<E*>(smem + S::kX);
  E* sxlo = reinterpret_cast<E*>(smem + S::kXlo);
  E* sy = reinterpret_cast<E*>(smem + S::kY);
  G* sg = reinterpret_cast<G*>(smem + S::kG);
  float* sb = reinterpret_cast<float*>(smem + S::kB);
  float* tot = reinterpret_cast<float*>(smem + S::kTot);
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  const int n_vt = (V + kW - 1) / kW;
  const int k0 = (blockIdx.z / n_vt) * kW, v0 = (blockIdx.z % n_vt) * kW;
  int64_t t0;
  int L;
  chunk_span(chunks, c, t0, L);
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const int64_t kt0 = key_row<kWrap>(t0, key_rows);
  stage_tile16(sg, kLdG<G>, g + kt0 * krow + h * K + k0, krow, L, K - k0);
  cp_async_commit();
  stage_tile16(sx, kLd, x + kt0 * krow + h * K + k0, krow, L, K - k0);
  stage_tile16(sy, kLd, y + t0 * vrow + h * V + v0, vrow, L, V - v0);
  cp_async_commit();
  scan_while_tiles_land(sg, sb, tot);
  const int warp = static_cast<int>(threadIdx.x) / 32, c2 = 2 * (static_cast<int>(threadIdx.x) % 32);
  const float2 off = segment_offset(tot, warp), total = segment_offset(tot, 4);
  const bool bad = gate_rows_split<!kQuery>(sx, sxlo, sb, L, off, total, x_scale, warp, c2);
  publish_decay_and_flag(!kQuery && v0 == 0, bad, total, decay, unsafe, c, H, h, K, k0, warp, c2);
  float acc[8][4];
  zero(acc);
  mma_ab<true>(acc, sxlo, sy, nullptr, 0, kC / 16 - 1);  // small terms first
  mma_ab<true>(acc, sx, sy, nullptr, 0, kC / 16 - 1);
  store_tile_frags(out_all + (c * H + h) * static_cast<int64_t>(K) * V, acc, k0, v0, K, V);
}

// The backward's two state walks, each fused with its chunk outer products (opt-in,
// HORIZONSTREAM_GLA_BWD_STATES=walk16): chunk_walk16_kernel's walk with
// chunk_outer16_split_kernel's hi + lo products, one block per (sequence, head, 64×64 tile)
// with its tile in fp32 C fragments:
//   kReverse false: S_{c+1} = diag(e^{b_L}) S_c + Σ (k ⊙ e^{b_L − b}) vᵀ, writing S_c (fp32:
//                   the gradient kernel splits it into hi + lo itself), decay and the
//                   exact-path flags; start = the initial state, finish = the final one;
//   kReverse true:  walking the chunks backwards, dH_c (the gradient of the state leaving
//                   chunk c) is written, then dH ← diag(e^{b_L}) dH + Σ (scale·q ⊙ e^{b}) doᵀ;
//                   start = the final state's gradient, finish = the initial state's.
// Against the split outer kernel + state_scan_kernel, no fp32 chunk terms go through memory
// (at (4, 4096, 16, 128, 128) 268 MB written and read per walk); the price is a serial walk
// per block, so it pays only when the triples fill the GPU (the forward's walk: run 14). The
// sums differ from the scan's only in order. Grid: (sequences, H, K tiles · V tiles).
template <typename G>
struct SplitWalkSmem {
  static constexpr size_t kStage = (OuterSplitSmem<G>::kBytes + 15) / 16 * 16;
  static constexpr size_t kDecay = 2 * kStage;  // e^{b_L} of the tile's 64 channels
  static constexpr size_t kBytes = kDecay + sizeof(float) * kW;
};

template <typename G, bool kReverse, bool kWrap = false>
__global__ void __launch_bounds__(kNT) chunk_walk16_split_kernel(
    const E* __restrict__ x, const E* __restrict__ y, const G* __restrict__ g,
    const int64_t* __restrict__ chunks, const int64_t* __restrict__ seqs, int H, int K, int V, float x_scale,
    const float* __restrict__ start, float* __restrict__ finish, float* __restrict__ per_chunk,
    float* __restrict__ decay, uint8_t* __restrict__ unsafe, int64_t key_rows) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = OuterSplitSmem<G>;
  using W = SplitWalkSmem<G>;
  float* dec = reinterpret_cast<float*>(smem + W::kDecay);
  const int n = blockIdx.x, h = blockIdx.y;
  const int n_vt = (V + kW - 1) / kW;
  const int k0 = (blockIdx.z / n_vt) * kW, v0 = (blockIdx.z % n_vt) * kW;
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const int64_t KV = static_cast<int64_t>(K) * V;
  const int64_t first = seqs[2 * n], count = seqs[2 * n + 1];
  const int warp = static_cast<int>(threadIdx.x) / 32, c2 = 2 * (static_cast<int>(threadIdx.x) % 32);
  auto chunk_at = [&](int64_t i) { return kReverse ? first + count - 1 - i : first + i; };
  auto stage = [&](int buf, int64_t c) {  // chunk c's g, x, y tiles into buffer buf: one group
    unsigned char* base = smem + buf * W::kStage;
    int64_t t0;
    int L;
    chunk_span(chunks, c, t0, L);
    const int64_t kt0 = key_row<kWrap>(t0, key_rows);
    stage_tile16(reinterpret_cast<G*>(base + S::kG), kLdG<G>, g + kt0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(reinterpret_cast<E*>(base + S::kX), kLd, x + kt0 * krow + h * K + k0, krow, L, K - k0);
    stage_tile16(reinterpret_cast<E*>(base + S::kY), kLd, y + t0 * vrow + h * V + v0, vrow, L, V - v0);
    cp_async_commit();
  };
  float acc[8][4];
  load_tile_frags(acc, start + (static_cast<int64_t>(n) * H + h) * KV, k0, v0, K, V);
  if (count > 0) stage(0, chunk_at(0));
  for (int64_t i = 0; i < count; ++i) {
    const int cur = static_cast<int>(i & 1);
    const int64_t c = chunk_at(i);
    if (i + 1 < count) {
      stage(cur ^ 1, chunk_at(i + 1));  // its buffer's last reads ended at the previous iteration's barrier
    } else {
      cp_async_commit();  // an empty group: the wait below always leaves one group pending
    }
    // S entering chunk c (forward) or dH leaving it (reverse), while its tiles land
    store_tile_frags(per_chunk + (c * H + h) * KV, acc, k0, v0, K, V);
    unsigned char* base = smem + cur * W::kStage;
    E* sx = reinterpret_cast<E*>(base + S::kX);
    E* sxlo = reinterpret_cast<E*>(base + S::kXlo);
    E* sy = reinterpret_cast<E*>(base + S::kY);
    float* sb = reinterpret_cast<float*>(base + S::kB);
    float* tot = reinterpret_cast<float*>(base + S::kTot);
    cp_async_wait<1>();
    __syncthreads();
    scan_segments(reinterpret_cast<const G*>(base + S::kG), sb, tot);
    __syncthreads();
    int64_t t0;
    int L;
    chunk_span(chunks, c, t0, L);
    const float2 off = segment_offset(tot, warp), total = segment_offset(tot, 4);
    const bool bad = gate_rows_split<!kReverse>(sx, sxlo, sb, L, off, total, x_scale, warp, c2);
    if (warp == 0) {
      dec[c2] = expf(total.x);
      dec[c2 + 1] = expf(total.y);
    }
    publish_decay_and_flag(!kReverse && v0 == 0, bad, total, decay, unsafe, c, H, h, K, k0, warp, c2);
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) acc[nt][j] *= dec[frag_row(j)];
    mma_ab<true>(acc, sxlo, sy, nullptr, 0, kC / 16 - 1);  // (onto the decayed state: the order no longer matters)
    mma_ab<true>(acc, sx, sy, nullptr, 0, kC / 16 - 1);
    __syncthreads();  // every read of this buffer (and of dec) is done before it is refilled
  }
  store_tile_frags(finish + (static_cast<int64_t>(n) * H + h) * KV, acc, k0, v0, K, V);
}

// dg's reverse cumulative sum over one chunk, shared by the two gradient kernels: sb (fp32,
// rows of kLdB) holds each row's term q ⊙ dq − k ⊙ dk for this lane's channels c2, c2 + 1.
// Warp w walks its kRows rows (kRows · warps = 64) from the last up, its segment total goes to
// tot[w], and after a barrier every row adds the totals of the segments below it. Rows < L go
// to dg_rows (the chunk's first row; row stride krow), the chunk total (row 0) from warp 0 to
// dg_tot. The summation order depends on kRows, so the 4- and 8-warp kernels agree to
// rounding, not bit for bit. Block-wide (a barrier).
template <int kRows>
__device__ __forceinline__ void dg_reverse_cumsum(float* sb, float* tot, int warp, int c2, int L,
                                                  float* __restrict__ dg_rows, int64_t krow,
                                                  float* __restrict__ dg_tot, int K) {
  constexpr int kSegs = kC / kRows;
  {
    float a0 = 0.f, a1 = 0.f;
#pragma unroll
    for (int i = kRows - 1; i >= 0; --i) {
      const int r = kRows * warp + i;
      float2 t = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
      a0 += t.x;
      a1 += t.y;
      *reinterpret_cast<float2*>(sb + r * kLdB + c2) = make_float2(a0, a1);
    }
    *reinterpret_cast<float2*>(tot + warp * kW + c2) = make_float2(a0, a1);
  }
  __syncthreads();
  float o0 = 0.f, o1 = 0.f;
  for (int s2 = warp + 1; s2 < kSegs; ++s2) {
    o0 += tot[s2 * kW + c2];
    o1 += tot[s2 * kW + c2 + 1];
  }
  for (int i = 0; i < kRows; ++i) {
    const int r = kRows * warp + i;
    if (r >= L) break;
    const float2 t = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
    float* dst = dg_rows + r * krow;
    if (c2 < K) dst[c2] = t.x + o0;
    if (c2 + 1 < K) dst[c2 + 1] = t.y + o1;
  }
  if (warp == 0) {
    const float2 first = *reinterpret_cast<const float2*>(sb + c2);  // row 0: the chunk total
    if (c2 < K) dg_tot[c2] = first.x + o0;
    if (c2 + 1 < K) dg_tot[c2 + 1] = first.y + o1;
  }
}

// Shared memory of the gradient kernel: q, k (raw, or their gated hi planes in place), the
// lo planes of the gated q and k (the q plane later holds k̂), v (later A), do, X (S, then
// dH) as hi + lo, dA, the gate buffers, the segment totals.
template <typename G>
struct GradSmem {
  static constexpr size_t kTile = sizeof(E) * kTileE;
  static constexpr size_t kQ = 0, kQlo = kTile, kK = 2 * kTile, kKlo = 3 * kTile, kV = 4 * kTile;
  static constexpr size_t kDo = 5 * kTile, kXhi = 6 * kTile, kXlo = 7 * kTile, kDA = 8 * kTile;
  static constexpr size_t kG = 9 * kTile;
  static constexpr size_t kB = kG + cumulative_offset<G>();
  static constexpr size_t kTot = kG + gate_bytes<G>();
  static constexpr size_t kBytes = kTot + sizeof(float) * 4 * kW;
};

// dq, dk, dv and dg_local (reverse cumulative sum inside the chunk of q⊙dq − k⊙dk; its
// total per channel into dg_total) of one chunk and head, as chunk_grad_kernel in gla.cu,
// for K, V ≤ 64. S: the state entering the chunk, dH: the gradient of the state leaving
// it (fp32 [chunks, H, K, V]). Grid: (chunks, H).
template <typename G>
__global__ void __launch_bounds__(kNT, 2) chunk_grad16_kernel(
    const E* __restrict__ q, const E* __restrict__ k, const E* __restrict__ v, const G* __restrict__ g,
    const E* __restrict__ dout, const int64_t* __restrict__ chunks, const uint8_t* __restrict__ unsafe,
    const float* __restrict__ states, const float* __restrict__ dstates, int H, int K, int V, float scale,
    E* __restrict__ dq, E* __restrict__ dk, E* __restrict__ dv, float* __restrict__ dg_local,
    float* __restrict__ dg_total) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = GradSmem<G>;
  E* sq = reinterpret_cast<E*>(smem + S::kQ);
  E* sqlo = reinterpret_cast<E*>(smem + S::kQlo);
  E* sk = reinterpret_cast<E*>(smem + S::kK);
  E* sklo = reinterpret_cast<E*>(smem + S::kKlo);
  E* sv = reinterpret_cast<E*>(smem + S::kV);
  E* sdo = reinterpret_cast<E*>(smem + S::kDo);
  E* sxhi = reinterpret_cast<E*>(smem + S::kXhi);
  E* sxlo = reinterpret_cast<E*>(smem + S::kXlo);
  E* sdA = reinterpret_cast<E*>(smem + S::kDA);
  G* sg = reinterpret_cast<G*>(smem + S::kG);
  float* sb = reinterpret_cast<float*>(smem + S::kB);
  float* tot = reinterpret_cast<float*>(smem + S::kTot);
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  int64_t t0;
  int L;
  chunk_span(chunks, c, t0, L);
  const bool exact = unsafe[c * H + h] != 0;  // one K tile
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const int64_t KV = static_cast<int64_t>(K) * V;
  const int warp = static_cast<int>(threadIdx.x) / 32, lane = static_cast<int>(threadIdx.x) % 32;
  const int c2 = 2 * lane;

  stage_tile16(sg, kLdG<G>, g + t0 * krow + h * K, krow, L, K);
  cp_async_commit();
  stage_tile16(sq, kLd, q + t0 * krow + h * K, krow, L, K);
  stage_tile16(sk, kLd, k + t0 * krow + h * K, krow, L, K);
  stage_tile16(sv, kLd, v + t0 * vrow + h * V, vrow, L, V);
  stage_tile16(sdo, kLd, dout + t0 * vrow + h * V, vrow, L, V);
  cp_async_commit();
  split_state_tile(states + (c * H + h) * KV, K, V, sxhi, sxlo);  // S, while the copies land
  scan_while_tiles_land(sg, sb, tot);
  // b with its segment offset; non-exact chunks: q, k → (scale·q ⊙ e^b), (k ⊙ e^{−b}) as
  // hi (in place) + lo planes
  {
    const float2 off = segment_offset(tot, warp);
#pragma unroll 4
    for (int i = 0; i < 16; ++i) {
      const int r = 16 * warp + i;
      float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
      b.x += off.x;
      b.y += off.y;
      *reinterpret_cast<float2*>(sb + r * kLdB + c2) = b;
      if (!exact) {
        const float2 qq = load_pair(sq + r * kLd + c2), kk = load_pair(sk + r * kLd + c2);
        store_hi_lo(sq, sqlo, r * kLd + c2, scale * qq.x * __expf(b.x), scale * qq.y * __expf(b.y));
        store_hi_lo(sk, sklo, r * kLd + c2, kk.x * __expf(-b.x), kk.y * __expf(-b.y));
      }
    }
  }
  __syncthreads();
  const float2 bL = segment_offset(tot, 4);  // b at the chunk's last row, this lane's channels
  float acc_q[8][4], acc_k[8][4], acc_a[8][4];
  // dA = causal(do vᵀ) → sdA (bf16); dq's inter-chunk part do Sᵀ
  zero(acc_a);
  mma_abt<false>(acc_a, sdo, sv, nullptr, warp);
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = frag_row(2 * half), col = frag_col(nt, 0);
      const float x = col > r ? 0.f : acc_a[nt][2 * half], y = col + 1 > r ? 0.f : acc_a[nt][2 * half + 1];
      store_pair(sdA + r * kLd + col, x, y);
    }
  zero(acc_q);
  mma_abt<true>(acc_q, sdo, sxhi, sxlo, 3);
  // A = causal(q̃ k̃ᵀ) in registers (plain bf16: A only reaches dv)
  zero(acc_a);
  if (!exact) {
    mma_abt<false>(acc_a, sq, sk, nullptr, warp);
  } else {
    pairwise_scores(acc_a, sq, sk, sb, scale);  // acc_a is zero: raw q, k, the chunk is exact
  }
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j)
      if (frag_col(nt, j) > frag_row(j)) acc_a[nt][j] = 0.f;
  __syncthreads();  // every read of S (X) and of v's role in dA is done
  split_state_tile(dstates + (c * H + h) * KV, K, V, sxhi, sxlo);  // X ← dH
  __syncthreads();
  // dk's inter-chunk part v dHᵀ; then v is free and takes A
  zero(acc_k);
  mma_abt<true>(acc_k, sv, sxhi, sxlo, 3);
  __syncwarp();  // v's rows as an A operand are the warp's own, and so are the rows of A it stores
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half)
      store_pair(sv + frag_row(2 * half) * kLd + frag_col(nt, 0), acc_a[nt][2 * half], acc_a[nt][2 * half + 1]);
  // inter parts times their decays: dq̃ ← (do Sᵀ) e^{b}, dk ← (v dHᵀ) e^{b_L − b}; the intra
  // parts dA k̃ (rows i, keys ≤ i) and dAᵀ q̃ (keys j, queries ≥ j) in their own accumulators
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int r = frag_row(j), col = frag_col(nt, j);
      const float b = sb[r * kLdB + col], last = sb[(kC - 1) * kLdB + col];
      acc_q[nt][j] *= __expf(b);
      acc_k[nt][j] *= __expf(last - b);
    }
  float intra_q[8][4], intra_k[8][4];  // sdA has been complete since the barrier before dH
  zero(intra_q);
  zero(intra_k);
  if (!exact) {
    // rows 16w.. of dA see keys ≤ 16w + 15: k-steps 0..w; dAᵀ rows (keys) 16w.. see queries ≥ 16w
    mma_ab<false>(intra_q, sdA, sk, sklo, 0, warp);
    mma_ab<true>(intra_k, sdA, sq, sqlo, warp, kW / 16 - 1);
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const float b = sb[frag_row(j) * kLdB + frag_col(nt, j)];
        acc_q[nt][j] += intra_q[nt][j] * __expf(b);
        acc_k[nt][j] += intra_k[nt][j] * __expf(-b);
      }
  } else {
    // exact pairwise form (exponents in fp32, ≤ 0 for non-positive gates), raw q and k
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = frag_row(j), cc = frag_col(nt, j);
        const float br = sb[r * kLdB + cc];
        float sq_ = 0.f, sk_ = 0.f;
#pragma unroll 1
        for (int s2 = 0; s2 <= r; ++s2)  // dq: keys s2 ≤ r
          sq_ += to_float_e(sdA[r * kLd + s2]) * to_float_e(sk[s2 * kLd + cc]) * __expf(br - sb[s2 * kLdB + cc]);
#pragma unroll 1
        for (int s2 = r; s2 < kC; ++s2)  // dk: queries s2 ≥ r
          sk_ += to_float_e(sdA[s2 * kLd + r]) * scale * to_float_e(sq[s2 * kLd + cc]) *
                 __expf(sb[s2 * kLdB + cc] - br);
        acc_q[nt][j] += sq_;
        acc_k[nt][j] += sk_;
      }
  }
  // acc_q = d(scale·q), acc_k = dk. dq, dk out; the dg terms (scale·q)⊙acc_q − k⊙acc_k, with
  // the raw values rebuilt from the gated hi + lo planes in non-exact chunks
  float term[8][4];
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = frag_row(2 * half), col = frag_col(nt, 0);
      float2 qs, kr;
      if (exact) {
        const float2 qq = load_pair(sq + r * kLd + col);
        qs = make_float2(scale * qq.x, scale * qq.y);
        kr = load_pair(sk + r * kLd + col);
      } else {
        const float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + col);
        const float2 qg = load_hi_lo(sq, sqlo, r * kLd + col), kg = load_hi_lo(sk, sklo, r * kLd + col);
        qs = make_float2(qg.x * __expf(-b.x), qg.y * __expf(-b.y));
        kr = make_float2(kg.x * __expf(b.x), kg.y * __expf(b.y));
      }
      const float dqx = acc_q[nt][2 * half], dqy = acc_q[nt][2 * half + 1];
      const float dkx = acc_k[nt][2 * half], dky = acc_k[nt][2 * half + 1];
      term[nt][2 * half] = qs.x * dqx - kr.x * dkx;
      term[nt][2 * half + 1] = qs.y * dqy - kr.y * dky;
      if (r < L && col < K) {
        const int64_t off = (t0 + r) * krow + h * K + col;  // K is even: the pair is in
        *reinterpret_cast<uint32_t*>(dq + off) = pack2<E>(scale * dqx, scale * dqy);
        *reinterpret_cast<uint32_t*>(dk + off) = pack2<E>(dkx, dky);
      }
    }
  __syncthreads();  // every read of sb, sq, sk, sqlo, sklo is done
  // k̂ = k ⊙ e^{b_L − b} for dv (into sqlo), the dg terms into sb
  {
#pragma unroll 4
    for (int i = 0; i < 16; ++i) {
      const int r = 16 * warp + i;
      const float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
      float2 kr;
      if (exact) {
        kr = load_pair(sk + r * kLd + c2);
      } else {
        const float2 kg = load_hi_lo(sk, sklo, r * kLd + c2);
        kr = make_float2(kg.x * __expf(b.x), kg.y * __expf(b.y));
      }
      store_pair(sqlo + r * kLd + c2, kr.x * __expf(bL.x - b.x), kr.y * __expf(bL.y - b.y));
    }
  }
  __syncwarp();  // the warp's own rows of sb (its b values) are read: they take its terms
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half)
      *reinterpret_cast<float2*>(sb + frag_row(2 * half) * kLdB + frag_col(nt, 0)) =
          make_float2(term[nt][2 * half], term[nt][2 * half + 1]);
  __syncwarp();  // the scan below reads the warp's own rows only
  // dg's reverse cumulative sum over the chunk, in 16-row pieces
  dg_reverse_cumsum<16>(sb, tot, warp, c2, L, dg_local + t0 * krow + h * K, krow,
                        dg_total + (c * H + h) * static_cast<int64_t>(K), K);
  // dv = Aᵀ do + k̂ dH: A in sv (rows: queries), keys of the warp's rows see queries ≥ 16w
  float acc_v[8][4];
  zero(acc_v);
  mma_ab<true>(acc_v, sv, sdo, nullptr, warp, kW / 16 - 1);
  mma_ab<false>(acc_v, sqlo, sxhi, sxlo, 0, kW / 16 - 1);
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = frag_row(2 * half), col = frag_col(nt, 0);
      if (r < L && col < V)
        *reinterpret_cast<uint32_t*>(dv + (t0 + r) * vrow + h * V + col) =
            pack2<E>(acc_v[nt][2 * half], acc_v[nt][2 * half + 1]);
    }
}


// ---------------------------------------------------------------------------------------
// Backward, 8 warps: chunk_grad16w_kernel (the default; HORIZONSTREAM_GLA_BWD16=mma16w)
//
// chunk_grad16_kernel's products and rounding with twice the warps: warp w owns the 16 × 32
// quadrant (rows 16·(w % 4), columns 32·(w / 4)) of every 64 × 64 product, so each warp
// issues about half the instructions and the SM holds 4 warps per scheduler at the same
// shared memory (2 blocks of 109 KB). The row passes (gating, k̂, dg's reverse sum) take 8
// rows per warp; the gate scan's 16-row segments stay on warps 0–3. Each output element of
// dq, dk, dv gets the same products in the same order as in the 4-warp kernel, so those
// equal it bit for bit (tested). Why it was tried: the 4-warp kernel looked latency-bound
// (2 warps per scheduler). Run 14 (H100, profile): the 4-warp kernel is 0.307 ms of the
// 1.359 ms fwd+bwd at (8, 2048, 16, 64, 64), and the 8-warp one saves ~0.035 ms of it
// (fwd+bwd 1.383 → 1.348 ms; 2.395 → 2.341 ms at (1, 28854, 16, 64, 64)).

// Element (row, col) of C fragment acc[nt][j] (nt < 4) of this lane in quadrant (rg, hc).
__device__ __forceinline__ int quad_row(int rg, int j) {
  return 16 * rg + (static_cast<int>(threadIdx.x) % 32) / 4 + 8 * (j >> 1);
}
__device__ __forceinline__ int quad_col(int hc, int nt, int j) {
  return 32 * hc + 8 * nt + 2 * (static_cast<int>(threadIdx.x) % 4) + (j & 1);
}

__device__ __forceinline__ void zero4(float (&acc)[4][4]) {
#pragma unroll
  for (int i = 0; i < 4; ++i)
#pragma unroll
    for (int j = 0; j < 4; ++j) acc[i][j] = 0.f;
}

// mma_abt on a quadrant: acc[nt] (nt < 4) += A[16rg + ·][0..64) · (B_hi + B_lo)[32hc + 8nt + ·][0..64)ᵀ,
// over the 16-column groups np = 2hc, 2hc + 1 that are ≤ np_last.
template <bool kSplit>
__device__ __forceinline__ void mma_abt_quad(float (&acc)[4][4], const E* a, const E* b_hi, const E* b_lo,
                                             int rg, int hc, int np_last) {
  const int lane = static_cast<int>(threadIdx.x) % 32;
  const int a_row = 16 * rg + (lane & 15), a_col = (lane >> 4) << 3;
  const int b_row = (lane & 7) + ((lane >> 4) << 3), b_col = ((lane >> 3) & 1) << 3;
  if (2 * hc > np_last) return;
#pragma unroll
  for (int ks = 0; ks < kW / 16; ++ks) {
    uint32_t af[4];
    ldsm_x4(af, a + a_row * kLd + ks * 16 + a_col);
#pragma unroll
    for (int p = 0; p < 2; ++p) {
      const int np = 2 * hc + p;
      if (np > np_last) break;
      uint32_t bh[4], bl[4];
      ldsm_x4(bh, b_hi + (np * 16 + b_row) * kLd + ks * 16 + b_col);
      if constexpr (kSplit) {
        ldsm_x4(bl, b_lo + (np * 16 + b_row) * kLd + ks * 16 + b_col);
        mma<E>(acc[2 * p], af, bl[0], bl[1]);  // small terms first, as mma_abt
        mma<E>(acc[2 * p + 1], af, bl[2], bl[3]);
      }
      mma<E>(acc[2 * p], af, bh[0], bh[1]);
      mma<E>(acc[2 * p + 1], af, bh[2], bh[3]);
    }
  }
}

// mma_ab on a quadrant: acc[nt] += op(A)[16rg + ·][ks] · (B_hi + B_lo)[ks][32hc + 8nt + ·] for
// the k-steps ks_first … ks_last; b_lo = nullptr: B_hi alone.
template <bool kTransA>
__device__ __forceinline__ void mma_ab_quad(float (&acc)[4][4], const E* a, const E* b_hi, const E* b_lo, int rg,
                                            int hc, int ks_first, int ks_last) {
  const int lane = static_cast<int>(threadIdx.x) % 32;
  const int a_row = 16 * rg + (lane & 15), a_col = (lane >> 4) << 3;
  const int at_k = (lane & 7) + ((lane >> 4) << 3), at_m = 16 * rg + (((lane >> 3) & 1) << 3);
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;
#pragma unroll
  for (int ks = 0; ks < kW / 16; ++ks) {
    if (ks < ks_first || ks > ks_last) continue;
    uint32_t af[4];
    if (kTransA) {
      ldsm_x4_trans(af, a + (ks * 16 + at_k) * kLd + at_m);
    } else {
      ldsm_x4(af, a + a_row * kLd + ks * 16 + a_col);
    }
#pragma unroll
    for (int p = 0; p < 2; ++p) {
      const int np = 2 * hc + p;
      uint32_t bh[4], bl[4];
      ldsm_x4_trans(bh, b_hi + (ks * 16 + b_row) * kLd + np * 16 + b_col);
      if (b_lo != nullptr) {
        ldsm_x4_trans(bl, b_lo + (ks * 16 + b_row) * kLd + np * 16 + b_col);
        mma<E>(acc[2 * p], af, bl[0], bl[1]);
        mma<E>(acc[2 * p + 1], af, bl[2], bl[3]);
      }
      mma<E>(acc[2 * p], af, bh[0], bh[1]);
      mma<E>(acc[2 * p + 1], af, bh[2], bh[3]);
    }
  }
}

// As GradSmem, with the segment totals of 8 row segments (dg's reverse sum by 8-row pieces).
template <typename G>
struct Grad8Smem {
  using Base = GradSmem<G>;
  static constexpr size_t kQ = Base::kQ, kQlo = Base::kQlo, kK = Base::kK, kKlo = Base::kKlo, kV = Base::kV;
  static constexpr size_t kDo = Base::kDo, kXhi = Base::kXhi, kXlo = Base::kXlo, kDA = Base::kDA;
  static constexpr size_t kG = Base::kG, kB = Base::kB, kTot = Base::kTot;
  static constexpr size_t kBytes = kTot + sizeof(float) * 8 * kW;
};

// chunk_grad16_kernel's outputs (dq, dk, dv, dg_local, dg_total) with 8 warps. Grid: (chunks, H).
template <typename G, bool kWrap = false>
__global__ void __launch_bounds__(kNT8, 2) chunk_grad16w_kernel(
    const E* __restrict__ q, const E* __restrict__ k, const E* __restrict__ v, const G* __restrict__ g,
    const E* __restrict__ dout, const int64_t* __restrict__ chunks, const uint8_t* __restrict__ unsafe,
    const float* __restrict__ states, const float* __restrict__ dstates, int H, int K, int V, float scale,
    E* __restrict__ dq, E* __restrict__ dk, E* __restrict__ dv, float* __restrict__ dg_local,
    float* __restrict__ dg_total, int64_t key_rows) {
  extern __shared__ __align__(16) unsigned char smem[];
  using S = Grad8Smem<G>;
  E* sq = reinterpret_cast<E*>(smem + S::kQ);
  E* sqlo = reinterpret_cast<E*>(smem + S::kQlo);
  E* sk = reinterpret_cast<E*>(smem + S::kK);
  E* sklo = reinterpret_cast<E*>(smem + S::kKlo);
  E* sv = reinterpret_cast<E*>(smem + S::kV);
  E* sdo = reinterpret_cast<E*>(smem + S::kDo);
  E* sxhi = reinterpret_cast<E*>(smem + S::kXhi);
  E* sxlo = reinterpret_cast<E*>(smem + S::kXlo);
  E* sdA = reinterpret_cast<E*>(smem + S::kDA);
  G* sg = reinterpret_cast<G*>(smem + S::kG);
  float* sb = reinterpret_cast<float*>(smem + S::kB);
  float* tot = reinterpret_cast<float*>(smem + S::kTot);
  const int64_t c = blockIdx.x;
  const int h = blockIdx.y;
  int64_t t0;
  int L;
  chunk_span(chunks, c, t0, L);
  const bool exact = unsafe[c * H + h] != 0;  // one K tile
  const int64_t krow = static_cast<int64_t>(H) * K, vrow = static_cast<int64_t>(H) * V;
  const int64_t KV = static_cast<int64_t>(K) * V;
  const int warp = static_cast<int>(threadIdx.x) / 32, lane = static_cast<int>(threadIdx.x) % 32;
  const int rg = warp & 3, hc = warp >> 2;  // the warp's quadrant: row group, column half
  const int c2 = 2 * lane;

  const int64_t kt0 = key_row<kWrap>(t0, key_rows);  // the inputs' row; the outputs are at t0
  stage_tile16<G, kNT8>(sg, kLdG<G>, g + kt0 * krow + h * K, krow, L, K);
  cp_async_commit();
  stage_tile16<E, kNT8>(sq, kLd, q + kt0 * krow + h * K, krow, L, K);
  stage_tile16<E, kNT8>(sk, kLd, k + kt0 * krow + h * K, krow, L, K);
  stage_tile16<E, kNT8>(sv, kLd, v + t0 * vrow + h * V, vrow, L, V);
  stage_tile16<E, kNT8>(sdo, kLd, dout + t0 * vrow + h * V, vrow, L, V);
  cp_async_commit();
  split_state_tile<kNT8>(states + (c * H + h) * KV, K, V, sxhi, sxlo);  // S, while the copies land
  cp_async_wait<1>();
  __syncthreads();
  if (warp < 4) scan_segments(sg, sb, tot);  // 16-row segments, as in the 4-warp kernel
  cp_async_wait<0>();
  __syncthreads();
  // b with its segment offset (rows 8w…8w+7 lie in segment w / 2); non-exact chunks: the
  // gated q, k as hi (in place) + lo planes
  {
    const float2 off = segment_offset(tot, warp >> 1);
#pragma unroll 4
    for (int i = 0; i < 8; ++i) {
      const int r = 8 * warp + i;
      float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
      b.x += off.x;
      b.y += off.y;
      *reinterpret_cast<float2*>(sb + r * kLdB + c2) = b;
      if (!exact) {
        const float2 qq = load_pair(sq + r * kLd + c2), kk = load_pair(sk + r * kLd + c2);
        store_hi_lo(sq, sqlo, r * kLd + c2, scale * qq.x * __expf(b.x), scale * qq.y * __expf(b.y));
        store_hi_lo(sk, sklo, r * kLd + c2, kk.x * __expf(-b.x), kk.y * __expf(-b.y));
      }
    }
  }
  __syncthreads();
  const float2 bL = segment_offset(tot, 4);  // b at the chunk's last row, this lane's channels
  float acc_q[4][4], acc_k[4][4], acc_a[4][4];
  // dA = causal(do vᵀ) → sdA (bf16, every quadrant written, zeros above the diagonal)
  zero4(acc_a);
  mma_abt_quad<false>(acc_a, sdo, sv, nullptr, rg, hc, rg);
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = quad_row(rg, 2 * half), col = quad_col(hc, nt, 0);
      const float x = col > r ? 0.f : acc_a[nt][2 * half], y = col + 1 > r ? 0.f : acc_a[nt][2 * half + 1];
      store_pair(sdA + r * kLd + col, x, y);
    }
  zero4(acc_q);
  mma_abt_quad<true>(acc_q, sdo, sxhi, sxlo, rg, hc, 3);  // do Sᵀ
  // A = causal(q̃ k̃ᵀ) in registers
  zero4(acc_a);
  if (!exact) {
    mma_abt_quad<false>(acc_a, sq, sk, nullptr, rg, hc, rg);
  } else {
    pairwise_scores_at(acc_a, sq, sk, sb, scale, [=](int j) { return quad_row(rg, j); },
                       [=](int nt, int j) { return quad_col(hc, nt, j); });
  }
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j)
      if (quad_col(hc, nt, j) > quad_row(rg, j)) acc_a[nt][j] = 0.f;
  __syncthreads();  // every read of S (X) is done
  split_state_tile<kNT8>(dstates + (c * H + h) * KV, K, V, sxhi, sxlo);  // X ← dH
  __syncthreads();
  zero4(acc_k);
  mma_abt_quad<true>(acc_k, sv, sxhi, sxlo, rg, hc, 3);  // v dHᵀ
  __syncthreads();  // both column halves of a row group read its v rows: then v takes A
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half)
      store_pair(sv + quad_row(rg, 2 * half) * kLd + quad_col(hc, nt, 0), acc_a[nt][2 * half],
                 acc_a[nt][2 * half + 1]);
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int r = quad_row(rg, j), col = quad_col(hc, nt, j);
      const float b = sb[r * kLdB + col], last = sb[(kC - 1) * kLdB + col];
      acc_q[nt][j] *= __expf(b);
      acc_k[nt][j] *= __expf(last - b);
    }
  float intra_q[4][4], intra_k[4][4];  // sdA is complete since the barriers around dH
  zero4(intra_q);
  zero4(intra_k);
  if (!exact) {
    mma_ab_quad<false>(intra_q, sdA, sk, sklo, rg, hc, 0, rg);
    mma_ab_quad<true>(intra_k, sdA, sq, sqlo, rg, hc, rg, kW / 16 - 1);
#pragma unroll
    for (int nt = 0; nt < 4; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const float b = sb[quad_row(rg, j) * kLdB + quad_col(hc, nt, j)];
        acc_q[nt][j] += intra_q[nt][j] * __expf(b);
        acc_k[nt][j] += intra_k[nt][j] * __expf(-b);
      }
  } else {
#pragma unroll
    for (int nt = 0; nt < 4; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const int r = quad_row(rg, j), cc = quad_col(hc, nt, j);
        const float br = sb[r * kLdB + cc];
        float sq_ = 0.f, sk_ = 0.f;
#pragma unroll 1
        for (int s2 = 0; s2 <= r; ++s2)
          sq_ += to_float_e(sdA[r * kLd + s2]) * to_float_e(sk[s2 * kLd + cc]) * __expf(br - sb[s2 * kLdB + cc]);
#pragma unroll 1
        for (int s2 = r; s2 < kC; ++s2)
          sk_ += to_float_e(sdA[s2 * kLd + r]) * scale * to_float_e(sq[s2 * kLd + cc]) *
                 __expf(sb[s2 * kLdB + cc] - br);
        acc_q[nt][j] += sq_;
        acc_k[nt][j] += sk_;
      }
  }
  float term[4][4];
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = quad_row(rg, 2 * half), col = quad_col(hc, nt, 0);
      float2 qs, kr;
      if (exact) {
        const float2 qq = load_pair(sq + r * kLd + col);
        qs = make_float2(scale * qq.x, scale * qq.y);
        kr = load_pair(sk + r * kLd + col);
      } else {
        const float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + col);
        const float2 qg = load_hi_lo(sq, sqlo, r * kLd + col), kg = load_hi_lo(sk, sklo, r * kLd + col);
        qs = make_float2(qg.x * __expf(-b.x), qg.y * __expf(-b.y));
        kr = make_float2(kg.x * __expf(b.x), kg.y * __expf(b.y));
      }
      const float dqx = acc_q[nt][2 * half], dqy = acc_q[nt][2 * half + 1];
      const float dkx = acc_k[nt][2 * half], dky = acc_k[nt][2 * half + 1];
      term[nt][2 * half] = qs.x * dqx - kr.x * dkx;
      term[nt][2 * half + 1] = qs.y * dqy - kr.y * dky;
      if (r < L && col < K) {
        const int64_t off = (t0 + r) * krow + h * K + col;
        *reinterpret_cast<uint32_t*>(dq + off) = pack2<E>(scale * dqx, scale * dqy);
        *reinterpret_cast<uint32_t*>(dk + off) = pack2<E>(dkx, dky);
      }
    }
  __syncthreads();  // every read of sb, sq, sk, sqlo, sklo is done
  // k̂ = k ⊙ e^{b_L − b} for dv (into sqlo), rows 8w…8w+7
#pragma unroll 4
  for (int i = 0; i < 8; ++i) {
    const int r = 8 * warp + i;
    const float2 b = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
    float2 kr;
    if (exact) {
      kr = load_pair(sk + r * kLd + c2);
    } else {
      const float2 kg = load_hi_lo(sk, sklo, r * kLd + c2);
      kr = make_float2(kg.x * __expf(b.x), kg.y * __expf(b.y));
    }
    store_pair(sqlo + r * kLd + c2, kr.x * __expf(bL.x - b.x), kr.y * __expf(bL.y - b.y));
  }
  __syncthreads();  // the b values are read (by rows): sb takes the dg terms (by quadrants)
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half)
      *reinterpret_cast<float2*>(sb + quad_row(rg, 2 * half) * kLdB + quad_col(hc, nt, 0)) =
          make_float2(term[nt][2 * half], term[nt][2 * half + 1]);
  __syncthreads();
  // dg's reverse cumulative sum over the chunk, in 8-row pieces
  dg_reverse_cumsum<8>(sb, tot, warp, c2, L, dg_local + t0 * krow + h * K, krow,
                       dg_total + (c * H + h) * static_cast<int64_t>(K), K);
  // dv = Aᵀ do + k̂ dH on the quadrant (rows: keys)
  float acc_v[4][4];
  zero4(acc_v);
  mma_ab_quad<true>(acc_v, sv, sdo, nullptr, rg, hc, rg, kW / 16 - 1);
  mma_ab_quad<false>(acc_v, sqlo, sxhi, sxlo, rg, hc, 0, kW / 16 - 1);
#pragma unroll
  for (int nt = 0; nt < 4; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = quad_row(rg, 2 * half), col = quad_col(hc, nt, 0);
      if (r < L && col < V)
        *reinterpret_cast<uint32_t*>(dv + (t0 + r) * vrow + h * V + col) =
            pack2<E>(acc_v[nt][2 * half], acc_v[nt][2 * half + 1]);
    }
}

}  // namespace horizonstream::cuda::gla16
