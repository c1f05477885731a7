// The UT transform of chunk_gated_delta (gd_prep_kernel's job) on bf16 tensor cores, for bf16
// inputs with K = 64 and V a multiple of 8 (HORIZONSTREAM_GD_PREP=auto, the default, or bf16). Included by
// gated_delta.cu only; it writes exactly gd_prep_kernel's fp32 scratch (the same layout, rows
// ≥ L zero, Tinv's e_i), so the state and output passes and the backward read it unchanged.
//
// Why a second kernel: run 6/7's profiles put gd_prep_kernel at 1.57 of the 2.83 ms of the
// release forward (1, 35490, 16, 64, 64), against a floor of ~0.36 ms for its bytes (8,880
// blocks of one (chunk, head), each reading q, k, v, g once and writing qe, kdec, W, U, A, γ).
// That kernel stages every tile in fp32 (element-wise conversion), forms the cumulative gate
// in fp64, feeds TF32 m16n8k8 from scalar shared loads, and holds 104 KB of shared memory (2
// blocks per SM), so it waits on latency. Here, per (chunk, head), 4 warps:
//   - q, k, v arrive by 16-byte cp.async as bf16 tiles, the gate as fp32; the gate is scanned
//     in place in fp32 relative to the chunk start (gla_mma16.cuh's two-level scan);
//   - the pair products M = (K ⊙ e^b)(K ⊙ e^{−b})ᵀ and A = (Q ⊙ e^b)(K ⊙ e^{−b})ᵀ (causal) are
//     mma.sync m16n8k16 on bf16 fragments read by ldmatrix from the raw tiles, with the decay
//     applied to the fragments in registers: warp w owns rows 16w…16w+15 and factors
//     e^{b_i − b_j} = e^{b_i − r_w} · e^{r_w − b_j} with its own reference r_w = b_{16w−1}
//     (0 for w = 0): the row factor ≤ 1 and the column factor ≤ 1 outside the warp's
//     diagonal 16×16 block for non-positive gates (as gd_prep_kernel's blocked factorisation,
//     whose per-block references this is), so no staged column-scaled copies are needed;
//   - Tinv = (I + diag(β) M)⁻¹ by 16×16 blocks in fp32 (gd_prep_kernel's order);
//   - W = Tinv diag(β) (K ⊙ e^b) and U = Tinv diag(β) V as bf16 products with Tinv diag(β)
//     split into bf16 hi + lo (two products: Tinv keeps ~16 bits, the other operand is K ⊙ e^b
//     rounded to bf16 once, or V, exact);
//   - 74 KB of shared memory (73,984 B), so 3 blocks per SM.
// Chunks whose factors would leave e^{60} (or are NaN) take the exact pairwise form of M and A
// (an exp per pair and channel, fp32), as in gd_prep_kernel.
//
// Rounding against gd_prep_kernel's bf16 path (TF32 products): the factored operands of M and
// A are bf16 (2⁻⁹ relative, against TF32's 2⁻¹¹), as are K ⊙ e^b in W. The emulation of these
// roundings (benchmarks/emulate_gd_state_rounding.py, "bf16 operands in the prep") keeps o
// within the bf16 test bounds at the release length; the CUDA tests check this kernel against
// the fp64 recurrence and against gd_prep_kernel's scratch.
#pragma once

#include <cuda_bf16.h>

#include <cstdint>
#include <type_traits>

#include "cuda/gated_delta_tiles.cuh"
#include "cuda/gla_mma16.cuh"
#include "cuda/mma16.cuh"

