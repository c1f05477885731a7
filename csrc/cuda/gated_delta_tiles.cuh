// Tile helpers of the chunked gated-delta CUDA kernels (gated_delta.cu): 64×64 fp32 tiles in
// shared memory, multiplied on the tensor cores with mma.sync m16n8k8 TF32 by a block of
// 256 threads, plus the fp64 cumulative gate of one chunk.
//
// Accumulator ownership (the same for every product here): the 8 warps split a 64×64 output
// into 16×32 strips, warp w owning rows 16·(w/2)… and columns 32·(w%2)…; a thread holds
// acc[n][r] for n-tile n (8 columns) and register r of the PTX m16n8 C fragment
// (r = 0, 1: row `grp`; r = 2, 3: row grp + 8; column 2·tig + (r & 1)).
#pragma once

#include <cstdint>

namespace horizonstream::cuda::gd {

constexpr int kC = 64;         // tokens per chunk, and the K / V tile edge
constexpr int kLd = kC + 4;    // padded row stride: 68 ≡ 4 (mod 32) spreads fragment reads
constexpr int kTF = kC * kLd;  // floats (or doubles) of one padded tile
constexpr int kThreads = 256;

struct Frag {
  int warp, lane, grp, tig, r0, c0;
};

// kN: n-tiles (8 columns) per warp. 4 is the 64×64 layout above; the narrow state pass of
// gated_delta.cu takes 64×16 outputs with kN = 1 (warp w: rows 16·(w/2)…, columns 8·(w%2)…).
template <int kN = 4>
__device__ __forceinline__ Frag frag() {
  Frag f;
  f.warp = static_cast<int>(threadIdx.x) >> 5;
  f.lane = static_cast<int>(threadIdx.x) & 31;
  f.grp = f.lane >> 2;
  f.tig = f.lane & 3;
  f.r0 = (f.warp >> 1) * 16;
  f.c0 = (f.warp & 1) * 8 * kN;
  return f;
}

// Row / column of accumulator element (n, r) of this thread.
__device__ __forceinline__ int acc_row(const Frag& f, int r) { return f.r0 + f.grp + ((r >> 1) << 3); }
__device__ __forceinline__ int acc_col(const Frag& f, int n, int r) {
  return f.c0 + 8 * n + 2 * f.tig + (r & 1);
}

using Acc = float[4][4];
template <int kN>
using AccN = float[kN][4];

template <int kN>
__device__ __forceinline__ void zero(AccN<kN>& a) {
#pragma unroll
  for (int n = 0; n < kN; ++n)
#pragma unroll
    for (int r = 0; r < 4; ++r) a[n][r] = 0.f;
}

__device__ __forceinline__ uint32_t tf32(float x) {
  uint32_t u;
  asm("cvt.rna.tf32.f32 %0, %1;" : "=r"(u) : "f"(x));
  return u;
}

__device__ __forceinline__ void mma8(float (&d)[4], const uint32_t (&a)[4], const uint32_t (&b)[2]) {
  asm volatile(
      "mma.sync.aligned.m16n8k8.row.col.f32.tf32.tf32.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b[0]), "r"(b[1]));
}

// A fragment's fp32 values as TF32 hi and, for kPrecise, lo = TF32(x − hi).
template <bool kPrecise, int N>
__device__ __forceinline__ void split_tf32(const float (&x)[N], uint32_t (&hi)[N], uint32_t (&lo)[N]) {
#pragma unroll
  for (int e = 0; e < N; ++e) {
    hi[e] = tf32(x[e]);
    if constexpr (kPrecise) lo[e] = tf32(x[e] - __uint_as_float(hi[e]));
  }
}

// d += a·b from split fragments: kPrecise adds the three significant products (≈ fp32
// accuracy; lo·lo is below fp32 rounding), small terms first; otherwise hi·hi alone.
template <bool kPrecise>
__device__ __forceinline__ void mma_pre(float (&d)[4], const uint32_t (&ah)[4], const uint32_t (&al)[4],
                                        const uint32_t (&bh)[2], const uint32_t (&bl)[2]) {
  if constexpr (kPrecise) {
    mma8(d, al, bh);
    mma8(d, ah, bl);
  }
  mma8(d, ah, bh);
}

// d += a·b with operands given in fp32. kPrecise splits both into TF32 hi + lo (used for
// fp32 and fp16 inputs, whose 11+ mantissa bits one TF32 rounding would halve); bf16 inputs
// carry fewer bits than TF32 and take a single product.
template <bool kPrecise>
__device__ __forceinline__ void mma_split(float (&d)[4], const float (&af)[4], const float (&bf)[2]) {
  uint32_t ah[4], al[4], bh[2], bl[2];
  split_tf32<kPrecise>(af, ah, al);
  split_tf32<kPrecise>(bf, bh, bl);
  mma_pre<kPrecise>(d, ah, al, bh, bl);
}

// acc += op(A)·op(B) over p ∈ [0, depth) (a multiple of 8): op(A)[r][p] = A[r][p] or (TA)
// A[p][r]; op(B)[p][c] = B[p][c] or (TB) B[c][p]. All tiles have row stride kLd.
template <bool TA, bool TB, bool kPrecise, int kN = 4>
__device__ __forceinline__ void mma_tile(AccN<kN>& acc, const float* A, const float* B, int depth = kC) {
  const Frag f = frag<kN>();
  auto a_at = [&](int r, int p) { return TA ? A[p * kLd + r] : A[r * kLd + p]; };
  auto b_at = [&](int p, int c) { return TB ? B[c * kLd + p] : B[p * kLd + c]; };
#pragma unroll 2
  for (int p = 0; p < depth; p += 8) {
    const float af[4] = {a_at(f.r0 + f.grp, p + f.tig), a_at(f.r0 + f.grp + 8, p + f.tig),
                         a_at(f.r0 + f.grp, p + f.tig + 4), a_at(f.r0 + f.grp + 8, p + f.tig + 4)};
    uint32_t ah[4], al[4];  // split once per k-step, not once per n-tile
    split_tf32<kPrecise>(af, ah, al);
#pragma unroll
    for (int n = 0; n < kN; ++n) {
      const int c = f.c0 + 8 * n + f.grp;
      const float bf[2] = {b_at(p + f.tig, c), b_at(p + f.tig + 4, c)};
      uint32_t bh[2], bl[2];
      split_tf32<kPrecise>(bf, bh, bl);
      mma_pre<kPrecise>(acc[n], ah, al, bh, bl);
    }
  }
}

template <int kN>
__device__ __forceinline__ void store_acc(const AccN<kN>& acc, float* dst) {
  const Frag f = frag<kN>();
#pragma unroll
  for (int n = 0; n < kN; ++n)
#pragma unroll
    for (int r = 0; r < 4; ++r) dst[acc_row(f, r) * kLd + acc_col(f, n, r)] = acc[n][r];
}

// Keeps column < row (strict) or column ≤ row.
__device__ __forceinline__ void mask_lower(Acc& acc, bool strict) {
  const Frag f = frag();
#pragma unroll
  for (int n = 0; n < 4; ++n)
#pragma unroll
    for (int r = 0; r < 4; ++r) {
      const int row = acc_row(f, r), col = acc_col(f, n, r);
      if (strict ? col >= row : col > row) acc[n][r] = 0.f;
    }
}

// The UT transform's triangular solve by register tiles (HORIZONSTREAM_GD_SOLVE=tiled), shared
// by gd_prep16 (128 threads) and the fp32-gate transforms (256): block row bi of Tinv = (I +
// P')⁻¹, rows r0 … r0 + 15 (r0 = 16 bi) and columns 0 … r0 − 1, is X = P'[rows, :r0] Tinv[:r0,
// :r0], then Tinv[rows, :r0] = −Tinv[rows, rows] X. Thread t takes kRows = 256 / kNThreads rows
// (kRows · (t / 16) …) and the bi columns t % 16 + 16 j, so that a step m loads kRows + bi values
// for kRows · bi independent fma chains, where the row form loads 2 per fma. Each output's terms
// are added in the row form's order (m ascending, one fma each): the same values bit for bit.
// A warp's rows of P' fall in distinct banks (stride 68 ≡ 4 mod 32) and its 16 columns of Tinv
// and X are consecutive: one wavefront per load. P' in sP and Tinv in sT, [64][kLd]; sX: this
// block row's 16 rows of X, stride kLd. Ends with a barrier.
//
// x[r][j] += Σ_{m < kN} a[r·kLd + m] · b[m·kLd + cg + 16 j] (kUnroll: the m loop's unrolling)
template <int kRows, int kBi, int kN, int kUnroll>
__device__ __forceinline__ void tile_products(float (&x)[kRows][kBi], const float* a, const float* b, int cg) {
#pragma unroll kUnroll
  for (int m = 0; m < kN; ++m) {
    float p[kRows];
#pragma unroll
    for (int r = 0; r < kRows; ++r) p[r] = a[r * kLd + m];
#pragma unroll
    for (int j = 0; j < kBi; ++j) {
      const float tv = b[m * kLd + cg + 16 * j];
#pragma unroll
      for (int r = 0; r < kRows; ++r) x[r][j] += p[r] * tv;
    }
  }
}
template <int kBi, int kNThreads>
__device__ __forceinline__ void block_row_tiled(const float* sP, float* sT, float* sX) {
  static_assert(256 % kNThreads == 0 && kNThreads >= 16, "16 rows × 16 column groups over the threads");
  constexpr int kRows = 256 / kNThreads, r0 = 16 * kBi;
  const int tid = static_cast<int>(threadIdx.x), i0 = kRows * (tid / 16), cg = tid % 16;
  float x[kRows][kBi];
  auto zero_x = [&] {
#pragma unroll
    for (int r = 0; r < kRows; ++r)
#pragma unroll
      for (int j = 0; j < kBi; ++j) x[r][j] = 0.f;
  };
  zero_x();
  tile_products<kRows, kBi, r0, 4>(x, sP + (r0 + i0) * kLd, sT, cg);
#pragma unroll
  for (int r = 0; r < kRows; ++r)
#pragma unroll
    for (int j = 0; j < kBi; ++j) sX[(i0 + r) * kLd + cg + 16 * j] = x[r][j];
  __syncthreads();
  zero_x();
  tile_products<kRows, kBi, 16, 16>(x, sT + (r0 + i0) * kLd + r0, sX, cg);
#pragma unroll
  for (int r = 0; r < kRows; ++r)
#pragma unroll
    for (int j = 0; j < kBi; ++j) sT[(r0 + i0 + r) * kLd + cg + 16 * j] = -x[r][j];
  __syncthreads();
}

}  // namespace horizonstream::cuda::gd
