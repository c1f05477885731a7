// CPU kernels of gated linear attention with channel-wise decay (kernels.md §1):
//
//   S_t = diag(exp(g_t)) · S_{t-1} + k_t v_tᵀ,   o_t = scale · S_tᵀ q_t
//
// Chunked form. With b the cumulative log-gate inside a chunk of L ≤ 64 tokens
// (b_i = Σ_{s≤i} g_s) and S the state entering the chunk:
//
//   o_i   = (scale·q_i ⊙ exp(b_i)) S  +  Σ_{j≤i} A_ij v_j,
//   A_ij  = Σ_c scale·q_ic k_jc exp(b_ic − b_jc)                          (j ≤ i)
//   S_out = diag(exp(b_L)) S + Σ_j (k_j ⊙ exp(b_L − b_j)) v_jᵀ
//
// Every product is a small GEMM (BLAS), except that A needs exp(b_i − b_j) for every pair.
// It is factorised as exp(b_i − r)·exp(r − b_j) around a reference r, which turns A into
// one GEMM, but the factors can overflow when the decay inside the block is strong (or
// the gates positive). So each chunk is first tried as a single block with r = 0; if a
// factor exponent would exceed kMaxFactorExp it is split into row blocks of 16 with r the
// cumulative gate just before the block, and a row block that still does not fit falls
// back to the exact pairwise sum. All three give the same value up to rounding; the
// choice only decides which exps are taken.
//
// Work is parallel over (sequence, head) with at::parallel_for; inside one sequence the
// chunks are walked in order (forward) or in reverse (backward).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "cpu/blas.h"
#include "cpu/sequences.h"
#include "cpu/fast_math.h"
#include "cpu/vec_math.h"

namespace horizonstream::cpu {
namespace {

constexpr int64_t kChunk = 64;
constexpr int64_t kRowBlock = 16;
// Largest positive exponent a factor exp(b_i − r) or exp(r − b_j) may have: exp(60) ≈ 1e26
// keeps the factor and its products with q and k far from fp32 overflow (≈ 3.4e38).
constexpr double kMaxFactorExp = 60.0;
// The cumulative gate b is summed in fp64 whatever the input precision: exp(b_i − b_j) of a
// weak-decay span that follows a strong one is a difference of two large sums, and in fp32
// it loses ~|b|·2^-24 of its exponent (measured: 3e-3 relative error after g = -1000).
// Each gate is first clamped to kGateFloor, below which exp(g) is exactly 0 in T anyway;
// this keeps b finite for g = -inf (a hard reset), where -inf − (-inf) would give NaN.
template <typename T>
constexpr double kGateFloor = -200.0;  // exp(-200) ≈ 1e-87 rounds to 0 in fp32
template <>
constexpr double kGateFloor<double> = -800.0;  // exp(-800) rounds to 0 in fp64

// Per-thread scratch for one chunk; all matrices row-major with the row length as stride.
template <typename T>
struct ChunkScratch {
  int64_t K, V;
  std::vector<T> qs;    // L×K  scale·q
  std::vector<T> k;     // L×K
  std::vector<T> v;     // L×V
  std::vector<double> b;  // L×K  cumulative log-gate inside the chunk (see kGateFloor)
  std::vector<T> e;     // L×K  exp(b)
  std::vector<T> qe;    // L×K  scale·q ⊙ exp(b)         (reads the incoming state)
  std::vector<T> fdec;  // L×K  exp(b_L − b)
  std::vector<T> kdec;  // L×K  k ⊙ exp(b_L − b)          (writes the outgoing state)
  std::vector<T> fq;    // L×K  exp(b_i − r), rows of the current block
  std::vector<T> fk;    // L×K  exp(r − b_j), columns up to the end of the current block
  std::vector<T> qt;    // L×K  qs ⊙ fq
  std::vector<T> kt;    // L×K  k ⊙ fk
  std::vector<T> A;     // L×L
  std::vector<T> dA;    // L×L
  std::vector<T> tmp;   // L×K
  std::vector<T> o;     // L×V
  int64_t L = 0;
  bool chunk_factorised = false;  // the whole chunk is one factorised block (r = 0)

