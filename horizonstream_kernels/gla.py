"""Gated linear attention with channel-wise decay (kernels.md §1).

Per batch b and head h, with one log-space decay per key channel (γ_t = exp(g_t)):

    S_t = diag(exp(g_t)) · S_{t-1} + k_t v_tᵀ        S ∈ R^{K×V}, fp32
    o_t = scale · S_tᵀ q_t                            (inclusive of token t)

Signatures follow flash-linear-attention (`fla.ops.gla.chunk_gla`, `fused_recurrent_gla`),
so that swapping the import is enough. The compiled kernels are the custom ops
`torch.ops.horizonstream.*` (schemas in csrc/ops.cpp); this module validates, registers
their fake kernels and autograd formulas, and picks the backend.
"""
from __future__ import annotations

from typing import Optional

import torch

from . import _extension
from ._validation import (
    check_gla_inputs,
    check_state,
    expect_tensor,
    reject_fla_options,
    state_as_kv,
    state_from_kv,
    time_reversed,
)
from .reference.gla import chunk_gla_reference, naive_recurrent_gla

__all__ = ["chunk_gla", "fused_recurrent_gla", "gla_step"]

MAX_STEP_TOKENS = 64


def _state_dtype(q: torch.Tensor) -> torch.dtype:
    return torch.float64 if q.dtype == torch.float64 else torch.float32


def _num_sequences(q: torch.Tensor, cu_seqlens: Optional[torch.Tensor]) -> int:
    return q.shape[0] if cu_seqlens is None else cu_seqlens.shape[0] - 1


if _extension.extension_loaded():

    def _gla_fwd_fake(q, k, v, g, scale, initial_state, cu_seqlens):
        B, T, H, K = q.shape
        V = v.shape[-1]
        N = _num_sequences(q, cu_seqlens)
        o = v.new_empty(B, T, H, V)
        ht = q.new_empty(N, H, K, V, dtype=_state_dtype(q))
        return o, ht

    torch.library.register_fake("horizonstream::chunk_gla_fwd")(_gla_fwd_fake)
    torch.library.register_fake("horizonstream::fused_recurrent_gla_fwd")(_gla_fwd_fake)

    @torch.library.register_fake("horizonstream::chunk_gla_bwd")
    def _gla_bwd_fake(q, k, v, g, do, dht, scale, initial_state, cu_seqlens):
        B, T, H, K = q.shape
        V = v.shape[-1]
        N = _num_sequences(q, cu_seqlens)
        h0_dtype = initial_state.dtype if initial_state is not None else _state_dtype(q)
        # The kernel returns contiguous gradients whatever the input strides.
        return (
            q.new_empty(q.shape),
            k.new_empty(k.shape),
            v.new_empty(v.shape),
            g.new_empty(g.shape),
            q.new_empty(N, H, K, V, dtype=h0_dtype),
        )

    @torch.library.register_fake("horizonstream::gla_step_")
    def _gla_step_fake(q, k, v, g, state, scale):
        return v.new_empty(v.shape)

    def _gla_setup_context(ctx, inputs, output):
        q, k, v, g, scale, initial_state, cu_seqlens = inputs
        ctx.save_for_backward(q, k, v, g, initial_state, cu_seqlens)
        ctx.scale = scale

    def _gla_backward(ctx, do, dht):
        q, k, v, g, initial_state, cu_seqlens = ctx.saved_tensors
        dq, dk, dv, dg, dh0 = torch.ops.horizonstream.chunk_gla_bwd(
            q, k, v, g, do, dht, ctx.scale, initial_state, cu_seqlens
        )
        return dq, dk, dv, dg, None, (dh0 if initial_state is not None else None), None

    # Both forwards compute the same function, so they share one (chunked) backward.
    for _name in ("horizonstream::chunk_gla_fwd", "horizonstream::fused_recurrent_gla_fwd"):
        torch.library.register_autograd(_name, _gla_backward, setup_context=_gla_setup_context)


def chunk_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    cu_seqlens: Optional[torch.Tensor] = None,
    *,
    state_v_first: bool = False,
    cu_seqlens_cpu: Optional[torch.Tensor] = None,
    backend: str = "auto",
    check_gates: bool = False,
):
    """Chunked gated linear attention.

    Args:
        q: [B, T, H, K] queries (fp32, bf16, fp16; fp64 for gradient checks).
        k: [B, T, H, K] keys, dtype of q.
        v: [B, T, H, V] values, dtype of q; V may differ from K.
        g: [B, T, H, K] log-space decay per key channel (should be <= 0), any float dtype;
            accumulated in fp32.
        scale: multiplies q·k; defaults to K ** -0.5.
        initial_state: [N, H, K, V] fp32 state before the first token (N = B, or the
            number of sequences in cu_seqlens); None means zeros.
        output_final_state: also return the state after the last token.
        cu_seqlens: int64 [N + 1] offsets of N sequences packed along T (requires B == 1);
            the recurrence restarts at every offset.
        backend: "auto" runs the compiled kernel of the tensors' device (error if this build
            has none); "reference" runs the plain-PyTorch chunked form.
        check_gates: raise ValueError if any g > 0.
        state_v_first: fla's keyword: True takes initial_state and returns final_state
            in the [N, H, V, K] layout.
        cu_seqlens_cpu: fla's keyword, accepted with no effect.
    Returns:
        (o, final_state): o [B, T, H, V] in v.dtype; final_state [N, H, K, V] fp32 (fp64 for
        fp64 inputs) or None.
    """
    initial_state = state_as_kv("chunk_gla", initial_state, state_v_first)
    q, k, v, g, scale, h0, cu = check_gla_inputs(
        "chunk_gla", q, k, v, g, scale, initial_state, cu_seqlens, check_gates
    )
    if _extension.use_reference("chunk_gla", backend, q.device):
        o, ht = chunk_gla_reference(q, k, v, g, scale, h0, output_final_state, cu)
    else:
        o, ht = torch.ops.horizonstream.chunk_gla_fwd(q, k, v, g, scale, h0, cu)
    return o, (state_from_kv(ht, state_v_first) if output_final_state else None)


