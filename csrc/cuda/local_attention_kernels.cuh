// Tensor-core kernels of geometric local attention (kernels.md §3): flash-attention style,
// mma.sync m16n8k16 (bf16 or fp16 operands, fp32 accumulators), 4 warps per block.
//
//   forward   fwd_kernel     per (query block of 64·kMT rows, head, batch): loops over the
//                            64-key tiles of the block's key range, online softmax in fp32
//                            (exp2 domain), gate and 1/l in the epilogue, lse saved.
//   backward  dkdv_kernel    per (64-key block, head, batch): loops over the query tiles
//                            that see the block; recomputes P from lse, dV += Pᵀ dO',
//                            dK += dSᵀ q, rotates dK back.
//             dq_kernel      per (64-query block, head, batch): loops over its key tiles;
//                            dQ += dS K (rotated back), and with a gate o_attn = P V for
//                            d head_gate. Two kernels instead of atomics: deterministic.
//
// Operands arrive prepared (local_attention.cu): q and k rotated, fp32 split into bf16
// hi/lo planes, rows padded to kD ∈ {64, 128}, so every tile is a plain cp.async copy.
// Frames are non-decreasing, so a block's visible partners form one range (computed on the
// device by plan_kernel); only tiles inside it are visited. A tile where every row sees
// every column (checked at its corners, valid because frames are sorted) skips the
// per-element mask.
//
// Fragment layouts (PTX ISA, mma.m16n8k16): lane = 4·g + t. A (16×16, row-major): a0 (g,
// 2t..2t+1), a1 (g+8, 2t..), a2 (g, 2t+8..), a3 (g+8, 2t+8..). B (16×8): b0 (k = 2t..2t+1,
// n = g), b1 (k = 2t+8.., n = g). C (16×8): c0,c1 (g, 2t..2t+1), c2,c3 (g+8, 2t..2t+1). The
// C layout of two adjacent n-tiles is the A layout of one k-step, so P and dS feed the next
// product straight from registers. Shared tiles have rows of kD + 8 elements: the 16-byte
// shift per row makes every ldmatrix phase hit 32 distinct banks.
#pragma once

#include <c10/cuda/CUDAException.h>

#include <cstdint>
#include <type_traits>

#include "cuda/local_attention.cuh"
#include "cuda/mma16.cuh"

