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
//   * the whole chunk as one GEMM when the factors fit, i.e. every |b − r| ≤ kMaxFactorExp,
//     with r = 0 or else r = the midpoint of each channel's range of b (weak and moderate
//     decay, up to ≈ 1.9 nats per token on average: the release's gates);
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
// A NaN input poisons its token's whole 64-token chunk (the triangular GEMMs multiply it by
// the zeros above the diagonal) and everything after it, never other heads or sequences.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#if defined(__SSE__) || defined(__x86_64__)
#include <xmmintrin.h>
#define HS_GD_HAVE_MXCSR 1
#endif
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

// Elementwise loops of the chunk kernels. The extension is built for baseline x86-64, so
// the fp32 versions are compiled for AVX-512 / AVX2 as well and picked at load time (GCC
// target_clones), like vec_math.cpp; the fp64 versions (tests, gradcheck) stay plain.
#define HS_GD_LOOPS(T, MV)                                                                   \
  MV void vmul(const T* a, const T* b, T* y, int64_t n) {                                   \
    for (int64_t i = 0; i < n; ++i) y[i] = a[i] * b[i];                                     \
  }                                                                                         \
  MV void vscale(const T* a, T s, T* y, int64_t n) {                                        \
    for (int64_t i = 0; i < n; ++i) y[i] = s * a[i];                                        \
  }                                                                                         \
  MV void vrecip(const T* a, T* y, int64_t n) {                                             \
    for (int64_t i = 0; i < n; ++i) y[i] = T(1) / a[i];                                     \
  }                                                                                         \
  /* acc += a ⊙ b */                                                                        \
  MV void vfma(const T* a, const T* b, T* acc, int64_t n) {                                 \
    for (int64_t i = 0; i < n; ++i) acc[i] += a[i] * b[i];                                  \
  }                                                                                         \
  /* b = prev + max(g, floor) in fp64 (prev null: 0); a NaN gate stays NaN */               \
  MV void gate_accumulate(const T* g, const double* prev, double* b, int64_t n,             \
                          double floor) {                                                   \
    if (prev) {                                                                             \
      for (int64_t i = 0; i < n; ++i) b[i] = prev[i] + (g[i] < floor ? floor : double(g[i])); \
    } else {                                                                                \
      for (int64_t i = 0; i < n; ++i) b[i] = g[i] < floor ? floor : double(g[i]);           \
    }                                                                                       \
  }                                                                                         \
  /* c_j = Σ_k x_k Y_jk D_jk for j < nj (Y, D: nj rows of K) */                           \
  MV void pair_row(const T* x, const T* Y, const T* D, int64_t nj, int64_t K, T* c) {        \
    for (int64_t j = 0; j < nj; ++j) {                                                      \
      T acc = T(0);                                                                         \
      for (int64_t k = 0; k < K; ++k) acc += x[k] * Y[j * K + k] * D[j * K + k];            \
      c[j] = acc;                                                                           \
    }                                                                                       \
  }                                                                                         \
  /* its adjoint: dx += Σ_j w_j D_j ⊙ Y_j,  dY_j += w_j D_j ⊙ x */                         \
  MV void pair_row_adjoint(const T* w, const T* D, const T* x, const T* Y, T* dx, T* dY,     \
                           int64_t nj, int64_t K) {                                         \
    for (int64_t j = 0; j < nj; ++j) {                                                      \
      if (w[j] == T(0)) continue;                                                           \
      for (int64_t k = 0; k < K; ++k) {                                                     \
        const T wd = w[j] * D[j * K + k];                                                   \
        dx[k] += wd * Y[j * K + k];                                                         \
        dY[j * K + k] += wd * x[k];                                                         \
      }                                                                                     \
    }                                                                                       \
  }                                                                                         \
  MV T vdot(const T* a, const T* b, int64_t n) {                                            \
    T acc = T(0);                                                                           \
    for (int64_t i = 0; i < n; ++i) acc += a[i] * b[i];                                     \
    return acc;                                                                             \
  }                                                                                         \
  /* Σ a ⊙ b accumulated in fp64 */                                                         \
  MV double vdot_wide(const T* a, const T* b, int64_t n) {                                  \
    double acc = 0.0;                                                                       \
    for (int64_t i = 0; i < n; ++i) acc += double(a[i]) * double(b[i]);                     \
    return acc;                                                                             \
  }                                                                                         \
  /* One token's outputs of the chunk backward (see backward_sequence): dq, dk, and the     \
     running reverse sum db (fp64) of the b-gradient, also stored in suffix. */             \
  MV void grad_row(const T* qs, const T* k, const T* dqs, const T* dkl, const T* dkr,       \
                   const T* fdec, const T* dkdec, T adiag, T scale, T* dq, T* dk, double* db, \
                   double* suffix, int64_t K) {                                             \
    for (int64_t c = 0; c < K; ++c) {                                                       \
      db[c] += double(qs[c] * dqs[c]) + double(k[c] * (dkl[c] - dkr[c]));                   \
      suffix[c] = db[c];                                                                    \
      dq[c] = scale * (dqs[c] + adiag * k[c]);                                              \
      dk[c] = dkl[c] + dkr[c] + fdec[c] * dkdec[c] + adiag * qs[c];                         \
    }                                                                                       \
  }                                                                                         \
  /* dg = suffix + prefix;  prefix += kdec ⊙ dkdec (fp64) */                                \
  MV void prefix_row(const double* suffix, const T* kdec, const T* dkdec, double* prefix,   \
                     T* dg, int64_t K) {                                                    \
    for (int64_t c = 0; c < K; ++c) {                                                       \
      dg[c] = static_cast<T>(suffix[c] + prefix[c]);                                        \
      prefix[c] += double(kdec[c]) * double(dkdec[c]);                                      \
    }                                                                                       \
  }                                                                                         \
  /* Rows [s0, s1) of Tinv = (I + diag(β) M)⁻¹ restricted to its diagonal block (the rest of  \
     those rows zeroed), by forward substitution: row i = e_i − Σ_{s0≤m<i} β_i M_im (row m). */ \
  MV void diag_block_inverse(const T* M, const T* beta, int64_t L, int64_t s0, int64_t s1,     \
                             T* Tinv) {                                                      \
    for (int64_t i = s0; i < s1; ++i) {                                                     \
      T* row = Tinv + i * L;                                                                \
      for (int64_t j = 0; j < L; ++j) row[j] = T(0);                                        \
      row[i] = T(1);                                                                        \
      for (int64_t m = s0; m < i; ++m) {                                                    \
        const T a = beta[i] * M[i * L + m];                                                 \
        const T* tm = Tinv + m * L;                                                         \
        for (int64_t j = s0; j <= m; ++j) row[j] -= a * tm[j];                              \
      }                                                                                     \
    }                                                                                       \
  }
