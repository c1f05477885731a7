// Chunked CPU kernels of the gated delta rule with channel-wise decay (kernels.md §2):
//
//   S'_t = diag(exp(g_t)) S_{t-1},   u_t = β_t (v_t − S'_tᵀ k_t),   S_t = S'_t + k_t u_tᵀ,
//   o_t = scale · S_tᵀ q_t
//
// Chunk form (UT transform). In a chunk of L ≤ 64 tokens with entering state S₀ and the
// cumulative log-gate b_i = Σ_{s≤i} g_s taken from the chunk start (so no exponent grows
// with the sequence), unrolling the recurrence gives for the pseudo-values U (rows u_i):
//
//   (I + diag(β) M) U = diag(β) (V − W),   W = (K ⊙ e^b) S₀,
//   M_ij = Σ_c k_ic k_jc exp(b_ic − b_jc)            (j < i, strictly lower)
//
// and then the gated-linear-attention chunk form with V → U:
//
//   O     = (scale·Q ⊙ e^b) S₀ + A U,   A_ij = Σ_c scale·q_ic k_jc exp(b_ic − b_jc)   (j ≤ i)
//   S_out = diag(e^{b_L}) S₀ + (K ⊙ e^{b_L − b})ᵀ U
//
// The unit lower-triangular P = I + diag(β) M is inverted explicitly (forward substitution,
// L³/6 multiply-adds) so that U = P⁻¹ R and the backward's P⁻ᵀ dU are GEMMs; with ‖k‖ ≤ 1
// and β ∈ [0, 1] (or 2) P⁻¹ is the product of the token transitions (I − β k kᵀ) and stays
// bounded, which is the regime fla's kernels rely on too. Every other product is a GEMM.
//
// The decayed pair products M and A need exp(b_i − b_j) for every pair. They are
// factorised as exp(b_i − r)·exp(r − b_j) around a reference r (a "DecayPlan"):
//   * the whole chunk with r = 0 when every |b| ≤ kMaxFactorExp (weak decay: one GEMM);
//   * otherwise row blocks of 16 with r = b at the token before the block. Columns before
//     the block then have both factors ≤ 1 for gates ≤ 0, so that part is always a GEMM
//     and cannot overflow (a factor that underflows to 0 belongs to a product that is
//     smaller still). The 16×16 diagonal part joins the GEMM when its own span fits, else
//     it takes exact pairwise exps (strong decay inside 16 tokens, e.g. fla's A_log init).
//   * positive gates (allowed unless check_gates) that would overflow a factor make the
//     whole row block pairwise.
// All give the same value up to rounding; the choice only decides which exps are taken.
//
// Backward: a first pass runs the chunks forward and keeps, per chunk, the entering state,
// U, P⁻¹, M and V − W (≈ 5 floats per token and state column); the reverse pass recomputes
// A and the elementwise gate factors and applies the adjoint of every product above. The
// log-gates enter only through b, with q and the "row" uses of k carrying exp(+b_i) and the
// "column" uses of k exp(−b_j), so
//
//   db_i = q_i ⊙ dq_i + k_i ⊙ dk_i^row − k_i ⊙ dk_i^col   (+ Σ_v dS_out ⊙ S_out at i = L−1)
//
// and dg is its reverse cumulative sum inside the chunk (b restarts at every chunk).
//
// Parallel over (sequence, head) with at::parallel_for; BLAS runs sequentially inside.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "cpu/blas.h"
#include "cpu/sequences.h"