namespace horizonstream::cuda::la {
namespace kernels {

constexpr int kThreads = 128;
constexpr int kBN = kBlockKeys;  // keys per tile
constexpr float kLog2e = 1.4426950408889634f;
constexpr float kLn2 = 0.6931471805599453f;

// PTX wrappers: cuda/mma16.cuh
using namespace horizonstream::cuda::mma16;

// hi (and, for kP = 2, lo = the rounding residual) of a pair of floats.
template <typename E, int kP>
__device__ __forceinline__ void split2(float x, float y, uint32_t& hi, uint32_t& lo) {
  hi = pack2<E>(x, y);
  if constexpr (kP == 2) {
    const float2 h = unpack2<E>(hi);
    lo = pack2<E>(x - h.x, y - h.y);
  } else {
    lo = 0u;
  }
}

__device__ __forceinline__ bool visible(int qf, int kf, int64_t window) {
  return kf <= qf && static_cast<int64_t>(qf) - kf < window;
}

// ---------------------------------------------------------------------------------------
// Tiles

template <int kD>
struct Geom {
  static constexpr int kLd = kD + 8;    // shared row stride, elements of E
  static constexpr int kLdF = kD + 8;   // fp32 staging row stride (conflict-free float2 stores)
  static constexpr int kDT = kD / 8;    // 8-column n-tiles across the head dimension
  static constexpr int kKS = kD / 16;   // 16-deep k-steps across the head dimension
};

// cp.async of rows [row0, row0 + kRows) ∩ [.., row_end) of one (b, h) of an operand into a
// shared tile [kP][kRows][kLd]; rows past row_end are zero-filled (their products must be 0,
// not stale shared memory, which may hold NaN). kNT: the block's threads (the tile helpers
// below take it too, so that a kernel of another block size can share them).
template <typename E, int kP, int kD, int kRows, int kNT = kThreads>
__device__ __forceinline__ void load_tile(E* dst, const Operand& op, int b, int h, int row0, int row_end) {
  constexpr int kLd = Geom<kD>::kLd;
  constexpr int kChunks = kD / 8;  // 16-byte chunks per row
  constexpr int kTotal = kP * kRows * kChunks;
  static_assert(kTotal % kNT == 0, "every thread copies the same number of chunks");
  const E* base = static_cast<const E*>(op.ptr) + b * op.batch + h * op.head;
#pragma unroll
  for (int it = 0; it < kTotal / kNT; ++it) {
    const int idx = it * kNT + static_cast<int>(threadIdx.x);
    const int p = idx / (kRows * kChunks);
    const int r = (idx / kChunks) % kRows;
    const int c = idx % kChunks;
    const int row = row0 + r;
    const bool ok = row < row_end;
    const E* src = ok ? base + p * op.part + static_cast<int64_t>(row) * op.row + c * 8 : base;
    cp_async16(dst + (p * kRows + r) * kLd + c * 8, src, ok);
  }
}

// n int32/fp32 values src[first .. first + n) ∩ [.., end) into shared memory (zero past end).
template <typename V, int kNT = kThreads>
__device__ __forceinline__ void load_vector(V* dst, const V* src, int first, int end, int n) {
  for (int r = threadIdx.x; r < n; r += kNT) {
    const bool ok = first + r < end;
    cp_async4(dst + r, ok ? src + first + r : src, ok);
  }
}

// acc[mt][nt] += A[16·mt + ·][0..kD) · B[8·nt + ·][0..kD)ᵀ for mt < kMT, nt < kN8: A is the
// warp's rows of a [kP][·][kLd] tile (a_plane elements between planes), B 8·kN8 rows of one.
template <typename E, int kP, int kMT, int kD, int kN8 = 8>
__device__ __forceinline__ void gemm_abt(float (&acc)[kMT][kN8][4], const E* a, int a_plane, const E* b,
                                         int b_plane) {
  static_assert(kN8 % 2 == 0, "B rows come in pairs of 8-row n-tiles (one ldmatrix.x4)");
  constexpr int kLd = Geom<kD>::kLd;
  const int lane = threadIdx.x % 32;
  const int a_row = lane & 15, a_col = (lane >> 4) << 3;
  const int b_row = (lane & 7) + ((lane >> 4) << 3), b_col = ((lane >> 3) & 1) << 3;
#pragma unroll
  for (int ks = 0; ks < Geom<kD>::kKS; ++ks) {
    uint32_t af[kP][kMT][4];
#pragma unroll
    for (int p = 0; p < kP; ++p)
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt)
        ldsm_x4(af[p][mt], a + p * a_plane + (mt * 16 + a_row) * kLd + ks * 16 + a_col);
#pragma unroll
    for (int ntp = 0; ntp < kN8 / 2; ++ntp) {
      uint32_t bf[kP][4];
#pragma unroll
      for (int p = 0; p < kP; ++p)
        ldsm_x4(bf[p], b + p * b_plane + (ntp * 16 + b_row) * kLd + ks * 16 + b_col);
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
        for (int pa = 0; pa < kP; ++pa)
#pragma unroll
          for (int pb = 0; pb + pa < kP; ++pb) {  // kP = 2: hi·hi, hi·lo, lo·hi
            mma<E>(acc[mt][2 * ntp], af[pa][mt], bf[pb][0], bf[pb][1]);
            mma<E>(acc[mt][2 * ntp + 1], af[pa][mt], bf[pb][2], bf[pb][3]);
          }
    }
  }
}

// acc[mt][dt] += P[mt] (16 × 8·kN8, fp32 C fragments) · B (8·kN8 × kD, row-major
// [key][channel] tile, read transposed by ldmatrix).
template <typename E, int kP, int kMT, int kD, int kN8 = 8>
__device__ __forceinline__ void gemm_pv(float (&acc)[kMT][Geom<kD>::kDT][4], const float (&p)[kMT][kN8][4],
                                        const E* b, int b_plane) {
  constexpr int kLd = Geom<kD>::kLd;
  const int lane = threadIdx.x % 32;
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;
#pragma unroll
  for (int kk = 0; kk < kN8 / 2; ++kk) {
    uint32_t af[kP][kMT][4];
#pragma unroll
    for (int mt = 0; mt < kMT; ++mt) {
      uint32_t lo[4];
      split2<E, kP>(p[mt][2 * kk][0], p[mt][2 * kk][1], af[0][mt][0], lo[0]);
      split2<E, kP>(p[mt][2 * kk][2], p[mt][2 * kk][3], af[0][mt][1], lo[1]);
      split2<E, kP>(p[mt][2 * kk + 1][0], p[mt][2 * kk + 1][1], af[0][mt][2], lo[2]);
      split2<E, kP>(p[mt][2 * kk + 1][2], p[mt][2 * kk + 1][3], af[0][mt][3], lo[3]);
      if constexpr (kP == 2) {
#pragma unroll
        for (int i = 0; i < 4; ++i) af[kP - 1][mt][i] = lo[i];
      }
    }
#pragma unroll
    for (int dtp = 0; dtp < Geom<kD>::kDT / 2; ++dtp) {
      uint32_t bf[kP][4];
#pragma unroll
      for (int q = 0; q < kP; ++q)
        ldsm_x4_trans(bf[q], b + q * b_plane + (kk * 16 + b_row) * kLd + dtp * 16 + b_col);
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
        for (int pa = 0; pa < kP; ++pa)
#pragma unroll
          for (int pb = 0; pb + pa < kP; ++pb) {
            mma<E>(acc[mt][2 * dtp], af[pa][mt], bf[pb][0], bf[pb][1]);
            mma<E>(acc[mt][2 * dtp + 1], af[pa][mt], bf[pb][2], bf[pb][3]);
          }
    }
  }
}

// Writes C fragments acc[mt][dt] (rows 16·mt + ·, scaled per row by row_mul[mt][half]) into
// a fp32 staging tile [rows][kLdF] at the warp's first row.
template <int kMT, int kD>
__device__ __forceinline__ void stage_rows(float* dst, const float (&acc)[kMT][Geom<kD>::kDT][4],
                                           const float (&row_mul)[kMT][2]) {
  constexpr int kLdF = Geom<kD>::kLdF;
  const int lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      float* row = dst + (mt * 16 + g + 8 * half) * kLdF + 2 * t;
#pragma unroll
      for (int dt = 0; dt < Geom<kD>::kDT; ++dt)
        *reinterpret_cast<float2*>(row + dt * 8) =
            make_float2(acc[mt][dt][2 * half] * row_mul[mt][half], acc[mt][dt][2 * half + 1] * row_mul[mt][half]);
    }
}

// Rows [0, rows) of a staged fp32 tile → out[((b·N + n0 + r)·H + h)·D + c] in T, rotated
// back by `rope` (direction −1) when rope.pos is set. One warp per row, lanes over
// channels (coalesced stores). freq: per-channel frequencies (shared, kD entries).
template <typename T, int kD, int kNT = kThreads>
__device__ __forceinline__ void write_rows(T* out, const float* staged, int rows, int b, int n0, int h,
                                           int N, int H, int D, const Rope& rope, const double* freq) {
  constexpr int kLdF = Geom<kD>::kLdF;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  for (int r = warp; r < rows; r += kNT / 32) {
    const int n = n0 + r;
    T* dst = out + ((static_cast<int64_t>(b) * N + n) * H + h) * D;
    const float* src = staged + r * kLdF;
    for (int c = lane; c < D; c += 32) dst[c] = from_float<T>(rope_channel(src, c, n, rope, freq, -1.f));
  }
}

__device__ __forceinline__ float quad_sum(float x) {
  x += __shfl_xor_sync(0xffffffffu, x, 1);
  return x + __shfl_xor_sync(0xffffffffu, x, 2);
}
__device__ __forceinline__ float quad_max(float x) {
  x = fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 1));
  return fmaxf(x, __shfl_xor_sync(0xffffffffu, x, 2));
}

// ---------------------------------------------------------------------------------------
// Forward