  ChunkScratch(int64_t K_, int64_t V_)
      : K(K_), V(V_), qs(kChunk * K_), k(kChunk * K_), v(kChunk * V_), b(kChunk * K_),
        e(kChunk * K_), qe(kChunk * K_), fdec(kChunk * K_), kdec(kChunk * K_), fq(kChunk * K_),
        fk(kChunk * K_), qt(kChunk * K_), kt(kChunk * K_), A(kChunk * kChunk),
        dA(kChunk * kChunk), tmp(kChunk * K_), o(kChunk * V_) {}

  // Reads tokens [t0, t0 + L) of one head and derives every gate factor of the chunk.
  void load(const HeadView<T>& hv, int64_t t0, int64_t L_, T scale) {
    L = L_;
    double max_abs_b = 0.0;
    for (int64_t i = 0; i < L; ++i) {
      const T* qr = hv.q_row(t0 + i);
      const T* kr = hv.k_row(t0 + i);
      const T* gr = hv.g_row(t0 + i);
      const T* vr = hv.v_row(t0 + i);
      T* qs_i = &qs[i * K];
      T* k_i = &k[i * K];
      double* b_i = &b[i * K];
      const double* b_prev = i > 0 ? &b[(i - 1) * K] : nullptr;
      for (int64_t c = 0; c < K; ++c) {
        qs_i[c] = scale * qr[c];
        k_i[c] = kr[c];
        const double gc = gr[c] < kGateFloor<T> ? kGateFloor<T> : double(gr[c]);  // NaN stays
        b_i[c] = (b_prev ? b_prev[c] : 0.0) + gc;
        max_abs_b = std::max(max_abs_b, std::abs(b_i[c]));
      }
      std::copy(vr, vr + V, &v[i * V]);
    }
    const int64_t n = L * K;
    for (int64_t i = 0; i < n; ++i) tmp[i] = static_cast<T>(b[i]);
    exp_array(tmp.data(), e.data(), n);
    for (int64_t i = 0; i < n; ++i) qe[i] = qs[i] * e[i];
    const T* e_last = &e[(L - 1) * K];
    chunk_factorised = max_abs_b <= kMaxFactorExp;
    if (chunk_factorised) {
      // One block with r = 0: fq = exp(b) = e and qt = qe (see block_fq / block_qt),
      // fk = exp(−b) = 1/e, exp(b_L − b) = e_L/e.
      // |b| ≤ 60 keeps e and 1/e normal, so these quotients lose nothing but rounding.
      for (int64_t i = 0; i < L; ++i) {
        for (int64_t c = 0; c < K; ++c) {
          const int64_t x = i * K + c;
          const T inv = T(1) / e[x];
          fk[x] = inv;
          kt[x] = k[x] * inv;
          fdec[x] = e_last[c] * inv;
          kdec[x] = k[x] * fdec[x];
        }
      }
    } else {
      const double* b_last = &b[(L - 1) * K];
      for (int64_t i = 0; i < L; ++i)
        for (int64_t c = 0; c < K; ++c)
          fdec[i * K + c] = static_cast<T>(b_last[c] - b[i * K + c]);
      exp_array(fdec.data(), fdec.data(), n);
      for (int64_t i = 0; i < n; ++i) kdec[i] = k[i] * fdec[i];
    }
  }

  // exp(b_L) for every key channel: the decay of the whole chunk.
  const T* chunk_decay() const { return &e[(L - 1) * K]; }

