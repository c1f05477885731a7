// C++ smoke test of the operator library built by CMake: calls chunk_gla_fwd through the
// dispatcher (as any libtorch user would) and compares it with the recurrence written out.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>

#include <cstdio>
#include <tuple>

int main() {
  at::manual_seed(0);
  const int64_t B = 2, T = 100, H = 3, K = 8, V = 5;
  const auto opts = at::TensorOptions().dtype(at::kDouble);
  at::Tensor q = at::randn({B, T, H, K}, opts), k = at::randn({B, T, H, K}, opts);
  at::Tensor v = at::randn({B, T, H, V}, opts);
  at::Tensor g = at::log_sigmoid(at::randn({B, T, H, K}, opts));
  const double scale = 0.5;

  auto op = c10::Dispatcher::singleton()
                .findSchemaOrThrow("horizonstream::chunk_gla_fwd", "")
                .typed<std::tuple<at::Tensor, at::Tensor>(
                    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                    double, const std::optional<at::Tensor>&, const std::optional<at::Tensor>&)>();
  auto [o, ht] = op.call(q, k, v, g, scale, std::nullopt, std::nullopt);

  at::Tensor S = at::zeros({B, H, K, V}, opts);
  at::Tensor ref = at::empty({B, T, H, V}, opts);
  for (int64_t t = 0; t < T; ++t) {
    S = S * at::exp(g.select(1, t)).unsqueeze(-1) +
        k.select(1, t).unsqueeze(-1) * v.select(1, t).unsqueeze(-2);
    ref.select(1, t).copy_(scale * (q.select(1, t).unsqueeze(-1) * S).sum(-2));
  }
  const double err_o = ((o - ref).norm() / ref.norm()).item<double>();
  const double err_s = ((ht - S).norm() / S.norm()).item<double>();
  std::printf("chunk_gla_fwd vs recurrence: output %.3e, state %.3e\n", err_o, err_s);
  if (!(err_o < 1e-12 && err_s < 1e-12)) {
    std::printf("FAILED\n");
    return 1;
  }
  std::printf("OK\n");
  return 0;
}