// kNT threads (kNT / 32 warps) of kMT m-tiles each: kBM = 16 · kMT · kNT / 32 query rows.
// kKS: keys per online-softmax step (64: the whole staged tile; 32: each tile in two steps,
// which halves the score accumulators and so lets two m-tiles of 16×128 outputs fit).
template <typename T, int kD, int kMT, int kNT = kThreads, int kKS = kBN>
struct FwdConfig {
  using E = typename MmaType<T>::E;
  static constexpr int kP = MmaType<T>::kParts;
  static constexpr int kBM = 16 * kMT * (kNT / 32);
  static constexpr int kLd = Geom<kD>::kLd;
  static constexpr int kQElems = kP * kBM * kLd;
  static constexpr int kKVElems = kP * kBN * kLd;  // one stage of K (or V)
  static constexpr size_t kTileBytes =
      sizeof(E) * (kQElems + 4 * kKVElems) + sizeof(int) * (2 * kBN + kBM);
  static constexpr size_t kStageBytes = sizeof(float) * kBM * Geom<kD>::kLdF;
  static constexpr size_t kSmem = kTileBytes > kStageBytes ? kTileBytes : kStageBytes;
  static_assert(kKS == 32 || kKS == 64, "a softmax step is half or all of a 64-key tile");
};

template <typename T, int kD, int kMT, int kNT, int kKS>
__global__ void __launch_bounds__(kNT) fwd_kernel(const FwdArgs args) {
  using C = FwdConfig<T, kD, kMT, kNT, kKS>;
  using E = typename C::E;
  constexpr int kP = C::kP, kBM = C::kBM, kLd = C::kLd, kDT = Geom<kD>::kDT;
  constexpr int kN8 = kKS / 8;  // 8-key n-tiles per softmax step
  extern __shared__ __align__(16) unsigned char smem[];
  E* sQ = reinterpret_cast<E*>(smem);
  E* sK = sQ + C::kQElems;        // [2 stages][kP][64][kLd]
  E* sV = sK + 2 * C::kKVElems;   // [2 stages][kP][64][kLd]
  int* sKf = reinterpret_cast<int*>(sV + 2 * C::kKVElems);  // [2][64] key frames
  int* sQf = sKf + 2 * kBN;                                 // [kBM] query frames

  const int qb = blockIdx.x, h = blockIdx.y, b = blockIdx.z;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
  const int i0 = qb * kBM, rows = min(kBM, args.Nq - i0);
  const int2 range = args.ranges[qb];
  const int lo = range.x, hi = range.y;
  const int n_tiles = hi > lo ? (hi - lo + kBN - 1) / kBN : 0;

  auto load_kv = [&](int tile, int stage) {
    const int j0 = lo + tile * kBN;
    load_tile<E, kP, kD, kBN, kNT>(sK + stage * C::kKVElems, args.k, b, h, j0, hi);
    load_tile<E, kP, kD, kBN, kNT>(sV + stage * C::kKVElems, args.v, b, h, j0, hi);
    load_vector<int, kNT>(sKf + stage * kBN, args.k_frame, j0, hi, kBN);
  };
  load_tile<E, kP, kD, kBM, kNT>(sQ, args.q, b, h, i0, args.Nq);
  load_vector<int, kNT>(sQf, args.q_frame, i0, args.Nq, kBM);
  if (n_tiles > 0) load_kv(0, 0);
  cp_async_commit();

  float o[kMT][kDT][4];
  float m[kMT][2], l[kMT][2];
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt) {
#pragma unroll
    for (int dt = 0; dt < kDT; ++dt)
#pragma unroll
      for (int e = 0; e < 4; ++e) o[mt][dt][e] = 0.f;
    m[mt][0] = m[mt][1] = -INFINITY;
    l[mt][0] = l[mt][1] = 0.f;
  }
  const int warp_row = warp * 16 * kMT;
  const float es = args.exp_scale;

  for (int it = 0; it < n_tiles; ++it) {
    const int stage = it & 1;
    const int j0 = lo + it * kBN, cols = min(kBN, hi - j0);
    if (it + 1 < n_tiles) {
      load_kv(it + 1, stage ^ 1);  // the other stage was released by the last __syncthreads
      cp_async_commit();
      cp_async_wait<1>();
    } else {
      cp_async_wait<0>();
    }
    __syncthreads();

#pragma unroll 1
    for (int c0 = 0; c0 < kBN; c0 += kKS) {  // softmax steps over the staged tile
      if constexpr (kKS < kBN) {
        if (c0 >= cols) break;  // past the last key (block-uniform): the step would be a no-op
      }
      float s[kMT][kN8][4];
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
        for (int nt = 0; nt < kN8; ++nt)
#pragma unroll
          for (int e = 0; e < 4; ++e) s[mt][nt][e] = 0.f;
      gemm_abt<E, kP, kMT, kD, kN8>(s, sQ + warp_row * kLd, kBM * kLd, sK + stage * C::kKVElems + c0 * kLd,
                                    kBN * kLd);
      // the whole 64-key tile visible to every row (the same for both 32-key steps)
      const int* kf = sKf + stage * kBN;
      const bool full = rows == kBM && cols == kBN && visible(sQf[0], kf[kBN - 1], args.window) &&
                        visible(sQf[kBM - 1], kf[0], args.window);
      if (!full) {
#pragma unroll
        for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
          for (int nt = 0; nt < kN8; ++nt)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
              const int r = warp_row + mt * 16 + g + 8 * (e >> 1);
              const int c = c0 + nt * 8 + 2 * t + (e & 1);
              if (!(r < rows && c < cols && visible(sQf[r], kf[c], args.window))) s[mt][nt][e] = -INFINITY;
            }
      }

      // Online softmax, exp2 domain: t = s·|scale|·log2e; rows g and g + 8 of each m-tile
      // are shared by the 4 lanes of a quad.
#pragma unroll
      for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
        for (int half = 0; half < 2; ++half) {
          float mx = -INFINITY;
#pragma unroll
          for (int nt = 0; nt < kN8; ++nt) mx = fmaxf(mx, fmaxf(s[mt][nt][2 * half], s[mt][nt][2 * half + 1]));
          mx = quad_max(mx);
          const float m_new = fmaxf(m[mt][half], mx * es);
          // A row with nothing visible yet keeps m = −inf; exponents then use 0, giving
          // p = exp2(−inf) = 0 instead of NaN.
          const float m_use = m_new == -INFINITY ? 0.f : m_new;
          const float corr = exp2f(m[mt][half] - m_use);
          m[mt][half] = m_new;
          float sum = 0.f;
#pragma unroll
          for (int nt = 0; nt < kN8; ++nt)
#pragma unroll
            for (int e = 2 * half; e < 2 * half + 2; ++e) {
              const float p = exp2f(fmaf(s[mt][nt][e], es, -m_use));
              s[mt][nt][e] = p;
              sum += p;
            }
          l[mt][half] = l[mt][half] * corr + sum;  // per-lane partial sums; quad-reduced at the end
#pragma unroll
          for (int dt = 0; dt < kDT; ++dt) {
            o[mt][dt][2 * half] *= corr;
            o[mt][dt][2 * half + 1] *= corr;
          }
        }
      gemm_pv<E, kP, kMT, kD, kN8>(o, s, sV + stage * C::kKVElems + c0 * kLd, kBN * kLd);
    }
    __syncthreads();  // releases this stage for the load issued at the top of it + 2
  }
  cp_async_wait<0>();
  __syncthreads();  // with no tile, the Q copy may still be landing in what becomes sO

  // Epilogue: o · gate / l, staged through shared memory for coalesced stores.
  float* sO = reinterpret_cast<float*>(smem);
  float row_mul[kMT][2];
