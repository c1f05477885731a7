// Every operator schema of the horizonstream namespace lives here, in one TORCH_LIBRARY.
// Device files (csrc/cpu/*.cpp, csrc/cuda/*.cu) only register implementations;
// horizonstream_kernels/*.py adds the fake (meta) kernels and the autograd formulas.
#include <torch/library.h>

#include "cpu/blas.h"

TORCH_LIBRARY(horizonstream, m) {
  // Gated linear attention, kernels.md §1. Layout [B, T, H, K] / [B, T, H, V]; with
  // cu_seqlens B == 1 and the N = len(cu_seqlens) - 1 segments are independent sequences.
  // final_state is always returned ([N, H, K, V]); the Python wrapper drops it when not
  // asked for, so the schema has a fixed arity.
  m.def(
      "chunk_gla_fwd(Tensor q, Tensor k, Tensor v, Tensor g, float scale, "
      "Tensor? initial_state, Tensor? cu_seqlens) -> (Tensor o, Tensor final_state)");
  m.def(
      "fused_recurrent_gla_fwd(Tensor q, Tensor k, Tensor v, Tensor g, float scale, "
      "Tensor? initial_state, Tensor? cu_seqlens) -> (Tensor o, Tensor final_state)");
  // Gradients of both forwards (they compute the same function). dht is the gradient of
  // the final state (None = 0). dh0 is the gradient of the initial state (of a zero state
  // when initial_state is None).
  m.def(
      "chunk_gla_bwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor do, Tensor? dht, "
      "float scale, Tensor? initial_state, Tensor? cu_seqlens) "
      "-> (Tensor dq, Tensor dk, Tensor dv, Tensor dg, Tensor dh0)");
  // One streaming step of T <= 64 tokens; state [N, H, K, V] fp32 is updated in place.
  m.def(
      "gla_step_(Tensor q, Tensor k, Tensor v, Tensor g, Tensor(a!) state, float scale) "
      "-> Tensor o");
  // Gated delta rule with channel-wise decay, kernels.md §2 (g is the log decay here: the
  // A_log / dt_bias gate and the q/k L2 norm are applied by the Python op around it).
  m.def(
      "gated_delta_fwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, float scale, "
      "Tensor? initial_state, Tensor? cu_seqlens) -> (Tensor o, Tensor final_state)");
  m.def(
      "gated_delta_bwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, Tensor do, "
      "Tensor? dht, float scale, Tensor? initial_state, Tensor? cu_seqlens) "
      "-> (Tensor dq, Tensor dk, Tensor dv, Tensor dg, Tensor dbeta, Tensor dh0)");
  // One streaming step of the token recurrence; state [N, H, K, V] is updated in place
  // (fp32; fp64 for fp64 inputs on the CPU).
  m.def(
      "gated_delta_step_(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, Tensor(a!) state, "
      "float scale) -> Tensor o");
  // The in-op preparation of q, k (per-head L2 norm) and g (the A_log / dt_bias decay) in
  // one pass (CUDA; the CPU kernel and the backward are in gated_delta.py). Outputs not
  // asked for (l2norm / gate false) are empty.
  m.def(
      "gated_delta_prepare(Tensor q, Tensor k, Tensor g, Tensor? A_log, Tensor? dt_bias, "
      "bool l2norm, bool gate) -> (Tensor qn, Tensor kn, Tensor g_eff)");
  // Its gradients in one pass (CUDA only; the CPU path is the PyTorch formula in
  // gated_delta.py): dq, dk (empty without l2norm), dg in g's dtype (empty without the gate),
  // and the per-block partial sums dA_parts [G, H] and ddt_parts [G, H, K] (fp32), which the
  // caller sums over G: a fixed order, so the gradients of A_log and dt_bias are deterministic.
  m.def(
      "gated_delta_prepare_bwd(Tensor q, Tensor k, Tensor g, Tensor? A_log, Tensor? dt_bias, "
      "Tensor dqn, Tensor dkn, Tensor dg_eff, bool l2norm, bool gate) "
      "-> (Tensor dq, Tensor dk, Tensor dg, Tensor dA_parts, Tensor ddt_parts)");
  // The same function and gradients by the chunked (UT-transform) kernels, for
  // chunk_gated_delta; gated_delta_fwd/bwd above stay the token recurrence (recurrent op, step).
  m.def(
      "chunk_gated_delta_fwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, float scale, "
      "Tensor? initial_state, Tensor? cu_seqlens) -> (Tensor o, Tensor final_state)");
  // chunk_gated_delta_fwd of gated_delta_prepare's outputs, that preparation done inside the
  // chunk transform where the CUDA kernel can (bf16, K = 64), else the two ops; forward only
  // (CUDA; chunk_gated_delta takes it for calls that need no gradient, when
  // HORIZONSTREAM_GD_FUSED_PREPARE=on, the default).
  m.def(
      "chunk_gated_delta_prepared_fwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, Tensor? A_log, "
      "Tensor? dt_bias, float scale, Tensor? initial_state, Tensor? cu_seqlens, bool l2norm, bool gate) "
      "-> (Tensor o, Tensor final_state)");
  m.def(
      "chunk_gated_delta_bwd(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, Tensor do, "
      "Tensor? dht, float scale, Tensor? initial_state, Tensor? cu_seqlens) "
      "-> (Tensor dq, Tensor dk, Tensor dv, Tensor dg, Tensor dbeta, Tensor dh0)");
  // chunk_gated_delta_fwd that also returns the fp32 scratch its backward reads (CUDA;
  // chunk_gated_delta takes the pair for calls that need gradients, when
  // HORIZONSTREAM_GD_SAVE_SCRATCH=on, the default): saved is ten fp32 tensors of [rows, H, ·]
  // (qe, kdec, w, new_v, A, gamma, states, M, Tinv, ke; rows = B·⌈T/64⌉, or with cu_seqlens
  // ⌊(T_total + 63·N) / 64⌋), and chunk_gated_delta_bwd_saved takes them instead of
  // recomputing the UT transform and the forward state pass.
  m.def(
      "chunk_gated_delta_fwd_saving(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, float scale, "
      "Tensor? initial_state, Tensor? cu_seqlens) -> (Tensor o, Tensor final_state, Tensor[] saved)");
  m.def(
      "chunk_gated_delta_bwd_saved(Tensor q, Tensor k, Tensor v, Tensor g, Tensor beta, Tensor do, "
      "Tensor? dht, float scale, Tensor? initial_state, Tensor? cu_seqlens, Tensor[] saved) "
      "-> (Tensor dq, Tensor dk, Tensor dv, Tensor dg, Tensor dbeta, Tensor dh0)");
  // Geometric local attention, kernels.md §3: softmax over the keys of the last `window`
  // frames, q/k rotated by 3D RoPE from integer (t, y, x) positions (none when q_pos is None),
  // output multiplied by head_gate ([B, H] or [B, Nq, H]). lse [B, H, Nq] (fp32; fp64 for fp64 inputs) is saved for
  // the backward (-inf for rows that see no key; those output 0).
  m.def(
      "local_attention_fwd(Tensor q, Tensor k, Tensor v, Tensor q_frame, Tensor k_frame, "
      "int window, Tensor? q_pos, Tensor? k_pos, int[] sections, float base, Tensor? head_gate, "
      "float scale) -> (Tensor o, Tensor lse)");
  // dgate has head_gate's shape (an empty tensor when head_gate is None).
  m.def(
      "local_attention_bwd(Tensor do, Tensor q, Tensor k, Tensor v, Tensor o, Tensor lse, "
      "Tensor q_frame, Tensor k_frame, int window, Tensor? q_pos, Tensor? k_pos, int[] sections, "
      "float base, Tensor? head_gate, float scale) "
      "-> (Tensor dq, Tensor dk, Tensor dv, Tensor dgate)");
  // 3D RoPE alone, kernels.md §4: x [B, N, H, D], pos [N, 3]; inverse rotates back (its
  // own adjoint, used for the backward).
  m.def("rope3d(Tensor x, Tensor pos, int[] sections, float base, bool inverse) -> Tensor");
  // Test hook: turns the BLAS path of the CPU kernels off (loop fallback) or on; returns the
  // previous setting.
  m.def("_set_cpu_blas(bool enabled) -> bool", [](bool enabled) {
    const bool previous = horizonstream::cpu::blas_enabled_flag();
    horizonstream::cpu::blas_enabled_flag() = enabled;
    return previous;
  });
}
