"""Gated delta rule with channel-wise decay (kernels.md §2), fla `chunk_kda` signatures.

Per batch b and head h:

    S'_t = diag(exp(g_t)) · S_{t-1}
    S_t  = S'_t + β_t · k_t (v_t − S'_tᵀ k_t)ᵀ
    o_t  = scale · S_tᵀ q_t

With `A_log` the gate is computed from the raw input, g ← −exp(A_log[h]) · softplus(g +
dt_bias[h, k]); `use_qk_l2norm_in_kernel` L2-normalises q and k per head (eps 1e-6). Both
are applied inside the op (as differentiable PyTorch around the compiled recurrence).

CPU kernels: `chunk_gated_delta` runs the chunked UT-transform kernel
(torch.ops.horizonstream.chunk_gated_delta_fwd/bwd: 64-token chunks, GEMMs, exact for
strong gates); `fused_recurrent_gated_delta` and `gated_delta_step` run the token recurrence
(gated_delta_fwd/bwd: the state in cache, a checkpointed reverse pass for the backward).
CUDA kernels (csrc/cuda/gated_delta.cu, fp32/bf16/fp16 inputs, K, V ≤ 256): the chunked
forward and backward; the token recurrence's forward and the in-place step
(gated_delta_step_, one launch), whose backward is the chunked one (same function, same
gradients).
"""
from __future__ import annotations

import os
from typing import Optional

import torch

from . import _extension
from ._validation import (
    check_gla_inputs,
    check_state,
    expect_float_dtype,
    expect_ndim,
    expect_same_device,
    expect_shape,
    expect_tensor,
    reject_fla_options,
    state_as_kv,
    state_from_kv,
)
from .reference.gated_delta import (
    bounded_gate_from_logits,
    chunk_gated_delta_reference,
    gate_from_logits,
    l2_normalize,
    naive_recurrent_gated_delta,
)

__all__ = ["chunk_gated_delta", "fused_recurrent_gated_delta", "gated_delta_step"]

# chunk_gated_delta runs the chunked (UT-transform) kernel; fused_recurrent_gated_delta and
# gated_delta_step the token recurrence. Both compute the same function and gradients.
CHUNK_KERNEL = "horizonstream::chunk_gated_delta_fwd"
RECURRENT_KERNEL = "horizonstream::gated_delta_fwd"
STEP_KERNEL = "horizonstream::gated_delta_step_"
PREPARE_KERNEL = "horizonstream::gated_delta_prepare"
# chunk_gated_delta_fwd with the in-op norm and gate done inside the chunk transform (CUDA,
# forward only; see _prepared_forward_wanted)
PREPARED_KERNEL = "horizonstream::chunk_gated_delta_prepared_fwd"
# chunk_gated_delta_fwd / _bwd with the forward's fp32 scratch kept for the backward (CUDA, calls
# that need gradients: _saving_forward_wanted)
SAVING_KERNEL = "horizonstream::chunk_gated_delta_fwd_saving"
# the ten tensors of chunk_gated_delta_fwd_saving's `saved` (nine of [rows, H, 64, 64] at K = V =
# 64, and γ), in order: the last dims of each
# ([rows, H, *dims]; K and V the inputs' head dims, C = 64 the chunk)
SAVED_SCRATCH = ("qe", "kdec", "w", "new_v", "A", "gamma", "states", "M", "Tinv", "ke")


