// Shared by the CPU kernels of the recurrent-state ops (gated linear attention, gated delta
// rule): the sequence table (dense batch or cu_seqlens), per-head views of [B·T, H, D]
// inputs, and the checks every entry point repeats for direct torch.ops callers.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <vector>

namespace horizonstream::cpu {

struct Segment {
  int64_t bos;  // first token (row of the flattened [B·T] token axis)
  int64_t len;  // number of tokens
};

// Also the last line of defence for cu_seqlens: the Python wrapper checks the values in
// eager mode, but a traced graph and direct torch.ops callers reach this unchecked.
inline std::vector<Segment> make_segments(int64_t B, int64_t T, const std::optional<at::Tensor>& cu) {
  std::vector<Segment> segments;
  if (cu.has_value() && cu->defined()) {
    TORCH_CHECK(!at::isFloatingType(cu->scalar_type()) && cu->scalar_type() != at::kBool,
                "cu_seqlens must be an integer tensor, got ", cu->scalar_type());
    const at::Tensor offsets = cu->to(at::kCPU, at::kLong).contiguous();
    const int64_t* p = offsets.data_ptr<int64_t>();
    const int64_t n = offsets.numel() - 1;
    TORCH_CHECK(p[0] == 0 && p[n] == T, "cu_seqlens must start at 0 and end at T = ", T,
                ", got ", p[0], " ... ", p[n]);
    segments.reserve(n);
    for (int64_t i = 0; i < n; ++i) {
      TORCH_CHECK(p[i + 1] >= p[i], "cu_seqlens must be non-decreasing, got ", p[i], " then ",
                  p[i + 1]);
      segments.push_back({p[i], p[i + 1] - p[i]});
    }
  } else {
    segments.reserve(B);
    for (int64_t b = 0; b < B; ++b) segments.push_back({b * T, T});
  }
  return segments;
}

// Token-major views of the (acc-dtype, contiguous) inputs of one head.
template <typename T>
struct HeadView {
  const T* q;
  const T* k;
  const T* v;
  const T* g;
  int64_t H, K, V, head;
  const T* q_row(int64_t t) const { return q + (t * H + head) * K; }
  const T* k_row(int64_t t) const { return k + (t * H + head) * K; }
  const T* g_row(int64_t t) const { return g + (t * H + head) * K; }
  const T* v_row(int64_t t) const { return v + (t * H + head) * V; }
};

struct GlaShapes {
  int64_t B, T, H, K, V;
};

inline GlaShapes check_gla_inputs(const char* op, const at::Tensor& q, const at::Tensor& k,
                           const at::Tensor& v, const at::Tensor& g) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && v.dim() == 4 && g.dim() == 4, op,
              ": q, k, v, g must be 4-D [B, T, H, *]");
  const GlaShapes s{q.size(0), q.size(1), q.size(2), q.size(3), v.size(3)};
  TORCH_CHECK(k.sizes() == q.sizes() && g.sizes() == q.sizes(), op,
              ": k and g must have the shape of q");
  TORCH_CHECK(v.size(0) == s.B && v.size(1) == s.T && v.size(2) == s.H, op,
              ": v must be [B, T, H, V] matching q");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(), op,
              ": q, k, v must share a dtype");
  return s;
}

inline at::ScalarType acc_type(const at::Tensor& q) {
  return q.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
}

inline int64_t num_sequences(const GlaShapes& s, const std::optional<at::Tensor>& cu) {
  if (cu.has_value() && cu->defined()) {
    TORCH_CHECK(s.B == 1, "cu_seqlens requires B == 1");
    TORCH_CHECK(cu->dim() == 1 && cu->numel() >= 2, "cu_seqlens must be 1-D with N + 1 entries");
    return cu->numel() - 1;
  }
  return s.B;
}

inline at::Tensor state_or_zeros(const std::optional<at::Tensor>& state, int64_t N,
                          const GlaShapes& s, at::ScalarType acc, const char* what) {
  if (state.has_value() && state->defined()) {
    TORCH_CHECK(state->dim() == 4 && state->size(0) == N && state->size(1) == s.H &&
                    state->size(2) == s.K && state->size(3) == s.V,
                what, " must be [N, H, K, V]");
    // one copy, in the accumulation dtype and contiguous, that the caller may update
    return at::empty({N, s.H, s.K, s.V}, at::TensorOptions().dtype(acc)).copy_(*state);
  }
  return at::zeros({N, s.H, s.K, s.V}, at::TensorOptions().dtype(acc));
}