  // Largest positive exponent among exp(b_i − r) for rows [s0, s1) and exp(r − b_j) for
  // columns [0, s1); r = b_{s0−1} (0 at the chunk start).
  double max_factor_exponent(int64_t s0, int64_t s1) const {
    const double* r = s0 > 0 ? &b[(s0 - 1) * K] : nullptr;
    double worst = 0.0;
    for (int64_t i = 0; i < s1; ++i) {
      const double* b_i = &b[i * K];
      for (int64_t c = 0; c < K; ++c) {
        const double d = b_i[c] - (r ? r[c] : 0.0);
        // Column j = i always carries exp(r − b_j); a row i ≥ s0 also carries exp(b_i − r).
        worst = std::max(worst, i >= s0 ? std::max(d, -d) : -d);
        if (d != d) return d;  // NaN gate: let the exact pairwise path propagate it
      }
    }
    return worst;
  }

  // Fills fq/qt for rows [s0, s1) and fk/kt for columns [0, s1) around r = b_{s0−1}.
  void factorise(int64_t s0, int64_t s1) {
    const double* r = s0 > 0 ? &b[(s0 - 1) * K] : nullptr;
    for (int64_t i = 0; i < s1; ++i)
      for (int64_t c = 0; c < K; ++c)
        fk[i * K + c] = static_cast<T>((r ? r[c] : 0.0) - b[i * K + c]);
    exp_array(fk.data(), fk.data(), s1 * K);
    for (int64_t i = 0; i < s1 * K; ++i) kt[i] = k[i] * fk[i];
    for (int64_t i = s0; i < s1; ++i)
      for (int64_t c = 0; c < K; ++c)
        fq[(i - s0) * K + c] = static_cast<T>(b[i * K + c] - (r ? r[c] : 0.0));
    exp_array(fq.data(), fq.data(), (s1 - s0) * K);
    for (int64_t i = 0; i < (s1 - s0) * K; ++i) qt[i] = qs[s0 * K + i] * fq[i];
  }

  // Row factors of the current factorised block: for the whole-chunk block they are e and
  // qe, which load() already holds, so they are not copied.
  const T* block_fq() const { return chunk_factorised ? e.data() : fq.data(); }
  const T* block_qt() const { return chunk_factorised ? qe.data() : qt.data(); }

  // Calls visit(s0, s1, factorised) for the row blocks that cover the chunk; when
  // factorised, fq/qt/fk/kt hold that block's factors (see the file comment).
  template <typename Visit>
  void for_each_block(Visit&& visit) {
    if (chunk_factorised) {  // factors of the single block were set up by load()
      visit(int64_t(0), L, true);
      return;
    }
    for (int64_t s0 = 0; s0 < L; s0 += kRowBlock) {
      const int64_t s1 = std::min(s0 + kRowBlock, L);
      const double worst = max_factor_exponent(s0, s1);
      const bool ok = worst <= kMaxFactorExp;  // false for NaN
      if (ok) factorise(s0, s1);
      visit(s0, s1, ok);
    }
  }

