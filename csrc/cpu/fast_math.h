// Vectorisable elementwise math for the CPU kernels.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace horizonstream::cpu {

// exp(x) in fp32 to ~2 ulp, written without branches or libm calls so that GCC/Clang
// vectorise loops over it. Range reduction x = n·ln2 + r with ln2 split in two (Cody–Waite),
// |r| ≤ ln2/2, then a degree-6 Taylor polynomial (truncation error < 3e-8 relative). 2^n is
// applied as two factors 2^⌊n/2⌋ · 2^(n-⌊n/2⌋) so that n from -150 to 128 stays exact,
// denormal results included. Gives 0 below -104 and +inf above log(FLT_MAX), like expf;
// NaN in, NaN out. The gates make most exponents ≤ 0, where the range matters most.
inline float exp_approx(float x) {
  const float log_flt_max = 88.72283935546875f;
  const float lo_clamp = -104.0f;
  // Plain compares rather than fmin/fmax: those must honour NaN rules and stay libm calls.
  float xc = x < lo_clamp ? lo_clamp : x;
  xc = xc > log_flt_max ? log_flt_max : xc;
  // Round to nearest through the 1.5·2^23 trick: exact for |t| < 2^22, SSE2-vectorisable.
  const float t = xc * 1.44269504088896341f;
  const float n = (t + 12582912.0f) - 12582912.0f;
  float r = xc - n * 0.693145751953125f;
  r = r - n * 1.428606765330187045e-06f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  const int32_t ni = static_cast<int32_t>(n);
  const int32_t n_half = ni >> 1;
  const int32_t bits_a = (n_half + 127) << 23;
  const int32_t bits_b = (ni - n_half + 127) << 23;
  float scale_a, scale_b;
  std::memcpy(&scale_a, &bits_a, sizeof(float));
  std::memcpy(&scale_b, &bits_b, sizeof(float));
  float y = (p * scale_a) * scale_b;
  y = (x < lo_clamp) ? 0.0f : y;
  y = (x > log_flt_max) ? INFINITY : y;
  return (x != x) ? x : y;
}

inline double exp_approx(double x) { return std::exp(x); }

}  // namespace horizonstream::cpu
