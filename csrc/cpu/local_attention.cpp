// CPU kernels of geometric local attention and 3D RoPE (kernels.md §3–§4).
//
// local_attention: softmax attention where query i sees key j iff
// q_frame[i] − window < k_frame[j] ≤ q_frame[i], with q and k rotated by 3D RoPE from their
// integer (t, y, x) positions and each head's output multiplied by a gate.
//
// Frames are non-decreasing, so the keys a block of 64 queries can see form one contiguous
// range, found by binary search; only the 64-key blocks inside it are visited (blocked online
// softmax, flash-attention style, GEMMs through BLAS). q and k are rotated while they are
// copied into the per-head fp32 layout the GEMMs read; the cos/sin of each token's angles
// are computed once per token (a scratch table of N × D/2 pairs) and shared by all batch
// rows and heads. The backward
// recomputes the probabilities from the saved log-sum-exp.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "cpu/blas.h"
#include "cpu/vec_math.h"

namespace horizonstream::cpu {
namespace {

constexpr int64_t kBlock = 64;      // query rows per block
// Keys per block of the forward: a frame window usually fits in one block, so a query block
// takes one QKᵀ GEMM, one softmax pass and one PV GEMM, with no online rescaling.
constexpr int64_t kKeyBlock = 2048;

// The rotary rule of one head dimension: per section its offset, rotating width r and the
// inverse frequencies base^(−2j/r), j < r/2.
struct RopeTable {
  struct Section {
    int64_t offset, rotating;
    std::vector<double> inv_freq;
  };
  std::vector<Section> sections;

  RopeTable(c10::IntArrayRef sizes, double base, int64_t D) {
    TORCH_CHECK(sizes.size() == 3, "rope sections must be 3 sizes (t, y, x), got ", sizes.size());
    int64_t offset = 0;
    for (int64_t s : sizes) {
      TORCH_CHECK(s >= 0, "rope sections must be >= 0");
      Section sec{offset, 2 * (s / 2), {}};
      for (int64_t j = 0; j < sec.rotating / 2; ++j)
        sec.inv_freq.push_back(std::pow(base, -2.0 * double(j) / double(sec.rotating)));
      sections.push_back(std::move(sec));
      offset += s;
    }
    TORCH_CHECK(offset == D, "rope sections must sum to the head dimension ", D, ", got ", offset);
  }

  int64_t pairs() const {
    int64_t n = 0;
    for (const Section& sec : sections) n += sec.rotating / 2;
    return n;
  }

  // cos and sin of every rotating pair of one token at position p: the table is built once
  // per token and shared by all batch rows and heads (sign = −1 rotates back).
  template <typename T>
  void angles(const int32_t* p, double sign, T* cos_out, T* sin_out) const {
    int64_t n = 0;
    for (size_t axis = 0; axis < sections.size(); ++axis)
      for (double f : sections[axis].inv_freq) {
        const double angle = sign * double(p[axis]) * f;
        cos_out[n] = static_cast<T>(std::cos(angle));
        sin_out[n] = static_cast<T>(std::sin(angle));
        ++n;
      }
  }

  // Rotates one row x[0..D) in place with a token's cos/sin table.
  template <typename T>
  void rotate(T* x, const T* cos_t, const T* sin_t) const {
    int64_t n = 0;
    for (const Section& sec : sections) {
      const int64_t half = sec.rotating / 2;
      T* a = x + sec.offset;
      T* b = a + half;
      for (int64_t j = 0; j < half; ++j, ++n) {
        const T x1 = a[j], x2 = b[j];
        a[j] = x1 * cos_t[n] - x2 * sin_t[n];
        b[j] = x2 * cos_t[n] + x1 * sin_t[n];
      }
    }
  }
};

at::ScalarType acc_type(const at::Tensor& x) {
  return x.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
}

// [B, N, H, D] (any float dtype) → [B, H, N, D] acc-dtype, rotated if pos is given.
at::Tensor to_heads(const at::Tensor& x, const std::optional<at::Tensor>& pos,
                    const RopeTable* rope, double sign) {
  const at::ScalarType acc = acc_type(x);
  // Always a fresh buffer: permute(...).contiguous() can alias x (size-1 dims), and the
  // rotation below writes in place.
  at::Tensor out = at::empty({x.size(0), x.size(2), x.size(1), x.size(3)}, x.options().dtype(acc));
  out.copy_(x.permute({0, 2, 1, 3}));
  if (rope == nullptr || !pos.has_value() || !pos->defined()) return out;
  const at::Tensor p = pos->to(at::kCPU, at::kInt).contiguous();
  const int64_t B = out.size(0), H = out.size(1), N = out.size(2), D = out.size(3);
  const int64_t n_pairs = rope->pairs();
  AT_DISPATCH_FLOATING_TYPES(acc, "rope_heads", [&] {
    using T = scalar_t;
    T* base = out.data_ptr<T>();
    const int32_t* pp = p.data_ptr<int32_t>();
    std::vector<T> cos_t(N * n_pairs), sin_t(N * n_pairs);
    at::parallel_for(0, N, 64, [&](int64_t begin, int64_t end) {
      for (int64_t t = begin; t < end; ++t)
        rope->angles(pp + t * 3, sign, &cos_t[t * n_pairs], &sin_t[t * n_pairs]);
    });
    at::parallel_for(0, B * H * N, 256, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t t = r % N;
        rope->rotate(base + r * D, &cos_t[t * n_pairs], &sin_t[t * n_pairs]);
      }
    });
  });
  return out;
}

