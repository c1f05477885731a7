// Staging of one 64×64 tile into shared memory by a block of 256 threads, shared by the
// chunk kernels of gla.cu and gated_delta.cu.
//
// Thread x owns column x % 64 of rows x / 64 + 4·r (r < 16). All 16 loads of a thread are
// issued before its first shared-memory store (two unrolled phases, predicated loads): a
// loop of load → store pairs keeps one load in flight per thread, and the 16 dependent DRAM
// round trips per tile were what the first H100 timings (chunk_gla at 4.6% of its memory
// floor) paid for. Every caller's block must have exactly kStageThreads threads.
#pragma once

namespace horizonstream::cuda {

constexpr int kStageEdge = 64;
constexpr int kStageThreads = 256;
constexpr int kStagePerThread = kStageEdge * kStageEdge / kStageThreads;
constexpr int kStageRowStep = kStageThreads / kStageEdge;

// dst[i·kLd + j] = store(load(i, j)) for the 64×64 tile. `load(i, j)` returns the element as
// a float (0 outside the data: callers predicate it), `store` converts it for dst.
template <int kLd, typename Dst, typename Load, typename Store>
__device__ __forceinline__ void stage_tile(Dst* dst, Load load, Store store) {
  const int j = static_cast<int>(threadIdx.x) % kStageEdge;
  const int i0 = static_cast<int>(threadIdx.x) / kStageEdge;
  float val[kStagePerThread];
#pragma unroll
  for (int r = 0; r < kStagePerThread; ++r) val[r] = load(i0 + r * kStageRowStep, j);
#pragma unroll
  for (int r = 0; r < kStagePerThread; ++r) dst[(i0 + r * kStageRowStep) * kLd + j] = store(val[r]);
}

template <int kLd, typename Load>
__device__ __forceinline__ void stage_tile(float* dst, Load load) {
  stage_tile<kLd>(dst, load, [](float x) { return x; });
}

}  // namespace horizonstream::cuda