#pragma unroll
  for (int mt = 0; mt < kMT; ++mt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const float lsum = quad_sum(l[mt][half]);
      const int r = warp_row + mt * 16 + g + 8 * half;
      const int i = i0 + r;
      float gate = 1.f;
      if (args.gate != nullptr && r < rows)
        gate = args.gate_mode == 1 ? args.gate[b * args.H + h]
                                   : args.gate[(static_cast<int64_t>(b) * args.Nq + i) * args.H + h];
      row_mul[mt][half] = lsum > 0.f ? gate / lsum : 0.f;  // rows that see no key output 0
      if (t == 0 && r < rows)
        args.lse[(static_cast<int64_t>(b) * args.H + h) * args.Nq + i] =
            lsum > 0.f ? (m[mt][half] + log2f(lsum)) * kLn2 : -INFINITY;
    }
  stage_rows<kMT, kD>(sO + warp_row * Geom<kD>::kLdF, o, row_mul);
  __syncthreads();
  const Rope none{nullptr, {0, 0, 0}, 0.0};
  write_rows<T, kD, kNT>(static_cast<T*>(args.o), sO, rows, b, i0, h, args.Nq, args.H, args.D, none, nullptr);
}

// ---------------------------------------------------------------------------------------
// Backward: dK, dV per key block

template <typename T, int kD>
struct BwdConfig {
  using E = typename MmaType<T>::E;
  static constexpr int kP = MmaType<T>::kParts;
  static constexpr int kLd = Geom<kD>::kLd;
  static constexpr int kTile = kP * 64 * kLd;  // elements of one 64-row operand tile
  // dkdv: K, V fixed + 2 stages of (q, dO); dq: q, dO fixed + 2 stages of (K, V). Same size.
  static constexpr size_t kTileBytes = sizeof(E) * 6 * kTile + sizeof(float) * 2 * 64 * 2 + sizeof(int) * 3 * 64;
  static constexpr size_t kStageBytes = sizeof(float) * 2 * 64 * Geom<kD>::kLdF;
  static constexpr size_t kSmem = kTileBytes > kStageBytes ? kTileBytes : kStageBytes;
  // the fused kernel's dSᵀ tile: [keys][64 + 8 queries] (16-byte row shift: ldmatrix
  // phases hit distinct banks)
  static constexpr int kLdS = 64 + 8;
  // At kD = 128 the dSᵀ tile takes the current stage's dO tile instead (dead once dV and dK
  // are formed; one more barrier per tile): 108 KB instead of 117 KB, so two blocks fit an
  // SM (the 255 registers of each allow two as well).
  static constexpr bool kDsInStage = kD == 128;
};

// Shared memory of the fused kernel (bf16/fp16) with kKB keys per block (kKB / 16 warps):
// K, V [kKB][kLd]; 2 stages of q, dO [64][kLd]; lse, delta, query frames, gates [2][64]; key
// frames [kKB]; the d-gate partials [warps][64]; dSᵀ [kKB][kLdS] (kKB = 64 at kD = 128: in
// the dO stage).
template <typename T, int kD, int kKB>
struct FusedBwdConfig {
  using B = BwdConfig<T, kD>;
  static_assert(B::kP == 1, "the fused backward takes bf16/fp16 operands");
  static constexpr int kWarps = kKB / 16;
  static constexpr bool kDsInStage = B::kDsInStage;
  static_assert(kKB == 64 || !kDsInStage, "128-key blocks keep dSᵀ in its own tile (kD = 64)");
  static constexpr size_t kBytes =
      sizeof(typename B::E) * (2 * kKB * B::kLd + 4 * B::kTile + (kDsInStage ? 0 : kKB * B::kLdS)) +
      sizeof(float) * (2 * 64 * 3 + kWarps * 64) + sizeof(int) * (2 * 64 + kKB);
  static constexpr size_t kStageBytes = sizeof(float) * 2 * kKB * Geom<kD>::kLdF;  // dK, dV staged
  static constexpr size_t kSmem = kBytes > kStageBytes ? kBytes : kStageBytes;
};

// dQ partial of one warp, C fragments acc[dt] (rows g, g + 8 of the warp's 16 query rows,
// columns 8·dt + 2t, +1), added to the fp32 accumulator at dst + (first_row + row)·ld +
// col0 + column (ld = H·kD: the accumulator is [B, Nq, H, kD]); rows ≥ `rows` are skipped. Lanes t and t ^ 1 swap half their pairs so that each lane adds four
// consecutive floats of one row: one 16-byte vector atomic (sm_90) instead of four.
template <int kDT>
__device__ __forceinline__ void add_dq_rows(float* dst, const float (&acc)[kDT][4], int first_row, int rows,
                                            int ld, int col0) {
  const int lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
  const bool odd = t & 1;
  const int r = first_row + g + (odd ? 8 : 0);
#pragma unroll
  for (int dt = 0; dt < kDT; ++dt) {
    // even lanes keep row g and take the partner's row-g pair; odd lanes keep row g + 8
    const float send0 = odd ? acc[dt][0] : acc[dt][2];
    const float send1 = odd ? acc[dt][1] : acc[dt][3];
    const float got0 = __shfl_xor_sync(0xffffffffu, send0, 1);
    const float got1 = __shfl_xor_sync(0xffffffffu, send1, 1);
    const float4 v = odd ? make_float4(got0, got1, acc[dt][2], acc[dt][3])
                         : make_float4(acc[dt][0], acc[dt][1], got0, got1);
    if (r < rows) {
      float* p = dst + static_cast<int64_t>(r) * ld + col0 + dt * 8 + 2 * (t & ~1);
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
      atomicAdd(reinterpret_cast<float4*>(p), v);
#else
      atomicAdd(p, v.x);
      atomicAdd(p + 1, v.y);
      atomicAdd(p + 2, v.z);
      atomicAdd(p + 3, v.w);
#endif
    }
  }
}

