// CPU kernels of the gated delta rule with channel-wise decay (kernels.md §2):
//
//   S'_t = diag(exp(g_t)) S_{t-1},   u_t = β_t (v_t − S'_tᵀ k_t),   S_t = S'_t + k_t u_tᵀ,
//   o_t = scale · S_tᵀ q_t
//
// This first CPU version runs the recurrence token by token with the K×V state of one
// (sequence, head) in cache, parallel over (sequence, head) — not yet the chunked
// UT-transform form (reference/gated_delta.py has that form in PyTorch). The backward walks
// time in reverse; it stores the state every 64 tokens in a forward pass and recomputes the
// 64 states of a chunk before walking it back, so memory stays O(T/64 · K·V) per head.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "cpu/sequences.h"

namespace horizonstream::cpu {
namespace {

constexpr int64_t kCheckpoint = 64;

// One step: state ← S_t from S_{t−1}; writes u_t (V) and p_t = S'ᵀk (V) when given.
// `pred` is caller scratch of V entries.
template <typename T>
inline void delta_step(T* S, const T* q, const T* k, const T* v, const T* g, T beta, T scale,
                       int64_t K, int64_t V, T* u, T* p, T* out, T* pred) {
  std::fill(pred, pred + V, T(0));
  for (int64_t r = 0; r < K; ++r) {
    const T decay = std::exp(g[r]);
    T* s = S + r * V;
    for (int64_t j = 0; j < V; ++j) {
      s[j] *= decay;
      pred[j] += k[r] * s[j];
    }
  }
  for (int64_t j = 0; j < V; ++j) {
    const T uj = beta * (v[j] - pred[j]);
    if (u) u[j] = uj;
    if (p) p[j] = pred[j];
    pred[j] = uj;  // reuse as u
  }
  if (out) std::fill(out, out + V, T(0));
  for (int64_t r = 0; r < K; ++r) {
    T* s = S + r * V;
    const T qr = scale * q[r];
    for (int64_t j = 0; j < V; ++j) {
      s[j] += k[r] * pred[j];
      if (out) out[j] += qr * s[j];
    }
  }
}

template <typename T>
void forward_sequence(const DeltaView<T>& dv, const Segment& seg, T scale, T* S, T* o_base) {
  const HeadView<T>& hv = dv.hv;
  std::vector<T> pred(hv.V);
  for (int64_t t = seg.bos; t < seg.bos + seg.len; ++t)
    delta_step(S, hv.q_row(t), hv.k_row(t), hv.v_row(t), hv.g_row(t), dv.beta_at(t), scale, hv.K,
               hv.V, static_cast<T*>(nullptr), static_cast<T*>(nullptr),
               o_base + (t * hv.H + hv.head) * hv.V, pred.data());
}

// Backward of one (sequence, head). dS holds dL/dS_T on entry and dL/dS_0 on exit.
template <typename T>
void backward_sequence(const DeltaView<T>& dv, const Segment& seg, T scale, const T* S0,
                       const T* dout, T* dS, T* dq, T* dk, T* dvv, T* dg, T* dbeta) {
  const HeadView<T>& hv = dv.hv;
  const int64_t K = hv.K, V = hv.V, H = hv.H, h = hv.head, KV = K * V;
  const int64_t n_chunks = (seg.len + kCheckpoint - 1) / kCheckpoint;
  std::vector<T> checkpoints(std::max<int64_t>(n_chunks, 1) * KV);
  std::vector<T> S(S0, S0 + KV), pred(V);
  for (int64_t c = 0; c < n_chunks; ++c) {
    std::copy(S.begin(), S.end(), checkpoints.begin() + c * KV);
    const int64_t t1 = std::min(seg.len, (c + 1) * kCheckpoint);
    for (int64_t t = seg.bos + c * kCheckpoint; t < seg.bos + t1; ++t)
      delta_step(S.data(), hv.q_row(t), hv.k_row(t), hv.v_row(t), hv.g_row(t), dv.beta_at(t),
                 scale, K, V, static_cast<T*>(nullptr), static_cast<T*>(nullptr),
                 static_cast<T*>(nullptr), pred.data());
  }
  std::vector<T> states((kCheckpoint + 1) * KV), us(kCheckpoint * V), ps(kCheckpoint * V);
  std::vector<T> du(V), dp(V);
  for (int64_t c = n_chunks - 1; c >= 0; --c) {
    const int64_t t0 = c * kCheckpoint, L = std::min(kCheckpoint, seg.len - t0);
    // states[i] = S before token t0 + i (states[L] = after the chunk)
    std::copy(checkpoints.begin() + c * KV, checkpoints.begin() + (c + 1) * KV, states.begin());
    for (int64_t i = 0; i < L; ++i) {
      const int64_t t = seg.bos + t0 + i;
      std::copy(states.begin() + i * KV, states.begin() + (i + 1) * KV, states.begin() + (i + 1) * KV);
      delta_step(states.data() + (i + 1) * KV, hv.q_row(t), hv.k_row(t), hv.v_row(t), hv.g_row(t),
                 dv.beta_at(t), scale, K, V, us.data() + i * V, ps.data() + i * V,
                 static_cast<T*>(nullptr), pred.data());
    }
    for (int64_t i = L - 1; i >= 0; --i) {
      const int64_t t = seg.bos + t0 + i;
      const int64_t row = t * H + h;
      const T* q = hv.q_row(t);
      const T* k = hv.k_row(t);
      const T* v = hv.v_row(t);
      const T* g = hv.g_row(t);
      const T beta = dv.beta_at(t);
      const T* St = states.data() + (i + 1) * KV;  // S_t
      const T* Sprev = states.data() + i * KV;     // S_{t−1}
      const T* u = us.data() + i * V;
      const T* p = ps.data() + i * V;
      const T* d_o = dout + row * V;
      T* dq_t = dq + row * K;
      T* dk_t = dk + row * K;
      // o_t = scale · S_tᵀ q_t
      for (int64_t r = 0; r < K; ++r) {
        T acc = T(0);
        for (int64_t j = 0; j < V; ++j) {
          dS[r * V + j] += scale * q[r] * d_o[j];
          acc += St[r * V + j] * d_o[j];
        }
        dq_t[r] = scale * acc;
      }
      // S_t = S' + k uᵀ
      std::fill(du.begin(), du.end(), T(0));
      for (int64_t r = 0; r < K; ++r) {
        T acc = T(0);
        for (int64_t j = 0; j < V; ++j) {
          du[j] += dS[r * V + j] * k[r];
          acc += dS[r * V + j] * u[j];
        }
        dk_t[r] = acc;
      }
      // u = β (v − p),  p = S'ᵀ k
      T db = T(0);
      for (int64_t j = 0; j < V; ++j) {
        db += du[j] * (v[j] - p[j]);
        dvv[row * V + j] = beta * du[j];
        dp[j] = -beta * du[j];
      }
      dbeta[row] = db;
      // dS' = dS + k dpᵀ; dk += S' dp with S' = diag(e^g) S_{t−1}; then S' = diag(e^g) S_{t−1}
      for (int64_t r = 0; r < K; ++r) {
        const T decay = std::exp(g[r]);
        T acc_k = T(0), acc_g = T(0);
        for (int64_t j = 0; j < V; ++j) {
          const T sp = decay * Sprev[r * V + j];
          acc_k += sp * dp[j];
          const T d = dS[r * V + j] + k[r] * dp[j];
          acc_g += d * sp;  // = decay · Σ_v dS' S_{t−1}
          dS[r * V + j] = decay * d;
        }
        dk_t[r] += acc_k;
        dg[row * K + r] = acc_g;
      }
    }
  }
}

std::tuple<at::Tensor, at::Tensor> gated_delta_fwd_cpu(const at::Tensor& q, const at::Tensor& k,
                                                       const at::Tensor& v, const at::Tensor& g,
                                                       const at::Tensor& beta, double scale,
                                                       const std::optional<at::Tensor>& h0,
                                                       const std::optional<at::Tensor>& cu) {
  const DeltaInputs inputs = delta_inputs("gated_delta_fwd", q, k, v, g, beta, cu);
  const GlaShapes& s = inputs.s;
  const at::ScalarType acc = inputs.acc;
  const int64_t N = inputs.N;
  at::Tensor state = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "gated_delta_fwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const DeltaView<T> dv = inputs.head<T>(h);
        forward_sequence<T>(dv, inputs.segments[n], static_cast<T>(scale),
                            state.data_ptr<T>() + item * s.K * s.V, o.data_ptr<T>());
      }
    });
  });
  return {o.to(v.scalar_type()), state};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
