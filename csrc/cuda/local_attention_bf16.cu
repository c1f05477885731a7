// The bf16 instantiation of the local-attention tensor-core kernels (one file per dtype so
// that they compile in parallel; see local_attention_kernels.cuh).
#include "cuda/local_attention_kernels.cuh"

namespace horizonstream::cuda::la {
template void launch_forward<__nv_bfloat16>(const FwdArgs&, int, int, Fwd128, cudaStream_t);
template void launch_backward<__nv_bfloat16>(const BwdArgs&, int, int, cudaStream_t);
}  // namespace horizonstream::cuda::la
