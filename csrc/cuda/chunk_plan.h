// Helpers shared by the chunked CUDA kernels (gla.cu, gated_delta.cu): the chunk table of a
// dense batch (written on the device, kept per shape) or of a cu_seqlens pack (built on the
// host), and the opt-in to large dynamic shared memory.
#pragma once

#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGraphsC10Utils.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <cstdint>
#include <map>
#include <mutex>
#include <optional>
#include <tuple>
#include <utility>
#include <vector>

namespace horizonstream::cuda {

struct Plan {
  at::Tensor chunks;  // int64 [C, 4] on the device: sequence, first token, length, index
  at::Tensor seqs;    // int64 [N, 2]: first chunk, number of chunks
  at::Tensor bounds;  // int64 [N, 2]: first token, length
  int64_t n_chunks = 0, n_seqs = 0;
};

// The tables of a cu_seqlens pack, from the offsets' values on the host. Chunks never
// straddle a sequence boundary: each sequence is cut from its own start.
inline Plan build_packed_plan(const char* op, int64_t B, int64_t T, const at::Tensor& cu,
                              const at::Device& dev, int64_t chunk) {
  TORCH_CHECK(B == 1, op, ": cu_seqlens requires B == 1, got B = ", B);
  TORCH_CHECK(!at::isFloatingType(cu.scalar_type()) && cu.scalar_type() != at::kBool,
              op, ": cu_seqlens must be an integer tensor, got ", cu.scalar_type());
  TORCH_CHECK(cu.dim() == 1 && cu.numel() >= 2, op, ": cu_seqlens must be 1-D with N + 1 entries");
  const at::Tensor offsets = cu.to(at::kCPU, at::kLong).contiguous();  // synchronises
  const int64_t* p = offsets.data_ptr<int64_t>();
  const int64_t n = offsets.numel() - 1;
  TORCH_CHECK(p[0] == 0 && p[n] == T, op, ": cu_seqlens must start at 0 and end at T = ", T,
              ", got ", p[0], " ... ", p[n]);
  std::vector<int64_t> bos_len;
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(p[i + 1] >= p[i], op, ": cu_seqlens must be non-decreasing, got ", p[i],
                " then ", p[i + 1]);
    bos_len.push_back(p[i]);
    bos_len.push_back(p[i + 1] - p[i]);
  }
  Plan plan;
  plan.n_seqs = static_cast<int64_t>(bos_len.size() / 2);
  std::vector<int64_t> chunks, seqs;
  for (int64_t n = 0; n < plan.n_seqs; ++n) {
    const int64_t bos = bos_len[2 * n], len = bos_len[2 * n + 1];
    seqs.push_back(static_cast<int64_t>(chunks.size() / 4));
    int64_t count = 0;
    for (int64_t t = 0; t < len; t += chunk, ++count)
      chunks.insert(chunks.end(), {n, bos + t, std::min<int64_t>(chunk, len - t), count});
    seqs.push_back(count);
  }
  plan.n_chunks = static_cast<int64_t>(chunks.size() / 4);
  // Pinned staging + an asynchronous copy: a copy from pageable memory makes the host wait
  // for all work already queued on the stream, so every call would drain the GPU before it
  // could launch its own kernels. (The caching host allocator keeps the pinned block alive
  // until the copy has run.)
  auto to_dev = [&](std::vector<int64_t>& xs, int64_t cols) {
    if (xs.empty()) xs.assign(cols, 0);
    return at::tensor(xs, at::kLong).view({-1, cols}).pin_memory().to(
        at::TensorOptions().device(dev), /*non_blocking=*/true);
  };
  plan.chunks = to_dev(chunks, 4);
  plan.seqs = to_dev(seqs, 2);
  plan.bounds = to_dev(bos_len, 2);
  return plan;
}

// The tables of a dense batch (B sequences of T tokens each, `per_seq` chunks each), written
// on the device: no host staging and no host-to-device copy, so it is also a plain kernel
// node inside a CUDA graph capture. (A template: one definition for every file that includes
// this header.)
template <typename Index>
__global__ void dense_plan_kernel(Index B, Index T, Index chunk, Index per_seq, Index* __restrict__ chunks,
                                  Index* __restrict__ seqs, Index* __restrict__ bounds) {
  const Index i = static_cast<Index>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i < B * per_seq) {
    const Index n = i / per_seq, j = i % per_seq;
    chunks[4 * i] = n;
    chunks[4 * i + 1] = n * T + j * chunk;
    chunks[4 * i + 2] = T - j * chunk < chunk ? T - j * chunk : chunk;
    chunks[4 * i + 3] = j;
  }
  if (i < B) {
    seqs[2 * i] = i * per_seq;
    seqs[2 * i + 1] = per_seq;
    bounds[2 * i] = i * T;
    bounds[2 * i + 1] = T;
  }
}