HS_GD_LOOPS(float, HS_GD_MULTIVERSION)
HS_GD_LOOPS(double, )
#undef HS_GD_LOOPS

// Tinv (L×L, stride L) = P⁻¹ for the unit lower-triangular P = I + diag(β) M (M strictly
// lower). Blocked by 16 rows: the diagonal blocks by substitution, then block row I from
// P_II T_I,<s0 + P_I,<s0 T_<s0 = 0, i.e. T_I,<s0 = −T_II (diag(β) M)_I,<s0 T_<s0, as two
// GEMMs. `scratch` holds 2·16·L entries.
template <typename T>
void unit_lower_inverse(const T* M, const T* beta, int64_t L, T* Tinv, T* scratch) {
  for (int64_t s0 = 0; s0 < L; s0 += kBlock) {
    const int64_t s1 = std::min(s0 + kBlock, L), rows = s1 - s0;
    diag_block_inverse(M, beta, L, s0, s1, Tinv);
    if (s0 == 0) continue;
    T* N = scratch;              // rows × s0: β_i M_i,<s0
    T* Z = scratch + kBlock * L;  // rows × s0: N T_<s0
    for (int64_t i = 0; i < rows; ++i) vscale(M + (s0 + i) * L, beta[s0 + i], N + i * s0, s0);
    gemm<T>(false, false, rows, s0, s0, T(1), N, s0, Tinv, L, T(0), Z, s0);
    gemm<T>(false, false, rows, s0, rows, T(-1), Tinv + s0 * L + s0, L, Z, s0, T(0),
            Tinv + s0 * L, L);
  }
}

// y = ±(x − r) over `rows` rows of K (r null: 0), in fp64.
HS_GD_MULTIVERSION void diff_rows(const double* x, const double* r, double* y, int64_t rows,
                                  int64_t K, bool negate) {
  const double sign = negate ? -1.0 : 1.0;
  for (int64_t i = 0; i < rows; ++i)
    for (int64_t c = 0; c < K; ++c) y[i * K + c] = sign * (x[i * K + c] - (r ? r[c] : 0.0));
}

// max over rows × K of sign·(x − r) (r null: 0, the result at least 0), +inf if one is NaN.
HS_GD_MULTIVERSION double max_signed_diff(const double* x, const double* r, int64_t rows,
                                          int64_t K, double sign) {
  double m = 0.0;
  int nan = 0;
  for (int64_t i = 0; i < rows; ++i) {
#pragma omp simd reduction(max : m) reduction(| : nan)
    for (int64_t c = 0; c < K; ++c) {
      const double d = sign * (x[i * K + c] - (r ? r[c] : 0.0));
      m = d > m ? d : m;
      nan |= (d != d);
    }
  }
  return nan ? std::numeric_limits<double>::infinity() : m;
}

// lo_c / hi_c = min / max over the rows of column c (rows × K, row-major).
HS_GD_MULTIVERSION void column_range(const double* x, int64_t rows, int64_t K, double* lo,
                                     double* hi) {
  for (int64_t c = 0; c < K; ++c) lo[c] = hi[c] = x[c];
  for (int64_t i = 1; i < rows; ++i)
    for (int64_t c = 0; c < K; ++c) {
      const double v = x[i * K + c];
      lo[c] = v < lo[c] ? v : lo[c];
      hi[c] = v > hi[c] ? v : hi[c];
    }
}

