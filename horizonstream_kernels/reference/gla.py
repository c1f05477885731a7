"""Plain-PyTorch references for gated linear attention (kernels.md §1).

Both compute, per batch b and head h, with one log-space decay per key channel:

    S_t = diag(exp(g_t)) · S_{t-1} + k_t v_tᵀ        S ∈ R^{K×V}
    o_t = scale · S_tᵀ q_t

in fp32 (fp64 when any input is fp64), differentiable by autograd, on any device.
`naive_recurrent_gla` is the token loop itself; `chunk_gla_reference` is the chunked form
(exact pairwise decays inside a chunk, a state carried between chunks).
"""
from __future__ import annotations

from typing import Optional

import torch


def _compute_dtype(*tensors: Optional[torch.Tensor]) -> torch.dtype:
    if any(t is not None and t.dtype == torch.float64 for t in tensors):
        return torch.float64
    return torch.float32


def run_sequences(fn, tensors, scale, initial_state, cu_seqlens):
    """fn(*tensors, scale, initial_state) -> (o, final state) over a dense batch, or over each
    packed sequence of a varlen call (tensors sliced along T, states concatenated)."""
    if cu_seqlens is None:
        return fn(*tensors, scale, initial_state)
    bounds = [int(x) for x in cu_seqlens.tolist()]
    outs, states = [], []
    for n, (bos, eos) in enumerate(zip(bounds[:-1], bounds[1:])):
        h0 = None if initial_state is None else initial_state[n : n + 1]
        o, ht = fn(*(x[:, bos:eos] for x in tensors), scale, h0)
        outs.append(o)
        states.append(ht)
    return torch.cat(outs, dim=1), torch.cat(states, dim=0)


def _naive_dense(q, k, v, g, scale, initial_state):
    B, T, H, K = q.shape
    V = v.shape[-1]
    dt = _compute_dtype(q, initial_state)
    q, k, v, g = (x.to(dt) for x in (q, k, v, g))
    S = q.new_zeros(B, H, K, V) if initial_state is None else initial_state.to(dt)
    outs = []
    for t in range(T):
        S = S * g[:, t].exp().unsqueeze(-1) + k[:, t].unsqueeze(-1) * v[:, t].unsqueeze(-2)
        outs.append(scale * torch.einsum("bhk,bhkv->bhv", q[:, t], S))
    o = torch.stack(outs, dim=1) if outs else q.new_zeros(B, 0, H, V)
    return o, S


def naive_recurrent_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    cu_seqlens: Optional[torch.Tensor] = None,
):
    """The recurrence, one token at a time.

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; g: [B, T, H, K] log-space decay.
        scale: defaults to K ** -0.5.
        initial_state: [N, H, K, V] (N = B, or len(cu_seqlens) - 1).
        cu_seqlens: int [N + 1] offsets of packed sequences (B == 1).
    Returns:
        o [B, T, H, V] in v.dtype, and the final state [N, H, K, V] (fp32, or fp64 for
        fp64 inputs) if output_final_state else None.
    """
    if scale is None:
        scale = q.shape[-1] ** -0.5
    o, ht = run_sequences(_naive_dense, (q, k, v, g), scale, initial_state, cu_seqlens)
    return o.to(v.dtype), (ht if output_final_state else None)


def _chunk_dense(q, k, v, g, scale, initial_state, chunk_size: int):
    B, T, H, K = q.shape
    V = v.shape[-1]
    dt = _compute_dtype(q, initial_state)
    q, k, v, g = (x.to(dt) for x in (q, k, v, g))
    S = q.new_zeros(B, H, K, V) if initial_state is None else initial_state.to(dt)
    causal = torch.ones(chunk_size, chunk_size, dtype=torch.bool, device=q.device).tril()
    outs = []
    for t0 in range(0, T, chunk_size):
        qc, kc, vc, gc = (x[:, t0 : t0 + chunk_size] for x in (q, k, v, g))
        L = qc.shape[1]
        b = gc.cumsum(dim=1)  # [B, L, H, K] cumulative log-decay inside the chunk
        # exp(b_i - b_j) for j <= i, exactly; the masked entries are set to -inf before the
        # exp so that they can neither overflow nor leak gradient.
        diff = b.unsqueeze(2) - b.unsqueeze(1)  # [B, L_i, L_j, H, K]
        mask = causal[:L, :L].view(1, L, L, 1, 1)
        decay = torch.where(mask, diff, torch.full_like(diff, float("-inf"))).exp()
        A = torch.einsum("bihk,bjhk,bijhk->bhij", qc, kc, decay) * scale
        o_intra = torch.einsum("bhij,bjhv->bihv", A, vc)
        o_inter = torch.einsum("bihk,bhkv->bihv", qc * b.exp(), S) * scale
        outs.append(o_intra + o_inter)
        b_last = b[:, -1]  # [B, H, K]
        k_dec = kc * (b_last.unsqueeze(1) - b).exp()
        S = S * b_last.exp().unsqueeze(-1) + torch.einsum("bjhk,bjhv->bhkv", k_dec, vc)
    o = torch.cat(outs, dim=1) if outs else q.new_zeros(B, 0, H, V)
    return o, S


def chunk_gla_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    cu_seqlens: Optional[torch.Tensor] = None,
    chunk_size: int = 64,
):
    """The chunked form in plain PyTorch (same arguments and returns as naive_recurrent_gla).

    Inside a chunk of `chunk_size` tokens the output is a masked attention with the exact
    decay exp(b_i - b_j) of every pair (b = cumulative log-gate); between chunks the state
    is carried as in the recurrence. Python loops over chunks, not tokens.
    """
    if scale is None:
        scale = q.shape[-1] ** -0.5
    fn = lambda *a: _chunk_dense(*a, chunk_size)  # noqa: E731
    o, ht = run_sequences(fn, (q, k, v, g), scale, initial_state, cu_seqlens)
    return o.to(v.dtype), (ht if output_final_state else None)