  // A (L×L, lower triangle incl. diagonal, zero above) for the loaded chunk.
  void build_attention() {
    std::fill(A.begin(), A.begin() + L * L, T(0));
    for_each_block([&](int64_t s0, int64_t s1, bool factorised) {
      if (factorised) {
        gemm<T>(false, true, s1 - s0, s1, K, T(1), block_qt(), K, kt.data(), K, T(0),
                &A[s0 * L], L);
        for (int64_t i = s0; i < s1; ++i)
          for (int64_t j = i + 1; j < s1; ++j) A[i * L + j] = T(0);
      } else {
        for (int64_t i = s0; i < s1; ++i) {
          const double* b_i = &b[i * K];
          for (int64_t j = 0; j <= i; ++j) {
            const double* b_j = &b[j * K];
            T acc = T(0);
            for (int64_t c = 0; c < K; ++c)
              acc += qs[i * K + c] * k[j * K + c] * exp_approx(static_cast<T>(b_i[c] - b_j[c]));
            A[i * L + j] = acc;
          }
        }
      }
    });
  }
};

// One sequence × head, forward. `state` (K×V) holds the initial state on entry and the
// final state on exit. `o_base` is the output [tokens, H, V]. If `chunk_states` is given,
// the state entering chunk c is stored at chunk_states + c·K·V (for the backward).
template <typename T>
void forward_sequence(const HeadView<T>& hv, const Segment& seg, T scale, T* state, T* o_base,
                      T* chunk_states, ChunkScratch<T>& ws) {
  const int64_t K = hv.K, V = hv.V;
  int64_t c = 0;
  for (int64_t t0 = 0; t0 < seg.len; t0 += kChunk, ++c) {
    const int64_t L = std::min(kChunk, seg.len - t0);
    ws.load(hv, seg.bos + t0, L, scale);
    if (chunk_states) std::copy(state, state + K * V, chunk_states + c * K * V);
    if (o_base) {
      gemm<T>(false, false, L, V, K, T(1), ws.qe.data(), K, state, V, T(0), ws.o.data(), V);
      ws.build_attention();
      gemm<T>(false, false, L, V, L, T(1), ws.A.data(), L, ws.v.data(), V, T(1), ws.o.data(), V);
      for (int64_t i = 0; i < L; ++i)
        std::copy(&ws.o[i * V], &ws.o[i * V] + V,
                  o_base + ((seg.bos + t0 + i) * hv.H + hv.head) * V);
    }
    const T* decay = ws.chunk_decay();
    for (int64_t r = 0; r < K; ++r)
      for (int64_t j = 0; j < V; ++j) state[r * V + j] *= decay[r];
    gemm<T>(true, false, K, V, L, T(1), ws.kdec.data(), K, ws.v.data(), V, T(1), state, V);
  }
}

// One sequence × head, backward. `dstate` (K×V) holds dL/d(final state) on entry and
// dL/d(initial state) on exit; `initial` is the initial state (K×V). Writes dq, dk, dv, dg
// rows of this head into the [tokens, H, ·] outputs.
template <typename T>
void backward_sequence(const HeadView<T>& hv, const Segment& seg, T scale, const T* initial,
                       const T* dout, T* dstate, T* dq_base, T* dk_base, T* dv_base,
                       T* dg_base, ChunkScratch<T>& ws, std::vector<T>& states) {
  const int64_t K = hv.K, V = hv.V, H = hv.H, h = hv.head;
  const int64_t n_chunks = (seg.len + kChunk - 1) / kChunk;
  states.resize(std::max<int64_t>(n_chunks, 1) * K * V);
  // Recompute the state entering every chunk, and the final state.
  std::vector<T> state(initial, initial + K * V);
  forward_sequence<T>(hv, seg, scale, state.data(), nullptr, states.data(), ws);

  // dg_t = Σ_{s ≥ t} (q_s ⊙ dq_s − k_s ⊙ dk_s) + Σ_v (dS_T ⊙ S_T): the log-gates enter
  // only through their cumulative sums, so dg is a reverse cumulative sum.
  std::vector<T> dg_running(K, T(0));
  for (int64_t r = 0; r < K; ++r) {
    T acc = T(0);
    for (int64_t j = 0; j < V; ++j) acc += dstate[r * V + j] * state[r * V + j];
    dg_running[r] = acc;
  }

  std::vector<T> dqs(kChunk * K), dk(kChunk * K), dv(kChunk * V), dob(kChunk * V);
  for (int64_t c = n_chunks - 1; c >= 0; --c) {
    const int64_t t0 = c * kChunk;
    const int64_t L = std::min(kChunk, seg.len - t0);
    const T* s_prev = states.data() + c * K * V;
    ws.load(hv, seg.bos + t0, L, scale);
    for (int64_t i = 0; i < L; ++i) {
      const T* src = dout + ((seg.bos + t0 + i) * H + h) * V;
      std::copy(src, src + V, &dob[i * V]);
    }
    // dA_ij = do_i · v_j on and below the diagonal.
    gemm<T>(false, true, L, L, V, T(1), dob.data(), V, ws.v.data(), V, T(0), ws.dA.data(), L);
    for (int64_t i = 0; i < L; ++i)
      for (int64_t j = i + 1; j < L; ++j) ws.dA[i * L + j] = T(0);
    ws.build_attention();
    // dv = Aᵀ do + kdec dS_out
    gemm<T>(true, false, L, V, L, T(1), ws.A.data(), L, dob.data(), V, T(0), dv.data(), V);
    gemm<T>(false, false, L, V, K, T(1), ws.kdec.data(), K, dstate, V, T(1), dv.data(), V);
    // d(scale·q) = exp(b) ⊙ (do S_inᵀ) + intra;  dk = exp(b_L − b) ⊙ (v dS_outᵀ) + intra
    gemm<T>(false, true, L, K, V, T(1), dob.data(), V, s_prev, V, T(0), dqs.data(), K);
    gemm<T>(false, true, L, K, V, T(1), ws.v.data(), V, dstate, V, T(0), dk.data(), K);
    for (int64_t i = 0; i < L; ++i) {
      for (int64_t r = 0; r < K; ++r) {
        dqs[i * K + r] *= ws.e[i * K + r];
        dk[i * K + r] *= ws.fdec[i * K + r];
      }
    }
    ws.for_each_block([&](int64_t s0, int64_t s1, bool factorised) {
      const int64_t rows = s1 - s0;
      if (factorised) {
        // rows of dqs: (dA[s0:s1, :s1] kt) ⊙ fq
        gemm<T>(false, false, rows, K, s1, T(1), &ws.dA[s0 * L], L, ws.kt.data(), K, T(0),
                ws.tmp.data(), K);
        const T* fq = ws.block_fq();
        for (int64_t i = 0; i < rows; ++i)
          for (int64_t r = 0; r < K; ++r) dqs[(s0 + i) * K + r] += ws.tmp[i * K + r] * fq[i * K + r];
        // columns [0, s1) of dk: (dA[s0:s1, :s1]ᵀ qt) ⊙ fk
        gemm<T>(true, false, s1, K, rows, T(1), &ws.dA[s0 * L], L, ws.block_qt(), K, T(0),
                ws.tmp.data(), K);
        for (int64_t j = 0; j < s1; ++j)
          for (int64_t r = 0; r < K; ++r) dk[j * K + r] += ws.tmp[j * K + r] * ws.fk[j * K + r];
      } else {
        for (int64_t i = s0; i < s1; ++i) {
          const double* b_i = &ws.b[i * K];
          for (int64_t j = 0; j <= i; ++j) {
            const T w = ws.dA[i * L + j];
            if (w == T(0)) continue;
            const double* b_j = &ws.b[j * K];
            for (int64_t r = 0; r < K; ++r) {
              const T e = w * exp_approx(static_cast<T>(b_i[r] - b_j[r]));
              dqs[i * K + r] += e * ws.k[j * K + r];
              dk[j * K + r] += e * ws.qs[i * K + r];
            }
          }
        }
      }
    });
    // dS_in = diag(exp(b_L)) dS_out + (scale·q ⊙ exp(b))ᵀ do
    const T* decay = ws.chunk_decay();
    for (int64_t r = 0; r < K; ++r)
      for (int64_t j = 0; j < V; ++j) dstate[r * V + j] *= decay[r];
    gemm<T>(true, false, K, V, L, T(1), ws.qe.data(), K, dob.data(), V, T(1), dstate, V);

    for (int64_t i = L - 1; i >= 0; --i) {
      const int64_t row = (seg.bos + t0 + i) * H + h;
      T* dq_out = dq_base + row * K;
      T* dk_out = dk_base + row * K;
      T* dg_out = dg_base + row * K;
      for (int64_t r = 0; r < K; ++r) {
        // q ⊙ dq = (scale·q) ⊙ d(scale·q)
        dg_running[r] += ws.qs[i * K + r] * dqs[i * K + r] - ws.k[i * K + r] * dk[i * K + r];
        dq_out[r] = scale * dqs[i * K + r];
        dk_out[r] = dk[i * K + r];
        dg_out[r] = dg_running[r];
      }
      std::copy(&dv[i * V], &dv[i * V] + V, dv_base + row * V);
    }
  }
}

// Token-by-token recurrence for one sequence × head: the decode / small-T path.
template <typename T>
void recurrent_sequence(const HeadView<T>& hv, const Segment& seg, T scale, T* state,
                        T* o_base) {
  const int64_t K = hv.K, V = hv.V;
  std::vector<T> out(V);
  for (int64_t t = seg.bos; t < seg.bos + seg.len; ++t) {
    const T* q = hv.q_row(t);
    const T* k = hv.k_row(t);
    const T* g = hv.g_row(t);
    const T* v = hv.v_row(t);
    std::fill(out.begin(), out.end(), T(0));
    for (int64_t r = 0; r < K; ++r) {
      const T decay = std::exp(g[r]);
      const T kr = k[r];
      const T qr = scale * q[r];
      T* s = state + r * V;
      for (int64_t j = 0; j < V; ++j) {
        s[j] = decay * s[j] + kr * v[j];
        out[j] += qr * s[j];
      }
    }
    std::copy(out.begin(), out.end(), o_base + (t * hv.H + hv.head) * V);
  }
}

// ---------------------------------------------------------------------------------------
// Operator entry points. Python validates first (kernels.md §5); these checks guard
// direct torch.ops callers from reading out of bounds.

template <typename Fn>
std::tuple<at::Tensor, at::Tensor> gla_forward_impl(const char* op, const at::Tensor& q,
                                                    const at::Tensor& k, const at::Tensor& v,
                                                    const at::Tensor& g, double scale,
                                                    const std::optional<at::Tensor>& h0,
                                                    const std::optional<at::Tensor>& cu,
                                                    Fn per_sequence) {
  const GlaShapes s = check_gla_inputs(op, q, k, v, g);
  const at::ScalarType acc = acc_type(q);
  const int64_t N = num_sequences(s, cu);
  const auto segments = make_segments(s.B, s.T, cu);
  const at::Tensor qa = q.to(acc).contiguous(), ka = k.to(acc).contiguous();
  const at::Tensor va = v.to(acc).contiguous(), ga = g.to(acc).contiguous();
  at::Tensor state = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "gla_forward", [&] {
    using T = scalar_t;
    const T* qp = qa.data_ptr<T>();
    const T* kp = ka.data_ptr<T>();
    const T* vp = va.data_ptr<T>();
    const T* gp = ga.data_ptr<T>();
    T* sp = state.data_ptr<T>();
    T* op_ = o.data_ptr<T>();
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      ChunkScratch<T> ws(s.K, s.V);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const HeadView<T> hv{qp, kp, vp, gp, s.H, s.K, s.V, h};
        per_sequence(hv, segments[n], static_cast<T>(scale), sp + item * s.K * s.V, op_, ws);
      }
    });
  });
  return {o.to(v.scalar_type()), state};
}

