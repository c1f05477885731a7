"""Direct evaluation of the model's definition, for tests: the whole stream at once, every
attention a dense softmax under an explicit boolean mask written from the rules in
aggregator.py's docstring, RoPE by the plain-PyTorch rotation, the temporal layers as one
naive recurrence over the whole token stream, no caches and no carried state.

It shares the network's weights (the modules' Linear/LayerNorm/head submodules) and the
pose consensus with the streaming path, and nothing else: the chunk bookkeeping, the
ring buffers, the gather indices, the state carrying and the kernels are what a
comparison with `StreamSession` checks. Memory is O((F·N)²): short tiny streams only.
"""
from __future__ import annotations


import torch
import torch.nn.functional as F

from horizonstream_kernels.reference import naive_recurrent_gated_delta, naive_recurrent_gla
from horizonstream_kernels.reference.local_attention import rope3d_reference

from .aggregator import temporal_offset
from .model import ChunkOutput, HorizonStream, chunk_schedule
from .session import PoseConsensus, StreamOutput, StreamSession

__all__ = ["stream_layout", "evaluate_definition"]


def stream_layout(n_frames: int, window: int, chunk: int, period: int):
    """Per frame: (chunk index, temporal RoPE index t, [frame of each slot or −1])."""
    out = []
    start = 0
    for ci, n in enumerate(chunk_schedule(n_frames, window, chunk)):
        off = temporal_offset(ci, chunk, period)
        first_len = n if ci == 0 else None
        for j in range(n):
            f = start + j
            if ci == 0:
                slots = [s if s < first_len else -1 for s in range(window)]
            else:
                slots = [f - (window - 1) + s for s in range(window)]
            out.append((ci, off + j, slots))
        start += n
    return out


def _attend(q, k, v, mask, gate, pos, cfg):
    """Dense masked attention. q, k, v [T, H, D]; mask [T, T] bool; gate [T, H]; pos [T, 3]."""
    q = rope3d_reference(q.unsqueeze(0), pos, cfg.rope_sections, cfg.rope_base)[0]
    k = rope3d_reference(k.unsqueeze(0), pos, cfg.rope_sections, cfg.rope_base)[0]
    s = torch.einsum("ihd,jhd->hij", q, k) * q.shape[-1] ** -0.5
    s = s.masked_fill(~mask, float("-inf"))
    o = torch.einsum("hij,jhd->ihd", torch.softmax(s, dim=-1), v)
    return o * gate.unsqueeze(-1)


def _block(blk, x, mask, pos, frame_of_token, n_frames, cfg):
    T, C = x.shape
    xn = blk.norm1(x)
    q, k, v = blk.attn.qkv(xn).view(T, 3, cfg.heads, cfg.head_dim).unbind(1)
    q, k = blk.attn.q_norm(q), blk.attn.k_norm(k)
    pooled = torch.stack([xn[frame_of_token == f].mean(0) for f in range(n_frames)])
    gate = torch.sigmoid(blk.attn.gate_proj(pooled))[frame_of_token]
    o = _attend(q, k, v, mask, gate, pos, cfg)
    x = x + blk.ls1(blk.attn.proj(o.reshape(T, C)))
    return x + blk.ls2(blk.mlp(blk.norm2(x)))


def _temporal(tb, x, cfg):
    """One temporal block over the whole stream x [T, C] from a zero state."""
    T, C = x.shape
    H, D = cfg.heads, cfg.head_dim
    mix = tb.attn.gla
    xn = tb.norm1(x)

    def conv(proj, layer):  # causal depthwise conv from zero history
        y = F.conv1d(F.pad(proj(xn).t().unsqueeze(0), (cfg.conv_size - 1, 0)), layer.weight, groups=C)
        return F.silu(y[0].t()).view(1, T, H, D)

    q, k, v = conv(mix.q_proj, mix.q_conv1d), conv(mix.k_proj, mix.k_conv1d), conv(mix.v_proj, mix.v_conv1d)
    if cfg.temporal == "gated_delta":
        g = mix.f_proj(xn).view(1, T, H, D)
        beta = torch.sigmoid(mix.b_proj(xn)).view(1, T, H)
        o, _ = naive_recurrent_gated_delta(q, k, v, g, beta, D ** -0.5, None, False, True,
                                           mix.A_log, mix.dt_bias, None)
    else:
        qn, kn = F.normalize(q, dim=-1, eps=1e-6), F.normalize(k, dim=-1, eps=1e-6)
        g = F.logsigmoid(mix.gamma_proj(xn)).view(1, T, H, D)
        o, _ = naive_recurrent_gla(qn, kn, v, g, D ** -0.5, None, False, None)
    gate = torch.sigmoid(mix.g_proj(xn)).view(1, T, H, D)
    y = mix.o_proj((mix.o_norm(o) * gate).reshape(T, C))
    x = x + tb.ls1(y)
    return x + tb.ls2(tb.mlp(tb.norm2(x)))