gated_delta_bwd_cpu(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                    const at::Tensor& g, const at::Tensor& beta, const at::Tensor& dout,
                    const std::optional<at::Tensor>& dht, double scale,
                    const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  const DeltaInputs inputs = delta_inputs("gated_delta_bwd", q, k, v, g, beta, cu, &dout);
  const GlaShapes& s = inputs.s;
  const at::ScalarType acc = inputs.acc;
  const int64_t N = inputs.N;
  const DeltaGrads d = delta_grads(inputs, h0, dht);
  const at::Tensor &initial = d.initial, &dstate = d.dstate;
  const at::Tensor &dq = d.dq, &dk = d.dk, &dv = d.dv, &dg = d.dg, &dbeta = d.dbeta;
  AT_DISPATCH_FLOATING_TYPES(acc, "gated_delta_bwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const DeltaView<T> dvw = inputs.head<T>(h);
        backward_sequence<T>(dvw, inputs.segments[n], static_cast<T>(scale),
                             initial.data_ptr<T>() + item * s.K * s.V, inputs.dout.data_ptr<T>(),
                             dstate.data_ptr<T>() + item * s.K * s.V, dq.data_ptr<T>(),
                             dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<T>(),
                             dbeta.data_ptr<T>());
      }
    });
  });
  return delta_grads_out(d, q, k, v, g, beta, h0, acc);
}

// One streaming step: sequence b is tokens [b·T, (b + 1)·T); `state` [B, H, K, V] in the
// accumulation dtype (fp32, fp64 for fp64 inputs) is advanced in place.
at::Tensor gated_delta_step_cpu(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                const at::Tensor& g, const at::Tensor& beta, at::Tensor& state,
                                double scale) {
  const DeltaInputs inputs = delta_inputs("gated_delta_step_", q, k, v, g, beta, std::nullopt);
  const GlaShapes& s = inputs.s;
  const at::ScalarType acc = inputs.acc;
  check_step_state("gated_delta_step_", state, s, acc);
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "gated_delta_step_", [&] {
    using T = scalar_t;
    at::parallel_for(0, s.B * s.H, 1, [&](int64_t begin, int64_t end) {
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        forward_sequence<T>(inputs.head<T>(h), inputs.segments[n], static_cast<T>(scale),
                            state.data_ptr<T>() + item * s.K * s.V, o.data_ptr<T>());
      }
    });
  });
  return o.to(v.scalar_type());
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CPU, m) {
  m.impl("gated_delta_fwd", &gated_delta_fwd_cpu);
  m.impl("gated_delta_bwd", &gated_delta_bwd_cpu);
  m.impl("gated_delta_step_", &gated_delta_step_cpu);
}

}  // namespace horizonstream::cpu