namespace horizonstream::cuda::gdprep16 {

namespace t16 = horizonstream::cuda::gla16;
namespace m16 = horizonstream::cuda::mma16;
using E = __nv_bfloat16;

constexpr int kC = 64;            // tokens per chunk, and K
constexpr int kNT = 128;          // 4 warps
constexpr int kLd = t16::kLd;     // bf16 row stride (72)
constexpr int kLdB = t16::kLdB;   // fp32 row stride (68)
constexpr float kMaxFactorExp = 60.f;

// Shared memory (bytes), regions reused as the kernel goes:
//   R1: the gate, scanned in place into b (fp32 [64][68]); then the solve's buffer X (the
//       block-row forms' 16 rows, the mma form's 32: fp32 [32][68]); then Tinv diag(β) as bf16
//       hi, lo ([64][72] each);
//   k: bf16 [64][72], raw for the pair products, then K ⊙ e^b for W;
//   v: bf16 [64][72], one 64-column tile of V at a time;
//   R4: q (bf16 [64][72]) for the pair products, then P' = diag(β) M (fp32 [64][68]);
//   T: Tinv (fp32 [64][68]);
//   the segment totals of the gate scan (fp32 [4][64]), the references r_w ([4][64]), β [64].
struct Smem {
  static constexpr size_t kTileF = sizeof(float) * kC * kLdB;  // 17,408
  static constexpr size_t kTileE = sizeof(E) * kC * kLd;       // 9,216
  static constexpr size_t kR1 = 0, kR1Bytes = 2 * kTileE > kTileF ? 2 * kTileE : kTileF;
  static constexpr size_t kK = kR1 + kR1Bytes, kV = kK + kTileE, kR4 = kV + kTileE;
  static constexpr size_t kT = kR4 + kTileF, kTot = kT + kTileF, kRef = kTot + sizeof(float) * 4 * kC;
  static constexpr size_t kBeta = kRef + sizeof(float) * 4 * kC;
  static constexpr size_t kBytes = kBeta + sizeof(float) * kC;
};
static_assert(3 * (Smem::kBytes + 1024) <= 228 * 1024, "three blocks per SM");
// The 4-blocks-per-SM layout (kSlim, HORIZONSTREAM_GD_PREP16_BLOCKS=4; the mma solve only):
//   R1: the gate, scanned in place into b; then Tinv (fp32 [64][68]), its rows 0–31 × columns 32–63
//       (the upper triangle, zero at the end) holding the solve's level-2 X meanwhile;
//   k, v: as above;
//   R4: q (bf16 [64][72]) beside the raw bf16 gate (the second [64][72]) for the loads and the pair
//       products; then P' (fp32 [64][68]); then Tinv diag(β) as bf16 hi, lo ([64][72] each);
//   the segment totals, the references, β as above.
// 56.6 KB: four blocks (and their 1 KB reservations) fit an SM's 228 KB, where Smem's 74 KB fit
// three; the register bound of __launch_bounds__(128, 4) is 128 (160 are used at 3).
struct SmemSlim {
  static constexpr size_t kR1 = 0, kK = kR1 + Smem::kTileF, kV = kK + Smem::kTileE, kR4 = kV + Smem::kTileE;
  static constexpr size_t kR4Bytes = 2 * Smem::kTileE, kT = kR1, kRaw = kR4 + Smem::kTileE;
  static constexpr size_t kTot = kR4 + kR4Bytes, kRef = kTot + sizeof(float) * 4 * kC;
  static constexpr size_t kBeta = kRef + sizeof(float) * 4 * kC;
  static constexpr size_t kBytes = kBeta + sizeof(float) * kC;
};
static_assert(4 * (SmemSlim::kBytes + 1024) <= 228 * 1024, "four blocks per SM");
static_assert(Smem::kTileF <= SmemSlim::kR4Bytes, "P' fits R4");
static_assert(32 * kLdB * sizeof(float) <= Smem::kR1Bytes, "X (the mma form's 32 rows) fits R1");
static_assert(kLdB == gd::kLd, "the fp32 tiles' stride is the one gd::block_row_tiled assumes");

// acc[nt][j] (this warp's 16 × 64 fragments) += Σ_c x_ic k_jc e^{b_ic − b_jc} for j ≤ i (the
// exact form; x = k for M, q for A), exponent in fp32.
__device__ __forceinline__ void pairwise(float (&acc)[8][4], const E* sx, const E* sk, const float* sb) {
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int row = t16::frag_row(j), col = t16::frag_col(nt, j);
      if (col > row) continue;
      float s = 0.f;
#pragma unroll 1
      for (int ch = 0; ch < kC; ch += 2) {
        const float2 xx = t16::load_pair(sx + row * kLd + ch), kk = t16::load_pair(sk + col * kLd + ch);
        const float2 bi = *reinterpret_cast<const float2*>(sb + row * kLdB + ch);
        const float2 bj = *reinterpret_cast<const float2*>(sb + col * kLdB + ch);
        s += xx.x * kk.x * __expf(bi.x - bj.x) + xx.y * kk.y * __expf(bi.y - bj.y);
      }
      acc[nt][j] += s;
    }
}

// Two bf16 of a fragment register times two factors, repacked.
__device__ __forceinline__ uint32_t scale_pair(uint32_t packed, float fx, float fy) {
  const float2 x = m16::unpack2<E>(packed);
  return m16::pack2<E>(x.x * fx, x.y * fy);
}

// The factored causal pair products of this warp's rows (see the file comment): am += M, aa +=
// Q Kᵀ (unscaled), over the n-tile pairs np ≤ warp. ref: this warp's r_w [64].
__device__ __forceinline__ void pair_products(float (&am)[8][4], float (&aa)[8][4], const E* sq, const E* sk,
                                              const float* sb, const float* ref) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
  const int g = lane >> 2, t = lane & 3;
  const int a_row = 16 * warp + (lane & 15), a_col = (lane >> 4) << 3;
  const int b_row = (lane & 7) + ((lane >> 4) << 3), b_col = ((lane >> 3) & 1) << 3;
#pragma unroll
  for (int ks = 0; ks < kC / 16; ++ks) {
    // A fragment registers: (row g, channels 2t, 2t+1), (g + 8, 2t…), (g, 2t + 8…), (g + 8, 2t + 8…)
    const int c_lo = ks * 16 + 2 * t, c_hi = c_lo + 8;
    const float2 r_lo = *reinterpret_cast<const float2*>(ref + c_lo);
    const float2 r_hi = *reinterpret_cast<const float2*>(ref + c_hi);
    float fa[8];
    {
      const int i0 = 16 * warp + g, i1 = i0 + 8;
      const float2 b00 = *reinterpret_cast<const float2*>(sb + i0 * kLdB + c_lo);
      const float2 b10 = *reinterpret_cast<const float2*>(sb + i1 * kLdB + c_lo);
      const float2 b01 = *reinterpret_cast<const float2*>(sb + i0 * kLdB + c_hi);
      const float2 b11 = *reinterpret_cast<const float2*>(sb + i1 * kLdB + c_hi);
      fa[0] = __expf(b00.x - r_lo.x), fa[1] = __expf(b00.y - r_lo.y);
      fa[2] = __expf(b10.x - r_lo.x), fa[3] = __expf(b10.y - r_lo.y);
      fa[4] = __expf(b01.x - r_hi.x), fa[5] = __expf(b01.y - r_hi.y);
      fa[6] = __expf(b11.x - r_hi.x), fa[7] = __expf(b11.y - r_hi.y);
    }
    uint32_t ak[4], aq[4];
    m16::ldsm_x4(ak, sk + a_row * kLd + ks * 16 + a_col);
    m16::ldsm_x4(aq, sq + a_row * kLd + ks * 16 + a_col);
#pragma unroll
    for (int r = 0; r < 4; ++r) {
      ak[r] = scale_pair(ak[r], fa[2 * r], fa[2 * r + 1]);
      aq[r] = scale_pair(aq[r], fa[2 * r], fa[2 * r + 1]);
    }
#pragma unroll
    for (int np = 0; np < 4; ++np) {
      if (np > warp) break;  // columns right of the warp's diagonal block: masked anyway
      uint32_t bk[4];
      m16::ldsm_x4(bk, sk + (np * 16 + b_row) * kLd + ks * 16 + b_col);
      // bk[0]: (key row 16np + g, channels c_lo…), bk[1]: (16np + g, c_hi…), bk[2], bk[3]: row + 8
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        const int j = np * 16 + 8 * half + g;
        const float2 bl = *reinterpret_cast<const float2*>(sb + j * kLdB + c_lo);
        const float2 bh = *reinterpret_cast<const float2*>(sb + j * kLdB + c_hi);
        bk[2 * half] = scale_pair(bk[2 * half], __expf(r_lo.x - bl.x), __expf(r_lo.y - bl.y));
        bk[2 * half + 1] = scale_pair(bk[2 * half + 1], __expf(r_hi.x - bh.x), __expf(r_hi.y - bh.y));
      }
      m16::mma<E>(am[2 * np], ak, bk[0], bk[1]);
      m16::mma<E>(am[2 * np + 1], ak, bk[2], bk[3]);
      m16::mma<E>(aa[2 * np], aq, bk[0], bk[1]);
      m16::mma<E>(aa[2 * np + 1], aq, bk[2], bk[3]);
    }
  }
}