@torch.no_grad()
def evaluate_definition(model: HorizonStream, frames: torch.Tensor, window: int = 10,
                        chunk: int = 21) -> StreamOutput:
    """frames [F, 3, H, W] → the StreamOutput that StreamSession(model, window, chunk)
    must produce for the same stream (pushed in any pieces, then flushed)."""
    cfg = model.config
    agg = model.agg_regator
    n, _, Hi, Wi = frames.shape
    h, w = Hi // cfg.patch_size, Wi // cfg.patch_size
    P, S, W = h * w, cfg.pose_tokens_per_slot, window
    Ni, N = 1 + P, 1 + P + window * cfg.pose_tokens_per_slot
    lay = stream_layout(n, window, chunk, cfg.rope_period)

    patches = agg.patch_embed(frames)  # [n, P, C]
    toks, pos = [], []
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    for f, (ci, t, slots) in enumerate(lay):
        cur = f if ci == 0 else W - 1
        pose = [agg.pose_token[0 if s == cur else 1] for s in range(W)]
        toks.append(torch.cat([agg.metric_readout_token[0], patches[f]] + pose))
        p = torch.zeros(N, 3, dtype=torch.long)
        p[1:Ni] = torch.stack([torch.full((P,), t + 1), ys.reshape(-1) + 1, xs.reshape(-1) + 1], 1)
        pos.append(p)
    x = torch.cat(toks)  # [n·N, C]
    pos = torch.cat(pos).to(torch.int32)

    # token descriptors: frame, kind (0 image, 1 pose), slot
    frame_of = torch.arange(n).repeat_interleave(N)
    within = torch.arange(N).repeat(n)
    is_img = within < Ni
    slot_of = torch.where(is_img, torch.full_like(within, -1), (within - Ni) // S)
    src = torch.tensor([sl for _, _, sl in lay])  # [n, W]

    fq, fk = frame_of.unsqueeze(1), frame_of.unsqueeze(0)
    iq, ik = is_img.unsqueeze(1), is_img.unsqueeze(0)
    sq, sk = slot_of.unsqueeze(1), slot_of.unsqueeze(0)
    # frame block: image → image of the same frame; slot s of f → image of src(f, s), own slot
    q_src = torch.where(is_img, frame_of, src[frame_of, slot_of.clamp(min=0)]).unsqueeze(1)
    frame_mask = (iq & ik & (fq == fk)) | (~iq & ik & (q_src == fk) & (q_src >= 0)) | \
                 (~iq & ~ik & (fq == fk) & (sq == sk))
    # global block: any token of f → image tokens of f − W + 1 … f, and the pose tokens of f
    global_mask = (ik & (fk <= fq) & (fk > fq - W)) | (~ik & (fq == fk))

    keep = set(cfg.depth_taps) | {cfg.depth - 1}
    feats = {}
    for i in range(cfg.depth):
        x = _block(agg.frame_blocks[i], x, frame_mask, pos, frame_of, n, cfg)
        frame_out = x
        if i in cfg.temporal_layers:
            x = _temporal(agg.global_gla_blocks[str(i)], x, cfg)
        x = _block(agg.global_blocks[i], x, global_mask, pos, frame_of, n, cfg)
        if i in keep:
            feats[i] = torch.cat([frame_out, x], -1).view(n, N, -1)

    top = feats[cfg.depth - 1]
    pose_enc = [p.unsqueeze(0) for p in model.cam_decoder(top[:, Ni::S][:, :W])]
    chunk_of = torch.tensor([ci for ci, _, _ in lay])
    log_s = torch.zeros(n)
    for ci in chunk_of.unique().tolist():
        sel = chunk_of == ci
        log_s[sel] = model.metric_readout_head(top[sel, 0].mean(0)).squeeze(-1)
    raw = model.dpt_decoder([feats[i][:, 1:Ni] for i in cfg.depth_taps], h, w, Hi, Wi)
    depth = torch.exp(raw[:, 0].clamp(max=cfg.max_log_depth))
    conf = 1 + torch.exp(raw[:, 1])
    out = ChunkOutput(torch.arange(n), src, pose_enc, log_s.unsqueeze(0), depth.unsqueeze(0), conf.unsqueeze(0))
    return StreamSession.finish(out, PoseConsensus(window))