// kFused = false: the deterministic form, dK and dV only (dq_kernel computes dQ); dout holds
// gate·dO. kFused = true (bf16/fp16 only): FA2's form, 5 products per tile instead of the two
// kernels' 8. dQ += dS·K goes through shared memory (dS) into fp32 vector atomics on
// dq_accum [B, Nq, H, kD]; dout is the raw dO, the gate is applied per query column
// (dV += (g∘P)ᵀ dO, dS = P∘(g·dP − δ)), and d gate_i = Σ_j P_ij dP_ij is reduced over the
// block's keys and added atomically to dgate_rows (zeroed by the host). Atomics make the
// summation order, hence the last bits, vary from run to run.
//
// kKB: keys per block, one warp per 16 keys (kKB / 16 warps). 128-key blocks (fused, kD = 64)
// halve the dQ atomics, which are one per (key block, query, channel).
template <typename T, int kD, bool kFused, int kKB = 64>
__global__ void __launch_bounds__(kKB * 2) dkdv_kernel(const BwdArgs args) {
  using C = BwdConfig<T, kD>;
  using E = typename C::E;
  constexpr int kP = C::kP, kLd = C::kLd, kDT = Geom<kD>::kDT, kTile = C::kTile, kLdS = C::kLdS;
  constexpr int kNT = kKB * 2, kWarps = kKB / 16;
  static_assert(!kFused || kP == 1, "the fused backward takes bf16/fp16 operands");
  static_assert(kKB == 64 || (kFused && kKB == 128), "128-key blocks are a fused-kernel shape");
  extern __shared__ __align__(16) unsigned char smem[];
  constexpr int kKV = kKB == 64 ? kTile : kKB * kLd;  // K or V: [kP][kKB][kLd] (kP = 1 at 128 keys)
  E* sK = reinterpret_cast<E*>(smem);
  E* sV = sK + kKV;
  E* sQ = sV + kKV;          // [2 stages][kP][64][kLd]
  E* sdO = sQ + 2 * kTile;   // [2 stages][kP][64][kLd]
  float* sLse = reinterpret_cast<float*>(sdO + 2 * kTile);  // [2][64]
  float* sDelta = sLse + 2 * 64;                            // [2][64]
  int* sQf = reinterpret_cast<int*>(sDelta + 2 * 64);       // [2][64]
  int* sKf = sQf + 2 * 64;                                  // [kKB]
  float* sGate = reinterpret_cast<float*>(sKf + kKB);       // fused: [2][64]
  float* sRed = sGate + 2 * 64;                             // fused: [warps][64]
  E* sdS = reinterpret_cast<E*>(sRed + kWarps * 64);        // fused, kD = 64: [kKB keys][kLdS]
  __shared__ double freq[kD];

  const int kb = blockIdx.x, h = blockIdx.y, b = blockIdx.z;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
  const int j0 = kb * kKB, kcols = min(kKB, args.Nk - j0);
  const int2 range = args.k_ranges[kb];
  const int q_lo = range.x, q_hi = range.y;
  const int n_tiles = q_hi > q_lo ? (q_hi - q_lo + 63) / 64 : 0;
  const int64_t bh = static_cast<int64_t>(b) * args.H + h;
  const bool with_gate = kFused && args.gate != nullptr;

  auto load_q = [&](int tile, int stage) {
    const int i0 = q_lo + tile * 64;
    load_tile<E, kP, kD, 64, kNT>(sQ + stage * kTile, args.q, b, h, i0, q_hi);
    load_tile<E, kP, kD, 64, kNT>(sdO + stage * kTile, args.dout, b, h, i0, q_hi);
    load_vector<float, kNT>(sLse + stage * 64, args.lse + bh * args.Nq, i0, q_hi, 64);
    load_vector<float, kNT>(sDelta + stage * 64, args.delta + bh * args.Nq, i0, q_hi, 64);
    load_vector<int, kNT>(sQf + stage * 64, args.q_frame, i0, q_hi, 64);
    if (with_gate) {
      // plain loads (64 floats, off the critical path): visible after the __syncthreads
      // that also waits for this stage's copies; this stage was released by the last one
      for (int r = threadIdx.x; r < 64; r += kNT) {
        const int i = i0 + r;
        sGate[stage * 64 + r] = i >= q_hi ? 0.f
                                : args.gate_mode == 1 ? args.gate[bh]
                                                      : args.gate[(static_cast<int64_t>(b) * args.Nq + i) * args.H + h];
      }
    }
  };
  load_tile<E, kP, kD, kKB, kNT>(sK, args.k, b, h, j0, args.Nk);
  load_tile<E, kP, kD, kKB, kNT>(sV, args.v, b, h, j0, args.Nk);
  load_vector<int, kNT>(sKf, args.k_frame, j0, args.Nk, kKB);
  if (n_tiles > 0) load_q(0, 0);
  cp_async_commit();
  fill_freq<kNT>(freq, args.k_rope, kD < args.D ? kD : args.D);

  float dk[1][kDT][4], dv[1][kDT][4];
#pragma unroll
  for (int dt = 0; dt < kDT; ++dt)
#pragma unroll
    for (int e = 0; e < 4; ++e) dk[0][dt][e] = dv[0][dt][e] = 0.f;
  const int warp_row = warp * 16;  // this warp's 16 keys
  // fused: this warp's 16 key rows of dSᵀ (C fragments) → a [kKB keys][kLdS] tile as E
  auto store_ds = [&](E* tile, const float (&ds)[1][8][4]) {
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int half = 0; half < 2; ++half)
        *reinterpret_cast<uint32_t*>(tile + (warp_row + g + 8 * half) * kLdS + nt * 8 + 2 * t) =
            pack2<E>(ds[0][nt][2 * half], ds[0][nt][2 * half + 1]);
  };
  const float es = args.exp_scale;

  for (int it = 0; it < n_tiles; ++it) {
    const int stage = it & 1;
    const int i0 = q_lo + it * 64, qrows = min(64, q_hi - i0);
    if (it + 1 < n_tiles) {
      load_q(it + 1, stage ^ 1);
      cp_async_commit();
      cp_async_wait<1>();
    } else {
      cp_async_wait<0>();
    }
    __syncthreads();
    const E* q_s = sQ + stage * kTile;
    const E* do_s = sdO + stage * kTile;
    const float* lse_s = sLse + stage * 64;
    const float* delta_s = sDelta + stage * 64;
    const int* qf = sQf + stage * 64;

    // Sᵀ = K qᵀ: rows are this warp's keys, columns the tile's 64 queries.
    float s[1][8][4];
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) s[0][nt][e] = 0.f;
    gemm_abt<E, kP, 1, kD>(s, sK + warp_row * kLd, kKB * kLd, q_s, 64 * kLd);
    const bool full = qrows == 64 && kcols == kKB && visible(qf[0], sKf[kKB - 1], args.window) &&
                      visible(qf[63], sKf[0], args.window);
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const int jr = warp_row + g + 8 * (e >> 1);
        const int ic = nt * 8 + 2 * t + (e & 1);
        float p = exp2f(fmaf(s[0][nt][e], es, -lse_s[ic] * kLog2e));
        // masked entries may have overflowed (lse = −inf rows): select, don't multiply
        if (!full && !(jr < kcols && ic < qrows && visible(qf[ic], sKf[jr], args.window))) p = 0.f;
        s[0][nt][e] = p;
      }
    if constexpr (!kFused) gemm_pv<E, kP, 1, kD>(dv, s, do_s, 64 * kLd);  // dV += Pᵀ dO'
    float dp[1][8][4];
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) dp[0][nt][e] = 0.f;
    gemm_abt<E, kP, 1, kD>(dp, sV + warp_row * kLd, kKB * kLd, do_s, 64 * kLd);  // dPᵀ = V dOᵀ
    if constexpr (kFused) {
      const float* g_s = sGate + stage * 64;
      if (with_gate) {
        // d gate partials: Σ over this warp's 16 keys of P·dP (raw dO) per query column;
        // the lanes of one t hold the same columns for keys g and g + 8
#pragma unroll
        for (int nt = 0; nt < 8; ++nt)
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            float v = s[0][nt][e] * dp[0][nt][e] + s[0][nt][e + 2] * dp[0][nt][e + 2];
            v += __shfl_xor_sync(0xffffffffu, v, 4);
            v += __shfl_xor_sync(0xffffffffu, v, 8);
            v += __shfl_xor_sync(0xffffffffu, v, 16);
            if (g == 0) sRed[warp * 64 + nt * 8 + 2 * t + e] = v;
          }
      }
