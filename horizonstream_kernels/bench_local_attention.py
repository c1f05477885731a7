"""Local-attention part of the benchmark CLI (`horizonstream-bench --suite local_attention`).

Times `local_attention` (forward, forward+backward) beside PyTorch's SDPA with a dense
frame-window mask (RoPE and the head gate applied as separate passes) and, on a GPU,
FlexAttention compiled with a block mask of the same window. Useful TFLOP/s count only the
visible (query, key) pairs: 4·D FLOPs per pair and head forward, 2.5× that for the backward.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn.functional as F

from . import _extension
from .local_attention import local_attention
from .reference.local_attention import local_attention_mask, rope3d_reference

# (frames, tokens per frame, window, heads, head dim)
CPU_SHAPES = [(8, 256, 3, 4, 64)]
GPU_SHAPES = [(21, 1374, 10, 16, 64), (48, 261, 10, 16, 64), (16, 1024, 4, 16, 128)]
GPU_STREAM_SHAPE = (10, 1374, 10, 16, 64)  # q: the newest frame; k, v: the last 10 frames


@dataclass
class Case:
    name: str
    impl: str
    pass_: str
    shape: tuple
    pairs: int
    make: Callable


def _layout(shape, device, dtype, stream=False, requires_grad=False):
    Fr, P, W, H, D = shape
    Nk = Fr * P
    frames = torch.arange(Fr, device=device).repeat_interleave(P).int()
    tok = torch.arange(P, device=device)
    side = max(1, int(round(P ** 0.5)))
    pos = torch.stack([frames + 1, (tok // side).repeat(Fr).int() + 1, (tok % side).repeat(Fr).int() + 1], 1).int()
    pos[::P] = 0  # one readout token per frame at (0, 0, 0)
    if stream:
        q_frame, q_pos, Nq = frames[-P:], pos[-P:], P
    else:
        q_frame, q_pos, Nq = frames, pos, Nk
    gen = torch.Generator(device=device).manual_seed(0)
    q = torch.randn(1, Nq, H, D, device=device, generator=gen).to(dtype)
    k = torch.randn(1, Nk, H, D, device=device, generator=gen).to(dtype)
    v = torch.randn(1, Nk, H, D, device=device, generator=gen).to(dtype)
    gate = torch.rand(1, H, device=device, generator=gen).to(dtype)
    xs = [q, k, v, gate]
    if requires_grad:
        xs = [x.requires_grad_() for x in xs]
    mask = local_attention_mask(q_frame, frames, W)
    # the model's (21, 21, 22) split of D = 64, scaled to other head dims (42, 42, 44 for 128)
    sections = (D // 3, D // 3, D - 2 * (D // 3))
    return xs, dict(q_frame=q_frame, k_frame=frames, window=W, q_pos=q_pos, k_pos=pos,
                    rope_sections=sections), mask


def _ours(xs, kw):
    q, k, v, gate = xs
    return local_attention(q, k, v, head_gate=gate, **kw)


def _sdpa(xs, kw, mask):
    q, k, v, gate = xs
    qr = rope3d_reference(q, kw["q_pos"], kw["rope_sections"]).transpose(1, 2)
    kr = rope3d_reference(k, kw["k_pos"], kw["rope_sections"]).transpose(1, 2)
    o = F.scaled_dot_product_attention(qr, kr, v.transpose(1, 2), attn_mask=mask)
    return o.transpose(1, 2) * gate[:, None, :, None]


def _sdpa_stream(xs, kw):
    # streaming: every cached key is visible, so flash SDPA runs without a mask
    q, k, v, gate = xs
    qr = rope3d_reference(q, kw["q_pos"], kw["rope_sections"]).transpose(1, 2)
    kr = rope3d_reference(k, kw["k_pos"], kw["rope_sections"]).transpose(1, 2)
    o = F.scaled_dot_product_attention(qr, kr, v.transpose(1, 2))
    return o.transpose(1, 2) * gate[:, None, :, None]


def _flex(kw, device):
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    qf, kf, W = kw["q_frame"], kw["k_frame"], kw["window"]

    def mask_mod(b, h, qi, kj):
        return (kf[kj] <= qf[qi]) & (kf[kj] > qf[qi] - W)

    block_mask = create_block_mask(mask_mod, None, None, qf.numel(), kf.numel(), device=device)
    compiled = torch.compile(flex_attention)

    def run(xs):
        q, k, v, gate = xs
        qr = rope3d_reference(q, kw["q_pos"], kw["rope_sections"]).transpose(1, 2)
        kr = rope3d_reference(k, kw["k_pos"], kw["rope_sections"]).transpose(1, 2)
        o = compiled(qr, kr, v.transpose(1, 2), block_mask=block_mask)
        return o.transpose(1, 2) * gate[:, None, :, None]

    return run


def cases(device: torch.device, dtype: torch.dtype) -> list:
    """The rows in the order they run: on a GPU the streaming shape first, then per training
    shape ours, FlexAttention (the bar's baseline), ours with the deterministic backward, and
    the dense-mask SDPA last (the slowest; a run cut by a time limit loses it first)."""
    on_gpu = device.type == "cuda"
    ours = _extension.kernel_for("horizonstream::local_attention_fwd", device)
    out = []
    if on_gpu:
        shape = GPU_STREAM_SHAPE
        _, kw, mask = _layout(shape, device, dtype, stream=True)
        pairs = int(mask.sum()) * shape[3]
        if ours:
            out.append(Case("local_attention", "horizonstream", "stream", shape, pairs, lambda xs, kw=kw: (lambda: _ours(xs, kw))))
        out.append(Case("local_attention", "SDPA flash + RoPE + gate", "stream", shape, pairs,
                        lambda xs, kw=kw: (lambda: _sdpa_stream(xs, kw))))
    for shape in (GPU_SHAPES if on_gpu else CPU_SHAPES):
        _, kw, mask = _layout(shape, device, dtype)
        pairs = int(mask.sum()) * shape[3]
        if ours:
            out.append(Case("local_attention", "horizonstream", "fwd", shape, pairs, lambda xs, kw=kw: (lambda: _ours(xs, kw))))
            out.append(Case("local_attention", "horizonstream", "fwd+bwd", shape, pairs, lambda xs, kw=kw: _backward(lambda: _ours(xs, kw), xs)))
        if on_gpu:
            flex = _flex(kw, device)
            out.append(Case("local_attention", "FlexAttention + RoPE + gate", "fwd", shape, pairs,
                            lambda xs, f=flex: (lambda: f(xs))))
            out.append(Case("local_attention", "FlexAttention + RoPE + gate", "fwd+bwd", shape, pairs,
                            lambda xs, f=flex: _backward(lambda: f(xs), xs)))
            if ours:
                # bf16/fp16 backward without atomics (torch.use_deterministic_algorithms)
                out.append(Case("local_attention", "horizonstream (deterministic backward)", "fwd+bwd", shape,
                                pairs, lambda xs, kw=kw: _deterministic(_backward(lambda: _ours(xs, kw), xs))))
            if ours and shape[4] <= 64:
                # the fused backward in 128-key blocks of 8 warps (half the dQ atomics), for A/B
                out.append(Case("local_attention", "horizonstream (fwd+bwd: 128-key backward blocks)", "fwd+bwd",
                                shape, pairs,
                                lambda xs, kw=kw: _with_env("HORIZONSTREAM_LA_BWD_KEYS", "128",
                                                            _backward(lambda: _ours(xs, kw), xs))))
            if ours and shape[4] == 128:
                # the other D = 128 forward kernels beside the default (m2), for A/B in one process
                for choice, label in (("r64", "64 rows, 4 warps x 16"), ("w8", "128 rows, 8 warps x 16")):
                    out.append(Case("local_attention", f"horizonstream (fwd: {label})", "fwd", shape, pairs,
                                    lambda xs, kw=kw, c=choice: _with_env("HORIZONSTREAM_LA_FWD128", c,
                                                                          lambda: _ours(xs, kw))))
        out.append(Case("local_attention", "SDPA dense mask + RoPE + gate", "fwd", shape, pairs,
                        lambda xs, kw=kw, m=mask: (lambda: _sdpa(xs, kw, m))))
        out.append(Case("local_attention", "SDPA dense mask + RoPE + gate", "fwd+bwd", shape, pairs,
                        lambda xs, kw=kw, m=mask: _backward(lambda: _sdpa(xs, kw, m), xs)))
    return out


def _with_env(name, value, step):
    def run():
        before = os.environ.get(name)
        os.environ[name] = value
        try:
            return step()
        finally:
            if before is None:
                del os.environ[name]
            else:
                os.environ[name] = before

    return run


def _deterministic(step):
    def run():
        before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            step()
        finally:
            torch.use_deterministic_algorithms(before[0], warn_only=before[1])

    return run


def _backward(forward, xs):
    def step():
        for x in xs:
            x.grad = None
        forward().float().sum().backward()

    return step


def flops(case: Case) -> float:
    D = case.shape[4]
    fwd = 4.0 * D * case.pairs
    return fwd * (3.5 if case.pass_ == "fwd+bwd" else 1.0)


def inputs_for(case: Case, device, dtype):
    stream = case.pass_ == "stream"
    xs, _, _ = _layout(case.shape, device, dtype, stream=stream, requires_grad=case.pass_ == "fwd+bwd")
    return xs