// `keep`: the tables go to memory of their own (cudaMalloc, never freed) rather than to
// PyTorch's caching allocator, whose pools can be rewound under a kept plan (CUDA graph
// trees, torch.compile's reduce-overhead mode, record a warm-up's allocations and later
// treat blocks they do not track as free; so can torch.cuda.use_mem_pool's pools).
inline Plan build_dense_plan(int64_t B, int64_t T, const at::Device& dev, int64_t chunk, bool keep) {
  Plan plan;
  const int64_t per_seq = (T + chunk - 1) / chunk;
  plan.n_seqs = B;
  plan.n_chunks = B * per_seq;
  const auto opts = at::TensorOptions().device(dev).dtype(at::kLong);
  // never empty (as build_packed_plan's): a valid pointer even with no chunks, where no
  // kernel reads it
  const int64_t chunk_rows = std::max<int64_t>(plan.n_chunks, 1), seq_rows = std::max<int64_t>(B, 1);
  if (keep) {
    int64_t* base = nullptr;
    const size_t bytes = sizeof(int64_t) * static_cast<size_t>(4 * chunk_rows + 4 * seq_rows);
    C10_CUDA_CHECK(cudaMalloc(reinterpret_cast<void**>(&base), bytes));
    const auto no_free = [](void*) {};
    plan.chunks = at::from_blob(base, {chunk_rows, 4}, no_free, opts);
    plan.seqs = at::from_blob(base + 4 * chunk_rows, {seq_rows, 2}, no_free, opts);
    plan.bounds = at::from_blob(base + 4 * chunk_rows + 2 * seq_rows, {seq_rows, 2}, no_free, opts);
  } else {
    plan.chunks = at::empty({chunk_rows, 4}, opts);
    plan.seqs = at::empty({seq_rows, 2}, opts);
    plan.bounds = at::empty({seq_rows, 2}, opts);
  }
  const int64_t rows = std::max(plan.n_chunks, B);
  if (rows > 0) {
    constexpr int kPlanThreads = 256;
    const auto grid = static_cast<unsigned>((rows + kPlanThreads - 1) / kPlanThreads);
    dense_plan_kernel<int64_t><<<grid, kPlanThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
        B, T, chunk, per_seq, plan.chunks.data_ptr<int64_t>(), plan.seqs.data_ptr<int64_t>(),
        plan.bounds.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return plan;
}

// The plan of a call. cu_seqlens packs: built from the offsets' values on the host (one
// synchronising read of the offsets). Dense batches: their tables depend on (B, T, chunk,
// device) only, are written on the device by one small kernel, and are kept, so that later
// calls launch nothing for them. A kept plan is complete (its stream synchronised once) before
// any call can see it: calls on other streams read it too. The kept tables are never written
// and never freed, because a CUDA graph captured with a kept plan reads them at every
// replay; the cache stops growing at kMaxKeptPlans shapes (a few KB each), and later shapes,
// and shapes first seen inside a graph capture, get a fresh table from the kernel (in the
// capture, a node of the graph). The one synchronisation per new shape is not allowed while
// another thread captures a graph in the global capture mode: warm up each shape first (as
// for any capture).
inline Plan make_plan(const char* op, int64_t B, int64_t T, const std::optional<at::Tensor>& cu,
                      const at::Device& dev, int64_t chunk) {
  if (cu.has_value() && cu->defined()) return build_packed_plan(op, B, T, *cu, dev, chunk);
  constexpr size_t kMaxKeptPlans = 256;
  using Key = std::tuple<int64_t, int64_t, int64_t, int>;
  static std::mutex mutex;
  static auto* kept = new std::map<Key, Plan>();  // leaked: no CUDA frees at process exit
  const Key key{B, T, chunk, static_cast<int>(dev.index())};
  bool full;
  {
    const std::lock_guard<std::mutex> lock(mutex);
    const auto it = kept->find(key);
    if (it != kept->end()) return it->second;
    full = kept->size() >= kMaxKeptPlans;
  }
  const bool capturing = c10::cuda::currentStreamCaptureStatusMayInitCtx() != c10::cuda::CaptureStatus::None;
  if (capturing || full) return build_dense_plan(B, T, dev, chunk, /*keep=*/false);
  Plan plan = build_dense_plan(B, T, dev, chunk, /*keep=*/true);
  C10_CUDA_CHECK(cudaStreamSynchronize(c10::cuda::getCurrentCUDAStream()));  // once per shape
  const std::lock_guard<std::mutex> lock(mutex);
  // a thread that built the same plan meanwhile: the first one kept serves both (this one's
  // few bytes stay allocated, as a kept plan's do)
  return kept->emplace(key, plan).first->second;
}

// The opt-in maximum of dynamic shared memory per block on the current device (227 KB on
// an H100/H200).
// The device's SM count (the `auto` kernel choices compare their block counts with it).
inline int sm_count(int device) {
  int sms = 0;
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  return sms;
}

inline size_t max_smem_optin() {
  int dev = 0, bytes = 0;
  C10_CUDA_CHECK(cudaGetDevice(&dev));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&bytes, cudaDevAttrMaxSharedMemoryPerBlockOptin, dev));
  return static_cast<size_t>(bytes);
}