#pragma unroll
      for (int nt = 0; nt < 8; ++nt)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int ic = nt * 8 + 2 * t + (e & 1);
          const float gi = with_gate ? g_s[ic] : 1.f;
          dp[0][nt][e] = s[0][nt][e] * fmaf(gi, dp[0][nt][e], -delta_s[ic]);  // dSᵀ
          s[0][nt][e] *= gi;
        }
      gemm_pv<E, kP, 1, kD>(dv, s, do_s, 64 * kLd);  // dV += (g∘P)ᵀ dO
    } else {
#pragma unroll
      for (int nt = 0; nt < 8; ++nt)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int ic = nt * 8 + 2 * t + (e & 1);
          dp[0][nt][e] = s[0][nt][e] * (dp[0][nt][e] - delta_s[ic]);  // dSᵀ
        }
    }
    if constexpr (kFused && !C::kDsInStage) store_ds(sdS, dp);
    gemm_pv<E, kP, 1, kD>(dk, dp, q_s, 64 * kLd);  // dK += dSᵀ q
    if constexpr (kFused) {
      E* const ds_tile = C::kDsInStage ? sdO + stage * kTile : sdS;
      if constexpr (C::kDsInStage) {
        __syncthreads();  // every warp is done with this stage's dO: its tile takes dSᵀ
        store_ds(ds_tile, dp);
      }
      __syncthreads();  // dSᵀ and the d-gate partials of all warps are in shared memory
      if (with_gate && threadIdx.x < qrows) {
        const int r = threadIdx.x;
        float v = sRed[r];
#pragma unroll
        for (int w = 1; w < kWarps; ++w) v += sRed[w * 64 + r];
        atomicAdd(args.dgate_rows + (static_cast<int64_t>(b) * args.Nq + i0 + r) * args.H + h, v);
      }
      // dQ[16 query rows, columns] = dS[rows, kKB keys] · K[kKB keys, columns]: A is read
      // transposed from the [key][query] tile, B (K, [key][channel]) as in gemm_pv. Warp w
      // takes query rows 16·(w % 4) and, with 8 warps, column half w / 4; in passes of at
      // most 64 columns (32 accumulators live, not 64, at kD = 128).
      constexpr int kColGroups = kWarps / 4, kGroupCols = kD / kColGroups;
      constexpr int kPassCols = kGroupCols < 64 ? kGroupCols : 64, kPassN8 = kPassCols / 8;
      // (with 4 warps these are warp_row and 0 as constants of the code, not warp % 4 and
      // warp / 4: ptxas otherwise keeps the column offsets in registers and spills)
      const int dq_row = kWarps == 4 ? warp_row : (warp % 4) * 16;
      const int dq_col0 = kColGroups == 1 ? 0 : (warp / 4) * kGroupCols;
      const int a_k = (lane & 7) + ((lane >> 4) << 3), a_q = ((lane >> 3) & 1) << 3;
      const int b_row = lane & 15, b_col = (lane >> 4) << 3;
      float* dq_rows = args.dq_accum + (static_cast<int64_t>(b) * args.Nq + i0) * args.H * kD + h * kD;
#pragma unroll
      for (int c0 = dq_col0; c0 < dq_col0 + kGroupCols; c0 += kPassCols) {
        float acc[kPassN8][4];
#pragma unroll
        for (int dt = 0; dt < kPassN8; ++dt)
#pragma unroll
          for (int e = 0; e < 4; ++e) acc[dt][e] = 0.f;
#pragma unroll
        for (int kk = 0; kk < kKB / 16; ++kk) {
          uint32_t af[4];
          ldsm_x4_trans(af, ds_tile + (kk * 16 + a_k) * kLdS + dq_row + a_q);
#pragma unroll
          for (int dtp = 0; dtp < kPassN8 / 2; ++dtp) {
            uint32_t bf[4];
            ldsm_x4_trans(bf, sK + (kk * 16 + b_row) * kLd + c0 + dtp * 16 + b_col);
            mma<E>(acc[2 * dtp], af, bf[0], bf[1]);
            mma<E>(acc[2 * dtp + 1], af, bf[2], bf[3]);
          }
        }
        add_dq_rows<kPassN8>(dq_rows, acc, dq_row, qrows, args.H * kD, c0);
      }
    }
    __syncthreads();
  }
  cp_async_wait<0>();
  __syncthreads();

  float* sDK = reinterpret_cast<float*>(smem);
  float* sDV = sDK + kKB * Geom<kD>::kLdF;
  const float kmul[1][2] = {{args.dk_scale, args.dk_scale}};
  const float one[1][2] = {{1.f, 1.f}};
  stage_rows<1, kD>(sDK + warp_row * Geom<kD>::kLdF, dk, kmul);
  stage_rows<1, kD>(sDV + warp_row * Geom<kD>::kLdF, dv, one);
  __syncthreads();
  const Rope none{nullptr, {0, 0, 0}, 0.0};
  write_rows<T, kD, kNT>(static_cast<T*>(args.dk), sDK, kcols, b, j0, h, args.Nk, args.H, args.D, args.k_rope, freq);
  write_rows<T, kD, kNT>(static_cast<T*>(args.dv), sDV, kcols, b, j0, h, args.Nk, args.H, args.D, none, nullptr);
}