// [B, H, N, D] → [B, N, H, D] in dtype.
at::Tensor from_heads(const at::Tensor& x, at::ScalarType dtype) {
  return x.permute({0, 2, 1, 3}).to(dtype).contiguous();
}

// Keys [lo, hi) that some query of the block [i0, i1) can see.
std::pair<int64_t, int64_t> key_range(const int32_t* qf, const int32_t* kf, int64_t Nk,
                                      int64_t i0, int64_t i1, int64_t window) {
  const int64_t f_lo = qf[i0], f_hi = qf[i1 - 1];
  const int64_t lo = std::upper_bound(kf, kf + Nk, f_lo - window,
                                      [](int64_t val, int32_t f) { return val < f; }) - kf;
  const int64_t hi = std::upper_bound(kf, kf + Nk, f_hi,
                                      [](int64_t val, int32_t f) { return val < f; }) - kf;
  return {lo, std::max(lo, hi)};
}

inline bool visible(int32_t qf, int32_t kf, int64_t window) {
  return kf <= qf && int64_t(kf) > int64_t(qf) - window;
}

// Gate of (b, i, h): [B, H] or [B, Nq, H].
template <typename T>
inline T gate_at(const T* gate, int64_t gate_dim, int64_t b, int64_t i, int64_t h, int64_t Nq,
                 int64_t H) {
  if (gate == nullptr) return T(1);
  return gate_dim == 2 ? gate[b * H + h] : gate[(b * Nq + i) * H + h];
}

struct Problem {
  int64_t B, Nq, Nk, H, D;
};

Problem check_problem(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                      const at::Tensor& q_frame, const at::Tensor& k_frame, int64_t window) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && v.dim() == 4, "local_attention: q, k, v must be 4-D");
  const Problem p{q.size(0), q.size(1), k.size(1), q.size(2), q.size(3)};
  TORCH_CHECK(k.sizes() == v.sizes() && k.size(0) == p.B && k.size(2) == p.H && k.size(3) == p.D,
              "local_attention: k, v must be [B, Nk, H, D] matching q");
  TORCH_CHECK(q_frame.numel() == p.Nq && k_frame.numel() == p.Nk,
              "local_attention: frame ids must have Nq / Nk entries");
  TORCH_CHECK(window >= 1, "local_attention: window must be >= 1");
  return p;
}

// What forward and backward both derive from their arguments: q, k (rotated) and v in the
// per-head acc-dtype layout, the frame ids on the CPU, and the gate in acc dtype.
struct AttentionOperands {
  std::optional<RopeTable> rope;
  at::Tensor qh, kh, vh, qf, kf, gate;
  int64_t gate_dim = 0;
  at::ScalarType acc;

  AttentionOperands(const Problem& P, const at::Tensor& q, const at::Tensor& k,
                    const at::Tensor& v, const at::Tensor& q_frame, const at::Tensor& k_frame,
                    const std::optional<at::Tensor>& q_pos, const std::optional<at::Tensor>& k_pos,
                    c10::IntArrayRef sections, double base,
                    const std::optional<at::Tensor>& head_gate) {
    if (q_pos.has_value() && q_pos->defined()) rope.emplace(sections, base, P.D);
    qh = to_heads(q, q_pos, rope_ptr(), 1.0);
    kh = to_heads(k, k_pos, rope_ptr(), 1.0);
    vh = to_heads(v, std::nullopt, nullptr, 1.0);
    qf = q_frame.to(at::kCPU, at::kInt).contiguous();
    kf = k_frame.to(at::kCPU, at::kInt).contiguous();
    acc = qh.scalar_type();
    if (head_gate.has_value() && head_gate->defined()) {
      gate = head_gate->to(acc).contiguous();
      gate_dim = gate.dim();
    }
  }
  const RopeTable* rope_ptr() const { return rope.has_value() ? &*rope : nullptr; }
};

