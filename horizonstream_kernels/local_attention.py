"""Geometric local attention and 3D RoPE (kernels.md §3–§4).

Softmax attention over a stream of frames: query i sees key j iff
q_frame[i] − window < k_frame[j] ≤ q_frame[i]. q and k are rotated inside the op by 3D
rotary positions (t, y, x) and each head's output is multiplied by a gate. The compiled
kernels are `torch.ops.horizonstream.local_attention_fwd/bwd` and `rope3d`; this module
validates, registers fake kernels and autograd, and picks the backend.
"""
from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Optional, Sequence

import torch

from . import _extension
from ._validation import (
    FLOAT_DTYPES,
    expect_float_dtype,
    expect_ndim,
    expect_same_device,
    expect_shape,
    expect_tensor,
    resolve_scale,
)
from .reference.local_attention import reference_local_attention, rope3d_reference

__all__ = ["local_attention", "rope3d"]

INT_DTYPES = (torch.int32, torch.int64, torch.int16, torch.uint8, torch.int8)


def _check_int(op: str, name: str, x, shape, layout: str, ref: torch.Tensor) -> torch.Tensor:
    x = expect_tensor(op, name, x)
    if x.dtype not in INT_DTYPES:
        raise TypeError(f"{op}: argument '{name}' must be an integer tensor (int32), got {x.dtype}")
    expect_ndim(op, name, x, len(shape), layout)
    expect_shape(op, name, x, shape, layout)
    expect_same_device(op, name, x, ref, "q")
    return x.to(torch.int32).contiguous()


def _check_sections(op: str, sections, head_dim: int) -> list[int]:
    try:
        sections = [int(s) for s in sections]
    except TypeError:
        raise TypeError(f"{op}: argument 'rope_sections' must be 3 ints, got {sections!r}") from None
    if len(sections) != 3 or any(s < 0 for s in sections):
        raise ValueError(f"{op}: argument 'rope_sections' must be 3 sizes >= 0 (t, y, x), got {sections}")
    if sum(sections) != head_dim:
        raise ValueError(
            f"{op}: argument 'rope_sections' must sum to the head dimension D = {head_dim}, "
            f"got {sections} (sum {sum(sections)})"
        )
    return sections


def _check_base(op: str, base) -> float:
    if isinstance(base, bool) or not isinstance(base, (int, float)) or not base > 0:
        raise ValueError(f"{op}: argument 'rope_base' must be a positive number, got {base!r}")
    return float(base)


# Frame-id vectors already found sorted, by id(): (weak reference, version counter). On CUDA
# the check reads a flag back to the host, and that synchronisation stalls the stream (the
# GPU drains, then idles while the host launches the next kernels). A model passes the same
# frame vectors to every layer of a chunk and a training loop the same ones to every step,
# so each vector is checked once; an in-place change bumps its version counter (shared by
# its views) and gets it checked again. Inference tensors have no version counter and are
# checked on every call.
_SORTED_FRAMES: "OrderedDict[int, tuple]" = OrderedDict()
_SORTED_FRAMES_MAX = 256


def _version_of(f: torch.Tensor) -> Optional[int]:
    try:
        return f._version
    except RuntimeError:  # inference tensor
        return None


def _known_sorted(f: torch.Tensor) -> bool:
    entry = _SORTED_FRAMES.get(id(f))
    return entry is not None and entry[0]() is f and entry[1] == _version_of(f)  # stored versions are ints


def _remember_sorted(f: torch.Tensor) -> None:
    version = _version_of(f)
    if version is None:
        return
    _SORTED_FRAMES[id(f)] = (weakref.ref(f), version)
    _SORTED_FRAMES.move_to_end(id(f))
    while len(_SORTED_FRAMES) > _SORTED_FRAMES_MAX:
        _SORTED_FRAMES.popitem(last=False)


def _check_non_decreasing(op: str, named_frames: dict) -> None:
    """Raises unless every frame-id vector is sorted. On CUDA this reads one flag back to the
    host for all unchecked vectors together (one synchronisation per call at most, none for
    vectors found sorted before and not modified since)."""
    if torch.compiler.is_compiling():
        return
    todo = [f for f in named_frames.values() if f.numel() >= 2 and not _known_sorted(f)]
    flags = [(f[1:] < f[:-1]).any() for f in todo]
    if flags and bool(torch.stack(flags).any()):
        for name, f in named_frames.items():
            if f.numel() >= 2 and bool((f[1:] < f[:-1]).any()):
                raise ValueError(
                    f"{op}: argument '{name}' must be non-decreasing (frames in stream order)")
    for f in todo:
        _remember_sorted(f)