// ---------------------------------------------------------------------------------------
// Backward: dQ (and o_attn for d head_gate) per query block

template <typename T, int kD>
__global__ void __launch_bounds__(kThreads) dq_kernel(const BwdArgs args) {
  using C = BwdConfig<T, kD>;
  using E = typename C::E;
  constexpr int kP = C::kP, kLd = C::kLd, kDT = Geom<kD>::kDT, kTile = C::kTile;
  extern __shared__ __align__(16) unsigned char smem[];
  E* sQ = reinterpret_cast<E*>(smem);
  E* sdO = sQ + kTile;
  E* sK = sdO + kTile;      // [2 stages][kP][64][kLd]
  E* sV = sK + 2 * kTile;   // [2 stages][kP][64][kLd]
  int* sKf = reinterpret_cast<int*>(sV + 2 * kTile);  // [2][64]
  int* sQf = sKf + 2 * 64;                            // [64]
  __shared__ double freq[kD];

  const int qb = blockIdx.x, h = blockIdx.y, b = blockIdx.z;
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
  const int i0 = qb * 64, rows = min(64, args.Nq - i0);
  const int2 range = args.q_ranges[qb];
  const int lo = range.x, hi = range.y;
  const int n_tiles = hi > lo ? (hi - lo + kBN - 1) / kBN : 0;
  const int64_t bh = static_cast<int64_t>(b) * args.H + h;
  const bool with_gate = args.dgate_rows != nullptr;

  auto load_kv = [&](int tile, int stage) {
    const int j0 = lo + tile * kBN;
    load_tile<E, kP, kD, kBN>(sK + stage * kTile, args.k, b, h, j0, hi);
    load_tile<E, kP, kD, kBN>(sV + stage * kTile, args.v, b, h, j0, hi);
    load_vector(sKf + stage * kBN, args.k_frame, j0, hi, kBN);
  };
  load_tile<E, kP, kD, 64>(sQ, args.q, b, h, i0, args.Nq);
  load_tile<E, kP, kD, 64>(sdO, args.dout, b, h, i0, args.Nq);
  load_vector(sQf, args.q_frame, i0, args.Nq, 64);
  if (n_tiles > 0) load_kv(0, 0);
  cp_async_commit();
  fill_freq<kThreads>(freq, args.q_rope, kD < args.D ? kD : args.D);

  const int warp_row = warp * 16;
  float lse2[2], delta[2];
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const int r = warp_row + g + 8 * half;
    lse2[half] = r < rows ? args.lse[bh * args.Nq + i0 + r] * kLog2e : 0.f;
    delta[half] = r < rows ? args.delta[bh * args.Nq + i0 + r] : 0.f;
  }
  float dq[1][kDT][4], oa[1][kDT][4];
#pragma unroll
  for (int dt = 0; dt < kDT; ++dt)
#pragma unroll
    for (int e = 0; e < 4; ++e) dq[0][dt][e] = oa[0][dt][e] = 0.f;
  const float es = args.exp_scale;

  for (int it = 0; it < n_tiles; ++it) {
    const int stage = it & 1;
    const int j0 = lo + it * kBN, cols = min(kBN, hi - j0);
    if (it + 1 < n_tiles) {
      load_kv(it + 1, stage ^ 1);
      cp_async_commit();
      cp_async_wait<1>();
    } else {
      cp_async_wait<0>();
    }
    __syncthreads();
    const E* k_s = sK + stage * kTile;
    const E* v_s = sV + stage * kTile;
    const int* kf = sKf + stage * kBN;

    float s[1][8][4];
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) s[0][nt][e] = 0.f;
    gemm_abt<E, kP, 1, kD>(s, sQ + warp_row * kLd, 64 * kLd, k_s, 64 * kLd);
    const bool full = rows == 64 && cols == kBN && visible(sQf[0], kf[kBN - 1], args.window) &&
                      visible(sQf[63], kf[0], args.window);
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const int r = warp_row + g + 8 * (e >> 1);
        const int c = nt * 8 + 2 * t + (e & 1);
        float p = exp2f(fmaf(s[0][nt][e], es, -lse2[e >> 1]));
        if (!full && !(r < rows && c < cols && visible(sQf[r], kf[c], args.window))) p = 0.f;
        s[0][nt][e] = p;
      }
    if (with_gate) gemm_pv<E, kP, 1, kD>(oa, s, v_s, 64 * kLd);  // o_attn = P V
    float dp[1][8][4];
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) dp[0][nt][e] = 0.f;
    gemm_abt<E, kP, 1, kD>(dp, sdO + warp_row * kLd, 64 * kLd, v_s, 64 * kLd);  // dP = dO' Vᵀ