// max |x| over n entries, +inf if one is NaN.
HS_GD_MULTIVERSION double max_abs_or_inf(const double* x, int64_t n) {
  double m = 0.0;
  int nan = 0;
#pragma omp simd reduction(max : m) reduction(| : nan)
  for (int64_t i = 0; i < n; ++i) {
    const double a = x[i] < 0 ? -x[i] : x[i];
    m = a > m ? a : m;
    nan |= (a != a);
  }
  return nan ? std::numeric_limits<double>::infinity() : m;
}

// Flush-to-zero / denormals-are-zero on the calling thread for its lifetime (x86; no-op
// elsewhere). Under strong decay the chunk form is full of exp(b) factors and products
// between 1e-38 and 1e-45, fp32's subnormal range, and x86 handles every subnormal operand
// or result in a microcode assist: measured 10x slower GEMMs at gates ≈ −4 per token.
// Flushing changes values below FLT_MIN ≈ 1.2e-38 to 0: far below the rounding of any
// O(1) term they are summed with. (fp64 subnormals, < 2e-308, do not occur in practice.)
class FlushDenormalsGuard {
 public:
  FlushDenormalsGuard() {
#ifdef HS_GD_HAVE_MXCSR
    previous_ = _mm_getcsr();
    _mm_setcsr(previous_ | 0x8040u);  // FTZ (bit 15) | DAZ (bit 6)
#endif
  }
  ~FlushDenormalsGuard() {
#ifdef HS_GD_HAVE_MXCSR
    _mm_setcsr(previous_);
#endif
  }
  FlushDenormalsGuard(const FlushDenormalsGuard&) = delete;
  FlushDenormalsGuard& operator=(const FlushDenormalsGuard&) = delete;

 private:
  unsigned previous_ = 0;
};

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

// Row-major L×K / L×L work arrays of one chunk (one per thread).
template <typename T>
struct Chunk {
  int64_t K, V, L = 0;
  // inputs of the chunk
  std::vector<T> qs, k, beta;  // scale·q, k (L×K); β (L)
  std::vector<double> b;       // L×K cumulative log-gate from the chunk start
  // elementwise gate factors: e^b; [k ⊙ e^b ; qs ⊙ e^b] stacked (2L×K, see ke()/qe());
  // e^{b_L − b}; k ⊙ e^{b_L − b}
  std::vector<T> e, xe, fdec, kdec;
  // decay plan of the pair products (file comment)
  bool whole = false;  // one block for the whole chunk, around the per-channel reference r
  const T* wrow = nullptr;  // whole: row factors exp(b − r) (e itself when r = 0, else frow)
  const T* wx = nullptr;    // whole: [k ⊙ wrow; qs ⊙ wrow] (2L×K; xe itself when r = 0, else xf)
  std::vector<T> xf, kinv;  // whole: see wx; k ⊙ exp(r − b)
  std::vector<double> ref, lo, hi;  // whole: r per channel, and b's range per channel
  std::vector<Block> blocks;
  std::vector<T> frow;   // L×K: exp(b_i − r) of the row's block (row-block plan)
  std::vector<T> fcol;   // per block, gemm_cols()×K: exp(r − b_j) (whole chunk: e^{−b})
  std::vector<T> dpair;  // per kGemmOffDiag block, 136×K: exp(b_i − b_j), s0 ≤ j ≤ i < s1
  // scratch
  std::vector<T> xt, yt, tmp, pair;
  std::vector<double> arg;  // exponents of one exp_of_fp64 call

  Chunk(int64_t K_, int64_t V_)
      : K(K_), V(V_), qs(kChunk * K_), k(kChunk * K_), beta(kChunk), b(kChunk * K_),
        e(kChunk * K_), xe(2 * kChunk * K_), fdec(kChunk * K_), kdec(kChunk * K_),
        xf(2 * kChunk * K_), kinv(kChunk * K_), ref(K_), lo(K_), hi(K_), frow(kChunk * K_), fcol((16 + 32 + 48 + 64) * K_),
        dpair((kChunk / kBlock) * (kBlock * (kBlock + 1) / 2) * K_), xt(kChunk * K_),
        yt(kChunk * K_), tmp(std::max(2 * kChunk * K_, 2 * kBlock * kChunk)), pair(kChunk * K_),
        arg(kBlock * (kBlock + 1) / 2 * K_) {
    blocks.reserve(kChunk / kBlock);
  }

  T* ke() { return xe.data(); }
  T* qe() { return xe.data() + L * K; }  // right below ke's L rows: [ke; qe] is one 2L×K matrix
  const T* chunk_decay() const { return &e[(L - 1) * K]; }

