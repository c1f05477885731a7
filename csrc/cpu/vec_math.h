// Array versions of the elementwise math, compiled for several x86 ISA levels and chosen
// at load time (GCC target_clones), so the hot exp loops use AVX2/AVX-512 where the CPU
// has them while the extension itself is built for baseline x86-64.
#pragma once

#include <cstdint>

namespace horizonstream::cpu {

// y[i] = exp(x[i]) for i < n (fp32: exp_approx, ~2 ulp; fp64: std::exp). x may equal y.
void exp_array(const float* x, float* y, int64_t n);
void exp_array(const double* x, double* y, int64_t n);

// max(init, x[0..n)) (NaN-ignoring like std::max chains).
float max_array(const float* x, int64_t n, float init);
double max_array(const double* x, int64_t n, double init);

// x[i] = exp(x[i] − shift) for i < n, returning Σ x[i] afterwards: the softmax row pass.
float exp_shift_sum(float* x, int64_t n, float shift);
double exp_shift_sum(double* x, int64_t n, double shift);

}  // namespace horizonstream::cpu
