#include "cpu/vec_math.h"

#include <cmath>

#include "cpu/fast_math.h"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && defined(__linux__)
#define HS_MULTIVERSION __attribute__((target_clones("avx512f", "arch=haswell", "default")))
#else
#define HS_MULTIVERSION
#endif

namespace horizonstream::cpu {

HS_MULTIVERSION void exp_array(const float* x, float* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] = exp_approx(x[i]);
}

void exp_array(const double* x, double* y, int64_t n) {
  for (int64_t i = 0; i < n; ++i) y[i] = std::exp(x[i]);
}

}  // namespace horizonstream::cpu