def fused_recurrent_gla(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    gk: Optional[torch.Tensor] = None,
    scale: Optional[float] = None,
    initial_state: Optional[torch.Tensor] = None,
    output_final_state: bool = False,
    cu_seqlens: Optional[torch.Tensor] = None,
    *,
    gv: Optional[torch.Tensor] = None,
    reverse: bool = False,
    state_v_first: bool = False,
    backend: str = "auto",
    check_gates: bool = False,
):
    """Token-by-token gated linear attention: the function of `chunk_gla`, for decoding and
    short sequences. Arguments and returns as in `chunk_gla` (the positional order of
    kernels.md §1; fla's `gv`, `reverse` and `state_v_first` are keywords here, fla takes
    them by position too), with the decay named `gk` (fla's name; None: no decay, as in
    fla). backend="reference" runs the naive recurrence. Its gradient is the
    chunked backward kernel (the same function, so the same gradient). fla's keywords:
    `reverse=True` runs each sequence from its last token to its first (initial_state is
    the state before the last token, final_state the one after the first);
    `state_v_first=True` as in `chunk_gla`; `gv` (a value-side decay) only at its default
    None (NotImplementedError otherwise: the kernels decay the key side only).
    """
    op = "fused_recurrent_gla"
    reject_fla_options(op, gv=gv)
    if not isinstance(reverse, bool):
        raise TypeError(f"{op}: argument 'reverse' must be a bool, got {type(reverse).__name__}")
    initial_state = state_as_kv(op, initial_state, state_v_first)
    if gk is None:
        gk = torch.zeros_like(expect_tensor(op, "q", q))
    q, k, v, gk, scale, h0, cu = check_gla_inputs(
        op, q, k, v, gk, scale, initial_state, cu_seqlens, check_gates, "gk"
    )
    if reverse:
        q, k, v, gk = time_reversed((q, k, v, gk), cu)
    if _extension.use_reference(op, backend, q.device):
        o, ht = naive_recurrent_gla(q, k, v, gk, scale, h0, output_final_state, cu)
    else:
        o, ht = torch.ops.horizonstream.fused_recurrent_gla_fwd(q, k, v, gk, scale, h0, cu)
    if reverse:
        (o,) = time_reversed((o,), cu)
    return o, (state_from_kv(ht, state_v_first) if output_final_state else None)


def gla_step(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    state: torch.Tensor,
    scale: Optional[float] = None,
    *,
    backend: str = "auto",
    check_gates: bool = False,
) -> torch.Tensor:
    """One streaming step: advances `state` **in place** by T <= 64 tokens and returns o.

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V]; g: [B, T, H, K] log-space decay.
        state: [B, H, K, V] fp32 (fp64 for fp64 inputs), contiguous; overwritten with the
            state after the T tokens.
        scale: defaults to K ** -0.5.
    Returns:
        o [B, T, H, V] in v.dtype.

    This is the inference path of the streaming model and has no autograd (the state is
    mutated); for gradients use `fused_recurrent_gla(..., initial_state=state,
    output_final_state=True)`.
    """
    op = "gla_step"
    state = expect_tensor(op, "state", state)
    q, k, v, g, scale, _, _ = check_gla_inputs(op, q, k, v, g, scale, None, None, check_gates)
    B, T, H, K = q.shape
    if T > MAX_STEP_TOKENS:
        raise ValueError(
            f"{op}: a step takes at most {MAX_STEP_TOKENS} tokens, got T = {T}; "
            "use chunk_gla with initial_state for longer inputs"
        )
    check_state(op, "state", state, (B, H, K, v.shape[-1]), q)
    if state.dtype != _state_dtype(q):
        raise TypeError(f"{op}: argument 'state' must be {_state_dtype(q)} for {q.dtype} inputs, got {state.dtype}")
    if not state.is_contiguous():
        raise ValueError(f"{op}: argument 'state' must be contiguous (it is updated in place)")
    if torch.is_grad_enabled() and any(
        x.requires_grad for x in (q, k, v, g, state)
    ):
        raise RuntimeError(
            f"{op}: updates the state in place and has no autograd; use "
            "fused_recurrent_gla(..., initial_state=state, output_final_state=True) for gradients"
        )
    if _extension.use_reference(op, backend, q.device):
        o, ht = naive_recurrent_gla(q, k, v, g, scale, state, True)
        state.copy_(ht)
        return o
    return torch.ops.horizonstream.gla_step_(q, k, v, g, state, scale)