namespace horizonstream::cpu {
namespace {

constexpr int64_t kChunk = 64;
constexpr int64_t kBlock = 16;
// Largest exponent a factor exp(b_i − r) or exp(r − b_j) may have: exp(60) ≈ 1e26 keeps the
// factors and their products with q and k far from fp32 overflow (≈ 3.4e38).
constexpr double kMaxFactorExp = 60.0;
// b is summed in fp64 (a weak span after a strong one is a difference of large sums, which
// fp32 would resolve to only |b|·2^-24). Each gate is first clamped to the floor below which
// exp(g) is exactly 0 in T anyway, so that g = −inf (a hard reset) keeps b finite.
template <typename T>
constexpr double kGateFloor = -200.0;
template <>
constexpr double kGateFloor<double> = -800.0;

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define HS_GD_MULTIVERSION __attribute__((target_clones("avx512f", "arch=haswell", "default")))
#else
#define HS_GD_MULTIVERSION
#endif

// y[i] = exp(x[i]) for fp64 exponents and fp32 results, to ~2 ulp of the result for any
// |x|: the range reduction x = n·ln2 + r is done in fp64 and only |r| ≤ ln2/2 goes to fp32
// (a degree-7 Taylor polynomial, truncation < 1e-8). Rounding x to fp32 first, as
// exp_approx(float(x)) would, costs |x|·2^-24 of relative accuracy — 4e-6 at the |x| = 60
// the factorised pair products allow, which is what the chunk kernel must not lose.
// Below −104 gives 0, above log(FLT_MAX) +inf; NaN stays NaN.
HS_GD_MULTIVERSION void exp_of_fp64(const double* x, float* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) {
    const double xi = x[i];
    double xc = xi < -104.0 ? -104.0 : xi;
    xc = xc > 88.72283935546875 ? 88.72283935546875 : xc;
    // round to nearest through the 1.5·2^52 trick (exact for |t| < 2^51)
    const double nd = (xc * 1.4426950408889634 + 6755399441055744.0) - 6755399441055744.0;
    const float r = static_cast<float>(xc - nd * 0.6931471805599453);
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const int32_t ni = static_cast<int32_t>(nd);
    const int32_t n_half = ni >> 1;  // 2^n as two factors keeps n in [−150, 128] exact
    const int32_t bits_a = (n_half + 127) << 23;
    const int32_t bits_b = (ni - n_half + 127) << 23;
    float scale_a, scale_b;
    std::memcpy(&scale_a, &bits_a, sizeof(float));
    std::memcpy(&scale_b, &bits_b, sizeof(float));
    float out = (p * scale_a) * scale_b;
    out = xi < -104.0 ? 0.0f : out;
    out = xi > 88.72283935546875 ? INFINITY : out;
    y[i] = (xi != xi) ? static_cast<float>(xi) : out;
  }
}

void exp_of_fp64(const double* x, double* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] = std::exp(x[i]);
}

enum class BlockMode {
  kGemm,         // rows [s0, s1) × columns [0, s1) in one factorised GEMM
  kGemmOffDiag,  // columns [0, s0) factorised, the diagonal 16×16 part pairwise
  kPairwise,     // every pair of the row block with its own exp
};

struct Block {
  int64_t s0, s1;
  BlockMode mode;
  int64_t col_off;   // offset of this block's column factors in DecayPlan::fcol
  int64_t pair_off;  // offset of its diagonal pair exps in DecayPlan::dpair (kGemmOffDiag)
  int64_t gemm_cols() const {
    return mode == BlockMode::kGemm ? s1 : (mode == BlockMode::kGemmOffDiag ? s0 : 0);
  }
};

// Row-major L×K / L×V / L×L work arrays of one chunk (one per thread).
template <typename T>
struct Chunk {
  int64_t K, V, L = 0;
  // inputs of the chunk
  std::vector<T> qs, k, v, beta;  // scale·q, k (L×K); v (L×V); β (L)
  std::vector<double> b;          // L×K cumulative log-gate from the chunk start
  // elementwise gate factors
  std::vector<T> e, qe, ke, fdec, kdec;  // e^b, qs⊙e^b, k⊙e^b, e^{b_L−b}, k⊙e^{b_L−b}
  // decay plan of the pair products
  std::vector<Block> blocks;
  std::vector<T> frow;   // L×K: exp(b_i − r) of the row's block
  std::vector<T> fcol;   // per block, gemm_cols()×K: exp(r − b_j)
  std::vector<T> dpair;  // per kGemmOffDiag block, 136×K: exp(b_i − b_j), s0 ≤ j ≤ i < s1
  // scratch
  std::vector<T> xt, yt, tmp, pair;
  std::vector<double> arg;  // exponents of one exp_of_fp64 call

  Chunk(int64_t K_, int64_t V_)
      : K(K_), V(V_), qs(kChunk * K_), k(kChunk * K_), v(kChunk * V_), beta(kChunk),
        b(kChunk * K_), e(kChunk * K_), qe(kChunk * K_), ke(kChunk * K_), fdec(kChunk * K_),
        kdec(kChunk * K_), frow(kChunk * K_), fcol((16 + 32 + 48 + 64) * K_),
        dpair((kChunk / kBlock) * (kBlock * (kBlock + 1) / 2) * K_), xt(kChunk * K_),
        yt(kChunk * K_), tmp(kChunk * K_), pair(kChunk * K_),
        arg(kBlock * (kBlock + 1) / 2 * K_ > kChunk * K_ ? kBlock * (kBlock + 1) / 2 * K_ : kChunk * K_) {
    blocks.reserve(kChunk / kBlock);
  }

