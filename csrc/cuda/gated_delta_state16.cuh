// The forward state pass of chunk_gated_delta on bf16 tensor cores (HORIZONSTREAM_GD_STATE:
// auto, the default, takes it where the (sequence, head) pairs are at most half the SMs, or
// bf16; bf16 inputs, K = 64, V a multiple of 16), and its mirror for the backward. Included by
// gated_delta.cu only.
//
// Per (sequence, head, 16 value columns), serial over the chunks, like gd_state_kernel:
//   new_v = U − W S,   S_c saved,   S ← diag(γ) S + kdecᵀ new_v.
// What differs (the design of fla's chunk_kda state pass, written for our layouts):
//   - S stays in registers as fp32 mma accumulators (4 warps, warp w: state rows 16w…16w+15,
//     both 8-column n-tiles), not in shared memory;
//   - both products are mma.sync m16n8k16 on bf16 operands (W, kdec, S and new_v rounded to
//     bf16 for the products, fp32 accumulation): twice the TF32 rate, ldmatrix fragments
//     instead of scalar shared loads and per-element TF32 conversions;
//   - the fp32 scratch of the prep kernel is copied as is (cp.async, two stages) and converted
//     to bf16 tiles in shared memory once per chunk (kW16: W and kdec come as bf16 instead).
// Why it may round: benchmarks/emulate_gd_state_rounding.py rounds exactly these four
// operands to bf16 and finds o within 1.75e-3 of fp64 at the release length (2.9e-3 with weak
// decay), against the 1.5e-2 bf16 bound of the tests. The saved states and new_v, which the
// output kernel reads, are written in fp32.
//
// kSplit (fp32 and fp16 inputs; HORIZONSTREAM_GD_STATE32=auto, the default, where pairs ≤ SMs / 2): every operand as
// a bf16 pair hi = RN(x), lo = RN(x − hi), and each product as hi·hi + hi·lo + lo·hi in fp32
// (dropped: lo·lo, up to ~2⁻¹⁶ of the product, and the rounding left in lo, x − hi − lo, up to
// 2⁻¹⁷ of x; a product's relative error up to ~2⁻¹⁵, median ~2⁻¹⁸·⁶ over random operands):
// "bf16x3", the same idea as gd_state_kernel's 3×TF32 split, on m16n8k16 instead of m16n8k8
// (half the mma instructions), with the state in registers as above. Why it may stand in for 3×TF32: emulate_gd_state_rounding.py (`fp32`
// mode) finds o within 2.0e-6 of fp64 at the release length (5.4e-6 with weak decay) against
// 3.1e-8 for 3×TF32 and 1.3e-4 (3.6e-4) for one TF32 product, under the tests' fp32 bound of
// 2e-4. Why it may pay: run 21 (H100) has the TF32 state pass at 2.18 ms of the 4.59 ms fp32
// release forward, against 0.71 ms for the bf16 one; the split pass does 3× the bf16 one's
// products and 2× its conversions, on the same serial walk.
//
// kW16 (bf16 inputs; HORIZONSTREAM_GD_W16, opt-in: run 23 found no fwd+bwd gain): P and Qm (W and kdec) arrive as
// bf16 [ch][64][64] scratch, which gd_prep16 writes when it knows that only this kernel reads
// them, rounded as this kernel rounds them (RN of the same fp32 values: the same states bit for
// bit). They are copied straight into [64][72] bf16 tiles of the stage and multiplied from
// there: no fp32 → bf16 pass over 8,192 values per chunk step, half the bytes copied, and a
// smaller footprint (2 forward stages: 50.5 KiB against 96.5). Why:
// Nsight Compute (run 20) has this kernel latency-bound on one warp per scheduler (0.22 issued
// per cycle), so each step's time is its instruction chain, of which that conversion (16
// float4 loads, 16 packs, 8 stores per thread, a barrier) is a large part. The stage's bf16
// tiles are read until the second product, after the step's last barrier, so the next copy
// into that stage is issued after the following step's first barrier instead of before it.
//
// kOut (the forward op only, with kW16; HORIZONSTREAM_GD_FUSED_OUTPUT, on by default since run 23): the
// output O = qe S_c + A new_v of gd_output_kernel, done here, per chunk step, for this block's 16
// columns: qe and A arrive as bf16 [ch][64][64] tiles in the stage (gd_prep16 writes them so),
// qe · S16 shares its B fragments with W · S16, and A · nv16 with kdecᵀ · nv16. Neither output
// product feeds the recurrence, so they are independent work for the issue slots that the serial
// chain leaves idle (Nsight Compute, run 20: 0.22 instructions issued per cycle, one warp per
// scheduler). What goes: gd_output_kernel (0.30 of the 1.88 ms release forward, run 18), the
// fp32 states and new_v this pass wrote for it (2 × 145 MB at the release shape), and the fp32
// qe and A of the prep (2 × 145 MB, now half that in bf16). What it rounds: S and new_v were
// already bf16 operands here; qe and A become bf16 as well, the precision class of fla's
// chunk_fwd_o, which multiplies bf16 q, h and v_new. The states, and so the final state, are
// those of kW16 bit for bit; O is not gd_output_kernel's (TF32 products on fp32 operands).
//
// kOut with kSplit (fp32 inputs; HORIZONSTREAM_GD_FUSED_OUTPUT32): the same output inside the
// split walk, in its precision: O = qe S_c + A new_v, each product as hi·hi + hi·lo + lo·hi on
// bf16 pairs, written in fp32. Here the stage is left as it is (W, kdec, U and γ in fp32: a
// compact transform block, 69 KB, must still fit beside a walk block, GD_OVERLAP32), and each
// lane loads its own A-fragment values of the chunk's fp32 qe and A (2 × 32 floats: rows r_lo,
// r_hi; at every k-step columns 2t, 2t + 1, 2t + 8, 2t + 9) from L2 at the top of the step, after
// the barrier that follows the chunk's flag; they are split into bf16 pairs where the two
// output products use them, beside the recurrence's products on the same B fragments (S16 and
// nv16, hi and lo). Why: the fp32 release forward with GD_OVERLAP32 is the compact transform
// beside this walk (~1.9 ms, the walk waiting on it: it alone takes ~1.2) followed by
// gd_output_kernel (~0.25): the walk has the slack for the output, and the output kernel's pass
// over qe, A, the states and new_v (4 × 145 MB) and the walk's writes of the last two go.
//
// kDirect (the split forward pass, with or without kOut; HORIZONSTREAM_GD_SPLIT_OPERANDS=direct):
// no bf16 tiles of W and kdec. Each lane builds its A fragments of W (float2 loads, rows r_lo,
// r_hi) and of kdecᵀ (scalar loads: the k pairs lie in different rows) straight from the fp32
// stage and splits them into bf16 pairs where the product uses them, as kOut32 does for qe and
// A; U comes a step ahead in registers (as kOut16), so the stage is {W [64][72], kdec [64][68],
// γ [64]} fp32 (the row strides put a warp's fragment loads on distinct banks). Every value and
// every mma is the one of the tiled form, in the same order, so states, O and the saved scratch
// are the tiled form's bit for bit. Why: the footprint, 82.5 KB at 2 stages against 120.5, lets
// two compact transform blocks (70 KB each) sit beside a walk block instead of one, so that the
// overlapped fp32 transform runs on 332 block slots instead of 268 (GD_OVERLAP32); and the
// conversion pass (16 float4 loads, 32 packs and 32 stores per thread, before a barrier) leaves
// the step. Run 34 (H200, with kOut): release forward 2.908 ms against 2.696 tiled (and 2.420
// for the default, no kOut): with the output in the walk, the walk is the critical path, and the
// scalar fragment loads lengthen it.
#pragma once

