"""Small building blocks shared by the encoder, the aggregator and the heads.

Every attention goes through `horizonstream_kernels.local_attention`: plain self-attention
inside a group of tokens is the op with one frame id per group and window 1.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

import horizonstream_kernels as hk

__all__ = ["LayerScale", "Mlp", "RMSNorm", "SelfAttention", "Block", "group_attention", "match_dtype",
           "storage_nbytes"]


def match_dtype(*tensors: torch.Tensor):
    """Casts q/k/v-like tensors to the dtype of the last one. Under autocast a LayerNorm
    (q/k norm) returns fp32 while the Linear that made v returns bf16/fp16; the ops want
    one dtype."""
    dt = tensors[-1].dtype
    return tuple(t if t.dtype == dt else t.to(dt) for t in tensors)


def storage_nbytes(tensors) -> int:
    """Bytes of the storages behind `tensors` (None entries skipped), each storage counted
    once. This is what the tensors keep alive, not their logical size: a small view of a
    big buffer counts the whole buffer, so a cache that aliases its chunk shows up."""
    seen, total = set(), 0
    for t in tensors:
        if t is None:
            continue
        st = t.untyped_storage()
        if st.data_ptr() not in seen:
            seen.add(st.data_ptr())
            total += st.nbytes()
    return total


class LayerScale(nn.Module):
    """x · γ with a learned per-channel γ (DINOv2 / CaiT LayerScale)."""

    def __init__(self, dim: int, init: float):
        super().__init__()
        self.init_value = init
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def reset_parameters(self) -> None:
        nn.init.constant_(self.gamma, self.init_value)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """Linear → exact GELU → Linear."""

    def __init__(self, dim: int, hidden: int, out: Optional[int] = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class RMSNorm(nn.Module):
    """RMS normalisation over the last axis with a learned weight; computed in fp32 (the
    mean of squares of bf16 values loses too much), returned in the input dtype."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def reset_parameters(self) -> None:
        nn.init.ones_(self.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (y * self.weight.float()).to(x.dtype)


def group_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, backend: str) -> torch.Tensor:
    """Full softmax attention inside each of G independent groups.

    q, k, v: [G, M, H, D] → [G, M, H, D]. The groups ride the op's batch axis; one frame id
    for every token with window 1 makes every key visible to every query of its group.
    """
    q, k, v = match_dtype(q, k, v)
    ids = torch.zeros(q.shape[1], dtype=torch.int32, device=q.device)
    return hk.local_attention(q, k, v, q_frame=ids, k_frame=ids, window=1, backend=backend)


class SelfAttention(nn.Module):
    """Multi-head self-attention within groups (DINOv2 / camera-trunk attention):
    qkv → our local_attention op (window 1, no RoPE) → proj."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.backend = "auto"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [G, M, C] → [G, M, C]."""
        G, M, C = x.shape
        q, k, v = self.qkv(x).view(G, M, 3, self.heads, C // self.heads).unbind(2)
        o = group_attention(q, k, v, self.backend)
        return self.proj(o.reshape(G, M, C))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x))."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, eps: float, ls_init: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, heads)
        self.ls1 = LayerScale(dim, ls_init)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, ls_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))