  // Reads tokens [t0, t0 + L) of one head and derives the gate factors and the plan.
  void load(const HeadView<T>& hv, const T* beta_all, int64_t t0, int64_t L_, T scale) {
    L = L_;
    for (int64_t i = 0; i < L; ++i) {
      vscale(hv.q_row(t0 + i), scale, &qs[i * K], K);
      std::copy(hv.k_row(t0 + i), hv.k_row(t0 + i) + K, &k[i * K]);
      gate_accumulate(hv.g_row(t0 + i), i > 0 ? &b[(i - 1) * K] : nullptr, &b[i * K], K,
                      kGateFloor<T>);
      beta[i] = beta_all[(t0 + i) * hv.H + hv.head];
    }
    const int64_t n = L * K;
    exp_of_fp64(b.data(), e.data(), n);
    vmul(k.data(), e.data(), ke(), n);
    vmul(qs.data(), e.data(), qe(), n);
    make_plan();
    if (whole) {  // e^{b_L − b} = exp(b_L − r) exp(r − b), both factors normal
      const T* rL = wrow + (L - 1) * K;
      for (int64_t i = 0; i < L; ++i) vmul(&fcol[i * K], rL, &fdec[i * K], K);
    } else {
      diff_rows(b.data(), &b[(L - 1) * K], arg.data(), L, K, true);  // b_L − b
      exp_of_fp64(arg.data(), fdec.data(), n);
    }
    vmul(k.data(), fdec.data(), kdec.data(), n);
  }

  void make_plan() {
    blocks.clear();
    const int64_t n = L * K;
    // Whole chunk: row factors exp(b − r), column factors exp(r − b) = their reciprocals
    // (kept in fcol), with r = 0 when every |b| ≤ 60 (the row factors are then e, already
    // in ke and qe), else r = the midpoint of each channel's range of b, which admits twice
    // the decay (a channel's b may span 120 nats, ≈ 1.9 per token) before row blocks.
    const double max_abs = max_abs_or_inf(b.data(), n);
    whole = false;
    if (max_abs <= kMaxFactorExp) {
      whole = true;
      wrow = e.data();
      wx = xe.data();
    } else if (max_abs < std::numeric_limits<double>::infinity()) {  // no NaN
      column_range(b.data(), L, K, lo.data(), hi.data());
      double worst = 0.0;
      for (int64_t c = 0; c < K; ++c) {
        ref[c] = 0.5 * (lo[c] + hi[c]);
        worst = std::max(worst, 0.5 * (hi[c] - lo[c]));
      }
      if (worst <= kMaxFactorExp) {
        whole = true;
        diff_rows(b.data(), ref.data(), arg.data(), L, K, false);
        exp_of_fp64(arg.data(), frow.data(), n);
        vmul(k.data(), frow.data(), xf.data(), n);
        vmul(qs.data(), frow.data(), xf.data() + n, n);
        wrow = frow.data();
        wx = xf.data();
      }
    }
    if (whole) {
      vrecip(wrow, fcol.data(), n);
      vmul(k.data(), fcol.data(), kinv.data(), n);
      blocks.push_back({0, L, BlockMode::kGemm, 0, 0});
      return;
    }
    int64_t col_off = 0, pair_off = 0;
    for (int64_t s0 = 0; s0 < L; s0 += kBlock) {
      const int64_t s1 = std::min(s0 + kBlock, L);
      const double* r = s0 > 0 ? &b[(s0 - 1) * K] : nullptr;
      // worst factor exponents: the block's own rows (row factor b_i − r, and as columns
      // r − b_i), and the earlier columns (r − b_j, ≤ 0 for gates ≤ 0)
      const double up = max_signed_diff(&b[s0 * K], r, s1 - s0, K, 1.0);
      const double down = max_signed_diff(&b[s0 * K], r, s1 - s0, K, -1.0);
      const double diag_worst = std::max(up, down);
      const double off_worst = std::max(up, max_signed_diff(b.data(), r, s0, K, -1.0));
      BlockMode mode = BlockMode::kPairwise;
      if (off_worst <= kMaxFactorExp)
        mode = diag_worst <= kMaxFactorExp ? BlockMode::kGemm : BlockMode::kGemmOffDiag;
      Block blk{s0, s1, mode, col_off, pair_off};
      const int64_t ncols = blk.gemm_cols();
      if (ncols > 0) {
        diff_rows(&b[s0 * K], r, arg.data(), s1 - s0, K, false);
        exp_of_fp64(arg.data(), &frow[s0 * K], (s1 - s0) * K);
        diff_rows(b.data(), r, arg.data(), ncols, K, true);
        exp_of_fp64(arg.data(), &fcol[col_off], ncols * K);
        col_off += ncols * K;
      }
      if (mode == BlockMode::kGemmOffDiag) {
        // exp(b_i − b_j) = Π_{j<s≤i} e^{g_s}: one exp per token and channel, then products
        // down each row (the rounding of that product is the token recurrence's own).
        T* eg = pair.data();  // rows s0+1..s1−1: e^{g} = exp(b_s − b_{s−1})
        for (int64_t t = s0 + 1; t < s1; ++t)
          for (int64_t c = 0; c < K; ++c) arg[(t - s0 - 1) * K + c] = b[t * K + c] - b[(t - 1) * K + c];
        exp_of_fp64(arg.data(), eg, (s1 - s0 - 1) * K);
        T* dp = &dpair[pair_off];
        for (int64_t i = s0; i < s1; ++i) {
          T* row = dp + pair_index(s0, i) * K;  // entries j = s0..i
          std::fill(row + (i - s0) * K, row + (i - s0 + 1) * K, T(1));
          for (int64_t j = i - 1; j >= s0; --j)
            vmul(row + (j + 1 - s0) * K, eg + (j - s0) * K, row + (j - s0) * K, K);
        }
        pair_off += pair_index(s0, s1) * K;
      }
      blocks.push_back(blk);
    }
  }