def saved_chunk_rows(B: int, T: int, cu_seqlens: Optional[torch.Tensor]) -> int:
    """The chunk rows of chunk_gated_delta_fwd_saving's scratch: B·⌈T/64⌉ without cu_seqlens,
    else ⌊(T + 63·N) / 64⌋ (N sequences), a bound on Σ⌈len_i / 64⌉ that needs no offsets' values
    (the rows past the chunks are never read)."""
    if cu_seqlens is None:
        return B * ((T + 63) // 64)
    return (B * T + 63 * (cu_seqlens.shape[0] - 1)) // 64


def _saved_shapes(rows: int, H: int, K: int, V: int) -> list:
    dims = {"qe": (64, K), "kdec": (64, K), "w": (64, K), "new_v": (64, V), "A": (64, 64), "gamma": (K,),
            "states": (K, V), "M": (64, 64), "Tinv": (64, 64), "ke": (64, K)}
    return [(rows, H) + dims[name] for name in SAVED_SCRATCH]


def _register(fwd_name: str, bwd_name: str) -> None:
    """Fake (meta) kernels and the autograd formula of one forward/backward op pair."""
    fwd_qualname, bwd_qualname = f"horizonstream::{fwd_name}", f"horizonstream::{bwd_name}"
    bwd_op = getattr(torch.ops.horizonstream, bwd_name)

    @torch.library.register_fake(fwd_qualname)
    def _fwd_fake(q, k, v, g, beta, scale, initial_state, cu_seqlens):
        B, T, H, K = q.shape
        N = B if cu_seqlens is None else cu_seqlens.shape[0] - 1
        state_dtype = torch.float64 if q.dtype == torch.float64 else torch.float32
        return v.new_empty(v.shape), q.new_empty(N, H, K, v.shape[-1], dtype=state_dtype)

    @torch.library.register_fake(bwd_qualname)
    def _bwd_fake(q, k, v, g, beta, do, dht, scale, initial_state, cu_seqlens):
        B, T, H, K = q.shape
        N = B if cu_seqlens is None else cu_seqlens.shape[0] - 1
        h0_dtype = initial_state.dtype if initial_state is not None else (
            torch.float64 if q.dtype == torch.float64 else torch.float32)
        return (q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape),
                g.new_empty(g.shape), beta.new_empty(beta.shape),
                q.new_empty(N, H, K, v.shape[-1], dtype=h0_dtype))

    def _setup(ctx, inputs, output):
        q, k, v, g, beta, scale, initial_state, cu_seqlens = inputs
        ctx.save_for_backward(q, k, v, g, beta, initial_state, cu_seqlens)
        ctx.scale = scale

    def _backward(ctx, do, dht):
        q, k, v, g, beta, initial_state, cu_seqlens = ctx.saved_tensors
        dq, dk, dv, dg, dbeta, dh0 = bwd_op(
            q, k, v, g, beta, do.contiguous(), dht, ctx.scale, initial_state, cu_seqlens
        )
        return dq, dk, dv, dg, dbeta, None, (dh0 if initial_state is not None else None), None

    torch.library.register_autograd(fwd_qualname, _backward, setup_context=_setup)


if _extension.extension_loaded():
    _register("gated_delta_fwd", "gated_delta_bwd")
    _register("chunk_gated_delta_fwd", "chunk_gated_delta_bwd")

    @torch.library.register_fake(SAVING_KERNEL)
    def _saving_fwd_fake(q, k, v, g, beta, scale, initial_state, cu_seqlens):
        B, T, H, K = q.shape
        N = B if cu_seqlens is None else cu_seqlens.shape[0] - 1
        rows = saved_chunk_rows(B, T, cu_seqlens)
        saved = [q.new_empty(shape, dtype=torch.float32) for shape in _saved_shapes(rows, H, K, v.shape[-1])]
        return v.new_empty(v.shape), q.new_empty(N, H, K, v.shape[-1], dtype=torch.float32), saved

    @torch.library.register_fake("horizonstream::chunk_gated_delta_bwd_saved")
    def _bwd_saved_fake(q, k, v, g, beta, do, dht, scale, initial_state, cu_seqlens, saved):
        B, T, H, K = q.shape
        N = B if cu_seqlens is None else cu_seqlens.shape[0] - 1
        h0_dtype = initial_state.dtype if initial_state is not None else torch.float32
        return (q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape),
                g.new_empty(g.shape), beta.new_empty(beta.shape),
                q.new_empty(N, H, K, v.shape[-1], dtype=h0_dtype))

    def _saving_setup(ctx, inputs, output):
        q, k, v, g, beta, scale, initial_state, cu_seqlens = inputs
        saved = output[2]
        # the scratch has no gradient; without materialising, its grads stay None (not 1.31 GB
        # of zeros at the release shape), and so may the others'
        ctx.mark_non_differentiable(*saved)
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(q, k, v, g, beta, initial_state, cu_seqlens, *saved)
        ctx.scale = scale

    def _saving_backward(ctx, do, dht, _dsaved):
        q, k, v, g, beta, initial_state, cu_seqlens, *saved = ctx.saved_tensors
        do = torch.zeros_like(v) if do is None else do.contiguous()
        dq, dk, dv, dg, dbeta, dh0 = torch.ops.horizonstream.chunk_gated_delta_bwd_saved(
            q, k, v, g, beta, do, dht, ctx.scale, initial_state, cu_seqlens, saved)
        return dq, dk, dv, dg, dbeta, None, (dh0 if initial_state is not None else None), None

    torch.library.register_autograd(SAVING_KERNEL, _saving_backward, setup_context=_saving_setup)

    @torch.library.register_fake(PREPARED_KERNEL)
    def _prepared_fwd_fake(q, k, v, g, beta, A_log, dt_bias, scale, initial_state, cu_seqlens, l2norm, gate):
        B, T, H, K = q.shape
        N = B if cu_seqlens is None else cu_seqlens.shape[0] - 1
        return v.new_empty(v.shape), q.new_empty(N, H, K, v.shape[-1], dtype=torch.float32)

    def _prepared_fwd_setup(ctx, inputs, output):
        pass

    def _prepared_fwd_backward(ctx, do, dht):
        raise RuntimeError("chunk_gated_delta_prepared_fwd has no backward: for gradients call "
                           "chunk_gated_delta with them enabled (it then takes the differentiable ops)")

    torch.library.register_autograd(PREPARED_KERNEL, _prepared_fwd_backward, setup_context=_prepared_fwd_setup)

    @torch.library.register_fake("horizonstream::gated_delta_step_")
    def _step_fake(q, k, v, g, beta, state, scale):
        return v.new_empty(v.shape)