std::tuple<at::Tensor, at::Tensor> chunk_gla_fwd_cpu(const at::Tensor& q, const at::Tensor& k,
                                                     const at::Tensor& v, const at::Tensor& g,
                                                     double scale,
                                                     const std::optional<at::Tensor>& h0,
                                                     const std::optional<at::Tensor>& cu) {
  return gla_forward_impl("chunk_gla_fwd", q, k, v, g, scale, h0, cu,
                          [](const auto& hv, const Segment& seg, auto sc, auto* st, auto* o,
                             auto& ws) {
                            using T = std::remove_pointer_t<decltype(st)>;
                            forward_sequence<T>(hv, seg, sc, st, o, nullptr, ws);
                          });
}

std::tuple<at::Tensor, at::Tensor> fused_recurrent_gla_fwd_cpu(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
    double scale, const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  return gla_forward_impl("fused_recurrent_gla_fwd", q, k, v, g, scale, h0, cu,
                          [](const auto& hv, const Segment& seg, auto sc, auto* st, auto* o,
                             auto&) { recurrent_sequence(hv, seg, sc, st, o); });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> chunk_gla_bwd_cpu(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
    const at::Tensor& dout, const std::optional<at::Tensor>& dht, double scale,
    const std::optional<at::Tensor>& h0, const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_gla_inputs("chunk_gla_bwd", q, k, v, g);
  TORCH_CHECK(dout.sizes() == v.sizes(), "chunk_gla_bwd: do must have the shape of v");
  const at::ScalarType acc = acc_type(q);
  const int64_t N = num_sequences(s, cu);
  const auto segments = make_segments(s.B, s.T, cu);
  const at::Tensor qa = q.to(acc).contiguous(), ka = k.to(acc).contiguous();
  const at::Tensor va = v.to(acc).contiguous(), ga = g.to(acc).contiguous();
  const at::Tensor doa = dout.to(acc).contiguous();
  const at::Tensor initial = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor dstate = state_or_zeros(dht, N, s, acc, "dht");
  const auto opts = q.options().dtype(acc);
  at::Tensor dq = at::empty({s.B, s.T, s.H, s.K}, opts);
  at::Tensor dk = at::empty({s.B, s.T, s.H, s.K}, opts);
  at::Tensor dv = at::empty({s.B, s.T, s.H, s.V}, opts);
  at::Tensor dg = at::empty({s.B, s.T, s.H, s.K}, opts);
  AT_DISPATCH_FLOATING_TYPES(acc, "chunk_gla_bwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      ChunkScratch<T> ws(s.K, s.V);
      std::vector<T> states;
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const HeadView<T> hv{qa.data_ptr<T>(), ka.data_ptr<T>(), va.data_ptr<T>(),
                             ga.data_ptr<T>(), s.H, s.K, s.V, h};
        backward_sequence<T>(hv, segments[n], static_cast<T>(scale),
                             initial.data_ptr<T>() + item * s.K * s.V, doa.data_ptr<T>(),
                             dstate.data_ptr<T>() + item * s.K * s.V, dq.data_ptr<T>(),
                             dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<T>(), ws, states);
      }
    });
  });
  const at::ScalarType state_type =
      h0.has_value() && h0->defined() ? h0->scalar_type() : acc;
  return {dq.to(q.scalar_type()), dk.to(k.scalar_type()), dv.to(v.scalar_type()),
          dg.to(g.scalar_type()), dstate.to(state_type)};
}