  // Reads tokens [t0, t0 + L) of one head and derives the gate factors and the plan.
  void load(const HeadView<T>& hv, const T* beta_all, int64_t t0, int64_t L_, T scale) {
    L = L_;
    for (int64_t i = 0; i < L; ++i) {
      const T* qr = hv.q_row(t0 + i);
      const T* kr = hv.k_row(t0 + i);
      const T* gr = hv.g_row(t0 + i);
      const T* vr = hv.v_row(t0 + i);
      const double* b_prev = i > 0 ? &b[(i - 1) * K] : nullptr;
      for (int64_t c = 0; c < K; ++c) {
        qs[i * K + c] = scale * qr[c];
        k[i * K + c] = kr[c];
        const double gc = gr[c] < kGateFloor<T> ? kGateFloor<T> : double(gr[c]);  // NaN stays
        b[i * K + c] = (b_prev ? b_prev[c] : 0.0) + gc;
      }
      std::copy(vr, vr + V, &v[i * V]);
      beta[i] = beta_all[(t0 + i) * hv.H + hv.head];
    }
    const int64_t n = L * K;
    exp_of_fp64(b.data(), e.data(), n);
    for (int64_t x = 0; x < n; ++x) {
      qe[x] = qs[x] * e[x];
      ke[x] = k[x] * e[x];
    }
    const double* b_last = &b[(L - 1) * K];
    for (int64_t i = 0; i < L; ++i)
      for (int64_t c = 0; c < K; ++c) arg[i * K + c] = b_last[c] - b[i * K + c];
    exp_of_fp64(arg.data(), fdec.data(), n);
    for (int64_t x = 0; x < n; ++x) kdec[x] = k[x] * fdec[x];
    make_plan();
  }

  const T* chunk_decay() const { return &e[(L - 1) * K]; }

  void make_plan() {
    blocks.clear();
    const int64_t n = L * K;
    double max_abs_b = 0.0;
    bool finite = true;
    for (int64_t x = 0; x < n; ++x) {
      const double a = std::abs(b[x]);
      finite = finite && (a == a);
      max_abs_b = a > max_abs_b ? a : max_abs_b;
    }
    if (finite && max_abs_b <= kMaxFactorExp) {
      // One block around r = 0: the row factors are e^b (already in e), the column factors
      // e^{−b} = 1/e (|b| ≤ 60 keeps both normal, so the quotient loses only rounding).
      std::copy(e.begin(), e.begin() + n, frow.begin());
      for (int64_t x = 0; x < n; ++x) fcol[x] = T(1) / e[x];
      blocks.push_back({0, L, BlockMode::kGemm, 0, 0});
      return;
    }
    int64_t col_off = 0, pair_off = 0;
    for (int64_t s0 = 0; s0 < L; s0 += kBlock) {
      const int64_t s1 = std::min(s0 + kBlock, L);
      const double* r = s0 > 0 ? &b[(s0 - 1) * K] : nullptr;
      // worst factor exponents: the block's own rows (row factor b_i − r, and as columns
      // r − b_i), and the earlier columns (r − b_j, ≤ 0 for gates ≤ 0)
      double diag_worst = 0.0, off_worst = 0.0;
      for (int64_t i = 0; i < s1; ++i) {
        for (int64_t c = 0; c < K; ++c) {
          const double d = b[i * K + c] - (r ? r[c] : 0.0);
          if (d != d) {
            diag_worst = off_worst = std::numeric_limits<double>::infinity();
          } else if (i >= s0) {
            diag_worst = std::max(diag_worst, std::abs(d));
            off_worst = std::max(off_worst, d);
          } else {
            off_worst = std::max(off_worst, -d);
          }
        }
      }
      BlockMode mode = BlockMode::kPairwise;
      if (off_worst <= kMaxFactorExp)
        mode = diag_worst <= kMaxFactorExp ? BlockMode::kGemm : BlockMode::kGemmOffDiag;
      Block blk{s0, s1, mode, col_off, pair_off};
      const int64_t ncols = blk.gemm_cols();
      if (ncols > 0) {
        for (int64_t i = s0; i < s1; ++i)
          for (int64_t c = 0; c < K; ++c)
            arg[(i - s0) * K + c] = b[i * K + c] - (r ? r[c] : 0.0);
        exp_of_fp64(arg.data(), &frow[s0 * K], (s1 - s0) * K);
        T* fc = &fcol[col_off];
        for (int64_t j = 0; j < ncols; ++j)
          for (int64_t c = 0; c < K; ++c)
            arg[j * K + c] = (r ? r[c] : 0.0) - b[j * K + c];
        exp_of_fp64(arg.data(), fc, ncols * K);
        col_off += ncols * K;
      }
      if (mode == BlockMode::kGemmOffDiag) {
        T* dp = &dpair[pair_off];
        int64_t p = 0;
        for (int64_t i = s0; i < s1; ++i)
          for (int64_t j = s0; j <= i; ++j, ++p)
            for (int64_t c = 0; c < K; ++c)
              arg[p * K + c] = b[i * K + c] - b[j * K + c];
        exp_of_fp64(arg.data(), dp, p * K);
        pair_off += p * K;
      }
      blocks.push_back(blk);
    }
  }

  // exp(b_i − b_j) for j = 0..i into `pair` (rows j), for a kPairwise block.
  void pair_exps(int64_t i) {
    for (int64_t j = 0; j <= i; ++j)
      for (int64_t c = 0; c < K; ++c)
        arg[j * K + c] = b[i * K + c] - b[j * K + c];
    exp_of_fp64(arg.data(), pair.data(), (i + 1) * K);
  }