  // Offset (in pairs) of row i's first entry (j = s0) in a diagonal block's pair table.
  static int64_t pair_index(int64_t s0, int64_t i) { return (i - s0) * (i - s0 + 1) / 2; }

  // exp(b_i − b_j) for j = 0..i into `pair` (rows j), for a kPairwise block.
  void pair_exps(int64_t i) {
    for (int64_t j = 0; j <= i; ++j)
      for (int64_t c = 0; c < K; ++c) arg[j * K + c] = b[i * K + c] - b[j * K + c];
    exp_of_fp64(arg.data(), pair.data(), (i + 1) * K);
  }

  // Row-block plan: xt = X[s0:s1] ⊙ frow and yt = Y[0:ncols] ⊙ fcol for `blk`'s GEMM.
  void factor_operands(const Block& blk, const T* X, const T* Y) {
    vmul(X + blk.s0 * K, &frow[blk.s0 * K], xt.data(), (blk.s1 - blk.s0) * K);
    vmul(Y, &fcol[blk.col_off], yt.data(), blk.gemm_cols() * K);
  }

  // Zeroes the entries of C (stride L) above the diagonal of rows [s0, s1) (on it too
  // when strict), up to column s1.
  void mask_upper(T* C, int64_t s0, int64_t s1, bool strict) {
    for (int64_t i = s0; i < s1; ++i)
      for (int64_t j = strict ? i : i + 1; j < s1; ++j) C[i * L + j] = T(0);
  }

  // Row-block plan: C = Σ_c X_ic Y_jc exp(b_ic − b_jc) for j ≤ i (j < i when strict), zero
  // elsewhere; X, Y are L×K, C is L×L.
  void pair_product_blocks(const T* X, const T* Y, bool strict, T* C) {
    std::fill(C, C + L * L, T(0));
    const int64_t d = strict ? 0 : 1;  // columns j < i + d
    for (const Block& blk : blocks) {
      const int64_t s0 = blk.s0, s1 = blk.s1, ncols = blk.gemm_cols();
      if (ncols > 0) {
        factor_operands(blk, X, Y);
        gemm<T>(false, true, s1 - s0, ncols, K, T(1), xt.data(), K, yt.data(), K, T(0),
                C + s0 * L, L);
        if (blk.mode == BlockMode::kGemm) mask_upper(C, s0, s1, strict);
      }
      if (blk.mode == BlockMode::kGemmOffDiag) {
        const T* dp = &dpair[blk.pair_off];
        for (int64_t i = s0; i < s1; ++i)
          pair_row(X + i * K, Y + s0 * K, dp + pair_index(s0, i) * K, i + d - s0, K,
                   C + i * L + s0);
      } else if (blk.mode == BlockMode::kPairwise) {
        for (int64_t i = s0; i < s1; ++i) {
          pair_exps(i);
          pair_row(X + i * K, Y, pair.data(), i + d, K, C + i * L);
        }
      }
    }
  }

  // Row-block plan, adjoint of pair_product_blocks: with dC zero outside the product's
  // triangle, dX_i += Σ_j dC_ij Y_j ⊙ exp(b_i − b_j), dY_j += Σ_i dC_ij X_i ⊙ exp(b_i − b_j).
  void pair_adjoint_blocks(const T* X, const T* Y, const T* dC, T* dX, T* dY) {
    for (const Block& blk : blocks) {
      const int64_t s0 = blk.s0, s1 = blk.s1, rows = s1 - s0, ncols = blk.gemm_cols();
      if (ncols > 0) {
        factor_operands(blk, X, Y);
        gemm<T>(false, false, rows, K, ncols, T(1), dC + s0 * L, L, yt.data(), K, T(0),
                tmp.data(), K);
        vfma(tmp.data(), &frow[s0 * K], dX + s0 * K, rows * K);
        gemm<T>(true, false, ncols, K, rows, T(1), dC + s0 * L, L, xt.data(), K, T(0),
                tmp.data(), K);
        vfma(tmp.data(), &fcol[blk.col_off], dY, ncols * K);
      }
      if (blk.mode == BlockMode::kGemmOffDiag) {
        const T* dp = &dpair[blk.pair_off];
        for (int64_t i = s0; i < s1; ++i)
          pair_row_adjoint(dC + i * L + s0, dp + pair_index(s0, i) * K, X + i * K, Y + s0 * K,
                           dX + i * K, dY + s0 * K, i + 1 - s0, K);
      } else if (blk.mode == BlockMode::kPairwise) {
        for (int64_t i = s0; i < s1; ++i) {
          pair_exps(i);
          pair_row_adjoint(dC + i * L, pair.data(), X + i * K, Y, dX + i * K, dY, i + 1, K);
        }
      }
    }
  }

