// Kernel choices read from environment variables at every call, so that one process can time
// the variants side by side and the tests can run each path (HORIZONSTREAM_GLA_BF16,
// HORIZONSTREAM_LA_FWD128, HORIZONSTREAM_GD_STATE_COLS, …; the README lists them).
#pragma once

#include <c10/util/Exception.h>

#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <string>

namespace horizonstream::cuda {

// The index of the value of `var` in `values`; 0 (the default, listed first) when it is unset
// or empty. Any other value is an error that names the choices ("<op>: <var> must be a, b or
// c, got 'x'"), not a silent default.
inline int env_choice(const char* op, const char* var, std::initializer_list<const char*> values) {
  const char* v = std::getenv(var);
  if (v == nullptr || *v == '\0') return 0;
  int i = 0;
  for (const char* x : values) {
    if (std::strcmp(v, x) == 0) return i;
    ++i;
  }
  std::string list;
  i = 0;
  for (const char* x : values) {
    if (i > 0) list += i + 1 == static_cast<int>(values.size()) ? " or " : ", ";
    list += x;
    ++i;
  }
  TORCH_CHECK(false, op, ": ", var, " must be ", list, ", got '", v, "'");
}

}  // namespace horizonstream::cuda