if _extension.extension_loaded():

    @torch.library.register_fake("horizonstream::local_attention_fwd")
    def _fwd_fake(q, k, v, q_frame, k_frame, window, q_pos, k_pos, sections, base, head_gate, scale):
        B, Nq, H, D = q.shape
        lse_dtype = torch.float64 if q.dtype == torch.float64 else torch.float32
        return q.new_empty(q.shape), q.new_empty(B, H, Nq, dtype=lse_dtype)

    @torch.library.register_fake("horizonstream::local_attention_bwd")
    def _bwd_fake(do, q, k, v, o, lse, q_frame, k_frame, window, q_pos, k_pos, sections, base,
                  head_gate, scale):
        dgate = head_gate.new_empty(head_gate.shape) if head_gate is not None else q.new_empty(0)
        return q.new_empty(q.shape), k.new_empty(k.shape), v.new_empty(v.shape), dgate

    @torch.library.register_fake("horizonstream::rope3d")
    def _rope_fake(x, pos, sections, base, inverse):
        return x.new_empty(x.shape)

    def _attn_setup(ctx, inputs, output):
        q, k, v, q_frame, k_frame, window, q_pos, k_pos, sections, base, head_gate, scale = inputs
        o, lse = output
        ctx.save_for_backward(q, k, v, o, lse, q_frame, k_frame, q_pos, k_pos, head_gate)
        ctx.window, ctx.sections, ctx.base, ctx.scale = window, sections, base, scale

    def _attn_backward(ctx, do, dlse):
        q, k, v, o, lse, q_frame, k_frame, q_pos, k_pos, head_gate = ctx.saved_tensors
        dq, dk, dv, dgate = torch.ops.horizonstream.local_attention_bwd(
            do.contiguous(), q, k, v, o, lse, q_frame, k_frame, ctx.window, q_pos, k_pos,
            ctx.sections, ctx.base, head_gate, ctx.scale,
        )
        return (dq, dk, dv, None, None, None, None, None, None, None,
                dgate if head_gate is not None else None, None)

    torch.library.register_autograd(
        "horizonstream::local_attention_fwd", _attn_backward, setup_context=_attn_setup
    )

    def _rope_setup(ctx, inputs, output):
        x, pos, sections, base, inverse = inputs
        ctx.save_for_backward(pos)
        ctx.sections, ctx.base, ctx.inverse = sections, base, inverse

    def _rope_backward(ctx, grad):
        (pos,) = ctx.saved_tensors
        # The rotation is orthogonal: its adjoint is the opposite rotation.
        dx = torch.ops.horizonstream.rope3d(grad.contiguous(), pos, ctx.sections, ctx.base, not ctx.inverse)
        return dx, None, None, None, None

    torch.library.register_autograd("horizonstream::rope3d", _rope_backward, setup_context=_rope_setup)


# What the CUDA kernel takes (csrc/cuda/local_attention.cu): tensor-core tiles of 64 or 128
# channels (smaller D is zero-padded), fp32 through a bf16 hi/lo split.
CUDA_MAX_HEAD_DIM = 128
CUDA_DTYPES = (torch.float32, torch.bfloat16, torch.float16)


def _check_cuda_kernel_limits(op: str, q: torch.Tensor) -> None:
    if q.dtype not in CUDA_DTYPES:
        raise TypeError(
            f"{op}: the CUDA kernel takes fp32, bf16 or fp16, got {q.dtype}; "
            "run fp64 on the CPU or pass backend='reference'"
        )
    if q.shape[3] > CUDA_MAX_HEAD_DIM:
        raise ValueError(
            f"{op}: the CUDA kernel takes head dimensions D <= {CUDA_MAX_HEAD_DIM}, got D = {q.shape[3]}; "
            "pass backend='reference'"
        )


def rope3d(
    x: torch.Tensor,
    pos: torch.Tensor,
    sections: Sequence[int] = (21, 21, 22),
    base: float = 100.0,
    *,
    backend: str = "auto",
) -> torch.Tensor:
    """3D rotary position embedding.

    Args:
        x: [B, N, H, D] (fp32, bf16, fp16, fp64).
        pos: int [N, 3] positions (t, y, x) of the N tokens; (0, 0, 0) leaves a token as is.
        sections: sizes of the t, y, x sections of D (summing to D). In a section of size s
            its first r = 2⌊s/2⌋ channels rotate, channel j with j + r/2 ("rotate half"),
            by the angle pos · base^(−2j/r); the rest pass through.
        base: frequency base.
    Returns:
        the rotated x, same shape and dtype.
    """
    op = "rope3d"
    x = expect_tensor(op, "x", x)
    expect_ndim(op, "x", x, 4, "[B, N, H, D]")
    expect_float_dtype(op, "x", x, FLOAT_DTYPES)
    pos = _check_int(op, "pos", pos, (x.shape[1], 3), "[N, 3]", x)
    sections = _check_sections(op, sections, x.shape[3])
    base = _check_base(op, base)
    x = x.contiguous()
    if _extension.use_reference(op, backend, x.device, "horizonstream::rope3d"):
        return rope3d_reference(x, pos, sections, base)
    return torch.ops.horizonstream.rope3d(x, pos, sections, base, False)