  // Fills xt = X[s0:s1] ⊙ frow and yt = Y[0:ncols] ⊙ fcol for the GEMM part of `blk`.
  void factor_operands(const Block& blk, const T* X, const T* Y) {
    const int64_t rows = blk.s1 - blk.s0, ncols = blk.gemm_cols();
    const T* fr = &frow[blk.s0 * K];
    const T* xs = X + blk.s0 * K;
    for (int64_t x = 0; x < rows * K; ++x) xt[x] = xs[x] * fr[x];
    const T* fc = &fcol[blk.col_off];
    for (int64_t x = 0; x < ncols * K; ++x) yt[x] = Y[x] * fc[x];
  }

  // C (L×L, row stride L) = Σ_c X_ic Y_jc exp(b_ic − b_jc) for j ≤ i (j < i when strict),
  // zero elsewhere. X, Y are L×K.
  void pair_product(const T* X, const T* Y, bool strict, T* C) {
    std::fill(C, C + L * L, T(0));
    const int64_t d = strict ? 0 : 1;  // columns j < i + d
    for (const Block& blk : blocks) {
      const int64_t s0 = blk.s0, s1 = blk.s1, ncols = blk.gemm_cols();
      if (ncols > 0) {
        factor_operands(blk, X, Y);
        gemm<T>(false, true, s1 - s0, ncols, K, T(1), xt.data(), K, yt.data(), K, T(0),
                C + s0 * L, L);
        if (blk.mode == BlockMode::kGemm)  // drop the upper triangle of the diagonal part
          for (int64_t i = s0; i < s1; ++i)
            for (int64_t j = i + d; j < s1; ++j) C[i * L + j] = T(0);
      }
      if (blk.mode == BlockMode::kGemmOffDiag) {
        const T* dp = &dpair[blk.pair_off];
        for (int64_t i = s0; i < s1; ++i) {
          const int64_t row0 = (i - s0) * (i - s0 + 1) / 2;  // pair index of (i, s0)
          for (int64_t j = s0; j < i + d; ++j) {
            const T* D = dp + (row0 + j - s0) * K;
            T acc = T(0);
            for (int64_t c = 0; c < K; ++c) acc += X[i * K + c] * Y[j * K + c] * D[c];
            C[i * L + j] = acc;
          }
        }
      } else if (blk.mode == BlockMode::kPairwise) {
        for (int64_t i = s0; i < s1; ++i) {
          pair_exps(i);
          for (int64_t j = 0; j < i + d; ++j) {
            T acc = T(0);
            for (int64_t c = 0; c < K; ++c) acc += X[i * K + c] * Y[j * K + c] * pair[j * K + c];
            C[i * L + j] = acc;
          }
        }
      }
    }
  }

  // Adjoint of pair_product: with dC zero outside the product's triangle,
  // dX_i += Σ_j dC_ij Y_j ⊙ exp(b_i − b_j) and dY_j += Σ_i dC_ij X_i ⊙ exp(b_i − b_j).
  void pair_adjoint(const T* X, const T* Y, const T* dC, T* dX, T* dY) {
    for (const Block& blk : blocks) {
      const int64_t s0 = blk.s0, s1 = blk.s1, rows = s1 - s0, ncols = blk.gemm_cols();
      if (ncols > 0) {
        factor_operands(blk, X, Y);
        gemm<T>(false, false, rows, K, ncols, T(1), dC + s0 * L, L, yt.data(), K, T(0),
                tmp.data(), K);
        const T* fr = &frow[s0 * K];
        for (int64_t x = 0; x < rows * K; ++x) dX[s0 * K + x] += tmp[x] * fr[x];
        gemm<T>(true, false, ncols, K, rows, T(1), dC + s0 * L, L, xt.data(), K, T(0),
                tmp.data(), K);
        const T* fc = &fcol[blk.col_off];
        for (int64_t x = 0; x < ncols * K; ++x) dY[x] += tmp[x] * fc[x];
      }
      if (blk.mode == BlockMode::kGemmOffDiag) {
        const T* dp = &dpair[blk.pair_off];
        for (int64_t i = s0; i < s1; ++i) {
          const int64_t row0 = (i - s0) * (i - s0 + 1) / 2;
          for (int64_t j = s0; j <= i; ++j) {
            const T w = dC[i * L + j];
            if (w == T(0)) continue;
            const T* D = dp + (row0 + j - s0) * K;
            for (int64_t c = 0; c < K; ++c) {
              const T wd = w * D[c];
              dX[i * K + c] += wd * Y[j * K + c];
              dY[j * K + c] += wd * X[i * K + c];
            }
          }
        }
      } else if (blk.mode == BlockMode::kPairwise) {
        for (int64_t i = s0; i < s1; ++i) {
          pair_exps(i);
          for (int64_t j = 0; j <= i; ++j) {
            const T w = dC[i * L + j];
            if (w == T(0)) continue;
            for (int64_t c = 0; c < K; ++c) {
              const T wd = w * pair[j * K + c];
              dX[i * K + c] += wd * Y[j * K + c];
              dY[j * K + c] += wd * X[i * K + c];
            }
          }
        }
      }
    }
  }
};