// The solve's forms (HORIZONSTREAM_GD_SOLVE, the kernel's `solve` argument and bits 32–33 of the
// trace's SM word): along rows, by register tiles (the same values), or the off-diagonal blocks
// on tensor cores (off_diagonal_mma; values within fp32 rounding of the others).
constexpr int kSolveRows = 0, kSolveTiled = 1, kSolveMma = 2;

// One warp: acc[n] (the m16n8 C fragments of rows ra…ra+15, columns cb + 8n…) += A[ra + i][ka + p]
// · B[kb + p][cb + j] over p < 8·steps, fp32 tiles of row stride kLdB, as 3xTF32 products
// (gd::mma_pre<true>: hi·hi + hi·lo + lo·hi, ≈ fp32; lo·lo is below fp32's rounding).
// (B's fragment reads, rows tig and columns grp, meet 2-way bank conflicts at stride 68; A's are
// conflict-free. Few enough here not to matter: ≤ 4 k-steps of 2 n-tiles per warp and level.)
template <int kN>
__device__ __forceinline__ void warp_mma3(float (&acc)[kN][4], const float* A, int ra, int ka, const float* B, int kb,
                                          int cb, int steps) {
  const int lane = static_cast<int>(threadIdx.x) % 32, grp = lane >> 2, tig = lane & 3;
  const float* a0 = A + (ra + grp) * kLdB + ka + tig;
  const float* b0 = B + (kb + tig) * kLdB + cb + grp;
#pragma unroll 2
  for (int s = 0; s < steps; ++s, a0 += 8, b0 += 8 * kLdB) {
    const float af[4] = {a0[0], a0[8 * kLdB], a0[4], a0[8 * kLdB + 4]};
    uint32_t ah[4], al[4];
    gd::split_tf32<true>(af, ah, al);
#pragma unroll
    for (int n = 0; n < kN; ++n) {
      const float bf[2] = {b0[8 * n], b0[4 * kLdB + 8 * n]};
      uint32_t bh[2], bl[2];
      gd::split_tf32<true>(bf, bh, bl);
      gd::mma_pre<true>(acc[n], ah, al, bh, bl);
    }
  }
}

// acc's C fragments (rows r…r+15, columns c + 8n…) stored into a fp32 tile of stride kLdB, times sign.
template <int kN>
__device__ __forceinline__ void store_c_frags(float* dst, const float (&acc)[kN][4], int r, int c, float sign) {
  const int lane = static_cast<int>(threadIdx.x) % 32, grp = lane >> 2, tig = lane & 3;
#pragma unroll
  for (int n = 0; n < kN; ++n) {
    float* d = dst + (r + grp) * kLdB + c + 8 * n + 2 * tig;
    *reinterpret_cast<float2*>(d) = make_float2(sign * acc[n][0], sign * acc[n][1]);
    *reinterpret_cast<float2*>(d + 8 * kLdB) = make_float2(sign * acc[n][2], sign * acc[n][3]);
  }
}