def local_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    q_frame: torch.Tensor,
    k_frame: torch.Tensor,
    window: int,
    q_pos: Optional[torch.Tensor] = None,
    k_pos: Optional[torch.Tensor] = None,
    rope_sections: Sequence[int] = (21, 21, 22),
    rope_base: float = 100.0,
    head_gate: Optional[torch.Tensor] = None,
    scale: Optional[float] = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Frame-window softmax attention with in-kernel 3D RoPE and a per-head output gate.

    Args:
        q: [B, Nq, H, D] queries (fp32, bf16, fp16; fp64 for gradient checks, CPU and
            reference only). On CUDA D <= 128 (64 and 128 are the fast paths, smaller D is
            zero-padded) and fp32 runs on bf16 tensor cores as hi/lo pairs (~1e-5 relative).
        k, v: [B, Nk, H, D], dtype of q.
        q_frame, k_frame: int [Nq], [Nk] frame index of every token, non-decreasing.
        window: key j is visible to query i iff q_frame[i] − window < k_frame[j] ≤ q_frame[i].
        q_pos, k_pos: int [Nq, 3], [Nk, 3] (t, y, x) positions, both or neither (None: no
            rotation). Streaming callers pass the cached keys unrotated with their positions:
            the op rotates them itself.
        rope_sections, rope_base: the rotary rule (see `rope3d`).
        head_gate: [B, H] or [B, Nq, H], multiplied into each head's output.
        scale: defaults to D ** -0.5.
        backend: "auto" (the compiled kernel of the tensors' device) or "reference".
    Returns:
        o [B, Nq, H, D] in q.dtype; rows that see no key are 0.

    Backward on CUDA: bf16/fp16 use one fused kernel per key block that adds dq and
    d head_gate by fp32 atomics (their last bits vary from run to run); under
    ``torch.use_deterministic_algorithms(True)``, and for fp32 inputs, two kernels without
    atomics run instead (bit-reproducible; 1.1–1.35x the fused backward's time on an H100).
    The CPU backward is deterministic.
    """
    op = "local_attention"
    for name, x in (("q", q), ("k", k), ("v", v)):
        expect_tensor(op, name, x)
    expect_ndim(op, "q", q, 4, "[B, Nq, H, D]")
    B, Nq, H, D = q.shape
    expect_ndim(op, "k", k, 4, "[B, Nk, H, D]")
    Nk = k.shape[1]
    expect_shape(op, "k", k, (B, Nk, H, D), "[B, Nk, H, D]")
    expect_shape(op, "v", v, (B, Nk, H, D), "[B, Nk, H, D] (as k)")
    expect_float_dtype(op, "q", q)
    for name, x in (("k", k), ("v", v)):
        if x.dtype != q.dtype:
            raise TypeError(f"{op}: argument '{name}' must have the dtype of q ({q.dtype}), got {x.dtype}")
        expect_same_device(op, name, x, q, "q")
    q_frame_in, k_frame_in = q_frame, k_frame
    q_frame = _check_int(op, "q_frame", q_frame, (Nq,), "[Nq]", q)
    k_frame = _check_int(op, "k_frame", k_frame, (Nk,), "[Nk]", q)
    # checked on the caller's tensors: the int32 copies are new objects at every call
    _check_non_decreasing(op, {"q_frame": q_frame_in, "k_frame": k_frame_in})
    if isinstance(window, bool) or not isinstance(window, int):
        raise TypeError(f"{op}: argument 'window' must be an int, got {type(window).__name__}")
    if window < 1:
        raise ValueError(f"{op}: argument 'window' must be >= 1, got {window}")
    if (q_pos is None) != (k_pos is None):
        raise ValueError(f"{op}: pass both q_pos and k_pos, or neither (no rotation)")
    sections = _check_sections(op, rope_sections, D) if q_pos is not None else list(rope_sections)
    rope_base = _check_base(op, rope_base)
    if q_pos is not None:
        q_pos = _check_int(op, "q_pos", q_pos, (Nq, 3), "[Nq, 3]", q)
        k_pos = _check_int(op, "k_pos", k_pos, (Nk, 3), "[Nk, 3]", q)
    if head_gate is not None:
        head_gate = expect_tensor(op, "head_gate", head_gate)
        expect_float_dtype(op, "head_gate", head_gate)
        expect_same_device(op, "head_gate", head_gate, q, "q")
        if list(head_gate.shape) not in ([B, H], [B, Nq, H]):
            raise ValueError(
                f"{op}: argument 'head_gate' must have shape [B, H] = [{B}, {H}] or "
                f"[B, Nq, H] = [{B}, {Nq}, {H}], got {list(head_gate.shape)}"
            )
        head_gate = head_gate.contiguous()
    scale = resolve_scale(op, scale, D)
    q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
    if backend != "reference" and q.device.type == "cuda":
        _check_cuda_kernel_limits(op, q)
    if _extension.use_reference(op, backend, q.device, "horizonstream::local_attention_fwd"):
        return reference_local_attention(
            q, k, v, q_frame=q_frame, k_frame=k_frame, window=window, q_pos=q_pos, k_pos=k_pos,
            rope_sections=sections, rope_base=rope_base, head_gate=head_gate, scale=scale,
        )
    o, _ = torch.ops.horizonstream.local_attention_fwd(
        q, k, v, q_frame, k_frame, window, q_pos, k_pos, sections, rope_base, head_gate, scale
    )
    return o