def _prepare_reference(q, k, g, A_log, dt_bias, l2norm, gate):
    """gated_delta_prepare in PyTorch: its CPU kernel, and the definition the CUDA kernel
    follows (q̂, k̂ in q's dtype, g_eff in fp32 — fp64 for fp64 inputs; empty when not asked)."""
    wide = torch.float64 if q.dtype == torch.float64 else torch.float32
    if l2norm:
        qn, kn = l2_normalize(q.to(wide)).to(q.dtype), l2_normalize(k.to(wide)).to(k.dtype)
    else:
        qn, kn = q.new_empty(0), k.new_empty(0)
    # the gate's precision follows g (fp64 g stays fp64), as gate_from_logits does
    g_wide = torch.float64 if g.dtype == torch.float64 else torch.float32
    g_eff = gate_from_logits(g, A_log, dt_bias) if gate else q.new_empty(0, dtype=g_wide)
    return qn, kn, g_eff


PREPARE_BWD_KERNEL = "horizonstream::gated_delta_prepare_bwd"


def prepare_bwd_groups(tokens, H):
    """Token ranges of gated_delta_prepare_bwd's partial sums (its first output size): ~1024
    blocks over (range, head), each range at least 8 tokens (as prepare_bwd_groups in
    csrc/cuda/gated_delta_prepare.cu)."""
    return max(1, min((1024 + H - 1) // H, (tokens + 7) // 8))


def _fused_prepare_backward(ctx, q, g, dqn, dkn, dg_eff) -> bool:
    """Whether the prepare op's backward takes its CUDA kernel: CUDA tensors of the forward
    kernel's dtypes, and every gradient the asked-for outputs need present (autograd passes
    None for an unused output; the PyTorch formula handles those cases)."""
    if not (q.is_cuda and _extension.kernel_for(PREPARE_BWD_KERNEL, q.device)):
        return False
    if q.dtype not in _FUSED_PREPARE_DTYPES or q.shape[-1] > 256:
        return False
    if ctx.gate and (g.dtype not in _FUSED_PREPARE_DTYPES or dg_eff is None):
        return False
    return not (ctx.l2norm and (dqn is None or dkn is None))


def _register_prepare() -> None:
    """CPU kernel, fake kernel and autograd of horizonstream::gated_delta_prepare (the fused
    in-op norm and gate; its CUDA kernel is csrc/cuda/gated_delta_prepare.cu)."""
    name = "horizonstream::gated_delta_prepare"
    torch.library.impl(name, "CPU")(_prepare_reference)

    @torch.library.register_fake(name)
    def _prepare_fake(q, k, g, A_log, dt_bias, l2norm, gate):
        g_wide = torch.float64 if g.dtype == torch.float64 else torch.float32
        return (q.new_empty(q.shape if l2norm else (0,)), k.new_empty(k.shape if l2norm else (0,)),
                q.new_empty(q.shape if gate else (0,), dtype=g_wide))

    @torch.library.register_fake(PREPARE_BWD_KERNEL)
    def _prepare_bwd_fake(q, k, g, A_log, dt_bias, dqn, dkn, dg_eff, l2norm, gate):
        H, K = q.shape[-2], q.shape[-1]
        groups = prepare_bwd_groups(q.shape[0] * q.shape[1], H)
        f32 = dict(dtype=torch.float32)
        return (q.new_empty(q.shape if l2norm else (0,)), k.new_empty(k.shape if l2norm else (0,)),
                g.new_empty(g.shape if gate else (0,)),
                q.new_empty((groups, H) if gate else (0,), **f32),
                q.new_empty((groups, H, K) if gate else (0,), **f32))

    def _setup(ctx, inputs, output):
        q, k, g, A_log, dt_bias, l2norm, gate = inputs
        ctx.save_for_backward(q, k, g, A_log, dt_bias)
        ctx.l2norm, ctx.gate = l2norm, gate

    def _backward(ctx, dqn, dkn, dg_eff):
        # Recomputed from the inputs in the wide dtype:
        #   x̂ = x·r, r = (Σx² + eps)^−½  →  dx = r·(dx̂ − x̂·Σ(x̂·dx̂))
        #   g_eff = −e^A·softplus(u), u = g + dt  →  dg = dg_eff·(−e^A)·σ(u), dA = Σ dg_eff·g_eff,
        #   d dt = Σ_(B,T) dg
        q, k, g, A_log, dt_bias = ctx.saved_tensors
        needs = ctx.needs_input_grad
        wide = torch.float64 if q.dtype == torch.float64 else torch.float32
        dq = dk = dg = dA = ddt = None
        if _fused_prepare_backward(ctx, q, g, dqn, dkn, dg_eff):
            # one CUDA pass (csrc/cuda/gated_delta_prepare.cu); the A_log / dt_bias sums come
            # as per-block partials, summed here in a fixed order
            empty = q.new_empty(0)
            dq, dk, dg, dA_parts, ddt_parts = torch.ops.horizonstream.gated_delta_prepare_bwd(
                q, k, g, A_log, dt_bias, dqn if ctx.l2norm else empty, dkn if ctx.l2norm else empty,
                dg_eff if ctx.gate else empty, ctx.l2norm, ctx.gate)
            H, K = q.shape[-2], q.shape[-1]
            if not ctx.l2norm:
                dq = dk = None
            if ctx.gate:
                dA = dA_parts.sum(0).to(A_log.dtype) if needs[3] else None
                ddt = ddt_parts.sum(0).reshape(H * K).to(dt_bias.dtype) if dt_bias is not None and needs[4] else None
                dg = dg if needs[2] else None
            else:
                dg = None
            return (dq if needs[0] else None), (dk if needs[1] else None), dg, dA, ddt, None, None

        def norm_grad(x, dy):
            xw, dyw = x.to(wide), dy.to(wide)
            r = torch.rsqrt((xw * xw).sum(-1, keepdim=True) + 1e-6)
            y = xw * r
            return (r * (dyw - y * (y * dyw).sum(-1, keepdim=True))).to(x.dtype)

        if ctx.l2norm:
            if needs[0] and dqn is not None:
                dq = norm_grad(q, dqn)
            if needs[1] and dkn is not None:
                dk = norm_grad(k, dkn)
        if ctx.gate and dg_eff is not None and any(needs[2:5]):
            H, K = g.shape[-2], g.shape[-1]
            g_wide = torch.float64 if g.dtype == torch.float64 else torch.float32
            u = g.to(g_wide)
            if dt_bias is not None:
                u = u + dt_bias.to(g_wide).view(H, K)
            neg_a = -A_log.to(g_wide).exp().view(H, 1)
            d = dg_eff.to(g_wide)
            dg_w = d * neg_a * torch.sigmoid(u)
            dg = dg_w.to(g.dtype)
            if needs[3]:
                dA = (d * neg_a * torch.nn.functional.softplus(u)).sum(dim=(0, 1, 3)).to(A_log.dtype)
            if dt_bias is not None and needs[4]:
                ddt = dg_w.sum(dim=(0, 1)).reshape(H * K).to(dt_bias.dtype)
        return dq, dk, dg, dA, ddt, None, None

    torch.library.register_autograd(name, _backward, setup_context=_setup)


if _extension.extension_loaded():
    _register_prepare()


# fla's chunk_kda / fused_recurrent_kda keywords beyond the core ones. Accepted with no effect
# on the result: performance hints of fla's kernels. Rejected unless left at their defaults:
# layouts and modes this op does not have.
_FLA_NO_EFFECT = ("disable_recompute", "cu_seqlens_cpu")
_FLA_UNSUPPORTED = ("return_intermediate_states",
                    "cp_context", "use_graph", "max_num_seqs", "ssm_state_indices", "num_accepted_tokens")


def _state_v_first(op, extra) -> bool:
    """fla's state_v_first, or its deprecated name transpose_state_layout (popped from extra)."""
    if "state_v_first" in extra and "transpose_state_layout" in extra:
        raise ValueError(f"{op}: pass state_v_first or its old name transpose_state_layout, not both")
    return extra.pop("state_v_first", extra.pop("transpose_state_layout", False))


def _fla_options(op, q, g, beta, A_log, dt_bias, use_gate_in_kernel, use_beta_sigmoid_in_kernel,
                 allow_neg_eigval, safe_gate, lower_bound, chunk_size, extra):
    """Maps fla chunk_kda's gate and β options onto this op's canonical arguments, with fla's
    meanings and checks. Returns (g, beta, A_log, dt_bias): a bounded gate (lower_bound) is
    applied here, so it comes back as a log decay with A_log = dt_bias = None."""
    for name, value in extra.items():
        if name in _FLA_NO_EFFECT:
            continue
        if name in _FLA_UNSUPPORTED:
            reject_fla_options(op, **{name: value})
            continue
        raise TypeError(f"{op}() got an unexpected keyword argument {name!r}")
    if chunk_size != 64:
        raise ValueError(f"{op}: the kernels use 64-token chunks, got chunk_size={chunk_size}")
    gate_args = A_log is not None or dt_bias is not None or lower_bound is not None
    if use_gate_in_kernel is False and gate_args:
        # fla would ignore them; a result computed without the gate the caller passed would be
        # a silent surprise
        raise ValueError(f"{op}: A_log / dt_bias / lower_bound are the in-op gate's parameters and "
                         "need use_gate_in_kernel=True (or leave use_gate_in_kernel unset)")
    gate_in_op = gate_args if use_gate_in_kernel is None else bool(use_gate_in_kernel)
    if gate_in_op and A_log is None and lower_bound is None:
        if use_gate_in_kernel is None:  # only dt_bias was given
            raise ValueError(f"{op}: argument 'dt_bias' needs A_log (the in-op gate)")
        raise ValueError(f"{op}: use_gate_in_kernel=True needs A_log (or lower_bound)")
    if safe_gate and gate_in_op:
        if lower_bound is None:
            raise ValueError(f"{op}: safe_gate=True with the in-op gate needs lower_bound")
        if not -5 <= lower_bound < 0:
            raise ValueError(f"{op}: lower_bound must be in [-5, 0), got {lower_bound}")
    if allow_neg_eigval and not use_beta_sigmoid_in_kernel:
        raise ValueError(f"{op}: allow_neg_eigval=True needs use_beta_sigmoid_in_kernel=True")
    wide = torch.float64 if q.dtype == torch.float64 else torch.float32
    if use_beta_sigmoid_in_kernel:
        beta = expect_tensor(op, "beta", beta)
        expect_float_dtype(op, "beta", beta)
        beta = torch.sigmoid(beta.to(wide)) * (2.0 if allow_neg_eigval else 1.0)
    if lower_bound is not None:
        g = expect_tensor(op, "g", g)
        expect_ndim(op, "g", g, 4, "[B, T, H, K]")
        H, K = g.shape[-2], g.shape[-1]
        for name, x, shape, text in (("A_log", A_log, (H,), "[H]"), ("dt_bias", dt_bias, (H * K,), "[H·K]")):
            if x is not None:
                expect_tensor(op, name, x)
                expect_shape(op, name, x, shape, text)
                expect_float_dtype(op, name, x)
                expect_same_device(op, name, x, g, "g")
        g = bounded_gate_from_logits(g, A_log, dt_bias, float(lower_bound))
        A_log = dt_bias = None
    return g, beta, A_log, dt_bias


def _check_inputs(op, q, k, v, g, beta, scale, initial_state, cu_seqlens,
                       use_qk_l2norm_in_kernel, A_log, dt_bias, check_gates):
    """Validates every argument; returns (q, k, v, g, beta, scale, h0, cu, A_log, dt_bias)
    checked (the norm and gate are applied later, by `_prepare_inputs`, on the kernel path)."""
    q, k, v, g, scale, h0, cu = check_gla_inputs(op, q, k, v, g, scale, initial_state, cu_seqlens,
                                                 check_gates and A_log is None)
    B, T, H, K = q.shape
    beta = expect_tensor(op, "beta", beta)
    expect_ndim(op, "beta", beta, 3, "[B, T, H]")
    expect_shape(op, "beta", beta, (B, T, H), "[B, T, H]")
    expect_float_dtype(op, "beta", beta)
    expect_same_device(op, "beta", beta, q, "q")
    if A_log is not None:
        A_log = expect_tensor(op, "A_log", A_log)
        expect_shape(op, "A_log", A_log, (H,), "[H]")
        expect_float_dtype(op, "A_log", A_log)
        expect_same_device(op, "A_log", A_log, q, "q")
        if dt_bias is not None:
            dt_bias = expect_tensor(op, "dt_bias", dt_bias)
            expect_shape(op, "dt_bias", dt_bias, (H * K,), "[H·K]")
            expect_float_dtype(op, "dt_bias", dt_bias)
            expect_same_device(op, "dt_bias", dt_bias, q, "q")
    elif dt_bias is not None:
        raise ValueError(f"{op}: argument 'dt_bias' needs A_log (the in-op gate)")
    return q, k, v, g, beta, scale, h0, cu, A_log, dt_bias


_FUSED_PREPARE_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def _fused_prepare_takes(q, g, gate: bool) -> bool:
    """Whether gated_delta_prepare's CUDA kernel covers these inputs: fp32/fp16/bf16 q (and g
    when the gate reads it), K ≤ 256."""
    return (q.dtype in _FUSED_PREPARE_DTYPES and q.shape[-1] <= 256
            and (not gate or g.dtype in _FUSED_PREPARE_DTYPES))


def _prepare_inputs(q, k, g, A_log, dt_bias, l2norm: bool):
    """The in-op norm and gate for the compiled kernels (the reference paths apply them
    themselves). On CUDA one fused pass (csrc/cuda/gated_delta_prepare.cu) where its kernel
    applies (fp32/fp16/bf16 q and g, K ≤ 256); elsewhere the same arithmetic in PyTorch."""
    gate = A_log is not None
    if gate or l2norm:
        fused = (q.device.type == "cuda" and _extension.kernel_for(PREPARE_KERNEL, q.device)
                 and _fused_prepare_takes(q, g, gate))
        prepare = torch.ops.horizonstream.gated_delta_prepare if fused else _prepare_reference
        qn, kn, g_eff = prepare(q, k, g, A_log, dt_bias, bool(l2norm), gate)
        if l2norm:
            q, k = qn, kn
        if gate:
            g = g_eff
    return q.contiguous(), k.contiguous(), g.contiguous()


def chunk_gated_delta(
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
    *,
    use_gate_in_kernel: Optional[bool] = None,
    use_beta_sigmoid_in_kernel: bool = False,
    allow_neg_eigval: bool = False,
    safe_gate: bool = False,
    lower_bound: Optional[float] = None,
    chunk_size: int = 64,
    backend: str = "auto",
    check_gates: bool = False,
    **fla_kwargs,
):
    """Gated delta rule over a sequence (fla `chunk_kda` arguments).

    Args:
        q, k: [B, T, H, K]; v: [B, T, H, V] (dtype of q: fp32, bf16, fp16; fp64 on the CPU).
        g: [B, T, H, K] log-space decay, or the raw gate input when A_log is given.
        beta: [B, T, H] write strengths (usually in [0, 1]).
        scale: defaults to K ** -0.5.
        initial_state: [N, H, K, V] fp32. output_final_state: also return the final state.
        use_qk_l2norm_in_kernel: L2-normalise q and k per head (eps 1e-6).
        A_log: [H]; dt_bias: [H·K] (optional): g ← −exp(A_log) · softplus(g + dt_bias).
        cu_seqlens: int64 [N + 1] packed sequences (B == 1).
        backend: "auto" (compiled kernel) or "reference" (plain-PyTorch chunked form).
        check_gates: reject g > 0 (only without A_log, whose gate is ≤ 0 by construction).

    fla `chunk_kda` keywords, with fla's meanings, so that a call written for fla runs as is:
        use_gate_in_kernel: True → g is the raw gate input (needs A_log or lower_bound);
            False → g is the log decay (A_log / dt_bias / lower_bound are then an error: fla
            would ignore them); None (default) → the in-op gate exactly when they are given.
        use_beta_sigmoid_in_kernel: β ← sigmoid(β) (and × 2 with allow_neg_eigval).
        lower_bound: the bounded gate g ← lower_bound · sigmoid(exp(A_log) · (g + dt_bias))
            (A_log optional); safe_gate=True checks lower_bound ∈ [-5, 0).
        chunk_size: 64 only. disable_recompute, cu_seqlens_cpu: accepted, no effect.
        state_v_first (or its old name transpose_state_layout): True takes initial_state
            and returns final_state as [N, H, V, K].
        return_intermediate_states, cp_context, use_graph,
            max_num_seqs: only at their defaults (NotImplementedError otherwise).
    Returns:
        (o [B, T, H, V] in v.dtype, final_state [N, H, K, V] fp32 or None).
    """
    state_v_first = _state_v_first("chunk_gated_delta", fla_kwargs)
    g, beta, A_log, dt_bias = _fla_options(
        "chunk_gated_delta", q, g, beta, A_log, dt_bias, use_gate_in_kernel, use_beta_sigmoid_in_kernel,
        allow_neg_eigval, safe_gate, lower_bound, chunk_size, fla_kwargs)
    return _gated_delta("chunk_gated_delta", CHUNK_KERNEL, chunk_gated_delta_reference, q, k, v, g,
                        beta, scale, initial_state, output_final_state, use_qk_l2norm_in_kernel,
                        A_log, dt_bias, cu_seqlens, backend, check_gates, state_v_first)


def _prepared_forward_wanted(kernel, q, k, v, g, beta, h0, A_log, dt_bias, l2norm) -> bool:
    """Whether this chunk_gated_delta call takes chunk_gated_delta_prepared_fwd: the in-op norm
    and gate inside the chunk transform (bit for bit the two-op result; it saves the separate
    prepare pass; run 20, H100: release forward 2.015 -> 1.871 ms). HORIZONSTREAM_GD_FUSED_PREPARE =
    on (default) | off;
    only for CUDA calls that need no gradient (the op has no backward) and that the fused
    prepare kernel's dtypes cover (otherwise the two ops run, as without it)."""
    if kernel != CHUNK_KERNEL or q.device.type != "cuda" or not (l2norm or A_log is not None):
        return False
    choice = os.environ.get("HORIZONSTREAM_GD_FUSED_PREPARE", "") or "on"
    if choice not in ("on", "off"):
        raise ValueError(f"chunk_gated_delta: HORIZONSTREAM_GD_FUSED_PREPARE must be on or off, got {choice!r}")
    if choice == "off":
        return False
    if not _extension.kernel_for(PREPARED_KERNEL, q.device):
        return False
    if not _fused_prepare_takes(q, g, A_log is not None):
        return False
    tensors = [x for x in (q, k, v, g, beta, h0, A_log, dt_bias) if x is not None]
    return not (torch.is_grad_enabled() and any(x.requires_grad for x in tensors))


def _saving_forward_wanted(kernel, q, tensors, cu_seqlens=None) -> bool:
    """Whether this chunk_gated_delta call takes chunk_gated_delta_fwd_saving / _bwd_saved: CUDA
    calls that need gradients, when HORIZONSTREAM_GD_SAVE_SCRATCH = on (default) | off. The
    forward then keeps the fp32 scratch the backward reads (nine tensors of C·H·64·64 floats and
    γ, C·H·K, for K = V = 64, C the chunks: 1.31 GB at the release shape (1, 35490, 16, 64, 64),
    held from the forward to the backward, per call), and the backward skips recomputing the UT
    transform and the forward state pass. off: the recomputing pair (chunk_gated_delta_fwd /
    _bwd), for memory. With cu_seqlens the scratch has saved_chunk_rows' bound of rows, up to
    one row per sequence more than the chunks (a shape-only size, as the fake kernel needs): so
    packs whose sequences average under 512 tokens (where that could waste more than 1/8 of the
    scratch) keep the recomputing pair."""
    if kernel != CHUNK_KERNEL or q.device.type != "cuda":
        return False
    choice = os.environ.get("HORIZONSTREAM_GD_SAVE_SCRATCH", "") or "on"
    if choice not in ("on", "off"):
        raise ValueError(f"chunk_gated_delta: HORIZONSTREAM_GD_SAVE_SCRATCH must be on or off, got {choice!r}")
    if choice == "off" or not _extension.kernel_for(SAVING_KERNEL, q.device):
        return False
    if cu_seqlens is not None and 512 * (cu_seqlens.shape[0] - 1) > q.shape[0] * q.shape[1]:
        return False
    return torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in tensors)


def _gated_delta(op, kernel, reference_fn, q, k, v, g, beta, scale, initial_state, output_final_state,
                 use_qk_l2norm_in_kernel, A_log, dt_bias, cu_seqlens, backend, check_gates, state_v_first):
    """Validates, then runs `reference_fn` (on the raw arguments: it applies the gate and
    the norm itself) or the compiled `kernel` (on the prepared ones). state_v_first: fla's
    [N, H, V, K] layout of initial_state and final_state."""
    initial_state = state_as_kv(op, initial_state, state_v_first)
    checked = _check_inputs(op, q, k, v, g, beta, scale, initial_state, cu_seqlens,
                            use_qk_l2norm_in_kernel, A_log, dt_bias, check_gates)
    if _extension.use_reference(op, backend, checked[0].device, kernel):
        o, ht = reference_fn(q, k, v, g, beta, scale, initial_state, output_final_state,
                             use_qk_l2norm_in_kernel, A_log, dt_bias, cu_seqlens)
    else:
        q, k, v, g, beta, scale, h0, cu, A_log, dt_bias = checked
        if _prepared_forward_wanted(kernel, q, k, v, g, beta, h0, A_log, dt_bias, use_qk_l2norm_in_kernel):
            o, ht = torch.ops.horizonstream.chunk_gated_delta_prepared_fwd(
                q, k, v, g, beta.contiguous(), A_log, dt_bias, scale, h0, cu,
                bool(use_qk_l2norm_in_kernel), A_log is not None)
        else:
            q, k, g = _prepare_inputs(q, k, g, A_log, dt_bias, use_qk_l2norm_in_kernel)
            beta = beta.contiguous()
            if _saving_forward_wanted(kernel, q, (q, k, v, g, beta, h0), cu):
                o, ht, _ = torch.ops.horizonstream.chunk_gated_delta_fwd_saving(q, k, v, g, beta, scale, h0, cu)
            else:
                kernel_op = getattr(torch.ops.horizonstream, kernel.split("::")[1])
                o, ht = kernel_op(q, k, v, g, beta, scale, h0, cu)
    return o, (state_from_kv(ht, state_v_first) if output_final_state else None)


def fused_recurrent_gated_delta(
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
    *,
    use_gate_in_kernel: Optional[bool] = None,
    use_beta_sigmoid_in_kernel: bool = False,
    allow_neg_eigval: bool = False,
    safe_gate: bool = False,
    lower_bound: Optional[float] = None,
    chunk_size: int = 64,
    backend: str = "auto",
    check_gates: bool = False,
    **fla_kwargs,
):
    """Token-by-token form of `chunk_gated_delta` (same arguments, fla keywords included, and
    returns); backend="reference" runs the naive recurrence."""
    state_v_first = _state_v_first("fused_recurrent_gated_delta", fla_kwargs)
    g, beta, A_log, dt_bias = _fla_options(
        "fused_recurrent_gated_delta", q, g, beta, A_log, dt_bias, use_gate_in_kernel,
        use_beta_sigmoid_in_kernel, allow_neg_eigval, safe_gate, lower_bound, chunk_size, fla_kwargs)
    return _gated_delta("fused_recurrent_gated_delta", RECURRENT_KERNEL, naive_recurrent_gated_delta,
                        q, k, v, g, beta, scale, initial_state, output_final_state, use_qk_l2norm_in_kernel, A_log,
                        dt_bias, cu_seqlens, backend, check_gates, state_v_first)


def gated_delta_step(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    g: torch.Tensor,
    beta: torch.Tensor,
    state: torch.Tensor,
    scale: Optional[float] = None,
    use_qk_l2norm_in_kernel: bool = False,
    A_log: Optional[torch.Tensor] = None,
    dt_bias: Optional[torch.Tensor] = None,
    *,
    backend: str = "auto",
) -> torch.Tensor:
    """One streaming step: advances `state` [B, H, K, V] (fp32, contiguous) in place by the
    T tokens given and returns o [B, T, H, V]. Inference only (no autograd)."""
    op = "gated_delta_step"
    for name, x in (("q", q), ("v", v), ("state", state)):
        expect_tensor(op, name, x)
    expect_ndim(op, "q", q, 4, "[B, T, H, K]")
    expect_ndim(op, "v", v, 4, "[B, T, H, V]")
    B, T, H, K = q.shape
    check_state(op, "state", state, (B, H, K, v.shape[-1]), q)
    if not state.is_contiguous():
        raise ValueError(f"{op}: argument 'state' must be contiguous (it is updated in place)")
    if torch.is_grad_enabled() and any(
        isinstance(x, torch.Tensor) and x.requires_grad for x in (q, k, v, g, beta, state)
    ):
        raise RuntimeError(f"{op}: updates the state in place and has no autograd; use "
                           "fused_recurrent_gated_delta(..., initial_state=state, output_final_state=True)")
    want = torch.float64 if q.dtype == torch.float64 else torch.float32
    if state.dtype != want:
        raise TypeError(f"{op}: argument 'state' must be {want} for {q.dtype} inputs, got {state.dtype}")
    # state was checked above (shape, dtype, device, layout): not again as an initial state
    checked = _check_inputs(op, q, k, v, g, beta, scale, None, None,
                            use_qk_l2norm_in_kernel, A_log, dt_bias, False)
    if _extension.use_reference(op, backend, checked[0].device, STEP_KERNEL):
        o, ht = naive_recurrent_gated_delta(q, k, v, g, beta, scale, state, True,
                                            use_qk_l2norm_in_kernel, A_log, dt_bias)
        state.copy_(ht)
        return o
    # a step is a few tokens: the token recurrence, in place (one kernel launch on CUDA)
    q, k, v, g, beta, scale, _, _, A_log, dt_bias = checked
    q, k, g = _prepare_inputs(q, k, g, A_log, dt_bias, use_qk_l2norm_in_kernel)
    return torch.ops.horizonstream.gated_delta_step_(q, k, v.contiguous(), g, beta.contiguous(), state, scale)