// Tinv (L×L) = (I + diag(β) M)⁻¹ for M strictly lower (row stride L): forward substitution,
// row i of the inverse = e_i − Σ_{m<i} β_i M_im · (row m), each row m supported on [0, m].
template <typename T>
void unit_lower_inverse(const T* M, const T* beta, int64_t L, T* Tinv) {
  for (int64_t i = 0; i < L; ++i) {
    T* row = Tinv + i * L;
    std::fill(row, row + L, T(0));
    row[i] = T(1);
    for (int64_t m = 0; m < i; ++m) {
      const T a = beta[i] * M[i * L + m];
      if (a == T(0)) continue;
      const T* tm = Tinv + m * L;
      for (int64_t j = 0; j <= m; ++j) row[j] -= a * tm[j];
    }
  }
}

// Where one chunk's forward puts the quantities the backward reuses.
template <typename T>
struct ChunkOut {
  T* M;     // L×L (stride L)
  T* Tinv;  // L×L
  T* VW;    // L×V: V − W
  T* U;     // L×V
};

// One chunk forward: fills `out`, writes the L output rows (if o_rows) and advances S.
template <typename T>
void chunk_forward(Chunk<T>& ch, T* S, ChunkOut<T> out, std::vector<T>& A, std::vector<T>& R,
                   std::vector<T>& O, T* o_base, int64_t row0, int64_t H) {
  const int64_t L = ch.L, K = ch.K, V = ch.V;
  ch.pair_product(ch.k.data(), ch.k.data(), true, out.M);
  unit_lower_inverse(out.M, ch.beta.data(), L, out.Tinv);
  // VW = V − (K ⊙ e^b) S₀;  R = diag(β) VW;  U = P⁻¹ R
  std::copy(ch.v.begin(), ch.v.begin() + L * V, out.VW);
  gemm<T>(false, false, L, V, K, T(-1), ch.ke.data(), K, S, V, T(1), out.VW, V);
  for (int64_t i = 0; i < L; ++i)
    for (int64_t j = 0; j < V; ++j) R[i * V + j] = ch.beta[i] * out.VW[i * V + j];
  gemm<T>(false, false, L, V, L, T(1), out.Tinv, L, R.data(), V, T(0), out.U, V);
  if (o_base) {
    ch.pair_product(ch.qs.data(), ch.k.data(), false, A.data());
    gemm<T>(false, false, L, V, K, T(1), ch.qe.data(), K, S, V, T(0), O.data(), V);
    gemm<T>(false, false, L, V, L, T(1), A.data(), L, out.U, V, T(1), O.data(), V);
    for (int64_t i = 0; i < L; ++i)
      std::copy(&O[i * V], &O[i * V] + V, o_base + ((row0 + i) * H) * V);
  }
  const T* decay = ch.chunk_decay();
  for (int64_t r = 0; r < K; ++r)
    for (int64_t j = 0; j < V; ++j) S[r * V + j] *= decay[r];
  gemm<T>(true, false, K, V, L, T(1), ch.kdec.data(), K, out.U, V, T(1), S, V);
}

template <typename T>
struct Inputs {
  HeadView<T> hv;
  const T* beta;  // [tokens, H]
};

// Forward of one (sequence, head): S holds the initial state on entry, the final on exit.
template <typename T>
void forward_sequence(const Inputs<T>& in, const Segment& seg, T scale, T* S, T* o_base,
                      Chunk<T>& ch) {
  const int64_t V = in.hv.V, H = in.hv.H;
  std::vector<T> M(kChunk * kChunk), Tinv(kChunk * kChunk), VW(kChunk * V), U(kChunk * V);
  std::vector<T> A(kChunk * kChunk), R(kChunk * V), O(kChunk * V);
  for (int64_t t0 = 0; t0 < seg.len; t0 += kChunk) {
    const int64_t L = std::min(kChunk, seg.len - t0);
    ch.load(in.hv, in.beta, seg.bos + t0, L, scale);
    chunk_forward<T>(ch, S, {M.data(), Tinv.data(), VW.data(), U.data()}, A, R, O,
                     o_base + in.hv.head * V, seg.bos + t0, H);
  }
}