#include <cuda_bf16.h>

#include <cstdint>

#include "cuda/mma16.cuh"

namespace horizonstream::cuda::gd16 {

namespace m16 = horizonstream::cuda::mma16;
using E = __nv_bfloat16;

constexpr int kC = 64;          // tokens per chunk = K
constexpr int kCols = 16;       // value columns per block
constexpr int kWarps = 4;
constexpr int kNT = kWarps * 32;
constexpr int kLdK = kC + 8;    // bf16 [64][72] tiles: 144-byte rows, ldmatrix phases on distinct banks
constexpr int kLdN = kCols + 8; // bf16 [64][24] tiles: 48-byte rows, likewise
// kDirect: the stage's fp32 row strides of W and kdec (16-byte multiples, for cp.async): a warp's
// float2 loads of W's rows g (stride 72 ≡ 8 mod 32) and scalar loads of kdec's rows 2t (2 · 68 ≡
// 8 mod 32) each land on distinct banks
constexpr int kLdWd = kC + 8, kLdKd = kC + 4;

// Shared memory (kDirect: kStages stages of {W [64][72], kdec [64][68], γ [64]} fp32, then S16
// and nv16 [64][24] with their lo halves; otherwise as follows): kStages stages of fp32 copies
// {W [64][64], kdec [64][64], U [64][16], γ [64]},
// then the bf16 tiles W16, kdec16 [64][72] and S16, nv16 [64][24] (kSplit: and their lo
// halves). kW16: the stages hold bf16 {W16, kdec16 [64][72]} with the fp32 U and γ, the
// operand tiles themselves, followed by S16 and nv16 only. kOut: each stage also holds the bf16
// qe16 and A16 [64][72] tiles, after γ, and not U: each thread loads its 8 values of the next
// chunk's U into registers a step ahead instead (80.4 KB at 2 stages instead of 88.6, so that
// two gd_prep16 blocks, 74 KB each and 1 KB reserved, fit beside a walk block: HORIZONSTREAM_GD_OVERLAP).
//
// Stages (HORIZONSTREAM_GD_STATE16_STAGES = 2 (default) | 3 | 4): the chunks whose copies are
// in flight ahead of the one being walked, minus one. Why more than 2 may pay: at the release
// shape a step takes ~1.28 µs (0.71 ms / 555 chunks, run 18) while its arithmetic and barriers
// count to ~0.8 µs; each step's 36 KB come from DRAM (the scratch, 0.58 GB, is far past the
// L2), and with one chunk of lookahead that copy has only one step's time to land, about its
// DRAM latency plus its transfer at one SM's share of the bandwidth. Opt-in until timed.
constexpr size_t kTiles16 = sizeof(E) * (2 * kC * kLdK + 2 * kC * kLdN);  // ×2 with kSplit (the lo halves)
// The floats of a stage's W and kdec slots (each half of it), then U [64][16], γ [64] and, in
// the reverse pass, Y [64][16].
template <bool kW16>
constexpr int wk_floats() {
  return kW16 ? 2 * (kC * kLdK * static_cast<int>(sizeof(E)) / static_cast<int>(sizeof(float))) : 2 * kC * kC;
}
// (kOut changes the stage only with kW16: the split form's output reads qe and A from L2;
// kDirect: W [64][72] and kdec [64][68] fp32, no U slot)
template <bool kReverse, bool kW16, bool kOut = false, bool kDirect = false>
constexpr int stage_floats() {
  constexpr bool kStagedOut = kOut && kW16;
  if constexpr (kDirect) return kC * kLdWd + kC * kLdKd + kC;
  return wk_floats<kW16>() + (kStagedOut ? 0 : kC * kCols) + kC + (kReverse ? kC * kCols : 0) +
         (kStagedOut ? wk_floats<true>() : 0);
}
template <bool kReverse, int kStages, bool kSplit = false, bool kW16 = false, bool kOut = false, bool kDirect = false,
          int kGroups = 1>
constexpr size_t smem_bytes() {
  const size_t tiles = kDirect ? 2 * sizeof(E) * 2 * kC * kLdN
                               : (kW16 ? kGroups * sizeof(E) * 2 * kC * kLdN : (kSplit ? 2 : 1) * kTiles16);
  return sizeof(float) * kStages * stage_floats<kReverse, kW16, kOut, kDirect>() + tiles;
}
static_assert(smem_bytes<false, 4, false, true, true>() <= 227 * 1024, "four fused-output stages fit one SM's shared memory");
static_assert(smem_bytes<true, 4, true>() <= 227 * 1024, "four reverse split stages fit one SM's shared memory");

// kSplit: the lo halves of the bf16 tiles, laid out as the hi tiles, kLo elements on from each
constexpr int kLo = 2 * kC * kLdK + 2 * kC * kLdN;
// kDirect: only S16 and nv16 are bf16 tiles, their lo halves kLoDirect elements on
constexpr int kLoDirect = 2 * kC * kLdN;
template <bool kDirect>
constexpr int lo_offset() {
  return kDirect ? kLoDirect : kLo;
}

// x as a bf16 pair: the packed hi halves of (a, b) and, for kSplit, the packed lo = RN(x − hi)
template <bool kSplit>
__device__ __forceinline__ void pack_split(float a, float b, uint32_t& hi, uint32_t& lo) {
  hi = m16::pack2<E>(a, b);
  if constexpr (kSplit) {
    const float2 h = m16::unpack2<E>(hi);  // exact: x − hi is exact in fp32 too (Sterbenz)
    lo = m16::pack2<E>(a - h.x, b - h.y);
  }
}

// (a, b) packed into tile[at] (kSplit: and the lo halves into tile[kLoOff + at])
template <bool kSplit, int kLoOff = kLo>
__device__ __forceinline__ void store_split(E* tile, int at, float a, float b) {
  uint32_t hi, lo = 0;
  pack_split<kSplit>(a, b, hi, lo);
  *reinterpret_cast<uint32_t*>(tile + at) = hi;
  if constexpr (kSplit) *reinterpret_cast<uint32_t*>(tile + kLoOff + at) = lo;
}

// acc += A · B for this warp's 16 rows and both 8-column n-tiles, over the 64-long k axis:
// load_a(frag, ks, offset) gives A's fragment of k-step ks from the hi tile (offset 0) or the
// lo one (offset kLo); B comes from a [64][kLdN] tile at (b_row, b_col). kSplit adds hi·lo and
// lo·hi, each on an accumulator of its own, so that the dependent mma chains stay 4 long (one
// per k-step) as the hi·hi chain, instead of 8; they meet acc in one add at the end.
template <bool kSplit, typename LoadA>
__device__ __forceinline__ void product_k64(float (&acc)[2][4], LoadA&& load_a, const E* B, int b_row, int b_col) {
  float c_hl[2][4] = {}, c_lh[2][4] = {};
#pragma unroll
  for (int ks = 0; ks < kC / 16; ++ks) {
    uint32_t af[4], bf[4];
    load_a(af, ks, 0);
    m16::ldsm_x4_trans(bf, B + (ks * 16 + b_row) * kLdN + b_col);
    m16::mma<E>(acc[0], af, bf[0], bf[1]);
    m16::mma<E>(acc[1], af, bf[2], bf[3]);
    if constexpr (kSplit) {
      uint32_t al[4], bl[4];
      load_a(al, ks, kLo);
      m16::ldsm_x4_trans(bl, B + kLo + (ks * 16 + b_row) * kLdN + b_col);
      m16::mma<E>(c_hl[0], af, bl[0], bl[1]);
      m16::mma<E>(c_hl[1], af, bl[2], bl[3]);
      m16::mma<E>(c_lh[0], al, bf[0], bf[1]);
      m16::mma<E>(c_lh[1], al, bf[2], bf[3]);
    }
  }
  if constexpr (kSplit) {
#pragma unroll
    for (int nt = 0; nt < 2; ++nt)
#pragma unroll
      for (int j = 0; j < 4; ++j) acc[nt][j] += c_hl[nt][j] + c_lh[nt][j];
  }
}

// acc1 += A1 · B and acc2 += A2 · B (kOut: an output product beside a recurrence one), plain
// bf16, over the 64-long k axis: each k-step's B fragments are loaded once for both; the two
// accumulator chains are independent, so their mma instructions interleave.
template <typename LoadA1, typename LoadA2>
__device__ __forceinline__ void products_shared_b(float (&acc1)[2][4], LoadA1&& load_a1, float (&acc2)[2][4],
                                                  LoadA2&& load_a2, const E* B, int b_row, int b_col) {
#pragma unroll
  for (int ks = 0; ks < kC / 16; ++ks) {
    uint32_t a1[4], a2[4], bf[4];
    load_a1(a1, ks);
    load_a2(a2, ks);
    m16::ldsm_x4_trans(bf, B + (ks * 16 + b_row) * kLdN + b_col);
    m16::mma<E>(acc1[0], a1, bf[0], bf[1]);
    m16::mma<E>(acc1[1], a1, bf[2], bf[3]);
    m16::mma<E>(acc2[0], a2, bf[0], bf[1]);
    m16::mma<E>(acc2[1], a2, bf[2], bf[3]);
  }
}

// The split form's output beside a recurrence product (kOut with kSplit): acc += A · B in split
// form as product_k64<true> (load_a(hi, lo, ks): A's fragments of k-step ks, from the hi and lo
// tiles, or kDirect from the fp32 stage; B's lo half kLoB elements on), and out += X · B
// with X's A fragments from fp32 values in registers: x[ks] holds this lane's 8 values of k-step
// ks in the mma's A order (rows g, g + 8; columns 2t, 2t + 1, then 2t + 8, 2t + 9: {r_lo c, r_lo
// c + 1, r_hi c, r_hi c + 1, r_lo c + 8, r_lo c + 9, r_hi c + 8, r_hi c + 9}), split into bf16
// pairs here. Both products share each k-step's B fragments (hi and lo). The output's three
// terms go into `out` directly: that chain feeds nothing in the walk, so its length is not on
// the serial path.
// kWithOut false (kDirect without kOut): the recurrence product alone (out and x unread).
template <int kLoB, bool kWithOut, typename LoadA>
__device__ __forceinline__ void products_split_out(float (&acc)[2][4], LoadA&& load_a, float (&out)[2][4],
                                                   const float (&x)[kC / 16][8], const E* B, int b_row, int b_col) {
  float c_hl[2][4] = {}, c_lh[2][4] = {};
#pragma unroll
  for (int ks = 0; ks < kC / 16; ++ks) {
    uint32_t af[4], al[4], bf[4], bl[4];
    load_a(af, al, ks);
    m16::ldsm_x4_trans(bf, B + (ks * 16 + b_row) * kLdN + b_col);
    m16::ldsm_x4_trans(bl, B + kLoB + (ks * 16 + b_row) * kLdN + b_col);
    m16::mma<E>(acc[0], af, bf[0], bf[1]);
    m16::mma<E>(acc[1], af, bf[2], bf[3]);
    m16::mma<E>(c_hl[0], af, bl[0], bl[1]);
    m16::mma<E>(c_hl[1], af, bl[2], bl[3]);
    m16::mma<E>(c_lh[0], al, bf[0], bf[1]);
    m16::mma<E>(c_lh[1], al, bf[2], bf[3]);
    if constexpr (kWithOut) {
      uint32_t xh[4], xl[4];
#pragma unroll
      for (int r = 0; r < 4; ++r) pack_split<true>(x[ks][2 * r], x[ks][2 * r + 1], xh[r], xl[r]);
      m16::mma<E>(out[0], xh, bf[0], bf[1]);
      m16::mma<E>(out[1], xh, bf[2], bf[3]);
      m16::mma<E>(out[0], xh, bl[0], bl[1]);
      m16::mma<E>(out[1], xh, bl[2], bl[3]);
      m16::mma<E>(out[0], xl, bf[0], bf[1]);
      m16::mma<E>(out[1], xl, bf[2], bf[3]);
    }
  }
#pragma unroll
  for (int nt = 0; nt < 2; ++nt)
#pragma unroll
    for (int j = 0; j < 4; ++j) acc[nt][j] += c_hl[nt][j] + c_lh[nt][j];
}

__device__ __forceinline__ void cp16(void* dst, const void* src) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(m16::smem_addr(dst)), "l"(src) : "memory");
}
// (dst a shared-window address: the kW16 copies compute theirs once, outside the walk)
__device__ __forceinline__ void cp16_at(uint32_t dst, const void* src) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(dst), "l"(src) : "memory");
}
__device__ __forceinline__ void commit() { asm volatile("cp.async.commit_group;\n" ::: "memory"); }
template <int N>
__device__ __forceinline__ void wait_group() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N) : "memory");
}

