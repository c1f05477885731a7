// Small dense-matrix helpers for the CPU kernels: a row-major GEMM on top of the Fortran
// BLAS that torch links, and a loop fallback when no BLAS symbol is exported.
#pragma once

#include <algorithm>
#include <cstdint>

extern "C" {
// Provided by the MKL inside x86 torch wheels. Declared weak so the extension still loads
// against a torch that exports no BLAS; gemm() then uses its loop fallback.
void sgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k,
            const float* alpha, const float* a, const int* lda, const float* b, const int* ldb,
            const float* beta, float* c, const int* ldc) __attribute__((weak));
void dgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k,
            const double* alpha, const double* a, const int* lda, const double* b,
            const int* ldb, const double* beta, double* c, const int* ldc) __attribute__((weak));
}

namespace horizonstream::cpu {

// Process-wide switch, so that tests can exercise the fallback on a machine with BLAS.
inline bool& blas_enabled_flag() {
  static bool enabled = true;
  return enabled;
}

template <typename T>
inline void gemm_fallback(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t Kd, T alpha,
                          const T* A, int64_t lda, const T* B, int64_t ldb, T beta, T* C,
                          int64_t ldc) {
  for (int64_t i = 0; i < M; ++i) {
    T* c_row = C + i * ldc;
    if (beta == T(0)) {
      std::fill(c_row, c_row + N, T(0));
    } else if (beta != T(1)) {
      for (int64_t j = 0; j < N; ++j) c_row[j] *= beta;
    }
    for (int64_t p = 0; p < Kd; ++p) {
      const T a = alpha * (trans_a ? A[p * lda + i] : A[i * lda + p]);
      if (a == T(0)) continue;
      if (trans_b) {
        for (int64_t j = 0; j < N; ++j) c_row[j] += a * B[j * ldb + p];
      } else {
        const T* b_row = B + p * ldb;
        for (int64_t j = 0; j < N; ++j) c_row[j] += a * b_row[j];
      }
    }
  }
}

// Row-major C[M×N] = alpha · op(A) · op(B) + beta · C, with op(A) of size M×Kd and op(B) of
// size Kd×N; lda/ldb/ldc are the row strides of the stored (untransposed) matrices.
// A row-major matrix is the column-major storage of its transpose, so this is the
// column-major product Cᵀ = op(B)ᵀ · op(A)ᵀ handed to BLAS with the operands swapped.
template <typename T>
inline void gemm(bool trans_a, bool trans_b, int64_t M, int64_t N, int64_t Kd, T alpha,
                 const T* A, int64_t lda, const T* B, int64_t ldb, T beta, T* C, int64_t ldc) {
  if (M <= 0 || N <= 0) return;
  if (Kd <= 0) {
    gemm_fallback(trans_a, trans_b, M, N, Kd, alpha, A, lda, B, ldb, beta, C, ldc);
    return;
  }
  const char ta = trans_b ? 'T' : 'N';
  const char tb = trans_a ? 'T' : 'N';
  const int m = static_cast<int>(N), n = static_cast<int>(M), k = static_cast<int>(Kd);
  const int la = static_cast<int>(std::max<int64_t>(ldb, 1));
  const int lb = static_cast<int>(std::max<int64_t>(lda, 1));
  const int lc = static_cast<int>(std::max<int64_t>(ldc, 1));
  if constexpr (std::is_same_v<T, float>) {
    if (sgemm_ != nullptr && blas_enabled_flag()) {
      sgemm_(&ta, &tb, &m, &n, &k, &alpha, B, &la, A, &lb, &beta, C, &lc);
      return;
    }
  } else if constexpr (std::is_same_v<T, double>) {
    if (dgemm_ != nullptr && blas_enabled_flag()) {
      dgemm_(&ta, &tb, &m, &n, &k, &alpha, B, &la, A, &lb, &beta, C, &lc);
      return;
    }
  }
  gemm_fallback(trans_a, trans_b, M, N, Kd, alpha, A, lda, B, ldb, beta, C, ldc);
}

}  // namespace horizonstream::cpu

extern "C" {
// MKL's per-thread thread count (weak: absent without MKL). Returns the previous value.
// (In torch's MKL the lower-case name is the Fortran entry, which takes a pointer.)
int MKL_Set_Num_Threads_Local(int nt) __attribute__((weak));
}

namespace horizonstream::cpu {

// Inside at::parallel_for every worker already owns a core: a GEMM of 64×64 tiles that
// spawned its own OpenMP team would only spin (measured: ~30% of the time in libgomp).
// This guard makes BLAS sequential on the calling thread for its lifetime.
class SequentialBlasGuard {
 public:
  SequentialBlasGuard() {
    if (MKL_Set_Num_Threads_Local != nullptr) previous_ = MKL_Set_Num_Threads_Local(1);
  }
  ~SequentialBlasGuard() {
    // 0 restores the process-wide setting, which is what "previous" means for a thread
    // that had no local setting.
    if (MKL_Set_Num_Threads_Local != nullptr) MKL_Set_Num_Threads_Local(previous_);
  }
  SequentialBlasGuard(const SequentialBlasGuard&) = delete;
  SequentialBlasGuard& operator=(const SequentialBlasGuard&) = delete;

 private:
  int previous_ = 0;
};

}  // namespace horizonstream::cpu