  // M (strictly lower, k with k) and/or A (lower with the diagonal, scale·q with k); either
  // may be null. With a whole-chunk plan and A == M + L·L both come from one GEMM,
  // [ke; qe] · kinvᵀ.
  void pair_products(T* M, T* A) {
    if (whole) {
      if (M && A == M + L * L) {
        gemm<T>(false, true, 2 * L, L, K, T(1), wx, K, kinv.data(), K, T(0), M, L);
      } else {
        if (M) gemm<T>(false, true, L, L, K, T(1), wx, K, kinv.data(), K, T(0), M, L);
        if (A) gemm<T>(false, true, L, L, K, T(1), wx + L * K, K, kinv.data(), K, T(0), A, L);
      }
      if (M) mask_upper(M, 0, L, true);
      if (A) mask_upper(A, 0, L, false);
      return;
    }
    if (M) pair_product_blocks(k.data(), k.data(), true, M);
    if (A) pair_product_blocks(qs.data(), k.data(), false, A);
  }

  // Adjoints of both pair products, dM and dA stacked (dA = dM + L·L, each zero outside its
  // triangle): dkl += row share of dM, dqs += row share of dA, dkr += both column shares.
  void pair_adjoints(const T* dMA, T* dkl, T* dqs, T* dkr) {
    const T* dA = dMA + L * L;
    if (whole) {
      // rows: ([dM; dA] kinv) ⊙ exp(b − r);  columns: ([dM; dA]ᵀ wx) ⊙ exp(r − b)
      gemm<T>(false, false, 2 * L, K, L, T(1), dMA, L, kinv.data(), K, T(0), tmp.data(), K);
      vfma(tmp.data(), wrow, dkl, L * K);
      vfma(tmp.data() + L * K, wrow, dqs, L * K);
      gemm<T>(true, false, L, K, 2 * L, T(1), dMA, L, wx, K, T(0), tmp.data(), K);
      vfma(tmp.data(), fcol.data(), dkr, L * K);
      return;
    }
    pair_adjoint_blocks(k.data(), k.data(), dMA, dkl, dkr);
    pair_adjoint_blocks(qs.data(), k.data(), dA, dqs, dkr);
  }
};

// Where one chunk's forward puts the quantities the backward reuses.
template <typename T>
struct ChunkOut {
  T* M;     // L×L (stride L)
  T* Tinv;  // L×L
  T* VW;    // L×V: V − W
  T* U;     // L×V
};

// One chunk forward: fills `out`, writes the L output rows (if o_base: row i of the chunk
// at o_base + i·o_stride) and advances S. A must directly follow out.M (2·L·L) when
// o_base is given, so that M and A come from one GEMM.
template <typename T>
void chunk_forward(Chunk<T>& ch, const HeadView<T>& hv, int64_t t0, T* S, ChunkOut<T> out,
                   T* A, T* R, T* o_base, int64_t o_stride) {
  const int64_t L = ch.L, K = ch.K, V = ch.V;
  ch.pair_products(out.M, o_base ? A : nullptr);
  unit_lower_inverse(out.M, ch.beta.data(), L, out.Tinv, ch.tmp.data());
  // VW = V − (K ⊙ e^b) S₀;  R = diag(β) VW;  U = P⁻¹ R
  for (int64_t i = 0; i < L; ++i) std::copy(hv.v_row(t0 + i), hv.v_row(t0 + i) + V, out.VW + i * V);
  gemm<T>(false, false, L, V, K, T(-1), ch.ke(), K, S, V, T(1), out.VW, V);
  for (int64_t i = 0; i < L; ++i) vscale(out.VW + i * V, ch.beta[i], R + i * V, V);
  gemm<T>(false, false, L, V, L, T(1), out.Tinv, L, R, V, T(0), out.U, V);
  if (o_base) {
    // O = qe S₀ + A U, written straight into the strided output rows
    gemm<T>(false, false, L, V, K, T(1), ch.qe(), K, S, V, T(0), o_base, o_stride);
    gemm<T>(false, false, L, V, L, T(1), A, L, out.U, V, T(1), o_base, o_stride);
  }
  const T* decay = ch.chunk_decay();
  for (int64_t r = 0; r < K; ++r) vscale(S + r * V, decay[r], S + r * V, V);
  gemm<T>(true, false, K, V, L, T(1), ch.kdec.data(), K, out.U, V, T(1), S, V);
}

// Forward of one (sequence, head): S holds the initial state on entry, the final on exit.
template <typename T>
void forward_sequence(const DeltaView<T>& in, const Segment& seg, T scale, T* S, T* o, Chunk<T>& ch) {
  const int64_t V = in.hv.V, H = in.hv.H;
  std::vector<T> MA(2 * kChunk * kChunk), Tinv(kChunk * kChunk), VW(kChunk * V), U(kChunk * V);
  std::vector<T> R(kChunk * V);
  for (int64_t t0 = 0; t0 < seg.len; t0 += kChunk) {
    const int64_t L = std::min(kChunk, seg.len - t0), t = seg.bos + t0;
    ch.load(in.hv, in.beta, t, L, scale);
    chunk_forward<T>(ch, in.hv, t, S, {MA.data(), Tinv.data(), VW.data(), U.data()},
                     MA.data() + L * L, R.data(), o + (t * H + in.hv.head) * V, H * V);
  }
}