// Per-thread buffers of the backward (resized per sequence).
template <typename T>
struct BackwardScratch {
  std::vector<T> states, Ms, Tinvs, VWs, Us;  // per-chunk caches of the forward pass
  std::vector<T> A, dA, dAdiag, dM, R, dO, dU, dR, dqe, dke, dkdec, dqs, dkl, dkr;
  std::vector<double> db, dg_suffix;
  BackwardScratch(int64_t K, int64_t V)
      : A(kChunk * kChunk), dA(kChunk * kChunk), dAdiag(kChunk), dM(kChunk * kChunk), R(kChunk * V),
        dO(kChunk * V), dU(kChunk * V), dR(kChunk * V), dqe(kChunk * K), dke(kChunk * K),
        dkdec(kChunk * K), dqs(kChunk * K), dkl(kChunk * K), dkr(kChunk * K), db(K),
        dg_suffix(kChunk * K) {}
};

// Backward of one (sequence, head). dS holds dL/dS_T on entry and dL/dS_0 on exit.
template <typename T>
void backward_sequence(const Inputs<T>& in, const Segment& seg, T scale, const T* S0,
                       const T* dout, T* dS, T* dq, T* dk, T* dv, T* dg, T* dbeta, Chunk<T>& ch,
                       BackwardScratch<T>& w) {
  const HeadView<T>& hv = in.hv;
  const int64_t K = hv.K, V = hv.V, H = hv.H, h = hv.head, KV = K * V, LL = kChunk * kChunk;
  const int64_t n_chunks = (seg.len + kChunk - 1) / kChunk;
  w.states.resize((n_chunks + 1) * KV);
  w.Ms.resize(n_chunks * LL);
  w.Tinvs.resize(n_chunks * LL);
  w.VWs.resize(n_chunks * kChunk * V);
  w.Us.resize(n_chunks * kChunk * V);
  // Pass 1: forward over the chunks, keeping what the reverse pass needs.
  std::copy(S0, S0 + KV, w.states.begin());
  for (int64_t c = 0; c < n_chunks; ++c) {
    const int64_t t0 = c * kChunk, L = std::min(kChunk, seg.len - t0);
    ch.load(hv, in.beta, seg.bos + t0, L, scale);
    T* S = &w.states[(c + 1) * KV];
    std::copy(&w.states[c * KV], &w.states[c * KV] + KV, S);
    chunk_forward<T>(ch, S,
                     {&w.Ms[c * LL], &w.Tinvs[c * LL], &w.VWs[c * kChunk * V],
                      &w.Us[c * kChunk * V]},
                     w.A, w.R, w.R, nullptr, 0, H);
  }
  // Pass 2: chunks in reverse.
  for (int64_t c = n_chunks - 1; c >= 0; --c) {
    const int64_t t0 = c * kChunk, L = std::min(kChunk, seg.len - t0);
    ch.load(hv, in.beta, seg.bos + t0, L, scale);
    const T* Sin = &w.states[c * KV];
    const T* M = &w.Ms[c * LL];
    const T* Tinv = &w.Tinvs[c * LL];
    const T* VW = &w.VWs[c * kChunk * V];
    const T* U = &w.Us[c * kChunk * V];
    for (int64_t i = 0; i < L; ++i) {
      const T* src = dout + ((seg.bos + t0 + i) * H + h) * V;
      std::copy(src, src + V, &w.dO[i * V]);
    }
    ch.pair_product(ch.qs.data(), ch.k.data(), false, w.A.data());
    // O = qe S₀ + A U  →  dU = Aᵀ dO (+ kdec dS_out from S_out), dA = dO Uᵀ (lower), dqe = dO S₀ᵀ
    gemm<T>(true, false, L, V, L, T(1), w.A.data(), L, w.dO.data(), V, T(0), w.dU.data(), V);
    gemm<T>(false, false, L, V, K, T(1), ch.kdec.data(), K, dS, V, T(1), w.dU.data(), V);
    gemm<T>(false, true, L, L, V, T(1), w.dO.data(), V, U, V, T(0), w.dA.data(), L);
    // The diagonal pair (i, i) carries exp(0): it adds dA_ii k_i to dq_i and dA_ii q_i to dk_i
    // but nothing to db_i. Taken out of the factorised adjoint, where its row and column
    // shares would cancel in db only up to the factors' rounding (visible in dg under strong
    // decay, where the true db is small), and added to dq and dk exactly below.
    for (int64_t i = 0; i < L; ++i) {
      w.dAdiag[i] = w.dA[i * L + i];
      for (int64_t j = i; j < L; ++j) w.dA[i * L + j] = T(0);
    }
    gemm<T>(false, true, L, K, V, T(1), w.dO.data(), V, Sin, V, T(0), w.dqe.data(), K);
    // S_out = diag(e^{b_L}) S₀ + kdecᵀ U  →  dkdec = U dS_outᵀ
    gemm<T>(false, true, L, K, V, T(1), U, V, dS, V, T(0), w.dkdec.data(), K);
    // U = P⁻¹ R  →  dR = P⁻ᵀ dU,  dP = −dR Uᵀ (only its strict lower part is a variable)
    gemm<T>(true, false, L, V, L, T(1), Tinv, L, w.dU.data(), V, T(0), w.dR.data(), V);
    gemm<T>(false, true, L, L, V, T(1), w.dR.data(), V, U, V, T(0), w.dM.data(), L);
    T* dbeta_rows = dbeta;
    for (int64_t i = 0; i < L; ++i) {
      // P_ij = β_i M_ij: dβ_i = −Σ_j M_ij G_ij, dM_ij = −β_i G_ij; R = β (V − W): dβ_i += dR·VW
      T acc = T(0);
      T* gi = &w.dM[i * L];
      for (int64_t j = 0; j < i; ++j) {
        acc -= M[i * L + j] * gi[j];
        gi[j] = -ch.beta[i] * gi[j];
      }
      std::fill(gi + i, gi + L, T(0));
      for (int64_t j = 0; j < V; ++j) acc += w.dR[i * V + j] * VW[i * V + j];
      dbeta_rows[(seg.bos + t0 + i) * H + h] = acc;
      // dv = β dR;  dW = −β dR (kept in dR)
      T* dv_row = dv + ((seg.bos + t0 + i) * H + h) * V;
      for (int64_t j = 0; j < V; ++j) {
        dv_row[j] = ch.beta[i] * w.dR[i * V + j];
        w.dR[i * V + j] = -dv_row[j];
      }
    }
    // W = ke S₀  →  dke = dW S₀ᵀ
    gemm<T>(false, true, L, K, V, T(1), w.dR.data(), V, Sin, V, T(0), w.dke.data(), K);
    // b_L scales all of S_out = diag(e^{b_L}) S₀ + kdecᵀ U. Its S₀ share enters db_L as
    // e^{b_L} ⊙ Σ_v dS_out ⊙ S₀. The share of kdec_j = k_j e^{b_L − b_j} reaches dg_t only
    // for j < t ≤ L (the +b_L and −b_j parts cancel in the reverse cumsum below t ≤ j), so
    // it is added as the prefix sum Σ_{j<t} kdec_j ⊙ dkdec_j rather than as a +/− pair whose
    // rounding would not cancel (for the last token that pair is O(1) while the true dg of
    // a strongly decayed chunk is tiny).
    const T* decay = ch.chunk_decay();
    for (int64_t r = 0; r < K; ++r) {
      double acc = 0.0;
      for (int64_t j = 0; j < V; ++j) acc += double(dS[r * V + j]) * double(Sin[r * V + j]);
      w.db[r] = double(decay[r]) * acc;
    }
    // dS₀ = diag(e^{b_L}) dS_out + qeᵀ dO + keᵀ dW
    for (int64_t r = 0; r < K; ++r)
      for (int64_t j = 0; j < V; ++j) dS[r * V + j] *= decay[r];
    gemm<T>(true, false, K, V, L, T(1), ch.qe.data(), K, w.dO.data(), V, T(1), dS, V);
    gemm<T>(true, false, K, V, L, T(1), ch.ke.data(), K, w.dR.data(), V, T(1), dS, V);
    // gradients of scale·q and of k split by the sign of b they carry (file comment)
    for (int64_t x = 0; x < L * K; ++x) {
      w.dqs[x] = ch.e[x] * w.dqe[x];
      w.dkl[x] = ch.e[x] * w.dke[x];
      w.dkr[x] = T(0);
    }
    ch.pair_adjoint(ch.qs.data(), ch.k.data(), w.dA.data(), w.dqs.data(), w.dkr.data());
    ch.pair_adjoint(ch.k.data(), ch.k.data(), w.dM.data(), w.dkl.data(), w.dkr.data());
    for (int64_t i = L - 1; i >= 0; --i) {
      const int64_t row = (seg.bos + t0 + i) * H + h;
      for (int64_t r = 0; r < K; ++r) {
        const int64_t x = i * K + r;
        w.db[r] += double(ch.qs[x] * w.dqs[x]) + double(ch.k[x] * (w.dkl[x] - w.dkr[x]));
        w.dg_suffix[x] = w.db[r];
        const T dk_dec = ch.fdec[x] * w.dkdec[x];
        dq[row * K + r] = scale * (w.dqs[x] + w.dAdiag[i] * ch.k[x]);
        dk[row * K + r] = w.dkl[x] + w.dkr[x] + dk_dec + w.dAdiag[i] * ch.qs[x];
      }
    }
    std::fill(w.db.begin(), w.db.end(), 0.0);  // now the prefix Σ_{j<t} kdec_j ⊙ dkdec_j
    for (int64_t i = 0; i < L; ++i) {
      const int64_t row = (seg.bos + t0 + i) * H + h;
      for (int64_t r = 0; r < K; ++r) {
        const int64_t x = i * K + r;
        dg[row * K + r] = static_cast<T>(w.dg_suffix[x] + w.db[r]);
        w.db[r] += double(ch.kdec[x]) * double(w.dkdec[x]);
      }
    }
  }
}