// The off-diagonal blocks of Tinv = (I + P')⁻¹ once its four 16×16 diagonal blocks are in sT, by
// doubling (HORIZONSTREAM_GD_SOLVE=mma): for a block lower-triangular L = [[L00, 0], [L10, L11]]
// the inverse's lower block is −L11⁻¹ L10 L00⁻¹, and L10 is P''s block (I has none there). So
//   level 1, 16 → 32: Tinv[16:32, 0:16] and Tinv[48:64, 32:48], each −T_dd (P'_blk T_cc);
//   level 2, 32 → 64: Tinv[32:64, 0:32] = −Tinv[32:64, 32:64] (P'[32:64, 0:32] Tinv[0:32, 0:32]),
// two levels of two dependent products each on the tensor cores, where the block-row forms run
// three levels of scalar fma chains from shared memory (run 43's trace: the solve is 11.5–15 µs of a
// block's 31–41). The products skip the k-steps where a triangular factor is zero (level 1's
// first, by Tinv's diagonal block on the right; level 2's first by Tinv[0:32, 0:32] on the right,
// its second by Tinv[32:64, 32:64] on the left; level 1's second skips none).
// Warps: level 1, warp w takes block (w / 2) and its 8 columns w % 2 (X parked in the output's own
// cells of sT, zero until then; only this warp touches them); level 2, warp w the 16×16 tile
// (rows 32 + 16 (w / 2), columns 16 (w % 2)), X through sX ([32][kLdB]: the tile below needs the
// one above). Values: 3xTF32 products accumulated in fp32 on the tensor cores, so within fp32
// rounding of the row form's, not bit for bit. Ends with a barrier.
// kParked (the slim layout): sX is Tinv's own upper-right 32×32 quarter (sT + 32), zeroed again
// once level 2 has read it.
template <bool kParked = false>
__device__ __forceinline__ void off_diagonal_mma(const float* sP, float* sT, float* sX) {
  const int warp = static_cast<int>(threadIdx.x) / 32;
  {
    const int blk = warp >> 1, rr = 16 + 32 * blk, cb = 32 * blk + 8 * (warp & 1);
    float x[1][4] = {}, y[1][4] = {};
    // X = P'[rr.., cb..32 blk + 16) Tinv[.., cb..cb + 8): Tinv[k][c] = 0 for k < c
    warp_mma3<1>(x, sP, rr, cb, sT, cb, cb, (32 * blk + 16 - cb) / 8);
    store_c_frags<1>(sT, x, rr, cb, 1.f);
    __syncwarp();
    warp_mma3<1>(y, sT, rr, rr, sT, rr, cb, 2);  // Tinv[rr.., rr..rr + 16) X
    __syncwarp();                                // every lane's reads of X done
    store_c_frags<1>(sT, y, rr, cb, -1.f);
  }
  __syncthreads();
  {
    const int rt = warp >> 1, rr = 32 + 16 * rt, cb = 16 * (warp & 1);
    float x[2][4] = {}, y[2][4] = {};
    warp_mma3<2>(x, sP, rr, cb, sT, cb, cb, (32 - cb) / 8);  // P'[rr.., cb..32) Tinv[cb..32, cb..cb + 16)
    store_c_frags<2>(sX, x, 16 * rt, cb, 1.f);
    __syncthreads();
    warp_mma3<2>(y, sT, rr, 32, sX, 0, cb, 2 + 2 * rt);  // Tinv[rr.., 32..rr + 16) X[0..rr − 16, ..]
    if constexpr (kParked) {
      __syncthreads();  // every read of X done: the upper triangle back to zero
      for (int idx = static_cast<int>(threadIdx.x); idx < 32 * 32; idx += kNT) sX[(idx / 32) * kLdB + idx % 32] = 0.f;
    }
    store_c_frags<2>(sT, y, rr, cb, -1.f);
  }
  __syncthreads();
}

// sT ← (I + P')⁻¹ for the strictly lower P' in sP (fp32 [64][68]), by 16×16 blocks:
// gd_prep_kernel's solve for 128 threads (see there), with the block-row products in the
// 16-row buffer sX (form rows or tiled), or the off-diagonal blocks by off_diagonal_mma (form
// kSolveMma, X in sX's 32 rows). Ends with a barrier.
// Latency, not arithmetic, is what this costs per block (each chunk's solve is on the block's
// critical path). So:
// - the diagonal blocks' substitution keeps each column in registers (t[], fully unrolled), where
//   a shared-memory version waits on a load of the previous row's result at every step;
// - each thread's outputs of the block-row products are accumulated side by side (2, 4 or 6
//   independent chains instead of one after another).
// In the row and tiled forms every output keeps its order of summation, so the values are bit
// for bit those of the one-at-a-time loops (the mma form's are not: fp32 rounding apart).
// kParked: the slim layout's X (off_diagonal_mma), the mma form only.
template <bool kParked = false>
__device__ __forceinline__ void invert_unit_lower(const float* sP, float* sT, float* sX, int form = kSolveRows) {
  const int tid = static_cast<int>(threadIdx.x);
  for (int idx = tid; idx < kC * kC; idx += kNT) {
    const int i = idx / kC, j = idx % kC;
    sT[i * kLdB + j] = i == j ? 1.f : 0.f;
  }
  {
    // column j by 2 lanes (m split by parity); a warp's 16 columns are one diagonal block, so
    // the unrolled loop is uniform across the warp and the shuffle sees every lane. t[ii]:
    // Tinv[blk0 + ii][j] (1 on the diagonal, 0 above it).
    const int j = tid >> 1, part = tid & 1, blk0 = j & ~15, jl = j - blk0;
    float t[16];
#pragma unroll
    for (int ii = 0; ii < 16; ++ii) t[ii] = ii == jl ? 1.f : 0.f;
#pragma unroll
    for (int ii = 1; ii < 16; ++ii) {
      const float* prow = sP + (blk0 + ii) * kLdB + blk0;
      float s = 0.f;
#pragma unroll
      for (int mm = 0; mm < ii; ++mm)
        if (ii > jl && mm >= jl && ((mm - jl) & 1) == part) s += prow[mm] * t[mm];
      s += __shfl_xor_sync(0xffffffffu, s, 1);
      if (ii > jl) t[ii] = -s;
    }
    __syncthreads();  // the identity fill above is complete before the columns go in
    if (part == 0) {
#pragma unroll
      for (int ii = 0; ii < 16; ++ii)
        if (ii > jl) sT[(blk0 + ii) * kLdB + j] = t[ii];
    }
  }
  __syncthreads();
  if (kParked || form == kSolveMma) {  // (HORIZONSTREAM_GD_SOLVE=mma: the off-diagonal blocks on tensor cores)
    off_diagonal_mma<kParked>(sP, sT, sX);
    return;
  }
  if (form == kSolveTiled) {  // (HORIZONSTREAM_GD_SOLVE: by register tiles, the same values; gated_delta_tiles.cuh)
    gd::block_row_tiled<1, kNT>(sP, sT, sX);
    gd::block_row_tiled<2, kNT>(sP, sT, sX);
    gd::block_row_tiled<3, kNT>(sP, sT, sX);
    return;
  }
#pragma unroll
  for (int bi = 1; bi < 4; ++bi) {
    const int r0 = 16 * bi;           // rows r0…r0+15, columns 0…r0−1
    constexpr int kMaxOut = 48 * 16 / kNT;
    const int n_out = 16 * r0 / kNT;  // this thread's outputs: 2, 4 or 6
    int rr[kMaxOut], cc[kMaxOut];
    float x[kMaxOut];
#pragma unroll
    for (int o = 0; o < kMaxOut; ++o) {
      const int e = tid + o * kNT;
      rr[o] = e / r0;
      cc[o] = e % r0;
      x[o] = 0.f;
    }
#pragma unroll 4
    for (int m = 0; m < r0; ++m) {
      const float* tm = sT + m * kLdB;
#pragma unroll
      for (int o = 0; o < kMaxOut; ++o)
        if (o < n_out) x[o] += sP[(r0 + rr[o]) * kLdB + m] * tm[cc[o]];
    }
#pragma unroll
    for (int o = 0; o < kMaxOut; ++o)
      if (o < n_out) sX[rr[o] * kLdB + cc[o]] = x[o];
    __syncthreads();
#pragma unroll
    for (int o = 0; o < kMaxOut; ++o) x[o] = 0.f;
#pragma unroll
    for (int m = 0; m < 16; ++m) {
      const float* xm = sX + m * kLdB;
#pragma unroll
      for (int o = 0; o < kMaxOut; ++o)
        if (o < n_out) x[o] += sT[(r0 + rr[o]) * kLdB + r0 + m] * xm[cc[o]];
    }
#pragma unroll
    for (int o = 0; o < kMaxOut; ++o)
      if (o < n_out) sT[(r0 + rr[o]) * kLdB + cc[o]] = -x[o];
    __syncthreads();
  }
}