// Per-thread buffers of the backward (the caches are resized per sequence).
template <typename T>
struct BackwardScratch {
  std::vector<T> states, Ms, Tinvs, VWs, Us;  // per-chunk caches of the forward pass
  std::vector<T> A, dMA, dAdiag, R, dO, dU, dR, dqe, dke, dkdec, dqs, dkl, dkr;
  std::vector<double> db, dg_suffix;
  BackwardScratch(int64_t K, int64_t V)
      : A(kChunk * kChunk), dMA(2 * kChunk * kChunk), dAdiag(kChunk), R(kChunk * V),
        dO(kChunk * V), dU(kChunk * V), dR(kChunk * V), dqe(kChunk * K), dke(kChunk * K),
        dkdec(kChunk * K), dqs(kChunk * K), dkl(kChunk * K), dkr(kChunk * K), db(K),
        dg_suffix(kChunk * K) {}
};

// Backward of one (sequence, head). dS holds dL/dS_T on entry and dL/dS_0 on exit.
template <typename T>
void backward_sequence(const DeltaView<T>& in, const Segment& seg, T scale, const T* S0,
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
    chunk_forward<T>(ch, hv, seg.bos + t0, S,
                     {&w.Ms[c * LL], &w.Tinvs[c * LL], &w.VWs[c * kChunk * V],
                      &w.Us[c * kChunk * V]},
                     nullptr, w.R.data(), nullptr, 0);
  }
  // Pass 2: chunks in reverse.
  for (int64_t c = n_chunks - 1; c >= 0; --c) {
    const int64_t t0 = c * kChunk, L = std::min(kChunk, seg.len - t0), row0 = seg.bos + t0;
    ch.load(hv, in.beta, row0, L, scale);
    const T* Sin = &w.states[c * KV];
    const T* M = &w.Ms[c * LL];
    const T* Tinv = &w.Tinvs[c * LL];
    const T* VW = &w.VWs[c * kChunk * V];
    const T* U = &w.Us[c * kChunk * V];
    T* dM = w.dMA.data();
    T* dA = w.dMA.data() + L * L;
    for (int64_t i = 0; i < L; ++i) {
      const T* src = dout + ((row0 + i) * H + h) * V;
      std::copy(src, src + V, &w.dO[i * V]);
    }
    ch.pair_products(nullptr, w.A.data());
    // O = qe S₀ + A U  →  dU = Aᵀ dO (+ kdec dS_out from S_out), dA = dO Uᵀ (lower), dqe = dO S₀ᵀ
    gemm<T>(true, false, L, V, L, T(1), w.A.data(), L, w.dO.data(), V, T(0), w.dU.data(), V);
    gemm<T>(false, false, L, V, K, T(1), ch.kdec.data(), K, dS, V, T(1), w.dU.data(), V);
    gemm<T>(false, true, L, L, V, T(1), w.dO.data(), V, U, V, T(0), dA, L);
    // The diagonal pair (i, i) carries exp(0): it adds dA_ii k_i to dq_i and dA_ii q_i to dk_i
    // but nothing to db_i. Taken out of the factorised adjoint, where its row and column
    // shares would cancel in db only up to the factors' rounding (visible in dg under strong
    // decay, where the true db is small), and added to dq and dk exactly below.
    for (int64_t i = 0; i < L; ++i) w.dAdiag[i] = dA[i * L + i];
    ch.mask_upper(dA, 0, L, true);
    gemm<T>(false, true, L, K, V, T(1), w.dO.data(), V, Sin, V, T(0), w.dqe.data(), K);
    // S_out = diag(e^{b_L}) S₀ + kdecᵀ U  →  dkdec = U dS_outᵀ
    gemm<T>(false, true, L, K, V, T(1), U, V, dS, V, T(0), w.dkdec.data(), K);
    // U = P⁻¹ R  →  dR = P⁻ᵀ dU,  dP = −dR Uᵀ (only its strict lower part is a variable)
    gemm<T>(true, false, L, V, L, T(1), Tinv, L, w.dU.data(), V, T(0), w.dR.data(), V);
    gemm<T>(false, true, L, L, V, T(1), w.dR.data(), V, U, V, T(0), dM, L);
    for (int64_t i = 0; i < L; ++i) {
      // P_ij = β_i M_ij: dβ_i = −Σ_j M_ij G_ij, dM_ij = −β_i G_ij; R = β (V − W): dβ_i += dR·VW
      T* gi = dM + i * L;
      dbeta[(row0 + i) * H + h] = vdot(&w.dR[i * V], VW + i * V, V) - vdot(M + i * L, gi, i);
      vscale(gi, -ch.beta[i], gi, i);
      std::fill(gi + i, gi + L, T(0));
      // dv = β dR;  dW = −β dR (kept in dR)
      T* dv_row = dv + ((row0 + i) * H + h) * V;
      vscale(&w.dR[i * V], ch.beta[i], dv_row, V);
      vscale(&w.dR[i * V], -ch.beta[i], &w.dR[i * V], V);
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
    for (int64_t r = 0; r < K; ++r) w.db[r] = double(decay[r]) * vdot_wide(dS + r * V, Sin + r * V, V);
    // dS₀ = diag(e^{b_L}) dS_out + qeᵀ dO + keᵀ dW
    for (int64_t r = 0; r < K; ++r) vscale(dS + r * V, decay[r], dS + r * V, V);
    gemm<T>(true, false, K, V, L, T(1), ch.qe(), K, w.dO.data(), V, T(1), dS, V);
    gemm<T>(true, false, K, V, L, T(1), ch.ke(), K, w.dR.data(), V, T(1), dS, V);
    // gradients of scale·q and of k split by the sign of b they carry (file comment)
    vmul(ch.e.data(), w.dqe.data(), w.dqs.data(), L * K);
    vmul(ch.e.data(), w.dke.data(), w.dkl.data(), L * K);
    std::fill(w.dkr.begin(), w.dkr.begin() + L * K, T(0));
    ch.pair_adjoints(w.dMA.data(), w.dkl.data(), w.dqs.data(), w.dkr.data());
    // dq, dk; db_i = qs ⊙ dqs + k ⊙ (dk_row − dk_col), summed in reverse into dg, plus the
    // kdec prefix (above); the diagonal pair and the kdec share enter dq and dk only
    for (int64_t i = L - 1; i >= 0; --i) {
      const int64_t row = (row0 + i) * H + h, x = i * K;
      grad_row(&ch.qs[x], &ch.k[x], &w.dqs[x], &w.dkl[x], &w.dkr[x], &ch.fdec[x], &w.dkdec[x],
               w.dAdiag[i], scale, dq + row * K, dk + row * K, w.db.data(), &w.dg_suffix[x], K);
    }
    std::fill(w.db.begin(), w.db.end(), 0.0);  // now the prefix Σ_{j<t} kdec_j ⊙ dkdec_j
    for (int64_t i = 0; i < L; ++i) {
      const int64_t row = (row0 + i) * H + h, x = i * K;
      prefix_row(&w.dg_suffix[x], &ch.kdec[x], &w.dkdec[x], w.db.data(), dg + row * K, K);
    }
  }
}