#pragma unroll
    for (int nt = 0; nt < 8; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) dp[0][nt][e] = s[0][nt][e] * (dp[0][nt][e] - delta[e >> 1]);  // dS
    gemm_pv<E, kP, 1, kD>(dq, dp, k_s, 64 * kLd);  // dQ += dS K
    __syncthreads();
  }
  cp_async_wait<0>();
  __syncthreads();

  if (with_gate) {
    // d gate(b, i, h) = Σ_c dO[i, c] · o_attn[i, c], with the incoming dO in full precision.
    const T* dO = static_cast<const T*>(args.dout_raw);
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int r = warp_row + g + 8 * half;
      float acc = 0.f;
      if (r < rows) {
        const T* row = dO + ((static_cast<int64_t>(b) * args.Nq + i0 + r) * args.H + h) * args.D;
#pragma unroll
        for (int dt = 0; dt < kDT; ++dt)
#pragma unroll
          for (int e = 0; e < 2; ++e) {
            const int c = dt * 8 + 2 * t + e;
            if (c < args.D) acc += to_float(row[c]) * oa[0][dt][2 * half + e];
          }
      }
      acc = quad_sum(acc);
      if (t == 0 && r < rows) args.dgate_rows[(static_cast<int64_t>(b) * args.Nq + i0 + r) * args.H + h] = acc;
    }
  }
  float* sDQ = reinterpret_cast<float*>(smem);
  const float qmul[1][2] = {{args.dq_scale, args.dq_scale}};
  stage_rows<1, kD>(sDQ + warp_row * Geom<kD>::kLdF, dq, qmul);
  __syncthreads();
  write_rows<T, kD>(static_cast<T*>(args.dq), sDQ, rows, b, i0, h, args.Nq, args.H, args.D, args.q_rope, freq);
}

// ---------------------------------------------------------------------------------------
// Launchers

template <typename Kernel>
void set_smem(Kernel kernel, size_t bytes) {
  if (bytes > 48 * 1024)
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(bytes)));
}

template <typename T, int kD, int kMT, int kNT = kThreads, int kKS = kBN>
void forward_for(const FwdArgs& args, cudaStream_t stream) {
  using C = FwdConfig<T, kD, kMT, kNT, kKS>;
  auto kernel = fwd_kernel<T, kD, kMT, kNT, kKS>;
  set_smem(kernel, C::kSmem);
  const dim3 grid((args.Nq + C::kBM - 1) / C::kBM, args.H, args.B);
  kernel<<<grid, kNT, C::kSmem, stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// One block of `threads` per `block_rows` rows of `rows` (keys for dK/dV, queries for dQ) ×
// head × batch.
template <typename Args>
void launch_row_blocks(void (*kernel)(Args), int rows, size_t smem, const Args& args, cudaStream_t stream,
                       int block_rows = 64, int threads = kThreads) {
  if (rows <= 0) return;
  set_smem(kernel, smem);
  kernel<<<dim3((rows + block_rows - 1) / block_rows, args.H, args.B), threads, smem, stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// key_block: keys per block of the fused kernel (64, or 128 at kD = 64; args.k_ranges is
// planned for it). The deterministic kernels take 64.
template <typename T, int kD>
void backward_for(const BwdArgs& args, int key_block, cudaStream_t stream) {
  using C = BwdConfig<T, kD>;
  static_assert(kBN == 64 && kBackwardBlock == 64, "the backward's blocks are 64 rows");
  if constexpr (C::kP == 1) {
    if (args.dq_accum != nullptr) {  // fused: one kernel, dQ by atomics (the host zeroed it)
      if constexpr (kD == 64) {
        if (key_block == 128) {
          launch_row_blocks(dkdv_kernel<T, kD, true, 128>, args.Nk, FusedBwdConfig<T, kD, 128>::kSmem, args,
                            stream, 128, 256);
          return;
        }
      }
      TORCH_CHECK(key_block == 64, "local_attention_bwd: 128-key blocks are a D = 64 kernel");
      launch_row_blocks(dkdv_kernel<T, kD, true>, args.Nk, FusedBwdConfig<T, kD, 64>::kSmem, args, stream);
      return;
    }
  }
  TORCH_CHECK(args.dq_accum == nullptr, "local_attention_bwd: the fused backward takes bf16/fp16");
  TORCH_CHECK(key_block == 64, "local_attention_bwd: the deterministic kernels take 64-key blocks");
  launch_row_blocks(dkdv_kernel<T, kD, false>, args.Nk, C::kSmem, args, stream);
  launch_row_blocks(dq_kernel<T, kD>, args.Nq, C::kSmem, args, stream);
}

}  // namespace kernels

// Entry points, explicitly instantiated once per dtype (local_attention_{bf16,fp16,fp32}.cu).
// 128-row query blocks (m_tiles = 2) only for bf16/fp16 (fp32's split operands double the
// shared memory; not a fast path). D = 64: 4 warps of two m-tiles. D = 128 (fwd128, see
// local_attention.cuh; default: m2): m2 = 4 warps of two m-tiles that take each
// 64-key tile in two softmax steps of 32 keys — the 16×128 output accumulators of two
// m-tiles next to a full 64-key score tile spilled 212 bytes; with 32-key steps ptxas gives
// 254 registers, no spill — or w8 = 8 warps of one m-tile (170 registers). Two m-tiles per
// warp read each K and V fragment from shared memory once for 32 query rows instead of 16;
// at one m-tile those ldmatrix reads cost more shared-memory cycles than the mma's they
// feed (benchmarks/NOTES.md).
template <typename T>
void launch_forward(const FwdArgs& args, int head_dim_pad, int m_tiles, Fwd128 fwd128, cudaStream_t stream) {
  constexpr bool kHalfWidth = !std::is_same_v<T, float>;
  constexpr int kTwo = kHalfWidth ? 2 : 1;
  const bool rows128 = kHalfWidth && m_tiles == 2;
  if (head_dim_pad == 64) {
    if (rows128) kernels::forward_for<T, 64, kTwo>(args, stream);
    else kernels::forward_for<T, 64, 1>(args, stream);
    return;
  }
  if constexpr (kHalfWidth) {
    if (rows128 && fwd128 == Fwd128::kEightWarps) return kernels::forward_for<T, 128, 1, 2 * kernels::kThreads>(args, stream);
    if (rows128) return kernels::forward_for<T, 128, 2, kernels::kThreads, 32>(args, stream);
  }
  kernels::forward_for<T, 128, 1>(args, stream);
}


template <typename T>
void launch_backward(const BwdArgs& args, int head_dim_pad, int key_block, cudaStream_t stream) {
  if (head_dim_pad == 64) kernels::backward_for<T, 64>(args, key_block, stream);
  else kernels::backward_for<T, 128>(args, key_block, stream);
}

}  // namespace horizonstream::cuda::la