std::tuple<at::Tensor, at::Tensor> local_attention_fwd_cpu(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& q_frame,
    const at::Tensor& k_frame, int64_t window, const std::optional<at::Tensor>& q_pos,
    const std::optional<at::Tensor>& k_pos, c10::IntArrayRef sections, double base,
    const std::optional<at::Tensor>& head_gate, double scale) {
  const Problem P = check_problem(q, k, v, q_frame, k_frame, window);
  const AttentionOperands ops(P, q, k, v, q_frame, k_frame, q_pos, k_pos, sections, base, head_gate);
  const at::Tensor &qh = ops.qh, &kh = ops.kh, &vh = ops.vh, &qf = ops.qf, &kf = ops.kf;
  const at::Tensor& gate = ops.gate;
  const int64_t gate_dim = ops.gate_dim;
  const at::ScalarType acc = ops.acc;
  at::Tensor oh = at::zeros({P.B, P.H, P.Nq, P.D}, qh.options());
  // lse in the accumulation dtype: an fp32 lse would cap fp64 gradients at ~1e-7.
  at::Tensor lse = at::empty({P.B, P.H, P.Nq}, qh.options());
  const int64_t n_qblocks = (P.Nq + kBlock - 1) / kBlock;
  AT_DISPATCH_FLOATING_TYPES(acc, "local_attention_fwd", [&] {
    using T = scalar_t;
    const T* qp = qh.data_ptr<T>();
    const T* kp = kh.data_ptr<T>();
    const T* vp = vh.data_ptr<T>();
    const int32_t* qfp = qf.data_ptr<int32_t>();
    const int32_t* kfp = kf.data_ptr<int32_t>();
    const T* gp = gate.defined() ? gate.data_ptr<T>() : nullptr;
    T* op = oh.data_ptr<T>();
    T* lp = lse.data_ptr<T>();
    at::parallel_for(0, P.B * P.H * n_qblocks, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      std::vector<T> S(kBlock * kKeyBlock), m(kBlock), l(kBlock);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t bh = item / n_qblocks, qb = item % n_qblocks;
        const int64_t b = bh / P.H, h = bh % P.H;
        const int64_t i0 = qb * kBlock, i1 = std::min(P.Nq, i0 + kBlock), rows = i1 - i0;
        const T* Q = qp + (bh * P.Nq + i0) * P.D;
        const T* Kbh = kp + bh * P.Nk * P.D;
        const T* Vbh = vp + bh * P.Nk * P.D;
        T* O = op + (bh * P.Nq + i0) * P.D;
        std::fill(m.begin(), m.end(), -std::numeric_limits<T>::infinity());
        std::fill(l.begin(), l.end(), T(0));
        const auto [lo, hi] = key_range(qfp, kfp, P.Nk, i0, i1, window);
        constexpr T kNegInf = -std::numeric_limits<T>::infinity();
        for (int64_t j0 = lo; j0 < hi; j0 += kKeyBlock) {
          const int64_t cols = std::min(kKeyBlock, hi - j0);
          gemm<T>(false, true, rows, cols, P.D, T(scale), Q, P.D, Kbh + j0 * P.D, P.D, T(0),
                  S.data(), cols);
          // Most blocks lie wholly inside every row's window: test the corners once.
          const bool all_visible = visible(qfp[i0], kfp[j0 + cols - 1], window) &&
                                   visible(qfp[i1 - 1], kfp[j0], window);
          for (int64_t i = 0; i < rows; ++i) {
            T* s = &S[i * cols];
            if (!all_visible)
              for (int64_t j = 0; j < cols; ++j)
                if (!visible(qfp[i0 + i], kfp[j0 + j], window)) s[j] = kNegInf;
            const T row_max = max_array(s, cols, m[i]);
            if (row_max == kNegInf) {  // nothing visible to this row yet
              std::fill(s, s + cols, T(0));
              continue;
            }
            const T corr = m[i] == kNegInf ? T(0) : std::exp(m[i] - row_max);
            m[i] = row_max;
            // one pass: exp(s − max) (masked entries: exp(−inf) = 0) and the row sum
            l[i] = l[i] * corr + exp_shift_sum(s, cols, row_max);
            if (corr != T(1)) {
              T* o_row = O + i * P.D;
              for (int64_t d = 0; d < P.D; ++d) o_row[d] *= corr;
            }
          }
          gemm<T>(false, false, rows, P.D, cols, T(1), S.data(), cols, Vbh + j0 * P.D, P.D, T(1),
                  O, P.D);
        }
        for (int64_t i = 0; i < rows; ++i) {
          T* o_row = O + i * P.D;
          const T inv = l[i] > T(0) ? T(1) / l[i] : T(0);  // fully masked rows output 0
          const T gv = gate_at(gp, gate_dim, b, i0 + i, h, P.Nq, P.H);
          for (int64_t d = 0; d < P.D; ++d) o_row[d] *= inv * gv;
          lp[bh * P.Nq + i0 + i] =
              l[i] > T(0) ? m[i] + std::log(l[i]) : -std::numeric_limits<T>::infinity();
        }
      }
    });
  });
  return {from_heads(oh, q.scalar_type()), lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> local_attention_bwd_cpu(
    const at::Tensor& dout, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
    const at::Tensor& out, const at::Tensor& lse, const at::Tensor& q_frame,
    const at::Tensor& k_frame, int64_t window, const std::optional<at::Tensor>& q_pos,
    const std::optional<at::Tensor>& k_pos, c10::IntArrayRef sections, double base,
    const std::optional<at::Tensor>& head_gate, double scale) {
  const Problem P = check_problem(q, k, v, q_frame, k_frame, window);
  const AttentionOperands ops(P, q, k, v, q_frame, k_frame, q_pos, k_pos, sections, base, head_gate);
  const at::Tensor &qh = ops.qh, &kh = ops.kh, &vh = ops.vh, &qf = ops.qf, &kf = ops.kf;
  const at::Tensor& gate = ops.gate;
  const int64_t gate_dim = ops.gate_dim;
  const at::ScalarType acc = ops.acc;
  const RopeTable* rp = ops.rope_ptr();
  const at::Tensor doh = to_heads(dout, std::nullopt, nullptr, 1.0);
  const at::Tensor oh = to_heads(out, std::nullopt, nullptr, 1.0);
  const at::Tensor lsec = lse.to(acc).contiguous();
  at::Tensor dqh = at::zeros_like(qh), dkh = at::zeros_like(kh), dvh = at::zeros_like(vh);
  // d gate per (b, i, h) row; summed over rows afterwards for a [B, H] gate
  at::Tensor dgate_rows = at::zeros({P.B, P.Nq, P.H}, qh.options());
  AT_DISPATCH_FLOATING_TYPES(acc, "local_attention_bwd", [&] {
    using T = scalar_t;
    const T *qp = qh.data_ptr<T>(), *kp = kh.data_ptr<T>(), *vp = vh.data_ptr<T>();
    const T *dop = doh.data_ptr<T>(), *opp = oh.data_ptr<T>();
    const T* lp = lsec.data_ptr<T>();
    const int32_t* qfp = qf.data_ptr<int32_t>();
    const int32_t* kfp = kf.data_ptr<int32_t>();
    const T* gp = gate.defined() ? gate.data_ptr<T>() : nullptr;
    T *dqp = dqh.data_ptr<T>(), *dkp = dkh.data_ptr<T>(), *dvp = dvh.data_ptr<T>();
    T* dgp = dgate_rows.data_ptr<T>();
    // dk, dv of a head collect from every query block, so the work is split by head.
    at::parallel_for(0, P.B * P.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      std::vector<T> Pm(kBlock * kBlock), dP(kBlock * kBlock), dOa(kBlock * P.D),
          Oa(kBlock * P.D), delta(kBlock);
      for (int64_t bh = begin; bh < end; ++bh) {
        const int64_t b = bh / P.H, h = bh % P.H;
        const T* Kbh = kp + bh * P.Nk * P.D;
        const T* Vbh = vp + bh * P.Nk * P.D;
        for (int64_t i0 = 0; i0 < P.Nq; i0 += kBlock) {
          const int64_t i1 = std::min(P.Nq, i0 + kBlock), rows = i1 - i0;
          const T* Q = qp + (bh * P.Nq + i0) * P.D;
          const T* dO = dop + (bh * P.Nq + i0) * P.D;
          const T* O = opp + (bh * P.Nq + i0) * P.D;
          T* dQ = dqp + (bh * P.Nq + i0) * P.D;
          // With o = gate·o_attn: d o_attn = gate·do, and rowsum(d o_attn ⊙ o_attn) =
          // rowsum(do ⊙ o), so the softmax backward needs no division by the gate.
          for (int64_t i = 0; i < rows; ++i) {
            const T gv = gate_at(gp, gate_dim, b, i0 + i, h, P.Nq, P.H);
            T dsum = T(0);
            for (int64_t d = 0; d < P.D; ++d) {
              dOa[i * P.D + d] = gv * dO[i * P.D + d];
              dsum += dO[i * P.D + d] * O[i * P.D + d];
            }
            delta[i] = dsum;
          }
          if (gp) std::fill(Oa.begin(), Oa.begin() + rows * P.D, T(0));
          const auto [lo, hi] = key_range(qfp, kfp, P.Nk, i0, i1, window);
          for (int64_t j0 = lo; j0 < hi; j0 += kBlock) {
            const int64_t cols = std::min(kBlock, hi - j0);
            gemm<T>(false, true, rows, cols, P.D, T(scale), Q, P.D, Kbh + j0 * P.D, P.D, T(0),
                    Pm.data(), cols);
            for (int64_t i = 0; i < rows; ++i) {
              const T row_lse = lp[bh * P.Nq + i0 + i];
              T* p = &Pm[i * cols];
              if (row_lse == -std::numeric_limits<T>::infinity()) {
                std::fill(p, p + cols, T(0));
                continue;
              }
              for (int64_t j = 0; j < cols; ++j)
                p[j] = visible(qfp[i0 + i], kfp[j0 + j], window) ? p[j] - row_lse
                                                                 : -std::numeric_limits<T>::infinity();
              exp_array(p, p, cols);
            }
            // dV += Pᵀ dOa;  dP = dOa Vᵀ;  dS = P ⊙ (dP − delta)
            gemm<T>(true, false, cols, P.D, rows, T(1), Pm.data(), cols, dOa.data(), P.D, T(1),
                    dvp + (bh * P.Nk + j0) * P.D, P.D);
            if (gp)
              gemm<T>(false, false, rows, P.D, cols, T(1), Pm.data(), cols, Vbh + j0 * P.D, P.D,
                      T(1), Oa.data(), P.D);
            gemm<T>(false, true, rows, cols, P.D, T(1), dOa.data(), P.D, Vbh + j0 * P.D, P.D, T(0),
                    dP.data(), cols);
            for (int64_t i = 0; i < rows; ++i)
              for (int64_t j = 0; j < cols; ++j)
                dP[i * cols + j] = Pm[i * cols + j] * (dP[i * cols + j] - delta[i]);
            // dQ += scale · dS K;  dK += scale · dSᵀ Q
            gemm<T>(false, false, rows, P.D, cols, T(scale), dP.data(), cols, Kbh + j0 * P.D, P.D,
                    T(1), dQ, P.D);
            gemm<T>(true, false, cols, P.D, rows, T(scale), dP.data(), cols, Q, P.D, T(1),
                    dkp + (bh * P.Nk + j0) * P.D, P.D);
          }
          if (gp) {
            for (int64_t i = 0; i < rows; ++i) {
              T s = T(0);
              for (int64_t d = 0; d < P.D; ++d) s += dO[i * P.D + d] * Oa[i * P.D + d];
              dgp[(b * P.Nq + i0 + i) * P.H + h] = s;
            }
          }
        }
      }
    });
  });
  // Gradients of the rotated q, k rotate back to the inputs' frame (the rotation is
  // orthogonal, so its adjoint is the inverse rotation).
  const at::Tensor dq = from_heads(to_heads(from_heads(dqh, acc), q_pos, rp, -1.0), q.scalar_type());
  const at::Tensor dk = from_heads(to_heads(from_heads(dkh, acc), k_pos, rp, -1.0), k.scalar_type());
  const at::Tensor dv = from_heads(dvh, v.scalar_type());
  at::Tensor dgate;
  if (gate.defined()) {
    dgate = gate_dim == 2 ? dgate_rows.sum(1) : dgate_rows;
    dgate = dgate.to(head_gate->scalar_type());
  } else {
    dgate = at::empty({0}, q.options());
  }
  return {dq, dk, dv, dgate};
}

at::Tensor rope3d_cpu(const at::Tensor& x, const at::Tensor& pos, c10::IntArrayRef sections,
                      double base, bool inverse) {
  TORCH_CHECK(x.dim() == 4, "rope3d: x must be [B, N, H, D]");
  TORCH_CHECK(pos.dim() == 2 && pos.size(0) == x.size(1) && pos.size(1) == 3,
              "rope3d: pos must be [N, 3]");
  const RopeTable rope(sections, base, x.size(3));
  const at::Tensor rotated = to_heads(x, pos, &rope, inverse ? -1.0 : 1.0);
  return from_heads(rotated, x.scalar_type());
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CPU, m) {
  m.impl("local_attention_fwd", &local_attention_fwd_cpu);
  m.impl("local_attention_bwd", &local_attention_bwd_cpu);
  m.impl("rope3d", &rope3d_cpu);
}

}  // namespace horizonstream::cpu
