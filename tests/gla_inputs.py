"""Random inputs for the gated-linear-attention tests."""
import torch
import torch.nn.functional as F


def make_gate(shape, strength: float, dtype, device, generator, positive: float = 0.0):
    """Log-space decay: logsigmoid(x) * strength, so ~0 for tiny strength and strong decay
    (many nats per token) for large strength; `positive` shifts it above 0."""
    x = torch.randn(shape, generator=generator, dtype=torch.float64)
    g = F.logsigmoid(x) * strength + positive
    return g.to(dtype=dtype, device=device)


def make_inputs(B, T, H, K, V, *, strength=1.0, dtype=torch.float64, device="cpu", seed=0,
                with_state=False, n_states=None, positive=0.0):
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype=dtype, device=device)

    q, k, v = rnd(B, T, H, K), rnd(B, T, H, K), rnd(B, T, H, V)
    g = make_gate((B, T, H, K), strength, dtype, device, gen, positive)
    h0 = None
    if with_state:
        state_dtype = torch.float64 if dtype == torch.float64 else torch.float32
        h0 = torch.randn((n_states or B, H, K, V), generator=gen, dtype=torch.float64)
        h0 = h0.to(dtype=state_dtype, device=device)
    return q, k, v, g, h0


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))