// Forward (kReverse false): P = W, Qm = kdec: [chunk·H + h][64][64]; X = U in, new_v out:
// [chunk·H + h][64][V]; Y unused; gamma [chunk·H + h][64]; seqs [N][2] = {first chunk,
// chunks}; start/finish [N·H][64][V] (start may be nullptr); saved [chunk·H + h][64][V]: the
// state entering each chunk.
// Reverse (kReverse true; HORIZONSTREAM_GD_BWD_STATES, auto as GD_STATE): the mirror pass of the
// backward, gd_state_kernel<true>'s recurrence over the chunks from last to first, with P =
// kdec, Qm = W, X = G in, dU out, Y = C = qeᵀ dO [chunk·H + h][64][V]:
//   saved = dS;  dU = G + kdec dS;  dS ← diag(γ) dS + C − Wᵀ dU,
// start = the final state's gradient (or nullptr), finish = the initial state's.
// kW16: P and Qm are bf16 (E), else fp32.
// kOut (forward, kW16): qe_, A_ [chunk·H + h][64][64] bf16, the chunk table chunks [chunks][4]
// ({sequence, first token, tokens, ·}, as plan.chunks) and o_ [tokens][H][V] bf16, written at
// this block's columns for the chunk's rows; with kSplit instead of kW16, qe_, A_ and o_ are
// fp32 (K = 64: qe is [·][64][64] too). With saved nullptr, X is then read only (new_v is
// not written back); with saved given (the forward that keeps its scratch for the backward,
// HORIZONSTREAM_GD_SAVE_SCRATCH), the entering states go to saved and new_v back into X as in
// the plain pass (each block writes only its own columns of chunk it's U and reads only its own
// columns of chunk it + 1's: disjoint addresses).
// ready (the forward pass: kW16, HORIZONSTREAM_GD_OVERLAP, or kSplit, HORIZONSTREAM_GD_OVERLAP32,
// whose flags the compact transform sets; an extra barrier per step there, the copies being
// issued at the top of the step; compiled only into those forms): [H][ready_ld] byte flags that gd_prep16, running at
// the same time on another stream, sets when a (chunk, head)'s scratch is complete: thread 0
// waits for a chunk's flag (acquire) before the barrier after which the block copies that
// chunk, so the walk follows the transform chunk by chunk instead of starting after it. One
// 16-byte load reads the flags of 16 chunks, and the run of set ones from the chunk waited for
// is remembered: an L2 round trip (~0.3 µs, on the walk's serial path: run 26's trace) every
// few chunks instead of at every step. Only where the
// pass's blocks are fewer than the SMs (the host's test): an SM without one is always left to
// the transform, so the waits cannot hold the transform out.
// trace (HORIZONSTREAM_GD_TRACE, a diagnostic): [blocks][kWalkTraceWidth] by thread 0 (block
// blockIdx.y · gridDim.x + blockIdx.x): the SM, the global ns timer at the start and the end, the
// SM cycles spent polling flags, then the global ns timer at the top of steps 0, 16, 32, … (the
// first kWalkTraceSteps of them; 0 where the walk has fewer steps): how far the walk trails the
// transform along the sequence, not only at its end.
constexpr int kWalkTraceSteps = 60;                  // step samples (every 16th step)
constexpr int kWalkTraceWidth = 4 + kWalkTraceSteps;  // int64 values per walk block's record
template <bool kReverse = false, int kStages = 2, bool kSplit = false, bool kW16 = false, bool kOut = false,
          bool kDirect = false, int kGroups = 1>