// The in-op preparation inside the transform (kPrepared; chunk_gated_delta_prepared_fwd):
// gated_delta_prepare.cu's arithmetic, written out again here operation for operation, so that
// the tiles come out bit for bit as that kernel's outputs would land: the gate g ← −exp(A_log[h])
// · softplus(g + dt_bias[h, c]) in fp32, and the per-row L2 norm x · rsqrt(Σx² + 1e-6) with Σ
// in that kernel's order (each lane's channels c, c + 32 by fma, then the xor butterfly 16 … 1),
// rounded to bf16. (Its loop over 8 channels per lane adds fma(0, 0, ·) for channels ≥ 64,
// which leaves the sum as it is.) Both files must be compiled with the same nvcc flags (setup.py
// passes --use_fast_math to every .cu, which makes expf __expf in both).
__device__ __forceinline__ float softplus_as_prepare(float x) { return x > 20.f ? x : log1pf(expf(x)); }

// sb (fp32 [64][kLdB]) ← the log decay of the chunk's rows < L (rows ≥ L stay 0): from the raw
// gate in sb itself (GRaw fp32) or in sraw (bf16 [64][kLd]), through the A_log / dt_bias gate
// when `gate`, else as it is. Each element is read and written by one thread.
template <typename GRaw>
__device__ __forceinline__ void prepare_gate(float* sb, const E* sraw, int L, int h, const float* A_log,
                                             const float* dt_bias, bool gate) {
  const float neg_a = gate ? -expf(A_log[h]) : 0.f;
  for (int idx = static_cast<int>(threadIdx.x); idx < kC * kC; idx += kNT) {
    const int r = idx / kC, c = idx % kC;
    float x;
    if constexpr (std::is_same<GRaw, float>::value) {
      x = sb[r * kLdB + c];
    } else {
      x = __bfloat162float(sraw[r * kLd + c]);
    }
    if (gate) {
      float u = x;
      if (dt_bias) u += dt_bias[h * kC + c];
      x = r < L ? neg_a * softplus_as_prepare(u) : 0.f;
    }
    sb[r * kLdB + c] = x;
  }
}

// Each row of the bf16 tile s ([64][kLd]) L2-normalised in place; warp w takes rows 16w … 16w + 15.
__device__ __forceinline__ void normalize_rows(E* s) {
  const int lane = static_cast<int>(threadIdx.x) % 32, warp = static_cast<int>(threadIdx.x) / 32;
#pragma unroll 4
  for (int i = 0; i < 16; ++i) {
    E* row = s + (16 * warp + i) * kLd;
    const float x0 = __bfloat162float(row[lane]), x1 = __bfloat162float(row[lane + 32]);
    float ss = fmaf(x0, x0, 0.f);
    ss = fmaf(x1, x1, ss);
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) ss += __shfl_xor_sync(0xffffffffu, ss, o);
    const float r = rsqrtf(ss + 1e-6f);
    row[lane] = __float2bfloat16_rn(x0 * r);
    row[lane + 32] = __float2bfloat16_rn(x1 * r);
  }
}

