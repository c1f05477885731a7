"""Plain-PyTorch references for geometric local attention (kernels.md §3–§4).

`rope3d_reference` applies the 3D rotary rule; `reference_local_attention` builds the dense
frame-window mask, rotates q and k explicitly and runs softmax attention in fp32 (fp64 for
fp64 inputs). Both are differentiable by autograd, on any device.
"""
from __future__ import annotations

from typing import Optional, Sequence

import torch


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def rope3d_angles(pos: torch.Tensor, sections: Sequence[int], base: float, dtype) -> list:
    """Per section (t, y, x): the angles pos · base^(−2j/r), j < r/2, as [N, r/2] tensors
    (r = 2⌊s/2⌋ rotating channels of a section of size s)."""
    out = []
    for axis, s in enumerate(sections):
        r = 2 * (s // 2)
        if r == 0:
            out.append(None)
            continue
        j = torch.arange(r // 2, device=pos.device, dtype=dtype)
        inv_freq = base ** (-2.0 * j / r)
        out.append(pos[:, axis].to(dtype).unsqueeze(-1) * inv_freq)
    return out


def rope3d_reference(x: torch.Tensor, pos: torch.Tensor, sections: Sequence[int] = (21, 21, 22),
                     base: float = 100.0) -> torch.Tensor:
    """Rotates x [..., N, H, D] (token axis third from last) by positions pos [N, 3].

    The head dimension splits into consecutive sections of `sections` (summing to D); in a
    section of size s its first r = 2⌊s/2⌋ channels rotate in "rotate half" pairs (j, j + r/2)
    and the rest pass through. Returns x's shape and dtype.
    """
    dt = _compute_dtype(x)
    xf = x.to(dt)
    parts = []
    start = 0
    for angle, s in zip(rope3d_angles(pos, sections, base, dt), sections):
        seg = xf[..., start : start + s]
        start += s
        if angle is None:
            parts.append(seg)
            continue
        r = angle.shape[-1] * 2
        cos = angle.cos().unsqueeze(-2)  # [N, 1, r/2]: broadcast over heads
        sin = angle.sin().unsqueeze(-2)
        x1, x2, rest = seg[..., : r // 2], seg[..., r // 2 : r], seg[..., r:]
        parts += [x1 * cos - x2 * sin, x2 * cos + x1 * sin, rest]
    return torch.cat(parts, dim=-1).to(x.dtype)


def local_attention_mask(q_frame: torch.Tensor, k_frame: torch.Tensor, window: int) -> torch.Tensor:
    """[Nq, Nk] bool: key j is visible to query i iff q_frame[i] − window < k_frame[j] ≤ q_frame[i]."""
    qf = q_frame.long().unsqueeze(1)
    kf = k_frame.long().unsqueeze(0)
    return (kf <= qf) & (kf > qf - window)


def reference_local_attention(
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
) -> torch.Tensor:
    """Dense-mask softmax attention over a frame window with 3D RoPE and a head gate.

    q [B, Nq, H, D], k/v [B, Nk, H, D]; frames int [Nq], [Nk]; positions int [N, 3] or None
    (no rotation); head_gate [B, H] or [B, Nq, H]. Rows with no visible key output 0.
    Returns [B, Nq, H, D] in q.dtype.
    """
    dt = _compute_dtype(q)
    D = q.shape[-1]
    scale = D ** -0.5 if scale is None else scale
    qf, kf, vf = q.to(dt), k.to(dt), v.to(dt)
    if q_pos is not None:
        qf = rope3d_reference(qf, q_pos, rope_sections, rope_base)
        kf = rope3d_reference(kf, k_pos, rope_sections, rope_base)
    mask = local_attention_mask(q_frame, k_frame, window)  # [Nq, Nk]
    scores = torch.einsum("bihd,bjhd->bhij", qf, kf) * scale
    scores = scores.masked_fill(~mask, float("-inf"))
    # Fully masked rows: softmax of all -inf is NaN; they are defined to output 0.
    visible = mask.any(dim=1)  # [Nq]
    probs = torch.softmax(torch.where(visible.view(1, 1, -1, 1), scores, torch.zeros_like(scores)), dim=-1)
    probs = probs * mask
    o = torch.einsum("bhij,bjhd->bihd", probs, vf)
    if head_gate is not None:
        gate = head_gate.to(dt)
        o = o * (gate.unsqueeze(1).unsqueeze(-1) if gate.dim() == 2 else gate.unsqueeze(-1))
    return o.to(q.dtype)