// Lets `kernel` launch with `bytes` of dynamic shared memory. The attribute is set to the
// device's maximum rather than to `bytes`: a kernel whose size depends on its arguments
// would otherwise race between host threads (one thread lowering the limit under
// another's launch).
// The attribute is set once per (kernel, device): the calls after the first do a lookup
// instead of three driver calls.
template <typename Kernel>
void allow_smem(Kernel kernel, size_t bytes) {
  if (bytes <= 48 * 1024) return;
  int dev = 0;
  C10_CUDA_CHECK(cudaGetDevice(&dev));
  static std::mutex mutex;
  static auto* opted_in = new std::map<std::pair<const void*, int>, size_t>();  // → the limit
  const std::pair<const void*, int> key{reinterpret_cast<const void*>(kernel), dev};
  size_t limit = 0;
  {
    const std::lock_guard<std::mutex> lock(mutex);
    const auto it = opted_in->find(key);
    if (it != opted_in->end()) limit = it->second;
  }
  const bool known = limit != 0;
  if (!known) limit = max_smem_optin();
  TORCH_CHECK(bytes <= limit, "a kernel needs ", bytes, " bytes of shared memory; this GPU allows ",
              limit, " per block (the CUDA kernels are built and tuned for H100/H200)");
  if (known) return;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(limit)));
  const std::lock_guard<std::mutex> lock(mutex);
  opted_in->emplace(key, limit);
}

// Sets `kernel`'s preferred shared-memory carveout (cudaFuncAttributePreferredSharedMemoryCarveout:
// a percentage of the SM's largest shared-memory configuration, or -1, the driver's own
// choice). Why it matters for kernels that share SMs: the L1 / shared split of an SM is fixed
// while blocks are resident, and by default the driver sizes it for the kernel being launched
// alone. A kernel launched first with one 80 KB block per SM (gd_state16's fused walk) can thus
// leave its SMs at a configuration too small for the blocks of a second kernel that is meant to
// run beside it. Set only when it changes (a lookup otherwise), so that calls can switch it; an
// instantiation launched both overlapped and not (e.g. by a forward and by the backward's
// recomputation) pays two cudaFuncSetAttribute calls per switch, which are not stream
// operations (a graph capture does not record them).
template <typename Kernel>
void prefer_carveout(Kernel kernel, int percent) {
  int dev = 0;
  C10_CUDA_CHECK(cudaGetDevice(&dev));
  static std::mutex mutex;
  static auto* set = new std::map<std::pair<const void*, int>, int>();  // → the percentage set
  const std::pair<const void*, int> key{reinterpret_cast<const void*>(kernel), dev};
  const std::lock_guard<std::mutex> lock(mutex);
  const auto it = set->find(key);
  if (it != set->end() && it->second == percent) return;
  if (it == set->end() && percent == -1) {
    (*set)[key] = -1;  // the attribute's initial value
    return;
  }
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout, percent));
  (*set)[key] = percent;
}

}  // namespace horizonstream::cuda