// The in-place step's state: [B, H, K, V], contiguous, in the accumulation dtype.
inline void check_step_state(const char* op, const at::Tensor& state, const GlaShapes& s,
                             at::ScalarType acc) {
  TORCH_CHECK(state.scalar_type() == acc, op, ": state must be ", acc, ", got ", state.scalar_type());
  TORCH_CHECK(state.is_contiguous(), op, ": state must be contiguous (updated in place)");
  TORCH_CHECK(state.dim() == 4 && state.size(0) == s.B && state.size(1) == s.H &&
                  state.size(2) == s.K && state.size(3) == s.V,
              op, ": state must be [B, H, K, V]");
}

// A head's view of the gated-delta inputs: the GLA view plus β [tokens, H].
template <typename T>
struct DeltaView {
  HeadView<T> hv;
  const T* beta;
  T beta_at(int64_t t) const { return beta[t * hv.H + hv.head]; }
};

// The inputs of a gated-delta entry point (token recurrence and chunked kernel alike) after
// the shared checks, converted to the accumulation dtype and made contiguous; `dout` only
// for the backward.
struct DeltaInputs {
  GlaShapes s;
  at::ScalarType acc;
  int64_t N;  // sequences
  std::vector<Segment> segments;
  at::Tensor q, k, v, g, beta, dout;
  template <typename T>
  DeltaView<T> head(int64_t h) const {
    return {{q.data_ptr<T>(), k.data_ptr<T>(), v.data_ptr<T>(), g.data_ptr<T>(), s.H, s.K, s.V, h},
            beta.data_ptr<T>()};
  }
};

inline DeltaInputs delta_inputs(const char* op, const at::Tensor& q, const at::Tensor& k,
                                const at::Tensor& v, const at::Tensor& g, const at::Tensor& beta,
                                const std::optional<at::Tensor>& cu,
                                const at::Tensor* dout = nullptr) {
  DeltaInputs in;
  in.s = check_gla_inputs(op, q, k, v, g);
  const GlaShapes& s = in.s;
  TORCH_CHECK(beta.dim() == 3 && beta.size(0) == s.B && beta.size(1) == s.T && beta.size(2) == s.H,
              op, ": beta must be [B, T, H]");
  if (dout) TORCH_CHECK(dout->sizes() == v.sizes(), op, ": do must have the shape of v");
  in.acc = acc_type(q);
  in.N = num_sequences(s, cu);
  in.segments = make_segments(s.B, s.T, cu);
  in.q = q.to(in.acc).contiguous();
  in.k = k.to(in.acc).contiguous();
  in.v = v.to(in.acc).contiguous();
  in.g = g.to(in.acc).contiguous();
  in.beta = beta.to(in.acc).contiguous();
  if (dout) in.dout = dout->to(in.acc).contiguous();
  return in;
}

// The gated-delta backward's state tensors and gradients (accumulation dtype). The
// gradients are not zeroed: every token belongs to exactly one segment (make_segments
// checks that cu_seqlens runs from 0 to T without going back), and both backward kernels
// write every row of a segment.
struct DeltaGrads {
  at::Tensor initial, dstate, dq, dk, dv, dg, dbeta;
};

inline DeltaGrads delta_grads(const DeltaInputs& in, const std::optional<at::Tensor>& h0,
                              const std::optional<at::Tensor>& dht) {
  const GlaShapes& s = in.s;
  const auto opts = in.q.options().dtype(in.acc);
  return {state_or_zeros(h0, in.N, s, in.acc, "initial_state"),
          state_or_zeros(dht, in.N, s, in.acc, "dht"),
          at::empty({s.B, s.T, s.H, s.K}, opts), at::empty({s.B, s.T, s.H, s.K}, opts),
          at::empty({s.B, s.T, s.H, s.V}, opts), at::empty({s.B, s.T, s.H, s.K}, opts),
          at::empty({s.B, s.T, s.H}, opts)};
}

// (dq, dk, dv, dg, dβ, dh0) in the dtypes of the op's inputs (dh0: of initial_state).
inline std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
delta_grads_out(const DeltaGrads& d, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                const at::Tensor& g, const at::Tensor& beta, const std::optional<at::Tensor>& h0,
                at::ScalarType acc) {
  const at::ScalarType state_type = h0.has_value() && h0->defined() ? h0->scalar_type() : acc;
  return {d.dq.to(q.scalar_type()), d.dk.to(k.scalar_type()), d.dv.to(v.scalar_type()),
          d.dg.to(g.scalar_type()), d.dbeta.to(beta.scalar_type()), d.dstate.to(state_type)};
}

}  // namespace horizonstream::cpu