at::Tensor gla_step_cpu(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                        const at::Tensor& g, at::Tensor& state, double scale) {
  const GlaShapes s = check_gla_inputs("gla_step_", q, k, v, g);
  const at::ScalarType acc = acc_type(q);
  check_step_state("gla_step_", state, s, acc);
  const auto segments = make_segments(s.B, s.T, std::nullopt);
  const at::Tensor qa = q.to(acc).contiguous(), ka = k.to(acc).contiguous();
  const at::Tensor va = v.to(acc).contiguous(), ga = g.to(acc).contiguous();
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "gla_step_", [&] {
    using T = scalar_t;
    at::parallel_for(0, s.B * s.H, 1, [&](int64_t begin, int64_t end) {
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const HeadView<T> hv{qa.data_ptr<T>(), ka.data_ptr<T>(), va.data_ptr<T>(),
                             ga.data_ptr<T>(), s.H, s.K, s.V, h};
        recurrent_sequence<T>(hv, segments[n], static_cast<T>(scale),
                              state.data_ptr<T>() + item * s.K * s.V, o.data_ptr<T>());
      }
    });
  });
  return o.to(v.scalar_type());
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CPU, m) {
  m.impl("chunk_gla_fwd", &chunk_gla_fwd_cpu);
  m.impl("fused_recurrent_gla_fwd", &fused_recurrent_gla_fwd_cpu);
  m.impl("chunk_gla_bwd", &chunk_gla_bwd_cpu);
  m.impl("gla_step_", &gla_step_cpu);
}

}  // namespace horizonstream::cpu
