"""Temporal layers: the blocks run before some global blocks (`global_gla_blocks.{i}`).

Each block is pre-norm: LN → temporal mixer → LayerScale → LN → MLP → LayerScale. The
mixer reads a chunk as one token stream [B, T, C] (metric, patches, pose tokens per frame,
in frame order) and carries two states to the next chunk: its recurrent state
[B, H, K, V] fp32 and the last (conv_size − 1) inputs of each causal depthwise conv.

- `GatedDeltaMixer` (release, kernels.md §2): fla KDA-style gated delta rule,
  `chunk_gated_delta` with the in-op A_log/dt_bias gate and q/k L2 norm.
- `GLAMixer` (paper, kernels.md §1, eq. 5): additive write with channel-wise decay
  γ_t = σ(W_γ x_t + b_γ), `chunk_gla`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

import horizonstream_kernels as hk

from .config import HorizonStreamConfig
from .layers import LayerScale, Mlp, RMSNorm, match_dtype, storage_nbytes

__all__ = ["TemporalState", "causal_conv", "GatedDeltaMixer", "GLAMixer", "TemporalBlock"]


@dataclass
class TemporalState:
    """What a temporal layer carries from chunk to chunk (fixed size)."""

    recurrent: torch.Tensor  # [B, H, K, V] fp32
    conv: Tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # q, k, v: [B, conv_size − 1, C]

    def tensors(self):
        return (self.recurrent,) + tuple(self.conv)

    def nbytes(self) -> int:
        """Bytes of storage kept alive (see `storage_nbytes`)."""
        return storage_nbytes(self.tensors())


def causal_conv(x: torch.Tensor, weight: torch.Tensor, cache: Optional[torch.Tensor]):
    """Causal depthwise conv1d along the token axis.

    x: [B, T, C]; weight: [C, 1, K]; cache: [B, K − 1, C] (the previous chunk's last inputs)
    or None (zeros: the stream starts here). Returns (y [B, T, C], new cache [B, K − 1, C]).

    The new cache never aliases the chunk: a slice of the padded input would be a view that
    keeps the whole [B, T + K − 1, C] storage alive between chunks (≈ 35k tokens × 1024 per
    q/k/v per temporal layer at the release size). Without autograd the tail is copied into
    the given cache (fixed storage, advanced in place); otherwise it is cloned.
    """
    K = weight.shape[-1]
    given = cache
    if cache is None:
        cache = x.new_zeros(x.shape[0], K - 1, x.shape[2])
    xp = torch.cat([cache.to(x.dtype), x], dim=1)
    y = F.conv1d(xp.transpose(1, 2), weight, groups=x.shape[2]).transpose(1, 2)
    tail = xp[:, xp.shape[1] - (K - 1):]
    if given is not None and not torch.is_grad_enabled() and given.is_contiguous():
        given.copy_(tail)  # xp holds its own copy of the old cache, so overwriting is safe
        return y, given
    return y, tail.clone(memory_format=torch.contiguous_format)


def _conv_layer(dim: int, size: int) -> nn.Conv1d:
    return nn.Conv1d(dim, dim, size, groups=dim, bias=False)


class MixerBase(nn.Module):
    """Shared projections: q/k/v = SiLU(conv(W x)), the output RMSNorm over each head
    (one weight for all heads) times σ(g_proj x), then o_proj."""

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C, r = cfg.dim, cfg.low_rank
        self.heads, self.head_dim, self.conv_size = cfg.heads, cfg.head_dim, cfg.conv_size
        self.q_proj = nn.Linear(C, C, bias=False)
        self.k_proj = nn.Linear(C, C, bias=False)
        self.v_proj = nn.Linear(C, C, bias=False)
        self.q_conv1d = _conv_layer(C, cfg.conv_size)
        self.k_conv1d = _conv_layer(C, cfg.conv_size)
        self.v_conv1d = _conv_layer(C, cfg.conv_size)
        self.g_proj = nn.Sequential(nn.Linear(C, r, bias=False), nn.Linear(r, C, bias=True))
        self.o_norm = RMSNorm(cfg.head_dim, eps=1e-5)
        self.o_proj = nn.Linear(C, C, bias=False)
        self.backend = "auto"

    def qkv(self, x, state: Optional[TemporalState]):
        B, T, C = x.shape
        caches = state.conv if state is not None else (None, None, None)
        outs, new_caches = [], []
        for proj, conv, cache in zip((self.q_proj, self.k_proj, self.v_proj),
                                     (self.q_conv1d, self.k_conv1d, self.v_conv1d), caches):
            y, c = causal_conv(proj(x), conv.weight, cache)
            outs.append(F.silu(y).view(B, T, self.heads, self.head_dim))
            new_caches.append(c)
        return outs, tuple(new_caches)

    def output(self, x, o):
        B, T, C = x.shape
        gate = torch.sigmoid(self.g_proj(x)).view(B, T, self.heads, self.head_dim)
        o = self.o_norm(o) * gate
        return self.o_proj(o.reshape(B, T, C))

    def _advance(self, fn, args, kwargs, state: Optional[TemporalState]):
        """Runs the chunk op `fn` over the chunk from `state`; returns (o, final state).

        Always the chunk form, also when streaming: a chunk is 1 + P + W·S tokens per frame
        (≈ 1.7k per frame, ≈ 35k per 21-frame chunk at the release size), where the step
        ops' token recurrence (serial over every token) is the wrong algorithm even with
        its CUDA kernel. Without autograd the final state is copied into the carried buffer, so its
        storage never changes size or moves; with autograd the new state is the op's fresh
        output, so that gradients reach the previous chunk through it."""
        h0 = state.recurrent if state is not None else None
        o, ht = fn(*args, initial_state=h0, output_final_state=True, **kwargs)
        if h0 is not None and not torch.is_grad_enabled():
            h0.copy_(ht)
            return o, h0
        return o, ht


class GatedDeltaMixer(MixerBase):
    """Release temporal mixer: gated delta rule with channel-wise decay.

    g = −exp(A_log[h]) · softplus(f_proj(x) + dt_bias) (in the op), β = σ(b_proj(x)),
    q and k L2-normalised per head in the op, scale K^−1/2.
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__(cfg)
        C, r = cfg.dim, cfg.low_rank
        self.A_log = nn.Parameter(torch.zeros(cfg.heads))
        self.dt_bias = nn.Parameter(torch.zeros(C))
        self.f_proj = nn.Sequential(nn.Linear(C, r, bias=False), nn.Linear(r, C, bias=False))
        self.b_proj = nn.Linear(C, cfg.heads, bias=False)

    def reset_parameters(self) -> None:
        # fla KDA's initialisation: decay rates A ∈ [1, 16], time steps dt ∈ [1e-3, 1e-1]
        with torch.no_grad():
            self.A_log.copy_(torch.empty_like(self.A_log).uniform_(1, 16).log())
            dt = torch.exp(torch.empty_like(self.dt_bias).uniform_(math.log(1e-3), math.log(1e-1)))
            self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus⁻¹(dt)

    def forward(self, x: torch.Tensor, state: Optional[TemporalState]):
        """x: [B, T, C] → (y [B, T, C], new TemporalState)."""
        B, T, C = x.shape
        (q, k, v), conv = self.qkv(x, state)
        g = self.f_proj(x).view(B, T, self.heads, self.head_dim)
        beta = torch.sigmoid(self.b_proj(x))
        q, k, g, beta, v = match_dtype(q, k, g, beta, v)
        o, ht = self._advance(
            hk.chunk_gated_delta, (q, k, v, g, beta),
            dict(scale=self.head_dim ** -0.5, use_qk_l2norm_in_kernel=True, A_log=self.A_log,
                 dt_bias=self.dt_bias, backend=self.backend),
            state,
        )
        return self.output(x, o), TemporalState(ht, conv)


class GLAMixer(MixerBase):
    """Paper temporal mixer (eq. 5): S_t = diag(γ_t) S_{t−1} + k_t v_tᵀ with
    γ_t = σ(gamma_proj(x_t)), b_γ initialised high (γ ≈ 1).

    q and k are L2-normalised per head (in PyTorch: chunk_gla has no in-op norm) so that the
    additive state stays bounded, |S| ≤ max|v| / (1 − max γ).
    """

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__(cfg)
        self.gamma_bias_init = cfg.gla_gamma_bias_init
        self.gamma_proj = nn.Linear(cfg.dim, cfg.dim, bias=True)

    def reset_parameters(self) -> None:
        nn.init.constant_(self.gamma_proj.bias, self.gamma_bias_init)

    def forward(self, x: torch.Tensor, state: Optional[TemporalState]):
        B, T, C = x.shape
        (q, k, v), conv = self.qkv(x, state)
        q = F.normalize(q.float(), dim=-1, eps=1e-6)
        k = F.normalize(k.float(), dim=-1, eps=1e-6)
        g = F.logsigmoid(self.gamma_proj(x).float()).view(B, T, self.heads, self.head_dim)
        q, k, v = match_dtype(q, k, v)
        o, ht = self._advance(hk.chunk_gla, (q, k, v, g),
                              dict(scale=self.head_dim ** -0.5, backend=self.backend), state)
        return self.output(x, o), TemporalState(ht, conv)


class _MixerHolder(nn.Module):
    """Holds the mixer under the name `gla` (the checkpoint's `attn.gla.*` keys)."""

    def __init__(self, mixer: nn.Module):
        super().__init__()
        self.gla = mixer


class TemporalBlock(nn.Module):
    """x + ls1(mixer(norm1 x)); x + ls2(mlp(norm2 x)) over one chunk's token stream."""

    def __init__(self, cfg: HorizonStreamConfig):
        super().__init__()
        C = cfg.dim
        self.norm1 = nn.LayerNorm(C, eps=cfg.norm_eps)
        mixer = GatedDeltaMixer(cfg) if cfg.temporal == "gated_delta" else GLAMixer(cfg)
        self.attn = _MixerHolder(mixer)
        self.ls1 = LayerScale(C, cfg.layerscale_init)
        self.norm2 = nn.LayerNorm(C, eps=cfg.norm_eps)
        self.mlp = Mlp(C, int(C * cfg.mlp_ratio))
        self.ls2 = LayerScale(C, cfg.layerscale_init)

    def forward(self, x: torch.Tensor, state: Optional[TemporalState]):
        """x: [B, T, C] → (x [B, T, C], new TemporalState)."""
        y, state = self.attn.gla(self.norm1(x), state)
        x = x + self.ls1(y)
        return x + self.ls2(self.mlp(self.norm2(x))), state