std::tuple<at::Tensor, at::Tensor> chunk_gated_delta_fwd_cpu(
    const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& g,
    const at::Tensor& beta, double scale, const std::optional<at::Tensor>& h0,
    const std::optional<at::Tensor>& cu) {
  const DeltaInputs inputs = delta_inputs("chunk_gated_delta_fwd", q, k, v, g, beta, cu);
  const GlaShapes& s = inputs.s;
  const at::ScalarType acc = inputs.acc;
  const int64_t N = inputs.N;
  at::Tensor state = state_or_zeros(h0, N, s, acc, "initial_state");
  at::Tensor o = at::empty({s.B, s.T, s.H, s.V}, q.options().dtype(acc));
  AT_DISPATCH_FLOATING_TYPES(acc, "chunk_gated_delta_fwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      FlushDenormalsGuard flush_denormals;
      Chunk<T> ch(s.K, s.V);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        const DeltaView<T> in = inputs.head<T>(h);
        forward_sequence<T>(in, inputs.segments[n], static_cast<T>(scale),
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
  const DeltaInputs inputs = delta_inputs("chunk_gated_delta_bwd", q, k, v, g, beta, cu, &dout);
  const GlaShapes& s = inputs.s;
  const at::ScalarType acc = inputs.acc;
  const int64_t N = inputs.N;
  const DeltaGrads d = delta_grads(inputs, h0, dht);
  const at::Tensor &initial = d.initial, &dstate = d.dstate;
  const at::Tensor &dq = d.dq, &dk = d.dk, &dv = d.dv, &dg = d.dg, &dbeta = d.dbeta;
  AT_DISPATCH_FLOATING_TYPES(acc, "chunk_gated_delta_bwd", [&] {
    using T = scalar_t;
    at::parallel_for(0, N * s.H, 1, [&](int64_t begin, int64_t end) {
      SequentialBlasGuard sequential_blas;
      FlushDenormalsGuard flush_denormals;
      Chunk<T> ch(s.K, s.V);
      BackwardScratch<T> w(s.K, s.V);
      for (int64_t item = begin; item < end; ++item) {
        const int64_t n = item / s.H, h = item % s.H;
        if (inputs.segments[n].len == 0) continue;  // dS₀ = dS_T, nothing else
        const DeltaView<T> in = inputs.head<T>(h);
        backward_sequence<T>(in, inputs.segments[n], static_cast<T>(scale),
                             initial.data_ptr<T>() + item * s.K * s.V, inputs.dout.data_ptr<T>(),
                             dstate.data_ptr<T>() + item * s.K * s.V, dq.data_ptr<T>(),
                             dk.data_ptr<T>(), dv.data_ptr<T>(), dg.data_ptr<T>(),
                             dbeta.data_ptr<T>(), ch, w);
      }
    });
  });
  return delta_grads_out(d, q, k, v, g, beta, h0, acc);
}

}  // namespace

TORCH_LIBRARY_IMPL(horizonstream, CPU, m) {
  m.impl("chunk_gated_delta_fwd", &chunk_gated_delta_fwd_cpu);
  m.impl("chunk_gated_delta_bwd", &chunk_gated_delta_bwd_cpu);
}

}  // namespace horizonstream::cpu