__global__ void __launch_bounds__(kNT * kGroups) gd_state16_kernel(const void* __restrict__ P_, const void* __restrict__ Qm_,
                                                         float* X, const float* __restrict__ Y,
                                                         const float* __restrict__ gamma,
                                                         const int64_t* __restrict__ seqs, int H, int V,
                                                         const float* __restrict__ start, float* __restrict__ saved,
                                                         float* __restrict__ finish, const void* __restrict__ qe_ = nullptr,
                                                         const void* __restrict__ A_ = nullptr,
                                                         const int64_t* __restrict__ chunks = nullptr,
                                                         void* __restrict__ o_ = nullptr,
                                                         const unsigned char* __restrict__ ready = nullptr,
                                                         int ready_ld = 0,
                                                         unsigned long long* __restrict__ trace = nullptr) {
  static_assert(!(kSplit && kW16), "the split form takes fp32 operands");
  static_assert(!kOut || ((kW16 || kSplit) && !kReverse), "the fused output is the bf16-W or split forward pass's");
  constexpr bool kOut16 = kOut && kW16, kOut32 = kOut && kSplit;  // (bf16 tiles staged / fp32 from L2)
  static_assert(!kDirect || (kSplit && !kReverse), "the direct operands are the split forward pass's form");
  constexpr bool kUReg = kOut16 || kDirect;  // U a step ahead in registers, not in the stage
  constexpr int kLoT = lo_offset<kDirect>();  // the lo halves of the bf16 tiles
  // kGroups (HORIZONSTREAM_GD_WALK_COLUMNS): column groups of 16 per block, each of 4 warps
  static_assert(kGroups == 1 || (kGroups == 2 && kOut16), "two column groups: the fused bf16 forward walk only");
  constexpr int kThreads = kNT * kGroups;
  const int grp = kGroups > 1 ? static_cast<int>(threadIdx.x) / kNT : 0;  // this thread's column group
  const E* qe16 = static_cast<const E*>(qe_);
  const E* A16 = static_cast<const E*>(A_);
  E* o = static_cast<E*>(o_);
  // kW16: a stage's W and kdec slots are [64][72] bf16 tiles, 16-byte aligned (cp.async, ldmatrix)
  static_assert(wk_floats<kW16>() / 2 % 4 == 0 && stage_floats<kReverse, kW16, kOut, kDirect>() % 4 == 0 &&
                    kC * kLdWd % 4 == 0,
                "16-byte slots");
  extern __shared__ __align__(16) unsigned char smem[];
  constexpr int kStage = stage_floats<kReverse, kW16, kOut, kDirect>();
  float* stage_base = reinterpret_cast<float*>(smem);
  E* sW = reinterpret_cast<E*>(stage_base + kStages * kStage);  // (kW16, kDirect: unused)
  E* sKd = sW + kC * kLdK;
  // (kGroups: each group's S16 and nv16, one after the other)
  E* sS = (kW16 || kDirect ? sW : sKd + kC * kLdK) + (kW16 ? grp * 2 * kC * kLdN : 0);
  E* sN = sS + kC * kLdN;
  auto st_w = [&](int st) { return stage_base + st * kStage; };
  auto st_k = [&](int st) { return st_w(st) + (kDirect ? kC * kLdWd : wk_floats<kW16>() / 2); };
  auto st_u = [&](int st) { return st_w(st) + (kDirect ? kC * kLdWd + kC * kLdKd : wk_floats<kW16>()); };
  auto st_g = [&](int st) { return st_u(st) + (kUReg ? 0 : kC * kCols); };  // (kOut16, kDirect: no U slot)
  auto st_y = [&](int st) { return st_g(st) + kC; };  // reverse only
  auto st_w16 = [&](int st) { return reinterpret_cast<E*>(st_w(st)); };  // kW16
  auto st_k16 = [&](int st) { return reinterpret_cast<E*>(st_k(st)); };
  auto st_q16 = [&](int st) { return reinterpret_cast<E*>(st_g(st) + kC); };  // kOut (forward: no Y)
  auto st_a16 = [&](int st) { return st_q16(st) + kC * kLdK; };

  const int nh = blockIdx.x, n = nh / H, h = nh % H;
  // this group's first column and the warp within the group (for one group the plain expressions,
  // which keep its SASS that of the runs 43–44 tested: the general ones alter its register use)
  const int v0 = kGroups > 1 ? (blockIdx.y * kGroups + grp) * kCols : blockIdx.y * kCols;
  const int lane = threadIdx.x % 32, g = lane >> 2, t = lane & 3;
  const int warp = kGroups > 1 ? (threadIdx.x / 32) % kWarps : threadIdx.x / 32;
  const int64_t KV = static_cast<int64_t>(kC) * V;
  const int64_t first = seqs[2 * n], count = seqs[2 * n + 1];

  // this lane's state elements: rows 16·warp + g (+8), columns v0 + 8·nt + 2t (+1)
  const int r_lo = 16 * warp + g, r_hi = r_lo + 8;
  float S[2][4];
#pragma unroll
  for (int nt = 0; nt < 2; ++nt) {
    const int c = v0 + 8 * nt + 2 * t;
    float2 lo = make_float2(0.f, 0.f), hi = lo;
    if (start != nullptr) {
      lo = *reinterpret_cast<const float2*>(start + nh * KV + static_cast<int64_t>(r_lo) * V + c);
      hi = *reinterpret_cast<const float2*>(start + nh * KV + static_cast<int64_t>(r_hi) * V + c);
    }
    S[nt][0] = lo.x;
    S[nt][1] = lo.y;
    S[nt][2] = hi.x;
    S[nt][3] = hi.y;
  }
  auto store_state = [&](float* dst) {  // [64][V] at columns v0…
#pragma unroll
    for (int nt = 0; nt < 2; ++nt) {
      const int c = v0 + 8 * nt + 2 * t;
      *reinterpret_cast<float2*>(dst + static_cast<int64_t>(r_lo) * V + c) = make_float2(S[nt][0], S[nt][1]);
      *reinterpret_cast<float2*>(dst + static_cast<int64_t>(r_hi) * V + c) = make_float2(S[nt][2], S[nt][3]);
    }
  };
  auto chunk_at = [&](int64_t it) { return kReverse ? first + count - 1 - it : first + it; };
  // kW16: a thread's 16-byte pieces of each [64][64] bf16 tile are the 8 values at row
  // threadIdx.x / 8 + 16 r, column 8 (threadIdx.x % 8), r = 0 … 3 (128 threads copy 16 rows a
  // pass): source offset 8 threadIdx.x + 1024 r values, destination in the [64][72] slot
  // cp_dst + 2304 r bytes. Loop-invariant, so a step's copies are 16 cp.async at fixed offsets
  // from 4 chunk bases instead of a generic loop's index arithmetic (~180 instructions a step,
  // on the walk's one warp per scheduler: Nsight Compute, run 20). kGroups = 2: 256 threads, 32
  // rows a pass, 2 passes (the groups share the chunk's tiles)
  static_assert(!kW16 || kC * kC / 8 % kThreads == 0, "whole passes of 16-byte pieces");
  constexpr int kCopyPasses = kC * kC / 8 / kThreads, kPassRows = kThreads / (kC / 8);
  const uint32_t cp_dst = m16::smem_addr(stage_base) +
                          static_cast<uint32_t>(sizeof(E) * ((threadIdx.x / (kC / 8)) * kLdK + 8 * (threadIdx.x % (kC / 8))));
  auto prefetch = [&](int64_t it, int st) {
    const int64_t ch = chunk_at(it) * H + h;
    if constexpr (kW16) {
      const int64_t at = ch * kC * kC + 8 * threadIdx.x;
      const E* w = static_cast<const E*>(P_) + at;
      const E* kd = static_cast<const E*>(Qm_) + at;
      const uint32_t dst = cp_dst + static_cast<uint32_t>(sizeof(float) * st * kStage);
      // byte offsets of the stage's kdec16, qe16 and A16 slots from its W16 slot
      constexpr uint32_t kToK = sizeof(float) * (wk_floats<true>() / 2);
      constexpr uint32_t kToQ = sizeof(float) * (wk_floats<true>() + (kUReg ? 0 : kC * kCols) + kC);
      constexpr uint32_t kToA = kToQ + sizeof(E) * kC * kLdK;
#pragma unroll
      for (int r = 0; r < kCopyPasses; ++r) {
        constexpr uint32_t kPass = sizeof(E) * kPassRows * kLdK;
        cp16_at(dst + r * kPass, w + r * kThreads * 8);
        cp16_at(dst + kToK + r * kPass, kd + r * kThreads * 8);
        if constexpr (kOut16) {
          cp16_at(dst + kToQ + r * kPass, qe16 + at + r * kThreads * 8);
          cp16_at(dst + kToA + r * kPass, A16 + at + r * kThreads * 8);
        }
      }
    } else {
      const float* w = static_cast<const float*>(P_) + ch * kC * kC;
      const float* kd = static_cast<const float*>(Qm_) + ch * kC * kC;
      for (int idx = threadIdx.x; idx < kC * kC / 4; idx += kNT) {
        if constexpr (kDirect) {  // (rows of 64 into the padded strides)
          const int i = idx / (kC / 4), j = 4 * (idx % (kC / 4));
          cp16(st_w(st) + i * kLdWd + j, w + 4 * idx);
          cp16(st_k(st) + i * kLdKd + j, kd + 4 * idx);
        } else {
          cp16(st_w(st) + 4 * idx, w + 4 * idx);
          cp16(st_k(st) + 4 * idx, kd + 4 * idx);
        }
      }
    }
    for (int idx = threadIdx.x; !kUReg && idx < kC * kCols / 4; idx += kNT) {
      const int i = idx / (kCols / 4), j = 4 * (idx % (kCols / 4));
      cp16(st_u(st) + i * kCols + j, X + ch * KV + static_cast<int64_t>(i) * V + v0 + j);
      if (kReverse) cp16(st_y(st) + i * kCols + j, Y + ch * KV + static_cast<int64_t>(i) * V + v0 + j);
    }
    if (threadIdx.x < kC / 4) cp16(st_g(st) + 4 * threadIdx.x, gamma + ch * kC + 4 * threadIdx.x);
    commit();
  };

  // ldmatrix lane offsets (as gla_mma16.cuh's mma_ab): A row-major, Aᵀ from [k][m] storage,
  // B from [k][n] storage, each read transposed where the operand needs it
  const int a_row = 16 * warp + (lane & 15), a_col = (lane >> 4) << 3;
  const int at_k = (lane & 7) + ((lane >> 4) << 3), at_m = 16 * warp + (((lane >> 3) & 1) << 3);
  const int b_row = lane & 15, b_col = (lane >> 4) << 3;

  const bool tracing = trace != nullptr && threadIdx.x == 0;
  unsigned long long* rec =
      tracing ? trace + kWalkTraceWidth * (static_cast<int64_t>(blockIdx.y) * gridDim.x + blockIdx.x) : nullptr;
  if (tracing) rec[1] = m16::global_ns();
  unsigned long long wait_cycles = 0;
  int64_t known_ready = -1;  // thread 0: the flags of chunks chunk_at(it) … known_ready were seen set
  // (ready: the transform of chunk `it` is complete; thread 0 waits, a barrier follows)
  auto wait_ready = [&](int64_t it) {
    if ((kW16 || kSplit) && !kReverse && ready != nullptr && threadIdx.x == 0) {
      const int64_t c = chunk_at(it);  // (increasing with it: the forward walk)
      if (c <= known_ready) return;
      const int64_t base = c & ~int64_t{15};
      const int skip = static_cast<int>(c - base);
      const unsigned char* group = ready + static_cast<int64_t>(h) * ready_ld + base;
      const long long c0 = tracing ? clock64() : 0;
      // the 4-bit mask of a word's nonzero bytes
      auto set_bytes = [](uint32_t x) {
        const uint32_t b = __vcmpne4(x, 0u);  // 0xff per nonzero byte
        return (b & 1u) | ((b >> 7) & 2u) | ((b >> 14) & 4u) | ((b >> 21) & 8u);
      };
      // bounded (~2^24 polls, seconds): a flag that never comes (a bug) ends the kernel with an
      // error instead of hanging the device
      for (uint32_t polls = 0;; ++polls) {
        const uint4 f = m16::load_acquire_gpu_v4(group);
        const uint32_t mask = set_bytes(f.x) | set_bytes(f.y) << 4 | set_bytes(f.z) << 8 | set_bytes(f.w) << 12;
        const int run = __ffs(~(mask >> skip)) - 1;  // set flags from chunk c on, in a row
        if (run > 0) {
          known_ready = c + run - 1;
          break;
        }
        if (polls == (1u << 24)) __trap();
        __nanosleep(200);
      }
      if (tracing) wait_cycles += clock64() - c0;
    }
  };
  // chunks 0 … kStages − 2 in flight before the walk; one commit group per chunk, so that
  // "all but the newest kStages − 1 groups done" means this chunk's copies are done
  if ((kW16 || kSplit) && !kReverse && ready != nullptr) {
    for (int64_t it = 0; it < kStages - 1 && it < count; ++it) wait_ready(it);
    __syncthreads();
  }
  for (int64_t it = 0; it < kStages - 1 && it < count; ++it) prefetch(it, static_cast<int>(it));
  // kOut16, kDirect: this lane's elements of U (rows r_lo, r_hi; columns v0 + 8·nt + 2t, +1) for
  // the chunk being walked (.cg: from L2, after the chunk's flag). As soon as its new_v is formed,
  // the next chunk's are loaded into the same registers, a step ahead of their use: no copy
  // between two sets at the step's end, whose moves would wait there for the load (in-order
  // issue: ~an L2 round trip less the step's second half, on the walk's serial path)
  float u_cur[2][4] = {};
  auto load_u = [&](int64_t it, float (&dst)[2][4]) {
    const float* Xc = X + (chunk_at(it) * H + h) * KV;
#pragma unroll
    for (int nt = 0; nt < 2; ++nt) {
      const int c = v0 + 8 * nt + 2 * t;
      const float2 lo = __ldcg(reinterpret_cast<const float2*>(Xc + static_cast<int64_t>(r_lo) * V + c));
      const float2 hi = __ldcg(reinterpret_cast<const float2*>(Xc + static_cast<int64_t>(r_hi) * V + c));
      dst[nt][0] = lo.x, dst[nt][1] = lo.y, dst[nt][2] = hi.x, dst[nt][3] = hi.y;
    }
  };
  if (kUReg && count > 0) load_u(0, u_cur);
  // S to its bf16 tile (kSplit: and the lo half). kW16: at the end of each step, after the
  // second product, which does not read S16 (every warp is past the first product's reads of it:
  // the barrier before the second), so that one barrier at the top of the next step covers S16
  // and the chunk's copies: two barriers a step instead of three
  auto store_s16 = [&] {
#pragma unroll
    for (int nt = 0; nt < 2; ++nt) {
      const int c = 8 * nt + 2 * t;
      store_split<kSplit, kLoT>(sS, r_lo * kLdN + c, S[nt][0], S[nt][1]);
      store_split<kSplit, kLoT>(sS, r_hi * kLdN + c, S[nt][2], S[nt][3]);
    }
  };
  if constexpr (kW16) store_s16();
  for (int64_t it = 0; it < count; ++it) {
    if constexpr (!kReverse) {  // (the reverse walk is never traced)
      if (tracing && (it & 15) == 0 && (it >> 4) < kWalkTraceSteps) rec[4 + (it >> 4)] = m16::global_ns();
    }
    const int st = static_cast<int>(it % kStages);
    const int64_t ahead = it + kStages - 1;
    if constexpr (kW16) {
      if (ahead < count) wait_ready(ahead);  // (ordered before the copies by the barrier below)
      // in flight: the copies of chunks it … min(it + kStages − 2, count − 1); this one's done
      const int64_t newer = count - 1 - it;
      if (kStages >= 4 && newer >= 2) {
        wait_group<2>();
      } else if (kStages >= 3 && newer >= 1) {
        wait_group<1>();
      } else {
        wait_group<0>();
      }
      // this chunk's copies and S16 (stored at the end of the last step) visible; every warp past
      // the last chunk's products. The next chunk's copies are issued after this step's first
      // product, below: off the chain from S to that product
      __syncthreads();
    } else if (ahead < count) {
      // (ready, the split forward pass of HORIZONSTREAM_GD_OVERLAP32: thread 0 waits for the
      // chunk's flag, the barrier orders that before every thread's copies; kDirect: the stage's
      // kdec was read by the last step's second product, after its last barrier, so the barrier
      // is there without flags too)
      if (kSplit && !kReverse && (ready != nullptr || kDirect)) {
        wait_ready(ahead);
        __syncthreads();
      }
      // stage ahead % kStages = (it − 1) % kStages was last read (W, kdec, U, γ; reverse: C)
      // before the third barrier of iteration it − 1
      prefetch(ahead, static_cast<int>(ahead % kStages));
      wait_group<kStages - 1>();
    } else {
      // the groups still allowed in flight: those of the chunks after this one
      const int64_t after = count - 1 - it;
      if (after >= 2) {
        wait_group<2>();
      } else if (after == 1) {
        wait_group<1>();
      } else {
        wait_group<0>();
      }
    }
    if constexpr (!kW16) __syncthreads();  // this chunk's copies visible; every warp past the last chunk's products
    const int64_t ch = chunk_at(it) * H + h;
    // kOut32: this lane's A-fragment values of the chunk's fp32 qe and A (the chunk's flag was
    // waited for before an earlier barrier; .cg: from L2), issued now, used by the two products
    float xq[kC / 16][8] = {}, xa[kC / 16][8] = {};  // (kDirect without kOut: unread)
    if constexpr (kOut32) {
      const float* qe_c = static_cast<const float*>(qe_) + ch * kC * kC;
      const float* A_c = static_cast<const float*>(A_) + ch * kC * kC;
#pragma unroll
      for (int ks = 0; ks < kC / 16; ++ks)
#pragma unroll
        for (int half = 0; half < 2; ++half) {
          const int col = 16 * ks + 8 * half + 2 * t;
          const float2 q_lo = __ldcg(reinterpret_cast<const float2*>(qe_c + r_lo * kC + col));
          const float2 q_hi = __ldcg(reinterpret_cast<const float2*>(qe_c + r_hi * kC + col));
          const float2 a_lo = __ldcg(reinterpret_cast<const float2*>(A_c + r_lo * kC + col));
          const float2 a_hi = __ldcg(reinterpret_cast<const float2*>(A_c + r_hi * kC + col));
          xq[ks][4 * half] = q_lo.x, xq[ks][4 * half + 1] = q_lo.y, xq[ks][4 * half + 2] = q_hi.x,
          xq[ks][4 * half + 3] = q_hi.y;
          xa[ks][4 * half] = a_lo.x, xa[ks][4 * half + 1] = a_lo.y, xa[ks][4 * half + 2] = a_hi.x,
          xa[ks][4 * half + 3] = a_hi.y;
        }
    }
    const E* tW = kW16 ? st_w16(st) : sW;  // the operand tiles of this step
    const E* tK = kW16 ? st_k16(st) : sKd;
    // W and kdec to bf16 tiles (kW16: they came as such); S to its bf16 tile and, in fp32, to
    // the saved entering states
    for (int idx = threadIdx.x; !kW16 && !kDirect && idx < kC * kC / 4; idx += kNT) {
      const int i = idx / (kC / 4), j = 4 * (idx % (kC / 4));
      const float4 w = *reinterpret_cast<const float4*>(st_w(st) + 4 * idx);
      const float4 kd = *reinterpret_cast<const float4*>(st_k(st) + 4 * idx);
      // (8-byte stores: four values of a row at a time)
      auto store4 = [&](E* tile, const float4& x) {
        uint32_t h0, h1, l0 = 0, l1 = 0;
        pack_split<kSplit>(x.x, x.y, h0, l0);
        pack_split<kSplit>(x.z, x.w, h1, l1);
        *reinterpret_cast<uint2*>(tile + i * kLdK + j) = make_uint2(h0, h1);
        if constexpr (kSplit) *reinterpret_cast<uint2*>(tile + kLo + i * kLdK + j) = make_uint2(l0, l1);
      };
      store4(sW, w);
      store4(sKd, kd);
    }
    if constexpr (!kW16) store_s16();
    if (!kOut || saved != nullptr) store_state(saved + ch * KV);
    const float g_lo = st_g(st)[r_lo], g_hi = st_g(st)[r_hi];  // read before the stage is reused
    float y[2][4] = {};  // reverse: this lane's elements of C, likewise read now
    if (kReverse) {
#pragma unroll
      for (int nt = 0; nt < 2; ++nt) {
        const int c = 8 * nt + 2 * t;
        y[nt][0] = st_y(st)[r_lo * kCols + c];
        y[nt][1] = st_y(st)[r_lo * kCols + c + 1];
        y[nt][2] = st_y(st)[r_hi * kCols + c];
        y[nt][3] = st_y(st)[r_hi * kCols + c + 1];
      }
    }
    if constexpr (!kW16) __syncthreads();  // W16, kdec16, S16 complete (kW16: at the step's first barrier)
    // new_v[16·warp + ·][16 columns] = U − W · S (reverse: dU = G + kdec · dS)
    float acc[2][4] = {};
    float oacc[2][4] = {};  // kOut: this warp's 16 rows of O at the block's columns
    if constexpr (kDirect) {
      // W's fragments from the fp32 stage (rows r_lo, r_hi; columns 16 ks + 2t, +1, +8, +9), and
      // O = qe · S_c beside, as kOut32 below
      const float* wst = st_w(st);
      products_split_out<kLoT, kOut32>(
          acc,
          [&](uint32_t(&hi)[4], uint32_t(&lo)[4], int ks) {
            const int col = 16 * ks + 2 * t;
            const float2 x0 = *reinterpret_cast<const float2*>(wst + r_lo * kLdWd + col);
            const float2 x1 = *reinterpret_cast<const float2*>(wst + r_hi * kLdWd + col);
            const float2 x2 = *reinterpret_cast<const float2*>(wst + r_lo * kLdWd + col + 8);
            const float2 x3 = *reinterpret_cast<const float2*>(wst + r_hi * kLdWd + col + 8);
            pack_split<true>(x0.x, x0.y, hi[0], lo[0]);
            pack_split<true>(x1.x, x1.y, hi[1], lo[1]);
            pack_split<true>(x2.x, x2.y, hi[2], lo[2]);
            pack_split<true>(x3.x, x3.y, hi[3], lo[3]);
          },
          oacc, xq, sS, b_row, b_col);
    } else if constexpr (kOut32) {
      // and O = qe · S_c in split form, on the same B fragments of S16 (hi and lo)
      products_split_out<kLo, true>(
          acc,
          [&](uint32_t(&hi)[4], uint32_t(&lo)[4], int ks) {
            m16::ldsm_x4(hi, tW + a_row * kLdK + ks * 16 + a_col);
            m16::ldsm_x4(lo, tW + kLo + a_row * kLdK + ks * 16 + a_col);
          },
          oacc, xq, sS, b_row, b_col);
    } else if constexpr (kOut16) {
      // and O = qe · S_c, on the same B fragments of S16
      products_shared_b(
          acc, [&](uint32_t(&f)[4], int ks) { m16::ldsm_x4(f, tW + a_row * kLdK + ks * 16 + a_col); }, oacc,
          [&](uint32_t(&f)[4], int ks) { m16::ldsm_x4(f, st_q16(st) + a_row * kLdK + ks * 16 + a_col); }, sS, b_row,
          b_col);
    } else {
      product_k64<kSplit>(
          acc, [&](uint32_t(&f)[4], int ks, int off) { m16::ldsm_x4(f, tW + off + a_row * kLdK + ks * 16 + a_col); },
          sS, b_row, b_col);
    }
    if constexpr (kW16) {
      // stage ahead % kStages = (it − 1) % kStages: its bf16 tiles were read by the last
      // chunk's products, which every warp has left (the step's first barrier)
      if (ahead < count) prefetch(ahead, static_cast<int>(ahead % kStages));
    }
    float* Xc = X + ch * KV;
#pragma unroll
    for (int nt = 0; nt < 2; ++nt) {
      const int c = 8 * nt + 2 * t;
      const float* u = st_u(st);
      float n0, n1, n2, n3;
      if constexpr (kUReg) {
        n0 = u_cur[nt][0] - acc[nt][0], n1 = u_cur[nt][1] - acc[nt][1];
        n2 = u_cur[nt][2] - acc[nt][2], n3 = u_cur[nt][3] - acc[nt][3];
      } else if constexpr (kReverse) {
        n0 = u[r_lo * kCols + c] + acc[nt][0], n1 = u[r_lo * kCols + c + 1] + acc[nt][1];
        n2 = u[r_hi * kCols + c] + acc[nt][2], n3 = u[r_hi * kCols + c + 1] + acc[nt][3];
      } else {
        n0 = u[r_lo * kCols + c] - acc[nt][0], n1 = u[r_lo * kCols + c + 1] - acc[nt][1];
        n2 = u[r_hi * kCols + c] - acc[nt][2], n3 = u[r_hi * kCols + c + 1] - acc[nt][3];
      }
      if (!kOut || saved != nullptr) {  // (kOut without saving: only O reads new_v, from nv16 below)
        *reinterpret_cast<float2*>(Xc + static_cast<int64_t>(r_lo) * V + v0 + c) = make_float2(n0, n1);
        *reinterpret_cast<float2*>(Xc + static_cast<int64_t>(r_hi) * V + v0 + c) = make_float2(n2, n3);
      }
      // reverse: −dU into the operand, so that the product below subtracts Wᵀ dU
      constexpr float sgn = kReverse ? -1.f : 1.f;
      store_split<kSplit, kLoT>(sN, r_lo * kLdN + c, sgn * n0, sgn * n1);
      store_split<kSplit, kLoT>(sN, r_hi * kLdN + c, sgn * n2, sgn * n3);
    }
    // the next chunk's U over this one's, now read (its flag was waited for at this step or
    // before, ahead of a barrier already passed)
    if (kUReg && it + 1 < count) load_u(it + 1, u_cur);
    // new_v16 complete; the stage's W, kdec, U, γ (reverse: C) no longer read (kDirect: kdec is,
    // by the product below, so its next copy waits for the next step's first barrier)
    __syncthreads();
    // S ← diag(γ) S + kdecᵀ new_v (state rows are K indices: this lane's rows r_lo, r_hi);
    // reverse: dS ← diag(γ) dS + C − Wᵀ dU
#pragma unroll
    for (int nt = 0; nt < 2; ++nt) {
      S[nt][0] *= g_lo;
      S[nt][1] *= g_lo;
      S[nt][2] *= g_hi;
      S[nt][3] *= g_hi;
      if constexpr (kReverse) {
#pragma unroll
        for (int j = 0; j < 4; ++j) S[nt][j] += y[nt][j];
      }
    }
    if constexpr (kOut32 || kDirect) {
      // kdecᵀ · new_v and (kOut32) O += A · new_v in split form, on the same B fragments of nv16
      // (hi and lo); kDirect: kdecᵀ's fragments from the fp32 stage (element [m][k] = kdec[k][m]:
      // rows k = 16 ks + 2t, +1, +8, +9 of columns r_lo, r_hi)
      const float* kst = st_k(st);
      products_split_out<kLoT, kOut32>(
          S,
          [&](uint32_t(&hi)[4], uint32_t(&lo)[4], int ks) {
            if constexpr (kDirect) {
              const float* k0 = kst + (16 * ks + 2 * t) * kLdKd;
              pack_split<true>(k0[r_lo], k0[kLdKd + r_lo], hi[0], lo[0]);
              pack_split<true>(k0[r_hi], k0[kLdKd + r_hi], hi[1], lo[1]);
              pack_split<true>(k0[8 * kLdKd + r_lo], k0[9 * kLdKd + r_lo], hi[2], lo[2]);
              pack_split<true>(k0[8 * kLdKd + r_hi], k0[9 * kLdKd + r_hi], hi[3], lo[3]);
            } else {
              m16::ldsm_x4_trans(hi, tK + (ks * 16 + at_k) * kLdK + at_m);
              m16::ldsm_x4_trans(lo, tK + kLo + (ks * 16 + at_k) * kLdK + at_m);
            }
          },
          oacc, xa, sN, b_row, b_col);
      if constexpr (kOut32) {
        // O's rows of this chunk, in fp32 (as kOut16 below)
        const int64_t c_global = chunk_at(it), t0 = chunks[4 * c_global + 1];
        const int len = static_cast<int>(chunks[4 * c_global + 2]);
        float* o32 = static_cast<float*>(o_);
#pragma unroll
        for (int nt = 0; nt < 2; ++nt) {
          const int col = v0 + 8 * nt + 2 * t;
          if (r_lo < len)
            *reinterpret_cast<float2*>(o32 + ((t0 + r_lo) * H + h) * static_cast<int64_t>(V) + col) =
                make_float2(oacc[nt][0], oacc[nt][1]);
          if (r_hi < len)
            *reinterpret_cast<float2*>(o32 + ((t0 + r_hi) * H + h) * static_cast<int64_t>(V) + col) =
                make_float2(oacc[nt][2], oacc[nt][3]);
        }
      }
    } else if constexpr (kOut16) {
      // and O += A · new_v, on the same B fragments of nv16
      products_shared_b(
          S, [&](uint32_t(&f)[4], int ks) { m16::ldsm_x4_trans(f, tK + (ks * 16 + at_k) * kLdK + at_m); }, oacc,
          [&](uint32_t(&f)[4], int ks) { m16::ldsm_x4(f, st_a16(st) + a_row * kLdK + ks * 16 + a_col); }, sN, b_row,
          b_col);
      store_s16();  // the next step's S16, first: its first product waits on it
      // O's rows of this chunk (rows ≥ its length belong to the next chunk or sequence); the
      // chunk table's loads are off the chain (nothing below feeds the next step)
      const int64_t c_global = chunk_at(it), t0 = chunks[4 * c_global + 1];
      const int len = static_cast<int>(chunks[4 * c_global + 2]);
#pragma unroll
      for (int nt = 0; nt < 2; ++nt) {
        const int col = v0 + 8 * nt + 2 * t;
        if (r_lo < len)
          *reinterpret_cast<uint32_t*>(o + ((t0 + r_lo) * H + h) * static_cast<int64_t>(V) + col) =
              m16::pack2<E>(oacc[nt][0], oacc[nt][1]);
        if (r_hi < len)
          *reinterpret_cast<uint32_t*>(o + ((t0 + r_hi) * H + h) * static_cast<int64_t>(V) + col) =
              m16::pack2<E>(oacc[nt][2], oacc[nt][3]);
      }
    } else {
      product_k64<kSplit>(
          S,
          [&](uint32_t(&f)[4], int ks, int off) { m16::ldsm_x4_trans(f, tK + off + (ks * 16 + at_k) * kLdK + at_m); },
          sN, b_row, b_col);
      if constexpr (kW16) store_s16();
    }
  }
  store_state(finish + nh * KV);
  if (tracing) {
    rec[0] = m16::sm_id();
    rec[2] = m16::global_ns();
    rec[3] = wait_cycles;
  }
}

}  // namespace horizonstream::cuda::gd16
