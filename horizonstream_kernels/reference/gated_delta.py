"""Plain-PyTorch references for the gated delta rule with channel-wise decay (kernels.md §2).

Per batch b and head h (the KDA form, HorizonStream's temporal layer):

    S'_t = diag(exp(g_t)) · S_{t-1}
    S_t  = S'_t + β_t · k_t (v_t − S'_tᵀ k_t)ᵀ
    o_t  = scale · S_tᵀ q_t

`naive_recurrent_gated_delta` is the token loop; `chunk_gated_delta_reference` the chunked
form: inside a chunk with state S₀ and cumulative gates b, the writes become pseudo-values
U solving the unit lower-triangular system

    (I + strict_lower(diag(β) · (K Kᵀ ⊙ exp(b_i − b_j)))) U = diag(β) (V − (K ⊙ e^b) S₀),

after which outputs and the state follow the gated-linear-attention chunk form with V → U.
Both compute in fp32 (fp64 for fp64 inputs), are differentiable by autograd (through q, k,
v, g, β, the initial state, A_log and dt_bias) and run on any device.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from .gla import _compute_dtype, run_sequences


def l2_normalize(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """x / sqrt(Σ x² + eps) over the last (head) dimension."""
    return x * torch.rsqrt((x * x).sum(-1, keepdim=True) + eps)


def gate_from_logits(g: torch.Tensor, A_log: torch.Tensor, dt_bias: Optional[torch.Tensor]) -> torch.Tensor:
    """The in-op decay of fla's chunk_kda: −exp(A_log[h]) · softplus(g + dt_bias[h, k]).

    g [B, T, H, K] raw gate input, A_log [H], dt_bias [H·K] or None. Returns fp32 (fp64)."""
    dt = torch.float64 if g.dtype == torch.float64 else torch.float32
    H, K = g.shape[-2], g.shape[-1]
    x = g.to(dt)
    if dt_bias is not None:
        x = x + dt_bias.to(dt).view(H, K)
    return -A_log.to(dt).exp().view(H, 1) * F.softplus(x)


def bounded_gate_from_logits(g: torch.Tensor, A_log: Optional[torch.Tensor], dt_bias: Optional[torch.Tensor],
                             lower_bound: float) -> torch.Tensor:
    """fla chunk_kda's bounded in-op decay (its `lower_bound` option):
    lower_bound · sigmoid(exp(A_log[h]) · (g + dt_bias[h, k])), or lower_bound · sigmoid(g +
    dt_bias[h, k]) without A_log; every value lies in (lower_bound, 0).

    g [B, T, H, K] raw gate input, A_log [H] or None, dt_bias [H·K] or None. Returns fp32 (fp64)."""
    dt = torch.float64 if g.dtype == torch.float64 else torch.float32
    H, K = g.shape[-2], g.shape[-1]
    x = g.to(dt)
    if dt_bias is not None:
        x = x + dt_bias.to(dt).view(H, K)
    if A_log is not None:
        x = A_log.to(dt).exp().view(H, 1) * x
    return lower_bound * torch.sigmoid(x)


def _prepare(q, k, g, use_qk_l2norm_in_kernel, A_log, dt_bias):
    if use_qk_l2norm_in_kernel:
        q, k = l2_normalize(q.to(_compute_dtype(q))), l2_normalize(k.to(_compute_dtype(k)))
    if A_log is not None:
        g = gate_from_logits(g, A_log, dt_bias)
    return q, k, g


def _naive_dense(q, k, v, g, beta, scale, initial_state):
    B, T, H, K = q.shape
    V = v.shape[-1]
    dt = _compute_dtype(q, initial_state)
    q, k, v, g, beta = (x.to(dt) for x in (q, k, v, g, beta))
    S = q.new_zeros(B, H, K, V) if initial_state is None else initial_state.to(dt)
    outs = []
    for t in range(T):
        S = S * g[:, t].exp().unsqueeze(-1)
        kt = k[:, t]
        pred = torch.einsum("bhk,bhkv->bhv", kt, S)
        S = S + beta[:, t, :, None, None] * kt.unsqueeze(-1) * (v[:, t] - pred).unsqueeze(-2)
        outs.append(scale * torch.einsum("bhk,bhkv->bhv", q[:, t], S))
    o = torch.stack(outs, dim=1) if outs else q.new_zeros(B, 0, H, V)
    return o, S


def naive_recurrent_gated_delta(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    beta: torch.Tensor,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    use_qk_l2norm_in_kernel: bool = False,
    A_log: Optional[torch.Tensor] = None,
    dt_bias: Optional[torch.Tensor] = None,
    cu_seqlens: Optional[torch.Tensor] = None,
):
    """The gated delta rule one token at a time.

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; g: [B, T, H, K] log-space decay (or, with A_log,
            the raw gate input); beta: [B, T, H] write strengths.
        scale: defaults to K ** -0.5. initial_state: [N, H, K, V].
        use_qk_l2norm_in_kernel: L2-normalise q and k per head (eps 1e-6) first.
        A_log: [H], dt_bias: [H·K]: compute g ← −exp(A_log[h]) · softplus(g + dt_bias).
        cu_seqlens: int [N + 1] offsets of packed sequences (B == 1).
    Returns:
        o [B, T, H, V] in v.dtype and the final state [N, H, K, V] (or None).
    """
    if scale is None:
        scale = q.shape[-1] ** -0.5
    q, k, g = _prepare(q, k, g, use_qk_l2norm_in_kernel, A_log, dt_bias)
    o, ht = run_sequences(_naive_dense, (q, k, v, g, beta), scale, initial_state, cu_seqlens)
    return o.to(v.dtype), (ht if output_final_state else None)


def _chunk_dense(q, k, v, g, beta, scale, initial_state, chunk_size):
    B, T, H, K = q.shape
    V = v.shape[-1]
    dt = _compute_dtype(q, initial_state)
    q, k, v, g, beta = (x.to(dt) for x in (q, k, v, g, beta))
    S = q.new_zeros(B, H, K, V) if initial_state is None else initial_state.to(dt)
    lower = torch.ones(chunk_size, chunk_size, dtype=torch.bool, device=q.device).tril()
    outs = []
    for t0 in range(0, T, chunk_size):
        qc, kc, vc, gc, bc = (x[:, t0 : t0 + chunk_size] for x in (q, k, v, g, beta))
        L = qc.shape[1]
        b = gc.cumsum(dim=1)
        diff = b.unsqueeze(2) - b.unsqueeze(1)  # [B, L_i, L_j, H, K]
        incl = lower[:L, :L].view(1, L, L, 1, 1)
        decay = torch.where(incl, diff, torch.full_like(diff, float("-inf"))).exp()
        kk = torch.einsum("bihk,bjhk,bijhk->bhij", kc, kc, decay)
        strict = ~torch.eye(L, dtype=torch.bool, device=q.device)
        A = kk * strict * bc.permute(0, 2, 1).unsqueeze(-1)  # β_i Σ k_i k_j e^{b_i − b_j}, j < i
        rhs = bc.permute(0, 2, 1).unsqueeze(-1) * (
            vc.permute(0, 2, 1, 3) - torch.einsum("bihk,bhkv->bhiv", kc * b.exp(), S)
        )
        eye = torch.eye(L, dtype=dt, device=q.device)
        U = torch.linalg.solve_triangular(eye + A, rhs, upper=False, unitriangular=True)  # [B, H, L, V]
        att = torch.einsum("bihk,bjhk,bijhk->bhij", qc, kc, decay) * scale
        o = torch.einsum("bhij,bhjv->bihv", att, U) + scale * torch.einsum("bihk,bhkv->bihv", qc * b.exp(), S)
        outs.append(o)
        b_last = b[:, -1]
        S = S * b_last.exp().unsqueeze(-1) + torch.einsum(
            "bjhk,bhjv->bhkv", kc * (b_last.unsqueeze(1) - b).exp(), U
        )
    o = torch.cat(outs, dim=1) if outs else q.new_zeros(B, 0, H, V)
    return o, S


def chunk_gated_delta_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    beta: torch.Tensor,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    use_qk_l2norm_in_kernel: bool = False,
    A_log: Optional[torch.Tensor] = None,
    dt_bias: Optional[torch.Tensor] = None,
    cu_seqlens: Optional[torch.Tensor] = None,
    chunk_size: int = 64,
):
    """The chunked form (UT transform) in plain PyTorch; arguments and returns as in
    `naive_recurrent_gated_delta`."""
    if scale is None:
        scale = q.shape[-1] ** -0.5
    q, k, g = _prepare(q, k, g, use_qk_l2norm_in_kernel, A_log, dt_bias)
    fn = lambda *a: _chunk_dense(*a, chunk_size)  # noqa: E731
    o, ht = run_sequences(fn, (q, k, v, g, beta), scale, initial_state, cu_seqlens)
    return o.to(v.dtype), (ht if output_final_state else None)