std::tuple<at::Tensor, at::Tensor> chunk_gated_delta_fwd_cpu(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
    const at::Tensor& beta, double scale, const std::optional<at::Tensor>& h0,
    const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_gla_inputs("chunk_gated_delta_fwd", q, k, v, g);
  TORCH_CHECK(beta.dim() == 3 && beta.size(0) == s.B && beta.size(1) == s.T && beta.size(2) == s.H,
              "chunk_gated_delta_fwd: beta must be [B, T, H]");
  const at::ScalarType acc = acc_type(q);
  const int64_t N = num_sequences(s, cu);
  const auto segments = make_segments(s.B, s.T, cu);
  const at::Tensor qa = q.to(acc).contiguous(), ka = k.to(acc).contiguous();
  const at::Tensor va = v.to(acc).contiguous(), ga = g.to(acc).contiguous();
  const at::Tensor ba = beta.to(acc).contiguous();
  at::Tensor state = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "chunk_gated_delta_fwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      Chunk<T> ch(s.K, s.V);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const Inputs<T> in{{qa.data_ptr<T>(), ka.data_ptr<T>(), va.data_ptr<T>(),
                            ga.data_ptr<T>(), s.H, s.K, s.V, h},
                           ba.data_ptr<T>()};
        forward_sequence<T>(in, segments[n], static_cast<T>(scale),
                            state.data_ptr<T>() + item * s.K * s.V, o.data_ptr<T>(), ch);
      }
    });
  });
  return {o.to(v.scalar_type()), state};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