// Grid (chunks, H); kNT threads; Smem::kBytes (kSlim: SmemSlim::kBytes) of dynamic shared memory. Inputs: q, k [B·T][H][64]
// and v [B·T][H][V] (bf16, rows 16-byte aligned), g [B·T][H][64] fp32 (the log decay), β
// [B·T][H] fp32, the chunk table. Outputs as gd_prep_kernel's (fp32): qe, kdec, w, ke
// [ch][64][64], u [ch][64][V], A, M, Tinv [ch][64][64], γ [ch][64], ch = chunk·H + h; M, Tinv
// and ke only when given (the backward).
// kPrepared: q and k are the raw inputs, L2-normalised here when l2norm, and g is the raw gate
// (fp32 or bf16, GRaw), turned into the log decay here when gate (A_log [H], dt_bias [H·64] or
// nullptr, fp32); otherwise g is the fp32 log decay and A_log … gate are unused.
// w16, kdec16 (HORIZONSTREAM_GD_W16): W and kdec written as bf16 [ch][64][64] there (RN, as
// gd_state16_kernel rounds them), when the bf16 state passes read them (gated_delta_state16.cuh,
// kW16).
// qe16, A16 (HORIZONSTREAM_GD_FUSED_OUTPUT): qe and A likewise written as bf16 [ch][64][64] (RN),
// when the forward state pass computes the output from them (gated_delta_state16.cuh, kOut).
// Each of qe, kdec, w and A_out is written in fp32 where its pointer is given and in bf16
// where its bf16 pointer is given: one or both (both: the forward that saves the fp32 scratch
// for the backward, HORIZONSTREAM_GD_SAVE_SCRATCH, while its walk reads the bf16 copies).
// ready (HORIZONSTREAM_GD_OVERLAP): [H][ready_ld] bytes (ready_ld ≥ chunks, a multiple of 16),
// zero on entry; the grid is then 1-D, C·H blocks in chunk-major order (block b: chunk b / H,
// head b % H), so that the blocks are dispatched chunk by chunk, as the state pass consumes
// them, and each block sets ready[h][c] = 1 (release, after all its stores) when its scratch is
// complete. (Bytes, head-major: a head's 16 consecutive chunks are one 16-byte load for the
// waiting walk.) The forward state pass, running
// at the same time on another stream, waits on these flags (gated_delta_state16.cuh).
// trace (HORIZONSTREAM_GD_TRACE, a diagnostic): [C·H][9] per block, by thread 0: the SM (with
// the solve's form, kSolve*, in bits 32–33), the
// global ns timer at the block's start and end, and the SM cycle counter (clock64) at the start
// and after each phase: the loads with the gate scan and element-wise outputs, the pair
// products, the solve with Tinv's split, W and U, the flag. (Each value is stored when taken,
// so that the trace holds no registers across the kernel.)
// one_fence (HORIZONSTREAM_GD_FLAG_FENCE=block): the flag's ordering by thread 0's release after
// the barrier alone (see the end of the kernel).
// solve (HORIZONSTREAM_GD_SOLVE): kSolveRows, kSolveTiled (the block-row products by register
// tiles, gd::block_row_tiled: the same values) or kSolveMma (off_diagonal_mma: fp32 rounding apart).
// kSlim (HORIZONSTREAM_GD_PREP16_BLOCKS=4): the SmemSlim layout, 4 blocks per SM, the mma
// solve whatever `solve` says (and so in the trace).
template <typename GRaw = float, bool kPrepared = false, bool kSlim = false>
__global__ void __launch_bounds__(kNT, kSlim ? 4 : 3) gd_prep16_kernel(
    const E* __restrict__ q, const E* __restrict__ k, const E* __restrict__ v, const GRaw* __restrict__ g,
    const float* __restrict__ beta, const int64_t* __restrict__ chunks, int H, int V, float scale,
    float* __restrict__ qe, float* __restrict__ kdec, float* __restrict__ w, float* __restrict__ u,
    float* __restrict__ A_out, float* __restrict__ gamma, float* __restrict__ M_out, float* __restrict__ Tinv_out,
    float* __restrict__ ke_out, const float* __restrict__ A_log = nullptr, const float* __restrict__ dt_bias = nullptr,
    bool l2norm = false, bool gate = false, E* __restrict__ w16 = nullptr, E* __restrict__ kdec16 = nullptr,
    E* __restrict__ qe16 = nullptr, E* __restrict__ A16 = nullptr, unsigned char* __restrict__ ready = nullptr,
    int ready_ld = 0, unsigned long long* __restrict__ trace = nullptr, int solve = kSolveRows,
    bool one_fence = false) {
  static_assert(kPrepared || std::is_same<GRaw, float>::value, "an unprepared gate is the fp32 log decay");
  extern __shared__ __align__(16) unsigned char smem[];
  using Lay = std::conditional_t<kSlim, SmemSlim, Smem>;
  float* sb = reinterpret_cast<float*>(smem + Lay::kR1);
  float* sT = reinterpret_cast<float*>(smem + Lay::kT);     // (slim: R1, after b is dead)
  float* sX = kSlim ? sT + 32 : sb;                          // after b is dead
  E* sThi = reinterpret_cast<E*>(smem + (kSlim ? Lay::kR4 : Lay::kR1));  // after the solve
  E* sTlo = sThi + kC * kLd;
  E* sk = reinterpret_cast<E*>(smem + Lay::kK);
  E* sv = reinterpret_cast<E*>(smem + Lay::kV);
  E* sq = reinterpret_cast<E*>(smem + Lay::kR4);
  float* sP = reinterpret_cast<float*>(smem + Lay::kR4);  // after the pair products
  float* tot = reinterpret_cast<float*>(smem + Lay::kTot);
  float* rref = reinterpret_cast<float*>(smem + Lay::kRef);
  float* sbeta = reinterpret_cast<float*>(smem + Lay::kBeta);

  const int64_t c = ready != nullptr ? blockIdx.x / H : blockIdx.x;
  const int h = ready != nullptr ? static_cast<int>(blockIdx.x % H) : static_cast<int>(blockIdx.y);
  const int64_t ch = c * H + h;
  const int tid = static_cast<int>(threadIdx.x), lane = tid % 32, warp = tid / 32, c2 = 2 * lane;
  const int form = kSlim ? kSolveMma : solve;  // (the slim layout has the mma form only)
  const bool tracing = trace != nullptr && tid == 0;
  unsigned long long* rec = tracing ? trace + 9 * ch : nullptr;
  if (tracing) {
    rec[1] = m16::global_ns();
    rec[3] = clock64();
  }
  int64_t t0;
  int L;
  t16::chunk_span(chunks, c, t0, L);
  const int64_t ldk = static_cast<int64_t>(H) * kC, ldv = static_cast<int64_t>(H) * V;

  // group 0: the gate; group 1: k, q and the first V tile (rows ≥ L and columns ≥ V zero-filled).
  // A bf16 raw gate lands in T, which is free until the solve.
  // (slim: beside q in R4)
  E* sraw = reinterpret_cast<E*>(smem + (kSlim ? SmemSlim::kRaw : Smem::kT));
  if constexpr (std::is_same<GRaw, float>::value) {
    t16::stage_tile16<float, kNT>(sb, kLdB, g + (t0 * H + h) * kC, ldk, L, kC);
  } else {
    t16::stage_tile16<E, kNT>(sraw, kLd, g + (t0 * H + h) * kC, ldk, L, kC);
  }
  m16::cp_async_commit();
  t16::stage_tile16<E, kNT>(sk, kLd, k + (t0 * H + h) * kC, ldk, L, kC);
  t16::stage_tile16<E, kNT>(sq, kLd, q + (t0 * H + h) * kC, ldk, L, kC);
  t16::stage_tile16<E, kNT>(sv, kLd, v + t0 * ldv + static_cast<int64_t>(h) * V, ldv, L, V < kC ? V : kC);
  m16::cp_async_commit();
  if (tid < kC) sbeta[tid] = tid < L ? beta[(t0 + tid) * H + h] : 0.f;
  if constexpr (kPrepared) {
    m16::cp_async_wait<1>();
    __syncthreads();  // the raw gate landed
    prepare_gate<GRaw>(sb, sraw, L, h, A_log, dt_bias, gate);
    __syncthreads();
    t16::scan_segments(sb, sb, tot);
    m16::cp_async_wait<0>();
    __syncthreads();  // k, q landed; b and the segment totals visible
    if (l2norm) {
      normalize_rows(sk);
      normalize_rows(sq);
      __syncthreads();
    }
  } else {
    t16::scan_while_tiles_land(sb, sb, tot);
  }

  // b = segment-relative sums + the offset of the warp's segment (= b at row 16w − 1, the
  // warp's reference r_w); the element-wise outputs; the exact-path test: row factors
  // e^{b_i − r_w} of this segment and column factors e^{r_w' − b_j} of its rows for every
  // warp w' ≥ w must stay ≤ e^{60}.
  const float2 total = t16::segment_offset(tot, 4);
  float2 offs[4];
#pragma unroll
  for (int s = 0; s < 4; ++s) offs[s] = t16::segment_offset(tot, s);
  const float2 off = t16::segment_offset(tot, warp);  // (not offs[warp]: a dynamic index puts offs in local memory)
  *reinterpret_cast<float2*>(rref + warp * kC + c2) = off;
  bool bad = false;
  const float gl_x = __expf(total.x), gl_y = __expf(total.y);
  float* qe_c = qe != nullptr ? qe + ch * kC * kC : nullptr;
  float* kdec_c = kdec != nullptr ? kdec + ch * kC * kC : nullptr;
  float* ke_c = ke_out ? ke_out + ch * kC * kC : nullptr;
  if (warp == 0) *reinterpret_cast<float2*>(gamma + ch * kC + c2) = make_float2(gl_x, gl_y);
#pragma unroll 4
  for (int i = 0; i < 16; ++i) {
    const int r = 16 * warp + i;
    float2 bb = *reinterpret_cast<const float2*>(sb + r * kLdB + c2);
    bad |= !(bb.x <= kMaxFactorExp) || !(bb.y <= kMaxFactorExp);  // NaN too
    bb.x += off.x;
    bb.y += off.y;
#pragma unroll
    for (int s = 0; s < 4; ++s)
      if (s >= warp) bad |= !(offs[s].x - bb.x <= kMaxFactorExp) || !(offs[s].y - bb.y <= kMaxFactorExp);
    *reinterpret_cast<float2*>(sb + r * kLdB + c2) = bb;
    const float ex = __expf(bb.x), ey = __expf(bb.y);
    const float2 kk = t16::load_pair(sk + r * kLd + c2), qq = t16::load_pair(sq + r * kLd + c2);
    // rows ≥ L: exact zeros whatever the scale (an inf scale must not put NaN there)
    const bool in = r < L;
    const float2 qv = in ? make_float2(scale * qq.x * ex, scale * qq.y * ey) : make_float2(0.f, 0.f);
    if (qe16 != nullptr) t16::store_pair(qe16 + ch * kC * kC + r * kC + c2, qv.x, qv.y);
    if (qe_c != nullptr) *reinterpret_cast<float2*>(qe_c + r * kC + c2) = qv;
    const float2 kd = make_float2(kk.x * __expf(total.x - bb.x), kk.y * __expf(total.y - bb.y));
    if (kdec16 != nullptr) t16::store_pair(kdec16 + ch * kC * kC + r * kC + c2, kd.x, kd.y);
    if (kdec_c != nullptr) *reinterpret_cast<float2*>(kdec_c + r * kC + c2) = kd;
    if (ke_c) *reinterpret_cast<float2*>(ke_c + r * kC + c2) = make_float2(kk.x * ex, kk.y * ey);
  }
  const bool exact = __syncthreads_or(bad) != 0;  // b and the references visible to all
  if (tracing) rec[4] = clock64();

  float am[8][4], aa[8][4];
  t16::zero(am);
  t16::zero(aa);
  if (exact) {
    pairwise(am, sk, sk, sb);
    pairwise(aa, sq, sk, sb);
  } else {
    pair_products(am, aa, sq, sk, sb, rref + warp * kC);
  }
  __syncthreads();  // every read of q (R4), k and b by the products done
  if (tracing) rec[5] = clock64();

  // A (scaled, causal, rows ≥ L zero), M and P' = diag(β) M (strictly lower); k ← K ⊙ e^b
  float* A_c = A_out != nullptr ? A_out + ch * kC * kC : nullptr;
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int i = t16::frag_row(2 * half), j = t16::frag_col(nt, 0);
      float2 a = make_float2(0.f, 0.f), m = make_float2(0.f, 0.f);
      if (i < L) {
        if (j <= i) a.x = scale * aa[nt][2 * half];
        if (j + 1 <= i) a.y = scale * aa[nt][2 * half + 1];
        if (j < i) m.x = am[nt][2 * half];
        if (j + 1 < i) m.y = am[nt][2 * half + 1];
      }
      if (A16 != nullptr) t16::store_pair(A16 + ch * kC * kC + i * kC + j, a.x, a.y);
      if (A_c != nullptr) *reinterpret_cast<float2*>(A_c + i * kC + j) = a;
      if (M_out) *reinterpret_cast<float2*>(M_out + ch * kC * kC + i * kC + j) = m;
      *reinterpret_cast<float2*>(sP + i * kLdB + j) = make_float2(sbeta[i] * m.x, sbeta[i] * m.y);
    }
  for (int idx = tid; idx < kC * kC / 2; idx += kNT) {
    const int r = idx / (kC / 2), cc = 2 * (idx % (kC / 2));
    const float2 bb = *reinterpret_cast<const float2*>(sb + r * kLdB + cc);
    const float2 kk = t16::load_pair(sk + r * kLd + cc);
    t16::store_pair(sk + r * kLd + cc, kk.x * __expf(bb.x), kk.y * __expf(bb.y));
  }
  __syncthreads();  // P' and K ⊙ e^b complete; b dead (R1 becomes X, or in the slim layout Tinv)

  invert_unit_lower<kSlim>(sP, sT, sX, form);
  if (Tinv_out)
    for (int idx = tid; idx < kC * kC; idx += kNT)
      Tinv_out[ch * kC * kC + idx] = sT[(idx / kC) * kLdB + idx % kC];
  // Tinv diag(β) as bf16 hi + lo (R1: X is dead after the solve's last barrier; slim: R4, P' dead)
  for (int idx = tid; idx < kC * kC / 2; idx += kNT) {
    const int r = idx / (kC / 2), cc = 2 * (idx % (kC / 2));
    const float x = sT[r * kLdB + cc] * sbeta[cc], y = sT[r * kLdB + cc + 1] * sbeta[cc + 1];
    const float2 hi = m16::unpack2<E>(m16::pack2<E>(x, y));
    t16::store_pair(sThi + r * kLd + cc, hi.x, hi.y);
    t16::store_pair(sTlo + r * kLd + cc, x - hi.x, y - hi.y);
  }
  __syncthreads();
  if (tracing) rec[6] = clock64();

  // W = (Tinv diag(β)) (K ⊙ e^b); Tinv is lower triangular: k-steps ≤ the warp's row block
  {
    float acc[8][4];
    t16::zero(acc);
    t16::mma_ab<false>(acc, sTlo, sk, nullptr, 0, warp);  // small terms first
    t16::mma_ab<false>(acc, sThi, sk, nullptr, 0, warp);
    if (w16 != nullptr) t16::store_tile_frags(w16 + ch * kC * kC, acc, 0, 0, kC, kC);
    if (w != nullptr) t16::store_tile_frags(w + ch * kC * kC, acc, 0, 0, kC, kC);
  }
  // U = (Tinv diag(β)) V, one 64-column tile at a time (the first one staged above)
  float* u_c = u + ch * kC * V;
  for (int v0 = 0; v0 < V; v0 += kC) {
    if (v0 > 0) {
      __syncthreads();  // every read of the last tile done
      t16::stage_tile16<E, kNT>(sv, kLd, v + t0 * ldv + static_cast<int64_t>(h) * V + v0, ldv, L,
                                V - v0 < kC ? V - v0 : kC);
      m16::cp_async_commit();
      m16::cp_async_wait<0>();
      __syncthreads();
    }
    float acc[8][4];
    t16::zero(acc);
    t16::mma_ab<false>(acc, sTlo, sv, nullptr, 0, warp);
    t16::mma_ab<false>(acc, sThi, sv, nullptr, 0, warp);
    t16::store_tile_frags(u_c, acc, 0, v0, kC, V);
  }
  if (tracing) rec[7] = clock64();
  if (ready != nullptr) {
    // every thread's stores ordered before the flag at GPU scope (each thread's fence, then the
    // barrier, then one release store): the consumer acquires the flag and then copies.
    // one_fence (HORIZONSTREAM_GD_FLAG_FENCE=block): no fence of each thread, the barrier and
    // thread 0's release alone: a release is cumulative (PTX memory model) over the writes that
    // precede it in causality order, which the barrier makes every thread's earlier stores (the
    // pattern of CUTLASS's semaphore release: __syncthreads, then one thread's st.release.gpu)
    if (!one_fence) __threadfence();
    __syncthreads();
    if (tid == 0) m16::set_flag_byte_release_gpu(ready + static_cast<int64_t>(h) * ready_ld + c);
  }
  if (tracing) {
    rec[8] = clock64();
    rec[0] = m16::sm_id() | static_cast<unsigned long long>(form) << 32;  // (the solve's form above the SM)
    rec[2] = m16::global_ns();
  }
}

}  // namespace horizonstream::cuda::gdprep16
