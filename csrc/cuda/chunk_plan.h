// Host-side helpers shared by the chunked CUDA kernels (gla.cu, gated_delta.cu): the chunk
// table of a dense batch or a cu_seqlens pack, and the opt-in to large dynamic shared memory.
#pragma once

#include <ATen/ATen.h>
#include <c10/cuda/CUDAException.h>

#include <algorithm>
#include <cstdint>
#include <optional>
#include <vector>

namespace horizonstream::cuda {

struct Plan {
  at::Tensor chunks;  // int64 [C, 4] on the device: sequence, first token, length, index
  at::Tensor seqs;    // int64 [N, 2]: first chunk, number of chunks
  at::Tensor bounds;  // int64 [N, 2]: first token, length
  int64_t n_chunks = 0, n_seqs = 0;
};

// Chunks never straddle a sequence boundary: each sequence is cut from its own start.
inline Plan make_plan(const char* op, int64_t B, int64_t T, const std::optional<at::Tensor>& cu,
                      const at::Device& dev, int64_t chunk) {
  std::vector<int64_t> bos_len;
  if (cu.has_value() && cu->defined()) {
    TORCH_CHECK(B == 1, op, ": cu_seqlens requires B == 1, got B = ", B);
    TORCH_CHECK(!at::isFloatingType(cu->scalar_type()) && cu->scalar_type() != at::kBool,
                op, ": cu_seqlens must be an integer tensor, got ", cu->scalar_type());
    TORCH_CHECK(cu->dim() == 1 && cu->numel() >= 2, op, ": cu_seqlens must be 1-D with N + 1 entries");
    const at::Tensor offsets = cu->to(at::kCPU, at::kLong).contiguous();  // synchronises
    const int64_t* p = offsets.data_ptr<int64_t>();
    const int64_t n = offsets.numel() - 1;
    TORCH_CHECK(p[0] == 0 && p[n] == T, op, ": cu_seqlens must start at 0 and end at T = ", T,
                ", got ", p[0], " ... ", p[n]);
    for (int64_t i = 0; i < n; ++i) {
      TORCH_CHECK(p[i + 1] >= p[i], op, ": cu_seqlens must be non-decreasing, got ", p[i],
                  " then ", p[i + 1]);
      bos_len.push_back(p[i]);
      bos_len.push_back(p[i + 1] - p[i]);
    }
  } else {
    for (int64_t b = 0; b < B; ++b) {
      bos_len.push_back(b * T);
      bos_len.push_back(T);
    }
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

// The opt-in maximum of dynamic shared memory per block on the current device (227 KB on
// an H100/H200).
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
template <typename Kernel>
void allow_smem(Kernel kernel, size_t bytes) {
  if (bytes <= 48 * 1024) return;
  const size_t limit = max_smem_optin();
  TORCH_CHECK(bytes <= limit, "a kernel needs ", bytes, " bytes of shared memory; this GPU allows ",
              limit, " per block (the CUDA kernels are built and tuned for H100/H200)");
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(limit)));
}

}  // namespace horizonstream::cuda