chunk_gated_delta_bwd_cpu(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                          const at::Tensor& g, const at::Tensor& beta, const at::Tensor& dout,
                          const std::optional<at::Tensor>& dht, double scale,
                          const std::optional<at::Tensor>& h0,
                          const std::optional<at::Tensor>& cu) {
  const GlaShapes s = check_gla_inputs("chunk_gated_delta_bwd", q, k, v, g);
  TORCH_CHECK(beta.dim() == 3 && beta.size(0) == s.B && beta.size(1) == s.T && beta.size(2) == s.H,
              "chunk_gated_delta_bwd: beta must be [B, T, H]");
  TORCH_CHECK(dout.sizes() == v.sizes(), "chunk_gated_delta_bwd: do must have the shape of v");
  const at::ScalarType acc = acc_type(q);
  const int64_t N = num_sequences(s, cu);
  const auto segments = make_segments(s.B, s.T, cu);
  const at::Tensor qa = q.to(acc).contiguous(), ka = k.to(acc).contiguous();
  const at::Tensor va = v.to(acc).contiguous(), ga = g.to(acc).contiguous();
  const at::Tensor ba = beta.to(acc).contiguous(), doa = dout.to(acc).contiguous();
  const at::Tensor initial = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor dstate = state_or_zeros(dht, N, s, acc, "dht");
  const auto opts = q.options().dtype(acc);
  // every row of every segment is written; zeros cover tokens of no segment (none today)
  at::Tensor dq = at::zeros({s.B, s.T, s.H, s.K}, opts), dk = at::zeros({s.B, s.T, s.H, s.K}, opts);
  at::Tensor dv = at::zeros({s.B, s.T, s.H, s.V}, opts), dg = at::zeros({s.B, s.T, s.H, s.K}, opts);
  at::Tensor dbeta = at::zeros({s.B, s.T, s.H}, opts);
  AT_DISPATCH_FLOATING_TYPES(acc, "chunk_gated_delta_bwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      Chunk<T> ch(s.K, s.V);
      BackwardScratch<T> w(s.K, s.V);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        if (segments[n].len == 0) continue;  // dS₀ = dS_T, nothing else
        const Inputs<T> in{{qa.data_ptr<T>(), ka.data_ptr<T>(), va.data_ptr<T>(),
                            ga.data_ptr<T>(), s.H, s.K, s.V, h},
                           ba.data_ptr<T>()};
        backward_sequence<T>(in, segments[n], static_cast<T>(scale),
                             initial.data_ptr<T>() + item * s.K * s.V, doa.data_ptr<T>(),
                             dstate.data_ptr<T>() + item * s.K * s.V, dq.data_ptr<T>(),
                             dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<T>(),
                             dbeta.data_ptr<T>(), ch, w);
      }
    });
  });
  const at::ScalarType state_type = h0.has_value() && h0->defined() ? h0->scalar_type() : acc;
  return {dq.to(q.scalar_type()), dk.to(k.scalar_type()), dv.to(v.scalar_type()),
          dg.to(g.scalar_type()), dbeta.to(beta.scalar_type()), dstate.to(state_type)};
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CPU, m) {
  m.impl("chunk_gated_delta_fwd", &chunk_gated_delta_fwd_cpu);
  m.impl("chunk_gated_delta_bwd", &chunk_gated_delta_bwd_cpu);
}

}  // namespace horizonstream::cpu
